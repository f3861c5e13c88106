"""Frame-consistent augmentation: geometry follows exactly, colour identical across frames."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dyna_geom.data.transforms import (
    FrameConsistentAugment,
    RandomWidthCrop,
    color_jitter_item,
    crop_item,
    hflip_item,
    resize_item,
    sample_jitter,
)
from dyna_geom.geometry import pose_from_axis_angle, project
from dyna_geom.warping import reproject, warp


def _item(seed: int = 0, h: int = 12, w: int = 20) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    pose = pose_from_axis_angle(
        torch.randn(2, 3, generator=g) * 0.05, torch.randn(2, 3, generator=g) * 0.2
    )
    return {
        "image": torch.rand(3, 3, h, w, generator=g),
        "K": torch.tensor([[15.0, 0.0, 8.3], [0.0, 14.0, 5.1], [0.0, 0.0, 1.0]]),
        "depth": 2.0 + torch.rand(1, h, w, generator=g) * 5,
        "dynamic_mask": (torch.rand(1, h, w, generator=g) > 0.7).float(),
        "instance": torch.randint(0, 4, (1, h, w), generator=g),
        "motion": torch.randn(2, 3, h, w, generator=g) * 0.1,
        "pose": pose,
    }


def test_flip_twice_is_identity_and_does_not_mutate():
    item = _item()
    copy = {k: v.clone() for k, v in item.items()}
    twice = hflip_item(hflip_item(item))
    for k in item:
        assert torch.equal(item[k], copy[k]), k  # input untouched
        torch.testing.assert_close(twice[k], item[k], rtol=0, atol=1e-6)


def test_flip_K_pin():
    """A point at pixel u in the original lands at W - 1 - u in the flipped image."""
    item = _item()
    flipped = hflip_item(item)
    X = torch.tensor([0.7, -0.3, 4.0]).view(1, 3, 1, 1)
    uv, _ = project(X, item["K"][None])
    uv_f, _ = project(X * torch.tensor([-1.0, 1.0, 1.0]).view(1, 3, 1, 1), flipped["K"][None])
    assert uv_f[0, 0].item() == pytest.approx(20 - 1 - uv[0, 0].item(), abs=1e-5)
    assert uv_f[0, 1].item() == pytest.approx(uv[0, 1].item(), abs=1e-5)


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 1000))
def test_warp_commutes_with_flip(seed):
    """warp(flip(item)) == flip(warp(item)): poses (F T F), K and motion (x negated) follow."""
    item = _item(seed)
    flipped = hflip_item(item)
    for j in range(2):
        out, valid = warp(item["image"][1 + j][None], item["depth"][None], item["pose"][j][None],
                          item["K"][None], item["motion"][j][None])  # fmt: skip
        out_f, valid_f = warp(flipped["image"][1 + j][None], flipped["depth"][None], flipped["pose"][j][None],
                              flipped["K"][None], flipped["motion"][j][None])  # fmt: skip
        inside = valid & valid_f.flip(-1)
        torch.testing.assert_close(out_f.flip(-1)[inside.expand_as(out)], out[inside.expand_as(out)],
                                   rtol=0, atol=2e-4)  # fmt: skip
        assert (valid != valid_f.flip(-1)).float().mean() < 0.02  # only at the image border


def test_resize_intrinsics_follow():
    item = _item(h=12, w=20)
    small = resize_item(item, 6, 10)
    assert small["image"].shape == (3, 3, 6, 10) and small["motion"].shape == (2, 3, 6, 10)
    assert small["instance"].dtype == item["instance"].dtype
    X = torch.tensor([0.5, 0.2, 3.0]).view(1, 3, 1, 1)
    uv, _ = project(X, item["K"][None])
    uv_s, _ = project(X, small["K"][None])
    # integer-pixel-centre rule: u' = (u + 0.5) s - 0.5
    torch.testing.assert_close(uv_s[0, :, 0, 0], (uv[0, :, 0, 0] + 0.5) * 0.5 - 0.5)
    assert torch.equal(small["pose"], item["pose"])
    with pytest.raises(ValueError, match="height and width"):
        resize_item(item, 0, 4)


def test_color_jitter_identical_across_frames():
    item = _item()
    item["image"][1] = item["image"][0]  # two identical frames must stay identical
    params = sample_jitter(0.4, 0.4, 0.4, 0.1, generator=torch.Generator().manual_seed(3))
    out = color_jitter_item(item, params)
    assert torch.equal(out["image"][0], out["image"][1])
    assert not torch.allclose(out["image"][0], item["image"][0])
    assert 0.0 <= out["image"].min() and out["image"].max() <= 1.0
    # one per-pixel colour map: the same input colour gives the same output colour in any frame
    item["image"][2, :, 0, 0] = item["image"][0, :, 5, 7]
    out = color_jitter_item(item, params)
    torch.testing.assert_close(out["image"][2, :, 0, 0], out["image"][0, :, 5, 7])
    for k in ("K", "pose", "depth", "motion"):
        assert torch.equal(out[k], item[k])


def test_augment_module_and_errors():
    aug = FrameConsistentAugment(flip_prob=1.0, jitter_prob=1.0)
    assert "flip_prob=1.0" in repr(aug)
    out = aug(_item(), generator=torch.Generator().manual_seed(0))
    assert out["image"].shape == (3, 3, 12, 20)
    with pytest.raises(ValueError, match="flip_prob"):
        FrameConsistentAugment(flip_prob=2.0)
    with pytest.raises(ValueError, match=r"item\['image'\]"):
        hflip_item({"image": torch.rand(3, 12, 20), "K": torch.eye(3)})


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 1000), st.integers(0, 8))
def test_crop_commutes_with_warp(seed, left):
    """warp(crop(item)) == crop(warp(item)) where the crop's source samples stay inside it; a
    point's pixel moves by ``-left``."""
    item = _item(seed)
    cropped = crop_item(item, left, 12)
    X = torch.tensor([0.7, -0.3, 4.0]).view(1, 3, 1, 1)
    uv, _ = project(X, item["K"][None])
    uv_c, _ = project(X, cropped["K"][None])
    torch.testing.assert_close(uv_c, uv - torch.tensor([float(left), 0.0]).view(1, 2, 1, 1))
    for j in range(2):
        args = (item["pose"][j][None], item["K"][None], item["motion"][j][None])
        out, valid = warp(item["image"][1 + j][None], item["depth"][None], *args)
        out_c, valid_c = warp(cropped["image"][1 + j][None], cropped["depth"][None],
                              cropped["pose"][j][None], cropped["K"][None],
                              cropped["motion"][j][None])  # fmt: skip
        uv_src, _ = reproject(cropped["depth"][None], *((cropped["pose"][j][None],
                              cropped["K"][None], cropped["motion"][j][None])))  # fmt: skip
        inner = (uv_src[:, :1] >= 1) & (uv_src[:, :1] <= 10)  # whole bilinear cells in the crop
        both = (valid[..., left : left + 12] & valid_c & inner).expand_as(out_c)
        assert both.any()
        torch.testing.assert_close(out_c[both], out[..., left : left + 12][both], rtol=0, atol=1e-5)
    assert item["image"].shape[-1] == 20  # input untouched


def test_random_width_crop_keeps_every_key_in_step():
    torch.manual_seed(0)
    ds = RandomWidthCrop([_item(0)], 8)
    lefts = set()
    for _ in range(20):
        out = ds[0]
        assert out["image"].shape[-1] == out["depth"].shape[-1] == out["motion"].shape[-1] == 8
        left = 8.3 - float(out["K"][0, 2])
        full = _item(0)["image"][..., round(left) : round(left) + 8]
        assert torch.equal(out["image"], full)
        lefts.add(round(left))
    assert len(ds) == 1 and len(lefts) > 3
    with pytest.raises(ValueError, match="width"):
        RandomWidthCrop([_item(0)], 0)
    with pytest.raises(ValueError, match="left"):
        crop_item(_item(0), 15, 8)
