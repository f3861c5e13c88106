"""Fault tolerance: a run SIGKILLed mid-epoch and resumed equals an uninterrupted run exactly."""

from __future__ import annotations

import csv
import pathlib
import signal
import subprocess
import sys
import time

import pytest
import torch

from dyna_geom.engine import Trainer, load_checkpoint

from .engine_toy import ToyDataset, ToyTask, build, parser

TOY = pathlib.Path(__file__).with_name("engine_toy.py")
# 48 items, global batch 4 -> 12 steps per epoch, 3 epochs = 36 steps; checkpoint every 5 steps.
ARGS = ["--epochs", "3", "--batch-size", "4", "--ckpt-every", "5", "--log-every", "1"]


@pytest.fixture
def one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def _rows(path: pathlib.Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _fit_in_process(run_dir: pathlib.Path, resume: str | None = None) -> tuple[ToyTask, object]:
    task, train_set, val_set, cfg = build(parser().parse_args(["--run-dir", str(run_dir), *ARGS]))
    result = Trainer(task, train_set, val_set, cfg.train, run_dir, config=cfg, preset="toy").fit(
        resume=resume
    )
    return task, result


def _last_logged_step(csv_path: pathlib.Path) -> int:
    try:
        lines = csv_path.read_text().strip().splitlines()
    except FileNotFoundError:
        return 0
    if len(lines) < 2:
        return 0
    try:
        return int(lines[-1].split(",")[0])
    except ValueError:
        return 0


@pytest.mark.slow
def test_sigkill_mid_epoch_then_resume_continues_exactly(
    tmp_path: pathlib.Path, one_thread
) -> None:
    # 1. the uninterrupted reference run (in this process)
    ref_task, ref = _fit_in_process(tmp_path / "ref")
    assert ref.step == 36 and ref.epoch == 3

    # 2. the same run in a subprocess, slowed down, SIGKILLed after the step-15 checkpoint
    run = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, str(TOY), "--run-dir", str(run), *ARGS, "--sleep", "0.1"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    deadline = time.time() + 60
    try:
        while _last_logged_step(run / "train.csv") < 17:
            assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
            assert time.time() < deadline, "the training subprocess made no progress"
            time.sleep(0.02)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    killed_at = _last_logged_step(run / "train.csv")
    assert 17 <= killed_at < 36

    state = load_checkpoint(run / "checkpoints" / "latest.pt")
    ckpt_step = state["step"]
    assert ckpt_step == 15 or (ckpt_step == 20 and killed_at >= 20)
    assert state["epoch"] == 1 and 0 < state["batch_in_epoch"] < 12  # mid-epoch
    assert state["batch_in_epoch"] == ckpt_step - 12
    assert state["sampler"]["start"] == state["batch_in_epoch"] * 4

    # 3. resume in a fresh model (different init would show if weights were not loaded)
    torch.manual_seed(123)
    task, train_set, val_set, cfg = build(parser().parse_args(["--run-dir", str(run), *ARGS]))
    with torch.no_grad():
        for p in task.parameters():
            p.add_(1.0)
    res = Trainer(task, train_set, val_set, cfg.train, run, config=cfg, preset="toy").fit(
        resume="latest"
    )
    assert res.step == ref.step == 36 and res.epoch == 3
    assert res.resumed_from == run / "checkpoints" / "latest.pt"
    # the resumed run saw exactly the batches the uninterrupted one saw after the checkpoint
    assert task.seen == ref_task.seen[ckpt_step:]
    assert task.epochs_started == [1, 2]
    # identical final parameters: the run continued exactly (bit-exact on CPU)
    for (name, a), b in zip(ref_task.state_dict().items(), task.state_dict().values()):
        assert torch.equal(a, b), name

    # the loss curve continues from the checkpoint: steps 1..36 once each, equal to the reference
    rows, ref_rows = _rows(run / "train.csv"), _rows(tmp_path / "ref" / "train.csv")
    assert [int(r["step"]) for r in rows] == list(range(1, 37))
    assert [r["loss"] for r in rows] == [r["loss"] for r in ref_rows]
    assert [r["val_mse"] for r in _rows(run / "val.csv")] == [
        r["val_mse"] for r in _rows(tmp_path / "ref" / "val.csv")
    ]
    assert (run / "final.pt").is_file()
    final = load_checkpoint(run / "final.pt", expected={"preset": "toy"})
    assert final["step"] == 36


def test_exception_mid_run_then_resume_equals_uninterrupted(
    tmp_path: pathlib.Path, one_thread
) -> None:
    """Fast in-process variant: the run dies with an exception after step 8 (checkpoint at 5)."""
    ref_task, ref = _fit_in_process(tmp_path / "ref")

    class Boom(RuntimeError):
        pass

    class DyingTask(ToyTask):
        def training_step(self, batch, step_info):  # type: ignore[no-untyped-def]
            if step_info.step == 8:
                raise Boom("pre-empted")
            return super().training_step(batch, step_info)

    run = tmp_path / "run"
    task, train_set, val_set, cfg = build(parser().parse_args(["--run-dir", str(run), *ARGS]))
    dying = DyingTask(lr=cfg.lr)
    dying.load_state_dict(task.state_dict())
    with pytest.raises(Boom):
        Trainer(dying, train_set, val_set, cfg.train, run, config=cfg, preset="toy").fit()
    assert load_checkpoint(run / "checkpoints" / "latest.pt")["step"] == 5

    resumed, res = _fit_in_process(run, resume="latest")
    assert res.step == 36
    for a, b in zip(ref_task.parameters(), resumed.parameters()):
        assert torch.equal(a, b)
    assert [int(r["step"]) for r in _rows(run / "train.csv")] == list(range(1, 37))


def test_toy_dataset_is_fixed() -> None:
    a, b = ToyDataset(4), ToyDataset(4)
    assert torch.equal(a[3]["image"], b[3]["image"]) and int(a[3]["index"]) == 3
