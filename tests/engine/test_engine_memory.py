"""engine.memory: glibc's allocator keeps freed host memory for reuse, and the trainer sets it
(or leaves it) as ``train.keep_host_memory`` says, without a resume refusing the key."""

from __future__ import annotations

import dataclasses
import pathlib
import platform
import resource
import sys

import pytest
import torch

from dyna_geom.engine import Trainer, TrainerConfig
from dyna_geom.engine import trainer as trainer_module
from dyna_geom.engine.memory import keep_freed_host_memory

from .engine_toy import ToyConfig, ToyDataset, ToyTask

GLIBC = sys.platform == "linux" and platform.libc_ver()[0] == "glibc"


def _faults_of_big_temporaries() -> int:
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(10):  # three 8 MiB temporaries at a time, then freed: glibc's default
        # (dynamic) thresholds give the freed top of the heap back, so the next round faults
        blocks = [torch.empty(2 * 1024 * 1024).fill_(1.0) for _ in range(3)]
        del blocks
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before


@pytest.mark.skipif(not GLIBC, reason="glibc's mallopt only")
def test_freed_blocks_are_reused_instead_of_mapped_anew() -> None:
    assert keep_freed_host_memory() is True
    _faults_of_big_temporaries()  # the heap grows once
    assert _faults_of_big_temporaries() < 500  # ~10 x 4096 pages if the heap were trimmed


def test_trainer_applies_the_setting_and_resume_ignores_it(
    tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls: list[bool] = []
    monkeypatch.setattr(trainer_module, "keep_freed_host_memory", lambda: calls.append(True))
    cfg = ToyConfig(train=TrainerConfig(epochs=1, batch_size=4, progress=False))
    torch.manual_seed(0)
    Trainer(ToyTask(), ToyDataset(16), None, cfg.train, tmp_path, config=cfg, preset="toy").fit()
    assert calls == [True]
    off = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, keep_host_memory=False))
    longer = dataclasses.replace(off, train=dataclasses.replace(off.train, epochs=2))
    result = Trainer(
        ToyTask(), ToyDataset(16), None, longer.train, tmp_path, config=longer, preset="toy"
    ).fit(resume="latest", allow_config_change=True)
    assert result.epoch == 2 and calls == [True]  # not set again with the setting off
    same = Trainer(ToyTask(), ToyDataset(16), None, off.train, tmp_path / "b", config=off)
    same.fit()
    again = dataclasses.replace(off, train=dataclasses.replace(off.train, keep_host_memory=True))
    # only keep_host_memory differs: an operational key, no refusal
    Trainer(ToyTask(), ToyDataset(16), None, again.train, tmp_path / "b", config=again).fit(
        resume="latest"
    )
