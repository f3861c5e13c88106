"""Depth gates: which pixels may teach the depth, and a depth for the pixels they hold back.

A *gate* is a per-pixel weight ``g`` in [0, 1] on the depth's share of the photometric term.
:func:`gate_depth` makes the depth the warps see ``g * depth + (1 - g) * depth.detach()``: the
same values, so the loss, the pose and the motion field are unchanged, while the gradient that
reaches the depth at a pixel is scaled by ``g``. A moving object that the rigid warp cannot
explain then stops pulling its depth towards the static explanation (far behind the street for
a car that drives with the camera).

The gates here need no ground truth:

- :func:`outlier_gate`: pixels whose best reprojection error stays far above the image's typical
  error (median + ``k`` robust standard deviations over the pixels that count);
- :func:`field_gate`: pixels the residual motion field moves by more than a threshold in the
  image, relative to the rigid warp (the field has taken them);
- :func:`infinity_gate`: pixels that a warp at infinite depth (the rotation alone) explains at
  least as well as the current depth, as a car that drives with the camera is explained (the
  auto-mask's identity test with the camera's rotation taken out);
- :func:`ground_plane_gate`: pixels farther than the ground plane at their image row (nothing
  that stands on the ground reaches below its foot in the image, so no pixel is farther than
  the ground seen at its row; a car absorbed into the background behind it is);
- :func:`road_gate`: pixels below the horizon that the road at their row explains worse than a
  warp at infinite depth does, by a margin (what drives with the camera, whatever depth it has
  taken; the road itself and what stands still on it fit the road's warp better);
- :func:`order_gate`: holes, pixels farther than the pixels just above them in their column (in
  a scene of upright objects on the ground, what is higher in a column is as far or farther; a
  moving object that the depth explains as static far behind the street breaks it).

:func:`spread_gate` grows any gate through its image region: from each held-back pixel to its
neighbours of nearly the same colour, so that a car caught in part is held back whole (and its
foot for the ground-contact term is the road below it, not its own lower half).

:func:`ground_contact_loss` gives the gated pixels a depth of their own: an object stands on the
ground, so its disparity is no smaller than that of the first ungated pixel below it in its
column (its foot). :func:`below_ground_loss` holds every pixel in front of the ground plane
(Dynamo-Depth's ground prior): no pixel is farther than the ground seen at its image row, which
is true of the road and of everything that stands on it, so the term needs no gate.

Convention:
    - gates are ``(B, 1, H, W)`` floats in [0, 1] (1: the pixel teaches the depth), computed
      from detached inputs (they carry no gradient);
    - errors are ``(B, 1, H, W)`` per-pixel minimum reprojection errors and ``counted`` the
      ``(B, 1, H, W)`` bool mask of the pixels in the photometric term
      (:func:`~dyna_geom.losses.min_reprojection`);
    - disparity is ``1 / depth`` (any scale: the ground-contact term is relative).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal, get_args

import torch
import torch.nn.functional as F

from dyna_geom._checks import check_bchw, check_same_batch, check_same_hw
from dyna_geom.warping import reproject

__all__ = [
    "gate_depth",
    "outlier_gate",
    "field_gate",
    "order_gate",
    "infinity_gate",
    "ground_plane_gate",
    "ground_plane_bound",
    "road_gate",
    "spread_gate",
    "ground_contact_loss",
    "below_ground_loss",
    "GroundHeight",
    "MAD_TO_STD",
]

#: The median absolute deviation of a normal distribution times this is its standard deviation.
MAD_TO_STD = 1.4826

#: How :func:`ground_plane_bound` finds the camera height: the bottom rows' median or the mode.
GroundHeight = Literal["bottom", "mode"]


def check_ground_height(height: str, name: str = "height") -> None:
    """Raise ``ValueError`` naming ``name`` unless ``height`` is a :data:`GroundHeight`."""
    choices = get_args(GroundHeight)
    if height not in choices:
        raise ValueError(f"{name} must be {' or '.join(map(repr, choices))}, got {height!r}")


def _check_gate(gate: torch.Tensor, like: torch.Tensor, name: str) -> None:
    check_bchw(gate, "gate", channels=1)
    check_same_batch([(name, like), ("gate", gate)])
    check_same_hw([(name, like), ("gate", gate)])


def gate_depth(depth: torch.Tensor, gate: torch.Tensor) -> torch.Tensor:
    """The depth with its gradient scaled per pixel by ``gate``; the values are ``depth``'s.

    Args:
        depth: ``(B, 1, H, W)`` depth (or any per-pixel map).
        gate: ``(B, 1, H, W)`` weights in [0, 1] (detached).

    Returns:
        ``gate * depth + (1 - gate) * depth.detach()``, ``(B, 1, H, W)``.

    Example:
        >>> depth = torch.full((1, 1, 1, 2), 4.0, requires_grad=True)
        >>> gate_depth(depth, torch.tensor([[[[1.0, 0.0]]]])).sum().backward()
        >>> depth.grad
        tensor([[[[1., 0.]]]])
    """
    _check_gate(gate, depth, "depth")
    gate = gate.detach().to(depth.dtype)
    detached = depth.detach()
    return detached + gate * (depth - detached)


def outlier_gate(error: torch.Tensor, counted: torch.Tensor, k: float = 3.0) -> torch.Tensor:
    """0 where a counted pixel's best reprojection error is a statistical outlier of its image.

    Per image, over the pixels that count: ``threshold = median + k * MAD_TO_STD * MAD`` (the
    median absolute deviation from the median); a counted pixel above it gets 0, every other
    pixel 1. An image with no counted pixel is not gated.

    Args:
        error: ``(B, 1, H, W)`` per-pixel minimum reprojection error.
        counted: ``(B, 1, H, W)`` bool, the pixels in the photometric term.
        k: the threshold in robust standard deviations (> 0).

    Returns:
        ``(B, 1, H, W)`` gate of 0s and 1s in ``error``'s dtype.

    Example:
        >>> error = torch.full((1, 1, 4, 4), 0.1)
        >>> error[0, 0, 0, 0] = 0.9
        >>> outlier_gate(error, torch.ones_like(error, dtype=torch.bool))[0, 0, 0]
        tensor([0., 1., 1., 1.])
    """
    check_bchw(error, "error", channels=1)
    if counted.dtype != torch.bool or counted.shape != error.shape:
        raise ValueError(
            f"counted must be a bool tensor of error's shape {tuple(error.shape)}, got "
            f"{counted.dtype} {tuple(counted.shape)}"
        )
    if not k > 0:
        raise ValueError(f"k must be > 0, got {k}")
    error = error.detach()
    flat = torch.where(counted, error, torch.full_like(error, float("nan"))).flatten(1)
    median = flat.nanmedian(dim=1, keepdim=True).values
    mad = (flat - median).abs().nanmedian(dim=1, keepdim=True).values
    threshold = (median + k * MAD_TO_STD * mad).view(-1, 1, 1, 1)
    outlier = counted & (error > threshold)  # NaN thresholds (nothing counted) compare False
    return (~outlier).to(error.dtype)


def infinity_gate(
    error: torch.Tensor, error_at_infinity: torch.Tensor, counted: torch.Tensor
) -> torch.Tensor:
    """0 where a counted pixel is explained at least as well at infinite depth.

    ``error_at_infinity`` is the per-pixel minimum reprojection error of the same frames warped
    with a depth at infinity (any depth far beyond the scene: only the rotation moves the
    pixels). Where it is no larger than the current depth's error, the pixel moves with the
    camera, and its photometric term would pull the depth towards infinity; it gets 0, every
    other pixel 1.

    Args:
        error: ``(B, 1, H, W)`` per-pixel minimum reprojection error of the current depth.
        error_at_infinity: ``(B, 1, H, W)`` the same at infinite depth.
        counted: ``(B, 1, H, W)`` bool, the pixels in the photometric term.

    Returns:
        ``(B, 1, H, W)`` gate of 0s and 1s in ``error``'s dtype.

    Example:
        >>> error = torch.tensor([[[[0.2, 0.1, 0.3]]]])
        >>> at_infinity = torch.tensor([[[[0.1, 0.2, 0.3]]]])
        >>> infinity_gate(error, at_infinity, torch.ones_like(error, dtype=torch.bool))
        tensor([[[[0., 1., 0.]]]])
    """
    check_bchw(error, "error", channels=1)
    if error_at_infinity.shape != error.shape:
        raise ValueError(
            f"error_at_infinity must have error's shape {tuple(error.shape)}, got "
            f"{tuple(error_at_infinity.shape)}"
        )
    if counted.dtype != torch.bool or counted.shape != error.shape:
        raise ValueError(
            f"counted must be a bool tensor of error's shape {tuple(error.shape)}, got "
            f"{counted.dtype} {tuple(counted.shape)}"
        )
    moves_with_camera = counted & (error_at_infinity.detach() <= error.detach())
    return (~moves_with_camera).to(error.dtype)


def field_gate(
    depth: torch.Tensor,
    src_T_tgt: Sequence[torch.Tensor],
    K: torch.Tensor,
    motions: Sequence[torch.Tensor | None],
    threshold_px: float = 1.0,
) -> torch.Tensor:
    """0 where the residual motion field moves a pixel by more than ``threshold_px`` pixels.

    For each source, the distance between the target pixel's reprojection with the field
    (:func:`~dyna_geom.warping.reproject` with ``motion``) and without it; a pixel that any
    source's field moves further than the threshold gets 0, every other pixel 1.

    Args:
        depth: ``(B, 1, H, W)`` target depth.
        src_T_tgt: per source, ``(B, 4, 4)``.
        K: ``(B, 3, 3)`` pixel intrinsics at ``H x W``.
        motions: per source, the ``(B, 3, H, W)`` residual motion field or ``None`` (rigid).
        threshold_px: the image displacement, in pixels, from which the field takes a pixel.

    Returns:
        ``(B, 1, H, W)`` gate of 0s and 1s in ``depth``'s dtype (all 1 without any field).

    Example:
        >>> K = torch.tensor([[[100.0, 0, 16], [0, 100.0, 8], [0, 0, 1]]])
        >>> motion = torch.zeros(1, 3, 16, 32)
        >>> motion[..., :4] = torch.tensor([0.5, 0.0, 0.0]).view(1, 3, 1, 1)  # 0.5 m at 10 m: 5 px
        >>> gate = field_gate(torch.full((1, 1, 16, 32), 10.0), [torch.eye(4)[None]], K, [motion])
        >>> gate[0, 0, 0, :6]
        tensor([0., 0., 0., 0., 1., 1.])
    """
    if len(src_T_tgt) != len(motions):
        raise ValueError(
            f"motions must have one entry per pose: {len(motions)} for {len(src_T_tgt)} poses"
        )
    if not threshold_px > 0:
        raise ValueError(f"threshold_px must be > 0, got {threshold_px}")
    depth = depth.detach()
    taken = torch.zeros_like(depth, dtype=torch.bool)
    with torch.no_grad():
        for T, motion in zip(src_T_tgt, motions):
            if motion is None:
                continue
            uv_rigid, _ = reproject(depth, T.detach(), K)
            uv_field, _ = reproject(depth, T.detach(), K, motion=motion.detach())
            shift = (uv_field - uv_rigid).norm(dim=1, keepdim=True)
            taken |= shift > threshold_px
    return (~taken).to(depth.dtype)


def order_gate(disp: torch.Tensor, margin: float = 0.25, rows: int = 8) -> torch.Tensor:
    """0 on holes: pixels farther than a pixel just above them in their column.

    Going down an image column, the disparity of a scene of upright objects on a ground plane
    never decreases (above is as far or farther). A moving object that the depth explains as a
    static one far behind the street breaks this order at its top edge: it is farther than the
    background above it. A pixel starts a hole where ``disp < (1 - margin) * max(disp of the
    `rows` pixels above it)``; the hole grows down its column through every pixel that is no
    nearer than the one above it by more than the margin (``disp <= (1 + margin) * disp
    above``), to the object's foot, where the nearer ground stops it.

    Args:
        disp: ``(B, 1, H, W)`` disparity (``1 / depth``), positive.
        margin: the relative tolerance (>= 0, < 1).
        rows: how far up the column a hole's start looks (>= 1).

    Returns:
        ``(B, 1, H, W)`` gate of 0s and 1s in ``disp``'s dtype.

    .. note::
        Overhangs (trees, bridges, a truck's loading platform) break the order in real
        streets, and a pixel nearer than the one below it (an object floating in front of its
        foot) is not what this gate looks for: it would also flag the ground under it. The
        synthetic scenes have no overhangs.

    Example:
        >>> disp = torch.tensor([0.1, 0.2, 0.05, 0.04, 0.045, 0.3]).view(1, 1, 6, 1)  # top to bottom
        >>> order_gate(disp, rows=1).view(-1)  # rows 2 to 4: a hole behind row 1, down to its foot
        tensor([1., 1., 0., 0., 0., 1.])
    """
    check_bchw(disp, "disp", channels=1)
    if not 0 <= margin < 1 or rows < 1:
        raise ValueError(f"margin must be in [0, 1) and rows >= 1, got {margin} and {rows}")
    disp = disp.detach()
    # the maximum of rows r - `rows` .. r - 1: pad `rows` zero rows on top, a (rows, 1) max pool
    padded = F.pad(disp, (0, 0, rows, 0))[..., :-1, :]
    above = F.max_pool2d(padded, (rows, 1), stride=1)
    hole = disp < (1 - margin) * above
    continues = torch.zeros_like(hole)
    continues[..., 1:, :] = disp[..., 1:, :] <= (1 + margin) * disp[..., :-1, :]
    rows_out = [hole[..., 0, :]]
    for r in range(1, disp.shape[-2]):  # down the columns, all columns at once
        rows_out.append(hole[..., r, :] | (rows_out[-1] & continues[..., r, :]))
    return (~torch.stack(rows_out, -2)).to(disp.dtype)


def ground_plane_gate(
    depth: torch.Tensor,
    K: torch.Tensor,
    margin: float = 0.3,
    min_rows: int = 6,
    height_rows: int = 6,
    height: GroundHeight = "bottom",
) -> torch.Tensor:
    """0 where a pixel is farther than the ground plane at its image row, by more than the margin.

    For a camera above flat ground looking along it (small pitch and roll), the ground seen at
    row ``v`` below the principal point is at depth ``fy * h / (v - cy)``, ``h`` the camera's
    height; an object standing on the ground is at the depth of its foot, its lowest row, so no
    pixel is farther than the ground at its own row. ``h`` is each image's own: the median of
    ``depth * (v - cy) / fy`` over its bottom ``height_rows`` rows (the road in front of the
    car), or with ``height="mode"`` the height most pixels below the horizon share
    (:func:`ground_plane_bound`). Pixels fewer than ``min_rows`` rows below the principal
    point (the horizon, where a small pitch moves the bound most) and above it are never gated.

    Args:
        depth: ``(B, 1, H, W)`` depth in the poses' scale.
        K: ``(B, 3, 3)`` pixel intrinsics.
        margin: the relative tolerance (>= 0): gated where ``depth > (1 + margin) * bound``.
        min_rows: rows below the principal point from which the bound applies (>= 1).
        height_rows: the bottom rows that estimate the camera height (>= 1).
        height: ``"bottom"`` (those rows) or ``"mode"`` (:func:`ground_plane_bound`).

    Returns:
        ``(B, 1, H, W)`` gate of 0s and 1s in ``depth``'s dtype.

    .. note::
        The bottom rows must show the ground (a street seen from a car); a vehicle right in
        front of the camera makes the height, and so the bound, too small there.

    Example:
        >>> K = torch.tensor([[[10.0, 0, 1.5], [0, 10.0, -0.5], [0, 0, 1]]])  # cy above row 0
        >>> depth = 10.0 * 1.5 / (torch.arange(4.0) + 0.5).view(1, 1, 4, 1).repeat(1, 1, 1, 4)
        >>> depth[0, 0, 1, 2] = 40.0  # a pixel behind the ground at its row
        >>> ground_plane_gate(depth, K, min_rows=1, height_rows=2)[0, 0]
        tensor([[1., 1., 1., 1.],
                [1., 1., 0., 1.],
                [1., 1., 1., 1.],
                [1., 1., 1., 1.]])
    """
    check_bchw(depth, "depth", channels=1)
    limit, applies = _ground_limit(depth, K, margin, min_rows, height_rows, height)
    behind = applies & (depth.detach() > limit)
    return (~behind).to(depth.dtype)


def _ground_limit(
    depth: torch.Tensor,
    K: torch.Tensor,
    margin: float,
    min_rows: int,
    height_rows: int,
    height: GroundHeight,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``((1 + margin) * bound, rows)`` of :func:`ground_plane_bound` (``(B, 1, H, 1)`` each):
    the farthest a pixel may lie at its row, and the rows ``min_rows`` or more below the
    principal point, where that limit applies; shared by :func:`ground_plane_gate` and
    :func:`below_ground_loss`."""
    if not (margin >= 0 and min_rows >= 1):
        raise ValueError(f"margin must be >= 0 and min_rows >= 1, got {margin} and {min_rows}")
    bound, below = ground_plane_bound(depth, K, height_rows, height, min_rows)
    return (1 + margin) * bound, below >= min_rows


def ground_plane_bound(
    depth: torch.Tensor,
    K: torch.Tensor,
    height_rows: int = 6,
    height: GroundHeight = "bottom",
    min_rows: int = 6,
    tolerance: float = 0.05,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The depth of the ground plane at each image row, the bound of :func:`ground_plane_gate`.

    Each pixel ``min_rows`` or more rows below the principal point implies a camera height
    ``depth * (v - cy) / fy`` if it is ground. ``height`` picks each image's estimate ``h``:

    - ``"bottom"``: the median over the bottom ``height_rows`` rows (the road in front of the
      car; a vehicle close in front makes it too small);
    - ``"mode"``: the height most of those pixels share, an exhaustive one-point RANSAC: every
      pixel's height is a hypothesis, the window ``[h, (1 + tolerance)^2 h]`` that holds the most
      pixels wins and ``h`` is the median of the heights in it. Objects on the ground imply
      smaller heights and holes larger ones, so neither moves it while the road is the
      largest surface below the horizon. Where no pixel is ``min_rows`` below the principal
      point the bottom rows decide.

    The ground at row ``v`` is then at ``fy * h / max(v - cy, 1)``.

    Args:
        depth: ``(B, 1, H, W)`` depth in the poses' scale, positive (read detached).
        K: ``(B, 3, 3)`` pixel intrinsics.
        height_rows: the bottom rows of ``"bottom"`` (``1 .. H``).
        height: ``"bottom"`` or ``"mode"``.
        min_rows: rows below the principal point whose pixels vote in ``"mode"`` (>= 1).
        tolerance: the relative half-width of the ``"mode"`` window (> 0).

    Returns:
        ``(bound, below)``: ``bound`` ``(B, 1, H, 1)``, the ground's depth per row (rows less
        than a pixel below the principal point get the bound of ``v - cy = 1``); ``below``
        ``(B, 1, H, 1)``, each row's ``v - cy`` in pixels.

    Example:
        >>> K = torch.tensor([[[10.0, 0, 1.5], [0, 10.0, -0.5], [0, 0, 1]]])
        >>> depth = 10.0 * 1.5 / (torch.arange(4.0) + 0.5).view(1, 1, 4, 1).repeat(1, 1, 1, 4)
        >>> bound, below = ground_plane_bound(depth, K, height_rows=2)
        >>> below.flatten().tolist()  # row 0 is half a pixel below cy: clamped to 1
        [0.5, 1.5, 2.5, 3.5]
        >>> torch.allclose(bound[..., 1:, :], depth[..., 1:, :1])  # the road itself
        True
        >>> depth[0, 0, 3, :3] = 2.0  # a car close in front fills most of the bottom row
        >>> ground_plane_bound(depth, K, height_rows=1)[0][0, 0, 1:, 0] < depth[0, 0, 1:, 3]
        tensor([True, True, True])
        >>> mode = ground_plane_bound(depth, K, height_rows=1, height="mode", min_rows=1)[0]
        >>> torch.allclose(mode[..., 1:, :], depth[..., 1:, 3:])  # the road still
        True
    """
    check_bchw(depth, "depth", channels=1)
    if not 1 <= height_rows <= depth.shape[-2]:
        raise ValueError(f"height_rows must be in 1..{depth.shape[-2]}, got {height_rows}")
    check_ground_height(height)
    depth = depth.detach()
    B, _, H, _ = depth.shape
    fy, cy = K[:, 1, 1].view(B, 1, 1, 1), K[:, 1, 2].view(B, 1, 1, 1)
    below = torch.arange(H, dtype=depth.dtype, device=depth.device).view(1, 1, H, 1) - cy
    heights = depth * below / fy
    h = heights[..., -height_rows:, :].flatten(1).median(1).values
    if height == "mode":
        if not (min_rows >= 1 and tolerance > 0):
            raise ValueError(
                f"min_rows must be >= 1 and tolerance > 0, got {min_rows} and {tolerance}"
            )
        votes = (below >= min_rows).expand_as(heights)
        h = torch.where(votes.flatten(1).any(1), _densest_height(heights, votes, tolerance), h)
    return fy * h.view(B, 1, 1, 1) / below.clamp(min=1.0), below


def _densest_height(heights: torch.Tensor, votes: torch.Tensor, tolerance: float) -> torch.Tensor:
    """``(B,)`` per image: the median of the positive ``heights`` (where ``votes``) in the window
    ``[x, x + 2 log(1 + tolerance)]`` of log-heights that holds the most of them (NaN where
    none votes)."""
    logs = torch.where(votes, heights.clamp(min=1e-12).log(), torch.inf).flatten(1)
    logs = logs.sort(dim=1).values
    n = votes.flatten(1).sum(1, keepdim=True)
    ends = torch.searchsorted(logs, logs + 2 * math.log1p(tolerance), right=True).clamp(max=n)
    index = torch.arange(logs.shape[1], device=logs.device).expand_as(logs)
    start = torch.where(index < n, ends - index, 0).argmax(1, keepdim=True)
    window = (index >= start) & (index < ends.gather(1, start))
    return torch.where(window, logs, torch.nan).nanmedian(1).values.exp()


def road_gate(
    error_road: torch.Tensor,
    error_at_infinity: torch.Tensor,
    below: torch.Tensor,
    margin: float = 0.01,
    min_rows: int = 6,
) -> torch.Tensor:
    """0 where the road at a pixel's row explains it worse than infinity does, by ``margin``.

    ``error_road`` is the per-pixel minimum reprojection error of the frames warped with the
    ground's depth at every row (:func:`ground_plane_bound`), ``error_at_infinity`` the same at
    infinite depth (only the rotation moves the pixels). The road and whatever stands still on
    it (nearer than the road behind it) move in the image by at least the road's flow, so the
    road's warp fits them better than no translation at all; a pixel that drives with the
    camera fits infinity better. Unlike :func:`infinity_gate` the test does not read the
    current depth, so it holds a car back whatever depth it has taken (on the road, or behind
    it), and the margin keeps flat colour, which every warp fits, from being gated. Pixels
    fewer than ``min_rows`` rows below the principal point are never gated.

    Args:
        error_road: ``(B, 1, H, W)`` per-pixel minimum reprojection error at the ground's depth.
        error_at_infinity: ``(B, 1, H, W)`` the same at infinite depth.
        below: ``(B or 1, 1, H, 1)`` each row's ``v - cy`` in pixels
            (:func:`ground_plane_bound`'s second output).
        margin: how much worse (>= 0, in the photometric error's units) the road must fit.
        min_rows: rows below the principal point from which the test applies (>= 1).

    Returns:
        ``(B, 1, H, W)`` gate of 0s and 1s in ``error_road``'s dtype.

    Example:
        >>> road = torch.tensor([[[[0.02, 0.30], [0.30, 0.30]]]])
        >>> at_infinity = torch.tensor([[[[0.20, 0.01], [0.30, 0.01]]]])
        >>> below = torch.tensor([[[[5.0], [6.0]]]])  # row 0 is too near the horizon
        >>> road_gate(road, at_infinity, below)
        tensor([[[[1., 1.],
                  [1., 0.]]]])
    """
    check_bchw(error_road, "error_road", channels=1)
    if error_at_infinity.shape != error_road.shape:
        raise ValueError(
            f"error_at_infinity must have error_road's shape {tuple(error_road.shape)}, got "
            f"{tuple(error_at_infinity.shape)}"
        )
    B, _, H, _ = error_road.shape
    if below.dim() != 4 or below.shape[1:] != (1, H, 1) or below.shape[0] not in (1, B):
        raise ValueError(
            f"below must be (B or 1, 1, {H}, 1) for error_road {tuple(error_road.shape)}, got "
            f"{tuple(below.shape)}"
        )
    if not (margin >= 0 and min_rows >= 1):
        raise ValueError(f"margin must be >= 0 and min_rows >= 1, got {margin} and {min_rows}")
    worse = error_road.detach() > error_at_infinity.detach() + margin
    return (~((below >= min_rows) & worse)).to(error_road.dtype)


def spread_gate(
    gate: torch.Tensor, image: torch.Tensor, steps: int = 8, threshold: float = 0.05
) -> torch.Tensor:
    """The gated pixels grown, ``steps`` times, into their 4-neighbours of nearly their colour.

    A neighbour joins where the largest per-channel difference between the two pixels is below
    ``threshold``, so the held-back set fills the region of uniform colour it started in (a
    car's body, bounded by its outline) by up to ``steps`` pixels, and stops at edges. Written
    by hand: a masked morphological dilation (Kornia's ``dilation`` has no per-edge mask).

    Args:
        gate: ``(B, 1, H, W)`` gate in [0, 1] (gated: ``< 0.5``).
        image: ``(B, C, H, W)`` the target frame (colours in [0, 1]).
        steps: how many pixels the held-back set may grow (>= 0; 0: the gate itself, as 0s
            and 1s).
        threshold: the largest colour step (> 0) the growth crosses.

    Returns:
        ``(B, 1, H, W)`` gate of 0s and 1s in ``gate``'s dtype: 0 where ``gate`` held the pixel
        back or the growth reached it.

    Example:
        >>> image = torch.tensor([[[[0.2, 0.2, 0.2, 0.9, 0.9]]]])  # a region, then an edge
        >>> gate = torch.tensor([[[[0.0, 1.0, 1.0, 1.0, 1.0]]]])
        >>> spread_gate(gate, image, steps=4)
        tensor([[[[0., 0., 0., 1., 1.]]]])
    """
    check_bchw(image, "image")
    _check_gate(gate, image, "image")
    if not (steps >= 0 and threshold > 0):
        raise ValueError(f"steps must be >= 0 and threshold > 0, got {steps} and {threshold}")
    image = image.detach()
    joins_below = (image[..., 1:, :] - image[..., :-1, :]).abs().amax(1, keepdim=True) < threshold
    joins_right = (image[..., :, 1:] - image[..., :, :-1]).abs().amax(1, keepdim=True) < threshold
    held = gate.detach() < 0.5
    for _ in range(steps):
        grown = held.clone()
        grown[..., 1:, :] |= held[..., :-1, :] & joins_below
        grown[..., :-1, :] |= held[..., 1:, :] & joins_below
        grown[..., :, 1:] |= held[..., :, :-1] & joins_right
        grown[..., :, :-1] |= held[..., :, 1:] & joins_right
        held = grown
    return (~held).to(gate.dtype)


def ground_contact_loss(
    disp: torch.Tensor, gate: torch.Tensor, threshold: float = 0.5
) -> torch.Tensor:
    """Gated pixels are no farther than their foot: ``relu(1 - disp / disp_foot)``, averaged.

    A pixel is gated where ``gate < threshold``. Its foot is the nearest ungated pixel at or
    below it in its column (image rows grow downwards); the term is ``relu(disp_foot - disp) /
    disp_foot`` on the gated pixels that have a foot and 0 elsewhere, averaged over **all**
    pixels (so that its pull on one pixel does not grow as fewer pixels are gated), with the
    foot's disparity detached: only the gated pixels move (towards the foot's disparity, never
    beyond).

    Args:
        disp: ``(B, 1, H, W)`` disparity (``1 / depth``), positive.
        gate: ``(B, 1, H, W)`` gate in [0, 1].
        threshold: gate values below it are gated.

    Returns:
        A 0-d tensor, differentiable in ``disp``.

    Example:
        >>> disp = torch.tensor([[[[0.1], [0.1], [0.4]]]])  # a column: two far pixels over a near one
        >>> gate = torch.tensor([[[[1.0], [0.0], [1.0]]]])  # the middle pixel is gated
        >>> ground_contact_loss(disp, gate)  # relu(0.4 - 0.1) / 0.4 over 3 pixels
        tensor(0.2500)
    """
    check_bchw(disp, "disp", channels=1)
    _check_gate(gate, disp, "disp")
    H = disp.shape[-2]
    gated = gate.detach() < threshold
    rows = torch.arange(H, device=disp.device).view(1, 1, H, 1).expand_as(disp)
    own_or_none = torch.where(gated, torch.full_like(rows, H), rows)
    # the smallest row index >= each row that is ungated: a running minimum from the bottom
    foot_row = own_or_none.flip(-2).cummin(dim=-2).values.flip(-2)
    has_foot = gated & (foot_row < H)
    disp_foot = disp.detach().gather(-2, foot_row.clamp(max=H - 1))
    shortfall = torch.relu(disp_foot - disp) / disp_foot.clamp(min=torch.finfo(disp.dtype).tiny)
    return torch.where(has_foot, shortfall, torch.zeros_like(shortfall)).mean()


def below_ground_loss(
    disp: torch.Tensor,
    K: torch.Tensor,
    margin: float = 0.3,
    min_rows: int = 6,
    height_rows: int = 6,
    height: GroundHeight = "bottom",
) -> torch.Tensor:
    """No pixel is behind the ground plane at its row: ``relu(1 - disp / disp_min)``, averaged.

    ``disp_min = 1 / ((1 + margin) * bound)``, with ``bound`` the ground's depth at the pixel's
    row (:func:`ground_plane_bound` of ``1 / disp``, detached, so the camera height comes from
    the depth itself, its bottom rows or with ``height="mode"`` the height most pixels below
    the horizon share, and the term is scale-free). The bound holds for the road and
    for everything standing on it, so unlike :func:`ground_contact_loss` the term applies to
    every pixel ``min_rows`` or more rows below the principal point; it is 0 for a pixel in
    front of the bound and pulls a pixel behind it (a car sunk into the background) towards it,
    never beyond. Averaged over **all** pixels.

    Args:
        disp: ``(B, 1, H, W)`` disparity (``1 / depth``), positive.
        K: ``(B, 3, 3)`` pixel intrinsics.
        margin: the relative tolerance (>= 0) of the bound, as in :func:`ground_plane_gate`.
        min_rows: rows below the principal point from which the bound applies (>= 1).
        height_rows: the bottom rows that estimate the camera height (>= 1).
        height: ``"bottom"`` (those rows) or ``"mode"`` (:func:`ground_plane_bound`).

    Returns:
        A 0-d tensor, differentiable in ``disp``.

    Example:
        >>> K = torch.tensor([[[10.0, 0, 1.5], [0, 10.0, -0.5], [0, 0, 1]]])  # cy above row 0
        >>> depth = 10.0 * 1.5 / (torch.arange(4.0) + 0.5).view(1, 1, 4, 1).repeat(1, 1, 1, 4)
        >>> float(below_ground_loss(1 / depth, K, margin=0.01, min_rows=1, height_rows=2))  # the road
        0.0
        >>> depth[0, 0, 1, 2] = 40.0  # behind the road at its row (10 m): 1 - 1.01 * 10 / 40
        >>> round(float(below_ground_loss(1 / depth, K, margin=0.01, min_rows=1, height_rows=2)) * 16, 4)
        0.7475
    """
    check_bchw(disp, "disp", channels=1)
    limit, applies = _ground_limit(1.0 / disp.detach(), K, margin, min_rows, height_rows, height)
    shortfall = torch.relu(1.0 - disp * limit)  # 1 - disp / disp_min, disp_min = 1 / limit
    return torch.where(applies, shortfall, torch.zeros_like(shortfall)).mean()
