"""The assembled depth networks: Dyna-DepthFormer's and the Monodepth2-style baseline's.

- :mod:`.protocol`          :class:`DepthNet`, what the task calls (and what ``uses_sources``
  means), and its :class:`DepthNetOutput`
- :mod:`.config`            :class:`DepthModelConfig`, the fields every depth network shares
- :mod:`.dyna_depthformer`  :class:`DynaDepthNet` and its :class:`DynaDepthNetConfig`
- :mod:`.single_frame`      :class:`SingleFrameDepthNet` (the baseline)

Layers point one way: this package imports the layers (:mod:`dyna_geom.nn`,
:mod:`dyna_geom.geometry`); the application (:mod:`dyna_geom.selfsup`) imports it.
"""

from dyna_geom.models.config import DepthModelConfig
from dyna_geom.models.dyna_depthformer import DynaDepthNet, DynaDepthNetConfig
from dyna_geom.models.protocol import DepthNet, DepthNetOutput
from dyna_geom.models.single_frame import SingleFrameDepthNet

__all__ = [
    "DepthNet",
    "DepthNetOutput",
    "DepthModelConfig",
    "DynaDepthNet",
    "DynaDepthNetConfig",
    "SingleFrameDepthNet",
]
