"""Frame-consistent augmentation of dataset items: resize, crop, horizontal flip, colour jitter.

All frames of an item get the *same* transform, and the geometry follows exactly, so that the
warping identities that hold for the raw item still hold for the augmented one:

- resize: ``K`` by :func:`dyna_geom.geometry.scale_intrinsics` (integer-pixel-centre rule);
  images bilinear (antialiased), depth / masks / instances / motion nearest;
- crop: columns ``left .. left + width - 1`` of every frame and dense map, ``cx -> cx - left``;
- horizontal flip: ``u -> W - 1 - u``; with ``F = diag(-1, 1, 1)`` camera points map as ``F X``,
  so ``cx -> W - 1 - cx`` (skew negated), ``src_T_tgt -> F4 src_T_tgt F4`` with
  ``F4 = diag(-1, 1, 1, 1)``, and the motion field is flipped and its x component negated;
- colour jitter: brightness (gain), contrast (blend with the item's mean grey, one value for all
  frames), saturation (blend with each pixel's grey) and hue (rotation in YIQ): one
  per-pixel colour map applied identically to every frame, so brightness constancy survives.

Convention:
    Items are the dicts of ``docs/conventions.md`` ("Datasets"): ``"image"`` ``(S, 3, H, W)``,
    ``"K"`` ``(3, 3)``, optional ``"depth"``, ``"depth_src"``, ``"dynamic_mask"``,
    ``"instance"`` ``(..., H, W)``, ``"motion"`` ``(S-1, 3, H, W)``, ``"pose"`` ``(S-1, 4, 4)``.
    Functions return a new dict and never modify their input. Keys they do not know are passed
    through unchanged.
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F

from dyna_geom.geometry import scale_intrinsics

__all__ = [
    "resize_item",
    "crop_item",
    "RandomWidthCrop",
    "hflip_item",
    "color_jitter_item",
    "sample_jitter",
    "FrameConsistentAugment",
]

_DENSE_NEAREST = ("depth", "depth_src", "dynamic_mask", "instance", "motion")


def _check_item(item: dict[str, Any]) -> tuple[int, int]:
    if "image" not in item or "K" not in item:
        raise ValueError(f"item must hold 'image' and 'K', got keys {sorted(item)}")
    image = item["image"]
    if not isinstance(image, torch.Tensor) or image.dim() != 4 or image.shape[1] != 3:
        shape = tuple(image.shape) if isinstance(image, torch.Tensor) else type(image).__name__
        raise ValueError(f"item['image'] must have shape (S, 3, H, W), got {shape}")
    if tuple(item["K"].shape) != (3, 3):
        raise ValueError(f"item['K'] must have shape (3, 3), got {tuple(item['K'].shape)}")
    return int(image.shape[-2]), int(image.shape[-1])


def resize_item(item: dict[str, Any], height: int, width: int) -> dict[str, Any]:
    """Resize every frame and dense ground truth of ``item`` to ``height x width``.

    Args:
        item: a dataset item.
        height, width: new size.

    Returns:
        A new item; ``K`` scaled exactly (``fx' = sx fx``, ``cx' = (cx + 0.5) sx - 0.5``).

    Example:
        >>> item = {"image": torch.rand(2, 3, 8, 16), "K": torch.tensor(
        ...     [[10.0, 0, 7.5], [0, 10.0, 3.5], [0, 0, 1]])}
        >>> out = resize_item(item, 4, 8)
        >>> out["image"].shape, out["K"][0].tolist()
        (torch.Size([2, 3, 4, 8]), [5.0, 0.0, 3.5])
    """
    h0, w0 = _check_item(item)
    if height <= 0 or width <= 0:
        raise ValueError(f"height and width must be positive, got ({height}, {width})")
    out = dict(item)
    if (h0, w0) == (height, width):
        return out
    out["image"] = F.interpolate(
        item["image"], size=(height, width), mode="bilinear", align_corners=False, antialias=True
    ).clamp(0.0, 1.0)
    out["K"] = scale_intrinsics(item["K"][None].double(), width / w0, height / h0)[0].to(
        item["K"].dtype
    )
    for key in _DENSE_NEAREST:
        if key in item:
            x = item[key]
            flat = x.reshape(-1, 1, h0, w0).double()
            y = F.interpolate(flat, size=(height, width), mode="nearest-exact")
            out[key] = y.reshape(*x.shape[:-2], height, width).to(x.dtype)
    return out


def hflip_item(item: dict[str, Any]) -> dict[str, Any]:
    """Mirror ``item`` left-right; K, poses and motion follow (see the module docstring).

    Example:
        >>> K = torch.tensor([[10.0, 0, 3.0], [0, 10.0, 2.0], [0, 0, 1]])
        >>> item = {"image": torch.rand(2, 3, 4, 8), "K": K, "pose": torch.eye(4)[None]}
        >>> item["pose"][0, 0, 3] = 0.5
        >>> out = hflip_item(item)
        >>> out["K"][0, 2].item(), out["pose"][0, 0, 3].item()
        (4.0, -0.5)
        >>> torch.equal(hflip_item(out)["image"], item["image"])
        True
    """
    _, w = _check_item(item)
    out = dict(item)
    out["image"] = item["image"].flip(-1)
    K = item["K"].clone()
    K[0, 2] = (w - 1) - K[0, 2]
    K[0, 1] = -K[0, 1]
    out["K"] = K
    for key in ("depth", "depth_src", "dynamic_mask", "instance", "beyond_road"):
        if key in item:
            out[key] = item[key].flip(-1)
    if "motion" in item:
        motion = item["motion"].flip(-1).clone()
        motion[:, 0] = -motion[:, 0]
        out["motion"] = motion
    for key in ("pose", "two_view_pose"):
        if key in item:
            flip = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0], dtype=item[key].dtype))
            out[key] = flip @ item[key] @ flip
    return out


def _grey(image: torch.Tensor) -> torch.Tensor:
    w = torch.tensor([0.299, 0.587, 0.114], dtype=image.dtype, device=image.device)
    return (image * w.view(1, 3, 1, 1)).sum(dim=1, keepdim=True)


def sample_jitter(
    brightness: float = 0.2,
    contrast: float = 0.2,
    saturation: float = 0.2,
    hue: float = 0.05,
    generator: torch.Generator | None = None,
) -> dict[str, float]:
    """Draw one set of jitter parameters (monodepth2's ranges by default).

    Returns:
        ``{"brightness", "contrast", "saturation"}`` factors in ``[1 - x, 1 + x]`` and
        ``"hue"`` in ``[-hue, hue]`` (fraction of a full turn).
    """
    r = torch.rand(4, generator=generator, dtype=torch.float64)
    return {
        "brightness": 1.0 + brightness * (2 * float(r[0]) - 1),
        "contrast": 1.0 + contrast * (2 * float(r[1]) - 1),
        "saturation": 1.0 + saturation * (2 * float(r[2]) - 1),
        "hue": hue * (2 * float(r[3]) - 1),
    }


def color_jitter_item(item: dict[str, Any], params: dict[str, float]) -> dict[str, Any]:
    """Apply one colour transform (``params`` from :func:`sample_jitter`) to every frame.

    Convention:
        Brightness multiplies, contrast blends with the mean grey of the *whole item* (one
        scalar for all frames), saturation blends with each pixel's grey (ITU-R 601 weights),
        hue rotates the chroma in YIQ; the result is clamped to [0, 1]. Identical per-pixel map
        for every frame.

    Example:
        >>> item = {"image": torch.rand(3, 3, 4, 5), "K": torch.eye(3)}
        >>> p = {"brightness": 1.0, "contrast": 1.0, "saturation": 1.0, "hue": 0.0}
        >>> torch.allclose(color_jitter_item(item, p)["image"], item["image"], atol=1e-6)
        True
    """
    _check_item(item)
    image = item["image"]
    x = image * params["brightness"]
    mean = _grey(x).mean()
    x = (x - mean) * params["contrast"] + mean
    g = _grey(x)
    x = (x - g) * params["saturation"] + g
    if params["hue"] != 0.0:
        to_yiq = torch.tensor(
            [[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]],
            dtype=torch.float64,
        )
        a = 2 * math.pi * params["hue"]
        rot = torch.tensor(
            [[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]],
            dtype=torch.float64,
        )
        M = (torch.linalg.inv(to_yiq) @ rot @ to_yiq).to(x.dtype)
        x = torch.einsum("ij,sjhw->sihw", M, x)
    out = dict(item)
    out["image"] = x.clamp(0.0, 1.0)
    return out


class FrameConsistentAugment:
    """Random horizontal flip + colour jitter, identical across the frames of an item.

    Args:
        flip_prob: probability of a horizontal flip.
        jitter_prob: probability of colour jitter (monodepth2 uses 0.5).
        brightness, contrast, saturation, hue: jitter ranges (see :func:`sample_jitter`).

    Example:
        >>> aug = FrameConsistentAugment(flip_prob=1.0, jitter_prob=0.0)
        >>> item = {"image": torch.rand(2, 3, 4, 6), "K": torch.tensor(
        ...     [[5.0, 0, 2.5], [0, 5.0, 1.5], [0, 0, 1]])}
        >>> torch.equal(aug(item)["image"], item["image"].flip(-1))
        True
    """

    def __init__(
        self,
        flip_prob: float = 0.5,
        jitter_prob: float = 0.5,
        brightness: float = 0.2,
        contrast: float = 0.2,
        saturation: float = 0.2,
        hue: float = 0.05,
    ) -> None:
        for name, v in (("flip_prob", flip_prob), ("jitter_prob", jitter_prob)):
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {v}")
        self.flip_prob = float(flip_prob)
        self.jitter_prob = float(jitter_prob)
        self.ranges = {
            "brightness": float(brightness),
            "contrast": float(contrast),
            "saturation": float(saturation),
            "hue": float(hue),
        }

    def extra_repr(self) -> str:
        """Settings, for ``repr``."""
        r = ", ".join(f"{k}={v}" for k, v in self.ranges.items())
        return f"flip_prob={self.flip_prob}, jitter_prob={self.jitter_prob}, {r}"

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.extra_repr()})"

    def __call__(
        self, item: dict[str, Any], generator: torch.Generator | None = None
    ) -> dict[str, Any]:
        """Augment ``item`` (a new dict; the input is not modified)."""
        r = torch.rand(2, generator=generator)
        out = dict(item)
        if float(r[0]) < self.flip_prob:
            out = hflip_item(out)
        if float(r[1]) < self.jitter_prob:
            out = color_jitter_item(out, sample_jitter(**self.ranges, generator=generator))
        return out


def crop_item(item: dict[str, Any], left: int, width: int) -> dict[str, Any]:
    """Crop every frame and dense ground truth of ``item`` to ``width`` columns from ``left``.

    Args:
        item: a dataset item.
        left: first column kept.
        width: number of columns kept; ``left + width`` must not exceed the item's width.

    Returns:
        A new item (views of the input's tensors); ``K``'s principal point moves by ``-left``.
        Poses and the motion field are unchanged: cropping does not move the camera.

    Example:
        >>> item = {"image": torch.rand(2, 3, 8, 16), "K": torch.tensor(
        ...     [[10.0, 0, 7.5], [0, 10.0, 3.5], [0, 0, 1]])}
        >>> out = crop_item(item, 4, 8)
        >>> out["image"].shape, out["K"][0].tolist()
        (torch.Size([2, 3, 8, 8]), [10.0, 0.0, 3.5])
    """
    full = _check_item(item)[1]
    if width <= 0 or left < 0 or left + width > full:
        raise ValueError(
            f"crop left={left}, width={width} must lie inside the item's {full} columns"
        )
    out = dict(item)
    out["image"] = item["image"][..., left : left + width]
    K = item["K"].clone()
    K[0, 2] -= left
    out["K"] = K
    for key in _DENSE_NEAREST:
        if key in item:
            out[key] = item[key][..., left : left + width]
    return out


class RandomWidthCrop(torch.utils.data.Dataset[dict[str, Any]]):
    """A dataset whose items are cropped to ``width`` columns at a random position.

    The position is uniform over the item's columns, drawn from torch's global generator (so
    the trainer's seeding and its checkpointed RNG states make it reproducible); the full
    height is kept. See :func:`crop_item`.

    Args:
        dataset: a map-style dataset of items (``docs/conventions.md``, "Datasets").
        width: the crop's width in pixels, positive and at most the items' width.

    Example:
        >>> items = [{"image": torch.rand(2, 3, 8, 16), "K": torch.eye(3)}]
        >>> RandomWidthCrop(items, 8)[0]["image"].shape
        torch.Size([2, 3, 8, 8])
    """

    def __init__(self, dataset: Any, width: int) -> None:
        if width <= 0:
            raise ValueError(f"width must be positive, got {width}")
        self.dataset, self.width = dataset, width

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> dict[str, Any]:
        item = self.dataset[index]
        full = _check_item(item)[1]
        left = int(torch.randint(0, full - self.width + 1, ()).item()) if full > self.width else 0
        return crop_item(item, left, self.width)
