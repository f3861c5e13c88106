"""HRDepthDecoder, CoarseDepthHead, disp_to_depth."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dyna_geom.nn import (
    CoarseDepthHead,
    HRDepthDecoder,
    ResNetEncoder,
    depth_to_sigmoid,
    disp_to_depth,
)

R18 = [64, 64, 128, 256, 512]
R50 = [64, 256, 512, 1024, 2048]


def _features(channels, B=2, H=64, W=96):
    return [torch.rand(B, c, H // s, W // s) for c, s in zip(channels, (2, 4, 8, 16, 32))]


@pytest.mark.parametrize("channels", [R18, R50])
def test_output_scales_shapes_range(channels):
    dec = HRDepthDecoder(channels)
    out = dec(_features(channels))
    assert sorted(out) == [0, 1, 2, 3]
    for s, d in out.items():
        assert d.shape == (2, 1, 64 // 2**s, 96 // 2**s)
        assert (d > 0).all() and (d < 1).all()


def test_subset_of_scales_and_gradients():
    dec = HRDepthDecoder(R18, scales=(0, 2))
    feats = [f.requires_grad_(True) for f in _features(R18, B=1)]
    out = dec(feats)
    assert sorted(out) == [0, 2]
    sum(v.sum() for v in out.values()).backward()
    for f in feats:
        assert f.grad is not None and f.grad.abs().sum() > 0


def test_hr_depth_structure_resnet18():
    """Node layout of HR-Depth: fSE on X_31, X_22, X_13, X_04; 1x1 reduction for j > 1."""
    dec = HRDepthDecoder(R18)
    fse = {k for k, m in dec.nodes.items() if type(m).__name__ == "FSEBlock"}
    assert fse == {"31", "22", "13", "04"}
    reduce = {k for k, m in dec.nodes.items() if getattr(m, "downsample", None) is not None}
    assert reduce == {"02", "12", "03"}
    # HR-Depth's X_04 fSE: high 32 ch (X_13 conv), skips X_00..X_03 = 64 + 3 * 32 -> 32 ch
    assert dec.nodes["04"].conv_se.in_channels == 32 + 64 + 3 * 32
    assert dec.nodes["04"].conv_se.out_channels == 32


def test_with_encoder_and_errors():
    enc = ResNetEncoder(18).eval()
    dec = HRDepthDecoder(enc.num_channels)
    with torch.no_grad():
        out = dec(enc(torch.rand(1, 3, 64, 64)))
    assert out[0].shape == (1, 1, 64, 64)
    with pytest.raises(ValueError, match=r"features\[2\]"):
        feats = _features(R18)
        feats[2] = feats[2][:, :5]
        dec(feats)
    with pytest.raises(ValueError, match="scales"):
        HRDepthDecoder(R18, scales=(4,))
    with pytest.raises(ValueError, match="num_ch_enc"):
        HRDepthDecoder(R18[:4])


def test_disp_to_depth_monodepth2():
    disp = torch.tensor([0.0, 0.5, 1.0], dtype=torch.float64)
    scaled, depth = disp_to_depth(disp, 0.1, 100.0)
    torch.testing.assert_close(scaled, 0.01 + (10 - 0.01) * disp)
    torch.testing.assert_close(depth, 1 / scaled)
    assert depth[0].item() == pytest.approx(100.0) and depth[2].item() == pytest.approx(0.1)
    with pytest.raises(ValueError, match="min_depth"):
        disp_to_depth(disp, 10.0, 1.0)


def test_coarse_head():
    head = CoarseDepthHead(32, min_depth=0.5, max_depth=80.0)
    disp, depth = head(torch.rand(2, 32, 6, 20))
    assert disp.shape == depth.shape == (2, 1, 6, 20)
    assert (disp > 0).all() and (disp < 1).all()
    assert (depth >= 0.5).all() and (depth <= 80.0).all()
    with pytest.raises(ValueError, match="feat"):
        head(torch.rand(2, 16, 6, 20))


@settings(max_examples=50, deadline=None)
@given(
    min_depth=st.floats(1e-3, 1.0),
    span=st.floats(2.0, 1e4),
    t=st.floats(0.01, 0.99),
)
def test_depth_to_sigmoid_inverts_disp_to_depth(min_depth, span, t):
    max_depth = min_depth * span
    depth = min_depth * span**t  # strictly inside the range, log-uniformly
    s = depth_to_sigmoid(depth, min_depth, max_depth)
    assert 0.0 < s < 1.0
    _, back = disp_to_depth(torch.tensor(s, dtype=torch.float64), min_depth, max_depth)
    assert back.item() == pytest.approx(depth, rel=1e-9)


def test_depth_to_sigmoid_errors():
    with pytest.raises(ValueError, match="depth must lie strictly inside"):
        depth_to_sigmoid(0.1, 0.1, 100.0)
    with pytest.raises(ValueError, match="min_depth"):
        depth_to_sigmoid(1.0, 10.0, 1.0)


def test_init_disp_and_init_depth_set_the_starting_depth():
    """Without the options the heads start at a sigmoid of ~0.5 (depth ~2 * min_depth); with
    them the untrained output is centred (in logit space) on the requested value."""
    torch.manual_seed(0)
    feats = _features(R18, B=2, H=64, W=96)
    target = depth_to_sigmoid(3.0, 0.1, 100.0)  # ~0.03
    out = HRDepthDecoder(R18, init_disp=target)(feats)
    default = HRDepthDecoder(R18)(feats)
    for s in (0, 1, 2, 3):
        med = torch.logit(out[s]).median().item()
        assert med == pytest.approx(float(torch.logit(torch.tensor(target))), abs=0.5)
        assert abs(torch.logit(default[s]).median().item()) < 0.5
    head = CoarseDepthHead(32, min_depth=0.1, max_depth=100.0, init_depth=3.0)
    _, depth = head(torch.rand(2, 32, 6, 20))
    assert 3.0 / 1.6 < depth.median().item() < 3.0 * 1.6
    with pytest.raises(ValueError, match="init_disp"):
        HRDepthDecoder(R18, init_disp=1.5)
    with pytest.raises(ValueError, match="depth must lie"):
        CoarseDepthHead(32, min_depth=0.1, max_depth=100.0, init_depth=200.0)


def test_norm_puts_a_group_norm_in_every_3x3_block_and_keeps_the_plain_layout() -> None:
    """``norm=True``: each 3x3 ConvBlock is conv (no bias) -> GroupNorm -> ELU, with the same
    outputs' shapes and range; ``norm=False`` keeps the plain layout (and so its checkpoints),
    a normalised block is invariant to its input's scale, and the parameter count grows by
    the norms' affine parameters only (less the removed biases)."""
    from dyna_geom.nn.decoders import ConvBlock, group_norm

    plain, normed = HRDepthDecoder(R18), HRDepthDecoder(R18, norm=True)
    blocks = [m for m in normed.modules() if isinstance(m, ConvBlock)]
    assert blocks and all(
        isinstance(b[2], torch.nn.GroupNorm) and b[1].bias is None for b in blocks
    )
    assert not any(isinstance(m, torch.nn.GroupNorm) for m in plain.modules())
    assert [k for k in plain.state_dict() if k.startswith("final.")] == [
        "final.1.weight",
        "final.1.bias",
    ]
    extra = sum(2 * b[1].out_channels - b[1].out_channels for b in blocks)  # +affine, -bias
    assert (
        sum(p.numel() for p in normed.parameters())
        == sum(p.numel() for p in plain.parameters()) + extra
    )
    out = normed(_features(R18))
    for s, d in out.items():
        assert d.shape == (2, 1, 64 // 2**s, 96 // 2**s) and (d > 0).all() and (d < 1).all()
    block, x = ConvBlock(8, 16, norm=True).eval(), torch.rand(2, 8, 6, 7)
    torch.testing.assert_close(block(3.0 * x), block(x), atol=2e-3, rtol=0)  # up to its eps
    assert group_norm(16).num_groups == 8 and group_norm(12).num_groups == 4
    assert "norm=True" in repr(normed)


def test_decoder_norm_reaches_both_depth_networks() -> None:
    from dyna_geom.models import (
        DepthModelConfig,
        DynaDepthNet,
        DynaDepthNetConfig,
        SingleFrameDepthNet,
    )

    small = {"encoder_width": 8, "decoder_channels": (4, 4, 8, 8, 16), "decoder_norm": True}
    assert SingleFrameDepthNet(DepthModelConfig(**small)).decoder.norm
    assert DynaDepthNet(DynaDepthNetConfig(**small), 0.1, 100.0).decoder.norm
