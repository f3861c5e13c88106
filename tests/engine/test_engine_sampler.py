"""ResumableSampler: sharding like DistributedSampler, world-size invariance, mid-epoch resume."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.utils.data import DistributedSampler

from dyna_geom.engine import ResumableSampler, per_rank_batch


def _shards(n: int, world: int, **kw) -> list[list[int]]:  # type: ignore[no-untyped-def]
    return [list(ResumableSampler(n, rank=r, world_size=world, **kw)) for r in range(world)]


@settings(max_examples=30, deadline=None)
@given(
    n=st.integers(8, 60),
    world=st.sampled_from([1, 2, 4]),
    per_rank=st.integers(1, 3),
    epoch=st.integers(0, 3),
)
def test_global_batches_do_not_depend_on_world_size(
    n: int, world: int, per_rank: int, epoch: int
) -> None:
    batch = world * per_rank
    if n < batch:
        return
    samplers = [
        ResumableSampler(n, rank=r, world_size=world, batch_size=batch, seed=3)
        for r in range(world)
    ]
    single = ResumableSampler(n, batch_size=batch, seed=3)
    for s in [*samplers, single]:
        s.set_epoch(epoch)
    shards = [list(s) for s in samplers]
    flat = list(single)
    assert len(flat) == (n // batch) * batch  # drop_last: whole global batches only
    steps = len(flat) // batch
    for step in range(steps):
        union = sorted(i for sh in shards for i in sh[step * per_rank : (step + 1) * per_rank])
        assert union == sorted(flat[step * batch : (step + 1) * batch])
    all_idx = [i for sh in shards for i in sh]
    assert len(all_idx) == len(set(all_idx))  # disjoint shards, no repeats


def test_matches_distributed_sampler_without_batch_size() -> None:
    """Same sharding rule as torch's DistributedSampler (different permutation generator seed)."""
    for drop_last in (True, False):
        ours = _shards(11, 3, shuffle=False, drop_last=drop_last)
        ref = [
            list(
                DistributedSampler(
                    range(11), num_replicas=3, rank=r, shuffle=False, drop_last=drop_last
                )
            )
            for r in range(3)
        ]
        assert ours == ref


def test_padding_when_not_dropping_last() -> None:
    shards = _shards(10, 2, batch_size=4, drop_last=False, shuffle=False)
    assert [len(s) for s in shards] == [6, 6]  # padded to 12 = 3 global batches
    flat = sorted(i for s in shards for i in s)
    assert set(flat) == set(range(10)) and flat.count(0) == 2 and flat.count(1) == 2


def test_epochs_reshuffle_deterministically() -> None:
    s = ResumableSampler(20, seed=7)
    s.set_epoch(0)
    a = list(s)
    s.set_epoch(1)
    b = list(s)
    s.set_epoch(0)
    assert list(s) == a and a != b and sorted(a) == sorted(b) == list(range(20))
    before = torch.get_rng_state()
    list(s)
    assert torch.equal(before, torch.get_rng_state())  # the global RNG is untouched


def test_mid_epoch_start_and_state_round_trip() -> None:
    s = ResumableSampler(24, rank=1, world_size=2, batch_size=4, seed=1)
    s.set_epoch(2)
    full = list(s)
    s.set_epoch(2, start=4)
    assert list(s) == full[4:] and len(s) == len(full) - 4
    t = ResumableSampler(24, rank=1, world_size=2, batch_size=4, seed=1)
    t.load_state_dict(s.state_dict())
    assert list(t) == full[4:]
    # resuming on 1 process continues at the same global position
    one = ResumableSampler(24, batch_size=4, seed=1)
    one.load_state_dict(s.state_dict())
    assert one.start == 8
    with pytest.raises(ValueError, match="sampler state has seed=1 but this sampler has seed=2"):
        ResumableSampler(24, batch_size=4, seed=2).load_state_dict(s.state_dict())


def test_errors() -> None:
    with pytest.raises(ValueError, match="batch_size=3 is not divisible by the world size 2"):
        ResumableSampler(10, rank=0, world_size=2, batch_size=3)
    with pytest.raises(ValueError, match="rank must be in"):
        ResumableSampler(10, rank=2, world_size=2)
    with pytest.raises(ValueError, match="smaller than one global batch"):
        ResumableSampler(3, batch_size=4)
    with pytest.raises(ValueError, match=r"start must be in \[0, 10\]"):
        ResumableSampler(10).set_epoch(0, start=11)
    with pytest.raises(
        ValueError,
        match=r"train.batch_size=6 is not divisible by the world size 4 \(torchrun --nproc_per_node x nodes\); use a multiple of 4",
    ):
        per_rank_batch(6, 4, "train.batch_size")
