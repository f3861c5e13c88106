"""The task under bf16 autocast: the networks run in bfloat16, the geometry downstream of them
(depth, poses, warps, reprojections, the objective) in float32."""

from __future__ import annotations

from typing import Any

import pytest
import torch
from helpers import load_recipe

import dyna_geom.nn.motion
import dyna_geom.nn.temporal
import dyna_geom.objective
import dyna_geom.selfsup.pose
from dyna_geom.engine.config import apply_overrides
from dyna_geom.engine.precision import autocast_context
from dyna_geom.selfsup.builders import build_dataset

DYNA = load_recipe("dyna_depthformer")


def _spy(monkeypatch: pytest.MonkeyPatch, module: Any, name: str, seen: list[tuple]) -> None:
    """Record ``(where, dtype of every tensor argument, dtype of the first output)``."""
    real = getattr(module, name)

    def spy(*args: Any, **kwargs: Any) -> Any:
        out = real(*args, **kwargs)
        tensors = [a for a in (*args, *kwargs.values()) if isinstance(a, torch.Tensor)]
        seen.append((f"{module.__name__}.{name}", {t.dtype for t in tensors}, out[0].dtype))
        return out

    monkeypatch.setattr(module, name, spy)


def test_geometry_runs_in_float32_under_bf16(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every warp and reprojection of a full training step (motion field and pose alignment
    on) receives float32 depth, poses and motion and returns float32, and the objective's
    terms are float32, while the depth network's convolutions ran in bfloat16."""
    torch.manual_seed(0)
    cfg = apply_overrides(
        DYNA.smoke(), ["task.alignment.train=true", "task.schedule.motion_start_step=0"]
    )
    task = DYNA.build_task(cfg).train()
    assert task.schedule.motion_active
    ds = build_dataset(cfg.data, "train")
    batch = {k: torch.stack([ds[i][k] for i in range(2)]) for k in ("image", "K")}
    seen: list[tuple] = []
    for module, name in (
        (dyna_geom.objective, "warp"),
        (dyna_geom.nn.motion, "warp"),
        (dyna_geom.selfsup.pose, "reproject"),
        (dyna_geom.nn.temporal, "reproject"),
    ):
        _spy(monkeypatch, module, name, seen)
    conv_dtypes: set[torch.dtype] = set()
    hook = task.depth_net.register_forward_hook(
        lambda m, i, o: conv_dtypes.update(d.dtype for d in o["disp"].values())
    )
    with autocast_context("bf16", "cpu"):
        out, extra = task.compute(batch)
    hook.remove()
    assert conv_dtypes == {torch.bfloat16}  # the network itself is in bfloat16
    where = {w for w, _, _ in seen}
    assert where == {
        "dyna_geom.objective.warp",
        "dyna_geom.nn.motion.warp",
        "dyna_geom.selfsup.pose.reproject",
        "dyna_geom.nn.temporal.reproject",
    }
    for w, dtypes, result in seen:
        assert dtypes == {torch.float32} and result == torch.float32, (w, dtypes, result)
    assert extra["depth"].dtype == torch.float32
    assert all(T.dtype == torch.float32 for T in extra["network_src_T_tgt"])
    assert out.loss.dtype == torch.float32
    assert torch.isfinite(out.loss)
