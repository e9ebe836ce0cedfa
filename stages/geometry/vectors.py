"""Vector helpers for hot loops over whole maps (pure compute).

Ufuncs only, never BLAS: multithreaded OpenBLAS on (N, 3) x (3,) products is barely faster when the machine is
idle and 5-10x slower when other processes hold the cores (measured on 2 CPUs); einsum over a length-3 axis is
about 3x slower than the column adds below.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def sq_norms(d: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """(N,) squared norms of (..., 3) vectors ``d``, N = d.size // 3, computed in place on ``d`` (into ``out``
    when given, an (N,) array of d's dtype)."""
    d = d.reshape(-1, 3)
    np.multiply(d, d, out=d)
    s = np.add(d[:, 0], d[:, 1], out=out)
    s += d[:, 2]
    return s


def norms(x: np.ndarray) -> np.ndarray:
    """(...,) Euclidean norms of (..., 3) vectors, the bits of ``np.linalg.norm(x, axis=-1)`` (the same products
    added in the same order) in a fifth of its time: a reduction over a length-3 axis is slow."""
    s = x[..., 0] * x[..., 0]
    s += x[..., 1] * x[..., 1]
    s += x[..., 2] * x[..., 2]
    return np.sqrt(s, out=s)


def all3(flags: np.ndarray) -> np.ndarray:
    """(N,) bool: the rows of an (N, 3) bool array that are all True (column ands: ``all(axis=1)`` over a
    length-3 axis is several times slower)."""
    return flags[:, 0] & flags[:, 1] & flags[:, 2]


def finite_rows(x: np.ndarray) -> np.ndarray:
    """(N,) bool: the rows of (N, 3) ``x`` whose three values are finite."""
    return all3(np.isfinite(x))


def rows_over_time(per_time: Sequence[np.ndarray], idx: np.ndarray) -> np.ndarray:
    """(n, T, ...) the rows ``idx`` of each of T per-time arrays (P, ...), stacked on axis 1: a track's samples
    without first stacking all P rows (a (P, T, 3) float32 stack of 518x518 maps took 10 ms)."""
    return np.stack([x[idx] for x in per_time], axis=1)


def median(x: np.ndarray, overwrite: bool = False) -> float:
    """np.median of a 1-D array via one partition (np.median's two-kth partition is ~8x slower).

    ``overwrite=True`` partitions ``x`` in place (for temporaries).
    """
    n = x.size
    if n == 0:
        return float("nan")
    k = n // 2
    if overwrite:
        x.partition(k)
        p = x
    else:
        p = np.partition(x, k)
    hi = float(p[k])
    if n % 2:
        return hi
    return 0.5 * (float(p[:k].max()) + hi)


def as_f32(a: np.ndarray) -> np.ndarray:
    """``a`` as a C-contiguous float32 array (no copy when it is one)."""
    return np.ascontiguousarray(a, dtype=np.float32)
