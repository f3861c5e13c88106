"""KITTI raw: the loader, the calibration reader and the Eigen ground-truth export.

On-disk layout (the KITTI raw download, unchanged)::

    <root>/<date>/calib_cam_to_cam.txt         P_rect_02, P_rect_03, R_rect_00, S_rect_02, ...
    <root>/<date>/calib_velo_to_cam.txt        R (9 values), T (3 values)
    <root>/<date>/<drive>_sync/image_02/data/%010d.png      left colour camera  (side "l")
    <root>/<date>/<drive>_sync/image_03/data/%010d.png      right colour camera (side "r")
    <root>/<date>/<drive>_sync/velodyne_points/data/%010d.bin   float32 x, y, z, reflectance
    <gt_root>/<date>/<drive>_sync/proj_depth/groundtruth/image_02/%010d.png  improved GT (uint16/256)

Split files hold one frame per line, ``folder frame side`` (monodepth2's format), e.g.
``2011_09_26/2011_09_26_drive_0002_sync 69 l``.

Ground truth (``gt``):

- ``"velodyne"``: the Eigen protocol's depth, made by :func:`generate_depth_map` exactly as the
  standard ``export_gt_depth`` does (velodyne -> camera 0 -> rectified -> ``P_rect``, points with
  ``x_velo >= 0``, pixel = ``round(u) - 1``, nearest point wins on collisions) at the native
  resolution;
- ``"improved"``: the ``eigen_benchmark`` depth maps, ``png / 256`` (0 = no measurement).

Items carry ``"depth"`` at the item resolution by :func:`~dyna_geom.data._io.resample_sparse_depth`
(no interpolation of sparse points), or at the native resolution with ``native_gt=True``. For the
standard full-resolution evaluation, export the GT once with ``python -m
dyna_geom.data.export_gt_depth`` (an object-free ``.npz``, loads on current NumPy without
``allow_pickle``) and read it with :func:`load_gt_depths`.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dyna_geom.data._io import MissingReport, read_png_uint16, read_rgb
from dyna_geom.data._sequence import _SequenceDataset

__all__ = [
    "KITTIRaw",
    "read_calib_file",
    "load_velodyne_points",
    "generate_depth_map",
    "export_gt_depth",
    "load_gt_depths",
    "parse_split_file",
]

log = logging.getLogger("dyna_geom.data")
_SIDE_CAM = {"l": 2, "r": 3}


def read_calib_file(path: str | Path) -> dict[str, np.ndarray]:
    """Read a KITTI calibration text file (``key: v1 v2 ...`` per line) into float arrays.

    Lines whose value is not a list of numbers (``calib_time: 09-Jan-2012 ...``) are ignored.

    Raises:
        ValueError: naming the file, if it is missing or unreadable.

    Example:
        >>> import tempfile, os
        >>> p = os.path.join(tempfile.mkdtemp(), "calib.txt")
        >>> _ = open(p, "w").write("calib_time: 09-Jan-2012 13:57:47\\nT: 1 2 3\\n")
        >>> read_calib_file(p)["T"]
        array([1., 2., 3.])
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ValueError(f"cannot read calibration file {path}: {e}") from e
    data: dict[str, np.ndarray] = {}
    for line in text.splitlines():
        if ":" not in line:
            continue
        key, value = line.split(":", 1)
        try:
            data[key.strip()] = np.array([float(v) for v in value.split()], dtype=np.float64)
        except ValueError:
            continue
    return data


def _require(calib: dict[str, np.ndarray], keys: dict[str, int], path: Path) -> None:
    for key, size in keys.items():
        if key not in calib:
            raise ValueError(f"calibration file {path} lacks the key {key!r} (has {sorted(calib)})")
        if calib[key].size != size:
            raise ValueError(
                f"calibration file {path}: {key!r} must have {size} values, got {calib[key].size}"
            )


def load_velodyne_points(path: str | Path) -> np.ndarray:
    """``(N, 4)`` float32 velodyne points (x, y, z, reflectance) from a little-endian ``.bin``.

    Raises:
        ValueError: naming the file, if missing or its size is not a multiple of 16 bytes.
    """
    path = Path(path)
    try:
        raw = np.fromfile(path, dtype="<f4")
    except OSError as e:
        raise ValueError(f"cannot read velodyne file {path}: {e}") from e
    if raw.size % 4:
        raise ValueError(f"velodyne file {path} has {raw.size} floats, not a multiple of 4")
    return raw.reshape(-1, 4)


def generate_depth_map(
    calib_dir: str | Path, velo_path: str | Path, cam: int = 2, legacy_offset: bool = True
) -> np.ndarray:
    """Eigen ground-truth depth: velodyne points projected into camera ``cam`` (native size).

    Args:
        calib_dir: the ``<date>`` folder with ``calib_cam_to_cam.txt`` and ``calib_velo_to_cam.txt``.
        velo_path: the ``.bin`` file.
        cam: 2 (left colour) or 3 (right colour).
        legacy_offset: subtract 1 after rounding, as the standard procedure does (a MATLAB
            1-based leftover that the published Eigen results are computed with); ``False``
            puts a point at ``round(u)``, the integer-pixel-centre rule.

    Returns:
        ``(H, W)`` float32 depth in metres (camera z after rectification), 0 where no point;
        ``(H, W)`` from ``S_rect_0{cam}``.

    .. note::
        Same steps and constants as monodepth2's ``generate_depth_map``; collisions keep the
        nearest point for *every* colliding pixel (monodepth2's ``sub2ind`` uses ``n - 1`` as
        the row stride, so a few collisions there keep the last point instead).
    """
    calib_dir = Path(calib_dir)
    c2c_path, v2c_path = calib_dir / "calib_cam_to_cam.txt", calib_dir / "calib_velo_to_cam.txt"
    cam2cam, velo2cam = read_calib_file(c2c_path), read_calib_file(v2c_path)
    _require(cam2cam, {f"P_rect_0{cam}": 12, "R_rect_00": 9, f"S_rect_0{cam}": 2}, c2c_path)
    _require(velo2cam, {"R": 9, "T": 3}, v2c_path)
    T = np.eye(4)
    T[:3, :3] = velo2cam["R"].reshape(3, 3)
    T[:3, 3] = velo2cam["T"]
    R_rect = np.eye(4)
    R_rect[:3, :3] = cam2cam["R_rect_00"].reshape(3, 3)
    P = cam2cam[f"P_rect_0{cam}"].reshape(3, 4)
    width, height = (int(round(v)) for v in cam2cam[f"S_rect_0{cam}"])
    velo = load_velodyne_points(velo_path).astype(np.float64)
    velo = velo[velo[:, 0] >= 0]
    velo[:, 3] = 1.0
    pts = velo @ (P @ R_rect @ T).T
    z = pts[:, 2]
    front = z > 0
    pts, z = pts[front], z[front]
    offset = 1 if legacy_offset else 0
    u = np.round(pts[:, 0] / z).astype(np.int64) - offset
    v = np.round(pts[:, 1] / z).astype(np.int64) - offset
    inside = (u >= 0) & (v >= 0) & (u < width) & (v < height)
    u, v, z = u[inside], v[inside], z[inside]
    depth = np.full(height * width, np.inf)
    np.minimum.at(depth, v * width + u, z)
    depth[np.isinf(depth)] = 0.0
    return depth.reshape(height, width).astype(np.float32)


def parse_split_file(path: str | Path) -> list[tuple[str, int, str]]:
    """``[(folder, frame, side), ...]`` from a monodepth2-style split file.

    Raises:
        ValueError: naming the file and line for a malformed line.
    """
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as e:
        raise ValueError(f"cannot read split file {path}: {e}") from e
    out = []
    for n, line in enumerate(lines, 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) not in (2, 3) or not parts[1].lstrip("-").isdigit():
            raise ValueError(
                f"split file {path} line {n}: expected 'folder frame side', got {line!r}"
            )
        side = parts[2] if len(parts) == 3 else "l"
        if side not in _SIDE_CAM:
            raise ValueError(f"split file {path} line {n}: side must be 'l' or 'r', got {side!r}")
        out.append((parts[0], int(parts[1]), side))
    if not out:
        raise ValueError(f"split file {path} holds no frames")
    return out


class KITTIRaw(_SequenceDataset):
    """KITTI raw sequences for self-supervised training and evaluation.

    Args:
        root: the KITTI raw folder (holding ``<date>/``).
        split: path of a split file (``folder frame side`` per line).
        height, width: item resolution (images resized, K scaled exactly).
        frame_ids: frame offsets, target first.
        missing_frame_policy: what to do when a neighbour frame does not exist (frame 0 or the
            last frame of a drive): ``"skip"`` drops the split line, ``"repeat"`` uses the target
            frame in its place and marks it in ``item["frame_valid"]``, ``"error"`` raises. The
            counts are in :attr:`missing` and logged once at construction; never a black image.
        gt: ``None``, ``"velodyne"`` (Eigen) or ``"improved"`` (eigen_benchmark).
        gt_root: root of the improved depth maps (default: ``root``).
        native_gt: keep GT depth at the native resolution instead of the item's.
        augment: frame-consistent flip + colour jitter.
        img_ext: image extension (``.png``; ``.jpg`` for the monodepth2 conversion).
        validate: ``"header"`` (default: every image's PNG header and every GT file is checked at
            construction), ``"full"`` (every image decoded) or ``"none"``.

    Returns (``__getitem__``):
        ``{"image" (S, 3, H, W), "K" (3, 3), "frame_valid" (S,) bool, "index"}`` and
        ``"depth" (1, H, W)`` when ``gt`` is set.

    Raises:
        ValueError: at construction, naming the file: a missing or unreadable image, a
            calibration file without the expected keys, a split line pointing to a missing
            folder, a missing velodyne or GT file.

    Convention:
        ``K`` = ``P_rect_0{2,3}[:3, :3]`` scaled from the image's native size by
        :func:`dyna_geom.geometry.scale_intrinsics` (KITTI's calibration uses integer pixel
        centres). Images are read with OpenCV and resized with area averaging.
    """

    _NAME = "KITTIRaw"
    _GT_CHOICES = (None, "velodyne", "improved")

    def __init__(
        self,
        root: str | Path,
        split: str | Path,
        height: int = 192,
        width: int = 640,
        frame_ids: tuple[int, ...] = (0, -1, 1),
        missing_frame_policy: str = "skip",
        gt: str | None = None,
        gt_root: str | Path | None = None,
        native_gt: bool = False,
        augment: bool = False,
        img_ext: str = ".png",
        validate: str = "header",
    ) -> None:
        self._setup(
            root, height, width, frame_ids, missing_frame_policy, gt, native_gt, augment, validate
        )
        self.split_path = Path(split)
        self.gt_root = Path(gt_root) if gt_root is not None else self.root
        self.img_ext = img_ext
        self._calib: dict[tuple[str, int], np.ndarray] = {}
        lines = [
            (folder, frame, side, n)
            for n, (folder, frame, side) in enumerate(parse_split_file(self.split_path), 1)
        ]
        self._collect(
            lines,
            validate,
            f"KITTIRaw({self.split_path})",
            f"in split file {self.split_path}",
        )

    def _image_path(self, folder: str, frame: int, side: str) -> Path:
        return (
            self.root
            / folder
            / f"image_0{_SIDE_CAM[side]}"
            / "data"
            / f"{frame:010d}{self.img_ext}"
        )

    def _intrinsics(self, date: str, cam: int) -> np.ndarray:
        key = (date, cam)
        if key not in self._calib:
            path = self.root / date / "calib_cam_to_cam.txt"
            if not path.is_file():
                raise ValueError(f"missing calibration file {path}")
            calib = read_calib_file(path)
            need = {f"P_rect_0{cam}": 12}
            if self.gt == "velodyne":
                need.update({"R_rect_00": 9, f"S_rect_0{cam}": 2})
                v2c = self.root / date / "calib_velo_to_cam.txt"
                if not v2c.is_file():
                    raise ValueError(f"missing calibration file {v2c}")
                _require(read_calib_file(v2c), {"R": 9, "T": 3}, v2c)
            _require(calib, need, path)
            self._calib[key] = calib[f"P_rect_0{cam}"].reshape(3, 4)[:, :3].copy()
        return self._calib[key]

    def _resolve(
        self, line: tuple[str, int, str, int], report: MissingReport, validate: str
    ) -> dict[str, Any] | None:
        folder, frame, side, n = line
        where = f"split file {self.split_path} line {n}"
        drive = self.root / folder
        if not drive.is_dir():
            raise ValueError(f"{where} points to a missing folder: {drive}")
        date = Path(folder).parts[0]
        cam = _SIDE_CAM[side]
        K = self._intrinsics(date, cam)
        target = self._image_path(folder, frame, side)
        if not target.is_file():
            raise ValueError(f"{where}: missing image file {target}")
        frames = self._frames(
            target, lambda f: self._image_path(folder, frame + f, side), where, report, validate
        )
        if frames is None:
            return None
        paths, valid, size = frames
        gt_path = None
        if self.gt == "velodyne":
            gt_path = drive / "velodyne_points" / "data" / f"{frame:010d}.bin"
        elif self.gt == "improved":
            gt_path = (
                self.gt_root
                / folder
                / "proj_depth"
                / "groundtruth"
                / f"image_0{cam}"
                / f"{frame:010d}.png"
            )
        if gt_path is not None and not gt_path.is_file():
            raise ValueError(f"{where}: missing ground-truth file {gt_path}")
        return {
            "folder": folder,
            "frame": frame,
            "side": side,
            "date": date,
            "cam": cam,
            "K": K,
            "paths": paths,
            "valid": valid,
            "size": size,
            "gt_path": gt_path,
        }

    def _split_label(self) -> str:
        return str(self.split_path)

    def load_gt(self, index: int) -> np.ndarray:
        """Native-resolution ground truth ``(H0, W0)`` float32 of item ``index``."""
        s = self.samples[index]
        if self.gt == "velodyne":
            return generate_depth_map(self.root / s["date"], s["gt_path"], cam=s["cam"])
        if self.gt == "improved":
            return read_png_uint16(s["gt_path"]).astype(np.float32) / 256.0
        raise ValueError("this dataset was built with gt=None")

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        s = self.samples[index]
        frames = [read_rgb(p) for p in s["paths"]]
        h0, w0 = frames[0].shape[:2]
        if s["size"] is not None and s["size"] != (h0, w0):
            raise ValueError(f"image {s['paths'][0]} changed size since validation")
        return self._item(index, frames, torch.from_numpy(s["K"]).double()[None])


def export_gt_depth(
    root: str | Path,
    split: str | Path,
    output: str | Path,
    gt: str = "velodyne",
    gt_root: str | Path | None = None,
) -> int:
    """Write the native-resolution GT depth of every split line to a compressed ``.npz``.

    The file is object-free (loads with plain ``np.load``): ``shapes`` ``(N, 2)`` int32,
    ``offsets`` ``(N + 1,)`` int64 into ``index`` (int32 flat pixel index) and ``depth``
    (float32); read it back with :func:`load_gt_depths`.

    Args:
        root: KITTI raw root.
        split: split file (every line is exported, in order; no neighbour frames needed).
        output: ``.npz`` path.
        gt: ``"velodyne"`` (Eigen) or ``"improved"`` (eigen_benchmark).
        gt_root: root of the improved maps (default ``root``).

    Returns:
        The number of depth maps written.
    """
    ds = KITTIRaw(
        root, split, frame_ids=(0,), gt=gt, gt_root=gt_root, native_gt=True, validate="none"
    )
    shapes, offsets, idx, vals = [], [0], [], []
    for i in range(len(ds)):
        d = ds.load_gt(i)
        flat = np.flatnonzero(d > 0)
        shapes.append(d.shape)
        idx.append(flat.astype(np.int32))
        vals.append(d.ravel()[flat].astype(np.float32))
        offsets.append(offsets[-1] + flat.size)
    np.savez_compressed(
        output,
        shapes=np.asarray(shapes, np.int32).reshape(-1, 2),
        offsets=np.asarray(offsets, np.int64),
        index=np.concatenate(idx) if idx else np.zeros(0, np.int32),
        depth=np.concatenate(vals) if vals else np.zeros(0, np.float32),
        gt=np.array(gt),
    )
    log.info("wrote %d %s ground-truth depth maps to %s", len(ds), gt, output)
    return len(ds)


def load_gt_depths(path: str | Path) -> list[np.ndarray]:
    """The list of ``(H, W)`` float32 depth maps written by :func:`export_gt_depth`."""
    with np.load(path, allow_pickle=False) as f:
        shapes, offsets, index, depth = f["shapes"], f["offsets"], f["index"], f["depth"]
    out = []
    for i, (h, w) in enumerate(shapes):
        d = np.zeros(int(h) * int(w), np.float32)
        a, b = offsets[i], offsets[i + 1]
        d[index[a:b]] = depth[a:b]
        out.append(d.reshape(int(h), int(w)))
    return out
