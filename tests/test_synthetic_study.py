"""Every run of ``benchmarks/synthetic_study.py`` is a valid config of its recipe's ``cpu``
preset (its overrides name today's keys)."""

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
