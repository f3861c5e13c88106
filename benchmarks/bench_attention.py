"""TemporalCrossAttention vs dense cross-attention over all source pixels.

Both are the same pre-norm transformer block (LayerNorm, attention, fusion projection, FFN),
C = 64, M = 8 heads, one source frame, B = 1, forward in inference mode; only the attention
differs: ours samples P = 4 points per head around the projected reference point
(cost ~ N * M * P), the dense one runs ``F.scaled_dot_product_attention`` of all N target
queries against all N source pixels (cost ~ N^2). Sizes 12x40, 24x80, 48x160 (the stride-16,
8, 4 feature maps of a 192x640 image).

Memory: on CUDA ``torch.cuda.max_memory_allocated`` of one forward (above what was allocated
before it); on CPU the peak of live tensor memory during one forward from ``torch.profiler``
memory records (see :func:`_profiler_peak_mb`). ``dense (math)`` forces the SDPA math backend, which
materialises the ``N x N`` attention matrix; PyTorch's default CPU/GPU backends (flash /
memory-efficient) stream it, so their memory stays linear while their time stays quadratic.

Run: ``python benchmarks/bench_attention.py [--quick] [--device cuda]``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

sys.path.insert(0, str(Path(__file__).parent))
from _timing import compare, format_rows, machine_info  # noqa: E402

from dyna_geom.nn import TemporalCrossAttention  # noqa: E402

SIZES = [(12, 40), (24, 80), (48, 160)]
C, HEADS, POINTS = 64, 8, 4

SLOW_EXPLANATIONS = {
    "12x40": "at 480 pixels the dense attention matrix is tiny (480 x 480) and one fused "
    "SDPA kernel beats ours, which pays for the reprojection, the offset/weight projections "
    "and one grid_sample per head; ours wins from 24x80 on and the gap grows with N.",
}


class DenseCrossAttention(nn.Module):
    """The same block with dense multi-head attention over every source pixel."""

    def __init__(self, embed_dim: int, num_heads: int) -> None:
        super().__init__()
        self.h = num_heads
        self.norm1 = nn.LayerNorm(embed_dim)
        self.q = nn.Linear(embed_dim, embed_dim)
        self.kv = nn.Linear(embed_dim, 2 * embed_dim)
        self.out = nn.Linear(embed_dim, embed_dim)
        self.fuse = nn.Linear(embed_dim, embed_dim)
        self.norm2 = nn.LayerNorm(embed_dim)
        self.ffn = nn.Sequential(
            nn.Linear(embed_dim, 4 * embed_dim), nn.GELU(), nn.Linear(4 * embed_dim, embed_dim)
        )

    def forward(self, feat_tgt: torch.Tensor, feat_src: torch.Tensor) -> torch.Tensor:
        B, Cc, h, w = feat_tgt.shape
        x = feat_tgt.flatten(2).transpose(1, 2)
        s = feat_src.flatten(2).transpose(1, 2)
        q = self.q(self.norm1(x)).view(B, -1, self.h, Cc // self.h).transpose(1, 2)
        k, v = self.kv(s).view(B, -1, 2, self.h, Cc // self.h).permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(B, -1, Cc)
        x = x + self.fuse(self.out(a))
        x = x + self.ffn(self.norm2(x))
        return x.transpose(1, 2).reshape(B, Cc, h, w)


def _inputs(h: int, w: int, device: str) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(0)
    feat_tgt = torch.randn(1, C, h, w, generator=g).to(device)
    feat_src = torch.randn(1, C, h, w, generator=g).to(device)
    depth = (5 + 20 * torch.rand(1, 1, h, w, generator=g)).to(device)
    T = torch.eye(4)[None].clone()
    T[0, 2, 3] = -0.8  # forward motion
    T[0, 0, 3] = 0.05
    K = torch.tensor([[[0.58 * w, 0, w / 2 - 0.5], [0, 1.92 * h, h / 2 - 0.5], [0, 0, 1.0]]])
    return feat_tgt, feat_src, depth, T.to(device), K.to(device)


def _build(kind: str, h: int, w: int, device: str):  # noqa: ANN202
    torch.manual_seed(0)
    feat_tgt, feat_src, depth, T, K = _inputs(h, w, device)
    if kind == "ours":
        m = TemporalCrossAttention(C, HEADS, POINTS).to(device).eval()
        return lambda: m(feat_tgt, [feat_src], depth, [T], K)
    d = DenseCrossAttention(C, HEADS).to(device).eval()
    if kind == "dense (math)":
        from torch.nn.attention import SDPBackend, sdpa_kernel

        def f() -> torch.Tensor:
            with sdpa_kernel(SDPBackend.MATH):
                return d(feat_tgt, feat_src)

        return f
    return lambda: d(feat_tgt, feat_src)


def peak_memory_mb(kind: str, h: int, w: int, device: str) -> float:
    """Peak memory of one forward (MiB); see the module docstring for the method."""
    if device == "cuda":
        fn = _build(kind, h, w, device)
        with torch.no_grad():
            fn()
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            base = torch.cuda.memory_allocated()
            fn()
            torch.cuda.synchronize()
        return (torch.cuda.max_memory_allocated() - base) / 2**20
    return _profiler_peak_mb(_build(kind, h, w, device))


def _profiler_peak_mb(fn) -> float:  # noqa: ANN001
    """Peak live CPU tensor memory of one ``fn()`` from ``torch.profiler`` memory records.

    Every operator's net allocation (``self_cpu_memory_usage``) and every free outside an
    operator (``[memory]`` events) is summed in end-time order; the maximum of the running sum
    is the peak at operator granularity (a buffer allocated and freed inside one operator is
    not seen).
    """
    from torch.profiler import ProfilerActivity, profile

    with torch.no_grad():
        fn()  # warm-up outside the profile
        with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
            fn()
    events = sorted(prof.events(), key=lambda e: e.time_range.end)
    cur = peak = 0
    for e in events:
        cur += e.self_cpu_memory_usage if e.name != "[memory]" else e.cpu_memory_usage
        peak = max(peak, cur)
    return peak / 2**20


def run(quick: bool = False, device: str = "cpu") -> list[dict[str, Any]]:
    sizes = SIZES[:2] if quick else SIZES
    repeats = 3 if quick else 7
    rows: list[dict[str, Any]] = []
    for h, w in sizes:
        ours, dense, dense_math = (
            _build(k, h, w, device) for k in ("ours", "dense", "dense (math)")
        )
        with torch.no_grad():
            out = compare(
                f"cross-attention {h}x{w} (N={h * w})",
                ours,
                {"dense SDPA": dense, "dense SDPA (math)": dense_math},
                repeats=repeats,
                warmup=1,
            )
        mem = {k: peak_memory_mb(k, h, w, device) for k in ("ours", "dense", "dense (math)")}
        for r, key in zip(out, ("dense", "dense (math)")):
            r["pixels"] = h * w
            r["ours_peak_mib"] = round(mem["ours"], 1)
            r["ref_peak_mib"] = round(mem[key], 1)
            r["device"] = device
        rows.extend(out)
    return rows


def growth(rows: list[dict[str, Any]], reference: str) -> list[str]:
    """Per x4 pixels: the factor by which time and memory grow (4 = linear, 16 = quadratic)."""
    rs = [r for r in rows if r["reference"] == reference]
    lines = []
    for a, b in zip(rs, rs[1:]):
        lines.append(
            f"N {a['pixels']} -> {b['pixels']}: ours time x{b['ours_ms'] / a['ours_ms']:.1f}, "
            f"{reference} time x{b['ref_ms'] / a['ref_ms']:.1f}; ours peak "
            f"x{b['ours_peak_mib'] / max(a['ours_peak_mib'], 1e-3):.1f}, {reference} peak "
            f"x{b['ref_peak_mib'] / max(a['ref_peak_mib'], 1e-3):.1f}"
        )
    return lines


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--threads", type=int, default=None)
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    rows = run(args.quick, args.device)
    print(machine_info())
    print(format_rows(rows))
    print()
    print("| N | reference | ours peak (MiB) | reference peak (MiB) |")
    print("|---|---|---|---|")
    for r in rows:
        print(f"| {r['pixels']} | {r['reference']} | {r['ours_peak_mib']} | {r['ref_peak_mib']} |")
    for ref in ("dense SDPA", "dense SDPA (math)"):
        for line in growth(rows, ref):
            print(line)


if __name__ == "__main__":
    main()
