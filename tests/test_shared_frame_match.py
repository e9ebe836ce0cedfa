"""Association through the shared frame on planted scenes, scored against the planted truth.

The overlap's first frame h is a 64x48 image of a static background (10 m) and fronto-parallel moving rectangles
(4-6 m) in chunk a's frame. Chunk a's map of h back-projects every visible pixel (0.5 % depth noise along the ray).
a's seed tracklets sample each object's surface at sub-pixel positions on a 2 px grid, including parts hidden at h;
b's tracklets are every visible moving pixel of h, with b's misplacement of each object (8 % of depth, mostly along
the ray, plus a drift of its motion over the overlap) and the same noise. A match is correct when both sides lie on
the same object within 1.5 px of each other.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.associate import AssociateParams
from stages.geometry.shared_frame_match import associate_through_shared_frame

W, H, F, T = 64, 48, 60.0, 4
P = AssociateParams()


@dataclass
class Rect:
    x0: float
    x1: float
    y0: float
    y1: float
    z: float
    vel: tuple        # (3,) metres per frame
    in_h: bool = True  # False: the object left before h (a tracks it, h does not show it)


def ray(u, v):
    return np.stack([(u - (W - 1) / 2) / F, (v - (H - 1) / 2) / F, np.ones_like(u)], axis=-1)


def scene(objs: list[Rect], seed: int = 0):
    """(shared_in_a (P, 3), b tracklets (m, T, 3), b pixels (m,), b object (m,), a tracklets (n, T, 3), a object (n,),
    a sub-pixel position (n, 2))."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:H, 0:W].astype(float)
    depth, who = np.full((H, W), 10.0), np.full((H, W), -1)
    for k, o in enumerate(objs):
        cover = o.in_h & (u >= o.x0) & (u < o.x1) & (v >= o.y0) & (v < o.y1) & (o.z < depth)
        depth[cover], who[cover] = o.z, k
    dirs = ray(u, v).reshape(-1, 3)
    noisy = lambda x, d: x * (1 + 0.005 * rng.normal(size=(len(x), 1)))  # noqa: E731 (along the ray)
    shared = noisy(dirs * depth.reshape(-1, 1), depth)
    motion = lambda o: np.arange(T)[:, None] * np.asarray(o.vel)[None]  # noqa: E731
    pix_b = np.flatnonzero(who.reshape(-1) >= 0)
    obj_b = who.reshape(-1)[pix_b]
    tr_b = np.zeros((len(pix_b), T, 3))
    for k, o in enumerate(objs):
        m = obj_b == k
        if not m.any():
            continue
        centre = dirs[pix_b[m]].mean(axis=0) * o.z
        off = 0.08 * o.z * rng.choice([-1, 1]) * (centre / np.linalg.norm(centre) + 0.35 * rng.normal(size=3))
        drift = 0.01 * o.z * rng.normal(size=3) / T
        x = noisy(dirs[pix_b[m]] * depth.reshape(-1)[pix_b[m]][:, None], None)
        tr_b[m] = x[:, None] + off + motion(o)[None] + np.arange(T)[None, :, None] * drift
    tr_a, obj_a, pos_a = [], [], []
    for k, o in enumerate(objs):
        gv, gu = np.mgrid[np.ceil(o.y0):o.y1:2, np.ceil(o.x0):o.x1:2]
        uu, vv = gu.ravel() + rng.uniform(-0.5, 0.5, gu.size), gv.ravel() + rng.uniform(-0.5, 0.5, gv.size)
        x = noisy(ray(uu, vv) * o.z, None)
        tr_a.append(x[:, None] + motion(o)[None])
        obj_a += [k] * len(x)
        pos_a.append(np.column_stack([uu, vv]))
    return shared, tr_b, pix_b, obj_b, np.concatenate(tr_a), np.array(obj_a), np.concatenate(pos_a)


def associate(objs, seed=0, p=P):
    shared, tr_b, pix_b, obj_b, tr_a, obj_a, pos_a = scene(objs, seed)
    m = associate_through_shared_frame(tr_a, shared, tr_b, pix_b, W, 1, p, p.ray_noise_ratio)
    pb = pix_b[m.ib]
    same = obj_a[m.ia] == obj_b[m.ib]
    close = np.hypot(pos_a[m.ia, 0] - pb % W, pos_a[m.ia, 1] - pb // W) <= 1.5
    return m, obj_a, same & close, same


def test_misplaced_objects_are_matched_to_their_own_pixels():
    objs = [Rect(5, 25, 6, 24, 5.0, (0.08, 0.0, 0.05)), Rect(35, 58, 20, 42, 4.0, (-0.06, 0.04, 0.0))]
    for seed in range(3):
        m, obj_a, correct, _ = associate(objs, seed)
        assert correct.mean() >= 0.97, (seed, correct.mean())
        assert len(m.ia) >= 0.8 * len(obj_a), (seed, len(m.ia), len(obj_a))  # a's whole surface is visible at h


def test_crossing_objects_moving_in_opposite_directions_are_not_swapped():
    # side by side and touching in the image, at nearly the same depth, moving towards each other
    objs = [Rect(8, 32, 10, 38, 5.0, (0.1, 0.0, 0.0)), Rect(32, 56, 10, 38, 5.05, (-0.1, 0.0, 0.0))]
    for seed in range(3):
        m, _, correct, same = associate(objs, seed)
        assert same.all(), (seed, int((~same).sum()))
        assert correct.mean() >= 0.95 and len(m.ia) > 100


def test_parallel_neighbours_keep_their_identities():
    # touching, same motion: only position separates them
    objs = [Rect(8, 32, 10, 38, 5.0, (0.05, 0.02, 0.0)), Rect(32, 56, 10, 38, 5.3, (0.05, 0.02, 0.0))]
    for seed in range(3):
        m, _, correct, same = associate(objs, seed)
        assert (~same).sum() <= 0.01 * len(same), (seed, int((~same).sum()))
        assert correct.mean() >= 0.95


def test_object_that_left_before_the_shared_frame_stays_unmatched():
    objs = [Rect(8, 28, 10, 38, 5.0, (0.05, 0.0, 0.0)), Rect(36, 56, 10, 38, 5.0, (0.05, 0.0, 0.0), in_h=False)]
    m, obj_a, correct, _ = associate(objs)
    assert not np.isin(m.ia, np.flatnonzero(obj_a == 1)).any()
    assert correct.mean() >= 0.95 and np.isin(m.ia, np.flatnonzero(obj_a == 0)).sum() > 50


def test_points_hidden_at_the_shared_frame_are_not_matched_to_their_occluder():
    # the far object's left half is hidden behind a nearer one moving alike: motion cannot tell them apart
    # 7 % nearer: ray compression alone (x 1/3) would leave it inside the gate
    objs = [Rect(10, 50, 10, 38, 5.0, (0.04, 0.0, 0.0)), Rect(6, 30, 6, 42, 4.65, (0.04, 0.0, 0.0))]
    shared, _, _, _, tr_a, obj_a, pos_a = scene(objs)
    hidden = (obj_a == 0) & (pos_a[:, 0] < 29.5) & (pos_a[:, 1] >= 6) & (pos_a[:, 1] < 41.5)
    m, _, correct, same = associate(objs)
    assert hidden.sum() > 50 and hidden[m.ia].sum() <= 0.05 * hidden.sum()
    without = associate(objs, p=P.model_copy(update={"occlusion_rel": 1.0}))[0]
    assert hidden[without.ia].sum() >= 0.5 * hidden.sum()  # the one-sided test is what keeps them out


def test_empty_and_single_time_inputs():
    objs = [Rect(5, 25, 6, 24, 5.0, (0.08, 0.0, 0.05))]
    shared, tr_b, pix_b, _, tr_a, _, _ = scene(objs)
    for na, nb in ((0, 5), (5, 0)):
        r = associate_through_shared_frame(tr_a[:na], shared, tr_b[:nb], pix_b[:nb], W, 1, P, 3.0)
        assert len(r.ia) == 0
    r = associate_through_shared_frame(tr_a[:, :1], shared, tr_b[:, :1], pix_b, W, 1, P, 3.0)
    assert len(r.ia) > 0 and np.all(r.dir_deg == 0)
    assert len(np.unique(r.ib)) == len(r.ib) and len(np.unique(r.ia)) == len(r.ia)  # one-to-one
