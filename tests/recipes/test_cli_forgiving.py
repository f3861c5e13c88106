"""The recipes' command line forgives the order of its arguments and explains itself.

- Options and ``key=value`` overrides mix in any order (a real 2-step ``train`` runs).
- A mistyped command is one line naming it and the commands; no command is still ``train``.
- ``--help`` is plain text (no reST markup), every option has a help string, defaults show.
- ``--print-config`` prints the resolved config as YAML and does no work; for ``train`` the
  YAML fed back with ``--config`` prints the same YAML; for the checkpoint commands it is the
  config :func:`~dyna_geom.selfsup.loader.load_task` resolves.
- ``export`` without onnx (or onnxruntime) is one line naming the extra, before any loading.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
import yaml
from helpers import load_recipe

import dyna_geom.selfsup.cli as cli
from dyna_geom.engine.checkpoint import save_checkpoint
from dyna_geom.engine.config import apply_overrides, dump_yaml, from_yaml, to_dict
from dyna_geom.selfsup.cli_args import COMMANDS, _parsers, parse_command_line

DYNA = load_recipe("dyna_depthformer")
MONO = load_recipe("monodepth2")
RECIPES = pytest.mark.parametrize("mod", [DYNA, MONO], ids=["dyna_depthformer", "monodepth2"])
TINY = ["train.max_steps=2", "train.seed=1"]
ONNX_LINE = 'error: export needs {}: pip install -e ".[onnx]"'


def _error_line(capsys: pytest.CaptureFixture[str]) -> str:
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in captured.err, captured.err
    return lines[0]


def _no_work(*args: Any, **kwargs: Any) -> None:
    raise AssertionError("--print-config did work")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained smoke Dyna-DepthFormer saved as a run folder's ``final.pt``."""
    run = tmp_path_factory.mktemp("run")
    cfg = apply_overrides(DYNA.smoke(), [f"run_dir={run}", "train.seed=3"])
    state = {"model": DYNA.build_task(cfg).state_dict(), "config": to_dict(cfg), "step": 0}
    save_checkpoint(run / "final.pt", state)
    return run


# ---------------------------------------------------------------- argument order
def test_options_and_overrides_mixed_train(tmp_path: Path) -> None:
    run = tmp_path / "run"
    argv = ["train", "--preset", "smoke", "train.max_steps=2", "--no-eval", "train.seed=1",
            "--run-dir", str(run)]  # fmt: skip
    assert DYNA.main(DYNA.SPEC, argv) == 0
    saved = from_yaml(DYNA.SPEC.config_cls, run / "config.yaml")
    assert (saved.train.max_steps, saved.train.seed, saved.run_dir) == (2, 1, str(run))
    assert (run / "final.pt").is_file() and not (run / "results.json").exists()  # --no-eval


@pytest.mark.parametrize(
    "argv",
    [
        ["train", "--preset", "smoke", *TINY, "--no-eval"],
        ["train", TINY[0], "--preset", "smoke", TINY[1], "--no-eval"],
        [*TINY, "--no-eval", "--preset", "smoke"],  # no command: train
        ["--no-eval", TINY[0], "--preset=smoke", TINY[1]],
    ],
)
def test_any_order_parses_the_same(argv: list[str]) -> None:
    args = parse_command_line(DYNA.SPEC, argv)
    assert (args.command, args.preset, args.no_eval, args.overrides) == (
        "train",
        "smoke",
        True,
        TINY,
    )


def test_any_order_for_the_checkpoint_commands() -> None:
    args = parse_command_line(DYNA.SPEC, ["evaluate", "eval.max_depth=50", "--checkpoint", "r",
                                          "data.seed=2", "--split", "val"])  # fmt: skip
    assert (args.checkpoint, args.split) == ("r", "val")
    assert args.overrides == ["eval.max_depth=50", "data.seed=2"]
    args = parse_command_line(DYNA.SPEC, ["export", "data.seed=2", "--checkpoint", "r",
                                          "--output", "m.onnx", "--opset", "17"])  # fmt: skip
    assert (args.output, args.opset, args.overrides) == ("m.onnx", 17, ["data.seed=2"])


# ---------------------------------------------------------------- commands
def test_mistyped_command_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert DYNA.main(DYNA.SPEC, ["evalute", "--checkpoint", "x"]) == 2
    assert _error_line(capsys) == (
        "error: unknown command 'evalute' (did you mean evaluate?); "
        "the commands are train, evaluate, predict and export"
    )
    assert DYNA.main(DYNA.SPEC, ["frobnicate"]) == 2
    assert _error_line(capsys) == (
        "error: unknown command 'frobnicate'; the commands are train, evaluate, predict and export"
    )


@pytest.mark.parametrize("argv", [[], ["--preset", "smoke"], ["train.seed=1"], ["train"]])
def test_no_command_is_train(argv: list[str]) -> None:
    args = parse_command_line(DYNA.SPEC, argv)
    assert args.command == "train" and args.preset == (
        "smoke" if argv[:1] == ["--preset"] else DYNA.SPEC.default_preset
    )


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["train", "--bogus"], "error: unrecognized arguments: --bogus (see {prog} train --help)"),
        (["evaluate", "--split", "dev", "--checkpoint", "x"],
         "error: argument --split: invalid choice: 'dev' (choose from 'val', 'test') "
         "(see {prog} evaluate --help)"),
        (["evaluate"], "error: the following arguments are required: --checkpoint "
                       "(see {prog} evaluate --help)"),
        (["predict", "--checkpoint", "x"], "error: the following arguments are required: "
                                           "--input, --output (see {prog} predict --help)"),
        (["export", "--checkpoint", "x"], "error: the following arguments are required: "
                                          "--output (see {prog} export --help)"),
    ],
)  # fmt: skip
def test_refused_arguments_are_one_line(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert DYNA.main(DYNA.SPEC, argv) == 2
    assert _error_line(capsys) == message.format(prog="recipes/dyna_depthformer.py")


# ---------------------------------------------------------------- help
@RECIPES
def test_top_level_help_is_plain_text(mod: ModuleType, capsys: pytest.CaptureFixture[str]) -> None:
    assert mod.main(mod.SPEC, ["--help"]) == 0
    text = capsys.readouterr().out
    assert "``" not in text and "**" not in text and "::" not in text
    assert "with no arguments is the main job: train the default preset" in text
    assert "Usage (<recipe> = dyna_depthformer or monodepth2):" in text
    assert all(f"\n    {name} " in text for name in COMMANDS)


@pytest.mark.parametrize(
    ("command", "shown"),
    [
        ("train", ["(default: cpu_two_view)", "--run-dir RUN_DIR the run folder"]),
        ("evaluate", ["--split {val,test} the split to evaluate on (default: test)"]),
        ("predict", ["(default: 4)", "(default: repeat)", "(default: stop)", "(default: auto)"]),
        ("export", ["(default: 18)", "(default: dynamo)"]),
    ],
)
def test_command_help_shows_defaults(
    command: str, shown: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    assert DYNA.main(DYNA.SPEC, [command, "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps at COLUMNS
    assert all(s in text for s in shown), text
    assert "(default: None)" not in text and "(default: False)" not in text
    assert "key=value" in text and "--print-config" in text


def test_every_argument_has_help() -> None:
    _, commands = _parsers(DYNA.SPEC, "")
    assert sorted(commands) == sorted(COMMANDS)
    for name, parser in commands.items():
        for action in parser._actions:
            assert action.help and action.help != argparse.SUPPRESS, (name, action.dest)


# ---------------------------------------------------------------- --print-config
@RECIPES
def test_print_config_round_trip_for_train(
    mod: ModuleType,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(cli, "Trainer", _no_work)
    monkeypatch.setattr(cli, "build_dataset", _no_work)
    run = tmp_path / "run"
    argv = ["train", "--preset", "smoke", *TINY, "--print-config", "--run-dir", str(run)]
    assert mod.main(mod.SPEC, argv) == 0
    printed = capsys.readouterr().out
    expected = dataclasses.replace(apply_overrides(mod.smoke(), TINY), run_dir=str(run))
    assert printed == dump_yaml(expected) and yaml.safe_load(printed)["train"]["seed"] == 1
    saved = tmp_path / "printed.yaml"
    saved.write_text(printed)
    assert from_yaml(mod.SPEC.config_cls, saved) == expected
    assert mod.main(mod.SPEC, ["train", "--config", str(saved), "--print-config"]) == 0
    assert capsys.readouterr().out == printed
    assert not run.exists()


def test_print_config_refuses_a_bad_config(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["train", "--preset", "smoke", "--print-config", "data.height=70"]
    assert DYNA.main(DYNA.SPEC, argv) == 2
    assert "multiples of 32" in _error_line(capsys)


@pytest.mark.parametrize(
    "argv",
    [
        ["evaluate", "--checkpoint", "{ckpt}", "--split", "val"],
        ["predict", "--checkpoint", "{ckpt}"],  # --input and --output not needed
        ["export", "--checkpoint", "{ckpt}"],  # nor --output, nor onnx
    ],
)
def test_print_config_of_a_checkpoint_is_what_load_task_resolves(
    argv: list[str],
    checkpoint: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    overrides = ["eval.max_depth=50", "model.num_heads=4"]  # a config the weights do not fit
    reference = cli.load_task(DYNA.SPEC, str(checkpoint), overrides[:1])[1]
    monkeypatch.setattr(cli, "load_task", _no_work)
    monkeypatch.setattr(cli, "build_dataset", _no_work)
    monkeypatch.setitem(sys.modules, "onnx", None)
    filled = [a.format(ckpt=checkpoint) for a in argv]
    assert DYNA.main(DYNA.SPEC, [*filled, overrides[0], "--print-config"]) == 0
    assert capsys.readouterr().out == dump_yaml(reference)
    assert reference.train.seed == 3 and reference.eval.max_depth == 50
    assert DYNA.main(DYNA.SPEC, [*filled, *overrides, "--print-config"]) == 0
    assert yaml.safe_load(capsys.readouterr().out)["model"]["num_heads"] == 4
    assert sorted(p.name for p in checkpoint.iterdir()) == ["final.pt"]


def test_print_config_of_a_missing_checkpoint_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["evaluate", "--print-config", "--checkpoint", str(tmp_path / "nope.pt")]
    assert DYNA.main(DYNA.SPEC, argv) == 2
    assert _error_line(capsys) == f"error: checkpoint not found: {tmp_path / 'nope.pt'}"


# ---------------------------------------------------------------- optional dependencies
@pytest.mark.parametrize("module", ["onnx", "onnxruntime"])
def test_export_without_onnx_is_one_line_naming_the_extra(
    module: str,
    checkpoint: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setitem(sys.modules, module, None)  # `import module` raises ImportError
    monkeypatch.setattr(cli, "load_task", _no_work)  # refused before the model loads
    out = tmp_path / "model.onnx"
    argv = ["export", "--checkpoint", str(checkpoint), "--output", str(out)]
    assert DYNA.main(DYNA.SPEC, argv) == 1
    assert _error_line(capsys) == ONNX_LINE.format(module)
    assert list(tmp_path.iterdir()) == []
