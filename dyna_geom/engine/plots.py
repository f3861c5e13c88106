"""Line charts drawn with OpenCV and numpy (no plotting library): :func:`line_chart`.

Convention:
    - Returns ``(H, W, 3)`` ``uint8`` **RGB**, black axes and text on white, like the figures of
      :mod:`~dyna_geom.engine.visualize` (write it with :func:`~dyna_geom.engine.visualize.save_png`).
    - Non-finite points are dropped, and on a log axis the points ``<= 0`` too; a series left
      without points is named in the legend as "(no data)". A series of at most 30 points also
      gets a dot at each point, so one point is visible.
    - Linear ticks are 1-2-5 steps; log ticks are the powers of ten inside the range (at most
      7; the range's ends where it spans less than one decade).

Example:
    >>> import numpy as np
    >>> steps = np.arange(1, 11)
    >>> img = line_chart({"loss": (steps, 1.0 / steps)}, title="training", log_y=True)
    >>> img.shape, img.dtype
    ((320, 480, 3), dtype('uint8'))
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence

import cv2
import numpy as np

__all__ = ["PALETTE", "Series", "line_chart", "nice_ticks"]

#: One series: its x and y values (sequences or 1-D arrays of one length).
Series = tuple[Sequence[float] | np.ndarray, Sequence[float] | np.ndarray]

#: Series colours (RGB), in order: matplotlib's "tab10" first five.
PALETTE: tuple[tuple[int, int, int], ...] = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
)
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_INK = (0, 0, 0)
_GRID = (225, 225, 225)


def nice_ticks(lo: float, hi: float, count: int = 5) -> list[float]:
    """About ``count`` round values (1-2-5 steps) from ``lo`` to ``hi``.

    Example:
        >>> nice_ticks(0.0, 1.0)
        [0.0, 0.2, 0.4, 0.6000000000000001, 0.8, 1.0]
    """
    if not hi > lo:
        return [lo]
    raw = (hi - lo) / max(count, 1)
    power = 10.0 ** math.floor(math.log10(raw))
    step = next(m * power for m in (1.0, 2.0, 5.0, 10.0) if m * power >= raw)
    first = math.ceil(lo / step - 1e-9)
    return [k * step for k in range(first, math.floor(hi / step + 1e-9) + 1)]


def _log_ticks(lo: float, hi: float) -> list[float]:
    """Powers of ten in ``[lo, hi]`` (both positive; every k-th one over more than 7 decades),
    or the two ends within one decade."""
    first, last = math.ceil(math.log10(lo)), math.floor(math.log10(hi))
    every = max(1, math.ceil((last - first + 1) / 7))
    ticks = [10.0**e for e in range(last, first - 1, -every)][::-1]
    return ticks if len(ticks) >= 2 else [lo, hi]


def _label(value: float) -> str:
    """``1000``, ``0.55``; ``1e-3``, ``2e5`` below 0.01 or from 10^4 on."""
    if value and (abs(value) < 1e-2 or abs(value) >= 1e4):
        return f"{value:.0e}".replace("e-0", "e-").replace("e+0", "e").replace("e+", "e")
    return f"{value:.6g}"


def _clean(series: Mapping[str, Series], log_y: bool) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    out = {}
    for name, (x, y) in series.items():
        xa, ya = np.asarray(x, np.float64), np.asarray(y, np.float64)
        if xa.shape != ya.shape or xa.ndim != 1:
            raise ValueError(
                f"series {name!r}: x and y must be 1-D of one length, got {xa.shape}, {ya.shape}"
            )
        keep = np.isfinite(xa) & np.isfinite(ya) & ((ya > 0) if log_y else True)
        out[name] = (xa[keep], ya[keep])
    return out


def _limits(values: list[np.ndarray], log: bool) -> tuple[float, float]:
    """The axis range of ``values`` (in log10 units on a log axis), padded where it is empty."""
    flat = np.concatenate(values) if values else np.zeros(0)
    if flat.size == 0:
        return (0.0, 1.0)
    lo, hi = float(flat.min()), float(flat.max())
    if log:
        lo, hi = math.log10(lo), math.log10(hi)
    if hi - lo < 1e-12:
        pad = 0.5 if log else max(abs(lo) * 0.1, 1e-3)
        return (lo - pad, hi + pad)
    return (lo - 0.05 * (hi - lo), hi + 0.05 * (hi - lo))


def line_chart(
    series: Mapping[str, Series],
    *,
    title: str = "",
    x_label: str = "step",
    y_label: str = "",
    log_y: bool = False,
    size: tuple[int, int] = (320, 480),
) -> np.ndarray:
    """A line chart of named ``(x, y)`` series, with axes, ticks, a title and a legend.

    Args:
        series: ``name -> (x, y)``, drawn in :data:`PALETTE`'s order.
        title: above the plot.
        x_label: below the x axis.
        y_label: written above the y axis.
        log_y: a logarithmic y axis.
        size: ``(height, width)`` of the image in pixels.

    Returns:
        The ``(height, width, 3)`` uint8 RGB chart.
    """
    height, width = size
    data = _clean(series, log_y)
    ys = [y for _, y in data.values() if y.size]
    x_lo, x_hi = _limits([x for x, _ in data.values() if x.size], False)
    y_lo, y_hi = _limits(ys, log_y)
    img = np.full((height, width, 3), 255, np.uint8)
    box = (62, 34, width - 14, height - 44)  # x0, y0, x1, y1 of the plot area

    def to_px(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        yy = np.log10(y) if log_y else y
        px = box[0] + (x - x_lo) / (x_hi - x_lo) * (box[2] - box[0])
        py = box[3] - (yy - y_lo) / (y_hi - y_lo) * (box[3] - box[1])
        return np.stack([px, py], axis=-1).round().astype(np.int32)

    _axes(img, box, (x_lo, x_hi), (y_lo, y_hi), log_y, to_px)
    for i, (_name, (x, y)) in enumerate(data.items()):
        colour = PALETTE[i % len(PALETTE)]
        pts = to_px(x, y)
        if len(pts) > 1:
            cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, colour, 2, cv2.LINE_AA)
        if 0 < len(pts) <= 30:
            for p in pts:
                cv2.circle(img, (int(p[0]), int(p[1])), 3, colour, -1, cv2.LINE_AA)
    _legend(img, box, [(n, len(xy[0]) > 0) for n, xy in data.items()])
    _put(img, title, (width // 2, 8), 0.55, centre=True)
    _put(img, x_label, ((box[0] + box[2]) // 2, height - 18), 0.45, centre=True)
    _put(img, y_label, (6, 16), 0.45)
    return img


def _put(
    img: np.ndarray, text: str, at: tuple[int, int], scale: float, centre: bool = False
) -> None:
    """``text`` with its top-left (or top-centre) at ``at``."""
    if not text:
        return
    (tw, th), _ = cv2.getTextSize(text, _FONT, scale, 1)
    x = at[0] - tw // 2 if centre else at[0]
    cv2.putText(img, text, (x, at[1] + th), _FONT, scale, _INK, 1, cv2.LINE_AA)


def _axes(
    img: np.ndarray,
    box: tuple[int, int, int, int],
    x_range: tuple[float, float],
    y_range: tuple[float, float],
    log_y: bool,
    to_px: Callable[[np.ndarray, np.ndarray], np.ndarray],
) -> None:
    """The grid, the frame and the ticks with their values."""
    x0, y0, x1, y1 = box
    xt = [t for t in nice_ticks(*x_range) if x_range[0] <= t <= x_range[1]]
    if log_y:
        yt = _log_ticks(10.0 ** y_range[0], 10.0 ** y_range[1])
    else:
        yt = [t for t in nice_ticks(*y_range) if y_range[0] <= t <= y_range[1]]
    anchor_y = 10.0 ** y_range[0] if log_y else y_range[0]
    for t in xt:
        px = int(to_px(np.array([t]), np.array([anchor_y]))[0, 0])
        cv2.line(img, (px, y0), (px, y1), _GRID, 1)
        cv2.line(img, (px, y1), (px, y1 + 4), _INK, 1)
        _put(img, _label(t), (px, y1 + 6), 0.4, centre=True)
    for t in yt:
        py = int(to_px(np.array([x_range[0]]), np.array([t]))[0, 1])
        cv2.line(img, (x0, py), (x1, py), _GRID, 1)
        cv2.line(img, (x0 - 4, py), (x0, py), _INK, 1)
        (tw, th), _ = cv2.getTextSize(_label(t), _FONT, 0.4, 1)
        _put(img, _label(t), (x0 - 6 - tw, py - th // 2), 0.4)
    cv2.rectangle(img, (x0, y0), (x1, y1), _INK, 1)


def _legend(
    img: np.ndarray, box: tuple[int, int, int, int], entries: list[tuple[str, bool]]
) -> None:
    """Colour swatches and names, on white, in the plot corner the curves cross least."""
    if not entries:
        return
    names = [n if has else f"{n} (no data)" for n, has in entries]
    scale = 0.4
    tw = max(cv2.getTextSize(n, _FONT, scale, 1)[0][0] for n in names)
    row = 16
    lw, lh = tw + 34, row * len(names) + 6
    corners = [(x, y) for y in (box[1] + 6, box[3] - 6 - lh) for x in (box[2] - 6 - lw, box[0] + 6)]
    curve = (img != 255).any(axis=-1) & (img != np.array(_GRID, np.uint8)).any(axis=-1)
    inked = [int(curve[y : y + lh, x : x + lw].sum()) for x, y in corners]
    x0, y0 = corners[int(np.argmin(inked))]  # the first of the emptiest: top-right if a tie
    x1 = x0 + lw
    cv2.rectangle(img, (x0, y0), (x1, y0 + row * len(names) + 6), (255, 255, 255), -1)
    cv2.rectangle(img, (x0, y0), (x1, y0 + row * len(names) + 6), (160, 160, 160), 1)
    for i, name in enumerate(names):
        y = y0 + 6 + i * row + row // 2
        cv2.line(img, (x0 + 6, y), (x0 + 24, y), PALETTE[i % len(PALETTE)], 2, cv2.LINE_AA)
        _put(img, name, (x0 + 28, y - 6), scale)
