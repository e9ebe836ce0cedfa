"""Tracklet seeding and cross-chunk association (eq. 3-4) on planted scenes scored against the planted truth.

Planted tracklets look like a predictor's: moving objects are ellipsoids ray-cast into dense pixel patches at depth
3-10 m; a's seeds sample the surface seen by a's reference camera 6 frames before Omega, b's the surface seen by
another camera at Omega's first time, so exact partners never exist, only near ones. Tracklets follow each
object's rigid motion over T = 4 frames (2-5 % of depth per frame). b can carry the predictor's misplacement: per
object an offset of 8 % of depth, mostly along b's viewing ray, plus a 2 deg rotation about the object centre.
Both sides get 0.5 % depth noise along the ray per tracklet and 0.1 % per time and axis.

A pair is a true partner when both lie on the same object and their planted points at Omega[0] are within one
seed-grid spacing on the surface (stride x depth / (f cos incidence), the coarser of the two seeds'). Precision
is over the returned matches; recall divides the correct matches by the largest one-to-one set of true partners.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import maximum_bipartite_matching
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from stages.geometry.static_anchors import confidence_gate
from stages.geometry.tracklets import Association, AssociationParams, associate_tracklets, seed_stride, \
    seed_tracklets

T, TAU_A = 4, -6  # overlap length; a's reference frame, frames before Omega[0]
P = AssociationParams(max_seeds=800)  # ~3 px stride on these small images: spacing ~1.4 % of depth > the noise


@dataclass(frozen=True)
class Cam:
    w: int = 256
    h: int = 192
    f: float = 220.0

    @property
    def dirs(self) -> np.ndarray:
        """(h*w, 3) camera-frame ray directions (z = 1)."""
        u, v = np.meshgrid((np.arange(self.w) - (self.w - 1) / 2) / self.f,
                           (np.arange(self.h) - (self.h - 1) / 2) / self.f)
        return np.stack([u, v, np.ones_like(u)], axis=-1).reshape(-1, 3)


CAM = Cam()
CAM_B_R = Rotation.from_rotvec(np.radians([0.8, -1.5, 0.4])).as_matrix()
CAM_B_T = np.array([0.25, -0.05, 0.3])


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


def render(objs: list[Obj], cam_R: np.ndarray, cam_t: np.ndarray, tau: float, cam: Cam):
    """Ray-cast at time tau: object index per pixel (-1 background), unit-sphere coordinates (h*w, 3) and the
    pixel's footprint on the surface, depth / (f cos incidence) clipped at 3x frontal (h*w,)."""
    d = cam.dirs @ cam_R.T
    best, who, y, foot = np.full(len(d), np.inf), np.full(len(d), -1), np.zeros((len(d), 3)), np.zeros(len(d))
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
        foot[hit] = s[hit] / cam.f / np.maximum(cos, 1 / 3)
    return who, y, foot


def trajectories(objs: list[Obj], who: np.ndarray, y: np.ndarray, misplaced: bool) -> np.ndarray:
    """(n, T, 3) positions over Omega of the surface points (who, y), with b's misplacement when asked."""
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
    spacing: np.ndarray  # (n,) the seed grid's spacing on the surface at the seed


def observe(objs, cam_R, cam_t, tau, misplaced, rng, p, cam=CAM, visible=None) -> Side:
    """Render, trace, add noise and seed one chunk's reference image."""
    keep = [k for k, o in enumerate(objs) if visible is None or visible(o)]
    who, y, foot = render([objs[k] for k in keep], cam_R, cam_t, tau, cam)
    who = np.array(keep + [-1])[who]  # render's -1 picks the appended -1
    X, truth = trajectories(objs, who, y, misplaced), trajectories(objs, who, y, False)[:, 0]
    ray = X[:, 0] - cam_t
    depth = np.where(who >= 0, np.linalg.norm(ray, axis=1), 10.0)
    X = X + (rng.normal(0, 0.005, len(X)) * depth)[:, None, None] * (ray / depth[:, None])[:, None, :]
    X = X + rng.normal(0, 0.001, X.shape) * depth[:, None, None]
    disp = np.where(who >= 0, np.linalg.norm(X[:, -1] - X[:, 0], axis=1) / depth, 0.0)
    conf = 1.0 + np.exp(rng.normal(0, 0.5, cam.h * cam.w))
    shape = (cam.h, cam.w)
    seeds, region = seed_tracklets(conf.reshape(shape), disp.reshape(shape), np.ones(shape, bool), p)
    n_cand = int((confidence_gate(conf, p.gamma_c)[0] & (disp > p.min_displacement_rel)).sum())
    stride = seed_stride(n_cand, p.max_seeds)
    return Side(X[seeds], truth[seeds], who[seeds], depth[seeds], region, stride * foot[seeds])


def pair(objs, rng, p=P, misplaced=True, cam=CAM) -> tuple[Side, Side]:
    a = observe(objs, np.eye(3), np.zeros(3), TAU_A, False, rng, p, cam)
    b = observe(objs, CAM_B_R, CAM_B_T, 0, misplaced, rng, p, cam, visible=lambda o: o.in_b)
    return a, b


def run(a: Side, b: Side, p: AssociationParams = P) -> Association:
    return associate_tracklets(a.tracks, b.tracks, a.depth, b.depth, a.region, b.region, p)


def score(a: Side, b: Side, res: Association) -> dict:
    """Precision, recall and cross-object matches of ``res`` against the planted truth (module docstring)."""
    pairs = cKDTree(a.truth).sparse_distance_matrix(cKDTree(b.truth), 3 * max(a.spacing.max(), b.spacing.max()),
                                                    output_type="ndarray")
    i, j = pairs["i"], pairs["j"]
    ok = (a.obj[i] == b.obj[j]) & (pairs["v"] <= np.maximum(a.spacing[i], b.spacing[j]))
    G = csr_matrix((np.ones(ok.sum()), (i[ok], j[ok])), shape=(len(a.obj), len(b.obj)))
    best = int((maximum_bipartite_matching(G, perm_type="column") >= 0).sum()) if ok.any() else 0
    same = a.obj[res.ia] == b.obj[res.ib]
    dist = np.linalg.norm(a.truth[res.ia] - b.truth[res.ib], axis=1)
    correct = same & (dist <= np.maximum(a.spacing[res.ia], b.spacing[res.ib]))
    n = len(res.ia)
    return dict(precision=correct.sum() / max(n, 1), recall=correct.sum() / max(best, 1), matches=n, partners=best,
                cross=int((~same).sum()))


def unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def misplace(o: Obj, rng, offset_rel: float = 0.08, rot_deg: float = 2.0) -> None:
    """b's predictor error for o: an offset of offset_rel x depth mostly along b's ray, a rotation about its centre."""
    ray = o.centre - CAM_B_T
    o.err_t = offset_rel * np.linalg.norm(ray) * rng.choice([-1, 1]) * unit(unit(ray) + 0.35 * rng.normal(size=3))
    o.err_R = Rotation.from_rotvec(np.radians(rot_deg) * unit(rng.normal(size=3))).as_matrix()


def random_scene(seed: int, n_obj: int = 6, cam: Cam = CAM, misplaced: bool = True) -> list[Obj]:
    """n_obj ellipsoids anywhere in view at depth 3-10 m, 5-12 % of depth in size, moving 2-5 % of depth a frame,
    spinning ~1 deg a frame; they touch and occlude each other."""
    rng = np.random.default_rng(seed)
    objs = []
    for _ in range(n_obj):
        depth = rng.uniform(3, 10)
        px = rng.uniform(0.15, 0.85, 2) * [cam.w, cam.h] - [(cam.w - 1) / 2, (cam.h - 1) / 2]
        o = Obj(depth * np.r_[px / cam.f, 1.0], depth * rng.uniform(0.05, 0.12, 3),
                depth * rng.uniform(0.02, 0.05) * unit(rng.normal(size=3)),
                Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix(),
                np.radians(1.0) * rng.normal(size=3))
        misplace(o, rng)
        objs.append(o)
    return objs


# ---------------------------------------------------------------------------------------------------- association

@pytest.mark.parametrize("seed", [0, 1, 2])
def test_misplaced_objects_precision_and_recall(seed):
    a, b = pair(random_scene(seed), np.random.default_rng(100 + seed))
    s = score(a, b, run(a, b))
    assert s["partners"] > 300, s
    assert s["precision"] >= 0.95 and s["recall"] >= 0.7, s


def test_compensation_matters_and_is_harmless_without_misplacement():
    """Without compensation the misplaced scenes give clearly lower precision; without misplacement compensation
    costs (almost) nothing."""
    off = P.model_copy(update={"compensate": False})
    for seed in range(3):
        a, b = pair(random_scene(seed), np.random.default_rng(100 + seed))
        on_, off_ = score(a, b, run(a, b)), score(a, b, run(a, b, off))
        assert off_["precision"] < on_["precision"] - 0.3 and off_["recall"] < 0.2, (on_, off_)
        a, b = pair(random_scene(seed), np.random.default_rng(100 + seed), misplaced=False)
        res = run(a, b)
        on_, off_ = score(a, b, res), score(a, b, run(a, b, off))
        assert on_["precision"] >= off_["precision"] - 0.03 and on_["recall"] >= off_["recall"] - 0.03, (on_, off_)
        assert np.mean(np.all(res.offset == 0, axis=1)) >= 0.9  # a registration that is right stays put


def test_crossing_opposite_directions_not_swapped():
    """Two lens-shaped objects crossing at Omega[0] in opposite directions, 2 % of depth apart in depth: an
    endpoint-only matcher swaps ~17 of ~320 here, the motion cues none."""
    d = 6.0
    lens = np.array([0.09, 0.09, 0.03]) * d
    o1 = Obj(np.array([0.0, 0.0, d]), lens * [0.8, 0.8, 1], np.array([0.04 * d, 0, 0]))
    o2 = Obj(np.array([0.0, 0.0, 1.02 * d]), lens, np.array([-0.04 * d, 0, 0]))
    a, b = pair([o1, o2], np.random.default_rng(3), misplaced=False)
    near = cKDTree(b.tracks[b.obj == 1, 0]).query(a.tracks[a.obj == 0, 0])[0] / a.depth[a.obj == 0]
    assert (near < P.gate_rel).sum() > 50  # the crossing really puts the objects within each other's gate
    s = score(a, b, run(a, b))
    assert s["cross"] == 0, s
    assert s["precision"] >= 0.9 and s["recall"] >= 0.7, s


def test_leaving_object_stays_unmatched():
    """An object seen only by a (it left before b's reference frame) right beside one that stays: no link."""
    d = 5.0
    stay = Obj(np.array([0.0, 0.0, d]), np.array([0.1, 0.08, 0.06]) * d, np.array([0.0, 0.03 * d, 0.0]))
    gone = Obj(np.array([0.185 * d, 0.0, 1.01 * d]), np.array([0.08, 0.08, 0.06]) * d,
               np.array([0.035 * d, 0.0, 0.01 * d]), in_b=False)
    a, b = pair([stay, gone], np.random.default_rng(4), misplaced=False)
    near = cKDTree(b.tracks[:, 0]).query(a.tracks[a.obj == 1, 0])[0] / a.depth[a.obj == 1]
    assert (near < P.gate_rel).sum() >= 5  # the staying object really is within the gate of the leaving one
    res = run(a, b)
    assert not (a.obj[res.ia] == 1).any()
    s = score(a, b, res)
    assert s["precision"] >= 0.95 and s["recall"] >= 0.7, s


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_leaving_object_beside_a_parallel_mover_stays_unmatched(seed):
    """The object that left moves like its (misplaced) neighbour and has its shape: its best fit in b is the
    neighbour's surface, which the neighbour's own fit claims first, so it is neither moved nor linked."""
    rng = np.random.default_rng(30 + seed)
    d = rng.uniform(4, 8)
    v = 0.03 * d * unit(rng.normal(size=3))
    axes = np.array([0.08, 0.1, 0.07]) * d
    stay = Obj(np.array([-0.1 * d, 0.0, d]), axes * 1.1, v.copy())
    gone = Obj(np.array([0.09 * d, 0.0, 1.0 * d]), axes, v.copy(), in_b=False)
    misplace(stay, rng)
    a, b = pair([stay, gone], rng)
    res = run(a, b)
    assert not (a.obj[res.ia] == 1).any()
    s = score(a, b, res)
    assert s["precision"] >= 0.9 and s["recall"] >= 0.7, s


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_parallel_neighbours_keep_identity(seed):
    """Two misplaced, equally shaped objects side by side (4 % of depth apart) moving in parallel keep their
    identities: neither one's compensation is driven by the other."""
    rng = np.random.default_rng(10 + seed)
    d = rng.uniform(4, 8)
    v = 0.03 * d * unit(rng.normal(size=3))
    axes = np.array([0.08, 0.1, 0.07]) * d
    objs = [Obj(np.array([-0.1 * d, 0.0, d]), axes, v.copy()), Obj(np.array([0.1 * d, 0.0, 1.02 * d]), axes, v.copy())]
    for o in objs:
        misplace(o, rng)
    a, b = pair(objs, rng)
    s = score(a, b, run(a, b))
    assert s["cross"] == 0, s
    assert s["precision"] >= 0.9 and s["recall"] >= 0.7, s


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_touching_objects_in_one_region_get_their_own_offsets(seed):
    """Two misplaced objects overlapping in a's image (one region) but moving differently: each gets its own
    offset (one offset for the region would leave one object unmatched)."""
    rng = np.random.default_rng(20 + seed)
    d = 6.0
    v1, v2 = 0.03 * d * unit(np.array([1.0, 0.3, 0.2])), 0.03 * d * unit(np.array([-0.4, 1.0, -0.3]))
    R1, R2 = (Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix() for _ in range(2))
    objs = [Obj(np.array([-0.05 * d, 0.0, d]) - TAU_A * v1, np.array([0.1, 0.09, 0.07]) * d, v1, R1),
            Obj(np.array([0.1 * d, 0.03 * d, 1.1 * d]) - TAU_A * v2, np.array([0.09, 0.1, 0.08]) * d, v2, R2)]
    for o in objs:
        misplace(o, rng)
    a, b = pair(objs, rng)
    assert len(np.unique(a.region)) == 1
    res = run(a, b)
    s = score(a, b, res)
    assert s["precision"] >= 0.93 and s["recall"] >= 0.8, s
    for k in range(2):
        assert (a.obj[res.ia] == k).sum() >= 0.7 * (a.obj == k).sum(), s


def test_flat_patch_is_not_slid():
    """A thin disc misplaced by 8 % plus a 4 % slide along itself: its surface cannot pin the slide, so it is not
    moved (and, still misplaced, not linked) rather than slid to a wrong place."""
    for seed in range(3):
        rng = np.random.default_rng(40 + seed)
        d = rng.uniform(4, 8)
        disc = Obj(np.array([0.0, 0.0, d]), np.array([0.12, 0.1, 0.004]) * d, 0.03 * d * unit(rng.normal(size=3)),
                   Rotation.from_rotvec(np.radians(rng.uniform(-20, 20, 3))).as_matrix())
        misplace(disc, rng)
        disc.err_t = disc.err_t + 0.04 * d * unit(np.r_[rng.normal(size=2), 0])
        a, b = pair([disc], rng)
        res = run(a, b)
        assert np.all(res.offset == 0) and score(a, b, res)["matches"] <= 10


def test_single_time_and_empty_inputs():
    a, b = pair(random_scene(5), np.random.default_rng(5), misplaced=False)
    res = associate_tracklets(a.tracks[:, :1], b.tracks[:, :1], a.depth, b.depth, a.region, b.region, P)
    assert len(res.ia) > 100 and np.all(res.dir_deg == 0)
    assert len(np.unique(res.ia)) == len(res.ia) and len(np.unique(res.ib)) == len(res.ib)
    for na, nb in ((0, 5), (5, 0), (0, 0)):
        r = associate_tracklets(np.zeros((na, T, 3)), np.ones((nb, T, 3)), np.ones(na), np.ones(nb),
                                np.zeros(na, int), np.zeros(nb, int), P)
        assert r.ia.shape == (0,) and r.offset.shape == (0, 3) and r.n_gated == 0


def test_result_fields_consistent():
    a, b = pair(random_scene(0), np.random.default_rng(100))
    res = run(a, b)
    M = len(res.ia)
    assert res.ib.shape == res.cost.shape == res.traj_rel.shape == res.dir_deg.shape == (M,) and M > 300
    assert res.offset.shape == (M, 3) and np.median(np.linalg.norm(res.offset, axis=1) / a.depth[res.ia]) > 0.05
    assert len(np.unique(res.ia)) == M and len(np.unique(res.ib)) == M
    assert np.all(res.traj_rel <= P.max_traj_rel) and np.all(res.cost < P.max_cost)
    assert res.n_gated >= M + res.n_rejected_traj + res.n_rejected_dir
    gap = np.linalg.norm(a.tracks[res.ia] + res.offset[:, None] - b.tracks[res.ib], axis=2).mean(axis=1)
    assert np.allclose(gap / (0.5 * (a.depth[res.ia] + b.depth[res.ib])), res.traj_rel)
    assert np.all(run(a, b, P.model_copy(update={"compensate": False})).offset == 0)


def test_4000_seeds_per_side():
    """Na = Nb = 4000, T = 4 (seeds subsampled to exactly 4000 per side): no swaps at full seed density. Its
    speed is measured in benchmarks/bench_junction.py, not here."""
    cam = Cam(320, 240, 275.0)
    p = P.model_copy(update={"max_seeds": 10 ** 6})  # every candidate, then 4000 at random
    a, b = pair(random_scene(1, n_obj=8, cam=cam), np.random.default_rng(7), p, cam=cam)
    rng = np.random.default_rng(0)
    keep = [np.sort(rng.choice(len(x.obj), 4000, replace=False)) for x in (a, b)]
    a, b = (Side(*(v[k] for v in vars(x).values())) for x, k in zip((a, b), keep))
    s = score(a, b, run(a, b, p))
    assert s["cross"] == 0 and s["matches"] > 2000, s  # (random seeds: the grid spacing of score() does not apply)


# ---------------------------------------------------------------------------------------------------- seeding

def test_seeds_cover_every_region_and_respect_max_seeds():
    H, W = 192, 256
    disp = np.zeros((H, W))
    disp[20:120, 30:200] = 0.05  # a big moving region (17000 px)
    disp[150:152, 10] = 0.05  # a 2-pixel region
    disp[160, 100:103] = 0.05  # a 3-pixel region
    disp[180:190, 240:250] = 0.05  # 100 px
    p = AssociationParams(max_seeds=500)
    seeds, region = seed_tracklets(np.full((H, W), 3.0), disp, np.ones((H, W), bool), p)
    assert len(np.unique(region)) == 4 and region.min() == 0 and len(seeds) == len(region)
    assert 400 <= len(seeds) <= 520
    for rows, cols in [(slice(150, 152), slice(10, 11)), (slice(160, 161), slice(100, 103))]:
        mask = np.zeros((H, W), bool)
        mask[rows, cols] = True
        assert mask.reshape(-1)[seeds].sum() == 1
    s = seed_stride(17105, 500)
    assert s == 6 and 17105 / s ** 2 <= 500 < 17105 / (s - 1) ** 2 and seed_stride(0, 500) == 1
    big = np.zeros((H, W), bool)
    big[20:120, 30:200] = True
    ys, xs = np.divmod(seeds[big.reshape(-1)[seeds]], W)
    assert set(np.diff(np.unique(ys))) == {s} and set(np.diff(np.unique(xs))) == {s}  # a regular grid


def test_static_background_gives_no_seeds():
    rng = np.random.default_rng(0)
    disp = rng.uniform(0, 0.0099, (192, 256))  # below min_displacement_rel = 0.01 everywhere
    conf = 1 + np.exp(rng.normal(0, 1, disp.shape))
    seeds, region = seed_tracklets(conf, disp, np.ones(disp.shape, bool), P)
    assert seeds.size == 0 and region.size == 0
    disp[50:60, 50:60] = 0.02
    seeds, region = seed_tracklets(conf, disp, np.ones(disp.shape, bool), P)
    assert seeds.size > 0 and np.all(disp.reshape(-1)[seeds] > 0.01) and np.all(region == 0)


def test_confidence_gate_and_validity():
    H, W = 192, 256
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
    assert seeds.size == H * 64 and np.all((seeds % W >= 64) & (seeds % W < 128))
    assert seed_tracklets(conf, disp, np.zeros((H, W), bool), p)[0].size == 0
