"""Optimisers with the fastest kernel this torch has for the parameters' device."""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch
from torch.torch_version import TorchVersion

__all__ = ["adam", "fused_supported", "warmup_cosine"]

#: the first torch release with fused Adam kernels on CPU (CUDA has had them since 2.0)
_CPU_FUSED_SINCE = "2.4"


def fused_supported(device_type: str) -> bool:
    """Whether ``torch.optim.Adam(..., fused=True)`` runs on ``device_type`` with this torch.

    Example:
        >>> fused_supported("meta")
        False
    """
    if device_type == "cuda":
        return True
    return device_type == "cpu" and TorchVersion(torch.__version__) >= _CPU_FUSED_SINCE


def adam(
    params: Iterable[torch.nn.Parameter],
    lr: float,
    betas: tuple[float, float] = (0.9, 0.999),
    weight_decay: float = 0.0,
) -> torch.optim.Adam:
    """``torch.optim.Adam`` with the fused kernel where :func:`fused_supported` says so for
    every parameter's device (one kernel per step instead of about ten ops per tensor), else
    the foreach kernel.

    The update is Adam's; fused, foreach and the per-tensor loop agree to float rounding, not
    bit for bit, so a run resumed under another torch may drift by rounding.

    Args:
        params: the parameters (floating point).
        lr: learning rate.
        betas: Adam's moment decays.
        weight_decay: L2 penalty added to the gradient (Adam's, not AdamW's).

    Returns:
        The optimiser.

    Example:
        >>> opt = adam(torch.nn.Linear(2, 1).parameters(), lr=1e-3)
        >>> opt.defaults["fused"] or opt.defaults["foreach"]
        True
    """
    params = list(params)
    fused = all(fused_supported(p.device.type) for p in params)
    return torch.optim.Adam(
        params,
        lr=lr,
        betas=betas,
        weight_decay=weight_decay,
        fused=fused or None,
        foreach=None if fused else True,
    )


def warmup_cosine(
    optimizer: torch.optim.Optimizer,
    total_steps: int,
    warmup_steps: int = 0,
    final_factor: float = 0.0,
) -> torch.optim.lr_scheduler.LambdaLR:
    """A per-step learning-rate schedule: a linear warm-up over ``warmup_steps`` from
    ``lr / warmup_steps`` to ``lr``, then a half cosine from ``lr`` down to
    ``lr * final_factor`` at ``total_steps`` (held there after it). Step it once per optimiser
    step (``train.scheduler_interval="step"``).

    Args:
        optimizer: the optimiser whose groups' ``lr`` is the peak.
        total_steps: optimiser steps of the whole run (> ``warmup_steps``).
        warmup_steps: steps of the linear warm-up (0: start at the peak).
        final_factor: the last learning rate as a fraction of the peak, in ``[0, 1]``.

    Returns:
        The scheduler; its state dict resumes it.

    Example:
        >>> opt = torch.optim.SGD(torch.nn.Linear(2, 1).parameters(), lr=1.0)
        >>> sched = warmup_cosine(opt, total_steps=10, warmup_steps=2, final_factor=0.1)
        >>> lrs = []
        >>> for _ in range(11):
        ...     lrs.append(round(opt.param_groups[0]["lr"], 2))
        ...     opt.step()
        ...     sched.step()
        >>> lrs
        [0.5, 1.0, 1.0, 0.97, 0.87, 0.72, 0.55, 0.38, 0.23, 0.13, 0.1]
    """
    if total_steps <= warmup_steps or warmup_steps < 0:
        raise ValueError(
            f"total_steps must exceed warmup_steps >= 0, got {total_steps} and {warmup_steps}"
        )
    if not 0.0 <= final_factor <= 1.0:
        raise ValueError(f"final_factor must be in [0, 1], got {final_factor}")

    def factor(step: int) -> float:
        if step < warmup_steps:
            return (step + 1) / warmup_steps
        t = min(1.0, (step - warmup_steps) / (total_steps - warmup_steps))
        return final_factor + (1.0 - final_factor) * 0.5 * (1.0 + math.cos(math.pi * t))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
