"""What a recipe is and how a trained one is loaded back: :class:`RecipeSpec`, :func:`load_task`.

The command line (:mod:`dyna_geom.selfsup.cli`) imports it; it imports nothing of the command
line, of :mod:`~dyna_geom.selfsup.predict` or of :mod:`~dyna_geom.selfsup.export`.

Example:
    >>> import tempfile
    >>> from pathlib import Path
    >>> run = Path(tempfile.mkdtemp())
    >>> (run / "final.pt").touch()
    >>> resolve_model_file(str(run)) == run / "final.pt"
    True
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dyna_geom.engine.checkpoint import CheckpointError, load_checkpoint
from dyna_geom.engine.config import PresetRegistry, apply_overrides, from_dict
from dyna_geom.models import DepthNet
from dyna_geom.nn import FeatureAutoencoder
from dyna_geom.selfsup.builders import build_evaluator, build_motion_net, build_objective
from dyna_geom.selfsup.task import SelfSupervisedDepthTask, check_lr_schedule

__all__ = [
    "RecipeSpec",
    "DepthNetFactory",
    "build_task",
    "load_task",
    "load_weights",
    "resolve_model_file",
]

#: ``(cfg.model, min_depth, max_depth) -> DepthNet``: how a recipe makes its depth network
#: (:class:`~dyna_geom.models.DynaDepthNet`, :class:`~dyna_geom.models.SingleFrameDepthNet`).
DepthNetFactory = Callable[[Any, float, float], DepthNet]


@dataclass
class RecipeSpec:
    """What a recipe hands to :func:`~dyna_geom.selfsup.cli.main`.

    Attributes:
        name: the recipe's name (run folders, messages).
        config_cls: its top-level config dataclass, with fields ``preset``, ``run_dir``,
            ``model``, ``data``, ``task``, ``loss``, ``train`` (a ``TrainerConfig``) and ``eval``.
        presets: its preset registry.
        default_preset: the preset of the main job.
        build_task: ``cfg -> SelfSupervisedDepthTask``.
    """

    name: str
    config_cls: type
    presets: PresetRegistry
    default_preset: str
    build_task: Callable[[Any], SelfSupervisedDepthTask]


def build_task(cfg: Any, depth_net: DepthNetFactory) -> SelfSupervisedDepthTask:
    """The task of a recipe's config, the one assembly both recipes share.

    ``depth_net(cfg.model, cfg.task.min_depth, cfg.task.max_depth)``, the pose and motion-field
    network of ``cfg.model`` (:func:`~dyna_geom.selfsup.builders.build_motion_net`), the
    objective of ``cfg.loss`` (the motion terms on with ``cfg.task.use_motion``), the frames of
    ``cfg.data`` and the validation metrics of ``cfg.eval``.

    Args:
        cfg: a recipe config (fields ``model``, ``data``, ``task``, ``loss``, ``eval``).
        depth_net: the recipe's depth network class or factory.

    Returns:
        The untrained :class:`~dyna_geom.selfsup.SelfSupervisedDepthTask`.
    """
    if hasattr(cfg, "train"):
        check_lr_schedule(cfg.task.optim, cfg.train)
    if cfg.task.pose_source == "two_view" and cfg.data.pose_size() is None:
        raise ValueError(
            "task.pose_source='two_view' needs data.pose_height and data.pose_width (the "
            "frames the dataset computes each clip's pose from)"
        )
    task = SelfSupervisedDepthTask(
        depth_net(cfg.model, cfg.task.min_depth, cfg.task.max_depth),
        build_motion_net(cfg.model),
        build_objective(cfg.loss, cfg.task.use_motion),
        cfg.task,
        cfg.data.frame_ids,
        cfg.data.test_frame_ids,
        evaluator=functools.partial(build_evaluator, cfg.eval),
        feature_net=_feature_net(cfg),
    )
    task.camera_height = cfg.data.camera_height
    return task


def _feature_net(cfg: Any) -> FeatureAutoencoder | None:
    """The feature autoencoder of ``loss.feature_metric > 0`` (``model.feature_channels``
    features; ``None`` at weight 0)."""
    if not cfg.loss.feature_metric:
        return None
    return FeatureAutoencoder(cfg.model.feature_channels)


def resolve_model_file(checkpoint: str) -> Path:
    """A run folder (its ``final.pt``, else ``checkpoints/latest.pt``) or a file path."""
    p = Path(checkpoint)
    if p.is_dir():
        for cand in (p / "final.pt", p / "checkpoints" / "latest.pt"):
            if cand.is_file():
                return cand
        raise FileNotFoundError(f"checkpoint: no final.pt or checkpoints/latest.pt in {p}")
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint not found: {p}")
    return p


def load_task(
    spec: RecipeSpec, checkpoint: str, overrides: Sequence[str] = ()
) -> tuple[SelfSupervisedDepthTask, Any]:
    """Rebuild the task from the config stored in a checkpoint and load its weights and its
    step (so it predicts at the schedule it was saved at,
    :func:`~dyna_geom.selfsup.schedule.schedule_at`)."""
    path = resolve_model_file(checkpoint)
    try:  # verified read: a corrupt or truncated file is refused, naming the path
        state = load_checkpoint(path, weights_only=False)
    except CheckpointError as err:
        raise ValueError(str(err)) from None
    if not isinstance(state, dict) or "model" not in state or "config" not in state:
        raise ValueError(f"checkpoint {path} is not a {spec.name} model file (no 'model'/'config')")
    stored: Any = from_dict(spec.config_cls, state["config"], upgrade=True)  # older keys too
    cfg: Any = apply_overrides(stored, list(overrides))
    task = spec.build_task(cfg)
    load_weights(task, state, str(path), spec.name, overrides)
    return task, cfg


def load_weights(
    task: SelfSupervisedDepthTask,
    state: Mapping[str, Any],
    path: str,
    name: str,
    overrides: Sequence[str] = (),
) -> None:
    """Load a model file's weights (every key, or a one-line ``ValueError`` naming ``path`` and
    the ``name`` of the model) and its step (so the task runs at the schedule it was saved at,
    :func:`~dyna_geom.selfsup.schedule.schedule_at`); the task is left in eval mode.

    A weight whose shape differs from the model's (an override such as ``model.num_heads=4``
    that changes the network) is a ``ValueError`` naming the key, both shapes and the
    ``overrides`` the model was built with, before any weight is copied."""
    _check_shapes(task, state["model"], path, name, overrides)
    missing, unexpected = task.load_state_dict(state["model"], strict=False)
    if missing or unexpected:
        raise ValueError(
            f"checkpoint {path} does not match the {name} model of its config: "
            f"{len(missing)} missing and {len(unexpected)} unexpected keys (e.g. {(missing + unexpected)[:3]})"
        )
    task.step = int(state.get("step", 0))
    task.eval()


def _check_shapes(
    task: SelfSupervisedDepthTask,
    weights: Mapping[str, Any],
    path: str,
    name: str,
    overrides: Sequence[str],
) -> None:
    """Refuse, in one line, a model file whose weights do not fit ``task``'s shapes
    (``load_state_dict`` would raise a multi-line ``RuntimeError``)."""
    own = task.state_dict()
    wrong = [
        (key, tuple(value.shape), tuple(own[key].shape))
        for key, value in weights.items()
        if key in own and hasattr(value, "shape") and tuple(value.shape) != tuple(own[key].shape)
    ]
    if not wrong:
        return
    key, stored, built = wrong[0]
    more = f", and {len(wrong) - 1} more weights" if len(wrong) > 1 else ""
    shapes = f"{key} is {list(stored)} in the checkpoint, {list(built)} in the model{more}"
    if not overrides:
        raise ValueError(f"checkpoint {path} does not fit the {name} model of its config: {shapes}")
    named = [o for o in overrides if o.split("=", 1)[0].startswith("model.")] or list(overrides)
    raise ValueError(
        f"checkpoint {path} does not fit the {name} model: the override {' '.join(named)} "
        f"changes the network's shape ({shapes}); leave it out, or train a run with it"
    )
