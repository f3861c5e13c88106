"""One run folder, one training: the lock file ``run_dir/train.lock``.

Convention:
    - The lock is a small JSON file ``{"pid", "host", "started"}`` created with ``O_EXCL`` by
      the process that trains into the folder (rank 0 under torchrun) and removed when it
      ends, normally or with an error.
    - A second process that finds a lock refuses with a one-line :class:`RunLockedError`
      naming the holder (pid and host) — unless the holder is gone: a lock of this host whose
      pid no longer runs (a killed training) is taken over. A lock of another host cannot be
      checked and is respected; the message says to remove the file if that process is gone.
    - Re-entrant within a process: a lock this process already holds is used as it is (the
      command line takes it before its first evaluation, the trainer again in ``fit``); only
      the outermost holder removes it.

Example:
    >>> import tempfile
    >>> d = tempfile.mkdtemp()
    >>> with run_lock(d) as lock:
    ...     lock.path.name, read_lock(d)["pid"] == os.getpid()
    ('train.lock', True)
    >>> read_lock(d) is None  # released
    True
"""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import socket
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from .safeio import write_error

__all__ = ["LOCK_FILE", "RunLock", "RunLockedError", "check_run_lock", "read_lock", "run_lock"]

LOCK_FILE = "train.lock"


class RunLockedError(RuntimeError):
    """The run folder is held by another live training (one line naming it)."""


@dataclass
class RunLock:
    """A held lock: its file and whether this context created it (and removes it)."""

    path: pathlib.Path
    owned: bool


def read_lock(run_dir: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The lock file's content, or ``None`` when there is none (an unreadable lock: ``{}``).

    Args:
        run_dir: the run folder.

    Returns:
        ``{"pid", "host", "started"}``, ``{}`` for a damaged file, or ``None``.
    """
    path = pathlib.Path(run_dir) / LOCK_FILE
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by another user
        return True
    return True


def _holder_alive(info: dict[str, Any]) -> bool:
    """Whether the lock's holder may still run (another host's holder: assumed so)."""
    pid = info.get("pid")
    if not isinstance(pid, int):
        return False  # a damaged lock file holds nobody
    if info.get("host") != socket.gethostname():
        return True
    return _pid_alive(pid)


def _refusal(run_dir: pathlib.Path, info: dict[str, Any]) -> RunLockedError:
    host, pid = info.get("host", "?"), info.get("pid", "?")
    since = info.get("started", "?")
    remote = (
        "" if host == socket.gethostname() else f"; if it is gone, remove {run_dir / LOCK_FILE}"
    )
    return RunLockedError(
        f"run folder {run_dir} is in use by another training (pid {pid} on host {host}, "
        f"since {since}); wait for it to end, stop it, or use another --run-dir{remote}"
    )


def check_run_lock(run_dir: str | os.PathLike[str]) -> None:
    """Refuse early, without writing anything, when another live training holds ``run_dir``.

    Args:
        run_dir: the run folder (need not exist).

    Raises:
        RunLockedError: naming the holder's pid and host.
    """
    run_dir = pathlib.Path(run_dir)
    info = read_lock(run_dir)
    if info and info.get("pid") != os.getpid() and _holder_alive(info):
        raise _refusal(run_dir, info)


def _create(path: pathlib.Path) -> bool:
    """Create the lock file with ``O_EXCL``; False if it exists."""
    info = {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "started": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        return False
    with os.fdopen(fd, "w") as fh:
        fh.write(json.dumps(info))
    return True


def acquire(run_dir: str | os.PathLike[str]) -> RunLock:
    """Take the lock of ``run_dir`` (created if needed); see the module docstring.

    Args:
        run_dir: the run folder.

    Returns:
        The :class:`RunLock`; ``owned`` is False when this process held it already.

    Raises:
        RunLockedError: another live process holds it.
        WriteError: the lock file cannot be written.
    """
    run_dir = pathlib.Path(run_dir)
    path = run_dir / LOCK_FILE
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        for _ in range(3):  # a stale lock removed between two tries: try again
            if _create(path):
                return RunLock(path, owned=True)
            info = read_lock(run_dir)
            if info is None:
                continue
            if info.get("pid") == os.getpid() and info.get("host") == socket.gethostname():
                return RunLock(path, owned=False)
            if _holder_alive(info):
                raise _refusal(run_dir, info)
            path.unlink(missing_ok=True)  # a killed training's lock: take it over
    except OSError as err:
        raise write_error(path, err) from None
    raise _refusal(run_dir, read_lock(run_dir) or {})


def release(lock: RunLock) -> None:
    """Remove the lock file if ``lock`` created it and it is still this process's."""
    if not lock.owned:
        return
    info = read_lock(lock.path.parent)
    if info is not None and info.get("pid") == os.getpid():
        with contextlib.suppress(OSError):
            lock.path.unlink()


@contextlib.contextmanager
def run_lock(run_dir: str | os.PathLike[str], enabled: bool = True) -> Iterator[RunLock | None]:
    """Hold the lock of ``run_dir`` for the ``with`` block (released on any exit).

    Args:
        run_dir: the run folder.
        enabled: ``False`` (ranks other than 0) holds nothing and yields ``None``.

    Yields:
        The :class:`RunLock`, or ``None``.
    """
    if not enabled:
        yield None
        return
    lock = acquire(run_dir)
    try:
        yield lock
    finally:
        release(lock)
