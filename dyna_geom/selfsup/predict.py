"""Depth from a trained model for an image, a folder of images or a video: ``predict``.

A sub-command of the recipes' shared command line (:mod:`dyna_geom.selfsup.cli`)::

    python recipes/<recipe>.py predict --checkpoint RUN_DIR|final.pt --input IMG|DIR|VIDEO --output DIR
        [--intrinsics "fx,fy,cx,cy" | --intrinsics K.txt|K.npy | --normalized-intrinsics "fx,fy,cx,cy"]
        [--batch-size N] [--first-frame repeat|skip] [--on-bad-frame stop|skip]
        [--device auto|cpu|cuda] [--no-progress]
        [key=value ...]

Convention:
    - **Network size.** Every image is resized to the model's training size
      (``cfg.data.height x cfg.data.width``, aspect ratio not kept) with OpenCV (``INTER_AREA``
      when shrinking both sides, ``INTER_LINEAR`` otherwise; both follow the half-pixel-centre
      rule), and the intrinsics follow exactly: ``K_net = scale_intrinsics(K, W / w, H / h)``
      (:func:`~dyna_geom.geometry.scale_intrinsics`, ``fx' = s fx``, ``cx' = (cx + 0.5) s - 0.5``).
    - **Outputs.** For every predicted frame ``<name>.npy`` (float32 ``(h, w)`` depth in the
      model's units at the input's *original* resolution: the network's depth resized back
      bilinearly, ``align_corners=False``; depth values are not rescaled, resizing an image does
      not change depth) and ``<name>.png`` (:func:`~dyna_geom.engine.visualize.colorize_depth`:
      disparity, magma). A video also gives ``<stem>_depth.mp4`` (``mp4v``): input | depth side
      by side at the original resolution and frame rate. ``predict.json`` records the settings.
      Names: an image's file stem; frame ``i`` of a video ``<stem>_<i:06d>``.
    - **Intrinsics.** ``--intrinsics`` are *pixel* intrinsics of the input at its original
      resolution (integer pixel centres): four numbers ``fx,fy,cx,cy`` or a ``.txt``/``.npy``
      file holding a ``3 x 3`` matrix (last row ``0 0 1``); ``--normalized-intrinsics`` are
      KITTI-style normalised ``fx/w, fy/h, cx/w, cy/h`` (``cx = 0.5`` is centred), converted with
      :func:`~dyna_geom.geometry.intrinsics_from_normalized` (``"exact"``). Without either the
      **default** is the synthetic scenes' / KITTI-like normalised camera
      ``fx = 0.58 W, fy = 1.92 H``, principal point at the centre (:data:`DEFAULT_NORMALIZED_K`).
      A focal length that is not positive, a non-finite value or a wrong shape is a one-line
      error.
    - **Source frames and the first-frame policy.** A multi-frame model (its depth
      network ``uses_sources``, :class:`~dyna_geom.models.DepthNet`) gets the *previous* frame as its source
      (offset ``-1``): the previous image of a folder sorted by file name, or the previous frame
      of a video (streamed, never held in memory as a whole). The first frame has no previous
      frame: ``--first-frame repeat`` (default) uses the frame itself as its own previous frame
      (a static camera: pose near identity, the attention sees a consistent pair),
      ``--first-frame skip`` writes nothing for it. One image alone is always its own previous
      frame. A single-frame model (a depth network with ``uses_sources = False``,
      :class:`~dyna_geom.models.DepthNet`) gets no source and every frame is predicted (the policy is moot).
    - **Batches.** ``--batch-size`` (target, source) pairs run together; a video is batched
      while streaming.
    - **Unreadable frames.** An image of a folder that OpenCV cannot decode (a truncated PNG)
      stops the run with a one-line error (``--on-bad-frame stop``, the default) or is passed
      over (``skip``): it is listed in ``predict.json``'s ``bad_frames`` with its reason, gets
      no output, and the next frame takes the last good frame as its source. (A video's
      decoder conceals damage itself; every decoded frame is predicted.)
    - **Writes.** Every file appears whole or not at all (written to a temporary file, then
      renamed; the video when the last frame is in); ``--output`` is checked writable before
      the model runs, and a failed write is a one-line error naming the file and the reason.

The camera helpers (default intrinsics, ``--intrinsics`` parsers, :class:`CameraModel`) live
in :mod:`dyna_geom.selfsup.camera`, with their examples.
"""

from __future__ import annotations

import errno
import json
import math
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import torch
from tqdm.auto import tqdm

from dyna_geom.engine.safeio import (
    WriteError,
    atomic_file,
    atomic_write_text,
    disk_full,
    ensure_writable_dir,
    temp_path,
    write_error,
)
from dyna_geom.engine.visualize import colorize_depth, save_png
from dyna_geom.selfsup.camera import (
    DEFAULT_NORMALIZED_K,
    CameraModel,
    parse_intrinsics,
    parse_normalized_intrinsics,
)
from dyna_geom.selfsup.predictor import DepthPredictor
from dyna_geom.selfsup.task import SelfSupervisedDepthTask

__all__ = [
    "DEFAULT_NORMALIZED_K",
    "IMAGE_SUFFIXES",
    "VIDEO_SUFFIXES",
    "CameraModel",
    "PredictSummary",
    "parse_intrinsics",
    "parse_normalized_intrinsics",
    "is_multi_frame",
    "predict",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv")


# ---------------------------------------------------------------------------- frames
OnBadFrame = Literal["stop", "skip"]


@dataclass
class _Frame:
    name: str
    rgb: np.ndarray | None  # (h, w, 3) uint8 RGB; None: unreadable (``reason`` says why)
    file: str = ""
    reason: str = ""


def _read_image(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"--input: cannot read image {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _unreadable_reason(path: Path) -> str:
    """Why OpenCV returned nothing for ``path``, as far as can be told."""
    try:
        size = path.stat().st_size
    except OSError as err:
        return err.strerror or type(err).__name__
    if size == 0:
        return "empty file"
    return "cannot decode the image (truncated, corrupt or not an image)"


def _folder_frames(files: list[Path], on_bad_frame: OnBadFrame) -> Iterator[_Frame]:
    """The images of a folder in order; an unreadable one raises (``"stop"``) or is yielded
    without pixels, with its reason (``"skip"``)."""
    for path in files:
        try:
            yield _Frame(path.stem, _read_image(path), str(path))
        except ValueError:
            if on_bad_frame == "stop":
                raise
            yield _Frame(path.stem, None, str(path), _unreadable_reason(path))


@dataclass
class _Source:
    kind: Literal["image", "folder", "video"]
    frames: Iterator[_Frame]
    total: int | None
    stem: str
    fps: float = 10.0
    close: Any = None


def _open_input(value: str, on_bad_frame: OnBadFrame = "stop") -> _Source:
    path = Path(value)
    if not path.exists():
        raise FileNotFoundError(f"--input not found: {path}")
    if path.is_dir():
        files = sorted(
            (p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES),
            key=lambda p: p.name,
        )
        if not files:
            raise ValueError(
                f"--input folder {path} is empty: no images ({', '.join(IMAGE_SUFFIXES)})"
            )
        stems = [p.stem for p in files]
        dup = sorted({s for s in stems if stems.count(s) > 1})
        if dup:
            raise ValueError(f"--input folder {path} has images with the same name stem: {dup[:3]}")
        return _Source("folder", _folder_frames(files, on_bad_frame), len(files), path.name)
    suffix = path.suffix.lower()
    if suffix in VIDEO_SUFFIXES:
        cap = cv2.VideoCapture(str(path))
        ok, first = cap.read() if cap.isOpened() else (False, None)
        if not ok or first is None:
            cap.release()
            raise ValueError(f"--input video {path} cannot be opened or holds no frame")
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        fps = float(cap.get(cv2.CAP_PROP_FPS))

        def frames() -> Iterator[_Frame]:
            i, bgr, ok = 0, first, True
            while ok and bgr is not None:
                yield _Frame(f"{path.stem}_{i:06d}", cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
                ok, bgr = cap.read()
                i += 1

        return _Source(
            "video",
            frames(),
            count if count > 0 else None,
            path.stem,
            fps if math.isfinite(fps) and fps > 0 else 10.0,
            cap.release,
        )
    if suffix in IMAGE_SUFFIXES:
        return _Source("image", iter([_Frame(path.stem, _read_image(path))]), 1, path.stem)
    raise ValueError(
        f"--input {path}: not a folder, an image ({', '.join(IMAGE_SUFFIXES)}) or a video "
        f"({', '.join(VIDEO_SUFFIXES)})"
    )


# ---------------------------------------------------------------------------- models
def is_multi_frame(task: SelfSupervisedDepthTask) -> bool:
    """True if the task's depth network uses a source frame at test time: its
    :class:`~dyna_geom.models.DepthNet` ``uses_sources``."""
    return bool(task.depth_net.uses_sources)


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device {name}: CUDA is not available")
    return torch.device(name)


# ---------------------------------------------------------------------------- predict
@dataclass
class PredictSummary:
    """What :func:`predict` wrote."""

    names: list[str]
    skipped: list[str]
    output: Path
    video: Path | None
    multi_frame: bool
    seconds: float
    bad_frames: list[dict[str, str]] = field(default_factory=list)
    #: with a camera height: the frames whose road was not found (left in the model's units)
    not_metric: list[str] = field(default_factory=list)


@dataclass
class _Pair:
    """One network input: a frame, its target and source tensors at the network size, its K."""

    frame: _Frame
    image_tgt: torch.Tensor  # (3, H, W)
    image_src: torch.Tensor  # (3, H, W): the previous frame, or the frame itself
    K: torch.Tensor  # (1, 3, 3) at the network size


@dataclass
class _PairLog:
    """What :func:`_pairs` saw besides the pairs: the skipped first frame, the unreadable
    frames (``{"frame", "file", "reason"}``) and the first frame's K."""

    skipped: list[str] = field(default_factory=list)
    bad_frames: list[dict[str, str]] = field(default_factory=list)
    first_K: list[list[float]] = field(default_factory=list)


def _pairs(
    frames: Iterator[_Frame],
    predictor: DepthPredictor,
    first_frame: Literal["repeat", "skip"],
    log: _PairLog,
) -> Iterator[_Pair]:
    """Frame source -> network inputs: every frame with its previous frame as the source (the
    first frame: itself, or skipped under ``first_frame="skip"`` for a multi-frame model). An
    unreadable frame is logged and passed over: the next frame's source is the last good one."""
    prev: torch.Tensor | None = None
    multi = predictor.multi_frame
    for frame in frames:
        if frame.rgb is None:
            log.bad_frames.append({"frame": frame.name, "file": frame.file, "reason": frame.reason})
            continue
        h, w = frame.rgb.shape[:2]
        x = predictor.network_input(frame.rgb)
        K = predictor.network_K((h, w))
        if not log.first_K:
            log.first_K = K[0].tolist()
        if multi and prev is None and first_frame == "skip":
            log.skipped.append(frame.name)
        else:
            yield _Pair(frame, x, x if prev is None else prev, K)
        prev = x


def _batches(pairs: Iterator[_Pair], batch_size: int) -> Iterator[list[_Pair]]:
    """Groups of ``batch_size`` pairs (the last one may be shorter), streamed."""
    batch: list[_Pair] = []
    for pair in pairs:
        batch.append(pair)
        if len(batch) >= batch_size:
            yield batch
            batch = []
    if batch:
        yield batch


def _size(frame: _Frame) -> tuple[int, int]:
    """``(h, w)`` of a readable frame."""
    assert frame.rgb is not None
    return int(frame.rgb.shape[0]), int(frame.rgb.shape[1])


def _depth_of(predictor: DepthPredictor, batch: list[_Pair]) -> list[np.ndarray]:
    """The model on one batch (:meth:`DepthPredictor.depth_batch`): float32 depth of each
    frame at its original resolution (bilinear from the network size, ``align_corners=False``)."""
    tgt = torch.stack([p.image_tgt for p in batch])
    src = torch.stack([p.image_src for p in batch])
    K = torch.cat([p.K for p in batch])
    sizes = [_size(p.frame) for p in batch]
    return [d.numpy().astype(np.float32) for d in predictor.depth_batch(tgt, src, K, sizes)]


class _DepthFiles:
    """Sink: ``<name>.npy`` (the depth) and ``<name>.png`` (its colour map) per frame."""

    def __init__(self, out_dir: Path) -> None:
        self.out_dir = out_dir

    def write(self, frame: _Frame, depth: np.ndarray, colour: np.ndarray) -> None:
        with atomic_file(self.out_dir / f"{frame.name}.npy") as fh:
            np.save(fh, depth)
        save_png(self.out_dir / f"{frame.name}.png", colour)

    def close(self) -> None:
        pass

    def abort(self) -> None:
        pass


class _SideBySideVideo:
    """Sink: ``input | depth`` frames of an ``mp4v`` video at the input's size and rate, opened
    at the first frame. It is written to a temporary file renamed into place by
    :meth:`close`; :meth:`abort` (a failed run) removes it."""

    def __init__(self, path: Path, fps: float) -> None:
        self.path, self.fps = path, fps
        self.tmp = temp_path(path)
        self.writer: cv2.VideoWriter | None = None

    def write(self, frame: _Frame, depth: np.ndarray, colour: np.ndarray) -> None:
        assert frame.rgb is not None
        h, w = depth.shape
        if self.writer is None:
            fourcc = cv2.VideoWriter_fourcc(*"mp4v")  # type: ignore[attr-defined]
            self.writer = cv2.VideoWriter(str(self.tmp), fourcc, self.fps, (2 * w, h))
            if not self.writer.isOpened():
                self.abort()
                raise WriteError(self.path, "OpenCV cannot open an mp4v video writer here")
        side = np.concatenate([frame.rgb, colour], 1)
        self.writer.write(cv2.cvtColor(side, cv2.COLOR_RGB2BGR))

    def close(self) -> None:
        """Finish the video and move it into place (OpenCV reports no write errors: a full
        disk is recognised by the free space left)."""
        if self.writer is None:
            return
        self.writer.release()
        self.writer = None
        try:
            if disk_full(self.tmp.parent):
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            if not self.tmp.is_file() or self.tmp.stat().st_size == 0:
                raise OSError(errno.EIO, "OpenCV wrote no video data")
            os.replace(self.tmp, self.path)
        except OSError as err:
            self.abort()
            raise write_error(self.path, err) from None

    def abort(self) -> None:
        if self.writer is not None:
            self.writer.release()
            self.writer = None
        self.tmp.unlink(missing_ok=True)


def _check_predict_args(batch_size: int, first_frame: str, on_bad_frame: str) -> None:
    if batch_size < 1:
        raise ValueError(f"--batch-size must be >= 1, got {batch_size}")
    if first_frame not in ("repeat", "skip"):
        raise ValueError(f"--first-frame must be 'repeat' or 'skip', got {first_frame!r}")
    if on_bad_frame not in ("stop", "skip"):
        raise ValueError(f"--on-bad-frame must be 'stop' or 'skip', got {on_bad_frame!r}")


def predict(
    task: SelfSupervisedDepthTask,
    network_hw: tuple[int, int],
    input_path: str,
    output: str,
    camera: CameraModel | None = None,
    batch_size: int = 4,
    first_frame: Literal["repeat", "skip"] = "repeat",
    device: str = "auto",
    progress: bool = True,
    on_bad_frame: OnBadFrame = "stop",
    camera_height: float | None = None,
) -> PredictSummary:
    """Depth of an image, a folder of images (a sequence, sorted by name) or a video.

    The frames stream through frame source -> (target, previous frame) pairs -> batches -> the
    model (:class:`~dyna_geom.selfsup.predictor.DepthPredictor`: the resize, ``K`` and depth of
    the Python API) -> the output sinks (depth files; for a video, the side-by-side video), then
    ``predict.json`` records the run. Every file is written atomically; a failed write raises a
    one-line :class:`~dyna_geom.engine.safeio.WriteError` (a half-written video is removed).

    Args:
        task: a trained task in eval mode (``task(image_tgt, images_src, K, offsets)``).
        network_hw: the model's input size ``(H, W)``.
        input_path: an image, a folder of images or a video file.
        output: the output folder (created; checked writable before the first frame).
        camera: the input's intrinsics (default: :class:`CameraModel` ``()``).
        batch_size: frames per forward pass.
        first_frame: ``"repeat"`` or ``"skip"`` (module docstring).
        device: ``"auto"``, ``"cpu"`` or ``"cuda"``.
        progress: show a tqdm bar.
        on_bad_frame: an unreadable image of a folder stops the run (``"stop"``, a one-line
            ``ValueError``) or is listed in ``predict.json`` and passed over (``"skip"``).
        camera_height: the camera's height above the road in metres: each depth map is
            scaled to put the road at that height (metric depth, ``DepthPredictor``'s
            ``camera_height``); the frames without a usable road keep the model's units and
            are listed in ``predict.json``'s ``not_metric``. ``None``: the model's units.

    Returns:
        A :class:`PredictSummary`.
    """
    _check_predict_args(batch_size, first_frame, on_bad_frame)
    ensure_writable_dir(output, "--output", create=False)
    camera = camera or CameraModel()
    predictor = DepthPredictor(task, network_hw, _device(device), camera_height)
    predictor.camera = camera
    source = _open_input(input_path, on_bad_frame)
    multi = predictor.multi_frame
    if source.kind == "image" and first_frame == "skip" and multi:
        if source.close is not None:
            source.close()
        raise ValueError("--first-frame skip leaves nothing to predict for a single --input image")
    out_dir = ensure_writable_dir(output, "--output")  # before the first frame
    t0 = time.perf_counter()
    video_path = out_dir / f"{source.stem}_depth.mp4" if source.kind == "video" else None
    sinks: list[Any] = [_DepthFiles(out_dir)]
    if video_path is not None:
        sinks.append(_SideBySideVideo(video_path, source.fps))
    log = _PairLog()
    bar = tqdm(
        total=source.total, desc=f"predict ({source.kind})", unit="frame", disable=not progress
    )
    not_metric: list[str] = []
    try:
        names = _run_sinks(
            predictor,
            _pairs(_counted(source.frames, bar), predictor, first_frame, log),
            batch_size,
            sinks,
            not_metric,
        )
    finally:
        bar.close()
        if source.close is not None:
            source.close()
    summary = PredictSummary(
        names,
        log.skipped,
        out_dir,
        video_path,
        multi,
        time.perf_counter() - t0,
        log.bad_frames,
        not_metric,
    )
    unit = "model units" if camera_height is None else f"metres (camera height {camera_height} m)"
    policies: dict[str, str] = {
        "first_frame": first_frame,
        "on_bad_frame": on_bad_frame,
        "unit": unit,
    }
    _write_record(summary, input_path, source, network_hw, policies, camera, log)
    return summary


def _run_sinks(
    predictor: DepthPredictor,
    pairs: Iterator[_Pair],
    batch_size: int,
    sinks: list[Any],
    not_metric: list[str],
) -> list[str]:
    """The model on ``pairs`` in batches, every result to every sink; the sinks are closed
    (completed) after the last frame, or aborted on any failure. The frames the predictor
    could not put in metres go to ``not_metric``.

    Returns:
        The names of the frames written, in order.
    """
    names: list[str] = []
    try:
        for batch in _batches(pairs, batch_size):
            depths = _depth_of(predictor, batch)
            metric = predictor.last_metric or [True] * len(batch)
            not_metric += [p.frame.name for p, ok in zip(batch, metric) if not ok]
            for pair, depth in zip(batch, depths):
                colour = colorize_depth(depth)
                for sink in sinks:
                    sink.write(pair.frame, depth, colour)
                names.append(pair.frame.name)
        for sink in sinks:
            sink.close()
    except BaseException:
        for sink in sinks:
            sink.abort()
        raise
    return names


def _counted(frames: Iterator[_Frame], bar: Any) -> Iterator[_Frame]:
    """``frames``, advancing the progress bar as each one is read."""
    for frame in frames:
        yield frame
        bar.update(1)


def _write_record(
    summary: PredictSummary,
    input_path: str,
    source: _Source,
    network_hw: tuple[int, int],
    policies: dict[str, str],
    camera: CameraModel,
    log: _PairLog,
) -> None:
    """Sink of the run: ``predict.json`` (settings, frames, the skipped and unreadable frames,
    timing)."""
    record = {
        "input": str(input_path),
        "kind": source.kind,
        "network_size": list(network_hw),
        "multi_frame": summary.multi_frame,
        "first_frame": policies["first_frame"]
        if summary.multi_frame
        else "n/a (single-frame model)",
        "on_bad_frame": policies["on_bad_frame"],
        "intrinsics": camera.source,
        "K_network_first_frame": log.first_K,
        "frames": summary.names,
        "skipped": summary.skipped,
        "bad_frames": summary.bad_frames,
        "video": None if summary.video is None else summary.video.name,
        "depth": "float32 .npy at the input's original resolution (bilinear from the network size)",
        "unit": policies["unit"],
        "not_metric": summary.not_metric,
        "seconds": summary.seconds,
    }
    atomic_write_text(summary.output / "predict.json", json.dumps(record, indent=2))
