"""CityscapesSequences on a one-city fixture written in the exact Cityscapes formats."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from dyna_geom.data import CityscapesSequences, disparity_to_depth, read_camera_json

H0, W0 = 32, 64  # native size; the ego-car crop keeps the top 24 rows
CROP = H0 * 3 // 4
CAM = {"fx": 70.0, "fy": 71.0, "u0": 31.7, "v0": 15.2, "baseline": 0.209313}
CITY = "aachen"
FRAMES = {"000000": range(15, 20), "000001": range(17, 20)}  # frame 19 is the annotated one


def _colour(seq: str, frame: int) -> tuple[int, int, int]:
    return (5 * frame, 100 + int(seq), 60)


@pytest.fixture(scope="module")
def cs_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("cityscapes")
    img_dir = root / "leftImg8bit_sequence" / "test" / CITY
    cam_dir = root / "camera" / "test" / CITY
    disp_dir = root / "disparity" / "test" / CITY
    for d in (img_dir, cam_dir, disp_dir):
        d.mkdir(parents=True)
    for seq, frames in FRAMES.items():
        for f in frames:
            img = np.zeros((H0, W0, 3), np.uint8)
            img[:CROP] = _colour(seq, f)[::-1]
            img[CROP:] = (255, 0, 255)  # the ego car: must be cropped away
            cv2.imwrite(str(img_dir / f"{CITY}_{seq}_{f:06d}_leftImg8bit.png"), img)
        name = f"{CITY}_{seq}_000019"
        cam = {
            "extrinsic": {"baseline": CAM["baseline"], "pitch": 0.038, "roll": 0.0, "x": 1.7,
                          "y": 0.026, "yaw": -0.0195, "z": 1.18},
            "intrinsic": {k: CAM[k] for k in ("fx", "fy", "u0", "v0")},
        }  # fmt: skip
        (cam_dir / f"{name}_camera.json").write_text(json.dumps(cam))
        disp = np.zeros((H0, W0), np.uint16)
        disp[4, 10] = 1 + 256 * 10  # disparity 10 px
        disp[12, 50] = 1 + 128  # disparity 0.5 px
        disp[5, 5] = 1  # disparity 0: invalid
        disp[28, 30] = 1 + 256 * 4  # on the ego car: cropped away
        cv2.imwrite(str(disp_dir / f"{name}_disparity.png"), disp)
    return root


def test_camera_json_and_disparity(cs_root):
    cam = read_camera_json(cs_root / "camera/test" / CITY / f"{CITY}_000000_000019_camera.json")
    assert cam == pytest.approx(CAM)
    depth = disparity_to_depth(np.array([[0, 1, 257, 2561]], np.uint16), CAM["baseline"], CAM["fx"])
    np.testing.assert_allclose(
        depth[0], [0, 0, CAM["baseline"] * CAM["fx"], CAM["baseline"] * CAM["fx"] / 10], rtol=1e-6
    )


def test_crop_intrinsics_and_context_frame(cs_root):
    ds = CityscapesSequences(cs_root, "test", height=12, width=32)  # frame_ids (0, -2)
    # sequence 000000 frames 17..19 have a t-2 frame; 15, 16 do not; 000001: only 19
    assert len(ds) == 4 and ds.missing["lines_skipped"] == 4
    it = ds[[s["name"] for s in ds.samples].index(f"{CITY}_000000_000019")]
    assert it["image"].shape == (2, 3, 12, 32)
    assert (it["image"][0, :, 6, 16] * 255).round().tolist() == list(_colour("000000", 19))
    assert (it["image"][1, :, 6, 16] * 255).round().tolist() == list(_colour("000000", 17))
    # the ego car (magenta, bottom 25 %) is gone
    assert not ((it["image"][:, 0] > 0.9) & (it["image"][:, 2] > 0.9)).any()
    # intrinsics of the cropped image (rows / (0.75 H)), scaled exactly to the item size
    sx, sy = 32 / W0, 12 / CROP
    want = torch.tensor([[CAM["fx"] * sx, 0, (CAM["u0"] + 0.5) * sx - 0.5],
                         [0, CAM["fy"] * sy, (CAM["v0"] + 0.5) * sy - 0.5], [0, 0, 1]])  # fmt: skip
    torch.testing.assert_close(it["K"], want.float())
    # manydepth's normalised form, K_norm = [fx/W, u0/W; fy/(0.75 H), v0/(0.75 H)], agrees
    assert it["K"][1, 1].item() == pytest.approx(CAM["fy"] / (0.75 * H0) * 12)


def test_gt_depth_from_disparity(cs_root):
    ds = CityscapesSequences(cs_root, "test", height=CROP, width=W0, gt="disparity")
    assert [s["name"] for s in ds.samples] == [f"{CITY}_000000_000019", f"{CITY}_000001_000019"]
    depth = ds[0]["depth"]
    assert depth.shape == (1, CROP, W0)
    bf = CAM["baseline"] * CAM["fx"]
    assert depth[0, 4, 10].item() == pytest.approx(bf / 10, rel=1e-6)
    assert depth[0, 12, 50].item() == pytest.approx(bf / 0.5, rel=1e-6)
    assert depth[0, 5, 5].item() == 0.0 and (depth > 0).sum() == 2
    small = CityscapesSequences(cs_root, "test", height=12, width=32, gt="disparity")[0]["depth"]
    assert small[0, 2, 5].item() == pytest.approx(bf / 10, rel=1e-6)


def test_split_file_and_policies(cs_root, tmp_path):
    split = tmp_path / "test_files.txt"
    split.write_text(f"{CITY} {CITY}_000000_000015\n{CITY}_000000_000018\n")
    rep = CityscapesSequences(cs_root, split, height=12, width=32, missing_frame_policy="repeat")
    assert len(rep) == 2 and rep.missing["frames_repeated"] == 1
    assert rep[0]["frame_valid"].tolist() == [True, False]
    with pytest.raises(ValueError, match="000013_leftImg8bit.png"):
        CityscapesSequences(cs_root, split, missing_frame_policy="error")
    bad = tmp_path / "bad.txt"
    bad.write_text(f"{CITY}_000000_000099\n")
    with pytest.raises(ValueError, match="000099_leftImg8bit.png"):
        CityscapesSequences(cs_root, bad)
    bad.write_text("aachen-000000\n")
    with pytest.raises(ValueError, match="bad.txt line 1"):
        CityscapesSequences(cs_root, bad)


def test_bad_camera_json(cs_root, tmp_path):
    import shutil

    root = tmp_path / "cs"
    shutil.copytree(cs_root, root)
    path = root / "camera/test" / CITY / f"{CITY}_000001_000019_camera.json"
    path.write_text(json.dumps({"intrinsic": {"fx": 1.0}}))
    with pytest.raises(ValueError, match="000001_000019_camera.json"):
        CityscapesSequences(root, "test", gt="disparity")
    png = root / "leftImg8bit_sequence/test" / CITY / f"{CITY}_000000_000017_leftImg8bit.png"
    png.write_bytes(b"\x89PNG broken")
    with pytest.raises(ValueError, match="000000_000017_leftImg8bit.png"):
        CityscapesSequences(root, "test")
