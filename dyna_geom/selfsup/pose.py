"""The depth task's pose path: photometric alignment of the pose network's poses, the scale
gauge and the distillation loss that teaches the pose network the
refined pose (docs/alignment.md, "In training").

:func:`training_poses` is what one training step does with the network's poses; the other
functions are its parts, usable on their own.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch

from dyna_geom.alignment import align_pose
from dyna_geom.selfsup.task_config import AlignmentConfig
from dyna_geom.warping import reproject

__all__ = [
    "align_sources",
    "keep_scale",
    "pose_distillation",
    "pose_regression",
    "training_poses",
    "two_view_poses",
]


def align_sources(
    image_tgt: torch.Tensor,
    images_src: Sequence[torch.Tensor],
    depth_tgt: torch.Tensor,
    K: torch.Tensor,
    src_T_tgt: Sequence[torch.Tensor],
    translation: str,
    settings: AlignmentConfig,
) -> list[torch.Tensor]:
    """The poses refined by :func:`~dyna_geom.alignment.align_pose` on ``depth_tgt``
    (detached), all sources in one batched solve on the grey images.

    Args:
        image_tgt: ``(B, 3, H, W)`` target frame.
        images_src: the source frames, each ``(B, 3, H, W)``.
        depth_tgt: ``(B, 1, H, W)`` target depth.
        K: ``(B, 3, 3)`` pixel intrinsics.
        src_T_tgt: per source, the ``(B, 4, 4)`` starting pose.
        translation: ``"full"``, ``"speed"`` or ``"none"`` (see ``align_pose``; the
            schedule's mode, which may differ from ``settings.translation``).
        settings: the solver's ``iterations`` per level (coarsest first; their number is the
            number of levels), ``huber`` threshold and ``hypotheses``
            (``translation_hypotheses`` of ``align_pose``; empty: none).

    Returns:
        per source, the refined ``(B, 4, 4)`` pose (detached).
    """
    S, B = len(images_src), image_tgt.shape[0]
    gray_tgt = image_tgt.detach().mean(1, keepdim=True).repeat(S, 1, 1, 1)
    gray_src = torch.cat([s.detach().mean(1, keepdim=True) for s in images_src])
    refined, _ = align_pose(
        gray_tgt,
        gray_src,
        depth_tgt.detach().repeat(S, 1, 1, 1),
        K.repeat(S, 1, 1),
        torch.cat([T.detach() for T in src_T_tgt]),
        levels=len(settings.iterations),
        iterations=settings.iterations,
        huber_delta=settings.huber,
        translation=translation,
        translation_hypotheses=settings.hypotheses or None,
    )
    return list(refined.split(B))


def keep_scale(
    refined: Sequence[torch.Tensor], reference: Sequence[torch.Tensor]
) -> list[torch.Tensor]:
    """``refined`` poses with their translations scaled so that their median norm over all
    items and sources equals that of ``reference`` (the factor is detached; a gradient of
    ``refined`` passes through)."""
    norm_ref = torch.cat([T[:, :3, 3].detach().norm(dim=1) for T in reference]).median()
    norm = torch.cat([T[:, :3, 3].detach().norm(dim=1) for T in refined]).median()
    ratio = norm_ref / norm.clamp(min=1e-12)
    return [
        torch.cat((torch.cat((T[:, :3, :3], T[:, :3, 3:] * ratio), 2), T[:, 3:]), 1)
        for T in refined
    ]


def two_view_poses(
    batch: Mapping[str, Any], network_poses: Sequence[torch.Tensor]
) -> tuple[list[torch.Tensor], torch.Tensor]:
    """The batch's two-view poses (``task.pose_source="two_view"``), with the network's pose
    where a pair is flagged unusable.

    Args:
        batch: with ``"two_view_pose"`` ``(B, S-1, 4, 4)`` and ``"two_view_usable"``
            ``(B, S-1)`` bool (datasets built with ``data.pose_height`` / ``pose_width``).
        network_poses: per source, the pose network's ``(B, 4, 4)``.

    Returns:
        ``(poses, fallback)``: per source the ``(B, 4, 4)`` pose (detached where it is the
        geometry's), and the share of pairs that took the network's (a 0-d tensor).
    """
    if "two_view_pose" not in batch or "two_view_usable" not in batch:
        raise ValueError(
            "task.pose_source='two_view' needs batch['two_view_pose'] and "
            "batch['two_view_usable']: set data.pose_height and data.pose_width"
        )
    geometry, usable = batch["two_view_pose"], batch["two_view_usable"].bool()
    if geometry.shape[1] != len(network_poses):
        raise ValueError(
            f"batch['two_view_pose'] holds {geometry.shape[1]} sources, the batch "
            f"{len(network_poses)}"
        )
    poses = [
        torch.where(usable[:, i, None, None], geometry[:, i].to(T), T)
        for i, T in enumerate(network_poses)
    ]
    return poses, 1.0 - usable.float().mean()


def pose_regression(
    batch: Mapping[str, Any], network_poses: Sequence[torch.Tensor]
) -> torch.Tensor:
    """The pose network's loss toward the batch's usable two-view poses: the mean L1 distance
    of the ``[R | t]`` blocks (``t`` in metres) over the usable pairs, 0 without any.

    Bounded by the poses themselves, unlike :func:`pose_distillation`'s reprojection distance,
    which a wild untrained pose (points behind the camera) makes thousands of pixels.

    Example:
        >>> batch = {"two_view_pose": torch.eye(4).repeat(1, 2, 1, 1),
        ...          "two_view_usable": torch.tensor([[True, False]])}
        >>> net = [torch.eye(4)[None].clone(), torch.eye(4)[None] * 5]
        >>> net[0][0, 2, 3] = -1.2
        >>> round(float(pose_regression(batch, net)), 6)  # only the usable pair: |-1.2| / 12
        0.1
    """
    geometry, usable = batch["two_view_pose"], batch["two_view_usable"].bool()
    terms = [
        ((T[:, :3] - geometry[:, i, :3].to(T)).abs().mean((1, 2)) * usable[:, i])
        for i, T in enumerate(network_poses)
    ]
    return torch.stack(terms).sum() / usable.sum().clamp(min=1)


def pose_distillation(
    depth_tgt: torch.Tensor,
    K: torch.Tensor,
    src_T_tgt: Sequence[torch.Tensor],
    targets: Sequence[torch.Tensor],
) -> torch.Tensor:
    """Mean L1 distance in pixels between the target pixels reprojected with ``src_T_tgt``
    and with ``targets`` (detached) on the detached depth, over the pixels valid under the
    targets: the pose network's distillation loss."""
    depth = depth_tgt.detach()
    terms = []
    for T, T_ref in zip(src_T_tgt, targets):
        uv, _ = reproject(depth, T, K)
        uv_ref, valid = reproject(depth, T_ref.detach(), K)
        m = valid.to(uv.dtype)
        dist = (uv - uv_ref).abs().sum(1, keepdim=True)
        terms.append((dist * m).sum() / m.sum().clamp(min=1.0))
    return torch.stack(terms).mean()


def training_poses(
    image_tgt: torch.Tensor,
    images_src: Sequence[torch.Tensor],
    depth_tgt: torch.Tensor,
    K: torch.Tensor,
    network_poses: Sequence[torch.Tensor],
    translation: str,
    settings: AlignmentConfig,
) -> tuple[list[torch.Tensor], torch.Tensor]:
    """One training step's pose path: align the network's poses on the current depth (detached,
    :func:`align_sources`), fix the scale gauge (``settings.keep_scale``, :func:`keep_scale`),
    and the distillation loss toward the result.

    Returns:
        ``(src_T_tgt, distillation)``: the poses the photometric loss uses, and the scalar
        :func:`pose_distillation` of the network's poses toward them.
    """
    refined = align_sources(
        image_tgt, images_src, depth_tgt, K, network_poses, translation, settings
    )
    if settings.keep_scale:
        refined = keep_scale(refined, network_poses)
    return refined, pose_distillation(depth_tgt, K, network_poses, refined)
