"""Cityscapes sequences: the multi-frame protocol of ManyDepth (ego-car crop, t-2 context frame).

On-disk layout (the Cityscapes downloads, unchanged)::

    <root>/leftImg8bit_sequence/<split>/<city>/<city>_<seq>_<frame>_leftImg8bit.png
    <root>/camera/<split>/<city>/<city>_<seq>_<frame>_camera.json   intrinsic fx fy u0 v0, extrinsic baseline
    <root>/disparity/<split>/<city>/<city>_<seq>_<frame>_disparity.png   uint16

Preprocessing (ManyDepth's ``CityscapesEvalDataset``): the bottom 25 % of every image (the ego
car) is cropped, ``crop_h = H * 3 // 4``, then the image is resized; the intrinsics are those of the
cropped image (ManyDepth normalises row 0 by the width and row 1 by ``0.75 * H``), scaled exactly
to the item size. The default context frame is ``t - 2`` (``frame_ids=(0, -2)``).

Ground truth (``gt="disparity"``): ``disparity = (png - 1) / 256`` where ``png > 0``,
``depth = baseline * fx / disparity`` (0 where invalid), cropped like the image. ManyDepth's
evaluation additionally keeps only ``[256:, 192:1856]`` of the cropped full-resolution map;
that crop belongs to the evaluation (:mod:`dyna_geom.metrics`), not here.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dyna_geom.data._io import MissingReport, read_png_uint16, read_rgb
from dyna_geom.data._sequence import _SequenceDataset

__all__ = ["CityscapesSequences", "read_camera_json", "disparity_to_depth"]

_SUFFIX = "_leftImg8bit.png"


def read_camera_json(path: str | Path) -> dict[str, float]:
    """``{"fx", "fy", "u0", "v0", "baseline"}`` from a Cityscapes ``*_camera.json``.

    Raises:
        ValueError: naming the file, if unreadable or a key is missing.
    """
    path = Path(path)
    try:
        cam = json.loads(path.read_text())
        out = {k: float(cam["intrinsic"][k]) for k in ("fx", "fy", "u0", "v0")}
        out["baseline"] = float(cam["extrinsic"]["baseline"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(
            f"camera file {path} is unreadable or lacks intrinsic fx/fy/u0/v0 or extrinsic baseline: {e!r}"
        ) from e
    return out


def disparity_to_depth(disparity_png: np.ndarray, baseline: float, fx: float) -> np.ndarray:
    """Depth from a Cityscapes disparity PNG: ``d = (png - 1) / 256`` (png > 0), ``z = b fx / d``.

    Example:
        >>> disparity_to_depth(np.array([[0, 1, 257]], np.uint16), 0.2, 2000.0)
        array([[  0.,   0., 400.]], dtype=float32)
    """
    png = disparity_png.astype(np.float64)
    disp = np.where(png > 0, (png - 1.0) / 256.0, 0.0)
    with np.errstate(divide="ignore"):
        depth = np.where(disp > 0, baseline * fx / disp, 0.0)
    return depth.astype(np.float32)


class CityscapesSequences(_SequenceDataset):
    """Cityscapes video frames with the ego-car crop, for training and (with GT) evaluation.

    Args:
        root: the Cityscapes folder (holding ``leftImg8bit_sequence``, ``camera``, ``disparity``).
        split: ``"train"``, ``"val"``, ``"test"`` (every frame of that folder, or with
            ``gt="disparity"`` every frame that has a disparity map), or the path of a text file
            with one ``<city>_<seq>_<frame>`` (optionally preceded by ``<city>``) per line and
            ``split_name`` naming the folder.
        height, width: item resolution.
        frame_ids: frame offsets, target first (default ``(0, -2)``, the t-2 context frame).
        missing_frame_policy: ``"skip"`` / ``"repeat"`` / ``"error"`` for neighbours outside the
            30-frame snippet (as :class:`~dyna_geom.data.KITTIRaw`; counted in :attr:`missing`).
        gt: ``None`` or ``"disparity"``.
        native_gt: keep GT depth at the cropped native resolution.
        augment: frame-consistent flip + colour jitter.
        split_name: the folder name when ``split`` is a file (default ``"test"``).
        validate: ``"header"`` / ``"full"`` / ``"none"`` (as :class:`~dyna_geom.data.KITTIRaw`).

    Convention:
        ``K`` = the camera json's ``fx, fy, u0, v0`` (crop from the top-left keeps them), scaled
        from the cropped size ``(H * 3 // 4, W)`` to ``(height, width)`` with
        :func:`dyna_geom.geometry.scale_intrinsics`. The camera json of the frame itself is used
        when present, else one of the same sequence, else one of the same city (the intrinsics
        are per camera; Cityscapes ships one json per annotated frame).
    """

    _NAME = "CityscapesSequences"
    _GT_CHOICES = (None, "disparity")

    def __init__(
        self,
        root: str | Path,
        split: str | Path,
        height: int = 192,
        width: int = 512,
        frame_ids: tuple[int, ...] = (0, -2),
        missing_frame_policy: str = "skip",
        gt: str | None = None,
        native_gt: bool = False,
        augment: bool = False,
        split_name: str = "test",
        validate: str = "header",
    ) -> None:
        self._setup(
            root, height, width, frame_ids, missing_frame_policy, gt, native_gt, augment, validate
        )
        if str(split) in ("train", "val", "test"):
            self.split = str(split)
            names = self._scan()
        else:
            self.split = split_name
            names = self._read_split_file(Path(split))
        self._cameras: dict[str, dict[str, float]] = {}
        self._collect(
            names,
            validate,
            f"CityscapesSequences({split})",
            f"for split {split!r} under {self.root}",
        )

    # --- paths ---------------------------------------------------------------------------------
    def _image_path(self, city: str, seq: str, frame: int) -> Path:
        return (
            self.root
            / "leftImg8bit_sequence"
            / self.split
            / city
            / f"{city}_{seq}_{frame:06d}{_SUFFIX}"
        )

    def _scan(self) -> list[str]:
        if self.gt == "disparity":
            base = self.root / "disparity" / self.split
            if not base.is_dir():
                raise ValueError(f"missing disparity folder {base}")
            return sorted(p.name[: -len("_disparity.png")] for p in base.glob("*/*_disparity.png"))
        base = self.root / "leftImg8bit_sequence" / self.split
        if not base.is_dir():
            raise ValueError(f"missing image folder {base}")
        return sorted(p.name[: -len(_SUFFIX)] for p in base.glob(f"*/*{_SUFFIX}"))

    def _read_split_file(self, path: Path) -> list[str]:
        try:
            lines = path.read_text().splitlines()
        except OSError as e:
            raise ValueError(f"cannot read split file {path}: {e}") from e
        names = []
        for n, line in enumerate(lines, 1):
            parts = line.split()
            if not parts:
                continue
            name = parts[-1]
            if len(name.split("_")) != 3 or not name.split("_")[2].isdigit():
                raise ValueError(
                    f"split file {path} line {n}: expected '<city>_<seq>_<frame>', got {line!r}"
                )
            names.append(name)
        return names

    def _camera(self, city: str, seq: str, frame: int) -> dict[str, float]:
        folder = self.root / "camera" / self.split / city
        exact = folder / f"{city}_{seq}_{frame:06d}_camera.json"
        if exact.is_file():
            key = str(exact)
        else:
            same_seq = sorted(folder.glob(f"{city}_{seq}_*_camera.json"))
            any_city = same_seq or sorted(folder.glob("*_camera.json"))
            if not any_city:
                raise ValueError(f"no camera json for {city}_{seq}_{frame:06d}: none in {folder}")
            key = str(any_city[0])
        if key not in self._cameras:
            self._cameras[key] = read_camera_json(key)
        return self._cameras[key]

    def _resolve(self, name: str, report: MissingReport, validate: str) -> dict[str, Any] | None:
        city, seq, frame_s = name.split("_")
        frame = int(frame_s)
        target = self._image_path(city, seq, frame)
        if not target.is_file():
            raise ValueError(f"missing image file {target}")
        camera = self._camera(city, seq, frame)
        frames = self._frames(
            target,
            lambda f: self._image_path(city, seq, frame + f),
            f"frame {name}",
            report,
            validate,
        )
        if frames is None:
            return None
        paths, valid, size = frames
        gt_path = None
        if self.gt == "disparity":
            gt_path = self.root / "disparity" / self.split / city / f"{name}_disparity.png"
            if not gt_path.is_file():
                raise ValueError(f"missing disparity file {gt_path}")
        return {
            "name": name,
            "camera": camera,
            "paths": paths,
            "valid": valid,
            "size": size,
            "gt_path": gt_path,
        }

    def _split_label(self) -> str:
        return self.split

    def load_gt(self, index: int) -> np.ndarray:
        """Cropped native-resolution GT depth ``(H * 3 // 4, W)`` float32 of item ``index``."""
        s = self.samples[index]
        if s["gt_path"] is None:
            raise ValueError("this dataset was built with gt=None")
        png = read_png_uint16(s["gt_path"])
        depth = disparity_to_depth(png, s["camera"]["baseline"], s["camera"]["fx"])
        return depth[: png.shape[0] * 3 // 4]

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        s = self.samples[index]
        frames = []
        for p in s["paths"]:
            img = read_rgb(p)
            frames.append(img[: img.shape[0] * 3 // 4])
        c = s["camera"]
        K = torch.tensor(
            [[[c["fx"], 0.0, c["u0"]], [0.0, c["fy"], c["v0"]], [0.0, 0.0, 1.0]]],
            dtype=torch.float64,
        )
        return self._item(index, frames, K)
