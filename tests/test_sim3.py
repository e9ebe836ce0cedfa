"""Sim(3): algebra, weighted Umeyama (planted transforms, outliers, float32, reflections, degeneracy), IRLS."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from stages.geometry.sim3 import Sim3, irls_sim3, umeyama_sim3, weighted_rmse


def random_sim3(rng: np.random.Generator, scale: float) -> Sim3:
    R = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
    return Sim3(scale, R, rng.uniform(-5.0, 5.0, size=3))


def rot_err_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.rad2deg(Rotation.from_matrix(Ra @ Rb.T).magnitude()))


def assert_sim3_close(a: Sim3, b: Sim3, rtol: float = 1e-9, rot_deg: float = 1e-7, atol_t: float = 1e-8) -> None:
    assert a.scale == pytest.approx(b.scale, rel=rtol)
    assert rot_err_deg(a.R, b.R) < rot_deg
    np.testing.assert_allclose(a.t, b.t, atol=atol_t, rtol=0)


# ------------------------------------------------------------------------------------------------ algebra
def test_compose_inverse_round_trip():
    rng = np.random.default_rng(0)
    A, B = random_sim3(rng, 0.3), random_sim3(rng, 3.7)
    p = rng.normal(size=(50, 3))
    np.testing.assert_allclose(A.compose(B).apply(p), A.apply(B.apply(p)), atol=1e-12)
    assert A.compose(A.inverse()).allclose(Sim3.identity(), atol=1e-12)
    assert A.inverse().compose(A).allclose(Sim3.identity(), atol=1e-12)
    np.testing.assert_allclose(A.inverse().apply(A.apply(p)), p, atol=1e-12)
    np.testing.assert_allclose(A.compose(B).as_matrix(), A.as_matrix() @ B.as_matrix(), atol=1e-12)
    np.testing.assert_allclose((A.compose(B)).inverse().as_matrix(), np.linalg.inv(A.as_matrix() @ B.as_matrix()), atol=1e-10)


def test_matrix_quat_round_trip_and_identity():
    rng = np.random.default_rng(1)
    A = random_sim3(rng, 3.7)
    M = A.as_matrix()
    np.testing.assert_allclose(M[:3, :3], 3.7 * A.R)
    assert Sim3.from_matrix(M).allclose(A, atol=1e-12)
    q = A.quat_xyzw
    assert q.shape == (4,) and q[3] >= 0 and np.linalg.norm(q) == pytest.approx(1.0)
    assert Sim3.from_quat(A.scale, q, A.t).allclose(A, atol=1e-12)
    np.testing.assert_array_equal(Sim3.identity().as_matrix(), np.eye(4))
    assert A.is_finite()
    assert not Sim3(np.nan, np.eye(3), np.zeros(3)).is_finite()
    assert not Sim3(-1.0, np.eye(3), np.zeros(3)).is_finite()
    with pytest.raises(ValueError, match="reflection"):
        Sim3.from_matrix(np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match="scaled rotation"):
        Sim3.from_matrix(np.diag([1.0, 2.0, 3.0, 1.0]))
    with pytest.raises(ValueError):
        Sim3(1.0, np.eye(4), np.zeros(3))


def test_apply_to_pose_stays_rigid():
    rng = np.random.default_rng(2)
    A = random_sim3(rng, 0.3)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=3).as_matrix()
    T[:3, 3] = [1.0, -2.0, 0.5]
    out = A.apply_to_pose(T)
    np.testing.assert_allclose(out[:3, :3], A.R @ T[:3, :3], atol=1e-12)
    np.testing.assert_allclose(out[:3, 3], A.apply(T[:3, 3]), atol=1e-12)
    np.testing.assert_allclose(out[:3, :3].T @ out[:3, :3], np.eye(3), atol=1e-12)
    np.testing.assert_array_equal(out[3], [0, 0, 0, 1])
    batch = A.apply_to_pose(np.stack([T, T, T]))
    assert batch.shape == (3, 4, 4)
    np.testing.assert_allclose(batch[1], out)


def test_apply_keeps_float32():
    A = random_sim3(np.random.default_rng(4), 2.0)
    p = np.ones((10, 3), dtype=np.float32)
    assert A.apply(p).dtype == np.float32
    assert A.apply(p.astype(np.float64)).dtype == np.float64
    assert A.apply(np.ones((2, 5, 3))).shape == (2, 5, 3)


# ------------------------------------------------------------------------------------------------ Umeyama
@pytest.mark.parametrize("scale", [0.3, 3.7])
def test_umeyama_recovers_planted_sim3(scale):
    rng = np.random.default_rng(10)
    truth = random_sim3(rng, scale)
    src = rng.normal(size=(500, 3)) * [2.0, 1.0, 0.5] + [0.3, -1.0, 4.0]
    dst = truth.apply(src)
    assert_sim3_close(umeyama_sim3(src, dst), truth)
    w = rng.uniform(0.1, 2.0, size=500)
    est = umeyama_sim3(src, dst, w)
    assert_sim3_close(est, truth)
    assert weighted_rmse(src, dst, est, w) < 1e-10
    # with_scale=False on rigid data
    rigid = Sim3(1.0, truth.R, truth.t)
    assert_sim3_close(umeyama_sim3(src, rigid.apply(src), with_scale=False), rigid)


@pytest.mark.parametrize("scale", [0.3, 3.7])
def test_umeyama_ignores_outliers_with_tiny_weights(scale):
    rng = np.random.default_rng(11)
    truth = random_sim3(rng, scale)
    n = 1000
    src = rng.normal(size=(n, 3)) * 2.0
    dst = truth.apply(src)
    out = rng.random(n) < 0.3
    dst[out] += rng.normal(size=(int(out.sum()), 3)) * 10.0
    w = np.where(out, 1e-12, 1.0)
    assert_sim3_close(umeyama_sim3(src, dst, w), truth, rtol=1e-9, rot_deg=1e-7, atol_t=1e-8)
    # the same outliers at unit weight do corrupt it
    plain = umeyama_sim3(src, dst)
    assert abs(plain.scale - scale) / scale > 1e-3 or rot_err_deg(plain.R, truth.R) > 0.1


def test_umeyama_float32_inputs():
    rng = np.random.default_rng(12)
    truth = random_sim3(rng, 3.7)
    src = rng.normal(size=(200_000, 3)) * [3.0, 2.0, 1.0] + [10.0, -5.0, 2.0]
    dst = truth.apply(src) + rng.normal(size=src.shape) * 1e-3
    w = rng.uniform(0.5, 1.0, size=src.shape[0])
    ref64 = umeyama_sim3(src, dst, w)
    est32 = umeyama_sim3(src.astype(np.float32), dst.astype(np.float32), w.astype(np.float32))
    assert isinstance(est32.scale, float) and est32.R.dtype == np.float64
    assert est32.scale == pytest.approx(ref64.scale, rel=1e-6)
    assert rot_err_deg(est32.R, ref64.R) < 1e-4
    np.testing.assert_allclose(est32.t, ref64.t, atol=1e-4)
    assert_sim3_close(ref64, truth, rtol=1e-5, rot_deg=1e-3, atol_t=1e-3)


def test_umeyama_far_from_origin():
    # Points 1e5 away from the origin relative to a unit spread: the centred path keeps full precision.
    rng = np.random.default_rng(13)
    truth = random_sim3(rng, 0.3)
    src = rng.normal(size=(1000, 3)) + 1e5
    dst = truth.apply(src)
    assert_sim3_close(umeyama_sim3(src, dst), truth, rtol=1e-9, rot_deg=1e-6, atol_t=1e-5)


def test_umeyama_reflection_gives_proper_rotation():
    rng = np.random.default_rng(14)
    src = rng.normal(size=(100, 3)) * [3.0, 2.0, 1.0]
    mirror = np.diag([1.0, 1.0, -1.0])
    truth = random_sim3(rng, 3.7)
    dst = truth.apply(src @ mirror.T)  # dst is a mirror image: the unconstrained optimum is a reflection
    est = umeyama_sim3(src, dst)
    assert np.linalg.det(est.R) == pytest.approx(1.0)
    np.testing.assert_allclose(est.R @ est.R.T, np.eye(3), atol=1e-12)
    # it is the optimal proper rotation (Kabsch, as scipy computes it on the centred points)
    xs, xd = src - src.mean(0), dst - dst.mean(0)
    kabsch, _ = Rotation.align_vectors(xd, xs)
    assert rot_err_deg(est.R, kabsch.as_matrix()) < 1e-6


def test_umeyama_planar_points_exact():
    # Rank-2 covariance: the third axis comes only from the det correction.
    rng = np.random.default_rng(15)
    for _ in range(20):
        truth = random_sim3(rng, float(rng.uniform(0.2, 5.0)))
        src = np.c_[rng.normal(size=(30, 2)), np.zeros(30)]
        assert_sim3_close(umeyama_sim3(src, truth.apply(src)), truth, rtol=1e-9, rot_deg=1e-6, atol_t=1e-8)


def test_umeyama_degenerate_inputs_raise():
    rng = np.random.default_rng(16)
    truth = random_sim3(rng, 2.0)
    line = rng.normal(size=(50, 1)) * np.array([[1.0, 2.0, 3.0]]) + [5.0, 0.0, -1.0]
    with pytest.raises(ValueError, match="degenerate"):
        umeyama_sim3(line, truth.apply(line))
    with pytest.raises(ValueError, match="degenerate"):
        umeyama_sim3(line.astype(np.float32), truth.apply(line).astype(np.float32))
    same = np.ones((10, 3))
    with pytest.raises(ValueError, match="degenerate"):
        umeyama_sim3(same, same)
    pts = rng.normal(size=(2, 3))
    with pytest.raises(ValueError, match="at least 3"):
        umeyama_sim3(pts, pts)
    pts = rng.normal(size=(10, 3))
    with pytest.raises(ValueError, match="total weight"):
        umeyama_sim3(pts, pts, np.zeros(10))
    with pytest.raises(ValueError, match="positive weight"):
        umeyama_sim3(pts, pts, np.r_[1.0, 1.0, np.zeros(8)])
    with pytest.raises(ValueError, match=">= 0"):
        umeyama_sim3(pts, pts, -np.ones(10))
    with pytest.raises(ValueError, match="shape"):
        umeyama_sim3(pts, pts[:5])
    bad = pts.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        umeyama_sim3(bad, pts)


@settings(max_examples=40, deadline=None)
@given(
    quat=st.tuples(*[st.floats(-1.0, 1.0) for _ in range(4)]).filter(lambda q: np.linalg.norm(q) > 0.1),
    log_scale=st.floats(np.log(0.05), np.log(20.0)),
    t=st.tuples(*[st.floats(-100.0, 100.0) for _ in range(3)]),
    seed=st.integers(0, 2**32 - 1),
    weighted=st.booleans(),
)
def test_umeyama_recovers_any_planted_sim3(quat, log_scale, t, seed, weighted):
    truth = Sim3.from_quat(float(np.exp(log_scale)), np.array(quat), np.array(t))
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(64, 3)) * rng.uniform(0.1, 10.0, size=3) + rng.uniform(-10.0, 10.0, size=3)
    w = rng.uniform(0.01, 1.0, size=64) if weighted else None
    est = umeyama_sim3(src, truth.apply(src), w)
    assert est.scale == pytest.approx(truth.scale, rel=1e-8)
    assert rot_err_deg(est.R, truth.R) < 1e-6
    np.testing.assert_allclose(est.t, truth.t, atol=1e-7 * (1.0 + np.abs(truth.t).max()))


# ------------------------------------------------------------------------------------------------ IRLS
@pytest.mark.parametrize("kernel", ["huber", "cauchy"])
def test_irls_beats_plain_umeyama_with_gross_outliers(kernel):
    rng = np.random.default_rng(20)
    truth = random_sim3(rng, 3.7)
    n = 2000
    src = rng.normal(size=(n, 3)) * 2.0
    dst = truth.apply(src) + rng.normal(size=(n, 3)) * 0.01
    out = rng.random(n) < 0.2
    dst[out] += rng.uniform(1.0, 5.0, size=(int(out.sum()), 1)) * rng.normal(size=(int(out.sum()), 3))
    plain = umeyama_sim3(src, dst)
    robust, w = irls_sim3(src, dst, None, kernel=kernel, delta=0.05, iterations=30)
    err_plain = abs(plain.scale - truth.scale) / truth.scale + rot_err_deg(plain.R, truth.R)
    err_robust = abs(robust.scale - truth.scale) / truth.scale + rot_err_deg(robust.R, truth.R)
    assert err_robust < 0.1 * err_plain
    assert abs(robust.scale - truth.scale) / truth.scale < 2e-3
    assert rot_err_deg(robust.R, truth.R) < 0.1
    assert np.median(w[out]) < 0.1 * np.median(w[~out])
    # final weights are those of the last solve
    assert umeyama_sim3(src, dst, w).allclose(robust, atol=1e-12)


def test_irls_zero_iterations_and_validation():
    rng = np.random.default_rng(21)
    src = rng.normal(size=(50, 3))
    dst = 2.0 * src + 1.0
    base = rng.uniform(0.5, 1.0, size=50)
    est, w = irls_sim3(src, dst, base, kernel="huber", delta=0.1, iterations=0)
    assert est.allclose(umeyama_sim3(src, dst, base), atol=1e-12)
    np.testing.assert_array_equal(w, base)
    with pytest.raises(ValueError, match="kernel"):
        irls_sim3(src, dst, None, kernel="tukey", delta=0.1, iterations=3)
    with pytest.raises(ValueError, match="delta"):
        irls_sim3(src, dst, None, kernel="huber", delta=0.0, iterations=3)
    with pytest.raises(ValueError, match="iterations"):
        irls_sim3(src, dst, None, kernel="huber", delta=0.1, iterations=-1)
