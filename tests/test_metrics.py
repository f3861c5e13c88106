"""Tests of dyna_geom.metrics against a literal numpy transcription of the standard protocol.

Provenance of the references written here: monodepth2 / ManyDepth ``evaluate_depth.py``:
``compute_errors`` (numpy), the per-image loop (``cv2.resize`` of the disparity to the GT size,
``1 / disp``, the ``eigen`` Garg crop from fractions ``.astype(np.int32)``, ``gt > 0`` for other
splits, Cityscapes: GT rows ``[:round(0.75 H)]`` then ``[256:, 192:1856]``), ``np.median``
ratios, clamping to ``[1e-3, 80]``, and the mean over images. Tolerances: 1e-9 where both sides
compute in float64; 1e-5 where the reference resizes in float32 with OpenCV.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from dyna_geom.metrics import (
    METRIC_KEYS,
    DepthEvaluator,
    cityscapes_crop_mask,
    depth_metrics,
    evaluation_mask,
    garg_crop_mask,
    median,
)

MIN_DEPTH, MAX_DEPTH = 1e-3, 80.0


def np_compute_errors(gt: np.ndarray, pred: np.ndarray) -> tuple[float, ...]:
    thresh = np.maximum((gt / pred), (pred / gt))
    a1 = (thresh < 1.25).mean()
    a2 = (thresh < 1.25**2).mean()
    a3 = (thresh < 1.25**3).mean()
    rmse = (gt - pred) ** 2
    rmse = np.sqrt(rmse.mean())
    rmse_log = (np.log(gt) - np.log(pred)) ** 2
    rmse_log = np.sqrt(rmse_log.mean())
    abs_rel = np.mean(np.abs(gt - pred) / gt)
    sq_rel = np.mean(((gt - pred) ** 2) / gt)
    return abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3


def np_evaluate(pred_disps, gt_depths, split="eigen", median_scaling=True):
    """The per-image loop of monodepth2/ManyDepth evaluate_depth.py, transcribed."""
    cv2 = pytest.importorskip("cv2")
    errors, ratios = [], []
    for pred_disp, gt_depth in zip(pred_disps, gt_depths):
        gt_height, gt_width = gt_depth.shape[:2]
        if split == "cityscapes":
            gt_height = int(round(gt_height * 0.75))
            gt_depth = gt_depth[:gt_height]
        pred_disp = cv2.resize(pred_disp.astype(np.float32), (gt_width, gt_height))
        pred_depth = 1 / pred_disp
        if split == "cityscapes":
            gt_depth = gt_depth[256:, 192:1856]
            pred_depth = pred_depth[256:, 192:1856]
        if split == "eigen":
            mask = np.logical_and(gt_depth > MIN_DEPTH, gt_depth < MAX_DEPTH)
            crop = np.array(
                [
                    0.40810811 * gt_height,
                    0.99189189 * gt_height,
                    0.03594771 * gt_width,
                    0.96405229 * gt_width,
                ]
            ).astype(np.int32)
            crop_mask = np.zeros(mask.shape)
            crop_mask[crop[0] : crop[1], crop[2] : crop[3]] = 1
            mask = np.logical_and(mask, crop_mask)
        elif split == "cityscapes":
            mask = np.logical_and(gt_depth > MIN_DEPTH, gt_depth < MAX_DEPTH)
        else:
            mask = gt_depth > 0
        pred_depth = pred_depth[mask]
        gt_depth = gt_depth[mask]
        if median_scaling:
            ratio = np.median(gt_depth) / np.median(pred_depth)
            ratios.append(ratio)
            pred_depth *= ratio
        pred_depth[pred_depth < MIN_DEPTH] = MIN_DEPTH
        pred_depth[pred_depth > MAX_DEPTH] = MAX_DEPTH
        errors.append(np_compute_errors(gt_depth, pred_depth))
    return np.array(errors).mean(0), np.array(ratios)


def _sparse_gt(H: int, W: int, rng: np.random.Generator, density=0.3, hi=90.0) -> np.ndarray:
    gt = rng.uniform(0.5, hi, size=(H, W))
    gt[rng.random((H, W)) > density] = 0.0
    return gt


def _pred_disp_for(gt: np.ndarray, h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    # a smooth-ish positive disparity at network resolution, unrelated scale
    base = rng.uniform(0.02, 0.5, size=(h, w))
    return base.astype(np.float32)


# ---------------------------------------------------------------- depth_metrics
@given(st.integers(0, 10_000), st.booleans())
def test_depth_metrics_parity_numpy(seed: int, median_scaling: bool) -> None:
    rng = np.random.default_rng(seed)
    B, H, W = 2, 7, 9
    gt = np.stack([_sparse_gt(H, W, rng, density=0.6) for _ in range(B)])[:, None]
    pred = rng.uniform(0.5, 60.0, size=(B, 1, H, W))
    out = depth_metrics(torch.from_numpy(pred), torch.from_numpy(gt), median_scaling=median_scaling)
    for b in range(B):
        m = (gt[b, 0] > MIN_DEPTH) & (gt[b, 0] < MAX_DEPTH)
        if not m.any():
            assert all(math.isnan(float(out[k][b])) for k in METRIC_KEYS)
            continue
        g, p = gt[b, 0][m], pred[b, 0][m].copy()
        if median_scaling:
            p *= np.median(g) / np.median(p)
        p = np.clip(p, MIN_DEPTH, MAX_DEPTH)
        ref = np_compute_errors(g, p)
        for k, r in zip(METRIC_KEYS, ref):
            assert float(out[k][b]) == pytest.approx(float(r), rel=1e-9, abs=1e-12)


@given(st.floats(1e-3, 1e3), st.integers(0, 1000))
def test_depth_metrics_perfect_and_scale_invariant(scale: float, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    gt = 1.0 + 70.0 * torch.rand(3, 1, 6, 8, generator=g, dtype=torch.float64)
    perfect = depth_metrics(gt.clone(), gt)
    for k in ("abs_rel", "sq_rel", "rmse", "rmse_log"):
        assert float(perfect[k].abs().max()) < 1e-12
    for k in ("a1", "a2", "a3"):
        assert perfect[k].tolist() == [1.0, 1.0, 1.0]
    pred = gt * (1 + 0.3 * torch.rand(3, 1, 6, 8, generator=g, dtype=torch.float64))
    a, b = depth_metrics(pred, gt), depth_metrics(scale * pred, gt)
    for k in METRIC_KEYS:
        torch.testing.assert_close(a[k], b[k], rtol=1e-9, atol=1e-12)
    # without median scaling a global scale is an error
    half = depth_metrics(0.5 * gt, gt, median_scaling=False)
    assert half["abs_rel"].tolist() == pytest.approx([0.5, 0.5, 0.5])


def test_depth_metrics_batching_valid_and_empty() -> None:
    g = torch.Generator().manual_seed(1)
    gt = 1.0 + 50 * torch.rand(3, 1, 5, 6, generator=g)
    pred = 1.0 + 50 * torch.rand(3, 1, 5, 6, generator=g)
    full = depth_metrics(pred, gt)
    for b in range(3):
        one = depth_metrics(pred[b : b + 1], gt[b : b + 1])
        for k in METRIC_KEYS:
            assert full[k].shape == (3,) and full[k].dtype == torch.float64
            assert float(one[k][0]) == float(full[k][b])
    valid = torch.zeros_like(gt, dtype=torch.bool)
    valid[1, :, 1:4] = True
    masked = depth_metrics(pred, gt, valid=valid)
    assert math.isnan(float(masked["abs_rel"][0])) and not math.isnan(float(masked["abs_rel"][1]))
    ref = depth_metrics(pred[1:2, :, 1:4], gt[1:2, :, 1:4])
    assert float(masked["rmse"][1]) == pytest.approx(float(ref["rmse"][0]), rel=1e-12)


def test_median_is_numpy_median() -> None:
    for n in (1, 2, 5, 10):
        x = np.random.default_rng(n).random(n)
        assert float(median(torch.from_numpy(x))) == pytest.approx(float(np.median(x)), rel=1e-15)
    with pytest.raises(ValueError, match="empty"):
        median(torch.zeros(0))


def test_depth_metrics_errors() -> None:
    x = torch.rand(1, 1, 4, 4) + 1
    with pytest.raises(ValueError, match="pred must have shape"):
        depth_metrics(x[0], x[0])
    with pytest.raises(ValueError, match="gt must have the shape"):
        depth_metrics(x, torch.rand(1, 1, 4, 5))
    with pytest.raises(ValueError, match="positive"):
        depth_metrics(x - 2, x)
    with pytest.raises(ValueError, match="valid must be a bool"):
        depth_metrics(x, x, valid=torch.ones(1, 1, 4, 4))
    with pytest.raises(ValueError, match="min_depth"):
        depth_metrics(x, x, min_depth=5.0, max_depth=1.0)


# ---------------------------------------------------------------- crops
@given(st.integers(1, 400), st.integers(1, 1300))
def test_garg_crop_matches_numpy_formula(H: int, W: int) -> None:
    crop = np.array([0.40810811 * H, 0.99189189 * H, 0.03594771 * W, 0.96405229 * W]).astype(
        np.int32
    )
    ref = np.zeros((H, W))
    ref[crop[0] : crop[1], crop[2] : crop[3]] = 1
    assert np.array_equal(garg_crop_mask(H, W).numpy(), ref.astype(bool))


def test_cityscapes_crop() -> None:
    ref = np.zeros((768, 2048), dtype=bool)
    ref[256:, 192:1856] = True
    assert np.array_equal(cityscapes_crop_mask(768, 2048).numpy(), ref)
    half = cityscapes_crop_mask(384, 1024)
    ref_half = np.zeros((384, 1024), dtype=bool)
    ref_half[128:, 96:928] = True
    assert np.array_equal(half.numpy(), ref_half)
    with pytest.raises(ValueError, match="positive"):
        garg_crop_mask(0, 10)
    with pytest.raises(ValueError, match="protocol"):
        evaluation_mask(torch.rand(4, 4), "kitti")


# ---------------------------------------------------------------- evaluator vs the protocol loop
@pytest.mark.parametrize("split", ["eigen", "eigen_benchmark", "none"])
@pytest.mark.parametrize("median_scaling", [True, False])
def test_evaluator_parity_monodepth2_loop(split: str, median_scaling: bool) -> None:
    rng = np.random.default_rng(0)
    sizes = [(60, 200), (57, 190), (62, 205)]  # KITTI-like aspect, varying per image
    gts = [_sparse_gt(H, W, rng) for H, W in sizes]
    disps = [_pred_disp_for(g, 24, 80, rng) for g in gts]
    ev = DepthEvaluator(protocol=split, median_scaling=median_scaling)
    for d, g in zip(disps, gts):
        ev.update(torch.from_numpy(d)[None, None], torch.from_numpy(g), pred_is_disparity=True)
    ours = ev.metrics()
    if split == "none":
        # our "none" (valid range, no crop) is not a monodepth2 split: the loop, written out
        errs, ratios = [], []
        cv2 = pytest.importorskip("cv2")
        for d, g in zip(disps, gts):
            pdp = 1 / cv2.resize(d, (g.shape[1], g.shape[0]))
            m = (g > MIN_DEPTH) & (g < MAX_DEPTH)
            p, gg = pdp[m].astype(np.float64), g[m]
            if median_scaling:
                ratios.append(np.median(gg) / np.median(p))
                p = p * ratios[-1]
            errs.append(np_compute_errors(gg, np.clip(p, MIN_DEPTH, MAX_DEPTH)))
        ref, ref_ratios = np.array(errs).mean(0), np.array(ratios)
    else:
        ref, ref_ratios = np_evaluate(disps, gts, split=split, median_scaling=median_scaling)
    for k, r in zip(METRIC_KEYS, ref):
        assert ours[k] == pytest.approx(float(r), rel=1e-5, abs=1e-6), k
    if median_scaling:
        rs = ev.ratio_stats()
        med = np.median(ref_ratios)
        assert rs["median"] == pytest.approx(med, rel=1e-5)
        assert rs["std_over_median"] == pytest.approx(np.std(ref_ratios / med), rel=1e-4, abs=1e-7)
        assert rs["mean"] == pytest.approx(ref_ratios.mean(), rel=1e-5)
    assert ev.num_images == 3 and ev.num_skipped == 0


def test_evaluator_eigen_benchmark_keeps_far_gt() -> None:
    gt = torch.tensor([[10.0, 90.0], [0.0, 20.0]])
    assert evaluation_mask(gt, "eigen_benchmark").tolist() == [[True, True], [False, True]]
    assert evaluation_mask(gt, "none").tolist() == [[True, False], [False, True]]


def test_evaluator_parity_cityscapes_loop() -> None:
    rng = np.random.default_rng(1)
    gts = [_sparse_gt(1024, 2048, rng, density=0.05) for _ in range(2)]
    disps = [_pred_disp_for(g, 48, 128, rng) for g in gts]
    ev = DepthEvaluator(protocol="cityscapes")
    ev.update(
        [torch.from_numpy(d) for d in disps],
        [torch.from_numpy(g) for g in gts],
        pred_is_disparity=True,
    )
    ref, ref_ratios = np_evaluate(disps, gts, split="cityscapes")
    for k, r in zip(METRIC_KEYS, ref):
        assert ev.metrics()[k] == pytest.approx(float(r), rel=1e-5, abs=1e-6), k
    # the caller may pass ground truth that already lost its bottom 25 %
    ev2 = DepthEvaluator(protocol="cityscapes", gt_cropped=True)
    ev2.update(
        [torch.from_numpy(d) for d in disps],
        [torch.from_numpy(g[:768]) for g in gts],
        pred_is_disparity=True,
    )
    for k in METRIC_KEYS:
        assert ev2.metrics()[k] == pytest.approx(ev.metrics()[k], rel=1e-12)


def test_evaluator_depth_input_equals_disparity_input_and_resize_option() -> None:
    rng = np.random.default_rng(2)
    gt = torch.from_numpy(_sparse_gt(40, 120, rng))
    disp = torch.from_numpy(_pred_disp_for(None, 20, 60, rng)).double()
    a, b = DepthEvaluator(protocol="eigen"), DepthEvaluator(protocol="eigen")
    a.update(disp, gt, pred_is_disparity=True)
    b.update(1.0 / disp, gt)
    for k in METRIC_KEYS:
        assert a.metrics()[k] == pytest.approx(b.metrics()[k], rel=1e-12)
    c = DepthEvaluator(protocol="eigen", resize="depth")
    c.update(1.0 / disp, gt)
    assert c.metrics()["abs_rel"] != pytest.approx(a.metrics()["abs_rel"], rel=1e-9)
    assert c.settings()["resize"] == "depth"


def test_evaluator_skips_images_without_gt_and_records() -> None:
    ev = DepthEvaluator(protocol="eigen")
    gt = torch.rand(1, 1, 30, 90) * 50 + 1
    ev.update(gt.clone(), gt)
    ev.update(torch.rand(1, 1, 30, 90) + 1, torch.zeros(1, 1, 30, 90))  # no valid GT at all
    ev.update(torch.rand(1, 1, 30, 90) + 1, torch.full((1, 1, 30, 90), 100.0))  # all beyond 80 m
    s = ev.summary()
    assert s["num_images"] == 1 and s["num_skipped"] == 2
    assert all(math.isfinite(v) for v in s["metrics"].values())
    assert s["metrics"]["abs_rel"] == pytest.approx(0.0, abs=1e-6)
    empty = DepthEvaluator()
    assert all(math.isnan(v) for v in empty.metrics().values())
    empty.update(torch.rand(8, 8) + 1, torch.zeros(8, 8))
    assert empty.summary()["num_skipped"] == 1


def test_evaluator_region_metrics() -> None:
    rng = np.random.default_rng(3)
    ev = DepthEvaluator(protocol="none")
    ref: dict[str, dict[str, list[np.ndarray]]] = {
        part: {"per_image": [], "g": [], "p": []} for part in ("region", "static")
    }
    for i in range(4):
        gt = _sparse_gt(20, 30, rng, density=0.8, hi=70)
        pred = rng.uniform(1, 60, size=(20, 30))
        region = np.zeros((20, 30), dtype=bool)
        if i < 3:  # region sizes differ per image; the last image's region is empty
            region[2 : 5 + 4 * i, 3:20] = True
        ev.update(torch.from_numpy(pred), torch.from_numpy(gt), region=torch.from_numpy(region))
        m = (gt > MIN_DEPTH) & (gt < MAX_DEPTH)
        ratio = np.median(gt[m]) / np.median(pred[m])  # from the whole image, for both parts
        for part, sub in (("region", m & region), ("static", m & ~region)):
            if not sub.any():  # empty: counted, not averaged
                continue
            g, p = gt[sub], np.clip(pred[sub] * ratio, MIN_DEPTH, MAX_DEPTH)
            ref[part]["per_image"].append(np.array(np_compute_errors(g, p)))
            ref[part]["g"].append(g)
            ref[part]["p"].append(p)
    for part, got in (("region", ev.region_metrics()), ("static", ev.static_metrics())):
        r = ref[part]
        pooled = np_compute_errors(np.concatenate(r["g"]), np.concatenate(r["p"]))
        for k, a, b in zip(METRIC_KEYS, np.mean(r["per_image"], 0), pooled):
            assert got["per_image"][k] == pytest.approx(float(a), rel=1e-9), (part, k)
            assert got["pixel_weighted"][k] == pytest.approx(float(b), rel=1e-9), (part, k)
    s = ev.summary()
    assert s["region"]["num_images"] == 3 and s["region"]["num_empty"] == 1
    assert s["region"]["num_pixels"] == sum(len(g) for g in ref["region"]["g"])
    assert s["static"]["num_images"] == 4 and s["static"]["num_empty"] == 0
    assert s["region"]["num_pixels"] + s["static"]["num_pixels"] == s["num_pixels"]
    assert "region, pixel-weighted" in ev.format_table()
    assert "static (not region), per-image mean" in ev.format_table()


def test_evaluator_static_equals_overall_without_region_pixels() -> None:
    rng = np.random.default_rng(4)
    ev = DepthEvaluator(protocol="none")
    for _ in range(3):
        gt = torch.from_numpy(_sparse_gt(20, 30, rng, density=0.7))
        ev.update(torch.from_numpy(rng.uniform(1, 60, size=(20, 30))), gt,
                  region=torch.zeros(20, 30, dtype=torch.bool))  # fmt: skip
    s = ev.summary()
    assert s["static"]["per_image"] == s["metrics"]  # the same pixels, the same ratio: exact
    assert s["static"]["num_pixels"] == s["num_pixels"] > 0 and s["static"]["num_images"] == 3
    assert s["region"]["num_pixels"] == 0 and s["region"]["num_empty"] == 3
    assert all(math.isnan(v) for v in s["region"]["per_image"].values())
    assert "static" not in DepthEvaluator().summary()  # no region masks: no region rows


def test_evaluator_static_and_dynamic_partition_hand_computed() -> None:
    """Two 4x5 images, true depth 10 m, predicted at twice the scale (median ratio 0.5 from the
    whole image); after scaling:
    image 0: (3, 4) has no ground truth (in the region mask, not evaluated); region (0, 0) and
    (0, 1) predicted 12; static (2, 2) predicted 11, the other 16 static pixels exact;
    image 1: region = row 1 (5 pixels), exact; static (3, 0) predicted 7, 14 others exact;
    image 2: no ground truth at all (skipped, empty for both subsets)."""
    gt = torch.full((3, 1, 4, 5), 10.0, dtype=torch.float64)
    gt[0, 0, 3, 4] = 0.0
    gt[2] = 0.0
    pred = 2.0 * torch.full_like(gt, 10.0)
    region = torch.zeros(3, 1, 4, 5, dtype=torch.bool)
    region[0, 0, 0, :2] = region[0, 0, 3, 4] = True
    region[1, 0, 1] = True
    pred[0, 0, 0, :2], pred[0, 0, 2, 2], pred[1, 0, 3, 0] = 24.0, 22.0, 14.0
    ev = DepthEvaluator(protocol="none")
    ev.update(pred, gt, region=region)
    s = ev.summary()
    assert s["ratio"]["median"] == 0.5 and s["num_skipped"] == 1
    assert (s["num_pixels"], s["region"]["num_pixels"], s["static"]["num_pixels"]) == (39, 7, 32)
    assert (s["region"]["num_images"], s["region"]["num_empty"]) == (2, 1)
    assert (s["static"]["num_images"], s["static"]["num_empty"]) == (2, 1)
    expected = {
        "metrics": {"abs_rel": (0.5 / 19 + 0.3 / 20) / 2, "a1": (1.0 + 19 / 20) / 2},
        "region": {
            "per_image": {"abs_rel": (0.2 + 0.0) / 2, "rmse": (2.0 + 0.0) / 2, "a1": 1.0},
            "pixel_weighted": {"abs_rel": 0.4 / 7, "rmse": math.sqrt(8 / 7), "a1": 1.0},
        },
        "static": {
            "per_image": {
                "abs_rel": (0.1 / 17 + 0.3 / 15) / 2,
                "rmse": (math.sqrt(1 / 17) + math.sqrt(9 / 15)) / 2,
                "a1": (1.0 + 14 / 15) / 2,
            },
            "pixel_weighted": {"abs_rel": 0.4 / 32, "rmse": math.sqrt(10 / 32), "a1": 31 / 32},
        },
    }
    for k, v in expected["metrics"].items():
        assert s["metrics"][k] == pytest.approx(v, rel=1e-12), k
    for part in ("region", "static"):
        for avg in ("per_image", "pixel_weighted"):
            for k, v in expected[part][avg].items():
                assert s[part][avg][k] == pytest.approx(v, rel=1e-12), (part, avg, k)
    # the partition: pooled error sums of the two subsets add up to the whole set's
    total_abs = 0.4 + 0.1 + 0.3
    pooled = {
        p: s[p]["pixel_weighted"]["abs_rel"] * s[p]["num_pixels"] for p in ("region", "static")
    }
    assert pooled["region"] + pooled["static"] == pytest.approx(total_abs, rel=1e-12)


def test_evaluator_table_json_and_reset(tmp_path) -> None:
    ev = DepthEvaluator(protocol="eigen", median_scaling=False, pred_scale_factor=5.4)
    gt = torch.rand(2, 1, 30, 90, dtype=torch.float64) * 50 + 1
    ev.update(gt / 5.4, gt)
    table = ev.format_table()
    header, row = table.splitlines()[:2]
    assert header.split() == [
        "AbsRel",
        "SqRel",
        "RMSE",
        "RMSE_log",
        "d<1.25",
        "d<1.25^2",
        "d<1.25^3",
    ]
    assert row.split()[:7] == ["0.000", "0.000", "0.000", "0.000", "1.000", "1.000", "1.000"]
    path = tmp_path / "eval.json"
    ev.to_json(path)
    data = json.loads(path.read_text())
    assert data["settings"]["protocol"] == "eigen" and data["settings"]["median_scaling"] is False
    assert data["settings"]["pred_scale_factor"] == 5.4 and "ratio" not in data
    assert data["num_images"] == 2
    DepthEvaluator().to_json(path)  # NaN -> null, still valid JSON
    assert json.loads(path.read_text())["metrics"]["abs_rel"] is None
    ev.reset()
    assert ev.num_images == 0 and ev.num_skipped == 0


def test_evaluator_errors() -> None:
    with pytest.raises(ValueError, match="protocol"):
        DepthEvaluator(protocol="kitti")
    with pytest.raises(ValueError, match="resize"):
        DepthEvaluator(resize="nearest")
    with pytest.raises(ValueError, match="pred_scale_factor"):
        DepthEvaluator(pred_scale_factor=0.0)
    ev = DepthEvaluator()
    gt = torch.rand(2, 1, 10, 12) + 1
    with pytest.raises(ValueError, match="pred has 1 image"):
        ev.update(torch.rand(1, 1, 5, 6) + 1, gt)
    with pytest.raises(ValueError, match="positive"):
        ev.update(torch.zeros(2, 1, 5, 6), gt)
    with pytest.raises(ValueError, match="region must be a bool"):
        ev.update(torch.rand(2, 1, 5, 6) + 1, gt, region=torch.ones(2, 1, 10, 12))
    with pytest.raises(ValueError, match="region must have the shape"):
        ev.update(torch.rand(2, 1, 5, 6) + 1, gt, region=torch.ones(2, 1, 10, 11, dtype=torch.bool))
    with pytest.raises(ValueError, match="pred must have shape"):
        ev.update(torch.rand(2, 3, 5, 6) + 1, gt)
