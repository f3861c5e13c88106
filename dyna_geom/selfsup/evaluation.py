"""Evaluation of a trained task: depth and ego-motion on the test split, metric depth from the
camera height, the row-prior reference and the results table.

Example:
    >>> print(format_results_table({"model": {"overall": {"abs_rel": 0.1}}}).splitlines()[0][:48])
    model                        region       AbsRel
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import replace
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader, Dataset, default_collate

from dyna_geom.ground import depth_scale
from dyna_geom.metrics import DepthEvaluator, PoseEvaluator
from dyna_geom.selfsup.builders import build_dataset, build_evaluator
from dyna_geom.selfsup.configs import DataConfig, EvalConfig

if TYPE_CHECKING:
    from dyna_geom.selfsup.task import SelfSupervisedDepthTask

__all__ = [
    "parameter_device",
    "evaluate_depth",
    "evaluate_pose",
    "camera_height_scale",
    "MetricDepthEvaluator",
    "pose_test_dataset",
    "RowPrior",
    "format_results_table",
]


def _collate_ragged(items: list[dict[str, Any]]) -> dict[str, Any]:
    """Default collation, except that tensors whose shapes differ between items (native-size
    KITTI ground truth) stay a list."""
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
    metric: MetricDepthEvaluator | None = None,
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
        metric: also fed every batch: metric depth from the camera height
            (:class:`MetricDepthEvaluator`), scored beside the median-scaled metrics.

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
        if metric is not None:
            metric.update(pred.float().cpu(), gt, batch)
    return ev


def camera_height_scale(
    depth: torch.Tensor, batch: Mapping[str, Any], camera_height: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """The factor that puts each of a batch's predicted depth maps in metres: the road in its
    bottom rows must lie the camera's height below it (:func:`~dyna_geom.ground.depth_scale`
    with its defaults), the height the item carries (``batch["camera_height"]``, the synthetic
    scenes) or else ``camera_height`` (``data.camera_height``: 1.65 m on KITTI).

    Args:
        depth: ``(B, 1, H, W)`` predicted depth, at the size of ``batch["K"]``.
        batch: the collated items (``"K"`` ``(B, 3, 3)``, optional ``"camera_height"`` ``(B,)``).
        camera_height: metres, for items without a height of their own.

    Returns:
        ``(scale, usable)``, each ``(B,)`` on the CPU: ``nan`` and False where no usable road
        was found.

    Example:
        >>> K = torch.tensor([[[50.0, 0, 31.5], [0, 50.0, 15.5], [0, 0, 1]]])
        >>> rows = (torch.arange(32.0) - 15.5).clamp(min=0.5).view(1, 1, 32, 1)
        >>> depth = (50.0 * 0.8 / rows).expand(1, 1, 32, 64)  # a road 0.8 below, half scale
        >>> scale, usable = camera_height_scale(depth, {"K": K}, 1.6)
        >>> round(scale.item(), 4), usable.item()
        (2.0, True)
    """
    K = batch["K"].to(depth.device)
    height = batch.get("camera_height")
    height = camera_height if height is None else height.to(depth.device)
    scale, usable = depth_scale(depth.float(), K.float(), height)
    return scale.cpu(), usable.cpu()


class MetricDepthEvaluator:
    """Metric depth from the camera height: the depth metrics of each frame scaled by
    :func:`camera_height_scale` instead of the median ratio to the ground truth.

    A frame without a usable road is counted (``no_road``) and left out of the metrics, never
    scored at a wrong scale. The camera-height scale over the median scale (the evaluator's
    median ratio, over the same evaluated pixels) is reported like the median ratios:
    ``scale_ratio`` median and ``std_over_median``, the consistency of the predicted road with
    the rest of the predicted scene.

    Args:
        cfg: the protocol (range, crops), as :func:`evaluate_depth` scores it.
        camera_height: metres, for items without a ``"camera_height"`` of their own.

    Example:
        >>> K = torch.tensor([[[50.0, 0, 31.5], [0, 50.0, 15.5], [0, 0, 1]]])
        >>> rows = (torch.arange(32.0) - 15.5).clamp(min=0.5).view(1, 1, 32, 1)
        >>> gt = (50.0 * 1.6 / rows).expand(1, 1, 32, 64)  # a road 1.6 m below the camera
        >>> ev = MetricDepthEvaluator(EvalConfig())
        >>> ev.update(0.5 * gt, gt, {"K": K, "camera_height": torch.tensor([1.6])})
        >>> s = ev.summary()
        >>> s["num_images"], s["no_road"], round(s["metrics"]["abs_rel"], 6)
        (1, 0, 0.0)
    """

    def __init__(self, cfg: EvalConfig, camera_height: float = 1.65) -> None:
        self.camera_height = float(camera_height)
        self.scaled = replace(cfg, median_scaling=False)
        self.reset()

    def reset(self) -> None:
        """Forget everything accumulated."""
        self._metric = build_evaluator(self.scaled)
        self._median = build_evaluator(replace(self.scaled, median_scaling=True))
        self.frames = 0
        self.no_road = 0

    def update(
        self, pred: torch.Tensor, gt: torch.Tensor | list[torch.Tensor], batch: Mapping[str, Any]
    ) -> None:
        """Add a batch: ``pred`` ``(B, 1, H, W)`` at the items' size, ``gt`` as
        :meth:`~dyna_geom.metrics.DepthEvaluator.update` takes it, ``batch`` the items."""
        scale, usable = camera_height_scale(pred, batch, self.camera_height)
        gts = list(gt)
        self.frames += len(gts)
        for i in range(len(gts)):
            if not bool(usable[i]):
                self.no_road += 1
                continue
            scaled = pred[i : i + 1] * float(scale[i])
            self._metric.update(scaled, gts[i])
            self._median.update(scaled, gts[i])  # its ratio: median scale / camera-height scale

    def summary(self) -> dict[str, Any]:
        """``{"scaling", "num_images" (scored), "frames", "no_road", "metrics",
        "scale_ratio": {"median", "std_over_median"}}``, JSON-ready (NaN without a road)."""
        ratio = 1.0 / np.asarray(self._median.ratios, dtype=np.float64)
        mid = float(np.median(ratio)) if ratio.size else float("nan")
        return {
            "scaling": "camera height (dyna_geom.ground.depth_scale), not the median",
            "num_images": self._metric.num_images,
            "frames": self.frames,
            "no_road": self.no_road,
            "metrics": self._metric.metrics(),
            "scale_ratio": {
                "median": mid,
                "std_over_median": float(ratio.std() / mid) if ratio.size else float("nan"),
            },
        }


def pose_test_dataset(
    data: DataConfig, test_set: Dataset[Any] | None = None
) -> Dataset[Any] | None:
    """The test split as (target, previous frame) pairs with true poses, for
    :func:`evaluate_pose`; ``None`` where the data has no true poses (only the synthetic scenes
    have them). Frames ``(0, -1)`` -- the test-time pair of Dyna-DepthFormer -- also for a
    single-frame recipe, whose own test split has no source frame. ``test_set`` (the split
    already built with ``data.test_frame_ids``) is reused when those frames include ``-1``."""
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
        with ``task.pose_source="ground_truth"``. With ``"two_view"``, ``"test"`` is the
        batch's two-view pose (:meth:`~SelfSupervisedDepthTask.two_view_test_poses`).

    Convention:
        Everything runs under ``torch.no_grad``, ``test_pose`` included (an alignment with
        analytic Jacobians needs no autograd; one that does turns it on itself). ``test_pose``
        returns ``src_T_tgt`` ``(B, 4, 4)`` on the frames' device.
    """
    if dataset is None or task.cfg.pose_source == "ground_truth":
        return None
    two_view = task.cfg.pose_source == "two_view" and pose == "test"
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
        if two_view:
            pair = {
                "K": batch["K"].to(device),
                "two_view_pose": batch["two_view_pose"][:, source : source + 1].to(device),
                "two_view_usable": batch["two_view_usable"][:, source : source + 1].to(device),
            }
            pred = task.two_view_test_poses(pair, image_tgt, [image_src], [-1])[0]
        elif test_pose is not None:
            pred = test_pose(image_tgt, image_src, batch["K"].to(device), -1)
        else:
            pred = task.motion_net.pose(image_tgt, image_src, source_before_target=True)
        ev.update(pred, batch["pose"][:, source])
    return ev.summary()


class RowPrior:
    """A predictor that knows only the image row: the median training depth of each row.

    The reference point "knows the layout of a street, not the image": a trained model must do
    clearly better. Fitted on ground truth of the training split (valid pixels only); rows
    without any valid pixel get the overall median. A batch of another height (training on
    larger renders of the same camera, ``data.train_height``) gets the row profile resampled
    to its rows (linear, at the rows' centres).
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
        rows = self.row_depth.to(batch["depth"].device).view(1, 1, -1)
        if rows.shape[-1] != H:
            rows = F.interpolate(rows, size=H, mode="linear", align_corners=False)
        return rows.view(1, 1, H, 1).expand(B, 1, H, W).clone()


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
