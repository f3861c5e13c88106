"""Photometric error: DSSIM (3x3 box window, monodepth2 constants) and the SSIM + L1 mix.

Convention (for every function here):
    - Images are ``(B, C, H, W)`` float tensors with values in [0, 1] (the SSIM constants
      ``C1 = 0.01**2`` and ``C2 = 0.03**2`` assume a dynamic range of 1).
    - The SSIM statistics use a 3x3 box window over the image after reflection padding by one
      pixel, so the output has the input's ``(H, W)``; ``H`` and ``W`` must be at least 2.
    - Outputs keep the input dtype and device; no reduction over pixels is done here (the
      per-pixel maps feed :func:`dyna_geom.losses.min_reprojection`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from dyna_geom._checks import check_bchw
from dyna_geom._reflect import reflection_pad1_backward

__all__ = ["dssim", "photometric_error", "DSSIM", "PhotometricError", "SSIM_C1", "SSIM_C2"]

SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2


def _check_pair(x: torch.Tensor, y: torch.Tensor, nx: str, ny: str) -> None:
    check_bchw(x, nx)
    check_bchw(y, ny)
    if x.shape != y.shape:
        raise ValueError(
            f"{nx} and {ny} must have the same shape, got {tuple(x.shape)} and {tuple(y.shape)}"
        )
    if x.dtype != y.dtype or x.device != y.device:
        raise ValueError(
            f"{nx} and {ny} must share dtype and device, got {x.dtype}/{x.device} and "
            f"{y.dtype}/{y.device}"
        )
    if x.shape[-2] < 2 or x.shape[-1] < 2:
        raise ValueError(
            f"{nx} must be at least 2x2 for the reflection-padded 3x3 window, got {tuple(x.shape)}"
        )


def _box3x3_sum(a: torch.Tensor) -> torch.Tensor:
    """Sum over every 3x3 window of ``a`` (no padding): ``(..., H+2, W+2) -> (..., H, W)``.

    Separable: three shifted views per axis, two allocations, four additions.
    """
    h = torch.add(a[..., :, :-2], a[..., :, 1:-1])
    h.add_(a[..., :, 2:])
    v = torch.add(h[..., :-2, :], h[..., 1:-1, :])
    return v.add_(h[..., 2:, :])


def _box3x3_adjoint(g: torch.Tensor) -> torch.Tensor:
    """Adjoint of :func:`_box3x3_sum`: ``(..., H, W) -> (..., H+2, W+2)`` (zero-padded box sum)."""
    return _box3x3_sum(F.pad(g, (2, 2, 2, 2)))


# SSIM in terms of 3x3 window *sums* (the 1/9 of the means folded into the constants):
#   A = 2 mx my + 81 C1,  Cd = mx^2 + my^2 + 81 C1                      (both = 81 x the mean form)
#   Bn = 2 sxy - (2/9) mx my + 9 C2,  D = sxx + syy - (mx^2 + my^2)/9 + 9 C2   (both = 9 x)
#   SSIM = A Bn / (Cd D)
_K1 = 81.0 * SSIM_C1
_K2 = 9.0 * SSIM_C2


def _padded_moments(x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Reflection-pad x, y once and box-sum the stacked moments [x, y, x^2, y^2, xy].

    Returns ``(xy_pad (2, B, C, H+2, W+2), sums (5, B, C, H, W))``. Reflection padding commutes
    with pointwise products, so the products are formed on the padded images.
    """
    b, c, h, w = x.shape
    x, y = x.contiguous(), y.contiguous()  # the .out pad below assumes NCHW (channels_last too)
    stack = x.new_empty((5, b, c, h + 2, w + 2))
    torch.ops.aten.reflection_pad2d.out(x, [1, 1, 1, 1], out=stack[0])
    torch.ops.aten.reflection_pad2d.out(y, [1, 1, 1, 1], out=stack[1])
    torch.mul(stack[:2], stack[:2], out=stack[2:4])
    torch.mul(stack[0], stack[1], out=stack[4])
    return stack[:2], _box3x3_sum(stack)


def _ssim_terms(sums: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """(A, Bn, Cd, D, ssim) from the window sums (see the comment above).

    ``Bn`` and ``D`` are formed in place over ``sxy`` and ``sxx`` and the product ``Cd D`` over
    ``syy`` (none of the three is needed again), so only three image-sized buffers are new.
    """
    mx, my, sxx, syy, sxy = sums.unbind(0)
    prod = mx * my
    sq = mx * mx
    sq.addcmul_(my, my)
    bn = sxy.add_(prod, alpha=-1.0 / 9.0).mul_(2.0).add_(_K2)
    a = prod.mul_(2.0).add_(_K1)
    d = sxx.add_(syy).add_(sq, alpha=-1.0 / 9.0).add_(_K2)
    cd = sq.add_(_K1)
    ssim = torch.mul(a, bn).div_(torch.mul(cd, d, out=syy))
    return a, bn, cd, d, ssim


def _dssim_backward(
    g_s2: torch.Tensor,
    xy_pad: torch.Tensor,
    mx: torch.Tensor,
    my: torch.Tensor,
    terms: tuple[torch.Tensor, ...],
    need_x: bool,
    need_y: bool,
) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """Gradients w.r.t. the padded images given ``g_s2 = 2 dL/dSSIM``.

    With ``S = A Bn / (Cd D)`` over window sums (see ``_ssim_terms``) and ``q = g / (Cd D)``:
    ``dA = q Bn``, ``dBn = q A``, ``dCd = -g S / Cd``, ``dD = -g S / D``; then
    ``d mx = 2 my (dA - dBn/9) + 2 mx (dCd - dD/9)`` (``my`` symmetric), ``d sxx = d syy = dD``,
    ``d sxy = 2 dBn``; the window sums' adjoint is a zero-padded box sum, and
    ``d x_pad = G_mx + 2 x_pad G_sxx + y_pad G_sxy``. The factor 2 rides in ``g_s2``.
    """
    a, bn, cd, d, ssim = terms
    n = 2 + int(need_x) + int(need_y)  # [d sxx (x2), d sxy, d mx?, d my?]
    g_sums = g_s2.new_empty((n,) + tuple(g_s2.shape))
    q = torch.mul(cd, d)
    torch.div(g_s2, q, out=q)
    g_ab = torch.mul(q, bn)  # 2 dA
    torch.mul(q, a, out=g_sums[1])  # 2 dBn = d sxy
    g_ab.add_(g_sums[1], alpha=-1.0 / 9.0)  # 2 (dA - dBn/9)
    gs_s = torch.mul(g_s2, ssim, out=q)  # 2 g S (reuses q's buffer)
    t_d = torch.div(gs_s, d, out=g_sums[0])  # -2 dD
    ng_cd = gs_s.div_(cd).add_(t_d, alpha=-1.0 / 9.0)  # -2 (dCd - dD/9)
    k = 2
    if need_x:
        torch.mul(my, g_ab, out=g_sums[k]).addcmul_(mx, ng_cd, value=-1.0)
        k += 1
    if need_y:
        torch.mul(mx, g_ab, out=g_sums[k]).addcmul_(my, ng_cd, value=-1.0)
    g_sums[0].neg_()  # 2 dD = 2 d sxx
    g_pad = _box3x3_adjoint(g_sums)
    x_pad, y_pad = xy_pad[0], xy_pad[1]
    g_x = g_y = None
    k = 2
    if need_x:
        g_x = torch.addcmul(g_pad[k], g_pad[0], x_pad).addcmul_(g_pad[1], y_pad)
        k += 1
    if need_y:
        g_y = torch.addcmul(g_pad[k], g_pad[0], y_pad).addcmul_(g_pad[1], x_pad)
    return g_x, g_y


class _PhotometricFn(torch.autograd.Function):
    """Fused DSSIM (+ L1, channel mean) with a hand-written backward.

    ``alpha is None``: the per-channel DSSIM map. Otherwise the photometric error
    ``mean_c(alpha * DSSIM + (1 - alpha) * |x - y|)``. Saves the padded images, the window
    means and the four SSIM factors (11 image-sized buffers) instead of autograd's ~25
    intermediates.
    """

    @staticmethod
    def forward(ctx, x, y, alpha):  # type: ignore[override]
        xy_pad, sums = _padded_moments(x, y)
        a, bn, cd, d, ssim = _ssim_terms(sums)
        ctx.alpha = alpha
        if ctx.needs_input_grad[0] or ctx.needs_input_grad[1]:
            # the clamp's pass-through mask: torch.clamp's inclusive rule on 0.5 - 0.5 S; the
            # spent Cd D buffer (sums[3]) is the scratch here and then holds the loss's DSSIM
            inside = torch.abs(ssim, out=sums[3]) <= 1.0
            ctx.save_for_backward(x, y, xy_pad, sums[0], sums[1], a, bn, cd, d, ssim, inside)
            ds = torch.mul(ssim, -0.5, out=sums[3]) if alpha is not None else ssim.mul(-0.5)
        else:  # no backward: nothing to keep, work in place
            ds = ssim.mul_(-0.5)
        ds = ds.add_(0.5).clamp_(0.0, 1.0)
        if alpha is None:
            return ds
        c = x.shape[1]
        err = ds.mul_(alpha / c).add_(torch.sub(x, y).abs_(), alpha=(1.0 - alpha) / c)
        return err.sum(dim=1, keepdim=True)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):  # type: ignore[override]
        x, y, xy_pad, mx, my, a, bn, cd, d, ssim, inside = ctx.saved_tensors
        alpha = ctx.alpha
        c = x.shape[1]
        # d clamp(0.5 - 0.5 S, 0, 1) / dS = -0.5 where the clamp passes, else 0 (times 2, see
        # _dssim_backward)
        scale = -1.0 if alpha is None else -alpha / c
        g_s2 = torch.where(inside, grad_out * scale, 0.0)
        need_x, need_y = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        g_xp, g_yp = _dssim_backward(g_s2, xy_pad, mx, my, (a, bn, cd, d, ssim), need_x, need_y)
        g_x = g_y = None
        g_l1 = None
        if alpha is not None and alpha < 1.0:
            g_l1 = torch.sub(x, y).sign_().mul_(grad_out * ((1.0 - alpha) / c))
        if g_xp is not None:
            g_x = reflection_pad1_backward(g_xp)
            if g_l1 is not None:
                g_x.add_(g_l1)
        if g_yp is not None:
            g_y = reflection_pad1_backward(g_yp)
            if g_l1 is not None:
                g_y.sub_(g_l1)
        return g_x, g_y, None


def dssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    r"""Per-pixel structural dissimilarity ``clamp((1 - SSIM(x, y)) / 2, 0, 1)``.

    .. math::

        \mathrm{SSIM} = \frac{(2\mu_x\mu_y + C_1)(2\sigma_{xy} + C_2)}
                             {(\mu_x^2 + \mu_y^2 + C_1)(\sigma_x^2 + \sigma_y^2 + C_2)}

    with means, variances and covariance over a 3x3 box window after reflection padding,
    ``C1 = 0.01**2``, ``C2 = 0.03**2`` (the formulation of monodepth2's ``SSIM`` layer).

    Convention:
        - ``x`` and ``y`` are ``(B, C, H, W)`` images in [0, 1] of identical shape, dtype and
          device; ``H, W >= 2``. The result is per channel; average over ``C`` yourself or use
          :func:`photometric_error`.
        - Symmetric in ``x`` and ``y``; ``dssim(x, x) == 0`` up to rounding; values in [0, 1].
        - Computed with one separable box sum over the stacked moments
          ``[x, y, x^2, y^2, xy]`` and a hand-written backward; equal to monodepth2's five-pool
          ``SSIM`` layer to 1e-5 in float32 on textured images and 1e-12 in float64. On smooth
          images (variances near ``C2``) float32 loses accuracy to cancellation in
          ``E[x^2] - mu^2`` (up to a few 1e-5; ``docs/parity.md``); use float64 if that
          matters.

    .. note::
        3x3 box window as in monodepth2 (and most self-supervised depth code), not Kornia's
        Gaussian-window ``kornia.losses.ssim_loss``: with ``window_size=3`` the two differ by
        1e-2 to 1e-1 per pixel on textured images (``docs/parity.md``).

    Args:
        x: first image.
        y: second image.

    Returns:
        the DSSIM map, same shape as ``x``.

    Shape:
        - x, y: :math:`(B, C, H, W)`
        - output: :math:`(B, C, H, W)`

    Example:
        >>> x = torch.rand(2, 3, 8, 10)
        >>> dssim(x, x).abs().max() < 1e-6
        tensor(True)
        >>> dssim(x, torch.rand(2, 3, 8, 10)).shape
        torch.Size([2, 3, 8, 10])
    """
    _check_pair(x, y, "x", "y")
    return _PhotometricFn.apply(x, y, None)


def photometric_error(
    pred: torch.Tensor, target: torch.Tensor, alpha: float = 0.85
) -> torch.Tensor:
    r"""Per-pixel photometric error ``alpha * DSSIM + (1 - alpha) * |pred - target|``, channel mean.

    .. math::

        pe(p) = \frac{1}{C}\sum_c \left[\alpha\,\mathrm{DSSIM}_c(p)
                + (1-\alpha)\,|I^{pred}_c(p) - I^{target}_c(p)|\right]

    the paper's :math:`L_p` before the minimum over sources (monodepth2's
    ``compute_reprojection_loss``).

    Convention:
        - ``pred`` (e.g. the source warped into the target) and ``target`` are ``(B, C, H, W)``
          images in [0, 1] of identical shape, dtype and device. ``alpha`` in [0, 1].
        - Fused: DSSIM and L1 share one pass (one box filter over the stacked moments, one
          combination, one channel mean). Equal to the classic two-pass
          ``alpha * SSIM(pred, target).mean(1) + (1 - alpha) * |pred - target|.mean(1)`` to float
          rounding (tested to 1e-5 in float32).
        - No masking here: pass the warp's ``valid`` to :func:`min_reprojection`.

    Args:
        pred: predicted (warped) image.
        target: target image.
        alpha: weight of the DSSIM term (0.85 in monodepth2 and the paper).

    Returns:
        the per-pixel error, always >= 0, 0 where ``pred == target`` over the 3x3 window.

    Shape:
        - pred, target: :math:`(B, C, H, W)`
        - output: :math:`(B, 1, H, W)`

    Example:
        >>> target = torch.rand(2, 3, 8, 10)
        >>> photometric_error(target.clone(), target).abs().max() < 1e-6
        tensor(True)
        >>> photometric_error(torch.rand(2, 3, 8, 10), target).shape
        torch.Size([2, 1, 8, 10])
    """
    _check_pair(pred, target, "pred", "target")
    if not 0.0 <= float(alpha) <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    return _PhotometricFn.apply(pred, target, float(alpha))


class DSSIM(nn.Module):
    """Module form of :func:`dssim` (3x3 box window, reflection padding, monodepth2 constants).

    Example:
        >>> DSSIM()(torch.rand(1, 3, 4, 5), torch.rand(1, 3, 4, 5)).shape
        torch.Size([1, 3, 4, 5])
    """

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return dssim(x, y)

    def extra_repr(self) -> str:
        return f"window=3x3 box, padding=reflect, C1={SSIM_C1:g}, C2={SSIM_C2:g}"


class PhotometricError(nn.Module):
    """Module form of :func:`photometric_error`.

    Args:
        alpha: weight of the DSSIM term.

    Example:
        >>> PhotometricError(alpha=0.85)(torch.rand(1, 3, 4, 5), torch.rand(1, 3, 4, 5)).shape
        torch.Size([1, 1, 4, 5])
    """

    def __init__(self, alpha: float = 0.85) -> None:
        super().__init__()
        if not 0.0 <= float(alpha) <= 1.0:
            raise ValueError(f"alpha must be in [0, 1], got {alpha}")
        self.alpha = float(alpha)

    def forward(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return photometric_error(pred, target, self.alpha)

    def extra_repr(self) -> str:
        return f"alpha={self.alpha}"
