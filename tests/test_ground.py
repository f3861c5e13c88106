"""The robust ground-plane fit (dyna_geom.ground): known planes, a car in front, scale."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dyna_geom.ground import fit_ground_plane, ground_scale


def _road(height: float, n: int = 30, pitch: float = 0.0) -> torch.Tensor:
    """``(1, 3, n, n)`` points of a road ``height`` below the camera, ``pitch`` radians."""
    x, z = torch.meshgrid(torch.linspace(-5, 5, n), torch.linspace(4, 20, n), indexing="ij")
    pts = torch.stack([x, torch.full_like(x, height), z]).double()
    c, s = math.cos(pitch), math.sin(pitch)
    R = torch.tensor([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=torch.float64)
    return (R @ pts.flatten(1)).view(1, 3, n, n)


def _all(points: torch.Tensor) -> torch.Tensor:
    return torch.ones(points.shape[0], 1, *points.shape[-2:], dtype=torch.bool)


@settings(max_examples=20, deadline=None)
@given(height=st.floats(0.5, 3.0), scale=st.floats(0.01, 100.0), pitch=st.floats(-0.1, 0.1))
def test_height_of_a_known_plane_scales_with_the_points(height, scale, pitch):
    road = _road(height, pitch=pitch)
    plane = fit_ground_plane(road * scale, _all(road))
    assert bool(plane.usable[0])
    assert float(plane.height[0]) == pytest.approx(height * scale, rel=1e-6)
    assert float(plane.normal[0, 1]) == pytest.approx(math.cos(pitch), abs=1e-6)


def test_a_car_in_front_does_not_lower_the_plane():
    """More points on a car's rear (a vertical face 0.2..1.4 m above the road, 6 m ahead) and
    roof than on the road: the road still wins."""
    road = _road(1.6, n=20).flatten(2)
    y, x = torch.meshgrid(torch.linspace(0.2, 1.4, 25), torch.linspace(-1, 1, 25), indexing="ij")
    rear = torch.stack([x, y, torch.full_like(x, 6.0)]).double().flatten(1)[None]
    points = torch.cat([road, rear], 2)[..., None]  # (1, 3, N, 1)
    plane = fit_ground_plane(points, _all(points), min_fraction=0.3)
    assert bool(plane.usable[0])
    assert float(plane.height[0]) == pytest.approx(1.6, rel=1e-6)
    assert not bool(plane.inliers[0, 0, road.shape[-1] :].any())


def test_noisy_road_with_outliers():
    g = torch.Generator().manual_seed(0)
    road = _road(1.65, n=40)
    noisy = road * (1 + 0.03 * torch.randn(road.shape, generator=g, dtype=torch.float64))
    noisy[..., :8, :] = torch.rand(1, 3, 8, 40, generator=g, dtype=torch.float64) * 10
    plane = fit_ground_plane(noisy, _all(noisy))
    assert float(plane.height[0]) == pytest.approx(1.65, rel=0.03)


def test_no_road_is_flagged_not_guessed():
    wall = torch.stack(
        torch.meshgrid(torch.linspace(-2, 2, 10), torch.linspace(-1, 1, 10), indexing="ij")
        + (torch.full((10, 10), 8.0),)
    ).double()[None]
    plane = fit_ground_plane(wall, _all(wall))
    assert not bool(plane.usable[0]) and math.isnan(float(plane.height[0]))
    none = fit_ground_plane(_road(1.6), torch.zeros(1, 1, 30, 30, dtype=torch.bool))
    assert not bool(none.usable[0])
    scale, ok = ground_scale(wall, _all(wall), 1.6)
    assert not bool(ok[0]) and math.isnan(float(scale[0]))


def test_batch_equals_items_and_inputs_untouched():
    g = torch.Generator().manual_seed(1)
    roads = torch.cat([_road(1.5), _road(2.0, pitch=0.05)])
    roads = roads * (1 + 0.03 * torch.randn(roads.shape, generator=g, dtype=torch.float64))
    before = roads.clone()
    batch = fit_ground_plane(roads, _all(roads))
    assert torch.equal(roads, before)
    for i in range(2):
        one = fit_ground_plane(roads[i : i + 1], _all(roads[i : i + 1]))
        assert torch.equal(batch.height[i], one.height[0])  # noisy: a shared RNG would differ


def test_bad_input():
    road = _road(1.6)
    with pytest.raises(ValueError, match="valid must be a bool tensor"):
        fit_ground_plane(road, torch.ones(1, 1, 30, 30))
    with pytest.raises(ValueError, match="points must have shape"):
        fit_ground_plane(road[:, :2], _all(road))
    with pytest.raises(ValueError, match="tolerance"):
        fit_ground_plane(road, _all(road), tolerance=0.0)
    with pytest.raises(ValueError, match="camera_height"):
        ground_scale(road, _all(road), 0.0)
