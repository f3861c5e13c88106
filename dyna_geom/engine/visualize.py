"""Pictures for validation and prediction: colour maps, labelled tiles, PNG writing.

Convention:
    - Every function returns ``(H, W, 3)`` ``uint8`` **RGB**; only :func:`save_png` converts to
      OpenCV's BGR when writing.
    - Inputs may be numpy arrays or torch tensors (detached and moved to the CPU here). Maps are
      ``(H, W)``, ``(1, H, W)`` or ``(1, 1, H, W)``; images ``(3, H, W)`` / ``(1, 3, H, W)`` float in
      [0, 1], or ``(H, W, 3)`` uint8.
    - Normalisation is robust: values are scaled between the ``lo`` and ``hi`` percentiles of the
      finite (and, if given, valid) pixels, then clipped; non-finite or invalid pixels are black.
    - Depth is shown as disparity (``1/depth``, near = bright), as monodepth2 does, with
      ``cv2.COLORMAP_MAGMA``; errors with ``COLORMAP_JET`` from 0; motion as the magnitude of
      the ``(3, H, W)`` field with ``COLORMAP_VIRIDIS``.

Example:
    >>> import numpy as np
    >>> depth = np.linspace(1, 10, 32 * 48).reshape(32, 48)
    >>> rgb = colorize_depth(depth)
    >>> rgb.shape, rgb.dtype
    ((32, 48, 3), dtype('uint8'))
    >>> tile([rgb, colorize_mask(depth > 5)], ["depth", "mask"]).shape
    (32, 96, 3)
"""

from __future__ import annotations

import math
import os
import pathlib
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

__all__ = [
    "to_numpy",
    "normalize",
    "colorize",
    "colorize_depth",
    "colorize_error",
    "colorize_motion",
    "colorize_mask",
    "image_to_rgb",
    "tile",
    "save_png",
]


def to_numpy(x: Any) -> np.ndarray:
    """A numpy copy of ``x`` (torch tensors are detached and moved to the CPU)."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().float().numpy() if x.is_floating_point() else x.detach().cpu().numpy()
    return np.array(x, copy=True)


def _as_map(x: Any, name: str) -> np.ndarray:
    arr = to_numpy(x)
    while arr.ndim > 2 and arr.shape[0] == 1:
        arr = arr[0]
    if arr.ndim != 2:
        raise ValueError(
            f"{name} must have shape (H, W), (1, H, W) or (1, 1, H, W), got {arr.shape}"
        )
    return arr


def normalize(
    values: Any,
    *,
    valid: Any = None,
    lo: float = 1.0,
    hi: float = 99.0,
    vmin: float | None = None,
    vmax: float | None = None,
) -> np.ndarray:
    """Scale a map to [0, 1] between percentiles ``lo``/``hi`` (or ``vmin``/``vmax``), clipped.

    Returns a float32 ``(H, W)`` array; non-finite or invalid pixels become NaN.
    """
    arr = _as_map(values, "values").astype(np.float64)
    mask = np.isfinite(arr)
    if valid is not None:
        mask &= _as_map(valid, "valid").astype(bool)
    if mask.any():
        sel = arr[mask]
        low = float(np.percentile(sel, lo)) if vmin is None else float(vmin)
        high = float(np.percentile(sel, hi)) if vmax is None else float(vmax)
    else:
        low, high = 0.0, 1.0
    scale = high - low if high > low else 1.0
    out = np.clip((arr - low) / scale, 0.0, 1.0)
    out[~mask] = np.nan
    return out.astype(np.float32)


def colorize(values01: np.ndarray, colormap: int = cv2.COLORMAP_MAGMA) -> np.ndarray:
    """Apply an OpenCV colour map to a [0, 1] map (NaN -> black); returns RGB uint8."""
    arr = np.asarray(values01, dtype=np.float32)
    bad = ~np.isfinite(arr)
    gray = (np.nan_to_num(arr, nan=0.0) * 255.0 + 0.5).clip(0, 255).astype(np.uint8)
    bgr = cv2.applyColorMap(gray, colormap)
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    rgb[bad] = 0
    return rgb


def colorize_depth(
    depth: Any, *, valid: Any = None, as_disparity: bool = True, lo: float = 1.0, hi: float = 99.0
) -> np.ndarray:
    """Depth (positive) -> colour, shown as disparity by default (near = bright)."""
    arr = _as_map(depth, "depth").astype(np.float64)
    if as_disparity:
        with np.errstate(divide="ignore", invalid="ignore"):
            arr = np.where(arr > 0, 1.0 / arr, np.nan)
    else:
        arr = np.where(arr > 0, arr, np.nan)
    return colorize(normalize(arr, valid=valid, lo=lo, hi=hi), cv2.COLORMAP_MAGMA)


def colorize_error(
    error: Any, *, valid: Any = None, vmax: float | None = None, hi: float = 99.0
) -> np.ndarray:
    """Non-negative error map -> colour from 0 to ``vmax`` (default: its ``hi`` percentile)."""
    arr = np.abs(_as_map(error, "error").astype(np.float64))
    return colorize(normalize(arr, valid=valid, vmin=0.0, vmax=vmax, hi=hi), cv2.COLORMAP_JET)


def colorize_motion(motion: Any, *, vmax: float | None = None, hi: float = 99.0) -> np.ndarray:
    """Magnitude of a ``(3, H, W)`` (or ``(1, 3, H, W)``) motion field -> colour from 0."""
    arr = to_numpy(motion)
    if arr.ndim == 4 and arr.shape[0] == 1:
        arr = arr[0]
    if arr.ndim != 3 or arr.shape[0] != 3:
        raise ValueError(f"motion must have shape (3, H, W) or (1, 3, H, W), got {arr.shape}")
    magnitude = np.sqrt((arr.astype(np.float64) ** 2).sum(axis=0))
    return colorize(normalize(magnitude, vmin=0.0, vmax=vmax, hi=hi), cv2.COLORMAP_VIRIDIS)


def colorize_mask(mask: Any) -> np.ndarray:
    """Boolean map -> white (True) / black (False) RGB."""
    arr = _as_map(mask, "mask").astype(bool)
    return np.repeat((arr * 255).astype(np.uint8)[..., None], 3, axis=2)


def image_to_rgb(image: Any) -> np.ndarray:
    """``(3, H, W)`` / ``(1, 3, H, W)`` float in [0, 1], ``(H, W, 3)`` uint8 or ``(H, W)`` -> RGB uint8."""
    arr = to_numpy(image)
    if arr.ndim == 4 and arr.shape[0] == 1:
        arr = arr[0]
    if arr.ndim == 2:
        arr = arr[..., None]
    elif arr.ndim == 3 and arr.shape[0] in (1, 3):
        if arr.dtype != np.uint8 or arr.shape[2] not in (1, 3):  # channels first
            arr = np.moveaxis(arr, 0, -1)
    if arr.ndim != 3 or arr.shape[2] not in (1, 3):
        raise ValueError(
            f"image must have shape (3, H, W) or (H, W, 3), got {to_numpy(image).shape}"
        )
    if arr.shape[2] == 1:
        arr = np.repeat(arr, 3, axis=2)
    if arr.dtype != np.uint8:
        arr = (np.nan_to_num(arr.astype(np.float64)).clip(0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    return np.ascontiguousarray(arr)


def tile(
    images: Sequence[np.ndarray],
    labels: Sequence[str] | None = None,
    *,
    ncols: int | None = None,
    font_scale: float = 0.4,
) -> np.ndarray:
    """Arrange RGB images in a grid (row-major), each with its label written in its top-left.

    Images of different sizes are resized to the first one's size. ``ncols`` defaults to
    ``len(images)`` (one row).
    """
    if len(images) == 0:
        raise ValueError("images must be a non-empty sequence")
    if labels is not None and len(labels) != len(images):
        raise ValueError(
            f"labels must have one entry per image: {len(labels)} labels, {len(images)} images"
        )
    first = image_to_rgb(images[0])
    h, w = first.shape[:2]
    ncols = ncols or len(images)
    nrows = math.ceil(len(images) / ncols)
    canvas = np.zeros((nrows * h, ncols * w, 3), dtype=np.uint8)
    for i, img in enumerate(images):
        rgb = image_to_rgb(img)
        if rgb.shape[:2] != (h, w):
            rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_NEAREST)
        rgb = np.ascontiguousarray(rgb)
        if labels is not None and labels[i]:
            thickness = 1
            (tw, th), base = cv2.getTextSize(
                labels[i], cv2.FONT_HERSHEY_SIMPLEX, font_scale, thickness
            )
            cv2.rectangle(rgb, (0, 0), (tw + 4, th + base + 4), (0, 0, 0), -1)
            cv2.putText(
                rgb,
                labels[i],
                (2, th + 2),
                cv2.FONT_HERSHEY_SIMPLEX,
                font_scale,
                (255, 255, 255),
                thickness,
                cv2.LINE_AA,
            )
        r, c = divmod(i, ncols)
        canvas[r * h : (r + 1) * h, c * w : (c + 1) * w] = rgb
    return canvas


def save_png(path: str | os.PathLike[str], image_rgb: np.ndarray) -> pathlib.Path:
    """Write an RGB (or gray) uint8 image as PNG (converted to BGR for OpenCV); parents created."""
    path = pathlib.Path(path)
    arr = np.asarray(image_rgb)
    if arr.dtype != np.uint8 or arr.ndim not in (2, 3) or (arr.ndim == 3 and arr.shape[2] != 3):
        raise ValueError(
            f"image_rgb must be (H, W, 3) or (H, W) uint8, got {arr.shape} {arr.dtype}"
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    out = cv2.cvtColor(arr, cv2.COLOR_RGB2BGR) if arr.ndim == 3 else arr
    if not cv2.imwrite(str(path), out):
        raise OSError(f"cannot write PNG {path}")
    return path
