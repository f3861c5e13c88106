"""Tests of dyna_geom.warping: pixel-exact pins, Kornia parity, properties, no-NaN, gradients."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from helpers import make_depth, make_image, make_K, make_pose
from hypothesis import given
from hypothesis import strategies as st
from kornia.geometry.depth import warp_frame_depth

from dyna_geom.geometry import (
    backproject,
    pixel_grid,
    pose_from_axis_angle,
    project,
    sample_at_uv,
    scale_intrinsics,
    transform_points,
)
from dyna_geom.warping import reproject, warp


def _K(fx: float, fy: float, cx: float, cy: float, dtype=torch.float64) -> torch.Tensor:
    return torch.tensor([[[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]], dtype=dtype)


def _translation(tx: float, ty: float = 0.0, tz: float = 0.0, dtype=torch.float64) -> torch.Tensor:
    T = torch.eye(4, dtype=dtype)[None].clone()
    T[0, :3, 3] = torch.tensor([tx, ty, tz], dtype=dtype)
    return T


# ---------------------------------------------------------------- convention pins, by hand
def test_unit_camera_plus_one_translation_moves_one_pixel() -> None:
    """fx = fy = 1, depth 1, t_x = +1: target pixel u reads source pixel u + 1, exactly."""
    H, W = 3, 5
    img = torch.arange(H * W, dtype=torch.float64).view(1, 1, H, W)
    out, valid = warp(
        img, torch.ones(1, 1, H, W, dtype=torch.float64), _translation(1.0), _K(1.0, 1.0, 2.0, 1.0)
    )
    torch.testing.assert_close(out[..., :-1], img[..., 1:], rtol=0, atol=1e-12)
    assert valid[0, 0].tolist() == [[True] * 4 + [False]] * H


def test_asymmetric_K_non_square_image() -> None:
    """fx = 2, fy = 3, depth 2, t = (1, 2/3, 0): +1 pixel right and +1 pixel down, H != W."""
    H, W = 4, 7
    img = torch.rand(1, 2, H, W, dtype=torch.float64)
    K = _K(2.0, 3.0, 3.2, 1.7)
    out, valid = warp(
        img, torch.full((1, 1, H, W), 2.0, dtype=torch.float64), _translation(1.0, 2.0 / 3.0), K
    )
    torch.testing.assert_close(out[..., :-1, :-1], img[..., 1:, 1:], rtol=0, atol=1e-12)
    assert (
        bool(valid[..., :-1, :-1].all())
        and not bool(valid[..., -1, :].any())
        and not bool(valid[..., :, -1].any())
    )
    uv, _ = reproject(
        torch.full((1, 1, H, W), 2.0, dtype=torch.float64), _translation(1.0, 2.0 / 3.0), K
    )
    torch.testing.assert_close(uv, pixel_grid(H, W, dtype=torch.float64) + 1.0, rtol=0, atol=1e-12)


def test_forward_translation_by_hand() -> None:
    """Moving the camera 1 m towards a plane at 2 m doubles distances from the principal point."""
    K = _K(10.0, 10.0, 2.0, 2.0)
    uv, valid = reproject(
        torch.full((1, 1, 5, 5), 2.0, dtype=torch.float64), _translation(0.0, 0.0, -1.0), K
    )
    expected = (pixel_grid(5, 5, dtype=torch.float64) - 2.0) * 2.0 + 2.0
    torch.testing.assert_close(uv, expected, rtol=0, atol=1e-12)
    assert valid[0, 0].sum().item() == 9  # the centre 3x3 lands inside [-0.5, 4.5]


# ---------------------------------------------------------------- parity with references
def _classic_warp(image_src, depth_tgt, src_T_tgt, K):
    """The classic Monodepth2-style formulation: backproject -> transform -> project (z + eps)
    -> normalise with align_corners=True -> grid_sample(padding border)."""
    B, _, H, W = depth_tgt.shape
    pts = backproject(depth_tgt, K)
    pts_s = transform_points(src_T_tgt, pts).flatten(2)
    cam = torch.matmul(K, pts_s)
    pix = cam[:, :2] / (cam[:, 2:3] + 1e-7)
    pix = pix.view(B, 2, H, W).permute(0, 2, 3, 1)
    grid = torch.stack((pix[..., 0] / (W - 1), pix[..., 1] / (H - 1)), -1) * 2 - 1
    return F.grid_sample(image_src, grid, padding_mode="border", align_corners=True)


def test_parity_with_kornia_warp_frame_depth(dtype) -> None:
    """Same pixel positions: agreement to float rounding (1e-5 f32, 1e-10 f64) on valid pixels.
    Kornia pads with zeros and divides z + eps behind the camera, so invalid pixels differ."""
    B, H, W = 3, 24, 40
    K, T = make_K(B, H, W, dtype), make_pose(B, dtype)
    depth, img = make_depth(B, H, W, dtype), make_image(B, 3, H, W, dtype)
    ours, valid = warp(img, depth, T, K, padding_mode="zeros")
    ref = warp_frame_depth(img, depth, T, K)
    tol = 1e-5 if dtype == torch.float32 else 1e-10
    m = valid.expand_as(ours)
    assert m.float().mean() > 0.7
    torch.testing.assert_close(ours[m], ref[m], rtol=0, atol=tol)


def test_parity_with_classic_formulation(dtype) -> None:
    B, H, W = 2, 16, 20
    K, T = make_K(B, H, W, dtype), make_pose(B, dtype, seed=3)
    depth, img = make_depth(B, H, W, dtype, seed=3), make_image(B, 3, H, W, dtype, seed=3)
    ours, valid = warp(img, depth, T, K)
    ref = _classic_warp(img, depth, T, K)
    # the classic form divides by z + 1e-7: a relative shift of ~1e-8 at z ~ 10 m, hence 1e-6
    tol = 1e-5 if dtype == torch.float32 else 1e-6
    m = valid.expand_as(ours)
    torch.testing.assert_close(ours[m], ref[m], rtol=0, atol=tol)


def test_reproject_equals_backproject_transform_project() -> None:
    B, H, W = 2, 6, 9
    K, T, depth = make_K(B, H, W), make_pose(B, seed=5), make_depth(B, H, W, seed=5)
    motion = 0.2 * torch.randn(B, 3, H, W, dtype=torch.float64)
    uv, valid = reproject(depth, T, K, motion)
    uv_ref, valid_ref = project(transform_points(T, backproject(depth, K)) + motion, K)
    torch.testing.assert_close(uv, uv_ref, rtol=0, atol=1e-9)
    assert torch.equal(valid, valid_ref)


# ---------------------------------------------------------------- properties (hypothesis)
@given(
    H=st.integers(2, 12), W=st.integers(2, 12), seed=st.integers(0, 2**16), lo=st.floats(1e-3, 10.0)
)
def test_identity_pose_warps_onto_itself(H, W, seed, lo) -> None:
    K = make_K(2, H, W, seed=seed)
    depth = make_depth(2, H, W, seed=seed, lo=lo, hi=lo * 20)
    img = torch.rand(2, 3, H, W, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
    out, valid = warp(
        img,
        depth,
        torch.eye(4, dtype=torch.float64).expand(2, 4, 4),
        K,
        motion=torch.zeros(2, 3, H, W, dtype=torch.float64),
    )
    torch.testing.assert_close(out, img, rtol=0, atol=1e-9)
    assert bool(valid.all())


@given(
    m=st.tuples(st.floats(-2, 2), st.floats(-2, 2), st.floats(-2, 2)),
    seed=st.integers(0, 2**16),
)
def test_constant_motion_equals_translation(m, seed) -> None:
    B, H, W = 2, 5, 7
    K, T, depth = (
        make_K(B, H, W, seed=seed),
        make_pose(B, seed=seed),
        make_depth(B, H, W, seed=seed),
    )
    mv = torch.tensor(m, dtype=torch.float64)
    uv_m, valid_m = reproject(depth, T, K, motion=mv.view(1, 3, 1, 1).expand(B, 3, H, W))
    T2 = T.clone()
    T2[:, :3, 3] += mv
    uv_t, valid_t = reproject(depth, T2, K)
    torch.testing.assert_close(uv_m, uv_t, rtol=0, atol=1e-8)
    assert torch.equal(valid_m, valid_t)


@given(seed=st.integers(0, 2**16))
def test_pyramid_level_equals_subsampled_full_resolution(seed) -> None:
    """Stride 3: a level pixel centre u' sits at full-res pixel 3u' + 1 exactly, so the
    level reprojection is the full-res one subsampled at [1::3] and mapped by (u + 0.5)/3 - 0.5."""
    B, H, W = 2, 9, 12
    K, T, depth = (
        make_K(B, H, W, seed=seed),
        make_pose(B, seed=seed),
        make_depth(B, H, W, seed=seed),
    )
    uv, valid = reproject(depth, T, K)
    uv_l, _ = reproject(depth[..., 1::3, 1::3].contiguous(), T, scale_intrinsics(K, 1 / 3))
    torch.testing.assert_close(uv_l, (uv[..., 1::3, 1::3] + 0.5) / 3 - 0.5, rtol=0, atol=1e-9)


@given(
    seed=st.integers(0, 2**16), tx=st.floats(-1, 1), ty=st.floats(-1, 1), tz=st.floats(-0.5, 0.5)
)
def test_pyramid_level_half_equals_average_pooled(seed, tx, ty, tz) -> None:
    """Stride 2 with constant depth and pure translation (uv_src affine in uv): the level
    reprojection equals the 2x2 average of the full-resolution one, in level pixels."""
    B, H, W = 1, 8, 12
    K = make_K(B, H, W, seed=seed)
    d = 3.0 + seed % 7
    depth = torch.full((B, 1, H, W), d, dtype=torch.float64)
    T = _translation(tx, ty, tz)
    uv, _ = reproject(depth, T, K)
    uv_l, _ = reproject(depth[..., ::2, ::2].contiguous(), T, scale_intrinsics(K, 0.5))
    torch.testing.assert_close(uv_l, (F.avg_pool2d(uv, 2) + 0.5) / 2 - 0.5, rtol=0, atol=1e-9)


@pytest.mark.parametrize("B", [1, 2, 5])
def test_batched_equals_per_sample(B) -> None:
    H, W = 6, 10
    K, T, depth = make_K(B, H, W, seed=B), make_pose(B, seed=B), make_depth(B, H, W, seed=B)
    img, motion = make_image(B, 3, H, W, seed=B), 0.1 * torch.randn(B, 3, H, W, dtype=torch.float64)
    out, valid = warp(img, depth, T, K, motion)
    assert out.shape == (B, 3, H, W) and valid.shape == (B, 1, H, W) and valid.dtype == torch.bool
    for i in range(B):
        o, v = warp(img[i : i + 1], depth[i : i + 1], T[i : i + 1], K[i : i + 1], motion[i : i + 1])
        torch.testing.assert_close(out[i : i + 1], o, rtol=0, atol=1e-12)
        assert torch.equal(valid[i : i + 1], v)


def test_inputs_not_mutated() -> None:
    B, H, W = 2, 5, 6
    args = (
        make_image(B, 3, H, W),
        make_depth(B, H, W),
        make_pose(B),
        make_K(B, H, W),
        torch.randn(B, 3, H, W, dtype=torch.float64),
    )
    copies = [a.clone() for a in args]
    warp(*args)
    reproject(args[1], args[2], args[3], args[4])
    for a, c in zip(args, copies):
        assert torch.equal(a, c)


# ---------------------------------------------------------------- no NaN, ever
@pytest.mark.parametrize("depth_value", [1e-6, 1e-3, 1.0, 1e6])
@pytest.mark.parametrize("angle", [0.0, 0.3, math.pi])
@pytest.mark.parametrize("translation", [(0.0, 0.0, 0.0), (0.5, -0.2, 1.0), (0.0, 0.0, -5.0)])
def test_extreme_inputs_are_finite_with_finite_gradients(
    depth_value, angle, translation, dtype
) -> None:
    B, H, W = 1, 6, 8
    aa = torch.tensor([[0.0, angle, 0.0]], dtype=dtype, requires_grad=True)
    t = torch.tensor([translation], dtype=dtype, requires_grad=True)
    depth = torch.full((B, 1, H, W), depth_value, dtype=dtype, requires_grad=True)
    img = make_image(B, 3, H, W, dtype).requires_grad_(True)
    motion = torch.zeros(B, 3, H, W, dtype=dtype, requires_grad=True)
    out, valid = warp(img, depth, pose_from_axis_angle(aa, t), make_K(B, H, W, dtype), motion)
    assert bool(torch.isfinite(out).all())
    out.sum().backward()
    for x in (aa, t, depth, img, motion):
        assert x.grad is not None and bool(torch.isfinite(x.grad).all())
    if angle == math.pi and translation == (0.0, 0.0, 0.0):
        assert not bool(valid.any())  # everything is behind the camera


def test_points_behind_camera_invalid() -> None:
    B, H, W = 1, 4, 4
    uv, valid = reproject(
        torch.ones(B, 1, H, W, dtype=torch.float64), _translation(0.0, 0.0, -2.0), make_K(B, H, W)
    )
    assert not bool(valid.any()) and bool(torch.isfinite(uv).all())


def test_gradcheck_all_inputs_generic_pose() -> None:
    B, H, W = 1, 4, 5
    K = make_K(B, H, W)
    aa = torch.tensor([[0.013, -0.021, 0.008]], dtype=torch.float64, requires_grad=True)
    t = torch.tensor([[0.071, -0.033, 0.12]], dtype=torch.float64, requires_grad=True)
    depth = make_depth(B, H, W, lo=4.0, hi=9.0).requires_grad_(True)
    img = make_image(B, 2, H, W).requires_grad_(True)
    motion = (0.05 * torch.randn(B, 3, H, W, dtype=torch.float64)).requires_grad_(True)

    def f(img, depth, aa, t, motion):
        return warp(img, depth, pose_from_axis_angle(aa, t), K, motion)[0]

    assert torch.autograd.gradcheck(f, (img, depth, aa, t, motion))

    def g(depth, aa, t, motion):
        return reproject(depth, pose_from_axis_angle(aa, t), K, motion)[0]

    assert torch.autograd.gradcheck(g, (depth, aa, t, motion))


@pytest.mark.slow
def test_torch_compile_equals_eager() -> None:
    B, H, W = 2, 12, 16
    args = (
        make_image(B, 3, H, W, torch.float32),
        make_depth(B, H, W, torch.float32),
        make_pose(B, torch.float32),
        make_K(B, H, W, torch.float32),
        0.1 * torch.randn(B, 3, H, W),
    )
    compiled = torch.compile(warp)
    out_c, valid_c = compiled(*args)
    out_e, valid_e = warp(*args)
    torch.testing.assert_close(out_c, out_e, rtol=1e-5, atol=1e-5)
    assert torch.equal(valid_c, valid_e)


def test_device_and_dtype(device, dtype) -> None:
    B, H, W = 2, 6, 8
    args = [
        make_image(B, 3, H, W, dtype),
        make_depth(B, H, W, dtype),
        make_pose(B, dtype),
        make_K(B, H, W, dtype),
    ]
    out, valid = warp(*[a.to(device) for a in args])
    assert out.device.type == device.type and out.dtype == dtype
    ref, _ = warp(*args)
    torch.testing.assert_close(out.cpu(), ref, rtol=1e-4, atol=1e-4)


# ---------------------------------------------------------------- clear errors
def test_errors_name_argument_and_shape() -> None:
    B, H, W = 2, 4, 5
    img, depth, T, K = make_image(B, 3, H, W), make_depth(B, H, W), make_pose(B), make_K(B, H, W)
    with pytest.raises(
        ValueError, match=r"depth_tgt must have shape \(B, 1, H, W\), got \(2, 2, 4, 5\)"
    ):
        warp(img, depth.expand(B, 2, H, W), T, K)
    with pytest.raises(ValueError, match="batch sizes differ: image_src has 1"):
        warp(img[:1], depth, T, K)
    with pytest.raises(ValueError, match="src_T_tgt must have batch size 2"):
        warp(img, depth, T[:1], K)
    with pytest.raises(ValueError, match=r"src_T_tgt must have shape \(B, 4, 4\), got \(2, 3, 4\)"):
        warp(img, depth, T[:, :3], K)
    with pytest.raises(
        ValueError, match="spatial sizes differ: image_src is \\(4, 5\\), depth_tgt is \\(4, 4\\)"
    ):
        warp(img, depth[..., :4], T, K)
    with pytest.raises(ValueError, match=r"K must have shape \(B, 3, 3\)"):
        warp(img, depth, T, K[:, :2])
    with pytest.raises(ValueError, match="K must be invertible"):
        warp(img, depth, T, torch.zeros_like(K))
    with pytest.raises(
        ValueError, match=r"motion must have shape \(B, 3, H, W\), got \(2, 2, 4, 5\)"
    ):
        warp(img, depth, T, K, motion=torch.zeros(B, 2, H, W, dtype=torch.float64))
    with pytest.raises(
        ValueError, match="spatial sizes differ: depth_tgt is \\(4, 5\\), motion is \\(4, 4\\)"
    ):
        warp(img, depth, T, K, motion=torch.zeros(B, 3, H, 4, dtype=torch.float64))
    bad = depth.clone()
    bad[1, 0, 2, 2] = float("inf")
    with pytest.raises(ValueError, match="depth_tgt must be finite"):
        warp(img, bad, T, K)
    with pytest.raises(ValueError, match="padding_mode"):
        warp(img, depth, T, K, padding_mode="reflection")
    _ = sample_at_uv  # re-exported helper is covered in test_geometry


# ---------------------------------------------------------------- the fast path vs the plain path
def _reference_warp(image_src, depth_tgt, src_T_tgt, K, motion, padding_mode):
    """The plain path, public functions and autograd only: backproject -> transform -> add the
    motion -> project (pixels) -> sample_at_uv (uv_to_grid, clamp, grid_sample). Also returns
    ``z_s > eps``: behind the camera the two paths give different (meaningless) coordinates: the
    fast one folds the pixel -> grid step into the projection and divides by -eps there."""
    points_src = transform_points(src_T_tgt, backproject(depth_tgt, K))
    if motion is not None:
        points_src = points_src + motion
    uv, valid = project(points_src, K)
    front = points_src[:, 2:] > 1e-3
    return sample_at_uv(image_src, uv, padding_mode=padding_mode), valid, front


def _hard_inputs(B, H, W, dtype, seed=0):
    """Generic inputs where some target points land behind the source camera (z < eps) and
    some outside the source image, so every branch of the fused backward is exercised."""
    g = torch.Generator().manual_seed(seed)
    depth = torch.where(torch.rand(B, 1, H, W, generator=g) < 0.3, 1.3, 6.0).to(dtype)
    depth = depth + 0.2 * torch.rand(B, 1, H, W, generator=g, dtype=dtype)
    aa = 0.05 * torch.randn(B, 3, generator=g, dtype=dtype)
    t = torch.tensor([[0.4, -0.2, -2.0]], dtype=dtype).expand(B, 3)
    motion = 0.05 * torch.randn(B, 3, H, W, generator=g, dtype=dtype)
    return make_image(B, 3, H, W, dtype, seed=seed), depth, aa, t, motion, make_K(B, H, W, dtype)


@pytest.mark.parametrize("padding_mode", ["border", "zeros"])
@pytest.mark.parametrize("with_motion", [False, True])
def test_fast_warp_equals_plain_path_values_and_gradients(padding_mode, with_motion, dtype) -> None:
    """Provenance: the same maths through public functions and autograd (no fused projection,
    no folded normalisation, no hand-written backward). Tolerance: float rounding (1e-10 f64;
    2e-4 f32, where the grids are computed in a different order)."""
    B, H, W = 2, 9, 11
    img, depth, aa, t, motion, K = _hard_inputs(B, H, W, dtype)
    K = K.requires_grad_(True)
    leaves = [img.requires_grad_(True), depth.requires_grad_(True), aa.requires_grad_(True)]
    leaves += [t.clone().requires_grad_(True), K]
    if with_motion:
        leaves.append(motion.requires_grad_(True))
    m = motion if with_motion else None
    tol = 1e-10 if dtype == torch.float64 else 2e-4
    pose = pose_from_axis_angle(aa, leaves[3])
    out_r, valid_r, front = _reference_warp(img, depth, pose, K, m, padding_mode)
    out, valid = warp(img, depth, pose, K, m, padding_mode)
    assert 0.1 < front.float().mean() < 0.9 and bool((front & ~valid_r).any())  # all branches
    w = torch.rand(B, 3, H, W, dtype=dtype) * front  # a generic upstream gradient, in front
    grads = torch.autograd.grad((out * w).sum(), leaves, retain_graph=True)
    grads_r = torch.autograd.grad((out_r * w).sum(), leaves)
    if dtype == torch.float64:
        assert torch.equal(valid, valid_r)
    else:  # float32: at most a pixel that sits within rounding of the image edge
        assert (valid != valid_r).sum() <= 1
    f = front.expand_as(out)
    torch.testing.assert_close(out[f], out_r[f], rtol=0, atol=tol)
    for name, g, g_r in zip(("image", "depth", "axis_angle", "t", "K", "motion"), grads, grads_r):
        scale = max(1.0, float(g_r.abs().max()))
        torch.testing.assert_close(g, g_r, rtol=0, atol=tol * scale, msg=name)


def test_fast_warp_gradcheck_with_points_behind_the_camera() -> None:
    """gradcheck (float64) of every input, K included, where some points are behind the source
    camera and some outside the image (both padding modes)."""
    B, H, W = 1, 4, 5
    img, depth, aa, t, motion, K = _hard_inputs(B, H, W, torch.float64, seed=1)
    args = [x.clone().requires_grad_(True) for x in (img, depth, aa, t, motion, K)]
    for padding_mode in ("border", "zeros"):

        def f(img, depth, aa, t, motion, K, padding_mode=padding_mode):
            return warp(img, depth, pose_from_axis_angle(aa, t), K, motion, padding_mode)[0]

        assert torch.autograd.gradcheck(f, args)


def test_warp_valid_pins_the_front_and_image_edges_exactly() -> None:
    """``valid`` is ``z > eps`` exactly (z == eps is invalid) and the image extent
    ``[-0.5, W - 0.5]``: identity rotation, unit camera, so ``z_s`` is the depth itself and
    ``u_s = u + t_x``."""
    H, W = 1, 3
    K = _K(1.0, 1.0, 1.0, 0.0)
    img = torch.rand(1, 1, H, W, dtype=torch.float64)
    eps = torch.tensor(1e-3, dtype=torch.float64)
    above = torch.nextafter(eps, torch.tensor(1.0, dtype=torch.float64))
    for d, expect in ((eps, False), (above, True), (torch.tensor(-1.0), False)):
        depth = d.to(torch.float64).expand(1, 1, H, W)
        assert warp(img, depth, _translation(0.0), K)[1].flatten().tolist() == [expect] * W
    ones = torch.ones(1, 1, H, W, dtype=torch.float64)
    for tx, expect in ((0.5 - 1e-9, [True] * 3), (0.5 + 1e-9, [True, True, False])):
        assert warp(img, ones, _translation(tx), K)[1].flatten().tolist() == expect
    for tx, expect in ((-0.5 + 1e-9, [True] * 3), (-0.5 - 1e-9, [False, True, True])):
        assert warp(img, ones, _translation(tx), K)[1].flatten().tolist() == expect


def test_warp_under_no_grad_and_inference_mode() -> None:
    B, H, W = 2, 5, 6
    args = (make_image(B, 3, H, W), make_depth(B, H, W), make_pose(B), make_K(B, H, W))
    ref, valid_ref = warp(*args)
    with torch.no_grad():
        out, valid = warp(*args)
    with torch.inference_mode():
        out_i, valid_i = warp(*args)
    assert torch.equal(out, ref) and torch.equal(out_i, ref)
    assert torch.equal(valid, valid_ref) and torch.equal(valid_i, valid_ref)


# ---------------------------------------------------------------- value checks: the switch
class _HostSyncCounter:
    """Counts ``bool(tensor)`` / ``tensor.item()`` / ``int``/``float`` conversions: on an
    accelerator each is a host-device synchronisation."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.count = 0
        for name in ("__bool__", "item", "__int__", "__float__"):
            original = getattr(torch.Tensor, name)

            def counted(t, *a, _original=original, **k):
                self.count += 1
                return _original(t, *a, **k)

            monkeypatch.setattr(torch.Tensor, name, counted)


def test_checks_are_on_by_default_in_the_tests() -> None:
    import dyna_geom

    assert dyna_geom.checks_enabled()


def test_value_checks_off_nan_passes_without_error_or_host_sync(monkeypatch) -> None:
    import dyna_geom

    B, H, W = 2, 4, 5
    img, depth, T, K = make_image(B, 3, H, W), make_depth(B, H, W), make_pose(B), make_K(B, H, W)
    depth[1, 0, 2, 2] = float("nan")
    motion = torch.zeros(B, 3, H, W, dtype=torch.float64)
    motion[0, 1, 0, 0] = float("inf")
    T[0, 0, 3] = float("nan")
    sync = _HostSyncCounter(monkeypatch)
    with dyna_geom.set_checks(False):
        out, valid = warp(img, depth, T, K, motion)
        uv, valid_uv = reproject(depth, T, K, motion)
    assert sync.count == 0
    monkeypatch.undo()
    assert out.shape == (B, 3, H, W) and not bool(valid[1, 0, 2, 2]) and not bool(valid[0].any())
    assert not bool(valid_uv[1, 0, 2, 2])


def test_value_checks_on_one_host_sync_per_call(monkeypatch) -> None:
    B, H, W = 2, 4, 5
    args = (make_image(B, 3, H, W), make_depth(B, H, W), make_pose(B), make_K(B, H, W))
    motion = torch.zeros(B, 3, H, W, dtype=torch.float64)
    sync = _HostSyncCounter(monkeypatch)
    warp(*args, motion=motion)
    assert sync.count == 1  # depth, pose, motion and K behind one synchronisation
    reproject(*args[1:], motion=motion)
    assert sync.count == 2


def test_value_checks_on_clear_errors() -> None:
    B, H, W = 2, 4, 5
    img, depth, T, K = make_image(B, 3, H, W), make_depth(B, H, W), make_pose(B), make_K(B, H, W)
    bad = depth.clone()
    bad[0, 0, 1, 1] = float("nan")
    with pytest.raises(ValueError, match="depth_tgt must be finite, got 1 non-finite value"):
        warp(img, bad, T, K)
    T_bad = T.clone()
    T_bad[1, 2, 3] = float("inf")
    with pytest.raises(ValueError, match="src_T_tgt must be finite"):
        reproject(depth, T_bad, K)
    motion = torch.zeros(B, 3, H, W, dtype=torch.float64)
    motion[1, 0, 0, 0] = float("-inf")
    with pytest.raises(ValueError, match="motion must be finite"):
        warp(img, depth, T, K, motion)
    K_nan = K.clone()
    K_nan[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="K must be finite"):
        warp(img, depth, T, K_nan)
    K_sing = K.clone()
    K_sing[1, 1] = K_sing[1, 0]  # rank 2
    with pytest.raises(ValueError, match="K must be invertible"):
        warp(img, depth, T, K_sing)


def test_value_checks_an_overflowing_sum_is_not_an_error() -> None:
    """The fast test sums the depth; a sum that overflows float32 falls back to the exact check,
    which passes (every value is finite)."""
    B, H, W = 1, 4, 5
    depth = torch.full((B, 1, H, W), 3e38)
    out, valid = warp(
        make_image(B, 3, H, W, torch.float32),
        depth,
        make_pose(B, torch.float32),
        make_K(B, H, W, torch.float32),
    )
    assert bool(torch.isfinite(out).all())


def test_value_checks_off_structural_checks_stay_on() -> None:
    import dyna_geom

    B, H, W = 2, 4, 5
    img, depth, T, K = make_image(B, 3, H, W), make_depth(B, H, W), make_pose(B), make_K(B, H, W)
    with dyna_geom.set_checks(False):
        with pytest.raises(ValueError, match=r"depth_tgt must have shape \(B, 1, H, W\)"):
            warp(img, depth.expand(B, 2, H, W), T, K)
        with pytest.raises(ValueError, match="batch sizes differ"):
            warp(img[:1], depth, T, K)
        with pytest.raises(ValueError, match=r"K must have shape \(B, 3, 3\)"):
            reproject(depth, T, K[:, :2])
        with pytest.raises(ValueError, match="src_T_tgt must have batch size 2"):
            reproject(depth, T[:1], K)
        with pytest.raises(ValueError, match="floating-point"):
            warp(img, depth.long(), T, K)
        with pytest.raises(ValueError, match="spatial sizes differ"):
            warp(img, depth, T, K, motion=torch.zeros(B, 3, H, 4, dtype=torch.float64))
        # value errors are skipped: a singular K gives garbage, not an exception
        warp(img, depth, T, torch.zeros_like(K))


def test_set_checks_is_a_switch_and_a_context_manager() -> None:
    import dyna_geom

    assert dyna_geom.checks_enabled()
    with dyna_geom.set_checks(False):
        assert not dyna_geom.checks_enabled()
        with dyna_geom.set_checks(True):
            assert dyna_geom.checks_enabled()
        assert not dyna_geom.checks_enabled()
    assert dyna_geom.checks_enabled()
    dyna_geom.set_checks(False)  # a plain call switches (the conftest fixture restores)
    assert not dyna_geom.checks_enabled()
    dyna_geom.set_checks(True)
    assert dyna_geom.checks_enabled()


def test_checks_environment_variable(monkeypatch) -> None:
    import subprocess
    import sys

    from dyna_geom import _checks

    for raw, expect in (("0", False), ("off", False), ("False", False), ("1", True), ("", True)):
        monkeypatch.setenv("DYNA_GEOM_CHECKS", raw)
        assert _checks._checks_from_env() is expect
    monkeypatch.setenv("DYNA_GEOM_CHECKS", "maybe")
    with pytest.warns(UserWarning, match="DYNA_GEOM_CHECKS='maybe'"):
        assert _checks._checks_from_env() is True
    code = "import dyna_geom; print(dyna_geom.checks_enabled())"
    env = {**__import__("os").environ, "DYNA_GEOM_CHECKS": "0"}
    run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert run.returncode == 0 and run.stdout.strip() == "False", run.stderr


def test_projection_keeps_the_depth_dtype_under_autocast() -> None:
    """Under CPU autocast (bfloat16) the projection still runs in float32: the same grid, the
    same valid mask, finite float32 gradients (forward and a backward called under autocast)."""
    B, H, W = 2, 6, 8
    img, depth = make_image(B, 3, H, W, torch.float32), make_depth(B, H, W, torch.float32)
    T, K = make_pose(B, torch.float32), make_K(B, H, W, torch.float32)
    ref, valid_ref = warp(img, depth, T, K)
    uv_ref, _ = reproject(depth, T, K)
    d = depth.clone().requires_grad_(True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out, valid = warp(img, d, T, K)
        uv, _ = reproject(depth, T, K)
        out.float().sum().backward()
    assert torch.equal(valid, valid_ref) and uv.dtype == torch.float32
    torch.testing.assert_close(uv, uv_ref, rtol=0, atol=0)
    torch.testing.assert_close(out.float(), ref, rtol=0, atol=1e-2)  # the sampling may be bf16
    assert (
        d.grad is not None and d.grad.dtype == torch.float32 and bool(torch.isfinite(d.grad).all())
    )
