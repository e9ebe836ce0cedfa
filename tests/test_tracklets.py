"""Tracklet seeding and cross-chunk association (eq. 3-4) on planted, ground-truth-scored scenes.

Planted scenes look like the predictor's tracklets: moving objects are ellipsoids ray-cast into dense pixel patches
(depth 3-10 m), a's seeds sample the surface seen by a's reference camera at its reference time (6 frames before
Omega), b's the surface seen by another camera at Omega's first time, so exact partners never exist, only near
ones. Tracklets follow the object's rigid motion over T = 4 frames (2-5 % of depth per frame). b's side carries
the predictor's misplacement when asked: per object an offset of ``offset_rel`` x depth, mostly along the viewing
ray, plus a rotation about the object centre; both sides get 0.5 % depth noise along the ray per tracklet and
0.1 % per time. A match is correct when both tracklets lie on the same object and their planted (true) points at
Omega's first time are within one seed-grid spacing (the coarser side's stride x depth / f); recall counts the a seeds that have such
a partner among b's seeds.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import pytest
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import maximum_bipartite_matching
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from stages.geometry.overlap_registration import confidence_gate

from stages.geometry.tracklets import (
    Association,
    AssociationParams,
    associate_tracklets,
    seed_stride,
    seed_tracklets,
)

W, H, FOCAL, T = 256, 192, 220.0, 4
TAU_A = -6  # a's reference frame, frames before Omega[0]
DIRS = np.stack([*np.meshgrid((np.arange(W) - (W - 1) / 2) / FOCAL, (np.arange(H) - (H - 1) / 2) / FOCAL),
                 np.ones((H, W))], axis=-1).reshape(-1, 3)  # camera-frame ray directions, (H*W, 3)


@dataclass
class Obj:
    centre: np.ndarray  # (3,) at Omega[0], a's camera frame
    axes: np.ndarray  # (3,) semi-axes, metres
    vel: np.ndarray  # (3,) per frame
    R0: np.ndarray = field(default_factory=lambda: np.eye(3))
    spin: np.ndarray = field(default_factory=lambda: np.zeros(3))  # rotation vector per frame
    in_b: bool = True
    err_t: np.ndarray = field(default_factory=lambda: np.zeros(3))  # b's misplacement offset
    err_R: np.ndarray = field(default_factory=lambda: np.eye(3))  # b's misplacement rotation about the centre

    def pose(self, tau: float) -> tuple[np.ndarray, np.ndarray]:
        return Rotation.from_rotvec(self.spin * tau).as_matrix() @ self.R0, self.centre + self.vel * tau


def render(objs: list[Obj], cam_R: np.ndarray, cam_t: np.ndarray, tau: float
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray-cast the objects at time tau: object index per pixel (H*W,) (-1 background), unit-sphere coordinates
    (H*W, 3) and the pixel's footprint on the surface, depth / (f cos(incidence)) (H*W,), clipped at 3x frontal."""
    d = DIRS @ cam_R.T
    best, who, y = np.full(len(d), np.inf), np.full(len(d), -1), np.zeros((len(d), 3))
    foot = np.zeros(len(d))
    for k, o in enumerate(objs):
        R, c = o.pose(tau)
        oo, dd = (R.T @ (cam_t - c)) / o.axes, (d @ R) / o.axes
        qa, qb, qc = (dd ** 2).sum(1), 2 * dd @ oo, oo @ oo - 1
        disc = qb ** 2 - 4 * qa * qc
        s = (-qb - np.sqrt(np.maximum(disc, 0))) / (2 * qa)
        hit = (disc > 0) & (s > 0) & (s < best)
        best[hit], who[hit], y[hit] = s[hit], k, oo + s[hit, None] * dd[hit]
        n = (y[hit] / o.axes) @ R.T
        cos = np.abs((n * d[hit]).sum(1)) / np.linalg.norm(n, axis=1) / np.linalg.norm(d[hit], axis=1)
        foot[hit] = s[hit] / FOCAL / np.maximum(cos, 1 / 3)
    return who, y, foot


def trajectories(objs: list[Obj], who: np.ndarray, y: np.ndarray, misplaced: bool) -> np.ndarray:
    """(n, T, 3) positions over Omega of the surface points (who, y); with b's misplacement when asked."""
    X = np.zeros((len(who), T, 3))
    for k, o in enumerate(objs):
        m = who == k
        for t in range(T):
            R, c = o.pose(t)
            p = c + (y[m] * o.axes) @ R.T
            X[m, t] = (c + (p - c) @ o.err_R.T + o.err_t) if misplaced else p
    return X


@dataclass
class Side:
    tracks: np.ndarray  # observed (n, T, 3)
    truth: np.ndarray  # planted positions at Omega[0] (n, 3)
    obj: np.ndarray  # (n,)
    depth: np.ndarray  # (n,)
    region: np.ndarray  # (n,)
    spacing: np.ndarray  # (n,) the seed grid's spacing on the surface at the seed: stride x pixel footprint


def observe(objs, cam_R, cam_t, tau, misplaced, rng, p: AssociationParams, visible=None) -> Side:
    """Render, trace, add noise and seed one chunk's reference image."""
    keep = [k for k, o in enumerate(objs) if visible is None or visible(o)]
    who, y, foot = render([objs[k] for k in keep], cam_R, cam_t, tau)
    who = np.array(keep + [-1])[who]  # render's -1 picks the appended -1
    X = trajectories(objs, who, y, misplaced)
    truth = trajectories(objs, who, y, False)[:, 0]
    on = who >= 0
    ray = X[:, 0] - cam_t
    depth = np.where(on, np.linalg.norm(ray, axis=1), 10.0)
    X = X + (rng.normal(0, 0.005, len(X)) * depth)[:, None, None] * (ray / depth[:, None])[:, None, :]
    X = X + rng.normal(0, 0.001, X.shape) * depth[:, None, None]
    disp = np.where(on, np.linalg.norm(X[:, -1] - X[:, 0], axis=1) / depth, 0.0)
    conf = 1.0 + np.exp(rng.normal(0, 0.5, H * W))
    seeds, region = seed_tracklets(conf.reshape(H, W), disp.reshape(H, W), np.ones((H, W), bool), p)
    n_cand = int((confidence_gate(conf, p.gamma_c)[0] & (disp > p.min_displacement_rel)).sum())
    return Side(X[seeds], truth[seeds], who[seeds], depth[seeds], region,
                seed_stride(n_cand, p.max_seeds) * foot[seeds])


CAM_B_R = Rotation.from_rotvec(np.radians([0.8, -1.5, 0.4])).as_matrix()
CAM_B_T = np.array([0.25, -0.05, 0.3])


def pair(objs, rng, p, misplaced=True, visible_b=None) -> tuple[Side, Side]:
    a = observe(objs, np.eye(3), np.zeros(3), TAU_A, False, rng, p)
    b = observe(objs, CAM_B_R, CAM_B_T, 0, misplaced, rng, p, visible=visible_b or (lambda o: o.in_b))
    return a, b


def run(a: Side, b: Side, p: AssociationParams) -> Association:
    return associate_tracklets(a.tracks, b.tracks, a.depth, b.depth, a.region, b.region, p)


def score(a: Side, b: Side, res: Association) -> dict:
    """Precision, recall and cross-object matches of ``res`` against the planted truth.

    A pair is a true partner when both lie on the same object and their planted points at Omega[0] are within the
    coarser of the two seeds' grid spacings on the surface. Recall divides the correct matches by the size of the
    largest one-to-one matching of true partners (so a sparser b does not count against it).
    """
    pairs = cKDTree(a.truth).sparse_distance_matrix(cKDTree(b.truth), 3 * max(a.spacing.max(), b.spacing.max()),
                                                    output_type="ndarray")
    i, j = pairs["i"], pairs["j"]
    ok = (a.obj[i] == b.obj[j]) & (pairs["v"] <= np.maximum(a.spacing[i], b.spacing[j]))
    G = csr_matrix((np.ones(ok.sum()), (i[ok], j[ok])), shape=(len(a.obj), len(b.obj)))
    best = int((maximum_bipartite_matching(G, perm_type="column") >= 0).sum()) if ok.any() else 0
    same = a.obj[res.ia] == b.obj[res.ib]
    tol = np.maximum(a.spacing[res.ia], b.spacing[res.ib])
    correct = same & (np.linalg.norm(a.truth[res.ia] - b.truth[res.ib], axis=1) <= tol)
    n = len(res.ia)
    return dict(precision=correct.sum() / max(n, 1), recall=correct.sum() / max(best, 1), matches=n,
                partners=best, cross=int((~same).sum()))


def random_unit(rng, n=3):
    v = rng.normal(size=n)
    return v / np.linalg.norm(v)


def misplace(o: Obj, rng, offset_rel: float, rot_deg: float, cam_t=CAM_B_T) -> None:
    """b's predictor error for o: an offset of offset_rel x depth mostly along b's ray, a rotation about its centre."""
    ray = o.centre - cam_t
    d = np.linalg.norm(ray)
    o.err_t = offset_rel * d * rng.choice([-1, 1]) * random_unit_like(ray / d + 0.35 * rng.normal(size=3))
    o.err_R = Rotation.from_rotvec(np.radians(rot_deg) * random_unit(rng)).as_matrix()


def random_unit_like(v):
    return v / np.linalg.norm(v)


def random_scene(seed: int, n_obj: int = 6, offset_rel: float = 0.08, rot_deg: float = 2.0) -> list[Obj]:
    """n_obj ellipsoids anywhere in view at depth 3-10 m, 5-12 % of depth in size, moving 2-5 % of depth a frame."""
    rng = np.random.default_rng(seed)
    objs = []
    for _ in range(n_obj):
        depth = rng.uniform(3, 10)
        px = np.array([rng.uniform(0.15, 0.85) * W - (W - 1) / 2, rng.uniform(0.15, 0.85) * H - (H - 1) / 2])
        centre = depth * np.array([px[0] / FOCAL, px[1] / FOCAL, 1.0])
        o = Obj(centre, depth * rng.uniform(0.05, 0.12, 3), depth * rng.uniform(0.02, 0.05) * random_unit(rng),
                Rotation.random(random_state=rng.integers(1 << 31)).as_matrix(), np.radians(1.0) * rng.normal(size=3))
        misplace(o, rng, offset_rel, rot_deg)
        objs.append(o)
    return objs


P = AssociationParams(max_seeds=800)


# ---------------------------------------------------------------------------------------------------- association

@pytest.mark.parametrize("seed", [0, 1, 2])
def test_misplaced_objects_precision_and_recall(seed):
    objs = random_scene(seed)
    a, b = pair(objs, np.random.default_rng(100 + seed), P)
    s = score(a, b, run(a, b, P))
    assert s["partners"] > 300
    assert s["precision"] >= 0.95, s
    assert s["recall"] >= 0.7, s


def test_compensation_matters():
    """The same misplaced scenes without compensation: clearly lower precision (and recall)."""
    on, off = [], []
    for seed in range(3):
        a, b = pair(random_scene(seed), np.random.default_rng(100 + seed), P)
        on.append(score(a, b, run(a, b, P)))
        off.append(score(a, b, run(a, b, P.model_copy(update={"compensate": False}))))
    prec_on = np.mean([s["precision"] for s in on])
    prec_off = np.mean([s["precision"] for s in off])
    assert prec_off < prec_on - 0.2, (on, off)
    assert np.mean([s["recall"] for s in off]) < 0.5 * np.mean([s["recall"] for s in on])


def test_crossing_opposite_directions_not_swapped():
    """Two lens-shaped objects crossing at Omega[0] in opposite directions, 2 % of depth apart: never swapped (an
    endpoint-only matcher swaps ~17 of ~320 here: ~80 of a's first object lie within the gate of b's second)."""
    rng = np.random.default_rng(3)
    d = 6.0
    flat = np.array([0.09, 0.09, 0.03]) * d
    o1 = Obj(np.array([0.0, 0.0, d]), flat * [0.8, 0.8, 1], np.array([0.04 * d, 0, 0]))
    o2 = Obj(np.array([0.0, 0.0, 1.02 * d]), flat, np.array([-0.04 * d, 0, 0]))
    a, b = pair([o1, o2], rng, P, misplaced=False)
    near = cKDTree(b.tracks[b.obj == 1, 0]).query(a.tracks[a.obj == 0, 0])[0] / a.depth[a.obj == 0]
    assert (near < P.gate_rel).sum() > 50  # the crossing really puts the objects within each other's gate
    s = score(a, b, run(a, b, P))
    assert s["cross"] == 0, s
    assert s["precision"] >= 0.93 and s["recall"] >= 0.7, s


def test_leaving_object_stays_unmatched():
    """An object present only in a (it left before b's reference frame), another one within the gate: no link."""
    rng = np.random.default_rng(4)
    d = 5.0
    stay = Obj(np.array([0.0, 0.0, d]), np.array([0.1, 0.08, 0.06]) * d, np.array([0.0, 0.03 * d, 0.0]))
    gone = Obj(np.array([0.185 * d, 0.0, 1.01 * d]), np.array([0.08, 0.08, 0.06]) * d,
               np.array([0.035 * d, 0.0, 0.01 * d]), in_b=False)
    a, b = pair([stay, gone], rng, P, misplaced=False)
    near = cKDTree(b.tracks[:, 0]).query(a.tracks[a.obj == 1, 0])[0] / a.depth[a.obj == 1]
    assert (near < P.gate_rel).sum() >= 5  # the staying object really is within the gate of the leaving one
    res = run(a, b, P)
    assert not (a.obj[res.ia] == 1).any()
    s = score(a, b, res)
    assert s["precision"] >= 0.95 and s["recall"] >= 0.7, s


def test_parallel_neighbours_keep_identity():
    """Two misplaced objects side by side (gap 4 % of depth) moving in parallel keep their identities."""
    for seed in range(3):
        rng = np.random.default_rng(10 + seed)
        d = rng.uniform(4, 8)
        v = 0.03 * d * random_unit(rng)
        axes = np.array([0.08, 0.1, 0.07]) * d
        o1 = Obj(np.array([-0.1 * d, 0.0, d]), axes, v.copy())
        o2 = Obj(np.array([0.1 * d, 0.0, 1.02 * d]), axes, v.copy())
        for o in (o1, o2):
            misplace(o, rng, 0.08, 2.0)
        a, b = pair([o1, o2], rng, P)
        s = score(a, b, run(a, b, P))
        assert s["cross"] == 0, s
        assert s["precision"] >= 0.95 and s["recall"] >= 0.7, s


def test_single_time_and_empty_inputs():
    a, b = pair(random_scene(5, offset_rel=0.0, rot_deg=0.0), np.random.default_rng(5), P, misplaced=False)
    res = associate_tracklets(a.tracks[:, :1], b.tracks[:, :1], a.depth, b.depth, a.region, b.region, P)
    assert len(res.ia) > 100 and np.all(res.dir_deg == 0)
    assert len(np.unique(res.ia)) == len(res.ia) and len(np.unique(res.ib)) == len(res.ib)
    for na, nb in ((0, 5), (5, 0), (0, 0)):
        r = associate_tracklets(np.zeros((na, T, 3)), np.ones((nb, T, 3)), np.ones(na), np.ones(nb),
                                np.zeros(na, int), np.zeros(nb, int), P)
        assert r.ia.shape == (0,) and r.offset.shape == (0, 3) and r.n_gated == 0


def test_result_fields_consistent():
    a, b = pair(random_scene(0), np.random.default_rng(100), P)
    res = run(a, b, P)
    M = len(res.ia)
    assert res.ib.shape == res.cost.shape == res.traj_rel.shape == res.dir_deg.shape == (M,)
    assert res.offset.shape == (M, 3) and np.abs(res.offset).max() > 0.01
    assert len(np.unique(res.ia)) == M and len(np.unique(res.ib)) == M
    assert np.all(res.traj_rel <= P.max_traj_rel) and np.all(res.cost < P.max_cost)
    assert res.n_gated >= M + res.n_rejected_traj + res.n_rejected_dir
    off = associate_tracklets(a.tracks, b.tracks, a.depth, b.depth, a.region, b.region,
                              P.model_copy(update={"compensate": False}))
    assert np.all(off.offset == 0)


def test_speed_4000():
    rng = np.random.default_rng(7)
    n = 4000
    base = rng.uniform(-3, 3, (n, 3)) + [0, 0, 7]
    vel = rng.normal(0, 0.1, (n, 3))
    ta = base[:, None] + vel[:, None] * np.arange(T)[None, :, None]
    tb = ta[rng.permutation(n)] + rng.normal(0, 0.02, (n, T, 3)) + [0.2, 0, 0.4]
    region = rng.integers(0, 12, n)
    depth = np.linalg.norm(ta[:, 0], axis=1)
    associate_tracklets(ta, tb, depth, depth, region, region, P)  # warm-up
    t0 = time.perf_counter()
    associate_tracklets(ta, tb, depth, depth, region, region, P)
    assert time.perf_counter() - t0 < 0.5


# ---------------------------------------------------------------------------------------------------- seeding

def test_seeds_cover_every_region_and_respect_max_seeds():
    disp = np.zeros((H, W))
    disp[20:120, 30:200] = 0.05  # a big moving region (17000 px)
    disp[150:152, 10:11] = 0.05  # a 2-pixel region
    disp[160, 100:103] = 0.05  # a 3-pixel region
    disp[180:190, 240:250] = 0.05  # 100 px
    conf = np.full((H, W), 3.0)
    p = AssociationParams(max_seeds=500)
    seeds, region = seed_tracklets(conf, disp, np.ones((H, W), bool), p)
    assert len(np.unique(region)) == 4 and region.min() == 0
    assert 400 <= len(seeds) <= 520
    for sl in [(slice(150, 152), slice(10, 11)), (slice(160, 161), slice(100, 103))]:
        mask = np.zeros((H, W), bool)
        mask[sl] = True
        assert mask.reshape(-1)[seeds].sum() == 1
    s = seed_stride(17000 + 100 + 5, 500)
    assert s == 6 and 17105 / s ** 2 <= 500 < 17105 / (s - 1) ** 2
    big = np.zeros((H, W), bool)
    big[20:120, 30:200] = True
    ys, xs = np.divmod(seeds[big.reshape(-1)[seeds]], W)
    assert set(np.diff(np.unique(ys))) == {s} and set(np.diff(np.unique(xs))) == {s}  # a regular grid


def test_static_background_gives_no_seeds():
    rng = np.random.default_rng(0)
    disp = rng.uniform(0, 0.009, (H, W))  # below min_displacement_rel = 0.01 everywhere
    conf = 1 + np.exp(rng.normal(0, 1, (H, W)))
    seeds, region = seed_tracklets(conf, disp, np.ones((H, W), bool), P)
    assert seeds.size == 0 and region.size == 0
    disp[50:60, 50:60] = 0.02
    seeds, region = seed_tracklets(conf, disp, np.ones((H, W), bool), P)
    assert seeds.size > 0 and np.all(disp.reshape(-1)[seeds] > 0.01)


def test_confidence_gate_and_validity():
    disp = np.full((H, W), 0.05)
    p = AssociationParams(max_seeds=H * W)
    seeds, _ = seed_tracklets(np.ones((H, W)), disp, np.ones((H, W), bool), p)  # uninformative: all pass
    assert seeds.size == H * W
    conf = np.full((H, W), 3.0)
    conf[:, :64] = 1.2  # excess 0.2 < 0.25 x median excess 2: gated out
    seeds, region = seed_tracklets(conf, disp, np.ones((H, W), bool), p)
    assert seeds.size == H * (W - 64) and np.all(seeds % W >= 64) and len(np.unique(region)) == 1
    valid = np.ones((H, W), bool)
    valid[:, 128:] = False
    seeds, _ = seed_tracklets(conf, disp, valid, p)
    assert np.all((seeds % W >= 64) & (seeds % W < 128))
    seeds, _ = seed_tracklets(conf, disp, np.zeros((H, W), bool), p)
    assert seeds.size == 0
