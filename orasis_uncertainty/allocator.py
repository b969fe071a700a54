"""Keeping freed memory of large temporaries in the process (glibc ``mallopt``).

The store's dense solves allocate and free temporaries of one to a few megabytes each (at
100 beacons the 456 x 456 information matrix, its factorization, the covariance columns).
By default glibc serves such blocks with ``mmap`` or gives the top of its heap back to the
system when they are freed, so the next allocation of the same size starts on fresh pages and
pays a page fault per 4 KiB page on first touch: on a virtual machine that made one
456 x 456 assembly several times slower (0.45 against 4.4 ms for a bincount into a
fresh matrix). :func:`retain_freed_memory` raises the two thresholds, so such blocks come from
the heap and freed ones stay there for the next solve; the process keeps its peak heap
instead of returning it (tens of megabytes for the store sizes of docs/node.md).

Entry points that run the store at message rate call it first (the ``estimator`` node, the
node benchmark's in-process part). A choice the user made wins: when ``MALLOC_MMAP_THRESHOLD_``
or ``MALLOC_TRIM_THRESHOLD_`` is set (glibc's own variables), nothing is changed. Not glibc
(musl, macOS): a no-op.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

__all__ = ["MMAP_THRESHOLD", "TRIM_THRESHOLD", "USER_VARIABLES", "retain_freed_memory"]

#: Blocks up to this size [bytes] come from the heap (glibc's largest allowed value on
#: 64-bit: 32 MiB, the covariance of about 680 frames in 2D).
MMAP_THRESHOLD = 32 * 1024 * 1024
#: Free memory at the top of the heap kept up to this size [bytes] before it is returned.
TRIM_THRESHOLD = 256 * 1024 * 1024
#: glibc's variables for the same thresholds; any of them set means hands off.
USER_VARIABLES = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")

_M_TRIM_THRESHOLD = -1  # glibc malloc.h
_M_MMAP_THRESHOLD = -3


def retain_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds to :data:`MMAP_THRESHOLD` and
    :data:`TRIM_THRESHOLD` for the rest of the process. Returns whether both were set (False:
    the user set one of :data:`USER_VARIABLES`, or the C library is not glibc)."""
    if any(os.environ.get(name) for name in USER_VARIABLES):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # no C library by that name, or no mallopt (not glibc)
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
        mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD)
    )
