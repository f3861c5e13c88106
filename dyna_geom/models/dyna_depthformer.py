"""The depth network of Dyna-DepthFormer (Yan et al., section III-B) and its settings."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from dyna_geom.geometry import scale_intrinsics
from dyna_geom.models.config import DepthModelConfig
from dyna_geom.models.protocol import DepthNetOutput
from dyna_geom.nn import (
    CoarseDepthHead,
    DeformableSelfAttention,
    HRDepthDecoder,
    ResNetEncoder,
    TemporalCrossAttention,
)

__all__ = ["DynaDepthNetConfig", "DynaDepthNet"]


@dataclass
class DynaDepthNetConfig(DepthModelConfig):
    """The networks: the fields both recipes share (:class:`~dyna_geom.models.DepthModelConfig`:
    depth encoder, pose network, decoder, initial depth, memory-lean training) and the attention's. Defaults are the
    paper's (section IV-B) unless marked "ours".

    Attributes:
        encoder_layers: depth-encoder ResNet (paper: 50; ImageNet pre-trained in the paper,
            ``encoder_weights``). The pose network is MotionNet's shared pair encoder (ours:
            ResNet-18, as Monodepth2's pose network).
        num_heads: attention heads M (paper: 8).
        num_points: sampling points K per head (paper: 4; Table III ablates 1, 2, 4, 8).
        cross_attention: the temporal cross-attention (Table III "w/o cross-attn").
        self_attention: the self-attention refinement (Table III "w/o self-attn").
        attention_stride: the feature level the attention runs on (ours: 16, i.e. 12x40 at
            192x640; the paper does not say).
        attention_dim: channels inside the attention blocks (ours: 256; the level's features
            are projected in and added back through a zero-initialised projection).
        ffn_dim: feed-forward width of the attention blocks (ours: 4 x attention_dim).
        detach_geometry: stop gradients from the attention into coarse depth and pose.
    """

    encoder_layers: int = 50
    num_heads: int = 8
    num_points: int = 4
    cross_attention: bool = True
    self_attention: bool = True
    attention_stride: int = 16
    attention_dim: int = 256
    ffn_dim: int | None = None
    detach_geometry: bool = False

    def __post_init__(self) -> None:
        if self.attention_stride not in (4, 8, 16, 32):
            raise ValueError(
                f"model.attention_stride must be 4, 8, 16 or 32, got {self.attention_stride}"
            )
        if self.num_points < 1 or self.num_heads < 1:
            raise ValueError(
                f"model.num_points and model.num_heads must be >= 1, got {self.num_points}, {self.num_heads}"
            )
        if self.attention_dim % self.num_heads:
            raise ValueError(
                f"model.attention_dim ({self.attention_dim}) must be divisible by model.num_heads ({self.num_heads})"
            )


class DynaDepthNet(nn.Module):
    """The depth network of Dyna-DepthFormer (section III-B), wiring only: a
    :class:`~dyna_geom.models.DepthNet`.

    ResNet encoder on every frame -> coarse depth head on the target's features at
    ``attention_stride`` -> temporal cross-attention to the sources' features at the coarse
    depth's reference points -> deformable self-attention -> HR-Depth decoder. With the
    cross-attention off (``uses_sources = False``) it uses no source frame; with both attentions
    off it is the baseline encoder-decoder.

    Args:
        m: the model settings (:class:`DynaDepthNetConfig`).
        min_depth, max_depth: the range of :func:`~dyna_geom.nn.disp_to_depth` (the coarse
            head's).

    Shape:
        - image_tgt, images_src[i]: ``(B, 3, H, W)``, ``H`` and ``W`` multiples of 32.
        - src_T_tgt[i]: ``(B, 4, 4)``; K: ``(B, 3, 3)`` at ``H x W``.
        - Output ``"disp"``: ``{s: (B, 1, H / 2^s, W / 2^s)}`` for ``s`` in 0..3;
          ``"coarse_disp"``: ``(B, 1, H / stride, W / stride)`` or ``None``.

    Example:
        >>> cfg = DynaDepthNetConfig(encoder_layers=18, encoder_width=8,
        ...     decoder_channels=(4, 4, 8, 8, 16), num_heads=2, num_points=2, attention_dim=8)
        >>> net = DynaDepthNet(cfg, 0.1, 100.0).eval()
        >>> img, K, T = torch.rand(1, 3, 64, 96), torch.eye(3)[None] * 50, torch.eye(4)[None]
        >>> out = net(img, [img], [T], K)
        >>> net.uses_sources, tuple(out["disp"][0].shape), tuple(out["coarse_disp"].shape)
        (True, (1, 1, 64, 96), (1, 1, 4, 6))
    """

    uses_sources: bool

    def __init__(self, m: DynaDepthNetConfig, min_depth: float, max_depth: float) -> None:
        super().__init__()
        self.encoder = ResNetEncoder(
            m.encoder_layers,
            weights=m.encoder_weights,
            width=m.encoder_width,
            checkpoint_blocks=m.checkpoint_encoder,
        )
        channels = self.encoder.num_channels
        self.level = {2: 0, 4: 1, 8: 2, 16: 3, 32: 4}[m.attention_stride]
        self.stride = m.attention_stride
        c = channels[self.level]
        self.uses_attention = m.cross_attention or m.self_attention
        self.uses_sources = m.cross_attention  # the depth depends on the source frames and poses
        self.coarse: CoarseDepthHead | None = None
        self.cross: TemporalCrossAttention | None = None
        self.refine: DeformableSelfAttention | None = None
        if self.uses_attention:
            self.proj_in = nn.Conv2d(c, m.attention_dim, 1)
            self.proj_out = nn.Conv2d(m.attention_dim, c, 1)
            for p in self.proj_out.parameters():  # weight and bias: the blocks start as identity
                nn.init.zeros_(p)
        ffn = m.ffn_dim or 4 * m.attention_dim
        if m.cross_attention:
            self.coarse = CoarseDepthHead(
                c, min_depth=min_depth, max_depth=max_depth, init_depth=m.init_depth
            )
            self.cross = TemporalCrossAttention(
                m.attention_dim,
                m.num_heads,
                m.num_points,
                ffn_dim=ffn,
                detach_geometry=m.detach_geometry,
            )
        if m.self_attention:
            self.refine = DeformableSelfAttention(
                m.attention_dim, m.num_heads, m.num_points, ffn_dim=ffn
            )
        self.decoder = HRDepthDecoder(
            channels,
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
        """The disparities of ``image_tgt`` (the sources are used where given and
        ``uses_sources``)."""
        B = image_tgt.shape[0]
        use_sources = self.cross is not None and len(images_src) > 0
        frames = torch.cat([image_tgt, *images_src], 0) if use_sources else image_tgt
        feats = self.encoder(frames)
        feats_tgt = [f[:B] for f in feats]
        coarse_out: torch.Tensor | None = None
        if self.uses_attention:
            f = feats_tgt[self.level]
            x = self.proj_in(f)
            if self.cross is not None and self.coarse is not None:
                coarse_disp, coarse_depth = self.coarse(f)
                coarse_out = coarse_disp
                sources = feats[self.level][B:]
                feats_src = [self.proj_in(g) for g in sources.split(B)] if use_sources else []
                K_level = scale_intrinsics(K, 1.0 / self.stride)
                x = self.cross(
                    x, feats_src, coarse_depth, src_T_tgt if use_sources else [], K_level
                )
            if self.refine is not None:
                x = self.refine(x)
            feats_tgt[self.level] = f + self.proj_out(x)
        return {"disp": self.decoder(feats_tgt), "coarse_disp": coarse_out}
