"""Pinhole camera geometry: back-projection, projection, rigid transforms, intrinsics.

Convention (every function in this module):
    - images and dense fields are channels first: depth ``(B, 1, H, W)``, dense points
      ``(B, 3, H, W)``, pixel coordinates ``uv`` ``(B, 2, H, W)`` with channel 0 = ``u`` (column)
      and channel 1 = ``v`` (row);
    - ``K`` is ``(B, 3, 3)`` in pixels, with pixel centres at integer coordinates (Kornia's
      convention): the centre of the top-left pixel is ``uv = (0, 0)``, the image spans
      ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``;
    - ``unit`` coordinates are in ``[0, 1]`` over the image extent: ``unit = (uv + 0.5) / (W, H)``
      (the Deformable DETR convention); ``grid`` coordinates are in ``[-1, 1]`` for
      :func:`torch.nn.functional.grid_sample` with ``align_corners=False`` (:data:`ALIGN_CORNERS`),
      the one choice used everywhere in dyna_geom: ``grid = (2 uv + 1) / (W, H) - 1``;
    - poses ``a_T_b`` are ``(B, 4, 4)`` and map points in frame ``b`` into frame ``a``;
    - the eps and validity policy, written once: :func:`project` clamps ``z`` to ``eps`` **only
      for the divide**, and returns ``valid = (z > eps) & inside-the-image``; outputs are always
      finite; the losses mask with ``valid``;
    - validation: shapes, dtypes and the relations between arguments always; the value checks
      (finite inputs, invertible ``K``) while :func:`dyna_geom.checks_enabled` is true (the
      default; see :func:`dyna_geom.set_checks`), all of one call behind one host sync.
"""

from __future__ import annotations

import contextlib
from typing import Any

import torch
import torch.nn.functional as F
from kornia.geometry.conversions import axis_angle_to_rotation_matrix
from kornia.geometry.linalg import transform_points as _kornia_transform_points

from dyna_geom._checks import (
    check_bchw,
    check_intrinsics,
    check_intrinsics_shape,
    check_pose,
    check_same_batch,
    check_tensor,
    check_values,
)

__all__ = [
    "ALIGN_CORNERS",
    "pixel_grid",
    "uv_to_grid",
    "uv_to_unit",
    "unit_to_uv",
    "sample_at_uv",
    "backproject",
    "project",
    "transform_points",
    "pose_from_axis_angle",
    "invert_pose",
    "scale_intrinsics",
    "intrinsics_from_normalized",
]

ALIGN_CORNERS: bool = False
"""The ``align_corners`` value every ``grid_sample`` call in dyna_geom uses."""

# Coordinates are clamped to this range (in grid units) before ``grid_sample``. Any point beyond
# +-1 - 1/W samples pure padding for both "border" and "zeros", so the clamp changes no value;
# it only keeps far-away (but finite) coordinates from overflowing the sampler's integer maths.
_GRID_LIMIT = 2.0


def pixel_grid(
    height: int,
    width: int,
    device: torch.device | str | None = None,
    dtype: torch.dtype | None = None,
) -> torch.Tensor:
    """Pixel-centre coordinates of an ``height x width`` image.

    Args:
        height: number of rows ``H``.
        width: number of columns ``W``.
        device: device of the result.
        dtype: floating dtype of the result (default: torch's default dtype).

    Returns:
        ``uv`` of shape ``(1, 2, H, W)``; ``uv[0, 0]`` is the column index ``u``, ``uv[0, 1]``
        the row index ``v``.

    Example:
        >>> pixel_grid(2, 3)[0, :, 1, 2]
        tensor([2., 1.])
    """
    dtype = dtype or torch.get_default_dtype()
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype),
        torch.arange(width, device=device, dtype=dtype),
        indexing="ij",
    )
    return torch.stack((u, v), 0).unsqueeze(0)


def _wh(uv: torch.Tensor, height: int, width: int) -> torch.Tensor:
    shape = [1] * uv.dim()
    shape[1] = 2
    return torch.tensor([width, height], device=uv.device, dtype=uv.dtype).view(shape)


def uv_to_unit(uv: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Pixel coordinates to ``unit`` coordinates ``(uv + 0.5) / (W, H)``.

    Args:
        uv: ``(B, 2, ...)`` pixel coordinates (channel 0 = u).
        height: image height ``H`` the coordinates refer to.
        width: image width ``W``.

    Returns:
        ``unit`` coordinates of the same shape; the image extent maps to ``[0, 1]``.

    Example:
        >>> uv_to_unit(torch.tensor([[[0.0], [1.0]]]), height=2, width=4).flatten()
        tensor([0.1250, 0.7500])
    """
    return (uv + 0.5) / _wh(uv, height, width)


def unit_to_uv(unit: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Inverse of :func:`uv_to_unit`: ``unit * (W, H) - 0.5``, channels first ``(B, 2, ...)``."""
    return unit * _wh(unit, height, width) - 0.5


def uv_to_grid(uv: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Pixel coordinates to a ``grid_sample`` grid (``align_corners=False``).

    Args:
        uv: ``(B, 2, h, w)`` pixel coordinates in an image of size ``height x width``.
        height: ``H`` of the image that will be sampled.
        width: ``W`` of the image that will be sampled.

    Returns:
        ``grid`` of shape ``(B, h, w, 2)``, ``(2 uv + 1) / (W, H) - 1``.

    Example:
        >>> uv_to_grid(torch.zeros(1, 2, 1, 1), height=2, width=4).flatten()
        tensor([-0.7500, -0.5000])
    """
    grid = (2.0 * uv + 1.0) / _wh(uv, height, width) - 1.0
    return grid.permute(0, 2, 3, 1)


def sample_at_uv(
    image: torch.Tensor,
    uv: torch.Tensor,
    padding_mode: str = "border",
    mode: str = "bilinear",
) -> torch.Tensor:
    """Sample ``image`` at pixel coordinates ``uv`` (bilinear by default).

    Args:
        image: ``(B, C, h, w)`` image to sample.
        uv: ``(B, 2, H, W)`` pixel coordinates in ``image`` (integer pixel centres).
        padding_mode: ``"border"`` or ``"zeros"``: what a sample outside ``image`` reads.
        mode: ``"bilinear"`` or ``"nearest"``.

    Returns:
        ``(B, C, H, W)`` samples.

    Convention:
        ``grid_sample`` with ``align_corners=False``; coordinates are clamped to a range beyond
        the padding halo first, which changes no sample but keeps huge (finite) coordinates
        from points near ``z = 0`` safe.

    Example:
        >>> img = torch.arange(6.0).view(1, 1, 2, 3)
        >>> sample_at_uv(img, torch.tensor([[[[1.5]], [[1.0]]]]))
        tensor([[[[4.5000]]]])
    """
    if padding_mode not in ("border", "zeros"):
        raise ValueError(f"padding_mode must be 'border' or 'zeros', got {padding_mode!r}")
    grid = uv_to_grid(uv, image.shape[-2], image.shape[-1]).clamp(-_GRID_LIMIT, _GRID_LIMIT)
    return F.grid_sample(
        image, grid, mode=mode, padding_mode=padding_mode, align_corners=ALIGN_CORNERS
    )


_PIXEL_CACHE: dict[tuple[str, int, int, str, torch.dtype], torch.Tensor] = {}
_PIXEL_CACHE_SIZE = 64


def _cached_pixels(
    kind: str, height: int, width: int, device: torch.device, dtype: torch.dtype
) -> torch.Tensor:
    """The constant pixel-coordinate tensor ``kind`` for one size, device and dtype.

    Built once and kept (read-only; at most ``_PIXEL_CACHE_SIZE`` entries, the oldest dropped).
    Built outside inference mode so that the cached tensor can take part in autograd later;
    rebuilt (not cached) while ``torch.compile`` traces, where it becomes a graph constant.
    """
    compiling = torch.compiler.is_compiling()
    key = (kind, height, width, str(torch.device(device)), dtype)
    cached = None if compiling else _PIXEL_CACHE.get(key)
    if cached is not None:
        return cached
    with torch.inference_mode(False):
        if kind == "uv1":
            uv = pixel_grid(height, width, device, dtype).flatten(2).transpose(1, 2)
            cached = torch.cat((uv, torch.ones_like(uv[..., :1])), -1).contiguous()
        elif kind == "u":
            cached = torch.arange(width, device=device, dtype=dtype).view(1, 1, 1, width)
        elif kind == "v":
            cached = torch.arange(height, device=device, dtype=dtype).view(1, 1, height, 1)
        else:  # "uv_to_grid": the 3x3 N with N [u v 1]^T = [grid 1]^T (align_corners=False)
            sx, sy = 2.0 / width, 2.0 / height
            rows = [[sx, 0.0, sx / 2 - 1.0], [0.0, sy, sy / 2 - 1.0], [0.0, 0.0, 1.0]]
            cached = torch.tensor(rows, device=device, dtype=dtype)
    if not compiling:
        if len(_PIXEL_CACHE) >= _PIXEL_CACHE_SIZE:
            del _PIXEL_CACHE[next(iter(_PIXEL_CACHE))]
        _PIXEL_CACHE[key] = cached
    return cached


def _homogeneous_pixels(
    height: int, width: int, device: torch.device, dtype: torch.dtype
) -> torch.Tensor:
    """``[u, v, 1]`` of every pixel as ``(1, H*W, 3)``, cached per size/device/dtype (read-only)."""
    return _cached_pixels("uv1", height, width, device, dtype)


def _pixel_axes(
    height: int, width: int, device: torch.device, dtype: torch.dtype
) -> tuple[torch.Tensor, torch.Tensor]:
    """Column indices ``u`` as ``(1, 1, 1, W)`` and row indices ``v`` as ``(1, 1, H, 1)`` (cached)."""
    return (
        _cached_pixels("u", height, width, device, dtype),
        _cached_pixels("v", height, width, device, dtype),
    )


def _uv_to_grid_matrix(
    height: int, width: int, device: torch.device, dtype: torch.dtype
) -> torch.Tensor:
    """The ``(3, 3)`` matrix ``N`` of :func:`uv_to_grid` in homogeneous form (cached)."""
    return _cached_pixels("uv_to_grid", height, width, device, dtype)


def _pixel_rays(M: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """``M [u v 1]^T`` for every pixel, channels first: ``(B, 3, 3) -> (B, 3, H, W)``.

    Separable: ``M[:, 0] u`` varies along the row and ``M[:, 1] v + M[:, 2]`` down the column,
    so the dense result is one broadcast addition of a ``(B, 3, 1, W)`` and a ``(B, 3, H, 1)``
    tensor (no ``(H*W, 3)`` grid is read, no 3-wide inner dimension).
    """
    B = M.shape[0]
    u, v = _pixel_axes(height, width, M.device, M.dtype)
    m = M.view(B, 3, 3, 1, 1)
    column = torch.addcmul(m[:, :, 2], m[:, :, 1], v)  # (B, 3, H, 1)
    return column + m[:, :, 0] * u  # (B, 3, H, W)


def _inverse_3x3(M: torch.Tensor) -> torch.Tensor:
    """Inverse of ``(B, 3, 3)`` matrices, exportable: the adjugate over the determinant.

    Eager, one batched LAPACK call (``torch.linalg.inv_ex``, which neither raises nor syncs on
    a singular matrix). While tracing, compiling or exporting, the closed form instead: no ONNX
    exporter converts ``linalg.inv``. The three cross products of the rows ``(a, b, c)`` are
    formed at once from rolled copies (``x.roll(-1) * y.roll(-2) - x.roll(-2) * y.roll(-1)``:
    a dozen small ops, all exportable). Callers validate invertibility at the door
    (:func:`~dyna_geom._checks.check_intrinsics`).
    """
    if not (
        torch.jit.is_tracing() or torch.compiler.is_compiling() or torch.onnx.is_in_onnx_export()
    ):
        if M.dtype in (torch.float16, torch.bfloat16):  # LAPACK has no half kernels
            return torch.linalg.inv_ex(M.float())[0].to(M.dtype)
        return torch.linalg.inv_ex(M)[0]
    adj = _cross(M.roll(-1, 1), M.roll(-2, 1))  # rows b x c, c x a, a x b
    det = (M[:, :1] * adj[:, :1]).sum(-1, keepdim=True)  # a . (b x c), (B, 1, 1)
    return adj.transpose(1, 2) / det


def _cross(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Cross product along the last dimension (size 3) with rolls (exports to any ONNX opset)."""
    return x.roll(-1, -1) * y.roll(-2, -1) - x.roll(-2, -1) * y.roll(-1, -1)


def _rays(K: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """``K^-1 [u v 1]^T`` for every pixel: ``(B, 3, H*W)``."""
    return _pixel_rays(_inverse_3x3(K), height, width).flatten(2)


def backproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Lift a depth map to 3D points in its camera frame: ``X = depth(p) K^-1 [p 1]``.

    Args:
        depth: ``(B, 1, H, W)`` depth along the optical axis (z), positive.
        K: ``(B, 3, 3)`` pixel intrinsics (integer pixel centres).

    Returns:
        ``(B, 3, H, W)`` points, channels ``(X, Y, Z)``; ``Z == depth``.

    Convention:
        Depth is z-depth, not ray length. Validated: shapes, batch agreement; K invertible and
        depth finite while value checks are on (:func:`dyna_geom.set_checks`). Not validated:
        positivity (negative depth back-projects behind the camera
        and is flagged invalid by :func:`project`).

    Example:
        >>> K = torch.tensor([[[2.0, 0.0, 1.0], [0.0, 2.0, 1.0], [0.0, 0.0, 1.0]]])
        >>> backproject(torch.full((1, 1, 3, 3), 4.0), K)[0, :, 0, 2]
        tensor([ 2., -2.,  4.])
    """
    check_bchw(depth, "depth", channels=1)
    check_intrinsics_shape(K, "K", batch=depth.shape[0])
    check_values(finite=[("depth", depth)], intrinsics=[("K", K)])
    H, W = depth.shape[-2:]
    return _pixel_rays(_inverse_3x3(K), H, W) * depth


def _divide(
    p: torch.Tensor, height: int, width: int, eps: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """``p`` ``(B, 3, N)`` homogeneous pixels -> ``uv`` ``(B, 2, N)``, ``valid`` ``(B, 1, N)``."""
    z = p[:, 2:3]
    uv = p[:, :2] / z.clamp(min=eps)
    u, v = uv[:, :1], uv[:, 1:]
    valid = (z > eps) & (u >= -0.5) & (u <= width - 0.5) & (v >= -0.5) & (v <= height - 0.5)
    return uv, valid


def project(
    points: torch.Tensor, K: torch.Tensor, eps: float = 1e-3
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project dense 3D points to pixel coordinates.

    Args:
        points: ``(B, 3, H, W)`` points in the camera frame.
        K: ``(B, 3, 3)`` pixel intrinsics.
        eps: smallest depth that counts as "in front of the camera".

    Returns:
        ``(uv, valid)``: ``uv`` ``(B, 2, H, W)`` pixel coordinates, ``valid`` ``(B, 1, H, W)``
        bool, true where ``z > eps`` and ``uv`` lies inside the ``H x W`` image extent
        ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``.

    Convention:
        ``z`` is clamped to ``eps`` only for the divide, so points behind the camera or at
        ``z = 0`` get finite (meaningless) coordinates and ``valid = False``; unlike Kornia's
        ``project_points``, which divides points behind the camera as if they were in front.
        The image size used for ``valid`` is the size of ``points``.

    Example:
        >>> K = torch.tensor([[[2.0, 0.0, 1.0], [0.0, 2.0, 1.0], [0.0, 0.0, 1.0]]])
        >>> pts = torch.tensor([2.0, -2.0, 4.0]).view(1, 3, 1, 1).expand(1, 3, 3, 3)
        >>> uv, valid = project(pts, K)
        >>> uv[0, :, 0, 0], bool(valid[0, 0, 0, 0])
        (tensor([2., 0.]), True)
    """
    check_bchw(points, "points", channels=3)
    check_intrinsics(K, "K", batch=points.shape[0])
    B, _, H, W = points.shape
    p = torch.matmul(K, points.reshape(B, 3, H * W))
    uv, valid = _divide(p, H, W, eps)
    return uv.view(B, 2, H, W), valid.view(B, 1, H, W)


def transform_points(a_T_b: torch.Tensor, points_b: torch.Tensor) -> torch.Tensor:
    """Apply a rigid (or any affine 4x4) transform to points.

    Args:
        a_T_b: ``(B, 4, 4)`` transform mapping frame ``b`` into frame ``a``.
        points_b: dense ``(B, 3, H, W)`` or sparse ``(B, N, 3)`` points in frame ``b``.

    Returns:
        the points in frame ``a``, same shape as ``points_b``.

    Convention:
        The sparse form is Kornia's ``transform_points``. The dense channels-first form is a
        single batched ``R X + t`` (no permute to Kornia's ``(B, N, 3)`` layout and back).

    Example:
        >>> a_T_b = torch.eye(4).unsqueeze(0)
        >>> a_T_b[0, 0, 3] = 1.0
        >>> transform_points(a_T_b, torch.zeros(1, 2, 3))
        tensor([[[1., 0., 0.],
                 [1., 0., 0.]]])
    """
    check_tensor(points_b, "points_b")
    check_pose(a_T_b, "a_T_b", batch=points_b.shape[0] if points_b.dim() > 0 else None)
    if points_b.dim() == 4 and points_b.shape[1] == 3:
        B, _, H, W = points_b.shape
        flat = points_b.reshape(B, 3, H * W)
        out = torch.matmul(a_T_b[:, :3, :3], flat) + a_T_b[:, :3, 3:]
        return out.view(B, 3, H, W)
    if points_b.dim() == 3 and points_b.shape[-1] == 3:
        return _kornia_transform_points(a_T_b, points_b)
    raise ValueError(
        f"points_b must have shape (B, 3, H, W) or (B, N, 3), got {tuple(points_b.shape)}"
    )


#: the cross-product generators: ``[phi]_x = phi @ _SKEW.view(3, 9)`` viewed as ``(B, 3, 3)``
_SKEW = torch.tensor(
    [
        [[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]],
        [[0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [-1.0, 0.0, 0.0]],
        [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]],
    ]
)
#: below this angle (radians) the Rodrigues coefficients use their Taylor series
_SMALL_ANGLE = 1e-3


def _so3_exp(phi: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``Exp(phi)`` ``(B, 3, 3)`` of rotation vectors ``phi`` ``(B, 3)``.

    Rodrigues in the form ``cos(a) I + sinc(a) [phi]_x + (1 - cos a) / a^2 phi phi^T`` with
    ``a = |phi|``, and the Taylor series ``1 - a^2 / 6`` and ``1/2 - a^2 / 24`` of the two
    coefficients below ``_SMALL_ANGLE`` (finite values and gradients at ``phi = 0``). It is
    the function of Kornia's ``axis_angle_to_rotation_matrix``, written here because that one
    evaluates both of its branches for every item in about a hundred small operations, where
    the solver of :mod:`dyna_geom.alignment` calls it at every iteration; this one takes about
    twenty. ``tests/test_geometry.py`` checks it against Kornia's, values and gradients.

    Example:
        >>> R = _so3_exp(torch.tensor([[0.0, 0.0, 1.5707963]]))
        >>> torch.allclose(R[0], torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), atol=1e-6)
        True
    """
    B = phi.shape[0]
    a2 = (phi * phi).sum(1)
    small = a2 < _SMALL_ANGLE**2
    a = torch.where(small, torch.ones_like(a2), a2).sqrt()
    cos = torch.cos(a)
    sinc = torch.where(small, 1.0 - a2 / 6.0, torch.sin(a) / a)
    cosc = torch.where(small, 0.5 - a2 / 24.0, (1.0 - cos) / (a * a))
    cos = torch.where(small, 1.0 - 0.5 * a2, cos)
    skew = (phi @ _SKEW.to(phi).view(3, 9)).view(B, 3, 3)
    outer = phi[:, :, None] * phi[:, None, :]
    eye = torch.eye(3, device=phi.device, dtype=phi.dtype)
    return torch.addcmul(
        torch.addcmul(cos[:, None, None] * eye, sinc[:, None, None], skew),
        cosc[:, None, None],
        outer,
    )


def _no_autocast(x: torch.Tensor) -> contextlib.AbstractContextManager[Any]:
    """Autocast off (where it is on) on ``x``'s device, so that geometry runs in its inputs'
    dtype."""
    device = x.device.type
    if torch.is_autocast_enabled(device):
        return torch.autocast(device, enabled=False)
    return contextlib.nullcontext()


def _at_least_float32(x: torch.Tensor) -> torch.Tensor:
    """``x`` in float32 if it is float16 or bfloat16, else unchanged (float64 stays)."""
    return x.float() if x.dtype in (torch.float16, torch.bfloat16) else x


def _compose(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    bottom = torch.zeros(R.shape[0], 1, 4, device=R.device, dtype=R.dtype)
    bottom[:, 0, 3] = 1.0
    return torch.cat((torch.cat((R, t.unsqueeze(-1)), 2), bottom), 1)


def pose_from_axis_angle(
    axis_angle: torch.Tensor, translation: torch.Tensor, invert: bool = False
) -> torch.Tensor:
    """Build a rigid transform from an axis-angle rotation and a translation.

    Args:
        axis_angle: ``(B, 3)`` rotation vector (axis times angle, radians).
        translation: ``(B, 3)`` translation.
        invert: return the inverse transform ``[R^T | -R^T t]`` instead of ``[R | t]``: the
            parametrisation of Monodepth2's pose decoder, which predicts the motion of frame
            t -> s for a source after the target and inverts it for a source before it.

    Returns:
        ``(B, 4, 4)`` transform.

    Convention:
        Rotation by Kornia's ``axis_angle_to_rotation_matrix`` (Rodrigues, differentiable at
        the identity and finite at 180 degrees). ``invert`` is the exact closed-form inverse,
        so ``pose(r, t) @ pose(r, t, invert=True) == I``. Computed in float32 for float16 or
        bfloat16 inputs, with autocast off (float64 stays float64): the pose of a network
        trained under autocast is a float32 pose.

    Example:
        >>> T = pose_from_axis_angle(torch.zeros(1, 3), torch.tensor([[1.0, 2.0, 3.0]]), invert=True)
        >>> T[0, :3, 3]
        tensor([-1., -2., -3.])
    """
    check_tensor(axis_angle, "axis_angle")
    check_tensor(translation, "translation")
    if axis_angle.dim() != 2 or axis_angle.shape[1] != 3:
        raise ValueError(f"axis_angle must have shape (B, 3), got {tuple(axis_angle.shape)}")
    if translation.dim() != 2 or translation.shape[1] != 3:
        raise ValueError(f"translation must have shape (B, 3), got {tuple(translation.shape)}")
    check_same_batch([("axis_angle", axis_angle), ("translation", translation)])
    with _no_autocast(axis_angle):
        axis_angle, translation = _at_least_float32(axis_angle), _at_least_float32(translation)
        R = axis_angle_to_rotation_matrix(axis_angle)
        if invert:
            R = R.transpose(1, 2)
            return _compose(R, -torch.matmul(R, translation.unsqueeze(-1)).squeeze(-1))
        return _compose(R, translation)


def invert_pose(a_T_b: torch.Tensor) -> torch.Tensor:
    """Closed-form inverse ``b_T_a`` of a rigid transform ``a_T_b`` ``(B, 4, 4)``.

    Example:
        >>> T = pose_from_axis_angle(torch.tensor([[0.1, 0.2, 0.3]]), torch.ones(1, 3))
        >>> torch.allclose(invert_pose(T) @ T, torch.eye(4), atol=1e-6)
        True
    """
    check_pose(a_T_b, "a_T_b")
    R_inv = a_T_b[:, :3, :3].transpose(1, 2)
    return _compose(R_inv, -torch.matmul(R_inv, a_T_b[:, :3, 3:]).squeeze(-1))


def scale_intrinsics(K: torch.Tensor, scale_x: float, scale_y: float | None = None) -> torch.Tensor:
    """Intrinsics of the same camera for an image resized by ``(scale_x, scale_y)``.

    Args:
        K: ``(B, 3, 3)`` pixel intrinsics at the original size.
        scale_x: new width / old width (e.g. ``1 / 2**k`` for pyramid level ``k``).
        scale_y: new height / old height (default: ``scale_x``).

    Returns:
        ``(B, 3, 3)`` intrinsics at the new size.

    Convention:
        Exact under the integer-pixel-centre rule: a pixel centre ``u`` sits at ``u + 0.5`` from
        the image edge, so ``u' = (u + 0.5) s - 0.5``: ``fx' = s fx``, ``cx' = (cx + 0.5) s - 0.5``
        (not the naive ``s cx``, which is off by ``(1 - s) / 2`` pixels of the new image:
        0.25 px at stride 2, 0.48 px at stride 32).

    Example:
        >>> K = torch.tensor([[[100.0, 0.0, 319.5], [0.0, 100.0, 95.5], [0.0, 0.0, 1.0]]])
        >>> scale_intrinsics(K, 0.5)[0]
        tensor([[ 50.0000,   0.0000, 159.5000],
                [  0.0000,  50.0000,  47.5000],
                [  0.0000,   0.0000,   1.0000]])
    """
    check_intrinsics(K, "K")
    sx = float(scale_x)
    sy = sx if scale_y is None else float(scale_y)
    if not (sx > 0 and sy > 0):
        raise ValueError(f"scale_x and scale_y must be positive, got ({sx}, {sy})")
    out = K.clone()
    out[:, 0, :2] = K[:, 0, :2] * sx
    out[:, 1, 1] = K[:, 1, 1] * sy
    out[:, 0, 2] = (K[:, 0, 2] + 0.5) * sx - 0.5
    out[:, 1, 2] = (K[:, 1, 2] + 0.5) * sy - 0.5
    return out


def intrinsics_from_normalized(
    K_norm: torch.Tensor, height: int, width: int, convention: str = "exact"
) -> torch.Tensor:
    """Pixel intrinsics from the normalised form of KITTI tooling (Monodepth2's loaders).

    Args:
        K_norm: ``(3, 3)``, ``(4, 4)``, ``(B, 3, 3)`` or ``(B, 4, 4)`` normalised intrinsics:
            row 0 divided by the image width, row 1 by the height (``cx = 0.5`` is centred).
        height: target image height in pixels.
        width: target image width in pixels.
        convention: ``"exact"`` (default) reads normalised coordinates as positions over the
            image extent (0 = left edge, 1 = right edge), so ``cx = cx_n W - 0.5`` and a
            centred ``0.5`` becomes ``(W - 1) / 2``; ``"scale"`` multiplies as Monodepth2 does
            (``cx = cx_n W``), half a pixel to the right of the integer-centre convention.

    Returns:
        ``(B, 3, 3)`` pixel intrinsics (``B = 1`` for an unbatched input).

    Example:
        >>> K_norm = torch.tensor([[0.58, 0, 0.5, 0], [0, 1.92, 0.5, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
        >>> intrinsics_from_normalized(K_norm, 192, 640)[0]
        tensor([[371.2000,   0.0000, 319.5000],
                [  0.0000, 368.6400,  95.5000],
                [  0.0000,   0.0000,   1.0000]])
    """
    check_tensor(K_norm, "K_norm")
    if K_norm.dim() == 2:
        K_norm = K_norm.unsqueeze(0)
    if K_norm.dim() != 3 or K_norm.shape[-2:] not in ((3, 3), (4, 4)):
        raise ValueError(
            f"K_norm must have shape (3, 3), (4, 4), (B, 3, 3) or (B, 4, 4), got {tuple(K_norm.shape)}"
        )
    if convention not in ("exact", "scale"):
        raise ValueError(f"convention must be 'exact' or 'scale', got {convention!r}")
    if height <= 0 or width <= 0:
        raise ValueError(f"height and width must be positive, got ({height}, {width})")
    K = K_norm[:, :3, :3].clone()
    K[:, 0] = K[:, 0] * width
    K[:, 1] = K[:, 1] * height
    if convention == "exact":
        K[:, 0, 2] = K[:, 0, 2] - 0.5
        K[:, 1, 2] = K[:, 1, 2] - 0.5
    return check_intrinsics(K, "K_norm")
