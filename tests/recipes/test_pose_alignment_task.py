"""The task's photometric pose alignment (``task.alignment.train``): the photometric loss uses the
refined pose, the pose network learns only through the distillation term, the scale gauge, the
rotation-only warm-up, and the test-time pose."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch
from helpers import load_recipe

from dyna_geom.engine.config import apply_overrides
from dyna_geom.engine.trainer import StepInfo
from dyna_geom.geometry import pose_from_axis_angle
from dyna_geom.selfsup.builders import build_dataset
from dyna_geom.selfsup.task import SelfSupervisedDepthTask
from dyna_geom.selfsup.task_config import AlignmentConfig

ROOT = Path(__file__).resolve().parents[2]


MONO = load_recipe("monodepth2")
DYNA = load_recipe("dyna_depthformer")
ALIGN = ["task.alignment.train=true", "task.alignment.iterations=[3,3]"]


def _batch(cfg: Any, n: int = 2) -> dict[str, torch.Tensor]:
    ds = build_dataset(cfg.data, "train")
    items = [ds[i] for i in range(n)]
    return {k: torch.stack([it[k] for it in items]) for k in ("image", "K", "depth", "pose")}


def _step(step: int) -> StepInfo:
    return StepInfo(
        epoch=0, step=step, batch_in_epoch=step, steps_per_epoch=10, rank=0, world_size=1
    )


def test_loss_uses_the_refined_pose_and_adds_distillation() -> None:
    torch.manual_seed(0)
    cfg = apply_overrides(MONO.smoke(), ALIGN)
    task = MONO.build_task(cfg)
    batch = _batch(cfg)
    out, extra = task.compute(batch)
    assert "pose_distillation" in out.terms and float(out.terms["pose_distillation"]) > 0
    for used, net in zip(extra["src_T_tgt"], extra["network_src_T_tgt"]):
        assert not used.requires_grad  # refined: detached
        assert not torch.allclose(used, net.detach())
    # the reported distillation is the reprojection distance of the two poses
    again = SelfSupervisedDepthTask.pose_distillation(
        extra["depth"], batch["K"], extra["network_src_T_tgt"], extra["src_T_tgt"]
    )
    torch.testing.assert_close(again.detach(), out.terms["pose_distillation"])


@pytest.mark.parametrize("weight", [0.0, 0.01])
def test_pose_network_learns_only_through_distillation(weight: float) -> None:
    torch.manual_seed(0)
    cfg = apply_overrides(MONO.smoke(), [*ALIGN, f"task.alignment.distillation={weight}"])
    task = MONO.build_task(cfg)
    out, _ = task.compute(_batch(cfg))
    out.loss.backward()
    grads = [p.grad for p in task.motion_net.pose_head.parameters()]
    got = sum(float(g.abs().sum()) for g in grads if g is not None)
    assert (got > 0) == (weight > 0)
    depth_grads = [p.grad for p in task.depth_net.parameters() if p.grad is not None]
    assert depth_grads and sum(float(g.abs().sum()) for g in depth_grads) > 0


def test_distillation_is_zero_for_equal_poses() -> None:
    depth = torch.full((2, 1, 8, 12), 5.0)
    K = torch.tensor([[10.0, 0.0, 5.5], [0.0, 10.0, 3.5], [0.0, 0.0, 1.0]]).expand(2, 3, 3)
    T = torch.eye(4).repeat(2, 1, 1)
    zero = SelfSupervisedDepthTask.pose_distillation(depth, K, [T], [T.clone()])
    assert float(zero) == 0.0
    moved = T.clone()
    moved[:, 0, 3] += 0.5  # 0.5 m sideways at 5 m depth, f = 10 px: exactly 1 px in u
    one = SelfSupervisedDepthTask.pose_distillation(depth, K, [T], [moved])
    assert abs(float(one) - 1.0) < 1e-4


def test_keep_scale_matches_the_median_length_and_keeps_ratios() -> None:
    ref = [
        pose_from_axis_angle(
            torch.zeros(3, 3), torch.tensor([[0, 0, 1.0], [0, 0, 2.0], [0, 0, 4.0]])
        )
    ]
    refined = [
        pose_from_axis_angle(
            torch.zeros(3, 3), torch.tensor([[0, 0, 10.0], [0, 0, 30.0], [0, 0, 20.0]])
        )
    ]
    out = SelfSupervisedDepthTask.keep_scale(refined, ref)[0]
    lengths = out[:, :3, 3].norm(dim=1)
    assert float(lengths.median()) == pytest.approx(2.0)
    torch.testing.assert_close(lengths / lengths[0], torch.tensor([1.0, 3.0, 2.0]))
    torch.testing.assert_close(out[:, :3, :3], refined[0][:, :3, :3])


def test_rotation_only_warm_up_keeps_the_network_translation_length() -> None:
    torch.manual_seed(0)
    cfg = apply_overrides(
        MONO.smoke(),
        [*ALIGN, "task.schedule.rotation_only_steps=5", "task.alignment.keep_scale=false"],
    )
    task = MONO.build_task(cfg)
    batch = _batch(cfg)
    task.training_step(batch, _step(0))
    assert task.step == 1 and task.schedule.align_rotation_only
    _, extra = task.compute(batch)
    for used, net in zip(extra["src_T_tgt"], extra["network_src_T_tgt"]):
        torch.testing.assert_close(used[:, :3, 3].norm(dim=1), net[:, :3, 3].detach().norm(dim=1))
    task.training_step(batch, _step(5))
    assert task.step == 6 and not task.schedule.align_rotation_only


def test_test_pose_is_the_network_pose_unless_test_alignment() -> None:
    torch.manual_seed(0)
    cfg = apply_overrides(DYNA.smoke(), ALIGN)
    task = DYNA.build_task(cfg).eval()
    batch = _batch(cfg)
    img = batch["image"]
    with torch.no_grad():
        net = task.motion_net.pose(img[:, 0], img[:, 1], source_before_target=True)
        torch.testing.assert_close(task.test_pose(img[:, 0], img[:, 1], batch["K"], -1), net)
        task.cfg.alignment.test = True
        refined = task.test_pose(img[:, 0], img[:, 1], batch["K"], -1)
        depth = task(img[:, 0], [img[:, 1]], batch["K"], [-1])
    assert not torch.allclose(refined, net)
    assert torch.isfinite(refined).all() and torch.isfinite(depth).all() and depth.shape[1] == 1


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"iterations": ()}, "task.alignment.iterations"),
        ({"iterations": (3, -1)}, "task.alignment.iterations"),
        ({"huber": 0.0}, "task.alignment.huber"),
        ({"distillation": -1.0}, "task.alignment.distillation"),
        ({"hypotheses": (1.0, 0.0)}, "task.alignment.hypotheses"),
    ],
)
def test_bad_alignment_settings_name_the_key(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        AlignmentConfig(**kwargs)
