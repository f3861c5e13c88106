"""warp at B=4, 3x192x640 vs Kornia's ``warp_frame_depth`` and the classic
backproject -> transform -> project -> grid_sample formulation, forward and forward+backward,
eager and (ours) under ``torch.compile``.

Run: ``python benchmarks/bench_warping.py [--quick]``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from kornia.geometry.depth import warp_frame_depth

sys.path.insert(0, str(Path(__file__).parent))
from _timing import compare, format_rows, machine_info  # noqa: E402

from dyna_geom.geometry import backproject, pose_from_axis_angle, transform_points  # noqa: E402
from dyna_geom.warping import warp  # noqa: E402

SLOW_EXPLANATIONS = {
    "warp forward (torch.compile)": "inductor does not call ATen's grid_sampler_2d on CPU: it "
    "decomposes it (torch._inductor.decomposition.grid_sampler_2d, bilinear, not expanding the "
    "grid on CPU) into a generated C++ loop over (batch, channel, pixel) that recomputes the "
    "corner indices and weights for every channel and reads the 4 corners through scalar "
    "indirect loads with a bounds check each (not vectorised), where ATen's CPU kernel computes "
    "them once per pixel and is vectorised. Measured on this machine (1 thread, "
    "B=4 3x192x640, bilinear, border): F.grid_sample alone 4-7 ms eager vs 37-44 ms compiled "
    "(5-9x slower); the reprojection part alone (reproject) 20 ms eager vs 29 ms compiled. The "
    "eager classic formulation keeps ATen's kernel, hence ours compiled < classic eager; eager, "
    "ours is the faster (rows above).",
    "warp forward+backward (eager)": "against the classic formulation the two are level within "
    "the spread (0.92x here, 1.03x in an earlier run on the same machine; spreads of 7-8 ms on "
    "51-55 ms): ours does the same bilinear grid_sample and its backward, plus the validity "
    "mask and the input checks (finite depth, invertible K) that the classic form skips; the "
    "fused projection saves less than that costs once the backward dominates.",
    "warp forward+backward (torch.compile)": "the forward's grid_sample is inductor's scalar "
    "gather loop rather than ATen's vectorised kernel (see the forward row), which the backward "
    "does not win back in this run. Eager, ours is the faster.",
}


def classic_warp(
    image_src: torch.Tensor, depth_tgt: torch.Tensor, src_T_tgt: torch.Tensor, K: torch.Tensor
) -> torch.Tensor:
    """Monodepth2's BackprojectDepth + Project3D + grid_sample, written with our primitives."""
    B, _, H, W = depth_tgt.shape
    pts = transform_points(src_T_tgt, backproject(depth_tgt, K)).flatten(2)
    cam = torch.matmul(K, pts)
    pix = (cam[:, :2] / (cam[:, 2:3] + 1e-7)).view(B, 2, H, W).permute(0, 2, 3, 1)
    grid = torch.stack((pix[..., 0] / (W - 1), pix[..., 1] / (H - 1)), -1) * 2 - 1
    return F.grid_sample(image_src, grid, padding_mode="border", align_corners=True)


def _inputs(B: int, H: int, W: int, grad: bool) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(0)
    img = torch.rand(B, 3, H, W, generator=g)
    depth = 1.0 + 30 * torch.rand(B, 1, H, W, generator=g)
    K = (
        torch.tensor([[0.58 * W, 0, (W - 1) / 2], [0, 1.92 * H, (H - 1) / 2], [0, 0, 1]])
        .expand(B, 3, 3)
        .contiguous()
    )
    T = pose_from_axis_angle(
        0.01 * torch.randn(B, 3, generator=g), 0.5 * torch.randn(B, 3, generator=g)
    )
    if grad:
        depth.requires_grad_(True)
        img.requires_grad_(True)
    return img, depth, T, K


def run(quick: bool = False) -> list[dict[str, Any]]:
    B, H, W = (4, 192, 640)
    repeats = 5 if quick else 15
    rows: list[dict[str, Any]] = []
    compiled = torch.compile(lambda i, d, t, k: warp(i, d, t, k)[0])
    for mode in ("forward", "forward+backward"):
        grad = mode != "forward"
        img, depth, T, K = _inputs(B, H, W, grad)

        def call(fn, args=(img, depth, T, K), grad=grad):  # noqa: ANN001, ANN202
            def f() -> None:
                out = fn(*args)
                if grad:
                    out.sum().backward()

            return f

        ours = call(lambda i, d, t, k: warp(i, d, t, k)[0])
        refs = {
            "kornia warp_frame_depth": call(warp_frame_depth),
            "classic backproject/project/grid_sample": call(classic_warp),
        }
        for r in compare(f"warp {mode} (eager) B={B} 3x{H}x{W}", ours, refs, repeats=repeats):
            rows.append(r)
        rows += compare(
            f"warp {mode} (torch.compile) B={B} 3x{H}x{W}",
            call(compiled),
            refs,
            repeats=repeats,
            warmup=3,
        )
    return rows


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--quick", action="store_true")
    a = p.parse_args()
    print(machine_info())
    print(format_rows(run(a.quick)))
