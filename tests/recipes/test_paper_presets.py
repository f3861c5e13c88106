"""The KITTI and Cityscapes presets of both recipes: they resolve, name the ImageNet weights, and a
training without those weights says in one line that it starts from scratch."""

from __future__ import annotations

import logging
from types import ModuleType

import pytest
from helpers import load_recipe

import dyna_geom.selfsup.cli as cli
from dyna_geom.engine.config import apply_overrides

DYNA = load_recipe("dyna_depthformer")
MONO = load_recipe("monodepth2")
RECIPES = pytest.mark.parametrize("mod", [DYNA, MONO], ids=["dyna_depthformer", "monodepth2"])


@RECIPES
@pytest.mark.parametrize("name", ["paper_kitti", "paper_cityscapes"])
def test_paper_data_presets_resolve_and_name_the_weights(mod: ModuleType, name: str) -> None:
    cfg = mod.PRESETS.get(name)
    dataset = name.removeprefix("paper_")
    assert cfg.preset == name and cfg.data.dataset == dataset
    assert cfg.eval.protocol == ("eigen" if dataset == "kitti" else "cityscapes")
    assert cfg.data.height == 192 and cfg.data.width == (640 if dataset == "kitti" else 512)
    if mod is MONO:
        assert cfg.data.test_frame_ids == (0,) and not cfg.task.use_motion
    else:
        assert cfg.data.test_frame_ids == ((0, -1) if dataset == "kitti" else (0, -2))
    doc = getattr(mod, name).__doc__ or ""
    assert "model.encoder_weights" in doc and "model.pose_weights" in doc
    assert name in (mod.__doc__ or "")
    mod.build_task(apply_overrides(cfg, ["model.encoder_width=8", "model.pose_width=8"]))


@RECIPES
def test_from_scratch_note_names_the_weights(mod: ModuleType) -> None:
    assert cli.from_scratch_note(mod.PRESETS.get("paper")) is None  # synthetic scenes
    cfg = mod.PRESETS.get("paper_kitti")
    note = cli.from_scratch_note(cfg)
    assert note is not None and len(note.splitlines()) == 1
    assert "from scratch" in note and "unlike the paper" in note and "ImageNet" in note
    layers = cfg.model.encoder_layers
    assert f"model.encoder_weights=resnet{layers}.pth" in note
    assert "model.pose_weights=resnet18.pth" in note
    half = cli.from_scratch_note(apply_overrides(cfg, ["model.encoder_weights=r.pth"]))
    assert half is not None and "(model.pose_weights not set)" in half
    both = apply_overrides(cfg, ["model.encoder_weights=r.pth", "model.pose_weights=p.pth"])
    assert cli.from_scratch_note(both) is None
    city = cli.from_scratch_note(mod.PRESETS.get("paper_cityscapes"))
    assert city is not None and city.startswith("note: training on cityscapes from scratch")


def test_train_logs_the_note_once(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """``train --preset paper_kitti`` without weights logs the line before any work (the data
    set is not built here: the first step after the note is stubbed to stop)."""

    class Stop(Exception):
        pass

    def stop(*args: object, **kwargs: object) -> None:
        raise Stop

    monkeypatch.setattr(cli, "build_dataset", stop)
    monkeypatch.setattr(cli, "_check_run_dir_free", lambda *a: None)
    args = cli.parse_command_line(DYNA.SPEC, ["train", "--preset", "paper_kitti"], "")
    with caplog.at_level(logging.WARNING, logger="dyna_geom.selfsup"), pytest.raises(Stop):
        cli.cmd_train(DYNA.SPEC, args)
    notes = [r.getMessage() for r in caplog.records if "from scratch" in r.getMessage()]
    assert notes == [cli.from_scratch_note(DYNA.paper_kitti())]
