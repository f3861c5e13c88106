"""Two-view ego-motion from dense optical flow: no learning, no training.

:func:`two_view_pose` gives the rotation and the direction of travel between two frames:
OpenCV's DIS optical flow (:func:`dis_flow`) supplies dense correspondences, a RANSAC
essential matrix (OpenCV's ``findEssentialMat`` with USAC on the CPU, or Kornia's
``RANSAC(model_type="essential")``, which runs where the tensors are) keeps the rigid ones,
and the cheirality test of ``recoverPose`` picks the one of four decompositions with the
points in front of both cameras. :func:`metric_two_view_pose` adds the length: a plane sweep
over the image's bottom rows (:func:`road_height`) finds the road at unit baseline, whose
distance is the camera's known height. :func:`triangulate_flow` gives the 3D points of any
pixels from their flow (OpenCV's ``triangulatePoints``). :func:`beyond_road` finds the pixels
whose flow places them beyond the road plane, where nothing static can be: what moves with
the camera.

A pair whose motion the geometry cannot tell is flagged (``usable`` False), never returned
as a confident pose: too few textured pixels (flat frames), no motion, no parallax once the
rotation is taken out (pure rotation: the direction is undefined), or too few inliers.

Convention:
    Images ``(B, C, H, W)`` in [0, 1] (the estimate uses their grey mean, at 8 bit);
    ``K`` ``(B, 3, 3)`` pixel intrinsics, pixel centres at integer coordinates; flow
    ``(B, 2, H, W)`` in pixels, ``(du, dv)``: pixel ``(u, v)`` of the target is at
    ``(u + du, v + dv)`` in the source. Poses are ``src_T_tgt`` (``X_src = R X_tgt + t``);
    :func:`two_view_pose`'s translation has unit length (identity where not usable). Every
    function works on detached values and returns tensors on the input's device; nothing
    flows back into the images.
"""

from __future__ import annotations

import functools
from typing import Literal, NamedTuple

import cv2
import numpy as np
import torch

from dyna_geom._checks import (
    check_bchw,
    check_intrinsics,
    check_mask,
    check_pose,
    check_same_batch,
    check_same_hw,
)

__all__ = [
    "TwoViewPose",
    "REASONS",
    "dis_flow",
    "two_view_pose",
    "triangulate_flow",
    "road_height",
    "metric_two_view_pose",
    "beyond_road",
]

#: Codes of :attr:`TwoViewPose.reason`: why a pair is not usable (0: it is).
REASONS: tuple[str, ...] = ("ok", "flat", "no_motion", "few_inliers", "pure_rotation", "no_road")
OK, FLAT, NO_MOTION, FEW_INLIERS, PURE_ROTATION, NO_ROAD = range(len(REASONS))

Estimator = Literal["opencv", "opencv_ransac", "kornia"]
#: the inliers (evenly spread over their list) that vote in ``recoverPose``'s cheirality test:
#: the vote only picks one of the essential matrix's four decompositions
_CHEIRALITY_VOTES = 1000
_OPENCV_METHODS = {"opencv": cv2.USAC_ACCURATE, "opencv_ransac": cv2.RANSAC}


class TwoViewPose(NamedTuple):
    """The result of :func:`two_view_pose` (and :func:`metric_two_view_pose`).

    Attributes:
        src_T_tgt: ``(B, 4, 4)``: the rotation and the translation (unit length from
            :func:`two_view_pose`, in metres from :func:`metric_two_view_pose`); the identity
            where not ``usable``.
        inliers: ``(B, 1, H, W)`` bool, the sampled pixels the essential matrix keeps.
        usable: ``(B,)`` bool: the pose can be trusted.
        reason: ``(B,)`` int64, an index into :data:`REASONS` (0 where usable).
        flow: ``(B, 2, H, W)`` the flow the pose was estimated from.
    """

    src_T_tgt: torch.Tensor
    inliers: torch.Tensor
    usable: torch.Tensor
    reason: torch.Tensor
    flow: torch.Tensor


def _grey_u8(image: torch.Tensor) -> np.ndarray:
    """``(C, H, W)`` in [0, 1] -> ``(H, W)`` uint8 grey."""
    grey = image.detach().float().mean(0).clamp(0, 1) * 255.0
    return grey.round().to(torch.uint8).cpu().numpy()


def dis_flow(
    image_tgt: torch.Tensor,
    image_src: torch.Tensor,
    preset: int = cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
    finest_scale: int | None = 0,
) -> torch.Tensor:
    """Dense optical flow from the target to the source by OpenCV's DIS (Kroeger et al. 2016).

    Args:
        image_tgt, image_src: ``(B, C, H, W)`` in [0, 1].
        preset: ``cv2.DISOPTICAL_FLOW_PRESET_{ULTRAFAST, FAST, MEDIUM}``.
        finest_scale: the finest pyramid level DIS solves (0: full resolution, where the
            road's large displacements near the bottom rows are half as wrong as at the
            preset's level 1); ``None``: the preset's.

    Returns:
        ``(B, 2, H, W)`` float32 flow in pixels on the input's device (module docstring).

    Example:
        >>> y, x = torch.meshgrid(torch.arange(64.0), torch.arange(96.0), indexing="ij")
        >>> tgt = (0.5 + 0.25 * torch.sin(x / 3) * torch.cos(y / 4)).expand(1, 3, 64, 96)
        >>> src = torch.roll(tgt, 2, dims=3)  # the texture moved 2 px right in the source
        >>> (dis_flow(tgt, src)[0, :, 20:44, 20:76].mean((1, 2)).round() + 0.0).tolist()
        [2.0, 0.0]
    """
    check_bchw(image_tgt, "image_tgt")
    check_bchw(image_src, "image_src")
    check_same_batch([("image_tgt", image_tgt), ("image_src", image_src)])
    check_same_hw([("image_tgt", image_tgt), ("image_src", image_src)])
    dis = cv2.DISOpticalFlow_create(preset)  # type: ignore[attr-defined]
    if finest_scale is not None:
        dis.setFinestScale(finest_scale)
    flows = [
        dis.calc(_grey_u8(t), _grey_u8(s), None) for t, s in zip(image_tgt, image_src, strict=True)
    ]
    out = torch.from_numpy(np.stack(flows)).permute(0, 3, 1, 2).contiguous()
    return out.to(image_tgt.device)


def _texture(grey: np.ndarray, threshold: float) -> np.ndarray:
    """Pixels whose Sobel gradient magnitude (grey levels per pixel) reaches ``threshold``."""
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    return np.hypot(gx, gy) >= threshold


def _samples(
    grey: np.ndarray, flow: np.ndarray, stride: int, texture: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The textured grid pixels whose flow stays inside the source: ``(N, 2)`` target and
    source coordinates and their flat pixel indices."""
    H, W = grey.shape
    keep = np.zeros((H, W), bool)
    keep[stride // 2 :: stride, stride // 2 :: stride] = True
    keep &= _texture(grey, texture)
    v, u = np.nonzero(keep)
    pts_tgt = np.stack([u, v], 1).astype(np.float64)
    pts_src = pts_tgt + flow[v, u].astype(np.float64)
    inside = (
        (pts_src[:, 0] >= 0)
        & (pts_src[:, 0] <= W - 1)
        & (pts_src[:, 1] >= 0)
        & (pts_src[:, 1] <= H - 1)
    )
    return pts_tgt[inside], pts_src[inside], (v * W + u)[inside]


def _essential_opencv(
    pts_tgt: np.ndarray, pts_src: np.ndarray, K: np.ndarray, threshold: float, method: int
) -> tuple[np.ndarray | None, np.ndarray]:
    E, mask = cv2.findEssentialMat(
        pts_tgt, pts_src, K, method=method, prob=0.999, threshold=threshold, maxIters=2000
    )
    if E is None or E.shape != (3, 3):  # several solutions are stacked: keep the first
        E = None if E is None else E[:3]
    return E, (mask.ravel() > 0) if mask is not None else np.zeros(len(pts_tgt), bool)


def _essential_kornia(
    pts_tgt: np.ndarray, pts_src: np.ndarray, K: np.ndarray, threshold: float, device: torch.device
) -> tuple[np.ndarray | None, np.ndarray]:
    from kornia.geometry.ransac import RANSAC

    Kinv = np.linalg.inv(K)
    to_norm = lambda p: (np.c_[p, np.ones(len(p))] @ Kinv.T)[:, :2]  # noqa: E731
    x_tgt = torch.as_tensor(to_norm(pts_tgt), dtype=torch.float64, device=device)
    x_src = torch.as_tensor(to_norm(pts_src), dtype=torch.float64, device=device)
    focal = 0.5 * (K[0, 0] + K[1, 1])
    ransac = RANSAC("essential", inl_th=threshold / focal, max_iter=20, seed=0)
    E, inliers = ransac(x_tgt, x_src)
    if not bool(inliers.any()):
        return None, inliers.cpu().numpy()
    return E.double().cpu().numpy(), inliers.cpu().numpy()


def _pose_one(
    grey: np.ndarray,
    flow: np.ndarray,
    K: np.ndarray,
    settings: dict[str, float],
    estimator: Estimator,
    device: torch.device,
) -> tuple[np.ndarray, np.ndarray, int]:
    """One pair: ``(src_T_tgt (4, 4), inlier flat indices, reason)``."""
    T = np.eye(4)
    pts_tgt, pts_src, idx = _samples(grey, flow, int(settings["stride"]), settings["texture"])
    if len(pts_tgt) < settings["min_points"]:
        return T, idx[:0], FLAT
    if np.median(np.linalg.norm(pts_src - pts_tgt, axis=1)) < settings["min_flow"]:
        return T, idx[:0], NO_MOTION
    if estimator in _OPENCV_METHODS:
        method = _OPENCV_METHODS[estimator]
        E, mask = _essential_opencv(pts_tgt, pts_src, K, settings["threshold"], method)
    else:
        E, mask = _essential_kornia(pts_tgt, pts_src, K, settings["threshold"], device)
    if E is None or mask.sum() < max(settings["min_inliers"], settings["min_fraction"] * len(mask)):
        return T, idx[:0], FEW_INLIERS
    a, b = pts_tgt[mask], pts_src[mask]
    vote = np.linspace(0, len(a) - 1, min(len(a), _CHEIRALITY_VOTES)).astype(np.int64)
    _, R, t, _ = cv2.recoverPose(E, a[vote], b[vote], K)
    T[:3, :3], T[:3, 3] = R, t.ravel() / max(float(np.linalg.norm(t)), 1e-12)
    rays = np.c_[a, np.ones(len(a))] @ np.linalg.inv(K).T @ R.T @ K.T
    derotated = rays[:, :2] / np.clip(rays[:, 2:], 1e-9, None)
    # the 90th percentile: a car driving with the camera has no parallax, and it can fill half
    # the inliers of a forward motion
    if np.percentile(np.linalg.norm(b - derotated, axis=1), 90) < settings["min_parallax"]:
        return np.block([[R, np.zeros((3, 1))], [np.zeros((1, 3)), 1.0]]), idx[mask], PURE_ROTATION
    return T, idx[mask], OK


def two_view_pose(
    image_tgt: torch.Tensor,
    image_src: torch.Tensor,
    K: torch.Tensor,
    flow: torch.Tensor | None = None,
    estimator: Estimator = "opencv",
    stride: int = 2,
    texture: float = 2.0,
    threshold: float = 0.5,
    min_points: int = 200,
    min_flow: float = 0.25,
    min_parallax: float = 0.25,
    min_inliers: int = 100,
    min_fraction: float = 0.3,
) -> TwoViewPose:
    """The rotation and direction of travel between two frames, from dense flow, batched.

    Args:
        image_tgt, image_src: ``(B, C, H, W)`` in [0, 1], target and source frames.
        K: ``(B, 3, 3)`` pixel intrinsics (the same camera for both frames).
        flow: ``(B, 2, H, W)`` target -> source flow; ``None``: :func:`dis_flow`.
        estimator: ``"opencv"`` (``cv2.findEssentialMat`` with ``USAC_ACCURATE``: 5-point
            samples, local optimisation of the inliers; on the CPU), ``"opencv_ransac"``
            (the same with plain ``RANSAC``: no local optimisation) or ``"kornia"``
            (``kornia.geometry.ransac.RANSAC("essential")`` on the images' device).
        stride: sample every ``stride``-th pixel of each row and column.
        texture: the smallest grey gradient (levels per pixel, 0..255 scale) a sample needs:
            flow on flat regions is guessed, not measured.
        threshold: the RANSAC inlier threshold in pixels.
        min_points: fewer textured samples: ``"flat"``.
        min_flow: a smaller median flow (pixels): ``"no_motion"``.
        min_parallax: a smaller 90th percentile of the inliers' flow once the rotation is
            taken out (pixels): ``"pure_rotation"`` (the rotation is returned, the translation
            is zero).
        min_inliers, min_fraction: fewer inliers, or a smaller share: ``"few_inliers"``.

    Returns:
        :class:`TwoViewPose`; ``src_T_tgt`` in ``K``'s dtype with a unit translation.

    Convention:
        See the module docstring. Moving objects are outliers of the essential matrix
        unless they move along the epipolar lines (a car driving with the camera has no flow,
        which every forward motion explains: it does not bias the direction).

    Example:
        >>> from dyna_geom.data import SyntheticScenes
        >>> item = SyntheticScenes("test", height=128, width=448, frame_ids=(0, -1), length=1)[0]
        >>> est = two_view_pose(item["image"][:1], item["image"][1:], item["K"][None])
        >>> t_true = item["pose"][0, :3, 3] / item["pose"][0, :3, 3].norm()
        >>> bool(est.usable[0]), float(est.src_T_tgt[0, :3, 3] @ t_true) > 0.99
        (True, True)
    """
    check_bchw(image_tgt, "image_tgt")
    check_bchw(image_src, "image_src")
    check_same_batch([("image_tgt", image_tgt), ("image_src", image_src)])
    check_same_hw([("image_tgt", image_tgt), ("image_src", image_src)])
    K = check_intrinsics(K, "K", batch=image_tgt.shape[0])
    if estimator not in (*_OPENCV_METHODS, "kornia"):
        raise ValueError(
            f"estimator must be one of {(*_OPENCV_METHODS, 'kornia')}, got {estimator!r}"
        )
    if stride < 1 or threshold <= 0:
        raise ValueError(f"stride must be >= 1 and threshold > 0, got {stride} and {threshold}")
    if flow is None:
        flow = dis_flow(image_tgt, image_src)
    elif tuple(flow.shape) != (image_tgt.shape[0], 2, *image_tgt.shape[-2:]):
        raise ValueError(
            f"flow must have shape (B, 2, H, W) = {(image_tgt.shape[0], 2, *image_tgt.shape[-2:])}, "
            f"got {tuple(flow.shape)}"
        )
    settings = {
        "stride": stride,
        "texture": texture,
        "threshold": threshold,
        "min_points": min_points,
        "min_flow": min_flow,
        "min_parallax": min_parallax,
        "min_inliers": min_inliers,
        "min_fraction": min_fraction,
    }
    B, (H, W) = image_tgt.shape[0], image_tgt.shape[-2:]
    flow_np = flow.detach().float().permute(0, 2, 3, 1).cpu().numpy()
    K_np = K.detach().double().cpu().numpy()
    poses, reasons = np.tile(np.eye(4), (B, 1, 1)), np.zeros(B, np.int64)
    inliers = np.zeros((B, H * W), bool)
    for b in range(B):
        grey = _grey_u8(image_tgt[b])
        poses[b], idx, reasons[b] = _pose_one(
            grey, flow_np[b], K_np[b], settings, estimator, image_tgt.device
        )
        inliers[b, idx] = True
    dev = image_tgt.device
    return TwoViewPose(
        torch.from_numpy(poses).to(dev, K.dtype),
        torch.from_numpy(inliers).view(B, 1, H, W).to(dev),
        torch.from_numpy(reasons == OK).to(dev),
        torch.from_numpy(reasons).to(dev),
        flow,
    )


def triangulate_flow(
    flow: torch.Tensor, src_T_tgt: torch.Tensor, K: torch.Tensor, mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The target-frame 3D points of the pixels in ``mask``, triangulated from their flow by
    ``cv2.triangulatePoints`` (linear, DLT) at the pose's scale.

    Args:
        flow: ``(B, 2, H, W)`` target -> source flow in pixels.
        src_T_tgt: ``(B, 4, 4)`` the pose (its translation's length is the points' scale).
        K: ``(B, 3, 3)`` pixel intrinsics.
        mask: ``(B, 1, H, W)`` bool, the pixels to triangulate.

    Returns:
        ``(points, valid)``: ``(B, 3, H, W)`` points (0 outside ``valid``) and ``(B, 1, H, W)``
        bool: in ``mask`` and in front of both cameras.

    Example:
        >>> K = torch.tensor([[[100.0, 0, 31.5], [0, 100.0, 15.5], [0, 0, 1]]])
        >>> src_T_tgt = torch.eye(4)[None].clone(); src_T_tgt[0, 0, 3] = -0.5  # moved right
        >>> flow = torch.zeros(1, 2, 32, 64); flow[:, 0] = -5.0  # 100 * 0.5 / 10: depth 10
        >>> points, valid = triangulate_flow(flow, src_T_tgt, K, torch.ones(1, 1, 32, 64).bool())
        >>> round(points[0, 2, 16, 32].item(), 3), bool(valid.all())
        (10.0, True)
    """
    check_bchw(flow, "flow", channels=2)
    check_mask(mask, "mask", like=flow)
    B, (H, W) = flow.shape[0], flow.shape[-2:]
    v, u = np.mgrid[0:H, 0:W]
    pix = np.stack([u, v], -1).reshape(-1, 2).astype(np.float64)
    flow_np = flow.detach().double().permute(0, 2, 3, 1).reshape(B, -1, 2).cpu().numpy()
    T_np, K_np = src_T_tgt.detach().double().cpu().numpy(), K.detach().double().cpu().numpy()
    mask_np = mask.detach().reshape(B, -1).cpu().numpy()
    points = np.zeros((B, H * W, 3))
    valid = np.zeros((B, H * W), bool)
    for b in range(B):
        sel = np.nonzero(mask_np[b])[0]
        if len(sel) == 0:
            continue
        P_tgt = K_np[b] @ np.eye(3, 4)
        P_src = K_np[b] @ T_np[b, :3]
        X = cv2.triangulatePoints(P_tgt, P_src, pix[sel].T, (pix[sel] + flow_np[b, sel]).T)
        X = (X[:3] / np.where(np.abs(X[3:]) > 1e-12, X[3:], np.nan)).T
        z_src = X @ T_np[b, 2, :3] + T_np[b, 2, 3]
        ok = np.isfinite(X).all(1) & (X[:, 2] > 0) & (z_src > 0)
        points[b, sel[ok]] = X[ok]
        valid[b, sel[ok]] = True
    out = torch.from_numpy(points).permute(0, 2, 1).reshape(B, 3, H, W)
    return out.to(flow.device, flow.dtype), torch.from_numpy(valid).view(B, 1, H, W).to(flow.device)


def _sweep(
    grey_tgt: np.ndarray,
    grey_src: np.ndarray,
    K: np.ndarray,
    src_T_tgt: np.ndarray,
    normal: np.ndarray,
    heights: np.ndarray,
    rows: slice,
    keep: np.ndarray,
) -> np.ndarray:
    """Each kept road pixel's winning height: the index into ``heights`` whose plane-induced
    homography warps the source onto the target best (5x5 box of absolute differences).
    Only ``rows`` and the 2 rows above them (the box's reach) are warped."""
    H, W = grey_tgt.shape
    top = max(rows.start - 2, 0)
    shift = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, top], [0.0, 0.0, 1.0]])  # output row -> row
    Kinv, tgt = np.linalg.inv(K), grey_tgt[top:].astype(np.float32)
    best = np.full(keep.shape, np.inf, np.float32)
    winner = np.zeros(keep.shape, np.int64)
    for i, d in enumerate(heights):
        hom = K @ (src_T_tgt[:3, :3] + np.outer(src_T_tgt[:3, 3], normal) / d) @ Kinv @ shift
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        warped = cv2.warpPerspective(grey_src, hom, (W, H - top), flags=flags)
        cost = cv2.blur(np.abs(tgt - warped.astype(np.float32)), (5, 5))[rows.start - top :]
        lower = cost < best  # strict: a tie keeps the first height, as an argmin does
        best[lower], winner[lower] = cost[lower], i
    return winner[keep]


def _road_flow(
    K: np.ndarray,
    src_T_tgt: np.ndarray,
    normal: np.ndarray,
    d: float,
    rows: slice,
    keep: np.ndarray,
) -> float:
    """The median displacement (pixels) between the kept pixels' positions in the source under
    the road plane at height ``d`` and under the rotation alone (the plane at infinity)."""
    v, u = np.nonzero(keep)
    pix = np.stack([u, v + rows.start, np.ones_like(u)]).astype(np.float64)
    Kinv, R, t = np.linalg.inv(K), src_T_tgt[:3, :3], src_T_tgt[:3, 3]
    on_plane = K @ (R + np.outer(t, normal) / d) @ Kinv @ pix
    at_infinity = K @ R @ Kinv @ pix
    a = on_plane[:2] / np.clip(on_plane[2:], 1e-9, None)
    b = at_infinity[:2] / np.clip(at_infinity[2:], 1e-9, None)
    return float(np.median(np.linalg.norm(a - b, axis=0)))


def road_height(
    image_tgt: torch.Tensor,
    image_src: torch.Tensor,
    K: torch.Tensor,
    src_T_tgt: torch.Tensor,
    road_rows: float = 0.25,
    normal: tuple[float, float, float] = (0.0, 1.0, 0.0),
    search: tuple[float, float] = (0.3, 30.0),
    steps: int = 48,
    min_share: float = 0.05,
    min_road_flow: float = 3.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The camera's height above the road, in the units of ``src_T_tgt``'s translation, by a
    plane sweep over the image's bottom rows.

    Every candidate height ``d`` (``steps`` values spaced evenly in ``log d`` over ``search``)
    defines the road plane ``normal . X = d`` and its homography
    ``K (R + t normal^T / d) K^-1`` from the target to the source; each textured road pixel
    votes for the ``d`` whose warp of the source matches the target best (OpenCV's
    ``warpPerspective``, a 5x5 box of absolute grey differences), and the most-voted
    height, refined by a second sweep over its two neighbouring bins each side, wins. Cars, kerbs and
    sidewalks vote for other heights, so none moves the winner while the road holds the
    largest share of the votes; the two ends of the search never win (they hold every pixel
    whose height lies beyond them, such as a car driving with the camera). The sweep compares images, not flow: the road's large
    displacement and magnification near the bottom rows, where dense flow underestimates the
    motion, do not bias it.

    Args:
        image_tgt, image_src: ``(B, C, H, W)`` in [0, 1].
        K: ``(B, 3, 3)`` pixel intrinsics.
        src_T_tgt: ``(B, 4, 4)``, e.g. :func:`two_view_pose`'s (unit translation).
        road_rows: the share of the image's rows, from the bottom, that may be road.
        normal: the road's unit normal in the target camera frame (down; ``(0, 1, 0)`` for a
            camera mounted level).
        search: the smallest and largest height tried, in the translation's units.
        steps: heights per sweep.
        min_share: the winning height needs this share of the votes, else not ``usable``.
        min_road_flow: the median displacement (pixels) the translation gives the voting
            pixels on the winning plane (its warp against the rotation's alone); a smaller
            one cannot tell heights apart (a slow pair): not ``usable``.

    Returns:
        ``(height, usable)``, each ``(B,)``; ``height`` is ``nan`` where not usable.

    Example:
        >>> from dyna_geom.data import SyntheticScenes
        >>> item = SyntheticScenes("val", height=128, width=448, frame_ids=(0, -1), length=3)[2]
        >>> h, ok = road_height(item["image"][:1], item["image"][1:], item["K"][None],
        ...                     item["pose"][:1])  # the true pose: the height in metres
        >>> bool(ok[0]), abs(float(h[0]) / float(item["camera_height"]) - 1) < 0.05
        (True, True)
    """
    if not 0 < road_rows <= 1 or not 0 < search[0] < search[1] or steps < 3:
        raise ValueError(
            f"road_rows must be in (0, 1], search (lo, hi) with 0 < lo < hi and steps >= 3, "
            f"got {road_rows}, {search} and {steps}"
        )
    B, H = image_tgt.shape[0], image_tgt.shape[-2]
    rows = slice(H - max(int(round(road_rows * H)), 1), H)
    n = np.asarray(normal, np.float64) / np.linalg.norm(normal)
    T_np, K_np = src_T_tgt.detach().double().cpu().numpy(), K.detach().double().cpu().numpy()
    out, usable = np.full(B, np.nan), np.zeros(B, bool)
    coarse = np.exp(np.linspace(np.log(search[0]), np.log(search[1]), steps))
    step = np.log(coarse[1] / coarse[0])
    for b in range(B):
        grey_tgt, grey_src = _grey_u8(image_tgt[b]), _grey_u8(image_src[b])
        keep = _texture(grey_tgt, 2.0)[rows]
        if keep.sum() < 50 or np.linalg.norm(T_np[b, :3, 3]) < 1e-9:
            continue
        sweep = functools.partial(_sweep, grey_tgt, grey_src, K_np[b], T_np[b], n)
        votes = np.bincount(sweep(coarse, rows, keep), minlength=steps)
        k = 1 + int(votes[1:-1].argmax())  # the ends: beyond the search (a co-moving car)
        fine = coarse[k] * np.exp(np.linspace(-2 * step, 2 * step, 11))
        # the end bins also hold the pixels whose best height lies beyond them
        d = fine[1 + int(np.bincount(sweep(fine, rows, keep), minlength=11)[1:-1].argmax())]
        flow = _road_flow(K_np[b], T_np[b], n, d, rows, keep)
        usable[b] = votes[k] >= min_share * keep.sum() and flow >= min_road_flow
        out[b] = d if usable[b] else np.nan
    dev = image_tgt.device
    return torch.from_numpy(out).to(dev, src_T_tgt.dtype), torch.from_numpy(usable).to(dev)


def _camera_height(
    camera_height: torch.Tensor | float, dtype: torch.dtype, device: torch.device
) -> torch.Tensor:
    """``camera_height`` (a float or ``(B,)``) as a tensor; raise unless finite and > 0."""
    h = torch.as_tensor(camera_height, dtype=dtype, device=device)
    if not bool((h > 0).all() & torch.isfinite(h).all()):
        raise ValueError(f"camera_height must be finite and > 0, got {camera_height}")
    return h


def metric_two_view_pose(
    image_tgt: torch.Tensor,
    image_src: torch.Tensor,
    K: torch.Tensor,
    camera_height: torch.Tensor | float,
    road_rows: float = 0.25,
    **pose_kwargs: float | int | str,
) -> TwoViewPose:
    """:func:`two_view_pose` with a translation in metres: the length from the road.

    :func:`road_height` finds the camera's height ``h`` above the road at unit baseline, so
    the translation's length is ``camera_height / h``. A pair without a usable road is
    flagged ``"no_road"`` and keeps the identity.

    Args:
        image_tgt, image_src, K: as :func:`two_view_pose`.
        camera_height: the camera's height above the road in metres, a float or ``(B,)``.
        road_rows: the share of the image's rows, from the bottom, that may be road.
        **pose_kwargs: settings of :func:`two_view_pose`.

    Returns:
        :class:`TwoViewPose` with metric ``src_T_tgt``.

    Example:
        >>> from dyna_geom.data import SyntheticScenes
        >>> item = SyntheticScenes("test", height=128, width=448, frame_ids=(0, -1), length=1)[0]
        >>> est = metric_two_view_pose(item["image"][:1], item["image"][1:], item["K"][None],
        ...                            item["camera_height"])
        >>> ratio = est.src_T_tgt[0, :3, 3].norm() / item["pose"][0, :3, 3].norm()
        >>> bool(est.usable[0]), 0.9 < float(ratio) < 1.1
        (True, True)
    """
    est = two_view_pose(image_tgt, image_src, K, **pose_kwargs)  # type: ignore[arg-type]
    h = _camera_height(camera_height, est.src_T_tgt.dtype, image_tgt.device)
    height, road = road_height(image_tgt, image_src, K, est.src_T_tgt, road_rows)
    usable = est.usable & road
    scale = torch.where(usable, h / height, torch.zeros_like(height))
    T = est.src_T_tgt.clone()
    T[:, :3, 3] = T[:, :3, 3] * scale[:, None]
    eye = torch.eye(4, dtype=T.dtype, device=T.device).expand_as(T)
    T = torch.where(usable[:, None, None], T, eye)
    reason = torch.where(est.usable & ~road, torch.full_like(est.reason, NO_ROAD), est.reason)
    return TwoViewPose(T, est.inliers, usable, reason, est.flow)


def _project(K: torch.Tensor, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(B, 3, N)`` camera points -> ``(B, 2, N)`` pixels and ``(B, N)`` in front (z > 0)."""
    q = K @ points
    z = q[:, 2:]
    return q[:, :2] / z.clamp(min=1e-9), z[:, 0] > 1e-9


def _length(xy: torch.Tensor) -> torch.Tensor:
    """``(B, 2, N)`` -> ``(B, N)`` Euclidean lengths (``hypot``: a reduction over a dimension
    of 2 is many times slower)."""
    return torch.hypot(xy[:, 0], xy[:, 1])


def beyond_road(
    flow: torch.Tensor,
    src_T_tgt: torch.Tensor,
    K: torch.Tensor,
    camera_height: torch.Tensor | float,
    ratio: float = 0.2,
    min_road_parallax: float = 1.0,
    normal: tuple[float, float, float] = (0.0, 1.0, 0.0),
) -> torch.Tensor:
    """The pixels below the horizon whose flow places them beyond the road plane.

    Every static point below the horizon lies on the road or in front of it, so its parallax
    (its displacement from where the rotation alone takes it, the plane at infinity) is at
    least the road's at that pixel. A pixel with less than ``ratio`` times the road's
    parallax moves with the camera (a car driving ahead at the camera's speed has none).
    Pixels where the road's parallax is under ``min_road_parallax`` pixels (near the horizon,
    or a slow camera) cannot be told and are never returned.

    Args:
        flow: ``(B, 2, H, W)`` target -> source flow in pixels (e.g. :attr:`TwoViewPose.flow`).
        src_T_tgt: ``(B, 4, 4)`` the pose, its translation in metres (e.g.
            :func:`metric_two_view_pose`'s).
        K: ``(B, 3, 3)`` pixel intrinsics.
        camera_height: the camera's height above the road in metres, a float or ``(B,)``.
        ratio: in (0, 1): the share of the road's parallax below which a pixel is returned.
        min_road_parallax: the smallest road parallax (pixels) at which a pixel is judged.
        normal: the road's unit normal in the target camera, pointing down (``(0, 1, 0)``:
            a level camera, image rows growing downwards).

    Returns:
        ``(B, 1, H, W)`` bool on ``flow``'s device.

    Example:
        >>> K = torch.tensor([[[100.0, 0, 31.5], [0, 100.0, 15.5], [0, 0, 1]]])
        >>> T = torch.eye(4)[None].clone(); T[0, 2, 3] = -1.0  # 1 m forward
        >>> flow = torch.zeros(1, 2, 32, 64)  # nothing moves in the image: all drive along
        >>> mask = beyond_road(flow, T, K, 1.5)
        >>> bool(mask[0, 0, 31, 32]), bool(mask[0, 0, 5, 32])  # on the road, above the horizon
        (True, False)
    """
    check_bchw(flow, "flow", channels=2)
    B, (H, W) = flow.shape[0], flow.shape[-2:]
    K = check_intrinsics(K, "K", batch=B)
    T = check_pose(src_T_tgt, "src_T_tgt", batch=B)
    if not 0.0 < ratio < 1.0 or not min_road_parallax >= 0.0:
        raise ValueError(
            f"ratio must be in (0, 1) and min_road_parallax >= 0, got {ratio}, {min_road_parallax}"
        )
    dt, dev = torch.float64, flow.device
    h = _camera_height(camera_height, dt, dev).reshape(-1).expand(B)
    K, T = K.detach().to(dt), T.detach().to(dt)
    v, u = torch.meshgrid(
        torch.arange(H, dtype=dt, device=dev), torch.arange(W, dtype=dt, device=dev), indexing="ij"
    )
    pix = torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(H * W, dtype=dt, device=dev)])
    rays = torch.linalg.inv(K) @ pix  # (B, 3, N)
    down = torch.tensor(normal, dtype=dt, device=dev) @ rays  # (B, N): > 0 below the horizon
    R, t = T[:, :3, :3], T[:, :3, 3:]
    at_infinity, front_inf = _project(K, R @ rays)
    on_road, front_road = _project(K, R @ rays + t * (down / h[:, None])[:, None])
    measured = pix[:2] + flow.detach().to(dt).reshape(B, 2, -1)
    parallax = _length(measured - at_infinity)
    road = _length(on_road - at_infinity)
    judged = (down > 0) & front_inf & front_road & (road >= min_road_parallax)
    return (judged & (parallax < ratio * road)).view(B, 1, H, W)
