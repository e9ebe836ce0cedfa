"""glibc malloc settings for processes that allocate and free many multi-MB arrays (decoded point maps).

With glibc's defaults a freed multi-MB block is often handed back to the kernel (unmapped, or trimmed off the
heap top) and the next map of the same size faults in fresh zeroed pages: a third of the kernel time of the
cross-chunk stages at 518x518. These settings keep such blocks in the heap for reuse, in at most ``ARENA_MAX``
malloc arenas: with one arena per busy thread (glibc's default, up to 8 per core) a stage's new decode threads
could not reuse what the previous stage's threads had freed. The cost is that freed memory up to
``TRIM_THRESHOLD`` may stay resident per arena.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

MMAP_THRESHOLD = 32 << 20
"""Blocks below this come from the heap, not from their own mapping (a 640x480 float32 map is 3.7 MB). glibc
before 2.35 refuses more than 32 MB on 64-bit systems, and a refused threshold with the other two settings
applied would map every large block anew."""
TRIM_THRESHOLD = 256 << 20
"""Free memory at the heap top is returned to the kernel only beyond this."""
TOP_PAD = 64 << 20
"""Extra heap grown at a time."""
ARENA_MAX = 2
"""Malloc arenas the threads share (the main heap and one more): the cross-chunk stages at 518x518 fault in 40 %
fewer pages and peak 30 % lower with two than with glibc's default (docs/benchmarks.md)."""

_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD, _M_ARENA_MAX = -1, -2, -3, -8  # glibc's mallopt (malloc.h)


def environ() -> dict[str, str]:
    """The same settings as glibc environment variables, for child processes (Dask workers)."""
    return {"MALLOC_MMAP_THRESHOLD_": str(MMAP_THRESHOLD), "MALLOC_TRIM_THRESHOLD_": str(TRIM_THRESHOLD),
            "MALLOC_TOP_PAD_": str(TOP_PAD), "MALLOC_ARENA_MAX": str(ARENA_MAX)}


def user_settings() -> bool:
    """Whether the user chose malloc settings themselves: any of :func:`environ`'s variables, or glibc malloc
    tunables (theirs win)."""
    return any(k in os.environ for k in environ()) or "glibc.malloc." in os.environ.get("GLIBC_TUNABLES", "")


def tune() -> bool:
    """Apply the settings to this process; False where the user chose their own (:func:`user_settings`), the C
    library is not glibc or it refuses a value (nothing is changed then, or only the settings before it)."""
    if user_settings():
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None)
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):  # no libc to load (Windows), no mallopt (macOS)
        return False
    # the mmap threshold first: setting the trim threshold turns the adaptive mmap threshold off, and without a
    # fixed one each large block would get its own mapping (what Dask's nanny default did to predict, 1.7x slower)
    return all(mallopt(param, value) == 1 for param, value in
               ((_M_MMAP_THRESHOLD, MMAP_THRESHOLD), (_M_TRIM_THRESHOLD, TRIM_THRESHOLD), (_M_TOP_PAD, TOP_PAD),
                (_M_ARENA_MAX, ARENA_MAX)))
