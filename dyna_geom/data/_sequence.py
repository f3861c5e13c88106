"""What the real-data sequence loaders (:class:`~dyna_geom.data.KITTIRaw`,
:class:`~dyna_geom.data.CityscapesSequences`) share: the argument checks, the split-line loop
with the missing-neighbour policy and header validation, and the item assembly (resize, exact
``K`` scaling, GT resampling, augmentation). Each loader keeps its paths, calibration and GT."""

from __future__ import annotations

import abc
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from dyna_geom.data._io import (
    MISSING_POLICIES,
    MissingReport,
    image_size,
    read_rgb,
    resample_sparse_depth,
    resize_rgb,
)

_VALIDATE = ("header", "full", "none")


def _one_of(options: Sequence[object]) -> str:
    """``"None, 'a' or 'b'"``: the choices as an error message lists them."""
    words = [repr(o) for o in options]
    return ", ".join(words[:-1]) + " or " + words[-1]


class _SequenceDataset(Dataset, abc.ABC):
    """Base of the real-data loaders; subclasses give ``_NAME``, ``_GT_CHOICES``, ``_resolve``,
    ``_split_label`` and ``load_gt``, and build their samples with :meth:`_collect`."""

    _NAME: str
    _GT_CHOICES: tuple[str | None, ...]
    root: Path
    height: int
    width: int
    frame_ids: tuple[int, ...]
    policy: str
    gt: str | None
    native_gt: bool
    samples: list[dict[str, Any]]
    missing: dict[str, Any]

    def _setup(
        self,
        root: str | Path,
        height: int,
        width: int,
        frame_ids: tuple[int, ...],
        missing_frame_policy: str,
        gt: str | None,
        native_gt: bool,
        augment: bool,
        validate: str,
    ) -> None:
        """Check the common arguments (in this order) and set the common attributes."""
        if missing_frame_policy not in MISSING_POLICIES:
            raise ValueError(
                f"missing_frame_policy must be one of {MISSING_POLICIES}, got {missing_frame_policy!r}"
            )
        if gt not in self._GT_CHOICES:
            raise ValueError(f"gt must be {_one_of(self._GT_CHOICES)}, got {gt!r}")
        if validate not in _VALIDATE:
            raise ValueError(f"validate must be {_one_of(_VALIDATE)}, got {validate!r}")
        frame_ids = tuple(int(f) for f in frame_ids)
        if not frame_ids or frame_ids[0] != 0 or len(set(frame_ids)) != len(frame_ids):
            raise ValueError(f"frame_ids must start with 0 and be distinct, got {frame_ids}")
        if height <= 0 or width <= 0:
            raise ValueError(f"height and width must be positive, got ({height}, {width})")
        self.root = Path(root)
        if not self.root.is_dir():
            raise ValueError(f"root folder does not exist: {self.root}")
        self.height, self.width = int(height), int(width)
        self.frame_ids = frame_ids
        self.policy = missing_frame_policy
        self.gt = gt
        self.native_gt = bool(native_gt)
        self._augmenter: Any = None
        if augment:
            from dyna_geom.data.transforms import FrameConsistentAugment

            self._augmenter = FrameConsistentAugment()

    def _collect(self, entries: Iterable[Any], validate: str, label: str, where: str) -> None:
        """``self.samples`` from :meth:`_resolve` of every split entry (``None`` = skipped), then
        ``self.missing``, one log line under ``label``, and an error ``no usable frames
        {where}`` if nothing is left."""
        self._sizes: dict[Path, tuple[int, int]] = {}
        report = MissingReport(self.policy)
        self.samples = []
        for entry in entries:
            sample = self._resolve(entry, report, validate)
            if sample is not None:
                self.samples.append(sample)
        self._sizes.clear()
        self.missing = report.as_dict()
        report.log(label)
        if not self.samples:
            raise ValueError(f"no usable frames {where}: {self.missing}")

    def _frames(
        self,
        target: Path,
        path_of: Callable[[int], Path],
        where: str,
        report: MissingReport,
        validate: str,
    ) -> tuple[list[Path], list[bool], tuple[int, int] | None] | None:
        """``(paths, valid, size)`` of the frames ``path_of(f)`` for ``f`` in ``frame_ids``
        under the missing-neighbour policy (``None``: the line is skipped); ``size`` is the
        target's ``(H, W)`` after validation (``None`` with ``validate="none"``)."""
        paths: list[Path] = []
        valid: list[bool] = []
        for f in self.frame_ids:
            p = path_of(f)
            if p.is_file():
                paths.append(p)
                valid.append(True)
                continue
            if self.policy == "error":
                raise ValueError(f"{where}: missing neighbour frame {f:+d}: {p}")
            report.add(str(p), skipped=self.policy == "skip")
            if self.policy == "skip":
                return None
            paths.append(target)
            valid.append(False)
        size = None
        if validate != "none":
            sizes = {p: self._size_of(p) for p in dict.fromkeys(paths)}
            if validate == "full":
                for p in sizes:
                    read_rgb(p)
            size = sizes[target]
        return paths, valid, size

    def _size_of(self, path: Path) -> tuple[int, int]:
        """Image size from the header, read once per file however many split lines use it."""
        if path not in self._sizes:
            self._sizes[path] = image_size(path)
        return self._sizes[path]

    @abc.abstractmethod
    def _resolve(self, entry: Any, report: MissingReport, validate: str) -> dict[str, Any] | None:
        """The sample of one split entry, or ``None`` if the policy skips it."""

    @abc.abstractmethod
    def _split_label(self) -> str:
        """The split's name in messages."""

    @abc.abstractmethod
    def load_gt(self, index: int) -> np.ndarray:
        """The ground-truth depth of item ``index`` at its native resolution."""

    def __len__(self) -> int:
        return len(self.samples)

    def __repr__(self) -> str:
        return (
            f"{self._NAME}(split={self._split_label()!r}, items={len(self)}, height={self.height}, "
            f"width={self.width}, frame_ids={self.frame_ids}, missing_frame_policy={self.policy!r}, "
            f"gt={self.gt!r})"
        )

    def _item(
        self, index: int, frames: list[np.ndarray], K: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """The item of ``index`` from its decoded ``frames`` (target first) and the ``(1, 3, 3)``
        float64 ``K`` of their native size."""
        h0, w0 = frames[0].shape[:2]
        image = np.stack([resize_rgb(f, self.height, self.width) for f in frames])
        from dyna_geom.geometry import scale_intrinsics

        K = scale_intrinsics(K, self.width / w0, self.height / h0)[0].float()
        item: dict[str, torch.Tensor] = {
            "image": torch.from_numpy(image),
            "K": K,
            "frame_valid": torch.tensor(self.samples[index]["valid"]),
            "index": torch.tensor(index, dtype=torch.int64),
        }
        if self.gt is not None:
            depth = self.load_gt(index)
            if not self.native_gt:
                depth = resample_sparse_depth(depth, self.height, self.width)
            item["depth"] = torch.from_numpy(depth)[None]
        if self._augmenter is not None:
            if self.native_gt and "depth" in item:
                raise ValueError("augment=True needs native_gt=False (GT must follow the flip)")
            item = self._augmenter(item)
        return item
