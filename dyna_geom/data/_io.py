"""Shared file helpers of the real-data loaders: PNG checks, image reading, sparse resampling,
the missing-neighbour policy. Every error names the file it is about."""

from __future__ import annotations

import logging
import struct
from pathlib import Path
from typing import Any

import cv2
import numpy as np

__all__ = [
    "MISSING_POLICIES",
    "png_size",
    "read_rgb",
    "read_png_uint16",
    "resize_rgb",
    "resample_sparse_depth",
    "MissingReport",
]

MISSING_POLICIES = ("skip", "repeat", "error")
_PNG_SIG = b"\x89PNG\r\n\x1a\n"
log = logging.getLogger("dyna_geom.data")


def png_size(path: Path) -> tuple[int, int]:
    """``(height, width)`` from a PNG header; ``ValueError`` naming the file if it is not a PNG.

    Only the 24-byte signature + IHDR prefix is read, so validating a whole split is cheap.
    """
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError as e:
        raise ValueError(f"cannot read image file {path}: {e}") from e
    if len(head) < 24 or head[:8] != _PNG_SIG or head[12:16] != b"IHDR":
        raise ValueError(f"unreadable PNG (bad or truncated header): {path}")
    width, height = struct.unpack(">II", head[16:24])
    if width == 0 or height == 0:
        raise ValueError(f"unreadable PNG (zero size in header): {path}")
    return int(height), int(width)


def image_size(path: Path) -> tuple[int, int]:
    """``(height, width)`` of a PNG (header only) or any other image (decoded)."""
    if path.suffix.lower() == ".png":
        return png_size(path)
    return read_rgb(path).shape[:2]


def read_rgb(path: Path) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB; ``ValueError`` naming the file if it cannot be decoded."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"cannot decode image file {path}")
    return img[..., ::-1]


def read_png_uint16(path: Path) -> np.ndarray:
    """``(H, W)`` uint16 PNG (depth / disparity maps); ``ValueError`` naming the file."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"cannot decode PNG file {path}")
    if img.ndim != 2 or img.dtype != np.uint16:
        raise ValueError(
            f"expected a single-channel uint16 PNG in {path}, got {img.dtype} {img.shape}"
        )
    return img


def resize_rgb(img: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resize ``(H, W, 3)`` uint8 to ``(3, height, width)`` float32 in [0, 1] (area / linear)."""
    if img.shape[:2] != (height, width):
        shrink = height < img.shape[0] and width < img.shape[1]
        img = cv2.resize(
            np.ascontiguousarray(img),
            (width, height),
            interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR,
        )
    return np.ascontiguousarray(img.transpose(2, 0, 1), dtype=np.float32) / 255.0


def resample_sparse_depth(depth: np.ndarray, height: int, width: int) -> np.ndarray:
    """Move a sparse depth map to another resolution without inventing values.

    Every valid (``> 0``) pixel ``(v, u)`` goes to ``(round((v + 0.5) sy - 0.5),
    round((u + 0.5) sx - 0.5))`` (the integer-pixel-centre rule); where several land on one
    pixel the nearest depth wins; pixels nobody lands on are 0 (no measurement).

    Example:
        >>> d = np.zeros((4, 4), np.float32); d[1, 1] = 5.0; d[1, 0] = 3.0
        >>> resample_sparse_depth(d, 2, 2)
        array([[3., 0.],
               [0., 0.]], dtype=float32)
    """
    h0, w0 = depth.shape
    if (h0, w0) == (height, width):
        return depth.astype(np.float32, copy=True)
    v, u = np.nonzero(depth > 0)
    z = depth[v, u]
    vv = np.round((v + 0.5) * (height / h0) - 0.5).astype(np.int64).clip(0, height - 1)
    uu = np.round((u + 0.5) * (width / w0) - 0.5).astype(np.int64).clip(0, width - 1)
    out = np.full(height * width, np.inf, np.float32)
    np.minimum.at(out, vv * width + uu, z.astype(np.float32))
    out[np.isinf(out)] = 0.0
    return out.reshape(height, width)


class MissingReport:
    """Counts what the missing-neighbour policy did, for the attribute and the log."""

    def __init__(self, policy: str) -> None:
        self.policy = policy
        self.lines_skipped = 0
        self.frames_repeated = 0
        self.examples: list[str] = []

    def add(self, what: str, skipped: bool) -> None:
        """Record one missing neighbour frame."""
        if skipped:
            self.lines_skipped += 1
        else:
            self.frames_repeated += 1
        if len(self.examples) < 10:
            self.examples.append(what)

    def as_dict(self) -> dict[str, Any]:
        """``{"policy", "lines_skipped", "frames_repeated", "examples"}``."""
        return {
            "policy": self.policy,
            "lines_skipped": self.lines_skipped,
            "frames_repeated": self.frames_repeated,
            "examples": list(self.examples),
        }

    def log(self, name: str) -> None:
        """Warn once if anything was missing."""
        if self.lines_skipped or self.frames_repeated:
            log.warning(
                "%s: missing neighbour frames, policy %r: %d split lines skipped, %d frames "
                "repeated (the target frame stands in; item['frame_valid'] is False there); e.g. %s",
                name,
                self.policy,
                self.lines_skipped,
                self.frames_repeated,
                self.examples[:3],
            )
