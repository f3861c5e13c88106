"""Host memory: let the C allocator keep freed tensor memory for reuse (CPU training).

PyTorch's CPU tensors come from the C library's ``malloc``. glibc serves every block above its
mmap threshold (128 KiB at first, raised dynamically up to 32 MiB) with a fresh ``mmap`` and
returns it to the system on ``free``, and gives back the top of its heap beyond the trim
threshold: every training step then maps its large temporaries anew, and the kernel zeroes
each page on first touch (page faults, system time, cold caches). :func:`keep_freed_host_memory`
sets both thresholds once (``mallopt``), after which freed blocks up to 32 MiB stay in the heap
and the next step reuses them. Values are untouched; only where the bytes come from changes.
See docs/training.md, "Step time: the float32 step, lever by lever".

Convention:
    A process-wide setting of glibc's allocator; a no-op returning ``False`` elsewhere (another
    C library, macOS, Windows). The resident memory then stays near the step's peak between
    steps instead of shrinking after each.
"""

from __future__ import annotations

import ctypes
import platform
import sys

__all__ = ["keep_freed_host_memory", "MMAP_THRESHOLD", "TRIM_THRESHOLD"]

#: glibc's ``mallopt`` parameters (``malloc.h``).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3

#: The largest mmap threshold glibc accepts on 64-bit systems (``DEFAULT_MMAP_THRESHOLD_MAX``).
MMAP_THRESHOLD = 32 * 1024 * 1024
#: Free memory at the top of the heap kept rather than returned to the system.
TRIM_THRESHOLD = 1024 * 1024 * 1024


def keep_freed_host_memory(
    mmap_threshold: int = MMAP_THRESHOLD, trim_threshold: int = TRIM_THRESHOLD
) -> bool:
    """Make glibc's ``malloc`` keep freed blocks for reuse instead of unmapping them.

    Args:
        mmap_threshold: blocks up to this size (bytes, at most 32 MiB) come from the heap.
        trim_threshold: free bytes at the top of the heap that are kept.

    Returns:
        ``True`` if both settings took effect (Linux with glibc), else ``False``.

    Example:
        >>> keep_freed_host_memory() in (True, False)
        True
    """
    if sys.platform != "linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    ok_mmap = mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold)) == 1
    ok_trim = mallopt(_M_TRIM_THRESHOLD, int(trim_threshold)) == 1
    return ok_mmap and ok_trim
