"""Pictures and logs: colour maps, tiles, PNG colour order, CSV logger, rank helpers."""

from __future__ import annotations

import pathlib

import cv2
import numpy as np
import pytest
import torch

from dyna_geom.engine import (
    CSVLogger,
    RunLogger,
    all_reduce_mean,
    colorize_depth,
    colorize_error,
    colorize_mask,
    colorize_motion,
    get_rank,
    get_world_size,
    image_to_rgb,
    init_distributed,
    maybe_sync_batchnorm,
    rank_zero_only,
    save_png,
    tile,
)
from dyna_geom.engine.logging import tensorboard_available


def test_colour_maps_shapes_and_order() -> None:
    depth = torch.linspace(1.0, 10.0, 6 * 8).reshape(1, 1, 6, 8)
    rgb = colorize_depth(depth)
    assert rgb.shape == (6, 8, 3) and rgb.dtype == np.uint8
    # disparity: the nearest pixel (depth 1) is the brightest
    assert rgb[0, 0].astype(int).sum() > rgb[-1, -1].astype(int).sum()
    # invalid / non-finite pixels are black
    depth[0, 0, 0, 0] = 0.0
    assert colorize_depth(depth)[0, 0].tolist() == [0, 0, 0]
    err = colorize_error(np.abs(np.random.default_rng(0).normal(size=(5, 7))))
    assert err.shape == (5, 7, 3)
    motion = torch.zeros(3, 4, 4)
    motion[:, 0, 0] = torch.tensor([3.0, 4.0, 0.0])
    mag = colorize_motion(motion)
    assert mag.shape == (4, 4, 3) and not np.array_equal(mag[0, 0], mag[1, 1])
    mask = colorize_mask(torch.tensor([[True, False]]))
    assert mask.tolist() == [[[255, 255, 255], [0, 0, 0]]]
    # percentile normalisation is robust to one outlier: 1 and 2 still get different colours
    values = np.ones((100, 100))
    values[:50] = 2.0
    values[0, 0] = 1e6
    out = colorize_error(values)
    assert not np.array_equal(out[10, 10], out[90, 90])
    assert out[10, 10].tolist() == colorize_error(np.full((2, 2), 2.0), vmax=2.0)[0, 0].tolist()


def test_image_to_rgb_and_tile() -> None:
    img = torch.zeros(3, 6, 8)
    img[0] = 1.0  # red
    rgb = image_to_rgb(img)
    assert rgb[0, 0].tolist() == [255, 0, 0]
    grid = tile([rgb, rgb, rgb], ["a", "", "c"], ncols=2)
    assert grid.shape == (12, 16, 3)
    assert np.array_equal(grid[6:, 8:], np.zeros((6, 8, 3), np.uint8))  # empty cell
    big = tile([np.zeros((40, 80, 3), np.uint8)], ["label"])
    assert big.max() == 255  # the label was drawn
    with pytest.raises(ValueError, match="labels must have one entry per image"):
        tile([rgb], ["a", "b"])
    with pytest.raises(ValueError, match="image must have shape"):
        image_to_rgb(np.zeros((2, 2, 2, 2)))
    with pytest.raises(ValueError, match="motion must have shape"):
        colorize_motion(np.zeros((2, 4, 4)))


def test_save_png_writes_rgb_as_bgr(tmp_path: pathlib.Path) -> None:
    red = np.zeros((4, 5, 3), np.uint8)
    red[..., 0] = 255
    path = save_png(tmp_path / "sub" / "red.png", red)
    back = cv2.imread(str(path))  # BGR
    assert back.shape == (4, 5, 3) and back[0, 0].tolist() == [0, 0, 255]
    with pytest.raises(ValueError, match="image_rgb must be"):
        save_png(tmp_path / "x.png", red.astype(np.float32))


def test_csv_logger_widens_and_truncates(tmp_path: pathlib.Path) -> None:
    log = CSVLogger(tmp_path / "train.csv")
    log.log(1, 0, {"loss": 1.0})
    log.log(2, 0, {"loss": 0.5, "extra": 3.0})
    log.log(3, 1, {"loss": 0.25})
    rows = log.read()
    assert [r["extra"] for r in rows] == ["", "3.0", ""]
    again = CSVLogger(tmp_path / "train.csv")  # reopened (resume): keeps the header
    again.truncate_after(2)
    again.log(3, 1, {"loss": 0.125})
    assert [(r["step"], r["loss"]) for r in again.read()] == [
        ("1", "1.0"),
        ("2", "0.5"),
        ("3", "0.125"),
    ]
    run = RunLogger(tmp_path, tensorboard=True, purge_step=1)
    assert [r["step"] for r in run.csv("train").read()] == ["1"]
    assert run.has_tensorboard == tensorboard_available()
    run.close()


def test_single_process_rank_helpers() -> None:
    info = init_distributed("cpu")
    assert (info.rank, info.world_size, info.is_main, info.backend) == (0, 0 + 1, True, None)
    assert get_rank() == 0 and get_world_size() == 1
    assert all_reduce_mean({"a": 2.0}) == {"a": 2.0}
    assert rank_zero_only(lambda: 5)() == 5
    bn = torch.nn.Sequential(torch.nn.BatchNorm2d(2))
    assert maybe_sync_batchnorm(bn, True) is bn and isinstance(bn[0], torch.nn.BatchNorm2d)
