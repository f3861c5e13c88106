"""The package's layout, read from its source with ``ast`` (nothing is imported or run).

- no import cycle among ``dyna_geom`` modules, counting imports inside functions and under
  ``TYPE_CHECKING``;
- ``dyna_geom/engine/`` (the generic loop) imports no domain module;
- no ``except ImportError`` guard around the package's own modules (one broken import must fail
  loudly, not silently remove a feature);
- every function of the library is under :data:`MAX_FUNCTION_LINES` lines of code (its
  docstring not counted).

An import ``from dyna_geom.a import b`` counts as an edge to ``dyna_geom.a.b`` where that is a
module, else to ``dyna_geom.a``; ``from . import x`` is resolved against the importing module.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "dyna_geom"
DOMAIN = (
    "nn",
    "models",
    "objective",
    "losses",
    "metrics",
    "data",
    "warping",
    "geometry",
    "alignment",
    "selfsup",
)
MAX_FUNCTION_LINES = 80


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


MODULES = _modules()


def _is_package(name: str) -> bool:
    return MODULES[name].name == "__init__.py"


def _resolve(name: str, node: ast.ImportFrom) -> str:
    """The absolute module a ``from ... import`` names (relative imports resolved)."""
    if not node.level:
        return node.module or ""
    base = name.split(".") if _is_package(name) else name.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imports_of(name: str) -> set[str]:
    """The ``dyna_geom`` modules that module ``name`` imports, anywhere in its source."""
    tree = ast.parse(MODULES[name].read_text(encoding="utf-8"))
    targets: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            module = _resolve(name, node)
            for alias in node.names:
                sub = f"{module}.{alias.name}"
                targets.add(sub if sub in MODULES else module)
    found = set()
    for target in targets:
        while target and target not in MODULES:  # `import dyna_geom.x.y` of a non-module name
            target = target.rpartition(".")[0]
        if target.startswith("dyna_geom") and target != name:
            found.add(target)
    return found


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` (a list of modules, first == last), or ``None``."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return path[path.index(nxt) :] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state and (found := visit(start)):
            return found
    return None


def _graph() -> dict[str, set[str]]:
    """Module -> imported modules, without the edge from a package to its own submodules
    (its ``__init__`` re-exporting them is not a cycle with their ``from package.sub`` imports)."""
    graph = {}
    for name in MODULES:
        deps = imports_of(name)
        if _is_package(name):
            deps = {d for d in deps if not d.startswith(name + ".")}
        graph[name] = deps
    return graph


def test_the_reader_sees_imports_inside_functions_and_relative_ones() -> None:
    assert "dyna_geom.engine.checkpoint" in imports_of("dyna_geom.engine.trainer")  # relative
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycle() -> None:
    cycle = _cycle(_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def _reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        for nxt in graph[todo.pop()] - seen:
            seen.add(nxt)
            todo.append(nxt)
    return seen


def test_engine_imports_no_domain_module() -> None:
    """Directly or through another module (e.g. ``dyna_geom/__init__.py``)."""
    forbidden = tuple(f"dyna_geom.{d}" for d in DOMAIN)
    graph = _graph()
    engine = [m for m in MODULES if m == "dyna_geom.engine" or m.startswith("dyna_geom.engine.")]
    assert len(engine) > 5
    bad = {}
    for m in engine:
        direct = sorted(d for d in imports_of(m) if d.startswith(forbidden))
        through = sorted(d for d in _reachable(graph, m) if d.startswith(forbidden))
        if direct or through:
            bad[m] = {"imports": direct, "reaches": through}
    assert not bad, f"the engine imports the domain: {bad}"


def _guards_own_import(handler: ast.ExceptHandler, body: list[ast.stmt]) -> bool:
    if handler.type is None:
        caught: set[str] = set()
    else:
        caught = {n.id for n in ast.walk(handler.type) if isinstance(n, ast.Name)}
    if handler.type is not None and not caught & {"ImportError", "ModuleNotFoundError"}:
        return False
    for stmt in body:
        for node in ast.walk(stmt):
            if isinstance(node, ast.ImportFrom) and (
                node.level or "dyna_geom" in (node.module or "")
            ):
                return True
            if isinstance(node, ast.Import) and any(
                a.name.startswith("dyna_geom") for a in node.names
            ):
                return True
    return False


@pytest.mark.parametrize("name", sorted(MODULES))
def test_no_import_error_guard_around_own_modules(name: str) -> None:
    tree = ast.parse(MODULES[name].read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, ast.Try):
            for handler in node.handlers:
                assert not _guards_own_import(handler, node.body), (
                    f"{name}:{handler.lineno}: an ImportError guard around a dyna_geom import"
                )


def _code_lines(node: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    """The lines of a function without its docstring (signature and body)."""
    lines = (node.end_lineno or node.lineno) - node.lineno + 1
    first = node.body[0]
    if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
        if isinstance(first.value.value, str):
            lines -= (first.end_lineno or first.lineno) - first.lineno + 1
    return lines


def test_function_sizes() -> None:
    long = []
    for name, path in MODULES.items():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                if (lines := _code_lines(node)) > MAX_FUNCTION_LINES:
                    long.append(f"{name}.{node.name} ({lines} lines)")
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines of code: {long}"
