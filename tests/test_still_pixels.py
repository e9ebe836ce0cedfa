"""fuse's static test: the float32 pass with a float64 fallback gives the float64 answer for every pixel; the
static-map candidates it selects."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from stages.geometry.fusion import STILL_MARGIN, static_candidates, still_pixels
from stages.geometry.sim3 import Sim3


def reference(track: list[np.ndarray], threshold2: np.ndarray) -> np.ndarray:
    """The float64 test fuse used before the float32 pass."""
    base = track[0].reshape(-1, 3).astype(np.float64)
    moved2 = np.zeros(len(base))
    for P in track:
        d = P.reshape(-1, 3) - base
        np.maximum(moved2, np.einsum("ij,ij->i", d, d), out=moved2)
    return moved2 < threshold2


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), scale=st.sampled_from([1e-3, 1.0, 50.0, 3e4]), frames=st.integers(1, 6))
def test_still_pixels_matches_float64(seed, scale, frames):
    rng = np.random.default_rng(seed)
    n = 4000
    base = (rng.normal(size=(n, 3)) * scale).astype(np.float32)
    base[:, 2] = np.abs(base[:, 2]) + np.float32(0.1 * scale)
    track = [base]
    for _ in range(frames):
        track.append((base + rng.normal(size=(n, 3)).astype(np.float32) * np.float32(0.01 * scale)
                      * rng.choice([0.0, 0.3, 1.0, 3.0], size=(n, 1)).astype(np.float32)).astype(np.float32))
    depth = np.maximum(base[:, 2].astype(np.float64), 1e-9)
    thr2 = (0.01 * depth) ** 2
    # plant pixels whose float64 distance is the threshold itself, or one float64 step either side of it
    exact = reference(track, np.full(n, np.inf))  # all True: just the distances below
    base64 = base.astype(np.float64)
    moved2 = np.max([np.einsum("ij,ij->i", P.astype(np.float64) - base64, P.astype(np.float64) - base64)
                     for P in track], axis=0)
    k = n // 4
    thr2[:k] = moved2[:k]
    thr2[k:2 * k] = np.nextafter(moved2[k:2 * k], np.inf)
    thr2[2 * k:2 * k + k // 2] = moved2[2 * k:2 * k + k // 2] * (1 + STILL_MARGIN)
    assert exact.all()
    # and a few non-finite points
    track[-1][:5] = np.nan
    track[-1][5:8] = np.float32(3e38)
    np.testing.assert_array_equal(still_pixels(track, thr2), reference(track, thr2))
    assert reference(track, thr2)[k:2 * k].any() and not reference(track, thr2)[:k].all()


def test_still_pixels_of_one_map_is_everywhere_still():
    base = np.ones((5, 7, 3), np.float32)
    assert still_pixels([base], np.full(35, 1e-6)).all()


def test_static_candidates_are_the_finite_confident_still_pixels_in_the_world_frame():
    rng = np.random.default_rng(3)
    H, W = 6, 8
    P0 = np.dstack([rng.uniform(-1, 1, (H, W)), rng.uniform(-1, 1, (H, W)), rng.uniform(2, 4, (H, W))]).astype(np.float32)
    C = np.tile(np.linspace(1, 5, W, dtype=np.float32), (H, 1))  # columns 4.. reach the median
    moving = np.zeros((H, W), bool)
    moving[1, 5] = moving[4, 6] = True
    later = P0.copy()
    later[moving] += np.array([0.0, 0.0, 0.5], np.float32)  # 0.5 > 0.01 x depth; the rest stays put
    P0_nan = P0.copy()
    P0_nan[2, 7] = np.nan
    ref = [(P0_nan, C), (later, C), (P0.copy(), C)]
    S = Sim3(2.0, np.eye(3), np.array([1.0, 0.0, 0.0]))
    c = static_candidates(S, ref, 0.01)
    want = (C >= np.median(C)) & ~moving
    want[2, 7] = False
    np.testing.assert_array_equal(c.pixel, np.flatnonzero(want))
    np.testing.assert_allclose(c.points_xyz_world, 2.0 * P0.reshape(-1, 3)[c.pixel].astype(np.float64) + [1, 0, 0])
    np.testing.assert_allclose(c.depth_world, 2.0 * P0.reshape(-1, 3)[c.pixel, 2])
