"""Association through the shared frame: position from one chunk, motion from both (pure compute, no I/O).

The overlap's first frame h is chunk b's reference frame and is also predicted by chunk a. A point-map predictor
misplaces each moving object rigidly and differently per chunk (a wrong depth of several %), so comparing a's and
b's positions across chunks mixes two errors; but inside one chunk, at one target time, its maps of different
source frames agree (the dynamic point map's own correspondence). So, for a tracklet of a's reference frame:

1. **Position (endpoint gate gamma_p).** a's own map of frame h, P^a_h(h), says which pixel of h the tracklet's
   point is at time h: its nearest pixel q' in ray-compressed coordinates (``ray_compress``, errors lie along the
   ray). Candidates are b's seeds within ``pixel_radius`` seed-grid steps of q'; each candidate pixel q is scored
   by the gap between the tracklet at h and P^a_h(h)[q], both in chunk a (the object's misplacement cancels),
   relative to depth, and gated at ``shared_gate_rel``. A tracklet farther from the camera than P^a_h(h)[q] by
   more than ``occlusion_rel`` x depth is hidden at h behind that pixel's surface and gets no candidate there
   (compression shrinks exactly that gap, so it is tested on the plain ranges; one-sided, as occlusion is).
2. **Trajectory error.** Motions over Omega, x(t) - x(h), are compared across chunks (a rigid offset cancels in a
   motion). What remains of the per-chunk object error (its drift over the target time, its rotation) is smooth
   over an object, so the local median of the motion differences of the ``motion_neighbours`` nearest candidates
   is removed; the RMS residual, relative to depth, is gated at ``max_motion_rel``.
3. **Direction.** The angle between a's overall displacement and b's (compensated as in 2.) is limited as in
   ``stages.geometry.tracklets`` (``max_dir_deg`` plus the noise allowance of ``dir_noise_rel``).
4. **Cost and assignment (eq. 3-4).** w_traj x position gap + w_vel x motion residual + w_dir x direction
   mismatch, then the exact one-to-one matching with a dummy per a tracklet at ``max_cost`` (unmatched stay so).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from stages.geometry.tracklet_priors import ray_compress
from stages.geometry.tracklets import Association, assign_one_to_one, direction_cue
from stages.geometry.vectors import finite_rows

__all__ = ["associate_through_shared_frame", "place_in_shared_frame"]


def place_in_shared_frame(x_h: np.ndarray, shared_in_a: np.ndarray, kappa: float, gate_rel: float,
                          occlusion_rel: float) -> tuple[np.ndarray, np.ndarray]:
    """Step 1's position alone: for a's tracklets at h, ``x_h`` (n, 3) in chunk a's frame, their nearest pixel q'
    of a's map of h (``shared_in_a`` (P, 3), ray-compressed by ``kappa``) and whether they are seen there: the gap
    within ``gate_rel`` x depth and not hidden behind q' by more than ``occlusion_rel``. Returns (q' (n,) int64,
    seen (n,) bool); q' is -1 where a's map of h has no valid pixel."""
    x = np.asarray(x_h, np.float64)
    valid = np.flatnonzero(finite_rows(shared_in_a))
    if len(x) == 0 or valid.size == 0:
        return np.full(len(x), -1, np.int64), np.zeros(len(x), bool)
    depth = np.linalg.norm(x, axis=1)
    ref = float(np.median(depth))
    unit = depth * (ref / np.maximum(depth, 1e-12)) ** (1.0 - 1.0 / kappa)
    shared = np.asarray(shared_in_a, np.float64)[valid]
    sc, zc = ray_compress(shared, ref, kappa), ray_compress(x, ref, kappa)
    # an unbalanced tree without node shrinking builds in half the time of the default one and answers these
    # queries twice as fast (72 against 118 ms at 518x518), with the same nearest neighbours
    gap, j = cKDTree(sc, balanced_tree=False, compact_nodes=False).query(zc, k=1)
    behind = (depth - np.linalg.norm(shared[j], axis=1)) / depth
    return valid[j].astype(np.int64), (gap <= gate_rel * unit) & (behind <= occlusion_rel)


def associate_through_shared_frame(tr_a: np.ndarray, shared_in_a: np.ndarray, tr_b: np.ndarray, pix_b: np.ndarray,
                                   width: int, stride_b: int, p, kappa: float, q: np.ndarray | None = None
                                   ) -> Association:
    """One-to-one links between a's seed tracklets and b's (module docstring).

    :param tr_a: (n, T, 3) a's seed tracklets over Omega (Omega[0] = h), chunk a's frame (its first camera at 0).
    :param shared_in_a: (P, 3) chunk a's map of frame h's P = H*W pixels, P^a_h(h); non-finite rows are invalid.
    :param tr_b: (m, T, 3) b's seed tracklets over Omega, already in a's frame; ``pix_b`` (m,) their pixels of h.
    :param width: W of frame h; ``stride_b``: b's seed-grid step in pixels.
    :param q: (n,) the tracklets' pixels q' of h when known (:func:`place_in_shared_frame`), else found here.
    :param p: the AssociateParams (``pixel_radius``, ``shared_gate_rel``, ``occlusion_rel``, ``max_motion_rel``,
        ``motion_neighbours``,
        ``max_dir_deg``, ``dir_noise_rel``, ``w_traj``, ``w_vel``, ``w_dir``, ``max_cost``).
    """
    xa, xb = np.asarray(tr_a, np.float64), np.asarray(tr_b, np.float64)
    na_, nb_ = len(xa), len(xb)
    valid = np.flatnonzero(finite_rows(shared_in_a))
    if na_ == 0 or nb_ == 0 or valid.size == 0:
        z = np.zeros(0)
        return Association(np.zeros(0, np.int64), np.zeros(0, np.int64), z, z, z, np.zeros((0, 3)), 0, 0, 0)
    if xa.shape[1:] != xb.shape[1:]:
        raise ValueError(f"tracklets cover different overlaps: {xa.shape[1:]} and {xb.shape[1:]}")
    T = xa.shape[1]
    depth = np.linalg.norm(xa[:, 0], axis=1)
    ref = float(np.median(depth))
    squash = lambda x: ray_compress(x, ref, kappa)  # noqa: E731
    unit = depth * (ref / np.maximum(depth, 1e-12)) ** (1.0 - 1.0 / kappa)  # compressed lateral scale at the depth
    za = squash(xa[:, 0])
    if q is None:
        q = place_in_shared_frame(xa[:, 0], shared_in_a, kappa, p.shared_gate_rel, p.occlusion_rel)[0]

    # 1. candidates: b's seeds near q' in the image, scored by the within-a gap at h
    pix_b = np.asarray(pix_b, np.int64)
    shared_b = np.asarray(shared_in_a, np.float64)[pix_b]  # a's map at b's seed pixels (non-finite: NaN gaps)
    with np.errstate(invalid="ignore", over="ignore"):
        shared_bc = squash(shared_b)
    near = cKDTree(np.column_stack([pix_b // width, pix_b % width]).astype(float)).query_ball_point(
        np.column_stack([q // width, q % width]).astype(float), p.pixel_radius * max(stride_b, 1))
    ia = np.repeat(np.arange(na_), [len(c) for c in near]).astype(np.int64)
    ib = np.fromiter((j for c in near for j in c), np.int64, count=int(ia.size))
    gap = np.linalg.norm(shared_bc[ib] - za[ia], axis=1) / unit[ia]
    # a point hidden at h has only its occluder near its ray, in front of it: ray compression would hide the gap
    behind = (depth[ia] - np.linalg.norm(shared_b[ib], axis=1)) / depth[ia]
    ok = np.isfinite(gap) & (gap <= p.shared_gate_rel) & (behind <= p.occlusion_rel)
    n_gated = int(ok.sum())
    ia, ib, gap = ia[ok], ib[ok], gap[ok]
    if ia.size == 0:
        z = np.zeros(0)
        return Association(np.zeros(0, np.int64), np.zeros(0, np.int64), z, z, z, np.zeros((0, 3)), n_gated, 0, 0)

    # 2. motion residual after the local median of the motion differences (the chunks' smooth object errors)
    ma, mb = xa[ia] - xa[ia, :1], xb[ib] - xb[ib, :1]
    dm = ma - mb
    k = min(p.motion_neighbours, ia.size)
    _, nbr = cKDTree(za[ia]).query(za[ia], k=k)
    med = np.median(dm[np.asarray(nbr).reshape(ia.size, k)], axis=1)
    motion = np.sqrt(((dm - med) ** 2).sum(axis=2).mean(axis=1)) / depth[ia]
    ok = motion <= p.max_motion_rel
    n_traj = int((~ok).sum())
    ia, ib, gap, motion, ma, mb, med = ia[ok], ib[ok], gap[ok], motion[ok], ma[ok], mb[ok], med[ok]

    # 3. direction of the compensated motions; 4. cost and one-to-one assignment
    if T > 1:
        ok, ang, l_dir = direction_cue(ma[:, -1], mb[:, -1] + med[:, -1], depth[ia], p)
    else:
        ok, ang, l_dir = np.ones(ia.size, bool), np.zeros(ia.size), np.zeros(ia.size)
    n_dir = int((~ok).sum())
    cost = p.w_traj * gap + p.w_vel * motion + p.w_dir * l_dir
    ok &= cost < p.max_cost
    ia, ib, cost, motion, ang = ia[ok], ib[ok], cost[ok], motion[ok], ang[ok]
    k = assign_one_to_one(ia, ib, cost, na_, nb_, p.max_cost) if ia.size else np.zeros(0, np.int64)
    return Association(ia[k], ib[k], cost[k], motion[k], ang[k], np.zeros((k.size, 3)), n_gated, n_traj, n_dir)
