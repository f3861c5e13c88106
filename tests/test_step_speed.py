"""benchmarks/step_speed.py: its command line and its table only (the timing itself is a
benchmark, never run by the test suite)."""

from __future__ import annotations

import pytest
from helpers import load_script

SS = load_script("benchmarks/step_speed.py")


def test_defaults_and_settings() -> None:
    args = SS.parse_args([])
    assert args.settings.split(",") == ["old fp32", "fp32", "bf16+channels_last"]
    assert (args.repeats, args.warmup, args.threads, args.step) == (10, 2, 1, None)
    args = SS.parse_args(["--old", "5ca5a95", "--settings", "fp32,fp32 motion off"])
    assert args.old == "5ca5a95" and args.old_tree is None


@pytest.mark.parametrize(
    "argv",
    [
        ["--settings", "fp32,fp64"],
        ["--repeats", "0"],
        ["--old", "a", "--old-tree", "b"],
    ],
)
def test_bad_arguments_exit(argv) -> None:
    with pytest.raises(SystemExit):
        SS.parse_args(argv)


def test_table_ratios() -> None:
    out = SS.table({"old": [200.0, 220.0], "new": [100.0, 100.0]}, {"old": 0.5, "new": 0.5})
    row = out.splitlines()[-1].split("|")
    assert row[1].strip() == "new" and row[5].strip() == "2.10x" and row[6].strip() == "2.10x"


def test_flat_task_keys_follow_the_trees_moved_keys() -> None:
    moved = {"motion_start_step": "schedule.motion_start_step", "pose_alignment": "alignment.train"}
    assert SS._moved("task.motion_start_step=0", moved) == "task.schedule.motion_start_step=0"
    assert SS._moved("task.pose_alignment=false", moved) == "task.alignment.train=false"
    assert SS._moved("task.motion_start_step=0", {}) == "task.motion_start_step=0"
    assert SS._moved("data.train_length=4", moved) == "data.train_length=4"
