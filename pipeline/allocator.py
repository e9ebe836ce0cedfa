"""glibc malloc settings for processes that allocate and free many multi-MB arrays (decoded point maps).

With glibc's defaults a freed multi-MB block is often handed back to the kernel (unmapped, or trimmed off the
heap top) and the next map of the same size faults in fresh zeroed pages: a third of the kernel time of the
cross-chunk stages at 518x518. These settings keep such blocks in the heap for reuse. The cost is that up to
``TRIM_THRESHOLD`` of freed memory may stay resident in a process.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

MMAP_THRESHOLD = 64 << 20
"""Blocks below this come from the heap, not from their own mapping (a 640x480 float32 map is 3.7 MB)."""
TRIM_THRESHOLD = 256 << 20
"""Free memory at the heap top is returned to the kernel only beyond this."""
TOP_PAD = 64 << 20
"""Extra heap grown at a time."""

_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3  # glibc's mallopt parameters (malloc.h)


def environ() -> dict[str, str]:
    """The same settings as glibc environment variables, for child processes (Dask workers)."""
    return {"MALLOC_MMAP_THRESHOLD_": str(MMAP_THRESHOLD), "MALLOC_TRIM_THRESHOLD_": str(TRIM_THRESHOLD),
            "MALLOC_TOP_PAD_": str(TOP_PAD)}


def tune() -> bool:
    """Apply the settings to this process; False where the C library is not glibc (nothing changes) or the
    user set any MALLOC_*_ variable (theirs win)."""
    if any(k in os.environ for k in environ()):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    # the mmap threshold first: setting the trim threshold turns the adaptive mmap threshold off, and without a
    # fixed one each large block would get its own mapping (what Dask's nanny default did to predict, 1.7x slower)
    return all(mallopt(param, value) == 1 for param, value in
               ((_M_MMAP_THRESHOLD, MMAP_THRESHOLD), (_M_TRIM_THRESHOLD, TRIM_THRESHOLD), (_M_TOP_PAD, TOP_PAD)))
