"""Atomic, verified checkpoints and the RNG state that makes a resumed run continue exactly.

A checkpoint is a ``dict`` (model, optimiser and scheduler state dicts, ``epoch``, ``step``,
``batch_in_epoch``, per-rank RNG states, sampler state, config, and a ``meta`` block). It is
written atomically and read back only if it is complete and was written for the same preset.

Convention:
    - **File format**: exactly what ``torch.save`` writes (a zip archive with a CRC-32 per
      member), so ``torch.load("final.pt")`` works anywhere. :func:`load_checkpoint` first
      verifies the archive: a truncated file (no end-of-archive record), a flipped byte in any
      member (CRC mismatch — plain ``torch.load`` would silently return the damaged tensor), or
      a file that is not a torch archive is refused with a :class:`CheckpointError` naming the
      path.
    - **Atomic write**: the payload goes to a temporary file in the same directory, is flushed
      and ``fsync``-ed, and is renamed over the target with ``os.replace``; the directory is
      then ``fsync``-ed. At every instant ``latest.pt`` is either the old complete checkpoint or
      the new complete one. With ``keep_previous=True`` the old one is first hard-linked (or
      copied) to ``previous.pt``. A failed write removes its temporary file; temporary files of
      writers that were killed (their pid no longer exists) are removed by the next save.
    - **Refusal**: ``load_checkpoint(path, expected={"preset": "smoke", ...})`` compares each
      expected key with ``state["meta"]`` and raises on the first difference.
    - **Safe loading**: ``weights_only=True`` by default (plain containers, numbers, strings and
      tensors only); :func:`capture_rng_state` stores RNG states in exactly those types.

Example:
    >>> import tempfile, torch
    >>> d = tempfile.mkdtemp()
    >>> p = save_checkpoint(f"{d}/latest.pt", {"meta": {"preset": "smoke"}, "w": torch.ones(2)})
    >>> load_checkpoint(p, expected={"preset": "smoke"})["w"]
    tensor([1., 1.])
    >>> load_checkpoint(p, expected={"preset": "paper"})  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    dyna_geom.engine.checkpoint.CheckpointError: checkpoint .../latest.pt was written for preset 'smoke', not 'paper'; ...
"""

from __future__ import annotations

import contextlib
import errno
import os
import pathlib
import random
import shutil
import zipfile
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np
import torch

from .safeio import WriteError, disk_full, write_error

__all__ = [
    "CheckpointError",
    "WriteError",
    "CHECKPOINT_DIR",
    "LATEST",
    "PREVIOUS",
    "save_checkpoint",
    "keep_copy",
    "load_checkpoint",
    "resolve_checkpoint",
    "capture_rng_state",
    "restore_rng_state",
]

CHECKPOINT_DIR = "checkpoints"
LATEST = "latest.pt"
PREVIOUS = "previous.pt"


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, incomplete, corrupt, or written for another run setup."""


class _FileWriter:
    """File-like sink for ``torch.save`` that writes through :func:`_write_bytes`.

    ``torch.save`` turns an exception of ``write`` into a ``RuntimeError`` that names neither
    the file nor the cause (``[enforce fail at inline_container.cc] . unexpected pos ...``);
    the original ``OSError`` is kept in :attr:`error` so that the caller can report it.
    """

    def __init__(self, fh: Any) -> None:
        self.fh = fh
        self.error: OSError | None = None

    def write(self, data: bytes) -> int:
        view = memoryview(data)
        try:
            _write_bytes(self.fh, view)
        except OSError as err:
            self.error = err
            raise
        return view.nbytes

    def flush(self) -> None:
        self.fh.flush()


@contextlib.contextmanager
def _crc32_on() -> Iterator[None]:
    """Make sure torch writes real CRC-32s (``torch.utils.serialization.config``, torch >= 2.6)."""
    try:
        from torch.utils.serialization import config as ser_config

        save_cfg = ser_config.save
        old = save_cfg.compute_crc32
    except (ImportError, AttributeError):
        yield
        return
    save_cfg.compute_crc32 = True
    try:
        yield
    finally:
        save_cfg.compute_crc32 = old


def _write_bytes(fh: Any, data: memoryview) -> None:
    """Write one chunk (a seam for the interrupted-write tests)."""
    fh.write(data)


def _fsync_dir(directory: pathlib.Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # pragma: no cover - e.g. Windows
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def save_checkpoint(
    path: str | os.PathLike[str], state: Mapping[str, Any], *, keep_previous: bool = False
) -> pathlib.Path:
    """Write ``state`` to ``path`` atomically (temp file, flush, fsync, ``os.replace``).

    Args:
        path: target file, e.g. ``run_dir/checkpoints/latest.pt`` (parents are created).
        state: anything ``torch.save`` accepts; a ``"meta"`` dict is recommended
            (``preset``, ``config_fingerprint``) so :func:`load_checkpoint` can refuse mismatches.
        keep_previous: keep the checkpoint being replaced as ``previous.pt`` next to ``path``.

    Returns:
        The path written.

    Raises:
        WriteError: the file could not be written (a full disk, a read-only folder, ...): one
            line naming ``path`` and the reason; ``path`` (and ``previous.pt``) are untouched.
            A full disk is recognised also where ``torch.save`` hides the ``OSError`` in a
            ``RuntimeError``.
    """
    path = pathlib.Path(path)
    tmp = path.with_name(f".{path.name}.tmp.{os.getpid()}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        _remove_stale_temps(path)
        with open(tmp, "wb") as fh, _crc32_on():
            _torch_save(state, fh, path)
            fh.flush()
            os.fsync(fh.fileno())
        if keep_previous and path.exists():
            keep_copy(path, path.with_name(PREVIOUS))
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except OSError as err:
        _unlink_quietly(tmp)
        raise write_error(path, err) from None
    except BaseException:
        _unlink_quietly(tmp)
        raise
    return path


def _unlink_quietly(tmp: pathlib.Path) -> None:
    with contextlib.suppress(OSError):
        tmp.unlink(missing_ok=True)


def _torch_save(state: Mapping[str, Any], fh: Any, path: pathlib.Path) -> None:
    """``torch.save(state)`` into ``fh``; a write failure is raised as an ``OSError``.

    Raises:
        OSError: the writer's own error, or ``ENOSPC`` when torch reports a short write
            (``unexpected pos``) and the disk of ``path`` is full.
    """
    writer = _FileWriter(fh)
    try:
        torch.save(dict(state), writer)  # type: ignore[arg-type]
    except RuntimeError as err:
        if writer.error is not None:
            raise writer.error from None
        if disk_full(path.parent):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC)) from None
        if "unexpected pos" in str(err):
            first = str(err).splitlines()[0]
            raise OSError(errno.EIO, f"torch.save could not write the file ({first})") from None
        raise


def _remove_stale_temps(path: pathlib.Path) -> None:
    """Delete temporary files left by writers of ``path`` that died mid-write (pid gone)."""
    for tmp in path.parent.glob(f".{path.name}.tmp.*"):
        try:
            pid = int(tmp.name.rsplit(".", 1)[1])
        except ValueError:
            continue
        if pid == os.getpid():
            continue
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass


def keep_copy(src: pathlib.Path, dst: pathlib.Path) -> None:
    """Atomically make ``dst`` a complete copy of ``src``: a hard link where the file system
    allows one (no extra disk space), else a byte copy; ``src`` is left untouched.

    Args:
        src: an existing file, e.g. ``run_dir/checkpoints/latest.pt``.
        dst: the copy, e.g. ``run_dir/checkpoints/step_0000500.pt`` (replaced if it exists).

    Raises:
        WriteError: the copy could not be made: one line naming ``dst`` and the reason.

    Example:
        >>> import pathlib, tempfile
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> _ = (d / "latest.pt").write_bytes(b"x")
        >>> keep_copy(d / "latest.pt", d / "step_0000001.pt")
        >>> (d / "step_0000001.pt").read_bytes()
        b'x'
    """
    tmp = dst.with_name(f".{dst.name}.tmp.{os.getpid()}")
    try:
        tmp.unlink(missing_ok=True)
        try:
            os.link(src, tmp)
        except OSError:
            shutil.copy2(src, tmp)
        os.replace(tmp, dst)
    except OSError as err:
        _unlink_quietly(tmp)
        raise write_error(dst, err) from None


def load_checkpoint(
    path: str | os.PathLike[str],
    expected: Mapping[str, Any] | None = None,
    *,
    map_location: str | torch.device | None = "cpu",
    weights_only: bool = True,
) -> dict[str, Any]:
    """Read and verify a checkpoint written by :func:`save_checkpoint`.

    Args:
        path: the checkpoint file.
        expected: ``meta`` entries that must match, e.g. ``{"preset": "smoke",
            "config_fingerprint": "..."}``; ``None`` checks integrity only.
        map_location: passed to ``torch.load``.
        weights_only: passed to ``torch.load`` (safe unpickling of plain data and tensors).

    Returns:
        The saved ``dict``.

    Raises:
        CheckpointError: missing file, not a checkpoint, truncated or corrupt payload, or an
            ``expected`` entry that differs. The message names the path.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    _verify_archive(path)
    try:
        state = torch.load(path, map_location=map_location, weights_only=weights_only)
    except Exception as err:
        if "PytorchStreamReader" in str(err):  # damage outside the members (zip directory)
            raise CheckpointError(
                f"checkpoint {path} is corrupt: {str(err).splitlines()[0]}"
            ) from None
        # the archive is intact: a pickling-policy problem, not corruption
        lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
        detail = [ln for ln in lines if "Unsupported global" in ln]
        first = (detail or lines or [type(err).__name__])[0]
        raise CheckpointError(
            f"cannot unpickle checkpoint {path} (weights_only={weights_only}): {first}"
        ) from err
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint {path} holds a {type(state).__name__}, not a dict")
    if expected:
        if not isinstance(state.get("meta"), dict):
            raise CheckpointError(f"{path} is not a dyna_geom checkpoint (it has no 'meta' entry)")
        meta = state["meta"]
        for key, want in expected.items():
            got = meta.get(key, "<not recorded>")
            if got != want:
                hint = (
                    "pass the matching preset, or start a new run folder"
                    if key == "preset"
                    else "resume with the configuration it was written with, or start a new run folder"
                )
                noun = "for preset" if key == "preset" else f"with {key}"
                raise CheckpointError(
                    f"checkpoint {path} was written {noun} {got!r}, not {want!r}; {hint}"
                )
    return state


def _verify_archive(path: pathlib.Path) -> None:
    """Raise unless ``path`` is a complete torch zip archive whose members match their CRC-32."""
    try:
        is_zip = zipfile.is_zipfile(path)
    except Exception:  # noqa: BLE001 - any failure to parse the end record
        is_zip = False
    if not is_zip:
        raise CheckpointError(
            f"{path} is not a dyna_geom checkpoint (not a torch zip archive); it may be "
            "truncated or written by another tool"
        )
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except Exception as err:  # noqa: BLE001 - damaged headers fail in many ways
        first = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise CheckpointError(f"checkpoint {path} is corrupt or truncated: {first}") from None
    if bad is not None:
        raise CheckpointError(f"checkpoint {path} is corrupt: CRC-32 mismatch in member {bad!r}")


def resolve_checkpoint(
    spec: str | os.PathLike[str], run_dir: str | os.PathLike[str]
) -> pathlib.Path:
    """Turn a ``--resume`` argument into an existing checkpoint file.

    Args:
        spec: ``"latest"`` (``run_dir/checkpoints/latest.pt``), a run folder, a checkpoint folder,
            or a file path.
        run_dir: the run folder used for ``"latest"``.

    Raises:
        CheckpointError: nothing to resume from (one line naming where it looked).
    """
    run_dir = pathlib.Path(run_dir)
    if str(spec) == "latest":
        candidate = run_dir / CHECKPOINT_DIR / LATEST
        if not candidate.is_file():
            raise CheckpointError(f"no checkpoint to resume: {candidate} does not exist")
        return candidate
    path = pathlib.Path(spec)
    for candidate in (path, path / CHECKPOINT_DIR / LATEST, path / LATEST):
        if candidate.is_file():
            return candidate
    raise CheckpointError(f"checkpoint not found: {path}")


# --------------------------------------------------------------------------- RNG


def capture_rng_state() -> dict[str, Any]:
    """The torch (CPU and every CUDA device), numpy and python RNG states, as plain data.

    Everything is a tensor, list, int, float, str or None, so it loads with ``weights_only``.
    """
    np_state: Any = np.random.get_state()
    py_state = random.getstate()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "name": str(np_state[0]),
            "keys": torch.from_numpy(np.asarray(np_state[1], dtype=np.int64)),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "cached_gaussian": float(np_state[4]),
        },
        "python": {
            "version": py_state[0],
            "internal": list(py_state[1]),
            "gauss_next": py_state[2],
        },
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }
    return state


def restore_rng_state(state: Mapping[str, Any]) -> None:
    """Inverse of :func:`capture_rng_state` (CUDA states restored where devices exist)."""
    torch.set_rng_state(state["torch"].cpu())
    np_state = state["numpy"]
    np.random.set_state(
        (
            np_state["name"],
            np_state["keys"].numpy().astype(np.uint32),
            np_state["pos"],
            np_state["has_gauss"],
            np_state["cached_gaussian"],
        )
    )
    py_state = state["python"]
    random.setstate((py_state["version"], tuple(py_state["internal"]), py_state["gauss_next"]))
    cuda = state.get("cuda") or []
    if cuda and torch.cuda.is_available():
        count = min(len(cuda), torch.cuda.device_count())
        for i in range(count):
            torch.cuda.set_rng_state(cuda[i].cpu(), i)
