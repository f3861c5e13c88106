"""Tests of dyna_geom.alignment.align_pose: pose recovery on ray-cast scenes with exact depth and
on SyntheticScenes, the cost it reports, degenerate and bad input, batching, dtypes, gradients.

The scenes are ray-cast analytically (no warp is involved in making them): planes and boxes in
the target frame carry a smooth solid texture ``I(X) = 0.5 + sum_k a_k sin(w_k . X + phi_k)``
of the 3D point, so a surface point has the same intensity in every view (brightness constancy)
and the target depth is the exact z of the first hit. The source image is rendered by casting
the source camera's rays into the same scene, so the only error left at the true pose is the
bilinear resampling of a smooth image (and, for the box, the occlusion boundaries, which the
tests mask out with an exact visibility test).
"""

from __future__ import annotations

import math
from typing import Any

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from dyna_geom.alignment import AlignmentInfo, align_pose
from dyna_geom.data import SyntheticScenes
from dyna_geom.geometry import backproject, pose_from_axis_angle
from dyna_geom.metrics import pose_errors
from dyna_geom.warping import warp

METHODS = ("forward", "inverse")
DELTA = 0.05  # align_pose's default huber_delta

# ---------------------------------------------------------------- ray-cast scenes (exact depth)
# A primitive: ("plane", normal, d) with normal . X = d, ("box", lo, hi) seen from outside (an
# occluder), or ("room", lo, hi) seen from inside (walls, floor, back wall: no occlusion).
Prim = tuple[str, tuple[float, float, float], object]


def _intrinsics(H: int, W: int) -> torch.Tensor:
    """A wide (about 85 degrees across), slightly off-centre pinhole camera."""
    f = 0.55 * W
    return torch.tensor(
        [[[f, 0.0, (W - 1) / 2 + 0.3], [0.0, f, (H - 1) / 2 - 0.2], [0.0, 0.0, 1.0]]],
        dtype=torch.float64,
    )


def _texture(X: torch.Tensor, seed: int, channels: int, fine: float = 1.0) -> torch.Tensor:
    """A smooth solid texture of 3D points ``X`` ``(B, 3, N)`` -> ``(B, C, N)`` in (0.05, 0.95).

    Wavelengths (2.5-8 m) / ``fine``: with ``fine=1``, 7 pixels or more at the scenes' depths,
    so bilinear resampling is accurate; the amplitudes sum to 0.45, so nothing is clipped (a
    clip would put kinks in it).
    """
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(channels):
        n = 6
        dirs = torch.randn(n, 3, generator=g, dtype=torch.float64)
        dirs = dirs / dirs.norm(dim=1, keepdim=True)
        freq = fine * (0.8 + 1.7 * torch.rand(n, generator=g, dtype=torch.float64))
        phase = 2 * math.pi * torch.rand(n, generator=g, dtype=torch.float64)
        amp = 0.5 + torch.rand(n, generator=g, dtype=torch.float64)
        amp = 0.45 * amp / amp.sum()
        arg = torch.einsum("kc,bcn->bkn", dirs * freq[:, None], X) + phase[None, :, None]
        out.append(0.5 + (amp[None, :, None] * torch.sin(arg)).sum(1))
    return torch.stack(out, 1)


def _cast(prims: list[Prim], origin: torch.Tensor, direction: torch.Tensor) -> torch.Tensor:
    """Nearest hit ``lam`` of the rays ``origin + lam direction`` (target frame), ``(B, N)``."""
    best = torch.full(direction[:, 0].shape, math.inf, dtype=torch.float64)
    inf = torch.full_like(best, math.inf)
    for kind, a, b in prims:
        if kind == "plane":
            n = torch.tensor(a, dtype=torch.float64).view(1, 3, 1)
            n = n / n.norm()
            lam = (float(b) - (n * origin).sum(1)) / (n * direction).sum(1)  # type: ignore[arg-type]
            lam = torch.where(lam > 0, lam, inf)
        else:
            lo = torch.tensor(a, dtype=torch.float64).view(1, 3, 1)
            hi = torch.tensor(b, dtype=torch.float64).view(1, 3, 1)
            t1, t2 = (lo - origin) / direction, (hi - origin) / direction
            near = torch.minimum(t1, t2).amax(1)
            far = torch.maximum(t1, t2).amin(1)
            lam = far if kind == "room" else torch.where((far >= near) & (near > 0), near, inf)
        best = torch.minimum(best, lam)
    return best


def _render(
    prims: list[Prim], cam_T_tgt: torch.Tensor, K: torch.Tensor, H: int, W: int, seed: int, C: int,
    fine: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """Image ``(B, C, H, W)`` and z-depth ``(B, 1, H, W)`` of the camera ``cam_T_tgt``."""
    B = cam_T_tgt.shape[0]
    v, u = torch.meshgrid(
        torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij"
    )
    rays = torch.linalg.inv(K[0]) @ torch.stack((u, v, torch.ones_like(u))).reshape(3, -1)
    R, t = cam_T_tgt[:, :3, :3], cam_T_tgt[:, :3, 3:]
    origin = -R.transpose(1, 2) @ t  # the camera centre in the target frame
    direction = R.transpose(1, 2) @ rays  # camera z = 1 per unit of lam: lam is the z-depth
    lam = _cast(prims, origin, direction)
    image = _texture(origin + direction * lam[:, None], seed, C, fine)
    return image.reshape(B, C, H, W), lam.reshape(B, 1, H, W)


def _prims(kind: str, tilt: tuple[float, float] = (0.0, 0.0), dist: float = 5.0) -> list[Prim]:
    tx, ty = tilt
    if kind == "front":  # fronto-parallel plane
        return [("plane", (0.0, 0.0, 1.0), dist)]
    if kind == "slanted":  # depth about 3-10 m
        return [("plane", (0.25 + tx, -0.5 + ty, 1.0), dist - 1.0)]
    if kind == "room":  # the inside of a box: floor, walls and back wall, depth 1.8-9 m
        return [("room", (-3.0 + tx, -1.5 + ty, -1.0), (2.5 + tx, 1.2 + ty, dist + 4.0))]
    # "step": a box 3-4 m away in front of a slanted back plane at 6-10 m
    return [
        ("plane", (0.2 + tx, -0.3 + ty, 1.0), dist + 1.0),
        ("box", (-1.2 + tx, -0.8 + ty, 3.0), (0.8 + tx, 2.0 + ty, 4.0)),
    ]


def _visible(
    prims: list[Prim], src_T_tgt: torch.Tensor, depth_tgt: torch.Tensor, depth_src: torch.Tensor,
    K: torch.Tensor,
) -> torch.Tensor:  # fmt: skip
    """Target pixels seen unoccluded from the source, at least a pixel away from a depth step
    in either view (bilinear sampling across a step mixes two surfaces)."""
    B, _, H, W = depth_tgt.shape
    points = backproject(depth_tgt, K).reshape(B, 3, -1)
    centre = -src_T_tgt[:, :3, :3].transpose(1, 2) @ src_T_tgt[:, :3, 3:]
    seen = (_cast(prims, centre, points - centre) > 1 - 1e-6).reshape(B, 1, H, W)

    def steps(d: torch.Tensor) -> torch.Tensor:
        return (F.max_pool2d(d, 3, 1, 1) + F.max_pool2d(-d, 3, 1, 1)) > 1.0

    near_src_step, _ = warp(steps(depth_src).double(), depth_tgt, src_T_tgt, K)
    return seen & (near_src_step == 0) & ~steps(depth_tgt)


def _scene(
    kind: str, src_T_tgt: torch.Tensor, H: int = 48, W: int = 64, seed: int = 0, C: int = 1,
    tilt: tuple[float, float] = (0.0, 0.0), dist: float = 5.0,
) -> dict[str, torch.Tensor]:  # fmt: skip
    """Target and source images, exact target depth, K and (for the box) the visibility."""
    prims = _prims(kind, tilt, dist)
    K = _intrinsics(H, W)
    B = src_T_tgt.shape[0]
    identity = torch.eye(4, dtype=torch.float64).expand(B, 4, 4)
    image_tgt, depth_tgt = _render(prims, identity, K, H, W, seed, C)
    image_src, depth_src = _render(prims, src_T_tgt, K, H, W, seed, C)
    K = K.expand(B, 3, 3)
    out = {"image_tgt": image_tgt, "image_src": image_src, "depth_tgt": depth_tgt, "K": K}
    if kind == "step":
        out["valid"] = _visible(prims, src_T_tgt, depth_tgt, depth_src, K)
    return out


def _pose(rotvec: list[float], t: list[float]) -> torch.Tensor:
    return pose_from_axis_angle(
        torch.tensor([rotvec], dtype=torch.float64), torch.tensor([t], dtype=torch.float64)
    )


def _rough_start(src_T_tgt: torch.Tensor) -> torch.Tensor:
    """Identity rotation and 60 % of the true translation."""
    init = torch.eye(4, dtype=src_T_tgt.dtype).repeat(src_T_tgt.shape[0], 1, 1)
    init[:, :3, 3] = 0.6 * src_T_tgt[:, :3, 3]
    return init


def _translation_error(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """``|t_pred - t_gt| / |t_gt|`` per item."""
    t_gt = gt[:, :3, 3].double()
    return (pred[:, :3, 3].double() - t_gt).norm(dim=1) / t_gt.norm(dim=1)


def _reference_cost(
    image_tgt: torch.Tensor, image_src: torch.Tensor, depth_tgt: torch.Tensor, K: torch.Tensor,
    src_T_tgt: torch.Tensor, weights: torch.Tensor | None = None,
) -> torch.Tensor:  # fmt: skip
    """The documented cost written out with dyna_geom.warping.warp: the weighted mean Huber
    penalty of the per-channel residual over the pixels valid for the warp, with depth > 0."""
    warped, valid = warp(image_src, depth_tgt, src_T_tgt, K)
    r = warped - image_tgt
    a = r.abs()
    penalty = torch.where(a <= DELTA, 0.5 * r * r, DELTA * (a - 0.5 * DELTA))
    w = valid.to(r.dtype) * (depth_tgt > 0).to(r.dtype)
    if weights is not None:
        w = w * weights
    return (penalty * w).sum((1, 2, 3)) / (w.sum((1, 2, 3)) * r.shape[1])


def _unit(v: tuple[float, float, float]) -> list[float]:
    n = math.sqrt(sum(x * x for x in v))
    return [x / n for x in v]


_axis = st.tuples(*[st.floats(-1.0, 1.0)] * 3).filter(lambda v: sum(x * x for x in v) > 0.05)


# ---------------------------------------------------------------- recovery (hypothesis)
@pytest.mark.parametrize("method", METHODS)
@settings(max_examples=10, deadline=None)
@given(
    kind=st.sampled_from(["front", "slanted", "room", "step"]),
    axis=_axis,
    angle_deg=st.floats(0.0, 2.0),
    direction=_axis,
    t_norm=st.floats(0.15, 0.5),  # 3-10 % of the scenes' typical depth (5 m)
    seed=st.integers(0, 2**16),
    tilt=st.tuples(st.floats(-0.15, 0.15), st.floats(-0.15, 0.15)),
    dist=st.floats(4.5, 5.5),
)
def test_recovers_pose_on_raycast_scenes(
    method: str,
    kind: str,
    axis: tuple[float, float, float],
    angle_deg: float,
    direction: tuple[float, float, float],
    t_norm: float,
    seed: int,
    tilt: tuple[float, float],
    dist: float,
) -> None:
    """From identity rotation and 60 % of the translation (rotation error up to 2 deg,
    translation error 40 %), 48x64 float32, default settings: rotation within 0.4 deg and
    translation within 20 % of its norm. Measured over 40 draws per scene kind and method (320
    in all): at worst 0.26 deg (the fronto-parallel plane, whose rotation/translation ambiguity
    is the least constrained) and 11 %; medians 0.02-0.06 deg and 0.6-1.6 %. What is left is
    the bias of bilinear resampling on a 48x64 image, about 1/20 of a pixel."""
    true = _pose(
        [math.radians(angle_deg) * x for x in _unit(axis)], [t_norm * x for x in _unit(direction)]
    )
    s = _scene(kind, true, seed=seed, tilt=tilt, dist=dist)
    init = _rough_start(true)
    f32 = {k: v.float() if v.is_floating_point() else v for k, v in s.items()}
    pose, info = align_pose(
        f32["image_tgt"], f32["image_src"], f32["depth_tgt"], f32["K"], init.float(),
        valid=f32.get("valid"), method=method,
    )  # fmt: skip
    rot = float(pose_errors(pose.double(), true)["rot_deg"][0])
    trans = float(_translation_error(pose, true)[0])
    assert rot < 0.4 and trans < 0.2, (kind, rot, trans)
    assert float(info.cost[0]) < float(info.initial_cost[0])
    assert torch.isfinite(pose).all()


@settings(max_examples=5, deadline=None)
@given(scale=st.floats(0.01, 100.0), seed=st.integers(0, 2**16))
def test_scale_equivariance(scale: float, seed: int) -> None:
    """Scaling the depth and the starting translation by ``s`` gives the same rotation and ``s``
    times the translation (the cost, the LM damping and the stopping rule are scale-free)."""
    true = _pose([0.01, -0.02, 0.005], [0.2, -0.05, 0.3])
    s = _scene("slanted", true, H=32, W=48, seed=seed)
    init = _rough_start(true)
    pose1, _ = align_pose(s["image_tgt"], s["image_src"], s["depth_tgt"], s["K"], init)
    scaled = init.clone()
    scaled[:, :3, 3] *= scale
    pose2, _ = align_pose(s["image_tgt"], s["image_src"], scale * s["depth_tgt"], s["K"], scaled)
    # equal up to the solver's 1e-9 relative diagonal loading, which is not scale-free
    torch.testing.assert_close(pose2[:, :3, :3], pose1[:, :3, :3], atol=1e-6, rtol=0)
    torch.testing.assert_close(pose2[:, :3, 3] / scale, pose1[:, :3, 3], atol=1e-5, rtol=0)


@pytest.mark.parametrize("method", METHODS)
def test_three_channels_and_wrong_sign_start(method: str) -> None:
    """Colour images (the Jacobian stacks channels) and a start whose translation points the
    wrong way along x: still recovered."""
    true = _pose([0.0, 0.02, -0.01], [0.3, 0.05, 0.2])
    s = _scene("room", true, seed=7, C=3)
    init = _rough_start(true)
    init[:, 0, 3] = -0.1
    pose, _ = align_pose(
        s["image_tgt"], s["image_src"], s["depth_tgt"], s["K"], init, method=method
    )
    assert float(pose_errors(pose, true)["rot_deg"][0]) < 0.3
    assert float(_translation_error(pose, true)[0]) < 0.15


def test_forward_and_inverse_agree() -> None:
    """The inverse-compositional fast path and the forward-compositional reference converge to
    the same pose on a clean scene (both stop within the resampling bias of each other)."""
    true = _pose([0.012, -0.02, 0.004], [0.25, -0.1, 0.3])
    s = _scene("slanted", true, seed=3)
    init = _rough_start(true)
    kw = {"iterations": 30, "levels": 3}
    fwd, _ = align_pose(
        s["image_tgt"], s["image_src"], s["depth_tgt"], s["K"], init, method="forward", **kw
    )
    inv, _ = align_pose(
        s["image_tgt"], s["image_src"], s["depth_tgt"], s["K"], init, method="inverse", **kw
    )
    assert float(pose_errors(inv, fwd)["rot_deg"][0]) < 0.05
    assert float((inv[0, :3, 3] - fwd[0, :3, 3]).norm() / fwd[0, :3, 3].norm()) < 0.02


# ---------------------------------------------------------------- SyntheticScenes
@pytest.fixture(scope="module")
def synthetic_pairs() -> dict[str, torch.Tensor]:
    """The first 12 (t, t-1) pairs of the test split at 64x224, with the true depth."""
    ds = SyntheticScenes("test", height=64, width=224, frame_ids=(0, -1))
    items = [ds[i] for i in range(12)]
    return {
        "image_tgt": torch.stack([it["image"][0] for it in items]),
        "image_src": torch.stack([it["image"][1] for it in items]),
        "depth_tgt": torch.stack([it["depth"] for it in items]),
        "K": torch.stack([it["K"] for it in items]),
        "pose": torch.stack([it["pose"][0] for it in items]),
        "static": 1.0 - torch.stack([it["dynamic_mask"] for it in items]),
    }


@pytest.mark.parametrize("method", METHODS)
def test_synthetic_scenes_true_depth(synthetic_pairs: dict[str, torch.Tensor], method: str) -> None:
    """True depth (sky, depth 0, masked by ``valid``), static mask as ``weights``; start:
    identity rotation and 60 % of the translation turned 10 deg off its direction. Measured on
    the 48 pairs of benchmarks/bench_alignment.py (8-bit images, shading and occlusions keep the
    cost above zero at the true pose): median rotation error 0.13 (forward) / 0.15 (inverse)
    deg against a median true rotation of 0.44 deg, 48/48 and 44/48 pairs under 0.5 deg; median
    direction error 2.2 / 2.4 deg, 47/48 and 43/48 pairs under 8 deg. On these 12 pairs: 12
    and 11 under 0.5 deg, 12 and 11 under 8 deg; asserted: 9 of 12, medians 0.3 and 5 deg."""
    p = synthetic_pairs
    true = p["pose"]
    B = true.shape[0]
    t = true[:, :3, 3]
    off = torch.linalg.cross(torch.randn(B, 3, generator=torch.Generator().manual_seed(0)), t)
    off = math.radians(10.0) * off / off.norm(dim=1, keepdim=True)
    init = torch.eye(4).repeat(B, 1, 1)
    init[:, :3, 3] = (
        0.6 * (pose_from_axis_angle(off, torch.zeros_like(t))[:, :3, :3] @ t[..., None])[..., 0]
    )
    pose, info = align_pose(
        p["image_tgt"], p["image_src"], p["depth_tgt"], p["K"], init,
        valid=p["depth_tgt"] > 0, weights=p["static"], method=method,
    )  # fmt: skip
    err, err0 = pose_errors(pose, true), pose_errors(init, true)
    rot, direction = err["rot_deg"], err["dir_deg"]
    assert float(err0["dir_deg"].min()) > 9.9
    assert float(rot.median()) < min(0.3, 0.6 * float(err["rot_gt_deg"].median()))
    assert int((rot < 0.5).sum()) >= 9, rot
    assert float(direction.median()) < 5.0
    assert int((direction < 8.0).sum()) >= 9, direction
    assert bool((info.cost < info.initial_cost).all())
    # sky at 80 m instead of masked: the same figures
    far = torch.where(p["depth_tgt"] > 0, p["depth_tgt"], torch.full_like(p["depth_tgt"], 80.0))
    pose80, _ = align_pose(
        p["image_tgt"], p["image_src"], far, p["K"], init, weights=p["static"], method=method
    )
    assert float(pose_errors(pose80, true)["rot_deg"].median()) < 0.3


def _speed_error(pose: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """``| |t_pred| / |t_gt| - 1 |`` per item."""
    return (pose[:, :3, 3].norm(dim=1) / true[:, :3, 3].norm(dim=1) - 1).abs()


def test_translation_hypotheses_recover_a_far_speed(
    synthetic_pairs: dict[str, torch.Tensor],
) -> None:
    """The speed from 30 % of the true translation (identity rotation), ``"speed"`` mode, the
    recipes' settings (grey images, ``huber_delta=0.01``, ``iterations=(10, 10, 5)``), true
    depth with the sky at 80 m and the static mask. Measured on these 12 pairs: without
    hypotheses 10 of 12 speeds end within 10 % and two stay 39 % and 47 % short; with
    ``(0.5, 1, 2, 4)`` 11 of 12 within 10 % and the worst 11 %, median rotation error 0.05
    deg. Asserted: all within 15 %, >= 11 within 10 %, median rotation < 0.15 deg. Without the
    default length search (which alone brings the worst to 7 %)."""
    p = synthetic_pairs
    true = p["pose"]
    init = torch.eye(4).repeat(true.shape[0], 1, 1)
    init[:, :3, 3] = 0.3 * true[:, :3, 3]
    far = torch.where(p["depth_tgt"] > 0, p["depth_tgt"], torch.full_like(p["depth_tgt"], 80.0))
    grey_tgt, grey_src = p["image_tgt"].mean(1, keepdim=True), p["image_src"].mean(1, keepdim=True)
    args = (grey_tgt, grey_src, far, p["K"], init)
    kw: dict[str, Any] = {
        "weights": p["static"], "translation": "speed", "levels": 3,
        "iterations": (10, 10, 5), "huber_delta": 0.01, "length_search": None,
    }  # fmt: skip
    plain, _ = align_pose(*args, **kw)
    multi, info = align_pose(*args, translation_hypotheses=(0.5, 1, 2, 4), **kw)
    err, err_plain = _speed_error(multi, true), _speed_error(plain, true)
    assert float(err_plain.max()) > 0.3  # the failure the hypotheses are for
    assert float(err.max()) < 0.15, err
    assert int((err < 0.1).sum()) >= 11, err
    assert float(pose_errors(multi, true)["rot_deg"].median()) < 0.15
    assert bool((info.cost <= info.initial_cost).all())
    for h in info.history:  # the chosen hypothesis' history never rises
        assert bool((h[1:] <= h[:-1] + 1e-7).all())


# a corridor seen from inside: walls 1.6 m to either side, floor, ceiling, back wall at 12 m
CORRIDOR: list[Prim] = [("room", (-1.6, -1.3, -1.0), (1.6, 1.2, 12.0))]
CORRIDOR_SPEEDS = (0.4, 0.7, 1.0, 1.4)  # metres forward per frame
CORRIDOR_TURNS = ((0.0, 0.3, 0.0), (0.2, -0.5, 0.0), (-0.3, 0.8, 0.1), (0.1, -0.2, -0.1))  # deg


@pytest.fixture(scope="module")
def corridor() -> dict[str, torch.Tensor]:
    """Forward motion of 0.4-1.4 m with turns of up to 0.85 deg through :data:`CORRIDOR` at
    64x224, textured 4x finer than the other scenes (wavelengths 0.6-2 m, 6 pixels or more at
    the back wall), exact depth."""
    rotvec = torch.tensor(
        [[math.radians(a) for a in t] for t in CORRIDOR_TURNS], dtype=torch.float64
    )
    t = torch.tensor([[0.02, -0.01, v] for v in CORRIDOR_SPEEDS], dtype=torch.float64)
    true = pose_from_axis_angle(rotvec, t)
    H, W, B = 64, 224, true.shape[0]
    K = _intrinsics(H, W)
    identity = torch.eye(4, dtype=torch.float64).expand(B, 4, 4)
    image_tgt, depth_tgt = _render(CORRIDOR, identity, K, H, W, 3, 1, fine=4.0)
    image_src, _ = _render(CORRIDOR, true, K, H, W, 3, 1, fine=4.0)
    return {
        "image_tgt": image_tgt.float(), "image_src": image_src.float(),
        "depth_tgt": depth_tgt.float(), "K": K.expand(B, 3, 3).float(), "pose": true,
    }  # fmt: skip


def _rotation_error_deg(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """The angle of ``R_pred R_gt^T`` in float64, from ``|R_pred - R_gt|_F = 2 sqrt(2)
    sin(angle / 2)`` (exact near 0, where an ``acos`` of the trace in float32 steps by 0.02 deg)."""
    diff = (pred[:, :3, :3].double() - gt[:, :3, :3].double()).flatten(1).norm(dim=1)
    return torch.rad2deg(2 * torch.asin((diff / (2 * math.sqrt(2))).clamp(max=1.0)))


@pytest.mark.parametrize("length", [0.5, 0.75, 1.25, 1.5])
def test_default_converges_from_a_rough_speed_in_a_corridor(
    corridor: dict[str, torch.Tensor], length: float
) -> None:
    """Issue 20: with default arguments, from no rotation and the translation's length off by up
    to 50 %, every motion ends within 0.05 deg and 3 % of the truth, converged."""
    c = corridor
    true = c["pose"]
    init = torch.eye(4).repeat(true.shape[0], 1, 1)
    init[:, :3, 3] = length * true[:, :3, 3].float()
    args = (c["image_tgt"], c["image_src"], c["depth_tgt"], c["K"], init)
    pose, info = align_pose(*args)
    rot = _rotation_error_deg(pose, true)
    err = _translation_error(pose, true)
    assert float(rot.max()) <= 0.05, rot
    assert float(err.max()) <= 0.03, err
    assert bool(info.converged.all()), info.converged
    for h in info.history:  # the length search and the rotation-first iterations included
        assert bool((h[1:] <= h[:-1]).all())
    if length == 0.5:  # the failure the length search is for
        plain, _ = align_pose(*args, length_search=None)
        assert float(_translation_error(plain, true).max()) > 0.1


def test_default_keeps_the_start_of_a_textureless_corridor(
    corridor: dict[str, torch.Tensor],
) -> None:
    c = corridor
    flat = torch.full_like(c["image_tgt"], 0.5)
    init = torch.eye(4).repeat(c["pose"].shape[0], 1, 1)
    init[:, :3, 3] = 0.5 * c["pose"][:, :3, 3].float()
    pose, info = align_pose(flat, flat.clone(), c["depth_tgt"], c["K"], init)
    assert torch.equal(pose, init) and bool(torch.isfinite(pose).all())
    assert not bool(info.converged.any())


@pytest.mark.parametrize("method", METHODS)
def test_one_unit_hypothesis_is_the_plain_solve(method: str) -> None:
    true = _pose([0.0, 0.02, 0.0], [0.1, 0.0, 0.3])
    s = _scene("slanted", true)
    init = _rough_start(true)
    args = (s["image_tgt"], s["image_src"], s["depth_tgt"], s["K"], init)
    plain, info_plain = align_pose(*args, method=method)
    one, info_one = align_pose(*args, method=method, translation_hypotheses=(1.0,))
    torch.testing.assert_close(one, plain, rtol=0, atol=0)
    torch.testing.assert_close(info_one.cost, info_plain.cost, rtol=0, atol=0)
    assert torch.equal(info_one.iterations, info_plain.iterations)


# ---------------------------------------------------------------- identity, cost, history
@pytest.mark.parametrize("method", METHODS)
def test_identical_images_return_identity(method: str, dtype: torch.dtype) -> None:
    s = _scene("slanted", _pose([0.0, 0.0, 0.0], [0.0, 0.0, 0.0]), H=24, W=32, seed=1)
    image = s["image_tgt"].to(dtype)
    eye = torch.eye(4, dtype=dtype)[None]
    pose, info = align_pose(
        image, image.clone(), s["depth_tgt"].to(dtype), s["K"].to(dtype), eye, method=method
    )
    torch.testing.assert_close(pose, eye, atol=1e-6, rtol=0)
    assert bool(info.converged[0]) and float(info.cost[0]) < 1e-10


@pytest.mark.parametrize("method", METHODS)
def test_cost_matches_reference_and_never_rises(method: str) -> None:
    """``info.initial_cost`` and ``info.cost`` are the documented robust cost (recomputed here
    with ``warp``, weights and Huber outliers included); the history never rises within a level
    (the levels are different images, so not across them) and ends at ``info.cost``."""
    true = _pose([0.01, 0.015, -0.005], [0.3, -0.1, 0.25])
    s = _scene("step", true, H=32, W=48, seed=11)  # unmasked occlusions: residuals beyond delta
    weights = torch.rand(
        1, 1, 32, 48, generator=torch.Generator().manual_seed(0), dtype=torch.float64
    )
    init = _rough_start(true)
    args = (s["image_tgt"], s["image_src"], s["depth_tgt"], s["K"])
    pose, info = align_pose(*args, init, weights=weights, method=method)
    torch.testing.assert_close(
        info.initial_cost, _reference_cost(*args, init, weights), rtol=1e-9, atol=0
    )
    torch.testing.assert_close(info.cost, _reference_cost(*args, pose, weights), rtol=1e-9, atol=0)
    assert len(info.history) == 3
    for h in info.history:
        assert h.shape[1] == 1 and 2 <= h.shape[0] <= 21  # default: 10, 10 and 20 iterations
        assert bool((h[1:] <= h[:-1]).all()), h
    assert float(info.history[-1][-1, 0]) == pytest.approx(float(info.cost[0]), rel=1e-12)
    assert float(info.cost[0]) < 0.5 * float(info.initial_cost[0])
    assert 0 < int(info.iterations[0]) <= 45  # + 5 rotation-first iterations


def test_iterations_per_level() -> None:
    true = _pose([0.01, 0.0, 0.0], [0.2, 0.0, 0.1])
    s = _scene("slanted", true, H=32, W=48, seed=2)
    _, info = align_pose(
        s["image_tgt"], s["image_src"], s["depth_tgt"], s["K"], _rough_start(true),
        levels=2, iterations=[4, 0], step_tol=0.0, cost_tol=0.0,
    )  # fmt: skip
    assert [h.shape[0] for h in info.history] == [5, 1]
    assert int(info.iterations[0]) == 4 + 4  # and the length search's rotation-first min(5, 4)


# ---------------------------------------------------------------- degenerate input
@pytest.mark.parametrize("method", METHODS)
def test_flat_image_keeps_initial_pose(method: str) -> None:
    s = _scene("slanted", _pose([0.0, 0.0, 0.0], [0.1, 0.0, 0.0]), H=24, W=32)
    flat = torch.full_like(s["image_tgt"], 0.4)
    init = _pose([0.01, 0.0, 0.0], [0.05, 0.0, 0.1])
    pose, info = align_pose(flat, flat.clone(), s["depth_tgt"], s["K"], init, method=method)
    assert torch.equal(pose, init)
    assert not bool(info.converged[0])
    assert torch.isfinite(info.cost).all() and all(torch.isfinite(h).all() for h in info.history)


@pytest.mark.parametrize("method", METHODS)
def test_nothing_valid_keeps_initial_pose(method: str) -> None:
    true = _pose([0.0, 0.01, 0.0], [0.2, 0.0, 0.1])
    s = _scene("slanted", true, H=24, W=32)
    init = _rough_start(true)
    args = (s["image_tgt"], s["image_src"], s["depth_tgt"], s["K"], init)
    for kw in (
        {"valid": torch.zeros(1, 1, 24, 32, dtype=torch.bool)},
        {"weights": torch.zeros(1, 1, 24, 32, dtype=torch.float64)},
        {"min_pixels": 24 * 32 + 1},
    ):
        pose, info = align_pose(*args, method=method, **kw)
        assert torch.equal(pose, init), kw
        assert not bool(info.converged[0]) and int(info.iterations[0]) == 0, kw
        assert torch.isfinite(info.cost).all() and torch.isfinite(info.valid_fraction).all()
    _, info = align_pose(*args, valid=torch.zeros(1, 1, 24, 32, dtype=torch.bool), method=method)
    assert float(info.valid_fraction[0]) == 0.0


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("depth", [1e-4, 1e6])
def test_extreme_depth_is_finite(method: str, depth: float, dtype: torch.dtype) -> None:
    true = _pose([0.0, 0.01, 0.0], [0.2, 0.0, 0.1])
    s = _scene("slanted", true, H=24, W=32)
    d = torch.full_like(s["depth_tgt"], depth)
    pose, info = align_pose(
        s["image_tgt"].to(dtype), s["image_src"].to(dtype), d.to(dtype), s["K"].to(dtype),
        _rough_start(true).to(dtype), method=method,
    )  # fmt: skip
    assert pose.dtype == dtype and torch.isfinite(pose).all()
    assert torch.isfinite(info.cost).all() and all(torch.isfinite(h).all() for h in info.history)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("backward", [4.0, 50.0])
def test_points_behind_the_camera_are_finite(
    method: str, backward: float, dtype: torch.dtype
) -> None:
    """A large backward translation puts part (4 m: the near half of the plane) or all (50 m)
    of the points behind the source camera."""
    s = _scene("slanted", _pose([0.0, 0.0, 0.0], [0.0, 0.0, 0.0]), H=24, W=32)
    init = _pose([0.0, 0.0, 0.0], [0.0, 0.0, -backward]).to(dtype)
    pose, info = align_pose(
        s["image_tgt"].to(dtype), s["image_src"].to(dtype), s["depth_tgt"].to(dtype),
        s["K"].to(dtype), init, method=method,
    )  # fmt: skip
    assert torch.isfinite(pose).all() and torch.isfinite(info.cost).all()
    assert all(torch.isfinite(h).all() for h in info.history)
    assert float(info.valid_fraction[0]) < 0.5
    if backward == 50.0:
        assert torch.equal(pose, init) and not bool(info.converged[0])


# ---------------------------------------------------------------- bad input
def _args(B: int = 1, C: int = 1, H: int = 8, W: int = 12) -> dict[str, torch.Tensor]:
    return {
        "image_tgt": torch.rand(B, C, H, W),
        "image_src": torch.rand(B, C, H, W),
        "depth_tgt": torch.full((B, 1, H, W), 5.0),
        "K": _intrinsics(H, W).float().expand(B, 3, 3),
        "src_T_tgt_init": torch.eye(4).expand(B, 4, 4),
    }


@pytest.mark.parametrize(
    ("name", "value", "match"),
    [
        ("image_tgt", torch.rand(1, 8, 12), "image_tgt"),
        ("image_src", torch.rand(1, 3, 8, 12), "image_src"),
        ("image_src", torch.rand(2, 1, 8, 12), "batch sizes differ.*image_src"),
        ("image_src", torch.rand(1, 1, 8, 10), "spatial sizes differ.*image_src"),
        ("depth_tgt", torch.full((1, 2, 8, 12), 5.0), "depth_tgt"),
        ("depth_tgt", torch.full((2, 1, 8, 12), 5.0), "batch sizes differ.*depth_tgt"),
        ("depth_tgt", torch.full((1, 1, 8, 12), float("nan")), "depth_tgt must be finite"),
        ("depth_tgt", torch.full((1, 1, 8, 12), float("inf")), "depth_tgt must be finite"),
        ("image_tgt", torch.full((1, 1, 8, 12), float("nan")), "image_tgt must be finite"),
        ("K", torch.eye(3), "K must have shape"),
        ("K", torch.eye(3).expand(2, 3, 3), "K must have batch size"),
        ("K", torch.zeros(1, 3, 3), "K must be invertible"),
        ("src_T_tgt_init", torch.eye(4)[:3][None], "src_T_tgt_init"),
        ("src_T_tgt_init", torch.eye(4).expand(3, 4, 4), "src_T_tgt_init must have batch size"),
        ("src_T_tgt_init", torch.full((1, 4, 4), float("nan")), "src_T_tgt_init must be finite"),
    ],
)
def test_bad_input_names_the_argument(name: str, value: torch.Tensor, match: str) -> None:
    args = _args()
    args[name] = value
    with pytest.raises(ValueError, match=match):
        align_pose(*args.values())


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"valid": torch.ones(1, 8, 12, dtype=torch.bool)}, "valid"),
        ({"valid": torch.ones(2, 1, 8, 12, dtype=torch.bool)}, "batch sizes differ.*valid"),
        ({"valid": torch.ones(1, 1, 8, 11, dtype=torch.bool)}, "spatial sizes differ.*valid"),
        ({"weights": torch.ones(1, 2, 8, 12)}, "weights"),
        ({"weights": torch.full((1, 1, 8, 12), float("nan"))}, "weights must be finite"),
        ({"levels": 0}, "levels"),
        ({"iterations": -1}, "iterations"),
        ({"iterations": [10, 10]}, "iterations"),
        ({"levels": 2, "iterations": [5, -1]}, "iterations"),
        ({"method": "gauss-newton"}, "method"),
        ({"translation_hypotheses": ()}, "translation_hypotheses"),
        ({"translation_hypotheses": (1.0, 0.0)}, "translation_hypotheses"),
        ({"translation_hypotheses": (1.0, float("inf"))}, "translation_hypotheses"),
    ],
)
def test_bad_options_name_the_argument(kw: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        align_pose(*_args().values(), **kw)  # type: ignore[arg-type]


def test_non_float_input_is_rejected() -> None:
    args = _args()
    args["depth_tgt"] = torch.full((1, 1, 8, 12), 5)
    with pytest.raises(ValueError, match="depth_tgt must be a floating-point tensor"):
        align_pose(*args.values())


# ---------------------------------------------------------------- batching, inputs, dtypes
def _batch(
    B: int, H: int = 32, W: int = 48, C: int = 1
) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """B different scenes and poses, stacked."""
    kinds = ["slanted", "room", "step", "front", "slanted"]
    scenes, poses = [], []
    for i in range(B):
        true = _pose([0.01 * (i + 1), -0.01, 0.004 * i], [0.2, 0.05 * i, 0.3 - 0.05 * i])
        scenes.append(_scene(kinds[i % 5], true, H=H, W=W, seed=i, C=C))
        poses.append(true)
    out = {
        k: torch.cat([s[k] for s in scenes]) for k in ("image_tgt", "image_src", "depth_tgt", "K")
    }
    return out, torch.cat(poses)


@pytest.mark.parametrize("method", METHODS)
def test_batch_consistency(method: str) -> None:
    """Batched == one item at a time: the pose, every info field, and the history (an item that
    stopped early keeps its cost in the batched history while the others go on)."""
    s, true = _batch(3)
    init = _rough_start(true)
    weights = torch.rand(
        3, 1, 32, 48, generator=torch.Generator().manual_seed(1), dtype=torch.float64
    )
    pose, info = align_pose(*s.values(), init, weights=weights, method=method)
    for i in range(3):
        one = {k: v[i : i + 1] for k, v in s.items()}
        p1, i1 = align_pose(
            *one.values(), init[i : i + 1], weights=weights[i : i + 1], method=method
        )
        torch.testing.assert_close(pose[i : i + 1], p1, atol=1e-9, rtol=0)
        for field in ("cost", "initial_cost", "valid_fraction"):
            torch.testing.assert_close(
                getattr(info, field)[i : i + 1], getattr(i1, field), atol=1e-12, rtol=1e-9
            )
        assert torch.equal(info.iterations[i : i + 1], i1.iterations)
        assert torch.equal(info.converged[i : i + 1], i1.converged)
        for hb, h1 in zip(info.history, i1.history, strict=True):
            n = h1.shape[0]
            torch.testing.assert_close(hb[:n, i], h1[:, 0], atol=1e-12, rtol=1e-9)
            assert bool((hb[n:, i] == hb[n - 1, i]).all())


@pytest.mark.parametrize("B", [1, 2, 5])
def test_cardinality(B: int) -> None:
    s, true = _batch(B, H=16, W=24)
    pose, info = align_pose(*s.values(), _rough_start(true), iterations=2)
    assert isinstance(info, AlignmentInfo)
    assert pose.shape == (B, 4, 4)
    for field in ("cost", "initial_cost", "iterations", "converged", "valid_fraction"):
        assert getattr(info, field).shape == (B,), field
    assert info.iterations.dtype == torch.int64 and info.converged.dtype == torch.bool
    assert all(h.shape[1] == B and h.shape[0] <= 3 for h in info.history)
    torch.testing.assert_close(
        pose[:, 3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=pose.dtype).expand(B, 4)
    )


def test_does_not_mutate_inputs() -> None:
    s, true = _batch(2)
    init = _rough_start(true)
    valid = s["depth_tgt"] > 4.0
    weights = torch.rand(2, 1, 32, 48, dtype=torch.float64)
    inputs = [*s.values(), init, valid, weights]
    before = [x.clone() for x in inputs]
    align_pose(*s.values(), init, valid=valid, weights=weights)
    for a, b in zip(inputs, before, strict=True):
        assert torch.equal(a, b)


@pytest.mark.parametrize("method", METHODS)
def test_float32_matches_float64(method: str) -> None:
    s, true = _batch(2)
    init = _rough_start(true)
    p64, i64 = align_pose(*s.values(), init, method=method)
    p32, i32 = align_pose(*(x.float() for x in s.values()), init.float(), method=method)
    assert p64.dtype == torch.float64 and p32.dtype == torch.float32
    assert i32.cost.dtype == torch.float32
    # both converge, to points 0.01-0.035 deg apart (measured): the stopping rule (relative
    # cost change 1e-5) leaves that much play along the flat rotation/translation valley of a
    # 32x48 view, which float32 round-off walks differently
    assert bool(i64.converged.all()) and bool(i32.converged.all())
    assert float(pose_errors(p32.double(), p64)["rot_deg"].max()) < 0.07
    assert float(_translation_error(p32, p64).max()) < 0.03


def _translation_modes(method: str, translation: str) -> tuple[torch.Tensor, torch.Tensor]:
    """The start (true translation turned 2 deg, at 60 % of its norm; identity rotation) and the
    result of ``align_pose(..., translation=translation)`` on a room scene."""
    true = _pose([0.015, -0.02, 0.005], [0.25, -0.05, 0.2])
    s = _scene("room", true, seed=5)
    init = torch.eye(4, dtype=torch.float64)[None].clone()
    init[:, :3, 3] = (
        0.6 * (_pose([0.0, math.radians(2.0), 0.0], [0.0] * 3)[:, :3, :3] @ true[:, :3, 3:])[..., 0]
    )
    pose, _ = align_pose(
        *(s[k] for k in ("image_tgt", "image_src", "depth_tgt", "K")), init,
        translation=translation, method=method,
    )  # fmt: skip
    return init, pose


def _angle_deg(a: torch.Tensor, b: torch.Tensor) -> float:
    cos = float((a * b).sum() / (a.norm() * b.norm()))
    return math.degrees(math.acos(min(1.0, cos)))


@pytest.mark.parametrize("method", METHODS)
def test_translation_none_keeps_the_norm(method: str) -> None:
    init, pose = _translation_modes(method, "none")
    torch.testing.assert_close(
        pose[:, :3, 3].norm(dim=1), init[:, :3, 3].norm(dim=1), atol=1e-9, rtol=0
    )
    assert float((pose[:, :3, :3] - init[:, :3, :3]).abs().max()) > 1e-3  # the rotation moved


@pytest.mark.parametrize("method", METHODS)
def test_translation_speed_keeps_the_direction_roughly(method: str) -> None:
    """``"speed"`` changes the length (60 % -> about the true norm); the direction moves less
    than the 2 deg it is off by (measured: forward up to 1.0 deg, inverse 0.25 deg)."""
    init, pose = _translation_modes(method, "speed")
    t0, t1 = init[0, :3, 3], pose[0, :3, 3]
    assert float(t1.norm() / t0.norm()) > 1.4
    assert _angle_deg(t0, t1) < 1.5


@pytest.mark.parametrize(
    ("method", "translation"),
    [
        pytest.param("inverse", "none"),
        pytest.param("inverse", "speed"),
        pytest.param("forward", "none", marks=pytest.mark.xfail(strict=True, reason=(
            "forward compositional: the left increment Exp(phi) rotates the translation too "
            "(t <- Exp(phi) t), so a rotation-only update turns the translation direction by "
            "the rotation correction (about 1 deg here)"))),
        pytest.param("forward", "speed", marks=pytest.mark.xfail(strict=True, reason=(
            "as for 'none': t <- Exp(phi) t + rho, the direction turns with the rotation"))),
    ],
)  # fmt: skip
def test_translation_modes_keep_the_direction(method: str, translation: str) -> None:
    """``"none"`` and ``"speed"`` keep the translation's direction (what they are for: a
    direction the depth cannot tell yet); to 0.3 deg (inverse ``"speed"``: 0.25 deg, measured:
    the increment's rho is along the direction, its rotation tilts it to second order)."""
    init, pose = _translation_modes(method, translation)
    assert _angle_deg(init[0, :3, 3], pose[0, :3, 3]) < (0.3 if translation == "speed" else 1e-6)


# ---------------------------------------------------------------- gradients
def _tiny() -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    true = _pose([0.011, -0.017, 0.006], [0.13, -0.07, 0.21])  # generic, off the pixel lattice
    return _scene("slanted", true, H=10, W=14, seed=3), _rough_start(true)


@pytest.mark.parametrize("method", METHODS)
def test_gradcheck_depth_and_initial_pose(method: str) -> None:
    """Gradients through the unrolled LM iterations (levels=1, 3 iterations, float64)."""
    s, init = _tiny()
    kw = {"levels": 1, "iterations": 3, "min_pixels": 8, "method": method, "differentiable": True}

    def of_depth(depth: torch.Tensor) -> torch.Tensor:
        return align_pose(s["image_tgt"], s["image_src"], depth, s["K"], init, **kw)[0]  # type: ignore[arg-type]

    def of_start(rotvec: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        start = pose_from_axis_angle(rotvec, t)
        return align_pose(s["image_tgt"], s["image_src"], s["depth_tgt"], s["K"], start, **kw)[0]  # type: ignore[arg-type]

    depth = s["depth_tgt"].clone().requires_grad_(True)
    rotvec = torch.tensor([[0.004, 0.003, -0.002]], dtype=torch.float64, requires_grad=True)
    t = init[:, :3, 3].clone().requires_grad_(True)
    opts = {"eps": 1e-6, "atol": 1e-5, "rtol": 1e-3, "fast_mode": True}
    assert torch.autograd.gradcheck(of_depth, (depth,), **opts)  # type: ignore[arg-type]
    assert torch.autograd.gradcheck(of_start, (rotvec, t), **opts)  # type: ignore[arg-type]


def test_not_differentiable_by_default() -> None:
    s, init = _tiny()
    depth = s["depth_tgt"].clone().requires_grad_(True)
    image = s["image_src"].clone().requires_grad_(True)
    pose, info = align_pose(
        s["image_tgt"], image, depth, s["K"], init.requires_grad_(True), levels=1
    )
    assert not pose.requires_grad and not info.cost.requires_grad
    with torch.no_grad():  # differentiable=True under no_grad: no graph either
        pose, _ = align_pose(
            s["image_tgt"], image, depth, s["K"], init, levels=1, differentiable=True
        )
    assert not pose.requires_grad
    pose, _ = align_pose(s["image_tgt"], image, depth, s["K"], init, levels=1, differentiable=True)
    assert pose.requires_grad


# ---------------------------------------------------------------- the fast path
@pytest.mark.parametrize("translation", ["full", "speed", "none"])
@pytest.mark.parametrize("hypotheses", [None, (0.5, 1.0, 2.0)])
def test_fast_path_matches_the_plain_path(
    synthetic_pairs: dict[str, torch.Tensor], translation: str, hypotheses: Any
) -> None:
    """The default (inverse compositional, no graph) runs the fast level code
    (``_FastLevel``: one matmul projection, chunked, the Hessian on a pixel subset at the two
    finer levels of 64x224); with ``differentiable=True`` the same solve runs the plain
    ``_linearise`` path, which forms the same subset Hessian. Both must give the same poses and
    costs (float32; reductions in a different order)."""
    from dyna_geom import alignment as al

    p = synthetic_pairs
    B = 6
    args = (p["image_tgt"][:B], p["image_src"][:B], p["depth_tgt"][:B], p["K"][:B])
    for level in (0, 1):  # the subset is in use (the test is not only the full Hessian's)
        assert al._pyramid_level(*args, p["static"][:B], level, True, True).subset is not None
    init = _rough_start(p["pose"][:B])
    kw: dict[str, Any] = dict(
        valid=args[2] > 0, weights=p["static"][:B], levels=3, iterations=(10, 10, 5),
        huber_delta=0.01, translation=translation, translation_hypotheses=hypotheses,
    )  # fmt: skip
    fast, info_fast = align_pose(*args, init, **kw)
    plain, info_plain = align_pose(*args, init, differentiable=True, **kw)
    torch.testing.assert_close(fast, plain, atol=2e-4, rtol=0)
    torch.testing.assert_close(info_fast.cost, info_plain.cost, rtol=1e-3, atol=1e-9)
    torch.testing.assert_close(info_fast.initial_cost, info_plain.initial_cost, rtol=1e-5, atol=0)
    # the stopping rule (relative cost change <= cost_tol) may fire one iteration apart
    assert (info_fast.iterations - info_plain.iterations).abs().max() <= 1
    for a, b in zip(info_fast.history, info_plain.history):
        n = min(a.shape[0], b.shape[0])
        torch.testing.assert_close(a[:n], b[:n], rtol=2e-3, atol=1e-9)


def test_fast_linearisation_matches_the_plain_one() -> None:
    """One linearisation of each level code at a generic pose: the same cost, count, ``J^T W J``
    and ``J^T W r`` (float64, so the tolerance is round-off), including samples that leave the
    source image, robust (Huber) outliers and per-pixel weights; the cost-only call gives the
    same cost."""
    from dyna_geom import alignment as al

    true = _pose([0.02, -0.03, 0.01], [0.4, -0.2, 0.3])
    s = _scene("step", true, H=24, W=40, seed=3)
    weights = torch.rand(
        1, 1, 24, 40, generator=torch.Generator().manual_seed(1), dtype=torch.float64
    )
    weights = weights.repeat(3, 1, 1, 1)
    weights[1, :, :5] = 0.0
    args = [x.repeat(3, 1, 1, 1) for x in (s["image_tgt"], s["image_src"], s["depth_tgt"])]
    K = s["K"].repeat(3, 1, 1)
    pose = _rough_start(true).repeat(3, 1, 1)
    pose[2, 0, 3] += 1.5  # far off: many samples outside the source image
    for level in (0, 1):
        plain = al._pyramid_level(*args, K, weights, level, True, False)
        fast = al._pyramid_level(*args, K, weights, level, True, True)
        a = plain.linearise(pose, 0.01, True)
        b = fast.linearise(pose, 0.01, True)
        for name in ("cost", "count", "hessian", "gradient", "trace"):
            torch.testing.assert_close(getattr(b, name), getattr(a, name), rtol=1e-9, atol=1e-14)
        c = fast.linearise(pose, 0.01, False)
        assert c.hessian is None
        torch.testing.assert_close(c.cost, a.cost, rtol=1e-9, atol=0)


# ---------------------------------------------------------------- the Hessian's pixel subset
def _block_argmax_reference(energy: torch.Tensor, s: int) -> list[int]:
    """The subset rule written out with loops: in every ``s x s`` block (row-major order), the
    flat index of the pixel of largest energy, the first in row-major order on ties."""
    h, w = energy.shape
    out = []
    for by in range(0, h, s):
        for bx in range(0, w, s):
            best, where = -math.inf, -1
            for y in range(by, by + s):
                for x in range(bx, bx + s):
                    if float(energy[y, x]) > best:
                        best, where = float(energy[y, x]), y * w + x
            out.append(where)
    return out


def test_hessian_subset_picks_the_strongest_pixel_of_every_block(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The block size is the largest power of two that divides both sizes and keeps at least
    ``_SUBSET_PIXELS`` pixels; the pick is the largest ``weight * sum_c |J_c|^2`` of the block
    (ties: the first, so a flat block gives its top-left pixel); small levels get none."""
    from dyna_geom import alignment as al

    g = torch.Generator().manual_seed(0)
    B, C, h, w = 2, 3, 8, 12
    jsq = torch.rand(B, C, h * w, generator=g, dtype=torch.float64)
    wts = (torch.rand(B, 1, h, w, generator=g) > 0.3).double()
    wts[1, :, :4, :4] = 0.0  # a block of nothing: its first pixel
    monkeypatch.setattr(al, "_SUBSET_PIXELS", 6)  # 8x12: s = 2 (24 px) and 4 (6 px); 8 (no)
    index = al._hessian_subset(jsq, wts)  # sample indices: the pixels, once per channel
    assert index is not None and index.shape == (B, 1, C * 6)
    for b in range(B):
        energy = (jsq[b].sum(0) * wts[b, 0].flatten()).view(h, w)
        pixels = _block_argmax_reference(energy, 4)
        assert index[b, 0].tolist() == [c * h * w + p for c in range(C) for p in pixels]
    assert index[1, 0, 0] == 0
    monkeypatch.setattr(al, "_SUBSET_PIXELS", 25)  # s = 2 keeps only 24 pixels: every pixel
    assert al._hessian_subset(jsq, wts) is None
    monkeypatch.setattr(al, "_SUBSET_PIXELS", 24)
    index = al._hessian_subset(jsq, wts)
    assert index is not None and index.shape == (B, 1, C * 24)
    energy = (jsq[0].sum(0) * wts[0, 0].flatten()).view(h, w)
    assert index[0, 0, :24].tolist() == _block_argmax_reference(energy, 2)


@pytest.mark.parametrize("subset_pixels", [10**9, 61])
def test_subset_linearisation_matches_the_plain_one(
    monkeypatch: pytest.MonkeyPatch, subset_pixels: int
) -> None:
    """With and without a subset (24x40 with 61: blocks of 2, 240 pixels), the fast and the plain
    level code give the same cost, gradient, Hessian and trace to round-off (float64); with a
    subset, the Hessian's trace is that of the full ``J^T W J`` (exact), its gradient is the
    full one, and the Hessian is not the full one (the subset is in use)."""
    from dyna_geom import alignment as al

    true = _pose([0.02, -0.03, 0.01], [0.4, -0.2, 0.3])
    s = _scene("step", true, H=24, W=40, seed=3, C=3)
    weights = torch.rand(1, 1, 24, 40, generator=torch.Generator().manual_seed(1), dtype=torch.float64)  # fmt: skip
    args = (s["image_tgt"], s["image_src"], s["depth_tgt"], s["K"], weights)
    pose = _rough_start(true)
    full = {}
    for pixels in (10**9, subset_pixels):
        monkeypatch.setattr(al, "_SUBSET_PIXELS", pixels)
        plain = al._pyramid_level(*args, 0, True, False).linearise(pose, 0.01, True)
        fast_level = al._pyramid_level(*args, 0, True, True)
        fast = fast_level.linearise(pose, 0.01, True)
        for name in ("cost", "count", "hessian", "gradient", "trace"):
            torch.testing.assert_close(getattr(fast, name), getattr(plain, name), rtol=1e-9, atol=1e-14)  # fmt: skip
        full = full or {"level": fast_level, "lin": fast}
    if subset_pixels < 10**9:
        assert fast_level.subset is not None and fast_level.subset.shape == (1, 1, 3 * 240)
        torch.testing.assert_close(fast.trace, full["lin"].trace, rtol=1e-12, atol=0)
        torch.testing.assert_close(fast.gradient, full["lin"].gradient, rtol=1e-12, atol=0)
        assert fast.hessian is not None and full["lin"].hessian is not None
        assert not torch.allclose(fast.hessian, full["lin"].hessian, rtol=1e-3)


def test_gradcheck_with_the_subset(monkeypatch: pytest.MonkeyPatch) -> None:
    """The differentiable path forms the subset's Hessian too (10x14, blocks of 2)."""
    from dyna_geom import alignment as al

    monkeypatch.setattr(al, "_SUBSET_PIXELS", 8)
    s, init = _tiny()
    kw: dict[str, Any] = {"levels": 1, "iterations": 3, "min_pixels": 8, "differentiable": True}
    level = al._pyramid_level(s["image_tgt"], s["image_src"], s["depth_tgt"], s["K"], torch.ones_like(s["depth_tgt"]), 0, True, False)  # fmt: skip
    assert level.subset is not None

    def of_depth(depth: torch.Tensor) -> torch.Tensor:
        return align_pose(s["image_tgt"], s["image_src"], depth, s["K"], init, **kw)[0]

    depth = s["depth_tgt"].clone().requires_grad_(True)
    opts = {"eps": 1e-6, "atol": 1e-5, "rtol": 1e-3, "fast_mode": True}
    assert torch.autograd.gradcheck(of_depth, (depth,), **opts)  # type: ignore[arg-type]


@pytest.mark.parametrize("H, W", [(64, 96), (24, 20), (10, 14)])
def test_pyramid_is_the_area_average(H: int, W: int) -> None:
    """The pyramid built level from level (2x2 averages) equals the area average of the finest
    level by ``2^k`` (``avg_pool2d``), and ``F.interpolate(mode="area")`` where ``2^k`` does not
    divide the sizes; a coarse pixel keeps its weight only where all its fine pixels have one."""
    from dyna_geom import alignment as al
    from dyna_geom.geometry import scale_intrinsics

    g = torch.Generator().manual_seed(0)
    tgt, src = torch.rand(2, 3, H, W, generator=g), torch.rand(2, 3, H, W, generator=g)
    depth = 1 + torch.rand(2, 1, H, W, generator=g)
    wts = torch.rand(2, 1, H, W, generator=g) * (torch.rand(2, 1, H, W, generator=g) > 0.1)
    K = torch.tensor([[[50.0, 0.0, W / 2], [0.0, 50.0, H / 2], [0.0, 0.0, 1.0]]]).repeat(2, 1, 1)
    levels = al._pyramid(tgt, src, depth, K, wts, 3)
    for k, (t_k, s_k, w_k, d_k, K_k) in enumerate(levels):
        h, w = max(H >> k, 1), max(W >> k, 1)
        if H % (1 << k) == 0 and W % (1 << k) == 0:
            ref = [F.avg_pool2d(x, 1 << k) for x in (tgt, src, wts, (wts > 0).float(), depth)]
        else:
            ref = [F.interpolate(x, size=(h, w), mode="area") for x in (tgt, src, wts, (wts > 0).float(), depth)]  # fmt: skip
        for got, want in zip((t_k, s_k, d_k), (ref[0], ref[1], ref[4])):
            torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(w_k, torch.where(ref[3] > 0.999, ref[2], 0.0), rtol=1e-6, atol=1e-6)  # fmt: skip
        torch.testing.assert_close(K_k, scale_intrinsics(K, w / W, h / H))
