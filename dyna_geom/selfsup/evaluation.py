"""What both recipes share besides the loop: data, loss and evaluation settings, dataset
construction, the evaluation runner, the row-prior reference and the results table.

A recipe (``recipes/dyna_depthformer.py``, ``recipes/monodepth2.py``) defines its model config
and ``build_task(cfg)``; everything else comes from here and from :mod:`dyna_geom.engine.cli`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Protocol

import torch
from torch.utils.data import DataLoader, Dataset

from dyna_geom.engine.trainer import TrainerConfig
from dyna_geom.metrics import DepthEvaluator, PoseEvaluator
from dyna_geom.nn import MotionNet
from dyna_geom.objective import LossWeights, SelfSupervisedObjective

if TYPE_CHECKING:
    from dyna_geom.engine.depth_task import SelfSupervisedDepthTask

__all__ = [
    "cpu_budget",
    "smoke_budget",
    "DataConfig",
    "LossConfig",
    "EvalConfig",
    "build_dataset",
    "build_objective",
    "parameter_device",
    "evaluate_depth",
    "evaluate_pose",
    "build_motion_net",
    "pose_test_dataset",
    "RowPrior",
    "format_results_table",
]


@dataclass
class DataConfig:
    """Which data to train and evaluate on.

    Attributes:
        dataset: ``"synthetic"`` (built in, the default), ``"kitti"`` or ``"cityscapes"``.
        root: dataset folder (KITTI raw / Cityscapes); unused for the synthetic scenes.
        height, width: network input size, multiples of 32.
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
    """

    dataset: Literal["synthetic", "kitti", "cityscapes"] = "synthetic"
    root: str | None = None
    height: int = 192
    width: int = 640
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

    def __post_init__(self) -> None:
        if self.height % 32 or self.width % 32 or self.height <= 0 or self.width <= 0:
            raise ValueError(
                f"data.height and data.width must be positive multiples of 32, got "
                f"{self.height}x{self.width}"
            )
        for name in ("frame_ids", "test_frame_ids"):
            ids = tuple(getattr(self, name))
            if not ids or ids[0] != 0 or len(set(ids)) != len(ids):
                raise ValueError(f"data.{name} must start with 0 and be distinct, got {ids}")
        if len(self.frame_ids) < 2:
            raise ValueError(
                f"data.frame_ids needs at least one source frame, got {self.frame_ids}"
            )

    def check_paths(self) -> None:
        """Raise (one line) unless the dataset's files can be found: run before any work."""
        if self.dataset == "synthetic":
            return
        if self.root is None:
            raise ValueError(f"data.root is required for data.dataset={self.dataset!r}")
        if not Path(self.root).is_dir():
            raise ValueError(f"data.root {self.root!r} does not exist or is not a folder")


@dataclass
class LossConfig:
    """The objective (paper section III-D); defaults are the paper's.

    Attributes:
        photometric, motion_smoothness, depth_smoothness, sparsity: the weights
            ``{1, 0.01, 0.001, 0.01}``.
        automask: Monodepth2's auto-mask (the "Mask" ablation of Table IV).
        validity: mask samples outside the source image / behind the camera.
        alpha: SSIM weight of the photometric error (0.85).
        smoothness: ``"monodepth2"`` or the paper's ``"squared"`` form.
    """

    photometric: float = 1.0
    motion_smoothness: float = 0.01
    depth_smoothness: float = 0.001
    sparsity: float = 0.01
    automask: bool = True
    validity: bool = True
    alpha: float = 0.85
    smoothness: Literal["monodepth2", "squared"] = "monodepth2"


@dataclass
class EvalConfig:
    """The evaluation protocol (see :class:`~dyna_geom.metrics.DepthEvaluator`).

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


def build_evaluator(cfg: EvalConfig) -> DepthEvaluator:
    """A fresh :class:`~dyna_geom.metrics.DepthEvaluator` of the protocol ``cfg`` (test
    evaluation and the task's validation metrics both use it).

    Example:
        >>> build_evaluator(EvalConfig(max_depth=50.0)).max_depth
        50.0
    """
    return DepthEvaluator(
        protocol=cfg.protocol, median_scaling=cfg.median_scaling, min_depth=cfg.min_depth,
        max_depth=cfg.max_depth,
    )  # fmt: skip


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
        epochs=100, max_steps=1500, batch_size=4, grad_clip_norm=10.0, val_every_steps=500,
        val_every_epochs=0, ckpt_every_steps=250, ckpt_every_epochs=0, picture_items=2,
    )  # fmt: skip
    return data, train, EvalConfig(batch_size=8)


def cpu_alignment(max_steps: int) -> dict[str, Any]:
    """The photometric pose-alignment settings of both recipes' ``cpu`` presets (task fields,
    see :class:`~dyna_geom.engine.depth_task.TaskConfig`): every training step refines the
    pose network's pose by :func:`~dyna_geom.alignment.align_pose` on the current depth, the
    rotation only for the first fifth of the steps, then the rotation and the speed along the
    network's direction; test time refines it too. See docs/alignment.md."""
    return {
        "pose_alignment": True,
        "test_alignment": True,
        "alignment_translation": "speed",
        "alignment_rotation_steps": max_steps // 5,
    }


def smoke_budget() -> tuple[DataConfig, TrainerConfig, EvalConfig]:
    """Tiny settings for tests (a few steps on 64x96 images, < 1 minute)."""
    data = DataConfig(height=64, width=96, train_length=8, val_length=2, test_length=4)
    train = TrainerConfig(
        epochs=1, max_steps=3, batch_size=2, val_every_steps=None, val_every_epochs=1,
        ckpt_every_epochs=1, progress=False, picture_items=1,
    )  # fmt: skip
    return data, train, EvalConfig(batch_size=2)


def build_dataset(data: DataConfig, split: Literal["train", "val", "test"]) -> Dataset[Any]:
    """The dataset of ``split`` with the frames of that split (test: ``test_frame_ids``)."""
    data.check_paths()
    frame_ids = data.test_frame_ids if split == "test" else data.frame_ids
    augment = data.augment and split == "train"
    if data.dataset == "synthetic":
        from dyna_geom.data import SyntheticScenes

        length = {"train": data.train_length, "val": data.val_length, "test": data.test_length}[
            split
        ]
        return SyntheticScenes(
            split, height=data.height, width=data.width, frame_ids=frame_ids, seed=data.seed,
            length=length, augment=augment, cache=data.cache,
        )  # fmt: skip
    split_spec = {"train": data.train_split, "val": data.val_split, "test": data.test_split}[split]
    if split_spec is None:
        raise ValueError(f"data.{split}_split is required for data.dataset={data.dataset!r}")
    root = str(data.root)
    if data.dataset == "kitti":
        from dyna_geom.data import KITTIRaw

        return KITTIRaw(
            root, split_spec, height=data.height, width=data.width, frame_ids=frame_ids,
            gt=data.gt if split == "test" else None, augment=augment,
            # test: native-resolution GT (the protocol resizes the prediction to it) and no
            # dropped frames (a missing neighbour repeats the target, counted by the loader)
            native_gt=split == "test", missing_frame_policy="repeat" if split == "test" else "skip",
        )  # fmt: skip
    from dyna_geom.data import CityscapesSequences

    return CityscapesSequences(
        root, split_spec, height=data.height, width=data.width, frame_ids=frame_ids,
        augment=augment,
    )  # fmt: skip


def build_objective(loss: LossConfig, use_motion: bool) -> SelfSupervisedObjective:
    """The objective of :mod:`dyna_geom.objective` from a :class:`LossConfig`."""
    weights = LossWeights(
        photometric=loss.photometric,
        motion_smoothness=loss.motion_smoothness if use_motion else 0.0,
        depth_smoothness=loss.depth_smoothness,
        sparsity=loss.sparsity if use_motion else 0.0,
    )
    return SelfSupervisedObjective(
        weights, use_automask=loss.automask, use_validity=loss.validity, alpha=loss.alpha,
        smoothness=loss.smoothness,
    )  # fmt: skip


class MotionNetFields(Protocol):
    """The model-config fields both recipes' ``ModelConfig`` share for the motion network."""

    pose_layers: int
    pose_weights: str | None
    pose_width: int
    pose_scale: float
    pose_init_translation: tuple[float, float, float]
    pose_translation_scale: float | None


def build_motion_net(m: MotionNetFields) -> MotionNet:
    """The pose (and motion-field) network from a recipe's model config."""
    return MotionNet(
        m.pose_layers,
        weights=m.pose_weights,
        width=m.pose_width,
        pose_scale=m.pose_scale,
        init_translation=m.pose_init_translation,
        translation_scale=m.pose_translation_scale,
    )


def _collate_ragged(items: list[dict[str, Any]]) -> dict[str, Any]:
    """Default collation, except that tensors whose shapes differ between items (native-size
    KITTI ground truth) stay a list."""
    from torch.utils.data import default_collate

    out: dict[str, Any] = {}
    for key in items[0]:
        values = [it[key] for it in items]
        if isinstance(values[0], torch.Tensor) and len({tuple(v.shape) for v in values}) > 1:
            out[key] = values
        else:
            out[key] = default_collate(values)
    return out


def _collated(dataset: Dataset[Any], batch_size: int) -> DataLoader[Any]:
    return DataLoader(
        dataset, batch_size=batch_size, shuffle=False, num_workers=0, collate_fn=_collate_ragged
    )


def parameter_device(module: torch.nn.Module) -> torch.device:
    """The device of ``module``'s first parameter (or buffer); CPU for a module without any.

    Example:
        >>> parameter_device(torch.nn.Linear(2, 2)), parameter_device(torch.nn.Identity())
        (device(type='cpu'), device(type='cpu'))
    """
    for t in (*module.parameters(), *module.buffers()):
        return t.device
    return torch.device("cpu")


def _predictor_device(predict: Callable[..., Any]) -> torch.device:
    owner = getattr(predict, "__self__", predict)  # a bound method's module, or a module
    return parameter_device(owner) if isinstance(owner, torch.nn.Module) else torch.device("cpu")


@torch.no_grad()
def evaluate_depth(
    predict: Callable[[Mapping[str, Any]], torch.Tensor],
    dataset: Dataset[Any],
    cfg: EvalConfig,
    device: torch.device | str | None = None,
    region_key: str | None = "dynamic_mask",
    progress: bool = False,
) -> DepthEvaluator:
    """Run ``predict(batch) -> depth (B, 1, H, W)`` over ``dataset`` and accumulate the metrics.

    Items need ``"depth"`` ground truth; ``region_key`` (if the items have it) adds the region
    rows (dynamic objects) and their complement (the static scene).

    Args:
        predict: the predictor, e.g. ``task.predict_batch``.
        dataset: the test split.
        cfg: the protocol.
        device: where the batches go; ``None``: the device of the parameters of the module
            ``predict`` is a method of (``task.predict_batch``: the task's device), CPU for any
            other callable (e.g. :class:`RowPrior`).
        region_key: the items' region mask, ``None`` for none.
        progress: a progress bar.

    Returns:
        The :class:`~dyna_geom.metrics.DepthEvaluator` (metrics accumulated on the CPU).
    """
    device = _predictor_device(predict) if device is None else device
    ev = build_evaluator(cfg)
    loader = _collated(dataset, cfg.batch_size)
    if progress:
        from tqdm.auto import tqdm

        loader = tqdm(loader, desc="evaluate", leave=False)  # type: ignore[assignment]
    for batch in loader:
        if "depth" not in batch:
            raise ValueError("evaluation needs ground truth: the dataset items have no 'depth'")
        gt = batch["depth"]  # ground truth and masks stay on the CPU, where the metrics are
        region = batch.get(region_key) if region_key else None
        moved = {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}
        pred = predict(moved)
        gt = [g.float() for g in gt] if isinstance(gt, list) else gt.float()
        if region is not None:
            region = [r > 0.5 for r in region] if isinstance(region, list) else region > 0.5
        ev.update(pred.float().cpu(), gt, region=region)
    return ev


def pose_test_dataset(
    data: DataConfig, test_set: Dataset[Any] | None = None
) -> Dataset[Any] | None:
    """The test split as (target, previous frame) pairs with true poses, for
    :func:`evaluate_pose`; ``None`` where the data has no true poses (only the synthetic scenes
    have them). Frames ``(0, -1)`` -- the test-time pair of Dyna-DepthFormer -- also for a
    single-frame recipe, whose own test split has no source frame. ``test_set`` (the split
    already built with ``data.test_frame_ids``) is reused when those frames include ``-1``."""
    from dataclasses import replace

    if data.dataset != "synthetic":
        return None
    ids = tuple(data.test_frame_ids)
    if -1 in ids:
        return test_set if test_set is not None else build_dataset(data, "test")
    return build_dataset(replace(data, test_frame_ids=(0, -1)), "test")


@torch.no_grad()
def evaluate_pose(
    task: SelfSupervisedDepthTask,
    dataset: Dataset[Any] | None,
    cfg: EvalConfig,
    device: torch.device | str | None = None,
    pose: Literal["test", "network"] = "test",
) -> dict[str, Any] | None:
    """The ego-motion of ``task`` on ``dataset`` (from :func:`pose_test_dataset`) against the
    true poses: :meth:`dyna_geom.metrics.PoseEvaluator.summary`'s figures for the (target,
    previous frame) pairs.

    Args:
        task: the task.
        dataset: the pairs; ``None`` for none.
        cfg: the evaluation settings (batch size).
        device: where the frames go; ``None``: the device of the task's parameters.
        pose: ``"test"``: the pose the model uses at test time,
            ``task.test_pose(image_tgt, image_src, K, -1)`` where the task has that method
            (network pose, possibly refined), else the pose network's; ``"network"``: the pose
            network alone, ``task.motion_net.pose(image_tgt, image_src,
            source_before_target=True)``.

    Returns:
        The figures; ``None`` without a dataset, without true poses (``batch["pose"]``) or
        where the task does not use its pose network (``task.pose_source="ground_truth"``).

    Convention:
        Everything runs under ``torch.no_grad``, ``test_pose`` included (an alignment with
        analytic Jacobians needs no autograd; one that does turns it on itself). ``test_pose``
        returns ``src_T_tgt`` ``(B, 4, 4)`` on the frames' device.
    """
    if dataset is None or task.cfg.pose_source != "network":
        return None
    ids = list(getattr(dataset, "frame_ids", (0, -1)))
    if -1 not in ids:
        return None
    source = ids.index(-1) - 1  # index among the sources
    device = parameter_device(task) if device is None else device
    test_pose = getattr(task, "test_pose", None) if pose == "test" else None
    ev = PoseEvaluator()
    for batch in _collated(dataset, cfg.batch_size):
        if "pose" not in batch:
            return None
        images = batch["image"].to(device)
        image_tgt, image_src = images[:, 0], images[:, 1 + source]
        if test_pose is not None:
            pred = test_pose(image_tgt, image_src, batch["K"].to(device), -1)
        else:
            pred = task.motion_net.pose(image_tgt, image_src, source_before_target=True)
        ev.update(pred, batch["pose"][:, source])
    return ev.summary()


class RowPrior:
    """A predictor that knows only the image row: the median training depth of each row.

    The reference point "knows the layout of a street, not the image": a trained model must do
    clearly better. Fitted on ground truth of the training split (valid pixels only); rows
    without any valid pixel get the overall median.
    """

    def __init__(self) -> None:
        self.row_depth: torch.Tensor | None = None

    def fit(self, dataset: Dataset[Any], max_items: int = 400) -> RowPrior:
        """Fit on up to ``max_items`` items' ``"depth"``."""
        n = min(len(dataset), max_items)  # type: ignore[arg-type]
        if n == 0:
            raise ValueError("RowPrior.fit needs a non-empty dataset")
        depths = torch.stack([dataset[i]["depth"][0] for i in range(n)])  # (N, H, W)
        valid = depths > 0
        overall = depths[valid].median()
        rows = []
        for r in range(depths.shape[1]):
            d = depths[:, r][valid[:, r]]
            rows.append(d.median() if d.numel() else overall)
        self.row_depth = torch.stack(rows)
        return self

    def __call__(self, batch: Mapping[str, Any]) -> torch.Tensor:
        if self.row_depth is None:
            raise RuntimeError("RowPrior must be fitted before use")
        B, _, H, W = batch["depth"].shape
        if H != self.row_depth.numel():
            raise ValueError(
                f"RowPrior was fitted on {self.row_depth.numel()} rows, got height {H}"
            )
        return self.row_depth.to(batch["depth"].device).view(1, 1, H, 1).expand(B, 1, H, W).clone()


_COLUMNS = (("abs_rel", "AbsRel"), ("sq_rel", "SqRel"), ("rmse", "RMSE"), ("rmse_log", "RMSE_log"),
            ("a1", "d<1.25"), ("a2", "d<1.25^2"), ("a3", "d<1.25^3"))  # fmt: skip


def format_results_table(rows: Mapping[str, Mapping[str, Mapping[str, float]]]) -> str:
    """The paper's table: one line per (model, region); ``rows[model][region][metric]``."""
    head = f"{'model':<28} {'region':<9}" + "".join(f"{t:>10}" for _, t in _COLUMNS)
    lines = [head, "-" * len(head)]
    for model, regions in rows.items():
        for region, m in regions.items():
            cells = "".join(f"{m.get(k, float('nan')):>10.3f}" for k, _ in _COLUMNS)
            lines.append(f"{model:<28} {region:<9}{cells}")
    return "\n".join(lines)
