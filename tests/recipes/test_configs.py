"""One definition per setting: the recipes' loss, model and evaluation settings point at the
layers' own parameters or at one shared dataclass instead of restating them."""

from __future__ import annotations

import dataclasses
import inspect
from pathlib import Path
from types import ModuleType

import pytest
from helpers import load_recipe

from dyna_geom.engine.config import apply_overrides, from_dict, to_dict
from dyna_geom.objective import LossWeights, SelfSupervisedObjective
from dyna_geom.selfsup.builders import build_evaluator, build_objective
from dyna_geom.selfsup.configs import DepthModelConfig, EvalConfig, LossConfig

ROOT = Path(__file__).resolve().parents[2]


DYNA, MONO = load_recipe("dyna_depthformer"), load_recipe("monodepth2")


def test_loss_config_is_the_layers_weights_and_objective_defaults() -> None:
    assert issubclass(LossConfig, LossWeights)
    assert LossConfig().weights() == LossWeights()
    params = inspect.signature(SelfSupervisedObjective).parameters
    for field, param in (
        ("automask", "use_automask"),
        ("validity", "use_validity"),
        ("alpha", "alpha"),
        ("smoothness", "smoothness"),
    ):
        assert getattr(LossConfig(), field) == params[param].default, field
    assert repr(build_objective(LossConfig(), use_motion=True)) == repr(SelfSupervisedObjective())


def test_build_objective_turns_the_motion_terms_off_without_motion() -> None:
    weights = build_objective(LossConfig(sparsity=0.5), use_motion=False).weights
    assert weights == LossWeights(motion_smoothness=0.0, sparsity=0.0)
    assert build_objective(LossConfig(sparsity=0.5), use_motion=True).weights.sparsity == 0.5


def test_loss_overrides_and_round_trip() -> None:
    cfg = apply_overrides(DYNA.PRESETS.get("smoke"), ["loss.photometric=2", "loss.automask=no"])
    assert cfg.loss.photometric == 2.0 and cfg.loss.automask is False
    assert from_dict(type(cfg), to_dict(cfg)) == cfg


@pytest.mark.parametrize("mod", [DYNA, MONO], ids=["dyna_depthformer", "monodepth2"])
def test_model_configs_share_one_base(mod: ModuleType) -> None:
    assert issubclass(mod.ModelConfig, DepthModelConfig)
    shared = {f.name for f in dataclasses.fields(DepthModelConfig)}
    restated = shared & set(mod.ModelConfig.__dict__.get("__annotations__", {}))
    # only Dyna-DepthFormer's paper encoder (ResNet-50) differs from the shared default
    assert restated == ({"encoder_layers"} if mod is DYNA else set())
    names = [f.name for f in dataclasses.fields(mod.ModelConfig)]
    assert names[: len(shared)] == [f.name for f in dataclasses.fields(DepthModelConfig)]
    cfg = apply_overrides(mod.PRESETS.get("smoke"), ["model.pose_width=16"])
    assert cfg.model.pose_width == 16


def test_the_task_takes_its_evaluation_range_from_eval_config() -> None:
    cfg = apply_overrides(DYNA.PRESETS.get("smoke"), ["eval.max_depth=50", "eval.min_depth=0.5"])
    task = DYNA.build_task(cfg)
    ev = task.evaluator()
    assert (ev.min_depth, ev.max_depth) == (0.5, 50.0)
    default = type(task)(task.depth_net, task.motion_net, task.objective, task.cfg).evaluator()
    reference = build_evaluator(EvalConfig())
    assert (default.protocol, default.min_depth, default.max_depth, default.median_scaling) == (
        reference.protocol,
        reference.min_depth,
        reference.max_depth,
        reference.median_scaling,
    )
    source = (ROOT / "dyna_geom" / "selfsup" / "task.py").read_text()
    assert "DepthEvaluator(" not in source
