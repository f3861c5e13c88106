"""The argument parser of the recipes' command line (:mod:`dyna_geom.selfsup.cli` runs it).

:func:`parse_command_line` picks the command from the first argument (none, an option or a
``key=value`` override: ``train``; a word that is no command: a :class:`UsageError` naming
it), then parses the rest with options and overrides in any order
(:meth:`argparse.ArgumentParser.parse_intermixed_args`). Every refusal is a
:class:`UsageError` (one line) instead of argparse's usage text and exit; ``--help`` prints
plain text with each option's default and exits with ``SystemExit(0)``.

Example:
    >>> from dyna_geom.engine.config import PresetRegistry
    >>> from dyna_geom.selfsup.loader import RecipeSpec
    >>> spec = RecipeSpec("demo", object, PresetRegistry(), "cpu", lambda cfg: None)
    >>> args = parse_command_line(spec, ["train.seed=1", "--no-eval", "train.max_steps=2"])
    >>> args.command, args.no_eval, args.overrides
    ('train', True, ['train.seed=1', 'train.max_steps=2'])
    >>> parse_command_line(spec, ["evalute"])
    Traceback (most recent call last):
    ...
    dyna_geom.selfsup.cli_args.UsageError: unknown command 'evalute' (did you mean evaluate?); the commands are train, evaluate, predict and export
"""

from __future__ import annotations

import argparse
import difflib
import re
from collections.abc import Sequence
from typing import Any, NoReturn

from dyna_geom.selfsup.loader import RecipeSpec

__all__ = ["COMMANDS", "HelpFormatter", "UsageError", "parse_command_line", "plain_text"]

#: The commands, in the order the help lists them; ``train`` is the one without a name.
COMMANDS = ("train", "evaluate", "predict", "export")

#: The options a command needs to run but not to print its config (``--print-config``).
_NEEDED_TO_RUN = {"predict": ("--input", "--output"), "export": ("--output",)}

_CHECKPOINT_HELP = "a run folder (its final.pt, else checkpoints/latest.pt) or a model file"

_PREDICT_HELP = """Depth for an image, a folder of images (a sequence, sorted by name) or a video.

Writes <name>.npy (float32 depth at the input's original resolution) and <name>.png (colour
map) per frame, <stem>_depth.mp4 (input | depth) for a video, and predict.json. Frames are
resized to the model's training size; the intrinsics are scaled exactly with them. A
multi-frame model gets the previous frame as its source; the first frame is its own previous
frame (--first-frame repeat) or has no output (skip). Without --intrinsics or
--normalized-intrinsics the camera is fx = 0.58 W, fy = 1.92 H, centred (synthetic / KITTI-like).
"""

_EXPORT_HELP = """ONNX of the inference graph (pose network inside), checked with onnxruntime.

Inputs image_tgt, image_prev (1, 3, H, W) RGB in [0, 1] at the training size and K (1, 3, 3)
pixel intrinsics at H x W (a single-frame model: image_tgt only); output depth (1, 1, H, W).
<output>.json documents the graph, the expected intrinsics and the measured errors.
Needs the onnx extra: pip install -e ".[onnx]".
"""


class UsageError(ValueError):
    """A refused command line: an unknown command or option, a missing or invalid argument."""


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Descriptions with their line breaks kept, and ``(default: ...)`` after each option that
    has a default to show (not after flags, required options, or options unset by default)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.required or action.default is None or action.default is False:
            return action.help
        return super()._get_help_string(action)


class _Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose refusals raise :class:`UsageError`, one line that says where
    the help is, instead of printing the usage and exiting."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{message} (see {self.prog} --help)")


def plain_text(rst: str) -> str:
    """``rst`` (a docstring) as plain text for ``--help``: inline literals and strong emphasis
    lose their markup, and the ``::`` that opens a literal block becomes ``:``.

    Example:
        >>> plain_text("Run ``train``, the **main job**::")
        'Run train, the main job:'
    """
    text = re.sub(r"``(.+?)``", r"\1", rst)
    text = re.sub(r"\*\*(.+?)\*\*", r"\1", text)
    return re.sub(r"::$", ":", text, flags=re.MULTILINE)


def parse_command_line(
    spec: RecipeSpec, argv: Sequence[str], description: str = ""
) -> argparse.Namespace:
    """The parsed arguments of ``argv`` (without the program name), with ``command`` set.

    Args:
        spec: the recipe (its name, presets and default preset).
        argv: the arguments; no command (nothing, or an option or ``key=value`` first) is
            ``train``.
        description: the text above the top-level ``--help`` (reST, shown as plain text).

    Raises:
        UsageError: an unknown command (naming it and the commands), an unknown option, a
            missing or invalid argument.
        SystemExit: ``--help`` was printed (code 0).
    """
    parser, commands = _parsers(spec, plain_text(description))
    argv = list(argv)
    if argv and argv[0] in ("-h", "--help"):
        parser.print_help()
        raise SystemExit(0)
    command = "train"
    if argv and argv[0] in commands:
        command = argv.pop(0)
    elif argv and not argv[0].startswith("-") and "=" not in argv[0]:
        close = difflib.get_close_matches(argv[0], COMMANDS, n=1)
        hint = f" (did you mean {close[0]}?)" if close else ""
        names = f"{', '.join(COMMANDS[:-1])} and {COMMANDS[-1]}"
        raise UsageError(f"unknown command {argv[0]!r}{hint}; the commands are {names}")
    sub = commands[command]
    args = sub.parse_intermixed_args(argv)
    args.command = command
    missing = [o for o in _NEEDED_TO_RUN.get(command, ()) if getattr(args, o[2:]) is None]
    if missing and not args.print_config:
        sub.error(f"the following arguments are required: {', '.join(missing)}")
    return args


def _parsers(
    spec: RecipeSpec, description: str
) -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    """The top-level parser (for its ``--help``) and the parser of each command."""
    parser = _Parser(
        prog=f"recipes/{spec.name}.py",
        description=description,
        epilog=f"Options of a command: recipes/{spec.name}.py COMMAND --help",
        formatter_class=HelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", title="commands", metavar="COMMAND")
    _add_train(sub, spec)
    _add_evaluate(sub)
    _add_predict(sub)
    _add_export(sub)
    return parser, dict(sub.choices)


def _add_command(subparsers: Any, name: str, summary: str, description: str = "") -> Any:
    """A command's parser: ``summary`` in the top-level list, ``description`` (default: the
    summary) above its own options."""
    return subparsers.add_parser(
        name, help=summary, description=description or summary, formatter_class=HelpFormatter
    )


def _add_overrides(parser: argparse.ArgumentParser, print_config: str) -> None:
    """The ``key=value`` overrides and ``--print-config`` (which prints ``print_config``)."""
    parser.add_argument(
        "--print-config",
        action="store_true",
        help=f"print {print_config} as YAML (the format of --config) and exit without work",
    )
    parser.add_argument(
        "overrides",
        nargs="*",
        metavar="key=value",
        help="config overrides, dotted keys (train.max_steps=2 model.num_points=2), "
        "before, between or after the options",
    )


def _add_train(subparsers: Any, spec: RecipeSpec) -> None:
    t = _add_command(
        subparsers,
        "train",
        "train, then evaluate on the test split (the command when none is named)",
    )
    names = ", ".join(spec.presets.names())
    t.add_argument("--preset", default=spec.default_preset, help=f"the config, one of {names}")
    t.add_argument("--config", default=None, help="a YAML config file (instead of a preset)")
    t.add_argument("--run-dir", default=None, help="the run folder (default: the config's run_dir)")
    t.add_argument("--resume", default=None, help="continue a run: 'latest' or a checkpoint path")
    t.add_argument("--no-eval", action="store_true", help="skip the test-split evaluation")
    t.add_argument(
        "--overwrite",
        action="store_true",
        help="start again in a run folder that holds a checkpoint",
    )
    t.add_argument(
        "--allow-config-change",
        action="store_true",
        help="resume although the config differs (e.g. more epochs)",
    )
    _add_overrides(t, "the resolved config (preset or --config, overrides, --run-dir)")


def _add_evaluate(subparsers: Any) -> None:
    e = _add_command(subparsers, "evaluate", "evaluate a trained model")
    e.add_argument("--checkpoint", required=True, help=_CHECKPOINT_HELP)
    e.add_argument(
        "--split", default="test", choices=("val", "test"), help="the split to evaluate on"
    )
    e.add_argument(
        "--output",
        default=None,
        help="the results JSON (default: eval_<split>.json next to the model file)",
    )
    _add_overrides(e, "the checkpoint's config with the overrides")


def _add_predict(subparsers: Any) -> None:
    p = _add_command(
        subparsers, "predict", "depth for an image, a folder or a video", _PREDICT_HELP
    )
    p.add_argument("--checkpoint", required=True, help=_CHECKPOINT_HELP)
    p.add_argument("--input", help="an image, a folder of images or a video (required)")
    p.add_argument("--output", help="the output folder (required)")
    cam = p.add_mutually_exclusive_group()
    cam.add_argument(
        "--intrinsics",
        default=None,
        help="pixel K at the input's size: 'fx,fy,cx,cy' or a .txt/.npy 3x3 file",
    )
    cam.add_argument(
        "--normalized-intrinsics",
        default=None,
        help="KITTI-style normalised 'fx,fy,cx,cy' (default 0.58,1.92,0.5,0.5)",
    )
    p.add_argument("--batch-size", type=int, default=4, help="frames per forward pass")
    p.add_argument(
        "--first-frame",
        choices=("repeat", "skip"),
        default="repeat",
        help="frame 0 of a sequence: its own previous frame (repeat), or no output (skip)",
    )
    p.add_argument(
        "--on-bad-frame",
        choices=("stop", "skip"),
        default="stop",
        help="an unreadable image of a folder: stop with an error, or skip it (listed in "
        "predict.json; the next frame takes the last good one as its source)",
    )
    p.add_argument("--device", default="auto", help="auto (CUDA if available), cpu or cuda")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--camera-height",
        type=float,
        default=None,
        metavar="METRES",
        help="metric depth: scale each frame so the road lies this far below the camera "
        "(1.65 on KITTI); frames without a usable road are listed in predict.json",
    )
    _add_overrides(p, "the checkpoint's config with the overrides")


def _add_export(subparsers: Any) -> None:
    e = _add_command(
        subparsers, "export", "ONNX of the inference graph, checked with onnxruntime", _EXPORT_HELP
    )
    e.add_argument("--checkpoint", required=True, help=_CHECKPOINT_HELP)
    e.add_argument("--output", help="the .onnx file (required)")
    e.add_argument(
        "--opset",
        type=int,
        default=18,
        help="ONNX opset, >= 16 (18: the dynamo exporter's own; others: legacy exporter)",
    )
    e.add_argument(
        "--exporter",
        choices=("dynamo", "legacy"),
        default="dynamo",
        help="torch.onnx.export(dynamo=True), or the TorchScript exporter",
    )
    _add_overrides(e, "the checkpoint's config with the overrides")
