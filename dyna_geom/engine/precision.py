"""Mixed precision and memory format: the autocast of the training loop, and the float32 regions
that keep geometry exact inside it.

The loop (:class:`~dyna_geom.engine.Trainer`, ``train.precision``) runs the task's forward
passes inside :func:`autocast_context`; code that must stay in float32 under autocast (camera
geometry, projections, pose solves, reductions of losses) marks itself with
:func:`float32_region`, as a decorator or as a context manager.

Precisions (the names of PyTorch Lightning):

======================  ==========================================  ===========================
``train.precision``     forward passes                              gradients
======================  ==========================================  ===========================
``"32"``                float32 (no autocast)                       float32
``"bf16"``              ``torch.autocast(dtype=torch.bfloat16)``    float32 (no scaler needed)
                        on CPU and CUDA
``"16-mixed"``          ``torch.autocast(dtype=torch.float16)``,    scaled by
                        CUDA only                                   ``torch.amp.GradScaler``
``"auto"``              ``"bf16"`` where the device computes        float32
                        bfloat16 natively (:func:`native_bf16`),
                        else ``"32"``
======================  ==========================================  ===========================

Convention:
    - Autocast changes only the dtype of the ops on its lists: those of its lower-precision
      list (convolutions, matmuls, ``linear``) run in bfloat16/float16, those of its float32
      list (on CPU e.g. ``grid_sample``) in float32, the rest in the dtype of their inputs.
      Parameters, gradients and optimiser states stay float32.
    - :func:`float32_region` turns autocast off for every device type where it is on and casts
      float16/bfloat16 tensor arguments (also inside lists, tuples and dicts) to float32;
      float32 and float64 tensors are passed unchanged, so float64 ``gradcheck`` still runs in
      float64. Outside autocast it is a no-op apart from that cast. Its outputs are whatever
      the function returns (float32 for float32 inputs).
    - :func:`channels_last` lays out every floating-point tensor of a batch with at least 4
      dimensions channels-last over its last three dimensions ``(C, H, W)``: a ``(B, C, H, W)``
      tensor gets ``torch.channels_last``, and a ``(B, S, C, H, W)`` tensor is stored in the
      order ``(S, B, H, W, C)``, so that each frame ``x[:, i]`` is a contiguous channels-last
      ``(B, C, H, W)`` tensor (the same for more leading dims). Values and shapes are
      unchanged; only strides differ.

Example:
    >>> import torch
    >>> @float32_region
    ... def gram(x):
    ...     return x @ x.transpose(-1, -2)
    >>> x = torch.rand(2, 3)
    >>> with autocast_context("bf16", "cpu"):
    ...     (x @ x.T).dtype, gram(x).dtype
    (torch.bfloat16, torch.float32)
    >>> with autocast_context("bf16", "cpu"), float32_region():
    ...     (x @ x.T).dtype
    torch.float32
    >>> autocast_context("16-mixed", "cpu")
    Traceback (most recent call last):
    ...
    ValueError: train.precision='16-mixed' (float16 with a GradScaler) needs CUDA, the device is cpu; use 'bf16' or '32' on CPU
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable, Iterator, Mapping
from typing import Any, Literal, TypeVar, overload

import torch

__all__ = [
    "Precision",
    "PRECISIONS",
    "check_precision",
    "native_bf16",
    "resolve_precision",
    "autocast_context",
    "make_grad_scaler",
    "float32_region",
    "to_float32",
    "channels_last",
]

Precision = Literal["32", "bf16", "16-mixed", "auto"]
PRECISIONS: tuple[str, ...] = ("32", "bf16", "16-mixed", "auto")

_AUTOCAST_DTYPE = {"bf16": torch.bfloat16, "16-mixed": torch.float16}
_DEVICE_TYPES = ("cpu", "cuda")
_LOW = (torch.float16, torch.bfloat16)

F = TypeVar("F", bound=Callable[..., Any])


def check_precision(precision: str, device_type: str, name: str = "train.precision") -> None:
    """Raise a one-line ``ValueError`` naming ``name`` unless ``precision`` runs on ``device_type``.

    Args:
        precision: ``"32"``, ``"bf16"``, ``"16-mixed"`` or ``"auto"``.
        device_type: ``"cpu"`` or ``"cuda"`` (``torch.device.type``).
        name: the config key shown in the message.
    """
    if precision not in PRECISIONS:
        choices = ", ".join(map(repr, PRECISIONS))
        raise ValueError(f"{name} must be one of {choices}, got {precision!r}")
    if precision == "16-mixed" and device_type != "cuda":
        raise ValueError(
            f"{name}='16-mixed' (float16 with a GradScaler) needs CUDA, the device is "
            f"{device_type}; use 'bf16' or '32' on CPU"
        )


def native_bf16(device_type: str) -> bool:
    """Whether ``device_type`` computes bfloat16 natively: a CUDA device that supports it, or a
    CPU with AVX512-BF16 or AMX (where oneDNN's bfloat16 convolutions are fast; elsewhere they
    are emulated and slower than float32).

    Example:
        >>> native_bf16("meta")
        False
    """
    if device_type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device_type != "cpu":
        return False
    probes = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    return any(getattr(torch.cpu, probe, lambda: False)() for probe in probes)


def resolve_precision(precision: str, device_type: str, name: str = "train.precision") -> str:
    """The precision that runs: ``"auto"`` is ``"bf16"`` where :func:`native_bf16` holds, else
    ``"32"``; the other precisions are returned as they are (after :func:`check_precision`).

    Example:
        >>> resolve_precision("auto", "meta"), resolve_precision("bf16", "cpu")
        ('32', 'bf16')
    """
    if precision == "auto":
        return "bf16" if native_bf16(device_type) else "32"
    check_precision(precision, device_type, name)
    return precision


def autocast_context(
    precision: str, device_type: str, name: str = "train.precision"
) -> contextlib.AbstractContextManager[Any]:
    """The autocast of ``precision`` on ``device_type`` (a no-op context for ``"32"``).

    Args:
        precision: ``"32"``, ``"bf16"``, ``"16-mixed"`` or ``"auto"`` (see the module table).
        device_type: ``"cpu"`` or ``"cuda"``.
        name: the config key named by the error.

    Returns:
        A context manager: ``torch.autocast(device_type, dtype=...)`` or ``nullcontext()``.

    Raises:
        ValueError: an unknown precision, or ``"16-mixed"`` on a device other than CUDA.
    """
    precision = resolve_precision(precision, device_type, name)
    if precision == "32":
        return contextlib.nullcontext()
    return torch.autocast(device_type, dtype=_AUTOCAST_DTYPE[precision])


def make_grad_scaler(precision: str, device_type: str) -> torch.amp.GradScaler | None:
    """A ``torch.amp.GradScaler`` for ``"16-mixed"``, else ``None`` (bf16 needs no scaling)."""
    precision = resolve_precision(precision, device_type)
    return torch.amp.GradScaler(device_type) if precision == "16-mixed" else None


def to_float32(obj: Any) -> Any:
    """``obj`` with every float16/bfloat16 tensor (also nested in lists, tuples and dicts) cast to
    float32; other tensors and objects unchanged."""
    if isinstance(obj, torch.Tensor):
        return obj.float() if obj.dtype in _LOW else obj
    if isinstance(obj, Mapping):
        return {k: to_float32(v) for k, v in obj.items()}
    if isinstance(obj, tuple) and hasattr(obj, "_fields"):  # a NamedTuple
        return type(obj)(*(to_float32(v) for v in obj))
    if isinstance(obj, (list, tuple)):
        return type(obj)(to_float32(v) for v in obj)
    return obj


@contextlib.contextmanager
def _autocast_off() -> Iterator[None]:
    with contextlib.ExitStack() as stack:
        for device_type in _DEVICE_TYPES:
            if torch.is_autocast_enabled(device_type):
                stack.enter_context(torch.autocast(device_type, enabled=False))
        yield


@overload
def float32_region(fn: F) -> F: ...
@overload
def float32_region(fn: None = None) -> contextlib.AbstractContextManager[None]: ...
def float32_region(fn: F | None = None) -> F | contextlib.AbstractContextManager[None]:
    """Run ``fn`` (decorator) or a ``with`` block (no argument) with autocast off, in float32.

    As a decorator it also casts the float16/bfloat16 tensor arguments to float32 (see the
    module convention); as a context manager it only turns autocast off — cast the inputs
    that come from an autocast region yourself (:func:`to_float32`).

    Args:
        fn: the function to wrap, or ``None`` for a context manager.

    Returns:
        The wrapped function (same signature), or a context manager.

    Example:
        >>> import torch
        >>> @float32_region
        ... def project(K, points):
        ...     return K @ points
        >>> K, points = torch.eye(3)[None], torch.rand(1, 3, 5)
        >>> with torch.autocast("cpu", dtype=torch.bfloat16):
        ...     project(K, points.bfloat16()).dtype
        torch.float32
    """
    if fn is None:
        return _autocast_off()

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with _autocast_off():
            return fn(*to_float32(args), **to_float32(kwargs))

    return wrapper  # type: ignore[return-value]


def _channels_last_tensor(x: torch.Tensor) -> torch.Tensor:
    if x.dim() == 4:
        return x.contiguous(memory_format=torch.channels_last)
    # (B, S..., C, H, W) stored as (S..., B, H, W, C), same shape: permute, copy, permute back;
    # then every x[:, i] is a dense channels-last (B, C, H, W) tensor
    dims = list(range(x.dim()))
    order = [*dims[1:-3], 0, dims[-2], dims[-1], dims[-3]]
    inverse = [order.index(d) for d in dims]
    return x.permute(order).contiguous().permute(inverse)


def channels_last(batch: Any) -> Any:
    """``batch`` with its floating-point tensors of >= 4 dims laid out channels-last over their
    last three dims (see the module convention); nested dicts/lists/tuples are walked, other
    entries returned unchanged."""
    if isinstance(batch, torch.Tensor):
        if batch.is_floating_point() and batch.dim() >= 4:
            return _channels_last_tensor(batch)
        return batch
    if isinstance(batch, Mapping):
        return {k: channels_last(v) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(channels_last(v) for v in batch)
    return batch
