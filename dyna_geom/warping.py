"""Rigid-plus-residual 3D warping: where each target pixel lands in a source view, and the
source image resampled onto the target.

Convention:
    - target pixel ``p`` with depth ``D_t(p)`` back-projects to ``X_t = D_t(p) K^-1 [p 1]``;
      the source point is ``X_s = R X_t + t + T_res(p)`` with ``src_T_tgt = [R | t]`` and the
      residual motion field ``T_res`` ``(B, 3, H, W)`` (a per-pixel translation in the
      **source** camera frame, the paper's object motion); ``uv_s = proj(K X_s)``;
    - one ``K`` serves both views (the same camera); it is per-sample ``(B, 3, 3)``;
    - eps/validity as in :mod:`dyna_geom.geometry`: ``z`` clamped to ``eps`` only for the
      divide; ``valid = (z_s > eps) & inside the source image``; outputs always finite;
    - sampling is bilinear, ``grid_sample`` with ``align_corners=False``.
"""

from __future__ import annotations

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
    _divide,
    _homogeneous_pixels,
    _inverse_3x3,
)

__all__ = ["reproject", "warp"]

_EPS = 1e-3  # the default eps of reproject/project: smallest z in front of the camera


def _source_pixels(
    depth_tgt: torch.Tensor,
    src_T_tgt: torch.Tensor,
    K: torch.Tensor,
    motion: torch.Tensor | None,
    N: torch.Tensor | None = None,
) -> torch.Tensor:
    """Validate, then ``P (R X_t + t + T_res)`` as ``(B, H*W, 3)`` with ``P = N K``.

    One fused product per pixel: ``(P R K^-1) [p 1] D_t(p) + P t + P T_res(p)``. ``N``
    (default identity) is an extra 3x3 applied after ``K``: the pixel -> grid normalisation
    folds ``uv_to_grid`` into the same product (what :func:`warp` does).
    """
    check_bchw(depth_tgt, "depth_tgt", channels=1)
    B, _, H, W = depth_tgt.shape
    check_pose(src_T_tgt, "src_T_tgt", batch=B)
    check_intrinsics(K, "K", batch=B)
    check_finite(depth_tgt, "depth_tgt")
    K = K.to(depth_tgt.dtype)
    src_T_tgt = src_T_tgt.to(depth_tgt.dtype)
    P = K if N is None else torch.matmul(N, K)
    M = torch.matmul(torch.matmul(P, src_T_tgt[:, :3, :3]), _inverse_3x3(K))
    uv1 = _homogeneous_pixels(H, W, depth_tgt.device, depth_tgt.dtype)
    p = torch.matmul(uv1, M.transpose(1, 2)) * depth_tgt.reshape(B, H * W, 1)
    p = p + torch.matmul(P, src_T_tgt[:, :3, 3:]).transpose(1, 2)
    if motion is not None:
        check_bchw(motion, "motion", channels=3)
        check_same_batch([("depth_tgt", depth_tgt), ("motion", motion)])
        check_same_hw([("depth_tgt", depth_tgt), ("motion", motion)])
        check_finite(motion, "motion")
        m = motion.reshape(B, 3, H * W).to(p.dtype).transpose(1, 2)
        p = p + torch.matmul(m, P.transpose(1, 2))
    return p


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
        product per pixel instead of three. Validated: shapes, batch agreement, K invertible,
        pose and depth and motion finite.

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
    p = _source_pixels(depth_tgt, src_T_tgt, K, motion)
    B, _, H, W = depth_tgt.shape
    uv, valid = _divide(p.transpose(1, 2), H, W, eps)
    return uv.reshape(B, 2, H, W), valid.reshape(B, 1, H, W)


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
        values (border or zero padding); mask them in the loss with ``valid``.
        Differentiable in the image, depth, pose and motion.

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
    B, _, H, W = depth_tgt.shape
    # pixel -> grid normalisation (align_corners=False), folded into the projection
    N = torch.tensor(
        [[2.0 / W, 0.0, 1.0 / W - 1.0], [0.0, 2.0 / H, 1.0 / H - 1.0], [0.0, 0.0, 1.0]],
        device=depth_tgt.device,
        dtype=depth_tgt.dtype,
    )
    p = _source_pixels(depth_tgt, src_T_tgt, K, motion, N=N)
    z = p[..., 2:]
    grid = p[..., :2] / z.clamp(min=_EPS)
    valid = (z[..., 0] > _EPS) & (grid.abs() <= 1.0).all(-1)
    grid = grid.clamp(-_GRID_LIMIT, _GRID_LIMIT).view(B, H, W, 2).to(image_src.dtype)
    out = F.grid_sample(
        image_src, grid, mode="bilinear", padding_mode=padding_mode, align_corners=ALIGN_CORNERS
    )
    return out, valid.view(B, 1, H, W)
