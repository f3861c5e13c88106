"""SIGTERM and Ctrl-C (SIGINT) as a clean stop: :func:`stop_signals`, :class:`StopRequested`.

Convention:
    - Inside ``with stop_signals(defer=True)`` the first SIGTERM or SIGINT is only *recorded*
      (:func:`pending_stop`); the code polls it at safe points (the trainer: after each step,
      each epoch's end and the last validation), writes what it needs (a checkpoint) and
      raises :class:`StopRequested` itself. A second signal raises at once.
    - Inside ``with stop_signals(defer=False)`` a signal raises :class:`StopRequested` at once
      (where an interrupted write loses nothing: the writes are atomic).
    - Blocks nest; leaving a deferring block for a non-deferring one (or none) with a signal
      still pending raises it, so a signal is never lost.
    - :class:`StopRequested` derives from ``BaseException`` (like ``KeyboardInterrupt``), so a
      task's ``except Exception`` does not swallow it; its :attr:`~StopRequested.exit_code` is
      the shell's ``128 + signal``: 130 for SIGINT, 143 for SIGTERM.
    - Handlers can only be installed in the main thread; elsewhere the blocks do nothing.

Example:
    >>> import os, signal
    >>> with stop_signals(defer=True):
    ...     os.kill(os.getpid(), signal.SIGTERM)
    ...     pending_stop() == signal.SIGTERM
    ...     clear_pending()
    True
"""

from __future__ import annotations

import signal
import threading
from types import FrameType
from typing import Any

__all__ = [
    "STOP_SIGNALS",
    "StopRequested",
    "clear_pending",
    "pending_stop",
    "signal_name",
    "stop_signals",
]

STOP_SIGNALS: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM)


class StopRequested(BaseException):
    """A run stopped by a signal; ``str()`` is the one line that says where and what next.

    Args:
        signum: the signal number.
        message: the line to show (default: ``"stopped by SIGTERM"``).
    """

    def __init__(self, signum: int, message: str = "") -> None:
        super().__init__(message or f"stopped by {signal_name(signum)}")
        self.signum = int(signum)
        self.message = message

    @property
    def exit_code(self) -> int:
        """``128 + signum`` (130 for SIGINT, 143 for SIGTERM)."""
        return 128 + self.signum

    @property
    def name(self) -> str:
        """``"SIGTERM"``, ``"SIGINT"``."""
        return signal_name(self.signum)


def signal_name(signum: int) -> str:
    """``"SIGTERM"`` for 15 (the number itself for an unknown signal)."""
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


class _State:
    pending: int | None = None
    defer: bool = False


def pending_stop() -> int | None:
    """The signal recorded by a deferring :func:`stop_signals` block, or ``None``."""
    return _State.pending


def clear_pending() -> None:
    """Forget the recorded signal (the caller is acting on it)."""
    _State.pending = None


def _handler(signum: int, frame: FrameType | None) -> None:
    if _State.defer and _State.pending is None:
        _State.pending = signum
        return
    _State.pending = None
    raise StopRequested(signum)


class stop_signals:  # noqa: N801 - used like a function: ``with stop_signals(defer=True):``
    """Handle SIGTERM and SIGINT for the ``with`` block (module docstring).

    Args:
        defer: record the first signal instead of raising at once.
    """

    def __init__(self, defer: bool) -> None:
        self.defer = defer
        self._previous: dict[int, Any] = {}
        self._previous_defer = False
        self._active = False

    def __enter__(self) -> stop_signals:
        if threading.current_thread() is not threading.main_thread():
            return self
        self._active = True
        self._previous_defer = _State.defer
        for sig in STOP_SIGNALS:
            self._previous[sig] = signal.getsignal(sig)
            signal.signal(sig, _handler)
        _State.defer = self.defer
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if not self._active:
            return
        self._active = False
        _State.defer = self._previous_defer
        outer_is_ours = all(self._previous[sig] is _handler for sig in STOP_SIGNALS)
        for sig in STOP_SIGNALS:
            signal.signal(sig, self._previous[sig])
        pending = _State.pending
        if pending is not None and exc_type is None and not (outer_is_ours and _State.defer):
            _State.pending = None
            raise StopRequested(pending)
