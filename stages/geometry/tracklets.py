"""Cross-chunk tracklet association in the aligned frame (LongDPM "Motion-Aware Trajectory Association", eq. 3-4).

Pure numpy / scipy, no I/O. For an adjacent pair (a, b) with overlap times Omega (T = |Omega|) each chunk gives
per-pixel tracklets of its reference frame, (N, T, 3) positions over Omega, b's already in a's frame (registered
Sim(3)). Every relative quantity is in units of the tracklet's own depth.

1. Seeds (:func:`seed_tracklets`): valid, confident (registration's ``confidence_gate``) and moving (displacement
   over Omega > ``min_displacement_rel``) pixels; regions are its 8-connected components; seeds are a regular
   grid (:func:`seed_stride`) on it plus, per region the grid misses, its pixel nearest the region's centroid.
2. Compensation (``compensate``). Predictors misplace each moving object rigidly and differently per chunk (a
   wrong depth of several %), so partners can sit farther apart than neighbours on one surface. a's regions are
   split into segments of 3D neighbours that move alike (a rigid offset leaves motion unchanged, so touching
   objects moving differently separate). Per segment, a and b tracklets within ``search_rel`` whose motions agree
   vote for their offset; zero and the best ``vote_peaks`` peaks are refined by a robust ICP on the stacked
   trajectories (position and motion must agree; Tukey weights annealed from 2 x ``inlier_rel`` to ``fine_rel``;
   point-to-plane steps on b's normals plus some point-to-point). The best Tukey score at ``fine_rel`` (mildly
   preferring small offsets) must beat staying put (zero) ``stay_margin`` times, with ``min_support`` inliers
   (gap <= ``inlier_rel``) on a surface pinning all three directions (``min_normal_spread``: small or flat patches
   slide along b's surface). Segments then claim greedily, best prior-weighted support first; one moves only
   while ``min_support_frac`` of its support lands on b tracklets no better segment claimed (a fit onto a foreign
   object, e.g. an object that left beside one moving in parallel, is dropped). Other segments keep the
   registration. Translation only: a 2-3 deg error moves an object of 10 % of depth by < 0.5 %, below the ICP's
   own bias (~0.3 %); a Kabsch refinement gained nothing on the planted tests.
3. Endpoint gate gamma_p: the ``max_candidates`` nearest b tracklets at Omega's first time within ``gate_rel``.
4. Separate rejections: mean trajectory gap > ``max_traj_rel`` x the pair's depth (mean of both); angle between
   the overall displacements x(T-1) - x(0) > ``max_dir_deg + atan(sigma / m)``, m the shorter displacement and
   sigma = ``dir_noise_rel`` x depth (a displacement m has ~sigma / m rad of direction noise), skipped when both
   are below sigma. T == 1 has no velocity or direction cue.
5. Cost (eq. 3): w_traj L_traj + w_vel L_vel + w_dir L_dir: mean gap / depth, mean |speed difference| per step /
   depth, (1 - cos) / 2 x m^2 / (m^2 + sigma^2) (the direction's reliability).
6. Assignment (eq. 4): exact one-to-one min-cost matching, a dummy column per a tracklet at ``max_cost``, so
   tracklets may stay unmatched (entries, exits, weak evidence).

Defaults assume predictor noise ~0.5-1 % of depth and misplacement ~8 % (the oracle predictor): ``fine_rel`` 1 %
sits at the noise, ``inlier_rel`` 2.5 % and ``gate_rel`` 3 % above a compensated partner's gap (noise + half a
grid spacing + fit error, <~ 2 %) yet well below an uncompensated one; ``max_traj_rel`` 2 % likewise;
``search_rel`` 20 % covers the difference of two chunks' 8 % errors; ``min_displacement_rel`` 1 % matches
registration's rigidity threshold; ``max_dir_deg`` 30 leaves room for 3 deg rotation errors and turning objects.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from pydantic import Field
from scipy.ndimage import uniform_filter
from scipy.sparse import csr_matrix, diags, hstack
from scipy.sparse.csgraph import connected_components, min_weight_full_bipartite_matching
from scipy.spatial import cKDTree

from pipeline.params import StageParams
from stages.geometry.static_anchors import confidence_gate

__all__ = ["AssociationParams", "Association", "seed_stride", "seed_tracklets", "associate_tracklets",
           "assign_one_to_one", "direction_cue"]

VOTE_A, VOTE_B = 64, 512
"""A segment votes with ~VOTE_A of its tracklets against ~VOTE_B of b's (evenly spaced; the ICP refines)."""
ICP_STEPS, P2P = 10, 0.1
"""ICP iterations from a vote peak; share of point-to-point in its point-to-plane normal equations."""
NEIGHBOURS, NORMAL_K, ASSIGN_BATCH = 9, 16, 4000
"""Neighbours of the segment links and of the (PCA) normals; candidate edges per exact assignment call."""


class AssociationParams(StageParams):
    """Seeding and association of one adjacent chunk pair (see the module docstring for the exact semantics)."""

    max_seeds: int = Field(2000, ge=1)
    """Most seed tracklets per chunk and pair (regular pixel grid; regions the grid misses add one seed each)."""
    gamma_c: float = Field(0.25, ge=0)
    """Relative confidence gate, exactly registration's ``confidence_gate`` on the mean confidence over Omega."""
    min_displacement_rel: float = Field(0.01, ge=0)
    """Moving candidates: displacement over Omega (last minus first position) > this x the tracklet's own depth."""
    gate_rel: float = Field(0.03, gt=0)
    """Endpoint gate gamma_p: compensated positions at Omega's first time within this x the a tracklet's depth."""
    max_candidates: int = Field(4, ge=1)
    """At most this many nearest b tracklets (at Omega's first time, within the gate) are scored per a tracklet."""
    max_traj_rel: float = Field(0.02, gt=0)
    """Reject pairs whose mean trajectory gap over Omega (after compensation) exceeds this x the pair's depth."""
    max_dir_deg: float = Field(30.0, gt=0, le=180)
    """Reject pairs whose overall motion directions differ by more than this plus the noise allowance, degrees."""
    dir_noise_rel: float = Field(0.01, ge=0)
    """Noise sigma of a displacement, x depth: relaxes the direction test and weights L_dir (module docstring)."""
    w_traj: float = Field(1.0, ge=0)
    """lambda_traj: weight of the mean trajectory gap (relative to depth)."""
    w_vel: float = Field(1.0, ge=0)
    """lambda_vel: weight of the mean per-step speed difference (relative to depth)."""
    w_dir: float = Field(0.5, ge=0)
    """lambda_dir: weight of the direction mismatch (1 - cos) / 2."""
    max_cost: float = Field(0.05, gt=0)
    """Cost of leaving an a tracklet unmatched (its dummy column): pairs costing more are never matched."""
    compensate: bool = True
    """Estimate and remove each moving segment's rigid misplacement (a translation) before gating."""
    search_rel: float = Field(0.2, gt=0)
    """Compensation: largest offset searched (vote radius), x the segment's median depth."""
    inlier_rel: float = Field(0.025, gt=0)
    """Compensation: inlier threshold on a tracklet's RMS trajectory gap after the fit, x depth."""
    fine_rel: float = Field(0.01, gt=0)
    """Compensation: final ICP Tukey radius and scoring radius, x depth (about the predictor's noise level)."""
    min_support: int = Field(12, ge=1)
    """Compensation: fewest inliers for a segment to move (smaller segments keep the registration)."""
    min_normal_spread: float = Field(0.03, ge=0, le=1 / 3)
    """Compensation: least smallest eigenvalue of the inliers' mean normal outer product (0 plane, 1/3 sphere)."""
    min_support_frac: float = Field(0.5, gt=0, le=1)
    """Compensation: share of a fit's support that must land on b tracklets no better segment claimed."""
    stay_margin: float = Field(2.0, ge=1)
    """Compensation: a segment moves only if its best offset scores this many times the (locally refined) zero."""
    vote_peaks: int = Field(2, ge=1)
    """Compensation: vote peaks refined per segment besides the zero offset (the best fit wins)."""
    segment_radius_rel: float = Field(0.05, gt=0)
    """Compensation: 3D neighbours farther apart than this x depth never share a segment (one offset each)."""
    segment_motion_rel: float = Field(0.01, ge=0)
    """Compensation: neighbours whose motions over Omega differ by more than this x depth (RMS) are separated."""


@dataclass(frozen=True)
class Association:
    """One-to-one links between a's and b's tracklets (unmatched tracklets do not appear)."""

    ia: np.ndarray
    """(M,) indices into tracks_a."""
    ib: np.ndarray
    """(M,) indices into tracks_b."""
    cost: np.ndarray
    """(M,) eq. 3 cost."""
    traj_rel: np.ndarray
    """(M,) mean trajectory gap over Omega / pair depth, after compensation."""
    dir_deg: np.ndarray
    """(M,) angle between the overall displacements, degrees (0 when T == 1)."""
    offset: np.ndarray
    """(M, 3) compensation added to a's tracklet at every time (zeros when compensate is False or not moved)."""
    n_gated: int
    """Pairs passing the endpoint gate."""
    n_rejected_traj: int
    """Gated pairs rejected by the trajectory-gap limit."""
    n_rejected_dir: int
    """Gated pairs within the trajectory limit rejected by the direction limit."""


def seed_stride(n_candidates: int, max_seeds: int) -> int:
    """Pixel stride of the seed grid: the smallest s with n_candidates / s^2 <= max_seeds."""
    s = max(1, int(np.ceil(np.sqrt(max(n_candidates, 0) / max(max_seeds, 1)))))
    while n_candidates / s ** 2 > max_seeds:  # guard the float sqrt
        s += 1
    return s


def seed_tracklets(conf_mean: np.ndarray, disp_rel: np.ndarray, valid: np.ndarray, p: AssociationParams
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(flat pixel indices (n,) int64 ascending, region labels (n,) int64 >= 0) of one chunk's reference image from
    ``conf_mean`` (H, W) (mean confidence over Omega; the gate's median is over valid pixels), ``disp_rel`` (H, W)
    (displacement over Omega / depth) and ``valid`` (H, W): <= max_seeds grid seeds plus one per region missed."""
    valid = np.asarray(valid, bool)
    cand = np.zeros(valid.shape, bool)
    if valid.any():
        ok, _ = confidence_gate(np.asarray(conf_mean, np.float32)[valid], p.gamma_c)
        cand[valid] = ok & (np.asarray(disp_rel)[valid] > p.min_displacement_rel)
    n_cand = int(cand.sum())
    if n_cand == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    n_lab, lab = cv2.connectedComponents(cand.astype(np.uint8), connectivity=8, ltype=cv2.CV_32S)
    lab = lab.reshape(-1).astype(np.int64) - 1  # -1 background, regions 0 .. n_lab - 2
    H, W = cand.shape
    s = seed_stride(n_cand, p.max_seeds)
    grid = np.zeros((H, W), bool)
    grid[s // 2::s, s // 2::s] = True
    flat = np.flatnonzero(cand.reshape(-1) & grid.reshape(-1))
    missed = np.setdiff1d(np.arange(n_lab - 1), lab[flat])
    if missed.size:  # each missed region's pixel nearest its centroid
        pix = np.flatnonzero(np.isin(lab, missed))
        r, y, x = lab[pix], pix // W, pix % W
        cnt = np.bincount(r, minlength=n_lab - 1)
        cy, cx = np.bincount(r, y, n_lab - 1)[r] / cnt[r], np.bincount(r, x, n_lab - 1)[r] / cnt[r]
        order = np.lexsort(((y - cy) ** 2 + (x - cx) ** 2, r))
        flat = np.union1d(flat, pix[order[np.r_[True, r[order][1:] != r[order][:-1]]]])
    return flat.astype(np.int64), lab[flat]


def _normals(x: np.ndarray) -> np.ndarray:
    """(n, 3) unit surface normals of points x (n, 3): the least-spread axis of each point's NORMAL_K nearest."""
    k = min(NORMAL_K, len(x))
    if k < 3:
        return np.zeros_like(x)
    nb = x[cKDTree(x).query(x, k=k)[1]]
    q = nb - nb.mean(axis=1, keepdims=True)
    return np.linalg.eigh(np.einsum("nki,nkj->nij", q, q))[1][:, :, 0]


def _soft(gap: np.ndarray, p: AssociationParams) -> np.ndarray:
    """Tukey weights of relative RMS trajectory gaps at fine_rel: the fit quality of a hypothesis."""
    return np.clip(1.0 - (gap / p.fine_rel) ** 2, 0.0, None) ** 2


def _prior(t: np.ndarray, d: float, p: AssociationParams) -> np.ndarray:
    """Mild preference for small offsets t (..., 3) at depth d: 1 at zero, 0.5 at search_rel x d."""
    return 1.0 - 0.5 * np.minimum(1.0, np.linalg.norm(t, axis=-1) / (p.search_rel * d)) ** 2


def _icp(fa: np.ndarray, scale: np.ndarray, t: np.ndarray, radii: np.ndarray, tree_b: cKDTree, fb: np.ndarray,
         nb: np.ndarray, T: int) -> tuple[np.ndarray, np.ndarray]:
    """Robust translation ICP of stacked trajectories ``fa`` (n, 3T) onto b's ``fb`` from K offsets ``t`` (K, 3):
    step k pairs each with its nearest b in 3T, Tukey-weighted on the RMS gap at ``radii[k]`` x depth ``scale`` (n,),
    point-to-plane on b's normals ``nb`` plus P2P point-to-point. Returns offsets (K, 3), final gaps / depth (K, n)."""
    K, n = len(t), len(fa)
    root = np.sqrt(T)
    for rel in radii:
        q = (fa[None] + np.tile(t, T)[:, None]).reshape(K * n, 3 * T)
        dist, j = tree_b.query(q, distance_upper_bound=rel * root * float(scale.max()))
        u = (dist.reshape(K, n) / (root * rel * scale)).reshape(-1)
        ok = u < 1.0
        w, res, nrm = np.zeros(K * n), np.zeros((K * n, 3)), np.zeros((K * n, 3))
        w[ok] = (1.0 - u[ok] ** 2) ** 2
        res[ok] = (fb[j[ok]] - q[ok]).reshape(-1, T, 3).mean(axis=1)
        nrm[ok] = nb[j[ok]]
        w, res, nrm = w.reshape(K, n), res.reshape(K, n, 3), nrm.reshape(K, n, 3)
        A = np.einsum("kn,kni,knj->kij", w, nrm, nrm) + (P2P * w.sum(axis=1) + 1e-12)[:, None, None] * np.eye(3)
        g = np.einsum("kn,kni->ki", w * np.einsum("kni,kni->kn", nrm, res), nrm) + P2P * np.einsum("kn,kni->ki", w, res)
        t = t + np.linalg.solve(A, g[..., None])[..., 0]
    dist = tree_b.query((fa[None] + np.tile(t, T)[:, None]).reshape(K * n, 3 * T))[0]
    return t, dist.reshape(K, n) / (root * scale)


def _vote_peaks(xa: np.ndarray, xb: np.ndarray, d: float, p: AssociationParams) -> np.ndarray:
    """(k, 3) offset peaks, best first: pairs within search_rel x d whose motions x(t) - x(0) agree (RMS gap <=
    inlier_rel x d) vote in cells of inlier_rel / 2; box-smoothed maxima, each refined to its 5^3 cells' centroid."""
    T = xa.shape[1]
    pairs = cKDTree(xa[:, 0]).sparse_distance_matrix(cKDTree(xb[:, 0]), p.search_rel * d, output_type="ndarray")
    ia, ib = pairs["i"], pairs["j"]
    if T > 1:
        dm = (xb[:, 1:] - xb[:, :1])[ib] - (xa[:, 1:] - xa[:, :1])[ia]
        ok = np.einsum("ptk,ptk->p", dm, dm) <= (T - 1) * (p.inlier_rel * d) ** 2
        ia, ib = ia[ok], ib[ok]
    h = 0.5 * p.inlier_rel * d
    n = int(np.ceil(2 * p.search_rel * d / h)) + 1
    cell = np.floor((xb.mean(axis=1)[ib] - xa.mean(axis=1)[ia] + p.search_rel * d) / h).astype(np.int64)
    cell = cell[((cell >= 0) & (cell < n)).all(axis=1)]
    if len(cell) == 0:
        return np.zeros((0, 3))
    raw = np.bincount(np.ravel_multi_index(cell.T, (n, n, n)), minlength=n ** 3).reshape(n, n, n).astype(float)
    hist = uniform_filter(raw, size=3, mode="constant")
    peaks = []
    for _ in range(p.vote_peaks):
        c = np.unravel_index(int(np.argmax(hist)), hist.shape)
        if hist[c] * 27 < 3:  # fewer than 3 votes around it
            break
        box = tuple(slice(max(0, x - 2), x + 3) for x in c)
        grid = np.stack(np.meshgrid(*[np.arange(b.start, min(b.stop, n)) for b in box], indexing="ij"), -1)
        peaks.append((np.einsum("xyzc,xyz->c", grid, raw[box]) / raw[box].sum() + 0.5) * h - p.search_rel * d)
        hist[box] = 0
    return np.array(peaks).reshape(-1, 3)


def _segments(tracks_a: np.ndarray, depth_a: np.ndarray, region_a: np.ndarray, p: AssociationParams) -> np.ndarray:
    """(Na,) segment labels: components of links to the nearest neighbours (Omega's first time) in the same region,
    within segment_radius_rel x depth, whose motions x(t) - x(0) differ by <= segment_motion_rel x depth (RMS)."""
    Na, T, _ = tracks_a.shape
    k = min(NEIGHBOURS, Na)
    dist, j = (v.reshape(-1) for v in cKDTree(tracks_a[:, 0]).query(tracks_a[:, 0], k=k))
    i = np.repeat(np.arange(Na), k)
    ok = (region_a[i] == region_a[j]) & (dist <= p.segment_radius_rel * depth_a[i])
    i, j = i[ok], j[ok]
    if T > 1:
        dm = (tracks_a[i, 1:] - tracks_a[i, :1]) - (tracks_a[j, 1:] - tracks_a[j, :1])
        keep = np.einsum("ptk,ptk->p", dm, dm) <= (T - 1) * (p.segment_motion_rel * depth_a[i]) ** 2
        i, j = i[keep], j[keep]
    return connected_components(csr_matrix((np.ones(i.size), (i, j)), shape=(Na, Na)), directed=False)[1]


def _segment_fit(seg: np.ndarray, tracks_a: np.ndarray, depth_a: np.ndarray, tree_b: cKDTree, fb: np.ndarray,
                 nb: np.ndarray, vote_b: np.ndarray, p: AssociationParams) -> tuple | None:
    """(offset (3,), RMS gaps / depth (n,), nearest b (n,)) of one segment, or None when it must not move."""
    T, fa, d = tracks_a.shape[1], tracks_a.reshape(len(tracks_a), -1), float(np.median(depth_a[seg]))
    sub = seg[:: max(1, seg.size // VOTE_A)]
    cand, gaps = _icp(fa[sub], depth_a[sub], np.zeros((1, 3)), np.full(4, p.fine_rel), tree_b, fb, nb, T)
    peaks = _vote_peaks(tracks_a[sub], vote_b, d, p)
    if len(peaks):  # zero (the registration is right) is refined locally, vote peaks from a wide radius
        radii = np.r_[np.geomspace(2 * p.inlier_rel, p.fine_rel, ICP_STEPS - 2), p.fine_rel, p.fine_rel]
        c2, g2 = _icp(fa[sub], depth_a[sub], peaks, radii, tree_b, fb, nb, T)
        cand, gaps = np.vstack([cand, c2]), np.vstack([gaps, g2])
    score = _soft(gaps, p).sum(axis=1) * _prior(cand, d, p)
    best = int(np.argmax(score))
    if best == 0 or score[best] <= p.stay_margin * score[0]:  # staying put (the registration) not clearly beaten
        return None
    fine = seg[:: max(1, seg.size // (4 * VOTE_A))]
    t = _icp(fa[fine], depth_a[fine], cand[best][None], np.full(3, p.fine_rel), tree_b, fb, nb, T)[0][0]
    dist, nn = tree_b.query(fa[seg] + np.tile(t, T))
    gap = dist / (np.sqrt(T) * depth_a[seg])
    inl = gap <= p.inlier_rel
    normal, n = nb[nn[inl]], max(int(inl.sum()), 1)  # b's surface where the inliers land: pins every direction?
    if n < p.min_support or np.linalg.eigvalsh(normal.T @ normal / n)[0] < p.min_normal_spread:
        return None
    return t, gap, nn


def _compensation(tracks_a: np.ndarray, depth_a: np.ndarray, region_a: np.ndarray, tracks_b: np.ndarray,
                  p: AssociationParams) -> np.ndarray:
    """(Na, 3) offsets added to a's tracklets at every time (module docstring, step 2)."""
    Na, T, _ = tracks_a.shape
    fb = tracks_b.reshape(len(tracks_b), 3 * T)
    tree_b, nb = cKDTree(fb), _normals(tracks_b[:, 0])
    vote_b = tracks_b[:: max(1, len(tracks_b) // VOTE_B)]
    segment = _segments(tracks_a, depth_a, np.asarray(region_a), p)
    fa = tracks_a.reshape(Na, 3 * T)
    order = np.argsort(segment, kind="stable")
    fits = []  # (members, offset, gap, nearest b, weights)
    for seg in np.split(order, np.flatnonzero(np.diff(segment[order])) + 1):
        fit = _segment_fit(seg, tracks_a, depth_a, tree_b, fb, nb, vote_b, p) if seg.size >= p.min_support else None
        if fit is not None:
            fits.append((seg, *fit, _soft(fit[1], p) * _prior(fit[0], float(np.median(depth_a[seg])), p)))
    offset = np.zeros((Na, 3))
    claimed = np.zeros(len(tracks_b), bool)
    initial = [w.sum() for *_, w in fits]
    done = np.zeros(len(fits), bool)
    while not done.all():  # greedy, best (prior-weighted) support first: a and b tracklets support one segment
        free = [(g <= p.inlier_rel) & ~claimed[nn] for _, _, g, nn, _ in fits]
        support = np.array([w[f].sum() for f, (*_, w) in zip(free, fits)])
        k = int(np.argmax(np.where(done, -1.0, support)))
        m, t, _, nn, _ = fits[k]
        if free[k].sum() >= p.min_support and support[k] >= p.min_support_frac * initial[k]:
            offset[m] = t  # and claims every b tracklet within inlier_rel of its moved tracklets
            moved = fa[m] + np.tile(t, T)
            r = p.inlier_rel * np.sqrt(T) * float(depth_a[m].max())
            lo, hi = moved[:, :3].min(axis=0) - r, moved[:, :3].max(axis=0) + r
            box = np.flatnonzero(((fb[:, :3] >= lo) & (fb[:, :3] <= hi)).all(axis=1))
            claimed[box[cKDTree(moved).query(fb[box], distance_upper_bound=r)[0] <= r]] = True
        done[k] = True
    return offset


def assign_one_to_one(ia: np.ndarray, ib: np.ndarray, cost: np.ndarray, Na: int, Nb: int, dummy: float) -> np.ndarray:
    """Indices of the candidate edges chosen by the exact min-cost one-to-one matching in which each a tracklet may
    stay unmatched at cost ``dummy``. Solved per batch of connected components of the candidate graph (the sparse
    LAPJV solver is superlinear in its rows); single-edge components are matched directly."""
    n, lab = connected_components(csr_matrix((np.ones(ia.size), (ia, ib + Na)), shape=(Na + Nb, Na + Nb)),
                                  directed=False)
    comp = lab[ia]
    size = np.bincount(comp, minlength=n)
    chosen = [np.flatnonzero(size[comp] == 1)]
    multi = np.flatnonzero(size[comp] > 1)
    batch = (np.cumsum(np.where(size > 1, size, 0)) // ASSIGN_BATCH)[comp[multi]]
    order = np.argsort(batch, kind="stable")
    for e in np.split(multi[order], np.flatnonzero(np.diff(batch[order])) + 1) if multi.size else []:
        ur, r = np.unique(ia[e], return_inverse=True)
        uc, q = np.unique(ib[e], return_inverse=True)
        S = csr_matrix((cost[e] + 1e-9, (r, q)), shape=(ur.size, uc.size))  # explicit zeros would be dropped
        rows, cols = min_weight_full_bipartite_matching(hstack([S, diags(np.full(ur.size, dummy + 1e-9))],
                                                               format="csr"))
        real = cols < uc.size
        key = r * uc.size + q
        by_key = np.argsort(key)
        chosen.append(e[by_key[np.searchsorted(key[by_key], rows[real] * uc.size + cols[real])]])
    return np.sort(np.concatenate(chosen))


def direction_cue(ma: np.ndarray, mb: np.ndarray, depth: np.ndarray, p: AssociationParams
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(passes the direction limit (n,), angle in degrees (n,), L_dir (n,)) of overall displacements ma, mb (n, 3)
    at ``depth`` (n,): the limit is max_dir_deg + atan(sigma / m), m the shorter displacement, sigma =
    dir_noise_rel x depth, skipped when both are below sigma; L_dir = (1 - cos) / 2 x m^2 / (m^2 + sigma^2)."""
    na, nb = np.linalg.norm(ma, axis=1), np.linalg.norm(mb, axis=1)
    cos = np.clip((ma * mb).sum(axis=1) / np.maximum(na * nb, 1e-300), -1.0, 1.0)
    ang = np.degrees(np.arccos(cos))
    sigma, m = p.dir_noise_rel * depth, np.minimum(na, nb)
    ok = (ang <= p.max_dir_deg + np.degrees(np.arctan2(sigma, m))) | (np.maximum(na, nb) < sigma)
    return ok, ang, 0.5 * (1.0 - cos) * m ** 2 / np.maximum(m ** 2 + sigma ** 2, 1e-300)


def _match(xa: np.ndarray, xb: np.ndarray, da: np.ndarray, db: np.ndarray, p: AssociationParams) -> tuple:
    """Steps 3-6 on compensated tracklets: (ia, ib, cost, traj_rel, dir_deg, n_gated, n_rejected_traj, n_dir)."""
    Na, Nb, T = len(xa), len(xb), xa.shape[1]
    k = min(p.max_candidates, Nb)
    dist, ib = cKDTree(xb[:, 0]).query(xa[:, 0], k=k, distance_upper_bound=p.gate_rel * float(da.max()))
    keep = dist.reshape(Na, k) <= p.gate_rel * da[:, None]
    ia, ib = np.nonzero(keep)[0].astype(np.int64), ib.reshape(Na, k)[keep].astype(np.int64)
    n_gated = int(ia.size)
    dp = 0.5 * (da[ia] + db[ib])
    A, B = xa[ia], xb[ib]
    traj = np.linalg.norm(A - B, axis=2).mean(axis=1) / dp
    ok = traj <= p.max_traj_rel
    n_traj = int((~ok).sum())
    ia, ib, dp, A, B, traj = ia[ok], ib[ok], dp[ok], A[ok], B[ok], traj[ok]
    if T > 1:
        ok, ang, l_dir = direction_cue(A[:, -1] - A[:, 0], B[:, -1] - B[:, 0], dp, p)
        sa, sb = np.linalg.norm(np.diff(A, axis=1), axis=2), np.linalg.norm(np.diff(B, axis=1), axis=2)
        cost = p.w_traj * traj + p.w_vel * np.abs(sa - sb).mean(axis=1) / dp + p.w_dir * l_dir
    else:  # no displacement: no velocity or direction cue
        ang, ok, cost = np.zeros(ia.size), np.ones(ia.size, bool), p.w_traj * traj
    n_dir = int((~ok).sum())
    ok &= cost < p.max_cost
    ia, ib, cost, traj, ang = ia[ok], ib[ok], cost[ok], traj[ok], ang[ok]
    k = assign_one_to_one(ia, ib, cost, Na, Nb, p.max_cost) if ia.size else np.zeros(0, np.int64)
    return ia[k], ib[k], cost[k], traj[k], ang[k], n_gated, n_traj, n_dir


def associate_tracklets(tracks_a: np.ndarray, tracks_b: np.ndarray, depth_a: np.ndarray, depth_b: np.ndarray,
                        region_a: np.ndarray, region_b: np.ndarray, p: AssociationParams) -> Association:
    """One-to-one association (eq. 3-4) of tracks_a (Na, T, 3) and tracks_b (Nb, T, 3), both in a's frame.

    ``depth_a`` (Na,), ``depth_b`` (Nb,): each tracklet's own depth (the relative unit); ``region_a`` (Na,),
    ``region_b`` (Nb,): labels from :func:`seed_tracklets` (a's drive the compensation; b's are accepted for
    symmetry and unused). Empty inputs give an empty association.
    """
    xa, xb = np.asarray(tracks_a, np.float64), np.asarray(tracks_b, np.float64)
    da, db = np.asarray(depth_a, np.float64), np.asarray(depth_b, np.float64)
    Na, Nb = len(xa), len(xb)
    if Na == 0 or Nb == 0:
        z = np.zeros(0)
        return Association(np.zeros(0, np.int64), np.zeros(0, np.int64), z, z, z, np.zeros((0, 3)), 0, 0, 0)
    if xa.shape[1:] != xb.shape[1:]:
        raise ValueError(f"tracklets cover different overlaps: {xa.shape[1:]} and {xb.shape[1:]}")
    off = _compensation(xa, da, np.asarray(region_a), xb, p) if p.compensate else np.zeros((Na, 3))
    ia, ib, cost, traj, ang, n_gated, n_traj, n_dir = _match(xa + off[:, None, :], xb, da, db, p)
    return Association(ia, ib, cost, traj, ang, off[ia], n_gated, n_traj, n_dir)

