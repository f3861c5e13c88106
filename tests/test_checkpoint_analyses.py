"""The two checkpoint analyses of the benchmarks: ``benchmarks/what_counts.py`` (which pixels
the auto-mask drops and what they would teach) and ``benchmarks/gate_quality.py`` (each depth
gate against the true moving mask), on a smoke run of the baseline trained with the true poses.

Checked: the classes partition the pixels, the auto-mask's own rule holds in its figures
(counted pixels warp better than they stay, dropped ones do not), the counted share is the
objective's ``counted``, the true depth at the true poses warps better than an untrained depth,
and the gate figures are shares consistent with each other.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from helpers import load_recipe, load_script

WHAT = load_script("benchmarks/what_counts.py")
GATES = load_script("benchmarks/gate_quality.py")
MONO = load_recipe("monodepth2")


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 3-step smoke run of the baseline at the true poses, started at 8 m."""
    run = tmp_path_factory.mktemp("analyses") / "mono"
    argv = ["train", "--preset", "smoke", "--run-dir", str(run), "--no-eval"]
    argv += ["task.pose_source=ground_truth", "model.init_depth=8"]
    assert MONO.main(MONO.SPEC, argv) == 0
    return run


@pytest.mark.timeout(180)
def test_what_counts_partitions_the_pixels_by_the_auto_masks_rule(run: Path) -> None:
    out = WHAT.what_counts("monodepth2", str(run), items=2, flat=0.02)
    rows = out["rows"]
    assert out["step"] == 3
    assert sum(r["share"] for r in rows.values()) == pytest.approx(1.0)
    for tex in ("flat", "textured"):
        counted, dropped = rows[f"counted, {tex}"], rows[f"dropped by the auto-mask, {tex}"]
        if counted["share"] > 0:  # the auto-mask keeps a pixel whose warp beats staying put
            assert counted["model"] <= counted["identity"]
        if dropped["share"] > 0:
            assert dropped["model"] >= dropped["identity"]
        for r in (counted, dropped):
            assert 0.0 <= r["moving"] <= 1.0
            assert all(r[k] >= 0 for k in ("identity", "model", "true depth"))


@pytest.mark.timeout(180)
def test_what_counts_agrees_with_the_objective_and_the_truth(run: Path) -> None:
    task, cfg = WHAT.load_task(MONO.SPEC, str(run))
    task.eval()
    batch = GATES.validation_batches(cfg, 2)[0]
    with torch.no_grad():
        e = WHAT._errors(task, batch)
        out, _ = task.compute(batch)
    assert e["counted"].float().mean() == pytest.approx(float(out.terms["counted"]), abs=1e-6)
    static = e["valid"] & ~e["moving"] & (batch["depth"] > 0)
    # at the true poses, the true depth explains the static scene better than a 3-step depth
    assert e["true depth"][static].mean() < e["model"][static].mean()


@pytest.mark.timeout(180)
def test_gate_quality_gives_consistent_shares(run: Path) -> None:
    rows = GATES.gate_quality("monodepth2", str(run), ["ground", "oracle"], items=2)
    for r in rows.values():
        for key in ("gated", "moving", "recall", "precision", "hole_recall"):
            assert 0.0 <= r[key] <= 1.0, key
    oracle = rows["oracle"]  # the true mask gates exactly the moving pixels
    assert oracle["gated"] == pytest.approx(oracle["moving"])
    if oracle["moving"] > 0:
        assert oracle["recall"] == pytest.approx(1.0) and oracle["precision"] == pytest.approx(1.0)


@pytest.mark.timeout(180)
def test_the_holes_by_rows_count_every_hole_once(run: Path) -> None:
    """The bands of ``--hole-rows`` partition the holes ``gate_quality`` counts."""
    bands = GATES.holes_against_the_ground("monodepth2", str(run), items=2)
    assert [b["rows"] for b in bands] == list(GATES.BANDS)
    mode = GATES.holes_against_the_ground("monodepth2", str(run), items=2, height="mode")
    assert [b["holes"] for b in mode] == [b["holes"] for b in bands]  # the same holes
    row = GATES.gate_quality("monodepth2", str(run), ["ground"], items=2)["ground"]
    pixels = 2 * 64 * 96  # the smoke preset's 2 validation clips at 64x96
    total = sum(b["holes"] for b in bands)
    assert total == round(row["hole_share_of_moving"] * row["moving"] * pixels)
    for b in bands:
        q = b["quartiles"]
        assert (q == []) == (b["holes"] == 0) and q == sorted(q)


@pytest.mark.timeout(180)
def test_more_clips_than_the_validation_split_holds_is_an_error(run: Path) -> None:
    with pytest.raises(
        ValueError, match=r"--items must be in 1..2 \(the validation clips\), got 3"
    ):
        GATES.gate_quality("monodepth2", str(run), ["ground"], items=3)
    rows = GATES.gate_quality(
        "monodepth2", str(run), ["ground"], items=2, overrides=["task.gate.ground_margin=0.0"]
    )
    loose = GATES.gate_quality("monodepth2", str(run), ["ground"], items=2)
    assert rows["ground"]["gated"] >= loose["ground"]["gated"]  # a tighter bound gates more


@pytest.mark.timeout(180)
def test_the_holes_by_kind_partition_the_moving_pixels(run: Path) -> None:
    """Every moving pixel belongs to one kind of moving object, and the kinds' holes add up to
    the holes ``gate_quality`` counts."""
    kinds = GATES.holes_by_kind("monodepth2", str(run), items=2)
    row = GATES.gate_quality("monodepth2", str(run), ["ground"], items=2)["ground"]
    pixels = 2 * 64 * 96
    assert kinds and set(kinds) <= {"oncoming", "crossing", "comoving"}
    assert sum(k["pixels"] for k in kinds.values()) == round(row["moving"] * pixels)
    holes = sum(k["hole_share"] * k["pixels"] for k in kinds.values())
    assert holes == pytest.approx(row["hole_share_of_moving"] * row["moving"] * pixels, abs=1e-6)
