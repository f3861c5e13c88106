"""Edge-aware smoothness of a dense field (disparity, depth) and of the residual motion field.

Convention (for every function here):
    - Fields are ``(B, C, H, W)`` float tensors; guides (image or depth) share ``B``, ``H``, ``W``
      (any channel count); ``H, W >= 2``.
    - Gradients are first-order forward differences ``f[..., :-1] - f[..., 1:]`` along x and y;
      the x and y terms are each mean-reduced over their own differences and then added
      (monodepth2's reduction; the paper writes sums, which differ by a constant factor).
    - The guide only sets weights: it gets no gradient unless you ask (``detach_guide=False``).
"""

from __future__ import annotations

import torch
from torch import nn

from dyna_geom._checks import check_bchw, check_same_batch, check_same_hw

__all__ = [
    "edge_aware_smoothness",
    "second_order_smoothness",
    "motion_smoothness",
    "EdgeAwareSmoothness",
    "MotionSmoothness",
]

_NORM_EPS = 1e-7  # monodepth2's mean-normalisation epsilon


def _check(
    field: torch.Tensor, guide: torch.Tensor, nf: str, ng: str, cf: int | None, cg: int | None
) -> None:
    check_bchw(field, nf, cf)
    check_bchw(guide, ng, cg)
    check_same_batch([(nf, field), (ng, guide)])
    check_same_hw([(nf, field), (ng, guide)])
    if field.shape[-2] < 2 or field.shape[-1] < 2:
        raise ValueError(f"{nf} must be at least 2x2 to have gradients, got {tuple(field.shape)}")


def _grads(f: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return f[..., :, :-1] - f[..., :, 1:], f[..., :-1, :] - f[..., 1:, :]


def _edge_weights(guide: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    gx, gy = _grads(guide)
    return (
        torch.exp(-gx.abs().mean(dim=1, keepdim=True)),
        torch.exp(-gy.abs().mean(dim=1, keepdim=True)),
    )


def _mean_normalise(f: torch.Tensor) -> torch.Tensor:
    return f / (f.mean(dim=(2, 3), keepdim=True) + _NORM_EPS)


def _weighted(f: torch.Tensor, wx: torch.Tensor, wy: torch.Tensor, squared: bool) -> torch.Tensor:
    fx, fy = _grads(f)
    if squared:
        return (fx * wx).square().mean() + (fy * wy).square().mean()
    return (fx.abs() * wx).mean() + (fy.abs() * wy).mean()


def edge_aware_smoothness(
    field: torch.Tensor,
    guide: torch.Tensor,
    normalize: bool = True,
    squared: bool = False,
    detach_guide: bool = True,
) -> torch.Tensor:
    r"""Edge-aware smoothness of ``field`` guided by the edges of ``guide`` (monodepth2's term).

    Default (``squared=False``), with :math:`d^* = d / \overline{d}` the mean-normalised field:

    .. math::

        L = \operatorname{mean}\big(|\partial_x d^*|\, e^{-\overline{|\partial_x I|}_c}\big)
          + \operatorname{mean}\big(|\partial_y d^*|\, e^{-\overline{|\partial_y I|}_c}\big)

    ``squared=True`` gives the paper's :math:`L_{sd} = \sum_p (\nabla D \cdot e^{-\nabla I})^2`
    as ``mean((∂x d* · w_x)²) + mean((∂y d* · w_y)²)`` (mean-reduced, like the default).

    Convention:
        - ``field`` is usually disparity ``(B, 1, H, W)`` (any ``C`` works, each channel is
          penalised); ``guide`` the target image ``(B, 3, H, W)`` in [0, 1] (weights use
          ``|∇I|`` averaged over its channels).
        - ``normalize=True`` divides each image and channel of ``field`` by its spatial mean
          plus 1e-7 (monodepth2's ``disp / (mean_disp + 1e-7)``, which makes the term
          invariant to the global scale of a positive field); the field should then be positive.
        - ``detach_guide=True`` (default): the weights carry no gradient.
        - Equals ``kornia.losses.inverse_depth_smoothness_loss(d*, I)`` and monodepth2's
          ``get_smooth_loss(norm_disp, img)`` (tested to 1e-6); monodepth2's trainer further
          divides by ``2**scale``, which is the caller's business.

    Args:
        field: field to smooth.
        guide: image whose edges relax the penalty.
        normalize: mean-normalise ``field`` first.
        squared: the squared (paper) form instead of the absolute (monodepth2) form.
        detach_guide: stop gradients through the weights.

    Returns:
        a scalar, >= 0; 0 for a constant field.

    Shape:
        - field: :math:`(B, C, H, W)`; guide: :math:`(B, C_g, H, W)`
        - output: :math:`()`

    Example:
        >>> disp, image = torch.rand(2, 1, 6, 8) + 0.1, torch.rand(2, 3, 6, 8)
        >>> edge_aware_smoothness(disp, image).shape
        torch.Size([])
        >>> edge_aware_smoothness(torch.full((1, 1, 4, 4), 0.3), torch.rand(1, 3, 4, 4))
        tensor(0.)
    """
    _check(field, guide, "field", "guide", None, None)
    wx, wy = _edge_weights(guide.detach() if detach_guide else guide)
    f = _mean_normalise(field) if normalize else field
    return _weighted(f, wx, wy, squared)


def second_order_smoothness(
    field: torch.Tensor, guide: torch.Tensor, normalize: bool = True, detach_guide: bool = True
) -> torch.Tensor:
    r"""Edge-aware second-order smoothness: zero for any field affine in ``x`` and ``y``.

    With :math:`d^*` the mean-normalised field and the second differences
    :math:`\partial_{xx} d^*_i = d^*_{i-1} - 2 d^*_i + d^*_{i+1}` (likewise along y):

    .. math::

        L = \operatorname{mean}\big(|\partial_{xx} d^*|\, w_{xx}\big)
          + \operatorname{mean}\big(|\partial_{yy} d^*|\, w_{yy}\big),
        \qquad w_{xx,i} = \min\big(e^{-\overline{|\partial_x I|}_{i-1,i}},
                                     e^{-\overline{|\partial_x I|}_{i,i+1}}\big)

    (the weight of the weaker of the two image steps the difference spans, so an edge on either
    side relaxes it). The disparity of a plane seen by a pinhole camera is affine in the pixel
    coordinates, so this term, unlike the first-order :func:`edge_aware_smoothness`, does not
    pull the road or a facade towards a fronto-parallel plane. Written by hand: neither Kornia
    nor PyTorch has an edge-aware second-order term.

    Convention:
        As :func:`edge_aware_smoothness` (``normalize``, ``detach_guide``, channel-averaged
        image weights); ``H, W >= 3``.

    Args:
        field: field to smooth, usually disparity.
        guide: image whose edges relax the penalty.
        normalize: mean-normalise ``field`` first (scale invariant for a positive field).
        detach_guide: stop gradients through the weights.

    Returns:
        a scalar, >= 0; 0 for an affine field.

    Shape:
        - field: :math:`(B, C, H, W)`; guide: :math:`(B, C_g, H, W)`
        - output: :math:`()`

    Example:
        >>> y, x = torch.meshgrid(torch.arange(5.0), torch.arange(7.0), indexing="ij")
        >>> plane = (0.5 + 0.1 * x + 0.2 * y).view(1, 1, 5, 7)
        >>> float(second_order_smoothness(plane, torch.rand(1, 3, 5, 7))) < 1e-6  # float32 rounding
        True
    """
    _check(field, guide, "field", "guide", None, None)
    if field.shape[-2] < 3 or field.shape[-1] < 3:
        raise ValueError(
            f"field must be at least 3x3 to have second differences, got {tuple(field.shape)}"
        )
    wx, wy = _edge_weights(guide.detach() if detach_guide else guide)
    f = _mean_normalise(field) if normalize else field
    fxx = f[..., :, :-2] - 2 * f[..., :, 1:-1] + f[..., :, 2:]
    fyy = f[..., :-2, :] - 2 * f[..., 1:-1, :] + f[..., 2:, :]
    wxx = torch.minimum(wx[..., :, :-1], wx[..., :, 1:])
    wyy = torch.minimum(wy[..., :-1, :], wy[..., 1:, :])
    return (fxx.abs() * wxx).mean() + (fyy.abs() * wyy).mean()


def motion_smoothness(
    motion: torch.Tensor,
    depth: torch.Tensor,
    squared: bool = True,
    detach_depth: bool = True,
) -> torch.Tensor:
    r"""The paper's motion-field smoothness :math:`L_{st} = \sum_p (\nabla T_{res} \cdot e^{-\nabla D})^2`.

    .. math::

        L_{st} = \operatorname{mean}\big((\partial_x T\, e^{-|\partial_x D^*|})^2\big)
               + \operatorname{mean}\big((\partial_y T\, e^{-|\partial_y D^*|})^2\big),
        \qquad D^* = D / \overline{D}

    Convention:
        - ``motion`` is the residual motion field ``(B, 3, H, W)`` (any ``C`` accepted; the mean
          runs over channels and pixels); ``depth`` is the target depth ``(B, 1, H, W)``, > 0.
        - The depth in the exponent is mean-normalised per image (``D / (mean(D) + 1e-7)``), so
          the weight is invariant to the unknown global scale of the depth and a relative depth
          step of 100 % already weakens the penalty by ``e^{-1}``. The motion is not normalised.
        - ``detach_depth=True`` (default): the weights carry no gradient into the depth network
          (otherwise depth could lower the loss by inventing edges where motion changes).
        - ``squared=False`` gives the L1 (monodepth2-style) form ``mean(|∂T| w)``.
        - Mean-reduced (the paper's sum up to a constant); 0 for zero or constant motion.

    Args:
        motion: residual motion field.
        depth: depth guiding the edges.
        squared: squared (paper) or absolute penalty.
        detach_depth: stop gradients through the weights.

    Returns:
        a scalar, >= 0.

    Shape:
        - motion: :math:`(B, C, H, W)`; depth: :math:`(B, 1, H, W)`
        - output: :math:`()`

    Example:
        >>> depth = 1.0 + torch.rand(2, 1, 6, 8)
        >>> motion_smoothness(torch.zeros(2, 3, 6, 8), depth)
        tensor(0.)
        >>> float(motion_smoothness(torch.randn(2, 3, 6, 8), depth)) > 0
        True
    """
    _check(motion, depth, "motion", "depth", None, 1)
    d = depth.detach() if detach_depth else depth
    wx, wy = _edge_weights(_mean_normalise(d))
    return _weighted(motion, wx, wy, squared)


class EdgeAwareSmoothness(nn.Module):
    """Module form of :func:`edge_aware_smoothness`.

    Example:
        >>> EdgeAwareSmoothness(squared=True)(torch.rand(1, 1, 4, 5) + 0.1, torch.rand(1, 3, 4, 5)).shape
        torch.Size([])
    """

    def __init__(
        self, normalize: bool = True, squared: bool = False, detach_guide: bool = True
    ) -> None:
        super().__init__()
        self.normalize = bool(normalize)
        self.squared = bool(squared)
        self.detach_guide = bool(detach_guide)

    def forward(self, field: torch.Tensor, guide: torch.Tensor) -> torch.Tensor:
        return edge_aware_smoothness(field, guide, self.normalize, self.squared, self.detach_guide)

    def extra_repr(self) -> str:
        return (
            f"normalize={self.normalize}, squared={self.squared}, detach_guide={self.detach_guide}"
        )


class MotionSmoothness(nn.Module):
    """Module form of :func:`motion_smoothness`.

    Example:
        >>> MotionSmoothness()(torch.randn(1, 3, 4, 5), torch.rand(1, 1, 4, 5) + 1).shape
        torch.Size([])
    """

    def __init__(self, squared: bool = True, detach_depth: bool = True) -> None:
        super().__init__()
        self.squared = bool(squared)
        self.detach_depth = bool(detach_depth)

    def forward(self, motion: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        return motion_smoothness(motion, depth, self.squared, self.detach_depth)

    def extra_repr(self) -> str:
        return f"squared={self.squared}, detach_depth={self.detach_depth}"
