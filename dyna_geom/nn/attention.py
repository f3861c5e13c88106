"""Multi-scale deformable attention (Zhu et al., Deformable DETR, 2021) in pure PyTorch.

The functional core :func:`deformable_attention` samples every head's values at a few
fractional locations per query with ``grid_sample`` and sums them with the given attention
weights. :class:`DeformableAttention` is the module around it: value/output projections, the
per-query sampling offsets (in pixels of each level) and the softmax attention weights.

Levels can be pyramid levels of one image or, as in the temporal cross-attention of
Dyna-DepthFormer, feature maps of different source frames.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from dyna_geom._checks import check_tensor

__all__ = ["deformable_attention", "DeformableAttention", "normalize_spatial_shapes"]

SpatialShapes = Sequence[tuple[int, int]] | Sequence[Sequence[int]] | torch.Tensor


def normalize_spatial_shapes(spatial_shapes: SpatialShapes) -> list[tuple[int, int]]:
    """Return ``spatial_shapes`` as a list of ``(H_l, W_l)`` Python ints.

    Accepts a list of pairs or an ``(L, 2)`` integer tensor (Deformable DETR's form). A tensor is
    read once on the host; under tracing/export its values become constants.
    """
    if isinstance(spatial_shapes, torch.Tensor):
        if spatial_shapes.dim() != 2 or spatial_shapes.shape[1] != 2:
            raise ValueError(
                f"spatial_shapes must have shape (L, 2), got {tuple(spatial_shapes.shape)}"
            )
        shapes = [(int(h), int(w)) for h, w in spatial_shapes.tolist()]
    else:
        shapes = []
        for s in spatial_shapes:
            if len(s) != 2:
                raise ValueError(f"spatial_shapes entries must be (H, W) pairs, got {s!r}")
            shapes.append((int(s[0]), int(s[1])))
    if len(shapes) == 0:
        raise ValueError("spatial_shapes must name at least one level, got an empty list")
    for h, w in shapes:
        if h <= 0 or w <= 0:
            raise ValueError(f"spatial_shapes must be positive, got {shapes}")
    return shapes


def _compute_dtype(dtype: torch.dtype) -> torch.dtype:
    """float32 for half/bfloat16 inputs, the input dtype for float32/float64."""
    return torch.promote_types(dtype, torch.float32)


def deformable_attention(
    value: torch.Tensor,
    spatial_shapes: SpatialShapes,
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
) -> torch.Tensor:
    r"""Multi-scale deformable attention core: sample values bilinearly and sum them.

    .. math::
        \mathrm{out}(q)_m = \sum_{l=1}^{L}\sum_{k=1}^{P} A_{qmlk}\,
        V_{ml}\!\left(\phi_l(\mathbf{x}_{qmlk})\right)

    where :math:`V_{ml}` is head ``m``'s value map of level ``l`` and :math:`\phi_l` maps unit
    coordinates to the pixels of level ``l``.

    Args:
        value: per-head values of all levels, flattened row-major level after level.
        spatial_shapes: ``[(H_1, W_1), ..., (H_L, W_L)]`` (list or ``(L, 2)`` long tensor),
            with ``sum_l H_l * W_l == value.shape[1]``.
        sampling_locations: ``(x, y)`` in unit coordinates of each level.
        attention_weights: weights of the ``L * P`` samples of every (query, head), already
            normalised (e.g. a softmax over ``L * P``); not re-normalised here.

    Returns:
        the per-head sums concatenated over heads (head ``m`` in channels ``m*D:(m+1)*D``).

    Shape:
        - value: :math:`(B, \sum_l H_l W_l, M, D)`
        - sampling_locations: :math:`(B, N, M, L, P, 2)`
        - attention_weights: :math:`(B, N, M, L, P)`
        - output: :math:`(B, N, M D)`

    Convention:
        - unit coordinates, ``x`` along columns, ``y`` along rows: the centre of pixel
          ``(u, v)`` of level ``l`` is ``((u + 0.5) / W_l, (v + 0.5) / H_l)``; ``(0, 0)`` is the
          top-left corner of the image, ``(1, 1)`` the bottom-right corner. This is
          ``grid_sample(align_corners=False)`` with ``grid = 2 * unit - 1`` (the same choice as
          :data:`dyna_geom.geometry.ALIGN_CORNERS`).
        - bilinear interpolation, zeros outside the map (``padding_mode="zeros"``): a sample
          half a pixel or more outside the border fades to zero; locations far outside
          (including ``inf``) read exactly zero with a zero gradient.
        - dtype: half/bfloat16 inputs are computed in float32 (autocast is disabled inside);
          float32/float64 are kept. The output has the dtype of ``value``.
        - validated: ranks, the relations between the shapes, ``sum H_l W_l``. Not validated:
          finiteness, that the weights sum to one.

    .. note::
        Same formulation as Deformable DETR's ``ms_deform_attn_core_pytorch`` (one
        ``grid_sample`` per level over ``B * M`` value maps); no custom CUDA kernel is needed
        and the graph exports to ONNX (``GridSample``, opset >= 16).

    Example:
        >>> value = torch.arange(6.0).view(1, 6, 1, 1)          # one level 2x3, M = D = 1
        >>> loc = torch.tensor([(2 + 0.5) / 3, (1 + 0.5) / 2]).view(1, 1, 1, 1, 1, 2)
        >>> deformable_attention(value, [(2, 3)], loc, torch.ones(1, 1, 1, 1, 1))
        tensor([[[5.]]])
    """
    check_tensor(value, "value")
    check_tensor(sampling_locations, "sampling_locations")
    check_tensor(attention_weights, "attention_weights")
    shapes = normalize_spatial_shapes(spatial_shapes)
    if value.dim() != 4:
        raise ValueError(f"value must have shape (B, S, M, D), got {tuple(value.shape)}")
    B, S, M, D = value.shape
    L = len(shapes)
    if sampling_locations.dim() != 6 or sampling_locations.shape[-1] != 2:
        raise ValueError(
            "sampling_locations must have shape (B, N, M, L, P, 2), "
            f"got {tuple(sampling_locations.shape)}"
        )
    _, N, Ms, Ls, P, _ = sampling_locations.shape
    if sampling_locations.shape[0] != B or Ms != M or Ls != L:
        raise ValueError(
            f"sampling_locations must have shape (B={B}, N, M={M}, L={L}, P, 2) to match value "
            f"{tuple(value.shape)} and {L} spatial_shapes, got {tuple(sampling_locations.shape)}"
        )
    if tuple(attention_weights.shape) != (B, N, M, L, P):
        raise ValueError(
            f"attention_weights must have shape (B, N, M, L, P) = {(B, N, M, L, P)}, "
            f"got {tuple(attention_weights.shape)}"
        )
    total = sum(h * w for h, w in shapes)
    if total != S:
        raise ValueError(
            f"value.shape[1] must equal sum of H_l * W_l over spatial_shapes {shapes} = {total}, "
            f"got {S}"
        )
    out_dtype = value.dtype
    dtype = _compute_dtype(out_dtype)
    with torch.autocast(device_type=value.device.type, enabled=False):
        return _deformable_attention_core(
            value.to(dtype), shapes, sampling_locations.to(dtype), attention_weights.to(dtype)
        ).to(out_dtype)


def _deformable_attention_core(
    value: torch.Tensor,
    shapes: list[tuple[int, int]],
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
) -> torch.Tensor:
    """Trusting core of :func:`deformable_attention` (shapes already checked)."""
    B, _, M, D = value.shape
    _, N, _, L, P, _ = sampling_locations.shape
    value_levels = value.split([h * w for h, w in shapes], dim=1)
    # unit -> [-1, 1] for align_corners=False. Beyond +-2 every bilinear tap lies outside the
    # map (zeros), so the clamp changes no value; it keeps runaway offsets (even inf) finite
    # for the sampler's integer maths.
    grids = (2.0 * sampling_locations - 1.0).clamp(-2.0, 2.0)
    sampled = []
    for lvl, (h, w) in enumerate(shapes):
        # (B, h*w, M, D) -> (B*M, D, h, w)
        v = value_levels[lvl].permute(0, 2, 3, 1).reshape(B * M, D, h, w)
        # (B, N, M, P, 2) -> (B*M, N, P, 2)
        g = grids[:, :, :, lvl].permute(0, 2, 1, 3, 4).reshape(B * M, N, P, 2)
        sampled.append(
            F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False)
        )  # (B*M, D, N, P)
    stacked = torch.stack(sampled, dim=3).reshape(B * M, D, N, L * P)
    weights = attention_weights.permute(0, 2, 1, 3, 4).reshape(B * M, 1, N, L * P)
    out = (stacked * weights).sum(-1)  # (B*M, D, N)
    return out.reshape(B, M * D, N).transpose(1, 2)


class DeformableAttention(nn.Module):
    r"""Multi-scale deformable attention module (Deformable DETR's ``MSDeformAttn``).

    Each query predicts, for every head ``m``, level ``l`` and point ``k``, an offset
    :math:`\Delta p_{mlk}` in pixels of level ``l`` around its reference point and a weight
    :math:`A_{mlk}` (softmax over the ``L * P`` samples of a head); the values are a linear
    projection of the input, split in ``M`` heads of ``C / M`` channels, and the heads are
    concatenated and projected back (equation (10) of the paper).

    Args:
        embed_dim: ``C``, channels of queries, values and output; divisible by ``num_heads``.
        num_heads: ``M``.
        num_levels: ``L``, number of value maps.
        num_points: ``P``, samples per head and level.

    Shape:
        - query: :math:`(B, N, C)`
        - reference_points: :math:`(B, N, L, 2)` unit ``(x, y)`` per level (or
          :math:`(B, N, 2)`, the same for all levels)
        - value: :math:`(B, \sum_l H_l W_l, C)`
        - value_valid: optional :math:`(B, \sum_l H_l W_l)` bool, ``False`` = padding (value
          zeroed before sampling)
        - reference_valid: optional :math:`(B, N, L)` or :math:`(B, N)` bool; a ``False``
          (query, level) contributes nothing (its attention weights are zeroed, the remaining
          levels are not re-normalised), a query with no valid level outputs the output
          projection's bias.
        - output: :math:`(B, N, C)`

    Convention:
        unit coordinates as :func:`deformable_attention` (pixel centre ``(u + 0.5) / W_l``);
        offsets are in pixels of their level and divided by ``(W_l, H_l)``.
        Initialisation as Deformable DETR: offset weights zero, offset bias puts head ``m``'s
        points along the direction ``2 pi m / M`` at 1..P pixels (max-norm 1 per step),
        attention weights and bias zero (uniform weights), Xavier-uniform value/output
        projections with zero bias.

    Example:
        >>> attn = DeformableAttention(16, num_heads=4, num_levels=2, num_points=2)
        >>> value = torch.rand(1, 6 * 8 + 3 * 4, 16)
        >>> out = attn(torch.rand(1, 5, 16), torch.rand(1, 5, 2, 2), value, [(6, 8), (3, 4)])
        >>> out.shape
        torch.Size([1, 5, 16])
    """

    def __init__(
        self, embed_dim: int, num_heads: int = 8, num_levels: int = 1, num_points: int = 4
    ) -> None:
        super().__init__()
        if embed_dim % num_heads != 0:
            raise ValueError(
                f"embed_dim must be divisible by num_heads, got {embed_dim} and {num_heads}"
            )
        if min(num_heads, num_levels, num_points) < 1:
            raise ValueError(
                "num_heads, num_levels and num_points must be >= 1, got "
                f"{num_heads}, {num_levels}, {num_points}"
            )
        self.embed_dim = embed_dim
        self.num_heads = num_heads
        self.num_levels = num_levels
        self.num_points = num_points
        self.sampling_offsets = nn.Linear(embed_dim, num_heads * num_levels * num_points * 2)
        self.attention_weights = nn.Linear(embed_dim, num_heads * num_levels * num_points)
        self.value_proj = nn.Linear(embed_dim, embed_dim)
        self.output_proj = nn.Linear(embed_dim, embed_dim)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Deformable DETR initialisation (see the class docstring)."""
        M, L, P = self.num_heads, self.num_levels, self.num_points
        nn.init.zeros_(self.sampling_offsets.weight)
        thetas = torch.arange(M, dtype=torch.float64) * (2.0 * math.pi / M)
        grid = torch.stack([thetas.cos(), thetas.sin()], -1)  # (M, 2)
        grid = grid / grid.abs().max(-1, keepdim=True).values
        grid = grid.view(M, 1, 1, 2).repeat(1, L, P, 1)
        grid = grid * torch.arange(1, P + 1, dtype=torch.float64).view(1, 1, P, 1)
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(grid.reshape(-1).to(self.sampling_offsets.bias))
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        nn.init.xavier_uniform_(self.value_proj.weight)
        nn.init.zeros_(self.value_proj.bias)
        nn.init.xavier_uniform_(self.output_proj.weight)
        nn.init.zeros_(self.output_proj.bias)

    def extra_repr(self) -> str:
        return (
            f"embed_dim={self.embed_dim}, num_heads={self.num_heads}, "
            f"num_levels={self.num_levels}, num_points={self.num_points}"
        )

    def sampling(
        self, query: torch.Tensor, reference_points: torch.Tensor, shapes: list[tuple[int, int]]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Sampling locations ``(B, N, M, L, P, 2)`` and softmax weights ``(B, N, M, L, P)``."""
        B, N, _ = query.shape
        M, L, P = self.num_heads, self.num_levels, self.num_points
        offsets = self.sampling_offsets(query).view(B, N, M, L, P, 2)
        size_xy = torch.tensor(
            [[w, h] for h, w in shapes], dtype=offsets.dtype, device=offsets.device
        )  # (L, 2) as (W_l, H_l)
        locations = reference_points[:, :, None, :, None, :] + offsets / size_xy[:, None, :]
        weights = self.attention_weights(query).view(B, N, M, L * P).softmax(-1)
        return locations, weights.view(B, N, M, L, P)

    def forward(
        self,
        query: torch.Tensor,
        reference_points: torch.Tensor,
        value: torch.Tensor,
        spatial_shapes: SpatialShapes,
        value_valid: torch.Tensor | None = None,
        reference_valid: torch.Tensor | None = None,
    ) -> torch.Tensor:
        check_tensor(query, "query")
        check_tensor(reference_points, "reference_points")
        check_tensor(value, "value")
        shapes = normalize_spatial_shapes(spatial_shapes)
        C, M, L = self.embed_dim, self.num_heads, self.num_levels
        if query.dim() != 3 or query.shape[-1] != C:
            raise ValueError(f"query must have shape (B, N, {C}), got {tuple(query.shape)}")
        B, N, _ = query.shape
        if len(shapes) != L:
            raise ValueError(f"spatial_shapes must list num_levels={L} levels, got {shapes}")
        if reference_points.dim() == 3:
            reference_points = reference_points[:, :, None, :].expand(B, N, L, 2)
        if tuple(reference_points.shape) != (B, N, L, 2):
            raise ValueError(
                f"reference_points must have shape (B, N, L, 2) = {(B, N, L, 2)}, "
                f"got {tuple(reference_points.shape)}"
            )
        S = sum(h * w for h, w in shapes)
        if tuple(value.shape) != (B, S, C):
            raise ValueError(
                f"value must have shape (B, sum H_l*W_l, C) = {(B, S, C)}, got {tuple(value.shape)}"
            )
        v = self.value_proj(value)
        if value_valid is not None:
            if tuple(value_valid.shape) != (B, S):
                raise ValueError(
                    f"value_valid must have shape (B, S) = {(B, S)}, got {tuple(value_valid.shape)}"
                )
            v = v * value_valid[..., None].to(v.dtype)
        v = v.view(B, S, M, C // M)
        locations, weights = self.sampling(query, reference_points, shapes)
        if reference_valid is not None:
            if reference_valid.dim() == 2:
                reference_valid = reference_valid[:, :, None].expand(B, N, L)
            if tuple(reference_valid.shape) != (B, N, L):
                raise ValueError(
                    f"reference_valid must have shape (B, N, L) = {(B, N, L)}, "
                    f"got {tuple(reference_valid.shape)}"
                )
            weights = weights * reference_valid[:, :, None, :, None].to(weights.dtype)
        out = deformable_attention(v, shapes, locations, weights)
        return self.output_proj(out)
