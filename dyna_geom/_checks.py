"""Input validation shared by the public entry points ("check at the door, trust inside").

Every check raises ``ValueError`` naming the argument, what was expected and what it got.
Kornia's ``KORNIA_CHECK_SHAPE`` does not tie letters across tensors, so the relations between
tensors (batch sizes, spatial sizes) are checked explicitly here.

Two kinds of check:

- **structural** (type, dtype, shape, the relations between shapes): read only tensor metadata,
  cost nothing on any device and always run;
- **value** (NaN/Inf, singular intrinsics): read the data, and on an accelerator each one is a
  host-device synchronisation. They run while :func:`checks_enabled` is true (the default) and
  are skipped when :func:`set_checks` turns them off, or while tracing, compiling or exporting.
  :func:`check_values` runs all the value checks of one call behind a single synchronisation,
  and inside :func:`deferred_checks` every value check of a whole block (e.g. one training
  step, with its many internal calls of public layers) shares one synchronisation at its end.
"""

from __future__ import annotations

import contextlib
import os
import warnings
from collections.abc import Iterator, Sequence
from types import TracebackType

import torch

__all__ = [
    "CHECKS_ENV",
    "set_checks",
    "checks_enabled",
    "value_checks_active",
    "check_tensor",
    "check_bchw",
    "check_same_batch",
    "check_same_hw",
    "check_finite",
    "check_intrinsics",
    "check_intrinsics_shape",
    "check_pose",
    "check_pose_shape",
    "check_values",
    "deferred_checks",
]

CHECKS_ENV = "DYNA_GEOM_CHECKS"
"""Environment variable read once at import: ``0``/``false``/``off`` starts with value checks off."""

_DET_MIN = 1e-12  # |det K| below this counts as singular


def _checks_from_env() -> bool:
    raw = os.environ.get(CHECKS_ENV, "1").strip().lower()
    if raw in ("", "1", "true", "on", "yes"):
        return True
    if raw in ("0", "false", "off", "no"):
        return False
    warnings.warn(
        f"{CHECKS_ENV}={raw!r} is not one of 0/1/true/false/on/off; value checks stay on",
        stacklevel=2,
    )
    return True


_enabled: bool = _checks_from_env()


class _ChecksState:
    """What :func:`set_checks` returns: already applied; as a context manager, restores on exit."""

    def __init__(self, previous: bool) -> None:
        self.previous = previous

    def __enter__(self) -> None:
        return None

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        global _enabled
        _enabled = self.previous

    def __repr__(self) -> str:
        return f"set_checks({_enabled}) (previously {self.previous})"


def set_checks(enabled: bool) -> _ChecksState:
    """Turn the value checks of every dyna_geom entry point on or off.

    Value checks read tensor data: non-finite depth, pose, motion or intrinsics, singular
    intrinsics. Each one is a host-device synchronisation on an accelerator, so a training loop
    that has validated its inputs may turn them off in its hot path. Structural checks (type,
    dtype, shapes and the relations between them) cost nothing and always run.

    Args:
        enabled: ``True`` (the default at import) to run the value checks, ``False`` to skip
            them. The process-wide default comes from the environment variable
            ``DYNA_GEOM_CHECKS`` (``0``/``false``/``off`` or ``1``/``true``/``on``), read once
            when dyna_geom is imported.

    Returns:
        an object that, used as a context manager, restores the previous setting on exit; the
        new setting is applied at the call, so a plain call switches for the rest of the process.

    Convention:
        One process-wide flag (not per thread); subprocesses (data-loader workers, ``torchrun``
        ranks) start from ``DYNA_GEOM_CHECKS``. With the checks off, a NaN or Inf input is not
        reported: it propagates into the outputs (the layers still never *create* NaN from
        finite inputs).

    Example:
        >>> from dyna_geom.warping import reproject  # set_checks is also dyna_geom.set_checks
        >>> depth = torch.full((1, 1, 2, 3), float("nan"))
        >>> K, T = torch.eye(3)[None], torch.eye(4)[None]
        >>> with set_checks(False):  # no error, no host sync
        ...     uv, valid = reproject(depth, T, K)
        >>> bool(valid.any()), checks_enabled()
        (False, True)
    """
    global _enabled
    previous = _enabled
    _enabled = bool(enabled)
    return _ChecksState(previous)


def checks_enabled() -> bool:
    """Whether value checks run (see :func:`set_checks`).

    Example:
        >>> checks_enabled()  # also dyna_geom.checks_enabled()
        True
    """
    return _enabled


def value_checks_active() -> bool:
    """Value checks run: switched on, and not tracing, compiling or exporting."""
    if not _enabled:
        return False
    return not (
        torch.jit.is_tracing() or torch.compiler.is_compiling() or torch.onnx.is_in_onnx_export()
    )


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


def check_mask(x: object, name: str, like: torch.Tensor) -> torch.Tensor:
    """Raise unless ``x`` is a bool tensor ``(B, 1, H, W)`` with ``like``'s B, H and W."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    want = (like.shape[0], 1, *like.shape[-2:])
    if x.dtype != torch.bool or tuple(x.shape) != want:
        raise ValueError(
            f"{name} must be a bool tensor of shape {want}, got {x.dtype} {tuple(x.shape)}"
        )
    return x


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
    """Raise if ``x`` holds NaN or Inf (a value check: skipped when checks are off)."""
    if value_checks_active():
        if _pending is not None:
            _pending.append(_Deferred(_finite_sum(x), ((name, x),), ()))
        else:
            _raise_if_not_finite(x, name)


def _raise_if_not_finite(x: torch.Tensor, name: str) -> None:
    finite = torch.isfinite(x)
    if not bool(finite.all()):
        bad = int((~finite).sum())
        raise ValueError(f"{name} must be finite, got {bad} non-finite value(s)")


def check_intrinsics_shape(K: object, name: str = "K", batch: int | None = None) -> torch.Tensor:
    """Raise unless ``K`` is a float ``(B, 3, 3)`` tensor (``B == batch`` if given); structural."""
    t = check_tensor(K, name)
    if t.dim() != 3 or t.shape[-2:] != (3, 3):
        raise ValueError(f"{name} must have shape (B, 3, 3), got {tuple(t.shape)}")
    if batch is not None and t.shape[0] != batch:
        raise ValueError(f"{name} must have batch size {batch}, got {tuple(t.shape)}")
    return t


def check_intrinsics(K: object, name: str = "K", batch: int | None = None) -> torch.Tensor:
    """Raise unless ``K`` is ``(B, 3, 3)`` pixel intrinsics, finite and invertible.

    The shape always; finiteness and invertibility (``|det K| >= 1e-12`` in float64) while value
    checks are on.
    """
    t = check_intrinsics_shape(K, name, batch)
    if value_checks_active():
        if _pending is not None:
            check_values(intrinsics=[(name, t)])
        else:
            _raise_if_bad_intrinsics(t, name)
    return t


def _raise_if_bad_intrinsics(K: torch.Tensor, name: str) -> None:
    _raise_if_not_finite(K, name)
    det = torch.linalg.det(K.detach().double())
    if bool((det.abs() < _DET_MIN).any()):
        raise ValueError(f"{name} must be invertible, got a singular matrix (|det| < 1e-12)")


def check_pose_shape(T: object, name: str, batch: int | None = None) -> torch.Tensor:
    """Raise unless ``T`` is a float ``(B, 4, 4)`` tensor (``B == batch`` if given); structural."""
    t = check_tensor(T, name)
    if t.dim() != 3 or t.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must have shape (B, 4, 4), got {tuple(t.shape)}")
    if batch is not None and t.shape[0] != batch:
        raise ValueError(f"{name} must have batch size {batch}, got {tuple(t.shape)}")
    return t


def check_pose(T: object, name: str, batch: int | None = None) -> torch.Tensor:
    """Raise unless ``T`` is a ``(B, 4, 4)`` transform; finite while value checks are on."""
    t = check_pose_shape(T, name, batch)
    check_finite(t, name)
    return t


def _finite_sum(x: torch.Tensor) -> torch.Tensor:
    """0-dim sum of ``x``: finite whenever every element is (unless the sum overflows).

    One reduction that reads ``x`` once, where ``isfinite(x).all()`` writes and reads a mask.
    Half-precision inputs are summed in float32 so that a large image does not overflow.
    """
    x = x.detach()
    return x.sum(dtype=torch.float32 if x.dtype in (torch.float16, torch.bfloat16) else x.dtype)


def _det_3x3(K: torch.Tensor) -> torch.Tensor:
    """``det K = a . (b x c)`` of ``(B, 3, 3)`` matrices with rows ``a, b, c``, in float64."""
    K = K.detach().double()
    return (K[:, 0] * torch.linalg.cross(K[:, 1], K[:, 2], dim=-1)).sum(-1)


def check_values(
    finite: Sequence[tuple[str, torch.Tensor | None]] = (),
    intrinsics: Sequence[tuple[str, torch.Tensor]] = (),
    probe: torch.Tensor | None = None,
    probed: Sequence[tuple[str, torch.Tensor | None]] = (),
) -> None:
    """The value checks of one call behind one host synchronisation.

    Args:
        finite: ``(name, tensor)`` pairs that must hold no NaN or Inf (``None`` tensors skipped).
        intrinsics: ``(name, K)`` pairs that must be finite and invertible.
        probe: optional 0-dim tensor the caller has already computed from the ``probed``
            tensors, non-finite wherever one of them holds NaN or Inf (e.g. the sum of a product
            of them): their fast test rides on it instead of reading them again.
        probed: ``(name, tensor)`` pairs that ``probe`` covers; checked exactly on failure.

    Raises the same ``ValueError`` as :func:`check_finite` / :func:`check_intrinsics` for the
    first offending argument (``finite``, then ``probed``, then ``intrinsics``). A fast test
    decides in one synchronisation: the sum of every ``finite`` tensor, plus the probe, plus
    ``sqrt(|det K| - 1e-12)`` for every ``K`` (NaN when ``K`` is singular, non-finite when an
    entry is), must be finite. Only when it is not are the exact checks run, so a sum of finite
    values that overflows raises nothing. Skipped entirely when value checks are off.
    """
    if not value_checks_active():
        return
    items = [(n, t) for n, t in finite if t is not None]
    terms = [_finite_sum(t) for _, t in items]
    if probe is not None:  # detached: a check records nothing in autograd, in either mode
        terms.append(probe.detach())
    for _, K in intrinsics:  # NaN where |det K| < 1e-12, non-finite where an entry is
        terms.append(torch.sqrt(_det_3x3(K).abs() - _DET_MIN).sum())
    if not terms:
        return
    total = terms[0]
    for term in terms[1:]:
        total = total + term
    finite_items = (*items, *((n, t) for n, t in probed if t is not None))
    check = _Deferred(total, finite_items, tuple(intrinsics))
    if _pending is not None:
        _pending.append(check)
        return
    if not bool(torch.isfinite(total)):
        check.raise_first()


class _Deferred:
    """The value checks of one call: the fast test's 0-dim ``total`` and what to check exactly
    if it is not finite."""

    def __init__(
        self,
        total: torch.Tensor,
        finite: Sequence[tuple[str, torch.Tensor]],
        intrinsics: Sequence[tuple[str, torch.Tensor]],
    ) -> None:
        self.total, self.finite, self.intrinsics = total, finite, intrinsics

    def raise_first(self) -> None:
        """Raise the exact check's ``ValueError`` for the first offending argument, if any."""
        for n, t in self.finite:
            _raise_if_not_finite(t, n)
        for n, K in self.intrinsics:
            _raise_if_bad_intrinsics(K, n)


_pending: list[_Deferred] | None = None  # the value checks deferred by deferred_checks()


@contextlib.contextmanager
def deferred_checks() -> Iterator[None]:
    """Defer the value checks made inside the block to its end, behind one synchronisation.

    Every :func:`check_finite`, :func:`check_intrinsics`, :func:`check_pose` and
    :func:`check_values` inside the block records its fast test (a 0-dim tensor, no host read)
    instead of reading it; at the end of the block the sum of all of them is read once, and only
    if it is not finite are the exact checks run, in call order, raising the same ``ValueError``
    (naming the argument) as without the block. If the block raises, the recorded checks run
    first, and a bad input's ``ValueError`` is raised from the block's exception (a NaN input
    may have made a later operation fail). Nested blocks join the outermost one. Structural
    checks (shapes, dtypes) still run at the call.

    Returns:
        a context manager.

    Example:
        >>> from dyna_geom.warping import reproject
        >>> K, T = torch.eye(3)[None], torch.eye(4)[None]
        >>> with deferred_checks():  # the reads of both calls: one synchronisation, at the end
        ...     uv, _ = reproject(torch.ones(1, 1, 2, 3), T, K)
        ...     uv, _ = reproject(2 * torch.ones(1, 1, 2, 3), T, K)
        >>> try:
        ...     with deferred_checks():
        ...         uv, _ = reproject(torch.full((1, 1, 2, 3), float("nan")), T, K)
        ... except ValueError as e:
        ...     print(e)
        depth_tgt must be finite, got 6 non-finite value(s)
    """
    global _pending
    if _pending is not None:  # nested: the outermost block reads
        yield
        return
    _pending = []
    try:
        yield
    except BaseException as exc:
        pending, _pending = _pending, None
        try:
            for check in pending:
                check.raise_first()
        except ValueError as bad_input:
            raise bad_input from exc
        raise
    pending, _pending = _pending, None
    if not pending:
        return
    total = pending[0].total
    for check in pending[1:]:
        total = total + check.total.to(total.device)
    if bool(torch.isfinite(total)):
        return
    for check in pending:
        if not bool(torch.isfinite(check.total)):
            check.raise_first()
