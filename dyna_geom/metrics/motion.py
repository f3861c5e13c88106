"""Figures of a predicted residual motion field against the true one (rung 1 of
``docs/studies/motion-field.md``): end-point error on moving pixels, leakage on static pixels.

:class:`MotionFieldEvaluator` accumulates the per-pixel values of many batches and reduces them
once (medians and percentiles over all pixels of the split, not means of per-image figures).
"""

from __future__ import annotations

import numpy as np
import torch

from dyna_geom._checks import check_bchw, check_same_batch, check_same_hw

__all__ = ["MotionFieldEvaluator", "motion_field_errors"]


def _check_mask(mask: object, name: str) -> None:
    if not isinstance(mask, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(mask).__name__}")
    if mask.dim() != 4 or mask.shape[1] != 1:
        raise ValueError(f"{name} must have shape (B, 1, H, W), got {tuple(mask.shape)}")


def motion_field_errors(
    motion_pred: torch.Tensor,
    motion_gt: torch.Tensor,
    moving: torch.Tensor,
    static: torch.Tensor,
    min_motion: float = 1e-3,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel errors of a motion field: relative end-point error on moving pixels and the
    field's magnitude on static pixels.

    Args:
        motion_pred: predicted residual motion field ``T_res``.
        motion_gt: the true one, same frame and units (the synthetic scenes' ``"motion"``).
        moving: bool mask of the moving pixels to score.
        static: bool mask of the static pixels to score.
        min_motion: moving pixels whose true ``|T_res|`` is below this (metres) are skipped
            (their relative error is undefined).

    Returns:
        ``(relative_epe, static_magnitude)``: 1-D tensors, ``|T_pred - T_gt| / |T_gt|`` over
        the scored moving pixels and ``|T_pred|`` over the static ones, both float64.

    Shape:
        - motion_pred, motion_gt: :math:`(B, 3, H, W)`; moving, static: :math:`(B, 1, H, W)`

    Example:
        >>> gt = torch.zeros(1, 3, 2, 2); gt[..., 0, 0] = torch.tensor([1.0, 0.0, 0.0])
        >>> pred = gt * 0.8
        >>> moving = gt.norm(dim=1, keepdim=True) > 0
        >>> rel, stat = motion_field_errors(pred, gt, moving, ~moving)
        >>> round(rel.item(), 3), stat.tolist()
        (0.2, [0.0, 0.0, 0.0])
    """
    check_bchw(motion_pred, "motion_pred", channels=3)
    check_bchw(motion_gt, "motion_gt", channels=3)
    _check_mask(moving, "moving")
    _check_mask(static, "static")
    pairs = [("motion_pred", motion_pred), ("motion_gt", motion_gt), ("moving", moving)]
    check_same_batch([*pairs, ("static", static)])
    check_same_hw([*pairs, ("static", static)])
    pred, gt = motion_pred.double(), motion_gt.double()
    gt_norm = gt.norm(dim=1, keepdim=True)
    scored = moving.bool() & (gt_norm > min_motion)
    rel = ((pred - gt).norm(dim=1, keepdim=True) / gt_norm.clamp(min=min_motion))[scored]
    return rel, pred.norm(dim=1, keepdim=True)[static.bool()]


class MotionFieldEvaluator:
    """Accumulates :func:`motion_field_errors` over a split and reduces them.

    Example:
        >>> ev = MotionFieldEvaluator()
        >>> gt = torch.zeros(1, 3, 4, 4); gt[..., :2, :2] = 1.0
        >>> moving = gt[:, :1] > 0
        >>> ev.update(gt * 1.1, gt, moving, ~moving)
        >>> m = ev.metrics()
        >>> round(m["moving_rel_epe_median"], 3), m["moving_within_30"], m["static_p95"]
        (0.1, 1.0, 0.0)
    """

    def __init__(self, min_motion: float = 1e-3, within: float = 0.3) -> None:
        self.min_motion = float(min_motion)
        self.within = float(within)
        self._rel: list[torch.Tensor] = []
        self._static: list[torch.Tensor] = []

    def update(
        self,
        motion_pred: torch.Tensor,
        motion_gt: torch.Tensor,
        moving: torch.Tensor,
        static: torch.Tensor,
    ) -> None:
        """Add one batch (arguments as :func:`motion_field_errors`)."""
        rel, stat = motion_field_errors(motion_pred, motion_gt, moving, static, self.min_motion)
        self._rel.append(rel.detach().cpu())
        self._static.append(stat.detach().cpu())

    def metrics(self) -> dict[str, float]:
        """``moving_rel_epe_median``, ``moving_within_30`` (share of moving pixels with a
        relative error <= ``within``), ``static_median``, ``static_p95`` (metres) and the pixel
        counts ``moving_pixels``, ``static_pixels``; NaN where a set is empty."""
        rel = torch.cat(self._rel).numpy() if self._rel else np.zeros(0)
        stat = torch.cat(self._static).numpy() if self._static else np.zeros(0)
        nan = float("nan")
        return {
            "moving_rel_epe_median": float(np.median(rel)) if rel.size else nan,
            "moving_within_30": float((rel <= self.within).mean()) if rel.size else nan,
            "static_median": float(np.median(stat)) if stat.size else nan,
            "static_p95": float(np.percentile(stat, 95)) if stat.size else nan,
            "moving_pixels": float(rel.size),
            "static_pixels": float(stat.size),
        }
