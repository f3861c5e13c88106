"""The prepared GPU check (``benchmarks/device_check.py``) runs its whole code path on the CPU.

``--device cpu --quick``: the parity sections compare float32 on the CPU with the float64 CPU
reference at tiny sizes, and the step timing runs the shrunk smoke preset; CI has no GPU, so
this is the test that the script a GPU session runs once does not fail on a path untested here.
"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PARITY = ["warp", "photometric_error", "temporal_cross_attention", "deformable_self_attention",
          "align_pose"]  # fmt: skip


def _device_check():  # noqa: ANN202
    path = ROOT / "benchmarks" / "device_check.py"
    spec = importlib.util.spec_from_file_location("_device_check", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["_device_check"] = module
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
@pytest.mark.timeout(240)  # ~20 s of CPU time; the margin is for a busy machine
def test_quick_cpu_run_passes_every_section(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "device_check.json"
    rc = _device_check().main(["--device", "cpu", "--quick", "--out", str(out)])
    printed = capsys.readouterr().out
    assert rc == 0, printed
    report = json.loads(out.read_text())
    sections = report["sections"]
    assert set(sections) == {*PARITY, "step_time"}, printed
    for name in PARITY:
        sec = sections[name]
        assert sec["status"] == "PASS", (name, sec)
        assert sec["items"] and all(
            r["pass"] and r["max_abs_err"] <= r["tol"] for r in sec["items"]
        )
    assert sections["warp"]["cotangent_zeroed_fraction"]["out"] < 0.05
    steps = sections["step_time"]
    assert steps["status"] == "OK", steps
    got = {(r["model"], r["precision"]) for r in steps["rows"]}
    assert got == {(m, p) for m in ("Monodepth2 baseline", "Dyna-DepthFormer full")
                   for p in ("32", "bf16")}  # fmt: skip
    for r in steps["rows"]:
        assert r["step_ms"] > 0 and r["peak_mem_MB"] >= r["resident_MB"] > 0, r
    assert set(steps["ratios"]) == {"32", "bf16"}
    assert "TF32 off" in printed and "PASS" in printed


def test_cuda_request_without_cuda_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    torch = pytest.importorskip("torch")
    if torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    out = tmp_path / "device_check.json"
    assert _device_check().main(["--device", "cuda", "--out", str(out)]) == 2
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1 and "CUDA is not available" in lines[0]
    assert json.loads(out.read_text())["cuda_available"] is False
