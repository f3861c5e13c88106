"""Metric depth on the synthetic test split: median scaling against the camera height.

For a trained run, each test frame's depth is scaled three ways and scored (AbsRel over all
valid pixels, per image, averaged): by the median ratio to the ground truth (the benchmark's
protocol, which needs the ground truth), by the camera height (``dyna_geom.ground.depth_scale``
with the item's true height, as a rig's calibration gives it), and not at all (the model's
own units). Also the spread (std/median) of the camera-height scale over the median scale.

    python benchmarks/metric_depth.py --checkpoint runs/dyna_depthformer_cpu_two_view [--recipe monodepth2]
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # helpers.load_recipe: the recipes are scripts

from helpers import load_recipe  # noqa: E402

from dyna_geom.ground import depth_scale  # noqa: E402
from dyna_geom.selfsup.builders import build_dataset  # noqa: E402
from dyna_geom.selfsup.evaluation import _collated  # noqa: E402
from dyna_geom.selfsup.loader import load_task  # noqa: E402


def _abs_rel(pred: torch.Tensor, gt: torch.Tensor) -> float:
    valid = gt > 0
    return float(((pred[valid].clamp(1e-3, 80.0) - gt[valid]).abs() / gt[valid]).mean())


def measure(recipe: str, checkpoint: str, batch_size: int = 8) -> dict[str, float]:
    """The three AbsRels, the frames without a road and the scale spread of one run."""
    task, cfg = load_task(load_recipe(recipe).SPEC, checkpoint)
    task.eval()
    rows: dict[str, list[float]] = {"median": [], "camera_height": [], "raw": [], "ratio": []}
    failed = 0
    with torch.no_grad():
        for batch in _collated(build_dataset(cfg.data, "test"), batch_size):
            pred = task.predict_batch(batch).float()
            scale, ok = depth_scale(pred, batch["K"], batch["camera_height"])
            for i in range(pred.shape[0]):
                gt = batch["depth"][i]
                median = float(gt[gt > 0].median() / pred[i][gt > 0].median())
                rows["median"].append(_abs_rel(pred[i] * median, gt))
                rows["raw"].append(_abs_rel(pred[i], gt))
                if not bool(ok[i]):
                    failed += 1
                    continue
                rows["camera_height"].append(_abs_rel(pred[i] * float(scale[i]), gt))
                rows["ratio"].append(float(scale[i]) / median)
    ratio = np.asarray(rows["ratio"])
    return {
        "frames": len(rows["median"]),
        "no_road": failed,
        "abs_rel_median": float(np.mean(rows["median"])),
        "abs_rel_camera_height": float(np.mean(rows["camera_height"])),
        "abs_rel_raw": float(np.mean(rows["raw"])),
        "scale_ratio_median": float(np.median(ratio)) if len(ratio) else math.nan,
        "scale_ratio_spread": float(ratio.std() / np.median(ratio)) if len(ratio) else math.nan,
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
