"""Multi-process training with torchrun (Gloo, 2 CPU processes) on the toy task."""

from __future__ import annotations

import hashlib
import os
import pathlib
import subprocess
import sys

import pytest
import torch

from dyna_geom.engine import Trainer, load_checkpoint

from .engine_toy import build, parser

TOY = pathlib.Path(__file__).with_name("engine_toy.py")
# 40 items, global batch 8 -> 4 per rank, 5 steps per epoch, 2 epochs = 10 steps; the first conv
# layer is frozen from epoch 1 (exercises the DDP re-wrap); checkpoints every 3 steps. No input
# noise: per-rank RNG streams differ by design, the comparison with one process needs a
# deterministic step.
ARGS = [
    "--epochs", "2", "--batch-size", "8", "--n-items", "40", "--noise", "0", "--log-every", "1",
    "--ckpt-every", "3", "--freeze-epoch", "1",
]  # fmt: skip


def _torchrun(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--standalone"]
    return subprocess.run(
        [*cmd, str(TOY), *args], env=env, capture_output=True, text=True, timeout=timeout
    )


def _hash(state: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for name, t in state.items():
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def two_process_run(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    """One uninterrupted 2-process run (each rank given its own run folder, to see who writes)."""
    base = tmp_path_factory.mktemp("torchrun")
    run, dump = base / "run", base / "dump"
    proc = _torchrun("--run-dir", str(run), "--per-rank-run-dir", "--dump-dir", str(dump), *ARGS)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return base


@pytest.mark.slow
def test_two_process_run_matches_one_process(
    two_process_run: pathlib.Path, tmp_path: pathlib.Path
) -> None:
    run, dump = two_process_run / "run", two_process_run / "dump"
    rank0 = torch.load(dump / "rank0.pt", weights_only=True)
    rank1 = torch.load(dump / "rank1.pt", weights_only=True)
    assert rank0["step"] == rank1["step"] == 10

    # identical parameters on both ranks (DDP synchronised every step)
    assert _hash(rank0["params"]) == _hash(rank1["params"])

    # each rank saw a different shard: disjoint batches, every step, 4 items per rank
    assert len(rank0["seen"]) == len(rank1["seen"]) == 10
    for a, b in zip(rank0["seen"], rank1["seen"]):
        assert len(a) == len(b) == 4 and not set(a) & set(b)
    for epoch in range(2):
        part = slice(5 * epoch, 5 * (epoch + 1))
        seen0 = {i for batch in rank0["seen"][part] for i in batch}
        seen1 = {i for batch in rank1["seen"][part] for i in batch}
        assert not seen0 & seen1 and len(seen0 | seen1) == 40  # together: the whole epoch once

    # only rank 0 wrote files (each rank was given its own run folder)
    assert not (run / "rank1").exists()
    files = {
        p.relative_to(run / "rank0").as_posix() for p in (run / "rank0").rglob("*") if p.is_file()
    }
    assert {"config.yaml", "train.csv", "val.csv", "final.pt", "checkpoints/latest.pt"} <= files
    assert any(f.startswith("pictures/") and f.endswith(".png") for f in files)

    # a single process with the same global batch takes the same steps
    torch.set_num_threads(1)
    task, train_set, val_set, cfg = build(parser().parse_args(["--run-dir", "x", *ARGS]))
    Trainer(
        task, train_set, val_set, cfg.train, tmp_path / "single", config=cfg, preset="toy"
    ).fit()
    for step, batch in enumerate(task.seen):
        assert sorted(batch) == sorted(rank0["seen"][step] + rank1["seen"][step])
    for name, p in task.state_dict().items():
        # float32; DDP averages gradients in a different order than one big batch: tolerance 1e-5
        torch.testing.assert_close(rank0["params"][name], p, rtol=1e-5, atol=1e-5)
    # the layer frozen from epoch 1 did not move after the re-wrap (step-9 checkpoint vs final)
    previous = load_checkpoint(run / "rank0" / "checkpoints" / "previous.pt")
    assert previous["step"] == 9
    assert torch.equal(previous["model"]["net.0.weight"], rank0["params"]["net.0.weight"])
    assert not torch.equal(previous["model"]["net.2.weight"], rank0["params"]["net.2.weight"])
    # ...and it is not trivially equal because nothing moved
    untrained, *_ = build(parser().parse_args(["--run-dir", "x", *ARGS]))
    assert any(
        (a - b).abs().max() > 1e-3
        for a, b in zip(untrained.state_dict().values(), task.state_dict().values())
    )


@pytest.mark.slow
def test_two_process_run_dies_and_resumes_exactly(
    two_process_run: pathlib.Path, tmp_path: pathlib.Path
) -> None:
    """Both ranks die at step 8 (checkpoint at step 6, mid-epoch 1); torchrun --resume latest."""
    run, dump = tmp_path / "run", tmp_path / "dump"
    died = _torchrun("--run-dir", str(run), *ARGS, "--die-at", "8")
    assert died.returncode != 0 and "toy run dies at step 8" in died.stderr
    ckpt = load_checkpoint(run / "checkpoints" / "latest.pt", expected={"preset": "toy"})
    assert (ckpt["epoch"], ckpt["step"], ckpt["batch_in_epoch"]) == (1, 6, 1)
    assert len(ckpt["rank_states"]) == 2 and ckpt["meta"]["world_size"] == 2
    resumed = _torchrun("--run-dir", str(run), "--dump-dir", str(dump), "--resume", "latest", *ARGS)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    for rank in (0, 1):
        ref = torch.load(two_process_run / "dump" / f"rank{rank}.pt", weights_only=True)
        got = torch.load(dump / f"rank{rank}.pt", weights_only=True)
        assert got["step"] == 10 and got["seen"] == ref["seen"][6:]
        for name, p in ref["params"].items():
            assert torch.equal(got["params"][name], p), name
    with open(run / "train.csv") as fh:
        assert [int(line.split(",")[0]) for line in fh.readlines()[1:]] == list(range(1, 11))


@pytest.mark.slow
def test_world_size_not_dividing_batch_is_a_clear_error(tmp_path: pathlib.Path) -> None:
    proc = _torchrun("--run-dir", str(tmp_path / "run"), "--batch-size", "3", "--epochs", "1")
    assert proc.returncode != 0
    assert (
        "ValueError: train.batch_size=3 is not divisible by the world size 2 "
        "(torchrun --nproc_per_node x nodes); use a multiple of 2" in proc.stderr
    )
    assert not (tmp_path / "run").exists()  # refused before any work
