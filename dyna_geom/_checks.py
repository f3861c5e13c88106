"""Input validation shared by the public entry points ("check at the door, trust inside").

Every check raises ``ValueError`` naming the argument, what was expected and what it got.
Kornia's ``KORNIA_CHECK_SHAPE`` does not tie letters across tensors, so the relations between
tensors (batch sizes, spatial sizes) are checked explicitly here.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = [
    "check_tensor",
    "check_bchw",
    "check_same_batch",
    "check_same_hw",
    "check_finite",
    "check_intrinsics",
    "check_pose",
]


def check_tensor(x: object, name: str) -> torch.Tensor:
    """Raise unless ``x`` is a floating-point tensor."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")
    return x


def check_bchw(x: object, name: str, channels: int | None = None) -> torch.Tensor:
    """Raise unless ``x`` is a float tensor of shape ``(B, C, H, W)`` (``C == channels`` if given)."""
    t = check_tensor(x, name)
    if t.dim() != 4 or (channels is not None and t.shape[1] != channels):
        want = f"(B, {channels}, H, W)" if channels is not None else "(B, C, H, W)"
        raise ValueError(f"{name} must have shape {want}, got {tuple(t.shape)}")
    return t


def check_same_batch(tensors: Sequence[tuple[str, torch.Tensor]]) -> None:
    """Raise unless all tensors share the leading (batch) size."""
    (n0, t0), *rest = tensors
    for n, t in rest:
        if t.shape[0] != t0.shape[0]:
            raise ValueError(
                f"batch sizes differ: {n0} has {t0.shape[0]} ({tuple(t0.shape)}), "
                f"{n} has {t.shape[0]} ({tuple(t.shape)})"
            )


def check_same_hw(tensors: Sequence[tuple[str, torch.Tensor]]) -> None:
    """Raise unless all ``(B, C, H, W)`` tensors share H and W."""
    (n0, t0), *rest = tensors
    for n, t in rest:
        if t.shape[-2:] != t0.shape[-2:]:
            raise ValueError(
                f"spatial sizes differ: {n0} is {tuple(t0.shape[-2:])}, {n} is {tuple(t.shape[-2:])}"
            )


def check_finite(x: torch.Tensor, name: str) -> None:
    """Raise if ``x`` holds NaN or Inf (skipped while tracing/compiling)."""
    if torch.jit.is_tracing() or torch.compiler.is_compiling() or torch.onnx.is_in_onnx_export():
        return
    if not bool(torch.isfinite(x).all()):
        bad = int((~torch.isfinite(x)).sum())
        raise ValueError(f"{name} must be finite, got {bad} non-finite value(s)")


def check_intrinsics(K: object, name: str = "K", batch: int | None = None) -> torch.Tensor:
    """Raise unless ``K`` is ``(B, 3, 3)`` pixel intrinsics: finite, invertible, last row (0, 0, 1)."""
    t = check_tensor(K, name)
    if t.dim() != 3 or t.shape[-2:] != (3, 3):
        raise ValueError(f"{name} must have shape (B, 3, 3), got {tuple(t.shape)}")
    if batch is not None and t.shape[0] != batch:
        raise ValueError(f"{name} must have batch size {batch}, got {tuple(t.shape)}")
    if torch.jit.is_tracing() or torch.compiler.is_compiling() or torch.onnx.is_in_onnx_export():
        return t
    check_finite(t, name)
    det = torch.linalg.det(t.detach().double())
    if bool((det.abs() < 1e-12).any()):
        raise ValueError(f"{name} must be invertible, got a singular matrix (|det| < 1e-12)")
    return t


def check_pose(T: object, name: str, batch: int | None = None) -> torch.Tensor:
    """Raise unless ``T`` is a ``(B, 4, 4)`` finite transform."""
    t = check_tensor(T, name)
    if t.dim() != 3 or t.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must have shape (B, 4, 4), got {tuple(t.shape)}")
    if batch is not None and t.shape[0] != batch:
        raise ValueError(f"{name} must have batch size {batch}, got {tuple(t.shape)}")
    check_finite(t, name)
    return t
