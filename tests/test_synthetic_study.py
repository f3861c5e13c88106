"""Every run of ``benchmarks/synthetic_study.py`` is a valid config of its recipe's ``cpu``
preset (its overrides name today's keys), and the runs the results page gives as the main job
are the ``cpu_two_view`` preset."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers import load_recipe, load_script

from dyna_geom.engine.config import apply_overrides

STUDY = load_script("benchmarks/synthetic_study.py")


@pytest.mark.parametrize("name", sorted(STUDY.RUNS))
def test_each_study_run_applies_to_its_recipe(name: str) -> None:
    recipe, overrides, description = STUDY.RUNS[name]
    cfg = apply_overrides(load_recipe(recipe).cpu(), overrides)
    assert cfg.preset == "cpu" and description


@pytest.mark.parametrize(
    ("code", "word"),
    [(143, "was stopped (exit 143)"), (130, "was stopped"), (1, "failed (exit 1)")],
)
def test_the_driver_tells_a_stopped_run_from_a_failed_one(
    code: int, word: str, tmp_path: Path
) -> None:
    line = STUDY._failure("dyna_s0", code, tmp_path)
    assert f"run dyna_s0 {word}" in line and str(tmp_path / "dyna_s0.log") in line


#: the study's runs of the main job (``cpu_two_view``) of each recipe, by seed
MAIN_JOB = {
    "dyna_depthformer": "dyna_tv_belowground1_beyondroad_s{}",
    "monodepth2": "mono_tv_belowground1_beyondroad_s{}",
}


@pytest.mark.parametrize(("recipe", "seed"), [(r, s) for r in MAIN_JOB for s in (0, 1, 2)])
def test_the_main_job_runs_are_the_cpu_two_view_preset(recipe: str, seed: int) -> None:
    module = load_recipe(recipe)
    run_recipe, overrides, _ = STUDY.RUNS[MAIN_JOB[recipe].format(seed)]
    cfg = apply_overrides(module.cpu(), overrides)
    preset = apply_overrides(module.PRESETS.get("cpu_two_view"), [f"train.seed={seed}"])
    cfg.preset, cfg.run_dir = preset.preset, preset.run_dir
    assert run_recipe == recipe and cfg == preset
