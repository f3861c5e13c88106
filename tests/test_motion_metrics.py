"""motion_field_errors and MotionFieldEvaluator: the motion rung's figures."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dyna_geom.metrics.motion import MotionFieldEvaluator, motion_field_errors


def _scene(b=2, h=6, w=8):
    torch.manual_seed(0)
    gt = torch.zeros(b, 3, h, w)
    gt[:, :, :3, :4] = torch.tensor([0.5, 0.0, -1.0]).view(1, 3, 1, 1)
    moving = gt.norm(dim=1, keepdim=True) > 0
    return gt, moving


@settings(max_examples=30, deadline=None)
@given(factor=st.floats(0.0, 3.0))
def test_relative_error_of_a_scaled_field(factor):
    gt, moving = _scene()
    rel, stat = motion_field_errors(gt * factor, gt, moving, ~moving)
    assert rel.numel() == int(moving.sum())
    torch.testing.assert_close(rel, torch.full_like(rel, abs(factor - 1.0)))
    assert stat.abs().max().item() == 0.0


def test_static_leakage_and_the_reduction():
    gt, moving = _scene()
    pred = gt.clone()
    leak = torch.zeros_like(gt)
    leak[:, 0] = torch.linspace(0, 1, gt.shape[-1])  # |T| = column / (W - 1) on every row
    pred = torch.where(moving, pred, leak)
    ev = MotionFieldEvaluator()
    ev.update(pred, gt, moving, ~moving)
    m = ev.metrics()
    ref = leak[:, 0][~moving[:, 0]].double().numpy()
    assert m["static_median"] == pytest.approx(float(np.median(ref)))
    assert m["static_p95"] == pytest.approx(float(np.percentile(ref, 95)))
    assert m["moving_rel_epe_median"] == 0.0 and m["moving_within_30"] == 1.0
    assert m["moving_pixels"] == int(moving.sum()) and m["static_pixels"] == int((~moving).sum())


def test_within_counts_the_share_under_the_threshold():
    gt, moving = _scene(b=1)
    pred = gt.clone()
    pred[..., :1, :4] *= 1.5  # 4 of the 12 moving pixels 50 % off
    ev = MotionFieldEvaluator(within=0.3)
    ev.update(pred, gt, moving, ~moving)
    m = ev.metrics()
    assert m["moving_within_30"] == pytest.approx(8 / 12)
    assert m["moving_rel_epe_median"] == 0.0


def test_tiny_true_motion_is_skipped_and_empty_sets_give_nan():
    gt = torch.full((1, 3, 2, 2), 1e-5)
    moving = torch.ones(1, 1, 2, 2, dtype=torch.bool)
    rel, _ = motion_field_errors(gt, gt, moving, ~moving)
    assert rel.numel() == 0
    m = MotionFieldEvaluator().metrics()
    assert all(math.isnan(m[k]) for k in ("moving_rel_epe_median", "static_p95"))


def test_bad_input_names_the_argument():
    gt, moving = _scene()
    with pytest.raises(ValueError, match="motion_pred"):
        motion_field_errors(gt[:, :2], gt, moving, ~moving)
    with pytest.raises(ValueError, match="static"):
        motion_field_errors(gt, gt, moving, (~moving)[:1])
