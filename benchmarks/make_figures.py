"""The pictures of docs/results.md, from two run folders: depth of the test frames, learning curves.

::

    python benchmarks/make_figures.py --dyna runs/dyna_depthformer_cpu \\
        --baseline runs/monodepth2_cpu --output docs/figures [--frames 0,1,2,3] [--device cpu]

writes

- ``depth_comparison.png``: one row per test frame (items ``--frames`` of the synthetic test
  split, with the test frames of the Dyna-DepthFormer run's config), columns: the input, the
  true depth (sky black), the depth of the trained Dyna-DepthFormer run, of the baseline run and
  of the untrained network (Dyna-DepthFormer's architecture freshly initialised with the run's
  seed, as the main job's "untrained (same network)" row). Each predicted depth is median-scaled
  to the true depth of its image and clamped as the evaluator does (``eval.min_depth``,
  ``eval.max_depth``); every depth panel shares one colour map (viridis on inverse depth, near =
  bright) and one range, keyed by the scale bar in metres below.
- with ``--compare LABEL=RUN,...`` instead: ``comparison.png``, the same rows with one column
  per run (e.g. the depth-gate runs of docs/studies/depth-gates.md beside their control);
- ``learning_curves.png``: the Dyna-DepthFormer run's loss terms (``train.csv``, log scale)
  and its validation AbsRel (``val.csv``'s ``val_abs_rel``) against the step;
- with ``--curves LABEL=RUN,...`` instead (repeatable): ``validation_curves.png``, the
  validation AbsRel of several runs against the step, one chart per ``--curves``, side by side
  (e.g. the structure levers beside their control).

Each network predicts on its own run's test split (the baseline's test frames may be fewer);
the two runs must show the same scenes (the true depths are compared).
"""

from __future__ import annotations

import argparse
import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import yaml
from torch.utils.data import default_collate

from dyna_geom import DepthPredictor
from dyna_geom.engine.config import from_dict
from dyna_geom.engine.plots import line_chart
from dyna_geom.engine.trainer import move_to_device
from dyna_geom.engine.visualize import (
    colorize_depth,
    depth_scale_bar,
    image_to_rgb,
    panel_grid,
    save_png,
)
from dyna_geom.metrics import median
from dyna_geom.selfsup.builders import build_dataset
from dyna_geom.selfsup.configs import DataConfig, EvalConfig

#: Inverse depth in viridis: its far end (dark blue) stays apart from the black sky.
COLORMAP = cv2.COLORMAP_VIRIDIS
#: ``(height, width)`` of each of the two learning-curve charts.
CHART_SIZE = (360, 600)
#: The loss columns of ``train.csv`` drawn in the learning curves, where present.
LOSS_TERMS = ("loss", "photometric", "depth_smoothness", "motion_smoothness", "sparsity")
COLUMNS = (
    "input",
    "true depth",
    "Dyna-DepthFormer",
    "baseline (Monodepth2)",
    "untrained (same network)",
)


@dataclass
class DepthFigure:
    """What :func:`depth_comparison` returns.

    Attributes:
        image: the ``(H, W, 3)`` uint8 RGB figure.
        boxes: ``boxes[row][column] = (y0, x0, y1, x1)`` of each panel in ``image``.
        depths: ``depths[row][column - 1]``: the ``(h, w)`` depth shown in each depth panel
            (the true depth, then the scaled predictions), in metres.
        depth_range: ``(near, far)`` of the shared colour map, in metres.
        zoom: how many times each panel is enlarged.
    """

    image: np.ndarray
    boxes: list[list[tuple[int, int, int, int]]]
    depths: list[list[np.ndarray]]
    depth_range: tuple[float, float]
    zoom: int


def run_config(run_dir: str | Path) -> tuple[DataConfig, EvalConfig]:
    """The data and evaluation settings of a run folder (its ``config.yaml``)."""
    path = Path(run_dir) / "config.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir} is not a run folder: no config.yaml")
    stored = yaml.safe_load(path.read_text(encoding="utf-8"))
    data = from_dict(DataConfig, stored.get("data", {}), upgrade=True)
    return data, from_dict(EvalConfig, stored.get("eval", {}), upgrade=True)


def median_scaled(pred: torch.Tensor, gt: torch.Tensor, protocol: EvalConfig) -> np.ndarray:
    """``pred * median(gt) / median(pred)`` over the evaluated pixels, clamped to the range
    (:class:`~dyna_geom.metrics.DepthEvaluator`'s scaling, on the whole ``(h, w)`` map)."""
    pred, gt = pred.double(), gt.double()
    valid = (gt > protocol.min_depth) & (gt < protocol.max_depth)
    if protocol.median_scaling and bool(valid.any()):
        pred = pred * (median(gt[valid]) / median(pred[valid]))
    return pred.clamp(protocol.min_depth, protocol.max_depth).numpy()


@torch.no_grad()
def predict_items(predictor: DepthPredictor, dataset: Any, frames: Sequence[int]) -> torch.Tensor:
    """``(N, H, W)`` CPU depth of the test items ``frames``, as the evaluator gets it
    (``task.predict_batch`` on the batch of those items: the run's test frames and camera)."""
    batch = move_to_device(default_collate([dataset[i] for i in frames]), predictor.device)
    depth = predictor.task.predict_batch(batch).float()
    gt_hw = tuple(batch["depth"].shape[-2:])
    if tuple(depth.shape[-2:]) != gt_hw:  # the evaluator compares at the true depth's size
        depth = torch.nn.functional.interpolate(
            depth, size=gt_hw, mode="bilinear", align_corners=False
        )
    return depth[:, 0].cpu()


def shared_range(depths: Sequence[np.ndarray]) -> tuple[float, float]:
    """A round ``(near, far)`` around the 1st-99th percentiles of the true depths (> 0)."""
    values = np.concatenate([d[d > 0] for d in depths])
    lo, hi = np.percentile(values, [1.0, 99.0])
    near = 10.0 ** math.floor(math.log10(lo))
    near = max(k * near for k in (1, 2, 5) if k * near <= lo)
    far_step = 10.0 ** math.floor(math.log10(hi))
    far = math.ceil(hi / far_step) * far_step
    return float(near), float(far)


def _run_predictions(
    run_dir: str | Path, frames: Sequence[int], device: str | None, untrained: bool = False
) -> tuple[torch.Tensor, torch.Tensor, EvalConfig, torch.Tensor]:
    """The depth of ``frames`` by a run's network (or its untrained twin): ``(depth, true
    depth, protocol, images)``, each ``(N, ...)`` on the CPU, from the run's own test split."""
    data, protocol = run_config(run_dir)
    dataset: Any = build_dataset(data, "test")
    if max(frames) >= len(dataset) or min(frames) < 0:
        raise ValueError(
            f"--frames {list(frames)}: the test split of {run_dir} has {len(dataset)} items"
        )
    predictor = DepthPredictor.from_checkpoint(run_dir, device=device, untrained=untrained)
    depth = predict_items(predictor, dataset, frames)
    gt = torch.stack([dataset[i]["depth"][0] for i in frames])
    images = torch.stack([dataset[i]["image"][0] for i in frames])
    return depth, gt, protocol, images


def depth_comparison(
    dyna: str | Path, baseline: str | Path, frames: Sequence[int], device: str | None = None
) -> DepthFigure:
    """The depth comparison figure of two run folders (module docstring)."""
    return runs_comparison(
        [(COLUMNS[2], dyna), (COLUMNS[3], baseline)], frames, device, untrained=dyna
    )


def runs_comparison(
    runs: Sequence[tuple[str, str | Path]],
    frames: Sequence[int],
    device: str | None = None,
    untrained: str | Path | None = None,
) -> DepthFigure:
    """One row per test frame: the input, the true depth, each run's median-scaled depth (its
    column titled with its label) and, with ``untrained``, that run's untrained network. The
    runs must show the same test scenes; the first run's evaluation range scales them all."""
    first = runs[0][1]
    preds, gt, protocol, images = [], None, None, None
    for _, run in runs:
        pred, run_gt, run_protocol, run_images = _run_predictions(run, frames, device)
        if gt is None:
            gt, protocol, images = run_gt, run_protocol, run_images
        elif run_gt.shape != gt.shape or not torch.allclose(run_gt, gt):
            raise ValueError(
                f"{first} and {run} show different test scenes (data.seed, size or length "
                "differ): the true depths of the frames do not match"
            )
        preds.append((pred, run_protocol))
    if untrained is not None:
        pred_untrained, _, untrained_protocol, _ = _run_predictions(
            untrained, frames, device, untrained=True
        )
        preds.append((pred_untrained, untrained_protocol))
    assert gt is not None and protocol is not None and images is not None
    depths = [
        [gt[i].double().numpy()] + [median_scaled(p[i], gt[i], pr) for p, pr in preds]
        for i in range(len(frames))
    ]
    columns = ["input", "true depth", *[label for label, _ in runs]]
    columns += [COLUMNS[4]] if untrained is not None else []
    depth_range = shared_range([row[0] for row in depths])
    rows = [
        [image_to_rgb(images[i])]
        + [colorize_depth(d, depth_range=depth_range, colormap=COLORMAP) for d in depths[i]]
        for i in range(len(frames))
    ]
    zoom = max(1, math.ceil(320 / gt.shape[-1]))
    width = len(columns) * (gt.shape[-1] * zoom + 6)
    bar = depth_scale_bar(min(width - 40, 640), depth_range, colormap=COLORMAP)
    grid = panel_grid(
        rows, columns, row_titles=[f"test {i}" for i in frames], zoom=zoom, footer=bar
    )
    return DepthFigure(grid.image, grid.boxes, depths, depth_range, zoom)


def read_csv(path: Path) -> dict[str, np.ndarray]:
    """The columns of a CSV log as float arrays (an empty cell is NaN); ``{}`` if there is none."""
    if not path.is_file():
        return {}
    with path.open(newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}

    def value(cell: str | None) -> float:
        try:
            return float(cell) if cell not in (None, "") else math.nan
        except ValueError:
            return math.nan

    return {key: np.array([value(r.get(key)) for r in rows]) for key in rows[0]}


def learning_curves(run_dir: str | Path) -> np.ndarray:
    """The learning curves of a run folder: its loss terms against the step (log scale) and its
    validation AbsRel against the step, side by side; ``(H, W, 3)`` uint8 RGB."""
    run = Path(run_dir)
    train = read_csv(run / "train.csv")
    if "step" not in train:
        raise FileNotFoundError(f"{run} has no train.csv with a step column")
    val = read_csv(run / "val.csv")
    if "val_abs_rel" not in val and "val_abs_rel" in train:  # validation logged with training
        val = train
    losses = {k: (train["step"], train[k]) for k in LOSS_TERMS if k in train}
    abs_rel = {"val AbsRel": (val["step"], val["val_abs_rel"])} if "val_abs_rel" in val else {}
    left = line_chart(
        losses,
        title=f"{run.name}: training loss terms",
        y_label="loss (log)",
        log_y=True,
        size=CHART_SIZE,
    )
    right = line_chart(
        abs_rel, title=f"{run.name}: validation AbsRel", y_label="AbsRel", size=CHART_SIZE
    )
    gap = np.full((left.shape[0], 12, 3), 255, np.uint8)
    return np.concatenate([left, gap, right], axis=1)


def validation_curves(charts: Sequence[Sequence[tuple[str, str]]]) -> np.ndarray:
    """The validation AbsRel (``val.csv``) against the step of labelled run folders: one chart
    per group of ``(label, run)``, side by side; ``(H, W, 3)`` uint8 RGB. A run without a
    ``val.csv`` is listed as having no data."""
    images = []
    for group in charts:
        series = {}
        for label, run in group:
            val = read_csv(Path(run) / "val.csv")
            series[label] = (val.get("step", np.array([])), val.get("val_abs_rel", np.array([])))
        images.append(
            line_chart(series, title="validation AbsRel", y_label="AbsRel", size=CHART_SIZE)
        )
    gap = np.full((images[0].shape[0], 12, 3), 255, np.uint8)
    return np.concatenate([x for image in images for x in (image, gap)][:-1], axis=1)


def _pairs(parser: argparse.ArgumentParser, flag: str, text: str) -> list[tuple[str, str]]:
    """``LABEL=RUN,LABEL=RUN,...`` as pairs, or a parser error naming ``flag``."""
    pairs = [item.partition("=") for item in text.split(",") if item.strip()]
    if not pairs or any(not sep or not label or not run for label, sep, run in pairs):
        parser.error(f"{flag} must be LABEL=RUN,LABEL=RUN,..., got {text!r}")
    return [(label, run) for label, _, run in pairs]


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The command line (module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dyna", help="the Dyna-DepthFormer run folder")
    parser.add_argument("--baseline", help="the baseline (Monodepth2) run folder")
    parser.add_argument(
        "--compare",
        default=None,
        help="instead of --dyna/--baseline: LABEL=RUN,LABEL=RUN,... -> comparison.png "
        "(a column per run, e.g. with a depth gate and without)",
    )
    parser.add_argument(
        "--curves",
        action="append",
        default=None,
        help="instead: LABEL=RUN,LABEL=RUN,... -> validation_curves.png (repeat for a chart "
        "beside it)",
    )
    parser.add_argument("--frames", default="0,1,2,3", help="test-split items, comma-separated")
    parser.add_argument("--output", required=True, help="the folder the PNGs are written to")
    parser.add_argument("--device", default=None, help="cpu, cuda, ... (default: CUDA if any)")
    args = parser.parse_args(argv)
    try:
        args.frames = [int(f) for f in args.frames.split(",") if f.strip()]
    except ValueError:
        parser.error(f"--frames must be comma-separated integers, got {args.frames!r}")
    if not args.frames:
        parser.error("--frames names no frame")
    if args.curves is not None:
        args.curves = [_pairs(parser, "--curves", text) for text in args.curves]
    elif args.compare is not None:
        args.compare = _pairs(parser, "--compare", args.compare)
    elif not (args.dyna and args.baseline):
        parser.error("--dyna and --baseline are required (or --compare, or --curves)")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Write ``depth_comparison.png`` and ``learning_curves.png`` into ``--output`` (with
    ``--compare``: ``comparison.png``; with ``--curves``: ``validation_curves.png``)."""
    args = parse_args(argv)
    out = Path(args.output)
    if args.curves is not None:
        print(save_png(out / "validation_curves.png", validation_curves(args.curves)))
        return 0
    if args.compare is not None:
        figure = runs_comparison(args.compare, args.frames, args.device)
        print(save_png(out / "comparison.png", figure.image))
        return 0
    figure = depth_comparison(args.dyna, args.baseline, args.frames, args.device)
    print(save_png(out / "depth_comparison.png", figure.image))
    print(save_png(out / "learning_curves.png", learning_curves(args.dyna)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
