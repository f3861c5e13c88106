"""A trained model on your own frames, from Python: :class:`DepthPredictor` (``dyna_geom.DepthPredictor``).

::

    predictor = DepthPredictor.from_checkpoint("runs/dyna_depthformer_cpu_two_view")
    out = predictor.predict([previous_rgb, current_rgb])      # numpy (H, W, 3) uint8, current last
    out.depth        # (H, W) float32 at the input's size;  out.pose: (4, 4) prev_T_cur or None
    stream = predictor.stream()                                # video: keeps the previous frame
    for rgb in frames:
        depth = stream.push(rgb).depth

Convention:
    - **Frames.** A list of one or two frames, the current frame last and the previous frame
      before it: numpy ``(H, W, 3)`` ``uint8`` RGB, or torch ``(3, H, W)`` RGB (float in
      [0, 1], or ``uint8``); all of one kind and one size. One frame alone is its own previous
      frame (a static camera), as the command line's ``--first-frame repeat``.
    - **Size and camera.** Frames are resized to the model's training size (numpy: OpenCV, as
      ``predict``; torch: bilinear with antialiasing, ``align_corners=False``) and ``K``
      ``(3, 3)`` (pixel intrinsics at the input's size) is scaled exactly with them
      (:func:`~dyna_geom.geometry.scale_intrinsics`); without ``K`` the default camera of the
      command line (:data:`~dyna_geom.selfsup.camera.DEFAULT_NORMALIZED_K`).
    - **Outputs.** The depth at the input's size (bilinear from the network's, ``align_corners=
      False``), in the model's units (median-scale it for metres); numpy in, numpy out; torch in,
      torch out on the input's device. The pose ``src_T_tgt`` (maps points of the current frame
      into the previous one; the pose network's, refined where the model aligns at test time)
      for a pair, ``None`` for one frame.
    - **Errors.** A frame of the wrong kind or dtype is a ``TypeError``, of the wrong shape or
      size a ``ValueError``, naming the frame and what it got.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from dyna_geom.engine.checkpoint import CheckpointError, load_checkpoint
from dyna_geom.engine.config import from_dict
from dyna_geom.engine.trainer import seed_everything
from dyna_geom.ground import depth_scale
from dyna_geom.models import DepthModelConfig, DynaDepthNet, DynaDepthNetConfig, SingleFrameDepthNet
from dyna_geom.selfsup.camera import CameraModel, _check_pixel_K, _to_network
from dyna_geom.selfsup.configs import DataConfig, EvalConfig, LossConfig
from dyna_geom.selfsup.loader import build_task, load_weights, resolve_model_file
from dyna_geom.selfsup.task import SelfSupervisedDepthTask, TaskConfig

__all__ = ["DepthPredictor", "Prediction", "DepthStream"]

Frame = np.ndarray | torch.Tensor


@dataclass
class Prediction:
    """What :meth:`DepthPredictor.predict` returns.

    Attributes:
        depth: ``(H, W)`` float32 depth at the current frame's size (numpy or torch, as given).
        pose: ``(4, 4)`` ``src_T_tgt`` from the current frame into the previous one, or ``None``
            (one frame).
        K: ``(3, 3)`` the pixel intrinsics the network saw (at its size).
        metric: with a ``camera_height``: whether ``depth`` is in metres (the road was found
            and the depth scaled to put it at that height); False: the model's own units,
            unscaled. ``None`` without a ``camera_height``.
    """

    depth: np.ndarray | torch.Tensor
    pose: np.ndarray | torch.Tensor | None
    K: np.ndarray | torch.Tensor
    metric: bool | None = None


def _model_config(model: Mapping[str, Any]) -> tuple[Any, Any]:
    """The depth network class and its config of a stored ``model`` section: the attention's
    fields mark Dyna-DepthFormer's."""
    if "cross_attention" in model:
        return DynaDepthNet, from_dict(DynaDepthNetConfig, model, upgrade=True)
    return SingleFrameDepthNet, from_dict(DepthModelConfig, model, upgrade=True)


def _task_of(
    state: Mapping[str, Any], path: str, untrained: bool = False
) -> tuple[SelfSupervisedDepthTask, Any]:
    """The task of a model file's config (no recipe module needed), with its weights and step;
    ``untrained``: freshly initialised after seeding with ``train.seed``, as the main job's."""
    if not isinstance(state, Mapping) or "model" not in state or "config" not in state:
        raise ValueError(f"checkpoint {path} is not a dyna_geom model file (no 'model'/'config')")
    stored = state["config"]
    net, model = _model_config(stored.get("model", {}))
    cfg = SimpleNamespace(
        model=model,
        data=from_dict(DataConfig, stored.get("data", {}), upgrade=True),
        task=from_dict(TaskConfig, stored.get("task", {}), upgrade=True),
        loss=from_dict(LossConfig, stored.get("loss", {}), upgrade=True),
        eval=from_dict(EvalConfig, stored.get("eval", {}), upgrade=True),
    )
    if untrained:
        seed_everything(int(stored.get("train", {}).get("seed", 0)))
        return build_task(cfg, net).eval(), cfg
    task = build_task(cfg, net)
    load_weights(task, state, path, net.__name__)
    return task, cfg


def _check_frames(frames: Sequence[Frame]) -> bool:
    """Raise unless ``frames`` are one or two frames of one kind and size; True for numpy."""
    if isinstance(frames, (np.ndarray, torch.Tensor)) or not isinstance(frames, Sequence):
        raise TypeError(
            f"frames must be a list of frames (current last), got {type(frames).__name__}"
        )
    if not 1 <= len(frames) <= 2:
        raise ValueError(f"frames must hold 1 or 2 frames (previous, current), got {len(frames)}")
    is_numpy = isinstance(frames[0], np.ndarray)
    sizes = []
    for i, f in enumerate(frames):
        if is_numpy and isinstance(f, np.ndarray):
            if f.dtype != np.uint8:
                raise TypeError(
                    f"frames[{i}]: a numpy frame must be uint8 RGB, got dtype {f.dtype}"
                )
            if f.ndim != 3 or f.shape[2] != 3:
                raise ValueError(
                    f"frames[{i}]: a numpy frame must have shape (H, W, 3), got {f.shape}"
                )
            sizes.append(f.shape[:2])
        elif not is_numpy and isinstance(f, torch.Tensor):
            if not (f.is_floating_point() or f.dtype == torch.uint8):
                raise TypeError(f"frames[{i}]: a torch frame must be float or uint8, got {f.dtype}")
            if f.dim() != 3 or f.shape[0] != 3:
                raise ValueError(
                    f"frames[{i}]: a torch frame must have shape (3, H, W), got {tuple(f.shape)}"
                )
            sizes.append(tuple(f.shape[1:]))
        else:
            raise TypeError(
                f"frames[{i}]: frames must all be numpy arrays or all torch tensors, got "
                f"{type(frames[0]).__name__} and {type(f).__name__}"
            )
    if any(s != sizes[-1] for s in sizes):
        raise ValueError(f"frames must all have one size, got {[tuple(s) for s in sizes]}")
    return is_numpy


class DepthPredictor:
    """Depth (and the pose) of a trained model for frames of any size.

    Args:
        task: the trained task (:class:`~dyna_geom.selfsup.SelfSupervisedDepthTask`).
        network_hw: the model's input size ``(H, W)`` (its ``data.height, data.width``).
        device: where to run (default: CUDA if available, else CPU).
        camera_height: the camera's height above the road in metres (1.65 on KITTI): each
            frame's depth is scaled so that the road in its bottom rows lies at that height
            (:func:`~dyna_geom.ground.depth_scale`); a frame without a usable road keeps the
            model's units and says so (:attr:`Prediction.metric`). ``None``: no scaling.

    Example:
        >>> from skimage.data import astronaut
        >>> predictor = DepthPredictor.from_checkpoint(checkpoint)  # doctest: +SKIP
        >>> out = predictor.predict([astronaut()])                  # doctest: +SKIP
        >>> out.depth.shape, out.pose                               # doctest: +SKIP
        ((512, 512), None)
    """

    def __init__(
        self,
        task: SelfSupervisedDepthTask,
        network_hw: tuple[int, int],
        device: str | torch.device | None = None,
        camera_height: float | None = None,
    ) -> None:
        if camera_height is not None and not camera_height > 0:
            raise ValueError(f"camera_height must be > 0 metres, got {camera_height}")
        self.camera_height = camera_height
        #: per frame of the last :meth:`depth_batch`: in metres (``None`` without a height)
        self.last_metric: list[bool] | None = None
        if device is None:
            device = "cuda" if torch.cuda.is_available() else "cpu"
        self.device = torch.device(device)
        self.task = task.to(self.device).eval()
        self.network_hw = (int(network_hw[0]), int(network_hw[1]))
        self.camera = CameraModel()

    @classmethod
    def from_checkpoint(
        cls,
        path: str | os.PathLike[str],
        device: str | torch.device | None = None,
        *,
        untrained: bool = False,
        camera_height: float | None = None,
    ) -> DepthPredictor:
        """The model of a run folder (its ``final.pt``, else ``checkpoints/latest.pt``) or of a
        model file, either recipe's, at the step it was saved at.

        ``untrained=True`` gives the same network freshly initialised instead (step 0, seeded
        with the run's ``train.seed`` as ``train`` seeds it before building the network: the
        main job's "untrained (same network)").

        Raises:
            FileNotFoundError: no such file or run folder.
            ValueError: a file that is not a model file, or does not match its config.
        """
        file = resolve_model_file(str(path))
        try:
            state = load_checkpoint(file, map_location="cpu", weights_only=False)
        except CheckpointError as err:
            raise ValueError(str(err)) from None
        task, cfg = _task_of(state, str(file), untrained)
        return cls(task, (cfg.data.height, cfg.data.width), device, camera_height)

    @property
    def multi_frame(self) -> bool:
        """Whether the depth reads the previous frame (the depth network's ``uses_sources``)."""
        return bool(self.task.depth_net.uses_sources)

    def network_K(self, original_hw: tuple[int, int], K: Frame | None = None) -> torch.Tensor:
        """``(1, 3, 3)`` pixel intrinsics at the network size for frames of ``original_hw``
        (``K`` at that size, else the default camera)."""
        if K is None:
            return self.camera.at(original_hw, self.network_hw)
        K_np = np.asarray(K.detach().cpu() if isinstance(K, torch.Tensor) else K, np.float64)
        camera = CameraModel(pixel_K=_check_pixel_K(K_np, "K"), source="K")
        return camera.at(original_hw, self.network_hw)

    def network_input(self, frame: Frame) -> torch.Tensor:
        """One checked frame as ``(3, H, W)`` float in [0, 1] at the network size."""
        if isinstance(frame, np.ndarray):
            return _to_network(frame, self.network_hw)
        x = frame.detach().float().cpu()
        x = x / 255.0 if frame.dtype == torch.uint8 else x
        if tuple(x.shape[1:]) != self.network_hw:
            x = F.interpolate(
                x[None], size=self.network_hw, mode="bilinear", align_corners=False, antialias=True
            )[0]
        return x

    @torch.no_grad()
    def depth_batch(
        self,
        image_tgt: torch.Tensor,
        image_src: torch.Tensor | None,
        K: torch.Tensor,
        sizes: Sequence[tuple[int, int]],
    ) -> list[torch.Tensor]:
        """The model on ``(B, 3, H, W)`` network-size targets (with their previous frames for a
        multi-frame model): the ``(h, w)`` float32 CPU depth of each at its size in ``sizes``,
        in metres where :attr:`camera_height` is set and the road was found
        (:attr:`last_metric` says per frame)."""
        tgt, K = image_tgt.to(self.device), K.to(self.device)
        if self.multi_frame and image_src is not None:
            depth = self.task(tgt, [image_src.to(self.device)], K, offsets=[-1])
        else:
            depth = self.task(tgt, [], K)
        self.last_metric = None
        if self.camera_height is not None:
            scale, usable = depth_scale(depth.float(), K, self.camera_height)
            depth = depth * torch.where(usable, scale, torch.ones_like(scale)).view(-1, 1, 1, 1)
            self.last_metric = [bool(u) for u in usable]
        return [
            F.interpolate(d[None].float(), size=tuple(s), mode="bilinear", align_corners=False)[
                0, 0
            ].cpu()
            for d, s in zip(depth, sizes)
        ]

    def predict(self, frames: Sequence[Frame], K: Frame | None = None) -> Prediction:
        """Depth of the last of ``frames`` (and the pose from it into the previous frame).

        Args:
            frames: 1 or 2 frames, the current last (module docstring, "Frames").
            K: ``(3, 3)`` pixel intrinsics at the frames' size (default: the default camera).

        Returns:
            A :class:`Prediction` (numpy for numpy frames, torch for torch frames).

        Raises:
            TypeError: a frame of the wrong kind or dtype.
            ValueError: a frame of the wrong shape, frames of different sizes, a bad ``K``.
        """
        is_numpy = _check_frames(frames)
        size = tuple(frames[-1].shape[:2] if is_numpy else frames[-1].shape[1:])
        hw = (int(size[0]), int(size[1]))
        tgt = self.network_input(frames[-1])[None]
        src = self.network_input(frames[-2])[None] if len(frames) == 2 else tgt
        K_net = self.network_K(hw, K)
        depth = self.depth_batch(tgt, src, K_net, [hw])[0]
        metric = None if self.last_metric is None else self.last_metric[0]
        pose = None
        if len(frames) == 2:
            with torch.no_grad():
                dev = self.device
                pose = self.task.test_pose(tgt.to(dev), src.to(dev), K_net.to(dev), -1)[0].cpu()
        return _as_input_kind(frames[-1], depth, pose, K_net[0], metric)

    def stream(self, K: Frame | None = None, on_bad_frame: str = "stop") -> DepthStream:
        """A :class:`DepthStream` for a video: each pushed frame with the previous one
        (``on_bad_frame``: ``"stop"`` or ``"skip"``, see :class:`DepthStream`)."""
        return DepthStream(self, K, on_bad_frame)


def _as_input_kind(
    frame: Frame,
    depth: torch.Tensor,
    pose: torch.Tensor | None,
    K: torch.Tensor,
    metric: bool | None = None,
) -> Prediction:
    if isinstance(frame, np.ndarray):
        return Prediction(
            depth.numpy().astype(np.float32),
            None if pose is None else pose.double().numpy(),
            K.double().numpy(),
            metric,
        )
    dev = frame.device
    return Prediction(depth.to(dev), None if pose is None else pose.to(dev), K.to(dev), metric)


class DepthStream:
    """Frames of a video one at a time: each with the previous pushed frame (the first with
    itself).

    Args:
        predictor: the :class:`DepthPredictor`.
        K: pixel intrinsics at the frames' size (default: the default camera).
        on_bad_frame: a frame that is ``None`` (a failed decode) or of the wrong kind, dtype
            or shape raises (``"stop"``, the default) or is passed over (``"skip"``):
            :meth:`push` returns ``None``, the frame is listed in :attr:`bad_frames`, and the
            next frame takes the last good frame as its previous frame.

    Example:
        >>> stream = predictor.stream(on_bad_frame="skip")  # doctest: +SKIP
        >>> [stream.push(f) is None for f in (rgb0, None, rgb2)]  # doctest: +SKIP
        [False, True, False]
        >>> stream.bad_frames  # doctest: +SKIP
        [(1, 'frame is None (not decoded)')]
    """

    def __init__(
        self, predictor: DepthPredictor, K: Frame | None = None, on_bad_frame: str = "stop"
    ) -> None:
        if on_bad_frame not in ("stop", "skip"):
            raise ValueError(f"on_bad_frame must be 'stop' or 'skip', got {on_bad_frame!r}")
        self.predictor, self.K, self.on_bad_frame = predictor, K, on_bad_frame
        self.previous: Frame | None = None
        #: ``(index, reason)`` of each frame passed over (0-based push count)
        self.bad_frames: list[tuple[int, str]] = []
        self.pushed = 0

    def push(self, frame: Frame | None) -> Prediction | None:
        """The :class:`Prediction` of ``frame`` after the previous good one (pose ``None`` for
        the first frame); a bad frame raises as :meth:`DepthPredictor.predict` (``"stop"``) or
        gives ``None`` (``"skip"``)."""
        index, self.pushed = self.pushed, self.pushed + 1
        try:
            if frame is None:
                raise ValueError("frame is None (not decoded)")
            _check_frames([frame])
        except (TypeError, ValueError) as err:
            if self.on_bad_frame == "stop":
                raise
            self.bad_frames.append((index, str(err).removeprefix("frames[0]: ")))
            return None
        frames = [frame] if self.previous is None else [self.previous, frame]
        out = self.predictor.predict(frames, self.K)
        self.previous = frame
        return out

    def reset(self) -> None:
        """Forget the previous frame (a new video) and the bad frames seen."""
        self.previous = None
        self.bad_frames, self.pushed = [], 0
