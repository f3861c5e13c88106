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
``paper_cityscapes`` (need ``data.root``, and ``model.encoder_weights`` /
``model.pose_weights`` for the paper's ImageNet start), ``smoke`` (tests, < 1 minute).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field, replace

from dyna_geom.engine.config import PresetRegistry
from dyna_geom.engine.trainer import TrainerConfig
from dyna_geom.models import DynaDepthNet, DynaDepthNetConfig
from dyna_geom.selfsup.cli import RecipeSpec, main
from dyna_geom.selfsup.configs import (
    DataConfig,
    EvalConfig,
    LossConfig,
    cityscapes_data,
    cpu_alignment,
    cpu_budget,
    cpu_optim,
    cpu_schedule,
    cpu_two_view,
    cpu_widths,
    smoke_budget,
)
from dyna_geom.selfsup.loader import build_task as build_depth_task
from dyna_geom.selfsup.task import SelfSupervisedDepthTask
from dyna_geom.selfsup.task_config import ScheduleConfig, TaskConfig

#: The networks' settings (the recipe's ``cfg.model``): :class:`~dyna_geom.models.DynaDepthNetConfig`.
ModelConfig = DynaDepthNetConfig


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


def build_task(cfg: DynaDepthFormerConfig) -> SelfSupervisedDepthTask:
    """The Dyna-DepthFormer task from its config."""
    return build_depth_task(cfg, DynaDepthNet)


PRESETS = PresetRegistry("dyna_depthformer")


@PRESETS.register("paper")
def paper() -> DynaDepthFormerConfig:
    """The paper's settings (section IV-B) at 192x640, on the synthetic scenes.

    Batch 4 per GPU on 4 GPUs = a global batch of 16 (``train.batch_size`` is global; on one
    GPU use ``train.batch_size=4`` and, by the linear scaling rule, ``task.optim.lr=5e-5``).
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
    """The paper's KITTI Eigen setting: ``data.root`` and the split files are required.

    The paper starts both encoders from ImageNet: pass torchvision's checkpoints as
    ``model.encoder_weights=resnet50.pth`` (the depth encoder, ResNet-50) and
    ``model.pose_weights=resnet18.pth`` (the pose network's, ResNet-18); local files, nothing
    is downloaded. Without them the run trains from scratch, unlike the paper, and says so.
    """
    cfg = paper()
    cfg.preset, cfg.run_dir = "paper_kitti", "runs/dyna_depthformer_kitti"
    cfg.data = DataConfig(dataset="kitti", height=192, width=640)
    cfg.eval = EvalConfig(protocol="eigen")
    return cfg


@PRESETS.register("paper_cityscapes")
def paper_cityscapes() -> DynaDepthFormerConfig:
    """The paper's Cityscapes setting (``data.root`` required), test frames ``(0, -2)``.

    ImageNet weights as for ``paper_kitti``: ``model.encoder_weights=resnet50.pth`` and
    ``model.pose_weights=resnet18.pth``; without them the run trains from scratch and says so.
    """
    cfg = paper()
    cfg.preset, cfg.run_dir = "paper_cityscapes", "runs/dyna_depthformer_cityscapes"
    cfg.data = cityscapes_data(test_frame_ids=(0, -2))
    cfg.eval = EvalConfig(protocol="cityscapes")
    return cfg


@PRESETS.register("cpu")
def cpu() -> DynaDepthFormerConfig:
    """The main job, sized for 2 CPU cores and trained from scratch: ResNet-18 at half width
    (32), a half-width HR-Depth decoder (:func:`~dyna_geom.selfsup.configs.cpu_widths`), 64x224, 4 heads x 4 points on 64 channels at stride 16,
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
    accuracy (``docs/studies/precision-and-speed.md``)."""
    data, train, ev = cpu_budget()
    train = replace(train, precision="auto", channels_last=True)
    assert train.max_steps is not None
    return DynaDepthFormerConfig(
        preset="cpu",
        run_dir="runs/dyna_depthformer_cpu",
        model=ModelConfig(
            encoder_layers=18,
            **cpu_widths(),
            num_heads=4,
            num_points=4,
            attention_dim=64,
        ),
        data=data,
        task=TaskConfig(
            refine_iterations=1,
            optim=cpu_optim(),
            schedule=cpu_schedule(train.max_steps, motion_start_step=train.max_steps // 5),
            alignment=cpu_alignment(),
        ),
        train=train,
        eval=ev,
    )


@PRESETS.register("cpu_two_view")
def cpu_two_view_preset() -> DynaDepthFormerConfig:
    """The ``cpu`` preset with the pose from geometry instead of the pose network
    (:func:`~dyna_geom.selfsup.configs.cpu_two_view`)."""
    cfg: DynaDepthFormerConfig = cpu_two_view(cpu(), "runs/dyna_depthformer_cpu_two_view")
    return cfg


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
        task=TaskConfig(refine_iterations=1, schedule=ScheduleConfig(freeze_pose_epoch=None)),
        train=train,
        eval=ev,
    )


SPEC = RecipeSpec(
    name="dyna_depthformer",
    config_cls=DynaDepthFormerConfig,
    presets=PRESETS,
    default_preset="cpu_two_view",
    build_task=build_task,
)

if __name__ == "__main__":
    sys.exit(main(SPEC))
