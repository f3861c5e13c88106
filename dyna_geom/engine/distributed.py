"""torch.distributed plumbing for ``torchrun``: setup, rank helpers, reductions, SyncBatchNorm.

Everything here is a no-op in a single process, so the engine calls it unconditionally.

Convention:
    - :func:`init_distributed` reads the variables ``torchrun`` sets (``RANK``, ``WORLD_SIZE``,
      ``LOCAL_RANK``, ``MASTER_ADDR``/``MASTER_PORT``); without them the run is one process.
      Backend: NCCL when the device is CUDA, Gloo otherwise (CPU runs and tests).
    - On CUDA each process uses ``cuda:LOCAL_RANK``.
    - The *global* batch is split evenly over the ranks; :func:`per_rank_batch` raises a
      one-line ``ValueError`` when the world size does not divide it.
    - Learning rate and batch size: DDP averages gradients over ranks, so a run with global
      batch ``B`` on ``N`` processes takes the same steps as one process with batch ``B``; keep
      the learning rate when you keep the global batch. If you grow the global batch with ``N``
      (fixed per-GPU batch), scale the learning rate yourself (linear rule, with warm-up).
    - Scalars are reduced as means over ranks; every rank must call a reduction at the same
      point (collectives).

Example:
    >>> info = init_distributed()   # no torchrun variables: a single process
    >>> info.world_size, info.rank, info.is_main
    (1, 0, True)
    >>> all_reduce_mean({"loss": 0.5})
    {'loss': 0.5}
    >>> per_rank_batch(8, 2)
    4
"""

from __future__ import annotations

import functools
import inspect
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

import torch
import torch.distributed as dist
from torch import nn

__all__ = [
    "DistInfo",
    "init_distributed",
    "teardown_distributed",
    "is_distributed",
    "get_rank",
    "get_world_size",
    "is_main_process",
    "rank_zero_only",
    "barrier",
    "per_rank_batch",
    "all_reduce_mean",
    "all_reduce_sum",
    "all_ranks_true",
    "all_gather_object",
    "maybe_sync_batchnorm",
]

F = TypeVar("F", bound=Callable[..., Any])


@dataclass(frozen=True)
class DistInfo:
    """Where this process sits in the job."""

    rank: int
    local_rank: int
    world_size: int
    device: torch.device
    backend: str | None

    @property
    def is_main(self) -> bool:
        """True on rank 0 (the process that writes files)."""
        return self.rank == 0


def _resolve_device(device: str | torch.device, local_rank: int) -> torch.device:
    if str(device) == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda", local_rank % max(torch.cuda.device_count(), 1))
        return torch.device("cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and dev.index is None:
        return torch.device("cuda", local_rank % max(torch.cuda.device_count(), 1))
    return dev


def init_distributed(device: str | torch.device = "auto", timeout_s: float = 1800.0) -> DistInfo:
    """Initialise the process group from the ``torchrun`` environment (idempotent).

    Args:
        device: ``"auto"`` (``cuda:LOCAL_RANK`` if CUDA is available, else CPU), ``"cpu"``,
            ``"cuda"`` or a full device string.
        timeout_s: collective timeout.

    Returns:
        :class:`DistInfo` for this process.
    """
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    dev = _resolve_device(device, local_rank)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    backend: str | None = None
    if world_size > 1:
        if not dist.is_available():  # pragma: no cover
            raise RuntimeError("WORLD_SIZE > 1 but torch.distributed is not available")
        backend = "nccl" if dev.type == "cuda" else "gloo"
        if not dist.is_initialized():
            import datetime

            kwargs: dict[str, Any] = {}
            if (
                dev.type == "cuda"
                and "device_id" in inspect.signature(dist.init_process_group).parameters
            ):
                kwargs["device_id"] = dev  # binds NCCL to this GPU (torch >= 2.3)
            dist.init_process_group(
                backend=backend, timeout=datetime.timedelta(seconds=timeout_s), **kwargs
            )
        rank, world_size = dist.get_rank(), dist.get_world_size()
    return DistInfo(
        rank=rank, local_rank=local_rank, world_size=world_size, device=dev, backend=backend
    )


def teardown_distributed() -> None:
    """Destroy the process group if one is initialised."""
    if is_distributed():
        dist.destroy_process_group()


def is_distributed() -> bool:
    """True when a process group with more than zero peers is initialised."""
    return dist.is_available() and dist.is_initialized()


def get_rank() -> int:
    """This process's global rank (0 without a process group)."""
    return dist.get_rank() if is_distributed() else 0


def get_world_size() -> int:
    """Number of processes (1 without a process group)."""
    return dist.get_world_size() if is_distributed() else 1


def is_main_process() -> bool:
    """True on rank 0."""
    return get_rank() == 0


def rank_zero_only(fn: F) -> F:
    """Decorator: run ``fn`` on rank 0 only; other ranks get ``None``."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        if is_main_process():
            return fn(*args, **kwargs)
        return None

    return wrapper  # type: ignore[return-value]


def barrier() -> None:
    """Synchronise all ranks (no-op in one process)."""
    if is_distributed():
        dist.barrier()


def per_rank_batch(global_batch: int, world_size: int, name: str = "batch_size") -> int:
    """Split the global batch over ranks; one-line ``ValueError`` if it does not divide."""
    if global_batch < 1:
        raise ValueError(f"{name} must be positive, got {global_batch}")
    if global_batch % world_size:
        raise ValueError(
            f"{name}={global_batch} is not divisible by the world size {world_size} "
            f"(torchrun --nproc_per_node x nodes); use a multiple of {world_size}"
        )
    return global_batch // world_size


def _reduce_device() -> torch.device:
    if is_distributed() and dist.get_backend() == "nccl":
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


def all_reduce_sum(values: Mapping[str, float]) -> dict[str, float]:
    """Sum each scalar over ranks (same keys, same order, on every rank)."""
    keys = list(values)
    if not is_distributed() or not keys:
        return {k: float(values[k]) for k in keys}
    t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64, device=_reduce_device())
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return dict(zip(keys, t.cpu().tolist()))


def all_reduce_mean(values: Mapping[str, float]) -> dict[str, float]:
    """Mean of each scalar over ranks (same keys on every rank)."""
    world = get_world_size()
    return {k: v / world for k, v in all_reduce_sum(values).items()}


def all_ranks_true(flag: bool) -> bool:
    """True only if ``flag`` is true on every rank (one tiny all-reduce)."""
    if not is_distributed():
        return bool(flag)
    t = torch.tensor([1 if flag else 0], dtype=torch.int32, device=_reduce_device())
    dist.all_reduce(t, op=dist.ReduceOp.MIN)
    return bool(t.item())


def all_gather_object(obj: Any) -> list[Any]:
    """``[obj_rank0, obj_rank1, ...]`` on every rank (``[obj]`` in one process)."""
    if not is_distributed():
        return [obj]
    out: list[Any] = [None] * get_world_size()
    dist.all_gather_object(out, obj)
    return out


def maybe_sync_batchnorm(module: nn.Module, enabled: bool) -> nn.Module:
    """Convert BatchNorm layers to ``SyncBatchNorm`` when ``enabled`` and running distributed."""
    if enabled and get_world_size() > 1:
        return nn.SyncBatchNorm.convert_sync_batchnorm(module)
    return module
