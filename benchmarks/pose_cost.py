"""The two-view pose's own cost per clip, as the ``cpu_two_view`` preset's dataset pays it.

The cost is the CPU time of building a clip (``SyntheticScenes._build``: the 64x224 network
renders, plus, with ``pose_size=(128, 448)``, three 128x448 renders, two DIS flows, two
essential matrices, two road sweeps and the beyond-road mask) less the time of the same clip
built without the pose. Each tree (today's, and with ``--old REV`` an older commit's) runs in
worker processes of its own (``PYTHONPATH`` at its tree, one thread), in turn, the order
reversed every other repeat, so slow phases of a shared machine fall on both. Printed: a
markdown table of the median per-clip cost (ms of CPU), its spread over the repeats, and the
whole train + validation + test set's cost (1216 clips).

Run::

    OMP_NUM_THREADS=1 python benchmarks/pose_cost.py --old 5e6ba3d --clips 40 --repeats 4

Not part of the test suite, which only checks the argument parsing.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _timing import ROOT, cpu_name, git_worktree  # noqa: E402

#: the clips of the preset's data: 1000 training, 16 validation, 200 test
PRESET_CLIPS = 1216


def measure(clips: int, offset: int) -> dict[str, float]:
    """CPU seconds per clip built with and without the pose (clips ``offset .. offset+clips``)."""
    import torch

    from dyna_geom.data import SyntheticScenes
    from dyna_geom.data.textures import texture_bank

    torch.set_num_threads(1)
    texture_bank()  # built once per process, not part of a clip
    kw = {"height": 64, "width": 224, "frame_ids": (0, -1, 1), "length": offset + clips}
    out = {}
    for name, extra in (("plain", {}), ("posed", {"pose_size": (128, 448)})):
        ds = SyntheticScenes("train", **kw, **extra)  # type: ignore[arg-type]
        ds._build(0)  # first-call costs (OpenCV's and torch's set-up)
        start = time.process_time()
        for i in range(offset, offset + clips):
            ds._build(i)
        out[name] = (time.process_time() - start) / clips
    return out


def _worker(tree: Path, clips: int, offset: int) -> dict[str, float]:
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, __file__, "--worker", "--clips", str(clips), "--offset", str(offset)]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True, cwd=tree)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--old", default=None, help="an older commit to compare with (a worktree)")
    p.add_argument("--clips", type=int, default=40)
    p.add_argument("--repeats", type=int, default=4)
    p.add_argument("--offset", type=int, default=1)
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.worker:
        print(json.dumps(measure(a.clips, a.offset)))
        return
    with contextlib.ExitStack() as stack:
        trees = {"today": ROOT}
        if a.old:
            trees = {a.old: stack.enter_context(git_worktree(a.old)), **trees}
        costs: dict[str, list[float]] = {name: [] for name in trees}
        for r in range(a.repeats):
            order = list(trees) if r % 2 == 0 else list(trees)[::-1]
            for name in order:
                got = _worker(trees[name], a.clips, a.offset + r * a.clips)
                costs[name].append(got["posed"] - got["plain"])
    print(f"CPU: {cpu_name()}; {a.repeats} repeats of {a.clips} clips, one thread\n")
    print("| tree | pose cost per clip (ms CPU, median) | spread (min-max) | 1216 clips (s) |")
    print("|---|---|---|---|")
    for name, c in costs.items():
        med = statistics.median(c)
        print(f"| {name} | {1e3 * med:.0f} | {1e3 * min(c):.0f}-{1e3 * max(c):.0f} | "
              f"{PRESET_CLIPS * med:.0f} |")  # fmt: skip


if __name__ == "__main__":
    main()
