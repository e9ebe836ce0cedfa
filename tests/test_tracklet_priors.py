"""Association's cues on planted data: ray compression, the shared-frame misplacement prior, moving-blob areas."""

from __future__ import annotations

import numpy as np

from stages.geometry.tracklet_priors import blob_area, ray_compress, shared_frame_offsets


def test_ray_compression_shrinks_radial_steps_by_kappa_and_keeps_lateral_ones():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(200, 3))
    x = 5.0 * x / np.linalg.norm(x, axis=1, keepdims=True) * rng.uniform(0.5, 2.0, (200, 1))
    r = x / np.linalg.norm(x, axis=1, keepdims=True)
    lateral = np.cross(r, rng.normal(size=(200, 3)))
    lateral *= 1e-4 / np.linalg.norm(lateral, axis=1, keepdims=True)
    for kappa in (1.0, 3.0, 8.0):
        f = lambda y: ray_compress(y, 5.0, kappa)  # noqa: E731
        radial = np.linalg.norm(f(x + 1e-4 * r) - f(x), axis=1)
        side = np.linalg.norm(f(x + lateral) - f(x), axis=1)
        assert np.allclose(radial / side, 1.0 / kappa, rtol=1e-3)
    at_ref = 5.0 * r
    assert np.allclose(ray_compress(at_ref, 5.0, 3.0), at_ref)


def test_shared_frame_prior_recovers_each_objects_misplacement_through_the_shared_frame():
    rng = np.random.default_rng(1)
    # frame h's pixels as chunk a places them: two objects and background
    n = 3000
    pts = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(4.5, 5.5, n)])
    obj = np.where(pts[:, 0] < -0.5, 1, np.where(pts[:, 0] > 0.5, 2, 0))
    true = {0: np.zeros(3), 1: np.array([0.05, -0.02, 0.4]), 2: np.array([-0.03, 0.04, -0.35])}
    noise = 0.01 * rng.normal(size=(n, 3))
    shared_in_b = pts + np.stack([true[o] for o in obj]) + noise          # chunk b misplaces each object
    seeds = rng.choice(np.flatnonzero(obj > 0), 300, replace=False)
    x_a = pts[seeds] + 0.005 * rng.normal(size=(300, 3))                   # a's own tracklets at h
    off = shared_frame_offsets(x_a, pts, shared_in_b, lambda y: y)
    for o in (1, 2):
        m = obj[seeds] == o
        assert np.abs(off[m] - true[o]).max() < 0.03                       # per seed, the local median
        assert np.linalg.norm(np.median(off[m], axis=0) - true[o]) < 0.01
    assert np.all(shared_frame_offsets(np.zeros((0, 3)), pts, shared_in_b, lambda y: y).shape == (0, 3))


def test_blob_area_counts_the_component_of_each_pixel():
    mask = np.zeros((6, 8), bool)
    mask[1:4, 1:4] = True      # 9 pixels
    mask[5, 7] = True          # a speck
    area = blob_area(mask).reshape(6, 8)
    assert area[2, 2] == 9 and area[5, 7] == 1 and area[0, 0] == 0
