"""Tests of dyna_geom.geometry: conventions pinned by hand, properties, parity, errors."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from helpers import make_depth, make_K, make_pose
from hypothesis import given
from hypothesis import strategies as st
from kornia.geometry.camera import project_points as kornia_project_points
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from dyna_geom.geometry import (
    ALIGN_CORNERS,
    backproject,
    intrinsics_from_normalized,
    invert_pose,
    pixel_grid,
    pose_from_axis_angle,
    project,
    sample_at_uv,
    scale_intrinsics,
    transform_points,
    unit_to_uv,
    uv_to_grid,
    uv_to_unit,
)

floats = st.floats(allow_nan=False, allow_infinity=False)


def _K(fx: float, fy: float, cx: float, cy: float, dtype=torch.float64) -> torch.Tensor:
    return torch.tensor([[[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]], dtype=dtype)


# ---------------------------------------------------------------- coordinates, pinned by hand
def test_pixel_grid_layout() -> None:
    uv = pixel_grid(2, 3, dtype=torch.float64)
    assert uv.shape == (1, 2, 2, 3)
    assert uv[0, 0].tolist() == [[0, 1, 2], [0, 1, 2]]
    assert uv[0, 1].tolist() == [[0, 0, 0], [1, 1, 1]]


def test_grid_sample_at_pixel_centres_returns_pixels() -> None:
    """The one align_corners choice: sampling at every pixel centre is the identity."""
    img = torch.rand(2, 3, 5, 7, dtype=torch.float64)
    uv = pixel_grid(5, 7, dtype=torch.float64).expand(2, -1, -1, -1)
    out = F.grid_sample(img, uv_to_grid(uv, 5, 7), align_corners=ALIGN_CORNERS)
    torch.testing.assert_close(out, img, rtol=0, atol=1e-12)
    torch.testing.assert_close(sample_at_uv(img, uv), img, rtol=0, atol=1e-12)


def test_plus_one_pixel_shift_by_hand() -> None:
    img = torch.arange(12.0, dtype=torch.float64).view(1, 1, 3, 4)
    uv = pixel_grid(3, 4, dtype=torch.float64)
    uv = uv + torch.tensor([1.0, 0.0], dtype=torch.float64).view(1, 2, 1, 1)
    out = sample_at_uv(img, uv, padding_mode="zeros")
    torch.testing.assert_close(out[0, 0, :, :3], img[0, 0, :, 1:], rtol=0, atol=1e-12)
    torch.testing.assert_close(
        out[0, 0, :, 3], torch.zeros(3, dtype=torch.float64), rtol=0, atol=1e-12
    )


def test_unit_and_grid_agree() -> None:
    uv = torch.rand(2, 2, 3, 4, dtype=torch.float64) * 10
    unit = uv_to_unit(uv, 6, 11)
    torch.testing.assert_close(unit_to_uv(unit, 6, 11), uv)
    torch.testing.assert_close(uv_to_grid(uv, 6, 11), (2 * unit - 1).permute(0, 2, 3, 1))


def test_sample_at_uv_huge_coordinates_are_padding() -> None:
    img = torch.rand(1, 1, 4, 4)
    uv = torch.full((1, 2, 1, 1), 1e12)
    assert sample_at_uv(img, uv, padding_mode="zeros").item() == 0.0
    assert sample_at_uv(img, uv, padding_mode="border").item() == pytest.approx(
        img[0, 0, -1, -1].item()
    )
    with pytest.raises(ValueError, match="padding_mode"):
        sample_at_uv(img, uv, padding_mode="reflection")


# ---------------------------------------------------------------- backproject / project
def test_backproject_by_hand() -> None:
    K = _K(2.0, 4.0, 1.0, 0.5)
    depth = torch.full((1, 1, 2, 3), 2.0, dtype=torch.float64)
    pts = backproject(depth, K)
    # pixel (u=2, v=1): X = (2-1)/2*2 = 1, Y = (1-0.5)/4*2 = 0.25, Z = 2
    torch.testing.assert_close(pts[0, :, 1, 2], torch.tensor([1.0, 0.25, 2.0], dtype=torch.float64))
    torch.testing.assert_close(pts[:, 2:], depth)


@given(
    fx=st.floats(0.5, 800.0),
    fy=st.floats(0.5, 800.0),
    cx=st.floats(-5.0, 30.0),
    cy=st.floats(-5.0, 30.0),
    H=st.integers(1, 9),
    W=st.integers(1, 9),
    lo=st.floats(1e-2, 50.0),
    seed=st.integers(0, 2**16),
)
def test_project_backproject_identity(fx, fy, cx, cy, H, W, lo, seed) -> None:
    K = _K(fx, fy, cx, cy)
    g = torch.Generator().manual_seed(seed)
    depth = lo + 100 * torch.rand(1, 1, H, W, generator=g, dtype=torch.float64)
    uv, valid = project(backproject(depth, K), K)
    torch.testing.assert_close(uv, pixel_grid(H, W, dtype=torch.float64), rtol=0, atol=1e-8)
    assert bool(valid.all())


def test_project_behind_camera_and_zero_depth_are_invalid_and_finite() -> None:
    K = _K(100.0, 100.0, 0.5, 0.5)
    pts = torch.tensor(
        [[1.0, 1.0, -5.0], [1.0, 1.0, 0.0], [1e-9, 0.0, 1e-4], [0.0, 0.0, 5.0]], dtype=torch.float64
    )
    pts = pts.T.reshape(1, 3, 2, 2).clone().requires_grad_(True)
    uv, valid = project(pts, K)
    assert valid.view(-1).tolist() == [False, False, False, True]
    assert bool(torch.isfinite(uv).all())
    uv.sum().backward()
    assert pts.grad is not None and bool(torch.isfinite(pts.grad).all())


def test_project_inside_uses_pixel_extent() -> None:
    """u = -0.5 and u = W - 0.5 are the image edges (inside); just beyond them is outside."""
    K = _K(1.0, 1.0, 0.0, 0.0)
    us = torch.tensor(
        [-0.5, 3.5, -0.5001, 3.5001], dtype=torch.float64
    )  # a 1x4 image: W - 0.5 = 3.5
    pts = torch.stack((us, torch.zeros(4, dtype=torch.float64), torch.ones(4, dtype=torch.float64)))
    uv, valid = project(pts.view(1, 3, 1, 4), K)
    torch.testing.assert_close(uv[0, 0, 0], us)
    assert valid[0, 0, 0].tolist() == [True, True, False, False]


def test_project_parity_with_kornia_in_front() -> None:
    K = make_K(3, 6, 8)
    pts = backproject(make_depth(3, 6, 8), K) + 0.3
    uv, _ = project(pts, K)
    ref = kornia_project_points(pts.permute(0, 2, 3, 1), K[:, None, None])
    torch.testing.assert_close(uv.permute(0, 2, 3, 1), ref, rtol=1e-12, atol=1e-9)


# ---------------------------------------------------------------- transforms and poses
def test_transform_points_dense_equals_kornia_sparse() -> None:
    T = make_pose(2)
    pts = torch.randn(2, 3, 4, 5, dtype=torch.float64)
    dense = transform_points(T, pts)
    sparse = transform_points(T, pts.flatten(2).transpose(1, 2))
    torch.testing.assert_close(dense.flatten(2).transpose(1, 2), sparse)


def _monodepth2_transformation_from_parameters(axisangle, translation, invert):
    """The Monodepth2 formulation, written out: R from Rodrigues, M = R @ T(t) or T(-t)^-1 ..."""
    R = torch.eye(4, dtype=axisangle.dtype).repeat(axisangle.shape[0], 1, 1)
    R[:, :3, :3] = axis_angle_to_rotation_matrix(axisangle)
    t = translation.clone()
    if invert:
        R = R.transpose(1, 2)
        t = -t
    T = torch.eye(4, dtype=axisangle.dtype).repeat(axisangle.shape[0], 1, 1)
    T[:, :3, 3] = t
    return R @ T if invert else T @ R


@pytest.mark.parametrize("invert", [False, True])
def test_pose_from_axis_angle_parity_monodepth2(invert: bool) -> None:
    aa = 0.3 * torch.randn(4, 3, dtype=torch.float64)
    t = torch.randn(4, 3, dtype=torch.float64)
    ours = pose_from_axis_angle(aa, t, invert=invert)
    torch.testing.assert_close(ours, _monodepth2_transformation_from_parameters(aa, t, invert))


@given(
    axis=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(
        lambda a: sum(x * x for x in a) > 1e-6
    ),
    angle=st.floats(0.0, math.pi),
    t=st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(-50, 50)),
)
def test_pose_times_inverse_is_identity(axis, angle, t) -> None:
    a = torch.tensor([axis], dtype=torch.float64)
    aa = a / a.norm() * angle
    tt = torch.tensor([t], dtype=torch.float64)
    a_T_b = pose_from_axis_angle(aa, tt)
    b_T_a = pose_from_axis_angle(aa, tt, invert=True)
    eye = torch.eye(4, dtype=torch.float64)[None]
    torch.testing.assert_close(a_T_b @ b_T_a, eye, rtol=0, atol=1e-9)
    torch.testing.assert_close(b_T_a @ a_T_b, eye, rtol=0, atol=1e-9)
    torch.testing.assert_close(invert_pose(a_T_b), b_T_a, rtol=0, atol=1e-9)


def test_pose_gradients_finite_at_identity_and_180_degrees() -> None:
    aa = torch.tensor(
        [[0.0, 0.0, 0.0], [math.pi, 0.0, 0.0], [0.0, 0.0, -math.pi]], dtype=torch.float64
    )
    aa.requires_grad_(True)
    t = torch.zeros(3, 3, dtype=torch.float64, requires_grad=True)
    T = pose_from_axis_angle(aa, t, invert=True)
    assert bool(torch.isfinite(T).all())
    T.sum().backward()
    assert aa.grad is not None and bool(torch.isfinite(aa.grad).all())


def test_pose_gradcheck() -> None:
    aa = (0.2 * torch.randn(2, 3, dtype=torch.float64)).requires_grad_(True)
    t = torch.randn(2, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: pose_from_axis_angle(a, b, invert=True), (aa, t))


# ---------------------------------------------------------------- intrinsics
def test_scale_intrinsics_exact_pixel_centre_rule() -> None:
    """A 3D point seen at full res at u lands at (u + 0.5) s - 0.5 in the scaled image."""
    K = make_K(2, 96, 320)
    pts = backproject(make_depth(2, 4, 4), K[:, :, :]) + torch.tensor(
        [0.4, -0.2, 1.0], dtype=torch.float64
    ).view(1, 3, 1, 1)
    uv, _ = project(pts, K)
    for s in (0.5, 0.25, 1 / 32, 1 / 3, 2.0):
        uv_s, _ = project(pts, scale_intrinsics(K, s))
        torch.testing.assert_close(uv_s, (uv + 0.5) * s - 0.5)
    uv_xy, _ = project(pts, scale_intrinsics(K, 0.5, 0.25))
    torch.testing.assert_close(uv_xy[:, 0], (uv[:, 0] + 0.5) * 0.5 - 0.5)
    torch.testing.assert_close(uv_xy[:, 1], (uv[:, 1] + 0.5) * 0.25 - 0.5)


def test_scale_intrinsics_does_not_mutate_and_rejects_bad_scale() -> None:
    K = make_K(1, 8, 8)
    K0 = K.clone()
    scale_intrinsics(K, 0.5)
    torch.testing.assert_close(K, K0)
    with pytest.raises(ValueError, match="scale_x and scale_y must be positive"):
        scale_intrinsics(K, 0.0)


@pytest.mark.parametrize("shape", [(3, 3), (4, 4), (2, 3, 3), (2, 4, 4)])
def test_intrinsics_from_normalized(shape) -> None:
    K_norm = torch.eye(shape[-1], dtype=torch.float64)
    K_norm[0, 0], K_norm[0, 2], K_norm[1, 1], K_norm[1, 2] = 0.58, 0.5, 1.92, 0.5
    if len(shape) == 3:
        K_norm = K_norm.expand(shape).clone()
    K = intrinsics_from_normalized(K_norm, 192, 640)
    assert K.shape == ((shape[0] if len(shape) == 3 else 1), 3, 3)
    torch.testing.assert_close(K[0], _K(0.58 * 640, 1.92 * 192, 319.5, 95.5)[0])
    K_scale = intrinsics_from_normalized(K_norm, 192, 640, convention="scale")
    assert K_scale[0, 0, 2].item() == pytest.approx(320.0)
    # exact convention commutes with scale_intrinsics: normalised K is resolution-free
    torch.testing.assert_close(
        scale_intrinsics(K, 0.5), intrinsics_from_normalized(K_norm, 96, 320)
    )


def test_intrinsics_from_normalized_errors() -> None:
    with pytest.raises(ValueError, match="K_norm must have shape"):
        intrinsics_from_normalized(torch.eye(2), 10, 10)
    with pytest.raises(ValueError, match="convention"):
        intrinsics_from_normalized(torch.eye(3), 10, 10, convention="half")
    with pytest.raises(ValueError, match="invertible"):
        intrinsics_from_normalized(torch.zeros(3, 3), 10, 10)


# ---------------------------------------------------------------- errors at the door
def test_errors_name_the_argument() -> None:
    K = make_K(2, 4, 5)
    depth = make_depth(2, 4, 5)
    with pytest.raises(ValueError, match=r"depth must have shape \(B, 1, H, W\), got \(2, 4, 5\)"):
        backproject(depth[:, 0], K)
    with pytest.raises(ValueError, match=r"K must have shape \(B, 3, 3\), got \(2, 4, 4\)"):
        backproject(depth, torch.eye(4, dtype=torch.float64).expand(2, 4, 4))
    with pytest.raises(ValueError, match="K must have batch size 2"):
        backproject(depth, K[:1])
    K_bad = K.clone()
    K_bad[1] = 0.0
    with pytest.raises(ValueError, match="K must be invertible"):
        backproject(depth, K_bad)
    d = depth.clone()
    d[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="depth must be finite"):
        backproject(d, K)
    with pytest.raises(ValueError, match="points must have shape"):
        project(torch.zeros(2, 2, 4, 5), K)
    with pytest.raises(ValueError, match="floating-point"):
        backproject(depth.long(), K)
    with pytest.raises(TypeError, match="depth must be a torch.Tensor"):
        backproject(depth.numpy(), K)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"axis_angle must have shape \(B, 3\)"):
        pose_from_axis_angle(torch.zeros(2, 4), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="batch sizes differ"):
        pose_from_axis_angle(torch.zeros(2, 3), torch.zeros(3, 3))
    with pytest.raises(ValueError, match="points_b must have shape"):
        transform_points(make_pose(2), torch.zeros(2, 4, 3, 3, dtype=torch.float64))


@pytest.mark.parametrize("closed_form", [False, True])
def test_closed_form_inverse_matches_linalg(closed_form, monkeypatch) -> None:
    """Both branches of ``_inverse_3x3``: eager (LAPACK) and, as while compiling or exporting,
    the closed-form adjugate."""
    from dyna_geom.geometry import _inverse_3x3

    if closed_form:
        monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
    M = torch.randn(6, 3, 3, dtype=torch.float64) + 3 * torch.eye(3, dtype=torch.float64)
    torch.testing.assert_close(_inverse_3x3(M), torch.linalg.inv(M), rtol=1e-10, atol=1e-12)
    K = make_K(4, 96, 320)
    torch.testing.assert_close(
        _inverse_3x3(K) @ K, torch.eye(3, dtype=torch.float64).expand(4, 3, 3)
    )


# ---------------------------------------------------------------- cached pixel grids (fast path)
def test_cached_pixel_grids_equal_fresh_grids(dtype) -> None:
    """The cached ``[u v 1]`` grid, the cached axes and ``N`` equal ones built from scratch."""
    from dyna_geom.geometry import (
        _homogeneous_pixels,
        _pixel_axes,
        _uv_to_grid_matrix,
    )

    H, W, cpu = 5, 7, torch.device("cpu")
    uv = pixel_grid(H, W, dtype=dtype).flatten(2).transpose(1, 2)
    fresh = torch.cat((uv, torch.ones_like(uv[..., :1])), -1)
    cached = _homogeneous_pixels(H, W, cpu, dtype)
    assert cached.dtype == dtype and torch.equal(cached, fresh)
    assert _homogeneous_pixels(H, W, cpu, dtype) is cached  # built once
    u, v = _pixel_axes(H, W, cpu, dtype)
    assert torch.equal(u.flatten(), torch.arange(W, dtype=dtype))
    assert torch.equal(v.flatten(), torch.arange(H, dtype=dtype))
    other = torch.float64 if dtype == torch.float32 else torch.float32
    assert _homogeneous_pixels(H, W, cpu, other).dtype == other  # one entry per dtype
    N = _uv_to_grid_matrix(H, W, cpu, dtype)
    uv_img = pixel_grid(H, W, dtype=dtype) + 0.3
    grid = torch.einsum("ij,bjhw->bihw", N, torch.cat((uv_img, torch.ones_like(uv_img[:, :1])), 1))
    torch.testing.assert_close(grid[:, :2].permute(0, 2, 3, 1), uv_to_grid(uv_img, H, W))


def test_pixel_rays_equal_matrix_times_homogeneous_pixels() -> None:
    """The separable rays ``M[:, 0] u + (M[:, 1] v + M[:, 2])`` equal ``M @ [u v 1]``."""
    from dyna_geom.geometry import _homogeneous_pixels, _pixel_rays

    B, H, W = 3, 4, 6
    M = torch.randn(B, 3, 3, dtype=torch.float64)
    ref = torch.matmul(M, _homogeneous_pixels(H, W, M.device, M.dtype).transpose(1, 2))
    torch.testing.assert_close(_pixel_rays(M, H, W), ref.view(B, 3, H, W), rtol=0, atol=1e-12)


def test_grid_cached_under_inference_mode_works_with_autograd_later() -> None:
    """A grid first built inside ``torch.inference_mode`` is a normal tensor: training after
    evaluation can still save it for backward."""
    H, W = 11, 13  # a size no other test uses, so the first build happens here
    K, depth = make_K(1, H, W), make_depth(1, H, W)
    with torch.inference_mode():
        backproject(depth, K)
    d = depth.clone().requires_grad_(True)
    Kg = K.clone().requires_grad_(True)
    backproject(d, Kg).sum().backward()
    assert d.grad is not None and Kg.grad is not None


def test_backproject_value_checks_follow_the_switch() -> None:
    import dyna_geom

    K, depth = make_K(1, 3, 4), make_depth(1, 3, 4)
    bad = depth.clone()
    bad[0, 0, 1, 1] = float("nan")
    with pytest.raises(ValueError, match="depth must be finite, got 1 non-finite"):
        backproject(bad, K)
    with pytest.raises(ValueError, match="K must be invertible"):
        backproject(depth, torch.zeros_like(K))
    with dyna_geom.set_checks(False):
        assert torch.isnan(backproject(bad, K)).any()
        with pytest.raises(ValueError, match=r"K must have shape \(B, 3, 3\)"):
            backproject(depth, K[:, :2])  # shapes are always checked


def test_backproject_under_bf16_autocast_is_finite() -> None:
    """K in bfloat16 (as scale_intrinsics returns it under autocast) still inverts."""
    from dyna_geom.geometry import _inverse_3x3

    K = torch.tensor([[[100.0, 0.0, 50.0], [0.0, 100.0, 30.0], [0.0, 0.0, 1.0]]])
    inv = _inverse_3x3(K.bfloat16())
    assert inv.dtype == torch.bfloat16
    torch.testing.assert_close(inv.float(), torch.linalg.inv(K), rtol=1e-2, atol=1e-4)


# ---------------------------------------------------------------- the solver's SO(3) exponential
@given(
    st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3),
    st.sampled_from([0.0, 1e-9, 1e-5, 9.9e-4, 1.01e-3, 0.05, 1.0, 3.0, math.pi, 5.0]),
)
def test_so3_exp_matches_kornia(direction: list[float], angle: float) -> None:
    """The solver's Rodrigues equals Kornia's ``axis_angle_to_rotation_matrix`` (float64, to
    1e-12) on both sides of the Taylor threshold, at 0, at pi and beyond."""
    from dyna_geom.geometry import _so3_exp

    d = torch.tensor([direction], dtype=torch.float64)
    phi = d / d.norm().clamp(min=1e-12) * angle if d.norm() > 1e-6 else torch.zeros_like(d)
    R = _so3_exp(phi)
    torch.testing.assert_close(R, axis_angle_to_rotation_matrix(phi), rtol=0, atol=1e-12)
    torch.testing.assert_close(R @ R.transpose(1, 2), torch.eye(3, dtype=torch.float64)[None])


@pytest.mark.parametrize("scale", [0.0, 1e-4, 0.3, 2.5])
def test_so3_exp_gradients(scale: float) -> None:
    """gradcheck in float64 (at zero through the Taylor branch), and the same gradient as
    Kornia's function to 1e-10."""
    from dyna_geom.geometry import _so3_exp

    torch.manual_seed(0)
    phi = (torch.randn(3, 3, dtype=torch.float64) * scale).requires_grad_()
    assert torch.autograd.gradcheck(_so3_exp, (phi,))
    w = torch.randn(3, 3, 3, dtype=torch.float64)
    (g_ours,) = torch.autograd.grad((_so3_exp(phi) * w).sum(), phi)
    (g_kornia,) = torch.autograd.grad((axis_angle_to_rotation_matrix(phi) * w).sum(), phi)
    torch.testing.assert_close(g_ours, g_kornia, rtol=0, atol=1e-10)


def test_pose_from_axis_angle_is_float32_under_autocast() -> None:
    """A pose head's bfloat16 output under autocast gives a float32 pose, equal to the float32
    computation on the same (rounded) values; float64 stays float64."""
    torch.manual_seed(0)
    r, t = (torch.randn(4, 3) * 0.01).bfloat16(), torch.randn(4, 3).bfloat16()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        T = pose_from_axis_angle(r, t, invert=True)
    assert T.dtype == torch.float32
    torch.testing.assert_close(T, pose_from_axis_angle(r.float(), t.float(), invert=True))
    r64 = r.double()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert pose_from_axis_angle(r64, t.double()).dtype == torch.float64
