"""Vector helpers for hot loops over whole maps (pure compute).

Ufuncs only, never BLAS: multithreaded OpenBLAS on (N, 3) x (3,) products is barely faster when the machine is
idle and 5-10x slower when other processes hold the cores (measured on 2 CPUs); einsum over a length-3 axis is
about 3x slower than the column adds below.
"""

from __future__ import annotations

import numpy as np


def sq_norms(d: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """(N,) squared norms of (..., 3) vectors ``d``, N = d.size // 3, computed in place on ``d`` (into ``out``
    when given, an (N,) array of d's dtype)."""
    d = d.reshape(-1, 3)
    np.multiply(d, d, out=d)
    s = np.add(d[:, 0], d[:, 1], out=out)
    s += d[:, 2]
    return s
