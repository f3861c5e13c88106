"""Supervised depth losses, for the sanity ladder's ceiling (the same network trained with the
true depth) and for users with dense ground truth."""

from __future__ import annotations

import torch
from torch import nn

from dyna_geom._checks import check_bchw, check_same_batch, check_same_hw

__all__ = ["silog_loss", "SILogLoss"]


def silog_loss(
    pred: torch.Tensor,
    gt: torch.Tensor,
    valid: torch.Tensor | None = None,
    variance_focus: float = 0.85,
) -> torch.Tensor:
    r"""Scale-invariant log loss of Eigen et al. (2014), in the form BTS and AdaBins train with.

    .. math::

        d_i = \log \hat D_i - \log D_i, \qquad
        L = \sqrt{\tfrac{1}{n}\textstyle\sum_i d_i^2 - \lambda (\tfrac{1}{n}\textstyle\sum_i d_i)^2}

    over the valid pixels of the whole batch. ``lambda = 1`` is fully scale-invariant (what a
    median-scaled evaluation rewards); ``0.85`` keeps a little of the absolute scale.

    Args:
        pred: ``(B, 1, H, W)`` positive predicted depth.
        gt: ``(B, 1, H, W)`` ground truth, ``0`` = no measurement.
        valid: optional ``(B, 1, H, W)`` bool mask (default ``gt > 0``).
        variance_focus: ``lambda`` in ``[0, 1]``.

    Returns:
        a scalar; ``0`` when no pixel is valid (no NaN).

    Example:
        >>> gt = torch.rand(2, 1, 4, 5) * 10 + 1
        >>> float(silog_loss(2.0 * gt, gt, variance_focus=1.0)) < 1e-3  # scale-invariant
        True
    """
    check_bchw(pred, "pred", 1)
    check_bchw(gt, "gt", 1)
    check_same_batch([("pred", pred), ("gt", gt)])
    check_same_hw([("pred", pred), ("gt", gt)])
    if not 0.0 <= variance_focus <= 1.0:
        raise ValueError(f"variance_focus must be in [0, 1], got {variance_focus}")
    mask = gt > 0 if valid is None else valid & (gt > 0)
    n = mask.sum()
    if int(n) == 0:
        return pred.sum() * 0.0
    d = torch.where(
        mask,
        torch.log(pred.clamp(min=1e-6)) - torch.log(gt.clamp(min=1e-6)),
        torch.zeros_like(pred),
    )
    mean = d.sum() / n
    var = (d.square().sum() / n - variance_focus * mean.square()).clamp(min=1e-12)
    return var.sqrt()


class SILogLoss(nn.Module):
    """Module form of :func:`silog_loss`."""

    def __init__(self, variance_focus: float = 0.85) -> None:
        super().__init__()
        self.variance_focus = variance_focus

    def forward(
        self, pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor | None = None
    ) -> torch.Tensor:
        return silog_loss(pred, gt, valid, self.variance_focus)

    def extra_repr(self) -> str:
        return f"variance_focus={self.variance_focus}"
