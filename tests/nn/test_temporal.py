"""Tests of project_reference_points, TemporalCrossAttention and DeformableSelfAttention."""

from __future__ import annotations

import pytest
import torch

from dyna_geom.geometry import invert_pose, pose_from_axis_angle
from dyna_geom.nn.temporal import (
    DeformableSelfAttention,
    TemporalCrossAttention,
    project_reference_points,
)
from dyna_geom.warping import reproject, warp

H, W = 6, 10
K1 = torch.tensor([[[4.0, 0.0, 4.5], [0.0, 4.0, 2.5], [0.0, 0.0, 1.0]]], dtype=torch.float64)


def _shift_pose(du: float, dv: float, depth: float, fx: float = 4.0) -> torch.Tensor:
    """src_T_tgt translating so that a point at ``depth`` moves by (du, dv) pixels."""
    T = torch.eye(4, dtype=torch.float64)[None].clone()
    T[0, 0, 3] = du * depth / fx
    T[0, 1, 3] = dv * depth / fx
    return T


def _identity_attention(layer: TemporalCrossAttention) -> None:
    """Zero offsets, identity projections: the cross-attention reads F_s at the reference."""
    a = layer.attention
    C = layer.embed_dim
    with torch.no_grad():
        a.sampling_offsets.bias.zero_()
        for lin in (a.value_proj, a.output_proj, layer.fuse):
            lin.weight.copy_(torch.eye(C))
            lin.bias.zero_()


# ---------------------------------------------------------------- project_reference_points
def test_reference_points_are_reproject_in_unit_coords():
    g = torch.Generator().manual_seed(0)
    depth = torch.rand(2, 1, H, W, generator=g, dtype=torch.float64) * 3 + 2
    T = pose_from_axis_angle(
        torch.tensor([[0.01, -0.02, 0.03], [0.0, 0.05, 0.0]], dtype=torch.float64),
        torch.tensor([[0.2, 0.1, -0.1], [-0.3, 0.0, 0.2]], dtype=torch.float64),
    )
    K = K1.expand(2, 3, 3)
    unit, valid = project_reference_points(depth, T, K)
    uv, valid_ref = reproject(depth, T, K)
    assert unit.shape == (2, H * W, 2) and valid.shape == (2, 1, H, W)
    assert torch.equal(valid, valid_ref)
    expected = ((uv + 0.5) / torch.tensor([W, H], dtype=torch.float64).view(1, 2, 1, 1)).flatten(2)
    m = valid.flatten(1)
    torch.testing.assert_close(unit[m], expected.transpose(1, 2)[m], rtol=0, atol=1e-12)


def test_invalid_references_fall_back_to_own_pixel():
    T = torch.eye(4, dtype=torch.float64)[None].clone()
    T[0, 2, 3] = -10.0  # everything behind the source camera
    unit, valid = project_reference_points(torch.ones(1, 1, H, W, dtype=torch.float64), T, K1)
    assert not valid.any()
    v, u = divmod(13, W)
    torch.testing.assert_close(
        unit[0, 13], torch.tensor([(u + 0.5) / W, (v + 0.5) / H], dtype=torch.float64)
    )
    assert torch.isfinite(unit).all()


def test_reference_point_convention_one_pixel_shift():
    unit, valid = project_reference_points(
        torch.full((1, 1, H, W), 4.0, dtype=torch.float64), _shift_pose(1, 0, 4.0), K1
    )
    torch.testing.assert_close(unit[0, 0], torch.tensor([1.5 / W, 0.5 / H], dtype=torch.float64))
    assert valid[0, 0, 0, : W - 1].all() and not valid[0, 0, 0, W - 1]


def test_reference_points_detach():
    depth = torch.full((1, 1, H, W), 4.0, dtype=torch.float64, requires_grad=True)
    T = _shift_pose(0.5, 0.3, 4.0).requires_grad_(True)
    unit, _ = project_reference_points(depth, T, K1)
    unit.sum().backward()
    assert depth.grad is not None and depth.grad.abs().sum() > 0
    assert T.grad is not None and T.grad.abs().sum() > 0
    unit, _ = project_reference_points(depth, T, K1, detach=True)
    assert not unit.requires_grad


# ---------------------------------------------------------------- geometric behaviour
def test_cross_attention_retrieves_matching_features_exact_shift():
    """Source = target features seen from a camera 2 px right / 1 px down (made with warp).

    With the true depth the zero-offset attention reads exactly the target's feature on every
    valid pixel; with a wrong depth (shift 4 px / 2 px) it does not.
    """
    torch.manual_seed(0)
    C, depth_true = 8, 4.0
    feat_tgt = torch.randn(2, C, H, W, dtype=torch.float64)
    src_T_tgt = _shift_pose(2, 1, depth_true).expand(2, 4, 4)
    K = K1.expand(2, 3, 3)
    depth = torch.full((2, 1, H, W), depth_true, dtype=torch.float64)
    # the source view: F_s(q) = F_t(q - (2, 1)); inverse warp with the source depth (a
    # fronto-parallel plane has the same depth in both frames)
    feat_src, _ = warp(feat_tgt, depth, invert_pose(src_T_tgt), K, padding_mode="zeros")
    layer = TemporalCrossAttention(C, num_heads=2, num_points=3).double()
    _identity_attention(layer)
    query = feat_tgt.flatten(2).transpose(1, 2)
    fused, gate = layer.cross_attend(query, [feat_src], depth, [src_T_tgt], K)
    valid = gate[..., 0].bool()
    assert 0.5 < valid.float().mean() < 1.0  # some pixels leave the source view
    err = (fused - query).abs()[valid]
    assert err.max() < 1e-12
    fused_wrong, gate_w = layer.cross_attend(query, [feat_src], depth / 2, [src_T_tgt], K)
    both = valid & gate_w[..., 0].bool()
    assert (fused_wrong - query).abs()[both].mean() > 0.5


def _render_plane(K, n, c, R, t, f, height, width):
    """Target and source feature maps of the textured plane n.X = c (target frame)."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=torch.float64),
        torch.arange(width, dtype=torch.float64),
        indexing="ij",
    )
    rays = torch.linalg.inv(K[0]) @ torch.stack([u, v, torch.ones_like(u)]).reshape(3, -1)
    depth_t = c / (n @ rays)
    X_t = rays * depth_t
    n_s = R @ n
    c_s = c + n_s @ t
    X_s = rays * (c_s / (n_s @ rays))
    X_t_of_src = R.T @ (X_s - t[:, None])
    feat_t = f(X_t).reshape(1, -1, height, width)
    feat_s = f(X_t_of_src).reshape(1, -1, height, width)
    return depth_t.reshape(1, 1, height, width), feat_t, feat_s


FREQ = 1.0


def test_cross_attention_geometry_render_tilted_plane_general_pose():
    """Rendered scene (tilted plane, smooth 3D texture, rotation + translation)."""
    h, w = 48, 64
    K = torch.tensor([[[40.0, 0, 31.5], [0, 40.0, 23.5], [0, 0, 1]]], dtype=torch.float64)
    n = torch.tensor([0.0, -0.3, 1.0], dtype=torch.float64)
    aa = torch.tensor([[0.02, -0.03, 0.01]], dtype=torch.float64)
    tr = torch.tensor([[0.3, -0.1, 0.2]], dtype=torch.float64)
    src_T_tgt = pose_from_axis_angle(aa, tr)
    g = torch.Generator().manual_seed(1)
    A = torch.randn(8, 3, generator=g, dtype=torch.float64) * FREQ
    b = torch.rand(8, 1, generator=g, dtype=torch.float64) * 6

    def texture(X):
        return torch.sin(A @ X + b)

    depth, feat_t, feat_s = _render_plane(
        K, n, 5.0, src_T_tgt[0, :3, :3], src_T_tgt[0, :3, 3], texture, h, w
    )
    layer = TemporalCrossAttention(8, num_heads=2, num_points=2).double()
    _identity_attention(layer)
    query = feat_t.flatten(2).transpose(1, 2)

    def error(d):
        fused, gate = layer.cross_attend(query, [feat_s], d, [src_T_tgt], K)
        uv, _ = reproject(d, src_T_tgt, K)
        # pixels whose reference lies a full pixel inside the source map (no zero-padding)
        inner = (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
        m = inner.flatten(1) & gate[..., 0].bool()
        return (fused - query).abs()[m].mean().item(), m.float().mean().item()

    err_true, cover = error(depth)
    err_wrong, _ = error(depth * 0.6)
    assert cover > 0.6
    # bilinear interpolation error of a smooth texture only
    assert err_true < 5e-3, (err_true, err_wrong)
    assert err_wrong > 10 * err_true, (err_true, err_wrong)


# ---------------------------------------------------------------- the block
def _inputs(B=2, C=16, h=5, w=7, S=2, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    feat_tgt = torch.randn(B, C, h, w, generator=g, dtype=dtype)
    feats_src = [torch.randn(B, C, h, w, generator=g, dtype=dtype) for _ in range(S)]
    depth = torch.rand(B, 1, h, w, generator=g, dtype=dtype) * 4 + 3
    poses = [
        pose_from_axis_angle(
            torch.randn(B, 3, generator=g, dtype=dtype) * 0.02,
            torch.randn(B, 3, generator=g, dtype=dtype) * 0.3,
        )
        for _ in range(S)
    ]
    K = torch.tensor([[[5.0, 0, 3.0], [0, 5.0, 2.0], [0, 0, 1]]], dtype=dtype).expand(B, 3, 3)
    return feat_tgt, feats_src, depth, poses, K


@pytest.mark.parametrize("S", [0, 1, 2, 3])
def test_any_number_of_sources(S):
    layer = TemporalCrossAttention(16, num_heads=4, num_points=2).double()
    ft, fs, d, T, K = _inputs(S=S)
    out = layer(ft, fs, d, T, K)
    assert out.shape == ft.shape and torch.isfinite(out).all()
    if S == 0:
        assert torch.equal(out, ft)
    else:
        assert not torch.allclose(out, ft)


def test_gradients_reach_everything_unless_detached():
    ft, fs, d, T, K = _inputs(S=2)
    ft.requires_grad_(True)
    d.requires_grad_(True)
    for t in fs + T:
        t.requires_grad_(True)
    layer = TemporalCrossAttention(16, num_heads=4, num_points=2).double()
    layer(ft, fs, d, T, K).square().sum().backward()
    for name, t in [("feat_tgt", ft), ("depth", d), ("src0", fs[0]), ("pose0", T[0])]:
        assert t.grad is not None and torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0, name
    for name in ["sampling_offsets", "attention_weights", "value_proj", "output_proj"]:
        gr = getattr(layer.attention, name).weight.grad
        assert gr is not None and gr.abs().sum() > 0, name
    assert layer.fuse.weight.grad.abs().sum() > 0
    d.grad = None
    T[0].grad = None
    detached = TemporalCrossAttention(16, num_heads=4, num_points=2, detach_geometry=True).double()
    detached(ft, fs, d, T, K).sum().backward()
    assert d.grad is None and T[0].grad is None


def test_gradcheck_small():
    ft, fs, d, T, K = _inputs(B=1, C=4, h=3, w=4, S=1)
    layer = TemporalCrossAttention(4, num_heads=2, num_points=2, ffn_dim=8).double()
    d.requires_grad_(True)
    ft.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: layer(a, fs, b, T, K), (ft, d), atol=1e-6)


def test_invalid_references_give_finite_outputs_and_gradients():
    ft, fs, d, T, K = _inputs(S=2)
    behind = torch.eye(4, dtype=torch.float64).expand(2, 4, 4).clone()
    behind[:, 2, 3] = -100.0  # every reference behind the camera
    ft.requires_grad_(True)
    d.requires_grad_(True)
    layer = TemporalCrossAttention(16, num_heads=4, num_points=2).double()
    out = layer(ft, [fs[0]], d, [behind], K)
    torch.testing.assert_close(out, ft, rtol=0, atol=0)  # no valid source -> unchanged
    mixed = layer(ft, fs, d, [behind, T[1]], K)
    (out.sum() + mixed.sum()).backward()
    assert torch.isfinite(mixed).all()
    assert torch.isfinite(ft.grad).all() and torch.isfinite(d.grad).all()


def test_batch_consistency_and_no_mutation():
    ft, fs, d, T, K = _inputs(B=3, S=2)
    copies = [t.clone() for t in [ft, d, K, *fs, *T]]
    layer = TemporalCrossAttention(16, num_heads=4, num_points=2).double()
    out = layer(ft, fs, d, T, K)
    for b in range(3):
        sl = slice(b, b + 1)
        one = layer(ft[sl], [f[sl] for f in fs], d[sl], [t[sl] for t in T], K[sl])
        torch.testing.assert_close(out[sl], one, rtol=1e-10, atol=1e-10)
    for t, c in zip([ft, d, K, *fs, *T], copies):
        assert torch.equal(t, c)


def test_errors_name_the_argument():
    layer = TemporalCrossAttention(16, num_heads=4, num_points=2).double()
    ft, fs, d, T, K = _inputs(S=2)
    with pytest.raises(ValueError, match="one entry per source"):
        layer(ft, fs, d, T[:1], K)
    with pytest.raises(ValueError, match="feat_tgt"):
        layer(ft[:, :8], fs, d, T, K)
    with pytest.raises(ValueError, match=r"feats_src\[1\]"):
        layer(ft, [fs[0], fs[1][..., :-1]], d, T, K)
    with pytest.raises(ValueError, match="batch sizes differ"):
        layer(ft, fs, d[:1], T, K)
    with pytest.raises(ValueError, match=r"src_T_tgt\[0\]"):
        layer(ft, fs, d, [T[0][:, :3], T[1]], K)
    with pytest.raises(ValueError, match="K"):
        layer(ft, fs, d, T, K[:, :2])
    with pytest.raises(TypeError, match="lists"):
        layer(ft, fs[0], d, T, K)
    with pytest.raises(ValueError, match="depth_tgt"):
        project_reference_points(d[:, 0], T[0], K)


def test_autocast_bfloat16_is_finite():
    ft, fs, d, T, K = _inputs(B=1, C=16, S=1, dtype=torch.float32)
    layer = TemporalCrossAttention(16, num_heads=4, num_points=2)
    ref = layer(ft, fs, d, T, K)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = layer(ft, fs, d, T, K)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out.float(), ref, rtol=0.05, atol=0.05)


# ---------------------------------------------------------------- self-attention
def test_self_attention_zero_offsets_single_point_reads_own_pixel():
    torch.manual_seed(0)
    C = 8
    layer = DeformableSelfAttention(C, num_heads=2, num_points=1).double()
    with torch.no_grad():
        layer.attention.sampling_offsets.bias.zero_()
    feat = torch.randn(2, C, 4, 6, dtype=torch.float64)
    x = feat.flatten(2).transpose(1, 2)
    y = layer.norm1(x)
    attn = layer.attention.output_proj(layer.attention.value_proj(y))  # own pixel, exactly
    x = x + attn
    expected = (x + layer.ffn(layer.norm2(x))).transpose(1, 2).reshape(feat.shape)
    torch.testing.assert_close(layer(feat), expected, rtol=1e-12, atol=1e-12)


def test_self_attention_gradients_and_errors():
    layer = DeformableSelfAttention(8, num_heads=2, num_points=4)
    feat = torch.randn(1, 8, 5, 7, requires_grad=True)
    layer(feat).sum().backward()
    assert (
        torch.isfinite(feat.grad).all()
        and layer.attention.sampling_offsets.weight.grad.abs().sum() > 0
    )
    with pytest.raises(ValueError, match="feat"):
        layer(torch.randn(1, 4, 5, 7))


# ---------------------------------------------------------------- compile / ONNX
@pytest.mark.slow
def test_compile_matches_eager():
    torch.manual_seed(0)
    layer = TemporalCrossAttention(8, num_heads=2, num_points=2).eval()
    ft, fs, d, T, K = _inputs(B=1, C=8, h=4, w=5, S=1, dtype=torch.float32)
    eager = layer(ft, fs, d, T, K)
    compiled = torch.compile(layer, fullgraph=False, dynamic=False)
    torch.testing.assert_close(compiled(ft, fs, d, T, K), eager, rtol=1e-5, atol=1e-5)


class _TwoSources(torch.nn.Module):
    def __init__(self, layer: TemporalCrossAttention) -> None:
        super().__init__()
        self.layer = layer

    def forward(self, ft, fs0, fs1, d, T0, T1, K):
        return self.layer(ft, [fs0, fs1], d, [T0, T1], K)


@pytest.mark.slow
def test_onnx_export_matches_pytorch(tmp_path):
    ort = pytest.importorskip("onnxruntime", reason="onnxruntime is not installed")
    pytest.importorskip("onnxscript", reason="onnxscript (torch.onnx dynamo exporter) missing")
    torch.manual_seed(0)
    model = _TwoSources(TemporalCrossAttention(16, num_heads=4, num_points=2)).eval()
    ft, fs, d, T, K = _inputs(B=1, C=16, h=6, w=8, S=2, dtype=torch.float32)
    args = (ft, fs[0], fs[1], d, T[0], T[1], K.contiguous())
    path = tmp_path / "tca.onnx"
    with torch.no_grad():
        expected = model(*args)
        torch.onnx.export(model, args, str(path), opset_version=17, dynamo=True)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    names = [i.name for i in sess.get_inputs()]
    out = sess.run(None, {n: a.numpy() for n, a in zip(names, args)})[0]
    torch.testing.assert_close(torch.from_numpy(out), expected, rtol=1e-4, atol=1e-5)
    # and a different input through the same graph (no constants baked from the example)
    args2 = tuple(a * 1.01 if i in (0, 3) else a for i, a in enumerate(args))
    out2 = sess.run(None, {n: a.numpy() for n, a in zip(names, args2)})[0]
    with torch.no_grad():
        torch.testing.assert_close(torch.from_numpy(out2), model(*args2), rtol=1e-4, atol=1e-5)
