"""The Monodepth2-style baseline's single-frame depth network."""

from __future__ import annotations

import torch
from torch import nn

from dyna_geom.models.config import DepthModelConfig
from dyna_geom.models.protocol import DepthNetOutput
from dyna_geom.nn import HRDepthDecoder, ResNetEncoder

__all__ = ["SingleFrameDepthNet"]


class SingleFrameDepthNet(nn.Module):
    """Encoder + decoder on the target frame only: the Monodepth2-style baseline's depth network
    (a :class:`~dyna_geom.models.DepthNet` with ``uses_sources = False``; the sources and poses
    are ignored).

    Args:
        m: the model settings (``encoder_*``, ``decoder_channels``, ``checkpoint_encoder``).
        min_depth, max_depth: the depth range of the recipes' network factory
            (:data:`~dyna_geom.selfsup.loader.DepthNetFactory`); the sigmoid output does not
            depend on it.

    Shape:
        - image_tgt: ``(B, 3, H, W)``, ``H`` and ``W`` multiples of 32.
        - Output ``"disp"``: ``{s: (B, 1, H / 2^s, W / 2^s)}`` for ``s`` in 0..3.

    Example:
        >>> cfg = DepthModelConfig(encoder_width=8, decoder_channels=(4, 4, 8, 8, 16))
        >>> net = SingleFrameDepthNet(cfg).eval()
        >>> out = net(torch.rand(1, 3, 64, 96), [], [], torch.eye(3)[None])
        >>> sorted(out["disp"]), tuple(out["disp"][0].shape), out["coarse_disp"]
        ([0, 1, 2, 3], (1, 1, 64, 96), None)
    """

    uses_sources: bool = False

    def __init__(
        self, m: DepthModelConfig, min_depth: float = 0.1, max_depth: float = 100.0
    ) -> None:
        super().__init__()
        self.encoder = ResNetEncoder(
            m.encoder_layers,
            weights=m.encoder_weights,
            width=m.encoder_width,
            checkpoint_blocks=m.checkpoint_encoder,
        )
        self.decoder = HRDepthDecoder(
            self.encoder.num_channels,
            num_ch_dec=m.decoder_channels,
            init_disp=m.init_disp(min_depth, max_depth),
            norm=m.decoder_norm,
        )

    def forward(
        self,
        image_tgt: torch.Tensor,
        images_src: list[torch.Tensor],
        src_T_tgt: list[torch.Tensor],
        K: torch.Tensor,
    ) -> DepthNetOutput:
        """The disparities of ``image_tgt`` (the other arguments are ignored)."""
        return {"disp": self.decoder(self.encoder(image_tgt)), "coarse_disp": None}
