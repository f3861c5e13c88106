"""``data.train_height`` / ``data.train_width``: training on larger renders of the same scenes
while validation, test and prediction run at the network size ``data.height x data.width``."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from helpers import load_recipe

from dyna_geom.engine.config import apply_overrides
from dyna_geom.engine.trainer import Trainer
from dyna_geom.selfsup import DataConfig, build_dataset

LARGER = ["data.train_height=96", "data.train_width=160"]


def test_the_train_split_is_rendered_at_the_training_size() -> None:
    data = DataConfig(height=64, width=96, train_height=96, train_width=160, train_length=2,
                      val_length=1, test_length=1)  # fmt: skip
    train, val = build_dataset(data, "train"), build_dataset(data, "val")
    assert train[0]["image"].shape[-2:] == (96, 160) and val[0]["image"].shape[-2:] == (64, 96)
    # the same camera, its intrinsics scaled with the render: the same field of view
    K_train, K_val = train[0]["K"], val[0]["K"]
    assert float(K_train[0, 0] / K_val[0, 0]) == pytest.approx(160 / 96, rel=1e-6)
    assert data.size("train") == (96, 160) and data.size("test") == (64, 96)
    assert DataConfig(height=64, width=96).size("train") == (64, 96)  # default: the network's
    for bad in ("train_height=40", "train_width=-32"):
        key, value = bad.split("=")
        with pytest.raises(ValueError, match=f"data.{key} must be a positive multiple of 32"):
            DataConfig(**{key: int(value)})


@pytest.mark.parametrize("recipe", ["monodepth2", "dyna_depthformer"])
def test_both_recipes_train_larger_and_validate_at_the_network_size(
    recipe: str, tmp_path: Path
) -> None:
    mod = load_recipe(recipe)
    torch.manual_seed(0)
    cfg = apply_overrides(mod.smoke(), [*LARGER, "train.max_steps=2", f"run_dir={tmp_path}"])
    task = mod.build_task(cfg)
    train_set, val_set = build_dataset(cfg.data, "train"), build_dataset(cfg.data, "val")
    fit = Trainer(task, train_set, val_set, cfg.train, tmp_path, config=cfg, preset="smoke").fit()
    assert fit.step == 2
    depth = task(val_set[0]["image"][None, 0], [val_set[0]["image"][None, 1]],
                 val_set[0]["K"][None])  # fmt: skip
    assert depth.shape == (1, 1, 64, 96) and torch.isfinite(depth).all()


def test_the_train_command_on_larger_renders_evaluates_at_the_network_size(tmp_path: Path) -> None:
    """The CLI's whole path: train on 96x160, then the test split and the row prior (fitted on
    the larger training renders) at 64x96."""
    mod = load_recipe("monodepth2")
    run = tmp_path / "run"
    argv = ["train", "--preset", "smoke", "--run-dir", str(run), *LARGER, "train.max_steps=1"]
    assert mod.main(mod.SPEC, argv) == 0
    res = json.loads((run / "results.json").read_text())
    assert res["trained"]["num_images"] == res["row_prior"]["num_images"] > 0
