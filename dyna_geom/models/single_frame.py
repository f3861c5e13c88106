"""The Monodepth2-style baseline's single-frame depth network."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from dyna_geom.models.config import DepthModelConfig
from dyna_geom.nn import HRDepthDecoder, ResNetEncoder, depth_to_sigmoid

__all__ = ["SingleFrameDepthNet"]


class SingleFrameDepthNet(nn.Module):
    """Encoder + decoder on the target frame only (the sources and poses are ignored)."""

    uses_sources = False

    def __init__(
        self, m: DepthModelConfig, min_depth: float = 0.1, max_depth: float = 100.0
    ) -> None:
        super().__init__()
        self.encoder = ResNetEncoder(
            m.encoder_layers, weights=m.encoder_weights, width=m.encoder_width
        )
        init_disp = (
            None if m.init_depth is None else depth_to_sigmoid(m.init_depth, min_depth, max_depth)
        )
        self.decoder = HRDepthDecoder(
            self.encoder.num_channels, num_ch_dec=m.decoder_channels, init_disp=init_disp
        )

    def forward(
        self,
        image_tgt: torch.Tensor,
        images_src: list[torch.Tensor],
        src_T_tgt: list[torch.Tensor],
        K: torch.Tensor,
    ) -> dict[str, Any]:
        return {"disp": self.decoder(self.encoder(image_tgt)), "coarse_disp": None}
