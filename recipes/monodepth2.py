"""The Monodepth2-style baseline (Godard et al. 2019), from the same dyna_geom layers.

Single-frame depth (ResNet encoder + HR-Depth decoder, the decoder Dyna-DepthFormer uses, so the
comparison isolates the attention and the motion field), a pose network (the pose head of
:class:`~dyna_geom.nn.MotionNet`), and the same objective without the motion terms:

    I_t --ResNetEncoder--HRDepthDecoder--> multi-scale disparity -> D_t
    I_t, I_s --MotionNet.pose--> src_T_tgt
    loss = min-reprojection (SSIM + L1, auto-mask, validity) + 0.001 edge-aware smoothness

Training frames ``(0, -1, 1)``; at test time the network sees ``I_t`` only. Same commands as
``recipes/dyna_depthformer.py``; presets ``cpu`` (default; the same data and step budget as
Dyna-DepthFormer's), ``paper`` (Monodepth2's KITTI settings at 192x640 on the synthetic
scenes), ``paper_kitti``, ``paper_cityscapes`` (the same settings on the data and protocol of
Dyna-DepthFormer's presets; need ``data.root``, and ``model.encoder_weights`` /
``model.pose_weights`` for Monodepth2's ImageNet start), ``smoke``.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from typing import Any

from dyna_geom.engine.config import PresetRegistry
from dyna_geom.engine.trainer import TrainerConfig
from dyna_geom.models import SingleFrameDepthNet
from dyna_geom.selfsup.cli import RecipeSpec, main
from dyna_geom.selfsup.configs import (
    DataConfig,
    DepthModelConfig,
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
from dyna_geom.selfsup.task_config import OptimConfig, ScheduleConfig, TaskConfig


@dataclass
class ModelConfig(DepthModelConfig):
    """The networks: exactly the fields both recipes share
    (:class:`~dyna_geom.selfsup.configs.DepthModelConfig`), with Monodepth2's defaults
    (ResNet-18 depth and pose encoders)."""


@dataclass
class Monodepth2Config:
    """The whole recipe configuration (saved as ``config.yaml`` in each run)."""

    preset: str = "paper"
    run_dir: str = "runs/monodepth2"
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=lambda: DataConfig(test_frame_ids=(0,)))
    task: TaskConfig = field(
        default_factory=lambda: TaskConfig(use_motion=False, refine_iterations=0)
    )
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainerConfig = field(default_factory=TrainerConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


def build_task(cfg: Monodepth2Config) -> SelfSupervisedDepthTask:
    """The baseline task from its config (the motion terms are always off)."""
    if cfg.task.use_motion:
        raise ValueError(
            "task.use_motion must be false for the Monodepth2 baseline (no motion field)"
        )
    return build_depth_task(cfg, SingleFrameDepthNet)


PRESETS = PresetRegistry("monodepth2")


def _task(**kw: Any) -> TaskConfig:
    return TaskConfig(use_motion=False, refine_iterations=0, **kw)


@PRESETS.register("paper")
def paper() -> Monodepth2Config:
    """Monodepth2's KITTI settings: 192x640, batch 12, Adam 1e-4 for 15 epochs then 1e-5, 20
    epochs, on the synthetic scenes."""
    return Monodepth2Config(
        preset="paper",
        run_dir="runs/monodepth2_paper",
        data=DataConfig(height=192, width=640, test_frame_ids=(0,), train_length=40000),
        task=_task(
            optim=OptimConfig(lr=1e-4, lr_drop_epoch=15),
            schedule=ScheduleConfig(freeze_pose_epoch=None),
        ),
        train=TrainerConfig(
            epochs=20, batch_size=12, ckpt_every_steps=2000, val_every_steps=2000, num_workers=4
        ),
    )


@PRESETS.register("paper_kitti")
def paper_kitti() -> Monodepth2Config:
    """Monodepth2's KITTI Eigen setting (``paper`` on KITTI; ``data.root`` and the split files
    are required), evaluated on the Eigen protocol from the single frame.

    Monodepth2 starts both encoders from ImageNet: pass torchvision's ResNet-18 checkpoint as
    ``model.encoder_weights=resnet18.pth`` and ``model.pose_weights=resnet18.pth`` (local
    files, nothing is downloaded). Without them the run trains from scratch, unlike the paper,
    and says so.
    """
    cfg = paper()
    cfg.preset, cfg.run_dir = "paper_kitti", "runs/monodepth2_kitti"
    cfg.data = DataConfig(dataset="kitti", height=192, width=640, test_frame_ids=(0,))
    cfg.eval = EvalConfig(protocol="eigen")
    return cfg


@PRESETS.register("paper_cityscapes")
def paper_cityscapes() -> Monodepth2Config:
    """``paper`` on Cityscapes (``data.root`` required) at 192x512, the single frame at test
    time, Dyna-DepthFormer's Cityscapes protocol.

    ImageNet weights as for ``paper_kitti``: ``model.encoder_weights=resnet18.pth`` and
    ``model.pose_weights=resnet18.pth``; without them the run trains from scratch and says so.
    """
    cfg = paper()
    cfg.preset, cfg.run_dir = "paper_cityscapes", "runs/monodepth2_cityscapes"
    cfg.data = cityscapes_data(test_frame_ids=(0,))
    cfg.eval = EvalConfig(protocol="cityscapes")
    return cfg


@PRESETS.register("cpu")
def cpu() -> Monodepth2Config:
    """The same data, loop, step budget, widths (:func:`~dyna_geom.selfsup.configs.cpu_widths`),
    learning rate and pose alignment (:func:`~dyna_geom.selfsup.configs.cpu_alignment`) as Dyna-DepthFormer's ``cpu`` preset."""
    data, train, ev = cpu_budget()
    assert train.max_steps is not None
    data.test_frame_ids = (0,)
    return Monodepth2Config(
        preset="cpu",
        run_dir="runs/monodepth2_cpu",
        data=data,
        model=ModelConfig(**cpu_widths()),
        task=_task(
            optim=cpu_optim(),
            schedule=cpu_schedule(train.max_steps),
            alignment=cpu_alignment(),
        ),
        train=train,
        eval=ev,
    )


@PRESETS.register("cpu_two_view")
def cpu_two_view_preset() -> Monodepth2Config:
    """The ``cpu`` preset with the pose from geometry instead of the pose network
    (:func:`~dyna_geom.selfsup.configs.cpu_two_view`)."""
    cfg: Monodepth2Config = cpu_two_view(cpu(), "runs/monodepth2_cpu_two_view")
    return cfg


@PRESETS.register("smoke")
def smoke() -> Monodepth2Config:
    """For tests: a few steps on tiny images (< 1 minute)."""
    data, train, ev = smoke_budget()
    data.test_frame_ids = (0,)
    return Monodepth2Config(
        preset="smoke",
        run_dir="runs/monodepth2_smoke",
        data=data,
        task=_task(schedule=ScheduleConfig(freeze_pose_epoch=None)),
        train=train,
        eval=ev,
    )


SPEC = RecipeSpec(
    name="monodepth2",
    config_cls=Monodepth2Config,
    presets=PRESETS,
    default_preset="cpu_two_view",
    build_task=build_task,
)

if __name__ == "__main__":
    sys.exit(main(SPEC))
