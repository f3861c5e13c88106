"""Depth decoders: the HR-Depth decoder (Lyu et al., AAAI 2021) and a coarse single-scale head.

The HR-Depth decoder refines the encoder pyramid with nested dense skip connections (UNet++
style nodes ``X_ij``) and feature-fusion squeeze-excitation (fSE) blocks, and predicts a sigmoid
disparity at 4 scales. The coarse head gives the single-scale depth used for the reference
points of the temporal cross-attention (paper, section III-B).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from dyna_geom._checks import check_bchw, check_tensor
from dyna_geom._reflect import ReflectionPad1

__all__ = [
    "HRDepthDecoder",
    "CoarseDepthHead",
    "disp_to_depth",
    "depth_to_sigmoid",
    "ConvBlock",
    "FSEBlock",
]


def disp_to_depth(
    disp: torch.Tensor, min_depth: float = 0.1, max_depth: float = 100.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Map a sigmoid output to a disparity in ``[1/max_depth, 1/min_depth]`` and its depth.

    Args:
        disp: sigmoid output in ``[0, 1]``, any shape (typically ``(B, 1, H, W)``).
        min_depth: depth at ``disp = 1``.
        max_depth: depth at ``disp = 0``.

    Returns:
        ``(scaled_disp, depth)`` with ``depth = 1 / scaled_disp`` (monodepth2's
        ``disp_to_depth``).

    Example:
        >>> scaled, depth = disp_to_depth(torch.tensor([0.0, 1.0]), 0.1, 100.0)
        >>> depth
        tensor([100.0000,   0.1000])
    """
    check_tensor(disp, "disp")
    if not 0 < min_depth < max_depth:
        raise ValueError(
            f"min_depth and max_depth must satisfy 0 < min_depth < max_depth, "
            f"got {min_depth} and {max_depth}"
        )
    min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
    scaled = min_disp + (max_disp - min_disp) * disp
    return scaled, 1.0 / scaled


def depth_to_sigmoid(depth: float, min_depth: float = 0.1, max_depth: float = 100.0) -> float:
    """The inverse of :func:`disp_to_depth`: the sigmoid output whose depth is ``depth``.

    Used to start a disparity head at a chosen depth (see ``init_disp`` of
    :class:`HRDepthDecoder`).

    Example:
        >>> s = depth_to_sigmoid(3.0, 0.1, 100.0)
        >>> round(float(disp_to_depth(torch.tensor(s), 0.1, 100.0)[1]), 6)
        3.0
    """
    if not 0 < min_depth < max_depth:
        raise ValueError(
            f"min_depth and max_depth must satisfy 0 < min_depth < max_depth, "
            f"got {min_depth} and {max_depth}"
        )
    if not min_depth < depth < max_depth:
        raise ValueError(f"depth must lie strictly inside ({min_depth}, {max_depth}), got {depth}")
    min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
    return (1.0 / depth - min_disp) / (max_disp - min_disp)


def _init_sigmoid_bias(head: nn.Module, target: float | None, name: str) -> None:
    """Set the bias of ``head``'s last convolution so the sigmoid of its output starts near
    ``target`` (None: keep PyTorch's default)."""
    if target is None:
        return
    if not 0.0 < target < 1.0:
        raise ValueError(f"{name} must lie in (0, 1), got {target}")
    conv = [m for m in head.modules() if isinstance(m, nn.Conv2d)][-1]
    assert conv.bias is not None
    nn.init.constant_(conv.bias, float(torch.logit(torch.tensor(target, dtype=torch.float64))))


def group_norm(channels: int) -> nn.GroupNorm:
    """GroupNorm over ``channels`` in groups of up to 8 channels' worth: ``gcd(8, channels)``
    groups (8 for the decoder's widths of 16 and more)."""
    return nn.GroupNorm(math.gcd(8, channels), channels)


class ConvBlock(nn.Sequential):
    """Reflection-padded 3x3 convolution followed by ELU (monodepth2's ``ConvBlock``); with
    ``norm``, a :func:`group_norm` between them (and the convolution without a bias)."""

    def __init__(self, cin: int, cout: int, norm: bool = False) -> None:
        conv = nn.Conv2d(cin, cout, 3, bias=not norm)
        super().__init__(
            ReflectionPad1(), conv, *([group_norm(cout)] if norm else []), nn.ELU(inplace=True)
        )


class _Conv3x3(nn.Sequential):
    def __init__(self, cin: int, cout: int) -> None:
        super().__init__(ReflectionPad1(), nn.Conv2d(cin, cout, 3))


def _upsample_to(x: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, size=ref.shape[-2:], mode="nearest")


class FSEBlock(nn.Module):
    """Feature-fusion squeeze-excitation: upsample the high feature, concatenate the skips,
    re-weight channels by a squeeze-excitation (reduction 16), fuse by a 1x1 conv + ReLU."""

    def __init__(self, high_channels: int, low_channels: int, out_channels: int) -> None:
        super().__init__()
        c = high_channels + low_channels
        hidden = max(c // 16, 1)
        self.fc = nn.Sequential(
            nn.Linear(c, hidden, bias=False),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, c, bias=False),
            nn.Sigmoid(),
        )
        self.conv_se = nn.Conv2d(c, out_channels, 1)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, high: torch.Tensor, low: list[torch.Tensor]) -> torch.Tensor:
        x = torch.cat([_upsample_to(high, low[0]), *low], 1)
        y = self.fc(x.mean((2, 3)))[:, :, None, None]
        return self.relu(self.conv_se(x * y))


class _NestNode(nn.Module):
    """A plain nested node: upsampled high + skips -> (1x1 reduce) -> ConvBlock."""

    def __init__(self, in_channels: int, out_channels: int, reduce: bool, norm: bool) -> None:
        super().__init__()
        self.downsample = (
            nn.Conv2d(in_channels, 2 * out_channels, 1, bias=False) if reduce else None
        )
        self.conv = ConvBlock(2 * out_channels if reduce else in_channels, out_channels, norm)

    def forward(self, high: torch.Tensor, low: list[torch.Tensor]) -> torch.Tensor:
        x = torch.cat([_upsample_to(high, low[0]), *low], 1)
        if self.downsample is not None:
            x = self.downsample(x)
        return self.conv(x)


class HRDepthDecoder(nn.Module):
    """HR-Depth decoder: nested dense skips + fSE blocks, sigmoid disparity at 4 scales.

    Node ``X_ij`` (row ``i`` = pyramid level at stride ``2^(i+1)``, column ``j``) is computed
    from ``X_{i+1, j-1}`` (3x3 ConvBlock, upsampled) and all ``X_{i, 0..j-1}``; the nodes
    ``X_31, X_22, X_13, X_04`` use an fSE block, the others a ConvBlock (with a 1x1 reduction
    for ``j > 1``). Disparities: scale 0 from ``X_04`` upsampled to full resolution, scale 1 from
    ``X_04``, scale 2 from ``X_13``, scale 3 from ``X_22``.

    Args:
        num_ch_enc: encoder channels at strides 2..32 (5 entries, e.g.
            ``ResNetEncoder.num_channels``).
        scales: output scales, a subset of ``(0, 1, 2, 3)``.
        num_output_channels: channels of each disparity map.
        num_ch_dec: decoder channels per row (HR-Depth's ``[16, 32, 64, 128, 256]``).
        init_disp: the sigmoid output the untrained decoder starts around (the bias of the
            disparity convolutions is ``logit(init_disp)``; ``None``: PyTorch's default bias,
            i.e. about 0.5). :func:`depth_to_sigmoid` turns a starting depth into it.
        norm: a :func:`group_norm` in every 3x3 block (beyond HR-Depth, which has none; the
            fSE blocks and the disparity heads stay as they are).

    Shape:
        - features: list of 5 maps ``(B, num_ch_enc[k], H / 2^(k+1), W / 2^(k+1))``
        - output: ``dict`` ``{scale: (B, num_output_channels, H / 2^scale, W / 2^scale)}``
          in ``(0, 1)`` for the requested scales (``H, W`` divisible by 32 for exact sizes)

    .. note::
        HR-Depth's code ties the node channels to ResNet-18's (``X_ij`` takes
        ``num_ch_enc[i]`` channels), which does not run with ResNet-50. Here a node ``X_ij``
        (``j >= 1``) has ``num_ch_dec[i+1]`` channels and every 3x3 ConvBlock takes the channels
        its input actually has; for ResNet-18 this is layer-for-layer HR-Depth's decoder.

    Example:
        >>> dec = HRDepthDecoder([64, 64, 128, 256, 512])
        >>> feats = [torch.rand(1, c, 64 // s, 96 // s) for c, s in
        ...          zip([64, 64, 128, 256, 512], [2, 4, 8, 16, 32])]
        >>> {k: tuple(v.shape) for k, v in dec(feats).items()}
        {0: (1, 1, 64, 96), 1: (1, 1, 32, 48), 2: (1, 1, 16, 24), 3: (1, 1, 8, 12)}
    """

    ATTENTION_NODES = ("31", "22", "13", "04")
    ORDER = ("01", "11", "21", "31", "02", "12", "22", "03", "13", "04")
    SOURCE = {0: "up", 1: "04", 2: "13", 3: "22"}

    def __init__(
        self,
        num_ch_enc: Sequence[int],
        scales: Sequence[int] = (0, 1, 2, 3),
        num_output_channels: int = 1,
        num_ch_dec: Sequence[int] = (16, 32, 64, 128, 256),
        init_disp: float | None = None,
        norm: bool = False,
    ) -> None:
        super().__init__()
        if len(num_ch_enc) != 5 or len(num_ch_dec) != 5:
            raise ValueError(
                f"num_ch_enc and num_ch_dec must have 5 entries, got {list(num_ch_enc)} "
                f"and {list(num_ch_dec)}"
            )
        if not set(scales) <= {0, 1, 2, 3} or len(scales) == 0:
            raise ValueError(f"scales must be a non-empty subset of (0, 1, 2, 3), got {scales}")
        self.num_ch_enc = [int(c) for c in num_ch_enc]
        self.num_ch_dec = [int(c) for c in num_ch_dec]
        self.scales = tuple(sorted(scales))
        self.norm = norm
        enc, dec = self.num_ch_enc, self.num_ch_dec

        def channels(i: int, j: int) -> int:
            return enc[i] if j == 0 else dec[i + 1]

        self.up_convs = nn.ModuleDict()  # ConvBlock on the high input X_{i+1, j-1}
        self.nodes = nn.ModuleDict()
        for node in self.ORDER:
            i, j = int(node[0]), int(node[1])
            hi, hj = i + 1, j - 1
            self.up_convs[f"{hi}{hj}"] = ConvBlock(channels(hi, hj), dec[hi], norm)
            low = enc[i] + dec[i + 1] * (j - 1)
            if node in self.ATTENTION_NODES:
                self.nodes[node] = FSEBlock(dec[hi], low, dec[i + 1])
            else:
                self.nodes[node] = _NestNode(dec[hi] + low, dec[i + 1], j > 1, norm)
        self.final_up = ConvBlock(dec[1], dec[0], norm)
        self.final = ConvBlock(dec[0], dec[0], norm)
        self.disp_convs = nn.ModuleDict(
            {str(s): _Conv3x3(dec[s], num_output_channels) for s in self.scales}
        )
        for head in self.disp_convs.values():
            _init_sigmoid_bias(head, init_disp, "init_disp")

    def extra_repr(self) -> str:
        return f"num_ch_enc={self.num_ch_enc}, scales={self.scales}, norm={self.norm}"

    def forward(self, features: Sequence[torch.Tensor]) -> dict[int, torch.Tensor]:
        if len(features) != 5:
            raise ValueError(f"features must be a list of 5 maps, got {len(features)}")
        x: dict[str, torch.Tensor] = {}
        for k, (f, c) in enumerate(zip(features, self.num_ch_enc)):
            check_bchw(f, f"features[{k}]", channels=c)
            x[f"{k}0"] = f
        for node in self.ORDER:
            i, j = int(node[0]), int(node[1])
            high = self.up_convs[f"{i + 1}{j - 1}"](x[f"{i + 1}{j - 1}"])
            x[node] = self.nodes[node](high, [x[f"{i}{m}"] for m in range(j)])
        outputs: dict[int, torch.Tensor] = {}
        for s in self.scales:
            if s == 0:
                up = F.interpolate(self.final_up(x["04"]), scale_factor=2.0, mode="nearest")
                src = self.final(up)
            else:
                src = x[self.SOURCE[s]]
            outputs[s] = torch.sigmoid(self.disp_convs[str(s)](src))
        return outputs


class CoarseDepthHead(nn.Module):
    """Auxiliary single-scale depth at the feature resolution (the reference-point depth).

    Args:
        in_channels: channels of the feature map.
        hidden_channels: channels of the hidden ConvBlock.
        min_depth, max_depth: range of :func:`disp_to_depth`.
        init_depth: the depth the untrained head starts around (``None``: PyTorch's default
            bias, a sigmoid of about 0.5, i.e. about ``2 * min_depth``).

    Shape:
        - feat: :math:`(B, C, h, w)`
        - output: ``(disp, depth)``, both :math:`(B, 1, h, w)`; ``disp`` is the sigmoid in
          ``(0, 1)``, ``depth`` in ``[min_depth, max_depth]``

    Example:
        >>> disp, depth = CoarseDepthHead(32)(torch.rand(2, 32, 6, 20))
        >>> disp.shape, bool((depth >= 0.1).all() and (depth <= 100).all())
        (torch.Size([2, 1, 6, 20]), True)
    """

    def __init__(
        self,
        in_channels: int,
        hidden_channels: int = 64,
        min_depth: float = 0.1,
        max_depth: float = 100.0,
        init_depth: float | None = None,
    ) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.min_depth = min_depth
        self.max_depth = max_depth
        self.block = ConvBlock(in_channels, hidden_channels)
        self.out = _Conv3x3(hidden_channels, 1)
        if init_depth is not None:
            _init_sigmoid_bias(
                self.out, depth_to_sigmoid(init_depth, min_depth, max_depth), "init_depth"
            )

    def extra_repr(self) -> str:
        return (
            f"in_channels={self.in_channels}, min_depth={self.min_depth}, "
            f"max_depth={self.max_depth}"
        )

    def forward(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        check_bchw(feat, "feat", channels=self.in_channels)
        disp = torch.sigmoid(self.out(self.block(feat)))
        _, depth = disp_to_depth(disp, self.min_depth, self.max_depth)
        return disp, depth
