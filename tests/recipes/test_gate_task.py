"""The task's depth gate (``task.gate``) and the true-pose rung's start (``model.init_depth``):
the settings and their errors, what reaches the objective, the diagnostics, the schedule, and
that a start at the poses' scale lets the photometric term count most pixels from step 0."""

from __future__ import annotations

from typing import Any

import pytest
import torch
from helpers import load_recipe

from dyna_geom.engine.config import ConfigError, apply_overrides
from dyna_geom.losses import (
    below_ground_loss,
    ground_plane_bound,
    ground_plane_gate,
    infinity_gate,
    outlier_gate,
    road_gate,
    spread_gate,
)
from dyna_geom.selfsup.builders import build_dataset
from dyna_geom.selfsup.gate import INFINITE_DEPTH
from dyna_geom.selfsup.schedule import schedule_at
from dyna_geom.selfsup.task_config import GateConfig, TaskConfig

MONO = load_recipe("monodepth2")
DYNA = load_recipe("dyna_depthformer")
TRUEPOSE = ["task.pose_source=ground_truth"]


def _batch(cfg: Any, n: int = 2) -> dict[str, torch.Tensor]:
    ds = build_dataset(cfg.data, "train")
    items = [ds[i] for i in range(n)]
    keys = ("image", "K", "depth", "pose", "dynamic_mask")
    return {k: torch.stack([it[k] for it in items]) for k in keys}


def test_gate_settings_and_their_errors() -> None:
    assert TaskConfig().gate == GateConfig(kind="none")  # the paper: no gate
    assert MONO.cpu().task.gate.kind == "none" and DYNA.cpu().task.gate.kind == "none"
    for bad in ("outlier_k=0", "field_px=-1", "start_step=-5"):
        with pytest.raises(ValueError, match="task.gate"):
            apply_overrides(MONO.smoke(), [f"task.gate.{bad}"])
    with pytest.raises(ValueError, match="task.gate.kind=.field. needs the motion field"):
        apply_overrides(MONO.smoke(), ["task.gate.kind=field"])
    with pytest.raises(ConfigError, match="task.gate.kind"):
        apply_overrides(MONO.smoke(), ["task.gate.kind=learned"])
    with pytest.raises(ValueError, match="model.init_depth must lie strictly inside"):
        MONO.build_task(apply_overrides(MONO.smoke(), ["model.init_depth=500"]))


def test_the_schedule_starts_the_gate_at_its_step() -> None:
    cfg = TaskConfig(gate=GateConfig(kind="outliers", start_step=100))
    assert not schedule_at(99, cfg).gate_active and schedule_at(100, cfg).gate_active
    assert not schedule_at(10_000, TaskConfig()).gate_active


@pytest.mark.parametrize("kind", ["oracle", "outliers"])
def test_the_gate_reaches_the_objective_with_its_diagnostics(kind: str) -> None:
    torch.manual_seed(0)
    cfg = apply_overrides(MONO.smoke(), [*TRUEPOSE, "model.init_depth=8", f"task.gate.kind={kind}"])
    task = MONO.build_task(cfg)
    batch = _batch(cfg)
    out, extra = task.compute(batch)
    gate = extra["gate"]
    assert gate.shape == batch["dynamic_mask"].shape and not gate.requires_grad
    assert float(out.terms["gated"]) == pytest.approx(float((1 - gate).mean()))
    if kind == "oracle":
        assert torch.equal(gate == 0, batch["dynamic_mask"] > 0.5)
        assert float(out.terms["gate_recall"]) == 1.0 == float(out.terms["gate_precision"])
    else:  # the outlier gate of the finest depth's reprojection errors, as the objective has them
        assert 0 < float(out.terms["gated"]) < 0.5
        images_src = [batch["image"][:, 1], batch["image"][:, 2]]
        poses = [batch["pose"][:, 0], batch["pose"][:, 1]]
        error, counted = task.objective.reprojection_map(
            batch["image"][:, 0],
            images_src,
            extra["depth"].detach(),
            poses,
            batch["K"],
            [None, None],
        )
        torch.testing.assert_close(gate, outlier_gate(error, counted, cfg.task.gate.outlier_k))
    free, _ = MONO.build_task(apply_overrides(MONO.smoke(), TRUEPOSE)).compute(batch)
    assert "gated" not in free.terms
    picture = task.make_picture({k: v[:1] for k, v in batch.items()})
    assert picture.ndim == 3  # the gate panel joins the row


def test_the_oracle_needs_the_true_mask() -> None:
    cfg = apply_overrides(MONO.smoke(), [*TRUEPOSE, "task.gate.kind=oracle"])
    batch = _batch(cfg)
    del batch["dynamic_mask"]
    with pytest.raises(ValueError, match=r"task.gate.kind='oracle' needs batch\['dynamic_mask'\]"):
        MONO.build_task(cfg).compute(batch)


def test_the_field_gate_holds_back_what_the_field_moves() -> None:
    torch.manual_seed(0)
    cfg = apply_overrides(
        DYNA.smoke(), [*TRUEPOSE, "task.gate.kind=field", "task.gate.field_px=1e-6"]
    )
    task = DYNA.build_task(cfg)
    out, extra = task.compute(_batch(cfg))
    assert float(out.terms["gated"]) == 0  # the untrained field is zero: it takes nothing
    with torch.no_grad():  # a field that moves everything sideways
        task.motion_net.motion_head.out[1].bias.copy_(torch.tensor([50.0, 0.0, 0.0]))
    out, extra = task.compute(_batch(cfg))
    assert extra["motions"][0] is not None and float(out.terms["gated"]) > 0.9


def test_init_depth_starts_the_decoder_there() -> None:
    for recipe in (MONO, DYNA):
        cfg = apply_overrides(recipe.smoke(), ["model.init_depth=8"])
        task = recipe.build_task(cfg).eval()
        batch = _batch(cfg, 1)
        with torch.no_grad():
            depth = task(batch["image"][:, 0], [batch["image"][:, 1]], batch["K"], [-1])
        assert 5.0 < float(depth.median()) < 12.0


def test_a_start_at_the_true_poses_scale_counts_most_pixels_from_step_0() -> None:
    """The true-pose rung: Monodepth2's untrained depth (0.2 m) makes the true poses' warps so far
    off that the auto-mask and validity keep few pixels; a start at 8 m keeps most."""
    counted = {}
    for start in ([], ["model.init_depth=8"]):
        torch.manual_seed(0)
        cfg = apply_overrides(MONO.cpu(), [*TRUEPOSE, *start, "data.train_length=4"])
        out, _ = MONO.build_task(cfg).compute(_batch(cfg, 4))
        counted[bool(start)] = float(out.terms["counted"])
    assert counted[False] < 0.25 and counted[True] > 0.5, counted


def test_the_combined_gate_is_the_product_of_its_routes() -> None:
    gates = {}
    for kind in ("outliers", "order", "outliers+order"):
        torch.manual_seed(0)
        cfg = apply_overrides(
            MONO.smoke(), [*TRUEPOSE, "model.init_depth=8", f"task.gate.kind={kind}"]
        )
        _, extra = MONO.build_task(cfg).compute(_batch(cfg))
        gates[kind] = extra["gate"]
    torch.testing.assert_close(gates["outliers+order"], gates["outliers"] * gates["order"])
    with pytest.raises(ValueError, match="task.gate.order_margin"):
        apply_overrides(MONO.smoke(), ["task.gate.order_margin=1.5"])


@pytest.mark.parametrize("kind", ["ground", "infinity"])
def test_the_depth_only_and_infinity_routes_reach_the_objective(kind: str) -> None:
    torch.manual_seed(0)
    cfg = apply_overrides(MONO.smoke(), [*TRUEPOSE, "model.init_depth=8", f"task.gate.kind={kind}"])
    task = MONO.build_task(cfg)
    batch = _batch(cfg)
    out, extra = task.compute(batch)
    depth = extra["depth"].detach()
    if kind == "ground":
        expected = ground_plane_gate(depth, batch["K"], cfg.task.gate.ground_margin)
    else:
        images_src = [batch["image"][:, 1], batch["image"][:, 2]]
        poses = [batch["pose"][:, 0], batch["pose"][:, 1]]
        args = (batch["image"][:, 0], images_src)
        error, counted = task.objective.reprojection_map(
            *args, depth, poses, batch["K"], [None] * 2
        )
        far = torch.full_like(depth, INFINITE_DEPTH)
        at_inf, _ = task.objective.reprojection_map(*args, far, poses, batch["K"], [None] * 2)
        expected = infinity_gate(error, at_inf, counted)
    torch.testing.assert_close(extra["gate"], expected)
    assert "gate_recall" in out.terms


def test_the_spread_grows_the_routes_gate_through_uniform_colour() -> None:
    """``task.gate.spread_steps`` grows whichever route's gate by
    :func:`~dyna_geom.losses.spread_gate` of the target frame; 0 leaves it as it is."""
    gates = {}
    for spread in (0, 6):
        torch.manual_seed(0)
        cfg = apply_overrides(
            MONO.smoke(),
            [*TRUEPOSE, "model.init_depth=8", "task.gate.kind=ground",
             "task.gate.ground_margin=0.0", f"task.gate.spread_steps={spread}"],
        )  # fmt: skip
        batch = _batch(cfg)
        _, extra = MONO.build_task(cfg).compute(batch)
        gates[spread] = extra["gate"]
    expected = spread_gate(gates[0], batch["image"][:, 0], 6, cfg.task.gate.spread_threshold)
    torch.testing.assert_close(gates[6], expected)
    assert (gates[6] < 0.5).sum() > (gates[0] < 0.5).sum() > 0
    with pytest.raises(ValueError, match="task.gate.spread_steps must be >= 0"):
        apply_overrides(MONO.smoke(), ["task.gate.spread_steps=-1"])


def test_the_road_route_reaches_the_objective() -> None:
    """``kind=road`` is :func:`~dyna_geom.losses.road_gate` of the rigid warps at the ground's
    depth and at infinity; ``ground+road`` multiplies it by the ground-plane gate."""
    gates = {}
    for kind in ("road", "ground+road", "ground"):
        torch.manual_seed(0)
        cfg = apply_overrides(
            MONO.smoke(), [*TRUEPOSE, "model.init_depth=8", f"task.gate.kind={kind}",
                           "task.gate.road_margin=0.0"]
        )  # fmt: skip
        task = MONO.build_task(cfg)
        batch = _batch(cfg)
        _, extra = task.compute(batch)
        gates[kind] = extra["gate"]
    depth = extra["depth"].detach()
    images_src = [batch["image"][:, 1], batch["image"][:, 2]]
    poses = [batch["pose"][:, 0], batch["pose"][:, 1]]
    args = (batch["image"][:, 0], images_src)
    bound, below = ground_plane_bound(depth, batch["K"])
    rigid = [None] * 2
    e_road, _ = task.objective.reprojection_map(
        *args, bound.expand_as(depth), poses, batch["K"], rigid
    )
    far = torch.full_like(depth, INFINITE_DEPTH)
    e_inf, _ = task.objective.reprojection_map(*args, far, poses, batch["K"], rigid)
    torch.testing.assert_close(gates["road"], road_gate(e_road, e_inf, below, 0.0))
    torch.testing.assert_close(gates["ground+road"], gates["road"] * gates["ground"])


def test_the_mode_height_reaches_the_gate_and_the_below_ground_term() -> None:
    """``task.gate.ground_height=mode`` and ``loss.below_ground_height=mode`` give the ground
    gate and the below-ground term their ``height="mode"`` forms; a bad choice is refused."""
    torch.manual_seed(0)
    cfg = apply_overrides(
        MONO.smoke(),
        [*TRUEPOSE, "model.init_depth=8", "task.gate.kind=ground", "task.gate.ground_height=mode",
         "loss.below_ground=0.5", "loss.below_ground_height=mode"],
    )  # fmt: skip
    task = MONO.build_task(cfg)
    batch = _batch(cfg)
    out, extra = task.compute(batch)
    depth = extra["depth"].detach()
    margin = cfg.task.gate.ground_margin
    torch.testing.assert_close(
        extra["gate"], ground_plane_gate(depth, batch["K"], margin, height="mode")
    )
    torch.testing.assert_close(
        out.terms["below_ground"], below_ground_loss(1.0 / depth, batch["K"], height="mode")
    )
    for bad in ("loss.below_ground_height=median", "task.gate.ground_height=rows"):
        with pytest.raises(ConfigError, match="mode"):
            apply_overrides(MONO.smoke(), [bad])
