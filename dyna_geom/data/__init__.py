"""Datasets: the built-in synthetic dynamic-scene benchmark, KITTI raw and Cityscapes sequences.

Every dataset returns DESIGN.md's item dict: ``"image"`` ``(S, 3, H, W)`` ordered as the
dataset's ``frame_ids`` (target first), ``"K"`` ``(3, 3)`` pixel intrinsics at the item's
resolution, and where the data has them ``"depth"`` ``(1, H, W)`` (0 = no measurement),
``"dynamic_mask"``, ``"instance"``, ``"motion"`` ``(S-1, 3, H, W)`` and ``"pose"``
``(S-1, 4, 4)`` (true ``src_T_tgt``).
"""

from dyna_geom.data.synthetic import SyntheticScenes, source_visibility

__all__ = ["SyntheticScenes", "source_visibility"]
