"""SyntheticScenes rendering speed: frames per second on one thread at 96x320 and 192x640,
rendered on the fly and from the in-memory cache (the second epoch of ``cache=True``).

Run: ``python benchmarks/bench_data.py [--quick]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine_info  # noqa: E402

from dyna_geom.data import SyntheticScenes  # noqa: E402
from dyna_geom.data.textures import texture_bank  # noqa: E402


def _fps(ds: SyntheticScenes, n: int) -> tuple[float, float, float]:
    """Frames per second by wall clock, ms per frame, and frames per CPU-second of this process
    (the CPU figure is what one free core gives; the wall figure drops on a shared machine)."""
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(n):
        ds[i]
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    frames = n * len(ds.frame_ids)
    return frames / dt, 1e3 * dt / frames, frames / max(dc, 1e-9)


def run(quick: bool = False) -> list[dict[str, Any]]:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    texture_bank()  # built once per process, not part of a frame
    rows: list[dict[str, Any]] = []
    try:
        for h, w in ((96, 320), (192, 640)):
            n = (10 if quick else 60) if h == 96 else (4 if quick else 20)
            ds = SyntheticScenes("train", height=h, width=w, length=n, cache=True)
            ds[0]  # warm-up
            ds._cache.clear()
            first = _fps(ds, n)  # first epoch: rendering
            later = _fps(ds, n)  # later epochs: from the cache
            for mode, (f, m, fc) in (("render", first), ("cached", later)):
                rows.append({
                    "name": f"SyntheticScenes {h}x{w} frame_ids=(0,-1,1), {mode}",
                    "frames_per_s": round(f, 1),
                    "frames_per_cpu_s": round(fc, 1),
                    "ms_per_frame": round(m, 2),
                    "items": n,
                    "threads": 1,
                })  # fmt: skip
    finally:
        torch.set_num_threads(threads)
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--quick", action="store_true")
    args = p.parse_args()
    print(machine_info())
    print("| case | frames/s (wall) | frames/CPU-s | ms/frame (wall) |\n|---|---|---|---|")
    for r in run(args.quick):
        print(
            f"| {r['name']} | {r['frames_per_s']} | {r['frames_per_cpu_s']} | {r['ms_per_frame']} |"
        )


if __name__ == "__main__":
    main()
