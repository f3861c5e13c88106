"""dyna_geom: geometry-vision layers for self-supervised depth estimation in dynamic scenes.

The conventions every public function follows (images ``(B, C, H, W)`` in [0, 1], depth
``(B, 1, H, W)``, pixel intrinsics ``K`` ``(B, 3, 3)`` with pixel centres at integer
coordinates, poses ``a_T_b``) are written down in ``docs/conventions.md``.

Input validation: shapes, dtypes and the relations between arguments are always checked; the
value checks (NaN/Inf inputs, singular intrinsics), which read tensor data and synchronise an
accelerator, run while :func:`checks_enabled` is true (the default) and are switched off with
:func:`set_checks` (``dyna_geom.set_checks(False)``, or ``with dyna_geom.set_checks(False):``)
or the environment variable ``DYNA_GEOM_CHECKS=0``.
"""

from dyna_geom._checks import checks_enabled, set_checks

__version__ = "0.1.0"

__all__ = ["__version__", "set_checks", "checks_enabled"]
