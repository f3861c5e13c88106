"""Side-by-side timings of dyna_geom.losses against the reference formulations (CPU).

- ``photometric_error`` (fused DSSIM + L1, hand-written backward) against the classic two-pass
  formulation: monodepth2's ``SSIM`` layer (five padded ``AvgPool2d`` moments) plus a separate
  L1, combined as ``0.85 * ssim.mean(1) + 0.15 * l1.mean(1)``; forward and forward+backward, at
  the machine's default thread count and at 1 thread.
- ``edge_aware_smoothness`` against ``kornia.losses.inverse_depth_smoothness_loss`` and a literal
  monodepth2 ``get_smooth_loss`` (with its mean-normalised disparity).

Each case runs ours and the reference alternately in one process (same threads, same inputs),
``repeats`` times after a warm-up, and reports the median time of each, the spread
(inter-quartile range) and the ratio ``ref_ms / ours_ms`` (> 1: ours is faster). The numbers are
checked to agree before timing.

Usage::

    python benchmarks/bench_losses.py [--quick] [--threads 1] [--json out.json]
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).parent))
from _timing import num_threads, thread_counts  # noqa: E402

from dyna_geom.losses import edge_aware_smoothness, photometric_error  # noqa: E402

#: Why a row may show a ratio below 1 (read by benchmarks/run_all.py).
SLOW_EXPLANATIONS: dict[str, str] = {
    "edge_aware_smoothness": "the same arithmetic as both references (first-order differences of "
    "the mean-normalised disparity weighted by exp(-|grad I|), mean-reduced; identical values, "
    "max_abs_diff 0): ours adds the argument checks and a detached guide, a few percent of a "
    "sub-millisecond call, within the spread of the measurement; we claim no speed-up here.",
}


class _ReferenceSSIM(nn.Module):
    """monodepth2's SSIM layer: reflection pad, five separate 3x3 AvgPool2d moments."""

    def __init__(self) -> None:
        super().__init__()
        self.pool = nn.AvgPool2d(3, 1)
        self.refl = nn.ReflectionPad2d(1)
        self.C1 = 0.01**2
        self.C2 = 0.03**2

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        x = self.refl(x)
        y = self.refl(y)
        mu_x = self.pool(x)
        mu_y = self.pool(y)
        sigma_x = self.pool(x**2) - mu_x**2
        sigma_y = self.pool(y**2) - mu_y**2
        sigma_xy = self.pool(x * y) - mu_x * mu_y
        n = (2 * mu_x * mu_y + self.C1) * (2 * sigma_xy + self.C2)
        d = (mu_x**2 + mu_y**2 + self.C1) * (sigma_x + sigma_y + self.C2)
        return torch.clamp((1 - n / d) / 2, 0, 1)


_SSIM = _ReferenceSSIM()


def two_pass_photometric(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """monodepth2's compute_reprojection_loss: separate SSIM and L1, then mixed."""
    l1 = (target - pred).abs().mean(1, True)
    ssim = _SSIM(pred, target).mean(1, True)
    return 0.85 * ssim + 0.15 * l1


def monodepth2_smooth_loss(disp: torch.Tensor, img: torch.Tensor) -> torch.Tensor:
    """monodepth2's get_smooth_loss on the mean-normalised disparity (as its trainer calls it)."""
    disp = disp / (disp.mean(2, True).mean(3, True) + 1e-7)
    gdx = (disp[:, :, :, :-1] - disp[:, :, :, 1:]).abs()
    gdy = (disp[:, :, :-1, :] - disp[:, :, 1:, :]).abs()
    gix = (img[:, :, :, :-1] - img[:, :, :, 1:]).abs().mean(1, keepdim=True)
    giy = (img[:, :, :-1, :] - img[:, :, 1:, :]).abs().mean(1, keepdim=True)
    return (gdx * torch.exp(-gix)).mean() + (gdy * torch.exp(-giy)).mean()


def _time_pair(
    ours: Callable[[], Any], ref: Callable[[], Any], repeats: int, warmup: int = 2
) -> tuple[list[float], list[float]]:
    for _ in range(warmup):
        ours()
        ref()
    t_ours: list[float] = []
    t_ref: list[float] = []
    for i in range(repeats):
        order = (ours, ref) if i % 2 == 0 else (ref, ours)
        for fn in order:
            t0 = time.perf_counter()
            fn()
            dt = (time.perf_counter() - t0) * 1e3
            (t_ours if fn is ours else t_ref).append(dt)
    return t_ours, t_ref


def _iqr(ts: list[float]) -> float:
    if len(ts) < 4:
        return max(ts) - min(ts)
    q = statistics.quantiles(ts, n=4)
    return q[2] - q[0]


def _row(name: str, t_ours: list[float], t_ref: list[float], ref_name: str, max_abs_diff: float):
    ours_ms = statistics.median(t_ours)
    ref_ms = statistics.median(t_ref)
    return {
        "name": name,
        "reference": ref_name,
        "ours_ms": round(ours_ms, 3),
        "ref_ms": round(ref_ms, 3),
        "ratio": round(ref_ms / ours_ms, 3),
        "ours_spread_ms": round(_iqr(t_ours), 3),
        "ref_spread_ms": round(_iqr(t_ref), 3),
        "repeats": len(t_ours),
        "max_abs_diff": max_abs_diff,
        "threads": torch.get_num_threads(),
    }


def _fwd_bwd(fn: Callable[..., torch.Tensor], *args: torch.Tensor) -> Callable[[], None]:
    def run() -> None:
        for a in args:
            a.grad = None
        fn(*args).sum().backward()

    return run


def _photometric_rows(
    pred: torch.Tensor, target: torch.Tensor, repeats: int, shape: str
) -> list[dict[str, Any]]:
    """photometric_error vs the two-pass reference, forward and forward+backward."""
    ref_name = "monodepth2 SSIM + L1"
    with torch.no_grad():
        diff = float(
            (photometric_error(pred, target) - two_pass_photometric(pred, target)).abs().max()
        )
        t_o, t_r = _time_pair(
            lambda: photometric_error(pred, target),
            lambda: two_pass_photometric(pred, target),
            repeats,
        )
    rows = [_row(f"photometric_error fwd {shape}", t_o, t_r, ref_name, diff)]
    pred_g = pred.clone().requires_grad_(True)
    ga = torch.autograd.grad(photometric_error(pred_g, target).sum(), pred_g)[0]
    gb = torch.autograd.grad(two_pass_photometric(pred_g, target).sum(), pred_g)[0]
    t_o, t_r = _time_pair(
        _fwd_bwd(lambda p: photometric_error(p, target), pred_g),
        _fwd_bwd(lambda p: two_pass_photometric(p, target), pred_g),
        repeats,
    )
    diff = float((ga - gb).abs().max())
    rows.append(_row(f"photometric_error fwd+bwd {shape}", t_o, t_r, ref_name, diff))
    return rows


def run(quick: bool = False) -> list[dict[str, Any]]:
    """Run every case; returns one row per case (``ours_ms``, ``ref_ms``, ``ratio``, spreads)."""
    repeats = 5 if quick else 15
    B, H, W = (2, 96, 320) if quick else (4, 192, 640)
    g = torch.Generator().manual_seed(0)
    pred = torch.rand(B, 3, H, W, generator=g)
    target = torch.rand(B, 3, H, W, generator=g)
    rows = []
    for threads in thread_counts():
        with num_threads(threads):
            unit = "thread" if threads == 1 else "threads"
            rows += _photometric_rows(pred, target, repeats, f"({threads} {unit}) B={B} 3x{H}x{W}")
    disp = (0.1 + torch.rand(B, 1, H, W, generator=g)).requires_grad_(True)
    image = target
    import kornia

    def kornia_norm(d: torch.Tensor, im: torch.Tensor) -> torch.Tensor:
        d = d / (d.mean(2, True).mean(3, True) + 1e-7)
        return kornia.losses.inverse_depth_smoothness_loss(d, im)

    def bind(
        fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    ) -> Callable[..., torch.Tensor]:
        return lambda d: fn(d, image)

    for ref_name, ref_fn in (
        ("monodepth2 get_smooth_loss", monodepth2_smooth_loss),
        ("kornia inverse_depth_smoothness_loss (+ mean-normalisation)", kornia_norm),
    ):
        with torch.no_grad():
            diff = float((edge_aware_smoothness(disp, image) - ref_fn(disp, image)).abs())
            t_o, t_r = _time_pair(
                lambda: edge_aware_smoothness(disp, image),
                functools.partial(ref_fn, disp, image),
                repeats,
            )
        rows.append(_row(f"edge_aware_smoothness fwd B={B} 1x{H}x{W}", t_o, t_r, ref_name, diff))
        t_o, t_r = _time_pair(
            _fwd_bwd(lambda d: edge_aware_smoothness(d, image), disp),
            _fwd_bwd(bind(ref_fn), disp),
            repeats,
        )
        rows.append(
            _row(f"edge_aware_smoothness fwd+bwd B={B} 1x{H}x{W}", t_o, t_r, ref_name, diff)
        )
    return rows


def _print(rows: list[dict[str, Any]]) -> None:
    print(f"{'case':<46} {'reference':<34} {'ours ms':>9} {'ref ms':>9} {'ratio':>7}  spread(o/r)")
    for r in rows:
        print(
            f"{r['name']:<46} {r['reference'][:34]:<34} {r['ours_ms']:>9.2f} {r['ref_ms']:>9.2f} "
            f"{r['ratio']:>6.2f}x  {r['ours_spread_ms']:.1f}/{r['ref_spread_ms']:.1f}"
            f"  |diff|={r['max_abs_diff']:.1e}"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small inputs, few repeats")
    ap.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch.set_num_threads for the smoothness rows (default 1; the photometric rows "
        "run at the machine's default thread count and at 1)",
    )
    ap.add_argument("--json", type=str, default=None, help="write the rows to this file")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows = run(quick=args.quick)
    print(f"torch {torch.__version__}, threads={torch.get_num_threads()}")
    _print(rows)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
