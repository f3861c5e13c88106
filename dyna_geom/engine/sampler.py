"""A seeded, epoch-shuffled, rank-sharded sampler that can start mid-epoch.

:class:`ResumableSampler` does what ``torch.utils.data.DistributedSampler`` does (each rank
gets every ``world_size``-th index of one shared permutation) and adds two things a
fault-tolerant run needs: a start position inside the epoch, and a ``state_dict``.

Convention:
    - The permutation of epoch ``e`` is ``torch.randperm(n, generator=seeded(seed + e))``: the
      same on every rank and for every world size, independent of the global RNG.
    - ``batch_size`` (the *global* batch, optional) fixes the epoch length to whole global
      batches: with ``drop_last=True`` the tail that does not fill a global batch is dropped,
      with ``drop_last=False`` the permutation is padded by repeating its beginning. Without
      ``batch_size`` the granularity is ``world_size``, exactly as in ``DistributedSampler``.
    - Rank ``r`` gets positions ``r, r + world, r + 2 world, ...`` of the (trimmed or padded)
      permutation. Hence, with ``batch_size`` set, global step ``s`` consumes
      ``perm[s*B:(s+1)*B]`` whatever the world size — a 2-process run sees exactly the samples
      of a 1-process run with the same global batch.
    - ``start`` counts samples *of this rank's shard* already consumed in the current epoch
      (``batch_in_epoch * per_rank_batch``); :meth:`set_epoch` resets it unless given.
    - ``len(sampler)`` is the number of indices still to be yielded this epoch.

Example:
    >>> s = ResumableSampler(10, rank=1, world_size=2, batch_size=4, seed=0)
    >>> full = list(s)          # 8 of 10 indices (two global batches), every 2nd one
    >>> len(full)
    4
    >>> s.set_epoch(0, start=2)
    >>> list(s) == full[2:]
    True
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sized
from typing import Any

import torch
from torch.utils.data import Sampler

__all__ = ["ResumableSampler"]


class ResumableSampler(Sampler[int]):
    """Seeded epoch-shuffled sharded sampler with a resumable in-epoch position.

    Args:
        data_source: a dataset (anything with ``len``) or its length.
        rank: this process's rank.
        world_size: number of processes.
        batch_size: global batch size; epoch length becomes a whole number of global batches.
        shuffle: shuffle each epoch (else ``0..n-1`` in order).
        seed: base seed of the per-epoch permutation.
        drop_last: drop the tail (``True``) or pad by wrapping around (``False``); see module
            docs.
    """

    def __init__(
        self,
        data_source: Sized | int,
        *,
        rank: int = 0,
        world_size: int = 1,
        batch_size: int | None = None,
        shuffle: bool = True,
        seed: int = 0,
        drop_last: bool = True,
    ) -> None:
        n = data_source if isinstance(data_source, int) else len(data_source)
        if n <= 0:
            raise ValueError(f"data_source must be non-empty, got length {n}")
        if world_size < 1 or not 0 <= rank < world_size:
            raise ValueError(
                f"rank must be in [0, world_size), got rank={rank}, world_size={world_size}"
            )
        if batch_size is not None:
            if batch_size < 1:
                raise ValueError(f"batch_size must be positive, got {batch_size}")
            if batch_size % world_size:
                raise ValueError(
                    f"batch_size={batch_size} is not divisible by the world size {world_size}"
                )
        self.num_items = n
        self.rank = rank
        self.world_size = world_size
        self.batch_size = batch_size
        self.shuffle = shuffle
        self.seed = seed
        self.drop_last = drop_last
        self.epoch = 0
        self.start = 0
        granule = batch_size if batch_size is not None else world_size
        if drop_last:
            self.total_size = (n // granule) * granule
            if self.total_size == 0:
                raise ValueError(
                    f"dataset of {n} items is smaller than one global batch of {granule} "
                    "with drop_last=True"
                )
        else:
            self.total_size = math.ceil(n / granule) * granule
        self.num_samples = self.total_size // world_size

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        """Select the epoch's permutation and the first shard position to yield."""
        if not 0 <= start <= self.num_samples:
            raise ValueError(f"start must be in [0, {self.num_samples}], got {start}")
        self.epoch = int(epoch)
        self.start = int(start)

    def _permutation(self) -> list[int]:
        if self.shuffle:
            g = torch.Generator()
            g.manual_seed(self.seed + self.epoch)
            perm = torch.randperm(self.num_items, generator=g).tolist()
        else:
            perm = list(range(self.num_items))
        if self.total_size <= len(perm):
            return perm[: self.total_size]
        reps = math.ceil(self.total_size / len(perm))
        return (perm * reps)[: self.total_size]

    def shard(self) -> list[int]:
        """This rank's full index list for the current epoch (ignoring ``start``)."""
        return self._permutation()[self.rank : self.total_size : self.world_size]

    def __iter__(self) -> Iterator[int]:
        return iter(self.shard()[self.start :])

    def __len__(self) -> int:
        return self.num_samples - self.start

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue: epoch, start, and the settings (checked on load)."""
        return {
            "epoch": self.epoch,
            "start": self.start,
            "seed": self.seed,
            "num_items": self.num_items,
            "world_size": self.world_size,
            "batch_size": self.batch_size,
            "shuffle": self.shuffle,
            "drop_last": self.drop_last,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore ``epoch``/``start``; refuse a state from a different dataset or seed."""
        for key in ("seed", "num_items", "shuffle", "drop_last", "batch_size"):
            if key in state and state[key] != getattr(self, key):
                raise ValueError(
                    f"sampler state has {key}={state[key]!r} but this sampler has "
                    f"{key}={getattr(self, key)!r}; the data or seed changed since the checkpoint"
                )
        start = int(state["start"])
        if state.get("world_size", self.world_size) != self.world_size:
            # Same global position, re-expressed for the new shard size.
            start = start * int(state["world_size"]) // self.world_size
        self.set_epoch(int(state["epoch"]), start)

    def __repr__(self) -> str:
        return (
            f"ResumableSampler(n={self.num_items}, rank={self.rank}, world_size={self.world_size}, "
            f"batch_size={self.batch_size}, shuffle={self.shuffle}, seed={self.seed}, "
            f"drop_last={self.drop_last}, epoch={self.epoch}, start={self.start})"
        )
