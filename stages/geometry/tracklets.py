"""Cross-chunk tracklet association in the aligned frame (pure compute, no I/O).

Tracklets are the chunk-local dense tracks of a chunk's reference-frame pixels restricted to the overlap
times: (N, T, 3) positions. Association gates pairs by endpoint distance, scores them with the trajectory,
velocity and direction cues of the paper's multi-cue cost (eq. 3), and solves a one-to-one assignment where
every tracklet may stay unmatched (a dummy column per tracklet at the gate cost).
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix, diags, hstack
from scipy.sparse.csgraph import min_weight_full_bipartite_matching
from scipy.spatial import cKDTree


def dynamic_candidates(tracks: np.ndarray, conf_mean: np.ndarray, min_conf: float,
                       min_displacement: float) -> np.ndarray:
    """Indices of confident tracklets that move more than ``min_displacement`` over the window."""
    disp = np.linalg.norm(tracks[:, -1] - tracks[:, 0], axis=1)
    return np.flatnonzero((conf_mean > min_conf) & (disp > min_displacement))


def multi_cue_cost(ta: np.ndarray, tb: np.ndarray, scale: float, w_traj: float, w_vel: float,
                   w_dir: float) -> np.ndarray:
    """Cost of candidate pairs ta[n] <-> tb[n], both (n, T, 3): normalised trajectory gap + speed + direction."""
    traj = np.linalg.norm(ta - tb, axis=2).mean(axis=1) / scale
    va, vb = np.diff(ta, axis=1), np.diff(tb, axis=1)
    sa, sb = np.linalg.norm(va, axis=2), np.linalg.norm(vb, axis=2)
    vel = np.abs(sa - sb).mean(axis=1) / scale
    cos = (va * vb).sum(axis=2) / np.maximum(sa * sb, 1e-12)
    direction = (1.0 - cos).mean(axis=1) / 2.0
    return w_traj * traj + w_vel * vel + w_dir * direction


def associate(tracks_a: np.ndarray, tracks_b: np.ndarray, scale: float, gate: float, max_cost: float,
              w_traj: float = 1.0, w_vel: float = 1.0, w_dir: float = 0.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One-to-one matches (ia, ib, cost) between (Na, T, 3) and (Nb, T, 3) tracklets in one frame.

    ``gate`` is the endpoint radius (absolute units); ``scale`` normalises the cost; pairs costing more than
    ``max_cost`` are never matched.
    """
    empty = (np.zeros(0, int), np.zeros(0, int), np.zeros(0))
    if len(tracks_a) == 0 or len(tracks_b) == 0:
        return empty
    tree_b = cKDTree(tracks_b[:, 0])
    D = cKDTree(tracks_a[:, 0]).sparse_distance_matrix(tree_b, gate, output_type="coo_matrix")
    if D.nnz == 0:
        return empty
    ia, ib = D.row, D.col
    cost = multi_cue_cost(tracks_a[ia], tracks_b[ib], scale, w_traj, w_vel, w_dir)
    keep = cost < max_cost
    ia, ib, cost = ia[keep], ib[keep], cost[keep]
    if len(ia) == 0:
        return empty
    na, nb = len(tracks_a), len(tracks_b)
    # Explicit zeros are dropped by scipy's sparse graph routines: shift costs off zero.
    C = csr_matrix((cost + 1e-9, (ia, ib)), shape=(na, nb))
    dummy = diags(np.full(na, max_cost + 1e-9), format="csr")
    rows, cols = min_weight_full_bipartite_matching(hstack([C, dummy], format="csr"))
    real = cols < nb
    ra, rb = rows[real], cols[real]
    lookup = {(int(x), int(y)): float(c) for x, y, c in zip(ia, ib, cost)}
    return ra, rb, np.array([lookup[(int(x), int(y))] for x, y in zip(ra, rb)])
