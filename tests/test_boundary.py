"""Boundary continuity (eq. 8): junction weights, exact banded solve, planted jumps, NaN handling, speed."""

from __future__ import annotations


import numpy as np
import pytest

from stages.geometry.boundary import blend_boundary, junction_weights


def dense_reference(xa, xb, alpha, lam, before, after):
    """Per-track dense normal equations of eq. 8 solved with np.linalg.solve (NaN where undetermined)."""
    M, Tb = xa.shape[:2]
    alpha = np.broadcast_to(alpha, (M, Tb))
    out = np.full((M, Tb, 3), np.nan)
    for m in range(M):
        fa = np.isfinite(xa[m]).all(axis=1)
        fb = np.isfinite(xb[m]).all(axis=1)
        wa = np.where(fa, alpha[m], 0.0)
        wb = np.where(fb, 1.0 - alpha[m], 0.0)
        if not (wa + wb > 0).any():
            continue
        H = np.diag(wa + wb)
        g = wa[:, None] * np.nan_to_num(xa[m]) + wb[:, None] * np.nan_to_num(xb[m])
        for i in range(Tb - 1):  # lam ||x_{i+1} - x_i||^2
            H[i, i] += lam
            H[i + 1, i + 1] += lam
            H[i, i + 1] -= lam
            H[i + 1, i] -= lam
        for k, p in ((0, before), (Tb - 1, after)):
            if p is not None and np.isfinite(p[m]).all() and lam > 0:
                H[k, k] += lam
                g[k] += lam * p[m]
        if lam == 0:
            ok = np.diag(H) > 0
            out[m, ok] = g[ok] / np.diag(H)[ok, None]
        else:
            out[m] = np.linalg.solve(H, g)
    return out


# ----------------------------------------------------------------------------------------- junction weights
@pytest.mark.parametrize("junction, window", [(1.5, 4), (10.0, 3), (7.5, 6), (3.0, 0)])
def test_alpha_ramp_shape(junction, window):
    t = np.arange(-5, 25, dtype=float)
    a = junction_weights(t, junction, window)
    half = (window + 1) / 2
    assert np.all(a[t <= junction - half] == 1.0)
    assert np.all(a[t >= junction + half] == 0.0)
    inside = np.abs(t - junction) < half
    assert np.all((a[inside] > 0) & (a[inside] < 1))
    assert np.all(np.diff(a) <= 0)  # monotone
    d = np.linspace(-8, 8, 33)  # symmetric about the junction
    np.testing.assert_allclose(junction_weights(junction + d, junction, window),
                               1 - junction_weights(junction - d, junction, window), atol=1e-15)
    assert junction_weights(np.array([junction]), junction, window)[0] == pytest.approx(0.5)


def test_alpha_window_counts_frames():
    # An even overlap of 4 frames (0..3), junction at its middle 1.5: exactly those 4 frames are inside the ramp.
    a = junction_weights(np.arange(-1, 5), 1.5, 4)
    assert a[0] == 1.0 and a[-1] == 0.0
    assert np.all((a[1:-1] > 0) & (a[1:-1] < 1))
    np.testing.assert_allclose(a[1:-1], 0.5 * (1 + np.cos(np.pi * np.arange(1, 5) / 5)), atol=1e-15)


# ----------------------------------------------------------------------------------------- blend
def test_lambda_zero_is_weighted_average():
    rng = np.random.default_rng(0)
    M, Tb = 50, 5
    xa, xb = rng.normal(size=(M, Tb, 3)), rng.normal(size=(M, Tb, 3))
    alpha = junction_weights(np.arange(Tb), 2.0, Tb)
    out = blend_boundary(xa, xb, alpha, 0.0, rng.normal(size=(M, 3)), rng.normal(size=(M, 3)))
    np.testing.assert_allclose(out, alpha[None, :, None] * xa + (1 - alpha)[None, :, None] * xb, atol=1e-14)


def test_planted_jump_is_spread_smoothly():
    # Both chunks see a point moving at constant velocity v, chunk b's copy offset by a jump d.
    M, Tb = 3, 4
    v = np.array([0.02, 0.0, -0.01])
    d = np.array([[0.5, 0.0, 0.0], [0.0, -0.3, 0.2], [0.1, 0.1, 0.1]])
    t = np.arange(-1, Tb + 1, dtype=float)  # before frame, window, after frame
    line = t[None, :, None] * v
    xa_full = np.repeat(line, M, axis=0)
    xb_full = line + d[:, None, :]
    before, after = xa_full[:, 0], xb_full[:, -1]
    alpha = junction_weights(np.arange(Tb), (Tb - 1) / 2, Tb)
    out = blend_boundary(xa_full[:, 1:-1], xb_full[:, 1:-1], alpha, 1.0, before, after)
    full = np.concatenate([before[:, None], out, after[:, None]], axis=1)
    steps = np.linalg.norm(np.diff(full, axis=1) - v, axis=2)  # step beyond the true motion
    jump = np.linalg.norm(d, axis=1)
    naive = np.concatenate([xa_full[:, :3], xb_full[:, 3:]], axis=1)  # hand over at the junction
    assert np.linalg.norm(np.diff(naive, axis=1) - v, axis=2).max(axis=1) == pytest.approx(jump)
    assert np.all(steps.max(axis=1) <= 0.26 * jump)  # spread over Tb + 1 steps (0.2 is a straight line)
    assert np.all(steps.max(axis=1) >= 0.2 * jump - 1e-12)
    # Near x_a at the window's start, near x_b at its end.
    assert np.all(np.linalg.norm(out[:, 0] - xa_full[:, 1], axis=1) < 0.2 * jump)
    assert np.all(np.linalg.norm(out[:, -1] - xb_full[:, -2], axis=1) < 0.2 * jump)


def test_constant_velocity_reproduced_for_any_lambda():
    rng = np.random.default_rng(1)
    M, Tb = 20, 6
    p, v = rng.normal(size=(M, 1, 3)), rng.normal(size=(M, 1, 3))
    t = np.arange(-1, Tb + 1, dtype=float)[None, :, None]
    x = p + t * v
    alpha = junction_weights(np.arange(Tb), 2.5, Tb)
    for lam in (0.0, 0.3, 1.0, 100.0):
        out = blend_boundary(x[:, 1:-1], x[:, 1:-1].copy(), alpha, lam, x[:, 0], x[:, -1])
        np.testing.assert_allclose(out, x[:, 1:-1], atol=1e-12)


def test_before_after_are_joined():
    # Large lambda_sm: the window becomes the straight line between the fixed neighbours, whatever the data.
    rng = np.random.default_rng(2)
    M, Tb = 10, 4
    xa, xb = rng.normal(size=(M, Tb, 3)), rng.normal(size=(M, Tb, 3))
    before, after = rng.normal(size=(M, 3)), rng.normal(size=(M, 3))
    alpha = junction_weights(np.arange(Tb), 1.5, Tb)
    out = blend_boundary(xa, xb, alpha, 1e7, before, after)
    s = (np.arange(1, Tb + 1) / (Tb + 1))[None, :, None]
    np.testing.assert_allclose(out, before[:, None] + s * (after - before)[:, None], atol=1e-5)
    # Without neighbours it is the (weighted) mean of the data, constant over the window.
    out = blend_boundary(xa, xb, alpha, 1e7)
    mean = (alpha[None, :, None] * xa + (1 - alpha)[None, :, None] * xb).sum(axis=1) / Tb
    np.testing.assert_allclose(out, np.broadcast_to(mean[:, None], out.shape), atol=1e-5)
    # Only `before`: the first frame is pulled onto it, the last is not.
    out1 = blend_boundary(xa, xb, alpha, 50.0, before, None)
    out0 = blend_boundary(xa, xb, alpha, 50.0)
    assert np.all(np.linalg.norm(out1[:, 0] - before, axis=1) < np.linalg.norm(out0[:, 0] - before, axis=1))
    # A NaN neighbour row is the same as no neighbour for that track only.
    b_nan = before.copy()
    b_nan[3] = np.nan
    out2 = blend_boundary(xa, xb, alpha, 50.0, b_nan, None)
    np.testing.assert_allclose(out2[3], out0[3], atol=1e-12)
    np.testing.assert_allclose(out2[4], out1[4], atol=1e-12)


def test_nan_handling():
    rng = np.random.default_rng(3)
    M, Tb = 6, 5
    xa, xb = rng.normal(size=(M, Tb, 3)), rng.normal(size=(M, Tb, 3))
    before, after = rng.normal(size=(M, 3)), rng.normal(size=(M, 3))
    alpha = junction_weights(np.arange(Tb), 2.0, Tb)
    xa[0, 1, 2] = np.nan  # one coordinate poisons that data term only
    xb[1, 3] = np.nan
    xa[2, 2] = np.nan  # both terms missing at one time: filled by smoothness
    xb[2, 2] = np.nan
    xa[3] = np.nan  # whole track without data
    xb[3] = np.nan
    lam = 0.7
    out = blend_boundary(xa, xb, alpha, lam, before, after)
    assert np.all(np.isnan(out[3]))
    assert np.all(np.isfinite(out[[0, 1, 2, 4, 5]]))
    np.testing.assert_allclose(out, dense_reference(xa, xb, alpha, lam, before, after), atol=1e-12)
    # A time with no data obeys the pure smoothness equation: the mean of its neighbours.
    np.testing.assert_allclose(out[2, 2], 0.5 * (out[2, 1] + out[2, 3]), atol=1e-12)
    # Other tracks are untouched by their neighbours' NaNs.
    np.testing.assert_allclose(out[5], blend_boundary(xa[5:], xb[5:], alpha, lam, before[5:], after[5:])[0])
    # lambda_sm = 0: a time without data has no equation.
    out0 = blend_boundary(xa, xb, alpha, 0.0, before, after)
    assert np.all(np.isnan(out0[2, 2])) and np.all(np.isfinite(out0[2, [0, 1, 3, 4]]))
    assert np.all(np.isnan(out0[3]))


@pytest.mark.parametrize("Tb", [1, 2, 4, 8])
def test_vectorised_equals_dense_solve(Tb):
    rng = np.random.default_rng(10 + Tb)
    M = 300
    xa, xb = rng.normal(size=(M, Tb, 3)), rng.normal(size=(M, Tb, 3))
    xa[rng.random((M, Tb)) < 0.15] = np.nan
    xb[rng.random((M, Tb)) < 0.15] = np.nan
    before, after = rng.normal(size=(M, 3)), rng.normal(size=(M, 3))
    before[rng.random(M) < 0.2] = np.nan
    after[rng.random(M) < 0.2] = np.nan
    alpha = rng.random((M, Tb))  # per-track weights
    for lam in (0.0, 0.05, 1.0, 30.0):
        out = blend_boundary(xa, xb, alpha, lam, before, after)
        ref = dense_reference(xa, xb, alpha, lam, before, after)
        np.testing.assert_array_equal(np.isnan(out), np.isnan(ref))
        np.testing.assert_allclose(out, ref, atol=1e-10, rtol=0)


def test_blocks_agree_with_single_solve():
    # More tracks than one block: block boundaries must not couple or reorder tracks.
    import stages.geometry.boundary as bnd

    rng = np.random.default_rng(4)
    M, Tb = 2 * bnd.BLOCK + 17, 3
    xa, xb = rng.normal(size=(M, Tb, 3)), rng.normal(size=(M, Tb, 3))
    before, after = rng.normal(size=(M, 3)), rng.normal(size=(M, 3))
    alpha = junction_weights(np.arange(Tb), 1.0, Tb)
    out = blend_boundary(xa, xb, alpha, 0.8, before, after)
    pick = np.array([0, bnd.BLOCK - 1, bnd.BLOCK, 2 * bnd.BLOCK + 5, M - 1])
    np.testing.assert_allclose(out[pick], dense_reference(xa[pick], xb[pick], alpha, 0.8, before[pick], after[pick]),
                               atol=1e-12)


def test_input_validation():
    x = np.zeros((2, 3, 3))
    with pytest.raises(ValueError):
        blend_boundary(x, np.zeros((2, 4, 3)), np.ones(3), 1.0)
    with pytest.raises(ValueError):
        blend_boundary(x, x, np.full(3, 1.5), 1.0)
    with pytest.raises(ValueError):
        blend_boundary(x, x, np.ones(3), -1.0)
    with pytest.raises(ValueError):
        blend_boundary(x, x, np.ones(3), 1.0, before=np.zeros((3, 3)))
    with pytest.raises(ValueError):
        junction_weights(np.arange(3), 1.0, -1)
    assert blend_boundary(np.zeros((0, 4, 3)), np.zeros((0, 4, 3)), np.ones(4), 1.0).shape == (0, 4, 3)
