"""Metric depth on the synthetic test split: median scaling against the camera height.

For a trained run, each test frame's depth is scaled three ways and scored (AbsRel over all
valid pixels, per image, averaged): by the median ratio to the ground truth (the benchmark's
protocol, which needs the ground truth), by the camera height (``dyna_geom.ground.depth_scale``
with the item's true height, as a rig's calibration gives it: the ``metric`` row of
``evaluate``, :class:`~dyna_geom.selfsup.evaluation.MetricDepthEvaluator`), and not at all (the
model's own units). Also the spread (std/median) of the camera-height scale over the median
scale. Frames without a usable road are counted (``no_road``), not scored.

    python benchmarks/metric_depth.py --checkpoint runs/dyna_depthformer_cpu_two_view [--recipe monodepth2]
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # helpers.load_recipe: the recipes are scripts

from helpers import load_recipe  # noqa: E402

from dyna_geom.selfsup.builders import build_dataset  # noqa: E402
from dyna_geom.selfsup.evaluation import (  # noqa: E402
    MetricDepthEvaluator,
    evaluate_depth,
    parameter_device,
)
from dyna_geom.selfsup.loader import load_task  # noqa: E402


def measure(recipe: str, checkpoint: str) -> dict[str, float]:
    """The three AbsRels, the frames without a road and the scale spread of one run: the
    ``metric`` row of ``evaluate`` (:class:`~dyna_geom.selfsup.evaluation.MetricDepthEvaluator`)
    beside the median-scaled and the unscaled depth."""
    task, cfg = load_task(load_recipe(recipe).SPEC, checkpoint)
    task.eval()
    test = build_dataset(cfg.data, "test")
    metric = MetricDepthEvaluator(cfg.eval, cfg.data.camera_height)
    preds: list[torch.Tensor] = []

    def predict(batch: Mapping[str, Any]) -> torch.Tensor:
        preds.append(task.predict_batch(batch))
        return preds[-1]

    device = parameter_device(task)
    median = evaluate_depth(predict, test, cfg.eval, device, metric=metric).summary()
    unscaled = replace(cfg.eval, median_scaling=False)  # the same predictions, once more
    raw = evaluate_depth(lambda batch: preds.pop(0), test, unscaled)
    m = metric.summary()
    return {
        "frames": m["frames"],
        "no_road": m["no_road"],
        "abs_rel_median": median["metrics"]["abs_rel"],
        "abs_rel_camera_height": m["metrics"]["abs_rel"],
        "abs_rel_raw": raw.summary()["metrics"]["abs_rel"],
        "scale_ratio_median": m["scale_ratio"]["median"],
        "scale_ratio_spread": m["scale_ratio"]["std_over_median"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True, help="a run folder or model file")
    parser.add_argument("--recipe", default="dyna_depthformer", help="or monodepth2")
    args = parser.parse_args()
    torch.set_num_threads(1)
    for key, value in measure(args.recipe, args.checkpoint).items():
        print(f"{key}: {value:.4f}" if isinstance(value, float) else f"{key}: {value}")


if __name__ == "__main__":
    main()
