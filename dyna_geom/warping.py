"""Rigid-plus-residual 3D warping: where each target pixel lands in a source view, and the
source image resampled onto the target.

Convention:
    - target pixel ``p`` with depth ``D_t(p)`` back-projects to ``X_t = D_t(p) K^-1 [p 1]``;
      the source point is ``X_s = R X_t + t + T_res(p)`` with ``src_T_tgt = [R | t]`` and the
      residual motion field ``T_res`` ``(B, 3, H, W)`` (a per-pixel translation in the
      **source** camera frame, the paper's object motion); ``uv_s = proj(K X_s)``;
    - one ``K`` serves both views (the same camera); it is per-sample ``(B, 3, 3)``;
    - eps/validity as in :mod:`dyna_geom.geometry`: ``valid = (z_s > eps) & inside the source
      image``; outputs always finite. :func:`reproject` clamps ``z`` to ``eps`` only for the
      divide; :func:`warp`'s sampling grid divides by ``-eps`` there instead (as finite, and
      as meaningless: those pixels are invalid);
    - sampling is bilinear, ``grid_sample`` with ``align_corners=False``;
    - validation: shapes and relations always; finite inputs and invertible ``K`` while value
      checks are on (:func:`dyna_geom.set_checks`), all of one call behind one host sync;
    - dtype: the projection runs in the depth's dtype, under ``torch.autocast`` too (bfloat16
      carries 8 mantissa bits: about a pixel of error at 640 columns); ``grid_sample`` follows
      the autocast policy as any other op.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F

from dyna_geom._checks import (
    check_bchw,
    check_intrinsics_shape,
    check_pose_shape,
    check_same_batch,
    check_same_hw,
    check_values,
    value_checks_active,
)
from dyna_geom.geometry import (
    _GRID_LIMIT,
    ALIGN_CORNERS,
    _divide,
    _homogeneous_pixels,
    _inverse_3x3,
    _no_autocast,
    _pixel_axes,
    _pixel_rays,
    _uv_to_grid_matrix,
)

__all__ = ["reproject", "warp"]

_EPS = 1e-3  # the default eps of reproject/project: smallest z in front of the camera


def _check_shapes(
    depth_tgt: torch.Tensor,
    src_T_tgt: torch.Tensor,
    K: torch.Tensor,
    motion: torch.Tensor | None,
) -> None:
    """The structural checks: shapes, dtypes and the relations between the arguments."""
    check_bchw(depth_tgt, "depth_tgt", channels=1)
    B = depth_tgt.shape[0]
    check_pose_shape(src_T_tgt, "src_T_tgt", batch=B)
    check_intrinsics_shape(K, "K", batch=B)
    if motion is not None:
        check_bchw(motion, "motion", channels=3)
        check_same_batch([("depth_tgt", depth_tgt), ("motion", motion)])
        check_same_hw([("depth_tgt", depth_tgt), ("motion", motion)])


def _validate(
    depth_tgt: torch.Tensor,
    src_T_tgt: torch.Tensor,
    K: torch.Tensor,
    motion: torch.Tensor | None,
) -> None:
    """Shapes and relations always; finiteness and invertible ``K`` in one value check."""
    _check_shapes(depth_tgt, src_T_tgt, K, motion)
    check_values(
        finite=[("src_T_tgt", src_T_tgt), ("depth_tgt", depth_tgt), ("motion", motion)],
        intrinsics=[("K", K)],
    )


def _camera_matrices(
    src_T_tgt: torch.Tensor, K: torch.Tensor, dtype: torch.dtype, N: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``P = N K``, ``M = P R K^-1`` ``(B, 3, 3)`` and ``b = P t`` ``(B, 3, 1)``, in ``dtype``."""
    K = K if K.dtype == dtype else K.to(dtype)
    Rt = src_T_tgt[:, :3] if src_T_tgt.dtype == dtype else src_T_tgt[:, :3].to(dtype)
    P = K if N is None else torch.bmm(N.expand_as(K), K)
    Pt = torch.bmm(P, Rt)  # [P R | P t]
    return P, torch.bmm(Pt[..., :3], _inverse_3x3(K)), Pt[..., 3:]


def _source_pixels(
    depth_tgt: torch.Tensor,
    src_T_tgt: torch.Tensor,
    K: torch.Tensor,
    motion: torch.Tensor | None,
    N: torch.Tensor | None = None,
) -> torch.Tensor:
    """``P (R X_t + t + T_res)`` as ``(B, 3, H, W)`` with ``P = N K`` (plain autograd ops).

    One fused product per pixel: ``(P R K^-1) [p 1] D_t(p) + P t + P T_res(p)``. ``N``
    (default identity) is an extra 3x3 applied after ``K`` (e.g. the pixel -> grid
    normalisation). Callers validate first (:func:`_validate`).
    """
    B, _, H, W = depth_tgt.shape
    P, M, b = _camera_matrices(src_T_tgt, K, depth_tgt.dtype, N)
    p = torch.addcmul(b.view(B, 3, 1, 1), _pixel_rays(M, H, W), depth_tgt)
    if motion is not None:
        m = motion.reshape(B, 3, H * W).to(p.dtype)
        p = torch.baddbmm(p.view(B, 3, H * W), P, m).view(B, 3, H, W)
    return p


class _SourceGrid(torch.autograd.Function):
    """``depth, M, b (, P, motion) -> (grid (B, H, W, 2), valid (B, 1, H, W))``, fused.

    Forward, in one ``(B, 3, H, W)`` buffer, every step in place where it can be (few fresh
    buffers, few passes): ``p = (M [u v 1]) D + b (+ P T_res)``; the divisor ``zc = p_z`` where
    ``p_z > eps`` and ``-eps`` elsewhere (one pass over ``p_z``); ``valid = max(|p_x|, |p_y|)
    <= zc``, i.e. exactly ``p_z > eps`` and ``|p_xy / p_z| <= 1`` (no division, false wherever
    ``zc < 0``); then ``grid = p_xy / zc`` in place: finite everywhere, meaningless where
    invalid. With ``clamp`` the grid is clamped to ``+-_GRID_LIMIT`` (needed for
    ``padding_mode="zeros"`` only: the sampler's border mode clips before any integer
    conversion). The grid is returned as a channels-last view.

    Backward, by hand with ``g = dL/dgrid``: ``dp_xy = g / zc``, ``dp_z = -(dp_x grid_x + dp_y
    grid_y)`` where ``zc > eps`` (else 0: ``zc`` is the constant ``-eps`` there), ``dD = sum_c dp_c (M [u v
    1])_c`` (accumulated from the rays' row and column terms, never materialised), ``dM =
    sum_pixels (dp D) [u v 1]^T``, ``db = sum dp``, ``dT_res = P^T dp``, ``dP = dp T_res^T``.
    The grid clamp needs no mask: the sampler's gradient is already zero beyond the image.
    """

    @staticmethod
    def forward(ctx, depth, M, b, P, motion, clamp, probe):  # type: ignore[override]
        B, _, H, W = depth.shape
        p = _pixel_rays(M, H, W)
        torch.addcmul(b.view(B, 3, 1, 1), p, depth, out=p)
        if motion is not None:
            p.view(B, 3, H * W).baddbmm_(P, motion.reshape(B, 3, H * W))
        grid, zc = p[:, :2], p[:, 2:]
        # the divisor: p_z in front of the camera (p_z > eps), -eps behind it; so max|p_xy| <=
        # zc holds exactly where p_z > eps and |p_xy / p_z| <= 1 (never where zc = -eps)
        F.threshold_(zc, _EPS, -_EPS)
        a = torch.abs(grid)
        m = a[:, :1].clamp_(min=a[:, 1:])  # max(|p_x|, |p_y|)
        valid = m <= zc
        # the value checks' probe: NaN or Inf in the depth or motion reaches m (even 0 * Inf)
        total = m.sum() if probe else None
        grid.div_(zc)
        if clamp:
            grid.clamp_(-_GRID_LIMIT, _GRID_LIMIT)
        ctx.save_for_backward(depth, M, zc, grid, P, motion)
        ctx.mark_non_differentiable(valid)
        return grid.permute(0, 2, 3, 1), valid, total

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_grid, _g_valid, _g_probe):  # type: ignore[override]
        device = g_grid.device.type
        if torch.is_autocast_enabled(device):  # a backward called under autocast: stay in dtype
            with torch.autocast(device, enabled=False):
                return _source_grid_backward(ctx, g_grid)
        return _source_grid_backward(ctx, g_grid)


def _source_grid_backward(ctx: Any, g_grid: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
    """The hand-written backward of :class:`_SourceGrid` (see its docstring)."""
    depth, M, zc, grid, P, motion = ctx.saved_tensors
    need_d, need_M, need_b, need_P, need_m = ctx.needs_input_grad[:5]
    B, _, H, W = depth.shape
    gp = zc.new_empty((B, 3, H, W))
    torch.div(g_grid.permute(0, 3, 1, 2), zc, out=gp[:, :2])
    gz = torch.mul(gp[:, :1], grid[:, :1], out=gp[:, 2:])
    gz.addcmul_(gp[:, 1:2], grid[:, 1:2]).mul_(zc > _EPS).neg_()
    flat = gp.view(B, 3, H * W)
    g_d = g_M = g_b = g_P = g_m = None
    if need_b:
        g_b = flat.sum(2, keepdim=True)
    if need_m:
        g_m = torch.matmul(P.transpose(1, 2), flat).view(B, 3, H, W)
    if need_P and motion is not None:  # P enters only through the motion term
        g_P = torch.matmul(flat, motion.reshape(B, 3, H * W).transpose(1, 2))
    if need_d:
        g_d = _rays_dot(M, gp)
    if need_M:
        uv1 = _homogeneous_pixels(H, W, depth.device, depth.dtype)[0]
        g_M = torch.matmul(gp.mul_(depth).view(B, 3, H * W), uv1)
    return g_d, g_M, g_b, g_P, g_m, None, None


def _rays_dot(M: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``sum_c x_c (M [u v 1])_c`` ``(B, 1, H, W)`` for ``x`` ``(B, 3, H, W)``, without the rays.

    The rays are ``M[:, c, 0] u + (M[:, c, 1] v + M[:, c, 2])`` (see
    :func:`~dyna_geom.geometry._pixel_rays`): six multiply-adds of ``x``'s planes with a row and
    a column vector into one output plane.
    """
    B, _, H, W = x.shape
    u, v = _pixel_axes(H, W, M.device, M.dtype)
    m = M.view(B, 3, 3, 1, 1)
    column = m[:, :, 0] * u  # (B, 3, 1, W)
    row = torch.addcmul(m[:, :, 2], m[:, :, 1], v)  # (B, 3, H, 1)
    out = torch.mul(x[:, :1], column[:, :1])
    out.addcmul_(x[:, :1], row[:, :1])
    for c in (1, 2):
        out.addcmul_(x[:, c : c + 1], column[:, c : c + 1]).addcmul_(
            x[:, c : c + 1], row[:, c : c + 1]
        )
    return out


def reproject(
    depth_tgt: torch.Tensor,
    src_T_tgt: torch.Tensor,
    K: torch.Tensor,
    motion: torch.Tensor | None = None,
    eps: float = 1e-3,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel coordinates in the source view of every target pixel.

    Args:
        depth_tgt: ``(B, 1, H, W)`` target depth (z), positive.
        src_T_tgt: ``(B, 4, 4)`` pose mapping target-frame points into the source frame.
        K: ``(B, 3, 3)`` pixel intrinsics of the (shared) camera at this resolution.
        motion: optional ``(B, 3, H, W)`` residual motion ``T_res`` in the source frame,
            added after the rigid motion: ``X_s = R X_t + t + T_res(p)``.
        eps: smallest source depth that counts as in front of the camera.

    Returns:
        ``(uv_src, valid)``: ``(B, 2, H, W)`` source pixel coordinates and ``(B, 1, H, W)``
        bool validity (in front of the source camera and inside the source image, which is
        assumed to have the target's size ``H x W``).

    Convention:
        Computed in one fused step, ``p_s = (K R K^-1 [p 1]) D_t(p) + K t + K T_res(p)``,
        algebraically identical to backproject -> transform -> project but with one 3x3
        product per pixel instead of three (and the rays ``K R K^-1 [p 1]`` from one row and one
        column vector). Validated: shapes and batch agreement always; K invertible and pose,
        depth and motion finite while value checks are on (:func:`dyna_geom.set_checks`), in
        one host sync.

    Example:
        >>> K = torch.tensor([[[1.0, 0.0, 1.5], [0.0, 1.0, 1.0], [0.0, 0.0, 1.0]]])
        >>> src_T_tgt = torch.eye(4).unsqueeze(0)
        >>> src_T_tgt[0, 0, 3] = 1.0  # the source camera sits 1 m to the left: points move +x
        >>> uv, valid = reproject(torch.ones(1, 1, 3, 4), src_T_tgt, K)
        >>> uv[0, 0, 0]  # one pixel to the right
        tensor([1., 2., 3., 4.])
        >>> valid[0, 0, 0]
        tensor([ True,  True,  True, False])
    """
    _validate(depth_tgt, src_T_tgt, K, motion)
    B, _, H, W = depth_tgt.shape
    with _no_autocast(depth_tgt):
        p = _source_pixels(depth_tgt, src_T_tgt, K, motion)
        uv, valid = _divide(p.view(B, 3, H * W), H, W, eps)
    return uv.view(B, 2, H, W), valid.view(B, 1, H, W)


def warp(
    image_src: torch.Tensor,
    depth_tgt: torch.Tensor,
    src_T_tgt: torch.Tensor,
    K: torch.Tensor,
    motion: torch.Tensor | None = None,
    padding_mode: str = "border",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Synthesise the target view from a source image (inverse warping).

    Args:
        image_src: ``(B, C, H, W)`` source image (or features).
        depth_tgt: ``(B, 1, H, W)`` target depth.
        src_T_tgt: ``(B, 4, 4)`` target-to-source pose.
        K: ``(B, 3, 3)`` pixel intrinsics at this resolution.
        motion: optional ``(B, 3, H, W)`` residual motion field (source frame).
        padding_mode: ``"border"`` or ``"zeros"`` for samples outside the source.

    Returns:
        ``(image_src_in_tgt, valid)``: the source resampled at the target pixels
        ``(B, C, H, W)`` and the validity mask ``(B, 1, H, W)`` of :func:`reproject`.

    Convention:
        Bilinear ``grid_sample`` with ``align_corners=False``. Invalid pixels hold finite
        values (border or zero padding, or the sample at a meaningless position behind the
        camera); mask them in the loss with ``valid``. Differentiable in the image, depth, pose,
        intrinsics and motion. Validated as :func:`reproject`.

        Fast path: the pixel -> grid normalisation ``N`` is folded into the projection
        (``P = N K``), so the sampling grid comes straight out of one fused projection: the
        rays, one multiply-add with the depth (and one batched product with the motion), the
        divide and ``valid`` as one comparison, in one buffer, with a hand-written
        backward. Values and gradients equal those of backproject -> transform -> project ->
        :func:`~dyna_geom.geometry.sample_at_uv` to float rounding wherever the source point
        is in front of the camera (tested); behind it both give finite, meaningless samples
        that differ. The pixel grid is cached per size, device and dtype.

    .. note::
        Agrees with ``kornia.geometry.depth.warp_frame_depth`` (which samples with
        ``align_corners=True`` after normalising to ``W - 1``; the same pixel positions) to
        float rounding on valid pixels; the two differ outside the image (Kornia pads with
        zeros) and behind the camera (Kornia divides by ``z + eps``).

    Example:
        >>> img = torch.rand(1, 3, 4, 5)
        >>> K = torch.tensor([[[2.0, 0.0, 2.0], [0.0, 2.0, 1.5], [0.0, 0.0, 1.0]]])
        >>> out, valid = warp(img, torch.ones(1, 1, 4, 5), torch.eye(4)[None], K)
        >>> torch.allclose(out, img, atol=1e-6), bool(valid.all())
        (True, True)
    """
    check_bchw(image_src, "image_src")
    check_same_batch([("image_src", image_src), ("depth_tgt", depth_tgt)])
    check_same_hw([("image_src", image_src), ("depth_tgt", depth_tgt)])
    if padding_mode not in ("border", "zeros"):
        raise ValueError(f"padding_mode must be 'border' or 'zeros', got {padding_mode!r}")
    _check_shapes(depth_tgt, src_T_tgt, K, motion)
    checking = value_checks_active()
    B, _, H, W = depth_tgt.shape
    with _no_autocast(depth_tgt):
        N = _uv_to_grid_matrix(H, W, depth_tgt.device, depth_tgt.dtype)
        P, M, b = _camera_matrices(src_T_tgt, K, depth_tgt.dtype, N)
        m = motion if motion is None or motion.dtype == depth_tgt.dtype else motion.to(P.dtype)
        grid, valid, probe = _SourceGrid.apply(
            depth_tgt, M, b, P, m, padding_mode == "zeros", checking
        )
    if checking:  # one host sync: the depth and motion ride on the projection's probe
        check_values(
            finite=[("src_T_tgt", src_T_tgt)],
            intrinsics=[("K", K)],
            probe=probe,
            probed=[("depth_tgt", depth_tgt), ("motion", motion)],
        )
    out = F.grid_sample(
        image_src,
        grid if grid.dtype == image_src.dtype else grid.to(image_src.dtype),
        mode="bilinear",
        padding_mode=padding_mode,
        align_corners=ALIGN_CORNERS,
    )
    return out, valid
