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
    - A fixed ``depth_range=(near, far)`` in metres gives every panel the same colours (and
      :func:`depth_scale_bar` their key); without it each map is scaled on its own.
    - Figures (:func:`panel_grid`, :func:`depth_scale_bar`) are black text on white.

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
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from .safeio import WriteError, atomic_write_bytes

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
    "PanelGrid",
    "panel_grid",
    "depth_scale_bar",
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


def _depth_limits(depth_range: tuple[float, float], as_disparity: bool) -> tuple[float, float]:
    near, far = float(depth_range[0]), float(depth_range[1])
    if not 0.0 < near < far:
        raise ValueError(f"depth_range must be (near, far) with 0 < near < far, got {depth_range}")
    return (1.0 / far, 1.0 / near) if as_disparity else (near, far)


def colorize_depth(
    depth: Any,
    *,
    valid: Any = None,
    as_disparity: bool = True,
    lo: float = 1.0,
    hi: float = 99.0,
    depth_range: tuple[float, float] | None = None,
    colormap: int = cv2.COLORMAP_MAGMA,
) -> np.ndarray:
    """Depth (positive) -> colour, shown as disparity by default (near = bright).

    Depth ``<= 0`` (sky) and invalid pixels are black. ``depth_range=(near, far)`` (metres) fixes
    the colours: ``near`` and closer is the brightest, ``far`` and beyond the darkest, for every
    map drawn with it; otherwise the ``lo``/``hi`` percentiles of this map set them.
    ``colormap``: an OpenCV colour map (``cv2.COLORMAP_VIRIDIS`` keeps the far end apart from
    the black of the sky).

    Example:
        >>> a = colorize_depth(np.full((2, 2), 5.0), depth_range=(1.0, 50.0))
        >>> b = colorize_depth(np.array([[5.0, 0.0]]), depth_range=(1.0, 50.0))
        >>> bool((a[0, 0] == b[0, 0]).all()), b[0, 1].tolist()
        (True, [0, 0, 0])
    """
    arr = _as_map(depth, "depth").astype(np.float64)
    if as_disparity:
        with np.errstate(divide="ignore", invalid="ignore"):
            arr = np.where(arr > 0, 1.0 / arr, np.nan)
    else:
        arr = np.where(arr > 0, arr, np.nan)
    if depth_range is None:
        return colorize(normalize(arr, valid=valid, lo=lo, hi=hi), colormap)
    vmin, vmax = _depth_limits(depth_range, as_disparity)
    return colorize(normalize(arr, valid=valid, vmin=vmin, vmax=vmax), colormap)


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


_FONT = cv2.FONT_HERSHEY_SIMPLEX
_INK = (0, 0, 0)
_PAPER = 255


def _text(canvas: np.ndarray, text: str, centre_x: int, top: int, scale: float) -> int:
    """Write ``text`` centred on ``centre_x`` below ``top``; returns the y below it."""
    (tw, th), base = cv2.getTextSize(text, _FONT, scale, 1)
    cv2.putText(canvas, text, (centre_x - tw // 2, top + th), _FONT, scale, _INK, 1, cv2.LINE_AA)
    return top + th + base


@dataclass
class PanelGrid:
    """What :func:`panel_grid` returns.

    Attributes:
        image: the ``(H, W, 3)`` uint8 RGB figure.
        boxes: ``boxes[r][c] = (y0, x0, y1, x1)``, where panel ``(r, c)`` lies in ``image``.
    """

    image: np.ndarray
    boxes: list[list[tuple[int, int, int, int]]]


def panel_grid(
    rows: Sequence[Sequence[Any]],
    column_titles: Sequence[str],
    *,
    row_titles: Sequence[str] | None = None,
    zoom: int = 1,
    gap: int = 6,
    font_scale: float = 0.5,
    footer: np.ndarray | None = None,
) -> PanelGrid:
    """A figure of panels in rows and columns, with column titles above and row titles left.

    Every panel (anything :func:`image_to_rgb` takes) is resized to the first one's size, then
    enlarged ``zoom`` times (nearest neighbour, so pixels stay sharp); ``footer`` (e.g. a
    :func:`depth_scale_bar`) is centred below the grid.

    Example:
        >>> red = np.zeros((4, 6, 3), np.uint8)
        >>> grid = panel_grid([[red, red], [red, red]], ["a", "b"], zoom=2)
        >>> y0, x0, y1, x1 = grid.boxes[1][1]
        >>> (y1 - y0, x1 - x0), grid.image[y0, x0].tolist()
        ((8, 12), [0, 0, 0])
    """
    if not rows or any(len(r) != len(column_titles) for r in rows):
        raise ValueError(
            f"rows must be non-empty lists of one panel per column title ({len(column_titles)}), "
            f"got row lengths {[len(r) for r in rows]}"
        )
    if row_titles is not None and len(row_titles) != len(rows):
        raise ValueError(f"row_titles must have {len(rows)} entries, got {len(row_titles)}")
    h, w = image_to_rgb(rows[0][0]).shape[:2]
    ph, pw = h * zoom, w * zoom
    (_, th), base = cv2.getTextSize("Ag", _FONT, font_scale, 1)
    left = gap + max(
        (cv2.getTextSize(t, _FONT, font_scale, 1)[0][0] for t in row_titles or []), default=0
    )
    top = th + base + 2 * gap
    grid_w = left + len(column_titles) * (pw + gap)
    foot_h = 0 if footer is None else footer.shape[0] + gap
    canvas = np.full((top + len(rows) * (ph + gap) + foot_h, grid_w, 3), _PAPER, np.uint8)
    boxes: list[list[tuple[int, int, int, int]]] = []
    for c, title in enumerate(column_titles):
        _text(canvas, title, left + c * (pw + gap) + pw // 2, gap, font_scale)
    for r, row in enumerate(rows):
        y0 = top + r * (ph + gap)
        if row_titles is not None:
            _text(canvas, row_titles[r], left // 2, y0 + ph // 2 - th // 2, font_scale)
        boxes.append([])
        for c, panel in enumerate(row):
            rgb = cv2.resize(image_to_rgb(panel), (pw, ph), interpolation=cv2.INTER_NEAREST)
            x0 = left + c * (pw + gap)
            canvas[y0 : y0 + ph, x0 : x0 + pw] = rgb
            boxes[-1].append((y0, x0, y0 + ph, x0 + pw))
    if footer is not None:
        fh, fw = footer.shape[:2]
        if fw > grid_w:
            raise ValueError(f"footer is {fw} px wide, wider than the grid ({grid_w} px)")
        y0, x0 = canvas.shape[0] - fh - gap // 2, (grid_w - fw) // 2
        canvas[y0 : y0 + fh, x0 : x0 + fw] = image_to_rgb(footer)
    return PanelGrid(canvas, boxes)


def depth_scale_bar(
    width: int,
    depth_range: tuple[float, float],
    ticks: Sequence[float] | None = None,
    *,
    as_disparity: bool = True,
    bar_height: int = 14,
    font_scale: float = 0.45,
    label: str = "depth [m]",
    colormap: int = cv2.COLORMAP_MAGMA,
) -> np.ndarray:
    """The colour key of :func:`colorize_depth` with ``depth_range``: a horizontal bar, near
    (left) to far (right), with a tick and its value in metres at each of ``ticks``
    (``colormap`` as the maps').

    With ``as_disparity`` the bar is linear in ``1/depth``, so the metre ticks crowd towards
    ``far``. ``ticks`` default to 1-2-5 steps inside the range plus its two ends.

    Example:
        >>> bar = depth_scale_bar(300, (2.0, 50.0))
        >>> bar.shape[1], bar.dtype
        (300, dtype('uint8'))
    """
    near, far = float(depth_range[0]), float(depth_range[1])
    vmin, vmax = _depth_limits(depth_range, as_disparity)
    if ticks is None:
        steps = [m * 10.0**e for e in range(-2, 4) for m in (1.0, 2.0, 5.0)]
        ticks = [near, *(t for t in steps if near * 1.25 < t < far / 1.25), far]
    margin = 24
    inner = width - 2 * margin
    if inner < 20:
        raise ValueError(f"width must be at least {2 * margin + 20} px, got {width}")
    shown = vmax - np.linspace(0.0, 1.0, inner) * (vmax - vmin)  # near (left) to far (right)
    column_depth = 1.0 / shown if as_disparity else shown
    strip = colorize_depth(
        np.repeat(column_depth[None], bar_height, axis=0),
        as_disparity=as_disparity,
        depth_range=depth_range,
        colormap=colormap,
    )
    (_, th), base = cv2.getTextSize("0", _FONT, font_scale, 1)
    canvas = np.full((bar_height + 2 * (th + base) + 16, width, 3), _PAPER, np.uint8)
    canvas[2 : 2 + bar_height, margin : margin + inner] = strip
    labelled: list[int] = []
    ends_first = sorted(ticks, key=lambda t: (t not in (near, far), t))
    for t in ends_first:
        t_shown = 1.0 / t if as_disparity else t
        x = margin + int(round((vmax - t_shown) / (vmax - vmin) * (inner - 1)))
        cv2.line(canvas, (x, 2 + bar_height), (x, 6 + bar_height), _INK, 1)
        if all(abs(x - other) >= 30 for other in labelled):  # no overlapping labels
            _text(canvas, f"{t:.3g}", x, 8 + bar_height, font_scale)
            labelled.append(x)
    _text(canvas, label, width // 2, 12 + bar_height + th + base, font_scale)
    return canvas


def save_png(path: str | os.PathLike[str], image_rgb: np.ndarray) -> pathlib.Path:
    """Write an RGB (or gray) uint8 image as PNG (converted to BGR for OpenCV); parents created.

    The file is written atomically (:func:`~dyna_geom.engine.safeio.atomic_file`); a failed
    write raises a one-line :class:`~dyna_geom.engine.safeio.WriteError` and leaves no file.

    Args:
        path: the ``.png`` file.
        image_rgb: ``(H, W, 3)`` or ``(H, W)`` ``uint8``.

    Returns:
        The path written.
    """
    path = pathlib.Path(path)
    arr = np.asarray(image_rgb)
    if arr.dtype != np.uint8 or arr.ndim not in (2, 3) or (arr.ndim == 3 and arr.shape[2] != 3):
        raise ValueError(
            f"image_rgb must be (H, W, 3) or (H, W) uint8, got {arr.shape} {arr.dtype}"
        )
    out = cv2.cvtColor(arr, cv2.COLOR_RGB2BGR) if arr.ndim == 3 else arr
    ok, encoded = cv2.imencode(".png", out)
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
        raise WriteError(path, "OpenCV could not encode the PNG")
    return atomic_write_bytes(path, encoded.tobytes())
