"""Tests of dyna_geom.losses: properties, parity with the reference formulations, gradients, errors.

Reference formulations are written out here, literally:
- ``RefSSIM``: monodepth2's ``layers.SSIM`` (ReflectionPad2d(1), five separate AvgPool2d(3, 1)
  moments, C1 = 0.01**2, C2 = 0.03**2);
- ``ref_photometric``: monodepth2's ``compute_reprojection_loss`` (two passes: SSIM and L1,
  ``0.85 * ssim.mean(1) + 0.15 * l1.mean(1)``);
- ``ref_get_smooth_loss``: monodepth2's ``get_smooth_loss`` applied to ``disp / (mean + 1e-7)``;
- ``ref_sqrt_sparsity``: depth_and_motion_learning's ``sqrt_sparsity`` in numpy.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given
from hypothesis import strategies as st
from torch import nn

from dyna_geom.losses import (
    DSSIM,
    EdgeAwareSmoothness,
    GroupSparsity,
    MinReprojection,
    MotionSmoothness,
    PhotometricError,
    automask,
    dssim,
    edge_aware_smoothness,
    group_sparsity,
    masked_mean,
    min_reprojection,
    motion_smoothness,
    normalize_motion,
    photometric_error,
    second_order_smoothness,
)


# ---------------------------------------------------------------- reference formulations
class RefSSIM(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.mu_x_pool = nn.AvgPool2d(3, 1)
        self.mu_y_pool = nn.AvgPool2d(3, 1)
        self.sig_x_pool = nn.AvgPool2d(3, 1)
        self.sig_y_pool = nn.AvgPool2d(3, 1)
        self.sig_xy_pool = nn.AvgPool2d(3, 1)
        self.refl = nn.ReflectionPad2d(1)
        self.C1 = 0.01**2
        self.C2 = 0.03**2

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        x = self.refl(x)
        y = self.refl(y)
        mu_x = self.mu_x_pool(x)
        mu_y = self.mu_y_pool(y)
        sigma_x = self.sig_x_pool(x**2) - mu_x**2
        sigma_y = self.sig_y_pool(y**2) - mu_y**2
        sigma_xy = self.sig_xy_pool(x * y) - mu_x * mu_y
        SSIM_n = (2 * mu_x * mu_y + self.C1) * (2 * sigma_xy + self.C2)
        SSIM_d = (mu_x**2 + mu_y**2 + self.C1) * (sigma_x + sigma_y + self.C2)
        return torch.clamp((1 - SSIM_n / SSIM_d) / 2, 0, 1)


def ref_photometric(pred: torch.Tensor, target: torch.Tensor, alpha: float = 0.85) -> torch.Tensor:
    abs_diff = torch.abs(target - pred)
    l1_loss = abs_diff.mean(1, True)
    ssim_loss = RefSSIM()(pred, target).mean(1, True)
    return alpha * ssim_loss + (1 - alpha) * l1_loss


def ref_get_smooth_loss(disp: torch.Tensor, img: torch.Tensor) -> torch.Tensor:
    grad_disp_x = torch.abs(disp[:, :, :, :-1] - disp[:, :, :, 1:])
    grad_disp_y = torch.abs(disp[:, :, :-1, :] - disp[:, :, 1:, :])
    grad_img_x = torch.mean(torch.abs(img[:, :, :, :-1] - img[:, :, :, 1:]), 1, keepdim=True)
    grad_img_y = torch.mean(torch.abs(img[:, :, :-1, :] - img[:, :, 1:, :]), 1, keepdim=True)
    grad_disp_x = grad_disp_x * torch.exp(-grad_img_x)
    grad_disp_y = grad_disp_y * torch.exp(-grad_img_y)
    return grad_disp_x.mean() + grad_disp_y.mean()


def md2_norm(disp: torch.Tensor) -> torch.Tensor:
    mean_disp = disp.mean(2, True).mean(3, True)
    return disp / (mean_disp + 1e-7)


def ref_sqrt_sparsity(motion_bchw: np.ndarray) -> float:
    t = np.transpose(motion_bchw, (0, 2, 3, 1))  # their [B, H, W, C]
    tensor_abs = np.abs(t)
    mean = np.mean(tensor_abs, axis=(1, 2), keepdims=True)
    return float(np.mean(2 * mean * np.sqrt(tensor_abs / (mean + 1e-24) + 1)))


def _images(B=2, C=3, H=12, W=17, dtype=torch.float32, seed=0, smooth=False):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(B, C, H, W, generator=g, dtype=dtype)
    y = torch.rand(B, C, H, W, generator=g, dtype=dtype)
    if smooth:  # natural-like: low-frequency content plus a little texture
        x = F.avg_pool2d(F.pad(x, (2, 2, 2, 2), mode="reflect"), 5, 1)
        y = (0.8 * x + 0.2 * y).clamp(0, 1)
    return x, y


image_shapes = st.tuples(
    st.integers(1, 2),
    st.integers(1, 3),
    st.integers(2, 9),
    st.integers(2, 9),
    st.integers(0, 10_000),
)


# ---------------------------------------------------------------- dssim
@given(image_shapes)
def test_dssim_properties(shape) -> None:
    B, C, H, W, seed = shape
    x, y = _images(B, C, H, W, torch.float64, seed)
    d_xy = dssim(x, y)
    assert d_xy.shape == x.shape
    assert float(d_xy.min()) >= 0.0 and float(d_xy.max()) <= 1.0
    torch.testing.assert_close(d_xy, dssim(y, x), rtol=0, atol=1e-12)  # symmetric
    assert float(dssim(x, x).abs().max()) < 1e-12  # dssim(x, x) = 0


def test_dssim_parity_monodepth2_float32() -> None:
    # provenance: monodepth2 layers.SSIM (5 separate AvgPool2d moments); tolerance 1e-5 float32
    # on textured images
    x, y = _images(2, 3, 24, 40, torch.float32, seed=1)
    torch.testing.assert_close(dssim(x, y), RefSSIM()(x, y), rtol=0, atol=1e-5)


def test_dssim_float32_accuracy_on_smooth_images() -> None:
    # On smooth images (variances ~C2) both float32 formulations lose accuracy to cancellation
    # in E[x^2] - mu^2: measured vs the float64 value, the reference deviates by up to ~5e-5 and
    # ours by up to ~2.5e-5. Pin ours to 4e-5 of the truth and the two to 1e-4 of each other.
    x, y = _images(2, 3, 24, 40, torch.float64, seed=1, smooth=True)
    truth = RefSSIM()(x, y)
    ours = dssim(x.float(), y.float())
    assert float((ours.double() - truth).abs().max()) < 4e-5
    torch.testing.assert_close(ours, RefSSIM()(x.float(), y.float()), rtol=0, atol=1e-4)


def test_dssim_parity_monodepth2_float64() -> None:
    x, y = _images(2, 3, 9, 13, torch.float64, seed=2)
    torch.testing.assert_close(dssim(x, y), RefSSIM()(x, y), rtol=0, atol=1e-12)


def test_dssim_differs_from_kornia_gaussian() -> None:
    # documents the docstring's note: Kornia's Gaussian-window ssim_loss is a different quantity
    kornia = pytest.importorskip("kornia")
    x, y = _images(4, 3, 48, 160, torch.float32, seed=3)
    diff = (dssim(x, y) - kornia.losses.ssim_loss(x, y, 3, reduction="none")).abs()
    assert 1e-2 < float(diff.max()) < 1e-1


def test_dssim_constant_images_no_nan() -> None:
    x = torch.full((1, 3, 5, 6), 0.7, dtype=torch.float64, requires_grad=True)
    y = torch.full((1, 3, 5, 6), 0.2, dtype=torch.float64, requires_grad=True)
    for a, b in ((x, y), (x, x), (torch.zeros_like(x, requires_grad=True), torch.zeros_like(y))):
        d = dssim(a, b)
        d.sum().backward()
        assert torch.isfinite(d).all() and torch.isfinite(a.grad).all()
    assert float(dssim(x, x).detach().abs().max()) < 1e-12


def test_dssim_gradcheck() -> None:
    x, y = _images(2, 2, 5, 6, torch.float64, seed=4)
    x.requires_grad_(True)
    y.requires_grad_(True)
    assert torch.autograd.gradcheck(dssim, (x, y))


def test_dssim_backward_matches_autograd_reference_float32() -> None:
    # the hand-written backward against autograd through the reference module
    x, y = _images(2, 3, 20, 30, torch.float32, seed=5)
    w = torch.rand(2, 3, 20, 30, generator=torch.Generator().manual_seed(0))
    xa, ya = x.clone().requires_grad_(True), y.clone().requires_grad_(True)
    xb, yb = x.clone().requires_grad_(True), y.clone().requires_grad_(True)
    (dssim(xa, ya) * w).sum().backward()
    (RefSSIM()(xb, yb) * w).sum().backward()
    torch.testing.assert_close(xa.grad, xb.grad, rtol=1e-3, atol=2e-4)
    torch.testing.assert_close(ya.grad, yb.grad, rtol=1e-3, atol=2e-4)


def test_dssim_grad_one_input_only() -> None:
    x, y = _images(1, 3, 6, 7, torch.float64, seed=6)
    x.requires_grad_(True)
    (gx,) = torch.autograd.grad(dssim(x, y).sum(), x)
    xr = x.detach().clone().requires_grad_(True)
    (gr,) = torch.autograd.grad(RefSSIM()(xr, y).sum(), xr)
    torch.testing.assert_close(gx, gr, rtol=1e-9, atol=1e-12)
    y2 = y.clone().requires_grad_(True)
    (gy,) = torch.autograd.grad(dssim(x.detach(), y2).sum(), y2)
    yr = y.clone().requires_grad_(True)
    (gyr,) = torch.autograd.grad(RefSSIM()(x.detach(), yr).sum(), yr)
    torch.testing.assert_close(gy, gyr, rtol=1e-9, atol=1e-12)


# ---------------------------------------------------------------- photometric error
@given(image_shapes, st.floats(0.0, 1.0))
def test_photometric_properties(shape, alpha: float) -> None:
    B, C, H, W, seed = shape
    x, y = _images(B, C, H, W, torch.float64, seed)
    pe = photometric_error(x, y, alpha)
    assert pe.shape == (B, 1, H, W)
    assert float(pe.min()) >= 0.0
    assert float(photometric_error(y, y, alpha).abs().max()) < 1e-12
    torch.testing.assert_close(pe, ref_photometric(x, y, alpha), rtol=0, atol=1e-12)


@pytest.mark.parametrize("alpha", [0.85, 0.0, 1.0])
def test_photometric_parity_two_pass_float32(alpha: float) -> None:
    # provenance: monodepth2 compute_reprojection_loss; tolerance 1e-5 float32
    x, y = _images(2, 3, 24, 40, torch.float32, seed=7)
    torch.testing.assert_close(
        photometric_error(x, y, alpha), ref_photometric(x, y, alpha), rtol=0, atol=1e-5
    )


@pytest.mark.parametrize("alpha", [0.85, 0.0, 1.0])
def test_photometric_gradcheck(alpha: float) -> None:
    x, y = _images(1, 3, 5, 6, torch.float64, seed=8)
    x.requires_grad_(True)
    y.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: photometric_error(a, b, alpha), (x, y))


def test_photometric_backward_matches_two_pass() -> None:
    x, y = _images(2, 3, 16, 20, torch.float64, seed=9)
    xa, xb = x.clone().requires_grad_(True), x.clone().requires_grad_(True)
    w = torch.rand(2, 1, 16, 20, dtype=torch.float64)
    (photometric_error(xa, y) * w).sum().backward()
    (ref_photometric(xb, y) * w).sum().backward()
    torch.testing.assert_close(xa.grad, xb.grad, rtol=1e-9, atol=1e-12)
    ya, yb = y.clone().requires_grad_(True), y.clone().requires_grad_(True)  # target only
    (photometric_error(x, ya) * w).sum().backward()
    (ref_photometric(x, yb) * w).sum().backward()
    torch.testing.assert_close(ya.grad, yb.grad, rtol=1e-9, atol=1e-12)
    with torch.no_grad():  # the no-grad path (nothing saved, in place) gives the same numbers
        torch.testing.assert_close(
            photometric_error(x, y), ref_photometric(x, y), rtol=0, atol=1e-12
        )


def test_photometric_batch_consistency_and_no_mutation() -> None:
    x, y = _images(3, 3, 8, 9, torch.float32, seed=10)
    x0, y0 = x.clone(), y.clone()
    full = photometric_error(x, y)
    per = torch.cat([photometric_error(x[i : i + 1], y[i : i + 1]) for i in range(3)])
    torch.testing.assert_close(full, per, rtol=0, atol=1e-6)
    assert torch.equal(x, x0) and torch.equal(y, y0)
    xt = x.transpose(2, 3).contiguous().transpose(2, 3)  # non-contiguous input
    torch.testing.assert_close(photometric_error(xt, y), full, rtol=0, atol=1e-6)


def test_photometric_modules_match_functions() -> None:
    x, y = _images(1, 3, 6, 7, torch.float32, seed=11)
    assert torch.equal(PhotometricError(0.5)(x, y), photometric_error(x, y, 0.5))
    assert torch.equal(DSSIM()(x, y), dssim(x, y))
    assert "alpha=0.5" in repr(PhotometricError(0.5)) and "box" in repr(DSSIM())


def test_photometric_errors() -> None:
    x = torch.rand(1, 3, 6, 7)
    with pytest.raises(ValueError, match="pred and target must have the same shape"):
        photometric_error(x, torch.rand(1, 3, 6, 8))
    with pytest.raises(ValueError, match="target must have shape"):
        photometric_error(x, torch.rand(3, 6, 7))
    with pytest.raises(ValueError, match="alpha"):
        photometric_error(x, x, alpha=1.5)
    with pytest.raises(ValueError, match="alpha"):
        PhotometricError(alpha=-0.1)
    with pytest.raises(ValueError, match="x must be at least 2x2"):
        dssim(torch.rand(1, 3, 1, 7), torch.rand(1, 3, 1, 7))
    with pytest.raises(ValueError, match="share dtype"):
        dssim(x, x.double())
    with pytest.raises(ValueError, match="floating-point"):
        dssim(x, (x * 255).to(torch.uint8))


# ---------------------------------------------------------------- min reprojection, auto-mask
errors_st = st.tuples(
    st.integers(1, 2),
    st.integers(1, 3),
    st.integers(1, 5),
    st.integers(1, 5),
    st.integers(0, 10_000),
)


@given(errors_st)
def test_min_reprojection_is_min_over_valid(shape) -> None:
    B, S, H, W, seed = shape
    g = torch.Generator().manual_seed(seed)
    reproj = torch.rand(B, S, H, W, generator=g, dtype=torch.float64)
    identity = torch.rand(B, S, H, W, generator=g, dtype=torch.float64)
    valid = torch.rand(B, S, H, W, generator=g) > 0.3
    loss, mask = min_reprojection(reproj, valid=valid)
    assert loss.shape == mask.shape == (B, 1, H, W) and mask.dtype == torch.bool
    assert torch.equal(mask, valid.any(1, keepdim=True))
    # <= every valid input, and equal to one of them
    assert bool(((loss <= reproj) | ~valid | ~mask).all())
    hit = ((loss == reproj) & valid).any(1, keepdim=True)
    assert bool((hit | ~mask).all())
    assert bool((loss[~mask] == 0).all())
    # auto-masking only ever removes pixels, and keeps exactly those where reprojection wins
    loss_a, mask_a = min_reprojection(reproj, identity, valid)
    assert bool((mask_a <= mask).all())
    expected = mask & (loss < identity.min(1, keepdim=True).values)
    assert torch.equal(mask_a, expected)
    assert torch.equal(automask(reproj, identity, valid), mask_a)
    assert bool((loss_a[mask_a] == loss[mask_a]).all()) and bool((loss_a[~mask_a] == 0).all())


def test_valid_mask_prevents_invalid_winner() -> None:
    # source 0 has a tiny error but its warp is invalid (e.g. out of the image): it must not win
    reproj = torch.tensor([0.01, 0.4, 0.3]).view(1, 3, 1, 1)
    valid = torch.tensor([False, True, True]).view(1, 3, 1, 1)
    loss, mask = min_reprojection(reproj, valid=valid)
    assert float(loss) == pytest.approx(0.3) and bool(mask)
    # invalid everywhere: the pixel leaves the loss, loss finite 0, and identity can't revive it
    none_valid = torch.zeros_like(valid)
    loss, mask = min_reprojection(reproj, torch.ones_like(reproj), none_valid)
    assert not bool(mask) and float(loss) == 0.0
    assert not bool(automask(reproj, torch.ones_like(reproj), none_valid))


def test_automask_static_camera_selects_identity_exactly() -> None:
    # Static camera: source 0 equals the target outside a moving object (region U is unchanged),
    # source 1 is fully changed. The warped reconstructions are imperfect everywhere. With the
    # L1 error (alpha=0) the identity error is exactly 0 on U, so U is masked out, exactly.
    g = torch.Generator().manual_seed(0)
    B, H, W = 2, 16, 24
    target = torch.rand(B, 3, H, W, generator=g)
    unchanged = torch.zeros(B, 1, H, W, dtype=torch.bool)
    unchanged[:, :, 3:12, 5:20] = True
    changed = (target + 0.5) % 1.0  # |difference| = 0.5 everywhere
    src0 = torch.where(unchanged, target, changed)
    src1 = changed
    noise = (0.01 + 0.09 * torch.rand(B, 2, 3, H, W, generator=g)) * torch.sign(
        torch.randn(B, 2, 3, H, W, generator=g)
    )
    warped = [target + noise[:, 0], target + noise[:, 1]]
    for alpha in (0.0, 0.85):
        reproj = torch.cat([photometric_error(w, target, alpha) for w in warped], 1)
        identity = torch.cat([photometric_error(s, target, alpha) for s in (src0, src1)], 1)
        mask = automask(reproj, identity)
        if alpha == 0.0:
            assert torch.equal(mask, ~unchanged)
        else:  # the SSIM window blurs the decision by one pixel around U's border
            interior = -F.max_pool2d(-unchanged.float(), 3, 1, 1) > 0.5
            exterior = F.max_pool2d(unchanged.float(), 3, 1, 1) < 0.5
            assert not bool(mask[interior].any()) and bool(mask[exterior].all())


def test_automask_ties_count_with_deterministic_margin() -> None:
    """Ties count (a warp equal to the identity must keep its gradient); an identity better by
    more than the 1e-5 margin masks the pixel; the rule is deterministic."""
    from dyna_geom.losses.reprojection import AUTOMASK_TIE_BREAK

    reproj = torch.full((1, 2, 2, 2), 0.25)
    loss, mask = min_reprojection(reproj, reproj.clone())
    assert bool(mask.all()) and torch.allclose(loss, torch.full_like(loss, 0.25))
    assert not bool(min_reprojection(reproj, reproj - 2 * AUTOMASK_TIE_BREAK)[1].any())
    assert bool(min_reprojection(reproj, reproj - 0.5 * AUTOMASK_TIE_BREAK)[1].all())
    assert torch.equal(min_reprojection(reproj, reproj)[1], min_reprojection(reproj, reproj)[1])


def test_min_reprojection_gradient_to_winner_only() -> None:
    reproj = (
        torch.tensor([0.5, 0.2, 0.1, 0.7], dtype=torch.float64)
        .view(1, 4, 1, 1)
        .requires_grad_(True)
    )
    valid = torch.tensor([True, True, False, True]).view(1, 4, 1, 1)
    loss, _ = min_reprojection(reproj, valid=valid)
    loss.sum().backward()
    assert reproj.grad.flatten().tolist() == [0.0, 1.0, 0.0, 0.0]


def test_min_reprojection_gradcheck() -> None:
    g = torch.Generator().manual_seed(1)
    reproj = torch.rand(2, 3, 4, 5, generator=g, dtype=torch.float64).requires_grad_(True)
    identity = torch.rand(2, 3, 4, 5, generator=g, dtype=torch.float64) * 0.5
    valid = torch.rand(2, 3, 4, 5, generator=g) > 0.2
    assert torch.autograd.gradcheck(lambda r: min_reprojection(r, identity, valid)[0], (reproj,))
    assert torch.autograd.gradcheck(
        lambda r: masked_mean(*min_reprojection(r, identity, valid)), (reproj,)
    )


def test_masked_mean_zero_size_mask() -> None:
    loss = torch.rand(2, 1, 3, 3, requires_grad=True)
    empty = torch.zeros(2, 1, 3, 3, dtype=torch.bool)
    m = masked_mean(loss, empty)
    m.backward()
    assert (
        float(m.detach()) == 0.0
        and torch.isfinite(loss.grad).all()
        and float(loss.grad.abs().max()) == 0.0
    )
    full = torch.ones(2, 1, 3, 3, dtype=torch.bool)
    torch.testing.assert_close(masked_mean(loss, full), loss.mean())
    torch.testing.assert_close(masked_mean(loss), loss.mean())
    loss0, mask0 = min_reprojection(
        torch.rand(1, 2, 0, 4), valid=torch.ones(1, 2, 0, 4, dtype=torch.bool)
    )
    assert loss0.shape == (1, 1, 0, 4) and float(masked_mean(loss0, mask0)) == 0.0


def test_min_reprojection_module_and_errors() -> None:
    r, i = torch.rand(1, 2, 3, 4), torch.rand(1, 2, 3, 4)
    for a, b in zip(MinReprojection()(r, i), min_reprojection(r, i)):
        assert torch.equal(a, b)
    for a, b in zip(MinReprojection(use_automask=False)(r, i), min_reprojection(r)):
        assert torch.equal(a, b)
    with pytest.raises(ValueError, match="reprojection must have shape"):
        min_reprojection(torch.rand(2, 3, 4))
    with pytest.raises(ValueError, match="identity must have the shape"):
        min_reprojection(r, torch.rand(1, 3, 3, 4))
    with pytest.raises(ValueError, match="valid must be a bool"):
        min_reprojection(r, valid=torch.ones(1, 2, 3, 4))
    with pytest.raises(ValueError, match="valid must have the shape"):
        min_reprojection(r, valid=torch.ones(1, 1, 3, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="identity"):
        automask(r, None)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="mask"):
        masked_mean(r, torch.ones(5, dtype=torch.bool))


# ---------------------------------------------------------------- smoothness
def test_edge_aware_smoothness_parity_monodepth2_and_kornia() -> None:
    g = torch.Generator().manual_seed(2)
    disp = 0.1 + torch.rand(2, 1, 12, 20, generator=g, dtype=torch.float64)
    img = torch.rand(2, 3, 12, 20, generator=g, dtype=torch.float64)
    ours = edge_aware_smoothness(disp, img)
    torch.testing.assert_close(ours, ref_get_smooth_loss(md2_norm(disp), img), rtol=1e-12, atol=0)
    kornia = pytest.importorskip("kornia")
    torch.testing.assert_close(
        ours, kornia.losses.inverse_depth_smoothness_loss(md2_norm(disp), img), rtol=1e-12, atol=0
    )
    torch.testing.assert_close(
        edge_aware_smoothness(disp, img, normalize=False),
        ref_get_smooth_loss(disp, img),
        rtol=1e-12,
        atol=0,
    )


def test_edge_aware_smoothness_squared_literal() -> None:
    g = torch.Generator().manual_seed(3)
    d = torch.rand(1, 1, 5, 7, generator=g, dtype=torch.float64) + 0.5
    img = torch.rand(1, 3, 5, 7, generator=g, dtype=torch.float64)
    dn = d / (d.mean() + 1e-7)
    wx = torch.exp(-(img[..., :-1] - img[..., 1:]).abs().mean(1, keepdim=True))
    wy = torch.exp(-(img[..., :-1, :] - img[..., 1:, :]).abs().mean(1, keepdim=True))
    expected = (((dn[..., :-1] - dn[..., 1:]) * wx) ** 2).mean() + (
        ((dn[..., :-1, :] - dn[..., 1:, :]) * wy) ** 2
    ).mean()
    torch.testing.assert_close(
        edge_aware_smoothness(d, img, squared=True), expected, rtol=1e-12, atol=0
    )


@given(st.floats(0.1, 100.0), st.integers(0, 1000))
def test_edge_aware_smoothness_scale_invariant_and_zero_for_constant(
    scale: float, seed: int
) -> None:
    g = torch.Generator().manual_seed(seed)
    d = torch.rand(2, 1, 6, 7, generator=g, dtype=torch.float64) + 0.1
    img = torch.rand(2, 3, 6, 7, generator=g, dtype=torch.float64)
    for squared in (False, True):
        a = edge_aware_smoothness(d, img, squared=squared)
        b = edge_aware_smoothness(scale * d, img, squared=squared)
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-12)  # 1e-7 eps breaks exactness
        assert float(a) >= 0
    assert float(edge_aware_smoothness(torch.full_like(d, scale), img)) == 0.0
    # a flat guide gives full weight (exp(0) = 1): the plain mean of |grad|
    flat = torch.full_like(img, 0.5)
    assert float(edge_aware_smoothness(d, flat, normalize=False)) == pytest.approx(
        float(
            (d[..., :-1] - d[..., 1:]).abs().mean() + (d[..., :-1, :] - d[..., 1:, :]).abs().mean()
        )
    )


def test_smoothness_gradcheck() -> None:
    g = torch.Generator().manual_seed(4)
    d = (torch.rand(1, 1, 4, 5, generator=g, dtype=torch.float64) + 0.5).requires_grad_(True)
    img = torch.rand(1, 3, 4, 5, generator=g, dtype=torch.float64).requires_grad_(True)
    for sq in (False, True):
        f1 = functools.partial(edge_aware_smoothness, guide=img, squared=sq)
        f2 = functools.partial(edge_aware_smoothness, squared=sq, detach_guide=False)
        assert torch.autograd.gradcheck(f1, (d,))
        assert torch.autograd.gradcheck(f2, (d, img))
    m = torch.randn(1, 3, 4, 5, generator=g, dtype=torch.float64).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a: motion_smoothness(a, d), (m,))
    assert torch.autograd.gradcheck(
        lambda a, b: motion_smoothness(a, b, detach_depth=False), (m, d)
    )
    assert torch.autograd.gradcheck(lambda a: motion_smoothness(a, d, squared=False), (m,))


def _second_order_loop(d: torch.Tensor, img: torch.Tensor) -> float:
    """The second-order term written out pixel by pixel (the reference of the vectorised one)."""
    dn = d / (d.mean(dim=(2, 3), keepdim=True) + 1e-7)
    B, C, H, W = d.shape
    w = lambda a, b: float(torch.exp(-(a - b).abs().mean()))  # noqa: E731
    sx, nx, sy, ny = 0.0, 0, 0.0, 0
    for b in range(B):
        for c in range(C):
            for i in range(H):
                for j in range(1, W - 1):
                    wl = w(img[b, :, i, j - 1], img[b, :, i, j])
                    wr = w(img[b, :, i, j], img[b, :, i, j + 1])
                    dxx = dn[b, c, i, j - 1] - 2 * dn[b, c, i, j] + dn[b, c, i, j + 1]
                    sx, nx = sx + float(dxx.abs()) * min(wl, wr), nx + 1
            for i in range(1, H - 1):
                for j in range(W):
                    wu = w(img[b, :, i - 1, j], img[b, :, i, j])
                    wd = w(img[b, :, i, j], img[b, :, i + 1, j])
                    dyy = dn[b, c, i - 1, j] - 2 * dn[b, c, i, j] + dn[b, c, i + 1, j]
                    sy, ny = sy + float(dyy.abs()) * min(wu, wd), ny + 1
    return sx / nx + sy / ny


def test_second_order_smoothness_matches_its_formula_pixel_by_pixel() -> None:
    g = torch.Generator().manual_seed(7)
    d = torch.rand(2, 2, 5, 6, generator=g, dtype=torch.float64) + 0.1
    img = torch.rand(2, 3, 5, 6, generator=g, dtype=torch.float64)
    assert float(second_order_smoothness(d, img)) == pytest.approx(
        _second_order_loop(d, img), rel=1e-12
    )


@given(
    st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(0.5, 5.0), st.floats(0.1, 100.0),
    st.integers(0, 1000),
)  # fmt: skip
def test_second_order_smoothness_is_zero_on_planes_and_scale_invariant(
    a: float, b: float, c: float, scale: float, seed: int
) -> None:
    """The disparity of any plane (affine in the pixel coordinates) costs nothing, whatever the
    image; first-order smoothness charges its slope. Scaling the field changes nothing."""
    g = torch.Generator().manual_seed(seed)
    y, x = torch.meshgrid(
        torch.arange(6.0, dtype=torch.float64),
        torch.arange(7.0, dtype=torch.float64),
        indexing="ij",
    )
    img = torch.rand(1, 3, 6, 7, generator=g, dtype=torch.float64)
    affine = (c + 2.0 + a * x / 7 + b * y / 6).to(torch.float64).view(1, 1, 6, 7)
    assert float(second_order_smoothness(affine, img)) < 1e-12
    if abs(a) + abs(b) > 0.1:
        assert float(edge_aware_smoothness(affine, img)) > 0
    d = torch.rand(2, 1, 6, 7, generator=g, dtype=torch.float64) + 0.1
    torch.testing.assert_close(
        second_order_smoothness(scale * d, img.expand(2, -1, -1, -1)),
        second_order_smoothness(d, img.expand(2, -1, -1, -1)),
        rtol=1e-5, atol=1e-12,
    )  # fmt: skip


def test_second_order_smoothness_is_relaxed_by_an_edge_and_checks_its_size() -> None:
    d = torch.ones(1, 1, 3, 5, dtype=torch.float64)
    d[..., 2] = 2.0  # a kink at column 2
    flat = torch.zeros(1, 3, 3, 5, dtype=torch.float64)
    edged = flat.clone()
    edged[..., 2:] = 1.0  # an image edge between columns 1 and 2
    assert float(second_order_smoothness(d, edged)) < float(second_order_smoothness(d, flat))
    with pytest.raises(ValueError, match="field must be at least 3x3"):
        second_order_smoothness(torch.ones(1, 1, 2, 5), torch.ones(1, 3, 2, 5))


def test_second_order_smoothness_gradcheck() -> None:
    g = torch.Generator().manual_seed(8)
    d = (torch.rand(1, 1, 4, 5, generator=g, dtype=torch.float64) + 0.5).requires_grad_(True)
    img = torch.rand(1, 3, 4, 5, generator=g, dtype=torch.float64).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a: second_order_smoothness(a, img), (d,))
    assert torch.autograd.gradcheck(
        lambda a, b: second_order_smoothness(a, b, detach_guide=False), (d, img)
    )


def test_motion_smoothness_literal_and_properties() -> None:
    g = torch.Generator().manual_seed(5)
    m = torch.randn(2, 3, 6, 8, generator=g, dtype=torch.float64)
    depth = 1.0 + 20 * torch.rand(2, 1, 6, 8, generator=g, dtype=torch.float64)
    dn = depth / (depth.mean((2, 3), keepdim=True) + 1e-7)
    wx = torch.exp(-(dn[..., :-1] - dn[..., 1:]).abs())
    wy = torch.exp(-(dn[..., :-1, :] - dn[..., 1:, :]).abs())
    expected = (((m[..., :-1] - m[..., 1:]) * wx) ** 2).mean() + (
        ((m[..., :-1, :] - m[..., 1:, :]) * wy) ** 2
    ).mean()
    torch.testing.assert_close(motion_smoothness(m, depth), expected, rtol=1e-12, atol=0)
    # invariant to the global depth scale; zero for zero and for constant motion (no NaN)
    torch.testing.assert_close(
        motion_smoothness(m, 7.0 * depth), motion_smoothness(m, depth), rtol=1e-6, atol=0
    )
    zero = torch.zeros_like(m, requires_grad=True)
    z = motion_smoothness(zero, depth)
    z.backward()
    assert float(z.detach()) == 0.0 and torch.isfinite(zero.grad).all()
    assert float(motion_smoothness(torch.ones_like(m) * 0.3, depth)) == 0.0
    # default: no gradient into the depth
    dg = depth.clone().requires_grad_(True)
    motion_smoothness(m.clone().requires_grad_(True), dg).backward()
    assert dg.grad is None


def test_smoothness_modules_and_errors() -> None:
    d, img, m = torch.rand(1, 1, 4, 5) + 0.1, torch.rand(1, 3, 4, 5), torch.randn(1, 3, 4, 5)
    assert torch.equal(
        EdgeAwareSmoothness(squared=True)(d, img), edge_aware_smoothness(d, img, squared=True)
    )
    assert torch.equal(MotionSmoothness()(m, d), motion_smoothness(m, d))
    assert "squared=True" in repr(EdgeAwareSmoothness(squared=True))
    with pytest.raises(ValueError, match="spatial sizes differ"):
        edge_aware_smoothness(d, torch.rand(1, 3, 4, 6))
    with pytest.raises(ValueError, match="batch sizes differ"):
        edge_aware_smoothness(d, torch.rand(2, 3, 4, 5))
    with pytest.raises(ValueError, match="field must have shape"):
        edge_aware_smoothness(d[0], img)
    with pytest.raises(ValueError, match="depth must have shape"):
        motion_smoothness(m, torch.rand(1, 2, 4, 5))
    with pytest.raises(ValueError, match="at least 2x2"):
        motion_smoothness(torch.rand(1, 3, 1, 5), torch.rand(1, 1, 1, 5))


# ---------------------------------------------------------------- group sparsity
@given(st.integers(0, 10_000), st.integers(1, 3), st.integers(2, 8), st.integers(2, 8))
def test_group_sparsity_properties(seed: int, C: int, H: int, W: int) -> None:
    g = torch.Generator().manual_seed(seed)
    m = torch.randn(2, C, H, W, generator=g, dtype=torch.float64)
    val = group_sparsity(m)
    assert float(val) >= 0.0
    assert float(group_sparsity(torch.zeros_like(m))) == 0.0 < float(val)  # minimal at zero
    assert float(val) == pytest.approx(ref_sqrt_sparsity(m.numpy()), rel=1e-12)
    # sparse beats dense at equal L1 mass: all mass on one pixel per channel vs spread evenly
    mass = m.abs().sum(dim=(2, 3), keepdim=True)
    dense = (mass / (H * W)).expand_as(m).clone()
    sparse = torch.zeros_like(m)
    sparse[..., 0, 0] = mass[..., 0, 0]
    assert float(group_sparsity(sparse)) < float(group_sparsity(dense))


def test_group_sparsity_zero_motion_no_nan() -> None:
    m = torch.zeros(2, 3, 4, 5, requires_grad=True)
    v = group_sparsity(m)
    v.backward()
    assert float(v.detach()) == 0.0 and torch.isfinite(m.grad).all()
    m2 = torch.zeros(1, 3, 4, 5, dtype=torch.float64)
    m2[:, 0] = torch.randn(4, 5, dtype=torch.float64)  # one live channel, two all-zero channels
    m2.requires_grad_(True)
    group_sparsity(m2).backward()
    assert torch.isfinite(m2.grad).all() and float(m2.grad[:, 1:].abs().max()) == 0.0
    mz = torch.zeros(1, 3, 4, 5, requires_grad=True)
    vz = group_sparsity(mz, normalize=True)
    vz.backward()
    assert float(vz.detach()) == 0.0 and torch.isfinite(mz.grad).all()


def test_group_sparsity_normalize_option() -> None:
    g = torch.Generator().manual_seed(6)
    m = torch.randn(2, 3, 5, 6, generator=g, dtype=torch.float64)
    total = m + torch.randn(2, 3, 1, 1, generator=g, dtype=torch.float64)
    # depth_and_motion_learning: res / sqrt(mean(total^2 over H, W, C) * 3 + 1e-12)
    norm = np.sqrt(np.mean(total.numpy() ** 2, axis=(1, 2, 3), keepdims=True) * 3.0 + 1e-12)
    torch.testing.assert_close(
        normalize_motion(m, total), m / torch.from_numpy(norm), rtol=1e-12, atol=0
    )
    assert float(group_sparsity(m, normalize=True, reference=total)) == pytest.approx(
        ref_sqrt_sparsity(m.numpy() / norm), rel=1e-12
    )
    # normalised by itself: invariant to the motion's scale
    torch.testing.assert_close(
        group_sparsity(5.0 * m, normalize=True), group_sparsity(m, normalize=True)
    )


def test_group_sparsity_gradcheck_module_errors() -> None:
    g = torch.Generator().manual_seed(7)
    m = torch.randn(2, 3, 3, 4, generator=g, dtype=torch.float64).requires_grad_(True)
    # a = stop_gradient(mean |T|) is held fixed by gradcheck's perturbations only through detach;
    # compare against the same formula with a as a constant
    a = m.detach().abs().mean((2, 3), keepdim=True)
    torch.testing.assert_close(
        torch.autograd.grad(group_sparsity(m), m)[0],
        torch.autograd.grad((2 * a * torch.sqrt(1 + m.abs() / (a + 1e-24))).mean(), m)[0],
    )
    total = torch.randn(2, 3, 1, 1, generator=g, dtype=torch.float64).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x, t: normalize_motion(x, t), (m, total))
    assert torch.equal(GroupSparsity()(m), group_sparsity(m))
    assert "normalize=True" in repr(GroupSparsity(normalize=True))
    with pytest.raises(ValueError, match="motion must have shape"):
        group_sparsity(torch.rand(3, 4, 5))
    with pytest.raises(ValueError, match="reference is only used"):
        group_sparsity(m, reference=total)
    with pytest.raises(ValueError, match="reference must have shape"):
        normalize_motion(m, torch.rand(2, 2, 1, 1, dtype=torch.float64))


# ---------------------------------------------------------------- with the geometry core
def test_min_reprojection_with_warp_validity() -> None:
    # A camera sliding sideways over a fronto-parallel plane: source k is the target shifted by
    # k px. With the true depth and pose every valid pixel is reconstructed exactly; the k px
    # strip that leaves source k is invalid there and is won by the other source.
    from dyna_geom.geometry import pose_from_axis_angle
    from dyna_geom.warping import warp

    g = torch.Generator().manual_seed(0)
    B, H, W, Z, fx = 2, 10, 16, 4.0, 8.0
    target = torch.rand(B, 3, H, W, generator=g, dtype=torch.float64)
    K = torch.tensor([[fx, 0, (W - 1) / 2], [0, fx, (H - 1) / 2], [0, 0, 1]], dtype=torch.float64)
    K = K.expand(B, 3, 3)
    depth = torch.full((B, 1, H, W), Z, dtype=torch.float64)
    errors, valids, identity = [], [], []
    for k in (2, -2):
        source = torch.roll(target, k, dims=-1)
        pose = pose_from_axis_angle(
            torch.zeros(B, 3, dtype=torch.float64),
            torch.tensor([[k * Z / fx, 0.0, 0.0]] * B, dtype=torch.float64),
        )
        warped, valid = warp(source, depth, pose, K)
        errors.append(photometric_error(warped, target, alpha=0.0))
        valids.append(valid)
        identity.append(photometric_error(source, target, alpha=0.0))
    reproj, valid = torch.cat(errors, 1), torch.cat(valids, 1)
    assert not bool(valid[:, 0, :, -2:].any()) and not bool(valid[:, 1, :, :2].any())
    loss, mask = min_reprojection(reproj, valid=valid)
    assert bool(mask.all()) and float(loss.abs().max()) < 1e-9
    # auto-masking keeps every pixel: the un-warped sources are worse everywhere
    loss_a, mask_a = min_reprojection(reproj, torch.cat(identity, 1), valid)
    assert bool(mask_a.all())


@pytest.mark.slow
def test_photometric_torch_compile_matches_eager() -> None:
    x, y = _images(2, 3, 12, 16, torch.float32, seed=12)
    x.requires_grad_(True)
    compiled = torch.compile(photometric_error, backend="aot_eager")
    a, b = compiled(x, y), photometric_error(x, y)
    torch.testing.assert_close(a, b, rtol=0, atol=1e-6)
    (ga,) = torch.autograd.grad(a.sum(), x)
    (gb,) = torch.autograd.grad(b.sum(), x)
    torch.testing.assert_close(ga, gb, rtol=1e-5, atol=1e-6)


def test_photometric_error_is_layout_independent() -> None:
    """channels_last inputs give the NCHW result (the fused DSSIM pads into an NCHW buffer)."""
    from dyna_geom.losses import photometric_error

    torch.manual_seed(0)
    x, y = torch.rand(2, 3, 16, 20), torch.rand(2, 3, 16, 20)
    cl = torch.channels_last
    expected = photometric_error(x, y)
    got = photometric_error(x.to(memory_format=cl), y.to(memory_format=cl))
    torch.testing.assert_close(got, expected, rtol=0, atol=1e-6)


@pytest.mark.parametrize("sources", [1, 2, 3])
def test_min_reprojection_gradient_goes_to_the_first_minimal_source_as_torch_min(sources) -> None:
    """The minimum's fast path (``amin`` with a hand-written backward) gives the values and
    the gradient of ``torch.min(dim=1)``, whose index is the first minimal source: checked on
    errors with many exact ties (rounded values) and with invalid sources."""
    torch.manual_seed(0)
    reproj = (torch.rand(2, sources, 5, 7, dtype=torch.float64) * 4).round() / 4
    valid = torch.rand(2, sources, 5, 7) > 0.3
    grad = torch.rand(2, 1, 5, 7, dtype=torch.float64)
    for ok in (None, valid):
        r1 = reproj.clone().requires_grad_(True)
        loss, _ = min_reprojection(r1, valid=ok)
        loss.backward(grad)
        r2 = reproj.clone().requires_grad_(True)
        masked = r2 if ok is None else torch.where(ok, r2, torch.finfo(r2.dtype).max)
        best = masked.min(dim=1, keepdim=True).values
        mask = torch.ones_like(best, dtype=torch.bool) if ok is None else ok.any(1, keepdim=True)
        torch.where(mask, best, 0.0).backward(grad)
        assert torch.equal(loss, torch.where(mask, best, 0.0).detach())
        assert torch.equal(r1.grad, r2.grad)
    assert sources == 1 or bool((reproj[:, :1] == reproj[:, 1:2]).any())  # ties occurred
