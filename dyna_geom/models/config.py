"""The model settings every depth network shares: :class:`DepthModelConfig`."""

from __future__ import annotations

from dataclasses import dataclass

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
        pose_translation_scale: output scale of the pose head's translation (``None``: as
            ``pose_scale``; see :class:`~dyna_geom.nn.PoseHead`).
        pose_init_translation: initial pose-head translation, a forward-motion prior for
            training from scratch (Monodepth2: zero).
        init_depth: the depth the untrained depth network starts around (``None``: the sigmoid
            midpoint, about ``2 * min_depth``). With ``pose_init_translation`` it sets the
            scale the self-supervised depth starts at: keep their ratio near the scene's
            (motion per frame / typical depth) and their size such that the scene's near and
            far depths fit inside ``[min_depth, max_depth]``.
        decoder_channels: HR-Depth decoder channels per level (HR-Depth: 16 .. 256).
    """

    encoder_layers: int = 18
    encoder_weights: str | None = None
    encoder_width: int = 64
    pose_layers: int = 18
    pose_weights: str | None = None
    pose_width: int = 64
    pose_scale: float = 0.01
    pose_translation_scale: float | None = None
    pose_init_translation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    init_depth: float | None = None
    decoder_channels: tuple[int, int, int, int, int] = (16, 32, 64, 128, 256)
