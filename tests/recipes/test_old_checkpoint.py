"""A checkpoint written before the engine/application split still loads, predicts and evaluates.

Fixture (``tests/data/old_checkpoint/``), written with the code of main at 91ab082, before
issue 13 moved the depth application out of ``dyna_geom/engine/``:

- ``dyna_depthformer_smoke.pt.gz``: the ``final.pt`` of ``recipes/dyna_depthformer.py train
  --preset smoke --no-eval model.encoder_width=8 model.pose_width=8
  model.decoder_channels=[4,4,8,8,16] model.attention_dim=8 model.ffn_dim=16`` (3 steps), with
  every floating tensor of more than 4096 elements set to zero and rewritten by that code's
  ``save_checkpoint`` (the pose and motion heads' fixed widths would make it 12 MB otherwise),
  gzipped for transport only;
- ``dyna_depthformer_smoke_expected.pt``: two test-split items (``image``, ``K``), that code's
  ``task.predict_batch`` depth on them, and its ``evaluate`` figures on the stored config's test
  split.

A checkpoint pickles no ``dyna_geom`` class (the config is a plain dict, the model a state dict),
so moving modules cannot break the unpickling; what could break is the config's keys and the
state dict's names, which these tests pin.
"""

from __future__ import annotations

import gzip
import io
import json
import pickletools
import shutil
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from helpers import load_recipe

from dyna_geom.engine.checkpoint import load_checkpoint
from dyna_geom.selfsup.loader import load_task

ROOT = Path(__file__).resolve().parents[2]
FIXTURE = ROOT / "tests" / "data" / "old_checkpoint"


DYNA = load_recipe("dyna_depthformer")


@pytest.fixture(scope="module")
def old_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("old_checkpoint") / "final.pt"
    with gzip.open(FIXTURE / "dyna_depthformer_smoke.pt.gz", "rb") as src, path.open("wb") as dst:
        shutil.copyfileobj(src, dst)
    return path


@pytest.fixture(scope="module")
def expected() -> dict:
    return torch.load(FIXTURE / "dyna_depthformer_smoke_expected.pt", weights_only=True)


def test_old_checkpoint_pickles_no_dyna_geom_class(old_checkpoint: Path) -> None:
    with zipfile.ZipFile(old_checkpoint) as z:
        pickle = next(z.read(n) for n in z.namelist() if n.endswith("/data.pkl"))
    listing = io.StringIO()
    pickletools.dis(pickle, out=listing)
    lines = listing.getvalue().splitlines()
    globals_ = {line.split("GLOBAL", 1)[1].strip() for line in lines if "GLOBAL" in line}
    assert globals_ and not [g for g in globals_ if "dyna_geom" in g], globals_
    state = load_checkpoint(old_checkpoint, weights_only=True)  # plain data: safe loading works
    assert state["meta"]["preset"] == "smoke"


def test_old_checkpoint_loads_and_predicts_the_same_depth(
    old_checkpoint: Path, expected: dict
) -> None:
    task, cfg = load_task(DYNA.SPEC, str(old_checkpoint))
    assert cfg.preset == "smoke" and cfg.model.encoder_width == 8
    depth = task.predict_batch({"image": expected["image"], "K": expected["K"]})
    torch.testing.assert_close(depth, expected["depth"], rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_old_checkpoint_evaluates_to_the_same_figures(
    old_checkpoint: Path, expected: dict, tmp_path: Path
) -> None:
    out = tmp_path / "eval.json"
    args = ["evaluate", "--checkpoint", str(old_checkpoint), "--output", str(out)]
    assert DYNA.main(DYNA.SPEC, args) == 0
    metrics = json.loads(out.read_text())["metrics"]["metrics"]
    for key, value in expected["eval_metrics"].items():
        assert metrics[key] == pytest.approx(value, rel=1e-5), key


def test_old_checkpoint_predicts_from_the_command_line(
    old_checkpoint: Path, expected: dict, tmp_path: Path
) -> None:
    rgb = (expected["image"][0, 0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    cv2.imwrite(str(tmp_path / "frame.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    image, out = str(tmp_path / "frame.png"), str(tmp_path / "out")
    args = ["predict", "--checkpoint", str(old_checkpoint), "--input", image, "--output", out]
    assert DYNA.main(DYNA.SPEC, [*args, "--no-progress"]) == 0
    depth = np.load(tmp_path / "out" / "frame.npy")
    assert depth.shape == tuple(expected["image"].shape[-2:]) and np.isfinite(depth).all()
