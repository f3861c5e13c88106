"""The task's schedule is a pure function of its step and its config (``schedule_at``): the
training step, validation, pictures, prediction and a model loaded from a checkpoint agree."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import load_recipe

from dyna_geom.engine.config import apply_overrides
from dyna_geom.engine.optim import warmup_cosine
from dyna_geom.engine.trainer import Trainer
from dyna_geom.selfsup import (
    AlignmentConfig,
    ScheduleConfig,
    TaskConfig,
    build_dataset,
    load_task,
    schedule_at,
)

DYNA = load_recipe("dyna_depthformer")
MONO = load_recipe("monodepth2")
# motion from step 2 and the rotation-only alignment for 3 steps: after the smoke preset's
# 3 steps the schedule differs from the one the constructor's step 0 gives
STAGED = [
    "task.schedule.motion_start_step=2",
    "task.alignment.train=true",
    "task.alignment.test=true",
    "task.alignment.translation=speed",
    "task.schedule.rotation_only_steps=3",
    "task.alignment.iterations=[2,2]",
]


@pytest.mark.parametrize("step", [0, 1, 2, 3, 4, 10])
def test_schedule_at_is_the_staged_schedule(step: int) -> None:
    cfg = TaskConfig(
        schedule=ScheduleConfig(motion_start_step=2, rotation_only_steps=3),
        alignment=AlignmentConfig(translation="speed"),
    )
    s = schedule_at(step, cfg)
    assert s.motion_active == (step >= 2)
    assert s.align_rotation_only == (step < 3)
    assert s.alignment_translation == ("none" if step < 3 else "speed")
    assert not schedule_at(step, TaskConfig(use_motion=False)).motion_active
    assert schedule_at(step, cfg) == s  # pure: asking again (or elsewhere) gives the same


def test_schedule_at_refuses_a_negative_step() -> None:
    with pytest.raises(ValueError, match="step must be >= 0"):
        schedule_at(-1, TaskConfig())


def test_a_model_loaded_at_step_n_predicts_as_the_training_task_did_at_step_n(
    tmp_path: Path,
) -> None:
    torch.manual_seed(0)
    cfg = apply_overrides(DYNA.smoke(), [*STAGED, f"run_dir={tmp_path}"])
    task = DYNA.build_task(cfg)
    assert task.step == 0 and not task.schedule.motion_active  # the constructor's schedule
    train_set, val_set = build_dataset(cfg.data, "train"), build_dataset(cfg.data, "val")
    fit = Trainer(task, train_set, val_set, cfg.train, tmp_path, config=cfg, preset="smoke").fit()
    n = fit.step
    assert n == cfg.train.max_steps == 3 and task.step == n
    assert task.schedule == schedule_at(n, cfg.task)
    assert task.schedule.motion_active and task.schedule.alignment_translation == "speed"
    loaded, _ = load_task(DYNA.SPEC, str(fit.final_path))
    assert loaded.step == n and loaded.schedule == task.schedule
    task.eval()
    items = [val_set[i] for i in range(2)]
    batch = {k: torch.stack([it[k] for it in items]) for k in ("image", "K", "depth")}
    with torch.no_grad():
        _, extra = task.compute(batch)
        _, extra_loaded = loaded.compute(batch)
        assert all(m is not None for m in extra["motions"])  # the motion field is on at step n
        torch.testing.assert_close(extra_loaded["depth"], extra["depth"])
        for a, b in zip(extra_loaded["motions"], extra["motions"]):
            torch.testing.assert_close(a, b)
        val, val_loaded = task.validation_step(batch), loaded.validation_step(batch)
        assert val_loaded == pytest.approx(val, rel=1e-5)
        test_batch = {"image": batch["image"][:, :2], "K": batch["K"]}
        torch.testing.assert_close(loaded.predict_batch(test_batch), task.predict_batch(test_batch))
        np.testing.assert_array_equal(loaded.make_picture(batch), task.make_picture(batch))
    # resumed by the trainer (a fresh task, no step left to run): the checkpoint's schedule
    resumed = DYNA.build_task(cfg)
    again = Trainer(resumed, train_set, val_set, cfg.train, tmp_path, config=cfg, preset="smoke")
    assert again.fit(resume="latest").step == n
    assert resumed.step == n and resumed.schedule == task.schedule


def test_the_cosine_schedule_warms_up_and_decays_over_the_steps(tmp_path: Path) -> None:
    """``task.optim.schedule=cosine``: the learning rate the trainer logs after each step
    (the next step's) follows :func:`~dyna_geom.engine.optim.warmup_cosine` over
    ``train.max_steps``."""
    cfg = apply_overrides(
        MONO.smoke(),
        [
            "task.optim.schedule=cosine", "task.optim.warmup_steps=2", "task.optim.lr=1e-3",
            "train.scheduler_interval=step", "train.max_steps=6", "train.epochs=10",
            "train.log_every=1", f"run_dir={tmp_path}",
        ],
    )  # fmt: skip
    task = MONO.build_task(cfg)
    train_set, val_set = build_dataset(cfg.data, "train"), build_dataset(cfg.data, "val")
    Trainer(task, train_set, val_set, cfg.train, tmp_path, config=cfg, preset="smoke").fit()
    rows = (tmp_path / "train.csv").read_text().splitlines()
    col = rows[0].split(",").index("lr")
    got = [float(r.split(",")[col]) for r in rows[1:]]
    opt = torch.optim.SGD(torch.nn.Linear(1, 1).parameters(), lr=1e-3)
    ref = warmup_cosine(opt, 6, 2, 0.1)
    want = []
    for _ in range(6):
        opt.step()
        ref.step()
        want.append(opt.param_groups[0]["lr"])
    assert got == pytest.approx(want, rel=1e-9)


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        (["task.optim.schedule=cosine"], "needs train.max_steps and train.scheduler_interval=step"),
        (
            [
                "task.optim.schedule=cosine",
                "train.scheduler_interval=step",
                "task.optim.warmup_steps=3",
            ],
            r"warmup_steps \(3\) must be below train.max_steps \(3\)",
        ),
        (["task.optim.warmup_steps=3"], "needs task.optim.schedule=cosine"),
    ],
)
def test_a_cosine_schedule_the_run_cannot_follow_is_refused(
    overrides: list[str], match: str
) -> None:
    with pytest.raises(ValueError, match=match):
        MONO.build_task(apply_overrides(MONO.smoke(), overrides))
