"""Similarity transforms Sim(3) and their closed-form / robust estimation (numpy only, no I/O).

Conventions (``schemas/frames.py``): a similarity ``T_a_b`` maps points of frame ``b`` into frame ``a``:
``p_a = scale * R @ p_b + t``. ``Sim3.compose(other)`` is ``self ∘ other`` (apply ``other`` first), so
``T_a_b.compose(T_b_c) == T_a_c``. Quaternions are scalar-last ``quat_xyzw`` with ``w >= 0``.

Estimation:

- :func:`umeyama_sim3` is the weighted closed-form least-squares solution (Umeyama 1991) of
  ``min_{s,R,t} sum_i w_i ||s R src_i + t - dst_i||^2`` with ``R`` a proper rotation (det +1; a reflection
  is never returned). Everything runs in float64 (float32 input is upcast: ~2 ms per million points) with
  BLAS reductions only: about 15-35 ms for 1M pairs on 2 CPU cores.
- :func:`irls_sim3` re-solves the weighted Umeyama problem with iteratively reweighted least squares
  using a Huber or Cauchy kernel on the point residual norms.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from schemas.geometry_np import matrix_to_quat_xyzw, quat_xyzw_to_matrix

__all__ = ["Sim3", "umeyama_sim3", "weighted_rmse", "irls_sim3"]


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Sim3:
    """A similarity ``p_a = scale * R @ p_b + t`` (``scale > 0``, ``R`` a rotation matrix).

    Arrays are stored as read-only float64 copies. Equality is not defined element-wise; use
    :meth:`allclose`.
    """

    scale: float
    R: np.ndarray
    t: np.ndarray

    def __post_init__(self) -> None:
        R = np.array(self.R, dtype=np.float64, copy=True)
        t = np.array(self.t, dtype=np.float64, copy=True).reshape(-1)
        if R.shape != (3, 3):
            raise ValueError(f"Sim3.R must have shape (3, 3), got {R.shape}")
        if t.shape != (3,):
            raise ValueError(f"Sim3.t must have shape (3,), got {np.shape(self.t)}")
        object.__setattr__(self, "scale", float(self.scale))
        object.__setattr__(self, "R", _readonly(R))
        object.__setattr__(self, "t", _readonly(t))

    # ----------------------------------------------------------------------------------------- construction
    @classmethod
    def identity(cls) -> "Sim3":
        return cls(1.0, np.eye(3), np.zeros(3))

    @classmethod
    def from_quat(cls, scale: float, quat_xyzw: np.ndarray, t: np.ndarray) -> "Sim3":
        """From the schema's ``(scale, quat_xyzw, translation)`` storage form."""
        return cls(float(scale), quat_xyzw_to_matrix(np.asarray(quat_xyzw, dtype=np.float64)), t)

    @classmethod
    def from_matrix(cls, M: np.ndarray, atol: float = 1e-6) -> "Sim3":
        """From a 4x4 matrix ``[[s R, t], [0 0 0 1]]``.

        ``s = det(M[:3, :3]) ** (1/3)``; ``R`` is the nearest rotation to ``M[:3, :3] / s`` (SVD projection),
        which must already be orthonormal within ``atol``. Raises ``ValueError`` otherwise.
        """
        M = np.asarray(M, dtype=np.float64)
        if M.shape != (4, 4):
            raise ValueError(f"Sim3.from_matrix needs a (4, 4) matrix, got {M.shape}")
        if not np.all(np.isfinite(M)):
            raise ValueError("Sim3.from_matrix: matrix has non-finite entries")
        if not np.allclose(M[3], [0.0, 0.0, 0.0, 1.0], atol=atol):
            raise ValueError(f"Sim3.from_matrix: last row must be [0, 0, 0, 1], got {M[3].tolist()}")
        A = M[:3, :3]
        det = float(np.linalg.det(A))
        if not det > 0.0:
            raise ValueError(
                f"Sim3.from_matrix: det(M[:3, :3]) = {det:.3g} <= 0 (a reflection or a degenerate matrix)"
            )
        s = det ** (1.0 / 3.0)
        Rn = A / s
        if not np.allclose(Rn.T @ Rn, np.eye(3), atol=atol):
            raise ValueError("Sim3.from_matrix: M[:3, :3] is not a scaled rotation (s R)")
        U, _, Vt = np.linalg.svd(Rn)
        R = U @ Vt
        if np.linalg.det(R) < 0:  # cannot happen for det > 0 within atol, kept for safety
            U[:, -1] *= -1
            R = U @ Vt
        return cls(s, R, M[:3, 3])

    # ----------------------------------------------------------------------------------------- algebra
    def compose(self, other: "Sim3") -> "Sim3":
        """``self ∘ other``: ``p -> self.apply(other.apply(p))``."""
        return Sim3(
            self.scale * other.scale,
            self.R @ other.R,
            self.scale * (self.R @ other.t) + self.t,
        )

    def inverse(self) -> "Sim3":
        """``p_b = (1/s) R^T (p_a - t)``."""
        inv_s = 1.0 / self.scale
        Rt = self.R.T
        return Sim3(inv_s, Rt, -inv_s * (Rt @ self.t))

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Map ``(..., 3)`` points. float32 input gives float32 output; anything else gives float64."""
        p = np.asarray(points)
        if p.shape[-1:] != (3,):
            raise ValueError(f"Sim3.apply needs (..., 3) points, got shape {p.shape}")
        dtype = np.float32 if p.dtype == np.float32 else np.float64
        A = (self.scale * self.R).astype(dtype)
        return p.astype(dtype, copy=False) @ A.T + self.t.astype(dtype)

    def apply_to_pose(self, T_b_cam: np.ndarray) -> np.ndarray:
        """Map rigid pose(s) ``T_b_cam`` (``(..., 4, 4)``) to ``T_a_cam``; the result stays rigid.

        Rotation ``R @ R_cam``; translation ``s R t_cam + t`` (the camera centre is mapped, the camera is not
        scaled). This is what evo's ``traj.align(ref, correct_scale=True)`` does to every pose.
        """
        T = np.asarray(T_b_cam, dtype=np.float64)
        if T.shape[-2:] != (4, 4):
            raise ValueError(f"Sim3.apply_to_pose needs (..., 4, 4) poses, got shape {T.shape}")
        out = np.zeros_like(T)
        out[..., :3, :3] = self.R @ T[..., :3, :3]
        out[..., :3, 3] = T[..., :3, 3] @ (self.scale * self.R).T + self.t
        out[..., 3, 3] = 1.0
        return out

    def as_matrix(self) -> np.ndarray:
        """4x4 ``[[s R, t], [0 0 0 1]]``."""
        M = np.eye(4)
        M[:3, :3] = self.scale * self.R
        M[:3, 3] = self.t
        return M

    @property
    def quat_xyzw(self) -> np.ndarray:
        """Rotation as a unit quaternion, scalar last, ``w >= 0``."""
        return matrix_to_quat_xyzw(self.R)

    def is_finite(self) -> bool:
        """True when scale, R and t are all finite and the scale is positive."""
        return bool(
            np.isfinite(self.scale) and self.scale > 0 and np.all(np.isfinite(self.R)) and np.all(np.isfinite(self.t))
        )

    def allclose(self, other: "Sim3", rtol: float = 1e-9, atol: float = 1e-9) -> bool:
        return bool(
            np.isclose(self.scale, other.scale, rtol=rtol, atol=atol)
            and np.allclose(self.R, other.R, rtol=rtol, atol=atol)
            and np.allclose(self.t, other.t, rtol=rtol, atol=atol)
        )

    def __repr__(self) -> str:
        q = np.array2string(self.quat_xyzw, precision=6, separator=", ")
        t = np.array2string(self.t, precision=6, separator=", ")
        return f"Sim3(scale={self.scale:.9g}, quat_xyzw={q}, t={t})"


# --------------------------------------------------------------------------------------------- estimation
def _check_pairs(src: np.ndarray, dst: np.ndarray, fn: str) -> tuple[np.ndarray, np.ndarray]:
    src = np.asarray(src)
    dst = np.asarray(dst)
    if src.ndim != 2 or src.shape[1] != 3 or dst.shape != src.shape:
        raise ValueError(f"{fn}: src and dst must both have shape (N, 3), got {src.shape} and {dst.shape}")
    # Keep float32 as float32 (fast path); everything else becomes float64.
    dtype = np.float32 if (src.dtype == np.float32 and dst.dtype == np.float32) else np.float64
    return src.astype(dtype, copy=False), dst.astype(dtype, copy=False)


def _check_weights(weights: np.ndarray | None, n: int, fn: str) -> np.ndarray | None:
    if weights is None:
        return None
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (n,):
        raise ValueError(f"{fn}: weights must have shape ({n},), got {w.shape}")
    if not np.all(np.isfinite(w)):
        raise ValueError(f"{fn}: weights contain NaN or inf")
    if np.any(w < 0):
        raise ValueError(f"{fn}: weights must be >= 0 (got min {w.min():.3g})")
    return w


_EPS64 = float(np.finfo(np.float64).eps)
# Above this offset/spread ratio the one-pass (uncentred) second moments lose more than ~1e-12 relative
# precision to cancellation, and the data is centred explicitly instead.
_MAX_ONE_PASS_RATIO = 100.0


def _weighted_moments(
    X: np.ndarray, Y: np.ndarray, u: np.ndarray, weighted: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float, float]:
    """Weighted means, cross-covariance ``sum u (y - mu_y)(x - mu_x)^T`` and ``sum u |x - mu_x|^2``.

    ``X``, ``Y``: (N, 3) float64; ``u``: (N,) float64 summing to 1. All reductions are BLAS calls
    (``u @ X`` is ~20x faster than ``X.mean(axis=0)``). One pass on the raw data when the points are near
    the origin compared to their spread; otherwise centred first, with a second-pass mean correction.
    Also returns the offset/spread ratio ``r = max(|mu_x|/sigma_x, |mu_y|/sigma_y)`` (sigma_y unweighted, it
    only sizes a tolerance) and the relative float64 rounding noise of the computed covariance.
    """
    n = X.shape[0]
    m_x = u @ X
    m_y = u @ Y
    if weighted:
        Xu = X * u[:, None]
        G = Y.T @ Xu  # sum u y x^T
        e_x = float(np.vdot(Xu, X))  # sum u |x|^2
    else:
        G = (Y.T @ X) / n
        e_x = float(np.vdot(X, X)) / n
    my_unw = m_y if not weighted else np.full(n, 1.0 / n) @ Y  # unweighted dst mean, for the ratio only
    e_y = float(np.vdot(Y, Y)) / n
    tiny = np.finfo(np.float64).tiny
    var_x = e_x - float(m_x @ m_x)
    var_y = e_y - float(my_unw @ my_unw)
    ratio2 = max(e_x / max(var_x, tiny), e_y / max(var_y, tiny))
    if np.isfinite(ratio2) and ratio2 <= _MAX_ONE_PASS_RATIO**2:
        cov = G - np.outer(m_y, m_x)
        r = float(np.sqrt(max(ratio2 - 1.0, 0.0)))
        return m_x, m_y, cov, var_x, r, _EPS64 * (1.0 + r * r)  # cancellation in G - m_y m_x^T

    # Far from the origin: centre explicitly, then correct by the (tiny) residual means c.
    xs = X - m_x
    xd = Y - m_y
    c_x = u @ xs
    c_y = u @ xd
    if weighted:
        xsu = xs * u[:, None]
        cov0 = xd.T @ xsu
        var0 = float(np.vdot(xsu, xs))
    else:
        cov0 = (xd.T @ xs) / n
        var0 = float(np.vdot(xs, xs)) / n
    cov = cov0 - np.outer(c_y, c_x)
    var_x = var0 - float(c_x @ c_x)
    mu_x = m_x + c_x
    mu_y = m_y + c_y
    xd_mean_unw = np.full(n, 1.0 / n) @ xd
    var_y = float(np.vdot(xd, xd)) / n - float(xd_mean_unw @ xd_mean_unw)
    ratio = max(
        float(np.linalg.norm(mu_x)) / np.sqrt(max(var_x, tiny)),
        float(np.linalg.norm(mu_y)) / np.sqrt(max(var_y, tiny)),
    )
    return mu_x, mu_y, cov, var_x, ratio, _EPS64 * (1.0 + ratio)  # rounding of the centring


def umeyama_sim3(
    src: np.ndarray,
    dst: np.ndarray,
    weights: np.ndarray | None = None,
    with_scale: bool = True,
) -> Sim3:
    """Closed-form weighted Umeyama: the Sim3 minimising ``sum_i w_i ||s R src_i + t - dst_i||^2``.

    ``src``, ``dst``: ``(N, 3)`` corresponding points (float32 or float64; float32 is upcast, which costs
    ~2 ms per million points and keeps the result as accurate as the data). ``weights``: ``(N,)`` non-negative, or ``None`` for uniform weights.
    ``with_scale=False`` fixes ``s = 1`` (SE(3), Kabsch). The result maps ``src`` onto ``dst``
    (``T_dst_src``) and always has ``det(R) = +1``.

    Raises ``ValueError`` on fewer than 3 points (or fewer than 3 with positive weight), a non-positive total
    weight, non-finite data, or a degenerate configuration whose weighted cross-covariance has rank < 2
    (e.g. collinear or coincident points), for which the rotation is not determined.
    """
    fn = "umeyama_sim3"
    src, dst = _check_pairs(src, dst, fn)
    n = src.shape[0]
    if n < 3:
        raise ValueError(f"{fn}: need at least 3 point pairs, got {n}")
    w = _check_weights(weights, n, fn)
    input_eps = float(np.finfo(src.dtype).eps)  # rounding of the data as given (float32 or float64)

    if w is None:
        u = np.full(n, 1.0 / n)
    else:
        n_pos = int(np.count_nonzero(w))
        total = float(w.sum())
        if not total > 0.0:
            raise ValueError(f"{fn}: total weight must be > 0, got {total:.3g}")
        if n_pos < 3:
            raise ValueError(f"{fn}: need at least 3 point pairs with positive weight, got {n_pos}")
        u = w / total
    mu_s, mu_d, cov, var_s, offset_ratio, noise64 = _weighted_moments(
        src.astype(np.float64, copy=False), dst.astype(np.float64, copy=False), u, weighted=w is not None
    )
    if not (np.all(np.isfinite(cov)) and np.isfinite(var_s) and np.all(np.isfinite(mu_s)) and np.all(np.isfinite(mu_d))):
        raise ValueError(f"{fn}: src/dst contain NaN or inf")

    U, D, Vt = np.linalg.svd(cov)
    # Rank test relative to the largest singular value. The tolerance is the relative rounding noise of the
    # centred coordinates: input rounding (float32 or float64) grows with how far the points sit from the
    # origin compared to their spread, so exactly collinear float32 data is still caught.
    tiny = np.finfo(np.float64).tiny
    tol = 16.0 * (input_eps * (1.0 + min(offset_ratio, 1e6)) + noise64) * max(D[0], tiny)
    if D[0] <= 0.0 or D[1] <= tol:
        raise ValueError(
            f"{fn}: degenerate point configuration (cross-covariance rank < 2, singular values "
            f"{D[0]:.3g}, {D[1]:.3g}, {D[2]:.3g}); points are collinear or coincident, rotation is undetermined"
        )
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0.0:
        S[2] = -1.0  # best proper rotation instead of a reflection
    R = (U * S) @ Vt
    if with_scale:
        if not var_s > 0.0:
            raise ValueError(f"{fn}: src points have zero spread; scale is undetermined")
        s = float(np.dot(D, S)) / var_s
    else:
        s = 1.0
    t = mu_d - s * (R @ mu_s)
    return Sim3(s, R, t)


def _residual_norms(src: np.ndarray, dst: np.ndarray, sim3: Sim3) -> np.ndarray:
    r = sim3.apply(src) - dst
    return np.sqrt(np.einsum("ij,ij->i", r, r, dtype=np.float64))


def weighted_rmse(
    src: np.ndarray, dst: np.ndarray, sim3: Sim3, weights: np.ndarray | None = None
) -> float:
    """``sqrt(sum_i w_i ||s R src_i + t - dst_i||^2 / sum_i w_i)`` (uniform weights when ``None``)."""
    fn = "weighted_rmse"
    src, dst = _check_pairs(src, dst, fn)
    n = src.shape[0]
    if n == 0:
        raise ValueError(f"{fn}: no points")
    r = sim3.apply(src) - dst
    sq = np.einsum("ij,ij->i", r, r, dtype=np.float64)
    w = _check_weights(weights, n, fn)
    if w is None:
        return float(np.sqrt(sq.mean()))
    total = float(w.sum())
    if not total > 0.0:
        raise ValueError(f"{fn}: total weight must be > 0, got {total:.3g}")
    return float(np.sqrt(np.dot(w, sq) / total))


def _robust_weights(r: np.ndarray, kernel: str, delta: float) -> np.ndarray:
    if kernel == "huber":
        return np.where(r <= delta, 1.0, delta / np.maximum(r, delta))
    # cauchy
    return 1.0 / (1.0 + (r / delta) ** 2)


def irls_sim3(
    src: np.ndarray,
    dst: np.ndarray,
    weights: np.ndarray | None = None,
    kernel: Literal["huber", "cauchy"] = "huber",
    delta: float = 0.05,
    iterations: int = 10,
    with_scale: bool = True,
    tol: float = 1e-10,
) -> tuple[Sim3, np.ndarray]:
    """Robust Sim(3) by iteratively reweighted Umeyama.

    Start from ``umeyama_sim3(src, dst, weights)``. Each iteration computes the residual norms
    ``r_i = ||s R src_i + t - dst_i||`` of the current estimate and re-solves with weights
    ``weights_i * rho(r_i)``:

    - ``"huber"``: ``rho(r) = 1`` if ``r <= delta`` else ``delta / r``;
    - ``"cauchy"``: ``rho(r) = 1 / (1 + (r / delta)^2)``.

    ``delta`` is an **absolute** residual threshold in the units of ``dst`` (e.g. metres when ``dst`` is
    metric, the target chunk's arbitrary units otherwise); it is not rescaled by the estimated scale.
    Scale a relative threshold by a robust spread of ``dst`` yourself if that is what you want.

    Stops after ``iterations`` re-solves or once the transform changes by less than ``tol`` (relative).
    Returns ``(sim3, final_weights)`` where ``final_weights`` are the weights of the last solve, so
    ``umeyama_sim3(src, dst, final_weights, with_scale)`` reproduces ``sim3``. ``iterations=0`` gives the
    plain weighted Umeyama and the input weights (ones when ``None``).
    """
    fn = "irls_sim3"
    if kernel not in ("huber", "cauchy"):
        raise ValueError(f"{fn}: kernel must be 'huber' or 'cauchy', got {kernel!r}")
    if not (np.isfinite(delta) and delta > 0):
        raise ValueError(f"{fn}: delta must be a positive finite number (absolute, dst units), got {delta!r}")
    if int(iterations) != iterations or iterations < 0:
        raise ValueError(f"{fn}: iterations must be a non-negative integer, got {iterations!r}")
    src, dst = _check_pairs(src, dst, fn)
    n = src.shape[0]
    w0 = _check_weights(weights, n, fn)
    base = np.ones(n) if w0 is None else w0

    w_cur = base
    sim3 = umeyama_sim3(src, dst, w0, with_scale=with_scale)
    for _ in range(int(iterations)):
        r = _residual_norms(src, dst, sim3)
        w_new = base * _robust_weights(r, kernel, float(delta))
        new = umeyama_sim3(src, dst, w_new, with_scale=with_scale)
        w_cur = w_new
        ref = max(1.0, float(np.linalg.norm(sim3.t)))
        change = (
            abs(new.scale - sim3.scale) / sim3.scale
            + float(np.abs(new.R - sim3.R).max())
            + float(np.abs(new.t - sim3.t).max()) / ref
        )
        sim3 = new
        if change < tol:
            break
    return sim3, np.array(w_cur, dtype=np.float64, copy=True)
