"""The depth gates of dyna_geom.losses.gates: hand examples, masks, batches, gradients, errors;
and the gate as the objective's ``depth_gate``: the same loss, the depth's gradient scaled."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dyna_geom.data import SyntheticScenes
from dyna_geom.losses import (
    MAD_TO_STD,
    below_ground_loss,
    field_gate,
    gate_depth,
    ground_contact_loss,
    ground_plane_bound,
    ground_plane_gate,
    infinity_gate,
    order_gate,
    outlier_gate,
    road_gate,
    spread_gate,
)
from dyna_geom.objective import LossWeights, SelfSupervisedObjective, self_supervised_objective
from dyna_geom.warping import reproject
from tests.helpers import make_depth, make_K, make_pose


# ---------------------------------------------------------------- gate_depth
def test_gate_depth_keeps_the_values_and_scales_the_gradient() -> None:
    depth = make_depth(2, 8, 12).requires_grad_(True)
    gate = torch.rand(2, 1, 8, 12, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    weights = torch.randn(2, 1, 8, 12, dtype=torch.float64)
    out = gate_depth(depth, gate)
    torch.testing.assert_close(out, depth, rtol=0, atol=0)
    (out * weights).sum().backward()
    torch.testing.assert_close(depth.grad, gate * weights)


def test_gate_depth_errors_and_full_gate_is_the_identity() -> None:
    # no gradcheck: the gate changes the gradient on purpose, not the values
    depth = make_depth(1, 4, 5).requires_grad_(True)
    (gate_depth(depth, torch.ones(1, 1, 4, 5, dtype=torch.float64)) ** 2).sum().backward()
    torch.testing.assert_close(depth.grad, 2 * depth.detach(), rtol=0, atol=0)
    with pytest.raises(ValueError, match="gate"):
        gate_depth(depth, torch.ones(1, 2, 4, 5))
    with pytest.raises(ValueError, match="gate"):
        gate_depth(depth, torch.ones(1, 1, 4, 6))


# ---------------------------------------------------------------- outlier_gate
def _errors(seed: int = 0, B: int = 3) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return 0.1 + 0.01 * torch.randn(B, 1, 16, 20, generator=g)


def test_outlier_gate_holds_back_exactly_the_pixels_above_the_robust_threshold() -> None:
    error = _errors()
    error[0, 0, 2:5, 3:7] = 0.5  # a bright blob in image 0
    counted = torch.ones_like(error, dtype=torch.bool)
    gate = outlier_gate(error, counted, k=3.0)
    for b in range(3):  # the threshold by hand, per image
        e = error[b].flatten()
        med = e.median()
        thr = med + 3.0 * MAD_TO_STD * (e - med).abs().median()
        assert torch.equal(gate[b, 0] == 0, error[b, 0] > thr)
    assert (gate[0, 0, 2:5, 3:7] == 0).all()
    assert gate.dtype == error.dtype and set(gate.unique().tolist()) <= {0.0, 1.0}


def test_outlier_gate_reads_only_the_counted_pixels() -> None:
    error = _errors(B=2)
    error[:, :, :, :10] = 5.0  # half the image very bad but not counted
    counted = torch.ones_like(error, dtype=torch.bool)
    counted[:, :, :, :10] = False
    gate = outlier_gate(error, counted)
    assert (gate[:, :, :, :10] == 1).all()  # uncounted pixels are never gated
    ref = outlier_gate(error[:, :, :, 10:], counted[:, :, :, 10:])
    torch.testing.assert_close(gate[:, :, :, 10:], ref)  # nor do they move the threshold
    nothing = outlier_gate(error, torch.zeros_like(counted))
    assert (nothing == 1).all()


def test_outlier_gate_batched_equals_per_image_and_is_scale_free() -> None:
    error = _errors(seed=3, B=5)
    error[2, 0, :4, :4] = 0.9
    counted = torch.rand(5, 1, 16, 20, generator=torch.Generator().manual_seed(4)) > 0.2
    gate = outlier_gate(error, counted)
    for b in range(5):
        torch.testing.assert_close(
            gate[b : b + 1], outlier_gate(error[b : b + 1], counted[b : b + 1])
        )
    torch.testing.assert_close(outlier_gate(7.0 * error, counted), gate)


def test_outlier_gate_errors() -> None:
    error = _errors(B=1)
    with pytest.raises(ValueError, match="counted must be a bool"):
        outlier_gate(error, torch.ones_like(error))
    with pytest.raises(ValueError, match="counted must be a bool"):
        outlier_gate(error, torch.ones(1, 1, 16, 21, dtype=torch.bool))
    with pytest.raises(ValueError, match="k must be > 0"):
        outlier_gate(error, error > 0, k=0.0)
    with pytest.raises(ValueError, match="error"):
        outlier_gate(error[:, 0], error[:, 0] > 0)


# ---------------------------------------------------------------- field_gate
def test_field_gate_thresholds_the_image_shift_of_the_field() -> None:
    B, H, W = 2, 12, 16
    depth, K, T = make_depth(B, H, W), make_K(B, H, W), make_pose(B)
    g = torch.Generator().manual_seed(5)
    motion = 0.3 * torch.randn(B, 3, H, W, generator=g, dtype=torch.float64)
    shift = (reproject(depth, T, K, motion)[0] - reproject(depth, T, K)[0]).norm(
        dim=1, keepdim=True
    )
    gate = field_gate(depth, [T], K, [motion], threshold_px=1.5)
    assert torch.equal(gate == 0, shift > 1.5)
    assert 0 < (gate == 0).sum() < gate.numel()  # the example gates some pixels, not all


def test_field_gate_takes_any_source_and_none_is_rigid() -> None:
    B, H, W = 1, 10, 14
    depth, K = make_depth(B, H, W), make_K(B, H, W)
    T1, T2 = make_pose(B, seed=1), make_pose(B, seed=2)
    motion = torch.zeros(B, 3, H, W, dtype=torch.float64)
    motion[..., :3, :] = 2.0
    assert (field_gate(depth, [T1, T2], K, [None, None]) == 1).all()
    assert (field_gate(depth, [T1], K, [torch.zeros_like(motion)]) == 1).all()
    one = field_gate(depth, [T1, T2], K, [None, motion])
    torch.testing.assert_close(one, field_gate(depth, [T2], K, [motion]))
    assert (one[..., :3, :] == 0).all() and (one[..., 3:, :] == 1).all()
    with pytest.raises(ValueError, match="one entry per pose"):
        field_gate(depth, [T1, T2], K, [motion])
    with pytest.raises(ValueError, match="threshold_px"):
        field_gate(depth, [T1], K, [motion], threshold_px=0.0)


# ---------------------------------------------------------------- ground_contact_loss
def test_ground_contact_by_hand() -> None:
    # one column, rows top to bottom: sky (ungated), car (gated, too far), car (gated, nearer
    # than the road), road (ungated, the foot), and a gated pixel at the bottom with no foot
    disp = torch.tensor([0.05, 0.1, 0.5, 0.4, 0.01], dtype=torch.float64).view(1, 1, 5, 1)
    gate = torch.tensor([1.0, 0.0, 0.0, 1.0, 0.0], dtype=torch.float64).view(1, 1, 5, 1)
    disp.requires_grad_(True)
    loss = ground_contact_loss(disp, gate)
    # gated with a foot: rows 1 and 2 (foot row 3, 0.4): (0.3 / 0.4 + 0) over the 5 pixels
    torch.testing.assert_close(loss, torch.tensor(0.15, dtype=torch.float64))
    loss.backward()
    expected = torch.tensor([0.0, -1 / 0.4 / 5, 0.0, 0.0, 0.0], dtype=torch.float64)
    torch.testing.assert_close(disp.grad.view(-1), expected)  # the foot's disparity is held


def test_ground_contact_zero_cases_scale_free_and_gradcheck() -> None:
    disp = 1.0 / make_depth(2, 9, 7)
    assert ground_contact_loss(disp, torch.ones_like(disp)) == 0  # nothing gated
    assert ground_contact_loss(disp, torch.zeros_like(disp)) == 0  # no foot anywhere
    gate = (torch.rand(2, 1, 9, 7, generator=torch.Generator().manual_seed(0)) > 0.4).double()
    torch.testing.assert_close(
        ground_contact_loss(3.0 * disp, gate), ground_contact_loss(disp, gate)
    )
    # the feet are held (detached), so check the gradient in the gated pixels' disparities
    gated = gate < 0.5
    d = disp.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda x: ground_contact_loss(torch.where(gated, x, disp), gate), (d,)
    )
    with pytest.raises(ValueError, match="disp"):
        ground_contact_loss(disp[:, 0], gate)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000))
def test_ground_contact_foot_is_the_nearest_ungated_pixel_below(seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    H, W = 6, 3
    disp = torch.rand(1, 1, H, W, generator=g, dtype=torch.float64) + 0.1
    gate = (torch.rand(1, 1, H, W, generator=g) > 0.5).double()
    total = 0.0
    for u in range(W):  # the term by a plain loop over columns
        for v in range(H):
            if gate[0, 0, v, u] >= 0.5:
                continue
            below = [r for r in range(v, H) if gate[0, 0, r, u] >= 0.5]
            if below:
                foot = disp[0, 0, below[0], u]
                total += float(torch.relu(foot - disp[0, 0, v, u]) / foot)
    expected = total / (H * W)
    assert float(ground_contact_loss(disp, gate)) == pytest.approx(expected, rel=1e-12, abs=1e-15)


# ---------------------------------------------------------------- the objective's depth_gate
@pytest.fixture(scope="module")
def item() -> dict[str, torch.Tensor]:
    ds = SyntheticScenes("val", height=64, width=96, frame_ids=(0, -1, 1), length=2)
    its = [ds[i] for i in range(2)]
    keys = ("image", "K", "depth", "pose", "dynamic_mask")
    return {k: torch.stack([it[k] for it in its]) for k in keys}


NO_SMOOTH = LossWeights(depth_smoothness=0.0)


def _objective(item, depth, pose, gate=None, weights=NO_SMOOTH):
    return self_supervised_objective(
        item["image"][:, 0],
        [item["image"][:, 1], item["image"][:, 2]],
        [depth],
        [1.0 / depth],
        [pose[:, 0], pose[:, 1]],
        item["K"],
        weights=weights,
        depth_gate=gate,
    )


def _grads(item, gate, weights=NO_SMOOTH):
    depth = (0.8 * torch.where(item["depth"] > 0, item["depth"], 80.0)).requires_grad_(True)
    pose = item["pose"].clone().requires_grad_(True)
    out = _objective(item, depth, pose, gate, weights)
    out.loss.backward()
    return out, depth.grad, pose.grad


def test_the_gate_keeps_the_loss_and_the_pose_gradient_and_scales_the_depth_gradient(item) -> None:
    free, d_free, p_free = _grads(item, None)
    gate = (item["dynamic_mask"] <= 0.5).float()
    gated, d_gated, p_gated = _grads(item, gate)
    torch.testing.assert_close(gated.loss, free.loss)
    torch.testing.assert_close(p_gated, p_free)  # the pose still learns from every pixel
    moving = item["dynamic_mask"] > 0.5
    assert moving.any() and d_free[moving].abs().sum() > 0
    assert (d_gated[moving] == 0).all()
    # the static pixels' own gradient is unchanged up to the SSIM window reaching over the edge
    far = ~torch.nn.functional.max_pool2d(moving.float(), 5, 1, 2).bool()
    torch.testing.assert_close(d_gated[far], d_free[far])
    assert gated.terms["gated"] == pytest.approx(float(moving.float().mean()))
    ones, d_ones, _ = _grads(item, torch.ones_like(gate))
    torch.testing.assert_close(d_ones, d_free, rtol=0, atol=0)


def test_the_ground_term_joins_the_loss_only_with_a_gate_and_a_weight(item) -> None:
    gate = (item["dynamic_mask"] <= 0.5).float()
    w = LossWeights(depth_smoothness=0.0, ground_contact=0.5)
    depth = torch.where(item["depth"] > 0, item["depth"], 80.0)
    with_term = _objective(item, depth, item["pose"], gate, w)
    without = _objective(item, depth, item["pose"], gate)
    assert with_term.terms["ground_contact"] >= 0
    expected = ground_contact_loss(1.0 / depth, gate)
    torch.testing.assert_close(with_term.terms["ground_contact"], expected)
    torch.testing.assert_close(with_term.loss - without.loss, 0.5 * expected)
    holes = depth.clone()  # the moving objects pushed ten times too far: the term sees them
    holes[item["dynamic_mask"] > 0.5] *= 10.0
    assert _objective(item, holes, item["pose"], gate, w).terms["ground_contact"] > expected
    no_gate = _objective(item, depth, item["pose"], None, w)
    assert "ground_contact" not in no_gate.terms


# ---------------------------------------------------------------- order_gate
def test_order_gate_by_a_column_loop() -> None:
    g = torch.Generator().manual_seed(7)
    disp = torch.rand(2, 1, 12, 5, generator=g, dtype=torch.float64) + 0.05
    gate = order_gate(disp, margin=0.2, rows=3)
    for b in range(2):
        for u in range(5):
            in_hole = False
            for v in range(12):
                d = disp[b, 0, v, u]
                above = disp[b, 0, max(v - 3, 0) : v, u]
                starts = len(above) > 0 and d < 0.8 * above.max()
                in_hole = bool(starts or (in_hole and d <= 1.2 * disp[b, 0, v - 1, u]))
                assert gate[b, 0, v, u] == (0.0 if in_hole else 1.0)


def test_order_gate_passes_a_street_and_finds_a_hole_in_it() -> None:
    """A road whose disparity grows downwards, a car standing on it (the disparity of its foot)
    and a far wall above: nothing is gated; the car pushed far behind the wall is."""
    H, W = 16, 6
    rows = torch.arange(H, dtype=torch.float64).view(1, 1, H, 1).expand(1, 1, H, W)
    disp = torch.where(rows >= 8, 0.02 * (rows - 6), torch.full_like(rows, 0.02)).clone()
    disp[..., 5:10, 2:4] = disp[..., 10, 2:4].unsqueeze(-2)  # the car: its foot's disparity
    assert (order_gate(disp) == 1).all()
    hole = disp.clone()
    hole[..., 5:10, 2:4] = 0.005  # the car explained as static far away
    gate = order_gate(hole, rows=2)  # its top rows start the hole, which grows to its foot
    assert (gate[..., 5:10, 2:4] == 0).all()
    gate[..., 5:10, 2:4] = 1
    assert (gate == 1).all()  # nothing else
    with pytest.raises(ValueError, match="margin"):
        order_gate(disp, margin=1.0)
    with pytest.raises(ValueError, match="rows"):
        order_gate(disp, rows=0)


# ---------------------------------------------------------------- infinity_gate
def test_infinity_gate_by_hand_and_errors() -> None:
    error = torch.tensor([0.2, 0.1, 0.3, 0.05]).view(1, 1, 1, 4)
    at_inf = torch.tensor([0.1, 0.2, 0.3, 0.0]).view(1, 1, 1, 4)
    counted = torch.tensor([True, True, True, False]).view(1, 1, 1, 4)
    assert infinity_gate(error, at_inf, counted).view(-1).tolist() == [0.0, 1.0, 0.0, 1.0]
    with pytest.raises(ValueError, match="error_at_infinity"):
        infinity_gate(error, at_inf[..., :3], counted)
    with pytest.raises(ValueError, match="counted must be a bool"):
        infinity_gate(error, at_inf, counted.float())


def test_infinity_gate_holds_back_what_moves_with_the_camera() -> None:
    """The source frame is the target itself (everything drives with the camera): a warp at
    infinite depth without rotation is the identity and explains every pixel; the depth's
    warp (1 m sideways at 10 m) does not. A truly static scene (the source rendered from the
    target by that warp) is not held back where it counts."""
    from dyna_geom.objective import reprojection_map
    from dyna_geom.warping import warp

    H, W = 24, 40
    g = torch.Generator().manual_seed(0)
    image = torch.nn.functional.interpolate(
        torch.rand(1, 3, 6, 10, generator=g), (H, W), mode="bilinear"
    )
    K = torch.tensor([[[30.0, 0, (W - 1) / 2], [0, 30.0, (H - 1) / 2], [0, 0, 1]]])
    src_T_tgt = torch.eye(4)[None].clone()
    src_T_tgt[0, 0, 3] = 1.0
    depth = torch.full((1, 1, H, W), 10.0)
    far = torch.full_like(depth, 1e6)

    def gate_for(source: torch.Tensor) -> torch.Tensor:
        err, counted, _ = reprojection_map(image, [source], depth, [src_T_tgt], K, [None])
        err_inf, _, _ = reprojection_map(image, [source], far, [src_T_tgt], K, [None])
        return infinity_gate(err, err_inf, torch.ones_like(counted))

    assert (gate_for(image)[..., 4:-4, 6:-6] == 0).all()
    static = warp(image, torch.full_like(depth, 10.0), torch.linalg.inv(src_T_tgt), K)[0]
    assert gate_for(static)[..., 4:-4, 6:-6].mean() > 0.9


# ---------------------------------------------------------------- ground_plane_gate
@pytest.fixture(scope="module")
def street() -> dict[str, torch.Tensor]:
    ds = SyntheticScenes("val", height=64, width=224, frame_ids=(0, -1), length=8)
    its = [ds[i] for i in range(8)]
    out = {k: torch.stack([it[k] for it in its]) for k in ("K", "depth", "dynamic_mask")}
    out["depth"] = torch.where(out["depth"] > 0, out["depth"], torch.full_like(out["depth"], 80.0))
    return out


def test_ground_plane_gate_passes_true_streets_and_finds_cars_behind_the_ground(street) -> None:
    depth, K, moving = street["depth"], street["K"], street["dynamic_mask"] > 0.5
    assert (ground_plane_gate(depth, K) == 0).float().mean() < 0.005  # the truth obeys it
    holes = torch.where(moving, 4.0 * depth, depth)  # the moving objects absorbed far behind
    gate = ground_plane_gate(holes, K)
    below = torch.arange(64).view(1, 1, 64, 1) - K[:, 1, 2].view(-1, 1, 1, 1) >= 6
    assert (gate[moving & below] == 0).float().mean() > 0.6
    assert (gate[~moving] == 0).float().mean() < 0.005
    # scale-free: the bound follows the depth's own camera height
    torch.testing.assert_close(ground_plane_gate(3.0 * holes, K), gate)


def test_ground_plane_gate_rows_and_errors(street) -> None:
    depth, K = street["depth"][:1], street["K"][:1]
    far = depth.clone()
    far[..., :30, :] = 1e4  # at and above the horizon nothing is gated
    cy = float(K[0, 1, 2])
    gate = ground_plane_gate(far, K, min_rows=6)
    assert (gate[..., : int(cy + 6), :] == 1).all()
    for bad in ({"margin": -0.1}, {"min_rows": 0}):
        with pytest.raises(ValueError, match="margin must be >= 0 and min_rows >= 1"):
            ground_plane_gate(depth, K, **bad)
    for bad in ({"height_rows": 0}, {"height_rows": 65}):
        with pytest.raises(ValueError, match="height_rows must be in 1..64, got"):
            ground_plane_gate(depth, K, **bad)


def test_ground_plane_bound_is_the_road_of_a_true_street(street) -> None:
    """On the true depth, the bound is the road: in the bottom rows the median of depth / bound
    is 1, little below the horizon lies behind it (what does sits in the frames where a car
    in the bottom rows lowers the camera height), and it scales with the depth."""
    depth, K = street["depth"], street["K"]
    bound, below = ground_plane_bound(depth, K)
    assert bound.shape == (8, 1, 64, 1) and below.shape == (8, 1, 64, 1)
    ratio = depth / bound
    torch.testing.assert_close(ratio[..., -6:, :].median(), torch.tensor(1.0), atol=0.02, rtol=0)
    rows = (below >= 6).expand_as(depth)
    assert (ratio[rows] > 1.3).float().mean() < 0.03
    torch.testing.assert_close(ground_plane_bound(2.5 * depth, K)[0], 2.5 * bound)
    with pytest.raises(ValueError, match="height_rows must be in 1..64, got 0"):
        ground_plane_bound(depth, K, height_rows=0)


def _with_a_car_in_front(depth: torch.Tensor) -> torch.Tensor:
    """The street with a car 3 m ahead filling the middle of the bottom 12 rows (it stands on
    the road, so it is nearer than the road at its rows: a valid depth)."""
    car = depth.clone()
    car[..., -12:, 70:160] = car[..., -12:, 70:160].clamp(max=3.0)
    return car


def test_the_mode_height_keeps_the_road_where_a_car_fills_the_bottom_rows(street) -> None:
    """``height="mode"``: on the true streets it lies behind the road less often than the
    bottom rows' median does; with a car close in front the bottom rows' bound collapses onto
    the car and the mode's stays on the road (within 2 %); it scales with the depth."""
    depth, K = street["depth"], street["K"]
    bottom, below = ground_plane_bound(depth, K)
    mode, _ = ground_plane_bound(depth, K, height="mode")
    rows = (below >= 6).expand_as(depth)
    assert (depth / mode)[rows].gt(1.1).float().mean() < 0.01
    assert (depth / mode)[rows].gt(1.1).float().mean() < 0.5 * (depth / bottom)[rows].gt(
        1.1
    ).float().mean()
    car = _with_a_car_in_front(depth)
    torch.testing.assert_close(
        ground_plane_bound(car, K, height="mode")[0], mode, rtol=0.02, atol=0
    )
    assert (ground_plane_bound(car, K)[0] / mode)[..., 40, 0].min() < 0.7
    torch.testing.assert_close(ground_plane_bound(2.5 * car, K, height="mode")[0],
                               2.5 * ground_plane_bound(car, K, height="mode")[0])  # fmt: skip


@settings(max_examples=40, deadline=None)
@given(
    height=st.floats(0.5, 3.0),
    fy=st.floats(40.0, 300.0),
    cy=st.floats(2.0, 30.0),
    share=st.floats(0.0, 0.45),
    seed=st.integers(0, 2**16),
)
def test_the_mode_height_is_exact_while_the_road_holds_most_pixels(
    height: float, fy: float, cy: float, share: float, seed: int
) -> None:
    """A road seen from ``height`` under ``fy``, ``cy``; any ``share`` (< 1/2) of the pixels
    below the horizon replaced by objects nearer than the road at their row or by holes behind
    it: the mode's bound is the road's, to float rounding."""
    H, W = 48, 40
    K = torch.tensor([[[fy, 0, W / 2], [0, fy, cy], [0, 0, 1]]], dtype=torch.float64)
    below = (torch.arange(H, dtype=torch.float64) - cy).view(1, 1, H, 1)
    road = (fy * height / below.clamp(min=1.0)).expand(1, 1, H, W)
    g = torch.Generator().manual_seed(seed)
    factor = torch.where(torch.rand(1, 1, H, W, generator=g) < 0.5,
                         0.1 + 0.7 * torch.rand(1, 1, H, W, generator=g),   # nearer: on the road
                         1.3 + 8.7 * torch.rand(1, 1, H, W, generator=g))  # holes  # fmt: skip
    hit = torch.rand(1, 1, H, W, generator=g) < share
    votes = (below >= 1).expand(1, 1, H, W)
    if (hit & votes).sum() >= 0.5 * votes.sum():
        return  # the road no longer holds most pixels
    bound, _ = ground_plane_bound(
        torch.where(hit, factor * road, road), K, height="mode", min_rows=1
    )
    torch.testing.assert_close(bound.expand(1, 1, H, W), road, rtol=1e-9, atol=0)


def test_the_mode_height_falls_back_and_checks_its_arguments(street) -> None:
    depth, K = street["depth"][:2], street["K"][:2].clone()
    K[1, 1, 2] = 70.0  # the second image's horizon below its bottom row: no pixel votes
    mode, _ = ground_plane_bound(depth, K, height="mode")
    bottom, _ = ground_plane_bound(depth, K)
    torch.testing.assert_close(mode[1], bottom[1])
    assert not torch.allclose(mode[0], bottom[0])
    with pytest.raises(ValueError, match="height must be 'bottom' or 'mode', got 'median'"):
        ground_plane_bound(depth, K, height="median")
    with pytest.raises(ValueError, match="min_rows must be >= 1 and tolerance > 0, got 6 and 0"):
        ground_plane_bound(depth, K, height="mode", tolerance=0.0)
    with pytest.raises(ValueError, match="height must be 'bottom' or 'mode'"):
        below_ground_loss(1.0 / depth, K, height="rows")
    # the gate takes the same choice
    car = _with_a_car_in_front(street["depth"])
    assert (ground_plane_gate(car, street["K"], height="mode") == 0).float().mean() < 0.005
    assert (ground_plane_gate(car, street["K"]) == 0).float().mean() > 0.01


# ---------------------------------------------------------------- below_ground_loss
def test_below_ground_by_hand() -> None:
    """One column under fy = 10, cy = -0.5 (rows 0..3 are 0.5 .. 3.5 px below it), the camera
    1.5 m up: the road at row v is 15 / (v + 0.5) m; the bottom row gives the height. Row 1
    (10 m of road) is pushed to 40 m, row 2 is nearer than the road (3 m against 6 m)."""
    K = torch.tensor([[[10.0, 0, 0.5], [0, 10.0, -0.5], [0, 0, 1]]], dtype=torch.float64)
    depth = (15.0 / (torch.arange(4.0, dtype=torch.float64) + 0.5)).view(1, 1, 4, 1)
    depth[0, 0, 1] = 40.0
    depth[0, 0, 2] = 3.0
    disp = (1.0 / depth).requires_grad_(True)
    loss = below_ground_loss(disp, K, margin=0.25, min_rows=1, height_rows=1)
    bound1 = 10.0 * 1.5 / 1.5  # the road at row 1; row 0 is less than min_rows below cy
    expected = (1.0 - (1 / 40.0) * 1.25 * bound1) / 4  # only row 1 is behind, over 4 pixels
    assert float(loss.detach()) == pytest.approx(expected, rel=1e-12)
    loss.backward()
    grad = disp.grad.view(-1)
    assert grad[1] == pytest.approx(-1.25 * bound1 / 4, rel=1e-12)  # only row 1 is pulled
    assert (grad[[0, 2, 3]] == 0).all()
    # the same pixel above min_rows is left alone
    assert float(below_ground_loss(disp.detach(), K, 0.25, min_rows=2, height_rows=1)) == 0.0


def test_below_ground_passes_a_true_street_and_pulls_sunken_cars(street) -> None:
    """The truth obeys the bound (little of it lies behind the margin-0.3 bound, see
    test_ground_plane_bound_is_the_road_of_a_true_street); cars pushed four times too far do
    not, and the gradient pulls them nearer (a larger disparity) and no static pixel farther."""
    depth, K, moving = street["depth"], street["K"], street["dynamic_mask"] > 0.5
    truth = float(below_ground_loss(1.0 / depth, K))
    holes = torch.where(moving, 4.0 * depth, depth)
    disp = (1.0 / holes).requires_grad_(True)
    sunk = below_ground_loss(disp, K)
    assert truth < 2e-3 and float(sunk.detach()) > 5 * truth
    sunk.backward()
    assert (disp.grad <= 0).all()  # descent only raises disparities (pulls pixels nearer)
    pulled = disp.grad < 0
    assert pulled[moving].float().mean() > 0.2
    assert (pulled & moving).sum() > 2 * (pulled & ~moving).sum()
    # scale-free: the bound follows the depth's own camera height
    torch.testing.assert_close(below_ground_loss(disp.detach() / 3.0, K), sunk.detach())


def test_below_ground_with_the_mode_height_passes_a_car_in_front(street) -> None:
    """A car close in front shrinks the bottom rows' camera height, so the road behind it lies
    behind that bound and the term pulls the true road nearer; with ``height="mode"`` the
    truth with the car in front costs as little as the truth without it."""
    car, K = _with_a_car_in_front(street["depth"]), street["K"]
    clean = float(below_ground_loss(1.0 / street["depth"], K, height="mode"))
    assert float(below_ground_loss(1.0 / car, K, height="mode")) < max(2 * clean, 1e-4)
    assert float(below_ground_loss(1.0 / car, K)) > 100 * max(clean, 1e-6)


def test_below_ground_gradcheck_and_errors(street) -> None:
    depth, K = street["depth"][:1, :, ::4, ::8].clone(), street["K"][:1].clone()
    K[:, :2] /= torch.tensor([[8.0], [4.0]], dtype=K.dtype)  # the intrinsics of the subsampling
    depth[..., 10:, 5:9] *= 3.0  # some pixels behind the road
    disp = (1.0 / depth).double().requires_grad_(True)
    assert float(below_ground_loss(disp.detach(), K.double(), margin=0.1, min_rows=2)) > 0
    # the bound is read (detached) from the bottom six rows: vary only the rows above them
    upper = torch.zeros_like(disp, dtype=torch.bool)
    upper[..., :-6, :] = True
    fixed = disp.detach().clone()  # gradcheck perturbs disp in place
    assert torch.autograd.gradcheck(
        lambda x: below_ground_loss(torch.where(upper, x, fixed), K.double(), 0.1, 2), (disp,)
    )
    with pytest.raises(ValueError, match="disp"):
        below_ground_loss(disp[:, 0], K)
    with pytest.raises(ValueError, match="margin must be >= 0 and min_rows >= 1"):
        below_ground_loss(disp, K, margin=-0.1)
    with pytest.raises(ValueError, match="height_rows must be in 1..16, got 0"):
        below_ground_loss(disp, K, height_rows=0)


def test_the_below_ground_term_joins_the_loss_with_its_weight(item) -> None:
    depth = torch.where(item["depth"] > 0, item["depth"], 80.0)
    holes = torch.where(item["dynamic_mask"] > 0.5, 10.0 * depth, depth)
    w = LossWeights(depth_smoothness=0.0, below_ground=0.5)
    with_term = _objective(item, holes, item["pose"], None, w)
    without = _objective(item, holes, item["pose"])
    expected = below_ground_loss(1.0 / holes, item["K"])
    assert float(expected) > 0
    torch.testing.assert_close(with_term.terms["below_ground"], expected)
    torch.testing.assert_close(with_term.loss - without.loss, 0.5 * expected)
    assert "below_ground" not in without.terms
    obj = SelfSupervisedObjective(w, below_ground_margin=0.0)
    strict = obj(item["image"][:, 0], [item["image"][:, 1], item["image"][:, 2]], [holes],
                 [1.0 / holes], [item["pose"][:, 0], item["pose"][:, 1]], item["K"])  # fmt: skip
    torch.testing.assert_close(
        strict.terms["below_ground"], below_ground_loss(1.0 / holes, item["K"], margin=0.0)
    )
    # the term reaches the gated pixels too (it acts on the depth before the gate): with every
    # pixel gated, the depth's whole gradient is the term's
    sunk = (item["dynamic_mask"] > 0.5) & (holes > 2 * depth)
    d = holes.clone().requires_grad_(True)
    _objective(item, d, item["pose"], torch.zeros_like(depth), w).loss.backward()
    assert d.grad[sunk].abs().sum() > 0
    expected_grad = torch.autograd.grad(below_ground_loss(1.0 / d, item["K"]), d)[0]
    torch.testing.assert_close(d.grad, 0.5 * expected_grad)
    with pytest.raises(ValueError, match="below_ground_margin must be >= 0, got -1"):
        SelfSupervisedObjective(w, below_ground_margin=-1.0)
    mode = SelfSupervisedObjective(w, below_ground_height="mode")
    out = mode(item["image"][:, 0], [item["image"][:, 1], item["image"][:, 2]], [holes],
               [1.0 / holes], [item["pose"][:, 0], item["pose"][:, 1]], item["K"])  # fmt: skip
    torch.testing.assert_close(
        out.terms["below_ground"], below_ground_loss(1.0 / holes, item["K"], height="mode")
    )
    assert "below_ground_height='mode'" in repr(mode)
    with pytest.raises(ValueError, match="below_ground_height must be 'bottom' or 'mode'"):
        SelfSupervisedObjective(w, below_ground_height="median")


# ---------------------------------------------------------------- road_gate
def test_road_gate_by_hand_and_errors() -> None:
    road = torch.tensor([0.30, 0.30, 0.02, 0.30]).view(1, 1, 4, 1)
    at_inf = torch.tensor([0.01, 0.01, 0.20, 0.27]).view(1, 1, 4, 1)
    below = torch.tensor([5.0, 6.0, 7.0, 8.0]).view(1, 1, 4, 1)
    # row 0 is too near the horizon; row 2 fits the road; row 3 is within the margin
    assert road_gate(road, at_inf, below, margin=0.05).view(-1).tolist() == [1.0, 0.0, 1.0, 1.0]
    assert road_gate(road, at_inf, below, margin=0.0).view(-1).tolist() == [1.0, 0.0, 1.0, 0.0]
    assert road_gate(road, at_inf, below, 0.05, min_rows=5).view(-1).tolist() == [
        0.0,
        0.0,
        1.0,
        1.0,
    ]
    with pytest.raises(ValueError, match="error_at_infinity must have error_road's shape"):
        road_gate(road, at_inf[..., :3, :], below)
    with pytest.raises(ValueError, match=r"below must be \(B or 1, 1, 4, 1\)"):
        road_gate(road, at_inf, below[..., :3, :])
    with pytest.raises(ValueError, match="margin must be >= 0 and min_rows >= 1"):
        road_gate(road, at_inf, below, margin=-0.01)


def test_road_gate_holds_back_what_drives_with_the_camera_not_the_road() -> None:
    """A textured plane 1.5 m below a camera that moves 0.3 m forward: rendered static (the
    source is the target warped by the true depth), the road's own warp explains it and
    nothing is gated; rendered as driving with the camera (the source is the target
    itself), infinity explains it and the rows below the horizon are gated."""
    from dyna_geom.objective import reprojection_map
    from dyna_geom.warping import warp

    H, W = 32, 48
    g = torch.Generator().manual_seed(0)
    image = torch.nn.functional.interpolate(
        torch.rand(1, 3, 8, 12, generator=g), (H, W), mode="bilinear"
    )
    K = torch.tensor([[[40.0, 0, (W - 1) / 2], [0, 40.0, 3.5], [0, 0, 1]]])  # cy near the top
    bound, below = ground_plane_bound(torch.ones(1, 1, H, W), K)
    road = bound.expand(1, 1, H, W) * 1.5 / float((bound * below / 40.0)[0, 0, -1, 0])
    src_T_tgt = torch.eye(4)[None].clone()
    src_T_tgt[0, 2, 3] = -0.3  # the source frame is 0.3 m behind: the road flows outwards
    far = torch.full_like(road, 1e6)

    def gate_for(source: torch.Tensor) -> torch.Tensor:
        err_road, _, _ = reprojection_map(image, [source], road, [src_T_tgt], K, [None])
        err_inf, _, _ = reprojection_map(image, [source], far, [src_T_tgt], K, [None])
        return road_gate(err_road, err_inf, below, margin=0.01)

    rows = (below >= 6).expand(1, 1, H, W).clone()
    rows[..., :, :6] = rows[..., :, -6:] = False  # away from the borders the warp leaves
    static = warp(image, road, torch.linalg.inv(src_T_tgt), K)[0]
    assert gate_for(static)[rows].mean() > 0.95
    assert gate_for(image)[rows].mean() < 0.2


# ---------------------------------------------------------------- spread_gate
def _spread_by_a_loop(held: list[list[bool]], image: torch.Tensor, steps: int, thr: float):
    """Breadth-first growth, one ring per step, through 4-neighbours of a small colour step."""
    H, W = len(held), len(held[0])
    out = [row[:] for row in held]
    for _ in range(steps):
        nxt = [row[:] for row in out]
        for v in range(H):
            for u in range(W):
                if not out[v][u]:
                    continue
                for dv, du in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                    a, b = v + dv, u + du
                    step = (
                        float((image[:, v, u] - image[:, a, b]).abs().max())
                        if (0 <= a < H and 0 <= b < W)
                        else None
                    )
                    if step is not None and step < thr:
                        nxt[a][b] = True
        out = nxt
    return out


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), steps=st.integers(0, 4))
def test_spread_gate_matches_a_breadth_first_loop(seed: int, steps: int) -> None:
    g = torch.Generator().manual_seed(seed)
    image = (torch.rand(1, 2, 6, 7, generator=g) * 4).round() / 8  # few colours: real regions
    gate = (torch.rand(1, 1, 6, 7, generator=g) > 0.15).float()
    held = (gate[0, 0] < 0.5).tolist()
    expected = _spread_by_a_loop(held, image[0], steps, 0.05)
    out = spread_gate(gate, image, steps=steps, threshold=0.05)
    assert (out[0, 0] < 0.5).tolist() == expected


def test_spread_gate_identity_errors_and_no_gradient() -> None:
    image = torch.rand(2, 3, 5, 6)
    gate = (torch.rand(2, 1, 5, 6) > 0.3).float()
    torch.testing.assert_close(spread_gate(gate, image, steps=0), gate)
    assert (spread_gate(torch.ones_like(gate), image, steps=5) == 1).all()  # nothing to grow
    with pytest.raises(ValueError, match="steps must be >= 0 and threshold > 0"):
        spread_gate(gate, image, steps=-1)
    with pytest.raises(ValueError, match="threshold > 0, got 8 and 0.0"):
        spread_gate(gate, image, steps=8, threshold=0.0)
    with pytest.raises(ValueError, match="gate"):
        spread_gate(gate[..., :4, :], image)


def test_spread_gate_fills_a_car_from_one_pixel_and_stops_at_its_outline() -> None:
    """On the synthetic streets, one held-back pixel inside a moving object grows over most of
    the object (its colour is uniform) and hardly past its outline."""
    ds = SyntheticScenes("val", height=64, width=224, frame_ids=(0,), length=4)
    filled = leaked = 0.0
    for i in range(4):
        it = ds[i]
        inst, moving = it["instance"], it["dynamic_mask"] > 0.5
        ids = inst[moving].unique()
        obj = inst == ids[0]
        v, u = [int(c) for c in obj[0].nonzero()[len(obj[0].nonzero()) // 2]]
        gate = torch.ones(1, 1, 64, 224)
        gate[0, 0, v, u] = 0.0
        held = spread_gate(gate, it["image"][0][None], steps=64)[0] < 0.5
        filled += float((held & obj).sum() / obj.sum())
        leaked += float((held & ~obj).sum() / obj.sum())
    assert filled / 4 > 0.7 and leaked / 4 < 0.2
