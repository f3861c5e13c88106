"""MotionNet.refine with gradient checkpointing == without: values, gradients, BatchNorm buffers."""

from __future__ import annotations

import pytest
import torch
from helpers import saved_tensor_bytes

from dyna_geom.nn import MotionNet

H, W = 64, 64


def _inputs(dtype: torch.dtype) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(1)
    img_t = torch.rand(2, 3, H, W, generator=g, dtype=dtype)
    img_s = torch.rand(2, 3, H, W, generator=g, dtype=dtype)
    depth = (torch.rand(2, 1, H, W, generator=g, dtype=dtype) * 5 + 2).requires_grad_()
    T = torch.eye(4, dtype=dtype).repeat(2, 1, 1)
    T[:, 0, 3] = 0.05
    T[:, 2, 3] = -0.1
    T.requires_grad_()
    K = torch.tensor([[[40.0, 0, 31.5], [0, 40.0, 31.5], [0, 0, 1]]], dtype=dtype).repeat(2, 1, 1)
    return img_t, img_s, depth, T, K


def _net(dtype: torch.dtype) -> MotionNet:
    torch.manual_seed(0)
    net = MotionNet(18, width=16).to(dtype).train()
    with torch.no_grad():  # a non-zero field, so every pass changes the warp
        net.motion_head.out[1].weight.normal_(0.0, 0.05)
        net.motion_head.out[1].bias.uniform_(-0.5, 0.5)
    return net


def _step(net: MotionNet, dtype: torch.dtype, iterations: int = 3) -> tuple[torch.Tensor, ...]:
    img_t, img_s, depth, T, K = _inputs(dtype)
    motion, warped, valid = net.refine(img_t, img_s, depth, T, K, iterations)
    loss = (warped - img_t).abs().mean() + motion.pow(2).mean() + valid.to(dtype).mean()
    loss.backward()
    assert depth.grad is not None and T.grad is not None
    return loss.detach(), depth.grad, T.grad


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_checkpointed_refinement_equals_plain(dtype: torch.dtype) -> None:
    """Same seed, same inputs: the loss, every parameter's gradient, the input gradients and the
    BatchNorm running statistics are exactly equal with the option on and off."""
    plain, lean = _net(dtype), _net(dtype)
    lean.checkpoint_refinement = True
    out_plain, out_lean = _step(plain, dtype), _step(lean, dtype)
    for a, b in zip(out_plain, out_lean):
        assert torch.equal(a, b)
    grads = 0
    for (name, p), q in zip(plain.named_parameters(), lean.parameters()):
        if p.grad is None:
            assert q.grad is None, name
            continue
        grads += 1
        assert torch.equal(p.grad, q.grad), name
    assert grads > 0 and lean.motion_head.out[1].weight.grad.abs().sum() > 0
    for (name, a), b in zip(plain.named_buffers(), lean.buffers()):
        assert torch.equal(a, b), name  # the recomputation updated no running statistics


def test_checkpointing_saves_fewer_tensors_for_backward() -> None:
    """The tensors autograd keeps outside the checkpointed passes: a fraction of the plain ones."""
    saved = {}
    for flag in (False, True):
        net = _net(torch.float32)
        net.checkpoint_refinement = flag

        def forward(net: MotionNet = net) -> torch.Tensor:
            img_t, img_s, depth, T, K = _inputs(torch.float32)
            motion, warped, _ = net.refine(img_t, img_s, depth, T, K, 3)
            return warped.mean() + motion.mean()

        saved[flag] = saved_tensor_bytes(forward)
    assert saved[True] < 0.2 * saved[False], saved


def test_option_is_an_attribute_and_no_grad_runs_plain() -> None:
    net = MotionNet(18, width=16, checkpoint_refinement=True).eval()
    assert net.checkpoint_refinement
    img_t, img_s, depth, T, K = _inputs(torch.float32)
    with torch.no_grad():
        lean = net.refine(img_t, img_s, depth, T, K, 2)
        net.checkpoint_refinement = False
        plain = net.refine(img_t, img_s, depth, T, K, 2)
    for a, b in zip(lean, plain):
        assert torch.equal(a, b)
