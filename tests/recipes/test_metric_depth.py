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


def _flat_road_batch(height: float, n: int = 2) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Ground truth of a level road ``height`` below a 64x96 camera, and its batch."""
    K = torch.tensor([[60.0, 0, 47.5], [0, 60.0, 31.5], [0, 0, 1]]).expand(n, 3, 3)
    rows = (torch.arange(64.0) - 31.5).clamp(min=0.5).view(1, 1, 64, 1)
    gt = (60.0 * height / rows).clamp(max=60.0).expand(n, 1, 64, 96).clone()
    return gt, {"K": K, "camera_height": torch.full((n,), height)}


def test_metric_evaluator_scales_by_the_camera_height_and_counts_no_road():
    from dyna_geom.selfsup.configs import EvalConfig
    from dyna_geom.selfsup.evaluation import MetricDepthEvaluator, camera_height_scale

    gt, batch = _flat_road_batch(1.6)
    pred = gt.clone()
    pred[0] *= 0.5  # half scale: the camera height restores it
    pred[1] = 7.0  # a wall: no road, counted and not scored
    scale, usable = camera_height_scale(pred, batch, camera_height=1.65)
    assert usable.tolist() == [True, False] and float(scale[0]) == pytest.approx(2.0, rel=1e-4)
    ev = MetricDepthEvaluator(EvalConfig())
    ev.update(pred, gt, batch)
    s = ev.summary()
    assert (s["frames"], s["num_images"], s["no_road"]) == (2, 1, 1)
    assert s["metrics"]["abs_rel"] == pytest.approx(0.0, abs=1e-4)
    assert s["scale_ratio"]["median"] == pytest.approx(1.0, rel=1e-4)
    # items without a height of their own take the data's (data.camera_height)
    no_height = {"K": batch["K"]}
    scale, _ = camera_height_scale(pred, no_height, camera_height=0.8)
    assert float(scale[0]) == pytest.approx(1.0, rel=1e-4)


def test_evaluate_writes_the_metric_entry_and_prints_it(tmp_path, capsys):
    import json

    from helpers import load_recipe

    from dyna_geom.engine.checkpoint import save_checkpoint
    from dyna_geom.engine.config import apply_overrides, to_dict

    dyna = load_recipe("dyna_depthformer")
    cfg = apply_overrides(dyna.smoke(), [f"run_dir={tmp_path}"])
    state = {"model": dyna.build_task(cfg).state_dict(), "config": to_dict(cfg), "step": 0}
    save_checkpoint(tmp_path / "final.pt", state)
    assert dyna.main(dyna.SPEC, ["evaluate", "--checkpoint", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    metric = json.loads((tmp_path / "eval_test.json").read_text())["metrics"]["metric"]
    assert metric["frames"] == 4 and metric["num_images"] + metric["no_road"] == 4
    assert {"abs_rel", "rmse", "a1"} <= set(metric["metrics"])
    assert f"camera-height scale on {metric['num_images']} of 4 frames" in out
    if metric["num_images"]:
        assert any(line.split()[1:2] == ["metric"] for line in out.splitlines())
