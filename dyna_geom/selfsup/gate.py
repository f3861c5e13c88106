"""The depth gate of a training step: which pixels may teach the depth (``cfg.task.gate``).

:func:`depth_gate` turns the task's :class:`~dyna_geom.selfsup.task_config.GateConfig` into the
``depth_gate`` argument of :func:`~dyna_geom.objective.self_supervised_objective`, from the
layers of :mod:`dyna_geom.losses.gates`, from the batch's ``"beyond_road"`` (the pixels the
two-view flow places beyond the road, :func:`~dyna_geom.epipolar.beyond_road`) or, for the
``"oracle"`` diagnostic, from the batch's true ``"dynamic_mask"``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch

from dyna_geom.losses import (
    field_gate,
    ground_plane_bound,
    ground_plane_gate,
    infinity_gate,
    order_gate,
    outlier_gate,
    road_gate,
    spread_gate,
)
from dyna_geom.objective import SelfSupervisedObjective
from dyna_geom.selfsup.task_config import GateConfig

__all__ = ["depth_gate", "gate_agreement", "INFINITE_DEPTH"]

#: The depth (m) of the infinity gate's warp: far beyond any scene, so only the rotation moves
#: the pixels (1 m of translation shifts a pixel by f / 1e6 pixels).
INFINITE_DEPTH = 1e6


def depth_gate(
    cfg: GateConfig,
    objective: SelfSupervisedObjective,
    batch: Mapping[str, Any],
    image_tgt: torch.Tensor,
    images_src: Sequence[torch.Tensor],
    depth: torch.Tensor,
    src_T_tgt: Sequence[torch.Tensor],
    K: torch.Tensor,
    motions: Sequence[torch.Tensor | None],
) -> torch.Tensor | None:
    """The ``(B, 1, H, W)`` gate of ``cfg.kind`` (1: the pixel teaches the depth), detached.

    Args:
        cfg: the gate's settings.
        objective: the step's objective (its auto-mask, validity and ``alpha`` define the
            reprojection errors the outlier gate reads).
        batch: the training batch (the oracle reads ``"dynamic_mask"``, ``"beyond_road"`` its
            key of that name).
        image_tgt, images_src, depth, src_T_tgt, K, motions: the finest scale's inputs of the
            objective (``depth`` at full resolution).

    Returns:
        The gate (grown by :func:`~dyna_geom.losses.spread_gate` where ``cfg.spread_steps``),
        or ``None`` for ``kind="none"``.
    """
    if cfg.kind == "none":
        return None
    gate = _route(cfg, objective, batch, image_tgt, images_src, depth, src_T_tgt, K, motions)
    if cfg.spread_steps:
        gate = spread_gate(gate, image_tgt, cfg.spread_steps, cfg.spread_threshold)
    return gate


def _route(
    cfg: GateConfig,
    objective: SelfSupervisedObjective,
    batch: Mapping[str, Any],
    image_tgt: torch.Tensor,
    images_src: Sequence[torch.Tensor],
    depth: torch.Tensor,
    src_T_tgt: Sequence[torch.Tensor],
    K: torch.Tensor,
    motions: Sequence[torch.Tensor | None],
) -> torch.Tensor:
    """The gate of ``cfg.kind`` (not ``"none"``) before any spreading."""
    if cfg.kind == "oracle":
        if "dynamic_mask" not in batch:
            raise ValueError("task.gate.kind='oracle' needs batch['dynamic_mask']")
        return (batch["dynamic_mask"] <= 0.5).to(depth.dtype)
    if cfg.kind == "beyond_road":
        if "beyond_road" not in batch:
            raise ValueError(
                "task.gate.kind='beyond_road' needs batch['beyond_road']: set data.pose_height "
                "and data.pose_width"
            )
        return (~batch["beyond_road"]).to(depth.dtype)
    if cfg.kind == "field":
        return field_gate(depth, src_T_tgt, K, motions, cfg.field_px)
    if cfg.kind == "ground":
        return ground_plane_gate(depth, K, cfg.ground_margin, height=cfg.ground_height)
    if cfg.kind in ("road", "ground+road"):
        gate = _road(cfg, objective, image_tgt, images_src, depth, src_T_tgt, K)
        if cfg.kind == "ground+road":
            gate = gate * ground_plane_gate(depth, K, cfg.ground_margin, height=cfg.ground_height)
        return gate
    if cfg.kind == "order":
        return order_gate(1.0 / depth.detach(), cfg.order_margin, cfg.order_rows)
    error, counted = _errors(objective, image_tgt, images_src, depth, src_T_tgt, K, motions)
    if cfg.kind == "infinity":
        far = torch.full_like(depth.detach(), INFINITE_DEPTH)
        at_infinity = _rigid_errors(objective, image_tgt, images_src, far, src_T_tgt, K)
        return infinity_gate(error, at_infinity, counted)
    gate = outlier_gate(error, counted, cfg.outlier_k)
    if cfg.kind == "outliers+order":
        gate = gate * order_gate(1.0 / depth.detach(), cfg.order_margin, cfg.order_rows)
    return gate


def _road(
    cfg: GateConfig,
    objective: SelfSupervisedObjective,
    image_tgt: torch.Tensor,
    images_src: Sequence[torch.Tensor],
    depth: torch.Tensor,
    src_T_tgt: Sequence[torch.Tensor],
    K: torch.Tensor,
) -> torch.Tensor:
    """:func:`~dyna_geom.losses.road_gate` of the road at the depth's own camera height."""
    bound, below = ground_plane_bound(depth, K, height=cfg.ground_height)
    road, far = bound.expand_as(depth), torch.full_like(depth.detach(), INFINITE_DEPTH)
    error_road = _rigid_errors(objective, image_tgt, images_src, road, src_T_tgt, K)
    at_infinity = _rigid_errors(objective, image_tgt, images_src, far, src_T_tgt, K)
    return road_gate(error_road, at_infinity, below, cfg.road_margin)


def _rigid_errors(
    objective: SelfSupervisedObjective,
    image_tgt: torch.Tensor,
    images_src: Sequence[torch.Tensor],
    depth: torch.Tensor,
    src_T_tgt: Sequence[torch.Tensor],
    K: torch.Tensor,
) -> torch.Tensor:
    """The per-pixel minimum reprojection error of a rigid warp (no motion field) at ``depth``."""
    rigid: list[torch.Tensor | None] = [None] * len(src_T_tgt)
    return _errors(objective, image_tgt, images_src, depth, src_T_tgt, K, rigid)[0]


def _errors(
    objective: SelfSupervisedObjective,
    image_tgt: torch.Tensor,
    images_src: Sequence[torch.Tensor],
    depth: torch.Tensor,
    src_T_tgt: Sequence[torch.Tensor],
    K: torch.Tensor,
    motions: Sequence[torch.Tensor | None],
) -> tuple[torch.Tensor, torch.Tensor]:
    """``objective.reprojection_map`` of detached inputs, without a graph."""
    with torch.no_grad():
        return objective.reprojection_map(
            image_tgt,
            images_src,
            depth.detach(),
            [T.detach() for T in src_T_tgt],
            K,
            [None if m is None else m.detach() for m in motions],
        )


def gate_agreement(gate: torch.Tensor, dynamic_mask: torch.Tensor) -> dict[str, torch.Tensor]:
    """How a gate matches the true moving objects (a diagnostic; training never reads it).

    Args:
        gate: ``(B, 1, H, W)`` gate (gated: ``< 0.5``).
        dynamic_mask: ``(B, 1, H, W)`` true moving-object mask (moving: ``> 0.5``).

    Returns:
        ``gate_recall`` (the share of moving pixels gated) and ``gate_precision`` (the share
        of gated pixels that move), 0-d tensors (0 where there is nothing to share).

    Example:
        >>> gate = torch.tensor([[[[0.0, 0.0, 1.0, 1.0]]]])
        >>> moving = torch.tensor([[[[1.0, 0.0, 1.0, 0.0]]]])
        >>> {k: float(v) for k, v in gate_agreement(gate, moving).items()}
        {'gate_recall': 0.5, 'gate_precision': 0.5}
    """
    gated, moving = gate.detach() < 0.5, dynamic_mask > 0.5
    both = (gated & moving).sum().float()
    return {
        "gate_recall": both / moving.sum().clamp(min=1),
        "gate_precision": both / gated.sum().clamp(min=1),
    }
