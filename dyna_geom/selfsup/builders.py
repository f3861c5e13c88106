"""From the shared settings to the objects: the dataset of a split, the objective, the pose
network and the evaluator (:mod:`dyna_geom.selfsup.configs` holds the settings)."""

from __future__ import annotations

from dataclasses import replace
from typing import Any, Literal

from torch.utils.data import Dataset

from dyna_geom.data import CityscapesSequences, KITTIRaw, SyntheticScenes
from dyna_geom.metrics import DepthEvaluator
from dyna_geom.nn import MotionNet
from dyna_geom.objective import SelfSupervisedObjective
from dyna_geom.selfsup.configs import DataConfig, DepthModelConfig, EvalConfig, LossConfig

__all__ = [
    "build_dataset",
    "build_evaluator",
    "build_motion_net",
    "build_objective",
]


def build_evaluator(cfg: EvalConfig) -> DepthEvaluator:
    """A fresh :class:`~dyna_geom.metrics.DepthEvaluator` of the protocol ``cfg`` (test
    evaluation and the task's validation metrics both use it).

    Example:
        >>> build_evaluator(EvalConfig(max_depth=50.0)).max_depth
        50.0
    """
    return DepthEvaluator(
        protocol=cfg.protocol,
        median_scaling=cfg.median_scaling,
        min_depth=cfg.min_depth,
        max_depth=cfg.max_depth,
    )


def build_dataset(data: DataConfig, split: Literal["train", "val", "test"]) -> Dataset[Any]:
    """The dataset of ``split`` with the frames of that split (test: ``test_frame_ids``)."""
    data.check_paths()
    frame_ids = data.test_frame_ids if split == "test" else data.frame_ids
    augment = data.augment and split == "train"
    height, width = data.size(split)
    if data.dataset == "synthetic":
        length = {"train": data.train_length, "val": data.val_length, "test": data.test_length}[
            split
        ]
        return SyntheticScenes(
            split,
            height=height,
            width=width,
            frame_ids=frame_ids,
            seed=data.seed,
            length=length,
            augment=augment,
            cache=data.cache,
            pose_size=data.pose_size(),
        )
    if data.pose_size() is not None:
        raise ValueError(
            f"data.pose_height/data.pose_width: the two-view pose is computed in the synthetic "
            f"scenes' dataset only, not yet in {data.dataset!r}'s (docs/alignment.md)"
        )
    split_spec = {"train": data.train_split, "val": data.val_split, "test": data.test_split}[split]
    if split_spec is None:
        raise ValueError(f"data.{split}_split is required for data.dataset={data.dataset!r}")
    root = str(data.root)
    if data.dataset == "kitti":
        return KITTIRaw(
            root,
            split_spec,
            height=height,
            width=width,
            frame_ids=frame_ids,
            gt=data.gt if split == "test" else None,
            augment=augment,
            # test: native-resolution GT (the protocol resizes the prediction to it) and no
            # dropped frames (a missing neighbour repeats the target, counted by the loader)
            native_gt=split == "test",
            missing_frame_policy="repeat" if split == "test" else "skip",
        )
    return CityscapesSequences(
        root,
        split_spec,
        height=height,
        width=width,
        frame_ids=frame_ids,
        augment=augment,
    )


def build_objective(loss: LossConfig, use_motion: bool) -> SelfSupervisedObjective:
    """The objective of :mod:`dyna_geom.objective` from a :class:`LossConfig` (without the
    motion field, its two terms get weight 0).

    Example:
        >>> build_objective(LossConfig(), use_motion=False).weights.sparsity
        0.0
    """
    weights = loss.weights()
    if not use_motion:
        weights = replace(weights, motion_smoothness=0.0, sparsity=0.0)
    return SelfSupervisedObjective(
        weights,
        use_automask=loss.automask,
        use_validity=loss.validity,
        alpha=loss.alpha,
        smoothness=loss.smoothness,
        pyramid_levels=loss.pyramid_levels,
        below_ground_margin=loss.below_ground_margin,
        below_ground_height=loss.below_ground_height,
    )


def build_motion_net(m: DepthModelConfig) -> MotionNet:
    """The pose (and motion-field) network from a recipe's model config (the pair encoder, the
    pose head's scales and prior, memory-lean refinement).

    Example:
        >>> net = build_motion_net(DepthModelConfig(pose_width=8, checkpoint_refinement=True))
        >>> net.checkpoint_refinement
        True
    """
    return MotionNet(
        m.pose_layers,
        weights=m.pose_weights,
        width=m.pose_width,
        pose_scale=m.pose_scale,
        init_translation=m.pose_init_translation,
        motion_scale=m.motion_scale,
        field_scaling=m.motion_field_scaling,
        checkpoint_refinement=m.checkpoint_refinement,
    )
