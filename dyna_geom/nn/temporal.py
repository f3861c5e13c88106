"""Temporal cross-attention and deformable self-attention (paper, section III-B).

:func:`project_reference_points` (equation (9)) says where every target feature pixel lands in
a source feature map, from a coarse depth and the pose. :class:`TemporalCrossAttention`
(equation (10)) lets each target feature attend to a few learned samples around that point in
every source frame and fuses the frames by a linear projection; :class:`DeformableSelfAttention`
(equation (11)) refines the result by attending around the query's own pixel.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from dyna_geom._checks import (
    check_bchw,
    check_intrinsics,
    check_pose,
    check_same_batch,
    check_same_hw,
)
from dyna_geom.geometry import _at_least_float32, pixel_grid, uv_to_unit
from dyna_geom.nn.attention import DeformableAttention
from dyna_geom.warping import reproject

__all__ = ["project_reference_points", "TemporalCrossAttention", "DeformableSelfAttention"]


def _own_pixel_unit(
    batch: int, height: int, width: int, device: torch.device, dtype: torch.dtype
) -> torch.Tensor:
    """Unit coordinates of every pixel centre, ``(B, H*W, 2)`` row-major."""
    unit = uv_to_unit(pixel_grid(height, width, device, dtype), height, width)
    return unit.flatten(2).transpose(1, 2).expand(batch, height * width, 2)


def project_reference_points(
    depth_tgt: torch.Tensor,
    src_T_tgt: torch.Tensor,
    K: torch.Tensor,
    detach: bool = False,
    eps: float = 1e-3,
) -> tuple[torch.Tensor, torch.Tensor]:
    r"""Reference points of the temporal cross-attention (equation (9) of the paper).

    .. math::
        (\mathbf{p}_s\ 1)^T \sim \mathbf{K}\left(\mathbf{R}\,\hat D_t(\mathbf{p}_t)
        \mathbf{K}^{-1}(\mathbf{p}_t\ 1)^T + \mathbf{t}\right)

    computed by :func:`dyna_geom.warping.reproject` and converted to unit coordinates with
    :func:`dyna_geom.geometry.uv_to_unit`.

    Args:
        depth_tgt: coarse target depth at the feature resolution.
        src_T_tgt: target-to-source pose.
        K: pixel intrinsics at the feature resolution (see
            :func:`dyna_geom.geometry.scale_intrinsics`).
        detach: cut the gradient to ``depth_tgt`` and ``src_T_tgt`` (geometry as a fixed prior).
        eps: smallest source depth counted as in front of the camera.

    Returns:
        ``(unit, valid)``: ``unit`` ``(B, h*w, 2)`` reference points as ``(x, y)`` unit
        coordinates of the source map, queries in row-major pixel order (the layout
        :class:`~dyna_geom.nn.DeformableAttention` consumes); ``valid`` ``(B, 1, h, w)`` bool.

    Shape:
        - depth_tgt: :math:`(B, 1, h, w)`; src_T_tgt: :math:`(B, 4, 4)`; K: :math:`(B, 3, 3)`

    Convention:
        Source and target feature maps have the same size ``h x w``. ``valid`` is the
        reprojection's validity (in front of the source camera, inside the source map),
        computed in float32 for float16/bfloat16 inputs (under autocast too). Invalid
        references fall back to the query's own pixel centre ``((u+0.5)/w, (v+0.5)/h)``, so
        ``unit`` is always finite and inside ``[0, 1]`` there; the attention layers mask them
        out with ``valid``.

    Example:
        >>> K = torch.tensor([[[4.0, 0.0, 3.5], [0.0, 4.0, 1.5], [0.0, 0.0, 1.0]]])
        >>> src_T_tgt = torch.eye(4)[None]
        >>> src_T_tgt[0, 0, 3] = 0.5  # 0.5 m at depth 2 m -> one pixel to the right
        >>> unit, valid = project_reference_points(torch.full((1, 1, 3, 8), 2.0), src_T_tgt, K)
        >>> (unit[0, 0] * torch.tensor([8.0, 3.0]) - 0.5).tolist(), valid[0, 0, 0].tolist()[-2:]
        ([1.0, 0.0], [True, False])
    """
    check_bchw(depth_tgt, "depth_tgt", channels=1)
    B, _, h, w = depth_tgt.shape
    check_pose(src_T_tgt, "src_T_tgt", batch=B)
    check_intrinsics(K, "K", batch=B)
    if detach:
        depth_tgt, src_T_tgt = depth_tgt.detach(), src_T_tgt.detach()
    # float32 under autocast too: the reference points are geometry
    uv_src, valid = reproject(
        _at_least_float32(depth_tgt), _at_least_float32(src_T_tgt), K, eps=eps
    )
    unit = uv_to_unit(uv_src, h, w).flatten(2).transpose(1, 2)  # (B, h*w, 2)
    own = _own_pixel_unit(B, h, w, unit.device, unit.dtype)
    valid_q = valid.flatten(2).transpose(1, 2)  # (B, h*w, 1)
    return torch.where(valid_q, unit, own), valid


class _FeedForward(nn.Sequential):
    def __init__(self, embed_dim: int, ffn_dim: int, dropout: float) -> None:
        super().__init__(
            nn.Linear(embed_dim, ffn_dim),
            nn.GELU(),
            nn.Dropout(dropout),
            nn.Linear(ffn_dim, embed_dim),
            nn.Dropout(dropout),
        )


def _check_feature(feat: torch.Tensor, name: str, channels: int) -> None:
    check_bchw(feat, name)
    if feat.shape[1] != channels:
        raise ValueError(
            f"{name} must have embed_dim={channels} channels (B, {channels}, h, w), "
            f"got {tuple(feat.shape)}"
        )


class _AttentionBlock(nn.Module):
    """Pre-norm transformer block around a one-level :class:`~dyna_geom.nn.DeformableAttention`.

    ``x <- x + g * Dropout(A(LN1(x))); x <- x + g * FFN(LN2(x))``: subclasses compute ``A`` (and
    the gate ``g``, 1 when ``None``) in ``forward`` and call :meth:`_residual`.
    """

    def __init__(
        self,
        embed_dim: int,
        num_heads: int,
        num_points: int,
        ffn_dim: int | None,
        dropout: float,
        fuse: bool = False,
    ) -> None:
        super().__init__()
        self.embed_dim = embed_dim
        self.norm1 = nn.LayerNorm(embed_dim)
        self.attention = DeformableAttention(embed_dim, num_heads, 1, num_points)
        # ``fuse`` is built here, between ``attention`` and ``ffn``, so that the initialisation
        # draws from the RNG in the same order and the state_dict keys keep their order.
        if fuse:
            self.fuse = nn.Linear(embed_dim, embed_dim)
        self.dropout = nn.Dropout(dropout)
        self.norm2 = nn.LayerNorm(embed_dim)
        self.ffn = _FeedForward(embed_dim, ffn_dim or 4 * embed_dim, dropout)

    def _residual(
        self, x: torch.Tensor, attended: torch.Tensor, gate: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Both residual steps on tokens ``x`` ``(B, N, C)`` given ``attended`` = ``A(LN1(x))``."""
        update = self.dropout(attended)
        x = x + (update if gate is None else gate * update)
        update = self.ffn(self.norm2(x))
        return x + (update if gate is None else gate * update)


class TemporalCrossAttention(_AttentionBlock):
    r"""Deformable temporal cross-attention block (paper, equations (9)-(10)).

    The target features are the queries. For every source frame ``s`` the reference point of
    query ``p_t`` is :func:`project_reference_points` ``(depth_tgt, src_T_tgt[s], K)``, and a
    :class:`~dyna_geom.nn.DeformableAttention` (``M`` heads, ``P`` points, one level; shared by
    all sources) samples the source features around it. The per-source results are fused by a
    linear projection of their mean over the sources whose reference is valid (so the block
    takes any number of sources with the same weights). Pre-norm transformer block:

    .. math::
        x \leftarrow x + g \cdot \mathrm{Fuse}\big(\mathrm{mean}_{s\,\mathrm{valid}}
        \mathrm{DeformAttn}_s(\mathrm{LN}_1(x))\big),\qquad
        x \leftarrow x + g \cdot \mathrm{FFN}(\mathrm{LN}_2(x))

    with ``g(p_t) = 1`` where at least one source reference is valid and ``0`` elsewhere.

    Args:
        embed_dim: channels ``C`` of target and source features.
        num_heads: ``M`` (paper: 8).
        num_points: ``P`` sampled keys per head (paper: ``K = 4``).
        ffn_dim: hidden size of the feed-forward network (default ``4 * embed_dim``).
        dropout: dropout on the attention and FFN outputs.
        detach_geometry: cut the gradient from the attention to depth and pose.

    Shape:
        - feat_tgt: :math:`(B, C, h, w)`; feats_src: list of :math:`(B, C, h, w)` (may be empty)
        - depth_tgt: :math:`(B, 1, h, w)`; src_T_tgt: list of :math:`(B, 4, 4)`, one per source
        - K: :math:`(B, 3, 3)` at the feature resolution
        - output: :math:`(B, C, h, w)`

    Convention:
        Values are the source features (linearly projected, not normalised); queries are the
        layer-normalised target features without a positional encoding (the reference point
        carries the position). A query whose reference is invalid in every source (behind the
        camera or outside every source map), and every query when ``feats_src`` is empty,
        leaves the block unchanged: the output equals ``feat_tgt`` there exactly.

    .. note::
        The paper fuses the per-source results "by linear projection" without saying how a
        varying number of sources is handled; the masked mean before the projection is this
        library's choice (it also handles a source that sees only part of the target).

    Example:
        >>> layer = TemporalCrossAttention(16, num_heads=4, num_points=2)
        >>> K = torch.tensor([[[4.0, 0.0, 3.5], [0.0, 4.0, 2.5], [0.0, 0.0, 1.0]]])
        >>> f_t, f_s = torch.rand(1, 16, 6, 8), torch.rand(1, 16, 6, 8)
        >>> layer(f_t, [f_s], torch.full((1, 1, 6, 8), 5.0), [torch.eye(4)[None]], K).shape
        torch.Size([1, 16, 6, 8])
        >>> torch.equal(layer(f_t, [], torch.ones(1, 1, 6, 8), [], K), f_t)
        True
    """

    def __init__(
        self,
        embed_dim: int,
        num_heads: int = 8,
        num_points: int = 4,
        ffn_dim: int | None = None,
        dropout: float = 0.0,
        detach_geometry: bool = False,
    ) -> None:
        super().__init__(embed_dim, num_heads, num_points, ffn_dim, dropout, fuse=True)
        self.detach_geometry = detach_geometry

    def extra_repr(self) -> str:
        return f"embed_dim={self.embed_dim}, detach_geometry={self.detach_geometry}"

    def _check(
        self,
        feat_tgt: torch.Tensor,
        feats_src: Sequence[torch.Tensor],
        depth_tgt: torch.Tensor,
        src_T_tgt: Sequence[torch.Tensor],
        K: torch.Tensor,
    ) -> None:
        _check_feature(feat_tgt, "feat_tgt", self.embed_dim)
        if not isinstance(feats_src, (list, tuple)) or not isinstance(src_T_tgt, (list, tuple)):
            raise TypeError(
                "feats_src and src_T_tgt must be lists (one entry per source frame), got "
                f"{type(feats_src).__name__} and {type(src_T_tgt).__name__}"
            )
        if len(feats_src) != len(src_T_tgt):
            raise ValueError(
                "feats_src and src_T_tgt must have one entry per source frame each, got "
                f"{len(feats_src)} feature maps and {len(src_T_tgt)} poses"
            )
        check_bchw(depth_tgt, "depth_tgt", channels=1)
        pairs = [("feat_tgt", feat_tgt), ("depth_tgt", depth_tgt)]
        for i, f in enumerate(feats_src):
            _check_feature(f, f"feats_src[{i}]", self.embed_dim)
            pairs.append((f"feats_src[{i}]", f))
        check_same_batch(pairs)
        check_same_hw(pairs)
        B = feat_tgt.shape[0]
        for i, T in enumerate(src_T_tgt):
            check_pose(T, f"src_T_tgt[{i}]", batch=B)
        check_intrinsics(K, "K", batch=B)

    def cross_attend(
        self,
        query: torch.Tensor,
        feats_src: Sequence[torch.Tensor],
        depth_tgt: torch.Tensor,
        src_T_tgt: Sequence[torch.Tensor],
        K: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Fused attention output ``(B, h*w, C)`` and any-source validity ``(B, h*w, 1)``.

        ``query`` is ``(B, h*w, C)`` (already normalised); inputs are trusted (checked by
        :meth:`forward`). Exposed for tests and visualisation.
        """
        B, N, C = query.shape
        S = len(feats_src)
        h, w = depth_tgt.shape[-2:]
        refs, valids = [], []
        for T in src_T_tgt:
            unit, valid = project_reference_points(depth_tgt, T, K, detach=self.detach_geometry)
            refs.append(unit.to(query.dtype))
            valids.append(valid.flatten(1))  # (B, N)
        # sources stacked along the batch: (S*B, ...)
        ref = torch.cat(refs, 0)[:, :, None, :]
        valid = torch.cat(valids, 0)
        value = torch.cat([f.flatten(2).transpose(1, 2) for f in feats_src], 0)
        out = self.attention(query.repeat(S, 1, 1), ref, value, [(h, w)])
        weight = valid[..., None].to(out.dtype)  # (S*B, N, 1)
        out = (out * weight).view(S, B, N, C).sum(0)
        count = weight.view(S, B, N, 1).sum(0)
        fused = self.fuse(out / count.clamp(min=1.0))
        return fused, (count > 0).to(fused.dtype)

    def forward(
        self,
        feat_tgt: torch.Tensor,
        feats_src: Sequence[torch.Tensor],
        depth_tgt: torch.Tensor,
        src_T_tgt: Sequence[torch.Tensor],
        K: torch.Tensor,
    ) -> torch.Tensor:
        self._check(feat_tgt, feats_src, depth_tgt, src_T_tgt, K)
        if len(feats_src) == 0:
            return feat_tgt
        B, C, h, w = feat_tgt.shape
        x = feat_tgt.flatten(2).transpose(1, 2)  # (B, h*w, C)
        fused, gate = self.cross_attend(self.norm1(x), feats_src, depth_tgt, src_T_tgt, K)
        x = self._residual(x, fused, gate)
        return x.transpose(1, 2).reshape(B, C, h, w)


class DeformableSelfAttention(_AttentionBlock):
    r"""Deformable self-attention refinement (paper, equation (11)).

    Every pixel attends to ``P`` learned samples per head around its own pixel centre in the
    same feature map; pre-norm transformer block
    ``x <- x + DeformAttn(LN1(x), ref = own pixel, value = LN1(x)); x <- x + FFN(LN2(x))``.

    Args:
        embed_dim: channels ``C``.
        num_heads: ``M`` (paper: 8).
        num_points: ``P`` (paper: 4).
        ffn_dim: FFN hidden size (default ``4 * embed_dim``).
        dropout: dropout on the attention and FFN outputs.

    Shape:
        - feat: :math:`(B, C, h, w)` -> :math:`(B, C, h, w)`

    Convention:
        reference = ``((u + 0.5) / w, (v + 0.5) / h)``; offsets in pixels of the map; samples
        outside the map read zeros.

    Example:
        >>> DeformableSelfAttention(16, num_heads=4)(torch.rand(2, 16, 5, 7)).shape
        torch.Size([2, 16, 5, 7])
    """

    def __init__(
        self,
        embed_dim: int,
        num_heads: int = 8,
        num_points: int = 4,
        ffn_dim: int | None = None,
        dropout: float = 0.0,
    ) -> None:
        super().__init__(embed_dim, num_heads, num_points, ffn_dim, dropout)

    def extra_repr(self) -> str:
        return f"embed_dim={self.embed_dim}"

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        _check_feature(feat, "feat", self.embed_dim)
        B, C, h, w = feat.shape
        x = feat.flatten(2).transpose(1, 2)
        ref = _own_pixel_unit(B, h, w, feat.device, feat.dtype)[:, :, None, :]
        y = self.norm1(x)
        x = self._residual(x, self.attention(y, ref, y, [(h, w)]))
        return x.transpose(1, 2).reshape(B, C, h, w)
