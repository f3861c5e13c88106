"""The motion rung's script (``benchmarks/motion_rung.py``): training runs, the evaluation and
its oracle rows mean what the docs say."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from types import ModuleType

import pytest
import torch
from helpers import load_script


@pytest.fixture(scope="module")
def rung() -> ModuleType:
    return load_script("benchmarks/motion_rung.py")


@pytest.fixture(scope="module")
def data(rung: ModuleType, tmp_path_factory: pytest.TempPathFactory) -> dict[str, torch.Tensor]:
    return rung.load_split("test", 4, tmp_path_factory.mktemp("rung"))


def test_oracles_the_true_field_is_exact_and_the_smallest_exact_field_is_not(rung, data) -> None:
    cfg = rung.RungConfig()
    true = rung.evaluate(None, data, cfg, oracle="oracle_true")
    assert true["moving_rel_epe_median"] == 0.0 and true["moving_within_30"] == 1.0
    assert true["image_epe_median"] < 1e-3
    assert true["photometric_moving_field"] < true["photometric_moving_rigid"]
    small = rung.evaluate(None, data, cfg, oracle="oracle_min_norm")
    # the same pixels as the true field (the photometric loss cannot tell them apart) ...
    assert small["image_epe_median"] < 1e-2
    assert small["photometric_moving_field"] == pytest.approx(
        true["photometric_moving_field"], abs=1e-4
    )
    # ... but almost none of its 3D vectors: the objects move along the rays
    assert small["moving_rel_epe_median"] > 0.5
    zero = rung.evaluate(None, data, cfg, oracle="oracle_zero")
    assert zero["moving_rel_epe_median"] == 1.0 and zero["image_epe_median"] > 1.0


def test_min_norm_field_is_orthogonal_to_the_source_rays(rung, data) -> None:
    b = rung.batch_of(data, torch.arange(2))
    field = rung.min_norm_field(b, 0)
    from dyna_geom.geometry import backproject, transform_points

    points = transform_points(b["pose"][:, 0], backproject(b["depth"], b["K"])) + b["motion"][:, 0]
    cos = (field * points).sum(1) / (field.norm(dim=1) * points.norm(dim=1)).clamp(min=1e-9)
    assert cos.abs().max() < 1e-4
    assert bool((field.norm(dim=1) <= b["motion"][:, 0].norm(dim=1) + 1e-6).all())


def test_a_short_route_trains_and_evaluates(rung, data, tmp_path: Path) -> None:
    cfg = replace(rung.RungConfig(), steps=2, batch_size=2, field_scaling="depth", pyramid_levels=2)
    net = rung.train(cfg, data, tmp_path / "train.csv")
    rows = (tmp_path / "train.csv").read_text().splitlines()
    assert rows[0].startswith("step,loss") and len(rows) == 3
    out = rung.evaluate(net, data, cfg)
    assert 0.0 <= out["moving_within_30"] <= 1.0 and out["static_p95"] >= 0.0
