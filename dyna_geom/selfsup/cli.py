"""The command line both recipes share: ``train | evaluate | predict | export``.

``python recipes/<recipe>.py`` with no arguments is the **main job**: train the default preset,
then evaluate the trained network, the same network before training and the row-only prior on
the test split, print the results table and save ``results.json`` in the run folder.

Usage (``<recipe>`` = ``dyna_depthformer`` or ``monodepth2``)::

    python recipes/<recipe>.py train [--preset cpu_two_view] [--config cfg.yaml] [--run-dir D]
                                     [--resume latest|PATH] [--no-eval] [key=value ...]
    python recipes/<recipe>.py evaluate --checkpoint RUN_DIR|final.pt [--split test] [key=value ...]
    python recipes/<recipe>.py predict --checkpoint ... --input IMG|DIR|VIDEO --output DIR
    python recipes/<recipe>.py export --checkpoint ... --output model.onnx

Without a command (nothing, or an option or override first) the command is ``train``.
Overrides are dotted config keys (``train.batch_size=4``, ``model.num_points=2``), before,
between or after the options. ``--print-config`` prints the config a command would run with as
YAML (the format of ``--config``) and exits: for ``train`` the preset or ``--config`` file with
the overrides, for the others the checkpoint's config with the overrides. An unknown command,
option, preset or key, a missing path, a resolution that is not a multiple of 32 or a missing
optional dependency (``export`` needs ``pip install -e ".[onnx]"``) is a one-line error before
any work starts.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import logging
import os
import platform
import shlex
import sys
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from dyna_geom.engine.checkpoint import CheckpointError, load_checkpoint
from dyna_geom.engine.config import (
    ConfigError,
    apply_overrides,
    dump_yaml,
    from_dict,
    from_yaml,
    to_dict,
)
from dyna_geom.engine.distributed import barrier
from dyna_geom.engine.runlock import RunLockedError, check_run_lock, run_lock
from dyna_geom.engine.safeio import WriteError, atomic_write_text, ensure_writable_dir
from dyna_geom.engine.signals import (
    StopRequested,
    clear_pending,
    pending_stop,
    signal_name,
    stop_signals,
)
from dyna_geom.engine.trainer import (
    NonFiniteLossError,
    Trainer,
    TrainingCollapsedError,
    seed_everything,
)
from dyna_geom.selfsup.builders import build_dataset
from dyna_geom.selfsup.cli_args import UsageError, parse_command_line
from dyna_geom.selfsup.evaluation import (
    MetricDepthEvaluator,
    RowPrior,
    evaluate_depth,
    evaluate_pose,
    format_results_table,
    parameter_device,
    pose_test_dataset,
)
from dyna_geom.selfsup.export import export_onnx
from dyna_geom.selfsup.loader import RecipeSpec, load_task, resolve_model_file
from dyna_geom.selfsup.predict import CameraModel, parse_intrinsics, parse_normalized_intrinsics
from dyna_geom.selfsup.predict import predict as predict_depth
from dyna_geom.selfsup.task import SelfSupervisedDepthTask

# RecipeSpec, load_task and resolve_model_file live in dyna_geom.selfsup.loader and stay
# importable from here (the recipes import RecipeSpec from this module).
__all__ = [
    "MissingExtraError",
    "RecipeSpec",
    "main",
    "load_task",
    "resolve_model_file",
    "from_scratch_note",
]

log = logging.getLogger("dyna_geom.selfsup")


class MissingExtraError(RuntimeError):
    """An optional dependency of a command is not installed (the message names the extra)."""


def _versions() -> dict[str, str]:
    import kornia
    import numpy

    from dyna_geom._version import __version__

    return {
        "dyna_geom": __version__,
        "torch": torch.__version__,
        "kornia": kornia.__version__,
        "numpy": numpy.__version__,
        "python": platform.python_version(),
    }


def _make_config(
    spec: RecipeSpec, preset: str, config: str | None, overrides: Sequence[str]
) -> Any:
    if config is not None:
        cfg: Any = from_yaml(spec.config_cls, config)
    else:
        cfg = spec.presets.get(preset)
    cfg = apply_overrides(cfg, list(overrides))
    return cfg


def _train_config(spec: RecipeSpec, args: argparse.Namespace) -> Any:
    """The config ``train`` runs with: the preset or ``--config`` file, the overrides and
    ``--run-dir``."""
    cfg = _make_config(spec, args.preset, args.config, args.overrides)
    return cfg if args.run_dir is None else replace(cfg, run_dir=args.run_dir)


def _checkpoint_config(spec: RecipeSpec, checkpoint: str, overrides: Sequence[str]) -> Any:
    """The config ``evaluate``, ``predict`` and ``export`` run with, resolved as
    :func:`load_task` resolves it: the checkpoint's stored config (older keys upgraded) with the
    overrides. The model is neither built nor given the weights."""
    path = resolve_model_file(checkpoint)
    state = load_checkpoint(path, weights_only=False)
    if "config" not in state:
        raise ValueError(f"checkpoint {path} is not a {spec.name} model file (no 'config')")
    stored: Any = from_dict(spec.config_cls, state["config"], upgrade=True)
    return apply_overrides(stored, list(overrides))


def _print_config(spec: RecipeSpec, args: argparse.Namespace) -> int:
    """``--print-config``: the config of the command as YAML on stdout, the format of
    ``--config`` (:func:`~dyna_geom.engine.config.dump_yaml`); nothing is trained, evaluated,
    loaded into a model or written."""
    if args.command == "train":
        cfg = _train_config(spec, args)
    else:
        cfg = _checkpoint_config(spec, args.checkpoint, args.overrides)
    sys.stdout.write(dump_yaml(cfg))
    return 0


def _require(command: str, extra: str, *modules: str) -> None:
    """Refuse ``command`` with a :class:`MissingExtraError` naming the first of ``modules``
    that cannot be imported and the ``pip install`` of the ``extra`` that provides them."""
    for name in modules:  # found, not imported: no import-error guard in the command line
        if (
            name in sys.modules
            and sys.modules[name] is None
            or (name not in sys.modules and importlib.util.find_spec(name) is None)
        ):
            raise MissingExtraError(f'{command} needs {name}: pip install -e ".[{extra}]"')


def _table_rows(label: str, summary: dict[str, Any]) -> dict[str, dict[str, dict[str, float]]]:
    """The rows of one model: ``overall``; where the data has a region mask, ``static`` (the
    pixels outside it) and ``dynamic`` (inside it), both averaged per image like ``overall``, and
    ``dyn (px)``, the dynamic pixels weighted equally; where metric depth was scored, ``metric``
    (every frame with a usable road, scaled by the camera height instead of the median)."""
    rows = {"overall": summary["metrics"]}
    static = summary.get("static")
    if static and static.get("num_images", 0):
        rows["static"] = static["per_image"]
    region = summary.get("region")
    if region and region.get("num_images", 0):
        rows["dynamic"] = region["per_image"]
        rows["dyn (px)"] = region["pixel_weighted"]
    metric = summary.get("metric")
    if metric and metric.get("num_images", 0):
        rows["metric"] = metric["metrics"]
    return {label: rows}


def metric_line(label: str, metric: dict[str, Any] | None) -> str | None:
    """One line on the ``metric`` row: the frames it scores and its scale against the median
    scale (:class:`~dyna_geom.selfsup.evaluation.MetricDepthEvaluator`)."""
    if not metric:
        return None
    ratio = metric["scale_ratio"]
    return (
        f"{label}: camera-height scale on {metric['num_images']} of {metric['frames']} frames "
        f"({metric['no_road']} without a usable road, not scored); over the median scale: "
        f"median {ratio['median']:.3f}, std/median {ratio['std_over_median']:.3f}"
    )


def _evaluate_task(
    task: SelfSupervisedDepthTask, test_set: Any, pose_set: Any, cfg: Any, network: bool = True
) -> tuple[dict[str, Any], dict[str, Any] | None, dict[str, Any] | None]:
    """Depth summary, test-time pose figures and (``network``) pose-network figures of
    ``task``, evaluated on the device its parameters are on. Without ``task.test_pose`` the two
    pose results are one; with ``network=False`` the third is ``None``."""
    task.eval()
    device = parameter_device(task)
    metric = MetricDepthEvaluator(cfg.eval, cfg.data.camera_height)
    depth = evaluate_depth(
        task.predict_batch,
        test_set,
        cfg.eval,
        device=device,
        progress=cfg.train.progress,
        metric=metric,
    ).summary()
    depth["metric"] = metric.summary()
    pose = evaluate_pose(task, pose_set, cfg.eval, device=device)
    if not network:
        return depth, pose, None
    if not hasattr(task, "test_pose"):
        return depth, pose, pose
    return depth, pose, evaluate_pose(task, pose_set, cfg.eval, device=device, pose="network")


def _print_pose(label: str, pose: dict[str, Any] | None, network: dict[str, Any] | None) -> None:
    """The ego-motion line of the pose used at test time and, where its figures differ (a task
    whose ``test_pose`` refines the network's), the pose network's own line."""
    if pose is not None:
        print(pose_line(label, pose))
    same = json.dumps(pose, sort_keys=True) == json.dumps(network, sort_keys=True)  # NaN-safe
    if network is not None and not same:
        print(pose_line(f"pose network alone{label.removeprefix('ego-motion')}", network))


def _command(spec: RecipeSpec, args: argparse.Namespace, *words: str) -> str:
    """The shell command of this recipe's ``words`` (``train ...``, ``evaluate ...``)."""
    script = sys.argv[0] if sys.argv and sys.argv[0].endswith(".py") else f"recipes/{spec.name}.py"
    return shlex.join(["python", script, *words])


def _train_command(spec: RecipeSpec, args: argparse.Namespace, run_dir: Path) -> str:
    """The command that resumes this training: its preset or config, run folder and overrides,
    with ``--resume latest``."""
    source = ["--config", args.config] if args.config else ["--preset", args.preset]
    flags = ["--no-eval"] * args.no_eval + ["--allow-config-change"] * args.allow_config_change
    words = ["train", *source, "--run-dir", str(run_dir), "--resume", "latest", *flags]
    return _command(spec, args, *words, *args.overrides)


def from_scratch_note(cfg: Any) -> str | None:
    """The one line a training on KITTI or Cityscapes prints when an encoder starts from
    scratch (``model.encoder_weights`` or ``model.pose_weights`` not set): the paper starts
    both from ImageNet; ``None`` on the synthetic scenes or with both weights given.

    Example:
        >>> from types import SimpleNamespace as NS
        >>> cfg = NS(data=NS(dataset="synthetic"), model=NS(encoder_weights=None))
        >>> from_scratch_note(cfg) is None
        True
    """
    if cfg.data.dataset not in ("kitti", "cityscapes"):
        return None
    unset = [k for k in ("encoder_weights", "pose_weights") if getattr(cfg.model, k) is None]
    if not unset:
        return None
    m = cfg.model
    return (
        f"note: training on {cfg.data.dataset} from scratch ({' and '.join(f'model.{k}' for k in unset)} "
        "not set), unlike the paper, which starts both encoders from ImageNet: pass torchvision's "
        f"checkpoints as model.encoder_weights=resnet{m.encoder_layers}.pth "
        f"model.pose_weights=resnet{m.pose_layers}.pth (local files, nothing is downloaded)"
    )


def _check_run_dir_free(run_dir: Path, args: argparse.Namespace) -> None:
    """Before any work: refuse a run folder that another live training holds (rank 0; the
    other ranks wait for its lock), or that holds a run and neither ``--resume`` nor
    ``--overwrite`` is given."""
    if int(os.environ.get("RANK", "0")) == 0:
        check_run_lock(run_dir)
    if (
        args.resume is None
        and not args.overwrite
        and (run_dir / "checkpoints" / "latest.pt").is_file()
    ):
        raise ValueError(
            f"{run_dir} already holds a run: add --resume latest to continue it, --overwrite to "
            "start again, or --run-dir for a new folder"
        )


def cmd_train(spec: RecipeSpec, args: argparse.Namespace) -> int:
    """Train; then, on rank 0 only, evaluate on the training device, print, write the results.

    Under torchrun every rank trains; the other ranks skip the evaluations and return after
    :meth:`Trainer.fit` (the untrained evaluation before it holds them at a barrier).

    Before the first evaluation rank 0 checks that the run folder is writable and takes its
    lock (:mod:`dyna_geom.engine.runlock`). SIGTERM and SIGINT are deferred until the trainer's
    next safe point (a checkpoint is written) up to the end of training, and stop at once
    during the final evaluation, where ``final.pt`` is complete.
    """
    cfg = _train_config(spec, args)
    run_dir = Path(cfg.run_dir)
    _check_run_dir_free(run_dir, args)
    note = from_scratch_note(cfg)
    if note is not None and int(os.environ.get("RANK", "0")) == 0:
        log.warning(note)
    train_set = build_dataset(cfg.data, "train")
    val_set = build_dataset(cfg.data, "val")
    test_set = None if args.no_eval else build_dataset(cfg.data, "test")
    pose_set = None if test_set is None else pose_test_dataset(cfg.data, test_set)
    seed_everything(cfg.train.seed)
    task = spec.build_task(cfg)
    trainer = Trainer(
        task,
        train_set,
        val_set,
        cfg.train,
        run_dir,
        config=cfg,
        preset=cfg.preset,
        resume_command=_train_command(spec, args, run_dir),
    )
    results: dict[str, Any] = {"recipe": spec.name, "preset": cfg.preset, "versions": _versions()}
    table: dict[str, dict[str, dict[str, float]]] = {}
    if trainer.is_main:
        ensure_writable_dir(run_dir, "run folder")
    with run_lock(run_dir, enabled=trainer.is_main), stop_signals(defer=True):
        if test_set is not None and args.resume is None:
            table.update(_untrained_evaluation(task, trainer, test_set, pose_set, cfg, results))
        t0 = time.perf_counter()
        fit = trainer.fit(
            resume=args.resume,
            overwrite=args.overwrite,
            allow_config_change=args.allow_config_change,
        )
        late_signal = pending_stop()
        clear_pending()
    results["train"] = {
        "seconds": time.perf_counter() - t0,
        "steps": fit.step,
        "epochs": fit.epoch,
        "nonfinite_skipped": fit.nonfinite_skipped,
        "final": str(fit.final_path),
        "precision": trainer.precision,
    }
    evaluate = _command(spec, args, "evaluate", "--checkpoint", str(run_dir))
    if late_signal is not None:  # arrived after the trainer's last safe point
        raise StopRequested(
            late_signal,
            f"stopped by {signal_name(late_signal)} after training: training is complete "
            f"({fit.final_path}); evaluate with: {evaluate}",
        )
    if test_set is None or not trainer.is_main:
        return 0
    try:
        _final_evaluation(spec, task, cfg, results, table, (train_set, test_set, pose_set))
    except StopRequested as stop:
        raise StopRequested(
            stop.signum,
            f"stopped by {stop.name} during the final evaluation: training is complete "
            f"({fit.final_path}); evaluate with: {evaluate}",
        ) from None
    return 0


def _untrained_evaluation(
    task: SelfSupervisedDepthTask,
    trainer: Trainer,
    test_set: Any,
    pose_set: Any,
    cfg: Any,
    results: dict[str, Any],
) -> dict[str, dict[str, dict[str, float]]]:
    """The same network before training, evaluated on rank 0 on the training device (the
    other ranks wait at a barrier); fills ``results`` and returns its table rows."""
    task.to(trainer.dist.device)  # fit moves it there too; evaluate where it will train
    rows: dict[str, dict[str, dict[str, float]]] = {}
    if trainer.is_main:
        before, results["untrained_pose"], _ = _evaluate_task(
            task, test_set, pose_set, cfg, network=False
        )
        rows = _table_rows("untrained (same network)", before)
        results["untrained"] = before
    barrier()
    return rows


def _final_evaluation(
    spec: RecipeSpec,
    task: SelfSupervisedDepthTask,
    cfg: Any,
    results: dict[str, Any],
    table: dict[str, dict[str, dict[str, float]]],
    sets: tuple[Any, Any, Any],
) -> None:
    """The trained network and the row prior on the test split; prints the table and writes
    ``results.json`` (:func:`_report_train`)."""
    train_set, test_set, pose_set = sets
    trained, results["pose"], results["pose_network"] = _evaluate_task(
        task, test_set, pose_set, cfg
    )
    results["trained"] = trained
    prior = RowPrior().fit(train_set)
    results["row_prior"] = evaluate_depth(prior, test_set, cfg.eval).summary()
    table = {
        **_table_rows(f"{spec.name} (trained)", trained),
        **table,
        **_table_rows("row prior", results["row_prior"]),
    }
    results["protocol"] = to_dict(cfg.eval)
    results["config"] = to_dict(cfg)
    _report_train(spec, cfg, results, format_results_table(table), len(test_set))


def _report_train(
    spec: RecipeSpec,
    cfg: Any,
    results: dict[str, Any],
    text: str,
    num_test: int,
) -> None:
    """Print the results of :func:`cmd_train` and write ``results.json`` / ``results.txt``."""
    print(
        f"\n{spec.name}: {num_test} test frames, frames {cfg.data.test_frame_ids}, "
        f"{results['train']['steps']} steps in {results['train']['seconds'] / 60:.1f} min "
        f"(precision {results['train']['precision']})"
    )
    print(text)
    ratio = results["trained"].get("ratio")
    if ratio:
        print(
            f"median scaling ratio (trained): median {ratio['median']:.3f}, std/median {ratio['std_over_median']:.3f}"
        )
    line = metric_line("metric depth (trained)", results["trained"].get("metric"))
    if line:
        print(line)
    _print_pose("ego-motion (trained)", results["pose"], results["pose_network"])
    run_dir = Path(cfg.run_dir)
    atomic_write_text(run_dir / "results.json", json.dumps(results, indent=2, default=float))
    atomic_write_text(run_dir / "results.txt", text + "\n")
    print(f"results: {run_dir / 'results.json'}")


def pose_line(label: str, pose: dict[str, Any]) -> str:
    """One line of :func:`~dyna_geom.selfsup.evaluation.evaluate_pose`'s figures."""
    return (
        f"{label}, {pose['num_pairs']} (t, t-1) pairs: rotation error {pose['rot_deg_median']:.2f} deg "
        f"(true rotations {pose['gt_rot_deg_median']:.2f} deg), translation direction "
        f"{pose['dir_deg_median']:.2f} deg, speed correlation {pose['speed_corr']:.2f}, "
        f"speed-ratio std/median {pose['speed_ratio_spread']:.2f} (true speeds "
        f"{pose['gt_speed_spread']:.2f})"
    )


def cmd_evaluate(spec: RecipeSpec, args: argparse.Namespace) -> int:
    task, cfg = load_task(spec, args.checkpoint, args.overrides)
    dataset = build_dataset(cfg.data, args.split)
    pose_set = pose_test_dataset(cfg.data) if args.split == "test" else None
    summary, pose, pose_network = _evaluate_task(task, dataset, pose_set, cfg)
    print(format_results_table(_table_rows(spec.name, summary)))
    line = metric_line("metric depth", summary.get("metric"))
    if line:
        print(line)
    _print_pose("ego-motion", pose, pose_network)
    out = (
        Path(args.output)
        if args.output
        else resolve_model_file(args.checkpoint).parent / f"eval_{args.split}.json"
    )
    atomic_write_text(
        out,
        json.dumps(
            {
                "recipe": spec.name,
                "split": args.split,
                "metrics": summary,
                "pose": pose,
                "pose_network": pose_network,
                "protocol": to_dict(cfg.eval),
                "config": to_dict(cfg),
                "versions": _versions(),
            },
            indent=2,
            default=float,
        ),
    )
    print(f"results: {out}")
    return 0


def _camera(args: argparse.Namespace) -> CameraModel:
    if args.intrinsics is not None:
        return CameraModel(
            pixel_K=parse_intrinsics(args.intrinsics), source=f"pixel intrinsics {args.intrinsics}"
        )
    if args.normalized_intrinsics is not None:
        return CameraModel(
            normalized_K=parse_normalized_intrinsics(args.normalized_intrinsics),
            source=f"normalised intrinsics {args.normalized_intrinsics}",
        )
    return CameraModel()


def cmd_predict(spec: RecipeSpec, args: argparse.Namespace) -> int:
    """``predict``: depth maps of ``--input`` in ``--output`` (errors raise ``ValueError`` /
    ``FileNotFoundError``, which :func:`main` prints as one line with exit code 2)."""
    camera = _camera(args)  # validate the cheap arguments before loading the model
    if not Path(args.input).exists():
        raise FileNotFoundError(f"--input not found: {args.input}")
    ensure_writable_dir(args.output, "--output", create=False)  # before the model loads
    task, cfg = load_task(spec, args.checkpoint, args.overrides)
    network_hw = (int(cfg.data.height), int(cfg.data.width))
    summary = predict_depth(
        task,
        network_hw,
        args.input,
        args.output,
        camera,
        args.batch_size,
        args.first_frame,
        args.device,
        progress=not args.no_progress,
        on_bad_frame=args.on_bad_frame,
        camera_height=args.camera_height,
    )
    extra = f", video {summary.video}" if summary.video else ""
    if args.camera_height is not None:
        lost = f"; {len(summary.not_metric)} without a usable road left in model units"
        extra += f", in metres{lost if summary.not_metric else ''}"
    skipped = f" ({len(summary.skipped)} skipped: first frame)" if summary.skipped else ""
    if summary.bad_frames:
        shown = ", ".join(b["frame"] for b in summary.bad_frames[:3])
        more = ", ..." if len(summary.bad_frames) > 3 else ""
        skipped += f" ({len(summary.bad_frames)} unreadable skipped: {shown}{more})"
    print(
        f"predict: {len(summary.names)} depth maps{skipped} in {summary.output}{extra} "
        f"({summary.seconds:.1f} s)"
    )
    return 0


def cmd_export(spec: RecipeSpec, args: argparse.Namespace) -> int:
    """``export``: the ONNX graph, checked with onnxruntime; exit code 1 if the check fails.
    Without the ``onnx`` extra it is refused before the model loads."""
    _require("export", "onnx", "onnx", "onnxruntime")
    task, cfg = load_task(spec, args.checkpoint, args.overrides)
    doc = export_onnx(task, cfg, args.output, args.opset, args.exporter)
    for label in ("random", "real (synthetic scene)"):
        c = doc["verification"][label]
        verdict = "ok" if c["passed"] else "FAILED"
        print(
            f"onnxruntime vs PyTorch, {label} input: max abs error {c['max_abs_error']:.3g} "
            f"(max depth {c['max_abs_depth']:.3g}) {verdict}"
        )
    print(
        f"export: {args.output} (opset {doc['opset']}, {doc['exporter']} exporter), "
        f"documented in {args.output}.json"
    )
    return 0 if doc["passed"] else 1


def main(spec: RecipeSpec, argv: Sequence[str] | None = None) -> int:
    """Run the recipe's command line; returns the exit code (0 after ``--help``).

    Every failure is one line on stderr: a refused command line, config or checkpoint
    (``error: ...``, exit code 2); a file that cannot be written, a run folder in use by
    another training, a missing optional dependency, or a training that stopped on non-finite
    losses or a collapse (``error: ...``, exit code 1); a stop by
    SIGINT or SIGTERM (``stopped by ...``, exit code 130 or 143).
    """
    commands = {
        "train": cmd_train,
        "evaluate": cmd_evaluate,
        "predict": cmd_predict,
        "export": cmd_export,
    }
    try:
        args = parse_command_line(spec, sys.argv[1:] if argv is None else argv, __doc__ or "")
    except SystemExit as done:  # --help, printed
        return int(done.code or 0)
    except UsageError as err:
        _print_error_line(f"error: {err}")
        return 2
    run = _print_config if args.print_config else commands[args.command]
    try:
        with stop_signals(defer=False):
            return run(spec, args)
    except (ConfigError, CheckpointError, ValueError, FileNotFoundError) as err:
        _print_error_line(f"error: {err}")
        return 2
    except (
        WriteError,
        RunLockedError,
        MissingExtraError,
        NonFiniteLossError,
        TrainingCollapsedError,
    ) as err:
        _print_error_line(f"error: {err}")
        return 1
    except StopRequested as stop:
        _print_error_line(str(stop))
        return stop.exit_code


def _print_error_line(line: str) -> None:
    """Write ``line`` to stderr in one ``write`` call.

    Under torchrun every rank reports the same refusal into one shared pipe; ``print`` writes
    the text and the newline separately, so two ranks' lines could interleave mid-line. A single
    write below ``PIPE_BUF`` (4096 bytes on Linux) is atomic, so each rank's line stays whole.
    """
    sys.stderr.flush()
    data = (" ".join(line.splitlines()) + "\n").encode("utf-8", "replace")
    try:
        os.write(sys.stderr.fileno(), data)
    except (OSError, ValueError, AttributeError):  # stderr replaced (pytest capture, IDEs)
        print(line, file=sys.stderr)
