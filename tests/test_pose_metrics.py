"""pose_errors and PoseEvaluator: rotation, direction and speed-consistency figures."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dyna_geom.geometry import pose_from_axis_angle
from dyna_geom.metrics import PoseEvaluator, pose_errors


def _poses(axis_angle, translation):
    return pose_from_axis_angle(
        torch.tensor(axis_angle, dtype=torch.float64),
        torch.tensor(translation, dtype=torch.float64),
    )


@settings(max_examples=40, deadline=None)
@given(
    angle=st.floats(0.0, 3.0),
    axis=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(
        lambda a: sum(x * x for x in a) > 1e-2
    ),
    t=st.tuples(st.floats(-2, 2), st.floats(-2, 2), st.floats(0.1, 2)),
)
def test_rotation_error_is_the_relative_angle(angle, axis, t):
    n = math.sqrt(sum(x * x for x in axis))
    aa = [a / n * angle for a in axis]
    gt = _poses([aa], [t])
    ident = _poses([[0.0, 0.0, 0.0]], [t])
    e = pose_errors(ident, gt)
    assert e["rot_deg"].item() == pytest.approx(math.degrees(angle), abs=1e-5)
    assert e["rot_gt_deg"].item() == pytest.approx(math.degrees(angle), abs=1e-5)
    assert e["dir_deg"].item() == pytest.approx(0.0, abs=1e-5)
    self = pose_errors(gt, gt)
    assert self["rot_deg"].item() == pytest.approx(0.0, abs=1e-5)


def test_direction_error_and_norms():
    gt = _poses([[0.0, 0.0, 0.0]] * 2, [[0.0, 0.0, 1.0], [0.0, 0.0, 2.0]])
    pred = _poses([[0.0, 0.0, 0.0]] * 2, [[1.0, 0.0, 1.0], [0.0, 0.0, -4.0]])
    e = pose_errors(pred, gt)
    torch.testing.assert_close(e["dir_deg"], torch.tensor([45.0, 180.0], dtype=torch.float64))
    torch.testing.assert_close(e["t_pred"], torch.tensor([math.sqrt(2), 4.0], dtype=torch.float64))
    torch.testing.assert_close(e["t_gt"], torch.tensor([1.0, 2.0], dtype=torch.float64))


def test_speed_consistency_separates_learned_from_constant():
    torch.manual_seed(0)
    speeds = 0.3 + 1.2 * torch.rand(64, dtype=torch.float64)
    zero = torch.zeros(64, 3, dtype=torch.float64)
    t = torch.stack([torch.zeros_like(speeds), torch.zeros_like(speeds), speeds], 1)
    gt = pose_from_axis_angle(zero, t)
    learned, constant = PoseEvaluator(), PoseEvaluator()
    learned.update(pose_from_axis_angle(zero, 0.05 * t), gt)  # right up to a global scale
    constant.update(pose_from_axis_angle(zero, t * 0 + torch.tensor([0.0, 0.0, 0.3])), gt)
    a, b = learned.summary(), constant.summary()
    assert a["speed_corr"] == pytest.approx(1.0) and a["speed_ratio_spread"] < 1e-9
    assert a["scale_median"] == pytest.approx(20.0)
    assert b["speed_corr"] == 0.0
    assert b["speed_ratio_spread"] == pytest.approx(b["gt_speed_spread"])
    assert a["num_pairs"] == b["num_pairs"] == 64


def test_errors():
    with pytest.raises(ValueError, match="pred must have shape"):
        pose_errors(torch.eye(3)[None], torch.eye(4)[None])
    with pytest.raises(ValueError, match="same shape"):
        pose_errors(torch.eye(4)[None].repeat(2, 1, 1), torch.eye(4)[None])
    with pytest.raises(ValueError, match="gt"):
        pose_errors(torch.eye(4)[None], torch.full((1, 4, 4), float("nan")))
    with pytest.raises(ValueError, match="no pairs"):
        PoseEvaluator().summary()
