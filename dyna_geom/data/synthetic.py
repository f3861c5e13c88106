"""A procedural, ray-cast driving world with exact ground truth: the built-in dynamic benchmark.

Every item is a short clip of a street: a textured road plane (asphalt with lane markings,
sidewalks, verges), building facades on both sides (``x`` in ``-(6.25..8)`` m and
``+(2.55..7)`` m, in blocks with gaps and varying heights), a far backdrop that closes the street
(so depth stays below 80 m), sky (no depth), static boxes (parked cars, poles) and 1-4
**moving** boxes with their own 3D motion: *oncoming* cars in the left lane, *crossing* cars and
cyclists, and *co-moving* cars that drive with exactly the camera's velocity (the case that makes
static-world methods predict infinite depth). The camera moves 0.3-1.5 m per frame with small yaw
and pitch rates. Rendering is per-pixel ray casting against these analytic primitives (nearest
hit wins), vectorised in NumPy on one thread; textures (scikit-image's bundled images, see
:mod:`dyna_geom.data.textures`) are mapped through world (or object) coordinates and mip-mapped,
so a surface point keeps its intensity across frames (brightness constancy), with one Lambertian
sun, ambient level, exposure and colour cast per scene (the same in every frame of an item).

Ground truth of an item (the item format of ``docs/conventions.md``, "Datasets";
``S = len(frame_ids)``, target first):

- ``"image"`` ``(S, 3, H, W)`` float32 in [0, 1] (quantised to 8 bit, like a real camera),
- ``"K"`` ``(3, 3)``: ``fx = 0.58 W``, ``fy = 1.92 H``, ``cx = (W - 1) / 2``, ``cy = (H - 1) / 2``
  (KITTI-like normalised intrinsics, centred under the integer-pixel-centre rule),
- ``"depth"`` ``(1, H, W)`` z-depth in metres of the target frame, 0 on sky,
- ``"dynamic_mask"`` ``(1, H, W)`` float32, 1 on objects that move in the world,
- ``"instance"`` ``(1, H, W)`` int64, 0 = background, ``i + 1`` = box ``i`` (static boxes too),
- ``"motion"`` ``(S - 1, 3, H, W)``: the paper's ``T_res`` for each source, in the source camera
  frame: ``X_s = R X_t + t + T_res(p)`` exactly, where ``X_t`` is pixel ``p``'s target-frame point;
  objects translate, so ``T_res = s_R_world (c_i(s) - c_i(0))`` per instance, 0 on static pixels,
- ``"pose"`` ``(S - 1, 4, 4)`` float32 true ``src_T_tgt``,
- ``"camera_height"`` (float32 scalar) the camera's height above the road in metres (1.5-1.8,
  what a rig's calibration gives),
- ``"frame_valid"`` ``(S,)`` bool, all True (as the real-data loaders), ``"index"`` (int64
  scalar) the item index; and with ``return_source_depth=True``
  ``"depth_src"`` ``(S - 1, 1, H, W)`` (for occlusion reasoning, see :func:`source_visibility`).

Splits are fixed by disjoint scene-id ranges: train ``[0, 10**6)``, val ``[10**6, 2 10**6)``, test
``[2 10**6, 3 10**6)``; an item is a pure function of ``(seed, scene id)``. The test split (200
items by default) is the benchmark and is never used for training.

The scenes' statistics (dynamic pixels, object kinds, depth range) and rendering speed are on
``docs/training.md``, "The built-in synthetic scenes".
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

from dyna_geom.data.textures import TextureBank, texture_bank
from dyna_geom.epipolar import beyond_road, metric_two_view_pose

__all__ = [
    "SyntheticScenes",
    "Scene",
    "sample_scene",
    "render_frame",
    "synthetic_intrinsics",
    "source_visibility",
    "SPLIT_OFFSETS",
    "KIND_NAMES",
]

#: First scene id of each split (the splits are disjoint id ranges).
SPLIT_OFFSETS: dict[str, int] = {"train": 0, "val": 1_000_000, "test": 2_000_000}
_DEFAULT_LENGTH: dict[str, int] = {"train": 2000, "val": 100, "test": 200}

#: Box kinds (``Scene.kind`` codes).
KIND_NAMES: tuple[str, ...] = ("parked", "pole", "oncoming", "crossing", "comoving")
PARKED, POLE, ONCOMING, CROSSING, COMOVING = range(5)

# surface codes of the ray caster; boxes are _BOX + i
_SKY, _GROUND, _FACADE_L, _FACADE_R, _BACKDROP, _BOX = range(6)
_LANE = 3.5


def synthetic_intrinsics(height: int, width: int) -> np.ndarray:
    """The synthetic camera's ``(3, 3)`` pixel intrinsics at ``height x width``.

    ``fx = 0.58 W``, ``fy = 1.92 H``, principal point at the image centre ``((W-1)/2, (H-1)/2)``
    (integer pixel centres, ``docs/conventions.md``).

    Example:
        >>> synthetic_intrinsics(96, 320)[:2]
        array([[185.6 ,   0.  , 159.5 ],
               [  0.  , 184.32,  47.5 ]])
    """
    return np.array(
        [
            [0.58 * width, 0.0, (width - 1) / 2.0],
            [0.0, 1.92 * height, (height - 1) / 2.0],
            [0, 0, 1],
        ],
        dtype=np.float64,
    )


@dataclass
class Scene:
    """All parameters of one synthetic clip (world frame: x right, y down, z forward; ground y=0).

    Camera ``k`` (integer frame offset from the target) sits at ``cam_pos0 + k cam_vel`` with
    ``world_R_cam = R_y(yaw0 + k yaw_rate) R_x(pitch0 + k pitch_rate)``; box ``i`` spans
    ``[box_min[i], box_max[i]] + k box_vel[i]``.
    """

    cam_pos0: np.ndarray
    cam_vel: np.ndarray
    yaw0: float
    yaw_rate: float
    pitch0: float
    pitch_rate: float
    road_left: float
    road_right: float
    facade_x: np.ndarray  # (2,) left, right
    facade_edges: list[np.ndarray]  # per side (n+1,) z edges
    facade_height: list[np.ndarray]  # per side (n,), 0 = gap
    facade_tex: list[np.ndarray]
    facade_tint: list[np.ndarray]  # (n, 3)
    backdrop_z: float
    backdrop_height: float
    backdrop_tex: int
    backdrop_tint: np.ndarray
    box_min: np.ndarray  # (n, 3)
    box_max: np.ndarray
    box_vel: np.ndarray
    kind: np.ndarray  # (n,) int codes, see KIND_NAMES
    box_tex: np.ndarray
    box_tint: np.ndarray
    ground_tint: np.ndarray  # (3, 3) road, sidewalk, verge
    sun: np.ndarray
    ambient: float
    exposure: float
    sky_horizon: np.ndarray
    sky_zenith: np.ndarray

    @property
    def dynamic(self) -> np.ndarray:
        """``(n,)`` bool: the box moves in the world."""
        return np.abs(self.box_vel).sum(axis=1) > 0

    def cam_rotation(self, k: int) -> np.ndarray:
        """``world_R_cam`` of frame ``k``."""
        yaw = self.yaw0 + k * self.yaw_rate
        pitch = self.pitch0 + k * self.pitch_rate
        cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
        ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
        rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
        return ry @ rx

    def world_T_cam(self, k: int) -> np.ndarray:
        """``(4, 4)`` float64 camera-to-world transform of frame ``k``."""
        T = np.eye(4)
        T[:3, :3] = self.cam_rotation(k)
        T[:3, 3] = self.cam_pos0 + k * self.cam_vel
        return T

    def src_T_tgt(self, s: int, t: int = 0) -> np.ndarray:
        """``(4, 4)`` float64 pose mapping frame-``t`` camera points into frame ``s``."""
        return np.linalg.inv(self.world_T_cam(s)) @ self.world_T_cam(t)

    def box_motion(self, s: int, t: int = 0) -> np.ndarray:
        """``(n, 3)`` each box's displacement from frame ``t`` to ``s``, in camera ``s``'s axes."""
        disp = (s - t) * self.box_vel
        return disp @ self.cam_rotation(s)  # = (s_R_world @ disp.T).T


def _palette(
    rng: np.random.Generator, base: tuple[float, float, float], jitter: float
) -> np.ndarray:
    return np.clip(np.asarray(base) + rng.uniform(-jitter, jitter, 3), 0.05, 1.0)


_CAR_COLOURS = (
    (0.75, 0.12, 0.10), (0.12, 0.22, 0.55), (0.85, 0.85, 0.82), (0.15, 0.15, 0.17),
    (0.55, 0.57, 0.60), (0.85, 0.65, 0.15), (0.20, 0.45, 0.25), (0.45, 0.10, 0.40),
)  # fmt: skip
_FACADE_COLOURS = (
    (0.72, 0.60, 0.45), (0.62, 0.30, 0.22), (0.60, 0.60, 0.62), (0.80, 0.72, 0.50),
    (0.45, 0.42, 0.40), (0.70, 0.68, 0.60),
)  # fmt: skip


def sample_scene(rng: np.random.Generator, bank: TextureBank | None = None) -> Scene:
    """Draw one scene from ``rng`` (the whole clip; independent of the frames rendered).

    Args:
        rng: a NumPy generator; the scene is a pure function of its state.
        bank: texture bank (for texture ids); the shared one by default.

    Returns:
        A :class:`Scene`.
    """
    bank = bank or texture_bank()
    tex = {n: bank.index(n) for n in bank.names}
    u = rng.uniform
    cam_h = u(1.5, 1.8)
    cam_x = u(-0.3, 0.3)
    speed = u(0.3, 1.5)
    heading = u(-0.02, 0.02)
    cam_pos0 = np.array([cam_x, -cam_h, 0.0])
    cam_vel = speed * np.array([math.sin(heading), 0.0, math.cos(heading)])
    parking = bool(rng.random() < 0.75)
    road_left = -1.75 - _LANE
    road_right = 1.75 + (2.3 if parking else 0.3)
    facade_x = np.array([max(road_left - u(1.0, 3.0), -8.0), road_right + u(0.5, 3.0)])
    backdrop_z = u(50.0, 68.0)
    facade_tex_choices = np.array([tex["brick"], tex["moon"], tex["brick"], tex["gravel"]])
    edges, heights, ftex, ftint = _sample_facades(rng, backdrop_z, facade_tex_choices)

    boxes = _BoxSampler(rng, tex)
    if parking:
        boxes.parked_cars(backdrop_z)
    boxes.poles((road_left - 0.4, road_right + 0.4), backdrop_z)
    boxes.moving(cam_x, cam_vel)
    lo, hi, vel, kinds, btex, btint = (np.array(v) for v in zip(*boxes.boxes, strict=True))

    sun_el = u(0.3, 1.2)
    sun_az = u(-math.pi, math.pi)
    sun = np.array(
        [
            math.cos(sun_el) * math.sin(sun_az),
            -math.sin(sun_el),
            math.cos(sun_el) * math.cos(sun_az),
        ]
    )
    cast = 1.0 + rng.uniform(-0.05, 0.05, 3)
    return Scene(
        cam_pos0=cam_pos0,
        cam_vel=cam_vel,
        yaw0=u(-0.04, 0.04),
        yaw_rate=u(-0.012, 0.012),
        pitch0=u(-0.02, 0.02),
        pitch_rate=u(-0.004, 0.004),
        road_left=road_left,
        road_right=road_right,
        facade_x=facade_x,
        facade_edges=edges,
        facade_height=heights,
        facade_tex=ftex,
        facade_tint=[t * cast for t in ftint],
        backdrop_z=backdrop_z,
        backdrop_height=u(6.0, 20.0),
        backdrop_tex=int(rng.choice(facade_tex_choices)),
        backdrop_tint=_palette(rng, _FACADE_COLOURS[int(rng.integers(0, 6))], 0.08) * cast,
        box_min=lo.astype(np.float64),
        box_max=hi.astype(np.float64),
        box_vel=vel.astype(np.float64),
        kind=kinds.astype(np.int64),
        box_tex=btex.astype(np.int64),
        box_tint=btint * cast,
        ground_tint=np.stack([_palette(rng, c, s) for c, s in _GROUND_COLOURS]) * cast,
        sun=sun,
        ambient=u(0.45, 0.65),
        exposure=u(0.85, 1.15),
        sky_horizon=_palette(rng, (0.80, 0.85, 0.90), 0.05),
        sky_zenith=_palette(rng, (0.35, 0.55, 0.85), 0.08),
    )


# the ground's three materials (road, pavement, verge): base colour and spread
_GROUND_COLOURS = (
    ((0.33, 0.33, 0.35), 0.04),
    ((0.62, 0.58, 0.52), 0.06),
    ((0.30, 0.48, 0.20), 0.06),
)


def _sample_facades(
    rng: np.random.Generator, backdrop_z: float, tex_choices: np.ndarray
) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """The two facade rows (left, right): segment edges along z, heights (0: a gap), texture
    ids and tints."""
    edges, heights, ftex, ftint = [], [], [], []
    for _side in range(2):
        zs = [-40.0]
        while zs[-1] < backdrop_z + 5:
            zs.append(zs[-1] + rng.uniform(6.0, 20.0))
        n = len(zs) - 1
        h = rng.uniform(3.5, 12.0, n) * (rng.random(n) > 0.15)
        edges.append(np.asarray(zs))
        heights.append(h)
        ftex.append(tex_choices[rng.integers(0, 4, n)])
        ftint.append(
            np.stack([_palette(rng, _FACADE_COLOURS[j], 0.08) for j in rng.integers(0, 6, n)])
        )
    return edges, heights, ftex, ftint


class _BoxSampler:
    """The scene's boxes (parked cars, poles, moving objects), drawn from ``rng`` in order."""

    def __init__(self, rng: np.random.Generator, tex: dict[str, int]) -> None:
        self.rng, self.tex = rng, tex
        self.boxes: list[tuple[np.ndarray, np.ndarray, np.ndarray, int, int, np.ndarray]] = []

    def car_colour(self) -> np.ndarray:
        return _palette(self.rng, _CAR_COLOURS[int(self.rng.integers(0, len(_CAR_COLOURS)))], 0.06)

    def car_tex(self) -> int:
        return int(self.rng.choice([self.tex["camera"], self.tex["moon"], self.tex["gravel"]]))

    def car_size(self) -> np.ndarray:
        u = self.rng.uniform
        if self.rng.random() < 0.2:  # van
            return np.array([u(1.9, 2.1), u(1.9, 2.5), u(4.8, 5.8)])
        return np.array([u(1.6, 1.9), u(1.3, 1.6), u(3.8, 4.6)])

    def add(
        self,
        centre_xz: tuple[float, float],
        size: np.ndarray,
        vel: np.ndarray,
        kind: int,
        tex: int,
        tint: np.ndarray,
        lift: float = 0.15,
    ) -> None:
        w, hgt, ln = size
        lo = np.array([centre_xz[0] - w / 2, -lift - hgt, centre_xz[1] - ln / 2])
        hi = np.array([centre_xz[0] + w / 2, -lift, centre_xz[1] + ln / 2])
        self.boxes.append((lo, hi, vel, kind, tex, tint))

    def parked_cars(self, backdrop_z: float) -> None:
        """A row of parked cars along the right kerb (70 % of the slots taken)."""
        u = self.rng.uniform
        z = -15.0 + u(0, 5)
        while z < backdrop_z - 5:
            size = self.car_size()
            if self.rng.random() < 0.7:
                centre = (1.75 + 0.25 + size[0] / 2, z)
                self.add(centre, size, np.zeros(3), PARKED, self.car_tex(), self.car_colour())
            z += size[2] + u(0.8, 5.0)

    def poles(self, xs: tuple[float, float], backdrop_z: float) -> None:
        """Poles along both sides of the road."""
        u = self.rng.uniform
        for side_x in xs:
            z = u(-10, 10)
            while z < backdrop_z - 5:
                size = np.array([0.15, u(3.0, 5.0), 0.15])
                tint = _palette(self.rng, (0.35, 0.35, 0.37), 0.05)
                self.add((side_x, z), size, np.zeros(3), POLE, self.tex["gravel"], tint, lift=0.0)
                z += u(10.0, 25.0)

    def moving(self, cam_x: float, cam_vel: np.ndarray) -> None:
        """One to four moving objects: oncoming, crossing (cars, cyclists) or co-moving (the
        first of these in the camera's own lane)."""
        rng, u = self.rng, self.rng.uniform
        own_lane_free = True
        for _ in range(int(rng.integers(1, 5))):
            kind = int(rng.choice([ONCOMING, CROSSING, COMOVING], p=[0.35, 0.25, 0.40]))
            if kind == ONCOMING:
                size = self.car_size()
                vel = np.array([0.0, 0.0, -u(0.4, 1.5)])
                centre = (-_LANE + u(-0.3, 0.3), u(8.0, 45.0))
                self.add(centre, size, vel, kind, self.car_tex(), self.car_colour())
            elif kind == CROSSING:
                self._crossing()
            else:
                size = self.car_size()
                if own_lane_free:
                    x, z = cam_x + u(-0.3, 0.3), u(5.0, 18.0)
                    own_lane_free = False
                else:
                    x, z = -_LANE + u(-0.3, 0.3), u(4.0, 20.0)
                self.add((x, z), size, cam_vel.copy(), kind, self.car_tex(), self.car_colour())

    def _crossing(self) -> None:
        rng, u = self.rng, self.rng.uniform
        direction = 1.0 if rng.random() < 0.5 else -1.0
        if rng.random() < 0.3:  # cyclist
            size = np.array([1.8, u(1.6, 1.8), 0.6])
            vel = np.array([direction * u(0.3, 0.6), 0.0, 0.0])
            lift = 0.0
        else:  # a car driving across (long axis along x)
            s = self.car_size()
            size = np.array([s[2], s[1], s[0]])
            vel = np.array([direction * u(0.4, 1.0), 0.0, 0.0])
            lift = 0.15
        centre = (u(-5.0, 3.0), u(12.0, 35.0))
        self.add(centre, size, vel, CROSSING, self.car_tex(), self.car_colour(), lift)


# texel size (metres) of each surface family
_TEXEL_GROUND, _TEXEL_FACADE, _TEXEL_BOX = 0.02, 0.03, 0.008


@dataclass
class Frame:
    """One rendered view: ``image`` (3, H, W) float32, ``depth`` (H, W) float32 (0 = sky),
    ``instance`` (H, W) int64 (0 = background, i + 1 = box i)."""

    image: np.ndarray
    depth: np.ndarray
    instance: np.ndarray


def _camera_rays(K: np.ndarray, height: int, width: int) -> np.ndarray:
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    pix = np.stack([u.ravel(), v.ravel(), np.ones(height * width)])
    return np.linalg.inv(K) @ pix  # (3, N), z component 1


def render_frame(
    scene: Scene,
    k: int,
    K: np.ndarray,
    height: int,
    width: int,
    bank: TextureBank | None = None,
    rays: np.ndarray | None = None,
) -> Frame:
    """Ray-cast frame ``k`` of ``scene`` with pixel intrinsics ``K``.

    Args:
        scene: the scene.
        k: frame offset from the target (any integer).
        K: ``(3, 3)`` pixel intrinsics.
        height, width: image size.
        bank: texture bank (shared one by default).
        rays: optional cached ``K^-1 [u v 1]`` ``(3, H*W)`` (speed-up).

    Returns:
        A :class:`Frame`.

    Convention:
        Rays through pixel centres at integer coordinates (one sample per pixel, no
        anti-aliasing at object edges; textures are mip-mapped). The ray parameter is the
        z-depth because the camera rays have unit z.
    """
    bank = bank or texture_bank()
    if rays is None:
        rays = _camera_rays(K, height, width)
    R = scene.cam_rotation(k)
    o = scene.cam_pos0 + k * scene.cam_vel
    d = (R @ rays).astype(np.float32)  # (3, N) world directions, camera z = 1
    dx, dy, dz = d
    n = dx.size
    ox, oy, oz = (np.float32(c) for c in o)
    best = np.full(n, np.inf, np.float32)
    surf = np.zeros(n, np.int64)
    aux = np.zeros(n, np.int64)

    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        # ground y = 0
        tg = -oy / dy
        m = (dy > 1e-6) & (tg < best)
        best[m], surf[m] = tg[m], _GROUND
        _hit_facades(scene, (ox, oy, oz), d, best, surf, aux)
        # backdrop z = backdrop_z
        tb = (np.float32(scene.backdrop_z) - oz) / dz
        m = (dz > 1e-6) & (tb < best) & (oy + tb * dy >= -scene.backdrop_height)
        best[m], surf[m] = tb[m], _BACKDROP
        # boxes, each only inside its projected bounding rectangle
        pix = np.arange(n).reshape(height, width)
        _hit_boxes(scene, k, R, o, K, pix, (ox, oy, oz), d, best, surf, aux)

    image = _shade(scene, k, bank, d, (ox, oy, oz), best, surf, aux, K)
    sky = surf == _SKY
    depth = np.where(sky, 0.0, best).astype(np.float32)
    instance = np.where(surf >= _BOX, surf - _BOX + 1, 0)
    return Frame(
        image=image.reshape(3, height, width),
        depth=depth.reshape(height, width),
        instance=instance.reshape(height, width),
    )


def _hit_facades(
    scene: Scene,
    origin: tuple[np.float32, ...],
    d: np.ndarray,
    best: np.ndarray,
    surf: np.ndarray,
    aux: np.ndarray,
) -> None:
    """Intersect the rays ``d`` (3, N) with the two facade planes; where nearer than ``best``,
    update ``best``, ``surf`` and ``aux`` (the facade segment) in place."""
    ox, oy, oz = origin
    dx, dy, dz = d
    for side, code in ((0, _FACADE_L), (1, _FACADE_R)):
        tf = (np.float32(scene.facade_x[side]) - ox) / dx
        ok = (tf > 0) & (tf < best)
        if not ok.any():
            continue
        idx = np.nonzero(ok)[0]
        tfi = tf[idx]
        zh = oz + tfi * dz[idx]
        yh = oy + tfi * dy[idx]
        edges = scene.facade_edges[side]
        seg = np.clip(np.searchsorted(edges, zh) - 1, 0, len(edges) - 2)
        hit = (zh >= edges[0]) & (zh < scene.backdrop_z) & (yh >= -scene.facade_height[side][seg])
        idx = idx[hit]
        best[idx], surf[idx], aux[idx] = tfi[hit], code, seg[hit]


def _hit_boxes(
    scene: Scene,
    k: int,
    R: np.ndarray,
    o: np.ndarray,
    K: np.ndarray,
    pix: np.ndarray,
    origin: tuple[np.float32, ...],
    d: np.ndarray,
    best: np.ndarray,
    surf: np.ndarray,
    aux: np.ndarray,
) -> None:
    """Intersect the rays with the boxes at frame ``k`` (slab test), each only inside its
    projected bounding rectangle; where nearer than ``best``, update ``best``, ``surf`` (box
    code) and ``aux`` (the axis of the face hit) in place."""
    height, width = pix.shape
    bmin = scene.box_min + k * scene.box_vel
    bmax = scene.box_max + k * scene.box_vel
    Rt = R.T
    for i in range(len(bmin)):
        roi = _box_roi(bmin[i], bmax[i], Rt, o, K, height, width)
        if roi is None:
            continue
        v0, v1, u0, u1 = roi
        idx = pix[v0:v1, u0:u1].ravel()
        tnear = np.full(idx.size, -np.inf, np.float32)
        tfar = np.full(idx.size, np.inf, np.float32)
        axis = np.zeros(idx.size, np.int64)
        for a, (oa, da) in enumerate(zip(origin, d)):
            inv = np.float32(1.0) / da[idx]
            t1 = (np.float32(bmin[i, a]) - oa) * inv
            t2 = (np.float32(bmax[i, a]) - oa) * inv
            lo = np.minimum(t1, t2)
            hi = np.maximum(t1, t2)
            upd = lo > tnear
            axis[upd] = a
            tnear = np.where(upd, lo, tnear)
            tfar = np.minimum(tfar, hi)
        hit = (tnear <= tfar) & (tnear > 0) & (tnear < best[idx])
        idx, tnear, axis = idx[hit], tnear[hit], axis[hit]
        best[idx], surf[idx], aux[idx] = tnear, _BOX + i, axis


def _box_roi(
    bmin: np.ndarray, bmax: np.ndarray, Rt: np.ndarray, o: np.ndarray, K: np.ndarray, h: int, w: int
) -> tuple[int, int, int, int] | None:
    corners = np.array(
        [
            [x, y, z]
            for x in (bmin[0], bmax[0])
            for y in (bmin[1], bmax[1])
            for z in (bmin[2], bmax[2])
        ]
    )
    cam = (corners - o) @ Rt.T
    z = cam[:, 2]
    if (z <= 0.05).all():
        return None
    if (z <= 0.05).any():
        return 0, h, 0, w
    u = K[0, 0] * cam[:, 0] / z + K[0, 2]
    v = K[1, 1] * cam[:, 1] / z + K[1, 2]
    u0, u1 = max(int(math.floor(u.min())) - 1, 0), min(int(math.ceil(u.max())) + 2, w)
    v0, v1 = max(int(math.floor(v.min())) - 1, 0), min(int(math.ceil(v.max())) + 2, h)
    if u0 >= u1 or v0 >= v1:
        return None
    return v0, v1, u0, u1


def _materials(scene: Scene, k: int, bank: TextureBank) -> dict[str, np.ndarray]:
    """Per-material tables: ground (road, sidewalk, verge), facade segments, backdrop, boxes."""
    n_l, n_r, n_b = len(scene.facade_height[0]), len(scene.facade_height[1]), len(scene.box_min)
    ground_tex = [bank.index("gravel"), bank.index("moon"), bank.index("grass")]
    tex = np.concatenate(
        [ground_tex, scene.facade_tex[0], scene.facade_tex[1], [scene.backdrop_tex], scene.box_tex]
    ).astype(np.int64)
    tint = np.concatenate(
        [
            scene.ground_tint,
            scene.facade_tint[0],
            scene.facade_tint[1],
            scene.backdrop_tint[None],
            scene.box_tint,
        ]
    ).astype(np.float32)
    texel = np.concatenate(
        [np.full(3, _TEXEL_GROUND), np.full(n_l + n_r + 1, _TEXEL_FACADE), np.full(n_b, _TEXEL_BOX)]
    ).astype(np.float32)
    offset = np.zeros((len(tex), 3), np.float32)
    offset[len(tex) - n_b :] = scene.box_min + k * scene.box_vel
    # per surface code: first material id and the plane's normal axis (-1: per pixel, boxes)
    base = np.concatenate([[0, 0, 3, 3 + n_l, 3 + n_l + n_r], 4 + n_l + n_r + np.arange(n_b)])
    axis = np.concatenate([[0, 1, 0, 0, 2], -np.ones(n_b, np.int64)])
    return {"tex": tex, "tint": tint, "texel": texel, "offset": offset, "base": base, "axis": axis}


def _coverage(signed_dist: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Box-filtered coverage of a half-plane at signed distance ``signed_dist``."""
    return np.clip(signed_dist / footprint + 0.5, 0.0, 1.0)


def _shade(
    scene: Scene,
    k: int,
    bank: TextureBank,
    d: np.ndarray,
    o: tuple[np.float32, np.float32, np.float32],
    best: np.ndarray,
    surf: np.ndarray,
    aux: np.ndarray,
    K: np.ndarray,
) -> np.ndarray:
    n = surf.size
    image = np.empty((3, n), np.float32)
    # sky: a vertical gradient over the world elevation of the ray
    sky = surf == _SKY
    dnorm = np.sqrt((d * d).sum(axis=0))
    if sky.any():
        elev = np.clip(-d[1, sky] / dnorm[sky] * 3.0, 0.0, 1.0)
        horizon = scene.sky_horizon.astype(np.float32)[:, None]
        zenith = scene.sky_zenith.astype(np.float32)[:, None]
        image[:, sky] = (horizon + (zenith - horizon) * elev) * np.float32(scene.exposure)
    idx = np.nonzero(~sky)[0]
    if idx.size == 0:
        return np.clip(image, 0.0, 1.0)
    mt = _materials(scene, k, bank)
    t = best[idx]
    di = d[:, idx]
    P = np.stack([o[0] + t * di[0], o[1] + t * di[1], o[2] + t * di[2]])
    code = surf[idx]
    a = aux[idx]
    is_box = code >= _BOX
    ground = code == _GROUND
    x = P[0]
    region = np.where((x < scene.road_left) | (x > scene.road_right), 1, 0)
    region = np.where((x < scene.facade_x[0]) | (x > scene.facade_x[1]), 2, region)
    facade = (code == _FACADE_L) | (code == _FACADE_R)
    mat = mt["base"][code] + np.where(facade, a, 0) + np.where(ground, region, 0)
    axis = np.where(is_box, a, mt["axis"][code])
    local = P
    if is_box.any():  # box textures live in object coordinates (they move with the box)
        local = P.copy()
        local[:, is_box] -= mt["offset"][mat[is_box]].T
    # face axis 0 -> (z, y), 1 -> (x, z), 2 -> (x, y)
    texel = mt["texel"][mat]
    first = np.where(axis == 0, local[2], local[0]) / texel
    second = np.where(axis == 1, local[2], local[1]) / texel
    d_axis = np.where(axis == 0, di[0], np.where(axis == 1, di[1], di[2]))
    sign = -np.sign(d_axis)  # the face looks back at the camera
    cos = np.abs(d_axis) / dnorm[idx]
    f_pix = np.float32(min(K[0, 0], K[1, 1]))
    footprint = t * dnorm[idx] / f_pix  # metres per pixel across the ray
    lod = np.log2(np.maximum(footprint / np.maximum(cos, 0.05) / texel, 1e-6)) + np.float32(1.0)
    value = bank.sample(mt["tex"][mat], first, second, lod.astype(np.float32))
    albedo = mt["tint"][mat].T * (2.0 * value)

    road = np.nonzero(ground & (region == 0))[0]
    if road.size:  # lane markings: dashed centre line, solid right edge line (anti-aliased)
        xr, zr = x[road], P[2, road]
        fp_x = footprint[road]
        fp_z = fp_x / np.maximum(cos[road], 0.05)
        centre = _coverage(0.07 - np.abs(xr + 1.75), fp_x)
        phase = np.mod(zr, 9.0)
        sd = np.where(
            phase < 3.0, np.minimum(phase, 3.0 - phase), -np.minimum(phase - 3.0, 9.0 - phase)
        )
        centre = centre * _coverage(sd, fp_z)
        edge = _coverage(0.07 - np.abs(xr - (scene.road_right - 0.15)), fp_x)
        paint = np.clip(centre + edge, 0.0, 1.0).astype(np.float32)
        albedo[:, road] = albedo[:, road] * (1 - paint) + np.float32(0.85) * paint

    sun = scene.sun.astype(np.float32)
    amb = np.float32(scene.ambient)
    shade = amb + (1 - amb) * np.maximum(sign * sun.take(axis), 0)
    image[:, idx] = albedo * (shade * np.float32(scene.exposure))
    return np.clip(image, 0.0, 1.0)


def source_visibility(
    depth_tgt: torch.Tensor,
    depth_src: torch.Tensor,
    src_T_tgt: torch.Tensor,
    K: torch.Tensor,
    motion: torch.Tensor | None = None,
    rel_tol: float = 0.01,
) -> torch.Tensor:
    """Target pixels whose scene point is seen, unoccluded, by the source camera.

    A target pixel ``p`` (with ``depth_tgt > 0``) is visible when its point, moved into the source
    frame (``X_s = R X_t + t + T_res(p)``), projects inside the source image and all four source
    pixels around the projection (the bilinear footprint of :func:`dyna_geom.warping.warp`) hold
    a depth within ``rel_tol`` of ``X_s``'s z: so neither occluded nor at a depth edge.

    Args:
        depth_tgt: ``(B, 1, H, W)`` true target depth (0 = no measurement).
        depth_src: ``(B, 1, H, W)`` true source depth.
        src_T_tgt: ``(B, 4, 4)`` true pose.
        K: ``(B, 3, 3)`` pixel intrinsics.
        motion: optional ``(B, 3, H, W)`` true residual motion (source frame).
        rel_tol: relative depth tolerance.

    Returns:
        ``(B, 1, H, W)`` bool.

    Example:
        >>> ds = SyntheticScenes("val", length=1, return_source_depth=True)
        >>> it = ds[0]
        >>> vis = source_visibility(it["depth"][None], it["depth_src"][:1], it["pose"][:1],
        ...                         it["K"][None], it["motion"][:1])
        >>> vis.shape, 0.3 < vis.float().mean().item() < 1.0
        (torch.Size([1, 1, 96, 320]), True)
    """
    from dyna_geom.geometry import backproject, project, transform_points

    points_src = transform_points(src_T_tgt, backproject(depth_tgt, K))
    if motion is not None:
        points_src = points_src + motion
    uv, valid = project(points_src, K)
    B, _, H, W = depth_src.shape
    z = points_src[:, 2:3]
    u0 = uv[:, 0:1].floor().clamp(0, W - 1).long()
    v0 = uv[:, 1:2].floor().clamp(0, H - 1).long()
    ok = valid & (depth_tgt > 0)
    flat = depth_src.reshape(B, 1, H * W)
    for du in (0, 1):
        for dv in (0, 1):
            uu = (u0 + du).clamp(max=W - 1)
            vv = (v0 + dv).clamp(max=H - 1)
            ds = torch.gather(flat, 2, (vv * W + uu).reshape(B, 1, H * W)).view(B, 1, H, W)
            ok = ok & (ds > 0) & ((ds - z).abs() <= rel_tol * z)
    return ok


class SyntheticScenes(Dataset):
    """The built-in synthetic dynamic-scene benchmark (see the module docstring for the world).

    Args:
        split: ``"train"``, ``"val"`` or ``"test"`` (disjoint scene-id ranges; test = benchmark).
        height, width: image size (any positive size; multiples of 32 for the networks).
        frame_ids: frame offsets, target first (e.g. ``(0, -1, 1)``).
        seed: global seed; item ``i`` is a pure function of ``(seed, split, i)``.
        length: number of items (default 2000 / 100 / 200 for train / val / test).
        augment: apply :class:`~dyna_geom.data.transforms.FrameConsistentAugment` (flip + colour
            jitter, identical across frames; poses, K and motion follow).
        cache: keep rendered items in memory (8-bit images): later epochs are free. With
            DataLoader workers each worker keeps its own cache; use ``persistent_workers=True``
            so that it survives the epoch.
        return_source_depth: also return ``"depth_src"`` ``(S-1, 1, H, W)``.
        pose_size: ``(height, width)`` of a render of its own from which each item's
            two-view pose is computed (:func:`~dyna_geom.epipolar.metric_two_view_pose`, the
            length from the item's ``"camera_height"``), cached with the item; adds
            ``"two_view_pose"`` ``(S-1, 4, 4)`` ``src_T_tgt`` in metres (identity where not
            usable), ``"two_view_usable"`` ``(S-1,)`` bool and ``"beyond_road"`` ``(1, H, W)``
            bool, the target pixels the usable pairs' flow places beyond the road
            (:func:`~dyna_geom.epipolar.beyond_road`: what moves with the camera).
            ``None``: no two-view pose.

    Returns (``__getitem__``):
        The item dict described in the module docstring.

    Convention:
        World and camera axes: x right, y down, z forward. Depth is z-depth, 0 on sky. The
        motion is in each source camera's frame (``T_res`` of ``docs/conventions.md``). Images
        are quantised to 8 bit, so cached and uncached items are identical.

    Example:
        >>> ds = SyntheticScenes("val", height=64, width=128, length=2)
        >>> it = ds[0]
        >>> it["image"].shape, it["motion"].shape, it["pose"].shape, it["K"][0, 2].item()
        (torch.Size([3, 3, 64, 128]), torch.Size([2, 3, 64, 128]), torch.Size([2, 4, 4]), 63.5)
    """

    def __init__(
        self,
        split: str = "train",
        height: int = 96,
        width: int = 320,
        frame_ids: tuple[int, ...] = (0, -1, 1),
        seed: int = 0,
        length: int | None = None,
        augment: bool = False,
        cache: bool = False,
        return_source_depth: bool = False,
        pose_size: tuple[int, int] | None = None,
    ) -> None:
        if split not in SPLIT_OFFSETS:
            raise ValueError(f"split must be one of {tuple(SPLIT_OFFSETS)}, got {split!r}")
        if height <= 0 or width <= 0:
            raise ValueError(f"height and width must be positive, got ({height}, {width})")
        frame_ids = tuple(int(f) for f in frame_ids)
        if len(frame_ids) == 0 or frame_ids[0] != 0 or len(set(frame_ids)) != len(frame_ids):
            raise ValueError(f"frame_ids must start with 0 and be distinct, got {frame_ids}")
        length = _DEFAULT_LENGTH[split] if length is None else int(length)
        if not 0 <= length <= 1_000_000:
            raise ValueError(f"length must be in [0, 1000000], got {length}")
        self.split = split
        self.height, self.width = int(height), int(width)
        self.frame_ids = frame_ids
        self.seed = int(seed)
        self.length = length
        self.augment = bool(augment)
        self.cache = bool(cache)
        self.return_source_depth = bool(return_source_depth)
        if pose_size is not None and (len(pose_size) != 2 or min(pose_size) <= 0):
            raise ValueError(f"pose_size must be a positive (height, width), got {pose_size}")
        self.pose_size = None if pose_size is None else (int(pose_size[0]), int(pose_size[1]))
        self.K = synthetic_intrinsics(self.height, self.width)
        self._rays = _camera_rays(self.K, self.height, self.width)
        self._cache: dict[int, dict[str, Any]] = {}
        self._augmenter: Any = None
        if self.augment:
            from dyna_geom.data.transforms import FrameConsistentAugment

            self._augmenter = FrameConsistentAugment()

    def __len__(self) -> int:
        return self.length

    def extra_repr(self) -> str:
        """Settings, for ``repr``."""
        return (
            f"split={self.split!r}, height={self.height}, width={self.width}, "
            f"frame_ids={self.frame_ids}, seed={self.seed}, length={self.length}, "
            f"augment={self.augment}, cache={self.cache}"
        )

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.extra_repr()})"

    def scene_id(self, index: int) -> int:
        """The global scene id of item ``index`` (disjoint across splits)."""
        return SPLIT_OFFSETS[self.split] + int(index)

    def scene(self, index: int) -> Scene:
        """The :class:`Scene` of item ``index``."""
        if not 0 <= index < self.length:
            raise IndexError(f"index {index} out of range for {self.length} items")
        rng = np.random.default_rng([self.seed, self.scene_id(index)])
        return sample_scene(rng)

    def render(self, index: int, k: int) -> Frame:
        """Render frame offset ``k`` of item ``index``."""
        return render_frame(self.scene(index), k, self.K, self.height, self.width, rays=self._rays)

    def _build(self, index: int) -> dict[str, Any]:
        scene = self.scene(index)
        frames = [
            render_frame(scene, k, self.K, self.height, self.width, rays=self._rays)
            for k in self.frame_ids
        ]
        image = np.stack([np.round(f.image * 255.0).astype(np.uint8) for f in frames])
        motion_vec = [
            np.concatenate([np.zeros((1, 3)), scene.box_motion(s)]) for s in self.frame_ids[1:]
        ]
        dyn = np.concatenate([[False], scene.dynamic])
        for mv in motion_vec:
            mv[~dyn] = 0.0
        return {
            "image": image,
            "depth": frames[0].depth,
            "instance": frames[0].instance.astype(np.int16),
            "dynamic": dyn,
            "motion_vec": np.array(motion_vec).reshape(-1, len(dyn), 3),
            "pose": np.array([scene.src_T_tgt(s) for s in self.frame_ids[1:]]).reshape(-1, 4, 4),
            "camera_height": float(-scene.cam_pos0[1]),
            **self._two_view(scene),
            "depth_src": (
                np.array([f.depth for f in frames[1:]]).reshape(-1, self.height, self.width)
                if self.return_source_depth
                else None
            ),
        }

    def _two_view(self, scene: Scene) -> dict[str, np.ndarray | None]:
        """The item's two-view poses from frames rendered at :attr:`pose_size`, and the
        target pixels their flow places beyond the road (:func:`~dyna_geom.epipolar.beyond_road`
        of the usable pairs, at the dataset's size)."""
        if self.pose_size is None or len(self.frame_ids) < 2:
            return {"two_view_pose": None, "two_view_usable": None, "beyond_road": None}
        h, w = self.pose_size
        K_np = synthetic_intrinsics(h, w)
        rays = _camera_rays(K_np, h, w)
        frames = [
            np.round(render_frame(scene, k, K_np, h, w, rays=rays).image * 255.0) / 255.0
            for k in self.frame_ids
        ]
        images = torch.from_numpy(np.stack(frames)).float()
        n, height = len(frames) - 1, float(-scene.cam_pos0[1])
        K = torch.from_numpy(K_np).float().expand(n, 3, 3)
        est = metric_two_view_pose(images[:1].expand(n, -1, -1, -1), images[1:], K, height)
        beyond = beyond_road(est.flow, est.src_T_tgt, K, height)
        return {
            "two_view_pose": est.src_T_tgt.numpy(),
            "two_view_usable": est.usable.numpy(),
            "beyond_road": self._at_network_size(beyond[est.usable].any(0, keepdim=True)),
        }

    def _at_network_size(self, mask: torch.Tensor) -> np.ndarray:
        """A ``(1, 1, h, w)`` bool mask at :attr:`pose_size` -> ``(1, H, W)`` bool at the
        dataset's size (a pixel is set where most of its area is)."""
        area = F.interpolate(mask.float(), size=(self.height, self.width), mode="area")
        return (area[0] > 0.5).numpy()

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not -self.length <= index < self.length:
            raise IndexError(f"index {index} out of range for {self.length} items")
        index = index % self.length
        raw = self._cache.get(index) if self.cache else None
        if raw is None:
            raw = self._build(index)
            if self.cache:
                self._cache[index] = raw
        instance = torch.from_numpy(raw["instance"].astype(np.int64))[None]
        dyn = torch.from_numpy(raw["dynamic"])[instance]
        motion_vec = torch.from_numpy(raw["motion_vec"]).float()  # (S-1, n+1, 3)
        motion = motion_vec[:, instance[0]].permute(0, 3, 1, 2).contiguous()
        item: dict[str, torch.Tensor] = {
            "image": torch.from_numpy(raw["image"]).float() / 255.0,
            "K": torch.from_numpy(self.K).float(),
            "depth": torch.from_numpy(raw["depth"])[None].clone(),
            "dynamic_mask": dyn.float(),
            "instance": instance,
            "motion": motion,
            "pose": torch.from_numpy(raw["pose"]).float(),
            "frame_valid": torch.ones(len(self.frame_ids), dtype=torch.bool),
            "index": torch.tensor(index, dtype=torch.int64),
            "camera_height": torch.tensor(raw["camera_height"], dtype=torch.float32),
        }
        if raw["two_view_pose"] is not None:
            item["two_view_pose"] = torch.from_numpy(raw["two_view_pose"]).float()
            item["two_view_usable"] = torch.from_numpy(raw["two_view_usable"])
            item["beyond_road"] = torch.from_numpy(raw["beyond_road"])
        if raw["depth_src"] is not None:
            item["depth_src"] = torch.from_numpy(raw["depth_src"])[:, None].clone()
        if self._augmenter is not None:
            item = self._augmenter(item)
        return item
