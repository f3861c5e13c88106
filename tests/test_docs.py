"""The documentation is tested like code.

- Every ```` ```python ```` block of ``docs/*.md`` runs, each on its own in a fresh namespace
  (every example is self-contained, so a reader can copy any one of them). A block that imports a
  ``dyna_geom`` name that does not exist yet is marked ``xfail(strict=False)`` with the missing
  names as the reason (it still runs, so it turns into XPASS when the module lands).
- ``mkdocs build --strict`` succeeds (skipped, with the reason, when MkDocs is not installed).
- ``benchmarks/run_all.py`` renders rows with extra keys, records a failing benchmark in the
  page instead of crashing, and names every slower-than-reference row.
"""

from __future__ import annotations

import ast
import importlib
import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
_FENCE = re.compile(r"^```python[^\n]*\n(.*?)^```[ \t]*$", re.MULTILINE | re.DOTALL)


def _blocks() -> list[tuple[str, int, int, str]]:
    """``(page, index, line, code)`` of every python block in docs/*.md."""
    out = []
    for page in sorted(DOCS.glob("*.md")):
        text = page.read_text(encoding="utf-8")
        for i, m in enumerate(_FENCE.finditer(text)):
            line = text.count("\n", 0, m.start()) + 2
            out.append((page.name, i, line, m.group(1)))
    return out


BLOCKS = _blocks()


def _missing_names(code: str) -> list[str]:
    """``dyna_geom`` modules or names imported by ``code`` that cannot be imported now."""
    missing = []
    for node in ast.walk(ast.parse(code)):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("dyna_geom"):
            try:
                mod = importlib.import_module(node.module)
            except ImportError:
                missing.append(node.module)
                continue
            missing += [f"{node.module}.{a.name}" for a in node.names if not hasattr(mod, a.name)]
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("dyna_geom") and importlib.util.find_spec(a.name) is None:
                    missing.append(a.name)
    return missing


def test_missing_names_detects_unlanded_modules() -> None:
    code = (
        "import torch\nfrom dyna_geom.geometry import project, not_a_name\n"
        "from dyna_geom.not_a_module import x\nimport dyna_geom.warping\n"
    )
    assert _missing_names(code) == ["dyna_geom.geometry.not_a_name", "dyna_geom.not_a_module"]


def test_docs_have_examples() -> None:
    pages = {b[0] for b in BLOCKS}
    assert {"conventions.md", "single-layers.md"} <= pages, pages


@pytest.mark.parametrize("page,index,line,code", BLOCKS, ids=[f"{b[0]}:{b[2]}" for b in BLOCKS])
def test_docs_python_block_runs(
    page: str, index: int, line: int, code: str, request: pytest.FixtureRequest
) -> None:
    missing = _missing_names(code)
    if missing:
        request.node.add_marker(
            pytest.mark.xfail(reason=f"not landed yet: {', '.join(missing)}", strict=False)
        )
    import torch

    torch.manual_seed(0)
    namespace: dict[str, object] = {"__name__": f"docs_{page}_{index}"}
    exec(compile(code, f"docs/{page}:{line}", "exec"), namespace)  # noqa: S102


# ---------------------------------------------------------------- the strict build
def _mkdocs_missing() -> str | None:
    for mod in ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python"):
        if importlib.util.find_spec(mod.split(".")[0]) is None:
            return f"{mod} is not installed (pip install -e '.[docs]')"
    return None


@pytest.mark.slow
@pytest.mark.skipif(_mkdocs_missing() is not None, reason=str(_mkdocs_missing()))
def test_mkdocs_build_strict(tmp_path: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "NO_MKDOCS_2_WARNING": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-4000:]
    assert "WARNING" not in log, log[-4000:]
    assert (tmp_path / "site" / "api" / "index.html").exists()
    assert (tmp_path / "site" / "figures" / "dataflow.svg").exists()


# ---------------------------------------------------------------- the benchmark runner
def _run_all():  # noqa: ANN202
    spec = importlib.util.spec_from_file_location("_run_all", ROOT / "benchmarks" / "run_all.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["_run_all"] = module
    spec.loader.exec_module(module)
    return module


def test_run_all_renders_rows_errors_and_slow_rows(tmp_path: Path) -> None:
    ra = _run_all()
    (tmp_path / "bench_good.py").write_text(
        '"""A fake benchmark."""\n'
        "SLOW_EXPLANATIONS = {'explained': 'because of X.'}\n"
        "def run(quick=False):\n"
        "    return [\n"
        "        {'name': 'fast', 'reference': 'ref', 'ours_ms': 1.0, 'ours_spread_ms': 0.1,\n"
        "         'ref_ms': 2.0, 'ref_spread_ms': 0.2, 'speedup': 2.0, 'peak_mb': 12.5},\n"
        "        {'name': 'explained case', 'reference': 'ref', 'ours_ms': 2.0, 'ref_ms': 1.0,\n"
        "         'ratio': 0.5},\n"
        "        {'name': 'bare', 'reference': 'ref', 'ours_ms': 4.0, 'ref_ms': 3.0,\n"
        "         'speedup': 0.75},\n"
        "        {'name': 'render', 'fps': 150.0},\n"
        "    ]\n"
    )
    (tmp_path / "bench_broken.py").write_text(
        "def run(quick=False):\n    raise RuntimeError('boom')\n"
    )
    found = ra.discover(tmp_path)
    assert set(found) == {"good", "broken"}
    results = [ra.run_one(k, p, quick=True) for k, p in found.items()]
    results.append(ra.run_one("absent", None, quick=True))
    good = next(r for r in results if r.key == "good")
    assert good.error is None and len(good.rows) == 4
    broken = next(r for r in results if r.key == "broken")
    assert broken.error is not None and "boom" in broken.error
    absent = next(r for r in results if r.key == "absent")
    assert absent.error is not None and "does not exist" in absent.error

    page = ra.render_page(results, [], "no CUDA device.", {"threads": "1"}, True, "cmd", [])
    assert "peak_mb" in page and "12.50" in page and "fps" in page  # extra keys as columns
    assert "1.00 ± 0.10" in page and "2.00x" in page and "0.50x" in page  # ratio == speedup
    assert "RuntimeError: boom" in page and "does not exist" in page  # errors recorded
    assert "## CUDA" in page and "Skipped: no CUDA device." in page
    slow = page.split("## Slower than the reference", 1)[1]
    assert "`explained case`" in slow and "because of X." in slow
    bare = [line for line in slow.splitlines() if "`bare`" in line]
    assert len(bare) == 1 and ra.TODO_MARK in bare[0]
    assert "`fast`" not in slow


def test_run_all_main_writes_page(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    ra = _run_all()
    bench_dir = tmp_path / "benchmarks"
    bench_dir.mkdir()
    (bench_dir / "bench_tiny.py").write_text(
        "def run(quick=False):\n"
        "    return [{'name': 'x', 'reference': 'y', 'ours_ms': 1.0, 'ref_ms': 1.5,"
        " 'speedup': 1.5, 'quick': quick}]\n"
    )
    monkeypatch.setattr(ra, "HERE", bench_dir)
    monkeypatch.setattr(
        ra,
        "discover",
        lambda bench_dir=bench_dir: {
            "tiny": bench_dir / "bench_tiny.py",
            "gone": bench_dir / "bench_gone.py",
        },
    )
    out = tmp_path / "benchmarks.md"
    assert (
        ra.main(["--quick", "--no-cuda", "--output", str(out), "--json", str(tmp_path / "r.json")])
        == 0
    )
    page = out.read_text()
    assert page.startswith("# Benchmarks") and "quick mode" in page
    assert "| x | y |" in page and "1.50x" in page
    assert "bench_gone.py does not exist" in page
    assert "No row of this run is slower" in page
    assert (tmp_path / "r.json").exists()


def test_run_all_cuda_section(tmp_path: Path) -> None:
    """Where a GPU exists: benches whose run() takes ``device`` run again on it; others are
    named as having no CUDA path (faked here, so the test needs no GPU)."""
    ra = _run_all()
    (tmp_path / "bench_dev.py").write_text(
        "def run(quick=False, device='cpu'):\n"
        "    return [{'name': f'on {device}', 'reference': 'r', 'ours_ms': 1.0, 'ref_ms': 0.5,"
        " 'speedup': 0.5}]\n"
    )
    (tmp_path / "bench_cpuonly.py").write_text("def run(quick=False):\n    return []\n")
    found = ra.discover(tmp_path)
    cuda = [ra.run_one(k, p, quick=True, device="cuda") for k, p in found.items()]
    dev = next(r for r in cuda if r.key == "dev")
    cpuonly = next(r for r in cuda if r.key == "cpuonly")
    assert dev.rows[0]["name"] == "on cuda" and dev.skipped is None
    assert cpuonly.skipped is not None and cpuonly.error is None and not cpuonly.rows
    page = ra.render_page([], cuda, None, {}, False, "cmd", [])
    cuda_part = page.split("## CUDA", 1)[1].split("## Slower", 1)[0]
    assert "Skipped" not in cuda_part and "### dev (cuda)" in cuda_part and "on cuda" in cuda_part
    assert "No CUDA path" in cuda_part and "`bench_cpuonly.py`" in cuda_part
    slow = page.split("## Slower than the reference", 1)[1]
    assert "`on cuda` vs r (cuda): 0.50x" in slow and ra.TODO_MARK in slow


# ---------------------------------------------------------------- one source for each fact
#: the one page that gives the main job's time (its table "How long the main job takes")
TIME_PAGE = DOCS / "training.md"
_MINUTES = re.compile(r"\d+(?:\.\d+)?(?:\s*[-–]\s*\d+(?:\.\d+)?)?\s*(?:min\b|minutes?\b)")
_MAIN_JOB = re.compile(r"main[ -]job", re.IGNORECASE)
_SENTENCE_END = re.compile(r"(?<=[.!?])\s+(?=[A-Z*\[`(\"])")


def _chunks(text: str) -> list[str]:
    """The sentences of a markdown page, code blocks left out: each table row, heading and
    list item on its own, wrapped lines joined, paragraphs cut at sentence ends."""
    text = re.sub(r"^```.*?^```[ \t]*$", "", text, flags=re.MULTILINE | re.DOTALL)
    blocks: list[str] = []
    current: list[str] = []
    for line in text.splitlines():
        stripped = line.strip()
        starts = stripped.startswith(("|", "#", "- ", "* ", "!!!")) or bool(
            re.match(r"\d+\. ", stripped)
        )
        if not stripped or starts:
            if current:
                blocks.append(" ".join(current))
            current = [stripped] if stripped else []
            continue
        current.append(stripped)
    if current:
        blocks.append(" ".join(current))
    return [s for block in blocks for s in _SENTENCE_END.split(block)]


def main_job_times(text: str) -> list[str]:
    """The sentences of ``text`` that name the main job and give a time in minutes."""
    return [s for s in _chunks(text) if _MAIN_JOB.search(s) and _MINUTES.search(s)]


def test_main_job_times_detects_a_time() -> None:
    text = (
        "The main job took 18.5 minutes\non one thread. It learns 1500 steps.\n\n"
        "| the main job | 0.319 | 8.5-12.0 min |\n\n"
        "The main job's budget is 1500 steps. A study run took 13.1 min.\n\n"
        "```bash\npython recipes/dyna_depthformer.py  # the main job, 20 minutes\n```\n"
    )
    found = main_job_times(text)
    assert found == [
        "The main job took 18.5 minutes on one thread.",
        "| the main job | 0.319 | 8.5-12.0 min |",
    ]


def _pages_other_than_the_time_page() -> list[Path]:
    pages = [p for p in sorted(DOCS.rglob("*.md")) if p != TIME_PAGE]
    return [*pages, ROOT / "README.md"]


@pytest.mark.parametrize(
    "page", _pages_other_than_the_time_page(), ids=lambda p: str(p.relative_to(ROOT))
)
def test_only_training_md_gives_the_main_jobs_time(page: Path) -> None:
    """The main job's time per CPU kind is one table in docs/training.md ("How long the main
    job takes"); every other page links to it. The rule: no sentence, table row, heading or
    list item outside training.md names the main job and gives minutes. The study pages give
    the minutes of their own runs, in rows and sentences that name the run, not the main job."""
    found = main_job_times(page.read_text(encoding="utf-8"))
    assert not found, f"{page.name} gives a main-job time; link to training.md instead: {found}"


def test_training_md_has_the_main_jobs_time_table() -> None:
    text = TIME_PAGE.read_text(encoding="utf-8")
    section = text.split("## How long the main job takes", 1)[1].split("\n## ", 1)[0]
    header = next(line for line in section.splitlines() if line.startswith("| preset"))
    assert "float32" in header and "bf16" in header
    assert "`cpu_two_view` (the main job)" in section


_RESULTS_PAGES = [DOCS / "results.md", *sorted((DOCS / "studies").glob("*.md"))]
_HASH = re.compile(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b")
_NOT_ON_RESULTS = re.compile(r"\bissues?\b|\bbars?\b|\bsessions?\b|\bby hand\b", re.IGNORECASE)


def test_results_page_is_short() -> None:
    assert len((DOCS / "results.md").read_text(encoding="utf-8").splitlines()) <= 150


@pytest.mark.parametrize("page", _RESULTS_PAGES, ids=lambda p: p.name)
def test_results_pages_speak_of_results(page: Path) -> None:
    """The results and study pages report what was measured: no talk of issues, bars or who
    ran what, and a commit hash only in the page's "Measured on" paragraph."""
    paragraphs = re.split(r"\n\s*\n", page.read_text(encoding="utf-8"))
    words = [w for p in paragraphs for w in _NOT_ON_RESULTS.findall(p)]
    assert not words, f"{page.name}: {words}"
    hashes = [h for p in paragraphs if not p.startswith("Measured on") for h in _HASH.findall(p)]
    assert not hashes, f"{page.name}: commit hashes outside 'Measured on': {hashes}"
