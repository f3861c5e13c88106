"""Evaluation crops and masks of the standard protocols (KITTI Eigen, Eigen benchmark, Cityscapes).

Convention:
    - Masks are ``(H, W)`` bool tensors at the ground-truth resolution; row 0 is the top.
    - Crop bounds are computed like the reference code: fractions times the size, truncated to
      integers (numpy ``astype(np.int32)``).
"""

from __future__ import annotations

import torch

__all__ = [
    "PROTOCOLS",
    "GARG_CROP",
    "garg_crop_mask",
    "cityscapes_crop_mask",
    "cityscapes_gt_height",
    "evaluation_mask",
]

PROTOCOLS: tuple[str, ...] = ("eigen", "eigen_benchmark", "cityscapes", "none")

#: Garg/Eigen crop as fractions (top, bottom, left, right) of monodepth2's ``evaluate_depth.py``
GARG_CROP: tuple[float, float, float, float] = (0.40810811, 0.99189189, 0.03594771, 0.96405229)

# ManyDepth's Cityscapes protocol (evaluate_depth.py): drop the bottom 25 % of the 1024x2048
# ground truth (ego car), then keep rows 256: and columns 192:1856 of the remaining 768x2048.
_CS_KEEP_HEIGHT = 0.75
_CS_REF_H, _CS_REF_W = 768, 2048
_CS_TOP, _CS_LEFT, _CS_RIGHT = 256, 192, 1856


def _check_size(height: int, width: int) -> None:
    if int(height) < 1 or int(width) < 1:
        raise ValueError(f"height and width must be positive, got {height}x{width}")


def garg_crop_mask(
    height: int, width: int, device: torch.device | str | None = None
) -> torch.Tensor:
    """The Garg/Eigen crop of KITTI evaluation as a ``(height, width)`` bool mask.

    Rows ``int(0.40810811 H) : int(0.99189189 H)`` and columns
    ``int(0.03594771 W) : int(0.96405229 W)`` (monodepth2's ``evaluate_depth.py``, ``eigen`` split),
    computed from the ground-truth size.

    Example:
        >>> m = garg_crop_mask(375, 1242)
        >>> m.shape, int(m.sum()), m.nonzero()[0].tolist(), m.nonzero()[-1].tolist()
        (torch.Size([375, 1242]), 251354, [153, 44], [370, 1196])
    """
    _check_size(height, width)
    top, bottom = int(GARG_CROP[0] * height), int(GARG_CROP[1] * height)
    left, right = int(GARG_CROP[2] * width), int(GARG_CROP[3] * width)
    mask = torch.zeros(int(height), int(width), dtype=torch.bool, device=device)
    mask[top:bottom, left:right] = True
    return mask


def cityscapes_gt_height(full_height: int) -> int:
    """Rows kept after dropping the bottom 25 % (ego car): ``int(round(0.75 * H))`` (ManyDepth)."""
    return int(round(full_height * _CS_KEEP_HEIGHT))


def cityscapes_crop_mask(
    height: int, width: int, device: torch.device | str | None = None
) -> torch.Tensor:
    """ManyDepth's Cityscapes crop of the (already bottom-cropped) ground truth as a bool mask.

    At 768x2048 (1024x2048 minus the bottom 25 %) it keeps rows ``256:`` and columns
    ``192:1856``; other sizes scale the bounds (rows by ``height / 768``, columns by
    ``width / 2048``, rounded).

    Example:
        >>> m = cityscapes_crop_mask(768, 2048)
        >>> m.nonzero()[0].tolist(), m.nonzero()[-1].tolist(), int(m.sum()) == 512 * 1664
        ([256, 192], [767, 1855], True)
    """
    _check_size(height, width)
    top = int(round(_CS_TOP * height / _CS_REF_H))
    left = int(round(_CS_LEFT * width / _CS_REF_W))
    right = int(round(_CS_RIGHT * width / _CS_REF_W))
    mask = torch.zeros(int(height), int(width), dtype=torch.bool, device=device)
    mask[top:, left:right] = True
    return mask


def evaluation_mask(
    gt: torch.Tensor, protocol: str, min_depth: float = 1e-3, max_depth: float = 80.0
) -> torch.Tensor:
    """Pixels of an ``(H, W)`` ground truth that a protocol evaluates.

    - ``"eigen"``: ``min_depth < gt < max_depth`` and the Garg crop;
    - ``"eigen_benchmark"``: ``gt > 0`` only (monodepth2's rule for every split but ``eigen``);
    - ``"cityscapes"``: ``min_depth < gt < max_depth`` and :func:`cityscapes_crop_mask` (``gt``
      already without its bottom 25 %);
    - ``"none"``: ``min_depth < gt < max_depth``.

    Example:
        >>> gt = torch.tensor([[0.0, 5.0], [90.0, 20.0]])
        >>> evaluation_mask(gt, "none").tolist(), evaluation_mask(gt, "eigen_benchmark").tolist()
        ([[False, True], [False, True]], [[False, True], [True, True]])
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
    if gt.dim() != 2:
        raise ValueError(f"gt must have shape (H, W), got {tuple(gt.shape)}")
    if protocol == "eigen_benchmark":
        return gt > 0
    mask = (gt > min_depth) & (gt < max_depth)
    if protocol == "eigen":
        mask &= garg_crop_mask(gt.shape[0], gt.shape[1], gt.device)
    elif protocol == "cityscapes":
        mask &= cityscapes_crop_mask(gt.shape[0], gt.shape[1], gt.device)
    return mask
