"""ResNetEncoder with checkpointed blocks == without: outputs, gradients, BatchNorm buffers."""

from __future__ import annotations

import pytest
import torch
from helpers import saved_tensor_bytes

from dyna_geom.nn import ResNetEncoder


def _encoder(layers: int, dtype: torch.dtype, lean: bool) -> ResNetEncoder:
    torch.manual_seed(0)
    return ResNetEncoder(layers, width=8, checkpoint_blocks=lean).to(dtype).train()


def _step(enc: ResNetEncoder, dtype: torch.dtype) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(1)
    image = torch.rand(3, 3, 64, 96, generator=g, dtype=dtype).requires_grad_()
    feats = enc(image)
    # every level enters the loss, with level-dependent weights (as a decoder would use them)
    loss = sum((k + 1) * f.pow(2).mean() + f.mean() for k, f in enumerate(feats))
    assert isinstance(loss, torch.Tensor)
    loss.backward()
    assert image.grad is not None
    return (loss.detach(), image.grad, *(f.detach() for f in feats))


@pytest.mark.parametrize("layers", [18, 50])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_checkpointed_blocks_equal_plain(layers: int, dtype: torch.dtype) -> None:
    """Same seed, same input: the features, the loss, the input gradient, every parameter's
    gradient and the BatchNorm running statistics (updated by the forward only, not again by
    the recomputation) are exactly equal with the option on and off (``torch.equal``, no
    tolerance: the recomputation repeats the same kernels on the same values)."""
    plain, lean = _encoder(layers, dtype, False), _encoder(layers, dtype, True)
    for a, b in zip(_step(plain, dtype), _step(lean, dtype)):
        assert torch.equal(a, b)
    for (name, p), q in zip(plain.named_parameters(), lean.parameters()):
        assert p.grad is not None and q.grad is not None, name
        assert torch.equal(p.grad, q.grad), name
    for (name, a), b in zip(plain.named_buffers(), lean.buffers()):
        assert torch.equal(a, b), name
    assert int(lean.layer1[0].bn1.num_batches_tracked) == 1  # one update per training forward


def test_checkpointing_saves_fewer_tensors_for_backward() -> None:
    """The tensors autograd keeps outside the checkpointed blocks: a fraction of the plain ones
    (block inputs and the stem instead of every activation)."""
    saved = {}
    for flag in (False, True):
        enc = _encoder(50, torch.float32, flag)
        image = torch.rand(2, 3, 64, 96)

        def forward(enc: ResNetEncoder = enc, image: torch.Tensor = image) -> torch.Tensor:
            return torch.stack([f.mean() for f in enc(image)]).sum()

        saved[flag] = saved_tensor_bytes(forward)
    assert saved[True] < 0.5 * saved[False], saved


def test_option_is_an_attribute_and_no_grad_runs_plain() -> None:
    enc = _encoder(18, torch.float32, True).eval()
    assert enc.checkpoint_blocks and "checkpoint_blocks=True" in repr(enc)
    image = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        lean = enc(image)
        enc.checkpoint_blocks = False
        plain = enc(image)
    for a, b in zip(lean, plain):
        assert torch.equal(a, b)
