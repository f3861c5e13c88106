"""The float32 (and bf16 + channels-last) training step of the Dyna-DepthFormer ``cpu`` preset,
today against an older commit's, timed interleaved at one thread.

One step is what :class:`~dyna_geom.engine.Trainer` does per batch: ``zero_grad``,
``task.training_step`` (under the precision's autocast), ``backward``, clipping at the preset's
norm, the optimiser's step; on one batch of 4 synthetic clips of the preset (64x224), with the
motion field on (``task.schedule.motion_start_step=0``) and, for today's tree, the pose
alignment at its main phase (step ``--step``, default the preset's
``schedule.rotation_only_steps``: rotation and speed refined). Only the cached clip count
changes (``data.train_length=4``: the clips are rendered once, before timing; the step does not
depend on it). Task overrides are written with the flat keys of older trees and translated
through a tree's ``TaskConfig.MOVED_KEYS`` where it has them.

Both trees import a package named ``dyna_geom``, so each setting runs in its own worker
process (this file with ``--worker``, ``PYTHONPATH`` pointing at its tree, one thread); the
parent asks the workers for one step each in turn (the order reversed every other repeat),
so only one step runs at a time and slow phases of a shared machine fall on every setting.
Printed: two markdown tables, of the wall time and of the worker's CPU time per step (at one
thread the CPU time is the wall time less the waits for a core that other jobs hold), each with
the median, the inter-quartile spread, images/s (4 / step time), the ratio of each setting's
images/s to the first setting's (the old commit's float32), that ratio paired per repeat, and
the loss of each setting's first step (the same initialisation: equal where the step computes
the same).

Run::

    git worktree add /tmp/wt5ca 5ca5a95
    OMP_NUM_THREADS=1 python benchmarks/step_speed.py --old-tree /tmp/wt5ca --repeats 10

(``--old REV`` makes and removes such a worktree itself.) Not part of the test suite, which
only checks the argument parsing.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).parent))
from _timing import ROOT, cpu_name, git_worktree  # noqa: E402

BATCH = 4

#: label -> (tree ("old" / "new"), train.precision, channels_last, torch threads (None:
#: ``--threads``), extra preset overrides)
SETTINGS: dict[str, tuple[str, str, bool, int | None, tuple[str, ...]]] = {
    "old fp32": ("old", "32", False, None, ()),
    "old bf16+channels_last": ("old", "bf16", True, None, ()),
    "fp32": ("new", "32", False, None, ()),
    "bf16+channels_last": ("new", "bf16", True, None, ()),
    "fp32+channels_last": ("new", "32", True, None, ()),
    "fp32 2 threads": ("new", "32", False, 2, ()),
    "fp32 motion off": ("new", "32", False, None, ("task.motion_start_step=1000000000",)),
    "fp32 alignment off": ("new", "32", False, None, ("task.pose_alignment=false",)),
    "fp32 malloc default": ("new", "32", False, None, ("train.keep_host_memory=false",)),
    "fp32 cpu_two_view": ("new", "32", False, None, ("preset=cpu_two_view",)),
    "bf16+channels_last cpu_two_view": ("new", "bf16", True, None, ("preset=cpu_two_view",)),
}
#: an override ``preset=NAME`` picks the worker's preset (default ``cpu``)
PRESET = "preset="
DEFAULT_SETTINGS = "old fp32,fp32,bf16+channels_last"


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The command line (also that of a worker, with ``--worker``)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group()
    src.add_argument("--old", help="a git revision to compare with (a temporary worktree)")
    src.add_argument("--old-tree", help="an existing checkout of the older commit")
    p.add_argument(
        "--settings", default=DEFAULT_SETTINGS, help="comma-separated, of: " + ", ".join(SETTINGS)
    )
    p.add_argument("--repeats", type=int, default=10, help="timed steps per setting (10)")
    p.add_argument("--warmup", type=int, default=2, help="untimed steps per setting first (2)")
    p.add_argument("--step", type=int, default=None, help="StepInfo.step of today's tree")
    p.add_argument("--threads", type=int, default=1, help="torch threads per worker (1)")
    p.add_argument("--override", action="append", default=[], help="extra preset override")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--precision", default="32", help=argparse.SUPPRESS)
    p.add_argument("--channels-last", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    unknown = [s for s in args.settings.split(",") if s not in SETTINGS]
    if unknown:
        p.error(f"unknown settings {unknown}; choose from {list(SETTINGS)}")
    if args.repeats < 1 or args.warmup < 0 or args.threads < 1:
        p.error("--repeats and --threads must be >= 1 and --warmup >= 0")
    return args


# ---------------------------------------------------------------------------------- worker
def _load_recipe(tree: Path) -> Any:
    spec = importlib.util.spec_from_file_location(
        "_step_recipe", tree / "recipes" / "dyna_depthformer.py"
    )
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {tree}/recipes/dyna_depthformer.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["_step_recipe"] = mod
    spec.loader.exec_module(mod)
    return mod


def _build_dataset(cfg: Any, tree: Path) -> Any:
    # today's layout, else the one before the selfsup package; decided by the tree's files, not
    # by a failed import (an editable install would resolve a module the tree lacks elsewhere)
    if (tree / "dyna_geom" / "selfsup" / "builders.py").exists():
        from dyna_geom.selfsup.builders import build_dataset
    else:
        from dyna_geom.engine.recipe import build_dataset  # type: ignore[no-redef]
    return build_dataset(cfg.data, "train")


def _autocast(precision: str) -> Any:
    if precision == "32":
        return contextlib.nullcontext()
    from dyna_geom.engine.precision import autocast_context

    return autocast_context(precision, "cpu")


def _moved(override: str, moved: dict[str, str]) -> str:
    """``task.KEY=...`` written with the tree's key where its ``TaskConfig.MOVED_KEYS`` moved
    the flat key (e.g. ``task.schedule.motion_start_step``); other overrides unchanged."""
    key, sep, value = override.partition("=")
    parts = key.split(".")
    if len(parts) == 2 and parts[0] == "task" and parts[1] in moved:
        key = "task." + moved[parts[1]]
    return key + sep + value


def _attr(obj: Any, path: list[str], default: Any) -> Any:
    for name in path:
        obj = getattr(obj, name, None)
        if obj is None:
            return default
    return obj


def make_step(args: argparse.Namespace) -> Any:
    """The step function of the tree on ``sys.path`` (a worker's)."""
    import torch

    from dyna_geom.engine import StepInfo, apply_overrides

    tree = Path(__import__("dyna_geom").__file__).resolve().parents[1]
    dd = _load_recipe(tree)
    preset = [o[len(PRESET) :] for o in args.override if o.startswith(PRESET)]
    cfg = dd.PRESETS.get(preset[-1] if preset else "cpu")
    over = [
        "task.motion_start_step=0",
        f"data.train_length={BATCH}",
        f"train.precision={args.precision}",
    ]
    if not hasattr(cfg.train, "precision"):
        over = over[:-1]
    moved = getattr(type(cfg.task), "MOVED_KEYS", {})  # a tree with grouped task settings
    rest = [o for o in args.override if not o.startswith(PRESET)]
    cfg = apply_overrides(cfg, [_moved(o, moved) for o in [*over, *rest]])
    if getattr(cfg.train, "keep_host_memory", False):  # what the tree's Trainer.fit does
        from dyna_geom.engine.memory import keep_freed_host_memory

        keep_freed_host_memory()
    ds = _build_dataset(cfg, tree)
    items = [ds[i] for i in range(BATCH)]
    keys = ("image", "K", "two_view_pose", "two_view_usable", "camera_height")
    batch = {
        k: torch.stack([torch.as_tensor(it[k]) for it in items]) for k in keys if k in items[0]
    }
    rotation = _moved("task.alignment_rotation_steps", moved).split(".")[1:]
    step = args.step if args.step is not None else _attr(cfg.task, rotation, 0)
    info = StepInfo(epoch=0, step=step, batch_in_epoch=0, steps_per_epoch=1, rank=0, world_size=1)
    torch.manual_seed(0)
    task = dd.build_task(cfg).train()
    if args.channels_last:
        from dyna_geom.engine.precision import channels_last

        task.to(memory_format=torch.channels_last)
        batch = channels_last(batch)
    opt, _ = task.configure_optimizers(cfg.train)
    params = list(task.parameters())
    stray = [
        m.__file__
        for k, m in list(sys.modules.items())
        if k.split(".")[0] == "dyna_geom" and m.__file__ and not m.__file__.startswith(str(tree))
    ]
    if stray:  # e.g. an editable install's finder filling in a module the tree lacks
        raise RuntimeError(f"modules from outside {tree} were imported: {stray[:3]}")

    def run() -> float:
        opt.zero_grad(set_to_none=True)
        with _autocast(args.precision):
            loss, _ = task.training_step(batch, info)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.train.grad_clip_norm)
        opt.step()
        return float(loss.detach())

    return run


def worker(args: argparse.Namespace) -> None:
    """Answer each ``step`` line on stdin with one timed step's ``{"ms", "loss"}`` line."""
    import torch

    torch.set_num_threads(args.threads)
    run = make_step(args)
    first = run()  # the loss at the initialisation: comparable across trees and settings
    for _ in range(args.warmup - 1):
        run()
    print(json.dumps({"ready": cpu_name(), "loss": first}), flush=True)
    for line in sys.stdin:
        if line.strip() != "step":
            break
        t0, c0 = time.perf_counter(), time.process_time()
        loss = run()
        ms, cpu_ms = (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3
        print(json.dumps({"ms": ms, "cpu_ms": cpu_ms, "loss": loss}), flush=True)


# ---------------------------------------------------------------------------------- parent
@contextlib.contextmanager
def _old_tree(args: argparse.Namespace) -> Iterator[Path | None]:
    if args.old_tree:
        yield Path(args.old_tree).resolve()
    elif args.old:
        with git_worktree(args.old) as path:
            yield path
    else:
        yield None


def _spawn(
    tree: Path,
    setting: tuple[str, str, bool, int | None, tuple[str, ...]],
    args: argparse.Namespace,
) -> subprocess.Popen[str]:
    _, precision, cl, threads, overrides = setting
    threads = threads or args.threads
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": str(threads)}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--precision", precision]
    cmd += ["--warmup", str(max(args.warmup, 1)), "--threads", str(threads)]
    cmd += ["--channels-last"] if cl else []
    cmd += ["--step", str(args.step)] if args.step is not None else []
    for o in [*args.override, *overrides]:
        cmd += ["--override", o]
    return subprocess.Popen(
        cmd, cwd=tree, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )


def _ask(proc: subprocess.Popen[str], line: str) -> dict[str, Any]:
    assert proc.stdin is not None and proc.stdout is not None
    if line:
        proc.stdin.write(line + "\n")
        proc.stdin.flush()
    reply = proc.stdout.readline()
    if not reply:
        raise RuntimeError(f"a step worker exited (code {proc.wait()})")
    return dict(json.loads(reply))


def table(samples: dict[str, list[float]], losses: dict[str, float]) -> str:
    """The markdown table of the timed settings; the first is the ratios' reference. ``paired``:
    the median over the repeats of the reference's time over the setting's in that repeat
    (the two steps ran one after the other), which a slow phase of the machine moves less.

    Example:
        >>> print(table({"a": [100.0, 110.0], "b": [50.0, 60.0]}, {"a": 0.1, "b": 0.1}))
        | setting | median ms | inter-quartile spread (ms) | images/s | vs a | paired | first loss |
        |---|---|---|---|---|---|---|
        | a | 105 | 15 | 38.10 | 1.00x | 1.00x | 0.1000 |
        | b | 55 | 15 | 72.73 | 1.91x | 1.92x | 0.1000 |
    """
    ref = next(iter(samples))
    ref_ms = statistics.median(samples[ref])
    rows = [
        f"| setting | median ms | inter-quartile spread (ms) | images/s | vs {ref} | paired | first loss |"
    ]
    rows.append("|---|---|---|---|---|---|---|")
    for k, xs in samples.items():
        q = statistics.quantiles(xs, n=4) if len(xs) >= 2 else [xs[0]] * 3
        med = statistics.median(xs)
        paired = statistics.median(r / x for r, x in zip(samples[ref], xs))
        rows.append(
            f"| {k} | {med:.0f} | {q[2] - q[0]:.0f} | {BATCH * 1e3 / med:.2f} | "
            f"{ref_ms / med:.2f}x | {paired:.2f}x | {losses[k]:.4f} |"
        )
    return "\n".join(rows)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    if args.worker:
        worker(args)
        return 0
    names = args.settings.split(",")
    with _old_tree(args) as old:
        if old is None:
            names = [n for n in names if SETTINGS[n][0] != "old"]
        procs = {}
        try:
            losses: dict[str, float] = {}
            for n in names:  # one at a time: each renders its clips and warms up alone
                tree = old if SETTINGS[n][0] == "old" else ROOT
                assert tree is not None
                procs[n] = _spawn(tree, SETTINGS[n], args)
                ready = _ask(procs[n], "")
                cpu, losses[n] = ready["ready"], ready["loss"]
            wall: dict[str, list[float]] = {n: [] for n in names}
            cpu_time: dict[str, list[float]] = {n: [] for n in names}
            for i in range(args.repeats):
                for n in names if i % 2 == 0 else names[::-1]:
                    r = _ask(procs[n], "step")
                    wall[n].append(r["ms"])
                    cpu_time[n].append(r["cpu_ms"])
        finally:
            for p in procs.values():
                if p.stdin:
                    p.stdin.close()
                p.wait()
    print(
        f"{cpu}; {args.threads} thread(s) unless named; one worker process per setting, in turn; "
        f"{args.repeats} steps each after {max(args.warmup, 1)} warm-up"
    )
    print("\nWall time:\n")
    print(table(wall, losses))
    print("\nCPU time of each worker process (at one thread less moved by other jobs):\n")
    print(table(cpu_time, losses))
    return 0


if __name__ == "__main__":
    sys.exit(main())
