"""The recipes' evaluation runner: the device it evaluates on and the test-time pose hook.

A stand-in task with its parameter on PyTorch's ``meta`` device stands for a task that
``Trainer.fit`` moved to CUDA: the frames must reach the network on the device of the task's
parameters, while ground truth, masks and metrics stay on the CPU.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import pytest
import torch

from dyna_geom.geometry import pose_from_axis_angle
from dyna_geom.selfsup.configs import EvalConfig
from dyna_geom.selfsup.evaluation import RowPrior, evaluate_depth, evaluate_pose, parameter_device

META = torch.device("meta")


def _items(n: int = 5, H: int = 8, W: int = 12) -> list[dict[str, torch.Tensor]]:
    """Frames (0, -1), K, depth with a dynamic mask, and true previous-frame poses."""
    g = torch.Generator().manual_seed(0)
    items = []
    for i in range(n):
        mask = torch.zeros(1, H, W)
        mask[:, : 1 + i % 3, :4] = 1.0
        axis = torch.randn(1, 3, generator=g) * 0.02
        t = torch.tensor([[0.0, 0.0, 0.2 + 0.1 * i]])
        items.append({
            "image": torch.rand(2, 3, H, W, generator=g),
            "K": torch.tensor([[10.0, 0, W / 2], [0, 10.0, H / 2], [0, 0, 1]]),
            "depth": torch.rand(1, H, W, generator=g) * 20 + 1,
            "dynamic_mask": mask,
            "pose": pose_from_axis_angle(axis, t),
        })  # fmt: skip
    return items


def _poses(B: int, tz: torch.Tensor | float = 0.5) -> torch.Tensor:
    T = torch.eye(4).repeat(B, 1, 1)
    T[:, 2, 3] = tz
    return T


class _StandIn(torch.nn.Module):
    """The parts of ``SelfSupervisedDepthTask`` the runner uses, recording what it sees."""

    def __init__(self, device: torch.device = META) -> None:
        super().__init__()
        self.weight = torch.nn.Parameter(torch.zeros(1, device=device))
        self.cfg = SimpleNamespace(pose_source="network")
        self.seen: list[tuple[str, torch.device, bool]] = []
        self.motion_net = SimpleNamespace(pose=self._network_pose)

    def predict_batch(self, batch: dict[str, Any]) -> torch.Tensor:
        self.seen.append(("depth", batch["image"].device, torch.is_grad_enabled()))
        B, _, _, H, W = batch["image"].shape
        return torch.full((B, 1, H, W), 3.0)  # computed "on the device", returned on the CPU

    def _network_pose(
        self, image_tgt: torch.Tensor, image_src: torch.Tensor, source_before_target: bool
    ) -> torch.Tensor:
        assert source_before_target
        self.seen.append(("network", image_tgt.device, torch.is_grad_enabled()))
        return _poses(image_tgt.shape[0])  # a constant forward translation


class _Refining(_StandIn):
    """A stand-in with the test-time pose hook: it returns speeds that follow the frame index."""

    def test_pose(
        self, image_tgt: torch.Tensor, image_src: torch.Tensor, K: torch.Tensor, offset: int
    ) -> torch.Tensor:
        B, _, H, W = image_tgt.shape
        assert image_src.shape == (B, 3, H, W) and K.shape == (B, 3, 3) and offset == -1
        assert K.device == image_tgt.device == image_src.device
        self.seen.append(("test", image_tgt.device, torch.is_grad_enabled()))
        self.calls = getattr(self, "calls", 0) + 1
        return _poses(B, torch.arange(B) + 1.0 + 10 * self.calls)


def test_parameter_device() -> None:
    assert parameter_device(torch.nn.Linear(2, 2, device=META)) == META
    assert parameter_device(torch.nn.BatchNorm2d(2).to(META)) == META
    assert parameter_device(torch.nn.Identity()) == torch.device("cpu")


def test_depth_evaluation_runs_on_the_device_of_the_task() -> None:
    items, cfg = _items(), EvalConfig(batch_size=2)
    task = _StandIn()
    ev = evaluate_depth(task.predict_batch, items, cfg)
    assert {d for _, d, _ in task.seen} == {META} and len(task.seen) == 3
    assert not any(grad for _, _, grad in task.seen)
    s = ev.summary()  # ground truth and masks never left the CPU
    assert s["num_images"] == 5 and {"region", "static"} <= set(s)
    task.seen.clear()
    evaluate_depth(task.predict_batch, items, cfg, device="cpu")  # an explicit device wins
    assert {d for _, d, _ in task.seen} == {torch.device("cpu")}
    prior = RowPrior().fit(items)  # a plain callable: the CPU
    assert evaluate_depth(prior, items, cfg).summary()["num_images"] == 5


def test_pose_evaluation_uses_the_test_time_pose_and_reports_the_network() -> None:
    items, cfg = _items(), EvalConfig(batch_size=2)
    plain = _StandIn()
    a = evaluate_pose(plain, items, cfg)  # type: ignore[arg-type]
    b = evaluate_pose(plain, items, cfg, pose="network")  # type: ignore[arg-type]
    assert a == b and {k for k, _, _ in plain.seen} == {"network"}
    assert {d for _, d, _ in plain.seen} == {META}

    task = _Refining()
    used = evaluate_pose(task, items, cfg)  # type: ignore[arg-type]
    assert [k for k, _, _ in task.seen] == ["test"] * 3  # test_pose, never the network alone
    assert not any(grad for _, _, grad in task.seen)  # no autograd in evaluation
    assert {d for _, d, _ in task.seen} == {META}
    task.seen.clear()
    network = evaluate_pose(task, items, cfg, pose="network")  # type: ignore[arg-type]
    assert [k for k, _, _ in task.seen] == ["network"] * 3
    assert not any(grad for _, _, grad in task.seen)
    assert used is not None and network is not None
    assert network == a  # the pose network's own figures
    assert used["speed_corr"] != pytest.approx(network["speed_corr"])


def test_pose_evaluation_none_without_the_pose_network() -> None:
    task = _Refining()
    task.cfg.pose_source = "ground_truth"
    assert evaluate_pose(task, _items(), EvalConfig()) is None  # type: ignore[arg-type]
    assert evaluate_pose(_Refining(), None, EvalConfig()) is None  # type: ignore[arg-type]
    assert not task.seen


def test_the_row_prior_is_each_rows_median_and_resamples_to_another_height() -> None:
    """Fitted at 128 rows on a depth that is linear in the row, it predicts each row's depth;
    asked at 64 rows (a model trained on larger renders, tested at the network size), the
    profile is resampled at the rows' centres, exactly for a linear one."""
    rows = torch.arange(128, dtype=torch.float32)
    items = [{"depth": (5.0 + 0.25 * rows).view(1, 128, 1).expand(1, 128, 6).clone()}] * 3
    prior = RowPrior().fit(items)  # type: ignore[arg-type]
    full = prior({"depth": torch.zeros(2, 1, 128, 6)})
    torch.testing.assert_close(full[0, 0, :, 0], 5.0 + 0.25 * rows)
    half = prior({"depth": torch.zeros(1, 1, 64, 4)})[0, 0, :, 0]
    centres = 2.0 * torch.arange(64, dtype=torch.float32) + 0.5  # row i of 64 covers 2i, 2i+1
    torch.testing.assert_close(half, 5.0 + 0.25 * centres)
