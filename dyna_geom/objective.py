"""The complete self-supervised objective of Dyna-DepthFormer (and, with the motion terms off,
of Monodepth2): multi-scale minimum reprojection with auto-masking and warp validity, edge-aware
depth smoothness, motion-field smoothness and group sparsity.

.. math::

    L = \\lambda_p L_p + \\lambda_{st} L_{st} + \\lambda_{sd} L_{sd} + \\lambda_{sp} L_{sp},
    \\qquad \\{\\lambda_p, \\lambda_{st}, \\lambda_{sd}, \\lambda_{sp}\\} = \\{1, 0.01, 0.001, 0.01\\}

(paper, section III-D and IV-B). This module only composes the layers of
:mod:`dyna_geom.warping` and :mod:`dyna_geom.losses`; it holds no maths of its own.

Convention:
    - every scale's depth is evaluated **at full resolution** (Monodepth2: the decoder's
      disparity at scale ``s`` is upsampled to ``H x W`` before warping), so the photometric
      term of each scale compares full-resolution images;
    - the depth smoothness of scale ``s`` is computed on that scale's own disparity against
      the target image resized to it, divided by ``2**s`` (Monodepth2);
    - the photometric term of a scale is the mean of the per-pixel minimum over the pixels
      that count (auto-mask and validity), 0 when none count; the scales are averaged;
    - the motion field of each source (``(B, 3, H, W)``, source frame) is shared by all scales;
      ``L_st`` and ``L_sp`` are averaged over sources.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from dyna_geom._checks import check_bchw
from dyna_geom.geometry import scale_intrinsics
from dyna_geom.losses import (
    below_ground_loss,
    edge_aware_smoothness,
    feature_error,
    gate_depth,
    ground_contact_loss,
    group_sparsity,
    masked_mean,
    min_reprojection,
    motion_smoothness,
    photometric_error,
    second_order_smoothness,
)
from dyna_geom.losses.gates import GroundHeight, check_ground_height
from dyna_geom.warping import warp

__all__ = [
    "LossWeights",
    "ObjectiveOutput",
    "reprojection_map",
    "feature_metric_term",
    "self_supervised_objective",
    "SelfSupervisedObjective",
]

#: The depth-smoothness forms of the objective's ``smoothness`` setting.
SMOOTHNESS_FORMS = ("monodepth2", "squared", "second_order")


@dataclass(frozen=True)
class LossWeights:
    """The weights of the four terms, defaults the paper's (section IV-B); beyond the paper, 0
    by default: the ground-contact term of gated pixels
    (:func:`~dyna_geom.losses.ground_contact_loss`), the feature-metric term (Shu et al.,
    :func:`~dyna_geom.losses.feature_error`) and the below-ground term of every pixel
    (Dynamo-Depth's ground prior, :func:`~dyna_geom.losses.below_ground_loss`)."""

    photometric: float = 1.0
    motion_smoothness: float = 0.01
    depth_smoothness: float = 0.001
    sparsity: float = 0.01
    ground_contact: float = 0.0
    feature_metric: float = 0.0
    below_ground: float = 0.0


@dataclass
class ObjectiveOutput:
    """What :func:`self_supervised_objective` returns.

    Attributes:
        loss: the scalar to minimise.
        terms: the unweighted terms (``photometric``, ``depth_smoothness``,
            ``motion_smoothness``, ``sparsity``) and ``counted`` (share of pixels in the loss at
            scale 0), detached.
        mask: ``(B, 1, H, W)`` bool, the pixels that counted at scale 0 (auto-mask & validity).
        warped: the warped sources at scale 0, one ``(B, 3, H, W)`` per source.
    """

    loss: torch.Tensor
    terms: dict[str, torch.Tensor]
    mask: torch.Tensor
    warped: list[torch.Tensor] = field(default_factory=list)


def _check_inputs(
    image_tgt: torch.Tensor,
    images_src: Sequence[torch.Tensor],
    depths: Sequence[torch.Tensor],
    disps: Sequence[torch.Tensor],
    src_T_tgt: Sequence[torch.Tensor],
    motions: Sequence[torch.Tensor | None] | None,
) -> list[torch.Tensor | None]:
    """Check the relations of :func:`self_supervised_objective`'s inputs; the motions as a list,
    one per source (``None``: rigid)."""
    check_bchw(image_tgt, "image_tgt", channels=3)
    if len(images_src) == 0:
        raise ValueError("images_src must hold at least one source frame, got none")
    if len(src_T_tgt) != len(images_src):
        raise ValueError(
            f"src_T_tgt must have one pose per source: {len(src_T_tgt)} poses, {len(images_src)} sources"
        )
    if len(depths) == 0 or len(depths) != len(disps):
        raise ValueError(
            f"depths and disps must be non-empty and of equal length, got {len(depths)} and {len(disps)}"
        )
    out: list[torch.Tensor | None] = (
        list(motions) if motions is not None else [None] * len(images_src)
    )
    if len(out) != len(images_src):
        raise ValueError(
            f"motions must have one entry per source: {len(out)} for {len(images_src)} sources"
        )
    return out


def reprojection_map(
    image_tgt: torch.Tensor,
    images_src: Sequence[torch.Tensor],
    depth: torch.Tensor,
    src_T_tgt: Sequence[torch.Tensor],
    K: torch.Tensor,
    motions: Sequence[torch.Tensor | None],
    identity: torch.Tensor | None = None,
    use_validity: bool = True,
    alpha: float = 0.85,
) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
    """The per-pixel minimum reprojection of one depth, as the photometric term sees it.

    Args:
        image_tgt: ``(B, 3, H, W)`` target frame.
        images_src: the source frames, each ``(B, 3, H, W)``.
        depth: ``(B, 1, H, W)`` target depth.
        src_T_tgt: per source, ``(B, 4, 4)``.
        K: ``(B, 3, 3)`` pixel intrinsics at ``H x W``.
        motions: per source, the residual motion field ``(B, 3, H, W)`` or ``None``.
        identity: ``(B, S, H, W)`` errors of the un-warped sources (the auto-mask), or ``None``.
        use_validity: mask the warps' invalid samples (a pixel valid in no source falls back
            to the unmasked minimum over the sources).
        alpha: SSIM weight of the photometric error.

    Returns:
        ``(per_pixel (B,1,H,W), counted (B,1,H,W) bool, warped sources)``, as
        :func:`~dyna_geom.losses.min_reprojection` gives them.
    """
    errors, valids, warped_all = [], [], []
    for src, T, motion in zip(images_src, src_T_tgt, motions):
        warped, valid = warp(src, depth, T, K, motion=motion)
        errors.append(photometric_error(warped, image_tgt, alpha))
        valids.append(valid)
        warped_all.append(warped)
    per_pixel, mask = min_reprojection(
        torch.cat(errors, 1), identity, _eligible(valids, use_validity)
    )
    return per_pixel, mask, warped_all


def _eligible(valids: Sequence[torch.Tensor], use_validity: bool) -> torch.Tensor | None:
    """The sources each pixel may take its minimum over, ``(B, S, H, W)`` bool (``None``: all)."""
    if not use_validity:
        return None
    # a pixel that no source sees validly falls back to the unmasked (border-padded) minimum
    # over all sources, so that a pose or depth that makes (almost) everything invalid cannot
    # zero the loss and its gradient: one minimum over the sources that are valid there, or
    # over all of them where none is
    valid = torch.cat(list(valids), 1)
    return valid | ~valid.any(1, keepdim=True)


def feature_metric_term(
    features_tgt: torch.Tensor,
    features_src: Sequence[torch.Tensor],
    depth: torch.Tensor,
    src_T_tgt: Sequence[torch.Tensor],
    K: torch.Tensor,
    motions: Sequence[torch.Tensor | None],
    use_automask: bool = True,
    use_validity: bool = True,
) -> torch.Tensor:
    """The feature-metric term (Shu et al., ECCV 2020): the minimum reprojection of feature maps.

    The depth (and each motion field) is area-averaged to the features' resolution and ``K``
    scaled exactly; each source's features are warped into the target
    (:func:`~dyna_geom.warping.warp`) and compared with :func:`~dyna_geom.losses.feature_error`;
    the per-pixel minimum over sources, with the auto-mask of the un-warped features and the
    warps' validity as in :func:`reprojection_map`, is averaged over the pixels that count.

    Args:
        features_tgt: ``(B, C, h, w)`` the target's features.
        features_src: per source, ``(B, C, h, w)``.
        depth: ``(B, 1, H, W)`` target depth (``H, W`` multiples of ``h, w``, typically 2x).
        src_T_tgt: per source, ``(B, 4, 4)``.
        K: ``(B, 3, 3)`` pixel intrinsics at ``H x W``.
        motions: per source, the residual motion field ``(B, 3, H, W)`` or ``None``.
        use_automask, use_validity: as in :func:`self_supervised_objective`.

    Returns:
        A scalar, 0 where no pixel counts.
    """
    check_bchw(features_tgt, "features_tgt")
    if len(features_src) != len(src_T_tgt) or len(motions) != len(src_T_tgt):
        raise ValueError(
            f"features_src and motions must have one entry per pose: {len(features_src)} and "
            f"{len(motions)} for {len(src_T_tgt)} poses"
        )
    for f in features_src:
        if f.shape != features_tgt.shape:
            raise ValueError(
                f"features_src must match features_tgt's shape {tuple(features_tgt.shape)}, "
                f"got {tuple(f.shape)}"
            )
    H, W = depth.shape[-2:]
    size = (int(features_tgt.shape[-2]), int(features_tgt.shape[-1]))
    depth_k = _area(depth, size)
    K_k = scale_intrinsics(K, size[1] / W, size[0] / H)
    errors, valids = [], []
    for f_src, T, motion in zip(features_src, src_T_tgt, motions):
        coarse = None if motion is None else _area(motion, size)
        warped, valid = warp(f_src, depth_k, T, K_k, motion=coarse)
        errors.append(feature_error(warped, features_tgt))
        valids.append(valid)
    identity = None
    if use_automask:
        identity = torch.cat([feature_error(f, features_tgt) for f in features_src], 1)
    per_pixel, mask = min_reprojection(
        torch.cat(errors, 1), identity, _eligible(valids, use_validity)
    )
    return masked_mean(per_pixel, mask)


def _identity_errors(
    image_tgt: torch.Tensor, images_src: Sequence[torch.Tensor], alpha: float
) -> torch.Tensor:
    """The auto-mask's ``identity``: the un-warped sources' errors, ``(B, S, H, W)``."""
    return torch.cat([photometric_error(src, image_tgt, alpha) for src in images_src], 1)


def _depth_smoothness(disp: torch.Tensor, image: torch.Tensor, form: str) -> torch.Tensor:
    """The depth-smoothness term of one scale in the ``smoothness`` form (one of
    ``SMOOTHNESS_FORMS``, checked by the caller)."""
    if form == "second_order":
        return second_order_smoothness(disp, image)
    return edge_aware_smoothness(disp, image, squared=form == "squared")


def _check_smoothness(form: str) -> None:
    if form not in SMOOTHNESS_FORMS:
        raise ValueError(
            f"smoothness must be one of {', '.join(map(repr, SMOOTHNESS_FORMS))}, got {form!r}"
        )


def _resized(image: torch.Tensor, size: tuple[int, ...] | torch.Size) -> torch.Tensor:
    """``image`` bilinearly resized to ``size`` (``align_corners=False``); itself at that size."""
    if image.shape[-2:] == size:
        return image
    return F.interpolate(image, size=size, mode="bilinear", align_corners=False)


def _area(image: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    return F.interpolate(image, size=size, mode="area")


def _pyramid_terms(
    image_tgt: torch.Tensor,
    images_src: Sequence[torch.Tensor],
    depth: torch.Tensor,
    src_T_tgt: Sequence[torch.Tensor],
    K: torch.Tensor,
    motions: Sequence[torch.Tensor | None],
    levels: int,
    use_automask: bool,
    use_validity: bool,
    alpha: float,
) -> list[torch.Tensor]:
    """The min-reprojection term of the finest depth on ``levels`` coarser image levels
    (images, depth and motion area-averaged by ``2**k``, ``K`` scaled exactly)."""
    H, W = image_tgt.shape[-2:]
    terms = []
    for k in range(1, levels + 1):
        size = (max(H >> k, 1), max(W >> k, 1))
        tgt = _area(image_tgt, size)
        srcs = [_area(s, size) for s in images_src]
        identity = None
        if use_automask:
            identity = _identity_errors(tgt, srcs, alpha)
        K_k = scale_intrinsics(K, size[1] / W, size[0] / H)
        coarse_motions = [None if m is None else _area(m, size) for m in motions]
        per_pixel, mask, _ = reprojection_map(
            tgt, srcs, _area(depth, size), src_T_tgt, K_k, coarse_motions, identity,
            use_validity, alpha,
        )  # fmt: skip
        terms.append(masked_mean(per_pixel, mask))
    return terms


def _ground_terms(
    depths: Sequence[torch.Tensor],
    K: torch.Tensor,
    weights: LossWeights,
    depth_gate: torch.Tensor | None,
    below_ground_margin: float,
    below_ground_height: GroundHeight,
) -> tuple[list[torch.Tensor], torch.Tensor, dict[str, torch.Tensor]]:
    """The depth gate and the ground terms of :func:`self_supervised_objective`: the depths
    the warps see (gated), the weighted sum of the ground-contact and below-ground terms, and
    their logged values (``gated``, ``ground_contact``, ``below_ground``)."""
    terms: dict[str, torch.Tensor] = {}
    loss = depths[0].new_zeros(())
    if weights.below_ground:  # on the depth before any gate: the bound holds for every pixel
        L_bg = below_ground_loss(
            1.0 / depths[0], K, below_ground_margin, height=below_ground_height
        )
        loss = loss + weights.below_ground * L_bg
        terms["below_ground"] = L_bg.detach()
    if depth_gate is None:
        return list(depths), loss, terms
    L_gc = depths[0].new_zeros(())
    if weights.ground_contact:
        L_gc = ground_contact_loss(1.0 / depths[0], depth_gate)
        loss = loss + weights.ground_contact * L_gc
    terms.update(gated=(1.0 - depth_gate).mean().detach(), ground_contact=L_gc.detach())
    return [gate_depth(d, depth_gate) for d in depths], loss, terms


def self_supervised_objective(
    image_tgt: torch.Tensor,
    images_src: Sequence[torch.Tensor],
    depths: Sequence[torch.Tensor],
    disps: Sequence[torch.Tensor],
    src_T_tgt: Sequence[torch.Tensor],
    K: torch.Tensor,
    motions: Sequence[torch.Tensor | None] | None = None,
    weights: LossWeights = LossWeights(),
    use_automask: bool = True,
    use_validity: bool = True,
    alpha: float = 0.85,
    smoothness: str = "monodepth2",
    pyramid_levels: int = 0,
    depth_gate: torch.Tensor | None = None,
    features: tuple[torch.Tensor, Sequence[torch.Tensor]] | None = None,
    below_ground_margin: float = 0.3,
    below_ground_height: GroundHeight = "bottom",
) -> ObjectiveOutput:
    """Multi-scale self-supervised loss of one training step.

    Args:
        image_tgt: ``(B, 3, H, W)`` target frame.
        images_src: the source frames, each ``(B, 3, H, W)``.
        depths: per scale, the depth **upsampled to** ``(B, 1, H, W)``.
        disps: per scale, the disparity at its own resolution (for the smoothness term).
        src_T_tgt: per source, ``(B, 4, 4)``.
        K: ``(B, 3, 3)`` pixel intrinsics at ``H x W``.
        motions: per source, the residual motion field ``(B, 3, H, W)`` or ``None`` (rigid).
        weights: the term weights.
        use_automask: Monodepth2's auto-mask (the paper's "Mask" ablation).
        use_validity: drop samples that fall outside the source image or behind the camera;
            a pixel valid in no source falls back to the unmasked minimum (so a degenerate
            pose or depth that makes everything invalid cannot zero the loss).
        alpha: SSIM weight of the photometric error.
        smoothness: ``"monodepth2"`` (first-order, mean-normalised disparity), ``"squared"``
            (the paper's ``(grad D e^{-grad I})^2``) or, beyond the paper, ``"second_order"``
            (:func:`~dyna_geom.losses.second_order_smoothness`: zero on planes).
        pyramid_levels: also evaluate the photometric term of the finest depth on this many
            coarser image levels (``2**k`` smaller, area-averaged images, depth and motion
            fields, ``K`` scaled), averaged with the other scales' terms: a displacement of
            ``d`` pixels is ``d / 2**k`` pixels there, inside the reach of the bilinear
            sampler's gradient. ``0`` (default): the full-resolution terms only (Monodepth2).
        depth_gate: ``(B, 1, H, W)`` weights in [0, 1] of the depth's share of the photometric
            term (:func:`~dyna_geom.losses.gate_depth` on every scale's depth: the loss value,
            the pose's and the field's gradients are unchanged); with
            ``weights.ground_contact > 0`` the gated pixels also get the ground-contact term
            on the finest depth. ``None`` (default): every pixel teaches the depth (the paper).
        features: ``(features_tgt, features_src)``, feature maps of the target and of each
            source (e.g. :class:`~dyna_geom.nn.FeatureAutoencoder`'s, detached) for the
            feature-metric term of the finest (gated) depth, :func:`feature_metric_term`,
            weighted by ``weights.feature_metric``. ``None`` (default): no such term (the paper).
        below_ground_margin: the relative tolerance of the ground plane in the below-ground
            term (:func:`~dyna_geom.losses.below_ground_loss` of the finest depth, weighted by
            ``weights.below_ground``; 0 by default, the paper has no such term).
        below_ground_height: how that term's ground plane finds the camera height:
            ``"bottom"`` (the bottom rows) or ``"mode"`` (the height most pixels below the
            horizon share; :func:`~dyna_geom.losses.ground_plane_bound`).

    Returns:
        :class:`ObjectiveOutput`; with a gate, ``terms`` also holds ``gated`` (the mean of
        ``1 - depth_gate``) and ``ground_contact``; with features, ``feature_metric``; with
        ``weights.below_ground > 0``, ``below_ground``.
    """
    motions = _check_inputs(image_tgt, images_src, depths, disps, src_T_tgt, motions)
    _check_smoothness(smoothness)
    depths, L_ground, extra_terms = _ground_terms(
        depths, K, weights, depth_gate, below_ground_margin, below_ground_height
    )
    identity = None
    if use_automask:
        identity = _identity_errors(image_tgt, images_src, alpha)

    photo_terms, smooth_terms = [], []
    mask0 = torch.ones_like(image_tgt[:, :1], dtype=torch.bool)
    warped0: list[torch.Tensor] = []
    for s, (depth, disp) in enumerate(zip(depths, disps)):
        per_pixel, mask, warped = reprojection_map(
            image_tgt, images_src, depth, src_T_tgt, K, motions, identity, use_validity, alpha
        )
        photo_terms.append(masked_mean(per_pixel, mask))
        if s == 0:
            mask0, warped0 = mask, warped
        smooth = _depth_smoothness(disp, _resized(image_tgt, disp.shape[-2:]), smoothness)
        smooth_terms.append(smooth / (2**s))

    if pyramid_levels:
        photo_terms += _pyramid_terms(
            image_tgt, images_src, depths[0], src_T_tgt, K, motions, pyramid_levels,
            use_automask, use_validity, alpha,
        )  # fmt: skip
    L_fm = image_tgt.new_zeros(())
    if features is not None:
        L_fm = feature_metric_term(
            features[0], features[1], depths[0], src_T_tgt, K, motions, use_automask, use_validity
        )
        extra_terms["feature_metric"] = L_fm.detach()
    L_p = torch.stack(photo_terms).mean()
    L_sd = torch.stack(smooth_terms).mean()
    active = [m for m in motions if m is not None]
    zero = image_tgt.new_zeros(())
    L_st = torch.stack([motion_smoothness(m, depths[0]) for m in active]).mean() if active else zero
    L_sp = torch.stack([group_sparsity(m) for m in active]).mean() if active else zero
    loss = (
        weights.photometric * L_p
        + weights.depth_smoothness * L_sd
        + weights.motion_smoothness * L_st
        + weights.sparsity * L_sp
        + weights.feature_metric * L_fm
        + L_ground
    )
    terms = {
        "photometric": L_p.detach(),
        "depth_smoothness": L_sd.detach(),
        "motion_smoothness": L_st.detach(),
        "sparsity": L_sp.detach(),
        "counted": mask0.float().mean().detach(),
        **extra_terms,
    }
    return ObjectiveOutput(loss=loss, terms=terms, mask=mask0, warped=warped0)


class SelfSupervisedObjective(nn.Module):
    """Module form of :func:`self_supervised_objective` holding its settings.

    Example:
        >>> obj = SelfSupervisedObjective()
        >>> obj
        SelfSupervisedObjective(weights=LossWeights(photometric=1.0, motion_smoothness=0.01, depth_smoothness=0.001, sparsity=0.01, ground_contact=0.0, feature_metric=0.0, below_ground=0.0), use_automask=True, use_validity=True, alpha=0.85, smoothness='monodepth2', pyramid_levels=0, below_ground_margin=0.3, below_ground_height='bottom')
    """

    def __init__(
        self,
        weights: LossWeights = LossWeights(),
        use_automask: bool = True,
        use_validity: bool = True,
        alpha: float = 0.85,
        smoothness: str = "monodepth2",
        pyramid_levels: int = 0,
        below_ground_margin: float = 0.3,
        below_ground_height: GroundHeight = "bottom",
    ) -> None:
        super().__init__()
        _check_smoothness(smoothness)
        if pyramid_levels < 0:
            raise ValueError(f"pyramid_levels must be >= 0, got {pyramid_levels}")
        if not below_ground_margin >= 0:
            raise ValueError(f"below_ground_margin must be >= 0, got {below_ground_margin}")
        check_ground_height(below_ground_height, "below_ground_height")
        self.below_ground_height = below_ground_height
        self.pyramid_levels = int(pyramid_levels)
        self.below_ground_margin = float(below_ground_margin)
        self.weights = weights
        self.use_automask = use_automask
        self.use_validity = use_validity
        self.alpha = alpha
        self.smoothness = smoothness

    def forward(
        self,
        image_tgt: torch.Tensor,
        images_src: Sequence[torch.Tensor],
        depths: Sequence[torch.Tensor],
        disps: Sequence[torch.Tensor],
        src_T_tgt: Sequence[torch.Tensor],
        K: torch.Tensor,
        motions: Sequence[torch.Tensor | None] | None = None,
        depth_gate: torch.Tensor | None = None,
        features: tuple[torch.Tensor, Sequence[torch.Tensor]] | None = None,
    ) -> ObjectiveOutput:
        return self_supervised_objective(
            image_tgt,
            images_src,
            depths,
            disps,
            src_T_tgt,
            K,
            motions,
            weights=self.weights,
            use_automask=self.use_automask,
            use_validity=self.use_validity,
            alpha=self.alpha,
            smoothness=self.smoothness,
            pyramid_levels=self.pyramid_levels,
            depth_gate=depth_gate,
            features=features,
            below_ground_margin=self.below_ground_margin,
            below_ground_height=self.below_ground_height,
        )

    def reprojection_map(
        self,
        image_tgt: torch.Tensor,
        images_src: Sequence[torch.Tensor],
        depth: torch.Tensor,
        src_T_tgt: Sequence[torch.Tensor],
        K: torch.Tensor,
        motions: Sequence[torch.Tensor | None],
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:func:`reprojection_map` with this objective's auto-mask, validity and ``alpha``:
        ``(per_pixel (B,1,H,W), counted (B,1,H,W) bool)`` of the finest scale."""
        identity = None
        if self.use_automask:
            identity = _identity_errors(image_tgt, images_src, self.alpha)
        per_pixel, counted, _ = reprojection_map(
            image_tgt, images_src, depth, src_T_tgt, K, motions, identity,
            self.use_validity, self.alpha,
        )  # fmt: skip
        return per_pixel, counted

    def extra_repr(self) -> str:
        return (
            f"weights={self.weights}, use_automask={self.use_automask}, "
            f"use_validity={self.use_validity}, alpha={self.alpha}, smoothness={self.smoothness!r}, "
            f"pyramid_levels={self.pyramid_levels}, below_ground_margin={self.below_ground_margin}, "
            f"below_ground_height={self.below_ground_height!r}"
        )
