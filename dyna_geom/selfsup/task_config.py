"""The depth task's settings: :class:`TaskConfig` and its three groups.

A recipe nests them as ``cfg.task``: the depth range, the motion field and the ladder's two
diagnostic switches at the top, then ``cfg.task.optim`` (:class:`OptimConfig`),
``cfg.task.schedule`` (:class:`ScheduleConfig`) and ``cfg.task.alignment``
(:class:`AlignmentConfig`). Defaults are the paper's.

The flat keys of earlier versions (``task.lr``, ``task.pose_alignment``, ...) are listed in
:attr:`TaskConfig.MOVED_KEYS`: on the command line or in a YAML file they are a one-line error
naming the new key, and checkpoints written with them still load
(:func:`~dyna_geom.engine.config.upgrade_dict`).

Example:
    >>> cfg = TaskConfig(optim=OptimConfig(lr=5e-4), alignment=AlignmentConfig(train=True))
    >>> cfg.optim.lr, cfg.alignment.train, cfg.schedule.motion_start_step
    (0.0005, True, 0)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

from dyna_geom.losses.gates import GroundHeight

__all__ = ["OptimConfig", "ScheduleConfig", "AlignmentConfig", "GateConfig", "TaskConfig"]


@dataclass
class OptimConfig:
    """The optimiser (``cfg.task.optim``): Adam and its learning-rate schedule, by default the
    paper's one drop.

    Attributes:
        lr: Adam learning rate (2e-4), the peak of a ``"cosine"`` schedule.
        betas: Adam betas (0.9, 0.999).
        weight_decay: Adam weight decay (0).
        schedule: ``"drop"`` (the paper: ``lr`` until ``lr_drop_epoch``, then
            ``lr * lr_drop_factor``) or ``"cosine"`` (beyond the paper,
            :func:`~dyna_geom.engine.optim.warmup_cosine`: a linear warm-up over
            ``warmup_steps``, then a half cosine to ``lr * lr_drop_factor`` at
            ``train.max_steps``; needs ``train.max_steps`` and
            ``train.scheduler_interval=step``).
        warmup_steps: the ``"cosine"`` schedule's warm-up steps (0).
        lr_drop_epoch: the epoch at which the ``"drop"`` schedule drops (15).
        lr_drop_factor: the factor of that drop, and the ``"cosine"`` schedule's last
            learning rate over its peak (0.1: 2e-4 -> 2e-5).
    """

    lr: float = 2e-4
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 0.0
    schedule: Literal["drop", "cosine"] = "drop"
    warmup_steps: int = 0
    lr_drop_epoch: int = 15
    lr_drop_factor: float = 0.1

    def __post_init__(self) -> None:
        if self.lr <= 0:
            raise ValueError(f"task.optim.lr must be > 0, got {self.lr}")
        if self.warmup_steps < 0 or (self.warmup_steps and self.schedule != "cosine"):
            raise ValueError(
                f"task.optim.warmup_steps must be >= 0 and needs task.optim.schedule=cosine, "
                f"got {self.warmup_steps} with schedule={self.schedule!r}"
            )


@dataclass
class ScheduleConfig:
    """What changes with the step (``cfg.task.schedule``), read through
    :func:`~dyna_geom.selfsup.schedule.schedule_at` and the epoch hook.

    Attributes:
        motion_start_step: train rigid-only (no motion field) for this many steps first
            (0 = the paper: motion from the start). A staged schedule keeps the motion field
            from explaining the static world before the depth has any structure.
        rotation_only_steps: for this many first steps the pose alignment refines the rotation
            only (the translation stays the network's), while the depth is too crude to tell
            the translation.
        freeze_pose_epoch: freeze the pose network from this epoch on (15); ``None``: never.
    """

    motion_start_step: int = 0
    rotation_only_steps: int = 0
    freeze_pose_epoch: int | None = 15

    def __post_init__(self) -> None:
        if self.motion_start_step < 0 or self.rotation_only_steps < 0:
            raise ValueError(
                "task.schedule.motion_start_step and task.schedule.rotation_only_steps must be "
                f">= 0, got {self.motion_start_step} and {self.rotation_only_steps}"
            )


@dataclass
class AlignmentConfig:
    """Photometric pose alignment (``cfg.task.alignment``, docs/alignment.md): the pose
    network's pose refined by :func:`~dyna_geom.alignment.align_pose` on the current depth.

    Attributes:
        train: refine the pose network's output at every training step on the current
            (detached) depth; the photometric loss and the motion field use the refined pose,
            and the pose network learns toward it (``distillation``).
        test: also refine the pose at test time; a multi-frame depth network then runs again
            with the refined pose.
        iterations: Levenberg-Marquardt iterations per pyramid level, coarsest first (its
            length is the number of levels).
        huber: the Huber threshold of the alignment's photometric residual.
        translation: what the alignment may change of the translation (see
            :func:`~dyna_geom.alignment.align_pose`): ``"full"``, ``"speed"`` (its length
            along the network's direction) or ``"none"``.
        keep_scale: rescale the refined translations of a training batch so that their median
            norm is the pose network's (the relative speeds stay the alignment's): this fixes
            the global scale, which the photometric loss cannot see once the pose follows the
            depth.
        hypotheses: factors of the network's translation length from which the alignment's
            coarsest level starts, the best kept per item (``translation_hypotheses`` of
            :func:`~dyna_geom.alignment.align_pose`); empty: the network's pose only.
        distillation: weight of the distillation term: the mean distance in pixels between
            the target pixels reprojected with the network's pose and with the refined pose
            (on the detached depth; only the pose network gets its gradient).
    """

    train: bool = False
    test: bool = False
    iterations: tuple[int, ...] = (10, 10, 5)
    huber: float = 0.01
    translation: Literal["full", "speed", "none"] = "full"
    keep_scale: bool = True
    hypotheses: tuple[float, ...] = ()
    distillation: float = 0.01

    def __post_init__(self) -> None:
        iters = tuple(self.iterations)
        if not iters or min(iters) < 0:
            raise ValueError(
                f"task.alignment.iterations must be a non-empty list of counts >= 0, got {iters}"
            )
        self.iterations = iters
        hyp = tuple(float(f) for f in self.hypotheses)
        if not all(f > 0 and f < float("inf") for f in hyp):
            raise ValueError(f"task.alignment.hypotheses must be factors > 0, got {hyp}")
        self.hypotheses = hyp
        if self.huber <= 0 or self.distillation < 0:
            raise ValueError(
                f"task.alignment.huber must be > 0 and task.alignment.distillation >= 0, got "
                f"{self.huber} and {self.distillation}"
            )


@dataclass
class GateConfig:
    """Which pixels may teach the depth (``cfg.task.gate``, beyond the paper; see
    :mod:`dyna_geom.losses.gates` and docs/studies/depth-gates.md): the per-pixel weight that
    :func:`~dyna_geom.objective.self_supervised_objective` puts on the depth's share of the
    photometric term (``depth_gate``). The ground-contact term of the gated pixels is the
    loss weight ``loss.ground_contact``.

    Attributes:
        kind: ``"none"`` (the paper: every pixel teaches the depth); ``"outliers"``
            (:func:`~dyna_geom.losses.outlier_gate` of the finest depth's reprojection
            errors); ``"order"`` (:func:`~dyna_geom.losses.order_gate`: holes behind the
            pixels above them); ``"outliers+order"`` (both: a pixel either holds back is held
            back); ``"infinity"`` (:func:`~dyna_geom.losses.infinity_gate`: the pixels a warp at
            infinite depth explains at least as well, as it does a car that drives with the
            camera); ``"ground"`` (:func:`~dyna_geom.losses.ground_plane_gate`: the pixels
            farther than the ground plane at their image row); ``"road"``
            (:func:`~dyna_geom.losses.road_gate`: the pixels below the horizon that the road
            at their row explains worse than infinite depth, as it does a car that drives with
            the camera); ``"ground+road"`` (both); ``"field"`` (:func:`~dyna_geom.losses.field_gate`: the pixels the motion
            field moves, for a recipe with the field); ``"beyond_road"`` (the pixels the two-view
            flow places beyond the road plane, :func:`~dyna_geom.epipolar.beyond_road`,
            computed in the dataset: needs ``data.pose_height``); or ``"oracle"``, a diagnostic switch
            like ``pose_source``: the batch's true ``"dynamic_mask"`` is held back.
        outlier_k: the outlier gate's threshold in robust standard deviations.
        order_margin, order_rows: the order gate's relative tolerance and how many rows up
            it looks.
        ground_margin: the ground-plane gate's relative tolerance.
        ground_height: how the ground-plane and road gates find the camera height:
            ``"bottom"`` (the bottom rows) or ``"mode"`` (the height most pixels below the
            horizon share; :func:`~dyna_geom.losses.ground_plane_bound`).
        road_margin: how much worse than infinity the road must fit for the road gate (in
            the photometric error's units).
        field_px: the field gate's threshold in pixels.
        spread_steps: how far (pixels) any gate grows into the uniform colour around what it
            holds back (:func:`~dyna_geom.losses.spread_gate`; 0: not at all).
        spread_threshold: the largest colour step the growth crosses.
        start_step: the gate acts from this training step on (before it: no gate).
    """

    kind: Literal[
        "none",
        "outliers",
        "order",
        "outliers+order",
        "infinity",
        "ground",
        "road",
        "ground+road",
        "field",
        "beyond_road",
        "oracle",
    ] = "none"
    outlier_k: float = 3.0
    order_margin: float = 0.25
    order_rows: int = 8
    ground_margin: float = 0.3
    ground_height: GroundHeight = "bottom"
    road_margin: float = 0.01
    field_px: float = 1.0
    spread_steps: int = 0
    spread_threshold: float = 0.05
    start_step: int = 0

    def __post_init__(self) -> None:
        if not (self.outlier_k > 0 and self.field_px > 0 and self.start_step >= 0):
            raise ValueError(
                "task.gate.outlier_k and task.gate.field_px must be > 0 and "
                f"task.gate.start_step >= 0, got {self.outlier_k}, {self.field_px} and "
                f"{self.start_step}"
            )
        if self.ground_margin < 0 or self.road_margin < 0:
            raise ValueError(
                "task.gate.ground_margin and task.gate.road_margin must be >= 0, got "
                f"{self.ground_margin} and {self.road_margin}"
            )
        if not (self.spread_steps >= 0 and self.spread_threshold > 0):
            raise ValueError(
                "task.gate.spread_steps must be >= 0 and task.gate.spread_threshold > 0, got "
                f"{self.spread_steps} and {self.spread_threshold}"
            )
        if not (0 <= self.order_margin < 1 and self.order_rows >= 1):
            raise ValueError(
                "task.gate.order_margin must be in [0, 1) and task.gate.order_rows >= 1, got "
                f"{self.order_margin} and {self.order_rows}"
            )


@dataclass
class TaskConfig:
    """Settings of the task (a recipe nests it as ``cfg.task``); defaults are the paper's.

    Attributes:
        min_depth, max_depth: range of the depth decoder's ``disp_to_depth`` (Monodepth2).
        use_motion: predict the residual motion field (paper section III-C; ablation
            "Motion").
        refine_iterations: the paper's iterative refinement ``n`` (6); ``1`` = a single
            motion-head pass (Table IV's "Motion" without "Refine"); ``0`` = no motion-head
            pass at all (rigid warps, the same as ``use_motion=False``).
        pose_source: ``"network"`` (the pose network, self-supervised); ``"two_view"``: the
            batch's ``"two_view_pose"`` from geometry (:mod:`dyna_geom.epipolar`, computed in
            the dataset: ``data.pose_height`` / ``data.pose_width``), in training and at test
            time, with no gradient into it; where ``"two_view_usable"`` is False the pose
            network's pose stands in, and the pose network learns toward the usable ones
            (:func:`~dyna_geom.selfsup.pose.pose_regression`, weight
            ``alignment.distillation``); or, a diagnostic switch of the sanity ladder,
            ``"ground_truth"``: the batch's true ``"pose"`` replaces the pose network, in
            training and at test time.
        supervision: a diagnostic switch of the sanity ladder: ``"self"`` (the photometric
            objective) or ``"depth"``: the same network trained on the true depth with
            :func:`~dyna_geom.losses.silog_loss` over its scales (the ladder's ceiling).
        optim: the optimiser (:class:`OptimConfig`).
        schedule: what changes with the step (:class:`ScheduleConfig`).
        alignment: the photometric pose alignment (:class:`AlignmentConfig`).
        gate: which pixels may teach the depth (:class:`GateConfig`).
    """

    #: The flat keys of earlier versions -> where they are now (relative to ``task``).
    MOVED_KEYS: ClassVar[dict[str, str]] = {
        "lr": "optim.lr",
        "betas": "optim.betas",
        "weight_decay": "optim.weight_decay",
        "lr_drop_epoch": "optim.lr_drop_epoch",
        "lr_drop_factor": "optim.lr_drop_factor",
        "motion_start_step": "schedule.motion_start_step",
        "alignment_rotation_steps": "schedule.rotation_only_steps",
        "freeze_pose_epoch": "schedule.freeze_pose_epoch",
        "pose_alignment": "alignment.train",
        "test_alignment": "alignment.test",
        "alignment_iterations": "alignment.iterations",
        "alignment_huber": "alignment.huber",
        "alignment_translation": "alignment.translation",
        "alignment_keep_scale": "alignment.keep_scale",
        "alignment_hypotheses": "alignment.hypotheses",
        "pose_distillation": "alignment.distillation",
    }
    #: Options removed after their study measured them worse (docs/studies/earlier-presets.md
    #: keeps the rows).
    REMOVED_KEYS: ClassVar[dict[str, tuple[Any, str]]] = {
        "alignment_direction_grad": (
            False,
            "the direction gradient measured worse (25 deg direction error, docs/studies/earlier-presets.md)",
        ),
    }

    min_depth: float = 0.1
    max_depth: float = 100.0
    use_motion: bool = True
    refine_iterations: int = 6
    pose_source: Literal["network", "ground_truth", "two_view"] = "network"
    supervision: Literal["self", "depth"] = "self"
    optim: OptimConfig = field(default_factory=OptimConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    alignment: AlignmentConfig = field(default_factory=AlignmentConfig)
    gate: GateConfig = field(default_factory=GateConfig)

    def __post_init__(self) -> None:
        if not 0 < self.min_depth < self.max_depth:
            raise ValueError(
                f"task.min_depth and task.max_depth must satisfy 0 < min < max, got "
                f"{self.min_depth} and {self.max_depth}"
            )
        if self.refine_iterations < 0:
            raise ValueError(f"task.refine_iterations must be >= 0, got {self.refine_iterations}")
        if self.gate.kind == "field" and not (self.use_motion and self.refine_iterations):
            raise ValueError(
                "task.gate.kind='field' needs the motion field (task.use_motion=true and "
                "task.refine_iterations >= 1)"
            )
