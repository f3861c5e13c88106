"""Network layers: deformable attention, temporal cross-attention, encoders, decoders, motion.

See ``docs/layers.md`` for the output shapes and parameter counts at the paper's settings.
"""

from dyna_geom.nn.attention import DeformableAttention, deformable_attention
from dyna_geom.nn.decoders import CoarseDepthHead, HRDepthDecoder, depth_to_sigmoid, disp_to_depth
from dyna_geom.nn.feature_net import FeatureAutoencoder
from dyna_geom.nn.motion import MotionFieldHead, MotionNet, PoseHead
from dyna_geom.nn.resnet import ResNetEncoder, load_torchvision_weights
from dyna_geom.nn.temporal import (
    DeformableSelfAttention,
    TemporalCrossAttention,
    project_reference_points,
)

__all__ = [
    "deformable_attention",
    "DeformableAttention",
    "TemporalCrossAttention",
    "DeformableSelfAttention",
    "project_reference_points",
    "ResNetEncoder",
    "load_torchvision_weights",
    "HRDepthDecoder",
    "CoarseDepthHead",
    "disp_to_depth",
    "depth_to_sigmoid",
    "MotionNet",
    "PoseHead",
    "MotionFieldHead",
    "FeatureAutoencoder",
]
