"""The feature-metric terms of Shu et al. (ECCV 2020, "Feature-metric Loss for Self-supervised
Learning of Depth and Egomotion"): a feature map learnt to be discriminative where the image is
flat, and the reprojection error measured between feature maps instead of colours.

- :func:`discriminative_loss` rewards large first-order feature gradients, most where the image
  is flat, so that a texture-less wall still has a slope the warp can follow;
- :func:`convergent_loss` keeps the second-order feature gradients small, so that the slope is
  smooth and its basin wide;
- :func:`feature_error` is the per-pixel error between a warped source feature map and the
  target's (the photometric error's counterpart; the objective takes its minimum over sources);
- :func:`feature_autoencoder_loss` is what trains the feature network: reconstruction of the
  image from its features plus the two regularisers.

Convention (for every function here):
    - Features are ``(B, C, h, w)``; an image guide is ``(B, 3, h, w)`` at the features'
      resolution (the caller resizes it); ``h, w >= 3`` for the second-order terms.
    - Gradients are forward differences (as in :mod:`dyna_geom.losses.smoothness`), each term
      mean-reduced over its own differences; feature gradients are averaged over channels, the
      image's absolute gradients too, before the ``exp(-|grad I|)`` weight.
    - The guide only sets weights and gets no gradient.
"""

from __future__ import annotations

import torch

from dyna_geom._checks import check_bchw, check_same_batch, check_same_hw
from dyna_geom.losses.photometric import photometric_error
from dyna_geom.losses.smoothness import _check, _grads

__all__ = [
    "discriminative_loss",
    "convergent_loss",
    "feature_error",
    "feature_autoencoder_loss",
]


def _weighted_mean(f: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """``mean(|f|_c * exp(-|g|_c))`` with both averaged over their channels."""
    return (f.abs().mean(1) * torch.exp(-g.abs().mean(1))).mean()


def discriminative_loss(features: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    r"""Shu et al.'s discriminative term: minus the edge-down-weighted first-order gradients.

    .. math::

        L_{dis} = -\operatorname{mean}\big(\overline{|\partial_x \phi|}\, e^{-\overline{|\partial_x I|}}\big)
                  -\operatorname{mean}\big(\overline{|\partial_y \phi|}\, e^{-\overline{|\partial_y I|}}\big)

    Minimising it makes the features vary most where the image is flat. It is unbounded below:
    use it on bounded features (the :class:`~dyna_geom.nn.FeatureAutoencoder`'s are in
    ``[-1, 1]``) and with a small weight beside a reconstruction term.

    Args:
        features: ``(B, C, h, w)`` feature map.
        image: ``(B, 3, h, w)`` image at the features' resolution (the guide, detached).

    Returns:
        A scalar, ``<= 0``.

    Example:
        >>> ramp = torch.arange(4.0).expand(1, 1, 4, 4)
        >>> discriminative_loss(ramp, torch.zeros(1, 3, 4, 4))  # |d/dx| = 1, d/dy = 0, flat image
        tensor(-1.)
    """
    _check(features, image, "features", "image", None, 3)
    fx, fy = _grads(features)
    gx, gy = _grads(image.detach())
    return -(_weighted_mean(fx, gx) + _weighted_mean(fy, gy))


def convergent_loss(features: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    r"""Shu et al.'s convergent term: the edge-down-weighted second-order gradients.

    .. math::

        L_{cvt} = \sum_{d \in \{xx, xy, yy\}}
                  \operatorname{mean}\big(\overline{|\partial_d \phi|}\, e^{-\overline{|\partial_d I|}}\big)

    It is zero on features that are affine in the pixel coordinates.

    Args:
        features: ``(B, C, h, w)`` feature map, ``h, w >= 3``.
        image: ``(B, 3, h, w)`` image at the features' resolution (the guide, detached).

    Returns:
        A scalar, ``>= 0``.

    Example:
        >>> x = torch.arange(5.0)
        >>> plane = (2 * x + 3 * x[:, None]).expand(1, 1, 5, 5)
        >>> convergent_loss(plane, torch.rand(1, 3, 5, 5))
        tensor(0.)
    """
    _check(features, image, "features", "image", None, 3)
    if features.shape[-2] < 3 or features.shape[-1] < 3:
        raise ValueError(
            f"features must be at least 3x3 for second-order gradients, got {tuple(features.shape)}"
        )
    fx, fy = _grads(features)
    gx, gy = _grads(image.detach())
    fxx, fxy = _grads(fx)
    gxx, gxy = _grads(gx)
    fyy, gyy = _grads(fy)[1], _grads(gy)[1]
    return _weighted_mean(fxx, gxx) + _weighted_mean(fxy, gxy) + _weighted_mean(fyy, gyy)


def feature_error(warped: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The per-pixel feature-metric error: the mean absolute difference over channels.

    Args:
        warped: ``(B, C, h, w)`` a source's features warped into the target.
        target: ``(B, C, h, w)`` the target's features.

    Returns:
        ``(B, 1, h, w)``.

    Example:
        >>> feature_error(torch.ones(1, 2, 1, 1), torch.tensor([[[[0.0]], [[3.0]]]]))
        tensor([[[[1.5000]]]])
    """
    check_bchw(warped, "warped")
    check_bchw(target, "target", warped.shape[1])
    check_same_batch([("warped", warped), ("target", target)])
    check_same_hw([("warped", warped), ("target", target)])
    return (warped - target).abs().mean(1, keepdim=True)


def feature_autoencoder_loss(
    reconstruction: torch.Tensor,
    image: torch.Tensor,
    features: torch.Tensor,
    discriminative: float = 1e-3,
    convergent: float = 1e-3,
) -> torch.Tensor:
    """What trains the feature network (Shu et al., eq. 8): the reconstruction's photometric
    error (SSIM + L1, :func:`~dyna_geom.losses.photometric_error`) plus the discriminative and
    convergent terms, all against the image area-resized to the features' resolution.

    Args:
        reconstruction: ``(B, 3, h, w)`` the image decoded from its features, at their
            resolution.
        image: ``(B, 3, H, W)`` the image (any ``H >= h``, ``W >= w``).
        features: ``(B, C, h, w)`` its features, ``h, w >= 3``.
        discriminative, convergent: the two terms' weights (Shu et al.'s 1e-3 each).

    Returns:
        A scalar.

    Example:
        >>> image = torch.rand(2, 3, 8, 8)
        >>> small = torch.nn.functional.interpolate(image, size=(4, 4), mode="area")
        >>> loss = feature_autoencoder_loss(small, image, torch.zeros(2, 4, 4, 4))
        >>> float(loss)  # a perfect reconstruction and constant features
        0.0
    """
    check_bchw(image, "image", 3)
    check_bchw(features, "features")
    check_same_batch([("features", features), ("image", image)])
    guide = torch.nn.functional.interpolate(image, size=features.shape[-2:], mode="area")
    rec = photometric_error(reconstruction, guide).mean()
    return (
        rec
        + discriminative * discriminative_loss(features, guide)
        + convergent * convergent_loss(features, guide)
    )
