"""The training loop both recipes share: DDP, resumable sampling, checkpoints, logs, pictures.

A recipe writes a *task* — an ``nn.Module`` that knows how to compute its loss — and hands it
to :class:`Trainer` with the datasets and a :class:`TrainerConfig`. The engine owns everything
else: devices and DDP, data loading, the progress bar, gradient clipping, non-finite losses,
validation, pictures, CSV/TensorBoard logs, atomic checkpoints and exact resume.

The task protocol (:class:`TrainingTask`; the optional hooks are looked up with ``hasattr``)::

    class MyTask(nn.Module):
        # required
        def training_step(self, batch, step_info: StepInfo) -> tuple[Tensor, dict[str, float | Tensor]]:
            ...  # the scalar loss to minimise, and named loss terms to log (floats or 0-d tensors)
        def configure_optimizers(self, cfg: TrainerConfig) -> tuple[Optimizer, LRScheduler | None]:
            ...
        # optional
        def on_train_start(self, step: int) -> None: ...           # steps done (resume: > 0)
        def on_epoch_start(self, epoch: int) -> None: ...          # e.g. freeze pose after 15
        def validation_step(self, batch) -> dict[str, float]: ...  # batch means; averaged by items
        def evaluate(self, dataset) -> dict[str, float]: ...        # whole-dataset metrics, rank 0
        def make_picture(self, batch) -> np.ndarray: ...            # (H, W, 3) uint8 RGB

Example (a complete task)::

    class Regress(nn.Module):
        def __init__(self):
            super().__init__()
            self.net = nn.Conv2d(3, 1, 3, padding=1)
        def training_step(self, batch, step_info):
            loss = F.mse_loss(self.net(batch["image"]), batch["target"])
            return loss, {"mse": loss.detach()}
        def configure_optimizers(self, cfg):
            return torch.optim.Adam(self.parameters(), lr=1e-3), None

    result = Trainer(Regress(), train_set, val_set, TrainerConfig(epochs=2), "runs/demo").fit()
    result = Trainer(...same...).fit(resume="latest")   # after a crash: continues exactly

Convention:
    - ``batch_size`` is the **global** batch: each of the ``W`` ranks loads ``batch_size / W``
      items (a one-line error if ``W`` does not divide it). DDP averages gradients, so for a
      loss that is a mean over the batch, a run on ``W`` processes follows the 1-process run
      with the same global batch (same samples per step, see :mod:`.sampler`).
    - ``step`` counts batches consumed (1-based in logs); a batch whose loss (or, with clipping,
      gradient norm) is non-finite on any rank is skipped on all ranks: no optimiser step,
      counted in ``nonfinite_skipped``; ``max_consecutive_nonfinite`` in a row stop the run with
      :class:`NonFiniteLossError`.
    - With ``collapse_key`` set, a run whose logged scalar of that name falls and stays below
      ``collapse_ratio`` times its median of the :data:`COLLAPSE_HISTORY` log rows before (for
      ``collapse_rows`` rows) stops with :class:`TrainingCollapsedError` instead of training
      on in a state it does not leave (e.g. the self-supervised task's ``counted`` share).
    - Training stops after ``epochs`` epochs or ``max_steps`` steps, whichever comes first.
    - The scheduler steps once per epoch (``scheduler_interval="epoch"``) or per optimiser step.
    - Checkpoints (``run_dir/checkpoints/latest.pt``, previous kept as ``previous.pt``) are
      written every ``ckpt_every_steps`` steps and every ``ckpt_every_epochs`` epochs and at the
      end, and every ``keep_every_steps`` steps, each of those also kept as
      ``step_NNNNNNN.pt``. They hold model, optimiser, scheduler, epoch, step, position inside
      the epoch, the sampler state, the RNG states of every rank, counters and the config.
      ``fit(resume=...)`` continues exactly: the resumed run's parameters equal those of an
      uninterrupted run (bit-exact on CPU with a deterministic task). For bit-exact resume with
      random data augmentation, derive the item's randomness from its index (worker RNGs are
      seeded per epoch, not per item).
    - Validation and pictures run under ``torch.no_grad`` in eval mode and restore every RNG
      state afterwards, so validation frequency never changes training. They run on the
      training device with the training precision and memory format (the hooks below).
    - **Precision** (``precision``, :mod:`.precision`): the task's ``training_step`` (forward
      and loss) runs under :func:`~dyna_geom.engine.precision.autocast_context`, the backward and
      the optimiser step outside it; ``validation_step``, ``evaluate`` and ``make_picture`` run
      under the same autocast. ``"16-mixed"`` scales the loss with a ``torch.amp.GradScaler``
      (CUDA only), whose state is checkpointed; a step whose scaled gradients overflow is skipped
      by the scaler (it lowers the scale), not counted as non-finite: under ``"16-mixed"`` only
      the loss is checked. ``channels_last`` converts the task's 4-D parameters and every
      floating-point batch tensor of >= 4 dims (:func:`~dyna_geom.engine.precision.channels_last`).
      ``compile`` compiles the task's networks in place (``module.compile()``: state-dict keys
      unchanged): each child module that defines its own ``forward``, else its children.
    - **Host syncs**: loss terms may be 0-d tensors (detached by the engine); they, the loss and
      the gradient norm are kept on the device and read (one transfer per device) only at log
      rows and checkpoints. One read per step remains: whether the step's loss (and, with
      clipping outside ``"16-mixed"``, gradient norm) is finite, which decides whether the
      optimiser steps (``GradScaler.step`` adds its own under ``"16-mixed"``; DDP's reduction of
      the flag adds one more, and the ranks' agreement on a stop signal one tiny all-reduce). A
      task whose terms are Python floats syncs once per term itself.
    - Only rank 0 writes files: ``config.yaml``, ``train.csv``, ``val.csv``, ``tb/`` (when
      TensorBoard is installed), ``pictures/step_XXXXXXX.png``, ``checkpoints/``, ``final.pt``
      (``{"meta", "config", "model", "epoch", "step"}``) and, while it trains, ``train.lock``
      (:mod:`.runlock`: a second training into the folder is refused). Resuming on several
      nodes needs the run folder on a shared file system (every rank reads the checkpoint).
    - **Faults**: every file is written atomically (:mod:`.safeio`); a failed write raises a
      one-line :class:`~dyna_geom.engine.safeio.WriteError` naming the file, the reason, the
      last good checkpoint and ``resume_command``, and the run folder is checked writable
      before the first step. SIGTERM and SIGINT (:mod:`.signals`) are acted on after the
      current step, validation or picture: a checkpoint of that step is written and
      :class:`~dyna_geom.engine.signals.StopRequested` raised (exit code 143 / 130 in the
      command line); a second signal stops at once.
    - If ``on_epoch_start`` changes which parameters require gradients, the DDP wrapper is
      rebuilt so frozen parameters are excluded from gradient synchronisation.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import math
import os
import pathlib
import random
import signal
import statistics
import sys
import time
import warnings
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset, Subset

from .checkpoint import (
    CHECKPOINT_DIR,
    LATEST,
    CheckpointError,
    capture_rng_state,
    keep_copy,
    load_checkpoint,
    resolve_checkpoint,
    restore_rng_state,
    save_checkpoint,
)
from .config import config_diff, config_fingerprint, to_dict, to_yaml, upgrade_dict
from .distributed import (
    DistInfo,
    all_gather_object,
    all_ranks_true,
    barrier,
    init_distributed,
    maybe_sync_batchnorm,
    per_rank_batch,
)
from .logging import RunLogger
from .memory import keep_freed_host_memory
from .precision import (
    PRECISIONS,
    autocast_context,
    channels_last,
    make_grad_scaler,
    resolve_precision,
)
from .runlock import RunLockedError, check_run_lock
from .runlock import acquire as acquire_run_lock
from .runlock import release as release_run_lock
from .safeio import WriteError, ensure_writable_dir
from .sampler import ResumableSampler
from .signals import StopRequested, clear_pending, pending_stop, signal_name, stop_signals
from .visualize import save_png

__all__ = [
    "TrainerConfig",
    "StepInfo",
    "TrainingTask",
    "FitResult",
    "TrainState",
    "NonFiniteLossError",
    "TrainingCollapsedError",
    "COLLAPSE_HISTORY",
    "Trainer",
    "seed_everything",
    "move_to_device",
]


@dataclass
class TrainerConfig:
    """Settings of the shared training loop (a recipe nests it, e.g. as ``cfg.train``).

    Attributes:
        epochs: number of epochs (training stops at ``epochs`` or ``max_steps``, first reached).
        max_steps: optional cap on the global step count.
        batch_size: **global** batch size (summed over ranks).
        val_batch_size: per-rank validation batch (default: the per-rank training batch).
        num_workers: DataLoader workers per rank.
        seed: base seed (model-independent RNG, sampler permutation, workers).
        shuffle: shuffle the training set every epoch.
        drop_last: drop the tail that does not fill a global batch (else pad by wrapping).
        grad_clip_norm: clip the global gradient norm to this value (``None``: no clipping).
        max_consecutive_nonfinite: stop after this many non-finite losses in a row.
        collapse_key: a logged training scalar that a healthy run holds up, such as the
            self-supervised task's ``counted`` (the share of pixels its photometric loss
            keeps); the run stops with :class:`TrainingCollapsedError` once ``collapse_rows``
            log rows in a row are below ``collapse_ratio`` times the median of the
            :data:`COLLAPSE_HISTORY` rows before them (``None``: no such check). Not part of
            the resume check.
        collapse_ratio: in (0, 1), see ``collapse_key``.
        collapse_rows: >= 1, see ``collapse_key``.
        scheduler_interval: step the LR scheduler each ``"epoch"`` or each ``"step"``.
        log_every: log training scalars every this many steps.
        val_every_steps: validate every this many steps (``None``: not by steps).
        val_every_epochs: validate every this many epochs (0: never by epochs).
        ckpt_every_steps: checkpoint every this many steps (``None``: not by steps).
        ckpt_every_epochs: checkpoint every this many epochs (0: never by epochs).
        keep_previous: keep the replaced checkpoint as ``previous.pt``.
        keep_every_steps: also checkpoint every this many steps and keep each of those as
            ``checkpoints/step_NNNNNNN.pt`` (a hard link of ``latest.pt`` where the file system
            allows, else a copy), for evaluating a run along its curve (``None``: keep only
            ``latest.pt`` and ``previous.pt``). Not part of the resume check.
        picture: write a PNG picture at every validation (needs ``task.make_picture``).
        picture_items: number of validation items passed to ``make_picture``.
        device: ``"auto"`` (CUDA of the local rank if available), ``"cpu"``, ``"cuda"``.
        deterministic: ``torch.use_deterministic_algorithms(True)``.
        find_unused_parameters: passed to DDP.
        sync_batchnorm: convert BatchNorm to SyncBatchNorm when running on several ranks.
        progress: show a tqdm bar on rank 0.
        tensorboard: also log to TensorBoard when it is installed.
        precision: ``"32"`` (float32), ``"bf16"`` (bfloat16 autocast, CPU and CUDA),
            ``"16-mixed"`` (float16 autocast with a gradient scaler, CUDA only) or ``"auto"``
            (``"bf16"`` where the device computes bfloat16 natively, else ``"32"``; the
            trainer's ``precision`` attribute holds what runs); see :mod:`.precision`.
        channels_last: model and image batches in the ``torch.channels_last`` memory format.
        compile: compile the task's networks with ``torch.compile`` (in place, same state dict).
        keep_host_memory: let the C allocator keep freed host memory for reuse
            (:func:`~dyna_geom.engine.memory.keep_freed_host_memory`, set when :meth:`Trainer.fit`
            starts; Linux with glibc only): a CPU step then reuses its large temporaries instead
            of mapping and zeroing them anew. The same computation; not part of the resume
            check.
    """

    epochs: int = 1
    max_steps: int | None = None
    batch_size: int = 8
    val_batch_size: int | None = None
    num_workers: int = 0
    seed: int = 0
    shuffle: bool = True
    drop_last: bool = True
    grad_clip_norm: float | None = None
    max_consecutive_nonfinite: int = 5
    collapse_key: str | None = None
    collapse_ratio: float = 0.6
    collapse_rows: int = 3
    scheduler_interval: Literal["epoch", "step"] = "epoch"
    log_every: int = 10
    val_every_steps: int | None = None
    val_every_epochs: int = 1
    ckpt_every_steps: int | None = None
    ckpt_every_epochs: int = 1
    keep_previous: bool = True
    keep_every_steps: int | None = None
    picture: bool = True
    picture_items: int = 2
    device: str = "auto"
    deterministic: bool = False
    find_unused_parameters: bool = False
    sync_batchnorm: bool = False
    progress: bool = True
    tensorboard: bool = True
    precision: Literal["32", "bf16", "16-mixed", "auto"] = "32"
    channels_last: bool = False
    compile: bool = False
    keep_host_memory: bool = True

    def __post_init__(self) -> None:
        positive = [
            "epochs",
            "batch_size",
            "log_every",
            "max_consecutive_nonfinite",
            "picture_items",
            "collapse_rows",
        ]
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"train.{name} must be >= 1, got {getattr(self, name)}")
        for name in (
            "max_steps",
            "val_every_steps",
            "ckpt_every_steps",
            "keep_every_steps",
            "val_batch_size",
        ):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"train.{name} must be >= 1 or None, got {value}")
        for name in ("val_every_epochs", "ckpt_every_epochs", "num_workers"):
            if getattr(self, name) < 0:
                raise ValueError(f"train.{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 < self.collapse_ratio < 1.0:
            raise ValueError(f"train.collapse_ratio must be in (0, 1), got {self.collapse_ratio}")
        if self.grad_clip_norm is not None and not self.grad_clip_norm > 0:
            raise ValueError(f"train.grad_clip_norm must be > 0 or None, got {self.grad_clip_norm}")
        if self.scheduler_interval not in ("epoch", "step"):
            raise ValueError(
                f"train.scheduler_interval must be 'epoch' or 'step', got {self.scheduler_interval!r}"
            )
        if self.precision not in PRECISIONS:
            choices = ", ".join(map(repr, PRECISIONS))
            raise ValueError(f"train.precision must be one of {choices}, got {self.precision!r}")


@dataclass(frozen=True)
class StepInfo:
    """Where a training step sits: ``step`` is the number of steps completed before it."""

    epoch: int
    step: int
    batch_in_epoch: int
    steps_per_epoch: int
    rank: int
    world_size: int


@runtime_checkable
class TrainingTask(Protocol):
    """What the engine needs from a task (an ``nn.Module``); optional hooks in the module docs."""

    def training_step(
        self, batch: Any, step_info: StepInfo
    ) -> tuple[torch.Tensor, Mapping[str, float | torch.Tensor]]: ...

    def configure_optimizers(
        self, cfg: TrainerConfig
    ) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LRScheduler | None]: ...


@dataclass
class FitResult:
    """What :meth:`Trainer.fit` returns (metrics are the last logged values)."""

    step: int
    epoch: int
    nonfinite_skipped: int
    train_metrics: dict[str, float] = field(default_factory=dict)
    val_metrics: dict[str, float] = field(default_factory=dict)
    final_path: pathlib.Path | None = None
    checkpoint_path: pathlib.Path | None = None
    resumed_from: pathlib.Path | None = None


class NonFiniteLossError(RuntimeError):
    """Raised when too many consecutive steps had a non-finite loss or gradient."""


class TrainingCollapsedError(RuntimeError):
    """Raised when the ``collapse_key`` scalar fell and stayed down (:class:`TrainerConfig`)."""


#: the log rows before the latest ``collapse_rows`` whose median is the collapse check's level
COLLAPSE_HISTORY = 20


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch (CPU and CUDA) RNGs."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def move_to_device(batch: Any, device: torch.device) -> Any:
    """Move every tensor in a (nested) dict/list/tuple to ``device``."""
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=device.type == "cuda")
    if isinstance(batch, Mapping):
        return {k: move_to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(move_to_device(v, device) for v in batch)
    return batch


def _batch_len(batch: Any) -> int:
    if isinstance(batch, torch.Tensor):
        return int(batch.shape[0]) if batch.dim() else 1
    if isinstance(batch, Mapping):
        for v in batch.values():
            return _batch_len(v)
    if isinstance(batch, (list, tuple)) and batch:
        return _batch_len(batch[0])
    return 1


def _seed_worker(worker_id: int) -> None:
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)
    random.seed(seed)


@contextlib.contextmanager
def _preserved_rng() -> Iterator[None]:
    state = capture_rng_state()
    try:
        yield
    finally:
        restore_rng_state(state)


def _compile_networks(module: nn.Module) -> None:
    """``torch.compile`` in place (``Module.compile``: the state-dict keys stay the same) every
    child of ``module`` that defines its own ``forward``; children without one (a container of
    networks called through methods) are searched the same way."""
    for child in module.children():
        if type(child).forward is not nn.Module.forward:
            child.compile()
        else:
            _compile_networks(child)


class _StepWrapper(nn.Module):
    """Routes ``forward`` to ``task.training_step`` so DDP sees the training computation."""

    def __init__(self, task: nn.Module) -> None:
        super().__init__()
        self.task: Any = task

    def forward(self, batch: Any, step_info: StepInfo) -> Any:
        return self.task.training_step(batch, step_info)


def _host_floats(values: list[float | torch.Tensor]) -> list[float]:
    """``values`` as Python floats, reading the tensors of each device in one transfer."""
    out: list[float] = [v if not isinstance(v, torch.Tensor) else 0.0 for v in values]
    by_device: dict[torch.device, list[int]] = {}
    for i, v in enumerate(values):
        if isinstance(v, torch.Tensor):
            by_device.setdefault(v.device, []).append(i)
    for idx in by_device.values():
        stacked = torch.stack([values[i].detach().reshape(()).double() for i in idx])  # type: ignore[union-attr]
        for i, f in zip(idx, stacked.tolist()):
            out[i] = f
    return out


def _term_value(name: str, value: Any) -> float | torch.Tensor:
    """A loss term as the engine keeps it: a float, or a detached one-element tensor (no sync)."""
    if isinstance(value, torch.Tensor):
        if value.numel() != 1:
            raise TypeError(
                f"training_step's term {name!r} must be a float or a 0-d tensor, got a tensor "
                f"of shape {tuple(value.shape)}"
            )
        return value.detach()
    return float(value)


class _Window:
    """Rank-local running sums of the logged scalars between two log rows.

    :meth:`add` keeps tensors as they are (no host sync); :meth:`flush` reads them all at once.
    """

    def __init__(self) -> None:
        self.sums: dict[str, float] = {}
        self.count = 0
        self.steps = 0
        self.t0 = time.perf_counter()
        self._pending: list[Mapping[str, float | torch.Tensor]] = []

    def add(self, scalars: Mapping[str, float | torch.Tensor]) -> None:
        self._pending.append(dict(scalars))
        self.count += 1

    def flush(self) -> None:
        """Add the pending steps to :attr:`sums`, in step order (as if added one by one)."""
        keys = [k for scalars in self._pending for k in scalars]
        values = _host_floats([v for scalars in self._pending for v in scalars.values()])
        for k, v in zip(keys, values):
            self.sums[k] = self.sums.get(k, 0.0) + v
        self._pending = []

    def state(self) -> dict[str, Any]:
        self.flush()
        return {"sums": dict(self.sums), "count": self.count, "steps": self.steps}

    def load(self, state: Mapping[str, Any]) -> None:
        self.sums = dict(state.get("sums", {}))
        self.count = int(state.get("count", 0))
        self.steps = int(state.get("steps", 0))


@dataclass
class TrainState:
    """Where :meth:`Trainer.fit` stands; a checkpoint's loop entries are its serialised form.

    :meth:`checkpoint_entries` gives the entries a checkpoint stores (``epoch``, ``step``,
    ``batch_in_epoch``, ``sampler``, ``counters``, ``rank_states``) and :meth:`from_checkpoint`
    reads them back. The last four attributes describe the running :meth:`Trainer.fit` call
    and are not saved.

    Attributes:
        epoch: the epoch in progress (0-based); the next one as soon as an epoch is complete.
        step: batches consumed since the start of training (optimiser steps and skipped ones).
        batch_in_epoch: batches of ``epoch`` consumed.
        nonfinite_total: batches skipped because their loss or gradient norm was non-finite.
        nonfinite_consecutive: how many of the latest batches in a row were skipped.
        collapse_history: the latest logged values of ``collapse_key`` (at most
            ``COLLAPSE_HISTORY + collapse_rows``).
        window: this rank's running sums of the logged scalars since the last log row.
        last_ckpt_step: ``step`` at the last checkpoint written or resumed from (-1: none).
        last_val_step: ``step`` at the last validation (-1: none).
        train_metrics: the last training log row.
        val_metrics: the last non-empty validation metrics.
    """

    epoch: int = 0
    step: int = 0
    batch_in_epoch: int = 0
    nonfinite_total: int = 0
    nonfinite_consecutive: int = 0
    collapse_history: list[float] = field(default_factory=list)
    window: _Window = field(default_factory=_Window)
    last_ckpt_step: int = -1
    last_val_step: int = -1
    train_metrics: dict[str, float] = field(default_factory=dict)
    val_metrics: dict[str, float] = field(default_factory=dict)

    def rank_entry(self) -> dict[str, Any]:
        """This rank's entry of ``rank_states``: the process's RNG states as they are now and
        the log window (flushed: one host read per device)."""
        return {"rng": capture_rng_state(), "window": self.window.state()}

    def checkpoint_entries(
        self, sampler: ResumableSampler, per_rank_batch: int, rank_states: list[Any]
    ) -> dict[str, Any]:
        """The checkpoint entries of the loop's position, counters and per-rank states.

        Args:
            sampler: the training sampler, whose settings are stored with this position.
            per_rank_batch: items per rank in a batch (the sampler's ``start`` is
                ``batch_in_epoch * per_rank_batch``).
            rank_states: every rank's :meth:`rank_entry`, in rank order.

        Returns:
            ``{"epoch", "step", "batch_in_epoch", "sampler", "counters", "rank_states"}``;
            ``counters`` holds ``nonfinite_total``, ``nonfinite_consecutive`` and
            ``collapse_history``.
        """
        sampler_state = sampler.state_dict()
        sampler_state.update(epoch=self.epoch, start=self.batch_in_epoch * per_rank_batch)
        return {
            "epoch": self.epoch,
            "step": self.step,
            "batch_in_epoch": self.batch_in_epoch,
            "sampler": sampler_state,
            "counters": {
                "nonfinite_total": self.nonfinite_total,
                "nonfinite_consecutive": self.nonfinite_consecutive,
                "collapse_history": list(self.collapse_history),
            },
            "rank_states": rank_states,
        }

    @classmethod
    def from_checkpoint(
        cls, state: Mapping[str, Any], rank_state: Mapping[str, Any] | None
    ) -> TrainState:
        """The state a checkpoint was written in, with ``last_ckpt_step`` at its step.

        Args:
            state: a loaded checkpoint with the entries of :meth:`checkpoint_entries`
                (missing ``counters`` read as zeros).
            rank_state: this rank's entry of ``rank_states``, whose log window is restored, or
                ``None`` for an empty window. The RNG states are the caller's to restore.

        Returns:
            The restored :class:`TrainState`.
        """
        counters = state.get("counters", {})
        step = int(state["step"])
        restored = cls(
            epoch=int(state["epoch"]),
            step=step,
            batch_in_epoch=int(state["batch_in_epoch"]),
            nonfinite_total=int(counters.get("nonfinite_total", 0)),
            nonfinite_consecutive=int(counters.get("nonfinite_consecutive", 0)),
            collapse_history=[float(v) for v in counters.get("collapse_history", [])],
            last_ckpt_step=step,
        )
        if rank_state is not None:
            restored.window.load(rank_state.get("window", {}))
        return restored


class Trainer:
    """Train ``task`` on ``train_set``; see the module docstring for the protocol and files.

    On resume the stored config must equal the current one (else a one-line
    :class:`CheckpointError` listing the differing keys, unless ``allow_config_change``), except
    for keys that do not change the computation, named in :attr:`resume_ignored_keys` (matched
    on the last dotted component: ``run_dir``, ``progress``, ``num_workers``, ``tensorboard``,
    ``device``, ``keep_host_memory``, ``keep_every_steps`` and the ``collapse_*`` check's).

    Args:
        task: an ``nn.Module`` implementing :class:`TrainingTask` (+ optional hooks).
        train_set: a map-style dataset (items collated by ``collate_fn``).
        val_set: optional validation dataset (for ``validation_step``/``evaluate``/pictures).
        cfg: loop settings.
        run_dir: the run folder (written by rank 0 only).
        config: the recipe's full config (a dataclass), saved as ``config.yaml``, stored in
            checkpoints and fingerprinted; defaults to ``cfg``.
        preset: name of the preset the config came from; a checkpoint written for another
            preset is refused on resume.
        collate_fn: DataLoader collate function (default: torch's default collate).
        resume_command: the shell command that resumes this run, quoted in the one-line
            messages of a failed write or a stop signal (default: a ``fit(resume="latest")``
            hint).
    """

    resume_ignored_keys: frozenset[str] = frozenset(
        {
            "run_dir",
            "progress",
            "num_workers",
            "tensorboard",
            "device",
            "keep_host_memory",
            "keep_every_steps",
            "collapse_key",
            "collapse_ratio",
            "collapse_rows",
        }
    )

    def __init__(
        self,
        task: nn.Module,
        train_set: Dataset[Any],
        val_set: Dataset[Any] | None = None,
        cfg: TrainerConfig | None = None,
        run_dir: str | os.PathLike[str] = "runs/default",
        *,
        config: Any = None,
        preset: str | None = None,
        collate_fn: Any = None,
        resume_command: str | None = None,
    ) -> None:
        if not isinstance(task, nn.Module):
            raise TypeError(f"task must be an nn.Module, got {type(task).__name__}")
        if not isinstance(task, TrainingTask):
            raise TypeError(
                f"task {type(task).__name__} must define training_step(batch, step_info) and "
                "configure_optimizers(cfg)"
            )
        self.cfg = cfg if cfg is not None else TrainerConfig()
        self.task: Any = task  # the protocol's optional hooks are looked up dynamically
        self.train_set = train_set
        self.val_set = val_set
        self.run_dir = pathlib.Path(run_dir)
        self.config = config if config is not None else self.cfg
        self.preset = preset
        self.collate_fn = collate_fn
        self.resume_command = resume_command or (
            f"Trainer(..., run_dir={str(self.run_dir)!r}).fit(resume='latest')"
        )
        self.dist: DistInfo = init_distributed(self.cfg.device)
        #: the precision that runs (``train.precision`` with ``"auto"`` resolved)
        self.precision = resolve_precision(self.cfg.precision, self.dist.device.type)
        self._scaler: torch.amp.GradScaler | None = None
        self._params: list[nn.Parameter] = []
        self._state = TrainState()
        self._steps_per_epoch = 0
        self.per_rank_batch = per_rank_batch(
            self.cfg.batch_size, self.dist.world_size, "train.batch_size"
        )
        n = len(train_set)  # type: ignore[arg-type]
        if n < self.cfg.batch_size and self.cfg.drop_last:
            raise ValueError(
                f"train_set has {n} items, fewer than one global batch (train.batch_size="
                f"{self.cfg.batch_size}) with drop_last=True"
            )
        self.fingerprint = config_fingerprint(self.config)
        self._logger: RunLogger | None = None

    # ------------------------------------------------------------------ helpers
    @property
    def is_main(self) -> bool:
        """True on rank 0."""
        return self.dist.is_main

    @property
    def checkpoint_path(self) -> pathlib.Path:
        """``run_dir/checkpoints/latest.pt``."""
        return self.run_dir / CHECKPOINT_DIR / LATEST

    def _meta(self) -> dict[str, Any]:
        from .._version import __version__

        return {
            "format": 1,
            "preset": self.preset,
            "config_fingerprint": self.fingerprint,
            "world_size": self.dist.world_size,
            "torch": str(torch.__version__),
            "dyna_geom": __version__,
        }

    def _config_dict(self) -> dict[str, Any]:
        if dataclasses.is_dataclass(self.config) and not isinstance(self.config, type):
            return to_dict(self.config)
        return dict(self.config) if isinstance(self.config, Mapping) else {}

    def _make_ddp(self) -> nn.Module:
        wrapper = _StepWrapper(self.task)
        if self.dist.world_size == 1:
            return wrapper
        from torch.nn.parallel import DistributedDataParallel as DDP

        device_ids = [self.dist.device] if self.dist.device.type == "cuda" else None
        return DDP(
            wrapper,
            device_ids=device_ids,
            find_unused_parameters=self.cfg.find_unused_parameters,
        )

    def _grad_signature(self) -> tuple[bool, ...]:
        return tuple(p.requires_grad for p in self.task.parameters())

    # ------------------------------------------------------------------ precision and devices
    def _autocast(self) -> contextlib.AbstractContextManager[Any]:
        return autocast_context(self.precision, self.dist.device.type)

    def _to_device(self, batch: Any) -> Any:
        """A batch on the training device, in the training memory format."""
        batch = move_to_device(batch, self.dist.device)
        return channels_last(batch) if self.cfg.channels_last else batch

    def _prepare_task(self) -> None:
        """Device, SyncBatchNorm, memory format, compilation, gradient scaler."""
        cfg = self.cfg
        self.task.to(self.dist.device)
        self.task = maybe_sync_batchnorm(self.task, cfg.sync_batchnorm)
        if cfg.channels_last:
            self.task.to(memory_format=torch.channels_last)
        if cfg.compile:
            _compile_networks(self.task)
        self._scaler = make_grad_scaler(self.precision, self.dist.device.type)

    # ------------------------------------------------------------------ one step
    def _train_step(self, model: nn.Module, batch: Any, info: StepInfo) -> dict[str, Any]:
        """One batch: forward and loss (under autocast), then :meth:`_optimizer_step`.

        Args:
            model: the task behind its :class:`_StepWrapper` (in DDP on several ranks).
            batch: the batch as the loader yields it (moved to the device here).
            info: where the step sits.

        Returns:
            The step's scalars (``loss``, the task's terms, ``grad_norm`` with clipping; tensors
            stay on the device), added to the log window when the optimiser stepped.
        """
        batch = self._to_device(batch)
        with self._autocast():
            loss, terms = model(batch, info)
        if not isinstance(loss, torch.Tensor) or loss.dim() != 0:
            raise TypeError(
                "training_step must return (scalar loss tensor, dict of floats or 0-d tensors), "
                f"got loss {type(loss).__name__} {tuple(getattr(loss, 'shape', ()))}"
            )
        scalars: dict[str, Any] = {"loss": loss.detach()}
        scalars.update({k: _term_value(k, v) for k, v in terms.items()})
        if self._optimizer_step(loss, scalars):
            self._state.window.add(scalars)
        return scalars

    def _optimizer_step(self, loss: torch.Tensor, scalars: dict[str, Any]) -> bool:
        """Backward, clipping, the finiteness decision, the optimiser and scheduler steps.

        The backward runs whenever ``loss`` requires grad, also for a non-finite loss, so
        that DDP's reducer sees every rank's backward. Outside ``"16-mixed"`` the gradient
        norm is clipped before the decision and must be finite too; under ``"16-mixed"`` the
        loss is scaled, the gradients are unscaled and clipped after it, and
        ``GradScaler.step`` skips an overflowing step itself. A skipped step counts in the
        state's non-finite counters; a taken one resets the consecutive count and steps a
        per-step scheduler. The one host sync is :meth:`_all_ranks_finite`.

        Args:
            loss: the step's scalar loss (not detached).
            scalars: the step's scalars; the gradient norm is added as ``grad_norm``.

        Returns:
            Whether the loss (and gradient norm) was finite on every rank, i.e. the
            optimiser stepped (or, under ``"16-mixed"``, the scaler was asked to).
        """
        cfg, optimizer, scaler, state = self.cfg, self._optimizer, self._scaler, self._state
        optimizer.zero_grad(set_to_none=True)
        finite = torch.isfinite(loss.detach())
        if loss.requires_grad:  # also for a non-finite loss: DDP's reducer needs every backward
            (scaler.scale(loss) if scaler is not None else loss).backward()
        if cfg.grad_clip_norm is not None and scaler is None:
            norm = torch.nn.utils.clip_grad_norm_(self._params, cfg.grad_clip_norm, foreach=True)
            finite = finite & torch.isfinite(norm)  # grads are synchronised: same on all ranks
            scalars["grad_norm"] = norm.detach()
        if not self._all_ranks_finite(finite):
            optimizer.zero_grad(set_to_none=True)
            state.nonfinite_total += 1
            state.nonfinite_consecutive += 1
            return False
        if scaler is not None:
            if cfg.grad_clip_norm is not None:
                scaler.unscale_(optimizer)
                norm = torch.nn.utils.clip_grad_norm_(
                    self._params, cfg.grad_clip_norm, foreach=True
                )
                scalars["grad_norm"] = norm.detach()
            scaler.step(optimizer)  # skips the step itself if the unscaled gradients overflow
            scaler.update()
        else:
            optimizer.step()
        state.nonfinite_consecutive = 0
        if self._scheduler is not None and cfg.scheduler_interval == "step":
            self._scheduler.step()
        return True

    def _all_ranks_finite(self, finite: torch.Tensor) -> bool:
        """The step's one host sync: ``finite`` read on the host (and AND-reduced over ranks)."""
        flag = bool(finite)
        return all_ranks_true(flag) if self.dist.world_size > 1 else flag

    def _check_nonfinite_stop(self, scalars: Mapping[str, Any]) -> None:
        """Raise :class:`NonFiniteLossError` after ``max_consecutive_nonfinite`` skipped steps
        in a row, naming the non-finite scalars of the last one."""
        state = self._state
        if state.nonfinite_consecutive < self.cfg.max_consecutive_nonfinite:
            return
        values = _host_floats(list(scalars.values()))
        bad = [k for k, v in zip(scalars, values) if not math.isfinite(v)]
        raise NonFiniteLossError(
            f"stopping: {state.nonfinite_consecutive} consecutive non-finite losses "
            f"(epoch {state.epoch}, step {state.step}; non-finite: "
            f"{', '.join(bad) or 'gradient norm'}; {state.nonfinite_total} skipped in all); "
            "lower the learning rate, set train.grad_clip_norm, or check the data"
        )

    def _check_collapse(self, row: Mapping[str, float]) -> None:
        """Add the log row's ``collapse_key`` value to the history; raise
        :class:`TrainingCollapsedError` once its latest ``collapse_rows`` values are all below
        ``collapse_ratio`` times the median of the :data:`COLLAPSE_HISTORY` before them."""
        cfg, state = self.cfg, self._state
        if cfg.collapse_key is None or cfg.collapse_key not in row:
            return
        history = state.collapse_history
        history.append(float(row[cfg.collapse_key]))
        del history[: max(len(history) - COLLAPSE_HISTORY - cfg.collapse_rows, 0)]
        if len(history) < COLLAPSE_HISTORY + cfg.collapse_rows:
            return
        level = statistics.median(history[:COLLAPSE_HISTORY])
        if not all(v < cfg.collapse_ratio * level for v in history[COLLAPSE_HISTORY:]):
            return
        onset = state.step - (cfg.collapse_rows - 1) * cfg.log_every
        before = "is from before it" if state.last_ckpt_step < onset else "is not"
        raise TrainingCollapsedError(
            f"stopping: the run has collapsed: {cfg.collapse_key} has been below "
            f"{cfg.collapse_ratio} x its median of the {COLLAPSE_HISTORY} log rows before "
            f"({level:.3g}) since step {onset} (now {history[-1]:.3g}; epoch {state.epoch}, "
            f"step {state.step}); the last checkpoint (step {state.last_ckpt_step}) {before}; "
            "resume from a checkpoint before the collapse with another learning rate or other "
            "loss weights, or start again with another seed"
        )

    # ------------------------------------------------------------------ checkpoints
    def _save(self, path: pathlib.Path) -> None:
        """Collective: write the current :class:`TrainState` with the model, optimiser,
        scheduler and scaler states to ``path``. Every rank contributes its RNG states and
        log window; rank 0 writes."""
        state = self._state
        rank_states = all_gather_object(state.rank_entry())
        if self.is_main:
            checkpoint = {
                "meta": self._meta(),
                "config": self._config_dict(),
                "model": self.task.state_dict(),
                "optimizer": self._optimizer.state_dict(),
                "scheduler": self._scheduler.state_dict() if self._scheduler is not None else None,
                **state.checkpoint_entries(self._sampler, self.per_rank_batch, rank_states),
            }
            if self._scaler is not None:
                checkpoint["grad_scaler"] = self._scaler.state_dict()
            save_checkpoint(path, checkpoint, keep_previous=self.cfg.keep_previous)
            if self._keeps_this_step():
                keep_copy(path, path.with_name(f"step_{state.step:07d}.pt"))
        state.last_ckpt_step = state.step

    def _keeps_this_step(self) -> bool:
        """Whether this step's checkpoint is also kept as ``step_NNNNNNN.pt``."""
        every = self.cfg.keep_every_steps
        return every is not None and self._state.step % every == 0

    def _check_same_config(self, path: pathlib.Path, state: Mapping[str, Any]) -> None:
        if state.get("meta", {}).get("config_fingerprint") == self.fingerprint:
            return
        stored = dict(state.get("config") or {})
        if stored and dataclasses.is_dataclass(self.config) and not isinstance(self.config, type):
            stored = upgrade_dict(type(self.config), stored)  # keys moved since it was written
        stored = self._with_trainer_defaults(stored)
        if stored:
            diff = [
                line
                for line in config_diff(stored, self._config_dict())
                if line.split(":", 1)[0].rsplit(".", 1)[-1] not in self.resume_ignored_keys
            ]
            if not diff:
                return  # only operational keys (run_dir, progress, ...) changed
            shown = "; ".join(diff[:4]) + (f"; ... ({len(diff)} in all)" if len(diff) > 4 else "")
        else:
            shown = "config fingerprint differs"
        raise CheckpointError(
            f"checkpoint {path} was written with a different config ({shown}); "
            "resume with the same config or pass allow_config_change=True"
        )

    def _with_trainer_defaults(self, stored: Mapping[str, Any]) -> dict[str, Any]:
        """``stored`` (a checkpoint's config) with the :class:`TrainerConfig` fields it lacks
        (added after it was written) set to their defaults, wherever the current config holds
        a :class:`TrainerConfig`; so an older checkpoint resumes under the default behaviour."""
        defaults = to_dict(TrainerConfig())

        def fill(data: Any, cfg: Any) -> Any:
            if not isinstance(data, Mapping):
                return data
            out = dict(data)
            if isinstance(cfg, TrainerConfig):
                for name, value in defaults.items():
                    out.setdefault(name, value)
            elif dataclasses.is_dataclass(cfg):
                for f in dataclasses.fields(cfg):
                    if f.name in out:
                        out[f.name] = fill(out[f.name], getattr(cfg, f.name))
            return out

        return fill(stored, self.config) if stored else {}

    def _load(self, path: pathlib.Path, allow_config_change: bool) -> TrainState:
        """Restore the model, optimiser, scheduler, scaler, sampler and this rank's RNG states
        from the checkpoint at ``path``; returns the :class:`TrainState` it was written in.

        A checkpoint written by another number of ranks resumes with re-seeded RNGs and an
        empty log window (with a warning: not bit-exact).
        """
        expected = {"preset": self.preset} if self.preset is not None else None
        state = load_checkpoint(path, expected, map_location=self.dist.device)
        if not allow_config_change:
            self._check_same_config(path, state)
        self.task.load_state_dict(state["model"])
        self._optimizer.load_state_dict(state["optimizer"])
        if self._scheduler is not None and state.get("scheduler") is not None:
            self._scheduler.load_state_dict(state["scheduler"])
        if self._scaler is not None and state.get("grad_scaler"):
            self._scaler.load_state_dict(state["grad_scaler"])
        self._sampler.load_state_dict(state["sampler"])
        rank_states = state.get("rank_states", [])
        rank_state = None
        if len(rank_states) == self.dist.world_size:
            rank_state = rank_states[self.dist.rank]
            restore_rng_state(rank_state["rng"])
        else:
            warnings.warn(
                f"checkpoint {path} was written by {len(rank_states)} ranks, resuming on "
                f"{self.dist.world_size}: RNG states re-seeded, the run will not be bit-exact",
                stacklevel=4,
            )
            seed_everything(self.cfg.seed + self.dist.rank + int(state["step"]))
        return TrainState.from_checkpoint(state, rank_state)

    # ------------------------------------------------------------------ data
    def _train_loader(self, epoch: int) -> DataLoader[Any]:
        g = torch.Generator()
        g.manual_seed((self.cfg.seed + 1) * 1_000_003 + epoch * 7_919 + self.dist.rank)
        return DataLoader(
            self.train_set,
            batch_size=self.per_rank_batch,
            sampler=self._sampler,
            num_workers=self.cfg.num_workers,
            collate_fn=self.collate_fn,
            drop_last=True,
            generator=g,
            worker_init_fn=_seed_worker,
            pin_memory=self.dist.device.type == "cuda",
        )

    # ------------------------------------------------------------------ validation
    def validate(self, step: int, epoch: int) -> dict[str, float]:
        """Run validation (+ picture) now; collective across ranks. Returns the metrics."""
        if self.val_set is None:
            return {}
        task = self.task
        metrics: dict[str, float] = {}
        was_training = task.training
        with _preserved_rng(), torch.no_grad(), self._autocast():
            task.eval()
            try:
                if hasattr(task, "validation_step"):
                    metrics.update(self._validation_loop())
                if hasattr(task, "evaluate"):
                    if self.is_main:
                        metrics.update(
                            {k: float(v) for k, v in task.evaluate(self.val_set).items()}
                        )
                    barrier()
                if self.cfg.picture and self.is_main and hasattr(task, "make_picture"):
                    self._write_picture(step)
            finally:
                task.train(was_training)
        if self.is_main and self._logger is not None and metrics:
            self._logger.log("val", step, epoch, metrics)
        self._state.last_val_step = step
        return metrics

    def _validation_loop(self) -> dict[str, float]:
        assert self.val_set is not None
        n = len(self.val_set)  # type: ignore[arg-type]
        indices = list(range(self.dist.rank, n, self.dist.world_size))
        loader = DataLoader(
            Subset(self.val_set, indices),
            batch_size=self.cfg.val_batch_size or self.per_rank_batch,
            shuffle=False,
            num_workers=self.cfg.num_workers,
            collate_fn=self.collate_fn,
        )
        sums: dict[str, float] = {}
        counts: dict[str, int] = {}
        for batch in loader:
            batch = self._to_device(batch)
            items = _batch_len(batch)
            for k, v in self.task.validation_step(batch).items():
                sums[k] = sums.get(k, 0.0) + float(v) * items
                counts[k] = counts.get(k, 0) + items
        total_sums: dict[str, float] = {}
        total_counts: dict[str, int] = {}
        for s, c in all_gather_object((sums, counts)):
            for k, v in s.items():
                total_sums[k] = total_sums.get(k, 0.0) + v
                total_counts[k] = total_counts.get(k, 0) + c[k]
        return {k: total_sums[k] / max(total_counts[k], 1) for k in total_sums}

    def _write_picture(self, step: int) -> None:
        assert self.val_set is not None
        count = min(self.cfg.picture_items, len(self.val_set))  # type: ignore[arg-type]
        items = [self.val_set[i] for i in range(count)]
        collate = self.collate_fn or torch.utils.data.default_collate
        batch = self._to_device(collate(items))
        picture = self.task.make_picture(batch)
        picture = np.asarray(picture)
        if picture.ndim != 3 or picture.shape[2] != 3 or picture.dtype != np.uint8:
            raise ValueError(
                "make_picture must return an (H, W, 3) uint8 RGB array, got "
                f"shape {picture.shape} dtype {picture.dtype}"
            )
        save_png(self.run_dir / "pictures" / f"step_{step:07d}.png", picture)
        if self._logger is not None:
            self._logger.log_image("val/picture", step, picture)

    # ------------------------------------------------------------------ fit
    def fit(
        self,
        resume: str | os.PathLike[str] | None = None,
        *,
        allow_config_change: bool = False,
        overwrite: bool = False,
    ) -> FitResult:
        """Train until ``epochs``/``max_steps``; returns a :class:`FitResult`.

        Args:
            resume: ``None`` (fresh run), ``"latest"`` (this run folder's latest checkpoint;
                error if none), ``"auto"`` (latest if present, else fresh), or a checkpoint /
                run folder path.
            allow_config_change: resume although the config fingerprint differs (e.g. more
                epochs); the preset must still match.
            overwrite: start fresh although ``run_dir`` already holds a checkpoint.

        Raises:
            CheckpointError: nothing to resume, a corrupt checkpoint, or another preset/config.
            NonFiniteLossError: ``max_consecutive_nonfinite`` non-finite steps in a row.
            RunLockedError: another live training holds ``run_dir`` (one line naming it).
            WriteError: a file could not be written (the run folder before the first step, a
                checkpoint, a log row, a picture, ``final.pt``): one line naming the file, the
                reason, the last good checkpoint and :attr:`resume_command`.
            StopRequested: SIGTERM or SIGINT: a checkpoint was written at the step boundary
                (a second signal stops at once, keeping the last checkpoint); one line saying
                where it stopped and how to resume.
        """
        if self.cfg.keep_host_memory:
            keep_freed_host_memory()
        if self.cfg.deterministic:
            os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
            torch.use_deterministic_algorithms(True)
        if self.is_main:
            check_run_lock(self.run_dir)
        resume_path = self._resume_path(resume, overwrite)
        try:
            with self._run_folder(), stop_signals(defer=True):
                final_path = self._fit_guarded(resume_path, allow_config_change)
        except StopRequested as stop:  # bare: it arrived after the last safe point
            if stop.message:
                raise
            done = self.run_dir / "final.pt"
            raise StopRequested(
                stop.signum, f"stopped by {stop.name} after training: {done} is complete"
            ) from None
        state = self._state
        return FitResult(
            step=state.step,
            epoch=state.epoch,
            nonfinite_skipped=state.nonfinite_total,
            train_metrics=state.train_metrics,
            val_metrics=state.val_metrics,
            final_path=final_path if self.is_main else None,
            checkpoint_path=self.checkpoint_path if self.is_main else None,
            resumed_from=resume_path,
        )

    def _fit_guarded(
        self, resume_path: pathlib.Path | None, allow_config_change: bool
    ) -> pathlib.Path:
        """Setup, the loop and the end, with a failed write or a stop signal turned into its
        one-line message (:meth:`_resume_advice`). Returns the path of ``final.pt``."""
        try:
            self._setup(resume_path, allow_config_change)
            self._train_loop()
            return self._finish()
        except WriteError as err:
            raise err.with_advice(self._resume_advice()) from None
        except StopRequested as stop:
            if stop.message:
                raise
            state = self._state
            raise StopRequested(
                stop.signum,
                f"stopped by {stop.name} at step {state.step} (a second signal: no new "
                f"checkpoint); {self._resume_advice()}",
            ) from None
        finally:
            self._close_logger(failing=sys.exc_info()[0] is not None)

    def _close_logger(self, failing: bool) -> None:
        """Close the run logger; a failure to flush it is reported (a one-line
        :class:`WriteError` with the resume advice) unless the run is failing already."""
        logger, self._logger = self._logger, None
        if logger is None:
            return
        try:
            logger.close()
        except WriteError as err:
            if not failing:
                raise err.with_advice(self._resume_advice()) from None

    def _resume_advice(self) -> str:
        """Where the run can continue from: the last good checkpoint and the command, or that
        there is none yet."""
        step = self._state.last_ckpt_step
        if step >= 0 and self.checkpoint_path.is_file():
            return (
                f"the last good checkpoint is {self.checkpoint_path} (step {step}); "
                f"resume with: {self.resume_command}"
            )
        return "no checkpoint was written yet: nothing to resume, start the run again"

    @contextlib.contextmanager
    def _run_folder(self) -> Iterator[None]:
        """For the block, rank 0 holds the run folder's lock (:mod:`.runlock`), after checking
        that files can be written there; a refusal is raised on every rank."""
        refusal: Exception | None = None
        lock = None
        if self.is_main:
            try:
                ensure_writable_dir(self.run_dir, "run folder")
                lock = acquire_run_lock(self.run_dir)
            except (WriteError, RunLockedError) as err:
                refusal = err
        refusals = all_gather_object(refusal) if self.dist.world_size > 1 else [refusal]
        first = next((r for r in refusals if r is not None), None)
        if first is not None:
            raise first
        try:
            yield
        finally:
            if lock is not None:
                release_run_lock(lock)

    def _stop_signal(self) -> int | None:
        """The stop signal every rank acts on now (a rank that saw none takes SIGTERM), or
        ``None``; one tiny all-reduce on several ranks."""
        signum = pending_stop()
        if self.dist.world_size == 1 or all_ranks_true(signum is None):
            return signum
        return signum or int(signal.SIGTERM)

    def _stop_if_requested(self) -> None:
        """At a safe point: if SIGTERM or SIGINT arrived, write a checkpoint of this step
        (unless one was just written) and raise :class:`StopRequested` with its line."""
        signum = self._stop_signal()
        if signum is None:
            return
        clear_pending()
        state = self._state
        if state.last_ckpt_step != state.step:
            self._save(self.checkpoint_path)
        raise StopRequested(
            signum,
            f"stopped by {signal_name(signum)} at step {state.step}: checkpoint "
            f"{self.checkpoint_path}; resume with: {self.resume_command}",
        )

    def _resume_path(
        self, resume: str | os.PathLike[str] | None, overwrite: bool
    ) -> pathlib.Path | None:
        """The checkpoint :meth:`fit` continues (``resume`` as documented there), or ``None``
        for a fresh run; refuses a fresh run over a checkpoint unless ``overwrite``."""
        if resume is not None and str(resume) == "auto":
            resume = "latest" if self.checkpoint_path.is_file() else None
        if resume is not None:
            return resolve_checkpoint(resume, self.run_dir)
        if self.checkpoint_path.is_file() and not overwrite:
            raise CheckpointError(
                f"{self.run_dir} already holds a checkpoint ({self.checkpoint_path}); pass "
                "resume='latest' to continue it, overwrite=True to start again, or use a new run_dir"
            )
        return None

    def _setup(self, resume_path: pathlib.Path | None, allow_config_change: bool) -> None:
        """Everything before the first batch: the prepared task, the optimiser and scheduler,
        the sampler, the :class:`TrainState` (restored from ``resume_path``, else fresh with
        seeded RNGs) and, on rank 0, the run folder, ``config.yaml`` and the logger."""
        cfg = self.cfg
        self._prepare_task()
        optimizer, scheduler = self.task.configure_optimizers(cfg)
        if not isinstance(optimizer, torch.optim.Optimizer):
            raise TypeError(
                f"configure_optimizers must return (optimizer, scheduler or None), got {type(optimizer).__name__}"
            )
        self._optimizer, self._scheduler = optimizer, scheduler
        self._sampler = ResumableSampler(
            len(self.train_set),  # type: ignore[arg-type]
            rank=self.dist.rank,
            world_size=self.dist.world_size,
            batch_size=cfg.batch_size,
            shuffle=cfg.shuffle,
            seed=cfg.seed,
            drop_last=cfg.drop_last,
        )
        self._steps_per_epoch = self._sampler.num_samples // self.per_rank_batch
        if resume_path is not None:
            self._state = self._load(resume_path, allow_config_change)
        else:
            self._state = TrainState()
            seed_everything(cfg.seed + self.dist.rank)
        if hasattr(self.task, "on_train_start"):  # before any step, validation or picture
            self.task.on_train_start(self._state.step)
        if self.is_main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            if dataclasses.is_dataclass(self.config) and not isinstance(self.config, type):
                to_yaml(self.config, self.run_dir / "config.yaml")
            self._logger = RunLogger(
                self.run_dir, tensorboard=cfg.tensorboard, purge_step=self._state.step
            )
        barrier()

    def _max_steps_reached(self) -> bool:
        return self.cfg.max_steps is not None and self._state.step >= self.cfg.max_steps

    def _train_loop(self) -> None:
        """Epochs until ``epochs`` or ``max_steps``: ``on_epoch_start`` (re-wrapping DDP when it
        changes which parameters require gradients), the epoch's batches, the epoch's end."""
        state = self._state
        model = self._make_ddp()
        signature = self._grad_signature()
        self.task.train()
        self._params = list(self.task.parameters())
        while state.epoch < self.cfg.epochs and not self._max_steps_reached():
            self._stop_if_requested()
            if hasattr(self.task, "on_epoch_start"):
                self.task.on_epoch_start(state.epoch)
                new_signature = self._grad_signature()
                if new_signature != signature and self.dist.world_size > 1:
                    del model  # drop the old reducer's autograd hooks before re-wrapping
                    gc.collect()
                    model = self._make_ddp()
                signature = new_signature
            self._run_epoch(model)
            if state.batch_in_epoch >= self._steps_per_epoch:  # the epoch is complete
                self._after_epoch()

    def _run_epoch(self, model: nn.Module) -> None:
        """The batches of epoch ``state.epoch`` from ``state.batch_in_epoch`` on, until the
        epoch ends or ``max_steps`` is reached; :meth:`_after_step` after each."""
        state = self._state
        self._sampler.set_epoch(state.epoch, start=state.batch_in_epoch * self.per_rank_batch)
        loader = self._train_loader(state.epoch)
        bar = self._progress(state.epoch, self._steps_per_epoch, state.batch_in_epoch)
        try:
            for batch in loader:
                info = StepInfo(
                    state.epoch,
                    state.step,
                    state.batch_in_epoch,
                    self._steps_per_epoch,
                    self.dist.rank,
                    self.dist.world_size,
                )
                scalars = self._train_step(model, batch, info)
                state.step += 1
                state.batch_in_epoch += 1
                state.window.steps += 1
                if bar is not None:
                    bar.update(1)
                self._after_step(scalars, bar)
                self._stop_if_requested()
                if self._max_steps_reached():
                    break
        finally:
            if bar is not None:
                bar.close()

    # ------------------------------------------------------------------ periodic hooks
    def _after_step(self, scalars: Mapping[str, Any], bar: Any) -> None:
        """The hooks due after a batch, in order: the log row every ``log_every`` steps, the
        non-finite stop, validation every ``val_every_steps`` and a checkpoint every
        ``ckpt_every_steps`` and every ``keep_every_steps``."""
        cfg, state = self.cfg, self._state
        if state.step % cfg.log_every == 0:
            state.train_metrics = self._log_train(state.epoch, bar)
            self._check_collapse(state.train_metrics)
        self._check_nonfinite_stop(scalars)
        if cfg.val_every_steps and state.step % cfg.val_every_steps == 0:
            state.val_metrics = self.validate(state.step, state.epoch) or state.val_metrics
        if (cfg.ckpt_every_steps and state.step % cfg.ckpt_every_steps == 0) or (
            self._keeps_this_step()
        ):
            self._save(self.checkpoint_path)

    def _after_epoch(self) -> None:
        """The hooks due when an epoch is complete, in order: a per-epoch scheduler step,
        validation every ``val_every_epochs`` (unless this step was just validated), the move
        to the next epoch and a checkpoint every ``ckpt_every_epochs``."""
        cfg, state = self.cfg, self._state
        if self._scheduler is not None and cfg.scheduler_interval == "epoch":
            self._scheduler.step()
        if (
            cfg.val_every_epochs
            and (state.epoch + 1) % cfg.val_every_epochs == 0
            and state.last_val_step != state.step
        ):
            state.val_metrics = self.validate(state.step, state.epoch) or state.val_metrics
        state.epoch, state.batch_in_epoch = state.epoch + 1, 0
        if cfg.ckpt_every_epochs and state.epoch % cfg.ckpt_every_epochs == 0:
            self._save(self.checkpoint_path)

    def _finish(self) -> pathlib.Path:
        """The hooks due at the end, each unless already done at this step: the last log row,
        validation and checkpoint; then rank 0 writes ``final.pt``. Returns its path."""
        state = self._state
        last_epoch = max(state.epoch - (state.batch_in_epoch == 0), 0)  # of the last batch
        if state.window.steps:
            state.train_metrics = self._log_train(last_epoch, None)
        if self.val_set is not None and state.last_val_step != state.step:
            state.val_metrics = self.validate(state.step, last_epoch) or state.val_metrics
        self._stop_if_requested()
        if state.last_ckpt_step != state.step:
            self._save(self.checkpoint_path)
        final_path = self.run_dir / "final.pt"
        if self.is_main:
            save_checkpoint(
                final_path,
                {
                    "meta": self._meta(),
                    "config": self._config_dict(),
                    "model": self.task.state_dict(),
                    "epoch": state.epoch,
                    "step": state.step,
                },
            )
        barrier()
        return final_path

    def _progress(self, epoch: int, total: int, initial: int) -> Any:
        if not (self.is_main and self.cfg.progress):
            return None
        from tqdm import tqdm

        return tqdm(
            total=total,
            initial=initial,
            desc=f"epoch {epoch + 1}/{self.cfg.epochs}",
            dynamic_ncols=True,
            leave=False,
        )

    def _log_train(self, epoch: int, bar: Any) -> dict[str, float]:
        """Collective: average the state's log window over ranks, log it on rank 0 at the
        current step (labelled ``epoch``), show it on ``bar``, reset the window.

        Returns:
            The logged row: the window's means, ``lr``, ``img_per_s``, ``nonfinite_skipped``
            and, under ``"16-mixed"``, ``grad_scale``.
        """
        state = self._state
        window = state.window
        window.flush()
        elapsed = max(time.perf_counter() - window.t0, 1e-9)
        gathered = all_gather_object((window.sums, window.count))
        sums: dict[str, float] = {}
        count = 0
        for s, c in gathered:
            count += c
            for k, v in s.items():
                sums[k] = sums.get(k, 0.0) + v
        metrics = {k: v / max(count, 1) for k, v in sums.items()}
        metrics["lr"] = float(self._optimizer.param_groups[0]["lr"])
        metrics["img_per_s"] = window.steps * self.cfg.batch_size / elapsed
        metrics["nonfinite_skipped"] = float(state.nonfinite_total)
        if self._scaler is not None:
            metrics["grad_scale"] = float(self._scaler.get_scale())
        if self.is_main and self._logger is not None:
            self._logger.log("train", state.step, epoch, metrics)
        if bar is not None:
            shown = {
                k: f"{v:.4g}" for k, v in metrics.items() if k not in ("lr", "nonfinite_skipped")
            }
            bar.set_postfix(shown, refresh=True)
        state.window = _Window()
        return metrics
