"""Tests of dyna_geom.engine.optim: the kernel choice and Adam's update."""

from __future__ import annotations

import pytest
import torch

from dyna_geom.engine.optim import adam, fused_supported


def test_fused_support_by_device() -> None:
    assert fused_supported("cuda")
    assert not fused_supported("meta")
    assert fused_supported("cpu") == (torch.torch_version.TorchVersion(torch.__version__) >= "2.4")


def test_adam_picks_fused_on_cpu_where_supported() -> None:
    opt = adam(torch.nn.Linear(3, 2).parameters(), lr=1e-3)
    if fused_supported("cpu"):
        assert opt.defaults["fused"] and not opt.defaults["foreach"]
    else:
        assert opt.defaults["foreach"]


@pytest.mark.parametrize("weight_decay", [0.0, 1e-2])
def test_adam_matches_the_reference_update(weight_decay: float) -> None:
    """Ten steps of :func:`adam` and of the per-tensor ``torch.optim.Adam`` on the same
    gradients agree to float32 rounding."""
    torch.manual_seed(0)
    a = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.Flatten(), torch.nn.Linear(16, 2))
    b = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.Flatten(), torch.nn.Linear(16, 2))
    b.load_state_dict(a.state_dict())
    ours = adam(a.parameters(), lr=1e-2, betas=(0.9, 0.99), weight_decay=weight_decay)
    ref = torch.optim.Adam(
        b.parameters(), lr=1e-2, betas=(0.9, 0.99), weight_decay=weight_decay, foreach=False
    )
    for _ in range(10):
        x = torch.randn(5, 3, 4, 4)
        for net, opt in ((a, ours), (b, ref)):
            opt.zero_grad()
            net(x).square().mean().backward()
            opt.step()
    for p, q in zip(a.parameters(), b.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
