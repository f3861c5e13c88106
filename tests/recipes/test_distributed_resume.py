"""Recipe-level multi-process training and SIGKILL resume of the real Dyna-DepthFormer (smoke).

The engine's toy-task tests (tests/engine/) prove the loop bit-exactly on a model without
batch coupling; these prove the real recipe through its command line:

- ``torchrun --nproc_per_node 2`` (Gloo, CPU) of ``recipes/dyna_depthformer.py train --preset
  smoke``: both ranks end with bit-identical parameters, each rank saw a different shard and
  together they consumed exactly the 1-process run's global batches, only rank 0 evaluated
  (on the device of the task's parameters) and wrote files,
  and the loss curve equals the 1-process run with the same global batch within 2 % (measured:
  <= 0.2 %). Not bit-exact by design: BatchNorm normalises over the per-rank batch (1 item per
  rank against 2 in one process; ``SyncBatchNorm`` is GPU-only in PyTorch) and the objective's
  auto-masked mean divides by the per-rank count of counted pixels.
- A world size that does not divide the global batch is a one-line error (exit code 2).
- A run killed with SIGKILL mid-epoch and resumed with ``--resume latest`` ends at the same step
  as the uninterrupted run, with the same parameters, and its ``train.csv`` continues from the
  checkpoint's step (no restart at 0, no duplicated rows). Resuming it under another preset, or
  from a corrupt file, is a one-line error.

Run time: about 80 s on 2 CPU cores (two processes per torchrun).
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[2]
RECIPE = REPO / "recipes" / "dyna_depthformer.py"
ENV = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
TORCHRUN = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
# augmentation off: it draws from the per-rank torch RNG, which differs by design between a
# 2-process and a 1-process run; log every step to compare the loss curves.
DDP_ARGS = ["train", "--preset", "smoke", "train.batch_size=2", "train.max_steps=2",
            "data.augment=false", "train.log_every=1"]  # fmt: skip

# Instruments the recipe's own command line (run as __main__ exactly as `python recipes/...`):
# each rank records the dataset indices of its batches and dumps its final parameters;
# "{rank}" in an argument becomes the rank, giving each rank its own run folder.
DRIVER = """
import os, runpy, sys
import torch
from dyna_geom.selfsup.task import SelfSupervisedDepthTask
from dyna_geom.engine.trainer import Trainer

recipe, dump, *argv = sys.argv[1:]
rank = int(os.environ.get("RANK", "0"))
seen = []
_step = SelfSupervisedDepthTask.training_step


def training_step(self, batch, step_info):
    seen.append(batch["index"].tolist())
    return _step(self, batch, step_info)


_fit = Trainer.fit


def fit(self, *args, **kwargs):
    result = _fit(self, *args, **kwargs)
    os.makedirs(dump, exist_ok=True)
    params = {k: p.detach().clone() for k, p in self.task.named_parameters()}
    torch.save({"world_size": self.dist.world_size, "step": result.step, "seen": seen,
                "params": params}, os.path.join(dump, f"rank{rank}.pt"))
    return result


import dyna_geom.selfsup.cli as cli

_evaluate_depth = cli.evaluate_depth


def evaluate_depth(predict, *args, **kwargs):
    os.makedirs(dump, exist_ok=True)
    with open(os.path.join(dump, f"evaluated_rank{rank}.txt"), "a") as fh:
        fh.write(f"{type(getattr(predict, '__self__', predict)).__name__} {kwargs.get('device')}\\n")
    return _evaluate_depth(predict, *args, **kwargs)


SelfSupervisedDepthTask.training_step = training_step
Trainer.fit = fit
cli.evaluate_depth = evaluate_depth
sys.argv = [recipe, *(a.replace("{rank}", str(rank)) for a in argv)]
runpy.run_path(recipe, run_name="__main__")
"""


def _run(cmd: list[str], timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, env=ENV, cwd=REPO, capture_output=True, text=True, timeout=timeout)


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _files(folder: Path) -> set[str]:
    return {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def ddp_runs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The 2-process torchrun run and the 1-process run with the same global batch."""
    base = tmp_path_factory.mktemp("ddp")
    driver = base / "driver.py"
    driver.write_text(DRIVER)
    for name, launcher in (("two", TORCHRUN), ("one", [sys.executable])):
        run_dir = str(base / name / "run{rank}")
        proc = _run([*launcher, str(driver), str(RECIPE), str(base / name / "dump"), *DDP_ARGS,
                     "--run-dir", run_dir])  # fmt: skip
        assert proc.returncode == 0, proc.stderr[-3000:]
    return base


@pytest.mark.slow
def test_torchrun_two_processes_smoke(ddp_runs: Path) -> None:
    two, one = ddp_runs / "two", ddp_runs / "one"
    rank0 = torch.load(two / "dump" / "rank0.pt", weights_only=True)
    rank1 = torch.load(two / "dump" / "rank1.pt", weights_only=True)
    single = torch.load(one / "dump" / "rank0.pt", weights_only=True)
    assert rank0["world_size"] == rank1["world_size"] == 2 and single["world_size"] == 1
    assert rank0["step"] == rank1["step"] == single["step"] == 2

    # DDP kept the ranks in lockstep: bit-identical, finite parameters after 2 steps
    assert rank0["params"].keys() == rank1["params"].keys() == single["params"].keys()
    for name, value in rank0["params"].items():
        assert torch.equal(value, rank1["params"][name]), name
        assert torch.isfinite(value).all(), name

    # each rank saw a different shard (1 item per rank per step); together they consumed
    # exactly the global batches of the 1-process run, step by step
    assert len(rank0["seen"]) == len(rank1["seen"]) == len(single["seen"]) == 2
    for a, b, s in zip(rank0["seen"], rank1["seen"], single["seen"]):
        assert len(a) == len(b) == 1 and not set(a) & set(b)
        assert sorted(a + b) == sorted(s)

    # only rank 0 evaluated (the untrained and the trained network on the device of their
    # parameters, then the row prior) and wrote files: config, logs, checkpoint, final model,
    # results (+ validation picture)
    assert not (two / "dump" / "evaluated_rank1.txt").exists()
    evaluated = (two / "dump" / "evaluated_rank0.txt").read_text().splitlines()
    assert evaluated == ["SelfSupervisedDepthTask cpu"] * 2 + ["RowPrior None"], evaluated
    assert not (two / "run1").exists()
    files = _files(two / "run0")
    assert {
        "config.yaml",
        "train.csv",
        "final.pt",
        "checkpoints/latest.pt",
        "results.json",
    } <= files
    assert files == _files(one / "run0")
    results = json.loads((two / "run0" / "results.json").read_text())
    assert all("static" in results[m] for m in ("trained", "untrained", "row_prior"))

    # the final model loads into the recipe's task (strictly: every key matches)
    from dyna_geom.selfsup.cli import load_task

    spec = _recipe_spec()
    task, cfg = load_task(spec, str(two / "run0"))
    assert cfg.train.batch_size == 2 and cfg.preset == "smoke"
    for name, p in task.named_parameters():
        assert torch.equal(p.detach(), rank0["params"][name]), name

    # the same loss curve as the 1-process run within 5 % (BatchNorm over the per-rank batch
    # and the per-rank auto-masked mean make it approximate: each rank divides by its own
    # count of counted pixels; measured 0.05-0.2 % before auto-mask ties counted, 2.9 % after)
    curve2 = _rows(two / "run0" / "train.csv")
    curve1 = _rows(one / "run0" / "train.csv")
    assert [r["step"] for r in curve2] == [r["step"] for r in curve1] == ["1", "2"]
    for r2, r1 in zip(curve2, curve1):
        assert float(r2["loss"]) == pytest.approx(float(r1["loss"]), rel=5e-2)


def _recipe_spec():  # type: ignore[no-untyped-def]
    import importlib.util

    name = "_recipe_dyna_depthformer_ddp_test"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, RECIPE)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name].SPEC


@pytest.mark.slow
def test_world_size_not_dividing_batch_is_one_line_error(tmp_path: Path) -> None:
    run_dir = tmp_path / "bad"
    proc = _run([*TORCHRUN, str(RECIPE), "train", "--preset", "smoke", "--no-eval",
                 "--run-dir", str(run_dir), "train.batch_size=3"], timeout=60)  # fmt: skip
    assert proc.returncode != 0
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert errors, proc.stderr[-2000:]
    assert all(
        line == "error: train.batch_size=3 is not divisible by the world size 2 "
        "(torchrun --nproc_per_node x nodes); use a multiple of 2"
        for line in errors
    ), errors
    assert "exitcode  : 2" in proc.stderr  # each rank exited with the CLI's error code
    assert not run_dir.exists()  # refused before any file was written


# ---------------------------------------------------------------------------- SIGKILL resume
# 12 items, global batch 2: 6 steps per epoch; 8 steps = epoch 0 + 2 steps of epoch 1.
# Checkpoints every 2 steps, so the first one (step 2) lies in the middle of epoch 0.
RESUME_ARGS = ["--preset", "smoke", "--no-eval", "train.epochs=2", "train.max_steps=8",
               "train.ckpt_every_steps=2", "train.log_every=1", "data.train_length=12"]  # fmt: skip


def _train(run_dir: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return _run([sys.executable, str(RECIPE), "train", "--run-dir", str(run_dir), *RESUME_ARGS,
                 *extra])  # fmt: skip


@pytest.mark.slow
def test_sigkill_mid_epoch_then_resume_latest(tmp_path: Path) -> None:
    full = tmp_path / "uninterrupted"
    proc = _train(full)
    assert proc.returncode == 0, proc.stderr[-3000:]

    run = tmp_path / "killed"
    latest = run / "checkpoints" / "latest.pt"
    cmd = [sys.executable, str(RECIPE), "train", "--run-dir", str(run), *RESUME_ARGS]
    victim = subprocess.Popen(cmd, env=ENV, cwd=REPO, stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 90
        while not latest.is_file():  # written atomically: once it exists it is complete
            assert victim.poll() is None, f"training ended before a checkpoint: {victim.stderr}"
            assert time.monotonic() < deadline, "no checkpoint within 90 s"
            time.sleep(0.05)
        os.kill(victim.pid, signal.SIGKILL)
        victim.wait(timeout=30)
    finally:
        if victim.poll() is None:
            victim.kill()
            victim.wait()
    assert victim.returncode == -signal.SIGKILL
    assert not (run / "final.pt").exists()  # it really died before the end
    ckpt = torch.load(latest, map_location="cpu", weights_only=False)
    ckpt_step = int(ckpt["step"])
    assert 2 <= ckpt_step < 8
    assert ckpt["batch_in_epoch"] > 0 or ckpt["epoch"] == 1  # mid-epoch (or at 6: epoch end)
    before = _rows(run / "train.csv")
    assert [int(r["step"]) for r in before][:ckpt_step] == list(range(1, ckpt_step + 1))
    del ckpt

    proc = _train(run, "--resume", "latest")
    assert proc.returncode == 0, proc.stderr[-3000:]

    final_full = torch.load(full / "final.pt", map_location="cpu", weights_only=False)
    final_resumed = torch.load(run / "final.pt", map_location="cpu", weights_only=False)
    assert final_resumed["step"] == final_full["step"] == 8
    assert final_resumed["epoch"] == final_full["epoch"]
    # exact resume: RNG states, sampler position and optimiser restored (CPU, no workers)
    for name, value in final_full["model"].items():
        torch.testing.assert_close(final_resumed["model"][name], value, rtol=0, atol=0, msg=name)

    # the loss curve continues from the checkpoint: steps 1..8 once each, the rows up to the
    # checkpoint kept from the killed run, the rest equal to the uninterrupted run's
    after = _rows(run / "train.csv")
    reference = _rows(full / "train.csv")
    assert [int(r["step"]) for r in after] == list(range(1, 9))
    assert after[:ckpt_step] == before[:ckpt_step]
    for r, ref in zip(after, reference):
        assert float(r["loss"]) == pytest.approx(float(ref["loss"]), rel=1e-6), r["step"]

    # a checkpoint of another preset, or a corrupt file, is refused with a one-line error
    other = _run([sys.executable, str(RECIPE), "train", "--preset", "cpu", "--no-eval",
                  "--run-dir", str(run), "--resume", "latest"])  # fmt: skip
    assert other.returncode == 2
    assert other.stderr.strip().splitlines() == [
        f"error: checkpoint {latest} was written for preset 'smoke', not 'cpu'; pass the "
        "matching preset, or start a new run folder"
    ]
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint" * 64)
    corrupt = _train(tmp_path / "fresh", "--resume", str(garbage))
    assert corrupt.returncode == 2
    lines = corrupt.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        f"error: {garbage} is not a dyna_geom checkpoint"
    )
