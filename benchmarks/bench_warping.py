"""warp at B=4, 3x192x640 against monodepth2's formulation with its pixel grid precomputed
(BackprojectDepth + Project3D + grid_sample, the reference), at the machine's default thread
count and at 1 thread; and against Kornia's ``warp_frame_depth`` and the classic backproject ->
transform -> project -> grid_sample formulation, eager and (ours) under ``torch.compile``.

Forward and forward+backward (gradients for the depth and the pose, as in training; the
source image needs none). "ours" runs with the value checks on (the default); one row per
thread count shows it with ``dyna_geom.set_checks(False)``. The outputs are checked to agree
on the valid pixels before timing (``max_abs_diff``); ``speedup_paired`` is the median of the
per-repeat ratios (the two run back to back in each repeat), steadier than the ratio of the
medians on a shared machine.

Run: ``python benchmarks/bench_warping.py [--quick]``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from kornia.geometry.depth import warp_frame_depth

sys.path.insert(0, str(Path(__file__).parent))
from _timing import compare, format_rows, machine_info, num_threads, thread_counts  # noqa: E402

import dyna_geom  # noqa: E402
from dyna_geom.geometry import backproject, pose_from_axis_angle, transform_points  # noqa: E402
from dyna_geom.warping import warp  # noqa: E402

MONODEPTH2 = "monodepth2 BackprojectDepth/Project3D (grid precomputed)"

SLOW_EXPLANATIONS = {
    "thread": "the reference computes no validity mask and runs no value checks; ours spends 3 "
    "of its 8 full-image passes on the mask and, with the checks on, one reduction on them (the "
    "checks-off rows). With one thread per core on a 2-core machine whose other core is busy, "
    "every parallel op also waits for the descheduled thread, so the time follows the number of "
    "parallel ops rather than the work: ours 9 with the checks (8 without), the reference 11, "
    "and the ratio drifts towards 1; the 1-thread rows show the work.",
    "warp forward (torch.compile)": "inductor does not call ATen's grid_sampler_2d on CPU: it "
    "decomposes it (torch._inductor.decomposition.grid_sampler_2d, bilinear, not expanding the "
    "grid on CPU) into a generated C++ loop over (batch, channel, pixel) that recomputes the "
    "corner indices and weights for every channel and reads the 4 corners through scalar "
    "indirect loads with a bounds check each (not vectorised), where ATen's CPU kernel computes "
    "them once per pixel and is vectorised. Measured on this machine (1 thread, "
    "B=4 3x192x640, bilinear, border): F.grid_sample alone 4-7 ms eager vs 37-44 ms compiled "
    "(5-9x slower); the reprojection part alone (reproject) 20 ms eager vs 29 ms compiled. The "
    "eager references keep ATen's kernel, hence ours compiled < the references eager; eager, "
    "ours is the faster (rows above).",
    "warp forward+backward (torch.compile)": "the forward's grid_sample is inductor's scalar "
    "gather loop rather than ATen's vectorised kernel (see the forward row), which the backward "
    "does not win back. Eager, ours is the faster.",
}


class BackprojectDepth:
    """monodepth2's ``BackprojectDepth``, written from its formula: the homogeneous pixel grid
    ``[u v 1]`` ``(B, 3, H*W)`` and a row of ones are built once; per call
    ``X = D * (K^-1[:3, :3] [u v 1])``, returned as homogeneous ``(B, 4, H*W)`` points."""

    def __init__(self, batch: int, height: int, width: int) -> None:
        v, u = torch.meshgrid(
            torch.arange(height, dtype=torch.float32),
            torch.arange(width, dtype=torch.float32),
            indexing="ij",
        )
        ones = torch.ones(height * width)
        pix = torch.stack((u.reshape(-1), v.reshape(-1), ones), 0)
        self.pix_coords = pix.unsqueeze(0).repeat(batch, 1, 1)
        self.ones = torch.ones(batch, 1, height * width)

    def __call__(self, depth: torch.Tensor, inv_K: torch.Tensor) -> torch.Tensor:
        cam_points = torch.matmul(inv_K[:, :3, :3], self.pix_coords)
        cam_points = depth.view(depth.shape[0], 1, -1) * cam_points
        return torch.cat([cam_points, self.ones], 1)


class Project3D:
    """monodepth2's ``Project3D``, written from its formula: ``P = (K T)[:3]``, ``pix = (P X)_xy
    / ((P X)_z + eps)`` with ``eps = 1e-7``, normalised to ``[-1, 1]`` by ``W - 1`` and ``H - 1``
    (``align_corners=True``); returns the ``(B, H, W, 2)`` sampling grid."""

    def __init__(self, batch: int, height: int, width: int, eps: float = 1e-7) -> None:
        self.batch, self.height, self.width, self.eps = batch, height, width, eps

    def __call__(self, points: torch.Tensor, K: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
        P = torch.matmul(K, T)[:, :3, :]
        cam_points = torch.matmul(P, points)
        pix = cam_points[:, :2, :] / (cam_points[:, 2, :].unsqueeze(1) + self.eps)
        pix = pix.view(self.batch, 2, self.height, self.width).permute(0, 2, 3, 1)
        pix[..., 0] /= self.width - 1
        pix[..., 1] /= self.height - 1
        return (pix - 0.5) * 2


def monodepth2_warp(
    backproject_depth: BackprojectDepth,
    project_3d: Project3D,
    K4: torch.Tensor,
    inv_K4: torch.Tensor,
) -> Callable[..., torch.Tensor]:
    """The reference warp ``(image, depth, T) -> image`` with 4x4 ``K`` and ``K^-1`` given, as
    monodepth2's data loader provides them."""

    def fn(
        image: torch.Tensor, depth: torch.Tensor, T: torch.Tensor, K: torch.Tensor
    ) -> torch.Tensor:
        grid = project_3d(backproject_depth(depth, inv_K4), K4, T)
        return F.grid_sample(image, grid, padding_mode="border", align_corners=True)

    return fn


def classic_warp(
    image_src: torch.Tensor, depth_tgt: torch.Tensor, src_T_tgt: torch.Tensor, K: torch.Tensor
) -> torch.Tensor:
    """Backproject + transform + project + grid_sample, written with our public primitives."""
    B, _, H, W = depth_tgt.shape
    pts = transform_points(src_T_tgt, backproject(depth_tgt, K)).flatten(2)
    cam = torch.matmul(K, pts)
    pix = (cam[:, :2] / (cam[:, 2:3] + 1e-7)).view(B, 2, H, W).permute(0, 2, 3, 1)
    grid = torch.stack((pix[..., 0] / (W - 1), pix[..., 1] / (H - 1)), -1) * 2 - 1
    return F.grid_sample(image_src, grid, padding_mode="border", align_corners=True)


def _inputs(B: int, H: int, W: int) -> tuple[torch.Tensor, ...]:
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
    return img, depth, T, K


def _caller(fn: Callable[..., torch.Tensor], args: tuple[torch.Tensor, ...], grad: bool):
    """``fn(*args)`` (and its backward into the depth and the pose when ``grad``)."""
    img, depth, T, K = args
    if grad:
        depth = depth.clone().requires_grad_(True)
        T = T.clone().requires_grad_(True)

    def f() -> None:
        out = fn(img, depth, T, K)
        if grad:
            depth.grad = T.grad = None
            out.sum().backward()

    return f


def _max_diff_on_valid(ref: Callable[..., torch.Tensor], args: tuple[torch.Tensor, ...]) -> float:
    with torch.no_grad():
        out, valid = warp(*args)
        return float((out - ref(*args)).abs()[valid.expand_as(out)].max())


def _ours(checks: bool) -> Callable[..., torch.Tensor]:
    def fn(*a: torch.Tensor) -> torch.Tensor:
        with dyna_geom.set_checks(checks):
            return warp(*a)[0]

    return fn


def _against_monodepth2(B: int, H: int, W: int, repeats: int) -> list[dict[str, Any]]:
    """ours vs the precomputed-grid monodepth2 warp, at the default threads and at 1 thread."""
    args = _inputs(B, H, W)
    K4 = torch.eye(4).repeat(B, 1, 1)
    K4[:, :3, :3] = args[3]
    md2 = monodepth2_warp(BackprojectDepth(B, H, W), Project3D(B, H, W), K4, torch.linalg.inv(K4))
    diff = _max_diff_on_valid(md2, args)
    rows: list[dict[str, Any]] = []
    for threads in thread_counts():
        unit = "thread" if threads == 1 else "threads"
        with num_threads(threads):
            for mode, grad in (("forward", False), ("forward+backward", True)):
                case = f"warp {mode} (eager, {threads} {unit}) B={B} 3x{H}x{W}"
                refs = {MONODEPTH2: _caller(md2, args, grad)}
                for checks in (True, False):
                    name = case if checks else case.replace("eager", "eager, checks off")
                    ours = _caller(_ours(checks), args, grad)
                    for r in compare(name, ours, refs, repeats, paired=True):
                        r.update(threads=threads, max_abs_diff=diff)
                        rows.append(r)
    return rows


def run(quick: bool = False) -> list[dict[str, Any]]:
    B, H, W = (4, 192, 640)
    repeats = 7 if quick else 21
    rows = _against_monodepth2(B, H, W, 2 * repeats - 1)  # the headline rows: more repeats
    args = _inputs(B, H, W)
    compiled = torch.compile(lambda i, d, t, k: warp(i, d, t, k)[0])
    refs_fns = {
        "kornia warp_frame_depth": warp_frame_depth,
        "classic backproject/project/grid_sample": classic_warp,
    }
    for mode, grad in (("forward", False), ("forward+backward", True)):
        refs = {k: _caller(fn, args, grad) for k, fn in refs_fns.items()}
        for label, ours, warmup in (("eager", _ours(True), 2), ("torch.compile", compiled, 3)):
            name = f"warp {mode} ({label}) B={B} 3x{H}x{W}"
            for r in compare(name, _caller(ours, args, grad), refs, repeats=repeats, warmup=warmup):
                r.update(threads=torch.get_num_threads())
                rows.append(r)
    return rows


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--quick", action="store_true")
    a = p.parse_args()
    print(machine_info())
    print(format_rows(run(a.quick)))
