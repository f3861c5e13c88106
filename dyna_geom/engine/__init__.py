"""The generic training loop: DDP, checkpoints, logs, pictures; it knows nothing of depth.

Written once so that no recipe carries its own loop. It imports no domain module (``nn``,
``objective``, ``losses``, ``metrics``, ``data``, the geometry, :mod:`dyna_geom.selfsup`): it
knows tasks through the :class:`TrainingTask` protocol. A user (the depth application
:mod:`dyna_geom.selfsup`, or a test's toy task) provides

- a config: dataclasses (with a :class:`TrainerConfig` nested, e.g. as ``cfg.train``), presets
  registered with :func:`register_preset`, overrides applied with :func:`apply_overrides`;
- a *task*: an ``nn.Module`` with ``training_step(batch, step_info) -> (loss, terms)`` and
  ``configure_optimizers(cfg) -> (optimizer, scheduler | None)``, plus optional
  ``on_epoch_start``, ``validation_step``, ``evaluate`` and ``make_picture`` hooks
  (:class:`TrainingTask`);

and calls ``Trainer(task, train_set, val_set, cfg.train, run_dir, config=cfg,
preset=name).fit(resume=...)``. Modules:

- :mod:`.config`      typed dataclass configs: YAML, overrides, presets, fingerprints
- :mod:`.checkpoint`  atomic verified checkpoints, RNG state capture/restore
- :mod:`.sampler`     resumable seeded sharded sampler
- :mod:`.distributed` torchrun setup, rank helpers, reductions, SyncBatchNorm
- :mod:`.trainer`     the loop
- :mod:`.memory`      the C allocator's reuse of freed host memory (CPU steps)
- :mod:`.logging`     CSV (+ TensorBoard when installed)
- :mod:`.visualize`   colour maps, labelled tiles and panel grids, a depth scale bar, PNG
- :mod:`.plots`       line charts drawn with OpenCV (axes, ticks, legend)
- :mod:`.safeio`      atomic writes whose failures are one line (:class:`WriteError`)
- :mod:`.runlock`     one run folder, one training (``train.lock``)
- :mod:`.signals`     SIGTERM and Ctrl-C as a clean stop (:class:`StopRequested`)
"""

from .checkpoint import (
    CheckpointError,
    capture_rng_state,
    load_checkpoint,
    resolve_checkpoint,
    restore_rng_state,
    save_checkpoint,
)
from .config import (
    ConfigError,
    PresetRegistry,
    apply_overrides,
    config_diff,
    config_fingerprint,
    from_dict,
    from_yaml,
    get_preset,
    list_presets,
    register_preset,
    to_dict,
    to_yaml,
    upgrade_dict,
)
from .distributed import (
    DistInfo,
    all_reduce_mean,
    barrier,
    get_rank,
    get_world_size,
    init_distributed,
    is_main_process,
    maybe_sync_batchnorm,
    per_rank_batch,
    rank_zero_only,
    teardown_distributed,
)
from .logging import CSVLogger, RunLogger
from .plots import line_chart
from .runlock import RunLockedError, run_lock
from .safeio import WriteError, atomic_file, ensure_writable_dir
from .sampler import ResumableSampler
from .signals import StopRequested, stop_signals
from .trainer import (
    FitResult,
    NonFiniteLossError,
    StepInfo,
    Trainer,
    TrainerConfig,
    TrainingCollapsedError,
    TrainingTask,
    move_to_device,
    seed_everything,
)
from .visualize import (
    PanelGrid,
    colorize,
    colorize_depth,
    colorize_error,
    colorize_mask,
    colorize_motion,
    depth_scale_bar,
    image_to_rgb,
    panel_grid,
    save_png,
    tile,
)

__all__ = [
    "CheckpointError",
    "capture_rng_state",
    "load_checkpoint",
    "resolve_checkpoint",
    "restore_rng_state",
    "save_checkpoint",
    "ConfigError",
    "PresetRegistry",
    "apply_overrides",
    "config_diff",
    "config_fingerprint",
    "from_dict",
    "from_yaml",
    "upgrade_dict",
    "get_preset",
    "list_presets",
    "register_preset",
    "to_dict",
    "to_yaml",
    "DistInfo",
    "all_reduce_mean",
    "barrier",
    "get_rank",
    "get_world_size",
    "init_distributed",
    "is_main_process",
    "maybe_sync_batchnorm",
    "per_rank_batch",
    "rank_zero_only",
    "teardown_distributed",
    "CSVLogger",
    "RunLogger",
    "ResumableSampler",
    "FitResult",
    "NonFiniteLossError",
    "TrainingCollapsedError",
    "StepInfo",
    "Trainer",
    "TrainerConfig",
    "TrainingTask",
    "move_to_device",
    "seed_everything",
    "colorize",
    "colorize_depth",
    "colorize_error",
    "colorize_mask",
    "colorize_motion",
    "image_to_rgb",
    "save_png",
    "tile",
    "PanelGrid",
    "panel_grid",
    "depth_scale_bar",
    "line_chart",
    "RunLockedError",
    "run_lock",
    "WriteError",
    "atomic_file",
    "ensure_writable_dir",
    "StopRequested",
    "stop_signals",
]
