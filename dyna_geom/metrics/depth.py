"""The seven standard depth metrics (Eigen et al. 2014) with per-image median scaling.

Convention:
    - Depths are ``(B, 1, H, W)`` tensors in metres (prediction: any positive scale when median
      scaling is on). Ground truth ``0`` (or anything outside ``(min_depth, max_depth)``) means
      "no measurement".
    - Everything is computed in float64 (like the numpy reference code) and returned as float64.
"""

from __future__ import annotations

import torch

from dyna_geom._checks import check_tensor

__all__ = ["METRIC_KEYS", "depth_metrics", "median", "compute_errors", "scale_and_clamp"]

#: metric names, in the order of the paper's tables (AbsRel SqRel RMSE RMSE_log d1 d2 d3)
METRIC_KEYS: tuple[str, ...] = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")


def median(values: torch.Tensor) -> torch.Tensor:
    """``np.median`` of a 1-D tensor: the mean of the two middle values for an even count.

    (``torch.median`` returns the lower middle value instead.)

    Example:
        >>> median(torch.tensor([4.0, 1.0, 3.0, 2.0]))
        tensor(2.5000)
    """
    n = values.numel()
    if n == 0:
        raise ValueError("median of an empty tensor")
    hi = torch.kthvalue(values, n // 2 + 1).values
    if n % 2:
        return hi
    return 0.5 * (torch.kthvalue(values, n // 2).values + hi)


def compute_errors(gt: torch.Tensor, pred: torch.Tensor) -> dict[str, torch.Tensor]:
    """The seven metrics over matched 1-D ``gt`` and ``pred`` values (all > 0).

    Exactly monodepth2's ``compute_errors``: ``thresh = max(gt/pred, pred/gt)``, ``a_k =
    mean(thresh < 1.25**k)``, ``rmse = sqrt(mean((gt-pred)**2))``, ``rmse_log =
    sqrt(mean((log gt - log pred)**2))``, ``abs_rel = mean(|gt-pred|/gt)``,
    ``sq_rel = mean((gt-pred)**2/gt)``.

    Example:
        >>> e = compute_errors(torch.tensor([2.0, 4.0]), torch.tensor([2.0, 4.0]))
        >>> float(e["abs_rel"]), float(e["a1"])
        (0.0, 1.0)
    """
    thresh = torch.maximum(gt / pred, pred / gt)
    diff = gt - pred
    sq = diff * diff
    log_diff = torch.log(gt) - torch.log(pred)
    return {
        "abs_rel": (diff.abs() / gt).mean(),
        "sq_rel": (sq / gt).mean(),
        "rmse": sq.mean().sqrt(),
        "rmse_log": (log_diff * log_diff).mean().sqrt(),
        "a1": (thresh < 1.25).to(gt.dtype).mean(),
        "a2": (thresh < 1.25**2).to(gt.dtype).mean(),
        "a3": (thresh < 1.25**3).to(gt.dtype).mean(),
    }


def scale_and_clamp(
    pred: torch.Tensor,
    gt: torch.Tensor,
    median_scaling: bool,
    min_depth: float,
    max_depth: float,
    scale_factor: float = 1.0,
) -> tuple[torch.Tensor, float]:
    """``pred * scale_factor``, times ``median(gt)/median(pred)`` if asked, clamped to the range.

    Returns ``(pred', ratio)`` (``ratio = 1.0`` without median scaling). ``pred`` and ``gt`` are
    the 1-D values at the evaluated pixels.
    """
    pred = pred * scale_factor
    ratio = 1.0
    if median_scaling:
        ratio = float(median(gt) / median(pred))
        pred = pred * ratio
    return pred.clamp(min_depth, max_depth), ratio


def _check_range(min_depth: float, max_depth: float) -> None:
    if not 0.0 <= min_depth < max_depth:
        raise ValueError(
            f"need 0 <= min_depth < max_depth, got min_depth={min_depth}, max_depth={max_depth}"
        )


def depth_metrics(
    pred: torch.Tensor,
    gt: torch.Tensor,
    valid: torch.Tensor | None = None,
    median_scaling: bool = True,
    min_depth: float = 1e-3,
    max_depth: float = 80.0,
) -> dict[str, torch.Tensor]:
    r"""The seven depth metrics of each image of a batch (no resizing, no crop).

    Per image: evaluated pixels ``m = (gt > min_depth) & (gt < max_depth) [& valid]``; with
    median scaling ``pred *= median(gt[m]) / median(pred[m])`` (numpy's median); then
    ``pred`` is clamped to ``[min_depth, max_depth]`` and :func:`compute_errors` runs on ``m``.

    Convention:
        - ``pred`` and ``gt`` have the same shape ``(B, 1, H, W)`` (resize first, or use
          :class:`~dyna_geom.metrics.DepthEvaluator`, which also applies the crops).
        - Batching: every image gets its own median ratio and its own means over its pixels;
          the result holds one value per image, shape ``(B,)``. Average over images yourself
          (the standard protocol averages per-image metrics). An image without any evaluated
          pixel gets NaN in every entry (the evaluator skips and counts such images instead).
        - ``pred`` must be positive and finite (it is a depth, not a disparity).

    Args:
        pred: predicted depth.
        gt: ground-truth depth (0 = no measurement).
        valid: optional extra mask of pixels to evaluate (bool, same shape).
        median_scaling: per-image median scaling (monocular models); False for metric depth.
        min_depth: lower end of the evaluated range (exclusive for gt; the clamp for pred).
        max_depth: upper end of the evaluated range.

    Returns:
        a dict with keys ``abs_rel sq_rel rmse rmse_log a1 a2 a3``, each a float64 ``(B,)``.

    Example:
        >>> gt = torch.rand(2, 1, 8, 8) * 50 + 1
        >>> m = depth_metrics(3.0 * gt, gt)  # a global scale is undone by median scaling
        >>> float(m["abs_rel"].abs().max()) < 1e-6, m["a1"].tolist()
        (True, [1.0, 1.0])
    """
    check_tensor(pred, "pred")
    check_tensor(gt, "gt")
    if pred.dim() != 4 or pred.shape[1] != 1:
        raise ValueError(f"pred must have shape (B, 1, H, W), got {tuple(pred.shape)}")
    if gt.shape != pred.shape:
        raise ValueError(
            f"gt must have the shape of pred {tuple(pred.shape)}, got {tuple(gt.shape)}"
        )
    if valid is not None:
        if not isinstance(valid, torch.Tensor) or valid.dtype != torch.bool:
            raise ValueError("valid must be a bool tensor")
        if valid.shape != pred.shape:
            raise ValueError(
                f"valid must have the shape of pred {tuple(pred.shape)}, got {tuple(valid.shape)}"
            )
    _check_range(min_depth, max_depth)
    if not bool(torch.isfinite(pred).all()) or bool((pred <= 0).any()):
        raise ValueError("pred must be a positive, finite depth")
    pred64, gt64 = pred.detach().double(), gt.detach().double()
    mask = (gt64 > min_depth) & (gt64 < max_depth)
    if valid is not None:
        mask = mask & valid
    out: dict[str, list[torch.Tensor]] = {k: [] for k in METRIC_KEYS}
    nan = torch.tensor(float("nan"), dtype=torch.float64, device=pred.device)
    for b in range(pred.shape[0]):
        m = mask[b]
        if not bool(m.any()):
            for k in METRIC_KEYS:
                out[k].append(nan)
            continue
        g = gt64[b][m]
        p, _ = scale_and_clamp(pred64[b][m], g, median_scaling, min_depth, max_depth)
        for k, v in compute_errors(g, p).items():
            out[k].append(v)
    return {k: torch.stack(v) for k, v in out.items()}
