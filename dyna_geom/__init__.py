"""dyna_geom: geometry-vision layers for self-supervised depth estimation in dynamic scenes.

The conventions every public function follows (images ``(B, C, H, W)`` in [0, 1], depth
``(B, 1, H, W)``, pixel intrinsics ``K`` ``(B, 3, 3)`` with pixel centres at integer
coordinates, poses ``a_T_b``) are written down in ``docs/conventions.md``.

Input validation: shapes, dtypes and the relations between arguments are always checked; the
value checks (NaN/Inf inputs, singular intrinsics), which read tensor data and synchronise an
accelerator, run while :func:`checks_enabled` is true (the default) and are switched off with
:func:`set_checks` (``dyna_geom.set_checks(False)``, or ``with dyna_geom.set_checks(False):``)
or the environment variable ``DYNA_GEOM_CHECKS=0``.

A trained model on your own frames: :class:`dyna_geom.DepthPredictor` (``docs/predictor.md``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from dyna_geom._checks import checks_enabled, set_checks
from dyna_geom._version import __version__

if TYPE_CHECKING:
    from dyna_geom.selfsup.predictor import DepthPredictor

__all__ = ["__version__", "set_checks", "checks_enabled", "DepthPredictor"]


def __getattr__(name: str) -> Any:
    """``dyna_geom.DepthPredictor`` (:mod:`dyna_geom.selfsup.predictor`), imported on first use
    so that ``import dyna_geom.geometry`` stays light."""
    if name == "DepthPredictor":
        from dyna_geom.selfsup.predictor import DepthPredictor

        return DepthPredictor
    raise AttributeError(f"module 'dyna_geom' has no attribute {name!r}")
