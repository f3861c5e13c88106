"""Motion network (paper, section III-C): shared pair encoder, pose head, motion-field head.

One :class:`~dyna_geom.nn.ResNetEncoder` with ``num_input_images=2`` encodes image pairs. The
pose head (monodepth2's ``PoseDecoder``) gives the ego-motion ``src_T_tgt``; the motion-field
head gives the residual per-pixel translation ``T_res`` (``X_s = R X_t + t + T_res(p)``), and
:meth:`MotionNet.refine` runs the paper's iterative refinement
``T_res <- T_res + M(I_t, I_{s->t})``.
"""

from __future__ import annotations

import os

import torch
import torch.nn.functional as F
from torch import nn

from dyna_geom._checks import check_bchw, check_same_batch, check_same_hw
from dyna_geom._reflect import ReflectionPad1
from dyna_geom.geometry import pose_from_axis_angle
from dyna_geom.nn._checkpoint import checkpoint_bn
from dyna_geom.nn.decoders import ConvBlock
from dyna_geom.nn.resnet import ResNetEncoder
from dyna_geom.warping import warp

__all__ = ["MotionNet", "PoseHead", "MotionFieldHead"]


class PoseHead(nn.Module):
    """monodepth2's ``PoseDecoder`` for one frame pair: 1x1 squeeze, three convs, global mean.

    Output ``(axis_angle (B, 3), translation (B, 3))``, scaled by ``scale`` (monodepth2: 0.01
    for both) and, if given, the translation by ``translation_scale`` instead (see
    ``docs/training.md``, "The pose network's scales and prior").

    Args:
        in_channels: channels of the encoder's last feature map.
        hidden: channels of the squeeze and the three convolutions.
        scale: scale of both outputs, > 0.
        translation_scale: scale of the translation output, > 0 (default: ``scale``).
    """

    def __init__(
        self,
        in_channels: int,
        hidden: int = 256,
        scale: float = 0.01,
        translation_scale: float | None = None,
    ) -> None:
        super().__init__()
        if scale <= 0 or (translation_scale is not None and translation_scale <= 0):
            raise ValueError(
                f"scale and translation_scale must be > 0, got {scale} and {translation_scale}"
            )
        self.scale = scale
        self.translation_scale = scale if translation_scale is None else translation_scale
        self.squeeze = nn.Conv2d(in_channels, hidden, 1)
        self.pose_0 = nn.Conv2d(hidden, hidden, 3, padding=1)
        self.pose_1 = nn.Conv2d(hidden, hidden, 3, padding=1)
        self.pose_2 = nn.Conv2d(hidden, 6, 1)

    def forward(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = F.relu(self.squeeze(feat))
        x = F.relu(self.pose_0(x))
        x = F.relu(self.pose_1(x))
        out = self.pose_2(x).mean((2, 3))
        return out[:, :3] * self.scale, out[:, 3:] * self.translation_scale


class MotionFieldHead(nn.Module):
    """U-Net style decoder over the pair features -> ``(B, 3, H, W)`` translation field.

    monodepth2-style upsampling decoder (ConvBlock, nearest x2, skip concat, ConvBlock) down to
    stride ``output_stride``; the last 3x3 convolution is initialised to zero (weights and
    bias), so the field is exactly zero at initialisation (training starts rigid). With
    ``output_stride > 1`` the field is predicted on that coarser grid and repeated (nearest) to
    the input size: one translation per ``s x s`` cell.
    """

    def __init__(
        self,
        num_ch_enc: list[int],
        num_ch_dec: tuple[int, ...] = (16, 32, 64, 128, 256),
        scale: float = 1.0,
        output_stride: int = 1,
    ) -> None:
        super().__init__()
        if output_stride not in (1, 2, 4, 8, 16):
            raise ValueError(f"output_stride must be 1, 2, 4, 8 or 16, got {output_stride}")
        self.scale = scale
        self.output_stride = output_stride
        self.last_level = output_stride.bit_length() - 1  # decoder level i has stride 2**i
        self.up0 = nn.ModuleList()
        self.up1 = nn.ModuleList()
        cin = num_ch_enc[4]
        for i in range(4, self.last_level - 1, -1):
            self.up0.append(ConvBlock(cin, num_ch_dec[i]))
            skip = num_ch_enc[i - 1] if i > 0 else 0
            self.up1.append(ConvBlock(num_ch_dec[i] + skip, num_ch_dec[i]))
            cin = num_ch_dec[i]
        last = nn.Conv2d(cin, 3, 3)
        nn.init.zeros_(last.weight)
        assert last.bias is not None
        nn.init.zeros_(last.bias)
        self.out = nn.Sequential(ReflectionPad1(), last)

    def forward(self, features: list[torch.Tensor], size: tuple[int, int]) -> torch.Tensor:
        x = features[4]
        for k, i in enumerate(range(4, self.last_level - 1, -1)):
            x = self.up0[k](x)
            target = features[i - 1].shape[-2:] if i > 0 else size
            x = F.interpolate(x, size=target, mode="nearest")
            if i > 0:
                x = torch.cat([x, features[i - 1]], 1)
            x = self.up1[k](x)
        out = self.out(x) * self.scale
        if out.shape[-2:] != size:
            out = F.interpolate(out, size=size, mode="nearest")
        return out


class MotionNet(nn.Module):
    """Shared pair encoder + pose head + motion-field head, with iterative refinement.

    Args:
        num_layers: ResNet depth of the shared encoder (18, 34, 50).
        weights: optional local torchvision checkpoint for the encoder (conv1 repeated for the
            pair, as monodepth2).
        pose_scale: scale of the pose head's output (monodepth2: 0.01).
        translation_scale: scale of its translation output (default: ``pose_scale``; see
            :class:`PoseHead`).
        motion_scale: scale of the motion head's output (default 0.01, like the pose head).
        width: the encoder's base width (see :class:`~dyna_geom.nn.ResNetEncoder`).
        init_translation: initial translation of the pose head (a motion prior, e.g.
            ``(0, 0, -v)`` for a camera driving forward: points of the earlier frame come
            closer); default zero (Monodepth2). See ``docs/training.md``, "The pose network's
            scales and prior".
        field_scaling: what the motion head's output is: ``"metric"`` (the paper: a translation
            in metres, ``Delta T = head``) or ``"depth"`` (a translation relative to the target
            depth, ``Delta T = D_t * head`` with ``D_t`` detached; an image-space displacement
            then maps to the same output at every distance). See
            ``docs/studies/motion-field.md``, "Rung 1".
        field_stride: the motion head predicts one translation per ``field_stride`` pixels
            square (1: per pixel, the paper; see :class:`MotionFieldHead`).
        checkpoint_refinement: gradient-checkpoint every refinement pass of :meth:`refine`
            (``torch.utils.checkpoint``, non-reentrant): a pass keeps only its output field and
            warp for the backward and recomputes its activations there. The loss and the
            gradients are the same as without it; it costs one more forward of each pass.
            An attribute of the same name, settable after construction.

    Convention:
        Poses are ``src_T_tgt`` (target-frame points into the source frame) built with
        :func:`dyna_geom.geometry.pose_from_axis_angle`. The network always sees the pair in
        temporal order, as monodepth2: for a source after the target (``t+1``) the input is
        ``(I_t, I_s)`` and the output is used as is; for a source before it (``t-1``,
        ``source_before_target=True``) the input is ``(I_s, I_t)`` and the transform is
        inverted (``invert=True``). The motion field is ``(B, 3, H, W)`` in the source camera
        frame at the full input resolution.

    Example:
        >>> net = MotionNet(18)
        >>> img_t, img_s = torch.rand(1, 3, 64, 96), torch.rand(1, 3, 64, 96)
        >>> net.pose(img_t, img_s).shape, net.motion_field(img_t, img_s).abs().max().item()
        (torch.Size([1, 4, 4]), 0.0)
        >>> net.checkpoint_refinement = True  # memory-lean refinement from now on
    """

    def __init__(
        self,
        num_layers: int = 18,
        weights: str | os.PathLike[str] | None = None,
        pose_scale: float = 0.01,
        motion_scale: float = 0.01,
        width: int = 64,
        init_translation: tuple[float, float, float] = (0.0, 0.0, 0.0),
        translation_scale: float | None = None,
        checkpoint_refinement: bool = False,
        field_scaling: str = "metric",
        field_stride: int = 1,
    ) -> None:
        super().__init__()
        if field_scaling not in ("metric", "depth"):
            raise ValueError(f"field_scaling must be 'metric' or 'depth', got {field_scaling!r}")
        self.checkpoint_refinement = checkpoint_refinement
        self.field_scaling = field_scaling
        self.encoder = ResNetEncoder(num_layers, num_input_images=2, weights=weights, width=width)
        self.pose_head = PoseHead(
            self.encoder.num_channels[-1], scale=pose_scale, translation_scale=translation_scale
        )
        if any(init_translation):
            # a motion prior: the head starts at this translation of the later frame relative
            # to the earlier one (b_T_a for the pair (a, b) in temporal order)
            with torch.no_grad():
                bias = self.pose_head.pose_2.bias
                assert bias is not None
                bias[3:] = torch.tensor(init_translation) / self.pose_head.translation_scale
        self.motion_head = MotionFieldHead(
            self.encoder.num_channels, scale=motion_scale, output_stride=field_stride
        )

    @staticmethod
    def _check_pair(image_tgt: torch.Tensor, image_src: torch.Tensor) -> None:
        check_bchw(image_tgt, "image_tgt", channels=3)
        check_bchw(image_src, "image_src", channels=3)
        check_same_batch([("image_tgt", image_tgt), ("image_src", image_src)])
        check_same_hw([("image_tgt", image_tgt), ("image_src", image_src)])

    def pose(
        self, image_tgt: torch.Tensor, image_src: torch.Tensor, source_before_target: bool = False
    ) -> torch.Tensor:
        """Ego-motion ``src_T_tgt`` ``(B, 4, 4)`` from the pair (see the class convention)."""
        self._check_pair(image_tgt, image_src)
        if source_before_target:
            feats = self.encoder(torch.cat([image_src, image_tgt], 1))
        else:
            feats = self.encoder(torch.cat([image_tgt, image_src], 1))
        axis_angle, translation = self.pose_head(feats[-1])
        return pose_from_axis_angle(axis_angle, translation, invert=source_before_target)

    def motion_field(
        self,
        image_tgt: torch.Tensor,
        image_src_warped: torch.Tensor,
        depth_tgt: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Residual translation ``Delta T`` ``(B, 3, H, W)`` from ``(I_t, I_{s->t})``;
        ``depth_tgt`` ``(B, 1, H, W)`` is needed (and only used) with ``field_scaling="depth"``."""
        self._check_pair(image_tgt, image_src_warped)
        feats = self.encoder(torch.cat([image_tgt, image_src_warped], 1))
        out = self.motion_head(feats, (image_tgt.shape[-2], image_tgt.shape[-1]))
        if self.field_scaling == "metric":
            return out
        if depth_tgt is None:
            raise ValueError("motion_field needs depth_tgt when field_scaling='depth'")
        return out * depth_tgt.detach().to(out.dtype)

    def refine(
        self,
        image_tgt: torch.Tensor,
        image_src: torch.Tensor,
        depth_tgt: torch.Tensor,
        src_T_tgt: torch.Tensor,
        K: torch.Tensor,
        iterations: int = 1,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The paper's iterative refinement (section III-C, "Iterative Refinement").

        ``T_res = 0``; ``I_{s->t} = warp(I_s, D_t, src_T_tgt, K)``; then ``iterations`` times:
        ``T_res <- T_res + motion_field(I_t, I_{s->t})`` and re-warp with ``motion=T_res``.

        With :attr:`checkpoint_refinement` (and gradients enabled) each pass -- motion field and
        re-warp -- is gradient-checkpointed: the same values and gradients, with the pass's
        activations recomputed during the backward. The recomputation normalises with the same
        batch statistics without updating the BatchNorm running statistics again, so the
        buffers also end as without checkpointing.

        Returns:
            ``(motion (B, 3, H, W), image_src_in_tgt (B, 3, H, W), valid (B, 1, H, W))``;
            with ``iterations=0`` the motion is zero and the warp is the rigid one.
        """
        if iterations < 0:
            raise ValueError(f"iterations must be >= 0, got {iterations}")
        self._check_pair(image_tgt, image_src)
        motion = torch.zeros_like(image_tgt[:, :3])
        warped, valid = warp(image_src, depth_tgt, src_T_tgt, K)
        lean = self.checkpoint_refinement and torch.is_grad_enabled()
        for _ in range(iterations):
            inputs = (image_tgt, image_src, depth_tgt, src_T_tgt, K, motion, warped)
            if lean:
                motion, warped, valid = checkpoint_bn(self, self._refine_pass, *inputs)
            else:
                motion, warped, valid = self._refine_pass(*inputs)
        return motion, warped, valid

    def _refine_pass(
        self,
        image_tgt: torch.Tensor,
        image_src: torch.Tensor,
        depth_tgt: torch.Tensor,
        src_T_tgt: torch.Tensor,
        K: torch.Tensor,
        motion: torch.Tensor,
        warped: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One refinement iteration: add the field of ``(I_t, I_{s->t})``, re-warp."""
        motion = motion + self.motion_field(image_tgt, warped, depth_tgt)
        warped, valid = warp(image_src, depth_tgt, src_T_tgt, K, motion=motion)
        return motion, warped, valid
