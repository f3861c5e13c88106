"""Tests of the deformable attention core and module.

Parity reference: a plain Python loop over batch, queries, heads, levels and points that
samples bilinearly by hand (pixel centre (u + 0.5) / W, zeros outside) - the formulation of
Deformable DETR's ``ms_deform_attn_core_pytorch`` written without grid_sample. float64,
tolerance 1e-12.
"""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dyna_geom.nn.attention import DeformableAttention, deformable_attention

SHAPES = [(4, 6), (3, 5), (2, 2)]  # several levels, H != W


def _bilinear_by_hand(img: torch.Tensor, x: float, y: float) -> torch.Tensor:
    """img (D, H, W); (x, y) unit coords; zeros outside; align_corners=False."""
    D, H, W = img.shape
    px, py = x * W - 0.5, y * H - 0.5
    x0, y0 = math.floor(px), math.floor(py)
    out = torch.zeros(D, dtype=img.dtype)
    for dy in (0, 1):
        for dx in (0, 1):
            xi, yi = x0 + dx, y0 + dy
            wx = (px - x0) if dx else (1 - (px - x0))
            wy = (py - y0) if dy else (1 - (py - y0))
            if 0 <= xi < W and 0 <= yi < H:
                out += wx * wy * img[:, yi, xi]
    return out


def _reference_loop(value, shapes, loc, attn):
    B, _, M, D = value.shape
    _, N, _, L, P, _ = loc.shape
    starts = [0]
    for h, w in shapes:
        starts.append(starts[-1] + h * w)
    out = torch.zeros(B, N, M * D, dtype=value.dtype)
    for b in range(B):
        for n in range(N):
            for m in range(M):
                acc = torch.zeros(D, dtype=value.dtype)
                for lvl, (h, w) in enumerate(shapes):
                    img = value[b, starts[lvl] : starts[lvl + 1], m].T.reshape(D, h, w)
                    for p in range(P):
                        x, y = loc[b, n, m, lvl, p].tolist()
                        acc += attn[b, n, m, lvl, p] * _bilinear_by_hand(img, x, y)
                out[b, n, m * D : (m + 1) * D] = acc
    return out


def _random_inputs(B=2, N=5, M=2, D=3, P=3, shapes=SHAPES, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    S = sum(h * w for h, w in shapes)
    value = torch.randn(B, S, M, D, generator=g, dtype=dtype)
    # include locations outside [0, 1] to exercise the zero padding
    loc = torch.rand(B, N, M, len(shapes), P, 2, generator=g, dtype=dtype) * 1.4 - 0.2
    attn = torch.rand(B, N, M, len(shapes), P, generator=g, dtype=dtype)
    attn = attn / attn.sum((-1, -2), keepdim=True)
    return value, loc, attn


def test_core_matches_hand_loop_multilevel():
    value, loc, attn = _random_inputs()
    out = deformable_attention(value, SHAPES, loc, attn)
    ref = _reference_loop(value, SHAPES, loc, attn)
    assert out.shape == (2, 5, 6)
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)


def test_core_accepts_long_tensor_shapes():
    value, loc, attn = _random_inputs()
    a = deformable_attention(value, SHAPES, loc, attn)
    b = deformable_attention(value, torch.tensor(SHAPES), loc, attn)
    torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_pixel_centre_returns_pixel_value_exactly():
    H, W = 3, 5
    value = torch.randn(1, H * W, 1, 2, dtype=torch.float64)
    img = value[0, :, 0].T.reshape(2, H, W)
    for v in range(H):
        for u in range(W):
            loc = torch.tensor([(u + 0.5) / W, (v + 0.5) / H], dtype=torch.float64)
            out = deformable_attention(
                value, [(H, W)], loc.view(1, 1, 1, 1, 1, 2), torch.ones(1, 1, 1, 1, 1).double()
            )
            torch.testing.assert_close(out[0, 0], img[:, v, u], rtol=0, atol=1e-15)


def test_plus_one_pixel_shift_by_hand():
    # Convention pin: moving the reference by 1/W in x moves the sample one column right.
    value = torch.tensor([[0.0, 10.0, 20.0]], dtype=torch.float64).view(1, 3, 1, 1)
    loc0 = torch.tensor([0.5 / 3, 0.5], dtype=torch.float64)
    for k, expected in enumerate([0.0, 10.0, 20.0]):
        loc = (loc0 + torch.tensor([k / 3, 0.0], dtype=torch.float64)).view(1, 1, 1, 1, 1, 2)
        out = deformable_attention(value, [(1, 3)], loc, torch.ones(1, 1, 1, 1, 1).double())
        assert out.item() == pytest.approx(expected, abs=1e-12)
    # half way between columns 0 and 1 -> mean; the left border fades to 0 half a pixel out
    loc = torch.tensor([1.0 / 3, 0.5], dtype=torch.float64).view(1, 1, 1, 1, 1, 2)
    assert deformable_attention(
        value, [(1, 3)], loc, torch.ones(1, 1, 1, 1, 1).double()
    ).item() == pytest.approx(5.0)
    loc = torch.tensor([0.0, 0.5]).double().view(1, 1, 1, 1, 1, 2)
    value2 = value + 4.0
    assert deformable_attention(
        value2, [(1, 3)], loc, torch.ones(1, 1, 1, 1, 1).double()
    ).item() == pytest.approx(2.0)


def test_module_zero_offsets_single_point_is_bilinear_sample_of_projected_value():
    torch.manual_seed(0)
    C, H, W = 8, 5, 7
    attn = DeformableAttention(C, num_heads=2, num_levels=1, num_points=1).double()
    with torch.no_grad():
        attn.sampling_offsets.bias.zero_()
    query = torch.randn(2, 4, C, dtype=torch.float64)
    ref = torch.rand(2, 4, 1, 2, dtype=torch.float64)
    value = torch.randn(2, H * W, C, dtype=torch.float64)
    out = attn(query, ref, value, [(H, W)])
    proj = attn.value_proj(value).transpose(1, 2).reshape(2, C, H, W)
    grid = (2 * ref - 1).view(2, 4, 1, 2)
    sampled = torch.nn.functional.grid_sample(proj, grid, align_corners=False)[..., 0]
    expected = attn.output_proj(sampled.transpose(1, 2))
    torch.testing.assert_close(out, expected, rtol=1e-12, atol=1e-12)


def test_module_init_matches_deformable_detr():
    M, L, P = 8, 2, 4
    attn = DeformableAttention(32, num_heads=M, num_levels=L, num_points=P)
    assert torch.all(attn.sampling_offsets.weight == 0)
    assert torch.all(attn.attention_weights.weight == 0)
    assert torch.all(attn.attention_weights.bias == 0)
    bias = attn.sampling_offsets.bias.view(M, L, P, 2)
    for m in range(M):
        d = bias[m, 0, 0]
        assert d.abs().max().item() == pytest.approx(1.0)  # max-norm 1 at the first point
        angle = math.atan2(d[1].item(), d[0].item()) % (2 * math.pi)
        assert angle == pytest.approx(2 * math.pi * m / M, abs=1e-6)
        for p in range(P):
            torch.testing.assert_close(bias[m, 1, p], bias[m, 0, 0] * (p + 1))
    # uniform attention at init
    _, w = attn.sampling(torch.randn(1, 3, 32), torch.rand(1, 3, L, 2), [(4, 4), (2, 2)])
    torch.testing.assert_close(w, torch.full_like(w, 1 / (L * P)))
    assert "num_points=4" in repr(attn)


def test_module_offsets_are_in_pixels_of_each_level():
    attn = DeformableAttention(4, num_heads=1, num_levels=2, num_points=1)
    with torch.no_grad():
        attn.sampling_offsets.bias.copy_(torch.tensor([1.0, 2.0, 1.0, 2.0]))
    ref = torch.full((1, 1, 2, 2), 0.5)
    loc, _ = attn.sampling(torch.zeros(1, 1, 4), ref, [(4, 8), (2, 4)])
    torch.testing.assert_close(loc[0, 0, 0, 0, 0], torch.tensor([0.5 + 1 / 8, 0.5 + 2 / 4]))
    torch.testing.assert_close(loc[0, 0, 0, 1, 0], torch.tensor([0.5 + 1 / 4, 0.5 + 2 / 2]))


def test_gradients_reach_offsets_weights_values():
    value, loc, attn = _random_inputs(B=1, N=3, M=2, D=2, P=2, shapes=[(3, 4), (2, 3)])
    loc = (loc * 0.8 + 0.1).clamp(0.05, 0.95)  # generic positions, off the lattice
    value.requires_grad_(True)
    loc.requires_grad_(True)
    attn.requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda v, s, a: deformable_attention(v, [(3, 4), (2, 3)], s, a),
        (value, loc, attn),
        eps=1e-6,
        atol=1e-6,
    )


def test_module_gradients_reach_parameters():
    attn = DeformableAttention(8, num_heads=2, num_levels=1, num_points=2)
    out = attn(torch.randn(1, 6, 8), torch.rand(1, 6, 1, 2), torch.randn(1, 12, 8), [(3, 4)])
    out.square().sum().backward()
    for name in ["sampling_offsets", "attention_weights", "value_proj", "output_proj"]:
        g = getattr(attn, name).weight.grad
        assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0, name


def test_batch_consistency_and_no_mutation():
    value, loc, attn = _random_inputs(B=3)
    copies = [t.clone() for t in (value, loc, attn)]
    out = deformable_attention(value, SHAPES, loc, attn)
    for b in range(3):
        one = deformable_attention(value[b : b + 1], SHAPES, loc[b : b + 1], attn[b : b + 1])
        torch.testing.assert_close(out[b : b + 1], one, rtol=1e-12, atol=1e-12)
    for t, c in zip((value, loc, attn), copies):
        assert torch.equal(t, c)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dtypes_kept(dtype):
    value, loc, attn = _random_inputs(dtype=dtype)
    assert deformable_attention(value, SHAPES, loc, attn).dtype == dtype


def test_autocast_computes_in_float32():
    value, loc, attn = _random_inputs(dtype=torch.float32)
    ref = deformable_attention(value, SHAPES, loc, attn)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = deformable_attention(value, SHAPES, loc, attn)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, ref)
    half = deformable_attention(value.bfloat16(), SHAPES, loc.bfloat16(), attn.bfloat16())
    assert half.dtype == torch.bfloat16


def test_value_valid_and_reference_valid_masks():
    attn = DeformableAttention(4, num_heads=1, num_levels=2, num_points=2)
    q, ref, val = torch.randn(1, 3, 4), torch.rand(1, 3, 2, 2), torch.randn(1, 12 + 4, 4)
    shapes = [(3, 4), (2, 2)]
    none_valid = attn(q, ref, val, shapes, reference_valid=torch.zeros(1, 3, 2, dtype=torch.bool))
    torch.testing.assert_close(none_valid, attn.output_proj.bias.expand(1, 3, 4))
    no_values = attn(q, ref, val, shapes, value_valid=torch.zeros(1, 16, dtype=torch.bool))
    torch.testing.assert_close(no_values, none_valid)


def test_errors_name_the_argument():
    value, loc, attn = _random_inputs()
    with pytest.raises(ValueError, match="value.shape\\[1\\]"):
        deformable_attention(value[:, 1:], SHAPES, loc, attn)
    with pytest.raises(ValueError, match="sampling_locations"):
        deformable_attention(value, SHAPES, loc[..., 0], attn)
    with pytest.raises(ValueError, match="sampling_locations"):
        deformable_attention(value, SHAPES[:2], loc, attn)
    with pytest.raises(ValueError, match="attention_weights"):
        deformable_attention(value, SHAPES, loc, attn[:, :2])
    with pytest.raises(ValueError, match="spatial_shapes"):
        deformable_attention(value, [], loc, attn)
    with pytest.raises(TypeError, match="value"):
        deformable_attention(value.numpy(), SHAPES, loc, attn)  # type: ignore[arg-type]
    m = DeformableAttention(8, num_heads=2)
    with pytest.raises(ValueError, match="query"):
        m(torch.randn(1, 3, 7), torch.rand(1, 3, 1, 2), torch.randn(1, 4, 8), [(2, 2)])
    with pytest.raises(ValueError, match="reference_points"):
        m(torch.randn(1, 3, 8), torch.rand(1, 2, 1, 2), torch.randn(1, 4, 8), [(2, 2)])
    with pytest.raises(ValueError, match="value"):
        m(torch.randn(1, 3, 8), torch.rand(1, 3, 1, 2), torch.randn(1, 5, 8), [(2, 2)])
    with pytest.raises(ValueError, match="embed_dim"):
        DeformableAttention(10, num_heads=3)


def test_far_away_and_infinite_locations_read_zero():
    value, loc, attn = _random_inputs(B=1, N=2, shapes=[(3, 4)])
    loc = loc.clone()
    loc[0, 0] = 1e12
    loc[0, 1] = float("-inf")
    loc.requires_grad_(True)
    out = deformable_attention(value, [(3, 4)], loc, attn)
    assert torch.equal(out, torch.zeros_like(out))
    out.sum().backward()
    assert torch.isfinite(loc.grad).all()


@settings(max_examples=12, deadline=None)
@given(
    shapes=st.lists(st.tuples(st.integers(1, 5), st.integers(1, 5)), min_size=1, max_size=3),
    M=st.integers(1, 3),
    D=st.integers(1, 3),
    P=st.integers(1, 3),
    B=st.integers(1, 2),
    N=st.integers(1, 4),
    seed=st.integers(0, 2**16),
)
def test_core_matches_hand_loop_property(shapes, M, D, P, B, N, seed):
    """Random level sizes (including 1-pixel levels) and head/point counts."""
    value, loc, attn = _random_inputs(B=B, N=N, M=M, D=D, P=P, shapes=shapes, seed=seed)
    out = deformable_attention(value, shapes, loc, attn)
    torch.testing.assert_close(
        out, _reference_loop(value, shapes, loc, attn), rtol=1e-12, atol=1e-12
    )
