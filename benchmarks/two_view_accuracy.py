"""The two-view pose's accuracy on the synthetic test pairs (docs/alignment.md, "Which pose").

For each size, every (target, previous frame) pair of the test split: the rotation and
direction errors of :func:`~dyna_geom.epipolar.two_view_pose` and the ratio of the metric
length to the true one, for the plane sweep (:func:`~dyna_geom.epipolar.road_height`, the
layer's) and for the alternative of triangulating the road's flow and fitting its plane
(:func:`~dyna_geom.epipolar.triangulate_flow` + :func:`~dyna_geom.ground.fit_ground_plane` with
a band of ±0.15 in log height and no share required: the noisy triangulation needs both).

    python benchmarks/two_view_accuracy.py [--pairs 200] [--sizes 128x448 64x224]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch

from dyna_geom.data import SyntheticScenes
from dyna_geom.epipolar import road_height, triangulate_flow, two_view_pose
from dyna_geom.ground import fit_ground_plane
from dyna_geom.metrics.pose import pose_errors


def _angles(est: torch.Tensor, true: torch.Tensor) -> tuple[float, float]:
    """Rotation and direction errors in degrees (``dyna_geom.metrics.pose_errors``)."""
    errors = pose_errors(est[None].double(), true[None].double())
    return float(errors["rot_deg"][0]), float(errors["dir_deg"][0])


def _triangulated_height(est, K: torch.Tensor, height: int) -> float:
    rows = torch.zeros_like(est.inliers)
    rows[..., height - height // 4 :, :] = True
    points, valid = triangulate_flow(est.flow, est.src_T_tgt, K, est.inliers & rows)
    plane = fit_ground_plane(points.double(), valid, tolerance=0.15, min_fraction=0.0)
    return float(plane.height[0])


def measure(height: int, width: int, pairs: int, estimator: str) -> dict[str, float]:
    """The figures of one size (medians, interquartile ranges, flag counts, ms per pair)."""
    ds = SyntheticScenes("test", height=height, width=width, frame_ids=(0, -1), length=pairs)
    rot, dirs, sweep, tri, flagged, seconds = [], [], [], [], 0, 0.0
    for i in range(pairs):
        item = ds[i]
        tgt, src, K = item["image"][:1], item["image"][1:], item["K"][None]
        start = time.perf_counter()
        est = two_view_pose(tgt, src, K, estimator=estimator)  # type: ignore[arg-type]
        h, ok = road_height(tgt, src, K, est.src_T_tgt)
        seconds += time.perf_counter() - start
        if not bool(est.usable[0] & ok[0]):
            flagged += 1
            continue
        r, d = _angles(est.src_T_tgt[0], item["pose"][0])
        rot.append(r)
        dirs.append(d)
        true_len = float(item["pose"][0, :3, 3].norm())
        sweep.append(float(item["camera_height"]) / float(h[0]) / true_len)
        tri.append(float(item["camera_height"]) / _triangulated_height(est, K, height) / true_len)

    def q(x: list[float]) -> tuple[float, float, float]:
        a = np.asarray(x, dtype=np.float64)
        a = a[np.isfinite(a)]
        if not len(a):
            return (math.nan, math.nan, math.nan)
        return tuple(float(v) for v in np.percentile(a, [25, 50, 75]))  # type: ignore[return-value]

    return {
        "pairs": pairs,
        "flagged": flagged,
        "rot": q(rot),
        "dir": q(dirs),
        "dir_mean": float(np.mean(dirs)),
        "sweep": q(sweep),
        "sweep_spread": float(np.std(sweep) / np.median(sweep)),
        "tri": q(tri),
        "ms": 1000 * seconds / pairs,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=200)
    parser.add_argument("--sizes", nargs="+", default=["128x448", "64x224"])
    parser.add_argument("--estimator", default="opencv")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(
        "| size | flagged | rotation (deg) median [IQR] | direction (deg) median [IQR], mean "
        "| length / true: plane sweep, median [IQR], std/median | length / true: triangulated "
        "plane fit | ms per pair |"
    )
    print("|---|---|---|---|---|---|---|")
    for size in args.sizes:
        h, w = (int(v) for v in size.split("x"))
        m = measure(h, w, args.pairs, args.estimator)
        r, d, s, t = m["rot"], m["dir"], m["sweep"], m["tri"]
        print(
            f"| {size} | {m['flagged']}/{m['pairs']} | {r[1]:.3f} [{r[0]:.3f}-{r[2]:.3f}] "
            f"| {d[1]:.2f} [{d[0]:.2f}-{d[2]:.2f}], {m['dir_mean']:.2f} "
            f"| {s[1]:.3f} [{s[0]:.3f}-{s[2]:.3f}], {m['sweep_spread']:.3f} "
            f"| {t[1]:.3f} [{t[0]:.3f}-{t[2]:.3f}] | {m['ms']:.0f} |"
        )


if __name__ == "__main__":
    main()
