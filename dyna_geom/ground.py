"""The ground plane under the camera, fitted robustly to 3D points, and the scale it implies.

A car's camera sits at a known height above the road (1.65 m on KITTI; the synthetic items
carry theirs). Points of the road in front of the car, in any scale, give the camera's height
in that scale; the camera height over it is the factor to metres. The same fit serves two
callers: the two-view pose (:mod:`dyna_geom.epipolar`) scales its unit translation with it,
and metric depth at test time scales a predicted depth with it.

Convention:
    Camera axes x right, y down, z forward (``docs/conventions.md``). The plane is
    ``n . X = d`` with the unit normal ``n`` pointing down (``n_y > 0``) and ``d > 0`` the
    camera's height above it, in the points' scale.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from dyna_geom._checks import check_bchw, check_mask
from dyna_geom.geometry import backproject

__all__ = ["GroundPlane", "fit_ground_plane", "ground_scale", "depth_scale"]


class GroundPlane(NamedTuple):
    """The result of :func:`fit_ground_plane` (one entry per batch item).

    Attributes:
        normal: ``(B, 3)`` unit normal, pointing down (into the ground).
        height: ``(B,)`` the camera's height above the plane, in the points' scale (``nan``
            where not ``usable``).
        inliers: ``(B, 1, H, W)`` bool, the points on the plane.
        usable: ``(B,)`` bool: enough points agree on a plane within ``max_tilt`` of level.
    """

    normal: torch.Tensor
    height: torch.Tensor
    inliers: torch.Tensor
    usable: torch.Tensor


def fit_ground_plane(
    points: torch.Tensor,
    valid: torch.Tensor,
    hypotheses: int = 256,
    tolerance: float = 0.05,
    max_tilt_deg: float = 15.0,
    min_points: int = 50,
    min_fraction: float = 0.3,
    generator: torch.Generator | None = None,
) -> GroundPlane:
    """Fit the road plane under the camera to 3D points by RANSAC, batched.

    Each hypothesis is the plane through three random valid points; planes tilted more than
    ``max_tilt_deg`` from level (normal against the camera's down axis ``(0, 1, 0)``) or not
    below the camera are discarded. A point is on a plane when its height above it is within a
    factor ``exp(±tolerance)`` of the plane's distance ``d``: a band in log height, so the test
    is scale-free (at unit baseline and in metres it is the same) and no plane's band is
    wider for being lower. The plane with the most points wins; its normal is refitted to them by least squares
    and its distance is their median height.
    A car close in front is a vertical face and a sidewalk a small patch: neither outvotes the
    road while the road holds most of the points given.

    Written by hand because neither OpenCV nor Kornia fits a plane robustly; the fit is a
    few tensor operations per item, so it runs on any device.

    Args:
        points: ``(B, 3, H, W)`` points in the camera frame, any scale.
        valid: ``(B, 1, H, W)`` bool, the points that may be road (e.g. the image's bottom
            rows, textured and triangulated).
        hypotheses: three-point samples per item.
        tolerance: the inlier band's half-width in log height: a point is on the plane when
            its height above it lies within a factor exp(±tolerance) of the plane's.
        max_tilt_deg: the largest angle between a hypothesis' normal and ``(0, 1, 0)``.
        min_points, min_fraction: the winning plane needs this many inliers and this share of
            the valid points, else the item is not ``usable``.
        generator: random generator of the samples (default: one seeded alike for each item,
            so each item's fit is a pure function of its own points, whatever the batch).

    Returns:
        :class:`GroundPlane`.

    Example:
        >>> u = torch.linspace(-4, 4, 20)
        >>> x, z = torch.meshgrid(u, u + 8, indexing="ij")
        >>> road = torch.stack([x, torch.full_like(x, 1.6), z])[None]  # 1.6 below the camera
        >>> plane = fit_ground_plane(road, torch.ones(1, 1, 20, 20, dtype=torch.bool))
        >>> round(plane.height.item(), 4), plane.usable.item()
        (1.6, True)
    """
    check_bchw(points, "points", channels=3)
    check_mask(valid, "valid", like=points)
    if hypotheses < 1 or tolerance <= 0 or not 0 < max_tilt_deg < 90:
        raise ValueError(
            "hypotheses must be >= 1, tolerance > 0 and max_tilt_deg in (0, 90), got "
            f"{hypotheses}, {tolerance} and {max_tilt_deg}"
        )
    B = points.shape[0]
    pts = points.detach().flatten(2).transpose(1, 2).double()  # (B, N, 3)
    ok = valid.flatten(1) & torch.isfinite(pts).all(-1)
    normal = pts.new_zeros(B, 3)
    normal[:, 1] = 1.0
    height = pts.new_full((B,), math.nan)
    inliers = torch.zeros_like(ok)
    for b in range(B):
        idx = ok[b].nonzero()[:, 0]
        if len(idx) < 3:
            continue
        gen = generator or torch.Generator(device=points.device).manual_seed(0)  # per item
        fit = _fit_one(pts[b, idx], hypotheses, tolerance, max_tilt_deg, gen)
        if fit is not None:
            normal[b], height[b] = fit[0], fit[1]
            inliers[b, idx[fit[2]]] = True
    count = inliers.sum(-1)
    usable = (count >= min_points) & (count >= min_fraction * ok.sum(-1)) & (height > 0)
    height = torch.where(usable, height, torch.full_like(height, math.nan))
    shape = (B, 1, *points.shape[-2:])
    return GroundPlane(
        normal.to(points.dtype), height.to(points.dtype), inliers.view(shape), usable
    )


def _fit_one(
    pts: torch.Tensor, m: int, tolerance: float, max_tilt_deg: float, gen: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
    """One item's fit to its ``(n, 3)`` valid points: ``(normal, height, inlier mask (n,))``,
    or ``None`` when no hypothesis is level and below the camera."""
    n = len(pts)
    idx = torch.randint(n, (m, 3), generator=gen, device=pts.device)
    tri = pts[idx]  # (m, 3, 3)
    normal = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = normal.norm(dim=-1, keepdim=True)
    normal = normal / length.clamp(min=1e-30)
    normal = normal * torch.where(normal[:, 1:2] < 0, -1.0, 1.0)
    d = (normal * tri[:, 0]).sum(-1)
    good = (normal[:, 1] >= math.cos(math.radians(max_tilt_deg))) & (length[:, 0] > 1e-12)
    good &= d > 0
    if not bool(good.any()):
        return None
    normal, d = normal[good], d[good]
    on = ((pts @ normal.T).clamp(min=1e-30) / d).log().abs() <= tolerance  # (n, m')
    best = int(on.sum(0).argmax())
    inl = on[:, best]
    fit_n = _principal_normal(pts[inl]) if int(inl.sum()) >= 3 else normal[best]
    if fit_n[1] < math.cos(math.radians(max_tilt_deg)):
        fit_n = normal[best]
    heights = pts @ fit_n
    inl = (heights.clamp(min=1e-30) / d[best]).log().abs() <= tolerance
    return fit_n, heights[inl].median() if bool(inl.any()) else d[best], inl


def _principal_normal(pts: torch.Tensor) -> torch.Tensor:
    """The unit normal of the least-squares plane of ``(n, 3)`` points, pointing down."""
    centred = pts - pts.mean(0)
    _, vecs = torch.linalg.eigh(centred.T @ centred)
    fit = vecs[:, 0]
    return fit * (-1.0 if fit[1] < 0 else 1.0)


def ground_scale(
    points: torch.Tensor,
    valid: torch.Tensor,
    camera_height: torch.Tensor | float,
    **fit_kwargs: float | int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The factor that puts ``points`` in metres: the camera's height over its height above
    the fitted road plane (:func:`fit_ground_plane`).

    Args:
        points: ``(B, 3, H, W)`` points in the camera frame, any scale (unit-baseline
            triangulation, or a predicted depth backprojected).
        valid: ``(B, 1, H, W)`` bool, the points that may be road.
        camera_height: the camera's height above the road in metres, a float or ``(B,)``.
        **fit_kwargs: settings of :func:`fit_ground_plane`.

    Returns:
        ``(scale, usable)``, each ``(B,)``: multiply the points (or the depth, or the
        translation they were triangulated with) by ``scale``; ``scale`` is ``nan`` where no
        road was found (``usable`` False), never a silent wrong factor.

    Example:
        >>> u = torch.linspace(-4, 4, 20)
        >>> x, z = torch.meshgrid(u, u + 8, indexing="ij")
        >>> road = torch.stack([x, torch.full_like(x, 0.8), z])[None]  # at half scale
        >>> scale, usable = ground_scale(road, torch.ones(1, 1, 20, 20, dtype=torch.bool), 1.6)
        >>> round(scale.item(), 4), usable.item()
        (2.0, True)
    """
    plane = fit_ground_plane(points, valid, **fit_kwargs)  # type: ignore[arg-type]
    h = torch.as_tensor(camera_height, dtype=plane.height.dtype, device=points.device)
    if not bool((h > 0).all()) or not bool(torch.isfinite(h).all()):
        raise ValueError(f"camera_height must be finite and > 0, got {camera_height}")
    return h / plane.height, plane.usable


def depth_scale(
    depth: torch.Tensor,
    K: torch.Tensor,
    camera_height: torch.Tensor | float,
    road_rows: float = 0.25,
    max_tilt_deg: float = 2.0,
    **fit_kwargs: float | int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The factor that puts a depth map in metres: the road in its bottom rows, backprojected
    (:func:`~dyna_geom.geometry.backproject`), must lie ``camera_height`` below the camera
    (:func:`ground_scale`), on a plane level within ``max_tilt_deg``.

    Args:
        depth: ``(B, 1, H, W)`` depth in any scale (0 or less: no measurement).
        K: ``(B, 3, 3)`` pixel intrinsics.
        camera_height: the camera's height above the road in metres, a float or ``(B,)``.
        road_rows: the share of the rows, from the bottom, that may be road.
        max_tilt_deg: the largest tilt of the road plane from the camera's level
            (:func:`fit_ground_plane`'s, 15 there). A car's camera is level within a degree or
            two; the camera height is the plane's distance from the camera, so a tilt of
            ``a`` fitted to road points ``z`` ahead moves it by about ``z sin(a)`` (0.26 m at
            15 m and 1 degree), and the slope is the least reliable part of a predicted road.
            A camera pitched more than this finds no road (``usable`` False): raise it.
        **fit_kwargs: other settings of :func:`fit_ground_plane`.

    Returns:
        ``(scale, usable)``, each ``(B,)``: ``depth * scale`` is in metres; ``nan`` and False
        where no road was found.

    Example:
        >>> K = torch.tensor([[[50.0, 0, 31.5], [0, 50.0, 15.5], [0, 0, 1]]])
        >>> rows = (torch.arange(32.0) - 15.5).clamp(min=0.5).view(1, 1, 32, 1)
        >>> depth = (50.0 * 0.8 / rows).expand(1, 1, 32, 64)  # a road 0.8 below, half scale
        >>> scale, usable = depth_scale(depth, K, camera_height=1.6)
        >>> round(scale.item(), 4), usable.item()
        (2.0, True)
    """
    check_bchw(depth, "depth", channels=1)
    if not 0 < road_rows <= 1:
        raise ValueError(f"road_rows must be in (0, 1], got {road_rows}")
    H = depth.shape[-2]
    valid = depth > 0
    valid[..., : H - max(int(round(road_rows * H)), 1), :] = False
    points = backproject(depth.detach().double().clamp(min=1e-12), K.double())
    return ground_scale(points, valid, camera_height, max_tilt_deg=max_tilt_deg, **fit_kwargs)
