"""The self-supervised depth task both recipes train: poses, depth, motion field, objective.

A recipe builds a *depth network* and a :class:`~dyna_geom.nn.MotionNet` and hands them to
:class:`SelfSupervisedDepthTask`, which implements the engine's task protocol
(:class:`~dyna_geom.engine.TrainingTask`): one training step is the data flow of
``docs/architecture.md``,

1. ``src_T_tgt = motion_net.pose(I_t, I_s)`` for every source ``s``;
2. ``depth_net(I_t, [I_s], [src_T_tgt], K)`` -> multi-scale sigmoid disparities (and an optional
   coarse one, trained as one more scale);
3. disparities upsampled to full resolution -> depth (:func:`~dyna_geom.nn.disp_to_depth`);
4. with the motion field on: ``motion_net.refine`` runs the paper's ``n`` refinement
   iterations on the finest depth, giving ``T_res`` per source;
5. :func:`~dyna_geom.objective.self_supervised_objective`.

The depth network follows :class:`~dyna_geom.models.DepthNet`::

    depth_net(image_tgt (B,3,H,W), images_src [ (B,3,H,W) ], src_T_tgt [ (B,4,4) ], K (B,3,3))
        -> {"disp": {scale: (B,1,H/2^s,W/2^s) sigmoid}, "coarse_disp": (B,1,h,w) or None}

and says with ``uses_sources`` whether its depth reads the sources (a single-frame network,
the Monodepth2 baseline's, ignores them).

Convention:
    - batches are dataset items (``docs/conventions.md``, "Datasets") collated: ``"image"``
      ``(B, S, 3, H, W)`` target first, ``"K"`` ``(B, 3, 3)``; ``"depth"`` and
      ``"dynamic_mask"`` where the data has them;
    - depth is ``disp_to_depth(sigmoid, min_depth, max_depth)`` (Monodepth2's 0.1 .. 100 m);
    - the pose network sees the frames in temporal order through ``MotionNet.pose``;
    - evaluation follows :class:`~dyna_geom.metrics.DepthEvaluator` (median scaling, caps).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from dyna_geom._checks import deferred_checks
from dyna_geom.engine.optim import adam, warmup_cosine
from dyna_geom.engine.trainer import StepInfo, TrainerConfig
from dyna_geom.engine.visualize import (
    colorize_depth,
    colorize_error,
    colorize_mask,
    colorize_motion,
    image_to_rgb,
    tile,
)
from dyna_geom.epipolar import metric_two_view_pose
from dyna_geom.losses import feature_autoencoder_loss, silog_loss
from dyna_geom.metrics import DepthEvaluator
from dyna_geom.models import DepthNet
from dyna_geom.nn import FeatureAutoencoder, MotionNet, disp_to_depth
from dyna_geom.objective import ObjectiveOutput, SelfSupervisedObjective
from dyna_geom.selfsup import pose
from dyna_geom.selfsup.builders import build_evaluator
from dyna_geom.selfsup.configs import EvalConfig
from dyna_geom.selfsup.gate import depth_gate, gate_agreement
from dyna_geom.selfsup.schedule import Schedule, schedule_at
from dyna_geom.selfsup.task_config import OptimConfig, TaskConfig

__all__ = ["TaskConfig", "SelfSupervisedDepthTask", "split_frames"]


def split_frames(images: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """``(B, S, 3, H, W)`` -> target ``(B, 3, H, W)`` and the ``S - 1`` sources."""
    if images.dim() != 5 or images.shape[2] != 3:
        raise ValueError(
            f"batch['image'] must have shape (B, S, 3, H, W), got {tuple(images.shape)}"
        )
    return images[:, 0], [images[:, i] for i in range(1, images.shape[1])]


def check_lr_schedule(optim: OptimConfig, train: TrainerConfig) -> None:
    """Raise (one line) unless ``train`` can run ``optim``'s schedule: ``"cosine"`` needs
    ``train.max_steps`` (its length) and ``train.scheduler_interval="step"``, and more steps
    than its warm-up."""
    if optim.schedule != "cosine":
        return
    if train.max_steps is None or train.scheduler_interval != "step":
        raise ValueError(
            "task.optim.schedule=cosine needs train.max_steps and train.scheduler_interval=step, "
            f"got {train.max_steps} and {train.scheduler_interval!r}"
        )
    if train.max_steps <= optim.warmup_steps:
        raise ValueError(
            f"task.optim.warmup_steps ({optim.warmup_steps}) must be below train.max_steps "
            f"({train.max_steps})"
        )


class SelfSupervisedDepthTask(nn.Module):
    """Depth network + motion network + objective, as a task for :class:`~dyna_geom.engine.Trainer`.

    Args:
        depth_net: the depth network, an ``nn.Module`` following
            :class:`~dyna_geom.models.DepthNet`.
        motion_net: pose (and motion-field) network.
        objective: the loss.
        cfg: :class:`TaskConfig`.
        frame_ids: the training frames, target first (e.g. ``(0, -1, 1)``): the sign of each
            source's offset tells the pose network the temporal order of the pair.
        test_frame_ids: the frames of evaluation batches (e.g. ``(0, -1)``).
        evaluator: makes the :class:`~dyna_geom.metrics.DepthEvaluator` of the validation
            metrics (the recipes pass their ``EvalConfig``'s, see
            :func:`~dyna_geom.selfsup.builders.build_evaluator`).
        feature_net: the feature autoencoder of the objective's feature-metric term (trained by
            :func:`~dyna_geom.losses.feature_autoencoder_loss`, added to the loss; the
            objective gets its features detached), or ``None`` (default: no such term).
    """

    def __init__(
        self,
        depth_net: DepthNet,
        motion_net: MotionNet,
        objective: SelfSupervisedObjective,
        cfg: TaskConfig,
        frame_ids: Sequence[int] = (0, -1, 1),
        test_frame_ids: Sequence[int] = (0, -1),
        evaluator: Callable[[], DepthEvaluator] | None = None,
        feature_net: FeatureAutoencoder | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(depth_net, nn.Module) or not isinstance(depth_net, DepthNet):
            raise TypeError(
                "depth_net must be an nn.Module following dyna_geom.models.DepthNet (with a "
                f"uses_sources attribute), got {type(depth_net).__name__}"
            )
        self.depth_net = depth_net
        self.motion_net = motion_net
        self.objective = objective
        self.cfg = cfg
        self.frame_ids = tuple(frame_ids)
        self.test_frame_ids = tuple(test_frame_ids)
        self.evaluator = evaluator or functools.partial(build_evaluator, EvalConfig())
        self.feature_net = feature_net
        self.pose_frozen = False
        self.step = 0
        #: the camera's height above the road (metres): the length of the two-view pose that
        #: :meth:`forward` computes for frames without one (``data.camera_height``)
        self.camera_height = 1.65

    @property
    def schedule(self) -> Schedule:
        """What the task does now: :func:`~dyna_geom.selfsup.schedule.schedule_at` of
        :attr:`step`, the number of training steps completed (``training_step`` advances it,
        :func:`~dyna_geom.selfsup.load_task` sets it from the checkpoint). Validation, pictures
        and prediction follow it."""
        return schedule_at(self.step, self.cfg)

    # ------------------------------------------------------------------ inference graph
    def poses(
        self,
        image_tgt: torch.Tensor,
        images_src: Sequence[torch.Tensor],
        offsets: Sequence[int] | None = None,
    ) -> list[torch.Tensor]:
        """``src_T_tgt`` for every source; ``offsets`` are the sources' frame offsets (default:
        all ``-1``, previous frames)."""
        offsets = [-1] * len(images_src) if offsets is None else list(offsets)
        if len(offsets) != len(images_src):
            raise ValueError(
                f"offsets must have one entry per source, got {len(offsets)} for {len(images_src)}"
            )
        return [
            self.motion_net.pose(image_tgt, src, source_before_target=off < 0)
            for src, off in zip(images_src, offsets)
        ]

    def disparities(
        self,
        image_tgt: torch.Tensor,
        images_src: Sequence[torch.Tensor],
        src_T_tgt: Sequence[torch.Tensor],
        K: torch.Tensor,
    ) -> list[torch.Tensor]:
        """The sigmoid disparities, finest scale first (the coarse one, if any, last), in
        float32 also under autocast: the depth, the warps, reprojections and losses computed
        from them then run in float32 (bfloat16's 8 mantissa bits put pixel coordinates a
        pixel apart at 224 columns)."""
        out = self.depth_net(image_tgt, list(images_src), list(src_T_tgt), K)
        disps = [out["disp"][s] for s in sorted(out["disp"])]
        coarse = out.get("coarse_disp")
        if coarse is not None:
            disps.append(coarse)
        return [d.float() for d in disps]

    def _to_depth(self, disp: torch.Tensor, size: tuple[int, ...]) -> torch.Tensor:
        if disp.shape[-2:] != size:
            disp = F.interpolate(disp, size=size, mode="bilinear", align_corners=False)
        return disp_to_depth(disp, self.cfg.min_depth, self.cfg.max_depth)[1]

    def forward(
        self,
        image_tgt: torch.Tensor,
        images_src: Sequence[torch.Tensor],
        K: torch.Tensor,
        offsets: Sequence[int] | None = None,
        src_T_tgt: Sequence[torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Inference: depth ``(B, 1, H, W)`` of ``image_tgt`` given its source frames (test time:
        the previous frame, ``offsets`` default ``-1`` each; none for a single-frame network).
        ``src_T_tgt``: known poses of the sources (e.g. the true ones of the ladder's true-pose
        rung), used as they are instead of the pose network's (no test-time alignment)."""
        given = src_T_tgt is not None
        if src_T_tgt is None and self.cfg.pose_source == "two_view" and len(images_src):
            src_T_tgt, given = self.frame_two_view_poses(image_tgt, images_src, K, offsets), True
        if src_T_tgt is None:
            src_T_tgt = self.poses(image_tgt, images_src, offsets) if len(images_src) else []
        size = tuple(image_tgt.shape[-2:])
        depth = self._to_depth(self.disparities(image_tgt, images_src, src_T_tgt, K)[0], size)
        if (
            self.cfg.alignment.test
            and not given
            and len(images_src)
            and self.depth_net.uses_sources
        ):
            mode = self.schedule.alignment_translation
            refined = self.align(image_tgt, images_src, depth, K, src_T_tgt, mode)
            depth = self._to_depth(self.disparities(image_tgt, images_src, refined, K)[0], size)
        return depth

    def frame_two_view_poses(
        self,
        image_tgt: torch.Tensor,
        images_src: Sequence[torch.Tensor],
        K: torch.Tensor,
        offsets: Sequence[int] | None = None,
    ) -> list[torch.Tensor]:
        """The two-view poses of frames that come without one (prediction): computed here, at
        the frames' size, with :attr:`camera_height` (the pose network's pose, test-aligned if
        that is on, where a pair is not usable; :meth:`two_view_test_poses`)."""
        ests = [metric_two_view_pose(image_tgt, s, K, self.camera_height) for s in images_src]
        batch = {
            "K": K,
            "two_view_pose": torch.stack([e.src_T_tgt for e in ests], 1).to(K.dtype),
            "two_view_usable": torch.stack([e.usable for e in ests], 1),
        }
        offsets = [-1] * len(images_src) if offsets is None else list(offsets)
        return self.two_view_test_poses(batch, image_tgt, images_src, offsets)

    def align(
        self,
        image_tgt: torch.Tensor,
        images_src: Sequence[torch.Tensor],
        depth_tgt: torch.Tensor,
        K: torch.Tensor,
        src_T_tgt: Sequence[torch.Tensor],
        translation: str = "full",
    ) -> list[torch.Tensor]:
        """The poses refined on ``depth_tgt`` with the task's alignment settings
        (:func:`~dyna_geom.selfsup.pose.align_sources`)."""
        return pose.align_sources(
            image_tgt, images_src, depth_tgt, K, src_T_tgt, translation, self.cfg.alignment
        )

    # the pose path's parts, as they were reached before they moved to selfsup.pose
    keep_scale = staticmethod(pose.keep_scale)
    pose_distillation = staticmethod(pose.pose_distillation)

    def test_pose(
        self, image_tgt: torch.Tensor, image_src: torch.Tensor, K: torch.Tensor, offset: int = -1
    ) -> torch.Tensor:
        """The ``src_T_tgt`` ``(B, 4, 4)`` the model uses at test time for one source: the pose
        network's, refined by alignment on the predicted depth if ``test_alignment`` is on (in
        the translation mode of :attr:`schedule`); with ``pose_source="two_view"`` the
        geometry's (:meth:`frame_two_view_poses`)."""
        if self.cfg.pose_source == "two_view":
            return self.frame_two_view_poses(image_tgt, [image_src], K, [offset])[0]
        src_T_tgt = self.poses(image_tgt, [image_src], [offset])
        if not self.cfg.alignment.test:
            return src_T_tgt[0]
        disp = self.disparities(image_tgt, [image_src], src_T_tgt, K)[0]
        depth = self._to_depth(disp, tuple(image_tgt.shape[-2:]))
        mode = self.schedule.alignment_translation
        return self.align(image_tgt, [image_src], depth, K, src_T_tgt, mode)[0]

    # ------------------------------------------------------------------ training
    def compute(
        self, batch: Mapping[str, Any], schedule: Schedule | None = None
    ) -> tuple[ObjectiveOutput, dict[str, Any]]:
        """The full training forward pass at ``schedule`` (default: :attr:`schedule`, the
        task's current step); returns the objective and intermediate tensors."""
        sched = self.schedule if schedule is None else schedule
        image_tgt, images_src = split_frames(batch["image"])
        if not images_src:
            raise ValueError("training needs at least one source frame: batch['image'] has S = 1")
        K = batch["K"]
        if len(images_src) != len(self.frame_ids) - 1:
            raise ValueError(
                f"batch['image'] holds {len(images_src) + 1} frames, the task trains on frame_ids {self.frame_ids}"
            )
        if self.cfg.pose_source == "ground_truth":
            if "pose" not in batch:
                raise ValueError(
                    "task.pose_source='ground_truth' needs batch['pose'] (true src_T_tgt)"
                )
            src_T_tgt = [batch["pose"][:, i] for i in range(len(images_src))]
        else:
            src_T_tgt = self.poses(image_tgt, images_src, self.frame_ids[1:])
        network_poses, fallback = src_T_tgt, None
        if self.cfg.pose_source == "two_view":
            src_T_tgt, fallback = pose.two_view_poses(batch, network_poses)
        disps = self.disparities(image_tgt, images_src, src_T_tgt, K)
        size = tuple(image_tgt.shape[-2:])
        depths = [self._to_depth(d, size) for d in disps]
        if self.cfg.supervision == "depth":
            if "depth" not in batch:
                raise ValueError("task.supervision='depth' needs batch['depth'] ground truth")
            loss = torch.stack([silog_loss(d, batch["depth"]) for d in depths]).mean()
            none: list[torch.Tensor | None] = [None] * len(images_src)
            mask = batch["depth"] > 0
            sup = ObjectiveOutput(
                loss=loss, terms={"silog": loss.detach(), "counted": mask.float().mean()}, mask=mask
            )
            return sup, {"depth": depths[0], "motions": none, "src_T_tgt": src_T_tgt}
        distill = None
        if fallback is not None:  # the network learns toward the usable two-view poses
            distill = pose.pose_regression(batch, network_poses)
        if self.cfg.alignment.train and self.cfg.pose_source == "network":
            mode = sched.alignment_translation
            src_T_tgt, distill = pose.training_poses(
                image_tgt, images_src, depths[0], K, network_poses, mode, self.cfg.alignment
            )
        motions: list[torch.Tensor | None] = [None] * len(images_src)
        if sched.motion_active:
            motions = [
                self.motion_net.refine(image_tgt, src, depths[0], T, K, self.cfg.refine_iterations)[
                    0
                ]
                for src, T in zip(images_src, src_T_tgt)
            ]
        gate = None
        if sched.gate_active:
            gate = depth_gate(
                self.cfg.gate, self.objective, batch, image_tgt, images_src, depths[0],
                src_T_tgt, K, motions,
            )  # fmt: skip
        features, autoencoder = self.features(image_tgt, images_src)
        out = self.objective(
            image_tgt, images_src, depths, disps, src_T_tgt, K, motions, gate, features
        )
        if autoencoder is not None:
            out.loss = out.loss + autoencoder
            out.terms["feature_autoencoder"] = autoencoder.detach()
        if gate is not None and "dynamic_mask" in batch:
            out.terms.update(gate_agreement(gate, batch["dynamic_mask"]))
        if distill is not None:
            out.loss = out.loss + self.cfg.alignment.distillation * distill
            out.terms["pose_distillation"] = distill.detach()
        if fallback is not None:
            out.terms["pose_fallback"] = fallback
        extra = {"depth": depths[0], "motions": motions, "src_T_tgt": src_T_tgt, "gate": gate}
        return out, {**extra, "network_src_T_tgt": network_poses}

    def features(
        self, image_tgt: torch.Tensor, images_src: Sequence[torch.Tensor]
    ) -> tuple[tuple[torch.Tensor, list[torch.Tensor]] | None, torch.Tensor | None]:
        """The feature net's detached features of the target and of each source, in float32,
        and its loss (:func:`~dyna_geom.losses.feature_autoencoder_loss` of the target frame:
        every frame is some batch's target); ``(None, None)`` without a feature net."""
        if self.feature_net is None:
            return None, None
        features, reconstruction = self.feature_net(image_tgt)
        loss = feature_autoencoder_loss(reconstruction.float(), image_tgt, features.float())
        with torch.no_grad():
            sources = self.feature_net.encode(torch.cat(list(images_src), 0)).float()
        return (features.detach().float(), list(sources.chunk(len(images_src), 0))), loss

    def training_step(
        self, batch: Mapping[str, Any], step_info: StepInfo
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """One training step at the schedule of ``step_info.step`` (the steps completed before
        it); :attr:`step` then counts it. Returns the loss and its terms as detached 0-d
        tensors (the trainer reads them on the host only at its log rows)."""
        with deferred_checks():  # the layers' value checks: one host read for the whole step
            out, _ = self.compute(batch, schedule_at(step_info.step, self.cfg))
        self.step = step_info.step + 1
        terms = {k: torch.as_tensor(v).detach() for k, v in out.terms.items()}
        terms["loss"] = out.loss.detach()
        return out.loss, terms

    def configure_optimizers(
        self, cfg: TrainerConfig
    ) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LRScheduler | None]:
        opt = adam(
            self.parameters(),
            lr=self.cfg.optim.lr,
            betas=self.cfg.optim.betas,
            weight_decay=self.cfg.optim.weight_decay,
        )
        optim = self.cfg.optim
        if optim.schedule == "drop":
            return opt, torch.optim.lr_scheduler.MultiStepLR(
                opt, milestones=[optim.lr_drop_epoch], gamma=optim.lr_drop_factor
            )
        check_lr_schedule(optim, cfg)
        assert cfg.max_steps is not None  # checked: the cosine schedule needs it
        return opt, warmup_cosine(opt, cfg.max_steps, optim.warmup_steps, optim.lr_drop_factor)

    def on_train_start(self, step: int) -> None:
        """The trainer's hook before its first step: :attr:`step` is the steps already done
        (a resumed run's), so validation and pictures before the next step use its schedule."""
        self.step = step

    def on_epoch_start(self, epoch: int) -> None:
        """Freeze the pose network from ``freeze_pose_epoch`` on (paper: after 15 epochs)."""
        frozen = (
            self.cfg.schedule.freeze_pose_epoch is not None
            and epoch >= self.cfg.schedule.freeze_pose_epoch
        )
        # the pose network = the shared pair encoder + the pose head; the motion head trains on
        for p in [*self.motion_net.encoder.parameters(), *self.motion_net.pose_head.parameters()]:
            p.requires_grad_(not frozen)
        self.pose_frozen = frozen

    # ------------------------------------------------------------------ evaluation
    @torch.no_grad()
    def validation_step(self, batch: Mapping[str, Any]) -> dict[str, float]:
        """The loss terms and depth metrics of a batch, at :attr:`schedule`."""
        out, extra = self.compute(batch)
        metrics = {"val_loss": float(out.loss)}
        if "photometric" in out.terms:
            metrics["val_photometric"] = float(out.terms["photometric"])
        if "depth" in batch:
            ev = self.evaluator()
            ev.update(extra["depth"], batch["depth"])
            metrics.update({f"val_{k}": v for k, v in ev.metrics().items()})
        return metrics

    @torch.no_grad()
    def predict_batch(self, batch: Mapping[str, Any]) -> torch.Tensor:
        """Depth of the target frames of a batch, using its source frames (test-time frames);
        with ``pose_source="ground_truth"`` the batch's true ``"pose"`` is the sources' pose,
        with ``"two_view"`` the batch's two-view pose (:meth:`two_view_test_poses`)."""
        image_tgt, images_src = split_frames(batch["image"])
        ids = (
            self.test_frame_ids
            if len(images_src) == len(self.test_frame_ids) - 1
            else self.frame_ids
        )
        if len(images_src) != len(ids) - 1:
            raise ValueError(
                f"batch['image'] holds {len(images_src) + 1} frames; expected test_frame_ids {self.test_frame_ids}"
            )
        known = None
        if self.cfg.pose_source == "ground_truth":
            if "pose" not in batch:
                raise ValueError(
                    "task.pose_source='ground_truth' needs batch['pose'] at test time too"
                )
            known = [batch["pose"][:, i] for i in range(len(images_src))]
        elif self.cfg.pose_source == "two_view" and images_src:  # a single-frame test has none
            known = self.two_view_test_poses(batch, image_tgt, images_src, ids[1:])
        return self(image_tgt, images_src, batch["K"], ids[1:], known)

    def two_view_test_poses(
        self,
        batch: Mapping[str, Any],
        image_tgt: torch.Tensor,
        images_src: Sequence[torch.Tensor],
        offsets: Sequence[int],
    ) -> list[torch.Tensor]:
        """The test-time poses of ``task.pose_source="two_view"``: the batch's two-view poses,
        the pose network's (refined by the test-time alignment if it is on) where a pair is
        flagged unusable."""
        if bool(batch["two_view_usable"].all()):  # no pair needs the network
            return [batch["two_view_pose"][:, i] for i in range(len(images_src))]
        network = self.poses(image_tgt, images_src, offsets)
        if self.cfg.alignment.test:
            disp = self.disparities(image_tgt, images_src, network, batch["K"])[0]
            depth = self._to_depth(disp, tuple(image_tgt.shape[-2:]))
            mode = self.schedule.alignment_translation
            network = self.align(image_tgt, images_src, depth, batch["K"], network, mode)
        return pose.two_view_poses(batch, network)[0]

    @torch.no_grad()
    def make_picture(self, batch: Mapping[str, Any]) -> np.ndarray:
        """Input, predicted depth, ground truth, error, motion magnitude, auto-mask and the
        depth gate (where one acts): one row per item, at :attr:`schedule`."""
        out, extra = self.compute(batch)
        rows = []
        for i in range(batch["image"].shape[0]):
            pred = extra["depth"][i, 0]
            panels = [image_to_rgb(batch["image"][i, 0]), colorize_depth(pred)]
            labels = ["input", "predicted depth"]
            if "depth" in batch:
                gt = batch["depth"][i, 0]
                valid = gt > 0
                scale = (gt[valid].median() / pred[valid].median()) if bool(valid.any()) else 1.0
                err = torch.where(
                    valid, (pred * scale - gt).abs() / gt.clamp(min=1e-3), torch.zeros_like(gt)
                )
                panels += [colorize_depth(gt, valid=valid), colorize_error(err, valid=valid)]
                labels += ["ground truth", "abs rel error"]
            motion = extra["motions"][0]
            if motion is not None:
                panels.append(colorize_motion(motion[i]))
                labels.append("|T_res| (t-1)")
            panels.append(colorize_mask(out.mask[i, 0]))
            labels.append("auto-mask")
            if extra.get("gate") is not None:
                panels.append(colorize_mask(extra["gate"][i, 0] > 0.5))
                labels.append("depth gate")
            rows.append(tile(panels, labels))
        return np.concatenate(rows, 0)
