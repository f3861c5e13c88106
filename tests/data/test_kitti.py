"""KITTIRaw on a 2-drive fixture written in the exact KITTI raw formats."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from dyna_geom.data import KITTIRaw, generate_depth_map, load_gt_depths, read_calib_file
from dyna_geom.data.export_gt_depth import main as export_main
from dyna_geom.data.kitti import export_gt_depth

H0, W0 = 30, 80  # native size of the fixture images
DATE = "2011_09_26"
DRIVES = {"2011_09_26_drive_0001_sync": 4, "2011_09_26_drive_0002_sync": 3}
# P_rect_02 in KITTI's real layout: K | K t (a non-zero fourth column)
FX, FY, CX, CY, TX, TY, TZ = 60.0, 58.0, 39.2, 14.6, 2.5, 0.2, 0.01
P2 = np.array([[FX, 0, CX, TX], [0, FY, CY, TY], [0, 0, 1, TZ]])
P3 = np.array([[FX, 0, CX + 1.0, -20.0], [0, FY, CY, TY], [0, 0, 1, TZ]])
a = 0.01
R_RECT = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
R_VELO = np.array(
    [[0.0, -1, 0], [0, 0, -1], [1, 0, 0]]
)  # velo (fwd, left, up) -> cam (right, down, fwd)
T_VELO = np.array([0.02, -0.08, -0.27])


def _fmt(m: np.ndarray) -> str:
    return " ".join(f"{v:.12e}" for v in np.asarray(m, np.float64).ravel())


def _write_calib(d: Path, drop: str | None = None) -> None:
    c2c = {
        "S_02": _fmt([W0, H0]), "K_02": _fmt(P2[:, :3]), "D_02": _fmt(np.zeros(5)),
        "R_02": _fmt(np.eye(3)), "T_02": _fmt([0.06, 0, 0]), "S_rect_02": _fmt([W0, H0]),
        "R_rect_00": _fmt(R_RECT), "R_rect_02": _fmt(np.eye(3)), "P_rect_00": _fmt(P2),
        "P_rect_02": _fmt(P2), "S_rect_03": _fmt([W0, H0]), "P_rect_03": _fmt(P3),
    }  # fmt: skip
    lines = ["calib_time: 09-Jan-2012 13:57:47", "corner_dist: 9.950000e-02"]
    lines += [f"{k}: {v}" for k, v in c2c.items() if k != drop]
    (d / "calib_cam_to_cam.txt").write_text("\n".join(lines) + "\n")
    (d / "calib_velo_to_cam.txt").write_text(
        f"calib_time: 15-Mar-2012 11:37:16\nR: {_fmt(R_VELO)}\nT: {_fmt(T_VELO)}\n"
        "delta_f: 0.000000e+00 0.000000e+00\ndelta_c: 0.000000e+00 0.000000e+00\n"
    )


def _velo_point(u: float, v: float, depth: float) -> np.ndarray:
    """The velodyne point whose projection through P2 R_rect [R|T] is (u, v) with depth ``depth``."""
    z = depth - TZ  # third row of P2 X = Z + TZ
    x = (u * depth - CX * z - TX) / FX
    y = (v * depth - CY * z - TY) / FY
    cam0 = R_RECT.T @ np.array([x, y, z])
    return R_VELO.T @ (cam0 - T_VELO)


# (u, v) continuous projections, depth; standard GT pixel = round(.) - 1
KNOWN = [((10.3, 5.2), 12.5), ((40.0 + 0.4, 20.0 - 0.3), 7.25), ((70.6, 25.4), 33.0)]
COLLIDE = ((30.1, 10.1), 9.0), ((29.8, 9.9), 6.0)  # same pixel (29, 9): the nearest (6 m) wins


def _colour(drive_no: int, frame: int, side: str) -> tuple[int, int, int]:
    return (10 * frame + 3, 40 * drive_no + (100 if side == "r" else 0), 77)


@pytest.fixture(scope="module")
def kitti_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("kitti")
    date = root / DATE
    date.mkdir()
    _write_calib(date)
    for drive_no, (drive, n) in enumerate(DRIVES.items()):
        for side, cam in (("l", "image_02"), ("r", "image_03")):
            (date / drive / cam / "data").mkdir(parents=True)
            for f in range(n):
                img = np.zeros((H0, W0, 3), np.uint8)
                img[:] = _colour(drive_no, f, side)[::-1]  # BGR on disk
                cv2.imwrite(str(date / drive / cam / "data" / f"{f:010d}.png"), img)
        velo = date / drive / "velodyne_points" / "data"
        velo.mkdir(parents=True)
        gt = date / drive / "proj_depth" / "groundtruth" / "image_02"
        gt.mkdir(parents=True)
        for f in range(n):
            pts = [_velo_point(*uv, d) for uv, d in KNOWN + list(COLLIDE)]
            pts.append(np.array([-5.0, 1.0, 0.0]))  # behind the velodyne: dropped
            pts.append(_velo_point(200.0, 10.0, 5.0))  # outside the image: dropped
            arr = np.concatenate([np.asarray(pts), np.full((len(pts), 1), 0.5)], axis=1)
            arr.astype("<f4").tofile(velo / f"{f:010d}.bin")
            improved = np.zeros((H0, W0), np.uint16)
            improved[3, 4] = int(round(17.5 * 256))
            improved[20, 60] = int(round(2.25 * 256))
            cv2.imwrite(str(gt / f"{f:010d}.png"), improved)
    return root


def _split(tmp_path: Path, lines: list[str], name: str = "split.txt") -> Path:
    p = tmp_path / name
    p.write_text("\n".join(lines) + "\n")
    return p


D1, D2 = (f"{DATE}/{d}" for d in DRIVES)


def test_calib_reader(kitti_root):
    calib = read_calib_file(kitti_root / DATE / "calib_cam_to_cam.txt")
    np.testing.assert_allclose(calib["P_rect_02"].reshape(3, 4), P2)
    assert "calib_time" not in calib


def test_generate_depth_map_known_points(kitti_root):
    depth = generate_depth_map(
        kitti_root / DATE, kitti_root / D1 / "velodyne_points/data/0000000000.bin"
    )
    assert depth.shape == (H0, W0) and depth.dtype == np.float32
    for (u, v), d in KNOWN:
        assert depth[round(v) - 1, round(u) - 1] == pytest.approx(d, rel=1e-5)
    assert depth[9, 29] == pytest.approx(6.0, rel=1e-5)
    assert (depth > 0).sum() == len(KNOWN) + 1
    exact = generate_depth_map(kitti_root / DATE, kitti_root / D1 / "velodyne_points/data/0000000000.bin",
                               legacy_offset=False)  # fmt: skip
    (u, v), d = KNOWN[0]
    assert exact[round(v), round(u)] == pytest.approx(d, rel=1e-5)


def test_intrinsics_and_frame_order(kitti_root, tmp_path):
    split = _split(tmp_path, [f"{D1} 1 l", f"{D2} 1 r", f"{D1} 2 l"])
    ds = KITTIRaw(kitti_root, split, height=15, width=40, frame_ids=(0, -1, 1))
    assert len(ds) == 3 and ds.missing["lines_skipped"] == 0
    it = ds[0]
    assert it["image"].shape == (3, 3, 15, 40)
    sx, sy = 40 / W0, 15 / H0
    want = torch.tensor(
        [[FX * sx, 0, (CX + 0.5) * sx - 0.5], [0, FY * sy, (CY + 0.5) * sy - 0.5], [0, 0, 1]]
    )
    torch.testing.assert_close(it["K"], want.float())
    for k, f in enumerate((1, 0, 2)):  # frame_ids (0, -1, 1) around frame 1
        got = (it["image"][k, :, 7, 20] * 255).round().tolist()
        assert got == list(_colour(0, f, "l")), (k, got)
    r = ds[1]  # right camera of drive 2: image_03 and P_rect_03
    assert (r["image"][0, :, 0, 0] * 255).round().tolist() == list(_colour(1, 1, "r"))
    assert r["K"][0, 2].item() == pytest.approx((CX + 1.0 + 0.5) * sx - 0.5)
    assert it["frame_valid"].all()


def test_gt_velodyne_and_improved(kitti_root, tmp_path):
    split = _split(tmp_path, [f"{D1} 1 l"])
    native = KITTIRaw(kitti_root, split, frame_ids=(0,), gt="velodyne", native_gt=True)[0]["depth"]
    (u, v), d = KNOWN[1]
    assert native.shape == (1, H0, W0)
    assert native[0, round(v) - 1, round(u) - 1].item() == pytest.approx(d, rel=1e-5)
    # at the item resolution: sparse points move to their pixel, no interpolation
    small = KITTIRaw(kitti_root, split, height=15, width=40, frame_ids=(0,), gt="velodyne")[0][
        "depth"
    ]
    assert small.shape == (1, 15, 40)
    vv, uu = round((round(v) - 1 + 0.5) * 0.5 - 0.5), round((round(u) - 1 + 0.5) * 0.5 - 0.5)
    assert small[0, vv, uu].item() == pytest.approx(d, rel=1e-5)
    assert set(np.unique(small[small > 0].numpy()).round(3)) <= {
        round(x, 3) for x in (12.5, 7.25, 33.0, 6.0)
    }
    improved = KITTIRaw(kitti_root, split, frame_ids=(0,), gt="improved", native_gt=True)[0][
        "depth"
    ]
    assert improved[0, 3, 4].item() == pytest.approx(17.5) and improved[
        0, 20, 60
    ].item() == pytest.approx(2.25)
    assert (improved > 0).sum() == 2


def test_missing_frame_policies(kitti_root, tmp_path, caplog):
    lines = [f"{D1} 0 l", f"{D1} 1 l", f"{D1} 3 l", f"{D2} 0 l", f"{D2} 1 l"]
    split = _split(tmp_path, lines)
    with caplog.at_level(logging.WARNING, logger="dyna_geom.data"):
        skip = KITTIRaw(kitti_root, split, height=15, width=40, missing_frame_policy="skip")
    assert len(skip) == 2 and skip.missing["lines_skipped"] == 3
    assert "3 split lines skipped" in caplog.text
    rep = KITTIRaw(kitti_root, split, height=15, width=40, missing_frame_policy="repeat")
    assert (
        len(rep) == 5 and rep.missing["frames_repeated"] == 3 and rep.missing["lines_skipped"] == 0
    )
    it = rep[0]  # frame 0 of drive 1: -1 missing, stood in by the target, flagged
    assert it["frame_valid"].tolist() == [True, False, True]
    assert torch.equal(it["image"][1], it["image"][0]) and not torch.equal(
        it["image"][2], it["image"][0]
    )
    with pytest.raises(
        ValueError, match=r"split.txt line 1: missing neighbour frame -1.*drive_0001_sync"
    ):
        KITTIRaw(kitti_root, split, missing_frame_policy="error")
    with pytest.raises(ValueError, match=r"line 1: missing neighbour frame \+1.*0000000004.png"):
        KITTIRaw(
            kitti_root, _split(tmp_path, [f"{D1} 3 l"], "end.txt"), missing_frame_policy="error"
        )
    with pytest.raises(ValueError, match="missing_frame_policy"):
        KITTIRaw(kitti_root, split, missing_frame_policy="black")


def _copy_tree(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_bad_data_errors_name_the_file(kitti_root, tmp_path):
    # a split line whose folder does not exist
    with pytest.raises(ValueError, match="2011_09_26_drive_0099_sync"):
        KITTIRaw(kitti_root, _split(tmp_path, [f"{DATE}/2011_09_26_drive_0099_sync 1 l"], "a.txt"))
    # a split line whose frame does not exist
    with pytest.raises(ValueError, match="0000000042.png"):
        KITTIRaw(kitti_root, _split(tmp_path, [f"{D1} 42 l"], "b.txt"))
    # malformed split line
    with pytest.raises(ValueError, match=r"c.txt line 2"):
        KITTIRaw(kitti_root, _split(tmp_path, [f"{D1} 1 l", f"{D1} one l"], "c.txt"))
    root = _copy_tree(kitti_root, tmp_path / "bad")
    # an unreadable PNG (garbage bytes), found at construction
    bad_png = root / D1 / "image_02/data/0000000002.png"
    bad_png.write_bytes(b"not a png at all, just text")
    with pytest.raises(ValueError, match="0000000002.png"):
        KITTIRaw(root, _split(tmp_path, [f"{D1} 1 l"], "d.txt"))
    # calibration without P_rect_02
    _write_calib(root / DATE, drop="P_rect_02")
    with pytest.raises(ValueError, match=r"calib_cam_to_cam.txt.*P_rect_02"):
        KITTIRaw(root, _split(tmp_path, [f"{D2} 1 l"], "e.txt"))
    _write_calib(root / DATE)
    # missing velodyne file when GT is asked for
    (root / D2 / "velodyne_points/data/0000000001.bin").unlink()
    with pytest.raises(ValueError, match="0000000001.bin"):
        KITTIRaw(root, _split(tmp_path, [f"{D2} 1 l"], "f.txt"), gt="velodyne")
    with pytest.raises(ValueError, match="root folder"):
        KITTIRaw(tmp_path / "nowhere", _split(tmp_path, [f"{D2} 1 l"], "g.txt"))


def test_export_gt_depth_roundtrip(kitti_root, tmp_path):
    split = _split(tmp_path, [f"{D1} 0 l", f"{D2} 2 l"])
    out = tmp_path / "gt_depths.npz"
    assert export_gt_depth(kitti_root, split, out) == 2
    with np.load(out, allow_pickle=False) as f:  # object-free
        assert all(f[k].dtype != object for k in f.files)
    maps = load_gt_depths(out)
    ref = generate_depth_map(
        kitti_root / DATE, kitti_root / D2 / "velodyne_points/data/0000000002.bin"
    )
    assert len(maps) == 2 and np.array_equal(maps[1], ref)
    out2 = tmp_path / "improved.npz"
    assert export_main(["--data_path", str(kitti_root), "--split_file", str(split), "--output", str(out2),
                        "--gt", "improved"]) == 0  # fmt: skip
    assert load_gt_depths(out2)[0][3, 4] == pytest.approx(17.5)


def test_augment_flips_gt_with_image(kitti_root, tmp_path):
    split = _split(tmp_path, [f"{D1} 1 l"])
    ds = KITTIRaw(kitti_root, split, height=15, width=40, gt="velodyne", augment=True)
    plain = KITTIRaw(kitti_root, split, height=15, width=40, gt="velodyne")[0]
    torch.manual_seed(1)
    seen = set()
    for _ in range(8):
        it = ds[0]
        flipped = not torch.equal(it["depth"], plain["depth"])
        seen.add(flipped)
        if flipped:
            assert torch.equal(it["depth"], plain["depth"].flip(-1))
            assert it["K"][0, 2].item() == pytest.approx(39 - plain["K"][0, 2].item())
    assert seen == {True, False}
