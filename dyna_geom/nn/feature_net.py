"""A small feature autoencoder for the feature-metric loss (Shu et al., ECCV 2020).

Shu et al. use a ResNet-50 autoencoder pretrained on the training images; here it is small and
trains from scratch beside the depth network. Its features, at half the image's resolution and
bounded by ``tanh``, feed :func:`~dyna_geom.losses.feature_error` through the warp; its loss is
:func:`~dyna_geom.losses.feature_autoencoder_loss`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from dyna_geom._checks import check_bchw
from dyna_geom._reflect import ReflectionPad1
from dyna_geom.nn.decoders import ConvBlock

__all__ = ["FeatureAutoencoder"]


def _down(cin: int, cout: int) -> nn.Sequential:
    """A reflection-padded stride-2 3x3 convolution and ELU."""
    return nn.Sequential(ReflectionPad1(), nn.Conv2d(cin, cout, 3, stride=2), nn.ELU(inplace=True))


class FeatureAutoencoder(nn.Module):
    """Image -> ``tanh`` features at half resolution -> image at half resolution.

    The encoder has two stride-2 stages (``width`` and ``2 * width`` channels) and fuses the
    quarter-resolution stage back into the half-resolution one (a U-Net step), so that each
    feature sees about 20 pixels of the image. The decoder maps the features back to an image
    at their resolution (sigmoid).

    Args:
        channels: feature channels ``C``.
        width: channels of the first stage.

    Shape:
        - image: ``(B, 3, H, W)``, ``H`` and ``W`` multiples of 4.
        - :meth:`encode`: ``(B, C, H/2, W/2)`` in ``(-1, 1)``.
        - ``forward``: ``(features, reconstruction (B, 3, H/2, W/2))``.

    Example:
        >>> net = FeatureAutoencoder(channels=8)
        >>> features, reconstruction = net(torch.rand(2, 3, 16, 32))
        >>> tuple(features.shape), tuple(reconstruction.shape)
        ((2, 8, 8, 16), (2, 3, 8, 16))
    """

    def __init__(self, channels: int = 16, width: int = 16) -> None:
        super().__init__()
        if channels < 1 or width < 1:
            raise ValueError(f"channels and width must be >= 1, got {channels} and {width}")
        self.channels = channels
        self.width = width
        self.stage1 = nn.Sequential(_down(3, width), ConvBlock(width, width))
        self.stage2 = nn.Sequential(_down(width, 2 * width), ConvBlock(2 * width, 2 * width))
        self.fuse = nn.Sequential(ReflectionPad1(), nn.Conv2d(3 * width, channels, 3))
        self.decoder = nn.Sequential(
            ConvBlock(channels, width), ReflectionPad1(), nn.Conv2d(width, 3, 3)
        )

    def encode(self, image: torch.Tensor) -> torch.Tensor:
        """The features ``(B, C, H/2, W/2)`` of ``image`` ``(B, 3, H, W)``."""
        check_bchw(image, "image", 3)
        if image.shape[-2] % 4 or image.shape[-1] % 4:
            raise ValueError(
                f"image height and width must be multiples of 4, got {tuple(image.shape[-2:])}"
            )
        half = self.stage1(image)
        quarter = self.stage2(half)
        up = F.interpolate(quarter, size=half.shape[-2:], mode="bilinear", align_corners=False)
        return torch.tanh(self.fuse(torch.cat([half, up], 1)))

    def decode(self, features: torch.Tensor) -> torch.Tensor:
        """The image ``(B, 3, h, w)`` in ``[0, 1]`` decoded from ``features`` ``(B, C, h, w)``."""
        return torch.sigmoid(self.decoder(features))

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        features = self.encode(image)
        return features, self.decode(features)

    def extra_repr(self) -> str:
        return f"channels={self.channels}, width={self.width}"
