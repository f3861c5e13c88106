"""ResNet encoders (He et al., 2016) whose ``state_dict`` keys match torchvision's.

Written here so that torchvision is not a dependency; a user's local torchvision ImageNet
checkpoint file loads with ``weights=PATH`` (nothing is ever downloaded).
"""

from __future__ import annotations

import os
from collections.abc import Mapping

import torch
from torch import nn

from dyna_geom._checks import check_bchw
from dyna_geom.nn._checkpoint import checkpoint_bn

__all__ = ["ResNetEncoder", "BasicBlock", "Bottleneck", "load_torchvision_weights"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def _conv3x3(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)


def _downsample(cin: int, cout: int, stride: int) -> nn.Sequential | None:
    if stride == 1 and cin == cout:
        return None
    return nn.Sequential(nn.Conv2d(cin, cout, 1, stride=stride, bias=False), nn.BatchNorm2d(cout))


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with a residual (ResNet-18/34); torchvision's key names."""

    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = _conv3x3(inplanes, planes, stride)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = _conv3x3(planes, planes)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = _downsample(inplanes, planes, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    """1x1 - 3x3 - 1x1 bottleneck (ResNet-50), stride on the 3x3 (torchvision's "v1.5")."""

    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        out = planes * self.expansion
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = _conv3x3(planes, planes, stride)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, out, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _downsample(inplanes, out, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


_CONFIGS: dict[int, tuple[type[BasicBlock] | type[Bottleneck], tuple[int, int, int, int]]] = {
    18: (BasicBlock, (2, 2, 2, 2)),
    34: (BasicBlock, (3, 4, 6, 3)),
    50: (Bottleneck, (3, 4, 6, 3)),
}


def _read_state_dict(path: str | os.PathLike[str]) -> dict[str, torch.Tensor]:
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"weights file not found: {path!r} (nothing is downloaded)")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - report any unreadable file the same way
        raise ValueError(f"weights file {path!r} could not be read by torch.load: {exc}") from exc
    if isinstance(obj, Mapping) and "state_dict" in obj and isinstance(obj["state_dict"], Mapping):
        obj = obj["state_dict"]
    if not isinstance(obj, Mapping) or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in obj.items()
    ):
        raise ValueError(
            f"weights file {path!r} is not a state_dict (a mapping of parameter names to "
            f"tensors), got {type(obj).__name__}"
        )
    return dict(obj)


def load_torchvision_weights(encoder: ResNetEncoder, path: str | os.PathLike[str]) -> list[str]:
    """Load a local torchvision ResNet checkpoint into ``encoder``.

    Args:
        encoder: the :class:`ResNetEncoder` to fill.
        path: a file written by ``torch.save(torchvision_resnet.state_dict(), path)``
            (optionally wrapped as ``{"state_dict": ...}``).

    Returns:
        the checkpoint keys that were ignored (the classifier ``fc.*``).

    Convention:
        For ``num_input_images = n > 1`` a 3-channel ``conv1.weight`` is repeated ``n`` times
        along the input channels and divided by ``n`` (monodepth2's ``resnet_multiimage_input``),
        so a pair of identical images gives the single-image response.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: unreadable, not a state_dict, or keys/shapes that do not match this
            encoder (the message names the path and the first offending keys).
    """
    state = _read_state_dict(path)
    ignored = sorted(k for k in state if k.startswith("fc."))
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    n = encoder.num_input_images
    w = state.get("conv1.weight")
    if n > 1 and w is not None and w.dim() == 4 and w.shape[1] == 3:
        state["conv1.weight"] = torch.cat([w] * n, 1) / n
    own = encoder.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    wrong = [
        f"{k}: file {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
        for k in own
        if k in state and state[k].shape != own[k].shape
    ]
    if missing or unexpected or wrong:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing key(s) e.g. {missing[:5]}")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected key(s) e.g. {unexpected[:5]}")
        if wrong:
            parts.append(f"{len(wrong)} shape mismatch(es) e.g. {wrong[:3]}")
        raise ValueError(
            f"weights file {path!r} does not match ResNet-{encoder.num_layers} "
            f"(num_input_images={n}): " + "; ".join(parts)
        )
    encoder.load_state_dict(state, strict=True)
    return ignored


class ResNetEncoder(nn.Module):
    """ResNet-18/34/50 feature pyramid (monodepth2's ``ResnetEncoder``), torchvision keys.

    Args:
        num_layers: 18, 34 or 50.
        num_input_images: images concatenated along channels (2 for a pose/motion network).
        weights: ``None`` (random init, torchvision's scheme) or the path of a local
            torchvision checkpoint (see :func:`load_torchvision_weights`).
        width: channels of the stem and of ``layer1`` (torchvision: 64); the stages have
            ``width * (1, 2, 4, 8)`` planes. A narrower encoder (e.g. 32: about 4x fewer
            multiply-adds) is for training from scratch on a CPU; torchvision weights only
            fit ``width=64``.
        checkpoint_blocks: gradient-checkpoint every residual block (``torch.utils.checkpoint``,
            non-reentrant): a block keeps only its input for the backward and recomputes its
            activations there. The outputs, the gradients and the BatchNorm running statistics
            are the same as without it; it costs one more forward of the blocks. An attribute
            of the same name, settable after construction; without gradients (``no_grad``,
            inference) the blocks run plain.

    Shape:
        - image: :math:`(B, 3 n, H, W)`, values in [0, 1]
        - output: list of 5 maps at strides 2, 4, 8, 16, 32 with ``num_channels`` channels
          (``[64, 64, 128, 256, 512]`` for 18/34, ``[64, 256, 512, 1024, 2048]`` for 50);
          sizes ``ceil(H / s)`` (exact for ``H, W`` divisible by 32).

    Convention:
        Images are normalised inside with the ImageNet mean/std (per input image). Features:
        ``relu(bn1(conv1(x)))`` at stride 2, then ``layer1(maxpool(.))`` at 4, ``layer2..4``.
        ``state_dict`` keys are torchvision's (``conv1``, ``bn1``, ``layer1.0.conv1``, ...,
        ``layerK.0.downsample.{0,1}``); the classifier ``fc`` is absent (ignored on load), and
        the normalisation constants are non-persistent buffers (not in the ``state_dict``).

    Example:
        >>> enc = ResNetEncoder(18)
        >>> [tuple(f.shape[1:]) for f in enc(torch.rand(1, 3, 64, 96))]
        [(64, 32, 48), (64, 16, 24), (128, 8, 12), (256, 4, 6), (512, 2, 3)]
        >>> enc.checkpoint_blocks = True  # memory-lean training from now on
    """

    mean: torch.Tensor
    std: torch.Tensor

    def __init__(
        self,
        num_layers: int = 18,
        num_input_images: int = 1,
        weights: str | os.PathLike[str] | None = None,
        width: int = 64,
        checkpoint_blocks: bool = False,
    ) -> None:
        super().__init__()
        self.checkpoint_blocks = checkpoint_blocks
        if width < 8:
            raise ValueError(f"width must be >= 8, got {width}")
        if num_layers not in _CONFIGS:
            raise ValueError(f"num_layers must be one of 18, 34, 50, got {num_layers}")
        if num_input_images < 1:
            raise ValueError(f"num_input_images must be >= 1, got {num_input_images}")
        self.num_layers = num_layers
        self.num_input_images = num_input_images
        self.width = width
        block, counts = _CONFIGS[num_layers]
        self.conv1 = nn.Conv2d(3 * num_input_images, width, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        inplanes = width
        layers = []
        for i, (planes, count) in enumerate(zip((width, 2 * width, 4 * width, 8 * width), counts)):
            blocks = []
            for j in range(count):
                stride = 2 if (i > 0 and j == 0) else 1
                blocks.append(block(inplanes, planes, stride))
                inplanes = planes * block.expansion
            layers.append(nn.Sequential(*blocks))
        self.layer1, self.layer2, self.layer3, self.layer4 = layers
        e = block.expansion
        self.num_channels = [width, width * e, 2 * width * e, 4 * width * e, 8 * width * e]
        self.register_buffer(
            "mean", torch.tensor(IMAGENET_MEAN * num_input_images).view(1, -1, 1, 1), False
        )
        self.register_buffer(
            "std", torch.tensor(IMAGENET_STD * num_input_images).view(1, -1, 1, 1), False
        )
        self._init_weights()
        if weights is not None:
            load_torchvision_weights(self, weights)

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def extra_repr(self) -> str:
        lean = ", checkpoint_blocks=True" if self.checkpoint_blocks else ""
        return (
            f"num_layers={self.num_layers}, num_input_images={self.num_input_images}, "
            f"width={self.width}{lean}"
        )

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        check_bchw(image, "image", channels=3 * self.num_input_images)
        x = (image - self.mean.to(image.dtype)) / self.std.to(image.dtype)
        f0 = self.relu(self.bn1(self.conv1(x)))
        f1 = self._stage(self.layer1, self._max_pool(f0))
        f2 = self._stage(self.layer2, f1)
        f3 = self._stage(self.layer3, f2)
        f4 = self._stage(self.layer4, f3)
        return [f0, f1, f2, f3, f4]

    def _max_pool(self, x: torch.Tensor) -> torch.Tensor:
        """``self.maxpool(x)``, on a CPU computed channels-last and returned in ``x``'s layout:
        ATen's channels-last max pool is about 10x faster there than its NCHW kernel, with the
        same values, the same (first-maximum) indices and so the same gradient."""
        cl = torch.channels_last
        if x.device.type != "cpu" or x.is_contiguous(memory_format=cl):
            return self.maxpool(x)  # type: ignore[no-any-return]
        return self.maxpool(x.contiguous(memory_format=cl)).contiguous()  # type: ignore[no-any-return]

    def _stage(self, layer: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
        """``layer(x)``, with :attr:`checkpoint_blocks` one checkpoint per residual block."""
        if not (self.checkpoint_blocks and torch.is_grad_enabled()):
            return layer(x)  # type: ignore[no-any-return]
        for block in layer:
            x = checkpoint_bn(block, block, x)
        return x
