"""Group sparsity (L1/2) of the residual motion field (Li et al. 2020).

Convention:
    - ``motion`` is the residual motion field ``(B, C, H, W)`` (``C = 3`` translations in the
      source camera frame); the statistics are per batch item and channel over ``H, W``.
"""

from __future__ import annotations

import torch
from torch import nn

from dyna_geom._checks import check_bchw, check_same_batch

__all__ = ["group_sparsity", "normalize_motion", "GroupSparsity"]


def normalize_motion(motion: torch.Tensor, reference: torch.Tensor | None = None) -> torch.Tensor:
    r"""Divide ``motion`` by the per-image RMS norm of ``reference`` (default: ``motion``).

    .. math::

        \hat T = T / \sqrt{C \cdot \operatorname{mean}_{c,h,w}(R^2) + 10^{-12}}

    i.e. by the root-mean-square over pixels of the vector norm of ``R`` (with gradient, no
    stop-gradient). Li et al. 2020 pass the *total* motion (residual + ego translation) as ``R``.

    Args:
        motion: field to normalise.
        reference: field whose RMS norm divides ``motion``, ``(B, C, H, W)`` or ``(B, C, 1, 1)``.

    Returns:
        the normalised field, same shape as ``motion``.

    Example:
        >>> m = torch.zeros(1, 3, 2, 2); m[:, 0] = 2.0
        >>> normalize_motion(m)[0, 0, 0, 0]
        tensor(1.)
    """
    check_bchw(motion, "motion")
    ref = motion if reference is None else check_bchw(reference, "reference", motion.shape[1])
    check_same_batch([("motion", motion), ("reference", ref)])
    norm = ref.square().mean(dim=(1, 2, 3), keepdim=True) * ref.shape[1]
    return motion / torch.sqrt(norm + 1e-12)


def group_sparsity(
    motion: torch.Tensor, normalize: bool = False, reference: torch.Tensor | None = None
) -> torch.Tensor:
    r"""L1/2 group-sparsity penalty of a motion field (the paper's :math:`L_{sp}`, Li et al. 2020).

    .. math::

        a_{bc} = \mathrm{sg}\big(\operatorname{mean}_{h,w} |T_{bchw}|\big), \qquad
        L = \operatorname{mean}_{b,c,h,w}\; 2\,a_{bc} \sqrt{1 + |T_{bchw}| / (a_{bc} + \epsilon)}

    Near zero it behaves like L1 (slope 1), far from zero (relative to ``a``) like a square root,
    so a few large values cost less than the same L1 mass spread over the image: it prefers
    motion concentrated on a few objects.

    Convention:
        - ``a`` is stop-gradient (``detach``), per batch item and channel.
        - ``epsilon = 1e-24``, or the dtype's smallest normal where that is larger: an all-zero
          channel gives ``a = 0``, value 0 and zero gradient, never NaN.
        - ``normalize=True`` first divides the field by :func:`normalize_motion` of ``reference``
          (default: ``motion`` itself), which makes the penalty invariant to the motion's scale.
        - The penalty is >= 0; the zero field gives 0.

    Args:
        motion: residual motion field.
        normalize: normalise by the RMS norm of ``reference`` first.
        reference: total motion for the normalisation, ``(B, C, H, W)`` or ``(B, C, 1, 1)``.

    Returns:
        a scalar.

    Shape:
        - motion: :math:`(B, C, H, W)`
        - output: :math:`()`

    Example:
        >>> group_sparsity(torch.zeros(2, 3, 4, 4))
        tensor(0.)
        >>> dense = torch.full((1, 1, 4, 4), 0.1)
        >>> sparse = torch.zeros(1, 1, 4, 4); sparse[..., 0, 0] = 1.6  # same L1 mass
        >>> bool(group_sparsity(sparse) < group_sparsity(dense))
        True
    """
    check_bchw(motion, "motion")
    if reference is not None and not normalize:
        raise ValueError("reference is only used with normalize=True")
    t = normalize_motion(motion, reference) if normalize else motion
    t_abs = t.abs()
    a = t_abs.detach().mean(dim=(2, 3), keepdim=True)
    eps = max(1e-24, torch.finfo(t.dtype).tiny)
    return (2.0 * a * torch.sqrt(1.0 + t_abs / (a + eps))).mean()


class GroupSparsity(nn.Module):
    """Module form of :func:`group_sparsity`.

    Example:
        >>> GroupSparsity()(torch.zeros(1, 3, 4, 4))
        tensor(0.)
    """

    def __init__(self, normalize: bool = False) -> None:
        super().__init__()
        self.normalize = bool(normalize)

    def forward(self, motion: torch.Tensor, reference: torch.Tensor | None = None) -> torch.Tensor:
        return group_sparsity(motion, self.normalize, reference)

    def extra_repr(self) -> str:
        return f"normalize={self.normalize}"
