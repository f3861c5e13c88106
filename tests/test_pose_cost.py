"""benchmarks/pose_cost.py: its worker's output only (the timing itself is a benchmark, never
run by the test suite)."""

from __future__ import annotations

import json

from helpers import load_script

PC = load_script("benchmarks/pose_cost.py")


def test_worker_prints_the_cpu_time_per_clip_with_and_without_the_pose(capsys) -> None:
    PC.main(["--worker", "--clips", "1", "--offset", "1"])
    got = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(got) == {"plain", "posed"}
    assert all(isinstance(v, float) and v >= 0 for v in got.values())
    assert PC.PRESET_CLIPS == 1000 + 16 + 200
