"""Optimisers with the fastest kernel this torch has for the parameters' device."""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch.torch_version import TorchVersion

__all__ = ["adam", "fused_supported"]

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
