"""The model settings every depth network shares: :class:`DepthModelConfig`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Literal

from dyna_geom.nn.decoders import depth_to_sigmoid

__all__ = ["DepthModelConfig"]


@dataclass
class DepthModelConfig:
    """The model fields every depth recipe shares (its ``ModelConfig`` subclasses this and adds
    its own): the depth encoder, the pose network (:class:`~dyna_geom.nn.MotionNet`, built by
    :func:`~dyna_geom.selfsup.builders.build_motion_net`), the decoder widths and the initial
    depth. Defaults: Monodepth2's (ResNet-18 encoders at torchvision's width 64).

    Attributes:
        encoder_layers: depth-encoder ResNet (18, 34 or 50).
        encoder_weights: local torchvision checkpoint for the depth encoder (nothing is
            downloaded; ``None`` trains from scratch).
        encoder_width: base width of the depth encoder (torchvision: 64).
        pose_layers: MotionNet's shared pair encoder (Monodepth2's pose network: 18).
        pose_weights: local torchvision checkpoint for it.
        pose_width: base width of the pair encoder (torchvision: 64).
        pose_scale: output scale of the pose head (Monodepth2: 0.01, tuned for
            ImageNet-initialised encoders).
        pose_init_translation: initial pose-head translation, a forward-motion prior for
            training from scratch (Monodepth2: zero).
        decoder_channels: HR-Depth decoder channels per level (HR-Depth: 16 .. 256).
        decoder_norm: GroupNorm in the depth decoder's 3x3 blocks (beyond HR-Depth, which has
            none; :class:`~dyna_geom.nn.HRDepthDecoder` ``norm``).
        checkpoint_encoder: gradient-checkpoint the depth encoder's residual blocks
            (:class:`~dyna_geom.nn.ResNetEncoder` ``checkpoint_blocks``), and
        checkpoint_refinement: MotionNet's refinement passes (``MotionNet``'s
            ``checkpoint_refinement``): the same loss and gradients with less memory, for one
            more forward of what they checkpoint (see ``docs/training.md``, "Memory-lean
            training").
        motion_scale: output scale of MotionNet's motion-field head (0.01, like the pose
            head's).
        init_depth: the depth in metres (inside ``task.min_depth .. task.max_depth``) the
            untrained depth decoder starts around (:func:`~dyna_geom.nn.depth_to_sigmoid`
            sets the bias of its disparity heads, and of the coarse head where there is one);
            ``None``: PyTorch's default bias, a sigmoid of about 0.5 (0.2 m with Monodepth2's
            range). Fixed poses (``task.pose_source=ground_truth``) need a start that fits
            their scale, see docs/studies/depth-gates.md.
        feature_channels: feature channels of the autoencoder of the feature-metric loss
            (:class:`~dyna_geom.nn.FeatureAutoencoder`; built only with
            ``loss.feature_metric > 0``).
        motion_field_scaling: ``"metric"`` (the paper: the head gives metres) or ``"depth"``
            (the head gives a translation relative to the target depth; see
            :class:`~dyna_geom.nn.MotionNet` ``field_scaling``).
    """

    #: Options removed after their study measured them worse (docs/studies/earlier-presets.md
    #: keeps the rows).
    REMOVED_KEYS: ClassVar[dict[str, tuple[Any, str]]] = {
        "pose_translation_scale": (
            None,
            "a knob for experiments that measured no better (docs/studies/earlier-presets.md); "
            "dyna_geom.nn.PoseHead(translation_scale=...) remains",
        ),
    }

    encoder_layers: int = 18
    encoder_weights: str | None = None
    encoder_width: int = 64
    pose_layers: int = 18
    pose_weights: str | None = None
    pose_width: int = 64
    pose_scale: float = 0.01
    pose_init_translation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    decoder_channels: tuple[int, int, int, int, int] = (16, 32, 64, 128, 256)
    decoder_norm: bool = False
    checkpoint_encoder: bool = False
    checkpoint_refinement: bool = False
    motion_scale: float = 0.01
    motion_field_scaling: Literal["metric", "depth"] = "metric"
    init_depth: float | None = None
    feature_channels: int = 8

    def init_disp(self, min_depth: float, max_depth: float) -> float | None:
        """The sigmoid output of :attr:`init_depth` in the depth range ``min_depth ..
        max_depth`` (``init_disp`` of :class:`~dyna_geom.nn.HRDepthDecoder`); ``None`` without
        one.

        Example:
            >>> round(DepthModelConfig(init_depth=8.0).init_disp(0.1, 100.0), 4)
            0.0115
        """
        if self.init_depth is None:
            return None
        if not min_depth < self.init_depth < max_depth:
            raise ValueError(
                f"model.init_depth must lie strictly inside the task's depth range "
                f"({min_depth}, {max_depth}), got {self.init_depth}"
            )
        return depth_to_sigmoid(self.init_depth, min_depth, max_depth)
