"""SyntheticScenes: determinism, splits, ground-truth consistency with dyna_geom.warping, statistics."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dyna_geom.data import SyntheticScenes, source_visibility
from dyna_geom.data.synthetic import (
    COMOVING,
    CROSSING,
    ONCOMING,
    SPLIT_OFFSETS,
    synthetic_intrinsics,
)
from dyna_geom.data.transforms import hflip_item
from dyna_geom.geometry import backproject, transform_points
from dyna_geom.warping import warp


@pytest.fixture(scope="module")
def val_items():
    ds = SyntheticScenes("val", length=6, return_source_depth=True)
    return [ds[i] for i in range(len(ds))]


def test_item_format_and_intrinsics():
    ds = SyntheticScenes("train", height=64, width=192, frame_ids=(0, -1, 1, 2), length=3)
    it = ds[1]
    assert it["image"].shape == (4, 3, 64, 192) and it["image"].dtype == torch.float32
    assert 0.0 <= it["image"].min() and it["image"].max() <= 1.0
    assert it["depth"].shape == (1, 64, 192)
    assert it["dynamic_mask"].shape == (1, 64, 192)
    assert it["instance"].shape == (1, 64, 192) and it["instance"].dtype == torch.int64
    assert it["motion"].shape == (3, 3, 64, 192)
    assert it["pose"].shape == (3, 4, 4)
    # KITTI-like normalised intrinsics, centred under the integer-pixel-centre rule
    K = it["K"]
    assert K[0, 0].item() == pytest.approx(0.58 * 192) and K[1, 1].item() == pytest.approx(
        1.92 * 64
    )
    assert K[0, 2].item() == pytest.approx(95.5) and K[1, 2].item() == pytest.approx(31.5)
    # sky has no depth, everything else is positive
    assert (
        (it["depth"] >= 0).all()
        and (it["depth"] == 0).any()
        and (it["depth"] > 0).mean(dtype=torch.float32) > 0.4
    )
    # motion is zero exactly off the dynamic pixels
    static = it["dynamic_mask"][0] == 0
    assert (it["motion"][:, :, static] == 0).all()


def test_determinism_and_cache():
    a = SyntheticScenes("val", length=3, seed=7)[2]
    b = SyntheticScenes("val", length=3, seed=7, cache=True)
    b0 = b[2]
    b1 = b[2]  # from the cache
    for k in a:
        assert torch.equal(a[k], b0[k]), k
        assert torch.equal(a[k], b1[k]), k
    c = SyntheticScenes("val", length=3, seed=8)[2]
    assert not torch.equal(a["image"], c["image"])


def test_splits_disjoint():
    ids = {s: {SyntheticScenes(s, length=n).scene_id(i) for i in range(n)} for s, n in
           (("train", 2000), ("val", 100), ("test", 200))}  # fmt: skip
    assert (
        not (ids["train"] & ids["val"])
        and not (ids["train"] & ids["test"])
        and not (ids["val"] & ids["test"])
    )
    assert min(ids["test"]) == SPLIT_OFFSETS["test"]
    # different splits give different worlds for the same index
    assert not torch.equal(
        SyntheticScenes("train", length=1)[0]["image"],
        SyntheticScenes("test", length=1)[0]["image"],
    )
    assert len(SyntheticScenes("test")) == 200 and len(SyntheticScenes("train")) == 2000


def test_pose_and_motion_match_scene_definition():
    """X_s = R X_t + t + T_res for a dynamic pixel, computed from the scene's world description."""
    ds = SyntheticScenes("val", length=4)
    for i in range(4):
        it, scene = ds[i], ds.scene(i)
        dyn = torch.nonzero(it["dynamic_mask"][0])
        if len(dyn) == 0:
            continue
        v, u = dyn[len(dyn) // 2].tolist()
        box = int(it["instance"][0, v, u]) - 1
        points_tgt = backproject(it["depth"][None], it["K"][None])[0, :, v, u]
        world_t = scene.world_T_cam(0) @ np.r_[points_tgt.double().numpy(), 1.0]
        for j, s in enumerate(ds.frame_ids[1:]):
            world_s = world_t[:3] + s * scene.box_vel[box]  # the object moved
            want = (np.linalg.inv(scene.world_T_cam(s)) @ np.r_[world_s, 1.0])[:3]
            got = transform_points(it["pose"][j][None].double(), points_tgt.double().view(1, 1, 3))[
                0, 0
            ]
            got = got + it["motion"][j, :, v, u].double()
            np.testing.assert_allclose(got.numpy(), want, rtol=1e-4, atol=2e-4)
        return
    pytest.fail("no dynamic pixel in 4 items")


def _photometric(item, j, with_motion=True):
    img_t, img_s = item["image"][0][None], item["image"][1 + j][None]
    depth, pose, K = item["depth"][None], item["pose"][j][None], item["K"][None]
    motion = item["motion"][j][None]
    warped, valid = warp(img_s, depth, pose, K, motion if with_motion else None)
    visible = source_visibility(depth, item["depth_src"][j][None], pose, K, motion) & valid
    err = (warped - img_t).abs().mean(dim=1, keepdim=True)
    return err[0, 0], visible[0, 0]


def test_self_check_warp_with_true_geometry(val_items):
    """Warping I_s into I_t with the true depth, pose and motion reproduces I_t on visible pixels;
    dropping the motion leaves a large error on exactly the dynamic pixels."""
    n_dyn_checked = 0
    for it in val_items:
        dynamic = it["dynamic_mask"][0].bool()
        for j in range(2):
            err, visible = _photometric(it, j)
            err0, _ = _photometric(it, j, with_motion=False)
            assert visible.float().mean() > 0.2
            # near zero: 8-bit quantisation, bilinear resampling and mip-level change of a
            # textured surface seen from 0.3-1.5 m further away
            assert err[visible].mean() < 0.012, err[visible].mean()
            assert err[visible].median() < 0.005
            # off the dynamic pixels, the motion changes nothing at all
            assert torch.equal(err[~dynamic], err0[~dynamic])
            dv = dynamic & visible
            if dv.sum() > 50:
                n_dyn_checked += 1
                assert err0[dv].mean() > 3 * err[dv].mean() and err0[dv].mean() > 0.01
    assert n_dyn_checked >= 4


def test_self_check_survives_flip(val_items):
    it = hflip_item(val_items[0])
    assert torch.equal(hflip_item(it)["image"], val_items[0]["image"])
    for j in range(2):
        err, visible = _photometric(it, j)
        assert visible.float().mean() > 0.2 and err[visible].mean() < 0.012


def test_statistics():
    """The benchmark stays meaningful: enough dynamic pixels, co-moving objects, depth range."""
    ds = SyntheticScenes("val", length=100, frame_ids=(0,))
    shares, depth_min, depth_max, kinds = [], np.inf, 0.0, []
    for i in range(len(ds)):
        it = ds[i]
        shares.append(it["dynamic_mask"].mean().item())
        d = it["depth"][it["depth"] > 0]
        depth_min, depth_max = min(depth_min, d.min().item()), max(depth_max, d.max().item())
        kinds.extend(ds.scene(i).kind.tolist())
    shares = np.asarray(shares)
    assert 0.03 <= shares.mean() <= 0.25, shares.mean()
    assert (shares > 0).mean() >= 0.9
    moving = np.isin(kinds, [ONCOMING, CROSSING, COMOVING])
    comoving_share = np.mean(np.asarray(kinds)[moving] == COMOVING)
    assert 0.25 <= comoving_share <= 0.55, comoving_share
    for kind in (ONCOMING, CROSSING, COMOVING):
        assert kind in kinds
    assert 1.0 <= depth_min <= 4.0 and 45.0 <= depth_max <= 80.0, (depth_min, depth_max)


def test_errors():
    with pytest.raises(ValueError, match="split"):
        SyntheticScenes("trainval")
    with pytest.raises(ValueError, match="frame_ids"):
        SyntheticScenes("val", frame_ids=(-1, 0))
    with pytest.raises(ValueError, match="height and width"):
        SyntheticScenes("val", height=0)
    with pytest.raises(IndexError):
        SyntheticScenes("val", length=2)[2]


def test_intrinsics_helper():
    K = synthetic_intrinsics(96, 320)
    assert K[0, 2] == 159.5 and K[1, 2] == 47.5


def test_augment_changes_consistently():
    ds = SyntheticScenes("val", length=1, augment=True)
    torch.manual_seed(0)
    items = [ds[0] for _ in range(6)]
    base = SyntheticScenes("val", length=1)[0]
    flipped = [torch.equal(it["pose"], hflip_item(base)["pose"]) for it in items]
    same = [torch.equal(it["pose"], base["pose"]) for it in items]
    assert any(flipped) and any(same)
    assert all(f != s for f, s in zip(flipped, same, strict=True))


def test_dataloader_batches():
    loader = torch.utils.data.DataLoader(
        SyntheticScenes("val", height=32, width=64, length=4), batch_size=2
    )
    batch = next(iter(loader))
    assert batch["image"].shape == (2, 3, 3, 32, 64) and batch["K"].shape == (2, 3, 3)
    assert batch["motion"].shape == (2, 2, 3, 32, 64) and batch["pose"].shape == (2, 2, 4, 4)
    assert batch["frame_valid"].all()
