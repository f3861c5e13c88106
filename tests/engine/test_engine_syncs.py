"""Host syncs of the training loop: one per step (the finiteness flag) between log rows.

On CPU every host read of a tensor's value (``bool``, ``float``, ``int``, ``item``, ``tolist``)
is counted with a wrapper and attributed to the function that made it (reads inside torch
itself, i.e. Adam's CPU step counter, are no device syncs and are left out); on CUDA the steps
run under ``torch.cuda.set_sync_debug_mode("error")`` except for the documented flag.
"""

from __future__ import annotations

import contextlib
import pathlib
import sys
from collections.abc import Iterator
from typing import Any

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from dyna_geom.engine import Trainer, TrainerConfig
from dyna_geom.engine import trainer as trainer_module

from .engine_toy import ToyDataset

TRAINER_FILE = pathlib.Path(trainer_module.__file__).resolve()
TORCH_DIR = pathlib.Path(torch.__file__).resolve().parent
READS = ("__bool__", "__float__", "__int__", "item", "tolist")


class SyncFree(nn.Module):
    """A task that reads nothing on the host: its terms are 0-d tensors."""

    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Conv2d(3, 8, 3, padding=1), nn.ReLU(), nn.Conv2d(8, 1, 1))
        self.steps_begun = 0

    def training_step(self, batch, step_info):  # type: ignore[no-untyped-def]
        self.steps_begun += 1
        pred = self.net(batch["image"])
        loss = F.mse_loss(pred, batch["target"])
        return loss, {"mse": loss.detach(), "pred_mean": pred.detach().mean()}

    def configure_optimizers(self, cfg):  # type: ignore[no-untyped-def]
        return torch.optim.Adam(self.parameters(), lr=1e-3), None


@contextlib.contextmanager
def counting_reads(task: SyncFree) -> Iterator[list[tuple[int, str, str]]]:
    """Record ``(steps begun, file, function)`` of every host read of a tensor value."""
    events: list[tuple[int, str, str]] = []
    originals = {name: getattr(torch.Tensor, name) for name in READS}

    def wrap(name: str) -> Any:
        original = originals[name]

        def counted(self, *args, **kwargs):  # type: ignore[no-untyped-def]
            frame = sys._getframe(1)
            events.append((task.steps_begun, frame.f_code.co_filename, frame.f_code.co_name))
            return original(self, *args, **kwargs)

        return counted

    for name in READS:
        setattr(torch.Tensor, name, wrap(name))
    try:
        yield events
    finally:
        for name, original in originals.items():
            setattr(torch.Tensor, name, original)


@pytest.mark.parametrize("clip", [None, 1.0])
def test_one_host_read_per_step_between_log_rows(
    tmp_path: pathlib.Path, clip: float | None
) -> None:
    torch.manual_seed(0)
    task = SyncFree()
    cfg = TrainerConfig(
        epochs=1, max_steps=8, batch_size=4, log_every=4, grad_clip_norm=clip, progress=False,
        tensorboard=False, picture=False, val_every_epochs=0, ckpt_every_epochs=0, device="cpu",
    )  # fmt: skip
    trainer = Trainer(task, ToyDataset(32), None, cfg, tmp_path)
    with counting_reads(task) as events:
        result = trainer.fit()
    assert result.step == 8 and result.train_metrics["mse"] > 0
    for step in range(1, 8):  # reads made during step `step` (and before step + 1 begins)
        reads = [(pathlib.Path(f).resolve(), fn) for k, f, fn in events if k == step]
        # torch's own: Adam reads its step counter, a CPU tensor by design (no device sync)
        torch_reads = [(f, fn) for f, fn in reads if TORCH_DIR in f.parents]
        assert all(TORCH_DIR / "optim" in f.parents for f, _ in torch_reads), torch_reads
        sites = [(f, fn) for f, fn in reads if TORCH_DIR not in f.parents]
        expected = [(TRAINER_FILE, "_all_ranks_finite")]
        if step == 4:  # the log row: the whole window read in one transfer
            expected.append((TRAINER_FILE, "_host_floats"))
        assert sites == expected, (step, sites)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_no_cuda_sync_but_the_finiteness_flag(
    tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    flag_reads = []
    step_impl = Trainer._train_step
    flag_impl = Trainer._all_ranks_finite

    def strict_step(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        torch.cuda.set_sync_debug_mode("error")
        try:
            return step_impl(self, *args, **kwargs)
        finally:
            torch.cuda.set_sync_debug_mode("default")

    def allowed_flag(self, finite):  # type: ignore[no-untyped-def]
        torch.cuda.set_sync_debug_mode("default")
        try:
            flag_reads.append(1)
            return flag_impl(self, finite)
        finally:
            torch.cuda.set_sync_debug_mode("error")

    monkeypatch.setattr(Trainer, "_train_step", strict_step)
    monkeypatch.setattr(Trainer, "_all_ranks_finite", allowed_flag)
    torch.manual_seed(0)
    for precision in ("32", "bf16"):
        cfg = TrainerConfig(
            epochs=1, max_steps=6, batch_size=4, log_every=3, grad_clip_norm=1.0, progress=False,
            tensorboard=False, picture=False, val_every_epochs=0, ckpt_every_epochs=0,
            device="cuda", precision=precision,
        )  # fmt: skip
        result = Trainer(SyncFree(), ToyDataset(32), None, cfg, tmp_path / precision).fit()
        assert result.step == 6
    assert len(flag_reads) == 12


# ------------------------------------------------- the full Dyna-DepthFormer step (issue 20)
ALIGNMENT_FILE = pathlib.Path(__file__).resolve().parents[2] / "dyna_geom" / "alignment.py"


def _dyna_smoke_step(overrides: list[str]) -> tuple[Any, dict[str, torch.Tensor], Any]:
    """The smoke preset's task with 6 refinement passes, a batch of 2 and a step past the
    motion field's start."""
    from helpers import load_recipe

    from dyna_geom.engine.config import apply_overrides
    from dyna_geom.engine.trainer import StepInfo
    from dyna_geom.selfsup.builders import build_dataset

    dyna = load_recipe("dyna_depthformer")
    cfg = apply_overrides(dyna.smoke(), ["task.refine_iterations=6", *overrides])
    torch.manual_seed(0)
    task = dyna.build_task(cfg)
    ds = build_dataset(cfg.data, "train")
    items = [ds[i] for i in range(2)]
    batch = {k: torch.stack([it[k] for it in items]) for k in ("image", "K", "depth", "pose")}
    info = StepInfo(epoch=0, step=3, batch_in_epoch=3, steps_per_epoch=8, rank=0, world_size=1)
    return task, batch, info


def _dyna_step_reads(overrides: list[str]) -> list[tuple[pathlib.Path, str]]:
    """``(file, function)`` of every host read outside torch during one ``training_step`` and
    its backward pass of the smoke preset with 6 refinement passes (after a warm-up step)."""
    task, batch, info = _dyna_smoke_step(overrides)
    task.training_step(batch, info)[0].backward()  # warm-up: lazy set-up reads are not counted
    task.steps_begun = 1
    with counting_reads(task) as events:
        loss, _ = task.training_step(batch, info)
        loss.backward()
    assert torch.isfinite(loss)
    reads = [(pathlib.Path(f).resolve(), fn) for _, f, fn in events]
    return [(f, fn) for f, fn in reads if TORCH_DIR not in f.parents]


@pytest.mark.parametrize(
    "overrides",
    [[], ["model.checkpoint_refinement=true", "model.checkpoint_encoder=true"]],
    ids=["plain", "checkpointed"],
)
def test_full_model_step_makes_at_most_two_host_reads(overrides: list[str]) -> None:
    """Issue 20: at most 2 host reads per training step of the full model, forward and
    backward. The value checks of the public layers it calls (warp, reproject,
    project_reference_points, scale_intrinsics, ...; 38 reads before) are deferred to one read
    at the end of the step (``deferred_checks``); the checkpointed passes' recomputation in the
    backward runs without them (the forward checked the same values)."""
    sites = _dyna_step_reads(overrides)
    assert len(sites) <= 2, sites
    assert all(fn == "deferred_checks" for _, fn in sites), sites


def test_full_model_step_with_alignment_reads_only_the_cpu_early_exit() -> None:
    """With ``task.alignment.train``, the only further reads are align_pose's early exit on CPU
    (a read of a CPU tensor, no device sync; on an accelerator the levels run all their
    iterations and make none)."""
    sites = _dyna_step_reads(["task.alignment.train=true"])
    other = [(f, fn) for f, fn in sites if (f, fn) != (ALIGNMENT_FILE, "_align_level")]
    assert len(other) <= 2 and all(fn == "deferred_checks" for _, fn in other), other
    assert len(sites) > len(other)  # the early exit is there on CPU: the check is not vacuous


def test_deferred_checks_name_the_bad_input() -> None:
    """A NaN in the batch still raises the layer's own message, naming the argument, at the end
    of the step."""
    import math

    from dyna_geom._checks import deferred_checks
    from dyna_geom.warping import warp

    image = torch.rand(1, 3, 4, 6)
    depth = torch.ones(1, 1, 4, 6)
    depth[0, 0, 1, 2] = math.nan
    K = torch.tensor([[[5.0, 0.0, 2.5], [0.0, 5.0, 1.5], [0.0, 0.0, 1.0]]])
    with pytest.raises(ValueError, match="depth_tgt must be finite, got 1 non-finite"):
        with deferred_checks():
            warp(image, depth, torch.eye(4)[None], K)
    singular = K.clone()
    singular[0, 0, 0] = 0.0
    with pytest.raises(ValueError, match="K must be invertible"):
        with deferred_checks():
            warp(image, torch.ones(1, 1, 4, 6), torch.eye(4)[None], singular)
    with pytest.raises(ValueError, match="depth_tgt must be finite") as err:
        with deferred_checks():
            warp(image, depth, torch.eye(4)[None], K)
            raise RuntimeError("a later failure caused by the NaN")
    assert isinstance(err.value.__cause__, RuntimeError)


def _nan_in_K(batch: dict[str, torch.Tensor]) -> None:
    batch["K"][1, 0, 2] = float("nan")


def _singular_K(batch: dict[str, torch.Tensor]) -> None:
    batch["K"][1, 0, 0] = 0.0


def _nan_in_image(batch: dict[str, torch.Tensor]) -> None:
    batch["image"][0, 0, 0, 0, 0] = float("nan")  # reaches the pose net's output first


@pytest.mark.parametrize(
    ("corrupt", "message"),
    [
        (_nan_in_K, "K must be finite, got 1 non-finite value"),
        (_singular_K, "K must be invertible"),
        (_nan_in_image, r"src_T_tgt\[0\] must be finite"),
    ],
)
def test_full_model_step_raises_the_same_named_error_as_without_deferral(
    corrupt: Any, message: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Bad input in a training step raises the layer's own ``ValueError`` (naming the argument),
    the same one as with the checks run at each call."""
    from dyna_geom.selfsup import task as task_module

    task, batch, info = _dyna_smoke_step(["task.refine_iterations=2"])
    corrupt(batch)
    errors = []
    for deferred in (True, False):
        if not deferred:
            monkeypatch.setattr(task_module, "deferred_checks", contextlib.nullcontext)
        with pytest.raises(ValueError, match=message) as err:
            task.training_step({k: v.clone() for k, v in batch.items()}, info)
        errors.append(str(err.value))
    assert errors[0] == errors[1]
