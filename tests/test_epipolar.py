"""Two-view pose (dyna_geom.epipolar): known answers, properties, degenerate pairs, real data.

Correspondences are made from known poses: a random textured target, a depth per pixel and a
pose give the exact flow (``reproject``), so the estimate is checked against the truth with the
flow noise-free; the synthetic and real pairs check it with DIS flow.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dyna_geom.epipolar import (
    REASONS,
    beyond_road,
    dis_flow,
    metric_two_view_pose,
    road_height,
    triangulate_flow,
    two_view_pose,
)
from dyna_geom.geometry import pose_from_axis_angle
from dyna_geom.metrics.pose import pose_errors
from dyna_geom.warping import reproject

H, W = 96, 160
K = torch.tensor([[[110.0, 0.0, 79.5], [0.0, 110.0, 47.5], [0.0, 0.0, 1.0]]], dtype=torch.float64)


def _texture(seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    coarse = torch.rand(1, 1, H // 4, W // 4, generator=g)
    return torch.nn.functional.interpolate(coarse, (H, W), mode="bilinear").expand(1, 3, H, W)


def _flow(depth: torch.Tensor, src_T_tgt: torch.Tensor) -> torch.Tensor:
    uv, _ = reproject(depth, src_T_tgt, K)
    v, u = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    return (uv - torch.stack([u, v]).to(uv)).float()


def _scene_depth(seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (
        (4.0 + 20.0 * torch.rand(1, 1, H // 8, W // 8, generator=g, dtype=torch.float64))
        .repeat_interleave(8, 2)
        .repeat_interleave(8, 3)
    )


def _angles(est: torch.Tensor, true: torch.Tensor) -> tuple[float, float]:
    """Rotation and direction errors in degrees (``dyna_geom.metrics.pose_errors``)."""
    errors = pose_errors(est[None].double(), true[None].double())
    return float(errors["rot_deg"][0]), float(errors["dir_deg"][0])


@settings(max_examples=15, deadline=None)
@given(
    rot=st.tuples(*[st.floats(-0.02, 0.02)] * 3),
    direction=st.tuples(st.floats(-0.4, 0.4), st.floats(-0.1, 0.1), st.sampled_from([-1.0, 1.0])),
    length=st.floats(0.3, 1.5),
    seed=st.integers(0, 1000),
)
def test_known_pose_recovered(rot, direction, length, seed):
    t = torch.tensor(direction, dtype=torch.float64)
    t = t / t.norm() * length
    src_T_tgt = pose_from_axis_angle(torch.tensor([rot], dtype=torch.float64), t[None])
    flow = _flow(_scene_depth(seed), src_T_tgt)
    est = two_view_pose(_texture(seed), _texture(seed), K.float(), flow=flow)
    assert bool(est.usable[0]), REASONS[int(est.reason[0])]
    rot_err, dir_err = _angles(est.src_T_tgt[0], src_T_tgt[0])
    assert rot_err < 0.05 and dir_err < 1.0  # the sign too: a flipped direction is 180 deg
    assert abs(float(est.src_T_tgt[0, :3, 3].norm()) - 1.0) < 1e-5


def test_point_order_does_not_matter():
    """Mirroring the image (and the flow, K and pose with it) reorders every sample: the
    estimate is the mirrored one."""
    src_T_tgt = pose_from_axis_angle(
        torch.tensor([[0.01, -0.015, 0.005]], dtype=torch.float64),
        torch.tensor([[0.2, 0.05, -1.0]], dtype=torch.float64),
    )
    depth, image = _scene_depth(3), _texture(3)
    flow = _flow(depth, src_T_tgt)
    a = two_view_pose(image, image, K.float(), flow=flow)
    flip = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0], dtype=torch.float64))
    src_T_tgt_m = flip @ src_T_tgt @ flip
    flow_m = _flow(depth.flip(-1), src_T_tgt_m)
    b = two_view_pose(image.flip(-1), image.flip(-1), K.float(), flow=flow_m)
    assert bool(a.usable[0]) and bool(b.usable[0])
    mirrored = flip.float() @ b.src_T_tgt[0] @ flip.float()
    assert torch.allclose(a.src_T_tgt[0], mirrored, atol=2e-3)


def test_degenerate_pairs_are_flagged():
    image = _texture(0)
    zero = torch.zeros(1, 2, H, W)
    assert REASONS[int(two_view_pose(image, image, K.float(), flow=zero).reason[0])] == "no_motion"
    flat = torch.full((1, 3, H, W), 0.5)
    assert REASONS[int(two_view_pose(flat, flat, K.float(), flow=zero + 3).reason[0])] == "flat"
    rotation = pose_from_axis_angle(
        torch.tensor([[0.0, 0.03, 0.0]], dtype=torch.float64),
        torch.zeros(1, 3, dtype=torch.float64),
    )
    est = two_view_pose(image, image, K.float(), flow=_flow(_scene_depth(0), rotation))
    assert REASONS[int(est.reason[0])] == "pure_rotation" and not bool(est.usable[0])
    assert _angles(est.src_T_tgt[0], rotation[0])[0] < 0.05  # the rotation is still right
    noise = torch.randn(1, 2, H, W, generator=torch.Generator().manual_seed(0)) * 8
    est = two_view_pose(image, image, K.float(), flow=noise)
    assert REASONS[int(est.reason[0])] == "few_inliers"
    assert torch.equal(est.src_T_tgt[0], torch.eye(4))  # never a confident pose


def test_batch_equals_items():
    poses = pose_from_axis_angle(
        torch.tensor([[0.01, 0.0, 0.0], [0.0, -0.01, 0.0]], dtype=torch.float64),
        torch.tensor([[0.0, 0.0, -1.0], [0.3, 0.0, -1.0]], dtype=torch.float64),
    )
    flows = torch.cat([_flow(_scene_depth(i), poses[i : i + 1]) for i in range(2)])
    images = torch.cat([_texture(0), _texture(1)])
    batch = two_view_pose(images, images, K.float().expand(2, 3, 3), flow=flows)
    for i in range(2):
        one = two_view_pose(images[i : i + 1], images[i : i + 1], K.float(), flow=flows[i : i + 1])
        assert torch.equal(batch.src_T_tgt[i], one.src_T_tgt[0])


def test_kornia_estimator_agrees():
    src_T_tgt = pose_from_axis_angle(
        torch.tensor([[0.005, 0.01, 0.0]], dtype=torch.float64),
        torch.tensor([[0.1, 0.0, -1.0]], dtype=torch.float64),
    )
    flow = _flow(_scene_depth(5), src_T_tgt)
    est = two_view_pose(_texture(5), _texture(5), K.float(), flow=flow, estimator="kornia")
    assert bool(est.usable[0])
    rot_err, dir_err = _angles(est.src_T_tgt[0], src_T_tgt[0])
    assert rot_err < 0.1 and dir_err < 2.0


def test_bad_input_is_one_clear_error():
    image = _texture(0)
    with pytest.raises(ValueError, match="flow must have shape"):
        two_view_pose(image, image, K.float(), flow=torch.zeros(1, 2, H, W + 1))
    with pytest.raises(ValueError, match="K"):
        two_view_pose(image, image, torch.eye(3)[None].expand(2, 3, 3))
    with pytest.raises(ValueError, match="camera_height"):
        metric_two_view_pose(image, image, K.float(), camera_height=-1.0)
    with pytest.raises(ValueError, match="mask"):
        triangulate_flow(
            torch.zeros(1, 2, H, W), torch.eye(4)[None], K.float(), torch.ones(1, 1, H, W)
        )


def test_triangulation_recovers_depth():
    src_T_tgt = pose_from_axis_angle(
        torch.tensor([[0.01, 0.0, 0.0]], dtype=torch.float64),
        torch.tensor([[0.5, 0.0, -0.2]], dtype=torch.float64),
    )
    depth = _scene_depth(2)
    points, valid = triangulate_flow(
        _flow(depth, src_T_tgt).double(), src_T_tgt, K, torch.ones(1, 1, H, W, dtype=torch.bool)
    )
    z = points[:, 2:][valid]
    assert valid.float().mean() > 0.95
    assert torch.allclose(z, depth[valid], rtol=1e-3)


def test_road_height_finds_a_synthetic_road():
    """A textured road plane 1.6 below the camera, seen moving 1 m forward."""
    from dyna_geom.data import SyntheticScenes

    item = SyntheticScenes("val", height=128, width=448, frame_ids=(0, -1), length=3)[2]
    h, ok = road_height(item["image"][:1], item["image"][1:], item["K"][None], item["pose"][:1])
    assert bool(ok[0])
    assert abs(float(h[0]) / float(item["camera_height"]) - 1.0) < 0.05


def test_road_sweep_on_the_road_rows_equals_the_whole_image():
    """The sweep warps only the road rows (and the 2 above, the 5x5 box's reach): each road
    pixel's winning height is the one a sweep of the whole image gives it."""
    from dyna_geom.data import SyntheticScenes
    from dyna_geom.epipolar import _grey_u8, _sweep

    item = SyntheticScenes("val", height=128, width=448, frame_ids=(0, -1), length=3)[2]
    tgt, src = _grey_u8(item["image"][0]), _grey_u8(item["image"][1])
    K_np, T = item["K"].double().numpy(), item["pose"][0].double().numpy()
    heights, n = np.exp(np.linspace(np.log(0.3), np.log(30.0), 48)), np.array([0.0, 1.0, 0.0])
    keep = np.ones((32, 448), bool)
    on_rows = _sweep(tgt, src, K_np, T, n, heights, slice(96, 128), keep)
    whole = _sweep(tgt, src, K_np, T, n, heights, slice(0, 128), np.ones((128, 448), bool))
    np.testing.assert_array_equal(on_rows, whole.reshape(128, 448)[96:].ravel())


def test_cheirality_vote_on_a_subset_gives_the_same_pose(monkeypatch):
    """recoverPose votes with every k-th inlier (2000 of them): on synthetic test pairs the
    pose equals the one all inliers vote for."""
    import dyna_geom.epipolar as epi
    from dyna_geom.data import SyntheticScenes

    ds = SyntheticScenes("test", height=128, width=448, frame_ids=(0, -1, 1), length=4)
    items = [ds[i] for i in range(4)]
    args = [(it["image"][:1].expand(2, -1, -1, -1), it["image"][1:], it["K"].expand(2, 3, 3))
            for it in items]  # fmt: skip
    subset = [two_view_pose(*a).src_T_tgt for a in args]
    monkeypatch.setattr(epi, "_CHEIRALITY_VOTES", 10**9)
    for a, T in zip(args, subset, strict=True):
        torch.testing.assert_close(two_view_pose(*a).src_T_tgt, T, rtol=0, atol=1e-6)


def test_real_rectified_stereo_pair():
    """scikit-image's motorcycle pair (Middlebury 2014) is rectified: the right camera sits
    to the right of the left one, with no rotation, whatever the focal length."""
    from skimage.data import stereo_motorcycle

    left, right, _ = stereo_motorcycle()
    to_t = lambda a: torch.from_numpy(a[::2, ::2].copy()).permute(2, 0, 1)[None].float() / 255  # noqa: E731
    image_l, image_r = to_t(left), to_t(right)
    h, w = image_l.shape[-2:]
    K_real = torch.tensor([[[w * 1.0, 0, (w - 1) / 2], [0, w * 1.0, (h - 1) / 2], [0, 0, 1]]])
    est = two_view_pose(image_l, image_r, K_real)  # target: left; source: right
    assert bool(est.usable[0])
    rot_err, dir_err = _angles(est.src_T_tgt[0], torch.eye(4))
    t = est.src_T_tgt[0, :3, 3]
    assert rot_err < 1.0
    # X_right = X_left - b e_x: the translation points to -x
    assert float(t[0]) < -0.99, t


@pytest.mark.slow
@pytest.mark.parametrize(("height", "width", "rot", "direction"), [(128, 448, 0.15, 2.5)])
def test_synthetic_test_pairs_accuracy(height, width, rot, direction):
    """The layer's bars on 40 of the 200 test pairs at the ``cpu_two_view`` preset's pose size
    (the full table: benchmarks/two_view_accuracy.py, docs/alignment.md)."""
    from dyna_geom.data import SyntheticScenes

    ds = SyntheticScenes("test", height=height, width=width, frame_ids=(0, -1), length=40)
    rots, dirs, ratios = [], [], []
    for i in range(len(ds)):
        item = ds[i]
        est = metric_two_view_pose(
            item["image"][:1], item["image"][1:], item["K"][None], item["camera_height"]
        )
        if not bool(est.usable[0]):
            continue
        r, d = _angles(est.src_T_tgt[0], item["pose"][0])
        rots.append(r)
        dirs.append(d)
        ratios.append(float(est.src_T_tgt[0, :3, 3].norm() / item["pose"][0, :3, 3].norm()))
    assert len(rots) >= 30
    assert np.median(rots) <= rot and np.median(dirs) <= direction
    assert 0.95 <= np.median(ratios) <= 1.05
    q1, q3 = np.percentile(ratios, [25, 75])
    assert q1 >= np.median(ratios) - 0.1 and q3 <= np.median(ratios) + 0.1


def test_dis_flow_shape_and_device():
    image = _texture(0)
    flow = dis_flow(image, image)
    assert flow.shape == (1, 2, H, W) and flow.dtype == torch.float32
    assert flow.abs().max() < 0.5


def _road_and_car(height: float, speed: float, yaw: float) -> tuple[torch.Tensor, ...]:
    """A level camera ``height`` above a road, moving ``speed`` m forward and turning ``yaw``
    rad; below the horizon the depth is the road's, except a car driving along (columns
    60-99, rows 60-79: no parallax, its flow the rotation's) and a static box in front of the
    road (columns 110-139, rows 55-74 at 4 m). Returns ``(flow, src_T_tgt, car, box, below)``."""
    src_T_tgt = pose_from_axis_angle(
        torch.tensor([[0.0, yaw, 0.0]], dtype=torch.float64),
        torch.tensor([[0.0, 0.0, -speed]], dtype=torch.float64),
    )
    v = torch.arange(H, dtype=torch.float64).view(1, 1, H, 1).expand(1, 1, H, W)
    below = v > K[0, 1, 2] + 0.5
    road = torch.where(below, height * K[0, 1, 1] / (v - K[0, 1, 2]).clamp(min=1e-3), 1e9)
    car, box = torch.zeros_like(below), torch.zeros_like(below)
    car[..., 60:80, 60:100], box[..., 55:75, 110:140] = True, True
    depth = torch.where(box, torch.full_like(road, 4.0), road)
    flow = _flow(depth, src_T_tgt)
    rotation_only = _flow(torch.full_like(road, 1e9), src_T_tgt)
    flow = torch.where(car, rotation_only, flow)
    return flow.double(), src_T_tgt, car, box, below


@settings(max_examples=15, deadline=None)
@given(
    height=st.floats(1.2, 2.0),
    speed=st.floats(0.5, 2.0),
    yaw=st.floats(-0.03, 0.03),
)
def test_beyond_road_finds_what_drives_along(height, speed, yaw):
    """Exact flow of a road, a car driving with the camera and a static box: the car is found
    wherever the road's parallax is measurable, the road and the box never."""
    flow, src_T_tgt, car, box, below = _road_and_car(height, speed, yaw)
    mask = beyond_road(flow, src_T_tgt, K, height)
    assert not bool((mask & ~car).any())  # the road, the box and the sky are never returned
    assert not bool(mask[~below].any())
    # the car's lower half lies 22-31 px below the horizon: the road's parallax there is at
    # least 1.5 px at 0.5 m of travel and 2 m of height
    lower = car.clone()
    lower[..., :70, :] = False
    assert float(mask[lower].float().mean()) > 0.95


def test_beyond_road_at_the_wrong_height_and_bad_input():
    """Told a camera 3x too high, the road looks beyond its plane (the check is metric); each
    bad argument is one clear error."""
    flow, src_T_tgt, car, _, below = _road_and_car(1.6, 1.0, 0.0)
    assert float(beyond_road(flow, src_T_tgt, K, 1.6)[below & ~car].float().mean()) == 0.0
    assert float(beyond_road(flow, src_T_tgt, K, 0.5, ratio=0.5)[below & ~car].float().mean()) > 0.5
    with pytest.raises(ValueError, match="camera_height"):
        beyond_road(flow, src_T_tgt, K, -1.0)
    with pytest.raises(ValueError, match="ratio"):
        beyond_road(flow, src_T_tgt, K, 1.6, ratio=1.5)
    with pytest.raises(ValueError, match="src_T_tgt"):
        beyond_road(flow, src_T_tgt[:, :3], K, 1.6)
    with pytest.raises(ValueError, match="flow"):
        beyond_road(flow[:, :1], src_T_tgt, K, 1.6)


def test_beyond_road_on_synthetic_clips_finds_moving_objects():
    """The dataset's ``beyond_road`` (DIS flow of 128x448 renders, the two-view pose, at
    64x224): most of what it returns moves, and it finds a third of the moving pixels
    (measured on 16 validation clips: precision 0.72, recall 0.55)."""
    from dyna_geom.data import SyntheticScenes

    ds = SyntheticScenes("val", height=64, width=224, length=8, pose_size=(128, 448))
    found = moving = both = 0.0
    for i in range(len(ds)):
        item = ds[i]
        mask, truth = item["beyond_road"], (item["dynamic_mask"] > 0.5) & (item["depth"] > 0)
        assert mask.shape == (1, 64, 224) and mask.dtype == torch.bool
        found, moving = found + float(mask.sum()), moving + float(truth.sum())
        both += float((mask & truth).sum())
    assert both / found > 0.6 and both / moving > 0.35
