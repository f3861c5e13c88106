"""Ego-motion evaluation for frame pairs: did the pose network learn the rotation and the speed?

A self-supervised pose network predicts ``src_T_tgt`` only up to one global scale (the scale
of the depth). For two-frame snippets the field's ATE with per-snippet scale alignment
(monodepth2, SfMLearner) reduces to the direction of the translation, which says nothing
about whether the network tells a slow pair from a fast one: a network that outputs the same
forward translation for every pair scores well on it. So besides the rotation error and the
translation-direction error, :class:`PoseEvaluator` reports the **speed consistency** over
the whole set: the Pearson correlation of ``|t_pred|`` with ``|t_gt|`` and the spread of
their ratio (std / median of ``|t_gt| / |t_pred|``). A network that learned the ego-motion
up to one global scale has correlation 1 and spread 0; a constant translation has
correlation ~0 and the spread of the true speeds themselves.
"""

from __future__ import annotations

import math
from typing import Any

import torch

from dyna_geom._checks import check_finite, check_tensor

__all__ = ["pose_errors", "PoseEvaluator"]


def _check_poses(T: torch.Tensor, name: str) -> None:
    check_tensor(T, name)
    check_finite(T, name)
    if T.ndim != 3 or T.shape[-2:] not in {(4, 4), (3, 4)}:
        raise ValueError(f"{name} must have shape (B, 4, 4) or (B, 3, 4), got {tuple(T.shape)}")


def _angle_deg(R: torch.Tensor) -> torch.Tensor:
    cos = ((R.diagonal(dim1=1, dim2=2).sum(-1) - 1.0) / 2.0).clamp(-1.0, 1.0)
    return torch.rad2deg(torch.acos(cos))


def pose_errors(pred: torch.Tensor, gt: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per-pair errors of predicted against true rigid transforms.

    Args:
        pred: predicted ``src_T_tgt``, ``(B, 4, 4)`` or ``(B, 3, 4)``.
        gt: true ``src_T_tgt``, same shape.

    Returns:
        ``(B,)`` tensors: ``rot_deg`` (angle of ``R_pred^T R_gt``), ``rot_gt_deg`` (the true
        rotation's angle: what a zero-rotation prediction would score), ``dir_deg`` (angle between
        the translations; 0 where either is zero), ``t_pred`` and ``t_gt`` (translation norms).

    Example:
        >>> T = torch.eye(4).repeat(2, 1, 1); T[:, 2, 3] = torch.tensor([1.0, 2.0])
        >>> e = pose_errors(T, T)
        >>> e["rot_deg"].tolist(), e["dir_deg"].tolist(), e["t_gt"].tolist()
        ([0.0, 0.0], [0.0, 0.0], [1.0, 2.0])
    """
    _check_poses(pred, "pred")
    _check_poses(gt, "gt")
    if pred.shape != gt.shape:
        raise ValueError(
            f"pred and gt must have the same shape, got {tuple(pred.shape)} and {tuple(gt.shape)}"
        )
    pred, gt = pred.double(), gt.double()
    rel = pred[:, :3, :3].transpose(1, 2) @ gt[:, :3, :3]
    tp, tg = pred[:, :3, 3], gt[:, :3, 3]
    np_, ng = tp.norm(dim=1), tg.norm(dim=1)
    both = (np_ > 0) & (ng > 0)
    cos_t = torch.where(
        both, (tp * tg).sum(1) / (np_ * ng).clamp(min=1e-300), torch.ones_like(np_)
    ).clamp(-1.0, 1.0)
    return {
        "rot_deg": _angle_deg(rel),
        "rot_gt_deg": _angle_deg(gt[:, :3, :3]),
        "dir_deg": torch.rad2deg(torch.acos(cos_t)),
        "t_pred": np_,
        "t_gt": ng,
    }


class PoseEvaluator:
    """Accumulates :func:`pose_errors` over a dataset; :meth:`summary` gives the figures.

    Example:
        >>> ev = PoseEvaluator()
        >>> gt = torch.eye(4).repeat(4, 1, 1); gt[:, 2, 3] = torch.tensor([0.5, 1.0, 1.5, 2.0])
        >>> pred = gt.clone(); pred[:, :3, 3] *= 0.1  # right up to one global scale
        >>> ev.update(pred, gt)
        >>> s = ev.summary()
        >>> round(s["speed_corr"], 6), round(s["speed_ratio_spread"], 6), s["num_pairs"]
        (1.0, 0.0, 4)
    """

    def __init__(self) -> None:
        self._parts: dict[str, list[torch.Tensor]] = {
            k: [] for k in ("rot_deg", "rot_gt_deg", "dir_deg", "t_pred", "t_gt")
        }

    def update(self, pred: torch.Tensor, gt: torch.Tensor) -> None:
        """Add a batch of pairs (see :func:`pose_errors`)."""
        for k, v in pose_errors(pred.detach().cpu(), gt.detach().cpu()).items():
            self._parts[k].append(v)

    def summary(self) -> dict[str, Any]:
        """The figures: ``rot_deg_median`` (beside ``gt_rot_deg_median``, the true rotations'
        median angle), ``dir_deg_median``, ``speed_corr``, ``speed_ratio_spread`` (beside
        ``gt_speed_spread``, the spread of the true speeds), ``scale_median`` (median of
        ``|t_gt| / |t_pred|``) and ``num_pairs``."""
        if not self._parts["rot_deg"]:
            raise ValueError("PoseEvaluator.summary: no pairs were added (call update first)")
        e = {k: torch.cat(v) for k, v in self._parts.items()}
        ok = e["t_pred"] > 0
        ratio = e["t_gt"][ok] / e["t_pred"][ok]
        tp, tg = e["t_pred"], e["t_gt"]
        if tp.numel() > 1 and float(tp.std()) > 0 and float(tg.std()) > 0:
            corr = float(torch.corrcoef(torch.stack([tp, tg]))[0, 1])
        else:  # a constant prediction (or a constant truth): no linear relation to measure
            corr = 0.0
        spread = float(ratio.std() / ratio.median()) if ratio.numel() > 1 else math.nan
        gt_spread = float(tg.std() / tg.median()) if tg.numel() > 1 else math.nan
        return {
            "num_pairs": int(tp.numel()),
            "rot_deg_median": float(e["rot_deg"].median()),
            "gt_rot_deg_median": float(e["rot_gt_deg"].median()),
            "dir_deg_median": float(e["dir_deg"].median()),
            "speed_corr": corr,
            "speed_ratio_spread": spread,
            "gt_speed_spread": gt_spread,
            "scale_median": float(ratio.median()) if ratio.numel() else math.nan,
        }
