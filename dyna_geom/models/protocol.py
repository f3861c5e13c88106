"""What the task calls on a depth network: the :class:`DepthNet` protocol.

Example:
    >>> from dyna_geom.models import DepthModelConfig, SingleFrameDepthNet
    >>> net = SingleFrameDepthNet(DepthModelConfig(encoder_width=8, decoder_channels=(4, 4, 8, 8, 16)))
    >>> isinstance(net, DepthNet), net.uses_sources
    (True, False)
"""

from __future__ import annotations

from typing import Protocol, TypedDict, runtime_checkable

import torch

__all__ = ["DepthNet", "DepthNetOutput"]


class DepthNetOutput(TypedDict):
    """What a :class:`DepthNet` returns.

    Attributes:
        disp: ``{scale: (B, 1, H / 2^scale, W / 2^scale)}`` sigmoid disparities in [0, 1],
            scale 0 the finest (the input's size).
        coarse_disp: an extra ``(B, 1, h, w)`` sigmoid disparity trained as one more scale
            (Dyna-DepthFormer's coarse head), or ``None``.
    """

    disp: dict[int, torch.Tensor]
    coarse_disp: torch.Tensor | None


@runtime_checkable
class DepthNet(Protocol):
    """A depth network as :class:`~dyna_geom.selfsup.SelfSupervisedDepthTask` calls it (an
    ``nn.Module``; :class:`~dyna_geom.models.DynaDepthNet` and
    :class:`~dyna_geom.models.SingleFrameDepthNet` implement it).

    ``net(image_tgt, images_src, src_T_tgt, K) -> DepthNetOutput``

    Attributes:
        uses_sources: whether the depth depends on the source frames and their poses. If
            ``False`` the network ignores ``images_src`` and ``src_T_tgt`` (a caller may pass
            empty lists): its depth needs the target frame only, so prediction needs no previous
            frame and a refined pose cannot change the depth. If ``True`` the network reads the
            sources where given (and still runs, on the target alone, without them).

    Shape:
        - image_tgt: ``(B, 3, H, W)`` in [0, 1].
        - images_src: a list of ``(B, 3, H, W)``, one per source frame (may be empty).
        - src_T_tgt: a list of ``(B, 4, 4)``, one per source (maps target points into it).
        - K: ``(B, 3, 3)`` pixel intrinsics at ``H x W``.
    """

    uses_sources: bool

    def __call__(
        self,
        image_tgt: torch.Tensor,
        images_src: list[torch.Tensor],
        src_T_tgt: list[torch.Tensor],
        K: torch.Tensor,
    ) -> DepthNetOutput: ...
