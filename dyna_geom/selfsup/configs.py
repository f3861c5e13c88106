"""The settings both recipes share: the common model fields, data, loss and evaluation, and
the budgets of their ``cpu`` and ``smoke`` presets.

A recipe nests them in its config as ``cfg.data``, ``cfg.loss`` and ``cfg.eval``, next to its own
``cfg.model``, the task's ``cfg.task`` (:class:`~dyna_geom.selfsup.task.TaskConfig`) and the
loop's ``cfg.train`` (:class:`~dyna_geom.engine.TrainerConfig`).
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any, ClassVar, Literal

from dyna_geom.engine.trainer import TrainerConfig
from dyna_geom.losses.gates import GroundHeight
from dyna_geom.models.config import DepthModelConfig
from dyna_geom.objective import LossWeights, SelfSupervisedObjective
from dyna_geom.selfsup.task_config import (
    AlignmentConfig,
    OptimConfig,
    ScheduleConfig,
)

__all__ = [
    "DataConfig",
    "DepthModelConfig",
    "LossConfig",
    "EvalConfig",
    "cpu_budget",
    "cpu_widths",
    "cpu_optim",
    "cpu_schedule",
    "cpu_alignment",
    "cpu_two_view",
    "CPU_TWO_VIEW_INIT_DEPTH",
    "cityscapes_data",
    "smoke_budget",
]


@dataclass
class DataConfig:
    """Which data to train and evaluate on.

    Attributes:
        dataset: ``"synthetic"`` (built in, the default), ``"kitti"`` or ``"cityscapes"``.
        root: dataset folder (KITTI raw / Cityscapes); unused for the synthetic scenes.
        height, width: network input size, multiples of 32 (validation, test, prediction).
        train_height, train_width: the training clips' size, multiples of 32 (``None``: the
            network input size). Larger renders of the same scenes give more pixels per step;
            the fully convolutional networks then still run at ``height x width``.
        frame_ids: training frames, target first (paper: ``(0, -1, 1)``).
        test_frame_ids: frames at test time (paper: ``(0, -1)``; ``(0, -1, 1)`` optional).
        train_split, val_split, test_split: split files (KITTI: ``folder frame side`` lines;
            Cityscapes: split names); ignored for the synthetic scenes.
        train_length, val_length, test_length: synthetic split sizes.
        seed: the synthetic world's seed.
        augment: frame-consistent flip + colour jitter during training.
        cache: keep rendered synthetic items in memory.
        gt: KITTI ground truth for evaluation: ``"velodyne"`` (eigen) or ``"improved"``
            (eigen_benchmark).
        pose_height, pose_width: the size of the frames each item's two-view pose
            (``task.pose_source="two_view"``, :func:`~dyna_geom.epipolar.metric_two_view_pose`)
            is computed from, in the dataset (synthetic: a render of its own); ``None``: no
            two-view pose. Not multiples of 32: no network sees them.
        camera_height: the camera's height above the road in metres (KITTI: 1.65), the
            two-view pose's length where the items carry no height of their own (the
            synthetic items carry theirs) and the scale of metric depth at test time.
    """

    #: Options removed after their study measured them worse (docs/studies/earlier-presets.md
    #: keeps the rows).
    REMOVED_KEYS: ClassVar[dict[str, tuple[Any, str]]] = {
        "train_crop_width": (
            None,
            "training crops were not adopted (1.7-1.8x faster, not better, docs/studies/earlier-presets.md); "
            "dyna_geom.data.transforms.RandomWidthCrop remains for your own loaders",
        ),
    }

    dataset: Literal["synthetic", "kitti", "cityscapes"] = "synthetic"
    root: str | None = None
    height: int = 192
    width: int = 640
    train_height: int | None = None
    train_width: int | None = None
    frame_ids: tuple[int, ...] = (0, -1, 1)
    test_frame_ids: tuple[int, ...] = (0, -1)
    train_split: str | None = None
    val_split: str | None = None
    test_split: str | None = None
    train_length: int = 2000
    val_length: int = 100
    test_length: int = 200
    seed: int = 0
    augment: bool = True
    cache: bool = True
    gt: Literal["velodyne", "improved"] = "velodyne"
    pose_height: int | None = None
    pose_width: int | None = None
    camera_height: float = 1.65

    def __post_init__(self) -> None:
        for name in ("pose_height", "pose_width"):
            value = getattr(self, name)
            if value is not None and value <= 0:
                raise ValueError(f"data.{name} must be positive, got {value}")
        if not self.camera_height > 0:
            raise ValueError(f"data.camera_height must be > 0, got {self.camera_height}")
        if self.height % 32 or self.width % 32 or self.height <= 0 or self.width <= 0:
            raise ValueError(
                f"data.height and data.width must be positive multiples of 32, got "
                f"{self.height}x{self.width}"
            )
        for name in ("train_height", "train_width"):
            value = getattr(self, name)
            if value is not None and (value <= 0 or value % 32):
                raise ValueError(f"data.{name} must be a positive multiple of 32, got {value}")
        for name in ("frame_ids", "test_frame_ids"):
            ids = tuple(getattr(self, name))
            if not ids or ids[0] != 0 or len(set(ids)) != len(ids):
                raise ValueError(f"data.{name} must start with 0 and be distinct, got {ids}")
        if len(self.frame_ids) < 2:
            raise ValueError(
                f"data.frame_ids needs at least one source frame, got {self.frame_ids}"
            )

    def size(self, split: str) -> tuple[int, int]:
        """``(height, width)`` of ``split``'s items: the training size for ``"train"``."""
        if split == "train":
            return (self.train_height or self.height, self.train_width or self.width)
        return (self.height, self.width)

    def pose_size(self) -> tuple[int, int] | None:
        """``(pose_height, pose_width)``, or ``None`` without a two-view pose (neither set)."""
        if (self.pose_height is None) != (self.pose_width is None):
            raise ValueError(
                "data.pose_height and data.pose_width must be set together, got "
                f"{self.pose_height} and {self.pose_width}"
            )
        if self.pose_height is None or self.pose_width is None:
            return None
        return (self.pose_height, self.pose_width)

    def check_paths(self) -> None:
        """Raise (one line) unless the dataset's files can be found: run before any work."""
        if self.dataset == "synthetic":
            return
        if self.root is None:
            raise ValueError(f"data.root is required for data.dataset={self.dataset!r}")
        if not Path(self.root).is_dir():
            raise ValueError(f"data.root {self.root!r} does not exist or is not a folder")


def _objective_default(name: str) -> Any:
    """The default of ``SelfSupervisedObjective(name=...)``: the layer's own, not restated."""
    return inspect.signature(SelfSupervisedObjective).parameters[name].default


@dataclass(frozen=True)
class LossConfig(LossWeights):
    """The objective (paper section III-D): the term weights of
    :class:`~dyna_geom.objective.LossWeights` (inherited, with their defaults, the paper's) and
    the settings of :class:`~dyna_geom.objective.SelfSupervisedObjective` (defaults read from
    its signature). :func:`~dyna_geom.selfsup.builders.build_objective` builds the objective
    from it.

    Attributes:
        photometric, motion_smoothness, depth_smoothness, sparsity: the weights
            ``{1, 0.01, 0.001, 0.01}`` (:class:`~dyna_geom.objective.LossWeights`).
        ground_contact, feature_metric: beyond the paper, 0 by default: the ground-contact
            term of gated pixels and the feature-metric term (Shu et al.; with a weight above
            0 the task trains a :class:`~dyna_geom.nn.FeatureAutoencoder` of
            ``model.feature_channels`` for it).
        below_ground: beyond the paper, 0 by default: the below-ground term of every pixel
            (:func:`~dyna_geom.losses.below_ground_loss`).
        automask: Monodepth2's auto-mask (the "Mask" ablation of Table IV; ``use_automask``).
        validity: mask samples outside the source image / behind the camera
            (``use_validity``).
        alpha: SSIM weight of the photometric error (0.85).
        smoothness: ``"monodepth2"``, the paper's ``"squared"`` form or, beyond the paper,
            ``"second_order"`` (:func:`~dyna_geom.losses.second_order_smoothness`).
        pyramid_levels: coarser image levels the photometric term is also evaluated on
            (``pyramid_levels`` of :func:`~dyna_geom.objective.self_supervised_objective`).
        below_ground_margin: the ground plane's relative tolerance in the below-ground term
            (``below_ground`` weight, beyond the paper: Dynamo-Depth's ground prior).
        below_ground_height: how the below-ground term finds the camera height, ``"bottom"``
            (the bottom rows) or ``"mode"`` (the height most pixels below the horizon share).

    Example:
        >>> LossConfig(photometric=2.0).weights()
        LossWeights(photometric=2.0, motion_smoothness=0.01, depth_smoothness=0.001, sparsity=0.01, ground_contact=0.0, feature_metric=0.0, below_ground=0.0)
    """

    automask: bool = _objective_default("use_automask")
    validity: bool = _objective_default("use_validity")
    alpha: float = _objective_default("alpha")
    smoothness: Literal["monodepth2", "squared", "second_order"] = _objective_default("smoothness")
    pyramid_levels: int = _objective_default("pyramid_levels")
    below_ground_margin: float = _objective_default("below_ground_margin")
    below_ground_height: GroundHeight = _objective_default("below_ground_height")

    def weights(self) -> LossWeights:
        """The four weights as a plain :class:`~dyna_geom.objective.LossWeights`."""
        return LossWeights(**{f.name: getattr(self, f.name) for f in fields(LossWeights)})


@dataclass
class EvalConfig:
    """The evaluation protocol (see :class:`~dyna_geom.metrics.DepthEvaluator`): the one
    definition of the evaluation range, used by the test evaluation and by the task's
    validation metrics (:func:`~dyna_geom.selfsup.builders.build_evaluator`).

    Attributes:
        protocol: ``"none"`` (synthetic: every valid pixel), ``"eigen"``, ``"eigen_benchmark"``
            or ``"cityscapes"``.
        median_scaling: per-image median scaling (self-supervised monocular models).
        min_depth, max_depth: the GT range and prediction caps (1e-3, 80).
        batch_size: evaluation batch size.
    """

    protocol: Literal["none", "eigen", "eigen_benchmark", "cityscapes"] = "none"
    median_scaling: bool = True
    min_depth: float = 1e-3
    max_depth: float = 80.0
    batch_size: int = 8


def cpu_budget() -> tuple[DataConfig, TrainerConfig, EvalConfig]:
    """Data, loop and evaluation settings of the CPU main job, shared by both recipes so that
    the baseline and Dyna-DepthFormer get the same budget (2 cores, <= 20 minutes).

    64x224 frames, 1000 cached training clips (rendered once, ~30 s), no augmentation (the
    procedural world is already varied; the jitter cost more than a training step), batch 4,
    1500 steps of Adam with clipping at norm 10.
    """
    data = DataConfig(
        height=64, width=224, train_length=1000, val_length=16, test_length=200, augment=False
    )
    train = TrainerConfig(
        epochs=100,
        max_steps=1500,
        batch_size=4,
        grad_clip_norm=10.0,
        val_every_steps=500,
        val_every_epochs=0,
        ckpt_every_steps=250,
        ckpt_every_epochs=0,
        picture_items=2,
    )
    return data, train, EvalConfig(batch_size=8)


def cpu_widths() -> dict[str, Any]:
    """The network widths of both recipes' ``cpu`` presets (fields of
    :class:`~dyna_geom.models.DepthModelConfig`): depth and pose encoders at half width (32),
    a half-width HR-Depth decoder, and the pose head's forward-motion prior (translation
    ``(0, 0, -0.02)``), without which a pose network trained from scratch settled on a sideways
    motion (docs/studies/earlier-presets.md).

    Example:
        >>> DepthModelConfig(**cpu_widths()).decoder_channels
        (8, 16, 32, 64, 128)
    """
    return {
        "encoder_width": 32,
        "pose_width": 32,
        "decoder_channels": (8, 16, 32, 64, 128),
        "pose_init_translation": (0.0, 0.0, -0.02),
    }


def cpu_optim() -> OptimConfig:
    """The optimiser of both recipes' ``cpu`` presets (``task.optim``): Adam at 5e-4, dropped
    x0.1 for the sixth epoch (the paper's 15-of-25 drop in miniature)."""
    return OptimConfig(lr=5e-4, lr_drop_epoch=5)


def cpu_schedule(max_steps: int, motion_start_step: int = 0) -> ScheduleConfig:
    """The schedule of both recipes' ``cpu`` presets (``task.schedule``): the pose alignment
    refines the rotation only for the first fifth of the ``max_steps``, the pose network is
    never frozen, and the motion field (where there is one) joins at ``motion_start_step``."""
    return ScheduleConfig(
        motion_start_step=motion_start_step,
        rotation_only_steps=max_steps // 5,
        freeze_pose_epoch=None,
    )


def cpu_alignment() -> AlignmentConfig:
    """The photometric pose alignment of both recipes' ``cpu`` presets (``task.alignment``,
    see :class:`~dyna_geom.selfsup.task_config.AlignmentConfig`): every training step refines
    the pose network's pose by :func:`~dyna_geom.alignment.align_pose` on the current depth,
    the rotation and the speed along the network's direction (``"speed"``; the rotation only
    during :func:`cpu_schedule`'s first phase); test time refines it too. See
    docs/alignment.md."""
    return AlignmentConfig(train=True, test=True, translation="speed")


#: The depth the ``cpu_two_view`` presets' decoders start at (``model.init_depth``, metres).
#: With a given metric pose the untrained decoder's 0.2 m sends the first warps off the image
#: and the auto-mask keeps few pixels (docs/alignment.md, "Which pose").
CPU_TWO_VIEW_INIT_DEPTH = 8.0


def cpu_two_view(cfg: Any, run_dir: str) -> Any:
    """A recipe's ``cpu`` config made its ``cpu_two_view`` preset (both recipes): the pose from
    geometry (``task.pose_source="two_view"``, :mod:`dyna_geom.epipolar`) computed in the
    dataset from 128x448 renders of the same clips, the length from the camera height; no
    alignment (the pose is given; where the geometry flags a pair, the pose network, which
    learned toward the geometry's poses, stands in as it is); the depth decoder started at
    :data:`CPU_TWO_VIEW_INIT_DEPTH`; the below-ground term at weight 1 (``loss.below_ground``,
    :func:`~dyna_geom.losses.below_ground_loss`: with a pose that does not bend to them, cars
    that drive with the camera would teach the depth holes); from step 500 the beyond-road
    gate (``task.gate.kind="beyond_road"``, :func:`~dyna_geom.epipolar.beyond_road`: the
    pixels the two-view flow places beyond the road, what drives with the camera) with the
    ground-contact term at 0.1 (``loss.ground_contact``), which pulls them to their foot; a
    run whose ``counted`` share collapses stops with a one-line error (``train.collapse_key``,
    :class:`~dyna_geom.engine.TrainerConfig`). See docs/alignment.md, "Which pose", and
    docs/studies/pose-from-geometry.md.

    Args:
        cfg: the recipe's ``cpu`` config (changed in place).
        run_dir: the preset's run folder.

    Returns:
        ``cfg``.
    """
    cfg.preset, cfg.run_dir = "cpu_two_view", run_dir
    cfg.data = replace(cfg.data, pose_height=128, pose_width=448)
    alignment = replace(cfg.task.alignment, train=False, test=False)
    gate = replace(cfg.task.gate, kind="beyond_road", start_step=500)
    cfg.task = replace(cfg.task, pose_source="two_view", alignment=alignment, gate=gate)
    cfg.model.init_depth = CPU_TWO_VIEW_INIT_DEPTH
    cfg.loss = replace(cfg.loss, below_ground=1.0, ground_contact=0.1)
    cfg.train = replace(cfg.train, collapse_key="counted")
    return cfg


def cityscapes_data(test_frame_ids: tuple[int, ...]) -> DataConfig:
    """The data of both recipes' ``paper_cityscapes`` presets: Cityscapes at 192x512, frames
    ``(0, -1, 1)`` in training, the recipe's own ``test_frame_ids``, the standard splits
    (``data.root`` still required)."""
    return DataConfig(
        dataset="cityscapes",
        height=192,
        width=512,
        frame_ids=(0, -1, 1),
        test_frame_ids=test_frame_ids,
        train_split="train",
        val_split="val",
        test_split="test",
    )


def smoke_budget() -> tuple[DataConfig, TrainerConfig, EvalConfig]:
    """Tiny settings for tests (a few steps on 64x96 images, < 1 minute)."""
    data = DataConfig(height=64, width=96, train_length=8, val_length=2, test_length=4)
    train = TrainerConfig(
        epochs=1,
        max_steps=3,
        batch_size=2,
        val_every_steps=None,
        val_every_epochs=1,
        ckpt_every_epochs=1,
        progress=False,
        picture_items=1,
    )
    return data, train, EvalConfig(batch_size=2)
