"""Gradient checkpointing that leaves BatchNorm running statistics as without it (private).

``torch.utils.checkpoint`` runs a checkpointed function twice, once in the forward and once
during the backward; a BatchNorm layer in training mode inside it would update its running
statistics twice. :func:`checkpoint_bn` freezes them during the recomputation, and skips the
value checks there: the forward has checked the very same values (immediately, or inside
:func:`~dyna_geom._checks.deferred_checks`), and a check in the backward would be a host
synchronisation outside any deferred block.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import TypeVar

import torch
from torch import nn
from torch.nn.modules.batchnorm import _BatchNorm
from torch.utils.checkpoint import checkpoint

from dyna_geom._checks import set_checks

__all__ = ["checkpoint_bn", "running_stats_frozen"]

_Out = TypeVar("_Out")


def checkpoint_bn(module: nn.Module, fn: Callable[..., _Out], *inputs: torch.Tensor) -> _Out:
    """``fn(*inputs)`` under non-reentrant ``torch.utils.checkpoint`` (RNG states preserved).

    ``fn`` runs ``module``'s layers; their BatchNorm running statistics are updated by the first
    run only, so values, gradients and buffers all end as with ``fn(*inputs)``. The
    recomputation runs without value checks (the forward checked the same values); the checks
    record nothing in autograd, so both runs save the same tensors.
    """
    recomputing = False

    def run(*args: torch.Tensor) -> _Out:
        if not recomputing:
            return fn(*args)
        with running_stats_frozen(module), set_checks(False):
            return fn(*args)

    out = checkpoint(run, *inputs, use_reentrant=False)
    recomputing = True  # every later call of ``run`` is the backward's recomputation
    return out  # type: ignore[no-any-return]


@contextlib.contextmanager
def running_stats_frozen(module: nn.Module) -> Iterator[None]:
    """BatchNorm layers in training mode normalise with the batch statistics (as they do
    anyway) but leave ``running_mean``/``running_var``/``num_batches_tracked`` unchanged:
    momentum 0 (``running <- 1 * running + 0 * batch``, exact for finite statistics) and the
    counter restored. The running buffers are still passed, so autograd saves the same
    tensors as in the first run (which the checkpoint verifies)."""
    layers = [m for m in module.modules() if isinstance(m, _BatchNorm) and m.track_running_stats]
    saved = [(m.momentum, m.num_batches_tracked) for m in layers]
    for m in layers:
        m.momentum = 0.0
        if m.num_batches_tracked is not None:
            m.num_batches_tracked = m.num_batches_tracked.clone()
    try:
        yield
    finally:
        for m, (momentum, count) in zip(layers, saved):
            m.momentum = momentum
            m.num_batches_tracked = count
