"""The one-pixel reflection pad's fast backward (dyna_geom._reflect) against ATen's
``reflection_pad2d_backward``: the same gradient up to the order of its additions."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from dyna_geom._reflect import ReflectionPad1, reflection_pad1, reflection_pad1_backward


@pytest.mark.parametrize("shape", [(1, 1, 2, 2), (2, 3, 2, 5), (2, 3, 5, 2), (3, 4, 7, 9)])
@pytest.mark.parametrize("channels_last", [False, True])
def test_backward_equals_aten(shape, channels_last: bool) -> None:
    torch.manual_seed(0)
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    x = torch.rand(*shape, dtype=torch.float64).contiguous(memory_format=fmt)
    x.requires_grad_(True)
    g = torch.rand(shape[0], shape[1], shape[2] + 2, shape[3] + 2, dtype=torch.float64)
    g = g.contiguous(memory_format=fmt)
    (want,) = torch.autograd.grad(F.pad(x, (1, 1, 1, 1), mode="reflect"), x, g)
    torch.testing.assert_close(reflection_pad1_backward(g), want, rtol=1e-15, atol=1e-15)
    (got,) = torch.autograd.grad(reflection_pad1(x), x, g)
    torch.testing.assert_close(got, want, rtol=1e-15, atol=1e-15)


def test_gradcheck_and_forward() -> None:
    x = torch.rand(2, 2, 3, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(reflection_pad1, (x,))
    assert torch.equal(reflection_pad1(x), F.pad(x, (1, 1, 1, 1), mode="reflect"))


def test_module_equals_reflection_pad2d() -> None:
    x = torch.rand(2, 3, 4, 5, requires_grad=True)
    pad = ReflectionPad1()
    assert isinstance(pad, nn.ReflectionPad2d) and pad.padding == (1, 1, 1, 1)
    assert torch.equal(pad(x), nn.ReflectionPad2d(1)(x))
    with torch.no_grad():
        assert torch.equal(pad(x), nn.ReflectionPad2d(1)(x))
