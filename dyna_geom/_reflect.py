"""Reflection padding by one pixel with a fast backward (private).

``F.pad(x, (1, 1, 1, 1), mode="reflect")``'s backward (``reflection_pad2d_backward``) runs
3-6x slower on a CPU than the gather it is: the interior of the incoming gradient plus its four
reflected border lines (and corners) added onto the rows and columns next to the edge. These
functions do that with slices and in-place additions: the same values up to the order of the
(at most four) additions per pixel.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["ReflectionPad1", "reflection_pad1", "reflection_pad1_backward"]


def reflection_pad1_backward(grad: torch.Tensor) -> torch.Tensor:
    """The gradient w.r.t. ``x`` of ``F.pad(x, (1, 1, 1, 1), mode="reflect")``.

    Args:
        grad: ``(..., H + 2, W + 2)``, the gradient w.r.t. the padded tensor (``H, W >= 2``).

    Returns:
        ``(..., H, W)``, a new tensor (the memory format of ``grad``'s interior).

    Example:
        >>> x = torch.rand(1, 2, 3, 4, requires_grad=True)
        >>> g = torch.rand(1, 2, 5, 6)
        >>> F.pad(x, (1, 1, 1, 1), mode="reflect").backward(g)
        >>> torch.allclose(reflection_pad1_backward(g), x.grad)
        True
    """
    out = grad[..., 1:-1, 1:-1].clone()
    # the padded rows 0 and H + 1 are the rows 1 and H - 2 (without their corners)
    out[..., 1, :] += grad[..., 0, 1:-1]
    out[..., -2, :] += grad[..., -1, 1:-1]
    # the padded columns 0 and W + 1 are the columns 1 and W - 2, corners included
    for col, dst in ((0, 1), (-1, -2)):
        line = grad[..., 1:-1, col].clone()
        line[..., 1] += grad[..., 0, col]
        line[..., -2] += grad[..., -1, col]
        out[..., dst] += line
    return out


class _ReflectionPad1(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x):  # type: ignore[override]
        return F.pad(x, (1, 1, 1, 1), mode="reflect")

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        return reflection_pad1_backward(grad)


def reflection_pad1(x: torch.Tensor) -> torch.Tensor:
    """``F.pad(x, (1, 1, 1, 1), mode="reflect")`` with :func:`reflection_pad1_backward` as
    its backward (``x``: ``(B, C, H, W)``, ``H, W >= 2``)."""
    return _ReflectionPad1.apply(x)  # type: ignore[no-any-return]


class ReflectionPad1(nn.ReflectionPad2d):
    """``nn.ReflectionPad2d(1)`` with the fast backward of :func:`reflection_pad1` (where a
    gradient is recorded; without one, and while tracing for an export, the plain pad).

    Example:
        >>> ReflectionPad1()
        ReflectionPad1((1, 1, 1, 1))
    """

    def __init__(self) -> None:
        super().__init__(1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.requires_grad and torch.is_grad_enabled() and not torch.jit.is_tracing():
            return reflection_pad1(x)
        return F.pad(x, (1, 1, 1, 1), mode="reflect")
