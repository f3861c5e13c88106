"""Direct photometric pose alignment: the ego-motion that best explains a source image, given
the target's depth.

:func:`align_pose` minimises a robust photometric error over the six parameters of
``src_T_tgt`` with batched Levenberg-Marquardt on se(3), coarse to fine over an image pyramid,
with analytic Jacobians (forward-compositional: the source image's gradients are resampled at
the warped pixels). It is the direct image alignment of DSO / LSD-SLAM and of the inverse
compositional family (Baker & Matthews 2004; Lv et al. 2019), as a differentiable batched layer.
No peer library has one: Kornia has feature-based pose only.

Convention:
    - the warp of :func:`dyna_geom.warping.warp`: target pixel ``p`` with depth ``D_t(p)``
      back-projects to ``X_t``, lands at ``X_s = R X_t + t`` and samples the source at
      ``proj(K X_s)`` (bilinear, ``align_corners=False``, integer pixel centres);
    - the update is a left increment ``src_T_tgt <- [Exp(phi) | rho] src_T_tgt`` with
      ``xi = (rho, phi)``, translation first;
    - the cost is the mean Huber penalty of the per-channel residual
      ``I_s(proj(K X_s)) - I_t(p)`` over the pixels that are valid (in front of the source
      camera, inside the source image, ``valid`` and ``weights > 0``), weighted by ``weights``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import TypeVar

import torch
import torch.nn.functional as F

from dyna_geom._checks import (
    check_bchw,
    check_finite,
    check_intrinsics,
    check_pose,
    check_same_batch,
    check_same_hw,
)
from dyna_geom.geometry import (
    _GRID_LIMIT,
    ALIGN_CORNERS,
    _compose,
    _homogeneous_pixels,
    _rays,
    _so3_exp,
    scale_intrinsics,
)

__all__ = ["AlignmentInfo", "align_pose", "LENGTH_SEARCH"]

_EPS = 1e-3  # smallest source depth in front of the camera (as warp)

LENGTH_SEARCH: tuple[float, ...] = (1.0, *(2.0 ** (k / 6) for k in range(-6, 7) if k != 0))
"""The default ``length_search`` of :func:`align_pose`: 1 first (it wins ties), then the factors
``2^(k/6)`` from 0.5 to 2 (steps of 12 %)."""

_ROTATION_FIRST = 5  # rotation-only iterations after the length search, at the coarsest level


@dataclass
class AlignmentInfo:
    """What :func:`align_pose` did, per batch item.

    Attributes:
        cost: ``(B,)`` the final robust cost at the finest level.
        initial_cost: ``(B,)`` the cost of the initial pose at the finest level.
        iterations: ``(B,)`` int64, iterations spent on the item over all levels (accepted and
            rejected steps; none after it converged).
        converged: ``(B,)`` bool: the stopping rule fired at the finest level. False for an
            item with too few valid or textured pixels (it keeps its initial pose).
        valid_fraction: ``(B,)`` the fraction of target pixels used at the final pose.
        history: one ``(iterations + 1, B)`` tensor per level, coarsest first: the cost of the
            current (accepted) pose after each iteration (the coarsest from the pose after the
            length search, see ``length_search``); it never rises.
    """

    cost: torch.Tensor
    initial_cost: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor
    valid_fraction: torch.Tensor
    history: list[torch.Tensor]


@dataclass
class _Linearisation:
    """The cost at one pose and what a Gauss-Newton step needs there."""

    cost: torch.Tensor  # (B,)
    hessian: torch.Tensor | None  # (B, 6, 6); None where only the cost was asked for
    gradient: torch.Tensor | None  # (B, 6)
    count: torch.Tensor  # (B,) weight mass of the valid pixels
    trace: torch.Tensor  # (B,) trace of the Hessian (0: no texture, or not computed)


@dataclass
class _Level:
    """One pyramid level of the plain (reference) path: target values, source stack, rays and
    per-pixel weights, flattened. It keeps the autograd graph (``differentiable=True``)."""

    image_tgt: torch.Tensor  # (B, C, N)
    stack_src: torch.Tensor  # (B, 3C, h, w): the source and its x, y gradients (forward)
    jacobian_tgt: torch.Tensor | None  # (B, 6, C*N): the target's Jacobian (inverse)
    points_tgt: torch.Tensor  # (B, 3, N)
    weights: torch.Tensor  # (B, 1, N)
    K: torch.Tensor  # (B, 3, 3)
    N: torch.Tensor  # (3, 3) pixel -> grid normalisation
    size: tuple[int, int]
    jsq: torch.Tensor | None = None  # (B, 1, C*N): |J|^2 per sample (inverse, with a subset)
    subset: torch.Tensor | None = None  # (B, 1, C*M): the Hessian's samples (inverse)

    @property
    def inverse(self) -> bool:
        return self.jacobian_tgt is not None

    def linearise(
        self, src_T_tgt: torch.Tensor, delta: float, hessian: bool, trace: bool = False
    ) -> _Linearisation:
        return _linearise(self, src_T_tgt, delta)

    def repeat(self, n: int) -> _Level:
        return _repeat_fields(self, n, ("N", "size"))


@dataclass
class _FastLevel:
    """One pyramid level of the fast inverse-compositional path (no autograd graph).

    The projection ``N K [R | t]`` is one batched matmul on the target points; the Jacobian of
    the target image is fixed, so that ``J^T W r`` is one ``(1, CN) x (CN, 6)`` product per
    item. ``J^T W J`` is formed on a fixed subset of the samples (:func:`_hessian_subset`)
    and scaled to the trace of the full product, which is exact (``jsq``: ``|J|^2`` of every
    sample). Built and evaluated in chunks of items whose samples fit in cache (:data:`_CHUNK`).
    """

    image_tgt: torch.Tensor  # (B, C, N)
    image_src: torch.Tensor  # (B, C, h, w)
    points_tgt: torch.Tensor  # (B, 3, N)
    jacobian: torch.Tensor  # (B, 6, C*N): the target's Jacobian
    jsq: torch.Tensor  # (B, 1, C*N): |J|^2 of every sample
    subset: torch.Tensor | None  # (B, 1, C*M) int64: the Hessian's samples (None: all)
    jacobian_subset: torch.Tensor  # (B, 6, C*M): their columns of ``jacobian``
    jsq_subset: torch.Tensor  # (B, 1, C*M)
    weights: torch.Tensor  # (B, 1, N)
    NK: torch.Tensor  # (B, 3, 3): pixel -> grid normalisation times K
    size: tuple[int, int]

    inverse = True

    def linearise(
        self, src_T_tgt: torch.Tensor, delta: float, hessian: bool, trace: bool = False
    ) -> _Linearisation:
        return _linearise_fast(self, src_T_tgt, delta, hessian, trace)

    def repeat(self, n: int) -> _FastLevel:
        return _repeat_fields(self, n, ("size",))


_AnyLevel = _Level | _FastLevel
_L = TypeVar("_L", _Level, _FastLevel)


def _repeat_fields(lv: _L, n: int, keep: tuple[str, ...]) -> _L:
    """``lv`` with every tensor field's batch repeated ``n`` times (item ``b`` of copy ``j`` at
    ``j * B + b``), except the fields in ``keep``."""
    out = {}
    for f in fields(lv):
        x = getattr(lv, f.name)
        if f.name in keep or x is None:
            out[f.name] = x
        else:
            out[f.name] = x.repeat(n, *([1] * (x.dim() - 1)))
    return type(lv)(**out)


def _image_gradients(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Central differences ``(x[u+1] - x[u-1]) / 2`` in u and v, replicate-padded: Kornia's
    ``spatial_gradient(x, mode="diff", normalized=True)`` without the convolution."""
    p = F.pad(x, (1, 1, 1, 1), mode="replicate")
    gx = 0.5 * (p[..., 1:-1, 2:] - p[..., 1:-1, :-2])
    gy = 0.5 * (p[..., 2:, 1:-1] - p[..., :-2, 1:-1])
    return gx, gy


_Down = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]
"""One pyramid level's target, source, weights, depth and K."""


def _pooled(x: torch.Tensor) -> torch.Tensor:
    """2x2 average (``avg_pool2d(x, 2)`` for even sizes, summed in two strided passes)."""
    y = x[..., 0::2, :] + x[..., 1::2, :]
    return (y[..., 0::2] + y[..., 1::2]).mul_(0.25)


def _pyramid(
    image_tgt: torch.Tensor,
    image_src: torch.Tensor,
    depth_tgt: torch.Tensor,
    K: torch.Tensor,
    weights: torch.Tensor,
    levels: int,
) -> list[_Down]:
    """The area-averaged pyramid, finest first: ``(target, source, weights, depth, K)`` per
    level. Level ``k`` is ``2^k`` times smaller; where ``2^k`` divides both sizes it is built
    from level ``k - 1`` by a 2x2 average (the same area average), otherwise from the finest
    level by ``F.interpolate(mode="area")``."""
    H, W = image_tgt.shape[-2:]
    full = [image_tgt, image_src, weights, (weights > 0).to(weights.dtype), depth_tgt]
    stack = full
    out: list[_Down] = [(image_tgt, image_src, weights, depth_tgt, K)]
    for k in range(1, levels):
        h, w = max(H >> k, 1), max(W >> k, 1)
        if H % (1 << k) == 0 and W % (1 << k) == 0 and stack[0].shape[-2:] == (2 * h, 2 * w):
            stack = [_pooled(x) for x in stack]
        else:
            stack = [F.interpolate(x, size=(h, w), mode="area") for x in full]
        tgt, src, wts, inside, depth = stack
        # a coarse pixel is valid only where all the fine pixels it covers are
        wts = torch.where(inside > 0.999, wts, torch.zeros_like(wts))
        out.append((tgt, src, wts, depth, scale_intrinsics(K, w / W, h / H)))
    return out


def _normalisation(h: int, w: int, like: torch.Tensor) -> torch.Tensor:
    """``(3, 3)`` pixel -> ``grid_sample`` grid map (``align_corners=False``)."""
    return torch.tensor(
        [[2.0 / w, 0.0, 1.0 / w - 1.0], [0.0, 2.0 / h, 1.0 / h - 1.0], [0.0, 0.0, 1.0]],
        device=like.device,
        dtype=like.dtype,
    )


def _pyramid_level(
    image_tgt: torch.Tensor,
    image_src: torch.Tensor,
    depth_tgt: torch.Tensor,
    K: torch.Tensor,
    weights: torch.Tensor,
    level: int,
    inverse: bool,
    fast: bool = False,
) -> _AnyLevel:
    """Level ``level`` of the pyramid of these inputs, as the solver's level object."""
    down = _pyramid(image_tgt, image_src, depth_tgt, K, weights, level + 1)[level]
    return _build_level(*down, inverse, fast)


def _build_level(
    tgt: torch.Tensor,
    src: torch.Tensor,
    wts: torch.Tensor,
    depth: torch.Tensor,
    K_l: torch.Tensor,
    inverse: bool,
    fast: bool,
) -> _AnyLevel:
    (B, C, h, w), n = src.shape, src.shape[-2] * src.shape[-1]
    points = _rays(K_l, h, w) * depth.reshape(B, 1, n)
    norm = _normalisation(h, w, K_l)
    gx, gy = _image_gradients(tgt if inverse else src)
    if not inverse:
        stack = torch.cat((src, gx, gy), 1)
        return _Level(tgt.reshape(B, C, n), stack, None, points, wts.reshape(B, 1, n), K_l, norm, (h, w))  # fmt: skip
    uv = _homogeneous_pixels(h, w, K_l.device, K_l.dtype)[..., :2].transpose(1, 2)
    z = points[:, 2:].clamp(min=_EPS)
    gx, gy = gx.reshape(B, C, n), gy.reshape(B, C, n)
    if not fast:
        J = _jacobian(points, uv, z, K_l, gx, gy).view(B, 6, C * n)
        jsq = J.square().sum(1, keepdim=True)  # (B, 1, CN)
        subset = _hessian_subset(jsq.detach().view(B, C, n), wts.detach())
        return _Level(tgt.reshape(B, C, n), src, J, points, wts.reshape(B, 1, n), K_l, norm, (h, w), jsq, subset)  # fmt: skip
    J = torch.empty(B, 6, C, n, device=K_l.device, dtype=K_l.dtype)
    jsq = torch.empty(B, 1, C * n, device=K_l.device, dtype=K_l.dtype)
    step = max(1, _CHUNK // (C * n))
    for b0 in range(0, B, step):  # in chunks of items, as the linearisation
        b = slice(b0, min(b0 + step, B))
        _jacobian(points[b], uv, z[b], K_l[b], gx[b], gy[b], out=J[b])
        torch.sum(J[b].view(-1, 6, C * n).square(), 1, keepdim=True, out=jsq[b])
    J = J.view(B, 6, C * n)
    subset = _hessian_subset(jsq.view(B, C, n), wts)
    J_sub, jsq_sub = J, jsq
    if subset is not None:
        J_sub = torch.gather(J, 2, subset.expand(B, 6, subset.shape[-1]))
        jsq_sub = torch.gather(jsq, 2, subset)
    return _FastLevel(
        tgt.reshape(B, C, n).contiguous(),
        src.contiguous(),
        points,
        J,
        jsq,
        subset,
        J_sub,
        jsq_sub,
        wts.reshape(B, 1, n),
        torch.matmul(norm, K_l),
        (h, w),
    )


_SUBSET_PIXELS = 768  # the Hessian's subset keeps at least this many pixels per item


def _hessian_subset(jsq: torch.Tensor, wts: torch.Tensor) -> torch.Tensor | None:
    """The samples whose ``J^T W J`` stands for the level's: in every ``s x s`` block of
    pixels, the pixel of largest ``weight * sum_c |J_c|^2`` (the first on ties), all channels;
    ``s`` the largest power of two that divides both sizes and keeps at least
    :data:`_SUBSET_PIXELS` pixels. ``None``: ``s = 1`` (every sample).

    Returns ``(B, 1, C*M)`` int64 indices into the flattened samples ``(C, N)``.
    """
    B, C, n = jsq.shape
    h, w = wts.shape[-2:]
    s = 1
    while h % (2 * s) == 0 and w % (2 * s) == 0 and (h // (2 * s)) * (w // (2 * s)) >= _SUBSET_PIXELS:  # fmt: skip
        s *= 2
    if s == 1:
        return None
    energy = (jsq.sum(1, keepdim=True) * wts.reshape(B, 1, n)).view(B, h // s, s, w // s, s)
    energy = energy.permute(0, 1, 3, 2, 4).reshape(B, h // s, w // s, s * s)
    pick = energy.argmax(-1)  # (B, h/s, w/s): position inside the block
    rows = torch.arange(h // s, device=jsq.device)[:, None] * s + pick // s
    cols = torch.arange(w // s, device=jsq.device)[None, :] * s + pick % s
    index = (rows * w + cols).view(B, 1, -1)
    channels = torch.arange(C, device=jsq.device).view(1, C, 1) * n
    return (index + channels).view(B, 1, -1)


def _huber(r: torch.Tensor, delta: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Huber penalty and its IRLS weight ``rho'(r) / r`` of residuals ``r``."""
    a = r.abs()
    quadratic = a <= delta
    penalty = torch.where(quadratic, 0.5 * r * r, delta * (a - 0.5 * delta))
    return penalty, delta / a.clamp(min=delta)  # 1 exactly where |r| <= delta


def _linearise(lv: _Level, src_T_tgt: torch.Tensor, delta: float) -> _Linearisation:
    """Warp at ``src_T_tgt``; the robust cost, the IRLS Hessian ``J^T W J`` and ``J^T W r``
    (the plain path: every quantity built from scratch, autograd-friendly)."""
    B, C, n = lv.image_tgt.shape
    h, w = lv.size
    X = torch.matmul(src_T_tgt[:, :3, :3], lv.points_tgt) + src_T_tgt[:, :3, 3:]  # (B, 3, N)
    z = X[:, 2:3]
    zc = z.clamp(min=_EPS)
    p = torch.matmul(lv.K, X) / zc  # (B, 3, N); row 2 is z / zc
    uv = p[:, :2]
    grid = torch.matmul(lv.N[:2, :2], uv) + lv.N[:2, 2:]
    inside = (z > _EPS) & (grid.abs() <= 1.0).all(1, keepdim=True)
    grid = grid.clamp(-_GRID_LIMIT, _GRID_LIMIT).transpose(1, 2).reshape(B, h, w, 2)
    sampled = F.grid_sample(
        lv.stack_src, grid, mode="bilinear", padding_mode="border", align_corners=ALIGN_CORNERS
    ).reshape(B, -1, C, n)
    r = sampled[:, 0] - lv.image_tgt  # (B, C, N)
    weight_px = lv.weights * inside.to(r.dtype)  # (B, 1, N)
    penalty, irls = _huber(r, delta)
    count = weight_px.sum((1, 2)) * C
    norm = count.clamp(min=1e-12)
    cost = (penalty * weight_px).sum((1, 2)) / norm
    if lv.jacobian_tgt is None:
        J = _jacobian(X, uv, zc, lv.K, sampled[:, 1], sampled[:, 2]).reshape(B, 6, C * n)
    else:
        J = lv.jacobian_tgt
    Wr = (irls * weight_px).reshape(B, 1, C * n)
    gradient = torch.bmm(J, (Wr * r.reshape(B, 1, C * n)).transpose(1, 2))[..., 0] / norm[:, None]
    if lv.subset is None:
        hessian = torch.bmm(J * Wr, J.transpose(1, 2)) / norm[:, None, None]
    else:  # the subset's J^T W J scaled to the exact trace (as the fast path)
        assert lv.jsq is not None
        J_sub = torch.gather(J, 2, lv.subset.expand(B, 6, lv.subset.shape[-1]))
        W_sub = torch.gather(Wr, 2, lv.subset)
        trace = (lv.jsq * Wr).sum((1, 2)) / norm
        trace_sub = (torch.gather(lv.jsq, 2, lv.subset) * W_sub).sum((1, 2))
        hessian = torch.bmm(J_sub * W_sub, J_sub.transpose(1, 2))
        hessian = hessian * (trace / trace_sub.clamp(min=1e-30))[:, None, None]
    trace = torch.diagonal(hessian, dim1=1, dim2=2).sum(1)
    return _Linearisation(cost, hessian, gradient, count, trace)


def _linearise_fast(
    lv: _FastLevel, src_T_tgt: torch.Tensor, delta: float, hessian: bool, trace: bool = False
) -> _Linearisation:
    """:func:`_linearise` on a :class:`_FastLevel`, in chunks of items whose samples fit in
    cache (:data:`_CHUNK`): the same cost and ``J^T W r``, and ``J^T W J`` on the level's
    subset of samples scaled to the exact trace (the plain path's, which forms it the same
    way); ``hessian=False``: the cost only, and the trace if ``trace`` (else zeros)."""
    B, C, n = lv.image_tgt.shape
    A = torch.matmul(lv.NK, src_T_tgt[:, :3])  # (B, 3, 4): pixel grid of N K [R | t]
    step = max(1, _CHUNK // (C * n))
    parts = [
        _chunk_fast(lv, A, delta, hessian, hessian or trace, b, min(b + step, B))
        for b in range(0, B, step)
    ]
    cost, count, tr, gradient, H = (torch.cat(x) if x[0] is not None else None for x in zip(*parts))
    assert cost is not None and count is not None
    norm = count.clamp(min=1e-12)
    cost, trace_ = cost / norm, (torch.zeros_like(cost) if tr is None else tr / norm)
    if gradient is None or H is None:
        return _Linearisation(cost, None, None, count, trace_)
    if lv.subset is None:
        H = H / norm[:, None, None]
    else:  # scaled to the exact trace (H carries the subset's trace on its last row)
        H = H[:, :6] * (trace_ / H[:, 6, 0].clamp(min=1e-30))[:, None, None]
    return _Linearisation(cost, H, gradient / norm[:, None], count, trace_)


_CHUNK = 1 << 17  # samples (C * N * items) per chunk of :func:`_linearise_fast`


def _chunk_fast(
    lv: _FastLevel, A: torch.Tensor, delta: float, hessian: bool, trace: bool, b0: int, b1: int
) -> tuple[torch.Tensor | None, ...]:
    """Items ``b0:b1`` of :func:`_linearise_fast`, unnormalised: cost, count, trace (``None``
    unless ``trace``), and (``None`` for the cost only) ``J^T W r`` and ``J^T W J`` (with the
    subset's trace below it)."""
    _, C, n = lv.image_tgt.shape
    B = b1 - b0
    A = A[b0:b1]
    g = torch.baddbmm(A[..., 3:], A[..., :3], lv.points_tgt[b0:b1])  # (B, 3, N)
    z = g[:, 2:]
    grid = g[:, :2].div_(z.clamp(min=_EPS))
    inside = (z > _EPS) & (grid.abs().amax(1, keepdim=True) <= 1.0)  # (B, 1, N)
    grid = grid.clamp_(-_GRID_LIMIT, _GRID_LIMIT).transpose(1, 2).unflatten(1, lv.size)
    sampled = F.grid_sample(
        lv.image_src[b0:b1],
        grid,
        mode="bilinear",
        padding_mode="border",
        align_corners=ALIGN_CORNERS,
    )
    r = sampled.view(B, C, n).sub_(lv.image_tgt[b0:b1])
    weight_px = lv.weights[b0:b1] * inside  # (B, 1, N)
    a = r.abs()
    a_in = a.clamp(max=delta)
    # Huber: a_in (a - a_in / 2), i.e. 0.5 a^2 inside delta, delta (a - delta / 2) outside
    penalty = torch.add(a, a_in, alpha=-0.5).mul_(a_in)
    count = weight_px.sum((1, 2)) * C
    cost = torch.bmm(weight_px, penalty.transpose(1, 2)).sum((1, 2))  # (1, N) x (N, C)
    if not trace:
        return cost, count, None, None, None
    W = torch.div(weight_px * delta, a.clamp_(min=delta)).view(B, 1, C * n)  # IRLS weights
    tr = torch.bmm(W, lv.jsq[b0:b1].transpose(1, 2)).view(B)
    if not hessian:
        return cost, count, tr, None, None
    # (1, CN) x (CN, 6) with the Jacobian as a transposed view: a fast GEMM shape
    J = lv.jacobian[b0:b1]
    gradient = torch.bmm(r.view(B, 1, C * n).mul_(W), J.transpose(1, 2)).view(B, 6)
    J_sub = lv.jacobian_subset[b0:b1]
    if lv.subset is None:
        return cost, count, tr, gradient, torch.bmm(J_sub * W, J_sub.transpose(1, 2))
    W_sub = torch.gather(W, 2, lv.subset[b0:b1])
    H = torch.bmm(J_sub * W_sub, J_sub.transpose(1, 2))
    trace_sub = torch.bmm(W_sub, lv.jsq_subset[b0:b1].transpose(1, 2)).view(B, 1, 1)
    return cost, count, tr, gradient, torch.cat((H, trace_sub.expand(B, 1, 6)), 1)


def _jacobian(
    X: torch.Tensor,
    uv: torch.Tensor,
    z: torch.Tensor,
    K: torch.Tensor,
    gx: torch.Tensor,
    gy: torch.Tensor,
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """``d I_s(proj(K X_s)) / d xi`` ``(B, 6, C, N)`` for the left increment ``xi = (rho, phi)``
    (written into the first six rows of ``out`` ``(B, >= 6, C, N)`` if given).

    ``d uv / d X_s = (K[:2] - uv e_z^T) / z`` chained with the image gradients ``gx, gy``
    ``(B, C, N)`` gives ``a = d I / d X_s``; ``d X_s / d xi = [I | -[X_s]x]``, so the rotation
    block is ``X_s x a``.
    """
    row_u = (K[:, 0, :, None] - uv[:, :1] * _E_Z.to(uv)) / z  # (B, 3, N)
    row_v = (K[:, 1, :, None] - uv[:, 1:] * _E_Z.to(uv)) / z
    ax, ay, az = (gx * row_u[:, k : k + 1] + gy * row_v[:, k : k + 1] for k in range(3))
    x, y, zz = X[:, 0:1], X[:, 1:2], X[:, 2:3]
    if out is None:
        return torch.stack((ax, ay, az, y * az - zz * ay, zz * ax - x * az, x * ay - y * ax), 1)
    out[:, 0], out[:, 1], out[:, 2] = ax, ay, az
    torch.sub(y * az, zz * ay, out=out[:, 3])
    torch.sub(zz * ax, x * az, out=out[:, 4])
    torch.sub(x * ay, y * ax, out=out[:, 5])
    return out


_E_Z = torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1)


def _increment(xi: torch.Tensor) -> torch.Tensor:
    """``[Exp(phi) | rho]`` ``(B, 4, 4)`` of steps ``xi = (rho, phi)`` ``(B, 6)``."""
    return _compose(_so3_exp(xi[:, 3:]), xi[:, :3])


def _increment_inverse(xi: torch.Tensor) -> torch.Tensor:
    """The inverse ``[R^T | -R^T rho]`` of :func:`_increment`, with ``R^T = Exp(-phi)``."""
    R_t = _so3_exp(-xi[:, 3:])
    return _compose(R_t, -torch.matmul(R_t, xi[:, :3, None])[..., 0])


def _solve(lin: _Linearisation, damping: torch.Tensor, basis: torch.Tensor | None) -> torch.Tensor:
    """The Levenberg-Marquardt step ``-(H + lambda diag(H))^-1 g`` in float64, restricted to
    the span of ``basis`` ``(B, 6, k)`` (``None``: all six directions): ``xi = basis eta``."""
    assert lin.hessian is not None and lin.gradient is not None
    H, g = lin.hessian.double(), lin.gradient.double()[..., None]
    if basis is not None:
        Bm = basis.double()
        H, g = Bm.transpose(1, 2) @ H @ Bm, Bm.transpose(1, 2) @ g
    diag = torch.diagonal(H, dim1=1, dim2=2)
    scale = diag.amax(1, keepdim=True).clamp(min=1e-30)
    A = H + torch.diag_embed(damping.double()[:, None] * diag + 1e-9 * scale)
    eta = -torch.linalg.solve_ex(A, g)[0]  # no error check (A is regularised): no host read
    if basis is not None:
        eta = Bm @ eta
    return eta[..., 0].to(lin.gradient.dtype)


def _basis(pose: torch.Tensor, translation: str, inverse: bool) -> torch.Tensor | None:
    """The free directions ``(B, 6, k)`` of the increment: all six (``None``), the rotation
    only, or the rotation and the translation along its current direction (``"speed"``)."""
    if translation == "full":
        return None
    B = pose.shape[0]
    eye = torch.eye(6, device=pose.device, dtype=pose.dtype).expand(B, 6, 6)
    if translation == "none":
        return eye[:, :, 3:]
    t = pose[:, :3, 3]
    if inverse:  # the increment's rho lives in the target frame
        t = torch.matmul(pose[:, :3, :3].transpose(1, 2), t[..., None])[..., 0]
    norm = t.norm(dim=1, keepdim=True)
    forward = torch.zeros_like(t)
    forward[:, 2] = 1.0
    direction = torch.where(norm > 1e-9, t / norm.clamp(min=1e-12), forward)
    column = torch.cat((direction, torch.zeros_like(direction)), 1)[..., None]
    return torch.cat((column, eye[:, :, 3:]), 2)


def _where(mask: torch.Tensor, a: _Linearisation, b: _Linearisation) -> _Linearisation:
    """Per item, ``a`` where ``mask`` else ``b``; a cost-only ``a`` keeps ``b``'s Hessian and
    gradient (the caller solves no further step from it)."""
    m1, m2 = mask, mask[:, None]
    hessian, gradient = b.hessian, b.gradient
    if a.hessian is not None and a.gradient is not None:
        assert b.hessian is not None and b.gradient is not None
        hessian = torch.where(m2[:, :, None], a.hessian, b.hessian)
        gradient = torch.where(m2, a.gradient, b.gradient)
    return _Linearisation(
        torch.where(m1, a.cost, b.cost),
        hessian,
        gradient,
        torch.where(m1, a.count, b.count),
        torch.where(m1, a.trace, b.trace),
    )


def _align_level(
    lv: _AnyLevel,
    pose: torch.Tensor,
    active: torch.Tensor,
    iterations: int,
    delta: float,
    step_tol: float,
    cost_tol: float,
    translation_scale: torch.Tensor,
    translation: str,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[torch.Tensor], _Linearisation]:
    """LM iterations at one level; returns the pose, the items that converged, the iterations
    spent per item, the cost history and the linearisation at the returned pose (its Hessian
    may be stale: only its cost and count are for use)."""
    B = pose.shape[0]
    lin = lv.linearise(pose, delta, iterations > 0)
    damping = torch.full((B,), 1e-4, device=pose.device, dtype=pose.dtype)
    done = ~active
    spent = torch.zeros(B, dtype=torch.long, device=pose.device)
    history = [lin.cost]
    for i in range(iterations):
        xi = _solve(lin, damping, _basis(pose, translation, lv.inverse))
        if not lv.inverse:  # forward compositional: src_T_tgt <- inc(xi) src_T_tgt
            candidate = torch.matmul(_increment(xi), pose)
        else:  # inverse compositional: src_T_tgt <- src_T_tgt inc(-xi)^-1
            candidate = torch.matmul(pose, _increment_inverse(-xi))
        trial = lv.linearise(candidate, delta, i + 1 < iterations)  # the last: its cost only
        accept = (
            (trial.cost < lin.cost) & (trial.count >= 0.5 * lin.count) & (trial.count > 0) & ~done
        )
        small = (xi[:, 3:].norm(dim=1) < step_tol) & (
            xi[:, :3].norm(dim=1) < step_tol * translation_scale
        )
        # flat: the step changed the cost by less than cost_tol, or the quadratic model
        # promised less (-g.xi - xi^T H xi / 2: nothing left to gain from this point)
        assert lin.hessian is not None and lin.gradient is not None
        promised = -(lin.gradient * xi).sum(1) - 0.5 * (
            xi[:, None, :] @ lin.hessian @ xi[:, :, None]
        ).view(B)
        tol = cost_tol * lin.cost.clamp(min=1e-12)
        flat = ((lin.cost - trial.cost).abs() <= tol) | (promised <= tol)
        spent = spent + (~done).long()
        pose = torch.where(accept[:, None, None], candidate, pose)
        lin = _where(accept, trial, lin)
        damping = torch.where(accept, damping * 0.3, damping * 8.0).clamp(1e-8, 1e8)
        done = done | ((small | flat) & ~done) | (damping >= 1e8)
        history.append(lin.cost)
        if pose.device.type == "cpu" and bool(done.all()):  # a host read, but no device sync
            break
    return pose, done & active, spent, history, lin


def _align_hypotheses(
    lv: _AnyLevel,
    init: torch.Tensor,
    scales: Sequence[float],
    active: torch.Tensor,
    iterations: int,
    delta: float,
    step_tol: float,
    cost_tol: float,
    translation_scale: torch.Tensor,
    translation: str,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[torch.Tensor], _Linearisation]:
    """:func:`_align_level` started from every translation length ``scale * |t_init|`` in one
    batched solve; per item, the hypothesis with the lowest final cost (its pose, convergence,
    history and linearisation; the iterations of all hypotheses)."""
    n, B = len(scales), init.shape[0]
    factor = torch.tensor(scales, device=init.device, dtype=init.dtype).repeat_interleave(B)
    starts = init.repeat(n, 1, 1)
    starts = torch.cat((starts[:, :3, :3], starts[:, :3, 3:] * factor[:, None, None]), 2)
    starts = torch.cat((starts, init[:, 3:].repeat(n, 1, 1)), 1)
    pose, done, spent, history, lin = _align_level(
        lv.repeat(n),
        starts,
        active.repeat(n),
        iterations,
        delta,
        step_tol,
        cost_tol,
        translation_scale.repeat(n),
        translation,
    )
    pick = history[-1].view(n, B).argmin(0) * B + torch.arange(B, device=init.device)
    picked = _Linearisation(lin.cost[pick], None, None, lin.count[pick], lin.trace[pick])
    return pose[pick], done[pick], spent.view(n, B).sum(0), [h[pick] for h in history], picked


def _search_length(
    lv: _AnyLevel, init: torch.Tensor, factors: Sequence[float], active: torch.Tensor, delta: float
) -> torch.Tensor:
    """``init`` with its translation scaled, per item, by the factor of lowest cost at ``lv``
    (cost only, no step; one evaluation of the batch per factor, so that the level's tensors
    are not repeated; the first factor wins ties)."""
    factor = torch.tensor(factors, device=init.device, dtype=init.dtype)
    with torch.no_grad():
        costs = []
        for f in factors:
            start = init.detach().clone()
            start[:, :3, 3] *= f
            lin = lv.linearise(start, delta, False)
            costs.append(torch.where(lin.count > 0, lin.cost, torch.full_like(lin.cost, math.inf)))
        cost = torch.stack(costs)  # (factors, B)
        best = torch.where(active, factor[cost.argmin(0)], torch.ones_like(factor[:1]))
    scaled = torch.cat((init[:, :3, :3], init[:, :3, 3:] * best[:, None, None]), 2)
    return torch.cat((scaled, init[:, 3:]), 1)


def _check_inputs(
    image_tgt: torch.Tensor,
    image_src: torch.Tensor,
    depth_tgt: torch.Tensor,
    K: torch.Tensor,
    src_T_tgt_init: torch.Tensor,
    valid: torch.Tensor | None,
    weights: torch.Tensor | None,
) -> None:
    check_bchw(image_tgt, "image_tgt")
    check_bchw(image_src, "image_src", channels=image_tgt.shape[1])
    check_bchw(depth_tgt, "depth_tgt", channels=1)
    named = [("image_tgt", image_tgt), ("image_src", image_src), ("depth_tgt", depth_tgt)]
    if valid is not None:
        if not isinstance(valid, torch.Tensor) or valid.dim() != 4 or valid.shape[1] != 1:
            raise ValueError(
                f"valid must be a (B, 1, H, W) tensor, got {getattr(valid, 'shape', valid)}"
            )
        named.append(("valid", valid))
    if weights is not None:
        check_bchw(weights, "weights", channels=1)
        check_finite(weights, "weights")
        named.append(("weights", weights))
    check_same_batch(named)
    check_same_hw(named)
    B = image_tgt.shape[0]
    check_intrinsics(K, "K", batch=B)
    check_pose(src_T_tgt_init, "src_T_tgt_init", batch=B)
    for name, t in named[:3]:
        check_finite(t, name)


def align_pose(
    image_tgt: torch.Tensor,
    image_src: torch.Tensor,
    depth_tgt: torch.Tensor,
    K: torch.Tensor,
    src_T_tgt_init: torch.Tensor,
    *,
    valid: torch.Tensor | None = None,
    weights: torch.Tensor | None = None,
    levels: int = 3,
    iterations: int | Sequence[int] | None = None,
    huber_delta: float = 0.05,
    step_tol: float = 1e-5,
    cost_tol: float = 1e-5,
    min_pixels: int = 32,
    translation: str = "full",
    translation_hypotheses: Sequence[float] | None = None,
    length_search: Sequence[float] | None = LENGTH_SEARCH,
    method: str = "inverse",
    differentiable: bool = False,
) -> tuple[torch.Tensor, AlignmentInfo]:
    """Align ``image_src`` to ``image_tgt`` through the target depth: refine ``src_T_tgt``.

    Args:
        image_tgt: ``(B, C, H, W)`` target image in [0, 1].
        image_src: ``(B, C, H, W)`` source image of the same camera.
        depth_tgt: ``(B, 1, H, W)`` target depth (any consistent scale: the translation comes
            out in the same scale).
        K: ``(B, 3, 3)`` pixel intrinsics at this resolution.
        src_T_tgt_init: ``(B, 4, 4)`` starting pose (e.g. a pose network's output).
        valid: optional ``(B, 1, H, W)`` bool: target pixels that may be used.
        weights: optional ``(B, 1, H, W)`` non-negative per-pixel weights (e.g. an auto-mask or
            a static-scene probability).
        levels: pyramid levels (1 = full resolution only); level ``k`` is ``2^k`` times smaller
            (area averaging).
        iterations: LM iterations per level, one number for all or one per level (coarsest
            first); default (``None``): 10 per level and 20 at the finest.
        huber_delta: the Huber threshold of the per-channel residual (image units).
        step_tol: stop an item when its step is below this (radians; translation in units of
            the median of the positive depths).
        cost_tol: ... or when the relative cost change of a step is below this.
        min_pixels: an item needs at least this many valid pixels at the finest level.
        translation: what the translation may do: ``"full"`` (all six parameters),
            ``"speed"`` (change its length along its current direction, and the rotation) or
            ``"none"`` (refine the rotation only), e.g. while the depth is still too crude to
            tell the translation's direction. ``"none"`` keeps the translation's length; with
            ``method="forward"`` the left increment also turns the translation with the
            rotation (by the rotation's angle), with ``"inverse"`` its direction is kept.
        translation_hypotheses: optional factors of the initial translation's length, e.g.
            ``(0.5, 1, 2, 4)``: the coarsest level is solved from each scaled start in one
            batched solve, and every item goes on from the hypothesis with the lowest cost
            there. For a start whose speed may be far off (the cost's basin along the
            translation's length is narrow); ``None``: the initial pose only.
        length_search: factors of the initial translation's length whose cost (no step) is
            evaluated at the coarsest level before its iterations; every item starts from the
            factor of lowest cost (the first wins ties), and the rotation alone is refined
            there for ``min(5, iterations)`` iterations before the level's own (counted in
            ``info.iterations``, not in ``info.history``). The default :data:`LENGTH_SEARCH`
            covers 0.5 to 2 in steps of 12 %, closer than the cost's basin along the length;
            ``None`` skips both. Not with ``translation="none"`` or no coarsest iterations.
        method: ``"inverse"`` compositional (the Jacobian of the target image, computed once
            per level; Baker & Matthews) or ``"forward"`` compositional (the source image's
            gradients resampled at every iteration; exact for a depth attached to the target).
        differentiable: keep the autograd graph through the iterations (gradients with respect
            to the images, depth, K and the initial pose); default: detached inputs, no graph.

    Returns:
        ``(src_T_tgt, info)``: the refined ``(B, 4, 4)`` pose and an :class:`AlignmentInfo`.

    Convention:
        Solved in float32 (float64 for float64 inputs), with autocast off. Inputs must be
        finite (checked); the output is never NaN. An item with fewer than ``min_pixels`` valid
        pixels or without texture (a Gauss-Newton Hessian of zero) keeps its initial pose and
        is flagged ``converged=False``. Each level starts LM afresh (damping 1e-4); a step is
        accepted only if it lowers the cost, so ``info.history`` never rises within a level.
        On CPU a level stops once every item has stopped; on an accelerator it runs all its
        iterations (the stopped items frozen), so the solve makes no host synchronisation.
        The default runs a fast inverse-compositional path without an autograd graph;
        ``differentiable=True`` (and ``method="forward"``) run the plain path, which keeps one.
        With ``method="inverse"``, a level of at least ``4 x 768`` pixels forms the
        Gauss-Newton Hessian on one pixel per ``s x s`` block (``s`` a power of two, the
        largest that keeps 768 pixels and divides both sizes; the pixel of largest weighted
        ``|J|^2``, all channels), scaled to the trace of the full one; the cost and the
        gradient use every pixel, so the accepted steps and the optimum are the full cost's.

    Example:
        >>> from dyna_geom.geometry import pose_from_axis_angle
        >>> from dyna_geom.warping import warp
        >>> g = torch.linspace(0, 6.28, 64)
        >>> img = (0.5 + 0.25 * torch.sin(g)[None, :] * torch.cos(1.3 * g)[:, None]).expand(1, 3, 64, 64)
        >>> K = torch.tensor([[[50.0, 0.0, 31.5], [0.0, 50.0, 31.5], [0.0, 0.0, 1.0]]])
        >>> depth = torch.full((1, 1, 64, 64), 5.0)
        >>> true = pose_from_axis_angle(torch.tensor([[0.0, 0.01, 0.0]]), torch.tensor([[0.05, 0.0, 0.1]]))
        >>> src, _ = warp(img, depth, torch.linalg.inv(true), K)  # the source seen from the true pose
        >>> pose, info = align_pose(img, src, depth, K, torch.eye(4)[None], iterations=20)
        >>> bool((pose[0, :3, 3] - true[0, :3, 3]).abs().max() < 5e-3), bool(info.converged[0])
        (True, True)
    """
    _check_inputs(image_tgt, image_src, depth_tgt, K, src_T_tgt_init, valid, weights)
    if levels < 1:
        raise ValueError(f"levels must be >= 1, got {levels}")
    if not (huber_delta > 0 and step_tol >= 0 and cost_tol >= 0):
        raise ValueError(
            f"huber_delta must be > 0 and step_tol, cost_tol >= 0, got {huber_delta}, "
            f"{step_tol}, {cost_tol}"
        )
    if translation not in ("full", "speed", "none"):
        raise ValueError(f"translation must be 'full', 'speed' or 'none', got {translation!r}")
    if method not in ("inverse", "forward"):
        raise ValueError(f"method must be 'inverse' or 'forward', got {method!r}")
    hypotheses = None if translation_hypotheses is None else list(translation_hypotheses)
    if hypotheses is not None and (
        not hypotheses or not all(math.isfinite(f) and f > 0 for f in hypotheses)
    ):
        raise ValueError(
            "translation_hypotheses must be a non-empty sequence of finite factors > 0, "
            f"got {translation_hypotheses!r}"
        )
    search = None if length_search is None else list(length_search)
    if search is not None and (not search or not all(math.isfinite(f) and f > 0 for f in search)):
        raise ValueError(
            f"length_search must be a non-empty sequence of finite factors > 0, got {length_search!r}"
        )
    if translation == "none":
        search = None
    if iterations is None:
        iters = [10] * (levels - 1) + [20]
    else:
        iters = [iterations] * levels if isinstance(iterations, int) else list(iterations)
    if len(iters) != levels or min(iters) < 0:
        raise ValueError(f"iterations must be >= 0, one per level ({levels}), got {iterations}")
    grad = differentiable and torch.is_grad_enabled()
    with torch.autocast(image_tgt.device.type, enabled=False), torch.set_grad_enabled(grad):
        return _align(
            image_tgt,
            image_src,
            depth_tgt,
            K,
            src_T_tgt_init,
            valid,
            weights,
            iters,
            huber_delta,
            step_tol,
            cost_tol,
            min_pixels,
            translation,
            hypotheses,
            search,
            method == "inverse",
            method == "inverse" and not grad,
        )


def _align(
    image_tgt: torch.Tensor,
    image_src: torch.Tensor,
    depth_tgt: torch.Tensor,
    K: torch.Tensor,
    init: torch.Tensor,
    valid: torch.Tensor | None,
    weights: torch.Tensor | None,
    iters: list[int],
    delta: float,
    step_tol: float,
    cost_tol: float,
    min_pixels: int,
    translation: str,
    hypotheses: list[float] | None,
    search: list[float] | None,
    inverse: bool,
    fast: bool,
) -> tuple[torch.Tensor, AlignmentInfo]:
    dtype = torch.float64 if depth_tgt.dtype == torch.float64 else torch.float32
    image_tgt, image_src, depth_tgt, K, init = (
        x.to(dtype) for x in (image_tgt, image_src, depth_tgt, K, init)
    )
    wts = torch.ones_like(depth_tgt) if weights is None else weights.to(dtype).clamp(min=0)
    if valid is not None:
        wts = wts * valid.to(dtype)
    wts = wts * (depth_tgt > 0).to(dtype)
    B = init.shape[0]
    positive = torch.where(depth_tgt > 0, depth_tgt, torch.full_like(depth_tgt, float("nan")))
    translation_scale = positive.flatten(1).nanmedian(1).values.nan_to_num(1.0).clamp(min=1e-6)
    pyramid = _pyramid(image_tgt, image_src, depth_tgt, K, wts, len(iters))
    finest = _build_level(*pyramid[0], inverse, fast)
    start = finest.linearise(init, delta, False, trace=True)  # the cost and the trace
    usable = ((wts > 0).flatten(1).sum(1) >= min_pixels) & (start.trace > 1e-12)
    pose, spent = init, torch.zeros(B, dtype=torch.long, device=init.device)
    history: list[torch.Tensor] = []
    for k, n in zip(range(len(iters) - 1, -1, -1), iters):
        lv = finest if k == 0 else _build_level(*pyramid[k], inverse, fast)
        args = (usable, n, delta, step_tol, cost_tol, translation_scale, translation)
        if search is not None and k == len(iters) - 1 and n > 0:
            pose = _search_length(lv, pose, search, usable, delta)
            # the rotation at the found length first: from a rotation-free start, a full step
            # trades the rotation for a sideways translation
            rot = (usable, min(_ROTATION_FIRST, n), *args[2:-1], "none")
            pose, _, used, _, _ = _align_level(lv, pose, *rot)
            spent = spent + used
        if hypotheses is not None and k == len(iters) - 1:
            pose, converged, used, hist, final = _align_hypotheses(lv, pose, hypotheses, *args)
        else:
            pose, converged, used, hist, final = _align_level(lv, pose, *args)
        spent, history = spent + used, [*history, torch.stack(hist)]
    # `final` is the finest level's linearisation at `pose` (the loop ends at level 0).
    # A coarse level may have wandered: keep whichever of the start and the result is better
    better = usable & (final.cost <= start.cost)
    pose = torch.where(better[:, None, None], pose, init)
    cost = torch.where(better, final.cost, start.cost)
    count = torch.where(better, final.count, start.count)
    # the start ties with the result (the stopping rule's cost_tol, with a round-off floor;
    # e.g. it was the optimum already): it keeps the result's convergence
    floor = torch.finfo(start.cost.dtype).eps
    tied = (final.cost - start.cost).abs() <= cost_tol * start.cost.clamp(min=floor)
    info = AlignmentInfo(
        cost=cost,
        initial_cost=start.cost,
        iterations=spent,
        converged=converged & (better | tied),
        valid_fraction=count / (image_tgt.shape[1] * image_tgt.shape[-2] * image_tgt.shape[-1]),
        history=history,
    )
    return pose, info
