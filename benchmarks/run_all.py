"""Run every benchmark and write ``docs/benchmarks.md`` (the one command of the README).

Usage::

    python benchmarks/run_all.py [--quick] [--only warping,losses,...] [--threads N]
                                 [--output docs/benchmarks.md] [--json results.json]

Every ``benchmarks/bench_<name>.py`` that exists is imported and its ``run(quick)`` called; it
returns a list of row dicts. The rows of :func:`_timing.compare` (``name``, ``reference``,
``ours_ms``, ``ours_spread_ms``, ``ref_ms``, ``ref_spread_ms``, ``speedup``) render as the
standard columns; ``ratio`` is read as a synonym of ``speedup``; any other key (peak memory,
fps, max abs diff, ...) becomes an extra column. A module that is missing, fails to import or
raises is recorded in the page with its error; the other benchmarks still run.

CUDA: where ``torch.cuda.is_available()``, every benchmark whose ``run`` takes a ``device``
argument is run again with ``device="cuda"`` in a CUDA section; otherwise the section says it
was skipped and why.

Explaining slow rows: any row with speed-up < 1 is listed under "Slower than the reference",
with the explanation the benchmark gives, either in the row (key ``note`` or ``explanation``)
or in a module-level ``SLOW_EXPLANATIONS: dict[str, str]`` whose keys are substrings of the
row ``name``. A slow row without one gets a ``TODO(lead)`` line.
"""

from __future__ import annotations

import argparse
import datetime
import importlib.util
import inspect
import json
import math
import os
import platform
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import torch

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
DEFAULT_OUTPUT = ROOT / "docs" / "benchmarks.md"

# the order benchmarks appear in the page (others follow alphabetically)
ORDER = ["warping", "losses", "attention", "alignment", "data", "models"]

# section titles where the key alone does not say what is measured
TITLES = {"alignment": "Pose alignment"}
#: The page's section on the prepared GPU script (kept when the page is regenerated).
GPU_CHECK = [
    "## GPU check (prepared)",
    "",
    "`benchmarks/device_check.py` is the one script a session runs when it is lent a GPU (at",
    "most 5 minutes; the command for the device tool is `python benchmarks/device_check.py",
    "--device cuda`, which writes `$OUT/device_check.json` and prints a table). It measures the",
    "CUDA float32 vs CPU float64 parity of `warp`, `photometric_error` (forward and gradients),",
    "`TemporalCrossAttention`, `DeformableSelfAttention` and `align_pose`, with TF32 off and a",
    "stated tolerance per tensor (max abs error and tolerance, PASS/FAIL); then the `paper`",
    "preset's training step (B4 3x192x640), Monodepth2 baseline vs full Dyna-DepthFormer, in",
    "float32 and under bf16 autocast: step time and peak memory",
    "(`torch.cuda.max_memory_allocated`). `python benchmarks/device_check.py --device cpu",
    "--quick` runs the same code path on the CPU (`tests/test_device_check.py`). No GPU has",
    "been lent to a session yet, so there are no numbers here.",
    "",
]

# keys rendered as the standard columns (everything else is an extra column)
_STANDARD = {
    "name",
    "reference",
    "ours_ms",
    "ours_spread_ms",
    "ref_ms",
    "ref_spread_ms",
    "speedup",
    "ratio",
    "note",
    "explanation",
}

TODO_MARK = "TODO(lead)"


@dataclass
class BenchResult:
    """What one benchmark module produced (rows) or why it produced nothing (error)."""

    key: str
    device: str = "cpu"
    rows: list[dict[str, Any]] = field(default_factory=list)
    error: str | None = None
    skipped: str | None = None  # why it did not run on this device (not an error)
    seconds: float = 0.0
    doc: str = ""
    explanations: dict[str, str] = field(default_factory=dict)


def discover(bench_dir: Path = HERE) -> dict[str, Path]:
    """``{key: path}`` of every ``bench_<key>.py`` in ``bench_dir``, in page order."""
    found = {p.stem[len("bench_") :]: p for p in bench_dir.glob("bench_*.py")}
    ordered = [k for k in ORDER if k in found] + sorted(k for k in found if k not in ORDER)
    return {k: found[k] for k in ordered}


def _load(key: str, path: Path) -> ModuleType:
    if str(path.parent) not in sys.path:
        sys.path.insert(0, str(path.parent))  # so "from _timing import ..." works
    spec = importlib.util.spec_from_file_location(f"_dyna_bench_{key}", path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _short_error(exc: BaseException) -> str:
    tb = traceback.format_exception(type(exc), exc, exc.__traceback__)
    lines = "".join(tb).strip().splitlines()
    return "\n".join(lines[-6:])


def _accepts_device(fn: Any) -> bool:
    try:
        return "device" in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


def run_one(key: str, path: Path | None, quick: bool, device: str = "cpu") -> BenchResult:
    """Import one benchmark and run it; never raises (errors are recorded in the result)."""
    res = BenchResult(key=key, device=device)
    t0 = time.perf_counter()
    try:
        if path is None or not path.exists():
            raise FileNotFoundError(f"benchmarks/bench_{key}.py does not exist")
        module = _load(key, path)
        res.doc = (module.__doc__ or "").strip()
        res.explanations = dict(getattr(module, "SLOW_EXPLANATIONS", {}) or {})
        fn = getattr(module, "run", None)
        if not callable(fn):
            raise AttributeError(f"bench_{key}.py has no run(quick) function")
        if device != "cpu":
            if not _accepts_device(fn):
                res.skipped = f"bench_{key}.run() takes no `device` argument (no {device} path)"
                res.seconds = time.perf_counter() - t0
                return res
            rows = fn(quick=quick, device=device)
        else:
            rows = fn(quick=quick)
        rows = list(rows)
        for r in rows:
            if not isinstance(r, dict):
                raise TypeError(f"bench_{key}.run() must return dicts, got {type(r).__name__}")
        res.rows = rows
    except Exception as exc:  # noqa: BLE001 - a failing benchmark is recorded, not fatal
        res.error = _short_error(exc)
    res.seconds = time.perf_counter() - t0
    return res


# ---------------------------------------------------------------- rendering
def speedup_of(row: dict[str, Any]) -> float | None:
    """The row's ``ref / ours`` ratio (``speedup``, or its synonym ``ratio``)."""
    for k in ("speedup", "ratio"):
        v = row.get(k)
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
            return float(v)
    return None


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        a = abs(v)
        if a == 0:
            return "0"
        if a >= 1000:
            return f"{v:.0f}"
        if a >= 1:
            return f"{v:.2f}"
        if a >= 1e-3:
            return f"{v:.3g}"
        return f"{v:.1e}"
    text = str(v)
    return text.replace("|", "\\|").replace("\n", " ")


def _fmt_ms(v: Any) -> str:
    if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
        return f"{v:.2f}" if abs(v) >= 0.01 or v == 0 else f"{v:.1e}"
    return _fmt(v)


def _ms(row: dict[str, Any], key: str, spread: str) -> str:
    if key not in row:
        return ""
    s = _fmt_ms(row[key])
    if spread in row and row[spread] is not None:
        s += f" ± {_fmt_ms(row[spread])}"
    return s


def render_table(rows: list[dict[str, Any]]) -> str:
    """A markdown table of benchmark rows (standard columns first, then the extra keys)."""
    if not rows:
        return "_(no rows)_"
    has = {k for r in rows for k in r}
    extras: list[str] = []
    for r in rows:
        for k in r:
            if k not in _STANDARD and k not in extras:
                extras.append(k)
    cols: list[tuple[str, Any]] = [("case", lambda r: _fmt(r.get("name", "")))]
    if "reference" in has:
        cols.append(("reference", lambda r: _fmt(r.get("reference", ""))))
    if "ours_ms" in has:
        cols.append(("ours (ms)", lambda r: _ms(r, "ours_ms", "ours_spread_ms")))
    if "ref_ms" in has:
        cols.append(("reference (ms)", lambda r: _ms(r, "ref_ms", "ref_spread_ms")))
    if "speedup" in has or "ratio" in has:

        def ratio(r: dict[str, Any]) -> str:
            s = speedup_of(r)
            return "" if s is None else f"{s:.2f}x"

        cols.append(("speed-up (ref / ours)", ratio))
    for k in extras:
        cols.append((k, lambda r, k=k: _fmt(r.get(k))))
    head = "| " + " | ".join(c for c, _ in cols) + " |"
    sep = "|" + "|".join("---" for _ in cols) + "|"
    body = ["| " + " | ".join(f(r) for _, f in cols) + " |" for r in rows]
    return "\n".join([head, sep, *body])


def _explanation(row: dict[str, Any], explanations: dict[str, str]) -> str | None:
    for k in ("note", "explanation"):
        if row.get(k):
            return str(row[k])
    name = str(row.get("name", ""))
    for pattern, text in explanations.items():
        if pattern in name:
            return text
    return None


def slow_rows(results: list[BenchResult]) -> list[str]:
    """One markdown bullet per row with speed-up < 1 (explained, or a TODO marker line)."""
    lines = []
    for res in results:
        for r in res.rows:
            s = speedup_of(r)
            if s is None or s >= 1.0:
                continue
            what = f"`{r.get('name', '?')}` vs {r.get('reference', 'the reference')} ({res.device})"
            why = _explanation(r, res.explanations)
            if why:
                lines.append(f"- {what}: {s:.2f}x. {why}")
            else:
                lines.append(
                    f"- {what}: {s:.2f}x. {TODO_MARK}: explain why this row is slower "
                    f"(bench_{res.key}.py gives no note)."
                )
    return lines


def header_info(threads: int) -> dict[str, str]:
    """machine_info() of benchmarks/_timing.py plus the rest of the environment."""
    info: dict[str, str] = {}
    try:
        if str(HERE) not in sys.path:
            sys.path.insert(0, str(HERE))
        from _timing import machine_info

        info.update(machine_info())
    except Exception as exc:  # noqa: BLE001
        info["machine_info"] = f"unavailable ({type(exc).__name__}: {exc})"
    info.setdefault("machine", platform.machine())
    info["platform"] = platform.platform()
    info["cpu cores (os.cpu_count)"] = str(os.cpu_count())
    info["threads"] = str(threads)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        info[var] = os.environ.get(var, "unset")
    versions = {}
    for mod in ("numpy", "dyna_geom", "onnxruntime", "cv2"):
        try:
            m = __import__(mod)
            versions[mod] = str(getattr(m, "__version__", "?"))
        except Exception:  # noqa: BLE001
            versions[mod] = "not installed"
    info.update(versions)
    return info


def render_page(
    results: list[BenchResult],
    cuda_results: list[BenchResult],
    cuda_note: str | None,
    info: dict[str, str],
    quick: bool,
    command: str,
    skipped: list[str],
) -> str:
    """The whole ``docs/benchmarks.md``."""
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    out = [
        "# Benchmarks",
        "",
        "<!-- generated by benchmarks/run_all.py; do not edit by hand, rerun the command -->",
        "",
        f"Generated {now} by `{command}`"
        + (
            " (**quick mode**: fewer repeats and, where a benchmark says so, smaller sizes)"
            if quick
            else ""
        )
        + ".",
        "",
        "Each benchmark times ours and the reference interleaved in one process on the same",
        "inputs and reports the median of the repeats with the spread (inter-quartile range),",
        "and the ratio `reference / ours` (> 1: ours is faster). Timings on a shared CPU are",
        "noisy: compare ratios within one table, not absolute times across machines.",
        "",
        "## Machine",
        "",
        "| | |",
        "|---|---|",
    ]
    out += [f"| {k} | {_fmt(v)} |" for k, v in info.items()]
    out.append("")
    if skipped:
        out += [f"Not run this time (`--only`): {', '.join(skipped)}.", ""]
    for res in results:
        out += [f"## {TITLES.get(res.key, res.key)}", ""]
        first = res.doc.split("\n\n")[0].replace("\n", " ").strip() if res.doc else ""
        if first:
            out += [f"*bench_{res.key}.py*: {first}", ""]
        if res.error:
            out += [
                f"**Failed** after {res.seconds:.1f} s; the error, recorded instead of a table:",
                "",
                "```text",
                res.error,
                "```",
                "",
            ]
        else:
            out += [render_table(res.rows), "", f"({len(res.rows)} rows, {res.seconds:.1f} s)", ""]
    out += ["## CUDA", ""]
    if cuda_note:
        out += [f"Skipped: {cuda_note}", ""]
    no_path = [res for res in cuda_results if res.skipped]
    if no_path:
        out += [
            "No CUDA path (their `run()` takes no `device` argument): "
            + ", ".join(f"`bench_{res.key}.py`" for res in no_path)
            + ".",
            "",
        ]
    for res in cuda_results:
        if res.skipped:
            continue
        out += [f"### {res.key} (cuda)", ""]
        if res.error:
            out += ["```text", res.error, "```", ""]
        else:
            out += [render_table(res.rows), ""]
    out += GPU_CHECK
    out += ["## Slower than the reference", ""]
    slow = slow_rows(results + cuda_results)
    if slow:
        out += [
            "Rows with a speed-up below 1, and why (from the benchmark's own notes):",
            "",
            *slow,
            "",
        ]
    else:
        out += ["No row of this run is slower than its reference.", ""]
    return "\n".join(out).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Run every benchmark and write docs/benchmarks.md.")
    p.add_argument("--quick", action="store_true", help="fewer repeats (a smoke run)")
    p.add_argument("--only", default="", help="comma-separated keys, e.g. warping,losses")
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads(N)")
    p.add_argument("--output", type=Path, default=DEFAULT_OUTPUT, help="markdown page to write")
    p.add_argument("--json", type=Path, default=None, help="also write all rows as JSON")
    p.add_argument("--no-cuda", action="store_true", help="skip the CUDA section")
    a = p.parse_args(argv)

    if a.threads is not None:
        torch.set_num_threads(a.threads)
    found = discover()
    wanted = [k.strip() for k in a.only.split(",") if k.strip()] or list(found)
    skipped = [k for k in found if k not in wanted]

    results = []
    for key in wanted:
        print(f"[run_all] {key} ...", flush=True)
        res = run_one(key, found.get(key), a.quick)
        status = f"error: {res.error.splitlines()[-1]}" if res.error else f"{len(res.rows)} rows"
        print(f"[run_all] {key}: {status} ({res.seconds:.1f} s)", flush=True)
        results.append(res)

    cuda_results: list[BenchResult] = []
    cuda_note: str | None = None
    if a.no_cuda:
        cuda_note = "`--no-cuda` was given."
    elif not torch.cuda.is_available():
        cuda_note = (
            f"no CUDA device on this machine (torch {torch.__version__}, "
            f"built with CUDA {torch.version.cuda or 'none'}; torch.cuda.is_available() is False)."
        )
    else:
        for key in wanted:
            print(f"[run_all] {key} (cuda) ...", flush=True)
            cuda_results.append(run_one(key, found.get(key), a.quick, device="cuda"))

    command = "python benchmarks/run_all.py" + "".join(
        f" {x}" for x in (argv if argv is not None else sys.argv[1:])
    )
    page = render_page(
        results,
        cuda_results,
        cuda_note,
        header_info(torch.get_num_threads()),
        a.quick,
        command,
        skipped,
    )
    a.output.parent.mkdir(parents=True, exist_ok=True)
    a.output.write_text(page)
    print(f"[run_all] wrote {a.output}")
    if a.json:
        payload = [
            {"bench": r.key, "device": r.device, "rows": r.rows, "error": r.error}
            for r in results + cuda_results
        ]
        a.json.write_text(json.dumps(payload, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
