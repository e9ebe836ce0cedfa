"""Cross-chunk tracklet association in the aligned frame (LongDPM "Motion-Aware Trajectory Association", eq. 3-4).

Pure numpy / scipy, no I/O. For an adjacent chunk pair (a, b) with overlap times Omega (T = |Omega|), each chunk
gives per-pixel tracklets of its reference frame, (N, T, 3) positions over Omega; b's are already mapped into a's
frame by the registered Sim(3). Every relative quantity is measured in units of the tracklet's own depth.

1. Seeds (:func:`seed_tracklets`): candidates are valid, confident (``confidence_gate`` of the registration, on the
   mean confidence over Omega) and moving (displacement over Omega > ``min_displacement_rel`` x depth). Moving
   regions are the 8-connected components of the candidate mask. Seeds are a regular pixel grid (stride
   :func:`seed_stride`) intersected with the candidates, plus the pixel nearest the centroid of every region the
   grid misses, so every moving region is represented.
2. Compensation (``compensate``). Predictors misplace every moving object rigidly and differently per chunk (a
   wrong depth: several % of depth, coherent over the object), so after registration partners can sit further
   apart than neighbouring points of the same surface. Per region of a, a robust ICP aligns the region's stacked
   trajectory vectors (T x 3 values per tracklet, so position AND motion must agree) to b's: translation only,
   started at zero, Tukey weights whose radius anneals geometrically from ``search_rel`` to ``inlier_rel`` x the
   region's depth (a mode seeker, not a mean: points of another object are weighted out as the radius shrinks).
   A hypothesis is accepted when at least ``min_support`` tracklets and ``min_support_frac`` of those still in
   play end within ``inlier_rel``; its inliers take its offset and the rest of the region is fitted again (at
   most ``max_hypotheses`` times), so a region that merges several objects (touching in the image) gets one offset
   per object rather than a blend. Leftover tracklets of a region take the offset of the nearest (3D, at Omega's
   first time) accepted inlier of that region; regions without an accepted hypothesis are not moved. Identities
   of nearby objects survive because a hypothesis only moves the tracklets it explains: a rejected or foreign fit
   never moves another region, and motion enters the ICP distance (objects moving differently never align).
3. Endpoint gate gamma_p: pairs whose compensated positions at Omega's first time are within ``gate_rel`` x the
   a tracklet's depth (cKDTree).
4. Separate rejections: mean trajectory gap over Omega (after compensation) > ``max_traj_rel`` x the pair's depth
   (mean of both); angle between the overall displacements x(T-1) - x(0) > the direction tolerance. The angle of a
   displacement of length m carries noise of about ``sigma / m`` rad (sigma = ``dir_noise_rel`` x depth), so the
   tolerance is ``max_dir_deg + atan(sigma / min(|d_a|, |d_b|))``, and the test is skipped when both displacements
   are below sigma (no information). T == 1 has no displacement: no direction or velocity cue.
5. Cost (eq. 3): ``w_traj L_traj + w_vel L_vel + w_dir L_dir``, L_traj the mean gap / depth, L_vel the mean
   absolute difference of per-step speeds / depth, L_dir = (1 - cos angle) / 2 weighted by the direction's
   reliability m^2 / (m^2 + sigma^2).
6. Assignment (eq. 4): one-to-one min-weight matching on the sparse cost matrix plus one dummy column per a
   tracklet at ``max_cost``, so tracklets may stay unmatched (entries, exits, weak evidence).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from pydantic import Field
from scipy.sparse import csr_matrix, diags, hstack
from scipy.sparse.csgraph import connected_components, min_weight_full_bipartite_matching
from scipy.ndimage import uniform_filter
from scipy.spatial import cKDTree

from pipeline.params import StageParams
from stages.geometry.overlap_registration import confidence_gate

__all__ = ["AssociationParams", "Association", "seed_stride", "seed_tracklets", "associate_tracklets"]

_MODE = "mean"
_COARSE = np.r_[np.geomspace(5, 1, 8), 1, 1]
ASSIGN_BATCH = 4000
"""Candidate edges per exact assignment call (whole components are batched together)."""
SEGMENT_K = 8
"""Neighbours (3D, Omega's first time) each tracklet may link to when regions are split into segments."""
ROT_ITERATIONS = 3
NORMAL_K = 9
P2P = 0.1
"""Neighbours of a point (itself included) whose PCA gives its surface normal."""
"""Rigid (Kabsch) refinement steps of an accepted segment offset."""
_MUTUAL = False
VOTE_A = 64
"""Compensation votes use at most ~this many tracklets per a region (evenly spaced) ..."""
VOTE_B = 512
"""... against at most ~this many of b's (evenly spaced): the vote only finds the peak, ICP refines it."""


class AssociationParams(StageParams):
    """Seeding and association of one adjacent chunk pair (see the module docstring for the exact semantics)."""

    max_seeds: int = Field(2000, ge=1)
    """Most seed tracklets per chunk and pair (regular pixel grid; regions the grid misses add one seed each)."""
    gamma_c: float = Field(0.25, ge=0)
    """Relative confidence gate, exactly as registration's ``confidence_gate`` on the mean confidence over Omega."""
    min_displacement_rel: float = Field(0.01, ge=0)
    """Moving candidates: displacement over Omega (last minus first position) > this x the tracklet's own depth."""
    gate_rel: float = Field(0.03, gt=0)
    """Endpoint gate gamma_p: compensated positions at Omega's first time within this x the a tracklet's depth."""
    max_candidates: int = Field(8, ge=1)
    """At most this many nearest b tracklets (at Omega's first time, within the gate) are scored per a tracklet."""
    max_traj_rel: float = Field(0.02, gt=0)
    """Reject pairs whose mean trajectory gap over Omega (after compensation) exceeds this x the pair's depth."""
    max_dir_deg: float = Field(30.0, gt=0, le=180)
    """Reject pairs whose overall motion directions differ by more than this (plus the noise allowance), degrees."""
    dir_noise_rel: float = Field(0.01, ge=0)
    """Noise floor sigma of a displacement, x depth: relaxes the direction test and weights L_dir (see module)."""
    w_traj: float = Field(1.0, ge=0)
    """lambda_traj: weight of the mean trajectory gap (relative to depth)."""
    w_vel: float = Field(1.0, ge=0)
    """lambda_vel: weight of the mean per-step speed difference (relative to depth)."""
    w_dir: float = Field(0.5, ge=0)
    """lambda_dir: weight of the direction mismatch (1 - cos) / 2."""
    max_cost: float = Field(0.05, gt=0)
    """Cost of leaving an a tracklet unmatched (its dummy column): pairs costing more are never matched."""
    compensate: bool = True
    """Estimate and remove each moving region's rigid misplacement (translation) before gating."""
    search_rel: float = Field(0.2, gt=0)
    """Compensation: initial (coarse) ICP radius, x the region's median depth: the largest offset it can find."""
    inlier_rel: float = Field(0.025, gt=0)
    """Compensation: inlier threshold on the RMS trajectory gap (x depth) and half the initial refinement radius."""
    fine_rel: float = Field(0.01, gt=0)
    """Compensation: final Tukey radius of the ICP and of the hypothesis score, x depth (about the noise level)."""
    min_support: int = Field(12, ge=1)
    """Compensation: fewest inlier tracklets for an offset hypothesis (smaller regions are not moved)."""
    min_support_frac: float = Field(0.5, gt=0, le=1)
    """Compensation: a hypothesis is accepted only while it keeps this share of its inliers unclaimed by stronger
    ones (one explaining what another already explains is a foreign object's fit)."""
    vote_peaks: int = Field(3, ge=1)
    """Compensation: vote peaks refined per hypothesis, besides the zero offset (the best fit wins)."""
    min_information: float = Field(2.0, ge=0)
    """Compensation: a fit needs its inliers' surface to pin all three translation directions: n x the smallest
    eigenvalue of their mean normal outer product at least this (a small or flat patch slides along b's surface)."""
    segment_radius_rel: float = Field(0.05, gt=0)
    """Compensation: neighbours farther apart than this x depth never share a segment (one offset each)."""
    segment_motion_rel: float = Field(0.01, ge=0)
    """Compensation: neighbours whose motions over Omega differ by more than this x depth (RMS) are separated."""
    min_tight_frac: float = Field(0.35, ge=0, le=1)
    """Compensation: a fit is kept only when this share of its inliers (gap <= inlier_rel) lies within fine_rel:
    a true alignment sits at the noise level, a patch slid along a partly seen surface does not."""


@dataclass(frozen=True)
class Association:
    """One-to-one links between a's and b's tracklets (unmatched tracklets simply do not appear)."""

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
    """(M, 3) compensation added to a's tracklet (zeros when compensate is False or its region was not moved)."""
    n_gated: int
    """Pairs passing the endpoint gate."""
    n_rejected_traj: int
    """Gated pairs rejected by the trajectory-gap limit."""
    n_rejected_dir: int
    """Gated pairs (within the trajectory limit) rejected by the direction limit."""


def seed_stride(n_candidates: int, max_seeds: int) -> int:
    """Pixel stride of the seed grid: the smallest s with n_candidates / s^2 <= max_seeds."""
    s = max(1, int(np.ceil(np.sqrt(max(n_candidates, 0) / max(max_seeds, 1)))))
    while n_candidates / s ** 2 > max_seeds:  # guard the float sqrt
        s += 1
    return s


def seed_tracklets(conf_mean: np.ndarray, disp_rel: np.ndarray, valid: np.ndarray, p: AssociationParams
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Seeds of one chunk's reference image: (flat pixel indices (n,) int64 ascending, region label (n,) int64).

    ``conf_mean``: (H, W) mean confidence over Omega; ``disp_rel``: (H, W) displacement over Omega / own depth;
    ``valid``: (H, W) bool. The confidence gate is computed over the valid pixels. Labels are >= 0, consecutive
    over the 8-connected regions of the candidate mask. At most ~max_seeds grid seeds plus one per region missed.
    """
    valid = np.asarray(valid, bool)
    cand = np.zeros(valid.shape, bool)
    if valid.any():
        ok, _ = confidence_gate(np.asarray(conf_mean, np.float32)[valid], p.gamma_c)
        cand[valid] = ok & (np.asarray(disp_rel)[valid] > p.min_displacement_rel)
    n_cand = int(cand.sum())
    if n_cand == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    n_lab, lab = cv2.connectedComponents(cand.astype(np.uint8), connectivity=8, ltype=cv2.CV_32S)
    lab = lab.reshape(-1).astype(np.int64) - 1  # -1 background, regions 0..n_lab-2
    H, W = cand.shape
    s = seed_stride(n_cand, p.max_seeds)
    grid = np.zeros((H, W), bool)
    grid[s // 2::s, s // 2::s] = True
    flat = np.flatnonzero(cand.reshape(-1) & grid.reshape(-1))
    missed = np.setdiff1d(np.arange(n_lab - 1), lab[flat])
    if missed.size:  # the region pixel nearest each missed region's centroid
        pix = np.flatnonzero(np.isin(lab, missed))
        r, y, x = lab[pix], pix // W, pix % W
        cnt = np.bincount(r, minlength=n_lab - 1)
        cy = np.bincount(r, y, n_lab - 1)[r] / cnt[r]
        cx = np.bincount(r, x, n_lab - 1)[r] / cnt[r]
        order = np.lexsort(((y - cy) ** 2 + (x - cx) ** 2, r))
        first = order[np.r_[True, r[order][1:] != r[order][:-1]]]
        flat = np.union1d(flat, pix[first])
    return flat.astype(np.int64), lab[flat]


def _refine(fa: np.ndarray, scale: np.ndarray, t: np.ndarray, radii: np.ndarray, tree_b: cKDTree, fb: np.ndarray,
            nb: np.ndarray, T: int) -> tuple[np.ndarray, np.ndarray]:
    """Robust translation ICP of stacked trajectories ``fa`` (n, 3T) onto b's ``fb``, from K offsets ``t`` (K, 3) at
    once. Tukey weights on the RMS trajectory gap (a's nearest b in 3T) with radius ``radii[k]`` x depth (``scale``
    (n,)) at iteration k; point-to-plane steps on b's normals ``nb`` (Nb, 3), regularised by a share ``P2P`` of
    point-to-point (a curved surface converges in a few steps instead of creeping along its shallow directions).
    Returns the offsets (K, 3) and the final RMS gaps / depth (K, n)."""
    K, n = len(t), len(fa)
    root_t = np.sqrt(T)
    for rel in radii:
        q = (fa[None] + np.tile(t, T)[:, None]).reshape(K * n, 3 * T)
        dist, j = tree_b.query(q, distance_upper_bound=rel * root_t * float(scale.max()))
        u = (dist.reshape(K, n) / (root_t * rel * scale)).reshape(-1)
        ok = u < 1.0
        w = np.zeros(K * n)
        w[ok] = (1.0 - u[ok] ** 2) ** 2
        res, nrm = np.zeros((K * n, 3)), np.zeros((K * n, 3))
        res[ok] = (fb[j[ok]] - q[ok]).reshape(-1, T, 3).mean(axis=1)
        nrm[ok] = nb[j[ok]]
        w, res, nrm = w.reshape(K, n), res.reshape(K, n, 3), nrm.reshape(K, n, 3)
        A = np.einsum("kn,kni,knj->kij", w, nrm, nrm) + P2P * w.sum(axis=1)[:, None, None] * np.eye(3)
        g = np.einsum("kn,kni,kn->ki", w, nrm, np.einsum("kni,kni->kn", nrm, res)) + P2P * np.einsum("kn,kni->ki", w, res)
        t = t + np.linalg.solve(A + 1e-12 * np.eye(3), g[..., None])[..., 0]
    dist = tree_b.query((fa[None] + np.tile(t, T)[:, None]).reshape(K * n, 3 * T))[0]
    return t, dist.reshape(K, n) / (root_t * scale)


def _normals(x: np.ndarray) -> np.ndarray:
    """(n, 3) unit surface normals of the points x (n, 3): the least-spread axis of each point's NORMAL_K nearest."""
    k = min(NORMAL_K, len(x))
    if k < 3:
        return np.zeros_like(x)
    nb = x[cKDTree(x).query(x, k=k)[1]]
    q = nb - nb.mean(axis=1, keepdims=True)
    return np.linalg.eigh(np.einsum("nki,nkj->nij", q, q))[1][:, :, 0]


def _vote_peaks(xa: np.ndarray, xb: np.ndarray, d: float, p: AssociationParams) -> np.ndarray:
    """Offset hypotheses (k, 3) of one segment, best first: peaks of a Hough vote over a -> b offsets.

    Every (a, b) pair within ``search_rel`` x ``d`` at Omega's first time whose motions over Omega agree (RMS gap
    of x(t) - x(0) at most ``inlier_rel`` x d) votes for its mean offset, in cells of inlier_rel / 2; peaks of the
    box-smoothed votes (suppressing +-2 cells around each) are refined to the centroid of their 5^3 cells.
    """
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
        w = raw[box]
        grid = np.stack(np.meshgrid(*[np.arange(sl.start, min(sl.stop, n)) for sl in box], indexing="ij"), -1)
        peaks.append(((grid * w[..., None]).sum(axis=(0, 1, 2)) / w.sum() + 0.5) * h - p.search_rel * d)
        hist[box] = 0
    return np.array(peaks).reshape(-1, 3)


def _soft(gap: np.ndarray, p: AssociationParams) -> np.ndarray:
    """Tukey weight of each RMS trajectory gap (relative) at the fine radius: the fit quality of a hypothesis."""
    return np.clip(1.0 - (gap / p.fine_rel) ** 2, 0.0, None) ** 2


def _information(normal: np.ndarray) -> float:
    """How well a surface patch with unit normals (n, 3) pins a translation: n x the smallest eigenvalue of their
    mean outer product. ~0 for a plane or a small, nearly flat patch (it can slide along itself), large for curved
    or folded surfaces seen whole."""
    return float(len(normal) * np.linalg.eigvalsh(normal.T @ normal / max(len(normal), 1))[0])


def _segment_offset(seg: np.ndarray, tracks_a: np.ndarray, depth_a: np.ndarray, tree_b: cKDTree, fb: np.ndarray,
                    nb: np.ndarray, vote_b: np.ndarray, p: AssociationParams) -> tuple | None:
    """Offset of one segment: (offset (3,), RMS gaps / depth (n,), nearest b (n,), usable) or None without evidence.

    Candidates are the best vote peaks and the zero offset, each refined by a short ICP on a subsample and scored by
    its Tukey weights at ``fine_rel`` (mildly preferring small offsets); the best is refined on the whole segment.
    It is usable when tight (``min_tight_frac``) and unique (no candidate farther than inlier_rel explains its
    inliers nearly as well, ``uniqueness``): otherwise the segment's alignment is ambiguous.
    """
    T = tracks_a.shape[1]
    fa = tracks_a.reshape(len(tracks_a), 3 * T)
    d = float(np.median(depth_a[seg]))
    sub = seg[:: max(1, seg.size // VOTE_A)]
    peaks = _vote_peaks(tracks_a[sub], vote_b, d, p)
    cand, gaps = _refine(fa[sub], depth_a[sub], np.zeros((1, 3)), np.full(4, p.fine_rel), tree_b, fb, nb, T)
    if len(peaks):  # zero (the registration is right) is refined locally, vote peaks from a wide radius
        c2, g2 = _refine(fa[sub], depth_a[sub], peaks, _COARSE * p.fine_rel, tree_b, fb, nb, T)
        cand, gaps = np.vstack([cand, c2]), np.vstack([gaps, g2])
    ws = _soft(gaps, p)
    prior = 1.0 - 0.5 * np.minimum(1.0, np.linalg.norm(cand, axis=1) / (p.search_rel * d)) ** 2
    best = int(np.argmax(ws.sum(axis=1) * prior))
    t, w = cand[best], ws[best]
    inl_sub = w > 0
    if not inl_sub.any():
        return None
    fine = seg[:: max(1, seg.size // (4 * VOTE_A))]
    t = _refine(fa[fine], depth_a[fine], t[None], np.full(3, p.fine_rel), tree_b, fb, nb, T)[0][0]
    dist, nn = tree_b.query(fa[seg] + np.tile(t, T))
    gap = dist / (np.sqrt(T) * depth_a[seg])
    inl = gap <= p.inlier_rel
    if inl.sum() < p.min_support:
        return None
    usable = ((gap[inl] <= p.fine_rel).mean() >= p.min_tight_frac
              and _information(nb[nn[inl]]) >= p.min_information)
    return t, gap, nn, usable


def _segments(tracks_a: np.ndarray, depth_a: np.ndarray, region_a: np.ndarray, p: AssociationParams) -> np.ndarray:
    """(Na,) segment labels: each region split into pieces that are connected in 3D and move alike.

    Links join each tracklet to its ``SEGMENT_K`` nearest neighbours (Omega's first time) of the same region that
    lie within ``segment_radius_rel`` x depth and whose motion x(t) - x(0) differs by at most
    ``segment_motion_rel`` x depth (RMS over Omega). Misplacement is a rigid offset, which leaves motion unchanged,
    so touching objects that move differently separate before any offset is fitted.
    """
    Na, T, _ = tracks_a.shape
    k = min(SEGMENT_K + 1, Na)
    dist, nb = cKDTree(tracks_a[:, 0]).query(tracks_a[:, 0], k=k)
    dist, nb = dist.reshape(Na, k), nb.reshape(Na, k)
    i = np.repeat(np.arange(Na), k)
    j, dist = nb.reshape(-1), dist.reshape(-1)
    ok = (j < Na) & (region_a[i] == region_a[np.minimum(j, Na - 1)]) & (dist <= p.segment_radius_rel * depth_a[i])
    i, j = i[ok], j[ok]
    if T > 1:
        m = tracks_a[:, 1:] - tracks_a[:, :1]
        gap = np.sqrt((np.linalg.norm(m[i] - m[j], axis=2) ** 2).mean(axis=1))
        keep = gap <= p.segment_motion_rel * depth_a[i]
        i, j = i[keep], j[keep]
    return connected_components(csr_matrix((np.ones(i.size), (i, j)), shape=(Na, Na)), directed=False)[1]


def _compensation(tracks_a: np.ndarray, depth_a: np.ndarray, region_a: np.ndarray, tracks_b: np.ndarray,
                  p: AssociationParams) -> np.ndarray:
    """(Na, 3) offsets added to a's tracklets at every time (see the module docstring, step 2)."""
    Na, T, _ = tracks_a.shape
    offset = np.zeros((Na, 3))
    fb = tracks_b.reshape(len(tracks_b), 3 * T)
    tree_b = cKDTree(fb)
    nb = _normals(tracks_b[:, 0])
    vote_b = tracks_b[:: max(1, len(tracks_b) // VOTE_B)]
    segment = _segments(tracks_a, depth_a, region_a, p)
    hyps = []  # (segment members, compensated tracks, gaps, nearest b, weights)
    for r in np.unique(segment):
        seg = np.flatnonzero(segment == r)
        fit = _segment_offset(seg, tracks_a, depth_a, tree_b, fb, nb, vote_b, p) if seg.size >= p.min_support else None
        if fit is not None and fit[3]:
            hyps.append((seg, fit[0], fit[1], fit[2], _soft(fit[1], p)))
    # Greedy exclusive selection: the best fitting segment moves, and neither its inliers nor the b tracklets they
    # land on can support another segment (a fit onto a foreign object loses its support and is not applied).
    claimed_a, claimed_b = np.zeros(Na, bool), np.zeros(len(tracks_b), bool)
    initial = np.array([w.sum() for *_, w in hyps])
    done = np.zeros(len(hyps), bool)
    while not done.all():
        free = [(g <= p.inlier_rel) & ~claimed_a[m] & ~claimed_b[nn] for m, _, g, nn, _ in hyps]
        support = np.array([w[f].sum() for f, (*_, w) in zip(free, hyps)])
        k = int(np.argmax(np.where(done, -1.0, support)))
        m, t, g, nn, w = hyps[k]
        if free[k].sum() >= p.min_support and support[k] >= p.min_support_frac * initial[k]:
            claimed_a[m[free[k]]], claimed_b[nn[free[k]]] = True, True
            offset[m] = t
        done[k] = True
    return offset


def _assign(ia: np.ndarray, ib: np.ndarray, cost: np.ndarray, Na: int, Nb: int, dummy: float) -> np.ndarray:
    """Indices of the candidate edges (ia, ib, cost) chosen by the min-cost one-to-one matching (eq. 4) in which
    every a tracklet may stay unmatched at cost ``dummy`` (one dummy column per row).

    Exact, solved per batch of connected components of the candidate graph (the sparse LAPJV solver is superlinear
    in the rows, and objects rarely touch); components of a single edge are matched directly.
    """
    n, lab = connected_components(csr_matrix((np.ones(ia.size), (ia, ib + Na)), shape=(Na + Nb, Na + Nb)),
                                  directed=False)
    comp = lab[ia]
    size = np.bincount(comp, minlength=n)
    chosen = [np.flatnonzero(size[comp] == 1)]
    batch = np.cumsum(np.where(size > 1, size, 0)) // ASSIGN_BATCH  # consecutive components, ~ASSIGN_BATCH edges
    multi = np.flatnonzero(size[comp] > 1)
    for e in np.split(multi[np.argsort(batch[comp[multi]], kind="stable")],
                      np.flatnonzero(np.diff(np.sort(batch[comp[multi]]))) + 1) if multi.size else []:
        ur, r = np.unique(ia[e], return_inverse=True)
        uc, q = np.unique(ib[e], return_inverse=True)
        S = csr_matrix((cost[e] + 1e-9, (r, q)), shape=(ur.size, uc.size))  # explicit zeros would be dropped
        rows, cols = min_weight_full_bipartite_matching(hstack([S, diags(np.full(ur.size, dummy + 1e-9))],
                                                               format="csr"))
        real = cols < uc.size
        key = r * uc.size + q
        order = np.argsort(key)
        chosen.append(e[order[np.searchsorted(key[order], rows[real] * uc.size + cols[real])]])
    return np.sort(np.concatenate(chosen))


def _empty(n_gated: int = 0, n_traj: int = 0, n_dir: int = 0) -> Association:
    z = np.zeros(0)
    return Association(np.zeros(0, np.int64), np.zeros(0, np.int64), z, z, z, np.zeros((0, 3)), n_gated, n_traj,
                       n_dir)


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
        ma, mb = A[:, -1] - A[:, 0], B[:, -1] - B[:, 0]
        na, nb = np.linalg.norm(ma, axis=1), np.linalg.norm(mb, axis=1)
        cos = np.clip((ma * mb).sum(axis=1) / np.maximum(na * nb, 1e-300), -1.0, 1.0)
        ang = np.degrees(np.arccos(cos))
        sigma, m = p.dir_noise_rel * dp, np.minimum(na, nb)
        ok = (ang <= p.max_dir_deg + np.degrees(np.arctan2(sigma, m))) | (np.maximum(na, nb) < sigma)
        sa, sb = np.linalg.norm(np.diff(A, axis=1), axis=2), np.linalg.norm(np.diff(B, axis=1), axis=2)
        cost = (p.w_traj * traj + p.w_vel * np.abs(sa - sb).mean(axis=1) / dp
                + p.w_dir * 0.5 * (1.0 - cos) * m ** 2 / np.maximum(m ** 2 + sigma ** 2, 1e-300))
    else:  # no displacement: no velocity or direction cue
        ang, ok, cost = np.zeros(ia.size), np.ones(ia.size, bool), p.w_traj * traj
    n_dir = int((~ok).sum())
    ok &= cost < p.max_cost
    ia, ib, cost, traj, ang = ia[ok], ib[ok], cost[ok], traj[ok], ang[ok]
    k = _assign(ia, ib, cost, Na, Nb, p.max_cost) if ia.size else np.zeros(0, np.int64)
    return ia[k], ib[k], cost[k], traj[k], ang[k], n_gated, n_traj, n_dir


def associate_tracklets(tracks_a: np.ndarray, tracks_b: np.ndarray, depth_a: np.ndarray, depth_b: np.ndarray,
                        region_a: np.ndarray, region_b: np.ndarray, p: AssociationParams) -> Association:
    """One-to-one association (eq. 3-4) of tracks_a (Na, T, 3) and tracks_b (Nb, T, 3), both in a's frame.

    ``depth_a`` (Na,), ``depth_b`` (Nb,): each tracklet's own depth (the relative unit); ``region_a`` (Na,),
    ``region_b`` (Nb,): region labels from :func:`seed_tracklets` (a's drive the compensation; b's are accepted
    for symmetry and unused). Unmatched tracklets are simply absent from the result.
    """
    tracks_a = np.asarray(tracks_a, np.float64)
    tracks_b = np.asarray(tracks_b, np.float64)
    da, db = np.asarray(depth_a, np.float64), np.asarray(depth_b, np.float64)
    Na, Nb = len(tracks_a), len(tracks_b)
    if Na == 0 or Nb == 0:
        return _empty()
    if tracks_b.shape[1] != tracks_a.shape[1]:
        raise ValueError(f"tracklets cover different overlaps: T = {tracks_a.shape[1]} and {tracks_b.shape[1]}")
    off = _compensation(tracks_a, da, np.asarray(region_a), tracks_b, p) if p.compensate else np.zeros((Na, 3))
    res = _match(tracks_a + off[:, None, :], tracks_b, da, db, p)
    ia, ib, cost, traj, ang, n_gated, n_traj, n_dir = res
    return Association(ia, ib, cost, traj, ang, off[ia], n_gated, n_traj, n_dir)
