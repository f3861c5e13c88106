"""``dyna_geom.engine.loader``: the module that ``cli`` and ``inference`` share, so that neither
imports the other (counting imports inside functions), and the old ``cli`` names still work."""

from __future__ import annotations

import ast
from pathlib import Path

import dyna_geom.engine.cli as cli
import dyna_geom.engine.loader as loader

ENGINE = Path(loader.__file__).resolve().parent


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


def test_cli_and_inference_do_not_import_each_other() -> None:
    cli_imports = _imported_modules(ENGINE / "cli.py")
    inference_imports = _imported_modules(ENGINE / "inference.py")
    loader_imports = _imported_modules(ENGINE / "loader.py")
    assert "dyna_geom.engine.cli" not in inference_imports
    assert "dyna_geom.engine.inference" in cli_imports  # one way only
    assert not {"dyna_geom.engine.cli", "dyna_geom.engine.inference"} & loader_imports


def test_cli_has_no_import_error_guard() -> None:
    tree = ast.parse((ENGINE / "cli.py").read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, ast.ExceptHandler) and node.type is not None:
            names = {n.id for n in ast.walk(node.type) if isinstance(n, ast.Name)}
            assert not names & {"ImportError", "ModuleNotFoundError"}, ast.unparse(node.type)


def test_old_cli_names_are_the_loader_names() -> None:
    assert cli.RecipeSpec is loader.RecipeSpec
    assert cli.load_task is loader.load_task
    assert cli.resolve_model_file is loader.resolve_model_file
