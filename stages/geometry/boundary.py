"""Boundary continuity reconstruction of matched tracklets across a chunk junction (LongDPM eq. 8; numpy, no I/O).

After the refined alignment, a matched tracklet pair has two position estimates over the overlap: chunk a's tail
``x_a`` and chunk b's aligned head ``x_b``. Handing over from one to the other at a single frame leaves a jump
(the chunks' independent errors); averaging them everywhere blurs interior motion. Eq. 8 blends them only over
a short window ``B`` around the junction:

    min_x  sum_{tau in B} alpha_tau ||x_tau - x_a,tau||^2 + (1 - alpha_tau) ||x_tau - x_b,tau||^2
           + lambda_sm sum ||x_tau - x_{tau-1}||^2

with ``alpha`` (:func:`junction_weights`) going smoothly from 1 (chunk a) to 0 (chunk b) across the window
(``beta = 1 - alpha``). The smoothness sum runs over consecutive window frames AND the two links to the fixed
positions just outside the window (``before``: chunk a's frame preceding it, ``after``: chunk b's frame following
it), so the window meets the untouched interior without a jump. A track moving at constant velocity that both
chunks agree on is reproduced exactly for every ``lambda_sm`` (equal steps minimise the smoothness sum between
fixed ends), so the term damps the handover jump and acceleration noise, not motion.

:func:`blend_boundary` solves the normal equations exactly: a symmetric tridiagonal system per track (shared by
the three coordinates), by the Thomas algorithm vectorised over tracks (``Tb`` <= ~8 sequential steps, each over a
block of tracks): about 14 ms for M = 50000, Tb = 4 on the 2-core development VM.

Defaults (recommended): ``window`` = the overlap length (4 in the paper's setup), ``junction`` = the overlap's
middle (a half-integer for an even overlap), ``lambda_sm = 1`` (smoothness on a par with the data terms: over a
4-frame window the largest step of a planted handover jump drops from 0.31 of the jump (``lambda_sm = 0``, the
alpha blend alone) to 0.25, 0.2 being the straight line between ``before`` and ``after``; larger values only
approach that line while pulling harder on real accelerations).
"""

from __future__ import annotations

import numpy as np

__all__ = ["junction_weights", "blend_boundary"]


def junction_weights(times: np.ndarray, junction: float, window: int) -> np.ndarray:
    """alpha (len(times),): 1 before the window (chunk a's tail), 0 after (chunk b's aligned head), a smooth
    raised-cosine ramp across ``window`` frames centred on ``junction`` (may be a half-integer: the overlap's middle).

    ``alpha(t) = (1 + cos(pi (t - t0) / (window + 1))) / 2`` for ``t0 = junction - (window + 1) / 2 <= t <= t0 +
    window + 1``, 1 before and 0 after. The ramp's flat ends sit on the frames just outside the window (the
    ``before`` / ``after`` frames of :func:`blend_boundary`), so all ``window`` frames strictly inside get weights
    in (0, 1) and the handover is spread over ``window + 1`` steps. Symmetric: ``alpha(J + d) = 1 - alpha(J - d)``;
    non-increasing in ``t``; ``window = 0`` is a hard switch at the junction (0.5 on it).
    """
    t = np.asarray(times, dtype=np.float64)
    if int(window) != window or window < 0:
        raise ValueError(f"junction_weights: window must be a non-negative integer, got {window!r}")
    if not np.isfinite(junction):
        raise ValueError(f"junction_weights: junction must be finite, got {junction!r}")
    width = float(window) + 1.0
    u = np.clip((t - (float(junction) - width / 2.0)) / width, 0.0, 1.0)
    return 0.5 * (1.0 + np.cos(np.pi * u))


BLOCK = 8192
"""Tracks solved together: the block's temporaries stay in cache and their memory is reused between blocks
(allocating fresh pages for full-size temporaries costs more than the arithmetic)."""


def _check_anchor(p: np.ndarray | None, M: int, name: str) -> np.ndarray | None:
    if p is None:
        return None
    p = np.asarray(p, dtype=np.float64)
    if p.shape != (M, 3):
        raise ValueError(f"blend_boundary: {name} must be ({M}, 3), got {p.shape}")
    return p


def _solve_block(xa: np.ndarray, xb: np.ndarray, al: np.ndarray, lam: float, p0: np.ndarray | None,
                 p1: np.ndarray | None, out: np.ndarray) -> None:
    """Eq. 8 for m tracks: xa, xb (m, Tb, 3), al (m, Tb), p0 / p1 (m, 3) or None; writes out (m, Tb, 3)."""
    m, Tb = al.shape
    # Coordinate-major (Tb, 3, m) copies: every step below runs on contiguous slabs of m values (the (m, Tb, 3)
    # layout's inner axis of 3 makes each vectorised op several times slower).
    A = np.ascontiguousarray(xa.transpose(1, 2, 0))
    B = np.ascontiguousarray(xb.transpose(1, 2, 0))
    # Finite test through the coordinate sum (NaN and inf propagate; only sums overflowing 1e308 misflag).
    fa = np.isfinite(A.sum(axis=1))  # (Tb, m)
    fb = np.isfinite(B.sum(axis=1))
    alT = al.T
    wa = np.where(fa, alT, 0.0)
    wb = np.where(fb, 1.0 - alT, 0.0)
    if not fa.all():  # 0 * NaN is NaN: zero the dropped positions
        A[np.broadcast_to(~fa[:, None, :], A.shape)] = 0.0
    if not fb.all():
        B[np.broadcast_to(~fb[:, None, :], B.shape)] = 0.0
    A *= wa[:, None, :]
    B *= wb[:, None, :]
    rhs = A
    rhs += B
    diag = wa + wb
    no_data = ~(diag > 0.0).any(axis=0)  # (m,) tracks with no data term at all -> NaN
    if lam > 0.0:
        diag[1:] += lam  # link to the previous window frame
        diag[:-1] += lam  # link to the next one
        for k, p in ((0, p0), (Tb - 1, p1)):  # links to the fixed frames outside the window
            if p is None:
                continue
            ok = np.isfinite(p).all(axis=1)
            diag[k] += lam * ok
            rhs[k] += lam * np.where(ok[:, None], p, 0.0).T
        singular = np.broadcast_to(no_data, (Tb, m))
    else:
        singular = (diag <= 0.0) | no_data  # decoupled rows: a time with no data has no equation
    diag[singular] = 1.0  # placeholders, overwritten with NaN below

    # Thomas on the symmetric tridiagonal (off-diagonals -lam), in place in rhs; the pivots of an SPD matrix
    # stay positive.
    cp = np.empty((Tb, m))
    tmp = np.empty((3, m))
    inv = 1.0 / diag[0]
    np.multiply(inv, -lam, out=cp[0])
    rhs[0] *= inv
    for i in range(1, Tb):
        inv = 1.0 / (diag[i] + lam * cp[i - 1])
        np.multiply(inv, -lam, out=cp[i])
        rhs[i] += np.multiply(rhs[i - 1], lam, out=tmp)
        rhs[i] *= inv
    for i in range(Tb - 2, -1, -1):
        rhs[i] -= np.multiply(rhs[i + 1], cp[i], out=tmp)
    if singular.any():
        rhs[np.broadcast_to(singular[:, None, :], rhs.shape)] = np.nan
    out[...] = rhs.transpose(2, 0, 1)


def blend_boundary(x_a: np.ndarray, x_b: np.ndarray, alpha: np.ndarray, lambda_sm: float,
                   before: np.ndarray | None = None, after: np.ndarray | None = None) -> np.ndarray:
    """Minimise eq. 8 per track: sum_tau alpha_tau||x - x_a||^2 + (1-alpha_tau)||x - x_b||^2 + lambda_sm sum
    ||x_tau - x_{tau-1}||^2 over the window.

    x_a, x_b (M, Tb, 3) (x_b already aligned into a's frame); ``alpha`` (Tb,) or (M, Tb) in [0, 1];
    before/after (M, 3): the fixed positions just outside the window (chunk a's frame before, chunk b's after),
    joined by the smoothness term so the window meets the untouched interior without a jump (None or a NaN row:
    no link on that side). NaN in x_a or x_b -> that data term drops out (if both drop at a time, smoothness alone
    fills it; with ``lambda_sm = 0`` that time is NaN); a track with no data at all is NaN. Returns (M, Tb, 3)
    float64; the interior outside the window is the caller's and is never touched.
    """
    xa = np.asarray(x_a, dtype=np.float64)
    xb = np.asarray(x_b, dtype=np.float64)
    if xa.ndim != 3 or xa.shape[2] != 3 or xb.shape != xa.shape:
        raise ValueError(f"blend_boundary: x_a and x_b must both be (M, Tb, 3), got {xa.shape} and {xb.shape}")
    M, Tb = xa.shape[:2]
    al = np.asarray(alpha, dtype=np.float64)
    if al.shape not in ((Tb,), (M, Tb)):
        raise ValueError(f"blend_boundary: alpha must be ({Tb},) or ({M}, {Tb}), got {al.shape}")
    if not np.all((al >= 0.0) & (al <= 1.0)):
        raise ValueError("blend_boundary: alpha must lie in [0, 1]")
    if not (np.isfinite(lambda_sm) and lambda_sm >= 0.0):
        raise ValueError(f"blend_boundary: lambda_sm must be >= 0 and finite, got {lambda_sm!r}")
    p0 = _check_anchor(before, M, "before")
    p1 = _check_anchor(after, M, "after")
    al = np.broadcast_to(al, (M, Tb))
    out = np.empty((M, Tb, 3))
    if Tb == 0:
        return out
    for i in range(0, M, BLOCK):
        j = min(i + BLOCK, M)
        _solve_block(xa[i:j], xb[i:j], al[i:j], float(lambda_sm), None if p0 is None else p0[i:j],
                     None if p1 is None else p1[i:j], out[i:j])
    return out
