"""TrainState: the checkpoint's loop entries are its serialised form, and the format is pinned.

The key list below is the checkpoint layout ``Trainer`` wrote before ``TrainState`` existed;
a checkpoint of that layout must keep resuming, and new checkpoints must keep that layout.
"""

from __future__ import annotations

import pathlib

import torch

from dyna_geom.engine import Trainer, TrainerConfig
from dyna_geom.engine.checkpoint import load_checkpoint
from dyna_geom.engine.sampler import ResumableSampler
from dyna_geom.engine.trainer import TrainState

from .engine_toy import ToyDataset, ToyTask

CHECKPOINT_KEYS = [
    "meta",
    "config",
    "model",
    "optimizer",
    "scheduler",
    "epoch",
    "step",
    "batch_in_epoch",
    "sampler",
    "counters",
    "rank_states",
]


def _sampler() -> ResumableSampler:
    return ResumableSampler(48, rank=0, world_size=1, batch_size=4, shuffle=True, seed=3)


def test_checkpoint_entries_round_trip() -> None:
    state = TrainState(epoch=2, step=29, batch_in_epoch=5, nonfinite_total=3)
    state.nonfinite_consecutive = 1
    state.collapse_history = [0.7, 0.69]
    state.window.add({"loss": torch.tensor(0.5), "mse": 0.25})
    state.window.steps = 1
    entries = state.checkpoint_entries(_sampler(), 4, [state.rank_entry()])
    assert list(entries) == CHECKPOINT_KEYS[5:]
    assert entries["sampler"]["epoch"] == 2 and entries["sampler"]["start"] == 20
    assert entries["counters"] == {
        "nonfinite_total": 3,
        "nonfinite_consecutive": 1,
        "collapse_history": [0.7, 0.69],
    }
    restored = TrainState.from_checkpoint(entries, entries["rank_states"][0])
    assert (restored.epoch, restored.step, restored.batch_in_epoch) == (2, 29, 5)
    assert (restored.nonfinite_total, restored.nonfinite_consecutive) == (3, 1)
    assert restored.collapse_history == [0.7, 0.69]
    assert restored.last_ckpt_step == 29 and restored.last_val_step == -1
    assert restored.window.state() == {"sums": {"loss": 0.5, "mse": 0.25}, "count": 1, "steps": 1}


def test_from_checkpoint_without_counters_or_rank_state() -> None:
    restored = TrainState.from_checkpoint({"epoch": 1, "step": 12, "batch_in_epoch": 0}, None)
    assert (restored.epoch, restored.step, restored.nonfinite_total) == (1, 12, 0)
    assert restored.nonfinite_consecutive == 0 and restored.window.count == 0
    assert restored.collapse_history == []


def test_fit_writes_the_pinned_layout(tmp_path: pathlib.Path) -> None:
    torch.manual_seed(0)
    cfg = TrainerConfig(
        epochs=1, max_steps=5, batch_size=4, log_every=2, ckpt_every_steps=3, progress=False,
        tensorboard=False, picture=False, val_every_epochs=0, ckpt_every_epochs=0, device="cpu",
    )  # fmt: skip
    result = Trainer(ToyTask(nan_steps=(1,)), ToyDataset(48), None, cfg, tmp_path).fit()
    state = load_checkpoint(tmp_path / "checkpoints" / "latest.pt")
    assert list(state) == CHECKPOINT_KEYS
    assert (state["epoch"], state["step"], state["batch_in_epoch"]) == (0, 5, 5)
    assert state["counters"] == {
        "nonfinite_total": 1,
        "nonfinite_consecutive": 0,
        "collapse_history": [],
    }
    assert state["sampler"]["start"] == 5 * 4 and len(state["rank_states"]) == 1
    assert set(state["rank_states"][0]) == {"rng", "window"}
    assert result.step == 5 and result.nonfinite_skipped == 1
