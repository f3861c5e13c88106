"""Faults of the recipes' command line name themselves in one line (issue 27), smoke preset.

- ``train``: SIGTERM sent from outside mid-training exits 143 with one line whose resume
  command, run as printed, finishes the run; SIGINT during the final evaluation exits 130
  and ``evaluate`` completes the folder; a folder held by a live training, an unwritable run
  folder, a failed ``results.json`` and a collapsed training are one ``error:`` line each
  (exit code 1).
- ``predict``: an unreadable frame (a truncated PNG) stops the run as before
  (``--on-bad-frame stop``) or is listed in ``predict.json`` and passed over (``skip``), the
  next frame taking the last good one as its source; ``DepthStream`` likewise; a failed
  write of a depth map, a colour map, ``predict.json`` or the mp4 is one line, leaving no
  partial file; an unwritable ``--output`` is refused before the first frame.
"""

from __future__ import annotations

import errno
import json
import os
import shlex
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import cv2
import numpy as np
import pytest
import torch
from helpers import load_recipe

from dyna_geom.engine.runlock import LOCK_FILE
from dyna_geom.engine.safeio import WriteError
from dyna_geom.selfsup.predict import predict
from dyna_geom.selfsup.predictor import DepthPredictor

REPO = Path(__file__).resolve().parents[2]
RECIPE = REPO / "recipes" / "dyna_depthformer.py"
ENV = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
DYNA = load_recipe("dyna_depthformer")
NO_SPACE = os.strerror(errno.ENOSPC)
# 12 items, global batch 2: 6 steps per epoch, 8 steps; a checkpoint every 2 steps.
TRAIN = ["--preset", "smoke", "--no-eval", "train.epochs=2", "train.max_steps=8",
         "train.ckpt_every_steps=2", "train.log_every=1", "data.train_length=12"]  # fmt: skip


def _run(cmd: list[str], timeout: float = 180) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, env=ENV, cwd=REPO, capture_output=True, text=True, timeout=timeout)


def _one_line(stderr: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in stderr, stderr[-3000:]
    return lines[0]


def _error_line(capsys: pytest.CaptureFixture[str]) -> str:
    return _one_line(capsys.readouterr().err)


# ---------------------------------------------------------------------------- train
@pytest.mark.slow
def test_sigterm_mid_training_then_the_printed_command_resumes(tmp_path: Path) -> None:
    run = tmp_path / "run"
    latest = run / "checkpoints" / "latest.pt"
    victim = subprocess.Popen([sys.executable, str(RECIPE), "train", "--run-dir", str(run), *TRAIN],
                              env=ENV, cwd=REPO, stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while not latest.is_file():
            assert victim.poll() is None, victim.stderr.read() if victim.stderr else ""
            assert time.monotonic() < deadline, "no checkpoint within 120 s"
            time.sleep(0.05)
        victim.send_signal(signal.SIGTERM)
        _, stderr = victim.communicate(timeout=60)
    finally:
        if victim.poll() is None:
            victim.kill()
            victim.wait()
    assert victim.returncode == 143, stderr[-3000:]
    step = int(torch.load(latest, map_location="cpu", weights_only=False)["step"])
    head = f"stopped by SIGTERM at step {step}: checkpoint {latest}; resume with: "
    line = _one_line(stderr)
    assert line.startswith(head) and 2 <= step < 8, line
    assert not (run / "final.pt").exists() and not (run / LOCK_FILE).exists()
    command = shlex.split(line.removeprefix(head))
    assert command[:2] == ["python", str(RECIPE)] and "--resume" in command
    resumed = _run([sys.executable, *command[1:]])
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert torch.load(run / "final.pt", map_location="cpu", weights_only=False)["step"] == 8


# Instruments the recipe's command line: SIGINT (a real signal) at the start of the final
# evaluation, after training has written final.pt.
SIGINT_IN_FINAL_EVALUATION = """
import os, runpy, signal, sys
import dyna_geom.selfsup.cli as cli

_final = cli._final_evaluation


def final_evaluation(*args, **kwargs):
    os.kill(os.getpid(), signal.SIGINT)
    return _final(*args, **kwargs)


cli._final_evaluation = final_evaluation
sys.argv = sys.argv[1:]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


@pytest.mark.slow
def test_sigint_in_the_final_evaluation_leaves_a_folder_evaluate_completes(
    tmp_path: Path,
) -> None:
    run = tmp_path / "run"
    driver = tmp_path / "driver.py"
    driver.write_text(SIGINT_IN_FINAL_EVALUATION)
    proc = _run([sys.executable, str(driver), str(RECIPE), "train", "--preset", "smoke",
                 "--run-dir", str(run)])  # fmt: skip
    assert proc.returncode == 130, proc.stderr[-3000:]
    evaluate = shlex.join(["python", str(RECIPE), "evaluate", "--checkpoint", str(run)])
    assert _one_line(proc.stderr) == (
        f"stopped by SIGINT during the final evaluation: training is complete "
        f"({run / 'final.pt'}); evaluate with: {evaluate}"
    )
    assert not (run / "results.json").exists() and not (run / LOCK_FILE).exists()
    done = _run([sys.executable, str(RECIPE), "evaluate", "--checkpoint", str(run)])
    assert done.returncode == 0, done.stderr[-3000:]
    assert json.loads((run / "eval_test.json").read_text())["metrics"]


def test_train_into_a_folder_held_by_a_live_training_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        run = tmp_path / "run"
        run.mkdir()
        lock = {"pid": live.pid, "host": socket.gethostname(), "started": "2026-12-24 09:00:00"}
        (run / LOCK_FILE).write_text(json.dumps(lock))
        assert DYNA.main(DYNA.SPEC, ["train", "--run-dir", str(run), *TRAIN]) == 1
        assert _error_line(capsys) == (
            f"error: run folder {run} is in use by another training (pid {live.pid} on host "
            f"{socket.gethostname()}, since 2026-12-24 09:00:00); wait for it to end, stop it, "
            "or use another --run-dir"
        )
        assert sorted(p.name for p in run.iterdir()) == [LOCK_FILE]
    finally:
        live.kill()
        live.wait()


def test_train_into_an_uncreatable_run_folder_is_refused_before_training(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import dyna_geom.selfsup.cli as cli

    def no_evaluation(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("evaluated before the run folder was checked")

    monkeypatch.setattr(cli, "_evaluate_task", no_evaluation)
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    run = blocker / "run"
    assert DYNA.main(DYNA.SPEC, ["train", "--preset", "smoke", "--run-dir", str(run)]) == 1
    assert _error_line(capsys) == f"error: cannot write {run} (run folder): Not a directory"


@pytest.mark.slow
def test_failed_results_json_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    real = os.replace

    def replace(src: Any, dst: Any) -> None:
        if str(dst).endswith("results.json"):
            raise OSError(errno.ENOSPC, NO_SPACE)
        real(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    run = tmp_path / "run"
    assert DYNA.main(DYNA.SPEC, ["train", "--preset", "smoke", "--run-dir", str(run)]) == 1
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line == f"error: cannot write {run / 'results.json'}: {NO_SPACE}"
    assert not (run / "results.json").exists() and (run / "final.pt").is_file()
    assert [p.name for p in run.iterdir() if ".tmp" in p.name or p.name == LOCK_FILE] == []


def test_a_collapsed_training_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The trainer's collapse stop (``train.collapse_key``) reaches the user as one line."""
    from dyna_geom.engine.trainer import Trainer, TrainingCollapsedError

    message = "stopping: the run has collapsed: counted has been below 0.6 x ..."

    def collapse(self: Trainer, row: Any) -> None:
        raise TrainingCollapsedError(message)

    monkeypatch.setattr(Trainer, "_check_collapse", collapse)
    run = tmp_path / "run"
    argv = ["train", "--preset", "smoke", "--run-dir", str(run), "train.collapse_key=counted",
            "train.log_every=1"]  # fmt: skip
    assert DYNA.main(DYNA.SPEC, argv) == 1
    assert _error_line(capsys) == f"error: {message}"


# ---------------------------------------------------------------------------- predict
NET_HW = (32, 48)


class _Recorder(torch.nn.Module):
    """A stand-in multi-frame task: depth = 1 + the source's mean intensity, so each output
    shows which source it was given; records the sources."""

    def __init__(self) -> None:
        super().__init__()
        self.depth_net = SimpleNamespace(uses_sources=True)
        self.sources: list[torch.Tensor] = []

    def forward(self, image_tgt, images_src, K, offsets=None):  # type: ignore[no-untyped-def]
        self.sources.extend(s.clone() for s in images_src[0])
        return 1.0 + images_src[0].mean(1, keepdim=True)

    def test_pose(self, tgt, src, K, offset):  # type: ignore[no-untyped-def]
        return torch.eye(4)[None].repeat(len(tgt), 1, 1)


def _frames(folder: Path, count: int = 5) -> list[np.ndarray]:
    """``count`` distinct 40x56 PNG frames 000..; returns their RGB."""
    folder.mkdir(parents=True)
    rgbs = []
    for i in range(count):
        rgb = np.full((40, 56, 3), 40 * i + 10, np.uint8)
        cv2.imwrite(str(folder / f"{i:03d}.png"), rgb)
        rgbs.append(rgb)
    return rgbs


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def test_truncated_frame_stops_by_default(tmp_path: Path) -> None:
    _frames(tmp_path / "frames")
    _truncate(tmp_path / "frames" / "003.png")
    with pytest.raises(ValueError) as info:
        predict(_Recorder(), NET_HW, str(tmp_path / "frames"), str(tmp_path / "out"),
                batch_size=1, progress=False)  # fmt: skip
    assert str(info.value) == f"--input: cannot read image {tmp_path / 'frames' / '003.png'}"


def test_truncated_frame_is_skipped_and_listed(tmp_path: Path) -> None:
    rgbs = _frames(tmp_path / "frames")
    bad = tmp_path / "frames" / "003.png"
    _truncate(bad)
    task, out = _Recorder(), tmp_path / "out"
    summary = predict(task, NET_HW, str(tmp_path / "frames"), str(out), batch_size=2,
                      progress=False, on_bad_frame="skip")  # fmt: skip
    assert summary.names == ["000", "001", "002", "004"]
    reason = "cannot decode the image (truncated, corrupt or not an image)"
    assert summary.bad_frames == [{"frame": "003", "file": str(bad), "reason": reason}]
    record = json.loads((out / "predict.json").read_text())
    assert record["bad_frames"] == summary.bad_frames and record["on_bad_frame"] == "skip"
    assert record["frames"] == summary.names
    assert not (out / "003.npy").exists() and not (out / "003.png").exists()
    # sources: 000 (repeat), 000, 001, then 002 for 004: the last good frame
    means = [round(float(s.mean()) * 255) for s in task.sources]
    assert means == [int(rgbs[i].mean()) for i in (0, 0, 1, 2)]
    depth_004 = np.load(out / "004.npy")
    np.testing.assert_allclose(depth_004, 1.0 + rgbs[2].mean() / 255, atol=1e-5)


def test_mp4_stays_in_step_with_the_frames_written(tmp_path: Path) -> None:
    video = tmp_path / "clip.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 5.0, (56, 40))  # type: ignore[attr-defined]
    for i in range(4):
        writer.write(np.full((40, 56, 3), 50 * i, np.uint8))
    writer.release()
    out = tmp_path / "out"
    summary = predict(_Recorder(), NET_HW, str(video), str(out), batch_size=3, progress=False,
                      first_frame="skip", on_bad_frame="skip")  # fmt: skip
    assert summary.video == out / "clip_depth.mp4"
    cap = cv2.VideoCapture(str(summary.video))
    frames = 0
    while cap.read()[0]:
        frames += 1
    cap.release()
    assert frames == len(summary.names) == 3
    assert [p.name for p in out.iterdir() if ".tmp" in p.name] == []


@pytest.mark.parametrize("suffix", [".npy", ".png", "predict.json", ".mp4"])
def test_failed_predict_write_is_one_line_and_leaves_no_partial_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, suffix: str
) -> None:
    video = tmp_path / "clip.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 5.0, (56, 40))  # type: ignore[attr-defined]
    for i in range(3):
        writer.write(np.full((40, 56, 3), 50 * i, np.uint8))
    writer.release()
    real = os.replace

    def replace(src: Any, dst: Any) -> None:
        if str(dst).endswith(suffix):
            raise OSError(errno.ENOSPC, NO_SPACE)
        real(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    out = tmp_path / "out"
    with pytest.raises(WriteError) as info:
        predict(_Recorder(), NET_HW, str(video), str(out), progress=False)
    target = {"predict.json": "predict.json", ".mp4": "clip_depth.mp4"}.get(
        suffix, f"clip_000000{suffix}"
    )
    assert str(info.value) == f"cannot write {out / target}: {NO_SPACE}"
    assert not (out / target).exists()
    assert [p.name for p in out.iterdir() if ".tmp" in p.name] == []


def test_unwritable_output_is_refused_before_the_first_frame(tmp_path: Path) -> None:
    _frames(tmp_path / "frames", 2)
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    task = _Recorder()
    with pytest.raises(WriteError) as info:
        predict(task, NET_HW, str(tmp_path / "frames"), str(blocker / "out"), progress=False)
    assert str(info.value) == f"cannot write {blocker / 'out'} (--output): Not a directory"
    assert task.sources == []


def test_read_only_output_is_refused_before_the_first_frame(tmp_path: Path) -> None:
    _frames(tmp_path / "frames", 2)
    out = tmp_path / "out"
    out.mkdir()
    if hasattr(os, "geteuid") and os.geteuid() == 0:  # chmod does not stop root: a ro mount
        proc = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(out)],
                              capture_output=True, text=True)  # fmt: skip
        if proc.returncode:
            pytest.skip("running as root (chmod 0o500 does not stop writes) and no read-only "
                        "tmpfs can be mounted here")  # fmt: skip
        reason, undo = os.strerror(errno.EROFS), ["umount", "-l", str(out)]
    else:
        out.chmod(0o500)
        reason, undo = os.strerror(errno.EACCES), ["chmod", "700", str(out)]
    try:
        task = _Recorder()
        with pytest.raises(WriteError) as info:
            predict(task, NET_HW, str(tmp_path / "frames"), str(out), progress=False)
        assert str(info.value) == f"cannot write {out} (--output): {reason}"
        assert task.sources == []
    finally:
        subprocess.run(undo, capture_output=True)


def test_depth_stream_skips_bad_frames(tmp_path: Path) -> None:
    task = _Recorder()
    predictor = DepthPredictor(task, NET_HW, "cpu")  # type: ignore[arg-type]
    good = [np.full((40, 56, 3), v, np.uint8) for v in (10, 90, 170)]
    stream = predictor.stream(on_bad_frame="skip")
    outs = [stream.push(f) for f in (good[0], None, good[1], np.zeros((40, 56), np.uint8), good[2])]
    assert [o is None for o in outs] == [False, True, False, True, False]
    assert stream.bad_frames == [
        (1, "frame is None (not decoded)"),
        (3, "a numpy frame must have shape (H, W, 3), got (40, 56)"),
    ]
    # each good frame's previous frame is the last good one (the first: itself)
    means = [round(float(s.mean()) * 255) for s in task.sources]
    assert means == [10, 10, 90]
    with pytest.raises(ValueError, match="frame is None"):
        predictor.stream().push(None)
