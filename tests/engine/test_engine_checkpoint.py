"""Checkpoints: atomic writes (interrupted and killed mid-write), corruption and preset refusal."""

from __future__ import annotations

import os
import pathlib
import random
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

from dyna_geom.engine import (
    CheckpointError,
    capture_rng_state,
    load_checkpoint,
    resolve_checkpoint,
    restore_rng_state,
    save_checkpoint,
)
from dyna_geom.engine import checkpoint as ckpt_mod


def _state(value: float, preset: str = "smoke") -> dict:
    return {
        "meta": {"preset": preset, "config_fingerprint": "abc"},
        "w": torch.full((256,), value),
        "step": int(value),
    }


def test_round_trip_and_previous_kept(tmp_path: pathlib.Path) -> None:
    path = tmp_path / "checkpoints" / "latest.pt"
    save_checkpoint(path, _state(1.0), keep_previous=True)
    save_checkpoint(path, _state(2.0), keep_previous=True)
    assert load_checkpoint(path)["step"] == 2
    assert load_checkpoint(path.with_name("previous.pt"))["step"] == 1
    assert resolve_checkpoint("latest", tmp_path) == path
    assert resolve_checkpoint(tmp_path, tmp_path) == path
    assert sorted(p.name for p in path.parent.iterdir()) == ["latest.pt", "previous.pt"]


def test_interrupted_write_keeps_previous(
    tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The payload write fails half way (disk full, signal): latest.pt is still the old one."""
    path = tmp_path / "latest.pt"
    save_checkpoint(path, _state(1.0))
    calls = {"n": 0}
    real = ckpt_mod._write_bytes

    def half_then_fail(fh, data):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        real(fh, data[: len(data) // 2])
        raise OSError("simulated interruption mid-write")

    monkeypatch.setattr(ckpt_mod, "_write_bytes", half_then_fail)
    with pytest.raises(OSError, match="simulated interruption"):
        save_checkpoint(path, _state(2.0))
    assert calls["n"] >= 1  # the write was under way
    assert load_checkpoint(path)["step"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["latest.pt"]  # temp file removed


@pytest.mark.slow
def test_killed_mid_write_keeps_previous(tmp_path: pathlib.Path) -> None:
    """A process SIGKILLed while writing a checkpoint leaves the previous one loadable."""
    path = tmp_path / "latest.pt"
    save_checkpoint(path, _state(1.0))
    script = textwrap.dedent(
        f"""
        import time, torch
        from dyna_geom.engine import checkpoint as c
        real = c._write_bytes
        def slow(fh, data):
            real(fh, data[: len(data) // 2]); fh.flush()
            print("writing", flush=True)
            time.sleep(60)
        c._write_bytes = slow
        c.save_checkpoint({str(path)!r}, {{"meta": {{"preset": "smoke"}}, "w": torch.zeros(10**5)}})
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "writing"
        temps = list(tmp_path.glob(".latest.pt.tmp.*"))
        assert len(temps) == 1 and temps[0].stat().st_size > 0  # the write really was under way
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    state = load_checkpoint(path)
    assert state["step"] == 1 and torch.equal(state["w"], torch.full((256,), 1.0))
    with pytest.raises(CheckpointError, match="is not a dyna_geom checkpoint .*truncated"):
        load_checkpoint(temps[0])  # the half-written file itself is refused
    save_checkpoint(path, _state(3.0))  # the next save removes the dead writer's temp file
    assert [p.name for p in tmp_path.iterdir()] == ["latest.pt"]
    assert load_checkpoint(path)["step"] == 3


def test_corrupt_truncated_and_foreign_files_refused(tmp_path: pathlib.Path) -> None:
    path = tmp_path / "latest.pt"
    save_checkpoint(path, _state(1.0))
    raw = bytes(path.read_bytes())
    assert torch.load(path, weights_only=True)["step"] == 1  # plain torch.load works too

    # a flipped byte inside the tensor data: torch.load alone would return the damaged tensor
    flipped = tmp_path / "flipped.pt"
    data = bytearray(raw)
    data[raw.index(torch.full((256,), 1.0).numpy().tobytes()) + 100] ^= 0xFF
    flipped.write_bytes(bytes(data))
    assert not torch.equal(torch.load(flipped, weights_only=True)["w"], torch.full((256,), 1.0))
    with pytest.raises(CheckpointError, match=f"checkpoint {flipped} is corrupt: CRC-32 mismatch"):
        load_checkpoint(flipped)

    # damage at the end (zip directory) and truncation at several lengths
    for k, cut_at in enumerate([len(raw) - 30, len(raw) - 100, len(raw) // 2, 10]):
        cut = tmp_path / f"cut{k}.pt"
        cut.write_bytes(raw[:cut_at])
        with pytest.raises(
            CheckpointError, match=f"{cut} is not a dyna_geom checkpoint.*truncated"
        ):
            load_checkpoint(cut)

    # sweep: a flipped byte anywhere is refused or harmless - never a silently different state
    want = load_checkpoint(path)
    refused = 0
    bad = tmp_path / "bad.pt"
    for pos in range(0, len(raw), 5):
        data = bytearray(raw)
        data[pos] ^= 0xFF
        bad.write_bytes(bytes(data))
        try:
            got = load_checkpoint(bad)
        except CheckpointError:
            refused += 1
            continue
        assert got["step"] == want["step"] and torch.equal(got["w"], want["w"]), pos
        assert got["meta"] == want["meta"], pos
    assert refused > len(raw) // 10

    foreign = tmp_path / "foreign.pt"
    torch.save({"w": torch.ones(2)}, foreign)
    assert load_checkpoint(foreign)["w"].tolist() == [1.0, 1.0]  # integrity only: fine
    with pytest.raises(
        CheckpointError, match=f"{foreign} is not a dyna_geom checkpoint .*no 'meta'"
    ):
        load_checkpoint(foreign, expected={"preset": "smoke"})

    text = tmp_path / "text.pt"
    text.write_text("hello")
    with pytest.raises(CheckpointError, match="not a dyna_geom checkpoint"):
        load_checkpoint(text)

    with pytest.raises(CheckpointError, match="checkpoint not found: .*missing.pt"):
        load_checkpoint(tmp_path / "missing.pt")
    with pytest.raises(
        CheckpointError, match="no checkpoint to resume: .*latest.pt does not exist"
    ):
        resolve_checkpoint("latest", tmp_path / "empty_run")


def test_other_preset_or_fingerprint_refused(tmp_path: pathlib.Path) -> None:
    path = save_checkpoint(tmp_path / "latest.pt", _state(1.0, preset="paper"))
    with pytest.raises(
        CheckpointError, match=f"checkpoint {path} was written for preset 'paper', not 'smoke'"
    ):
        load_checkpoint(path, expected={"preset": "smoke"})
    with pytest.raises(CheckpointError, match="with config_fingerprint 'abc', not 'def'"):
        load_checkpoint(path, expected={"config_fingerprint": "def"})
    assert (
        load_checkpoint(path, expected={"preset": "paper", "config_fingerprint": "abc"})["step"]
        == 1
    )


def test_rng_state_round_trip(tmp_path: pathlib.Path) -> None:
    state = capture_rng_state()
    path = save_checkpoint(tmp_path / "rng.pt", {"rng": state})
    first = (torch.rand(3), np.random.rand(3), [random.random() for _ in range(3)])
    restore_rng_state(load_checkpoint(path)["rng"])  # loads with weights_only=True
    second = (torch.rand(3), np.random.rand(3), [random.random() for _ in range(3)])
    assert torch.equal(first[0], second[0])
    assert np.array_equal(first[1], second[1])
    assert first[2] == second[2]


def test_no_input_mutation_and_pid_tempname(tmp_path: pathlib.Path) -> None:
    state = _state(1.0)
    before = {k: v for k, v in state.items()}
    save_checkpoint(tmp_path / "a.pt", state)
    assert state.keys() == before.keys() and state["w"] is before["w"]
    assert not list(tmp_path.glob(f".a.pt.tmp.{os.getpid()}"))


def test_unsafe_payload_refused_by_default(tmp_path: pathlib.Path) -> None:
    """weights_only loading: an arbitrary Python object is refused with the offending global."""
    path = save_checkpoint(tmp_path / "odd.pt", {"meta": {}, "obj": pathlib.PurePosixPath("/x")})
    with pytest.raises(
        CheckpointError, match=r"cannot unpickle checkpoint .*weights_only=True.*Unsupported global"
    ):
        load_checkpoint(path)
    assert load_checkpoint(path, weights_only=False)["obj"] == pathlib.PurePosixPath("/x")
