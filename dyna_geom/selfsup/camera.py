"""The camera of input frames and their network-size tensors, for prediction: the default
intrinsics, the ``--intrinsics`` parsers, :class:`CameraModel` and the resize to the model's size.

Example:
    >>> parse_intrinsics("100,110,47.5,31.5").tolist()
    [[100.0, 0.0, 47.5], [0.0, 110.0, 31.5], [0.0, 0.0, 1.0]]
    >>> CameraModel().at(original_hw=(128, 192), network_hw=(64, 96))[0]
    tensor([[ 55.6800,   0.0000,  47.5000],
            [  0.0000, 122.8800,  31.5000],
            [  0.0000,   0.0000,   1.0000]])
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from dyna_geom.geometry import intrinsics_from_normalized, scale_intrinsics

__all__ = [
    "DEFAULT_NORMALIZED_K",
    "CameraModel",
    "parse_intrinsics",
    "parse_normalized_intrinsics",
]

#: The default camera: normalised ``(fx/W, fy/H, cx/W, cy/H)`` of the synthetic scenes and of
#: the KITTI-like setting (Monodepth2's KITTI intrinsics), centred principal point.
DEFAULT_NORMALIZED_K: tuple[float, float, float, float] = (0.58, 1.92, 0.5, 0.5)


# ---------------------------------------------------------------------------- intrinsics
def _numbers(text: str, name: str, count: int) -> list[float]:
    parts = [p for p in text.replace(";", ",").replace(" ", ",").split(",") if p]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"{name} must be {count} comma-separated numbers, got {text!r}") from None
    if len(values) != count:
        raise ValueError(
            f"{name} must have shape (4,) 'fx,fy,cx,cy' (or be a .txt/.npy file holding a 3x3 "
            f"matrix), got {len(values)} values {text!r}"
        )
    return values


def _check_pixel_K(K: np.ndarray, name: str) -> np.ndarray:
    if K.shape != (3, 3):
        raise ValueError(f"{name} must be a 3x3 matrix, got shape {K.shape}")
    if not np.isfinite(K).all():
        raise ValueError(f"{name} must be finite, got {K.tolist()}")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(f"{name}: focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or abs(K[1, 0]) > 0:
        raise ValueError(
            f"{name} must be upper triangular with last row (0, 0, 1), got {K.tolist()}"
        )
    return K


def parse_intrinsics(value: str, name: str = "--intrinsics") -> np.ndarray:
    """Pixel intrinsics from ``"fx,fy,cx,cy"`` or a ``.txt``/``.npy`` file holding a 3x3 matrix.

    Args:
        value: the option's text.
        name: the option's name (for messages).

    Returns:
        ``(3, 3)`` float64 pixel intrinsics at the input's original resolution.

    Raises:
        FileNotFoundError: a path that does not exist.
        ValueError: wrong shape, non-finite values, non-positive focal length, bad last row.
    """
    path = Path(value)
    if path.suffix.lower() in (".txt", ".npy", ".csv") or path.is_file():
        if not path.is_file():
            raise FileNotFoundError(f"{name} file not found: {path}")
        try:
            raw = np.load(path) if path.suffix.lower() == ".npy" else np.loadtxt(path, ndmin=2)
        except Exception as err:  # noqa: BLE001 - any parse failure is a bad file
            raise ValueError(
                f"{name} file {path} cannot be read ({type(err).__name__}: {err})"
            ) from None
        K = np.asarray(raw, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"{name} file {path} must hold a 3x3 matrix, got shape {K.shape}")
        return _check_pixel_K(K, name)
    fx, fy, cx, cy = _numbers(value, name, 4)
    return _check_pixel_K(np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]), name)


def parse_normalized_intrinsics(value: str, name: str = "--normalized-intrinsics") -> np.ndarray:
    """Normalised ``"fx,fy,cx,cy"`` (row 0 over the width, row 1 over the height) as a 3x3."""
    fx, fy, cx, cy = _numbers(value, name, 4)
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return _check_pixel_K(K, name)


@dataclass
class CameraModel:
    """The camera of the input frames: pixel intrinsics at the original size, or normalised.

    Attributes:
        pixel_K: ``(3, 3)`` pixel intrinsics at the input's original resolution, or ``None``.
        normalized_K: ``(3, 3)`` normalised intrinsics (used when ``pixel_K`` is ``None``;
            default :data:`DEFAULT_NORMALIZED_K`).
        source: how the intrinsics were given (recorded in ``predict.json``).
    """

    pixel_K: np.ndarray | None = None
    normalized_K: np.ndarray = field(
        default_factory=lambda: parse_normalized_intrinsics(
            ",".join(map(str, DEFAULT_NORMALIZED_K))
        )
    )
    source: str = "default (normalised fx=0.58, fy=1.92, centred)"

    def at(self, original_hw: tuple[int, int], network_hw: tuple[int, int]) -> torch.Tensor:
        """``(1, 3, 3)`` float32 pixel intrinsics of a frame of ``original_hw`` resized to
        ``network_hw`` (exact for the integer-pixel-centre rule)."""
        h, w = original_hw
        H, W = network_hw
        if self.pixel_K is not None:
            K = torch.as_tensor(self.pixel_K, dtype=torch.float64)[None]
            return scale_intrinsics(K, W / w, H / h).float()
        return intrinsics_from_normalized(torch.as_tensor(self.normalized_K), H, W).float()


def _to_network(rgb: np.ndarray, network_hw: tuple[int, int]) -> torch.Tensor:
    H, W = network_hw
    h, w = rgb.shape[:2]
    if (h, w) != (H, W):
        interp = cv2.INTER_AREA if h > H and w > W else cv2.INTER_LINEAR
        rgb = cv2.resize(rgb, (W, H), interpolation=interp)
    return torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float() / 255.0
