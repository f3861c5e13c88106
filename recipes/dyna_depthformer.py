"""Dyna-DepthFormer (Yan et al.): multi-frame self-supervised depth in dynamic scenes.

The paper's figure, wired from dyna_geom layers (no geometry, loss maths or loop here):

    I_t, I_s --MotionNet.pose-------------------------------> src_T_tgt
    I_t, I_s --ResNetEncoder--------------------------------> F_t^k, F_s^k
    F_t^16 ----CoarseDepthHead------------------------------> depth_coarse
    F_t^16, F_s^16, depth_coarse, src_T_tgt, K/16 --TemporalCrossAttention--> F_t'
    F_t' ------DeformableSelfAttention----------------------> F_t''
    F_t^k with F_t'' --HRDepthDecoder-----------------------> multi-scale disparity -> D_t
    D_t, I_s --MotionNet.refine (n iterations)--------------> T_res, I_s->t
    loss = 1 L_p + 0.01 L_st + 0.001 L_sd + 0.01 L_sp      (dyna_geom.objective)

Run ``python recipes/dyna_depthformer.py`` (the main job: CPU preset, synthetic scenes, results
table) or ``python recipes/dyna_depthformer.py --help``; presets: ``cpu`` (default), ``paper``
(the paper's settings at 192x640 on the synthetic scenes), ``paper_kitti``,
``paper_cityscapes`` (need ``data.root``), ``smoke`` (tests, < 1 minute).
"""

from __future__ import annotations

import functools
import sys
from dataclasses import dataclass, field, replace
from typing import Any

import torch
from torch import nn

from dyna_geom.engine.config import PresetRegistry
from dyna_geom.engine.trainer import TrainerConfig
from dyna_geom.geometry import scale_intrinsics
from dyna_geom.nn import (
    CoarseDepthHead,
    DeformableSelfAttention,
    HRDepthDecoder,
    ResNetEncoder,
    TemporalCrossAttention,
    depth_to_sigmoid,
)
from dyna_geom.selfsup.builders import build_evaluator, build_motion_net, build_objective
from dyna_geom.selfsup.cli import RecipeSpec, main
from dyna_geom.selfsup.configs import (
    DataConfig,
    DepthModelConfig,
    EvalConfig,
    LossConfig,
    cpu_alignment,
    cpu_budget,
    smoke_budget,
)
from dyna_geom.selfsup.task import SelfSupervisedDepthTask, TaskConfig


@dataclass
class ModelConfig(DepthModelConfig):
    """The networks: the fields both recipes share (:class:`~dyna_geom.selfsup.configs.DepthModelConfig`:
    depth encoder, pose network, decoder, initial depth) and the attention's. Defaults are the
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
        checkpoint_encoder: gradient-checkpoint the depth encoder's residual blocks
            (:class:`~dyna_geom.nn.ResNetEncoder` ``checkpoint_blocks``), and
        checkpoint_refinement: MotionNet's refinement passes (``MotionNet.checkpoint_refinement``):
            the same loss and gradients with less memory, for one more forward of what they
            checkpoint (ours: on in the ``paper`` presets; see ``docs/training.md``,
            "Memory-lean training").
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
    checkpoint_encoder: bool = False
    checkpoint_refinement: bool = False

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


@dataclass
class DynaDepthFormerConfig:
    """The whole recipe configuration (saved as ``config.yaml`` in each run)."""

    preset: str = "paper"
    run_dir: str = "runs/dyna_depthformer"
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainerConfig = field(default_factory=TrainerConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


class DynaDepthNet(nn.Module):
    """The depth network of Dyna-DepthFormer (section III-B), wiring only.

    ``forward(image_tgt, images_src, src_T_tgt, K)`` follows the depth-network protocol of
    :mod:`dyna_geom.selfsup.task`; with both attentions off it is the baseline
    encoder-decoder and uses no source frame.
    """

    def __init__(self, m: ModelConfig, min_depth: float, max_depth: float) -> None:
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
            nn.init.zeros_(self.proj_out.weight)
            nn.init.zeros_(self.proj_out.bias)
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
        init_disp = (
            None if m.init_depth is None else depth_to_sigmoid(m.init_depth, min_depth, max_depth)
        )
        self.decoder = HRDepthDecoder(channels, num_ch_dec=m.decoder_channels, init_disp=init_disp)

    def forward(
        self,
        image_tgt: torch.Tensor,
        images_src: list[torch.Tensor],
        src_T_tgt: list[torch.Tensor],
        K: torch.Tensor,
    ) -> dict[str, Any]:
        B = image_tgt.shape[0]
        use_sources = self.cross is not None and len(images_src) > 0
        frames = torch.cat([image_tgt, *images_src], 0) if use_sources else image_tgt
        feats = self.encoder(frames)
        feats_tgt = [f[:B] for f in feats]
        out: dict[str, Any] = {"coarse_disp": None}
        if self.uses_attention:
            f = feats_tgt[self.level]
            x = self.proj_in(f)
            if self.cross is not None and self.coarse is not None:
                coarse_disp, coarse_depth = self.coarse(f)
                out["coarse_disp"] = coarse_disp
                sources = feats[self.level][B:]
                feats_src = [self.proj_in(g) for g in sources.split(B)] if use_sources else []
                K_level = scale_intrinsics(K, 1.0 / self.stride)
                x = self.cross(
                    x, feats_src, coarse_depth, src_T_tgt if use_sources else [], K_level
                )
            if self.refine is not None:
                x = self.refine(x)
            feats_tgt[self.level] = f + self.proj_out(x)
        out["disp"] = self.decoder(feats_tgt)
        return out


def build_task(cfg: DynaDepthFormerConfig) -> SelfSupervisedDepthTask:
    """The Dyna-DepthFormer task from its config."""
    depth_net = DynaDepthNet(cfg.model, cfg.task.min_depth, cfg.task.max_depth)
    motion_net = build_motion_net(cfg.model)
    motion_net.checkpoint_refinement = cfg.model.checkpoint_refinement
    objective = build_objective(cfg.loss, cfg.task.use_motion)
    return SelfSupervisedDepthTask(
        depth_net,
        motion_net,
        objective,
        cfg.task,
        cfg.data.frame_ids,
        cfg.data.test_frame_ids,
        evaluator=functools.partial(build_evaluator, cfg.eval),
    )


PRESETS = PresetRegistry("dyna_depthformer")


@PRESETS.register("paper")
def paper() -> DynaDepthFormerConfig:
    """The paper's settings (section IV-B) at 192x640, on the synthetic scenes.

    Batch 4 per GPU on 4 GPUs = a global batch of 16 (``train.batch_size`` is global; on one
    GPU use ``train.batch_size=4`` and, by the linear scaling rule, ``task.lr=5e-5``).
    """
    return DynaDepthFormerConfig(
        preset="paper",
        run_dir="runs/dyna_depthformer_paper",
        model=ModelConfig(checkpoint_encoder=True, checkpoint_refinement=True),
        data=DataConfig(height=192, width=640, train_length=40000),
        task=TaskConfig(),
        loss=LossConfig(),
        train=TrainerConfig(
            epochs=25,
            batch_size=16,
            grad_clip_norm=None,
            ckpt_every_steps=2000,
            val_every_steps=2000,
            find_unused_parameters=True,
            num_workers=4,
        ),
    )


@PRESETS.register("paper_kitti")
def paper_kitti() -> DynaDepthFormerConfig:
    """The paper's KITTI Eigen setting: ``data.root`` and the split files are required."""
    cfg = paper()
    cfg.preset, cfg.run_dir = "paper_kitti", "runs/dyna_depthformer_kitti"
    cfg.data = DataConfig(dataset="kitti", height=192, width=640)
    cfg.eval = EvalConfig(protocol="eigen")
    return cfg


@PRESETS.register("paper_cityscapes")
def paper_cityscapes() -> DynaDepthFormerConfig:
    """The paper's Cityscapes setting (``data.root`` required), test frames ``(0, -2)``."""
    cfg = paper()
    cfg.preset, cfg.run_dir = "paper_cityscapes", "runs/dyna_depthformer_cityscapes"
    cfg.data = DataConfig(
        dataset="cityscapes",
        height=192,
        width=512,
        frame_ids=(0, -1, 1),
        test_frame_ids=(0, -2),
        train_split="train",
        val_split="val",
        test_split="test",
    )
    cfg.eval = EvalConfig(protocol="cityscapes")
    return cfg


@PRESETS.register("cpu")
def cpu() -> DynaDepthFormerConfig:
    """The main job, sized for 2 CPU cores and trained from scratch: ResNet-18 at half width
    (32), a half-width HR-Depth decoder, 64x224, 4 heads x 4 points on 64 channels at stride 16,
    one refinement iteration, Adam 5e-4 (x0.1 for the sixth epoch, the paper's 15-of-25 drop
    in miniature); photometric pose alignment refines the pose network's pose at every step
    and at test time (:func:`~dyna_geom.selfsup.configs.cpu_alignment`), the rotation only for
    the first fifth of the steps, after which the motion field joins (a rigid warm-up);
    the pose head starts from a forward-motion prior (translation (0, 0, -0.02)), without which
    a pose network trained from scratch settled on a sideways motion in our runs. The
    data/loop budget is shared with the baseline
    (:func:`~dyna_geom.selfsup.configs.cpu_budget`); this recipe trains with
    ``train.precision="auto"`` (bf16 where the CPU or GPU computes it natively, else float32)
    and ``train.channels_last=true``, the fastest settings measured, at the float32 runs'
    accuracy (``docs/results.md``)."""
    data, train, ev = cpu_budget()
    assert train.max_steps is not None
    train = replace(train, precision="auto", channels_last=True)
    return DynaDepthFormerConfig(
        preset="cpu",
        run_dir="runs/dyna_depthformer_cpu",
        model=ModelConfig(
            encoder_layers=18,
            encoder_width=32,
            pose_width=32,
            decoder_channels=(8, 16, 32, 64, 128),
            pose_init_translation=(0.0, 0.0, -0.02),
            num_heads=4,
            num_points=4,
            attention_dim=64,
        ),
        data=data,
        task=TaskConfig(
            refine_iterations=1,
            lr=5e-4,
            lr_drop_epoch=5,
            freeze_pose_epoch=None,
            motion_start_step=train.max_steps // 5,
            **cpu_alignment(train.max_steps),
        ),
        train=train,
        eval=ev,
    )


@PRESETS.register("smoke")
def smoke() -> DynaDepthFormerConfig:
    """For tests: a few steps on tiny images (< 1 minute)."""
    data, train, ev = smoke_budget()
    return DynaDepthFormerConfig(
        preset="smoke",
        run_dir="runs/dyna_depthformer_smoke",
        model=ModelConfig(
            encoder_layers=18, num_heads=2, num_points=2, attention_dim=16, ffn_dim=32
        ),
        data=data,
        task=TaskConfig(refine_iterations=1, freeze_pose_epoch=None),
        train=train,
        eval=ev,
    )


SPEC = RecipeSpec(
    name="dyna_depthformer",
    config_cls=DynaDepthFormerConfig,
    presets=PRESETS,
    default_preset="cpu",
    build_task=build_task,
)

if __name__ == "__main__":
    sys.exit(main(SPEC))
