"""Shared test configuration: a bounded hypothesis profile, value checks on, small helpers."""

from __future__ import annotations

import os
import sys

import pytest
import torch
from hypothesis import HealthCheck, settings

import dyna_geom

# tests import shared constructors as `from helpers import ...` (importlib import mode).
sys.path.insert(0, os.path.dirname(__file__))

settings.register_profile(
    "ci",
    max_examples=int(os.environ.get("DYNA_GEOM_HYPOTHESIS_EXAMPLES", "25")),
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.load_profile("ci")

# The tests assert the clear errors of the value checks, so they run with the checks on whatever
# DYNA_GEOM_CHECKS says (and the doctests too: this runs before they are collected).
dyna_geom.set_checks(True)


@pytest.fixture(autouse=True)
def _value_checks_on():
    """Every test starts with value checks on; one that switches them off cannot leak."""
    with dyna_geom.set_checks(True):
        yield


if "OMP_NUM_THREADS" not in os.environ:
    torch.set_num_threads(min(2, torch.get_num_threads()))


@pytest.fixture(params=[torch.float32, torch.float64], ids=["f32", "f64"])
def dtype(request: pytest.FixtureRequest) -> torch.dtype:
    return request.param


DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.fixture(params=DEVICES)
def device(request: pytest.FixtureRequest) -> torch.device:
    return torch.device(request.param)
