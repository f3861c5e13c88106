"""Faults name themselves and lose nothing (the engine's side of issue 27).

- Every write of a training (checkpoint, ``final.pt``, picture, CSV row, ``config.yaml``) that
  fails gives one :class:`WriteError` line naming the file, the reason, the last good
  checkpoint and the resume command; no temporary file or partial row is left, the lock is
  released, and the run resumes to the uninterrupted run's parameters (bit-exact on CPU).
- The checkpoint path also on a real full file system (a 2 MiB tmpfs, where the machine lets
  us mount one; skipped otherwise).
- One run folder, one training: a live holder is refused by name, a killed one's lock is
  taken over.
- SIGTERM and SIGINT, real signals, at a step, in validation, in a picture, and a second
  signal: exit 143/130, one line, and ``resume="latest"`` continues exactly.
- An unwritable run folder is reported before the first step.
"""

from __future__ import annotations

import errno
import json
import os
import pathlib
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from typing import Any

import pytest
import torch

from dyna_geom.engine import Trainer, load_checkpoint, save_checkpoint
from dyna_geom.engine import checkpoint as checkpoint_module
from dyna_geom.engine import logging as logging_module
from dyna_geom.engine.runlock import LOCK_FILE, RunLockedError, read_lock
from dyna_geom.engine.safeio import WriteError, atomic_write_text, ensure_writable_dir
from dyna_geom.engine.signals import StopRequested, pending_stop, stop_signals

from .engine_toy import ToyTask, build, parser

TOY = pathlib.Path(__file__).with_name("engine_toy.py")
# 48 items, global batch 4 -> 12 steps per epoch, 3 epochs = 36 steps; checkpoint every 5 steps.
ARGS = ["--epochs", "3", "--batch-size", "4", "--ckpt-every", "5", "--log-every", "1"]
NO_SPACE = os.strerror(errno.ENOSPC)
ENV = dict(os.environ, OMP_NUM_THREADS="1")


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def _trainer(run_dir: pathlib.Path, task: ToyTask | None = None) -> tuple[ToyTask, Trainer]:
    toy, train_set, val_set, cfg = build(parser().parse_args(["--run-dir", str(run_dir), *ARGS]))
    if task is not None:
        task.load_state_dict(toy.state_dict())
        toy = task
    trainer = Trainer(toy, train_set, val_set, cfg.train, run_dir, config=cfg, preset="toy",
                      resume_command="RESUME")  # fmt: skip
    return toy, trainer


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> dict[str, torch.Tensor]:
    """The final parameters of the uninterrupted toy run."""
    torch.set_num_threads(1)
    task, trainer = _trainer(tmp_path_factory.mktemp("ref") / "run")
    assert trainer.fit().step == 36
    return {k: v.clone() for k, v in task.state_dict().items()}


def _resume_equals_reference(run: pathlib.Path, reference: dict[str, torch.Tensor]) -> None:
    task, trainer = _trainer(run)
    with torch.no_grad():
        for p in task.parameters():
            p.add_(1.0)  # would show if the weights were not loaded
    assert trainer.fit(resume="latest").step == 36
    for name, value in task.state_dict().items():
        assert torch.equal(value, reference[name]), name


def _assert_clean(run: pathlib.Path) -> None:
    """No temporary file anywhere in the run folder, and the lock released."""
    assert [p.name for p in run.rglob("*") if ".tmp" in p.name] == []
    assert not (run / LOCK_FILE).exists()


def _fail_replace(monkeypatch: pytest.MonkeyPatch, suffix: str, after: int = 0) -> None:
    """``os.replace`` onto a file whose name ends in ``suffix`` raises ENOSPC after ``after``
    successful ones (the temporary file was written; the disk is full at the rename)."""
    real, seen = os.replace, {"n": 0}

    def replace(src: Any, dst: Any) -> None:
        if str(dst).endswith(suffix):
            seen["n"] += 1
            if seen["n"] > after:
                raise OSError(errno.ENOSPC, NO_SPACE)
        real(src, dst)

    monkeypatch.setattr(os, "replace", replace)


# ---------------------------------------------------------------------------- write primitives
def test_atomic_write_failure_is_one_line_and_leaves_the_old_file(
    tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "results.json"
    target.write_text("old")
    _fail_replace(monkeypatch, "results.json")
    with pytest.raises(WriteError) as info:
        atomic_write_text(target, "new")
    assert str(info.value) == f"cannot write {target}: {NO_SPACE}"
    assert info.value.errno == errno.ENOSPC
    assert target.read_text() == "old" and list(tmp_path.iterdir()) == [target]


def test_checkpoint_write_failure_inside_torch_save(
    tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """torch.save hides the writer's OSError in a RuntimeError ('unexpected pos'): the
    original reason is reported, the old checkpoint is intact and no temporary file stays."""
    path = tmp_path / "latest.pt"
    save_checkpoint(path, {"meta": {}, "w": torch.ones(3)})
    calls = {"n": 0}

    def full_disk(fh: Any, data: memoryview) -> None:
        calls["n"] += 1
        if calls["n"] > 2:
            raise OSError(errno.ENOSPC, NO_SPACE)
        fh.write(data)

    monkeypatch.setattr(checkpoint_module, "_write_bytes", full_disk)
    with pytest.raises(WriteError) as info:
        save_checkpoint(path, {"meta": {}, "w": torch.zeros(100_000)}, keep_previous=True)
    assert str(info.value) == f"cannot write {path}: {NO_SPACE}"
    assert info.value.__cause__ is None and info.value.__suppress_context__
    assert torch.equal(load_checkpoint(path)["w"], torch.ones(3))
    assert [p.name for p in tmp_path.iterdir()] == ["latest.pt"]


@pytest.mark.parametrize("full", [True, False])
def test_checkpoint_unexpected_pos_runtime_error(
    tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch, full: bool
) -> None:
    """torch's own short-write error: ENOSPC when the disk is full, else an I/O error line."""
    message = "[enforce fail at inline_container.cc:672] . unexpected pos 180881152 vs 180881040"

    def short_write(*args: Any, **kwargs: Any) -> None:
        raise RuntimeError(message)

    monkeypatch.setattr(torch, "save", short_write)
    monkeypatch.setattr(checkpoint_module, "disk_full", lambda folder: full)
    path = tmp_path / "latest.pt"
    with pytest.raises(WriteError) as info:
        save_checkpoint(path, {"w": torch.ones(1)})
    reason = NO_SPACE if full else f"torch.save could not write the file ({message})"
    assert str(info.value) == f"cannot write {path}: {reason}"
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------- training writes
@pytest.mark.parametrize(
    ("what", "suffix", "after", "file", "last_good"),
    [
        ("checkpoint", "latest.pt", 1, "checkpoints/latest.pt", 5),
        ("final.pt", "final.pt", 0, "final.pt", 36),
        ("picture", ".png", 0, "pictures/step_0000012.png", 10),
        ("config.yaml", "config.yaml", 0, "config.yaml", None),
    ],
)
def test_failed_training_write_is_one_line_and_resumes(
    tmp_path: pathlib.Path,
    monkeypatch: pytest.MonkeyPatch,
    reference: dict[str, torch.Tensor],
    what: str,
    suffix: str,
    after: int,
    file: str,
    last_good: int | None,
) -> None:
    run = tmp_path / "run"
    _, trainer = _trainer(run)
    with monkeypatch.context() as patch:
        _fail_replace(patch, suffix, after)
        with pytest.raises(WriteError) as info:
            trainer.fit()
    if last_good is None:
        advice = "no checkpoint was written yet: nothing to resume, start the run again"
    else:
        advice = (
            f"the last good checkpoint is {run}/checkpoints/latest.pt (step {last_good}); "
            "resume with: RESUME"
        )
    assert str(info.value) == f"cannot write {run / file}: {NO_SPACE}; {advice}", what
    _assert_clean(run)
    assert not (run / file).exists() or what == "checkpoint"
    if last_good is None:
        assert not (run / "checkpoints").exists()
        return
    assert load_checkpoint(run / "checkpoints" / "latest.pt")["step"] == last_good
    _resume_equals_reference(run, reference)


def test_failed_csv_row_leaves_no_partial_row(
    tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch, reference: dict[str, torch.Tensor]
) -> None:
    calls = {"n": 0}
    real = logging_module._write_fd

    def half_then_full(fd: int, data: memoryview) -> int:
        calls["n"] += 1
        if calls["n"] == 7:  # the row of step 7: half of it lands, then the disk is full
            os.write(fd, data[: len(data) // 2])
            raise OSError(errno.ENOSPC, NO_SPACE)
        return real(fd, data)

    run = tmp_path / "run"
    _, trainer = _trainer(run)
    with monkeypatch.context() as patch:
        patch.setattr(logging_module, "_write_fd", half_then_full)
        with pytest.raises(WriteError) as info:
            trainer.fit()
    assert str(info.value) == (
        f"cannot write {run / 'train.csv'}: {NO_SPACE}; the last good checkpoint is "
        f"{run}/checkpoints/latest.pt (step 5); resume with: RESUME"
    )
    lines = (run / "train.csv").read_text().splitlines()
    assert len(lines) == 7 and lines[-1].startswith("6,")  # header + steps 1-6, whole rows
    _assert_clean(run)
    _resume_equals_reference(run, reference)


@pytest.fixture
def tmpfs(tmp_path: pathlib.Path) -> Iterator[pathlib.Path]:
    """A 2 MiB tmpfs (a real small file system), where this machine allows mounting one."""
    mnt = tmp_path / "tmpfs"
    mnt.mkdir()
    if not hasattr(os, "geteuid") or os.geteuid() != 0:
        pytest.skip(
            "mounting a tmpfs needs root; the full-disk case runs with monkeypatched writes"
        )
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)],
                          capture_output=True, text=True)  # fmt: skip
    if proc.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {proc.stderr.strip() or proc.returncode}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def _fill(folder: pathlib.Path) -> pathlib.Path:
    """Write a file until the file system is full; returns it."""
    filler = folder / "filler.bin"
    with open(filler, "wb", buffering=0) as fh:
        chunk = b"\0" * 4096
        try:
            while True:
                fh.write(chunk)
        except OSError as err:
            assert err.errno == errno.ENOSPC
    return filler


def test_full_disk_during_a_checkpoint_on_a_real_file_system(
    tmpfs: pathlib.Path, reference: dict[str, torch.Tensor]
) -> None:
    """The disk fills up after the step-5 checkpoint; the step-10 one fails in torch.save."""

    class FillsTheDisk(ToyTask):
        def training_step(self, batch, step_info):  # type: ignore[no-untyped-def]
            if step_info.step == 7:
                _fill(tmpfs)
            return super().training_step(batch, step_info)

    run = tmpfs / "run"
    _, trainer = _trainer(run, FillsTheDisk())
    trainer.cfg.log_every = 100  # the checkpoint is the first write after the disk is full
    with pytest.raises(WriteError) as info:
        trainer.fit()
    latest = run / "checkpoints" / "latest.pt"
    assert str(info.value) == (
        f"cannot write {latest}: {NO_SPACE}; the last good checkpoint is {latest} (step 5); "
        "resume with: RESUME"
    )
    assert load_checkpoint(latest)["step"] == 5
    _assert_clean(run)
    (tmpfs / "filler.bin").unlink()
    _resume_equals_reference(run, reference)


# ---------------------------------------------------------------------------- the run folder
def _writable_checks_apply() -> str | None:
    """Why a chmod-0o500 folder would not stop this process's writes (root), else None."""
    if hasattr(os, "geteuid") and os.geteuid() == 0:
        return "running as root: a chmod 0o500 folder does not stop writes"
    return None


def test_unwritable_run_folder_is_reported_before_the_first_step(tmp_path: pathlib.Path) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    run = blocker / "run"
    task, trainer = _trainer(run)
    with pytest.raises(WriteError) as info:
        trainer.fit()
    assert str(info.value) == f"cannot write {run} (run folder): Not a directory"
    assert task.seen == []  # before the first step


def test_read_only_run_folder_is_reported_before_the_first_step(tmp_path: pathlib.Path) -> None:
    run = tmp_path / "ro"
    run.mkdir()
    why_not = _writable_checks_apply()
    if why_not is not None:
        proc = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(run)],
                              capture_output=True, text=True)  # fmt: skip
        if proc.returncode:
            pytest.skip(f"{why_not}, and no read-only tmpfs can be mounted here")
        reason = os.strerror(errno.EROFS)
    else:
        run.chmod(0o500)
        reason = os.strerror(errno.EACCES)
    try:
        task, trainer = _trainer(run)
        with pytest.raises(WriteError) as info:
            trainer.fit()
        assert str(info.value) == f"cannot write {run} (run folder): {reason}"
        assert task.seen == []
    finally:
        if why_not is not None:
            subprocess.run(["umount", "-l", str(run)], capture_output=True)
        else:
            run.chmod(0o700)


def _toy_process(run: pathlib.Path, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, str(TOY), "--run-dir", str(run), *ARGS, *extra],
                            env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)  # fmt: skip


def _wait_for(path: pathlib.Path, proc: subprocess.Popen[str], timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while not path.is_file():
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else proc.returncode
        assert time.monotonic() < deadline, f"no {path} within {timeout} s"
        time.sleep(0.02)


def test_live_training_holds_the_folder_and_a_killed_ones_lock_is_taken_over(
    tmp_path: pathlib.Path, reference: dict[str, torch.Tensor]
) -> None:
    run = tmp_path / "run"
    holder = _toy_process(run, "--sleep", "0.1")
    try:
        _wait_for(run / "checkpoints" / "latest.pt", holder)
        info = read_lock(run)
        assert info is not None and info["pid"] == holder.pid
        task, trainer = _trainer(run)
        with pytest.raises(RunLockedError) as refused:
            trainer.fit(resume="latest")
        assert str(refused.value) == (
            f"run folder {run} is in use by another training (pid {holder.pid} on host "
            f"{socket.gethostname()}, since {info['started']}); wait for it to end, stop it, or "
            "use another --run-dir"
        )
        assert task.seen == [] and read_lock(run) == info  # refused before any step
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait(timeout=30)
    assert read_lock(run) == info  # the killed training's lock stays behind ...
    _resume_equals_reference(run, reference)  # ... and is taken over
    assert not (run / LOCK_FILE).exists()  # released at the end


def test_lock_with_a_dead_pid_is_taken_over_and_released_on_error(tmp_path: pathlib.Path) -> None:
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    run = tmp_path / "run"
    run.mkdir()
    stale = {"pid": dead.pid, "host": socket.gethostname(), "started": "2026-01-01 00:00:00"}
    (run / LOCK_FILE).write_text(json.dumps(stale))

    class Dies(ToyTask):
        def training_step(self, batch, step_info):  # type: ignore[no-untyped-def]
            assert read_lock(run)["pid"] == os.getpid()  # type: ignore[index]
            raise RuntimeError("boom")

    _, trainer = _trainer(run, Dies())
    with pytest.raises(RuntimeError, match="boom"):
        trainer.fit()
    assert not (run / LOCK_FILE).exists()


def test_lock_of_another_live_process_refuses(tmp_path: pathlib.Path) -> None:
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        run = tmp_path / "run"
        run.mkdir()
        lock = {"pid": live.pid, "host": socket.gethostname(), "started": "2026-01-01 00:00:00"}
        (run / LOCK_FILE).write_text(json.dumps(lock))
        task, trainer = _trainer(run)
        with pytest.raises(RunLockedError, match=f"pid {live.pid} on host "):
            trainer.fit()
        assert task.seen == [] and read_lock(run) == lock
    finally:
        live.kill()
        live.wait()


# ---------------------------------------------------------------------------- stop signals
@pytest.mark.parametrize(
    ("sig", "where", "count", "expected"),
    [
        ("SIGTERM", "step7", 1, "stopped by SIGTERM at step 8: checkpoint {latest}; "
         "resume with: {resume}"),
        ("SIGINT", "validation", 1, "stopped by SIGINT at step 12: checkpoint {latest}; "
         "resume with: {resume}"),
        ("SIGTERM", "picture", 1, "stopped by SIGTERM at step 12: checkpoint {latest}; "
         "resume with: {resume}"),
        ("SIGINT", "picture", 2, "stopped by SIGINT at step 12 (a second signal: no new "
         "checkpoint); the last good checkpoint is {latest} (step 10); resume with: {resume}"),
    ],
)  # fmt: skip
def test_stop_signal_leaves_a_resumable_folder(
    tmp_path: pathlib.Path,
    reference: dict[str, torch.Tensor],
    sig: str,
    where: str,
    count: int,
    expected: str,
) -> None:
    """The subprocess signals itself (a real signal) at a step, in validation or a picture."""
    run = tmp_path / "run"
    proc = _toy_process(run, "--signal-at", where, "--signal", sig, "--signal-count", str(count))
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 128 + getattr(signal, sig), stderr
    latest = run / "checkpoints" / "latest.pt"
    resume = f"Trainer(..., run_dir={str(run)!r}).fit(resume='latest')"
    assert stderr.strip().splitlines() == [expected.format(latest=latest, resume=resume)]
    _assert_clean(run)
    _resume_equals_reference(run, reference)


def test_sigterm_from_outside_mid_training(
    tmp_path: pathlib.Path, reference: dict[str, torch.Tensor]
) -> None:
    run = tmp_path / "run"
    proc = _toy_process(run, "--sleep", "0.05")
    _wait_for(run / "checkpoints" / "latest.pt", proc)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 143, stderr
    (line,) = stderr.strip().splitlines()
    step = load_checkpoint(run / "checkpoints" / "latest.pt")["step"]
    assert line.startswith(f"stopped by SIGTERM at step {step}: checkpoint ")
    assert 5 <= step < 36
    _assert_clean(run)
    _resume_equals_reference(run, reference)


def test_ensure_writable_dir_without_creating(tmp_path: pathlib.Path) -> None:
    target = tmp_path / "new" / "out"
    assert ensure_writable_dir(target, "--output", create=False) == target
    assert not (tmp_path / "new").exists()


def test_stop_signals_defer_nest_and_never_lose_a_signal() -> None:
    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    with pytest.raises(StopRequested) as immediate:
        with stop_signals(defer=False):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1)  # not reached: the handler raises
    assert immediate.value.exit_code == 130 and str(immediate.value) == "stopped by SIGINT"
    with pytest.raises(StopRequested) as late:
        with stop_signals(defer=False):
            with stop_signals(defer=True):
                os.kill(os.getpid(), signal.SIGTERM)
                assert pending_stop() == signal.SIGTERM  # recorded, not raised
            raise AssertionError("leaving the deferring block raises the pending signal")
    assert late.value.exit_code == 143 and pending_stop() is None
    assert {sig: signal.getsignal(sig) for sig in before} == before  # handlers restored
