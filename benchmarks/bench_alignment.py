"""align_pose on 48 (t, t-1) pairs of the SyntheticScenes test split at 64x224, with the true
depth: time per batch against Adam on the same robust cost, and rotation / translation-direction
error against OpenCV's feature-based relative pose (ORB or SIFT matches, RANSAC essential
matrix, recoverPose), also at the native 192x640.

- **Start** of align_pose and Adam: identity rotation and 60 % of the true translation turned
  10 deg off its direction (a pose network's typical error); one row starts from the identity
  pose. OpenCV needs no start.
- **align_pose**: its defaults (3 pyramid levels, 10 LM iterations per level, Huber 0.05),
  sky (depth 0) masked by ``valid``, the static mask (``weights = 1 - dynamic_mask``) or not;
  both ``method`` values where it has the option (the default first).
- **Adam** minimises the same cost (mean Huber penalty of the per-channel residual of
  ``dyna_geom.warping.warp`` over the valid, weighted pixels, the same left increment on
  ``se(3)``) on the same 3-level pyramid: 15 steps on each coarse level, then full resolution
  until every pair's cost is within 0.1 % of align_pose's final cost, or 300 full-resolution
  steps. Learning rates 2e-2 m (translation) and 1e-3 rad (rotation): the fastest of
  {2e-2, 5e-2} m x {5e-4, 1e-3} rad x {15, 30} coarse steps on the first 8 pairs.
  ``ours_iters`` is align_pose's mean LM iterations per pair (all levels, accepted and
  rejected), ``ref_iters`` Adam's mean steps to reach that cost (all levels).
- **OpenCV**: grey 8-bit images, ``ORB_create(nfeatures=2000)`` (the default 31 px patch and
  edge, and a 15 px variant that fits a 64 px high image) with cross-checked Hamming matches, or
  ``SIFT_create()`` with Lowe's ratio test (0.75); ``findEssentialMat(RANSAC, prob 0.999,
  threshold 1 px)`` and ``recoverPose`` (its translation has unit norm: only the direction is
  compared). ``failures``: pairs with fewer than 8 matches or a degenerate essential matrix;
  their errors are left out of the medians.
- Errors from :class:`~dyna_geom.metrics.PoseEvaluator` (medians) and
  :func:`~dyna_geom.metrics.pose_errors` (90th percentiles); ``ms_per_pair``: the
  estimation alone (OpenCV: detection, matching and RANSAC; align_pose: the batch of 48 / 48).

Run: ``python benchmarks/bench_alignment.py [--quick] [--threads 1]``.
"""

from __future__ import annotations

import argparse
import inspect
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).parent))
from _timing import compare, machine_info  # noqa: E402

from dyna_geom.alignment import align_pose  # noqa: E402
from dyna_geom.data import SyntheticScenes  # noqa: E402
from dyna_geom.geometry import pose_from_axis_angle, scale_intrinsics  # noqa: E402
from dyna_geom.metrics import PoseEvaluator, pose_errors  # noqa: E402
from dyna_geom.warping import warp  # noqa: E402

#: Why a row may show a ratio below 1 (read by benchmarks/run_all.py).
SLOW_EXPLANATIONS: dict[str, str] = {
    "align_pose": "an Adam step (one warp forward and backward) costs less than an LM iteration "
    "(the warp of the image and its gradients, the 6x6 normal equations of every pair, the "
    "trial warp), so LM is ahead only while Adam needs clearly more steps than LM iterations "
    "(1.6-1.9x in the run of docs/benchmarks.md); LM needs no learning rate and stops by "
    "itself, Adam's rates were tuned on these very pairs.",
}

DELTA = 0.05  # align_pose's default huber_delta
ADAM_LR_TRANSLATION = 2e-2
ADAM_LR_ROTATION = 1e-3
ADAM_COARSE_STEPS = 15
ADAM_FINE_CAP = 300
LEVELS = 3
ADAM = "Adam, same Huber cost and pyramid, to the same cost"
ADAM_CAP = ADAM_COARSE_STEPS * (LEVELS - 1) + ADAM_FINE_CAP  # steps in all


def _pairs(n: int, height: int, width: int) -> dict[str, torch.Tensor]:
    ds = SyntheticScenes("test", height=height, width=width, frame_ids=(0, -1))
    items = [ds[i] for i in range(n)]
    return {
        "image_tgt": torch.stack([it["image"][0] for it in items]),
        "image_src": torch.stack([it["image"][1] for it in items]),
        "depth_tgt": torch.stack([it["depth"] for it in items]),
        "K": torch.stack([it["K"] for it in items]),
        "pose": torch.stack([it["pose"][0] for it in items]),
        "static": 1.0 - torch.stack([it["dynamic_mask"] for it in items]),
    }


def _rough_start(pose: torch.Tensor) -> torch.Tensor:
    """Identity rotation, 60 % of the translation turned 10 deg (about a random perpendicular)."""
    B = pose.shape[0]
    t = pose[:, :3, 3]
    axis = torch.linalg.cross(torch.randn(B, 3, generator=torch.Generator().manual_seed(0)), t)
    axis = math.radians(10.0) * axis / axis.norm(dim=1, keepdim=True)
    turn = pose_from_axis_angle(axis, torch.zeros_like(t))[:, :3, :3]
    init = torch.eye(4).repeat(B, 1, 1)
    init[:, :3, 3] = 0.6 * (turn @ t[..., None])[..., 0]
    return init


def _errors(pred: torch.Tensor, gt: torch.Tensor, failures: int = 0) -> dict[str, Any]:
    ev = PoseEvaluator()
    ev.update(pred, gt)
    s = ev.summary()
    e = pose_errors(pred, gt)
    return {
        "rot_deg_median": round(s["rot_deg_median"], 3),
        "rot_deg_p90": round(float(e["rot_deg"].quantile(0.9)), 3),
        "dir_deg_median": round(s["dir_deg_median"], 2),
        "dir_deg_p90": round(float(e["dir_deg"].quantile(0.9)), 2),
        "failures": failures,
        "pairs": int(pred.shape[0]) + failures,
    }


# ---------------------------------------------------------------- Adam on the same cost
def _pyramid(p: dict[str, torch.Tensor], weights: torch.Tensor) -> list[tuple[torch.Tensor, ...]]:
    """Coarsest first, as align_pose builds it: area averaging, a coarse pixel valid only where
    every fine pixel it covers is, K scaled exactly."""
    H, W = p["image_tgt"].shape[-2:]
    out = []
    for k in range(LEVELS - 1, -1, -1):
        h, w = H >> k, W >> k
        if k == 0:
            out.append((p["image_tgt"], p["image_src"], p["depth_tgt"], p["K"], weights))
            continue

        def down(x: torch.Tensor, h: int = h, w: int = w) -> torch.Tensor:
            return F.interpolate(x, size=(h, w), mode="area")

        wts = torch.where(down((weights > 0).float()) > 0.999, down(weights), torch.zeros(()))
        K = scale_intrinsics(p["K"], w / W, h / H)
        out.append((down(p["image_tgt"]), down(p["image_src"]), down(p["depth_tgt"]), K, wts))
    return out


def _huber_cost(level: tuple[torch.Tensor, ...], pose: torch.Tensor) -> torch.Tensor:
    """align_pose's cost, per pair ``(B,)``."""
    image_tgt, image_src, depth, K, weights = level
    warped, valid = warp(image_src, depth, pose, K)
    r = warped - image_tgt
    a = r.abs()
    penalty = torch.where(a <= DELTA, 0.5 * r * r, DELTA * (a - 0.5 * DELTA))
    w = weights * valid.to(r.dtype)
    return (penalty * w).sum((1, 2, 3)) / (w.sum((1, 2, 3)) * r.shape[1]).clamp(min=1e-12)


def _adam(
    levels: list[tuple[torch.Tensor, ...]], init: torch.Tensor, target: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The pose and, per pair, the steps (all levels) until its cost first reached ``target``
    (``-1``: not within the cap)."""
    B = init.shape[0]
    rho = torch.zeros(B, 3, requires_grad=True)
    phi = torch.zeros(B, 3, requires_grad=True)
    opt = torch.optim.Adam(
        [{"params": [rho], "lr": ADAM_LR_TRANSLATION}, {"params": [phi], "lr": ADAM_LR_ROTATION}]
    )
    reached = torch.full((B,), -1, dtype=torch.long)
    steps = 0
    for i, level in enumerate(levels):
        fine = i == len(levels) - 1
        for _ in range(ADAM_FINE_CAP + 1 if fine else ADAM_COARSE_STEPS):
            cost = _huber_cost(level, pose_from_axis_angle(phi, rho) @ init)
            if fine:
                hit = (cost.detach() <= target * 1.001) & (reached < 0)
                reached[hit] = steps
                if bool((reached >= 0).all()) or steps >= ADAM_CAP:
                    break
            opt.zero_grad()
            cost.sum().backward()
            opt.step()
            steps += 1
    return (pose_from_axis_angle(phi, rho) @ init).detach(), reached


# ---------------------------------------------------------------- OpenCV feature-based pose
def _grey(image: torch.Tensor) -> np.ndarray:
    import cv2

    rgb = (image.permute(1, 2, 0).numpy() * 255.0).round().astype(np.uint8)
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


def _opencv_pose(
    p: dict[str, torch.Tensor], detector: str
) -> tuple[torch.Tensor, torch.Tensor, int, float, float]:
    """Feature-based ``src_T_tgt`` (unit translation) of every pair that succeeds: the poses,
    the true poses of those pairs, the failures, ms per pair and the median match count."""
    import cv2

    preds, gts, failures, matches = [], [], 0, []
    elapsed = 0.0
    for i in range(p["pose"].shape[0]):
        g_tgt, g_src = _grey(p["image_tgt"][i]), _grey(p["image_src"][i])
        K = p["K"][i].double().numpy()
        t0 = time.perf_counter()
        pose = None
        if detector == "SIFT":
            det = cv2.SIFT_create()
        elif detector == "ORB":
            det = cv2.ORB_create(nfeatures=2000)
        else:  # ORB with a 15 px patch and border (the default 31 px leaves no room at 64 px)
            det = cv2.ORB_create(nfeatures=2000, edgeThreshold=15, patchSize=15)
        k_tgt, d_tgt = det.detectAndCompute(g_tgt, None)
        k_src, d_src = det.detectAndCompute(g_src, None)
        if d_tgt is not None and d_src is not None and len(k_tgt) >= 8 and len(k_src) >= 8:
            if detector == "SIFT":
                knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d_tgt, d_src, k=2)
                m = [
                    a for a, b in (x for x in knn if len(x) == 2) if a.distance < 0.75 * b.distance
                ]
            else:
                m = list(cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(d_tgt, d_src))
            matches.append(len(m))
            if len(m) >= 8:
                pts_tgt = np.float64([k_tgt[a.queryIdx].pt for a in m])
                pts_src = np.float64([k_src[a.trainIdx].pt for a in m])
                try:
                    E, inliers = cv2.findEssentialMat(
                        pts_tgt, pts_src, K, method=cv2.RANSAC, prob=0.999, threshold=1.0
                    )
                    if E is not None and E.shape[0] >= 3:
                        # x_src = R x_tgt + t: recoverPose gives src_T_tgt up to scale
                        _, R, t, _ = cv2.recoverPose(E[:3], pts_tgt, pts_src, K, mask=inliers)
                        pose = np.eye(4)
                        pose[:3, :3], pose[:3, 3] = R, t[:, 0]
                except cv2.error:  # degenerate configurations (e.g. solvePoly)
                    pose = None
        else:
            matches.append(0)
        elapsed += time.perf_counter() - t0
        if pose is None:
            failures += 1
        else:
            preds.append(torch.from_numpy(pose))
            gts.append(p["pose"][i].double())
    n = p["pose"].shape[0]
    empty = torch.zeros(0, 4, 4, dtype=torch.float64)
    return (
        torch.stack(preds) if preds else empty,
        torch.stack(gts) if gts else empty,
        failures,
        1e3 * elapsed / n,
        float(np.median(matches)) if matches else 0.0,
    )


def _opencv_rows(p: dict[str, torch.Tensor], size: str) -> list[dict[str, Any]]:
    try:
        import cv2
    except ImportError:
        return [{"name": f"OpenCV feature pose {size}", "note": "cv2 is not installed"}]
    detectors = ["ORB", "ORB15"] + (["SIFT"] if hasattr(cv2, "SIFT_create") else [])
    names = {"ORB": "ORB (31 px patch)", "ORB15": "ORB (15 px patch)", "SIFT": "SIFT"}
    rows = []
    for det in detectors:
        pred, gt, failures, ms, matches = _opencv_pose(p, det)
        row: dict[str, Any] = {
            "name": f"OpenCV {names[det]} + essential matrix, {size}",
            "reference": f"median {matches:.0f} matches",
        }
        if pred.shape[0]:
            row.update(_errors(pred, gt, failures))
        else:
            row.update(failures=failures, pairs=failures)
        row["ms_per_pair"] = round(ms, 2)
        rows.append(row)
    return rows


# ---------------------------------------------------------------- align_pose rows
def _methods() -> list[str | None]:
    """align_pose's ``method`` values, the default first (``[None]`` if it has no option)."""
    param = inspect.signature(align_pose).parameters.get("method")
    if param is None:
        return [None]
    default = str(param.default)
    return [default] + [m for m in ("inverse", "forward") if m != default]


def _align(
    p: dict[str, torch.Tensor], init: torch.Tensor, method: str | None, static: bool, **kw: Any
) -> tuple[torch.Tensor, Any]:
    if method is not None:
        kw["method"] = method
    if static:
        kw["weights"] = p["static"]
    return align_pose(
        p["image_tgt"], p["image_src"], p["depth_tgt"], p["K"], init, valid=p["depth_tgt"] > 0, **kw
    )


def _label(method: str | None) -> str:
    return "align_pose" if method is None else f"align_pose ({method})"


def run(quick: bool = False) -> list[dict[str, Any]]:
    n = 12 if quick else 48
    repeats = 1 if quick else 3
    rows: list[dict[str, Any]] = []
    p = _pairs(n, 64, 224)
    B = p["pose"].shape[0]
    size = f"{B} pairs 64x224"
    init = _rough_start(p["pose"])
    weights = p["static"] * (p["depth_tgt"] > 0).float()
    levels = _pyramid(p, weights)
    methods = _methods()

    # time per batch: align_pose against Adam to the same final cost, interleaved
    for method in methods:
        pose, info = _align(p, init, method, static=True)
        target = info.cost
        adam_pose, reached = _adam(levels, init, target)
        timing = compare(
            f"{_label(method)} B={B} 3x64x224, static mask",
            lambda method=method: _align(p, init, method, static=True),
            {ADAM: lambda target=target: _adam(levels, init, target)},
            repeats=repeats,
            warmup=0,
        )[0]
        steps = torch.where(reached >= 0, reached, torch.full_like(reached, ADAM_CAP))
        timing.update(
            ours_iters=round(float(info.iterations.float().mean()), 1),
            ref_iters=round(float(steps.float().mean()), 1),
            ref_reached=f"{int((reached >= 0).sum())}/{B}",
            ms_per_pair=round(timing["ours_ms"] / B, 1),
        )
        rows.append(timing)
        rows.append({"name": f"{_label(method)}, true depth + static mask, {size}", **_errors(pose, p["pose"], 0),
                     "ms_per_pair": round(timing["ours_ms"] / B, 1)})  # fmt: skip
        if method == methods[0]:
            rows.append({"name": f"Adam to {_label(method)}'s cost, true depth + static mask, {size}",
                         **_errors(adam_pose, p["pose"]), "ms_per_pair": round(timing["ref_ms"] / B, 1)})  # fmt: skip
        t0 = time.perf_counter()
        pose, info = _align(p, init, method, static=False)
        rows.append({"name": f"{_label(method)}, true depth, no mask, {size}", **_errors(pose, p["pose"]),
                     "ms_per_pair": round(1e3 * (time.perf_counter() - t0) / B, 1)})  # fmt: skip
    t0 = time.perf_counter()
    pose, info = _align(p, torch.eye(4).repeat(B, 1, 1), methods[0], static=True)
    rows.append({"name": f"{_label(methods[0])} from the identity pose, static mask, {size}",
                 **_errors(pose, p["pose"]), "ms_per_pair": round(1e3 * (time.perf_counter() - t0) / B, 1)})  # fmt: skip
    rows.append(
        {
            "name": f"the start (identity rotation, 0.6 t turned 10 deg), {size}",
            **_errors(init, p["pose"]),
        }
    )
    rows += _opencv_rows(p, "64x224")

    # the native render size, where ORB's default patch fits
    nn = 6 if quick else n
    q = _pairs(nn, 192, 640)
    init_q = _rough_start(q["pose"])
    t0 = time.perf_counter()
    pose, info = _align(q, init_q, methods[0], static=True)
    rows.append({"name": f"{_label(methods[0])}, true depth + static mask, {nn} pairs 192x640",
                 **_errors(pose, q["pose"]), "ms_per_pair": round(1e3 * (time.perf_counter() - t0) / nn, 1)})  # fmt: skip
    t0 = time.perf_counter()
    pose, info = _align(q, init_q, methods[0], static=True, levels=LEVELS + 1)
    rows.append({"name": f"{_label(methods[0])} levels=4, true depth + static mask, {nn} pairs 192x640",
                 **_errors(pose, q["pose"]), "ms_per_pair": round(1e3 * (time.perf_counter() - t0) / nn, 1)})  # fmt: skip
    rows += _opencv_rows(q, "192x640")
    return rows


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--quick", action="store_true")
    p.add_argument("--threads", type=int, default=None)
    args = p.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    print(machine_info())
    for r in run(args.quick):
        print(r)


if __name__ == "__main__":
    main()
