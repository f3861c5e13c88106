"""Atomic file writes whose failures read as one line: :class:`WriteError`, :func:`atomic_file`.

Convention:
    - **Atomic**: the content goes to a temporary file next to the target
      (``.<name>.tmp.<pid><suffix>``, so a format chosen by the suffix, such as a video
      container, is still recognised), which is renamed over the target with ``os.replace``
      once it is complete. A reader sees the old file or the new one, never a part. A failed
      write removes its temporary file; the target is untouched.
    - **One line**: an ``OSError`` while writing (a full disk, a read-only folder, a missing
      parent that cannot be created) becomes a :class:`WriteError` whose message names the
      target file and the reason, ``cannot write runs/x/val.csv: No space left on device``;
      callers that know more (the trainer: the last good checkpoint and the command that
      resumes from it) add it with :meth:`WriteError.with_advice`. Other exceptions (a bug in
      the code producing the content) propagate unchanged after the clean-up.
    - :func:`ensure_writable_dir` checks a folder *before* the work starts (creates it and
      writes and removes a probe file), so a read-only or uncreatable location is reported
      before the first training step or the first predicted frame.

Example:
    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> atomic_write_text(d / "a.json", "{}").read_text()
    '{}'
    >>> blocker = d / "file"; _ = blocker.write_text("x")
    >>> try:
    ...     ensure_writable_dir(blocker / "sub", "--output")
    ... except WriteError as err:
    ...     print(str(err).replace(str(d), "D"))
    cannot write D/file/sub (--output): Not a directory
"""

from __future__ import annotations

import contextlib
import errno
import os
import pathlib
from collections.abc import Iterator
from typing import IO, Any

__all__ = [
    "WriteError",
    "atomic_file",
    "atomic_write_bytes",
    "atomic_write_text",
    "disk_full",
    "ensure_writable_dir",
    "temp_path",
    "write_error",
]

#: Free space (bytes) under which a failed write is blamed on a full disk.
DISK_FULL_BYTES = 1 << 20


class WriteError(OSError):
    """A file that could not be written; ``str()`` is one line naming the file and the reason.

    Args:
        path: the file (or folder) that could not be written.
        reason: why, e.g. ``"No space left on device"``.
        code: the ``errno`` (``None`` if unknown).
        advice: what to do next (appended after ``"; "``).
    """

    def __init__(
        self, path: str | os.PathLike[str], reason: str, code: int | None = None, advice: str = ""
    ) -> None:
        super().__init__(code, reason)
        self.path = pathlib.Path(path)
        self.reason = reason
        self.advice = advice

    def __str__(self) -> str:
        line = f"cannot write {self.path}: {self.reason}"
        return f"{line}; {self.advice}" if self.advice else line

    def __reduce__(self) -> Any:  # keep the extra fields when pickled (DDP gathers, workers)
        return (type(self), (self.path, self.reason, self.errno, self.advice))

    def with_advice(self, advice: str) -> WriteError:
        """The same failure with ``advice`` appended (replacing any earlier advice).

        Args:
            advice: e.g. ``"the last good checkpoint is ...; resume with: ..."``.

        Returns:
            A new :class:`WriteError`.
        """
        return WriteError(self.path, self.reason, self.errno, advice)


def write_error(path: str | os.PathLike[str], err: OSError) -> WriteError:
    """``err`` (raised while writing ``path``) as a :class:`WriteError` naming ``path``.

    Args:
        path: the target file (not the temporary file the error may name).
        err: the ``OSError``; a :class:`WriteError` is returned as it is.

    Returns:
        The one-line error.
    """
    if isinstance(err, WriteError):
        return err
    code = err.errno
    if code is not None and not err.strerror:
        reason = os.strerror(code)
    else:
        reason = err.strerror or str(err) or type(err).__name__
    return WriteError(path, reason, code)


def disk_full(folder: str | os.PathLike[str], margin: int = DISK_FULL_BYTES) -> bool:
    """True when the file system of ``folder`` has less than ``margin`` bytes free for us.

    Args:
        folder: an existing folder.
        margin: the threshold in bytes.

    Returns:
        ``False`` where the free space cannot be read.
    """
    try:
        st = os.statvfs(folder)
    except (OSError, AttributeError):  # pragma: no cover - no statvfs (Windows)
        return False
    return st.f_bavail * st.f_frsize < margin


def temp_path(path: pathlib.Path) -> pathlib.Path:
    """The temporary file of a write of ``path``: hidden, per process, same suffix."""
    return path.with_name(f".{path.stem}.tmp.{os.getpid()}{path.suffix}")


@contextlib.contextmanager
def atomic_file(
    path: str | os.PathLike[str], mode: str = "wb", *, durable: bool = False, **kwargs: Any
) -> Iterator[IO[Any]]:
    """Open a temporary file for ``path``; on a clean exit it replaces ``path`` atomically.

    Args:
        path: the target file (its parents are created).
        mode: ``"wb"`` or ``"w"`` (text; ``kwargs`` such as ``newline`` go to ``open``).
        durable: also ``fsync`` the file before the rename.

    Yields:
        The open temporary file.

    Raises:
        WriteError: an ``OSError`` while creating, writing or renaming (the temporary file is
            removed, ``path`` untouched).
    """
    path = pathlib.Path(path)
    tmp = temp_path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, mode, **kwargs) as fh:
            yield fh
            fh.flush()
            if durable:
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as err:
        _remove(tmp)
        raise write_error(path, err) from None
    except BaseException:
        _remove(tmp)
        raise


def _remove(tmp: pathlib.Path) -> None:
    with contextlib.suppress(OSError):
        tmp.unlink(missing_ok=True)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> pathlib.Path:
    """Write ``data`` to ``path`` atomically (:func:`atomic_file`). Returns the path."""
    with atomic_file(path, "wb") as fh:
        fh.write(data)
    return pathlib.Path(path)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> pathlib.Path:
    """Write ``text`` (UTF-8) to ``path`` atomically (:func:`atomic_file`). Returns the path."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def ensure_writable_dir(
    path: str | os.PathLike[str], what: str = "", *, create: bool = True
) -> pathlib.Path:
    """Prove that files can be written in the folder ``path`` (created if ``create``).

    In an existing folder a probe file is created and removed (running as root, a read-only
    *mode* does not stop writes; a read-only mount does, and is caught). With
    ``create=False`` a missing folder is not created: its nearest existing parent must be a
    folder this process may write in (``os.access``).

    Args:
        path: the folder (a run folder, an output folder).
        what: how the user named it (``"--output"``, ``"run folder"``), shown in the message.
        create: create the folder (and its parents) when missing.

    Returns:
        The folder.

    Raises:
        WriteError: the folder cannot be created or written, e.g.
            ``cannot write runs/x (run folder): Permission denied``.
    """
    path = pathlib.Path(path)
    shown = pathlib.Path(f"{path} ({what})") if what else path
    if path.exists() and not path.is_dir():
        raise WriteError(shown, os.strerror(errno.ENOTDIR), errno.ENOTDIR)
    if not create and not path.exists():
        _check_creatable(path, shown)
        return path
    probe = path / f".write_probe.{os.getpid()}"
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        _remove(probe)
        raise write_error(shown, err) from None
    return path


def _check_creatable(path: pathlib.Path, shown: pathlib.Path) -> None:
    """Raise unless the nearest existing parent of ``path`` is a folder we may write in."""
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise WriteError(shown, os.strerror(errno.ENOTDIR), errno.ENOTDIR)
    if not os.access(parent, os.W_OK | os.X_OK):
        code = errno.EROFS if _read_only_mount(parent) else errno.EACCES
        raise WriteError(shown, os.strerror(code), code)


def _read_only_mount(folder: pathlib.Path) -> bool:
    try:
        return bool(os.statvfs(folder).f_flag & os.ST_RDONLY)
    except (OSError, AttributeError):  # pragma: no cover - no statvfs (Windows)
        return False
