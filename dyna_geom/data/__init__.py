"""Datasets: the built-in synthetic dynamic-scene benchmark, KITTI raw and Cityscapes sequences.

Every dataset returns the item dict of ``docs/conventions.md`` ("Datasets"): ``"image"``
``(S, 3, H, W)`` ordered as the dataset's ``frame_ids`` (target first), ``"K"`` ``(3, 3)``
pixel intrinsics at the item's resolution, and where the data has them ``"depth"``
``(1, H, W)`` (0 = no measurement), ``"dynamic_mask"``, ``"instance"``, ``"motion"``
``(S-1, 3, H, W)`` and ``"pose"`` ``(S-1, 4, 4)`` (true ``src_T_tgt``). Real-data items add
``"frame_valid"`` ``(S,)`` (False where the missing-frame policy ``"repeat"`` stood the target
in for a missing neighbour).

The KITTI ground-truth export is the command ``python -m dyna_geom.data.export_gt_depth``
(function :func:`dyna_geom.data.kitti.export_gt_depth`).
"""

from dyna_geom.data.cityscapes import CityscapesSequences, disparity_to_depth, read_camera_json
from dyna_geom.data.kitti import KITTIRaw, generate_depth_map, load_gt_depths, read_calib_file
from dyna_geom.data.synthetic import SyntheticScenes, source_visibility
from dyna_geom.data.transforms import (
    FrameConsistentAugment,
    color_jitter_item,
    hflip_item,
    resize_item,
)

__all__ = [
    "SyntheticScenes",
    "KITTIRaw",
    "CityscapesSequences",
    "FrameConsistentAugment",
    "resize_item",
    "hflip_item",
    "color_jitter_item",
    "source_visibility",
    "generate_depth_map",
    "read_calib_file",
    "load_gt_depths",
    "read_camera_json",
    "disparity_to_depth",
]
