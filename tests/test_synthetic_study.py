"""Every run of ``benchmarks/synthetic_study.py`` is a valid config of its recipe's ``cpu``
preset (its overrides name today's keys)."""

from __future__ import annotations

import pytest
from helpers import load_recipe, load_script

from dyna_geom.engine.config import apply_overrides

STUDY = load_script("benchmarks/synthetic_study.py")


@pytest.mark.parametrize("name", sorted(STUDY.RUNS))
def test_each_study_run_applies_to_its_recipe(name: str) -> None:
    recipe, overrides, description = STUDY.RUNS[name]
    cfg = apply_overrides(load_recipe(recipe).cpu(), overrides)
    assert cfg.preset == "cpu" and description
