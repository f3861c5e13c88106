"""Metric depth from the camera height: dyna_geom.ground.depth_scale and the predictor's
``camera_height``."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from dyna_geom.data import SyntheticScenes
from dyna_geom.ground import depth_scale
from dyna_geom.selfsup.predictor import DepthPredictor


def test_true_depth_is_already_metric():
    ds = SyntheticScenes("val", height=64, width=224, frame_ids=(0,), length=8)
    scales = []
    for i in range(len(ds)):
        item = ds[i]
        scale, ok = depth_scale(item["depth"][None], item["K"][None], item["camera_height"])
        if bool(ok[0]):
            scales.append(float(scale[0]))
    assert len(scales) >= 6
    assert abs(np.median(scales) - 1.0) < 0.03 and np.std(scales) / np.median(scales) < 0.05


class _FlatRoadTask(nn.Module):
    """A stand-in model: a level road ``height`` below the camera (or a wall: no road)."""

    def __init__(self, height: float | None) -> None:
        super().__init__()
        self.height = height
        self.depth_net = type("Net", (), {"uses_sources": False})()

    def forward(self, image_tgt, images_src, K, offsets=None):
        B, _, H, W = image_tgt.shape
        if self.height is None:
            return torch.full((B, 1, H, W), 7.0)
        below = (torch.arange(H, dtype=torch.float32) - K[0, 1, 2]).clamp(min=0.5)
        return (K[0, 1, 1] * self.height / below).view(1, 1, H, 1).expand(B, 1, H, W).clone()


def test_predictor_scales_to_the_camera_height_and_reports_failures():
    frame = (np.random.default_rng(0).random((64, 224, 3)) * 255).astype(np.uint8)
    plain = DepthPredictor(_FlatRoadTask(0.5), (64, 224), "cpu").predict([frame])
    metric = DepthPredictor(_FlatRoadTask(0.5), (64, 224), "cpu", camera_height=1.5)
    out = metric.predict([frame])
    assert plain.metric is None and out.metric is True
    assert np.allclose(out.depth, 3.0 * plain.depth, rtol=1e-4)  # 1.5 / 0.5
    wall = DepthPredictor(_FlatRoadTask(None), (64, 224), "cpu", camera_height=1.5)
    unscaled = wall.predict([frame])
    assert unscaled.metric is False and np.allclose(unscaled.depth, 7.0)
    with pytest.raises(ValueError, match="camera_height"):
        DepthPredictor(_FlatRoadTask(0.5), (64, 224), "cpu", camera_height=0.0)


def test_predict_cli_writes_the_unit(tmp_path):
    import json

    from helpers import load_recipe
    from skimage.data import astronaut

    dyna = load_recipe("dyna_depthformer")
    run = tmp_path / "run"
    argv = ["train", "--preset", "smoke", "--no-eval", "--run-dir", str(run), "train.max_steps=1"]
    assert dyna.main(dyna.SPEC, argv) == 0
    frames = tmp_path / "frames"
    frames.mkdir()
    import cv2

    for i in range(2):
        cv2.imwrite(str(frames / f"{i:03d}.png"), astronaut()[::4, ::4, ::-1])
    out = tmp_path / "out"
    cmd = ["predict", "--checkpoint", str(run), "--input", str(frames), "--output", str(out)]
    assert dyna.main(dyna.SPEC, [*cmd, "--camera-height", "1.65", "--no-progress"]) == 0
    record = json.loads((out / "predict.json").read_text())
    assert record["unit"] == "metres (camera height 1.65 m)"
    assert set(record["not_metric"]) <= set(record["frames"])
    assert dyna.main(dyna.SPEC, [*cmd, "--camera-height", "-1", "--no-progress"]) == 2
