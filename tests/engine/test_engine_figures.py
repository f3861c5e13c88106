"""Figure drawing: a fixed depth colour range, the labelled panel grid, the scale bar, line charts."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from dyna_geom.engine.plots import PALETTE, line_chart, nice_ticks
from dyna_geom.engine.visualize import colorize_depth, depth_scale_bar, panel_grid


def test_fixed_depth_range_gives_one_colour_per_depth_across_maps() -> None:
    a = np.array([[2.0, 10.0, 50.0]])
    b = np.array([[10.0, 0.0, 500.0]])  # 500 m: beyond the range, coloured as its far end
    rng = (2.0, 50.0)
    ca, cb = colorize_depth(a, depth_range=rng), colorize_depth(b, depth_range=rng)
    assert (ca[0, 1] == cb[0, 0]).all() and (cb[0, 1] == 0).all() and (cb[0, 2] == ca[0, 2]).all()
    assert ca[0, 0].sum() > ca[0, 2].sum()  # near is bright (disparity)
    # without the range each map is stretched on its own: 10 m differs between the two
    assert not (colorize_depth(a)[0, 1] == colorize_depth(np.array([[10.0, 12.0]]))[0, 0]).all()
    viridis = colorize_depth(a, depth_range=rng, colormap=cv2.COLORMAP_VIRIDIS)
    assert viridis[0, 2].tolist() != [0, 0, 0]  # its far end is not the black of the sky
    with pytest.raises(ValueError, match="depth_range"):
        colorize_depth(a, depth_range=(5.0, 1.0))


def test_panel_grid_layout_titles_and_footer() -> None:
    panels = [[np.full((4, 6, 3), 10 * (r * 3 + c), np.uint8) for c in range(3)] for r in range(2)]
    footer = np.zeros((5, 20, 3), np.uint8)
    grid = panel_grid(panels, ["a", "b", "c"], row_titles=["x", "y"], zoom=3, footer=footer)
    assert len(grid.boxes) == 2 and all(len(r) == 3 for r in grid.boxes)
    for r, row in enumerate(grid.boxes):
        for c, (y0, x0, y1, x1) in enumerate(row):
            assert (y1 - y0, x1 - x0) == (12, 18)
            assert (grid.image[y0:y1, x0:x1] == 10 * (r * 3 + c)).all()
    assert (grid.image[: grid.boxes[0][0][0]] < 255).any()  # the column titles
    assert (grid.image[grid.boxes[-1][0][2] :] == 0).all(axis=-1).sum() == 5 * 20  # the footer
    with pytest.raises(ValueError, match="one panel per column"):
        panel_grid([[panels[0][0]]], ["a", "b"])


def test_depth_scale_bar_runs_from_near_to_far() -> None:
    rng = (2.0, 60.0)
    bar = depth_scale_bar(400, rng, colormap=cv2.COLORMAP_VIRIDIS)
    assert bar.shape[1] == 400 and bar.dtype == np.uint8
    row = bar[5]
    near, far = (
        colorize_depth(np.array([[d]]), depth_range=rng, colormap=cv2.COLORMAP_VIRIDIS)[0, 0]
        for d in rng
    )
    coloured = np.flatnonzero((row != 255).any(axis=-1))
    assert (row[coloured[0]] == near).all() and (row[coloured[-1]] == far).all()
    assert (bar[20:] < 128).any()  # tick labels


def test_line_chart_draws_each_series_in_its_colour() -> None:
    x = np.arange(1, 21)
    img = line_chart(
        {"a": (x, 1.0 / x), "b": (x, 1e-3 * x), "empty": (x, np.zeros(20))},
        title="t",
        log_y=True,
        size=(200, 300),
    )
    assert img.shape == (200, 300, 3)
    for i in (0, 1):
        assert (img == np.array(PALETTE[i], np.uint8)).all(axis=-1).sum() > 20
    one = line_chart({"only": ([5.0], [0.3])})  # a single point is drawn as a dot
    assert (one == np.array(PALETTE[0], np.uint8)).all(axis=-1).sum() > 5
    with pytest.raises(ValueError, match="1-D of one length"):
        line_chart({"bad": ([1.0, 2.0], [1.0])})


def test_nice_ticks() -> None:
    assert nice_ticks(0.0, 10.0) == [0.0, 2.0, 4.0, 6.0, 8.0, 10.0]
    assert nice_ticks(3.0, 3.0) == [3.0]
