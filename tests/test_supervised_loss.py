"""silog_loss: zero for a perfect prediction, scale-invariant at lambda=1, safe when empty."""

from __future__ import annotations

import pytest
import torch

from dyna_geom.losses import SILogLoss, silog_loss


def test_zero_for_perfect_and_scale_invariant() -> None:
    gt = torch.rand(3, 1, 6, 7, dtype=torch.float64) * 50 + 1
    assert float(silog_loss(gt, gt)) < 1e-5
    assert float(silog_loss(3.0 * gt, gt, variance_focus=1.0)) < 1e-5
    assert float(silog_loss(3.0 * gt, gt, variance_focus=0.85)) > 0.1  # keeps some scale


def test_ignores_missing_ground_truth_and_empty_is_zero() -> None:
    gt = torch.rand(1, 1, 4, 4) * 10 + 1
    pred = gt.clone()
    gt_holes = gt.clone()
    gt_holes[..., :2, :] = 0
    pred[..., :2, :] = 1000.0  # wrong only where there is no ground truth
    assert float(silog_loss(pred, gt_holes)) < 1e-3
    empty = silog_loss(pred.requires_grad_(True), torch.zeros_like(gt))
    empty.backward()
    assert (
        float(empty.detach()) == 0.0
        and pred.grad is not None
        and bool(torch.isfinite(pred.grad).all())
    )


def test_gradcheck_and_module() -> None:
    gt = torch.rand(1, 1, 3, 4, dtype=torch.float64) * 10 + 1
    pred = (gt * (1 + 0.1 * torch.rand_like(gt))).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: silog_loss(p, gt), (pred,))
    assert float(SILogLoss(1.0)(pred, gt)) == pytest.approx(
        float(silog_loss(pred, gt, variance_focus=1.0))
    )


def test_errors() -> None:
    with pytest.raises(ValueError, match="variance_focus"):
        silog_loss(torch.ones(1, 1, 2, 2), torch.ones(1, 1, 2, 2), variance_focus=2.0)
    with pytest.raises(ValueError, match="spatial sizes differ"):
        silog_loss(torch.ones(1, 1, 2, 2), torch.ones(1, 1, 2, 3))
