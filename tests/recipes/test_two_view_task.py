"""``task.pose_source="two_view"``: the pose computed in the dataset from geometry, the pose
network standing in for flagged pairs, the test-time pose and the config checks."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import pytest
import torch
from helpers import load_recipe

from dyna_geom.data import SyntheticScenes
from dyna_geom.data.transforms import hflip_item
from dyna_geom.engine.config import apply_overrides
from dyna_geom.selfsup.builders import build_dataset
from dyna_geom.selfsup.configs import DataConfig
from dyna_geom.selfsup.evaluation import evaluate_pose
from dyna_geom.selfsup.pose import two_view_poses

DYNA = load_recipe("dyna_depthformer")
TWO_VIEW = ["task.pose_source=two_view", "data.pose_height=64", "data.pose_width=192"]


def _cfg(*overrides: str) -> Any:
    return apply_overrides(DYNA.PRESETS.get("smoke"), [*TWO_VIEW, *overrides])


def test_dataset_computes_and_caches_the_pose():
    ds = SyntheticScenes("val", height=64, width=96, length=2, pose_size=(128, 448), cache=True)
    item = ds[1]
    assert item["two_view_pose"].shape == (2, 4, 4) and item["two_view_usable"].dtype == torch.bool
    assert bool(item["two_view_usable"].all())
    true_t, est_t = item["pose"][:, :3, 3], item["two_view_pose"][:, :3, 3]
    cos = torch.nn.functional.cosine_similarity(true_t, est_t, dim=1)
    assert bool((cos > 0.99).all())  # the direction, and the sign, per source
    ratio = est_t.norm(dim=1) / true_t.norm(dim=1)
    assert bool(((ratio > 0.8) & (ratio < 1.2)).all())  # metres, from the camera height
    assert torch.equal(ds[1]["two_view_pose"], item["two_view_pose"])  # the cache
    flipped = hflip_item(item)
    flip = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0]))
    assert torch.allclose(flipped["two_view_pose"], flip @ item["two_view_pose"] @ flip)
    assert "two_view_pose" not in SyntheticScenes("val", height=64, width=96, length=1)[0]
    assert item["beyond_road"].shape == (1, 64, 96)
    assert torch.equal(flipped["beyond_road"], item["beyond_road"].flip(-1))


def test_the_beyond_road_gate_holds_back_what_the_flow_puts_beyond_the_road():
    """``task.gate.kind=beyond_road``: the gate is 0 exactly on the batch's ``beyond_road``
    pixels, and the ground-contact term pulls them to their foot; without the key, one line."""
    cfg = _cfg("task.gate.kind=beyond_road", "loss.ground_contact=0.1")
    ds = build_dataset(cfg.data, "train")
    items = [ds[i] for i in range(2)]
    batch = {k: torch.stack([it[k] for it in items]) for k in items[0]}
    batch["beyond_road"][:, :, -8:, :16] = True  # some pixels on every item
    task = DYNA.build_task(cfg)
    out, extra = task.compute(batch)
    assert torch.equal(extra["gate"] == 0, batch["beyond_road"])
    assert float(out.terms["ground_contact"]) >= 0.0 and "gated" in out.terms
    del batch["beyond_road"]
    with pytest.raises(
        ValueError, match=r"task.gate.kind='beyond_road' needs batch\['beyond_road'\]"
    ):
        task.compute(batch)


def test_unusable_pairs_take_the_network_pose():
    geometry = torch.eye(4).repeat(2, 2, 1, 1)
    geometry[:, :, 2, 3] = -1.0
    batch = {
        "two_view_pose": geometry,
        "two_view_usable": torch.tensor([[True, False], [True, True]]),
    }
    network = [torch.eye(4).repeat(2, 1, 1) * 2, torch.eye(4).repeat(2, 1, 1) * 3]
    poses, fallback = two_view_poses(batch, network)
    assert torch.equal(poses[0], geometry[:, 0])
    assert torch.equal(poses[1][0], network[1][0]) and torch.equal(poses[1][1], geometry[1, 1])
    assert float(fallback) == pytest.approx(0.25)
    with pytest.raises(ValueError, match="data.pose_height"):
        two_view_poses({}, network)


def test_config_checks():
    with pytest.raises(ValueError, match="set together"):
        DataConfig(pose_height=64).pose_size()
    with pytest.raises(ValueError, match="camera_height"):
        DataConfig(camera_height=0.0)
    cfg = apply_overrides(DYNA.PRESETS.get("smoke"), ["task.pose_source=two_view"])
    with pytest.raises(ValueError, match="needs data.pose_height"):
        DYNA.build_task(cfg)


def test_training_uses_the_geometry_and_logs_the_fallback(tmp_path: Path):
    run = tmp_path / "run"
    argv = ["train", "--preset", "smoke", *TWO_VIEW, "--run-dir", str(run), "--no-eval"]
    assert DYNA.main(DYNA.SPEC, argv) == 0
    with open(run / "train.csv") as f:
        rows = list(csv.DictReader(f))
    assert rows and all(0.0 <= float(r["pose_fallback"]) <= 1.0 for r in rows)
    assert all(float(r["pose_distillation"]) >= 0 for r in rows)


def test_test_time_pose_is_the_geometry():
    cfg = _cfg()
    task = DYNA.build_task(cfg).eval()
    ds = build_dataset(cfg.data, "test")
    with torch.no_grad():
        figures = evaluate_pose(task, ds, cfg.eval, pose="test")
        network = evaluate_pose(task, ds, cfg.eval, pose="network")
    assert figures is not None and network is not None
    # the untrained network's direction is far off; the geometry's is not
    assert figures["dir_deg_median"] < 10.0 < network["dir_deg_median"]
    item = ds[0]
    batch = {k: v[None] for k, v in item.items()}
    with torch.no_grad():
        depth = task.predict_batch(batch)
        own = task(batch["image"][:, 0], [batch["image"][:, 1]], batch["K"])  # computed here
    assert depth.shape == own.shape == (1, 1, 64, 96)
    assert bool(torch.isfinite(depth).all() & torch.isfinite(own).all())


def test_real_data_loaders_refuse_the_two_view_pose_plainly(tmp_path: Path):
    data = DataConfig(dataset="kitti", root=str(tmp_path), pose_height=128, pose_width=448)
    with pytest.raises(ValueError, match="synthetic scenes' dataset only"):
        build_dataset(data, "train")


def test_single_frame_baseline_evaluates(tmp_path: Path):
    """The baseline tests on frames ``(0,)``: no source, no two-view pose needed."""
    mono = load_recipe("monodepth2")
    run = tmp_path / "mono"
    argv = ["train", "--preset", "smoke", *TWO_VIEW, "--run-dir", str(run), "train.max_steps=1"]
    assert mono.main(mono.SPEC, argv) == 0
    assert (run / "results.json").is_file()
