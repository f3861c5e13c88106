"""Output shapes and parameter counts of every dyna_geom.nn layer at the paper's settings.

ResNet-50 encoder, M = 8 heads, K = P = 4 points, a 192x640 input, batch 1. The temporal
layers are listed at each pyramid level where a recipe may place them (the paper does not say
which); one source frame. Writes ``docs/layers.md``.

Run: ``python benchmarks/layer_table.py [--output docs/layers.md]``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from torch import nn

from dyna_geom.geometry import scale_intrinsics
from dyna_geom.nn import (
    CoarseDepthHead,
    DeformableSelfAttention,
    HRDepthDecoder,
    MotionNet,
    ResNetEncoder,
    TemporalCrossAttention,
    project_reference_points,
)

ROOT = Path(__file__).resolve().parent.parent
H, W, HEADS, POINTS = 192, 640, 8, 4


NOTES = """## Choices the paper leaves open (how dyna_geom.nn fills them)

- **Unit coordinates**: every sampling location is `(x, y)` in `[0, 1]` with the centre of
  pixel `u` at `(u + 0.5) / W` (`grid_sample(align_corners=False)`, zeros outside).
  `project_reference_points` returns `unit` `(B, h*w, 2)` (queries row-major) and `valid`
  `(B, 1, h, w)`; invalid references fall back to the query's own pixel centre.
- **Temporal cross-attention** (eq. 10): one `DeformableAttention` (one level) shared by the
  source frames, which are stacked along the batch; per-source outputs are zeroed where the
  reference is invalid, averaged over the valid sources and fused by a `Linear` (the paper's
  "linear projection"; the masked mean makes it work for any number of sources). Pre-norm block
  `x += g * Fuse(...)`, `x += g * FFN(LN(x))` with `g = 1` where some source is valid: a pixel
  seen by no source, and every pixel when no source is given, is returned unchanged. Queries
  are the LayerNorm'd target features without a positional encoding; values are the raw source
  features (projected). FFN hidden size defaults to `4 * embed_dim` (Deformable DETR: 1024 for
  256); at 1024/2048 channels this dominates the parameter count, pass `ffn_dim` to shrink it.
- **Self-attention refinement** (eq. 11): the same block with reference = own pixel, values =
  the LayerNorm'd features.
- **HR-Depth decoder**: HR-Depth's code ties node channels to ResNet-18; here node `X_ij`
  (`j >= 1`) has `num_ch_dec[i+1]` channels, which is HR-Depth layer-for-layer for ResNet-18
  and also runs on ResNet-50. Output: `{scale: disparity}` for scales 0..3, sigmoid.
- **MotionNet**: pose head = Monodepth2's PoseDecoder (x 0.01); pairs are fed in temporal
  order and the pose inverted for a source before the target (`source_before_target=True`).
  The motion-field head is a Monodepth2-style U-Net decoder to full resolution whose last 3x3
  convolution is zero-initialised (field exactly 0 at init, x 0.01 output scale).

Attention cost (time and peak memory against dense `scaled_dot_product_attention`) is measured
by `benchmarks/bench_attention.py` and published in `docs/benchmarks.md`.
"""


def params(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


def shape(t: torch.Tensor) -> str:
    return "x".join(str(s) for s in t.shape)


def build_rows() -> list[tuple[str, str, str, int]]:
    """(layer, input, output, parameters) rows."""
    torch.manual_seed(0)
    rows: list[tuple[str, str, str, int]] = []
    image = torch.rand(1, 3, H, W)
    K = torch.tensor([[[0.58 * W, 0, W / 2 - 0.5], [0, 1.92 * H, H / 2 - 0.5], [0, 0, 1.0]]])
    T = torch.eye(4)[None].clone()
    T[0, 2, 3] = -0.5
    with torch.no_grad():
        enc = ResNetEncoder(50).eval()
        feats = enc(image)
        stages = [("conv1+bn1", nn.ModuleList([enc.conv1, enc.bn1]))] + [
            (f"layer{i}", getattr(enc, f"layer{i}")) for i in range(1, 5)
        ]
        for (name, mod), f, s in zip(stages, feats, (2, 4, 8, 16, 32)):
            rows.append((f"ResNetEncoder(50).{name} (stride {s})", "", shape(f), params(mod)))
        rows.append(("ResNetEncoder(50) total", shape(image), "5 maps", params(enc)))
        for level in (2, 3, 4):
            f = feats[level]
            C, h, w = f.shape[1:]
            Kf = scale_intrinsics(K, w / W, h / H)
            head = CoarseDepthHead(C).eval()
            _, depth = head(f)
            rows.append(
                (
                    f"CoarseDepthHead({C}) @ stride {2 ** (level + 1)}",
                    shape(f),
                    f"disp, depth {shape(depth)}",
                    params(head),
                )
            )
            unit, valid = project_reference_points(depth, T, Kf)
            rows.append(
                (
                    "project_reference_points",
                    f"depth {shape(depth)}",
                    f"unit {shape(unit)}, valid {shape(valid)}",
                    0,
                )
            )
            tca = TemporalCrossAttention(C, HEADS, POINTS).eval()
            out = tca(f, [f.clone()], depth, [T], Kf)
            rows.append(
                (
                    f"TemporalCrossAttention({C}, M={HEADS}, K={POINTS})",
                    f"{shape(f)} + 1 source",
                    shape(out),
                    params(tca),
                )
            )
            rows.append(("  of which DeformableAttention", "", "", params(tca.attention)))
            rows.append(("  of which fusion Linear", "", "", params(tca.fuse)))
            rows.append(
                (
                    "  of which FFN (4C) + 2 LayerNorm",
                    "",
                    "",
                    params(tca.ffn) + params(tca.norm1) + params(tca.norm2),
                )
            )
            dsa = DeformableSelfAttention(C, HEADS, POINTS).eval()
            rows.append(
                (
                    f"DeformableSelfAttention({C}, M={HEADS}, K={POINTS})",
                    shape(out),
                    shape(dsa(out)),
                    params(dsa),
                )
            )
        dec = HRDepthDecoder(enc.num_channels).eval()
        disps = dec(feats)
        rows.append(
            (
                "HRDepthDecoder(ResNet-50 channels)",
                "5 maps",
                ", ".join(f"scale {k}: {shape(v)}" for k, v in disps.items()),
                params(dec),
            )
        )
        for layers in (18, 50):
            net = MotionNet(layers).eval()
            pose = net.pose(image, image)
            motion = net.motion_field(image, image)
            rows.append(
                (
                    f"MotionNet({layers}).encoder (pair input)",
                    f"2 x {shape(image)}",
                    "5 maps",
                    params(net.encoder),
                )
            )
            rows.append((f"MotionNet({layers}).pose", "", shape(pose), params(net.pose_head)))
            rows.append(
                (f"MotionNet({layers}).motion_field", "", shape(motion), params(net.motion_head))
            )
    return rows


def render(rows: list[tuple[str, str, str, int]]) -> str:
    lines = [
        "# dyna_geom.nn layers at the paper's settings",
        "",
        "Generated by `python benchmarks/layer_table.py` (do not edit by hand). ResNet-50 "
        f"encoder, M = {HEADS} heads, K = {POINTS} sampling points, input 1x3x{H}x{W}, one "
        "source frame. The paper does not say at which pyramid level the temporal layers sit, "
        "so they are listed at strides 8, 16 and 32 (their embed_dim is that level's channels). "
        "Parameter counts exclude buffers (BatchNorm statistics, normalisation constants); the "
        "encoder has no classifier `fc` (torchvision's ResNet-50 has 25,557,032 parameters "
        "with it, 23,508,032 without).",
        "",
        "| layer | input | output | parameters |",
        "|---|---|---|---:|",
    ]
    for name, inp, out, n in rows:
        lines.append(f"| {name} | {inp} | {out} | {n:,} |")
    lines += ["", NOTES]
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--output", default=str(ROOT / "docs" / "layers.md"))
    args = p.parse_args()
    text = render(build_rows())
    Path(args.output).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
