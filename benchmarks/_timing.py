"""Side-by-side timing helpers shared by every benchmark (median of repeats, with spread).

Timings on a shared CPU are noisy, so every benchmark measures ours and the reference
interleaved in one process and reports the ratio; nothing here is a pass/fail threshold.
"""

from __future__ import annotations

import contextlib
import os
import platform
import statistics
import subprocess
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parents[1]


def time_fn(fn: Callable[[], Any], repeats: int = 10, warmup: int = 2) -> tuple[float, float]:
    """Median and inter-quartile spread of ``fn()`` wall time in milliseconds."""
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        samples.append((time.perf_counter() - t0) * 1e3)
    q = statistics.quantiles(samples, n=4) if len(samples) >= 2 else [samples[0]] * 3
    return statistics.median(samples), q[2] - q[0]


def compare(
    name: str,
    ours: Callable[[], Any],
    refs: dict[str, Callable[[], Any]],
    repeats: int = 10,
    warmup: int = 2,
    paired: bool = False,
) -> list[dict[str, Any]]:
    """Time ``ours`` and each reference interleaved, one row per reference.

    Each repeat runs every function once, in turn, the order reversed every other repeat (so
    that neither always runs right after the other). Each row: ``name, reference, ours_ms,
    ours_spread_ms, ref_ms, ref_spread_ms, speedup`` with ``speedup = ref_ms / ours_ms`` (> 1:
    ours is faster); with ``paired``, also ``speedup_paired``: the median over the repeats of
    ``ref / ours`` within a repeat, which a slow phase of a shared machine moves less.
    """
    fns = {"ours": ours, **refs}
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    samples: dict[str, list[float]] = {k: [] for k in fns}
    order = list(fns)
    for i in range(repeats):
        for k in order if i % 2 == 0 else order[::-1]:
            if torch.cuda.is_available():
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            fns[k]()
            if torch.cuda.is_available():
                torch.cuda.synchronize()
            samples[k].append((time.perf_counter() - t0) * 1e3)

    def stats(xs: list[float]) -> tuple[float, float]:
        q = statistics.quantiles(xs, n=4) if len(xs) >= 2 else [xs[0]] * 3
        return statistics.median(xs), q[2] - q[0]

    o_med, o_spr = stats(samples["ours"])
    rows = []
    for k in refs:
        r_med, r_spr = stats(samples[k])
        row = {
            "name": name,
            "reference": k,
            "ours_ms": o_med,
            "ours_spread_ms": o_spr,
            "ref_ms": r_med,
            "ref_spread_ms": r_spr,
            "speedup": r_med / o_med,
        }
        if paired:
            ratios = [r / o for r, o in zip(samples[k], samples["ours"])]
            row["speedup_paired"] = statistics.median(ratios)
        rows.append(row)
    return rows


def default_threads() -> int:
    """The thread count torch picks by default on this machine: one per usable core."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def thread_counts() -> list[int]:
    """The thread counts a CPU benchmark reports: the machine's default, then 1 (if different)."""
    return sorted({default_threads(), 1}, reverse=True)


@contextlib.contextmanager
def num_threads(n: int) -> Iterator[None]:
    """``torch.set_num_threads(n)`` for a block, restoring the previous count."""
    previous = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo`` where there is one) and its bf16 instructions
    (``avx512_bf16``, ``amx_bf16``), which decide whether bf16 is native on it."""
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor() or platform.machine()
    lines = info.splitlines()
    name = next((ln.split(":", 1)[1].strip() for ln in lines if ln.startswith("model name")), "?")
    flags = next((ln.split(":", 1)[1].split() for ln in lines if ln.startswith("flags")), [])
    bf16 = [f for f in ("avx512_bf16", "amx_bf16") if f in flags]
    return f"{name} ({', '.join(bf16) or 'no bf16 instructions'})"


def machine_info() -> dict[str, str]:
    """The machine, threads and library versions a figure was measured with."""
    import kornia

    return {
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "kornia": kornia.__version__,
        "threads": str(torch.get_num_threads()),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none",
    }


def format_rows(rows: list[dict[str, Any]]) -> str:
    """A markdown table of :func:`compare` rows."""
    out = [
        "| layer | reference | ours (ms) | reference (ms) | speed-up (ref / ours) |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        out.append(
            f"| {r['name']} | {r['reference']} | {r['ours_ms']:.2f} ± {r['ours_spread_ms']:.2f} "
            f"| {r['ref_ms']:.2f} ± {r['ref_spread_ms']:.2f} | {r['speedup']:.2f}x |"
        )
    return "\n".join(out)


@contextlib.contextmanager
def git_worktree(rev: str) -> Iterator[Path]:
    """A temporary git worktree of this repository at ``rev`` (detached), removed on exit:
    benchmarks that compare today's tree with an older commit's run a worker in each."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "old"
        subprocess.run(
            ["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), rev], check=True
        )
        try:
            yield path
        finally:
            subprocess.run(
                ["git", "-C", str(ROOT), "worktree", "remove", "--force", str(path)], check=False
            )
