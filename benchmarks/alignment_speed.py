"""align_pose against its implementation at commit 14e5630, side by side in one run (issue 20).

16 (t, t-1) pairs of the SyntheticScenes test split, true depth, static mask (``weights = 1 -
dynamic_mask``, sky masked by ``valid``), ``levels=3, iterations=(10, 10, 5), huber_delta=0.01,
translation="full"``, start: identity rotation and 60 % of the true translation turned 10 deg
(as ``bench_alignment.py``). The old ``dyna_geom/alignment.py`` is loaded from
``git show 14e5630:dyna_geom/alignment.py`` into a temporary module; both run on the same
tensors, interleaved, best of ``--repeats``; so is the version before the Hessian's pixel
subset (``PREV_COMMIT``). The solver's floor: one linearisation of the finest level (warp, robust
cost, ``J^T W J`` and ``J^T W r``) and one cost-only evaluation of it, on the fast path. Also the
new one without its default length search, at its defaults, and with the full Hessian at every
level (``_SUBSET_PIXELS`` out of reach: the subset route's share).

Run: ``python benchmarks/alignment_speed.py [--threads 1] [--repeats 7]``.
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).parent))
from _timing import cpu_name, machine_info  # noqa: E402
from bench_alignment import _pairs, _rough_start  # noqa: E402

from dyna_geom import alignment as new  # noqa: E402
from dyna_geom.metrics import pose_errors  # noqa: E402

OLD_COMMIT = "14e5630"
PREV_COMMIT = "2e8a16e"  # main before the Hessian's subset and the chunked level construction
SETTINGS: dict[str, Any] = dict(levels=3, iterations=(10, 10, 5), huber_delta=0.01, translation="full")  # fmt: skip


def _old_module(commit: str = OLD_COMMIT) -> ModuleType:
    root = Path(__file__).resolve().parents[1]
    text = subprocess.run(
        ["git", "show", f"{commit}:dyna_geom/alignment.py"],
        cwd=root, check=True, capture_output=True, text=True,
    ).stdout  # fmt: skip
    path = Path(tempfile.mkdtemp()) / f"alignment_{commit}.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location(f"alignment_{commit}", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def _best(fn: Any, repeats: int) -> tuple[float, Any]:
    out, times = fn(), []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * min(times), out


def _errors(pose: torch.Tensor, true: torch.Tensor) -> dict[str, float]:
    e = pose_errors(pose, true)
    t = true[:, :3, 3].double()
    rel = (pose[:, :3, 3].double() - t).norm(dim=1) / t.norm(dim=1)
    return {
        "rot_deg_median": round(float(e["rot_deg"].median()), 4),
        "rot_deg_p90": round(float(e["rot_deg"].quantile(0.9)), 4),
        "t_rel_median": round(float(rel.median()), 4),
        "t_rel_p90": round(float(rel.quantile(0.9)), 4),
    }


def run(height: int, width: int, repeats: int, old: ModuleType, prev: ModuleType) -> dict[str, Any]:
    p = _pairs(16, height, width)
    init = _rough_start(p["pose"])
    args = (p["image_tgt"], p["image_src"], p["depth_tgt"], p["K"], init)
    kw = dict(valid=p["depth_tgt"] > 0, weights=p["static"], **SETTINGS)
    row: dict[str, Any] = {"size": f"16 pairs {height}x{width}"}
    runs = (("old", old), ("prev", prev), ("new", new)) * 2  # interleaved
    for name, mod in runs:
        ms, (pose, info) = _best(lambda mod=mod: mod.align_pose(*args, **kw), repeats)
        row[f"{name}_ms"] = round(min(ms, row.get(f"{name}_ms", ms)), 1)
        row[f"{name}_errors"] = _errors(pose, p["pose"])
        row[f"{name}_cost"] = float(info.cost.mean())
    row["speedup"] = round(row["old_ms"] / row["new_ms"], 2)
    row["speedup_prev"] = round(row["old_ms"] / row["prev_ms"], 2)
    subset_pixels = new._SUBSET_PIXELS
    try:  # the full Hessian at every level: what the subset route gives
        new._SUBSET_PIXELS = 1 << 40
        ms, (pose, _) = _best(lambda: new.align_pose(*args, **kw), repeats)
    finally:
        new._SUBSET_PIXELS = subset_pixels
    row["new_full_hessian_ms"], row["new_full_hessian_errors"] = round(ms, 1), _errors(pose, p["pose"])  # fmt: skip
    # the new one without its default length search, and at its defaults (iterations 10, 10, 20,
    # huber_delta 0.05) with the same valid and weights
    masks = {"valid": kw["valid"], "weights": kw["weights"]}
    for name, extra in (("new_no_search", {**kw, "length_search": None}), ("new_defaults", masks)):
        ms, (pose, info) = _best(lambda extra=extra: new.align_pose(*args, **extra), repeats)
        row[f"{name}_ms"], row[f"{name}_errors"] = round(ms, 1), _errors(pose, p["pose"])
    wts = p["static"] * (p["depth_tgt"] > 0).float()
    with torch.no_grad():
        finest = new._pyramid_level(*args[:4], wts, 0, True, True)
        row["floor_linearise_ms"] = round(_best(lambda: finest.linearise(init, 0.01, True), repeats)[0], 2)  # fmt: skip
        row["floor_cost_only_ms"] = round(_best(lambda: finest.linearise(init, 0.01, False), repeats)[0], 2)  # fmt: skip
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=7)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    print({**machine_info(), "cpu": cpu_name()})
    old, prev = _old_module(), _old_module(PREV_COMMIT)
    for h, w in ((64, 224), (192, 640)):
        print(run(h, w, a.repeats if h == 64 else max(1, a.repeats // 3), old, prev))


if __name__ == "__main__":
    main()
