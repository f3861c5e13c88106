"""Run logs: CSV files (always) and TensorBoard (when ``torch.utils.tensorboard`` imports).

Convention:
    - One CSV per split (``train.csv``, ``val.csv``) with columns ``step``, ``epoch`` and then the
      scalar names in order of first appearance. A new name later in the run rewrites the file
      with the widened header (old rows get empty cells). Every row is flushed immediately.
    - ``step`` is the global step after which the row was logged (1-based).
    - On resume, :meth:`RunLogger.truncate_after` removes rows written after the checkpoint, so
      the curve continues from the checkpoint without duplicated steps.
    - Only the process that owns the logger writes (the trainer makes one on rank 0 only).

Example:
    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> log = CSVLogger(d / "train.csv")
    >>> log.log(1, 0, {"loss": 0.5})
    >>> log.log(2, 0, {"loss": 0.25, "lr": 1e-3})
    >>> print((d / "train.csv").read_text().strip())
    step,epoch,loss,lr
    1,0,0.5,
    2,0,0.25,0.001
    >>> log.truncate_after(1); log.read()
    [{'step': '1', 'epoch': '0', 'loss': '0.5', 'lr': ''}]
"""

from __future__ import annotations

import contextlib
import csv
import io
import os
import pathlib
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

from .safeio import atomic_file, write_error

__all__ = ["CSVLogger", "RunLogger", "tensorboard_available"]


def tensorboard_available() -> bool:
    """True when ``torch.utils.tensorboard.SummaryWriter`` can be imported."""
    try:
        from torch.utils.tensorboard import SummaryWriter  # noqa: F401
    except Exception:
        return False
    return True


class CSVLogger:
    """Append scalar rows to a CSV file, widening the header when new names appear."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = pathlib.Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fields: list[str] = ["step", "epoch"]
        if self.path.is_file():
            with open(self.path, newline="") as fh:
                header = next(csv.reader(fh), None)
            if header:
                self.fields = header

    def read(self) -> list[dict[str, str]]:
        """All rows as dicts of strings."""
        if not self.path.is_file():
            return []
        with open(self.path, newline="") as fh:
            return list(csv.DictReader(fh))

    def _rewrite(self, rows: list[dict[str, Any]]) -> None:
        with atomic_file(self.path, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=self.fields, restval="")
            writer.writeheader()
            writer.writerows(rows)

    def log(self, step: int, epoch: int, scalars: Mapping[str, float]) -> None:
        """Append one row."""
        new = [k for k in scalars if k not in self.fields]
        if new:
            rows = self.read()
            self.fields = self.fields + new
            self._rewrite(rows)
        row: dict[str, Any] = {"step": int(step), "epoch": int(epoch)}
        row.update({k: _fmt(v) for k, v in scalars.items()})
        self._append(row)

    def _append(self, row: Mapping[str, Any]) -> None:
        """Append ``row`` (and the header to an empty file) in one unbuffered write; a failed
        write is cut off again, so the file never ends in a partial row, and raised as a
        one-line :class:`~dyna_geom.engine.safeio.WriteError`."""
        text = io.StringIO(newline="")
        writer = csv.DictWriter(text, fieldnames=self.fields, restval="")
        size = self.path.stat().st_size if self.path.is_file() else 0
        if size == 0:
            writer.writeheader()
        writer.writerow(row)
        data = text.getvalue().encode("utf-8")
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        except OSError as err:
            raise write_error(self.path, err) from None
        try:
            view = memoryview(data)
            while view:
                view = view[_write_fd(fd, view) :]
        except OSError as err:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, size)
            raise write_error(self.path, err) from None
        finally:
            os.close(fd)

    def truncate_after(self, step: int) -> None:
        """Drop rows whose step is greater than ``step``."""
        if not self.path.is_file():
            return
        rows = [r for r in self.read() if r.get("step") and int(r["step"]) <= step]
        self._rewrite(rows)


def _write_fd(fd: int, data: memoryview) -> int:
    """``os.write`` (a seam for the failing-write tests). Returns the bytes written."""
    return os.write(fd, data)


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, np.generic):
        return repr(v.item())
    return v


class RunLogger:
    """CSV per split plus TensorBoard scalars and images (if available and enabled).

    Args:
        run_dir: the run folder (``train.csv``, ``val.csv``, ``tb/``).
        tensorboard: try to open a ``SummaryWriter`` in ``run_dir/tb``.
        purge_step: on resume, the checkpoint's step: CSV rows and TensorBoard events after it
            are dropped.
    """

    def __init__(
        self,
        run_dir: str | os.PathLike[str],
        *,
        tensorboard: bool = True,
        purge_step: int | None = None,
    ) -> None:
        self.run_dir = pathlib.Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._csv: dict[str, CSVLogger] = {}
        self._tb: Any = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self._tb = SummaryWriter(
                    str(self.run_dir / "tb"),
                    purge_step=None if purge_step is None else purge_step + 1,
                )
            except Exception:
                self._tb = None
        if purge_step is not None:
            for path in self.run_dir.glob("*.csv"):
                CSVLogger(path).truncate_after(purge_step)

    @property
    def has_tensorboard(self) -> bool:
        """True when TensorBoard events are being written."""
        return self._tb is not None

    def csv(self, split: str) -> CSVLogger:
        """The CSV logger of ``split`` (created on first use)."""
        if split not in self._csv:
            self._csv[split] = CSVLogger(self.run_dir / f"{split}.csv")
        return self._csv[split]

    def log(self, split: str, step: int, epoch: int, scalars: Mapping[str, float]) -> None:
        """Write scalars for ``split`` at ``step``."""
        self.csv(split).log(step, epoch, scalars)
        if self._tb is not None:
            with self._tb_writes():
                for k, v in scalars.items():
                    self._tb.add_scalar(f"{split}/{k}", float(v), step)

    def log_image(self, tag: str, step: int, image_rgb: np.ndarray) -> None:
        """Send an ``(H, W, 3)`` uint8 RGB picture to TensorBoard (CSV-only runs ignore it)."""
        if self._tb is not None:
            with self._tb_writes():
                self._tb.add_image(tag, image_rgb, step, dataformats="HWC")

    @contextlib.contextmanager
    def _tb_writes(self) -> Iterator[None]:
        """TensorBoard's writer thread re-raises its ``OSError`` (a full disk) in the next
        call: as a one-line :class:`~dyna_geom.engine.safeio.WriteError` naming ``tb/``."""
        try:
            yield
        except OSError as err:
            raise write_error(self.run_dir / "tb", err) from None

    def close(self) -> None:
        """Flush and close TensorBoard.

        Raises:
            WriteError: the last events could not be written.
        """
        if self._tb is not None:
            tb, self._tb = self._tb, None
            with self._tb_writes():
                tb.flush()
                tb.close()
