"""The models: one training step (time and peak memory) of Dyna-DepthFormer and each ablation
against the Monodepth2 baseline recipe, and inference latency per frame (PyTorch eager,
``torch.compile``, onnxruntime).

Training step = ``zero_grad`` + ``task.training_step`` (the recipe's whole forward pass and
objective) + ``backward`` + ``Adam.step``, on one batch of the synthetic scenes, for the
Dyna-DepthFormer recipe (full; w/o cross-attn; w/o self-attn; w/o motion field; refinement
n = 0; K = 1 and K = 8 sampling points) and the Monodepth2 baseline recipe, all timed
interleaved (round-robin) in one process. Settings: the ``cpu`` preset (its resolution and
batch size) and the ``paper`` preset at 192x640, batch 4 (Dyna-DepthFormer: ResNet-50 depth
encoder, n = 6, with the preset's gradient checkpointing of the depth encoder's blocks and of
the refinement passes; baseline: ResNet-18), the setting of the paper's memory figure (6.6 GB
full vs 3.5 GB baseline at batch 4, ratio 1.89). On CPU the 192x640 steps take tens of seconds: quick
mode runs the ``cpu`` preset only, with one repeat; full mode adds 192x640 with 2 repeats.

Columns: ``speed-up`` = baseline step time / this step time (< 1: slower than the baseline);
``peak_mem_MB`` = peak tensor memory of one step, including what is resident when it starts
(parameters, Adam moments, the batch); ``memory_ratio`` = this / baseline; ``gflop`` =
conv/matmul GFLOP of the forward+backward (``torch.utils.flop_counter``; grid_sample and
element-wise ops are not counted) and ``flop_ratio`` = this / baseline. Memory on CUDA:
``torch.cuda.max_memory_allocated`` over one step; on CPU: the resident tensors' bytes plus
the peak of the running sum of every allocation and free recorded by ``torch.profiler``
(``profile_memory=True``) during the step: every allocation through PyTorch's CPU allocator
(not the process RSS: memory taken outside that allocator, e.g. oneDNN scratchpads, and the
allocator's caching are not included; ``tracemalloc`` does not see torch allocations).

Inference: batch 1, the recipe's inference graph
(:class:`dyna_geom.selfsup.export.InferenceGraph`: ``(image_tgt, image_prev, K) ->
task(image_tgt, [image_prev], K)``; the single-frame baseline uses ``image_tgt`` only), at the
``cpu`` preset resolution and at 192x640 (``paper`` preset), quick mode included (3 repeats),
in ``torch.no_grad``: eager (vs the baseline's eager, with ``conv_share`` = the share of eager
CPU time in convolution kernels), ``torch.compile`` (default inductor; first-call compile time
in ``compile_s``, shorter when inductor's on-disk FX-graph cache holds the graph from an
earlier run: ``compile_cache`` counts its hits and misses) and onnxruntime
(``torch.onnx.export(..., dynamo=True, opset_version=17)``; the opset the file really has is in
``opset``; a failed export is recorded in the row and the legacy exporter is tried), each vs
eager of the same model, with ``max_abs_diff`` to eager (the untrained networks' depth is
nearly constant, so this is a weak check; ``recipes`` tests check the export on trained ones).

Run: ``python benchmarks/bench_models.py [--quick] [--presets cpu,paper] [--device cuda]``;
``DYNA_BENCH_MODELS_PRESETS=smoke`` (or ``presets=("smoke",)``) selects the tiny smoke preset.
"""

from __future__ import annotations

import argparse
import importlib.util
import logging
import os
import statistics
import sys
import tempfile
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from types import ModuleType
from typing import Any, NamedTuple

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine_info  # noqa: E402

from dyna_geom.engine.config import apply_overrides  # noqa: E402
from dyna_geom.engine.trainer import StepInfo  # noqa: E402
from dyna_geom.selfsup.builders import build_dataset  # noqa: E402
from dyna_geom.selfsup.export import InferenceGraph  # noqa: E402
from dyna_geom.selfsup.predict import is_multi_frame  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BASELINE = "Monodepth2 baseline"
FULL = "Dyna-DepthFormer full"

# (row label, recipe, overrides): the ablation switches of Table III/IV as config overrides
VARIANTS: list[tuple[str, str, list[str]]] = [
    (FULL, "dyna_depthformer", []),
    ("w/o cross-attn", "dyna_depthformer", ["model.cross_attention=false"]),
    ("w/o self-attn", "dyna_depthformer", ["model.self_attention=false"]),
    ("w/o motion field", "dyna_depthformer", ["task.use_motion=false"]),
    ("refinement n=0", "dyna_depthformer", ["task.refine_iterations=0"]),
    ("K=1", "dyna_depthformer", ["model.num_points=1"]),
    ("K=8", "dyna_depthformer", ["model.num_points=8"]),
    (BASELINE, "monodepth2", []),
]

# the paper's memory figure (section IV, batch 4 at 192x640)
PAPER_MEMORY_GB = {"full": 6.6, "baseline": 3.5}


class Setting(NamedTuple):
    """A benchmark setting: the preset of both recipes plus common overrides.

    (NamedTuples, not dataclasses, here: ``run_all.py`` loads this file without registering
    it in ``sys.modules``, which ``dataclasses`` needs for string annotations.)
    """

    key: str
    preset: str
    overrides: tuple[str, ...] = ()
    train_repeats: tuple[int, int] = (1, 3)  # (quick, full) timed steps per variant
    infer_repeats: tuple[int, int] = (5, 20)
    train_warmup: int = 2  # untimed steps per variant first (the first allocates Adam's moments)


SETTINGS = {
    "smoke": Setting("smoke", "smoke", (), (1, 2), (3, 5)),
    "cpu": Setting("cpu", "cpu", (), (1, 3), (5, 20)),
    "paper": Setting(
        "paper",
        "paper",
        ("data.height=192", "data.width=640", "train.batch_size=4"),
        (1, 2),
        (3, 10),
        train_warmup=1,
    ),
}

_S = "train step "  # row-name prefixes, matched by SLOW_EXPLANATIONS
SLOW_EXPLANATIONS: dict[str, str] = {
    f"{_S}{FULL}": "by design: on top of the baseline's single-frame encoder-decoder and pose "
    "network it encodes the source frames as well (3 frames through the depth encoder instead "
    "of 1), runs the coarse depth head, the temporal cross-attention over both sources and the "
    "deformable self-attention at stride 16, and the motion field: n refinement passes of "
    "MotionNet's pair encoder + motion head per source (cpu preset n=1; paper n=6), each "
    "followed by a re-warp, plus the motion loss terms; the paper preset also uses a ResNet-50 "
    "depth encoder where the baseline uses ResNet-18. See the gflop/flop_ratio columns.",
    f"{_S}w/o cross-attn": "by design: still runs the deformable self-attention and the motion "
    "field's n refinement passes per source (and the paper preset's ResNet-50 encoder); only "
    "the cross-attention, the coarse depth head and the source-frame encoding are gone.",
    f"{_S}w/o self-attn": "by design: still encodes 3 frames, runs the cross-attention and the "
    "motion field's n refinement passes per source (and the paper preset's ResNet-50 encoder).",
    f"{_S}w/o motion field": "by design: no motion field, but still 3 frames through the depth "
    "encoder, the coarse head and both attentions (and the paper preset's ResNet-50 encoder).",
    f"{_S}refinement n=0": "by design: no motion-field pass, but the multi-frame depth network "
    "(3 encoded frames, coarse head, both attentions; the paper preset's ResNet-50) and the "
    "motion loss terms on a zero field remain.",
    f"{_S}K=1": "by design: the full model (source encoding, attentions, motion refinement) with "
    "one sampling point per head; K changes only the attention's sampling, a small share.",
    f"{_S}K=8": "by design: the full model with 8 sampling points per head (twice the paper's "
    "K=4 grid_sample work in both attentions).",
    "inference Dyna-DepthFormer torch.compile": "compiled ~ eager by construction of the graph: "
    "most of the eager time is convolution (the eager row's conv_share column), and inductor "
    "emits those as calls to the same ATen/oneDNN convolution kernels (extern_kernels.convolution "
    "in the generated code), so only the element-wise remainder is fused; and the grid_sample of "
    "the attentions and the warp is decomposed by inductor into a scalar gather loop that is "
    "slower than ATen's vectorised kernel on CPU (see the warping section). The difference is "
    "within the spread.",
    "inference Monodepth2 baseline torch.compile": "compiled ~ eager: most of the eager time is "
    "convolution (conv_share), which inductor leaves to the same ATen/oneDNN kernels "
    "(extern_kernels.convolution), so only the element-wise remainder (batch-norm, ELU, "
    "upsampling, sigmoid) can be fused; the difference is within the spread.",
    "inference Dyna-DepthFormer eager": "by design: at test time it encodes the previous frame "
    "too, runs the pose network on the pair, the coarse head and both attentions, where the "
    "baseline runs one encoder-decoder pass on the target frame (the paper preset adds the "
    "ResNet-50 encoder vs ResNet-18).",
}


# ------------------------------------------------------------------------------ helpers
def _load_recipe(name: str) -> ModuleType:
    """A recipe module from ``recipes/<name>.py`` (loaded once per process)."""
    mod_name = f"_bench_recipe_{name}"
    if mod_name in sys.modules:
        return sys.modules[mod_name]
    spec = importlib.util.spec_from_file_location(mod_name, ROOT / "recipes" / f"{name}.py")
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load recipes/{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[mod_name] = mod
    spec.loader.exec_module(mod)
    return mod


def _config(recipe: str, setting: Setting, overrides: Sequence[str]) -> Any:
    mod = _load_recipe(recipe)
    cfg = mod.PRESETS.get(setting.preset)
    return apply_overrides(cfg, [*setting.overrides, *overrides])


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _interleaved(
    fns: dict[str, Callable[[], Any]], repeats: int, device: str
) -> dict[str, tuple[float, float]]:
    """Median and inter-quartile spread (ms) of each ``fn``, timed round-robin."""
    samples: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            _sync(device)
            t0 = time.perf_counter()
            fn()
            _sync(device)
            samples[k].append((time.perf_counter() - t0) * 1e3)
    out = {}
    for k, xs in samples.items():
        q = statistics.quantiles(xs, n=4) if len(xs) >= 2 else [xs[0]] * 3
        out[k] = (statistics.median(xs), q[2] - q[0])
    return out


def _bytes(tensors: Sequence[torch.Tensor]) -> int:
    """Bytes of the distinct storages behind ``tensors``."""
    seen: dict[int, int] = {}
    for t in tensors:
        s = t.untyped_storage()
        seen[s.data_ptr()] = s.nbytes()
    return sum(seen.values())


def _profiler_peak_bytes(fn: Callable[[], Any]) -> int:
    """Peak of the running sum of every CPU allocation/free ``torch.profiler`` records in
    ``fn()`` (frees of blocks allocated before the profile are not recorded, so the figure is
    the peak above the starting state)."""
    from torch.profiler import ProfilerActivity, profile

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
            fn()
    events = [e for e in prof.profiler.kineto_results.events() if e.name() == "[memory]"]  # type: ignore[union-attr]
    events.sort(key=lambda e: e.start_ns())
    cur = peak = 0
    for e in events:
        if e.device_type() != torch.autograd.DeviceType.CPU:
            continue
        cur += e.nbytes()
        peak = max(peak, cur)
    return peak


def _batch(
    cfg: Any, device: str, cache: dict[tuple[Any, ...], dict[str, torch.Tensor]]
) -> dict[str, torch.Tensor]:
    d = cfg.data
    key = (d.dataset, d.height, d.width, tuple(d.frame_ids), d.seed, cfg.train.batch_size)
    if key not in cache:
        ds = build_dataset(d, "train")
        items = [ds[i] for i in range(cfg.train.batch_size)]
        cache[key] = {k: torch.stack([it[k] for it in items]).to(device) for k in ("image", "K")}
    return cache[key]


# ------------------------------------------------------------------------------ training
class _Trainee(NamedTuple):
    label: str
    cfg: Any
    task: nn.Module
    opt: torch.optim.Optimizer
    batch: dict[str, torch.Tensor]

    def forward_backward(self) -> None:
        # a step after the rigid warm-up (task.schedule.motion_start_step), when the motion field is on
        step = int(self.cfg.task.schedule.motion_start_step)
        info = StepInfo(
            epoch=0, step=step, batch_in_epoch=0, steps_per_epoch=1, rank=0, world_size=1
        )
        loss, _ = self.task.training_step(self.batch, info)  # type: ignore[operator]
        loss.backward()

    def step(self) -> None:
        self.opt.zero_grad(set_to_none=True)
        self.forward_backward()
        self.opt.step()
        # free the gradients now rather than at the next step (the other variants' steps run
        # in between; at 192x640 eight models' gradients would otherwise stay resident)
        self.opt.zero_grad(set_to_none=True)


def _build_trainee(label: str, recipe: str, overrides: list[str], setting: Setting, device: str,
                   cache: dict[tuple[Any, ...], dict[str, torch.Tensor]]) -> _Trainee:  # fmt: skip
    torch.manual_seed(0)
    cfg = _config(recipe, setting, overrides)
    mod = _load_recipe(recipe)
    task = mod.build_task(cfg).to(device).train()
    task.on_epoch_start(0)
    opt, _ = task.configure_optimizers(cfg.train)
    return _Trainee(label, cfg, task, opt, _batch(cfg, device, cache))


def _peak_memory(t: _Trainee, device: str) -> tuple[float, float]:
    """(peak MB of one step, GFLOP of its forward+backward)."""
    from torch.utils.flop_counter import FlopCounterMode

    t.opt.zero_grad(set_to_none=True)
    flops = FlopCounterMode(display=False)

    def body() -> None:
        with flops:
            t.forward_backward()
        t.opt.step()

    if device.startswith("cuda"):
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        body()
        torch.cuda.synchronize()
        peak = torch.cuda.max_memory_allocated()
    else:
        state = [v for s in t.opt.state.values() for v in s.values() if isinstance(v, torch.Tensor)]
        resident = _bytes([*t.task.parameters(), *t.task.buffers(), *state, *t.batch.values()])
        peak = resident + _profiler_peak_bytes(body)
    return peak / 2**20, flops.get_total_flops() / 1e9


def train_rows(setting: Setting, quick: bool, device: str) -> list[dict[str, Any]]:
    """One row per variant: step time, peak memory, FLOPs, all relative to the baseline."""
    cache: dict[tuple[Any, ...], dict[str, torch.Tensor]] = {}
    trainees = [_build_trainee(lab, rec, ov, setting, device, cache) for lab, rec, ov in VARIANTS]
    for _ in range(setting.train_warmup):
        for t in trainees:
            t.step()
    repeats = setting.train_repeats[0 if quick else 1]
    times = _interleaved({t.label: t.step for t in trainees}, repeats, device)
    mems = {t.label: _peak_memory(t, device) for t in trainees}
    base_ms, base_spread = times[BASELINE]
    base_mb, base_gflop = mems[BASELINE]
    rows = []
    for t in trainees:
        ms, spread = times[t.label]
        mb, gflop = mems[t.label]
        d = t.cfg.data
        where = f"{setting.key} preset, B={t.cfg.train.batch_size} 3x{d.height}x{d.width}"
        row: dict[str, Any] = {
            "name": f"{_S}{t.label} ({where})",
            "reference": f"{BASELINE} step",
            "ours_ms": ms,
            "ours_spread_ms": spread,
            "ref_ms": base_ms,
            "ref_spread_ms": base_spread,
            "speedup": base_ms / ms,
            "peak_mem_MB": round(mb, 1),
            "memory_ratio": mb / base_mb,
            "gflop": round(gflop, 2),
            "flop_ratio": gflop / base_gflop if base_gflop > 0 else float("nan"),
            "encoder": f"ResNet-{t.cfg.model.encoder_layers}",
            "repeats": repeats,
        }
        if setting.key == "paper" and t.label == FULL and (d.height, d.width) == (192, 640):
            paper = PAPER_MEMORY_GB["full"] / PAPER_MEMORY_GB["baseline"]
            row["paper_memory"] = (
                f"{PAPER_MEMORY_GB['full']} GB vs {PAPER_MEMORY_GB['baseline']} GB "
                f"(ratio {paper:.2f}); ours {mb / 1024:.2f} GB vs {base_mb / 1024:.2f} GB "
                f"(ratio {mb / base_mb:.2f})"
            )
        rows.append(row)
    return rows


# ------------------------------------------------------------------------------ inference
def _inference_inputs(cfg: Any, device: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    from dyna_geom.data import SyntheticScenes

    H, W = int(cfg.data.height), int(cfg.data.width)
    item = SyntheticScenes(
        "test", height=H, width=W, frame_ids=(0, -1), seed=cfg.data.seed, length=1
    )[0]
    img = item["image"].to(device)
    return img[0:1], img[1:2], item["K"][None].to(device)


def _export_onnx(
    graph: nn.Module, args: tuple[torch.Tensor, ...], path: Path
) -> tuple[str, int, list[str]]:
    """Export with ``torch.onnx.export(..., dynamo=True, opset_version=17)``, else the legacy
    exporter; returns (exporter, the file's opset, notes)."""
    import onnx

    names = ["image_tgt", "image_prev", "K"][: len(args)]
    notes = []
    quiet = [logging.getLogger(n) for n in ("onnxscript", "torch.onnx")]
    levels = [lg.level for lg in quiet]
    for lg in quiet:
        lg.setLevel(logging.CRITICAL)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                torch.onnx.export(graph, args, str(path), input_names=names, output_names=["depth"],
                                  opset_version=17, dynamo=True, verbose=False)  # fmt: skip
                exporter = "dynamo"
            except Exception as err:  # noqa: BLE001 - recorded in the row
                notes.append(f"dynamo export failed: {type(err).__name__}: {str(err)[:300]}")
                torch.onnx.export(graph, args, str(path), input_names=names, output_names=["depth"],
                                  opset_version=17, dynamo=False)  # fmt: skip
                notes.append("exported with the legacy (TorchScript) exporter instead")
                exporter = "legacy"
    finally:
        for lg, lv in zip(quiet, levels):
            lg.setLevel(lv)
    model = onnx.load(str(path), load_external_data=False)
    opset = max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx"))
    if opset != 17:
        notes.append(
            f"the {exporter} exporter wrote opset {opset}: its down-conversion to the requested "
            "17 failed (onnx version converter) and the model was kept at its own opset"
        )
    return exporter, opset, notes


_CONV_OPS = ("conv", "mkldnn_convolution")


def _conv_share(fn: Callable[[], Any]) -> float:
    """Share of ``fn()``'s self CPU time spent in convolution kernels (``torch.profiler``)."""
    from torch.profiler import ProfilerActivity, profile

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            fn()
    stats = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in stats)
    conv = sum(e.self_cpu_time_total for e in stats if any(c in e.key for c in _CONV_OPS))
    return conv / total if total > 0 else float("nan")


def _onnxruntime_row(graph: nn.Module, args: tuple[torch.Tensor, ...], ref: torch.Tensor,
                     device: str, tmp: Path) -> tuple[dict[str, Any], Callable[[], Any] | None]:  # fmt: skip
    """Export, load in onnxruntime, check against eager; (row fields, the timed call or None)."""
    row: dict[str, Any] = {}
    try:
        import onnxruntime as ort

        path = tmp / "model.onnx"
        t0 = time.perf_counter()
        try:
            exporter, opset, notes = _export_onnx(graph.cpu(), tuple(a.cpu() for a in args), path)
        finally:
            graph.to(device)
        row.update(export_s=round(time.perf_counter() - t0, 1), exporter=exporter, opset=opset)
        if notes:
            row["export_note"] = "; ".join(notes)
        so = ort.SessionOptions()
        so.intra_op_num_threads = torch.get_num_threads()
        so.inter_op_num_threads = 1
        providers = ["CPUExecutionProvider"]
        if device.startswith("cuda"):
            if "CUDAExecutionProvider" not in ort.get_available_providers():
                raise RuntimeError("onnxruntime has no CUDAExecutionProvider on this machine")
            providers = ["CUDAExecutionProvider"]
        sess = ort.InferenceSession(str(path), so, providers=providers)
        feed = {i.name: a.cpu().numpy() for i, a in zip(sess.get_inputs(), args)}
        got = torch.from_numpy(sess.run(None, feed)[0])
        row["max_abs_diff"] = float((got - ref.cpu()).abs().max())
        return row, lambda: sess.run(None, feed)
    except Exception as err:  # noqa: BLE001 - recorded in the row, the benchmark goes on
        row["note"] = row["error"] = (
            f"onnxruntime path failed: {type(err).__name__}: {str(err)[:300]}"
        )
        return row, None


def _measure_inference(
    recipe: str, setting: Setting, repeats: int, device: str
) -> tuple[Any, dict[str, tuple[float, float]], dict[str, dict[str, Any]], float | None]:
    """(cfg, times of eager and each backend, per-backend row fields, eager conv share)."""
    torch.manual_seed(0)
    cfg = _config(recipe, setting, [])
    task = _load_recipe(recipe).build_task(cfg).to(device).eval()
    H, W = int(cfg.data.height), int(cfg.data.width)
    multi = is_multi_frame(task)
    graph = InferenceGraph(task, multi, (H, W)).to(device).eval()
    tgt, prev, K = _inference_inputs(cfg, device)
    args = (tgt, prev, K) if multi else (tgt,)
    backend: dict[str, dict[str, Any]] = {}
    with torch.no_grad():
        ref = graph(*args)
        fns: dict[str, Callable[[], Any]] = {"eager": lambda: graph(*args)}
        share = _conv_share(fns["eager"]) if device == "cpu" else None
        compiled = torch.compile(graph)
        crow: dict[str, Any] = {}
        try:
            from torch._dynamo.utils import counters

            before = dict(counters["inductor"])
            t0 = time.perf_counter()
            out = compiled(*args)  # the first call compiles
            _sync(device)
            crow["compile_s"] = round(time.perf_counter() - t0, 1)
            hits, misses = (
                counters["inductor"][k] - before.get(k, 0)
                for k in ("fxgraph_cache_hit", "fxgraph_cache_miss")
            )
            crow["compile_cache"] = f"{hits} hit / {misses} miss"
            crow["max_abs_diff"] = float((out - ref).abs().max())
            fns["torch.compile"] = lambda: compiled(*args)
        except Exception as err:  # noqa: BLE001 - recorded in the row
            crow["note"] = crow["error"] = (
                f"torch.compile failed: {type(err).__name__}: {str(err)[:300]}"
            )
        backend["torch.compile"] = crow
        with tempfile.TemporaryDirectory() as tmp:
            backend["onnxruntime"], ort_call = _onnxruntime_row(graph, args, ref, device, Path(tmp))
            if ort_call is not None:
                fns["onnxruntime"] = ort_call
            for fn in fns.values():  # warm-up
                fn()
            times = _interleaved(fns, repeats, device)
    return cfg, times, backend, share


def inference_rows(setting: Setting, quick: bool, device: str) -> list[dict[str, Any]]:
    """Eager / torch.compile / onnxruntime latency per frame of the full model and the baseline."""
    repeats = setting.infer_repeats[0 if quick else 1]
    rows: list[dict[str, Any]] = []
    eager: dict[str, tuple[float, float]] = {}
    for label, recipe in ((BASELINE, "monodepth2"), ("Dyna-DepthFormer", "dyna_depthformer")):
        cfg, times, backend, share = _measure_inference(recipe, setting, repeats, device)
        where = f"{setting.key} preset, 3x{cfg.data.height}x{cfg.data.width} B=1"
        extra = {"encoder": f"ResNet-{cfg.model.encoder_layers}", "repeats": repeats}
        eager[label] = times["eager"]
        e_ms, e_spread = times["eager"]
        b_ms, b_spread = eager[BASELINE]
        erow: dict[str, Any] = {
            "name": f"inference {label} eager ({where})",
            "reference": f"{BASELINE} eager" if label != BASELINE else "itself (the baseline)",
            "ours_ms": e_ms, "ours_spread_ms": e_spread, "ref_ms": b_ms, "ref_spread_ms": b_spread,
            "speedup": b_ms / e_ms, **extra,
        }  # fmt: skip
        if share is not None:
            erow["conv_share"] = round(share, 3)
        rows.append(erow)
        for name, brow in backend.items():
            row: dict[str, Any] = {"name": f"inference {label} {name} ({where})",
                                   "reference": "eager, same model"}  # fmt: skip
            if name in times:
                ms, spread = times[name]
                row.update(ours_ms=ms, ours_spread_ms=spread, ref_ms=e_ms, ref_spread_ms=e_spread,
                           speedup=e_ms / ms)  # fmt: skip
            row.update(brow)
            row.update(extra)
            rows.append(row)
    return rows


# ------------------------------------------------------------------------------ entry point
def _presets(
    presets: Sequence[str] | None, quick: bool, device: str
) -> tuple[list[str], list[str]]:
    """(training settings, inference settings)."""
    if presets is None and os.environ.get("DYNA_BENCH_MODELS_PRESETS"):
        presets = [
            p.strip() for p in os.environ["DYNA_BENCH_MODELS_PRESETS"].split(",") if p.strip()
        ]
    if presets is not None:
        unknown = [p for p in presets if p not in SETTINGS]
        if unknown:
            raise ValueError(f"presets must be among {sorted(SETTINGS)}, got {unknown}")
        return list(presets), list(presets)
    gpu = device.startswith("cuda")
    train = ["cpu"] if quick and not gpu else ["cpu", "paper"]
    return train, ["cpu", "paper"]


def run(
    quick: bool = False, device: str = "cpu", presets: Sequence[str] | None = None
) -> list[dict[str, Any]]:
    """All rows: the training steps, then the inference latencies (see the module docstring).

    ``presets``: settings among ``smoke``, ``cpu``, ``paper`` for both parts (default: training
    ``cpu`` in quick mode on CPU, else ``cpu`` and ``paper``; inference ``cpu`` and ``paper``);
    the environment variable ``DYNA_BENCH_MODELS_PRESETS`` (comma-separated) sets it too.
    """
    train, infer = _presets(presets, quick, device)
    rows: list[dict[str, Any]] = []
    for key in train:
        rows += train_rows(SETTINGS[key], quick, device)
    for key in infer:
        rows += inference_rows(SETTINGS[key], quick, device)
    return rows


if __name__ == "__main__":
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--quick", action="store_true")
    p.add_argument("--presets", default="", help="comma-separated among smoke, cpu, paper")
    p.add_argument("--device", default="cpu")
    a = p.parse_args()
    chosen = [x.strip() for x in a.presets.split(",") if x.strip()] or None
    print(machine_info())
    for r in run(a.quick, a.device, chosen):
        print({k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()})
