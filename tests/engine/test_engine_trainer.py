"""The training loop in one process: non-finite losses, refusal on resume, hooks, validation."""

from __future__ import annotations

import csv
import dataclasses
import pathlib

import numpy as np
import pytest
import torch

from dyna_geom.engine import (
    CheckpointError,
    NonFiniteLossError,
    Trainer,
    TrainerConfig,
    TrainingCollapsedError,
    from_yaml,
    get_preset,
    load_checkpoint,
)
from dyna_geom.engine.trainer import COLLAPSE_HISTORY

from .engine_toy import ToyConfig, ToyDataset, ToyTask


@pytest.fixture(autouse=True)
def one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def _cfg(**kw) -> TrainerConfig:  # type: ignore[no-untyped-def]
    base = dict(epochs=2, batch_size=4, log_every=1, progress=False)
    base.update(kw)
    return TrainerConfig(**base)


def _task(**kw) -> ToyTask:  # type: ignore[no-untyped-def]
    torch.manual_seed(0)
    return ToyTask(**kw)


def _rows(path: pathlib.Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_fit_writes_the_run_folder(tmp_path: pathlib.Path) -> None:
    cfg = ToyConfig(train=_cfg(ckpt_every_steps=3))
    task = _task()
    result = Trainer(
        task, ToyDataset(16), ToyDataset(4, seed=1), cfg.train, tmp_path, config=cfg, preset="toy"
    ).fit()
    assert result.step == 8 and result.epoch == 2 and result.nonfinite_skipped == 0
    assert from_yaml(ToyConfig, tmp_path / "config.yaml") == cfg
    rows = _rows(tmp_path / "train.csv")
    assert [int(r["step"]) for r in rows] == list(range(1, 9))
    assert {"loss", "mse", "lr", "img_per_s", "nonfinite_skipped"} <= set(rows[0])
    assert float(rows[-1]["lr"]) == pytest.approx(0.02 * 0.7)  # StepLR stepped once per epoch
    val = _rows(tmp_path / "val.csv")
    assert [(int(r["step"]), int(r["epoch"])) for r in val] == [(4, 0), (8, 1)]
    assert sorted(p.name for p in (tmp_path / "pictures").iterdir()) == [
        "step_0000004.png",
        "step_0000008.png",
    ]
    final = load_checkpoint(tmp_path / "final.pt", expected={"preset": "toy"})
    for name, p in task.state_dict().items():
        assert torch.equal(final["model"][name], p)
    latest = load_checkpoint(tmp_path / "checkpoints" / "latest.pt")
    assert (latest["epoch"], latest["step"], latest["batch_in_epoch"]) == (2, 8, 0)
    assert set(latest) >= {"model", "optimizer", "scheduler", "sampler", "rank_states", "config"}
    assert len(latest["rank_states"]) == 1 and "rng" in latest["rank_states"][0]
    assert task.epochs_started == [0, 1]
    assert result.val_metrics["val_mse"] == pytest.approx(float(val[-1]["val_mse"]))


def test_nonfinite_losses_are_skipped_and_counted(tmp_path: pathlib.Path) -> None:
    task = _task(nan_steps=(1, 2, 5))
    before = {k: v.clone() for k, v in task.state_dict().items()}
    result = Trainer(task, ToyDataset(16), None, _cfg(), tmp_path).fit()
    assert result.step == 8 and result.nonfinite_skipped == 3
    assert all(torch.isfinite(p).all() for p in task.parameters())
    assert any(not torch.equal(before[k], v) for k, v in task.state_dict().items())
    rows = _rows(tmp_path / "train.csv")
    assert [float(r["nonfinite_skipped"]) for r in rows] == [0, 1, 2, 2, 2, 3, 3, 3]
    assert rows[1]["loss"] == ""  # a skipped step logs no loss


def test_consecutive_nonfinite_losses_stop_the_run(tmp_path: pathlib.Path) -> None:
    task = _task(nan_steps="all")
    before = {k: v.clone() for k, v in task.state_dict().items()}
    cfg = _cfg(max_consecutive_nonfinite=3)
    with pytest.raises(
        NonFiniteLossError,
        match=r"stopping: 3 consecutive non-finite losses \(epoch 0, step 3; non-finite: loss, mse",
    ):
        Trainer(task, ToyDataset(16), None, cfg, tmp_path).fit()
    for k, v in task.state_dict().items():
        assert torch.equal(before[k], v)  # no optimiser step was taken


class _ShareTask(ToyTask):
    """The toy task with a logged ``share`` that holds near 0.7 (a small wobble) and drops to
    ``low`` from the batch with ``step_info.step == drop_at`` (logged as step ``drop_at + 1``)."""

    def __init__(self, drop_at: int, low: float = 0.1) -> None:
        super().__init__()
        self.drop_at, self.low = drop_at, low

    def training_step(self, batch, step_info):  # type: ignore[no-untyped-def]
        loss, scalars = super().training_step(batch, step_info)
        held = 0.7 + 0.05 * (-1) ** step_info.step
        return loss, {**scalars, "share": held if step_info.step < self.drop_at else self.low}


def test_a_collapse_of_the_watched_scalar_stops_the_run(tmp_path: pathlib.Path) -> None:
    torch.manual_seed(0)
    cfg = _cfg(epochs=20, collapse_key="share", ckpt_every_steps=20)
    with pytest.raises(
        TrainingCollapsedError,
        match=r"stopping: the run has collapsed: share has been below 0.6 x its median of the "
        r"20 log rows before \(0.7\d*\) since step 30 \(now 0.1; epoch 7, step 32\); the last "
        r"checkpoint \(step 28\) is from before it",
    ):
        Trainer(_ShareTask(drop_at=29), ToyDataset(16), None, cfg, tmp_path).fit()
    assert [int(r["step"]) for r in _rows(tmp_path / "train.csv")][-1] == 32


@pytest.mark.parametrize(
    ("drop_at", "low"),
    [(4, 0.1), (10**6, 0.1), (30, 0.45)],  # too early to judge, never, a dip above 0.6 x
)
def test_the_collapse_check_leaves_a_healthy_run_alone(tmp_path, drop_at, low) -> None:
    torch.manual_seed(0)
    cfg = _cfg(epochs=12, collapse_key="share")
    result = Trainer(_ShareTask(drop_at, low), ToyDataset(16), None, cfg, tmp_path).fit()
    assert result.step == 48
    assert COLLAPSE_HISTORY == 20


def test_the_collapse_history_survives_a_resume(tmp_path: pathlib.Path) -> None:
    """Stopped at step 28 (2 rows into the drop) and resumed, the run stops at step 29, as an
    uninterrupted one does."""
    torch.manual_seed(0)
    first = _cfg(epochs=7, collapse_key="share")  # 28 steps: 2 rows of the drop
    Trainer(_ShareTask(drop_at=26), ToyDataset(16), None, first, tmp_path).fit()
    torch.manual_seed(0)
    more = dataclasses.replace(first, epochs=20)
    with pytest.raises(TrainingCollapsedError, match=r"since step 27 .*step 29\)"):
        Trainer(_ShareTask(drop_at=26), ToyDataset(16), None, more, tmp_path).fit(
            resume="latest", allow_config_change=True
        )


def test_collapse_settings_are_checked() -> None:
    with pytest.raises(ValueError, match=r"train.collapse_ratio must be in \(0, 1\), got 1.5"):
        TrainerConfig(collapse_ratio=1.5)
    with pytest.raises(ValueError, match="train.collapse_rows must be >= 1, got 0"):
        TrainerConfig(collapse_rows=0)


def test_nonfinite_gradient_is_skipped_with_clipping(tmp_path: pathlib.Path) -> None:
    class InfGrad(ToyTask):
        def training_step(self, batch, step_info):  # type: ignore[no-untyped-def]
            loss, terms = super().training_step(batch, step_info)
            if step_info.step == 0:  # finite loss, infinite gradient
                loss = loss + 0.0 * torch.sqrt(self.net[0].weight.sum() * 0.0)
            return loss, terms

    torch.manual_seed(0)
    result = Trainer(
        InfGrad(), ToyDataset(16), None, _cfg(grad_clip_norm=1.0, epochs=1), tmp_path
    ).fit()
    assert result.nonfinite_skipped == 1
    rows = _rows(tmp_path / "train.csv")
    assert all(float(r["grad_norm"]) <= 1e6 for r in rows[1:])


def test_on_train_start_gets_the_steps_done_before_the_first_step(
    tmp_path: pathlib.Path,
) -> None:
    class Counting(ToyTask):
        def __init__(self) -> None:
            super().__init__()
            self.started: list[tuple[int, int]] = []  # (step given, steps run before)

        def on_train_start(self, step: int) -> None:
            self.started.append((step, len(self.seen)))

    first = Counting()
    Trainer(first, ToyDataset(16), None, _cfg(epochs=1), tmp_path).fit()
    assert first.started == [(0, 0)]
    again = Counting()
    Trainer(again, ToyDataset(16), None, _cfg(epochs=2), tmp_path).fit(
        resume="latest", allow_config_change=True
    )
    assert again.started == [(4, 0)] and len(again.seen) == 4


def test_keep_every_steps_keeps_the_checkpoints_along_the_run(tmp_path: pathlib.Path) -> None:
    # 16 items, batch 4: 4 steps an epoch, 8 in all; kept at 3 and 6, not at the epochs' ends
    cfg = ToyConfig(train=_cfg(keep_every_steps=3, ckpt_every_epochs=0))
    task = _task()
    Trainer(task, ToyDataset(16), None, cfg.train, tmp_path, config=cfg, preset="toy").fit()
    ckpts = tmp_path / "checkpoints"
    kept = sorted(p.name for p in ckpts.glob("step_*.pt"))
    assert kept == ["step_0000003.pt", "step_0000006.pt"]
    at3 = load_checkpoint(ckpts / "step_0000003.pt", expected={"preset": "toy"})
    at6 = load_checkpoint(ckpts / "step_0000006.pt", expected={"preset": "toy"})
    assert (at3["step"], at3["epoch"], at3["batch_in_epoch"]) == (3, 0, 3)
    assert (at6["step"], at6["epoch"], at6["batch_in_epoch"]) == (6, 1, 2)
    assert any(not torch.equal(at3["model"][k], at6["model"][k]) for k in at3["model"])
    assert load_checkpoint(ckpts / "latest.pt")["step"] == 8  # the end's own checkpoint
    # another keep_every_steps on resume is not a config change, and keeps on from there
    other = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, keep_every_steps=5))
    resumed = Trainer(
        _task(), ToyDataset(16), None, other.train, tmp_path, config=other, preset="toy"
    )
    assert resumed.fit(resume="latest").step == 8  # not refused (and nothing left to do)
    longer = dataclasses.replace(
        cfg, train=dataclasses.replace(cfg.train, epochs=3, keep_every_steps=5)
    )
    Trainer(_task(), ToyDataset(16), None, longer.train, tmp_path, config=longer, preset="toy").fit(
        resume="latest", allow_config_change=True
    )
    assert sorted(p.name for p in ckpts.glob("step_*.pt"))[-1] == "step_0000010.pt"


def test_keep_every_steps_is_checked() -> None:
    with pytest.raises(ValueError, match=r"train.keep_every_steps must be >= 1 or None, got 0"):
        _cfg(keep_every_steps=0)


def test_resume_refuses_other_preset_and_changed_config(tmp_path: pathlib.Path) -> None:
    cfg = ToyConfig(train=_cfg(epochs=1))
    Trainer(_task(), ToyDataset(16), None, cfg.train, tmp_path, config=cfg, preset="toy").fit()
    ckpt = tmp_path / "checkpoints" / "latest.pt"
    with pytest.raises(
        CheckpointError, match=f"checkpoint {ckpt} was written for preset 'toy', not 'smoke'"
    ):
        Trainer(_task(), ToyDataset(16), None, cfg.train, tmp_path, config=cfg, preset="smoke").fit(
            resume="latest"
        )
    longer = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, epochs=2))
    with pytest.raises(CheckpointError, match=r"different config \(train.epochs: 1 -> 2\)"):
        Trainer(
            _task(), ToyDataset(16), None, longer.train, tmp_path, config=longer, preset="toy"
        ).fit(resume="latest")
    quiet = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, progress=True))
    same = Trainer(_task(), ToyDataset(16), None, quiet.train, tmp_path, config=quiet, preset="toy")
    assert same.fit(resume="latest").step == 4  # an operational key may change (nothing to do)
    result = Trainer(
        _task(), ToyDataset(16), None, longer.train, tmp_path, config=longer, preset="toy"
    ).fit(resume="latest", allow_config_change=True)
    assert result.step == 8 and result.epoch == 2
    # a fresh fit would silently overwrite the run: refused unless asked
    with pytest.raises(CheckpointError, match="already holds a checkpoint"):
        Trainer(_task(), ToyDataset(16), None, cfg.train, tmp_path, config=cfg, preset="toy").fit()
    with pytest.raises(CheckpointError, match="no checkpoint to resume"):
        Trainer(_task(), ToyDataset(16), None, cfg.train, tmp_path / "new").fit(resume="latest")
    assert (
        Trainer(_task(), ToyDataset(16), None, cfg.train, tmp_path / "auto").fit(resume="auto").step
        == 4
    )


def test_validation_frequency_does_not_change_training(tmp_path: pathlib.Path) -> None:
    class RandomVal(ToyTask):
        def validation_step(self, batch):  # type: ignore[no-untyped-def]
            torch.rand(100), np.random.rand(100)  # consumes the RNGs
            return super().validation_step(batch)

    params = []
    for k, every in enumerate([None, 1]):
        task = RandomVal()
        task.load_state_dict(_task().state_dict())
        Trainer(
            task,
            ToyDataset(16),
            ToyDataset(4),
            _cfg(val_every_steps=every, picture=False),
            tmp_path / str(k),
        ).fit()
        params.append(torch.cat([p.flatten() for p in task.parameters()]))
    assert torch.equal(params[0], params[1])
    assert len(_rows(tmp_path / "1" / "val.csv")) == 8


def test_max_steps_stops_mid_epoch_and_evaluate_hook(tmp_path: pathlib.Path) -> None:
    class WithEvaluate(ToyTask):
        def evaluate(self, dataset):  # type: ignore[no-untyped-def]
            return {"n_items": float(len(dataset))}

    torch.manual_seed(0)
    result = Trainer(
        WithEvaluate(), ToyDataset(16), ToyDataset(4), _cfg(max_steps=6, epochs=5), tmp_path
    ).fit()
    assert result.step == 6 and result.epoch == 1
    assert result.val_metrics["n_items"] == 4.0
    latest = load_checkpoint(tmp_path / "checkpoints" / "latest.pt")
    assert (latest["epoch"], latest["batch_in_epoch"]) == (1, 2)


def test_freezing_in_on_epoch_start(tmp_path: pathlib.Path) -> None:
    """``on_epoch_start`` freezes the first layer from epoch 1 (like the pose net after 15)."""

    class Freeze(ToyTask):
        def on_epoch_start(self, epoch: int) -> None:
            super().on_epoch_start(epoch)
            if epoch == 1:
                self.snapshot = {k: v.detach().clone() for k, v in self.state_dict().items()}
            self.net[0].requires_grad_(epoch < 1)

    torch.manual_seed(0)
    task = Freeze()
    Trainer(task, ToyDataset(16), None, _cfg(epochs=2), tmp_path).fit()
    assert torch.equal(task.net[0].weight, task.snapshot["net.0.weight"])  # frozen in epoch 1
    assert not torch.equal(task.net[2].weight, task.snapshot["net.2.weight"])  # still training
    assert task.net[0].weight.grad is None


def test_bad_tasks_and_sizes_are_clear_errors(tmp_path: pathlib.Path) -> None:
    with pytest.raises(TypeError, match="must define training_step"):
        Trainer(torch.nn.Linear(2, 2), ToyDataset(16), None, _cfg(), tmp_path)
    with pytest.raises(ValueError, match="train_set has 3 items, fewer than one global batch"):
        Trainer(_task(), ToyDataset(3), None, _cfg(), tmp_path)

    class BadLoss(ToyTask):
        def training_step(self, batch, step_info):  # type: ignore[no-untyped-def]
            loss, terms = super().training_step(batch, step_info)
            return loss.expand(2), terms

    with pytest.raises(TypeError, match=r"training_step must return \(scalar loss tensor"):
        Trainer(BadLoss(), ToyDataset(16), None, _cfg(), tmp_path / "b").fit()

    class BadPicture(ToyTask):
        def make_picture(self, batch):  # type: ignore[no-untyped-def]
            return np.zeros((4, 4), np.float32)

    with pytest.raises(
        ValueError, match=r"make_picture must return an \(H, W, 3\) uint8 RGB array"
    ):
        Trainer(BadPicture(), ToyDataset(16), ToyDataset(4), _cfg(), tmp_path / "c").fit()


def test_toy_preset_registered() -> None:
    assert get_preset("toy", namespace="engine_tests").train.ckpt_every_steps == 5


def test_tensorboard_used_when_importable_and_progress_bar(
    tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """A stand-in ``torch.utils.tensorboard`` (the real one is optional) receives scalars and the
    picture; the tqdm bar on rank 0 shows the loss terms and the throughput."""
    import sys
    import types

    calls: list[tuple[str, str, int]] = []

    class FakeWriter:
        def __init__(self, log_dir: str, purge_step: int | None = None) -> None:
            calls.append(("init", log_dir, purge_step or 0))

        def add_scalar(self, tag: str, value: float, step: int) -> None:
            calls.append(("scalar", tag, step))

        def add_image(self, tag: str, image: np.ndarray, step: int, dataformats: str) -> None:
            assert image.dtype == np.uint8 and dataformats == "HWC"
            calls.append(("image", tag, step))

        def flush(self) -> None:
            pass

        def close(self) -> None:
            calls.append(("close", "", 0))

    monkeypatch.setitem(
        sys.modules, "torch.utils.tensorboard", types.SimpleNamespace(SummaryWriter=FakeWriter)
    )
    torch.manual_seed(0)
    Trainer(ToyTask(), ToyDataset(16), ToyDataset(4), _cfg(epochs=1, progress=True), tmp_path).fit()
    assert calls[0] == ("init", str(tmp_path / "tb"), 1)
    assert ("scalar", "train/loss", 4) in calls and ("scalar", "val/val_mse", 4) in calls
    assert ("image", "val/picture", 4) in calls and calls[-1][0] == "close"
    err = capsys.readouterr().err
    assert "epoch 1/1" in err and "mse=" in err and "img_per_s=" in err


def test_worker_processes_give_the_same_run(tmp_path: pathlib.Path) -> None:
    """DataLoader workers (seeded per epoch and rank) do not change the batches or the result."""
    params, seen = [], []
    for workers in (0, 1):
        task = _task()
        Trainer(
            task, ToyDataset(16), None, _cfg(num_workers=workers), tmp_path / str(workers)
        ).fit()
        params.append(torch.cat([p.detach().flatten() for p in task.parameters()]))
        seen.append(task.seen)
    assert seen[0] == seen[1]
    assert torch.equal(params[0], params[1])
