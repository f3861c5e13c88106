"""``dyna_geom.selfsup.loader``: what the command line, ``predict`` and ``export`` need of a recipe,
in a module that imports none of them (counting imports inside functions); the ``cli`` names of
the loader still work. The whole package's import graph is checked in ``tests/test_structure.py``."""

from __future__ import annotations

import ast
from pathlib import Path

import dyna_geom.selfsup.cli as cli
import dyna_geom.selfsup.loader as loader

SELFSUP = Path(loader.__file__).resolve().parent


def _imported_modules(path: Path) -> set[str]:
    """Every ``dyna_geom`` module ``path`` imports, at any depth (functions included)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return {m for m in out if m.startswith("dyna_geom")}


def test_cli_predict_and_export_point_one_way() -> None:
    cli_imports = _imported_modules(SELFSUP / "cli.py")
    uses = {"dyna_geom.selfsup.predict", "dyna_geom.selfsup.export"}
    assert uses <= cli_imports  # the command line uses them ...
    for name in ("predict.py", "export.py", "loader.py"):  # ... and none of them the command line
        assert "dyna_geom.selfsup.cli" not in _imported_modules(SELFSUP / name), name
    assert not uses & _imported_modules(SELFSUP / "loader.py")


def test_cli_has_no_import_error_guard() -> None:
    tree = ast.parse((SELFSUP / "cli.py").read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, ast.ExceptHandler) and node.type is not None:
            names = {n.id for n in ast.walk(node.type) if isinstance(n, ast.Name)}
            assert not names & {"ImportError", "ModuleNotFoundError"}, ast.unparse(node.type)


def test_old_cli_names_are_the_loader_names() -> None:
    assert cli.RecipeSpec is loader.RecipeSpec
    assert cli.load_task is loader.load_task
    assert cli.resolve_model_file is loader.resolve_model_file


def test_an_override_that_changes_the_network_is_one_line(tmp_path, capsys) -> None:
    """``evaluate --checkpoint RUN model.num_heads=4`` on a 2-head run: one ``error:`` line
    naming the override, a mismatched weight and both shapes (not load_state_dict's traceback)."""
    import pytest
    import torch
    from helpers import load_recipe

    from dyna_geom.engine.checkpoint import save_checkpoint
    from dyna_geom.engine.config import apply_overrides, to_dict

    dyna = load_recipe("dyna_depthformer")
    cfg = apply_overrides(dyna.smoke(), [f"run_dir={tmp_path}"])
    task = dyna.build_task(cfg)
    save_checkpoint(tmp_path / "final.pt", {"model": task.state_dict(), "config": to_dict(cfg)})
    argv = ["evaluate", "--checkpoint", str(tmp_path), "data.seed=1", "model.num_heads=4"]
    assert dyna.main(dyna.SPEC, argv) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert "the override model.num_heads=4 changes the network's shape" in lines[0]
    assert "data.seed" not in lines[0] and "in the checkpoint" in lines[0]
    key = lines[0].split("(", 1)[1].split(" is ", 1)[0]
    shape = list(task.state_dict()[key].shape)
    assert f"{key} is {shape} in the checkpoint" in lines[0]

    weights = dict(task.state_dict())
    weights[key] = torch.zeros(1)
    state = {"model": weights, "step": 0}
    with pytest.raises(ValueError, match=rf"of its config: {key} is \[1\] in the checkpoint"):
        loader.load_weights(task, state, "x.pt", "dyna_depthformer")
