"""dyna_geom: geometry-vision layers for self-supervised depth estimation in dynamic scenes.

The conventions every public function follows (images ``(B, C, H, W)`` in [0, 1], depth
``(B, 1, H, W)``, pixel intrinsics ``K`` ``(B, 3, 3)`` with pixel centres at integer
coordinates, poses ``a_T_b``) are written down in ``docs/conventions.md``.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
