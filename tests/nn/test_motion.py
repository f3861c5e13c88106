"""MotionNet: pose head, zero-initialised motion field, iterative refinement."""

from __future__ import annotations

import pytest
import torch

from dyna_geom.geometry import invert_pose
from dyna_geom.nn import MotionNet
from dyna_geom.warping import warp

H, W = 64, 96
K = torch.tensor([[[50.0, 0, 47.5], [0, 50.0, 31.5], [0, 0, 1]]]).expand(2, 3, 3)


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    return MotionNet(18).eval()


def test_pose_shape_and_rigid(net):
    img_t, img_s = torch.rand(2, 3, H, W), torch.rand(2, 3, H, W)
    with torch.no_grad():
        T = net.pose(img_t, img_s)
        T_before = net.pose(img_t, img_s, source_before_target=True)
    assert T.shape == (2, 4, 4)
    R = T[:, :3, :3]
    torch.testing.assert_close(
        R @ R.transpose(1, 2), torch.eye(3).expand(2, 3, 3), atol=1e-5, rtol=0
    )
    torch.testing.assert_close(T[:, 3], torch.tensor([0.0, 0, 0, 1]).expand(2, 4))
    # source before target: the pair is fed in temporal order (I_s, I_t) and inverted
    with torch.no_grad():
        swapped = net.pose(img_s, img_t)
    torch.testing.assert_close(T_before, invert_pose(swapped), atol=1e-6, rtol=0)


def test_motion_field_zero_at_init(net):
    img_t, img_s = torch.rand(2, 3, H, W), torch.rand(2, 3, H, W)
    m = net.motion_field(img_t, img_s)
    assert m.shape == (2, 3, H, W)
    assert torch.equal(m, torch.zeros_like(m))
    m.sum().backward()  # the zero layer still receives a gradient
    assert net.motion_head.out[1].weight.grad.abs().sum() > 0


def test_refine_zero_iterations_is_rigid_warp(net):
    img_t, img_s = torch.rand(2, 3, H, W), torch.rand(2, 3, H, W)
    depth = torch.rand(2, 1, H, W) * 5 + 2
    T = torch.eye(4).expand(2, 4, 4).clone()
    T[:, 0, 3] = 0.1
    with torch.no_grad():
        motion, warped, valid = net.refine(img_t, img_s, depth, T, K, iterations=0)
        rigid, valid_rigid = warp(img_s, depth, T, K)
        motion2, warped2, _ = net.refine(img_t, img_s, depth, T, K, iterations=2)
    assert torch.equal(motion, torch.zeros(2, 3, H, W))
    assert torch.equal(warped, rigid) and torch.equal(valid, valid_rigid)
    # zero-initialised head: refinement keeps the rigid warp at init
    assert torch.equal(motion2, torch.zeros(2, 3, H, W))
    torch.testing.assert_close(warped2, rigid)


def test_refine_accumulates_motion():
    torch.manual_seed(0)
    net = MotionNet(18).eval()
    with torch.no_grad():
        net.motion_head.out[1].bias.fill_(1.0)  # constant Delta T = 0.01 m per iteration
    img = torch.rand(1, 3, H, W)
    depth = torch.full((1, 1, H, W), 4.0)
    with torch.no_grad():
        motion, warped, _ = net.refine(img, img, depth, torch.eye(4)[None], K[:1], iterations=3)
        expected, _ = warp(
            img, depth, torch.eye(4)[None], K[:1], motion=torch.full((1, 3, H, W), 0.03)
        )
    torch.testing.assert_close(motion, torch.full((1, 3, H, W), 0.03))
    torch.testing.assert_close(warped, expected)


def test_errors(net):
    with pytest.raises(ValueError, match="image_src"):
        net.pose(torch.rand(1, 3, H, W), torch.rand(1, 3, H, W + 32))
    with pytest.raises(ValueError, match="iterations"):
        net.refine(
            torch.rand(1, 3, H, W),
            torch.rand(1, 3, H, W),
            torch.ones(1, 1, H, W),
            torch.eye(4)[None],
            K[:1],
            -1,
        )


def test_init_translation_prior_sets_the_starting_ego_motion() -> None:
    import torch

    from dyna_geom.geometry import invert_pose
    from dyna_geom.nn import MotionNet

    torch.manual_seed(0)
    net = MotionNet(18, width=16, init_translation=(0.0, 0.0, -0.02))
    a, b = torch.rand(2, 3, 64, 96), torch.rand(2, 3, 64, 96)
    after = net.pose(a, b)  # source after the target: b_T_a, points come closer
    torch.testing.assert_close(after[:, 2, 3], torch.full((2,), -0.02), atol=2e-3, rtol=0)
    before = net.pose(b, a, source_before_target=True)  # the same pair, inverted
    torch.testing.assert_close(before, invert_pose(after), atol=1e-6, rtol=0)


def test_translation_scale_scales_only_the_translation() -> None:
    """The head's raw output is shared; rotation uses ``pose_scale`` and translation
    ``translation_scale``, and the init prior is in metres whatever the scale."""
    from dyna_geom.nn import PoseHead

    torch.manual_seed(0)
    feat = torch.rand(2, 64, 2, 3)
    one = PoseHead(64, scale=0.01)
    two = PoseHead(64, scale=0.01, translation_scale=0.3)
    two.load_state_dict(one.state_dict())
    (r1, t1), (r2, t2) = one(feat), two(feat)
    torch.testing.assert_close(r2, r1)
    torch.testing.assert_close(t2, t1 * 30.0)
    net = MotionNet(18, width=16, init_translation=(0.0, 0.0, -0.3), translation_scale=0.1)
    pose = net.pose(torch.rand(2, 3, 64, 96), torch.rand(2, 3, 64, 96))
    torch.testing.assert_close(pose[:, 2, 3], torch.full((2,), -0.3), atol=3e-2, rtol=0)
    with pytest.raises(ValueError, match="translation_scale"):
        PoseHead(64, translation_scale=0.0)


def test_depth_scaled_field_is_the_head_times_the_detached_depth():
    torch.manual_seed(0)
    metric = MotionNet(18, width=16).eval()
    scaled = MotionNet(18, width=16, field_scaling="depth").eval()
    scaled.load_state_dict(metric.state_dict())
    torch.nn.init.normal_(metric.motion_head.out[1].weight, std=0.1)
    scaled.load_state_dict(metric.state_dict())
    img_t, img_s = torch.rand(2, 3, H, W), torch.rand(2, 3, H, W)
    depth = (torch.rand(2, 1, H, W) * 5 + 2).requires_grad_(True)
    head = metric.motion_field(img_t, img_s)
    field = scaled.motion_field(img_t, img_s, depth)
    torch.testing.assert_close(field, head * depth.detach())
    assert head.abs().max() > 0
    field.sum().backward()
    assert depth.grad is None  # no gradient into the depth through the field's scale
    T = torch.eye(4).expand(2, 4, 4).clone()
    motion, _, _ = scaled.refine(img_t, img_s, depth.detach(), T, K, iterations=1)
    torch.testing.assert_close(motion, field.detach())
    with pytest.raises(ValueError, match="depth_tgt"):
        scaled.motion_field(img_t, img_s)
    with pytest.raises(ValueError, match="field_scaling"):
        MotionNet(18, field_scaling="inverse")
