"""Dataset-level depth evaluation exactly as the standard protocols do it.

monodepth2 / ManyDepth ``evaluate_depth.py``: for each test image, resize the predicted
disparity to the ground-truth size (bilinear), invert it, keep the protocol's pixels, median-scale
per image, clamp to ``[min_depth, max_depth]``, compute the seven metrics and average them over
images.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from dyna_geom.metrics.depth import METRIC_KEYS, _check_range, compute_errors, scale_and_clamp
from dyna_geom.metrics.protocols import PROTOCOLS, cityscapes_gt_height, evaluation_mask

__all__ = ["DepthEvaluator"]

_TABLE_NAMES = ("AbsRel", "SqRel", "RMSE", "RMSE_log", "d<1.25", "d<1.25^2", "d<1.25^3")

ArrayLike = torch.Tensor | np.ndarray


def _as_2d(x: ArrayLike, name: str) -> torch.Tensor:
    t = torch.as_tensor(x)
    while t.dim() > 2 and t.shape[0] == 1:
        t = t[0]
    if t.dim() != 2:
        raise ValueError(
            f"{name} must be one (H, W) / (1, H, W) / (1, 1, H, W) map, got {tuple(t.shape)}"
        )
    return t


def _split(x: ArrayLike | Sequence[ArrayLike] | None, name: str) -> list[Any]:
    """A batch (B, 1, H, W) / (B, H, W), one map, or a list of maps -> list of maps."""
    if x is None:
        return []
    if isinstance(x, (list, tuple)):
        return list(x)
    t = torch.as_tensor(x)
    if t.dim() == 4:
        if t.shape[1] != 1:
            raise ValueError(f"{name} must have shape (B, 1, H, W), got {tuple(t.shape)}")
        return list(t[:, 0])
    if t.dim() == 3 and t.shape[0] != 1:
        return list(t)
    return [t]


_SUM_KEYS = ("n", "abs_rel", "sq_rel", "sq", "sq_log", "a1", "a2", "a3")


class _SubsetAccumulator:
    """Per-image metrics and pooled pixel sums of one pixel subset (a region or its complement)
    over a data set."""

    def __init__(self) -> None:
        self.per_image: list[dict[str, float]] = []
        self.empty = 0
        self.sums: dict[str, float] = dict.fromkeys(_SUM_KEYS, 0.0)

    def add(self, gt: torch.Tensor, pred: torch.Tensor) -> None:
        """One image's subset values (1-D, already scaled and clamped); empty: counted only."""
        if gt.numel() == 0:
            self.empty += 1
            return
        self.per_image.append({k: float(v) for k, v in compute_errors(gt, pred).items()})
        diff = gt - pred
        thresh = torch.maximum(gt / pred, pred / gt)
        s = self.sums
        s["n"] += gt.numel()
        s["abs_rel"] += float((diff.abs() / gt).sum())
        s["sq_rel"] += float((diff * diff / gt).sum())
        s["sq"] += float((diff * diff).sum())
        s["sq_log"] += float(((gt.log() - pred.log()) ** 2).sum())
        for k, e in (("a1", 1), ("a2", 2), ("a3", 3)):
            s[k] += float((thresh < 1.25**e).sum())

    def metrics(self) -> dict[str, dict[str, float]]:
        nan = dict.fromkeys(METRIC_KEYS, math.nan)
        per_image = (
            {k: float(np.mean([m[k] for m in self.per_image])) for k in METRIC_KEYS}
            if self.per_image
            else dict(nan)
        )
        s = self.sums
        if s["n"] == 0:
            return {"per_image": per_image, "pixel_weighted": dict(nan)}
        n = s["n"]
        pixel = {
            "abs_rel": s["abs_rel"] / n,
            "sq_rel": s["sq_rel"] / n,
            "rmse": math.sqrt(s["sq"] / n),
            "rmse_log": math.sqrt(s["sq_log"] / n),
            "a1": s["a1"] / n,
            "a2": s["a2"] / n,
            "a3": s["a3"] / n,
        }
        return {"per_image": per_image, "pixel_weighted": pixel}

    def summary(self) -> dict[str, Any]:
        return {
            **self.metrics(),
            "num_images": len(self.per_image),
            "num_empty": self.empty,
            "num_pixels": int(self.sums["n"]),
        }


class DepthEvaluator:
    r"""Accumulate depth metrics over a test set under a standard protocol.

    Per image (monodepth2's / ManyDepth's ``evaluate_depth.py``):

    1. ``"cityscapes"`` only: drop the bottom 25 % of the ground truth (ego car), unless
       ``gt_cropped=True`` says the caller already did; the prediction is for the cropped image.
    2. Resize the prediction to the ground-truth size, bilinear (``align_corners=False``, as
       ``cv2.resize``). ``resize="disparity"`` (default, monodepth2) resizes ``1 / depth`` and
       inverts the result; ``resize="depth"`` resizes the depth itself.
    3. Evaluated pixels: :func:`~dyna_geom.metrics.protocols.evaluation_mask` (``eigen``: valid
       range and Garg crop; ``eigen_benchmark``: ``gt > 0``; ``cityscapes``: valid range and
       ManyDepth's crop; ``none``: valid range).
    4. ``pred *= pred_scale_factor``; with ``median_scaling`` ``pred *= median(gt) / median(pred)``
       over the evaluated pixels; clamp to ``[min_depth, max_depth]``; the seven metrics.
    5. An image without evaluated pixels is skipped and counted (``num_skipped``).

    Metrics are averaged over images. The median ratios are reported like monodepth2
    (median and ``std(ratios / median)``) plus their mean and std.

    Region metrics (``region`` masks in :meth:`update`, e.g. dynamic objects): the same metrics
    on ``evaluated & region`` pixels (:meth:`region_metrics`, ``summary()["region"]``) and on
    their complement ``evaluated & ~region`` (:meth:`static_metrics`, ``summary()["static"]``:
    the static scene when the region is the moving objects). The two subsets partition each
    image's evaluated pixels. Both are scored with the ratio taken from the *whole* image's
    evaluated pixels (the values are those of the overall metrics, restricted), and both are
    reported per-image-averaged (over the images whose subset has pixels; an empty region leaves
    the complement equal to the whole image, so its per-image metrics are the overall ones) and
    pixel-weighted (every subset pixel of the data set weighs the same; ``rmse`` = root of the
    pooled mean square).

    Args:
        protocol: ``"eigen"``, ``"eigen_benchmark"``, ``"cityscapes"`` or ``"none"``.
        median_scaling: per-image median scaling (False for metric-scale models).
        min_depth: lower end of the evaluated range / the clamp.
        max_depth: upper end of the evaluated range / the clamp.
        pred_scale_factor: fixed factor applied before median scaling (e.g. 5.4 for stereo).
        resize: resize the ``"disparity"`` (monodepth2) or the ``"depth"``.
        gt_cropped: Cityscapes ground truth already without its bottom 25 %.

    Example:
        >>> ev = DepthEvaluator(protocol="none")
        >>> gt = torch.rand(2, 1, 12, 16) * 40 + 1
        >>> ev.update(2.0 * gt, gt)  # perfect up to a global scale
        >>> s = ev.summary()
        >>> s["num_images"], round(s["metrics"]["abs_rel"], 9), s["metrics"]["a1"]
        (2, 0.0, 1.0)
        >>> print(ev.format_table().splitlines()[0].split())
        ['AbsRel', 'SqRel', 'RMSE', 'RMSE_log', 'd<1.25', 'd<1.25^2', 'd<1.25^3']
    """

    def __init__(
        self,
        protocol: str = "eigen",
        median_scaling: bool = True,
        min_depth: float = 1e-3,
        max_depth: float = 80.0,
        pred_scale_factor: float = 1.0,
        resize: str = "disparity",
        gt_cropped: bool = False,
    ) -> None:
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
        if resize not in ("disparity", "depth"):
            raise ValueError(f"resize must be 'disparity' or 'depth', got {resize!r}")
        _check_range(min_depth, max_depth)
        if not pred_scale_factor > 0:
            raise ValueError(f"pred_scale_factor must be > 0, got {pred_scale_factor}")
        self.protocol = protocol
        self.median_scaling = bool(median_scaling)
        self.min_depth = float(min_depth)
        self.max_depth = float(max_depth)
        self.pred_scale_factor = float(pred_scale_factor)
        self.resize = resize
        self.gt_cropped = bool(gt_cropped)
        self.reset()

    # ------------------------------------------------------------------ accumulation
    def reset(self) -> None:
        """Forget everything accumulated."""
        self.per_image: list[dict[str, float]] = []
        self.ratios: list[float] = []
        self.num_skipped = 0
        self.num_pixels = 0
        self._region = _SubsetAccumulator()
        self._static = _SubsetAccumulator()
        self._has_region = False

    def update(
        self,
        pred: ArrayLike | Sequence[ArrayLike],
        gt: ArrayLike | Sequence[ArrayLike],
        region: ArrayLike | Sequence[ArrayLike] | None = None,
        pred_is_disparity: bool = False,
    ) -> None:
        """Add one image or a batch.

        Args:
            pred: predicted depth (or disparity with ``pred_is_disparity``) at any resolution:
                ``(B, 1, h, w)``, ``(h, w)``, or a list of maps (tensors or numpy arrays).
            gt: ground-truth depth at its native resolution (0 = none), ``(B, 1, H, W)``,
                ``(H, W)`` or a list (KITTI sizes vary per image).
            region: optional bool masks at the ground-truth resolution, like ``gt`` (e.g. the
                moving objects): adds the region's metrics and its complement's (the static
                scene), see the class docstring.
            pred_is_disparity: ``pred`` holds disparity (``1 / depth``, any scale).
        """
        preds, gts, regions = _split(pred, "pred"), _split(gt, "gt"), _split(region, "region")
        if len(preds) != len(gts):
            raise ValueError(f"pred has {len(preds)} image(s) but gt has {len(gts)}")
        if region is not None and len(regions) != len(gts):
            raise ValueError(f"region has {len(regions)} image(s) but gt has {len(gts)}")
        for i, (p, g) in enumerate(zip(preds, gts)):
            self._update_one(p, g, regions[i] if region is not None else None, pred_is_disparity)

    def _update_one(
        self, pred: ArrayLike, gt: ArrayLike, region: ArrayLike | None, is_disp: bool
    ) -> None:
        g = _as_2d(gt, "gt").double()
        p = _as_2d(pred, "pred").detach().double().to(g.device)
        r = None
        if region is not None:
            r = _as_2d(region, "region").to(g.device)
            if r.dtype != torch.bool:
                raise ValueError(f"region must be a bool mask, got {r.dtype}")
            if r.shape != g.shape:
                raise ValueError(
                    f"region must have the shape of gt {tuple(g.shape)}, got {tuple(r.shape)}"
                )
            self._has_region = True
        if not bool(torch.isfinite(p).all()) or bool((p <= 0).any()):
            raise ValueError("pred must be positive and finite (depth or disparity)")
        if self.protocol == "cityscapes" and not self.gt_cropped:
            keep = cityscapes_gt_height(g.shape[0])
            g = g[:keep]
            r = r[:keep] if r is not None else None
        depth = self._resize(p, g.shape, is_disp)
        mask = evaluation_mask(g, self.protocol, self.min_depth, self.max_depth)
        if not bool(mask.any()):
            self.num_skipped += 1
            if r is not None:
                self._region.empty += 1
                self._static.empty += 1
            return
        gv = g[mask]
        pv, ratio = scale_and_clamp(
            depth[mask],
            gv,
            self.median_scaling,
            self.min_depth,
            self.max_depth,
            self.pred_scale_factor,
        )
        if self.median_scaling:
            self.ratios.append(ratio)
        self.per_image.append({k: float(v) for k, v in compute_errors(gv, pv).items()})
        self.num_pixels += gv.numel()
        if r is None:
            return
        inside = r[mask]  # the region among the evaluated pixels, in the order of gv and pv
        self._region.add(gv[inside], pv[inside])
        self._static.add(gv[~inside], pv[~inside])

    def _resize(self, pred: torch.Tensor, size: torch.Size, is_disp: bool) -> torch.Tensor:
        resize_disp = self.resize == "disparity"
        x = pred
        if resize_disp != is_disp:  # convert to the quantity that is resized
            x = 1.0 / x
        if tuple(x.shape) != tuple(size):
            x = F.interpolate(
                x[None, None], size=tuple(size), mode="bilinear", align_corners=False
            )[0, 0]
        return 1.0 / x if resize_disp else x

    # ------------------------------------------------------------------ results
    @property
    def num_images(self) -> int:
        """Images that were evaluated (skipped ones excluded)."""
        return len(self.per_image)

    def settings(self) -> dict[str, Any]:
        """The protocol settings, recorded with every result."""
        return {
            "protocol": self.protocol,
            "median_scaling": self.median_scaling,
            "min_depth": self.min_depth,
            "max_depth": self.max_depth,
            "pred_scale_factor": self.pred_scale_factor,
            "resize": self.resize,
            "gt_cropped": self.gt_cropped,
            "interpolation": "bilinear, align_corners=False",
        }

    def metrics(self) -> dict[str, float]:
        """Per-image metrics averaged over the evaluated images (NaN if there are none)."""
        if not self.per_image:
            return {k: math.nan for k in METRIC_KEYS}
        return {k: float(np.mean([m[k] for m in self.per_image])) for k in METRIC_KEYS}

    def region_metrics(self) -> dict[str, dict[str, float]]:
        """``{"per_image": ..., "pixel_weighted": ...}`` metrics of the ``evaluated & region``
        pixels (NaN if there is no region pixel)."""
        return self._region.metrics()

    def static_metrics(self) -> dict[str, dict[str, float]]:
        """``{"per_image": ..., "pixel_weighted": ...}`` metrics of the complement,
        ``evaluated & ~region`` (the static scene; NaN if there is no such pixel).

        Example:
            >>> gt = torch.full((1, 1, 4, 4), 10.0)
            >>> pred = gt.clone(); pred[..., 0, 0] = 12.0  # one moving pixel, 20 % off
            >>> region = torch.zeros(1, 1, 4, 4, dtype=torch.bool); region[..., 0, 0] = True
            >>> ev = DepthEvaluator(protocol="none"); ev.update(pred, gt, region=region)
            >>> ev.static_metrics()["per_image"]["abs_rel"], ev.metrics()["abs_rel"]
            (0.0, 0.0125)
            >>> round(ev.region_metrics()["per_image"]["abs_rel"], 12)
            0.2
        """
        return self._static.metrics()

    def ratio_stats(self) -> dict[str, float]:
        """Median-scaling ratios: median, ``std(ratios / median)`` (monodepth2), mean, std."""
        if not self.ratios:
            return {k: math.nan for k in ("median", "std_over_median", "mean", "std")}
        r = np.asarray(self.ratios, dtype=np.float64)
        med = float(np.median(r))
        return {
            "median": med,
            "std_over_median": float(np.std(r / med)),
            "mean": float(r.mean()),
            "std": float(r.std()),
        }

    def summary(self) -> dict[str, Any]:
        """Everything as one JSON-ready dict: settings, counts, metrics, ratios, regions.

        Keys: ``settings``, ``num_images``, ``num_skipped``, ``num_pixels`` (evaluated pixels),
        ``metrics`` (per-image mean); with median scaling ``ratio``; where region masks were
        given, ``region`` (``evaluated & region``) and ``static`` (``evaluated & ~region``), each
        ``{"per_image", "pixel_weighted", "num_images", "num_empty", "num_pixels"}``: an image
        counts in ``num_empty`` where its subset has no pixel (or the image none at all); where
        every image came with a mask, ``region["num_pixels"] + static["num_pixels"] ==
        num_pixels``.
        """
        out: dict[str, Any] = {
            "settings": self.settings(),
            "num_images": self.num_images,
            "num_skipped": self.num_skipped,
            "num_pixels": self.num_pixels,
            "metrics": self.metrics(),
        }
        if self.median_scaling:
            out["ratio"] = self.ratio_stats()
        if self._has_region:
            out["region"] = self._region.summary()
            out["static"] = self._static.summary()
        return out

    def format_table(self) -> str:
        """The paper's table row(s): AbsRel SqRel RMSE RMSE_log d<1.25 d<1.25^2 d<1.25^3."""
        head = " ".join(f"{n:>9}" for n in _TABLE_NAMES)

        def row(m: dict[str, float], label: str) -> str:
            return " ".join(f"{m[k]:>9.3f}" for k in METRIC_KEYS) + f"   {label}"

        lines = [
            head,
            row(
                self.metrics(),
                f"{self.protocol} ({self.num_images} images, {self.num_skipped} skipped)",
            ),
        ]
        if self._has_region:
            rm = self.region_metrics()
            lines.append(row(rm["per_image"], "region, per-image mean"))
            lines.append(row(rm["pixel_weighted"], "region, pixel-weighted"))
            sm = self.static_metrics()
            lines.append(row(sm["per_image"], "static (not region), per-image mean"))
            lines.append(row(sm["pixel_weighted"], "static (not region), pixel-weighted"))
        if self.median_scaling and self.ratios:
            rs = self.ratio_stats()
            lines.append(
                f"scaling ratios | med: {rs['median']:.3f} | std: {rs['std_over_median']:.3f}"
            )
        return "\n".join(lines)

    def to_json(self, path: str | os.PathLike[str]) -> None:
        """Write :meth:`summary` to ``path`` (NaN written as ``null``)."""

        def clean(v: Any) -> Any:
            if isinstance(v, dict):
                return {k: clean(x) for k, x in v.items()}
            if isinstance(v, float) and not math.isfinite(v):
                return None
            return v

        with open(path, "w") as f:
            json.dump(clean(self.summary()), f, indent=2)
