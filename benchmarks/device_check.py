"""The prepared GPU check (issue 12): one script of at most 5 minutes, for a session lent a GPU.

It measures, on ``--device`` (default ``cuda``):

1. **Parity**, float32 on the device against a float64 reference on the CPU, of
   :func:`dyna_geom.warping.warp` (output, ``valid`` and the gradients with respect to the
   image, depth, pose, intrinsics and motion), :func:`dyna_geom.losses.photometric_error`
   (forward and the gradients with respect to both images),
   :class:`dyna_geom.nn.TemporalCrossAttention` (2 sources) and
   :class:`dyna_geom.nn.DeformableSelfAttention` (output and the gradients with respect to
   their inputs, at the paper's 8 heads x 4 points on a 12x40 map; parameters initialised as
   the layers do, then moved off Deformable DETR's lattice initialisation by seeded noise) and
   :func:`dyna_geom.alignment.align_pose` (the refined pose of a textured scene warped by a
   known motion, 3 levels x 20 iterations, and its ``converged`` flags). Same seeded inputs for
   both, built in float64 and cast. A tensor passes when ``max |device - reference| <= atol +
   rtol * max |reference|`` (``TOLERANCES``; for a bool tensor: the count of differing elements
   <= ``atol + rtol * numel``); the table prints the max abs error and that tolerance. The
   tolerances are about 7x the largest error of float32 on the CPU over five seeds.
   Gradients are those of ``sum <w, out>`` with a fixed random ``w`` that is zero at the outputs
   whose bilinear samples lie within ``LATTICE_EPS_PX`` of the pixel lattice in the float64
   reference (0.4 % of the warp's pixels, up to 7 % of the attention's queries): there the
   sampling derivative jumps, and float32 rounding may legitimately take the other side (up
   to 20 % of a gradient's scale, measured). TF32 is off for this part
   (``torch.backends.cuda.matmul.allow_tf32 = False``, ``torch.backends.cudnn.allow_tf32 =
   False``; the previous values are restored afterwards, so the step timing runs with the
   defaults).
2. **Training step** of the ``paper`` preset (``bench_models.SETTINGS["paper"]``: B4 3x192x640;
   Dyna-DepthFormer with the ResNet-50 depth encoder and n = 6 refinement passes, the
   Monodepth2 baseline with ResNet-18), in float32 and under bf16 autocast
   (:func:`dyna_geom.engine.precision.autocast_context`): median step time (``zero_grad``,
   ``task.training_step`` under the autocast, ``backward`` and ``Adam.step`` outside it, as
   :class:`~dyna_geom.engine.Trainer` does) and peak memory of one step
   (``torch.cuda.max_memory_allocated`` after ``reset_peak_memory_stats``, so it includes the
   resident parameters, Adam moments and batch; one model on the device at a time). On the CPU
   the peak is ``bench_models``' profiler figure. The trainees are ``bench_models``' own
   (``_build_trainee``); value checks stay at the library default.

Every section is run in a ``try``: a failure is recorded (``status: ERROR`` with the message)
and the next section runs. A global time guard (``--budget-s``, default 270 s from the start)
stops the step timing before it runs out; what was skipped is listed. The JSON is rewritten
after every section, so a run cut off by the caller still leaves its finished sections.

``--quick``: tiny parity sizes and the ``smoke`` preset (64x96) shrunk to batch 1 and half-width
networks (``QUICK_OVERRIDES``) for the step, no warm-up and 1 timed step (its first).
``--device cpu --quick`` runs the same code path on the CPU (float32 CPU against the float64
CPU reference) and is what the test runs; without CUDA, ``--device cuda`` says so in one line
and exits with status 2.

Run: ``python benchmarks/device_check.py [--device cuda] [--quick] [--out PATH]``; the JSON goes
to ``PATH``, else ``$OUT/device_check.json`` if ``$OUT`` is set, else
``runs/device_check.json``.
"""

from __future__ import annotations

import argparse
import copy
import gc
import json
import math
import os
import sys
import time
import traceback
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).parent))
import bench_models as bm  # noqa: E402
from _timing import machine_info  # noqa: E402

from dyna_geom.alignment import align_pose  # noqa: E402
from dyna_geom.engine.precision import autocast_context  # noqa: E402
from dyna_geom.engine.trainer import StepInfo  # noqa: E402
from dyna_geom.geometry import pose_from_axis_angle  # noqa: E402
from dyna_geom.losses import photometric_error  # noqa: E402
from dyna_geom.nn import DeformableSelfAttention, TemporalCrossAttention  # noqa: E402
from dyna_geom.nn.temporal import project_reference_points  # noqa: E402
from dyna_geom.warping import reproject, warp  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BUDGET_S = 270.0  # the script must end within 5 minutes; leave room for the last step and I/O
F64 = torch.float64
F32 = torch.float32

# (atol, rtol) per compared tensor: pass when max|err| <= atol + rtol * max|ref|. float32 has
# a relative rounding of 6e-8; the margins cover the accumulation over sums of a few thousand
# terms (gradients of the image through grid_sample, the attention's reductions) and the
# iterative solve of align_pose, whose float32 minimum sits within ~1e-5 of the float64 one.
TOLERANCES: dict[str, dict[str, tuple[float, float]]] = {
    "warp": {"out": (1e-5, 2e-4), "valid": (0.0, 1e-4), "*": (1e-5, 5e-4)},
    "photometric_error": {"*": (1e-6, 2e-4)},
    "temporal_cross_attention": {"*": (1e-5, 2e-4)},
    "deformable_self_attention": {"*": (1e-5, 2e-4)},
    "align_pose": {"*": (3e-4, 0.0), "converged": (0.0, 0.0)},
}
# the band around the pixel lattice where the gradients are not compared (see _off_lattice):
# well above float32's rounding of a coordinate (~3e-5 px at u ~ 300 px, ~3e-6 px for the
# attention's unit coordinates on a 40-px-wide map)
LATTICE_EPS_PX = {"warp": 1e-3, "attention": 2e-4}

# --quick: the smoke preset shrunk further (batch 1, half-width networks), a code-path check
QUICK_OVERRIDES = ["train.batch_size=1", "model.encoder_width=16", "model.pose_width=16",
                   "model.decoder_channels=[4,8,16,32,64]"]  # fmt: skip

Inputs = dict[str, Any]
M = TypeVar("M", bound=torch.nn.Module)
Block = TemporalCrossAttention | DeformableSelfAttention  # name -> tensor or list of tensors


# ------------------------------------------------------------------------------ inputs
def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _K(B: int, H: int, W: int, seed: int) -> torch.Tensor:
    """KITTI-like pixel intrinsics with a little per-item jitter (float64, CPU)."""
    g = _gen(seed)
    K = torch.zeros(B, 3, 3, dtype=F64)
    K[:, 0, 0] = 0.58 * W * (1 + 0.1 * torch.rand(B, generator=g, dtype=F64))
    K[:, 1, 1] = 1.92 * H * (1 + 0.1 * torch.rand(B, generator=g, dtype=F64))
    K[:, 0, 2] = (W - 1) / 2 + torch.randn(B, generator=g, dtype=F64)
    K[:, 1, 2] = (H - 1) / 2 + torch.randn(B, generator=g, dtype=F64)
    K[:, 2, 2] = 1.0
    return K


def _pose(B: int, seed: int, scale_r: float = 0.02, scale_t: float = 0.3) -> torch.Tensor:
    g = _gen(seed)
    aa = scale_r * torch.randn(B, 3, generator=g, dtype=F64)
    t = scale_t * torch.randn(B, 3, generator=g, dtype=F64)
    return pose_from_axis_angle(aa, t)


def _translation(B: int, t: tuple[float, float, float]) -> torch.Tensor:
    T = torch.eye(4, dtype=F64).repeat(B, 1, 1)
    T[:, :3, 3] = torch.tensor(t, dtype=F64)
    return T


def _depth(B: int, H: int, W: int, seed: int, lo: float = 2.0, hi: float = 30.0) -> torch.Tensor:
    """A smooth positive depth map in [lo, hi]."""
    g = _gen(seed)
    v, u = torch.meshgrid(
        torch.linspace(0, 1, H, dtype=F64), torch.linspace(0, 1, W, dtype=F64), indexing="ij"
    )
    out = []
    for _ in range(B):
        a, b, c = (torch.rand(3, generator=g, dtype=F64) * 2 * math.pi).tolist()
        out.append(
            lo
            + (hi - lo) * (0.5 + 0.25 * torch.sin(3 * u + a) + 0.25 * torch.cos(2 * v + b + c * u))
        )
    return torch.stack(out).unsqueeze(1)


def _image(B: int, C: int, H: int, W: int, seed: int, cells: int = 4) -> torch.Tensor:
    """A smooth random image in [0, 1]: bicubic upsampling of a ``cells`` times coarser one (its
    slope is continuous, so bilinear sampling's derivative jumps little across the lattice)."""
    coarse = torch.rand(
        B, C, max(2, H // cells), max(2, W // cells), generator=_gen(seed), dtype=F64
    )
    return F.interpolate(coarse, size=(H, W), mode="bicubic", align_corners=False).clamp(0, 1)


def _features(B: int, C: int, h: int, w: int, seed: int, cells: int = 3) -> torch.Tensor:
    """Smooth random feature maps: bicubic upsampling of ``cells`` times coarser normal noise."""
    coarse = torch.randn(
        B, C, max(2, h // cells), max(2, w // cells), generator=_gen(seed), dtype=F64
    )
    return F.interpolate(coarse, size=(h, w), mode="bicubic", align_corners=False)


def _perturbed(module: M, seed: int, scale: float = 0.05) -> M:
    """``module`` in float64 with every parameter moved by seeded noise (off the lattice init)."""
    module = module.double()
    g = _gen(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g, dtype=F64))
    return module


# ------------------------------------------------------------------------------ parity core
def _to(x: Any, device: str, dtype: torch.dtype) -> Any:
    if isinstance(x, torch.Tensor):
        return x.to(device=device, dtype=dtype) if x.is_floating_point() else x.to(device)
    if isinstance(x, (list, tuple)):
        return [_to(v, device, dtype) for v in x]
    return x


def _leaves(x: Any) -> Iterator[torch.Tensor]:
    if isinstance(x, torch.Tensor):
        yield x
    else:
        yield from x


def _evaluate(
    fn: Callable[[Inputs], dict[str, torch.Tensor]],
    inputs: Inputs,
    grad_wrt: Sequence[str],
    device: str,
    dtype: torch.dtype,
    keep: Mapping[str, torch.Tensor] | None = None,
) -> dict[str, torch.Tensor]:
    """``fn``'s outputs on ``device`` in ``dtype`` and, for ``grad_wrt``, the gradients of
    ``sum_k <w_k, out_k>`` (fixed seeded cotangents ``w_k``, one per floating output, zero where
    ``keep[k]`` is False), on the CPU in float64 for comparison."""
    x = {k: _to(v, device, dtype) for k, v in inputs.items()}
    for k in grad_wrt:
        for t in _leaves(x[k]):
            t.requires_grad_(True)
    outs = fn(x)
    result = {k: v.detach() for k, v in outs.items()}
    if grad_wrt:
        loss = torch.zeros((), device=device, dtype=dtype)
        for i, (k, v) in enumerate(sorted(outs.items())):
            if v.is_floating_point() and v.requires_grad:
                w = torch.randn(v.shape, generator=_gen(1000 + i), dtype=F64)
                if keep is not None and k in keep:
                    w = w * keep[k]
                loss = loss + (v * w.to(device=device, dtype=dtype)).sum()
        names = [(k, j) for k in grad_wrt for j, _ in enumerate(_leaves(x[k]))]
        leaves = [t for k in grad_wrt for t in _leaves(x[k])]
        grads = torch.autograd.grad(loss, leaves, allow_unused=True)
        for (k, j), t, gr in zip(names, leaves, grads):
            key = f"d/d{k}" if isinstance(x[k], torch.Tensor) else f"d/d{k}[{j}]"
            result[key] = torch.zeros_like(t) if gr is None else gr
    return {
        k: v.detach().to("cpu", F64 if v.is_floating_point() else v.dtype)
        for k, v in result.items()
    }


def _compare(
    section: str, ref: Mapping[str, torch.Tensor], got: Mapping[str, torch.Tensor]
) -> list[dict[str, Any]]:
    rows = []
    tols = TOLERANCES[section]
    for key, r in ref.items():
        g = got[key]
        if r.dtype == torch.bool:  # masks: count the elements that differ; rtol: a fraction of them
            err = float((g != r).sum())
            atol, rtol = tols.get(key, (0.0, 0.0))
            scale = float(r.numel())
            tol = atol + rtol * scale
        else:
            err = float((g - r).abs().max()) if r.numel() else 0.0
            atol, rtol = tols.get(key, tols["*"])
            scale = float(r.abs().max()) if r.numel() else 0.0
            tol = atol + rtol * scale
        finite = math.isfinite(err)
        rows.append({
            "name": f"{section} {key}", "max_abs_err": err, "tol": tol, "atol": atol,
            "rtol": rtol, "ref_max_abs": scale, "shape": list(r.shape),
            "pass": bool(finite and err <= tol),
        })  # fmt: skip
    return rows


def _parity_section(
    section: str,
    inputs: Inputs,
    make_fn: Callable[[str, torch.dtype], Callable[[Inputs], dict[str, torch.Tensor]]],
    grad_wrt: Sequence[str],
    device: str,
    keep: Mapping[str, torch.Tensor] | None = None,
) -> dict[str, Any]:
    ref = _evaluate(make_fn("cpu", F64), inputs, grad_wrt, "cpu", F64, keep)
    got = _evaluate(make_fn(device, F32), inputs, grad_wrt, device, F32, keep)
    rows = _compare(section, ref, got)
    out: dict[str, Any] = {
        "status": "PASS" if all(r["pass"] for r in rows) else "FAIL",
        "reference": "CPU float64", "compared": f"{device} float32", "items": rows,
    }  # fmt: skip
    if keep:
        out["cotangent_zeroed_fraction"] = {
            k: 1.0 - float(m.double().mean()) for k, m in keep.items()
        }
    return out


def _off_lattice(uv: torch.Tensor, eps: float) -> torch.Tensor:
    """``(...)`` bool from ``uv`` ``(..., S, 2)`` pixel coordinates (the ``S`` samples behind one
    output): True where none lies within ``eps`` px of the pixel lattice in u or v.

    Bilinear sampling's derivative jumps at the lattice (so also at a zero-padded border), and a
    sample that float32 rounding moves across a lattice line takes the other side's slope: a
    legitimate difference of the gradients that says nothing about the kernels. The cotangent
    is zero at those outputs (the same in the reference); the outputs are compared everywhere.
    """
    return ~((uv - uv.round()).abs() < eps).any(-1).any(-1)


# ------------------------------------------------------------------------------ parity items
def _sizes(quick: bool) -> dict[str, Any]:
    if quick:
        return {"B": 2, "H": 12, "W": 20, "C": 16, "heads": 2, "points": 2, "h": 5, "w": 8,
                "align_hw": (48, 64)}  # fmt: skip
    # the paper's attention (8 heads x 4 points) at stride 16 of 192x640; images at half size
    return {"B": 2, "H": 96, "W": 320, "C": 64, "heads": 8, "points": 4, "h": 12, "w": 40,
            "align_hw": (96, 320)}  # fmt: skip


def parity_warp(device: str, quick: bool) -> dict[str, Any]:
    s = _sizes(quick)
    B, H, W = s["B"], s["H"], s["W"]
    motion = 0.05 * torch.randn(B, 3, H, W, generator=_gen(5), dtype=F64)
    # the source camera 0.5 m behind the target: every target pixel lands >= 2 px inside the
    # source, away from the border where the padding and `valid` switch
    src_T_tgt = _pose(B, 3, scale_r=0.005, scale_t=0.02) @ _translation(B, (0.0, 0.0, 0.5))
    inputs = {"image_src": _image(B, 3, H, W, 1), "depth_tgt": _depth(B, H, W, 2),
              "src_T_tgt": src_T_tgt, "K": _K(B, H, W, 4), "motion": motion}  # fmt: skip

    def make(dev: str, dtype: torch.dtype) -> Callable[[Inputs], dict[str, torch.Tensor]]:
        def fn(x: Inputs) -> dict[str, torch.Tensor]:
            out, valid = warp(x["image_src"], x["depth_tgt"], x["src_T_tgt"], x["K"], x["motion"])
            return {"out": out, "valid": valid}

        return fn

    uv, _ = reproject(inputs["depth_tgt"], inputs["src_T_tgt"], inputs["K"], inputs["motion"])
    keep = _off_lattice(uv.permute(0, 2, 3, 1)[..., None, :], LATTICE_EPS_PX["warp"])[:, None]
    return _parity_section("warp", inputs, make, list(inputs), device, {"out": keep})


def parity_photometric(device: str, quick: bool) -> dict[str, Any]:
    s = _sizes(quick)
    B, H, W = s["B"], s["H"], s["W"]
    inputs = {"pred": _image(B, 3, H, W, 11, cells=2), "target": _image(B, 3, H, W, 12, cells=2)}

    def make(dev: str, dtype: torch.dtype) -> Callable[[Inputs], dict[str, torch.Tensor]]:
        return lambda x: {"out": photometric_error(x["pred"], x["target"])}

    return _parity_section("photometric_error", inputs, make, ["pred", "target"], device)


def _module_fn(
    module64: torch.nn.Module, call: Callable[[torch.nn.Module, Inputs], torch.Tensor]
) -> Callable[[str, torch.dtype], Callable[[Inputs], dict[str, torch.Tensor]]]:
    def make(dev: str, dtype: torch.dtype) -> Callable[[Inputs], dict[str, torch.Tensor]]:
        layer = copy.deepcopy(module64).to(device=dev, dtype=dtype).eval()
        return lambda x: {"out": call(layer, x)}

    return make


def _sample_px(
    layer: Block, query: torch.Tensor, ref_unit: torch.Tensor, h: int, w: int
) -> torch.Tensor:
    """Pixel coordinates ``(B, N, M*P, 2)`` of an attention block's samples (one level)."""
    unit, _ = layer.attention.sampling(query, ref_unit[:, :, None, :], [(h, w)])
    return (unit * torch.tensor([w, h], dtype=unit.dtype) - 0.5).flatten(2, 4)


def parity_cross_attention(device: str, quick: bool) -> dict[str, Any]:
    s = _sizes(quick)
    B, C, h, w = s["B"], s["C"], s["h"], s["w"]
    layer = _perturbed(TemporalCrossAttention(C, num_heads=s["heads"], num_points=s["points"]), 22)
    inputs: Inputs = {
        "feat_tgt": _features(B, C, h, w, 21),
        "feats_src": [_features(B, C, h, w, 27 + i) for i in range(2)],
        "depth_tgt": _depth(B, h, w, 23, lo=3.0, hi=20.0),
        "src_T_tgt": [_pose(B, 24), _pose(B, 25)],
        "K": _K(B, h, w, 26),
    }

    def call(m: torch.nn.Module, x: Inputs) -> torch.Tensor:
        return m(x["feat_tgt"], x["feats_src"], x["depth_tgt"], x["src_T_tgt"], x["K"])

    with torch.no_grad():
        query = layer.norm1(inputs["feat_tgt"].flatten(2).transpose(1, 2))
        refs = [
            project_reference_points(inputs["depth_tgt"], T, inputs["K"])[0]
            for T in inputs["src_T_tgt"]
        ]
        uv = torch.cat([_sample_px(layer, query, r, h, w) for r in refs], 2)
    keep = _off_lattice(uv, LATTICE_EPS_PX["attention"]).view(B, 1, h, w)
    grad_wrt = ["feat_tgt", "feats_src", "depth_tgt", "src_T_tgt"]
    make = _module_fn(layer, call)
    return _parity_section(
        "temporal_cross_attention", inputs, make, grad_wrt, device, {"out": keep}
    )


def parity_self_attention(device: str, quick: bool) -> dict[str, Any]:
    s = _sizes(quick)
    B, C, h, w = s["B"], s["C"], s["h"], s["w"]
    layer = _perturbed(DeformableSelfAttention(C, num_heads=s["heads"], num_points=s["points"]), 32)
    inputs: Inputs = {"feat": _features(B, C, h, w, 31)}
    v, u = torch.meshgrid(torch.arange(h, dtype=F64), torch.arange(w, dtype=F64), indexing="ij")
    own = torch.stack([(u + 0.5) / w, (v + 0.5) / h], -1).view(1, h * w, 2).expand(B, -1, -1)
    with torch.no_grad():
        uv = _sample_px(layer, layer.norm1(inputs["feat"].flatten(2).transpose(1, 2)), own, h, w)
    keep = _off_lattice(uv, LATTICE_EPS_PX["attention"]).view(B, 1, h, w)
    make = _module_fn(layer, lambda m, x: m(x["feat"]))
    return _parity_section(
        "deformable_self_attention", inputs, make, ["feat"], device, {"out": keep}
    )


def parity_align_pose(device: str, quick: bool) -> dict[str, Any]:
    s = _sizes(quick)
    B, (H, W) = s["B"], s["align_hw"]
    image_tgt = _image(B, 3, H, W, 41, cells=6)
    depth_tgt = _depth(B, H, W, 42, lo=4.0, hi=12.0)
    K = _K(B, H, W, 43)
    src_T_tgt = _pose(B, 44, scale_r=0.01, scale_t=0.05)
    image_src, _ = warp(image_tgt, depth_tgt, torch.linalg.inv(src_T_tgt), K)  # seen from the pose
    inputs = {"image_tgt": image_tgt, "image_src": image_src, "depth_tgt": depth_tgt, "K": K,
              "init": torch.eye(4, dtype=F64).expand(B, 4, 4).clone()}  # fmt: skip

    def make(dev: str, dtype: torch.dtype) -> Callable[[Inputs], dict[str, torch.Tensor]]:
        def fn(x: Inputs) -> dict[str, torch.Tensor]:
            pose, info = align_pose(
                x["image_tgt"], x["image_src"], x["depth_tgt"], x["K"], x["init"], iterations=20
            )
            return {"src_T_tgt": pose, "converged": info.converged}

        return fn

    out = _parity_section("align_pose", inputs, make, [], device)
    out["true_pose_note"] = "the source is the target warped by a known motion (rotation ~0.01 rad)"
    return out


PARITY: dict[str, Callable[[str, bool], dict[str, Any]]] = {
    "warp": parity_warp,
    "photometric_error": parity_photometric,
    "temporal_cross_attention": parity_cross_attention,
    "deformable_self_attention": parity_self_attention,
    "align_pose": parity_align_pose,
}


@contextmanager
def _tf32_off() -> Iterator[dict[str, Any]]:
    """TF32 off for matmuls and cuDNN inside the block; the previous flags restored after."""
    old = (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32)
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    try:
        yield {
            "torch.backends.cuda.matmul.allow_tf32": False,
            "torch.backends.cudnn.allow_tf32": False,
            "restored_after": {"matmul": old[0], "cudnn": old[1]},
        }
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = old


# ------------------------------------------------------------------------------ step timing
def _step(t: Any, precision: str, device_type: str) -> torch.Tensor:
    """One optimiser step as the Trainer takes it: forward and loss under the autocast,
    backward and Adam outside it."""
    info = StepInfo(  # after the rigid warm-up, as bench_models' trainees
        epoch=0, step=int(t.cfg.task.schedule.motion_start_step), batch_in_epoch=0,
        steps_per_epoch=1, rank=0, world_size=1,
    )  # fmt: skip
    t.opt.zero_grad(set_to_none=True)
    with autocast_context(precision, device_type):
        loss, _ = t.task.training_step(t.batch, info)
    loss.backward()
    t.opt.step()
    t.opt.zero_grad(set_to_none=True)
    return loss.detach()


def _peak_mb(t: Any, precision: str, device: str) -> tuple[float, float]:
    """(peak MB of one step, MB resident when it starts)."""
    if device.startswith("cuda"):
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        resident = torch.cuda.memory_allocated()
        _step(t, precision, "cuda")
        torch.cuda.synchronize()
        return torch.cuda.max_memory_allocated() / 2**20, resident / 2**20
    state = [v for s in t.opt.state.values() for v in s.values() if isinstance(v, torch.Tensor)]
    resident = bm._bytes([*t.task.parameters(), *t.task.buffers(), *state, *t.batch.values()])
    peak = resident + bm._profiler_peak_bytes(lambda: _step(t, precision, "cpu"))
    return peak / 2**20, resident / 2**20


def _free(device: str) -> None:
    gc.collect()
    if device.startswith("cuda"):
        torch.cuda.empty_cache()


def step_timing(device: str, quick: bool, deadline: float) -> dict[str, Any]:
    """Step time and peak memory, baseline and full model, float32 and bf16 autocast."""
    setting = bm.SETTINGS["smoke" if quick else "paper"]
    overrides = QUICK_OVERRIDES if quick else []
    warmup, repeats = (0, 1) if quick else (2, 5)
    device_type = torch.device(device).type
    rows: list[dict[str, Any]] = []
    skipped: list[str] = []
    errors: list[str] = []
    cache: dict[tuple[Any, ...], dict[str, torch.Tensor]] = {}
    for label, recipe in ((bm.BASELINE, "monodepth2"), (bm.FULL, "dyna_depthformer")):
        if time.monotonic() > deadline:
            skipped += [f"{label} {p}" for p in ("32", "bf16")]
            continue
        try:
            t = bm._build_trainee(label, recipe, overrides, setting, device, cache)
        except Exception as err:  # noqa: BLE001 - recorded, the other model still runs
            errors.append(f"{label}: build failed: {type(err).__name__}: {err}"[:500])
            continue
        for precision in ("32", "bf16"):
            name = f"{label} {precision}"
            if time.monotonic() > deadline:
                skipped.append(name)
                continue
            try:
                loss = float("nan")
                for _ in range(warmup):
                    loss = float(_step(t, precision, device_type))
                samples = []
                for _ in range(repeats):
                    if time.monotonic() > deadline:
                        break
                    bm._sync(device)
                    t0 = time.perf_counter()
                    _step(t, precision, device_type)
                    bm._sync(device)
                    samples.append((time.perf_counter() - t0) * 1e3)
                peak, resident = _peak_mb(t, precision, device)
                d = t.cfg.data
                rows.append({
                    "model": label, "precision": precision,
                    "setting": f"{setting.key} preset{' (shrunk)' if overrides else ''}, "
                               f"B={t.cfg.train.batch_size} 3x{d.height}x{d.width}",
                    "encoder": f"ResNet-{t.cfg.model.encoder_layers}",
                    "step_ms": sorted(samples)[len(samples) // 2] if samples else float("nan"),
                    "step_ms_min": min(samples, default=float("nan")),
                    "repeats": len(samples), "peak_mem_MB": round(peak, 1),
                    "resident_MB": round(resident, 1), "loss": loss,
                })  # fmt: skip
            except Exception as err:  # noqa: BLE001 - recorded, the next setting still runs
                errors.append(f"{name}: {type(err).__name__}: {err}"[:500])
        del t
        _free(device)
    by = {(r["model"], r["precision"]): r for r in rows}
    ratios = {}
    for p in ("32", "bf16"):
        if (bm.BASELINE, p) in by and (bm.FULL, p) in by:
            b, f = by[(bm.BASELINE, p)], by[(bm.FULL, p)]
            ratios[p] = {"time_full_over_baseline": f["step_ms"] / b["step_ms"],
                         "memory_full_over_baseline": f["peak_mem_MB"] / b["peak_mem_MB"]}  # fmt: skip
    status = "ERROR" if errors and not rows else ("PARTIAL" if errors or skipped else "OK")
    return {"status": status, "preset": setting.key, "warmup": warmup, "rows": rows,
            "overrides": overrides, "ratios": ratios, "skipped_by_time_guard": skipped, "errors": errors,
            "value_checks": "library default"}  # fmt: skip


# ------------------------------------------------------------------------------ entry point
def _default_out() -> Path:
    if os.environ.get("OUT"):
        return Path(os.environ["OUT"]) / "device_check.json"
    return ROOT / "runs" / "device_check.json"


def _write(path: Path, report: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2, default=str) + "\n")


def _print_parity(section: str, res: dict[str, Any]) -> None:
    if res["status"] == "ERROR":
        print(f"  {section:<52} ERROR {res['error'].splitlines()[-1]}")
        return
    for r in res["items"]:
        verdict = "PASS" if r["pass"] else "FAIL"
        print(f"  {r['name']:<52} {r['max_abs_err']:>10.2e} {r['tol']:>10.2e}  {verdict}")


def _print_steps(res: dict[str, Any]) -> None:
    print(f"  {'model':<24} {'prec':<5} {'step ms':>9} {'peak MB':>9} {'resident MB':>11}  setting")
    for r in res.get("rows", []):
        print(f"  {r['model']:<24} {r['precision']:<5} {r['step_ms']:>9.1f} "
              f"{r['peak_mem_MB']:>9.1f} {r['resident_MB']:>11.1f}  {r['setting']}")  # fmt: skip
    for p, q in res.get("ratios", {}).items():
        print(f"  full / baseline ({p}): time {q['time_full_over_baseline']:.2f}x, "
              f"memory {q['memory_full_over_baseline']:.2f}x")  # fmt: skip
    for s in res.get("skipped_by_time_guard", []):
        print(f"  skipped (time guard): {s}")
    for e in res.get("errors", []):
        print(f"  error: {e}")
    if res["status"] == "ERROR" and "error" in res:
        print(f"  ERROR {res['error'].splitlines()[-1]}")


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--device", default="cuda", help="cuda (default) or cpu")
    p.add_argument("--quick", action="store_true", help="tiny parity sizes, smoke-preset step")
    p.add_argument("--out", type=Path, default=None, help="the JSON report's path")
    p.add_argument("--budget-s", type=float, default=BUDGET_S, help="global time guard (s)")
    a = p.parse_args(argv)
    start = time.monotonic()
    deadline = start + a.budget_s
    out = a.out or _default_out()
    device = str(a.device)
    if device.startswith("cuda") and not torch.cuda.is_available():
        print(f"device_check: CUDA is not available (torch {torch.__version__}, "
              f"CUDA build {torch.version.cuda}); nothing measured. "
              "`--device cpu --quick` runs the same code path on the CPU.")  # fmt: skip
        _write(out, {"device": device, "cuda_available": False, "sections": {}})
        return 2
    if device.startswith("cuda"):
        torch.cuda.init()
    report: dict[str, Any] = {
        "device": device, "cuda_available": torch.cuda.is_available(), "quick": a.quick,
        "machine": machine_info(), "budget_s": a.budget_s, "sections": {},
    }  # fmt: skip
    sections: dict[str, Any] = report["sections"]
    print(f"device_check on {device} ({report['machine']['cuda']}), torch {torch.__version__}, "
          f"quick={a.quick}; JSON -> {out}")  # fmt: skip
    print(f"parity: {device} float32 vs CPU float64; TF32 off (torch.backends.cuda.matmul."
          "allow_tf32 = False, torch.backends.cudnn.allow_tf32 = False)")  # fmt: skip
    print(f"  {'item':<52} {'max |err|':>10} {'tol':>10}  verdict")
    with _tf32_off() as flags:
        report["parity_flags"] = flags
        for name, fn in PARITY.items():
            t0 = time.monotonic()
            try:
                res = fn(device, a.quick)
            except Exception as err:  # noqa: BLE001 - recorded, the next section runs
                res = {"status": "ERROR", "error": f"{type(err).__name__}: {err}",
                       "traceback": traceback.format_exc()}  # fmt: skip
            res["seconds"] = round(time.monotonic() - t0, 2)
            sections[name] = res
            _print_parity(name, res)
            _write(out, report)
    _free(device)
    print(f"training step ({'smoke' if a.quick else 'paper'} preset), fp32 and bf16 autocast; "
          f"time guard at {a.budget_s:.0f} s")  # fmt: skip
    t0 = time.monotonic()
    try:
        res = step_timing(device, a.quick, deadline)
    except Exception as err:  # noqa: BLE001 - recorded
        res = {"status": "ERROR", "error": f"{type(err).__name__}: {err}",
               "traceback": traceback.format_exc()}  # fmt: skip
    res["seconds"] = round(time.monotonic() - t0, 2)
    sections["step_time"] = res
    _print_steps(res)
    report["elapsed_s"] = round(time.monotonic() - start, 1)
    _write(out, report)
    verdicts = {k: v["status"] for k, v in sections.items()}
    print(f"done in {report['elapsed_s']} s: {verdicts}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
