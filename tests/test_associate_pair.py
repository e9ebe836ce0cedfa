"""associate_pair on a planted overlap: which of chunk a's seed tracklets become track fragments
(``confirm_by_b``): chunk b, predicting the same overlap frames from nearer, must also see motion near them."""

from __future__ import annotations

import numpy as np

from stages.associate import AssociateParams, associate_pair
from stages.geometry.sim3 import Sim3

H = W = 32
T = 4
F = 32.0


def _plane(depth: float = 2.0) -> np.ndarray:
    """(H*W, 3) a fronto-parallel plane seen by a camera at the origin (focal F, centred)."""
    v, u = np.mgrid[:H, :W].astype(float)
    return np.stack([(u - (W - 1) / 2) / F * depth, (v - (H - 1) / 2) / F * depth, np.full_like(u, depth)],
                    -1).reshape(-1, 3)


def _blob(y0: int, x0: int, n: int = 6) -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[y0:y0 + n, x0:x0 + n] = True
    return np.flatnonzero(m)


def test_a_fragment_needs_motion_in_b_where_a_sees_it_at_the_shared_frame():
    X = _plane()
    agree, disagree, hidden = _blob(4, 4), _blob(4, 20), _blob(20, 12)
    step = np.array([0.04, 0.0, 0.0])  # 2 % of the depth per frame, sideways
    tr_a = np.repeat(X[:, None], T, axis=1)
    tr_b = tr_a.copy()
    t = np.arange(T)[None, :, None]
    for blob in (agree, disagree, hidden):
        tr_a[blob] += t * step
    tr_a[hidden] *= 1.5  # behind the plane at h: hidden there, so b cannot tell
    tr_b[agree] += t * step  # b sees only the first blob move; the second is still in b (a's drift)
    conf = np.full((H * W, T), 3.0)
    depth = X[:, 2].copy()
    S = Sim3(1.0, np.eye(3), np.zeros(3))

    def fragments(p: AssociateParams) -> dict:
        per_time = lambda x: [x[:, j] for j in range(T)]  # noqa: E731
        sp = associate_pair(per_time(tr_a), per_time(tr_b), per_time(conf), per_time(conf), depth, depth, X, S,
                            (H, W), p)
        kept = set(sp.seeds_a[sp.track_a].tolist())
        return {name: np.mean([px in kept for px in blob]) for name, blob in
                (("agree", agree), ("disagree", disagree), ("hidden", hidden))}, sp

    shares, sp = fragments(AssociateParams())
    assert set(agree) | set(disagree) | set(hidden) <= set(sp.seeds_a.tolist())  # all three blobs are seeds
    assert shares == {"agree": 1.0, "disagree": 0.0, "hidden": 1.0}, shares
    assert len(sp.association.ia) > 0 and sp.track_a[sp.association.ia].all()  # matched seeds stay fragments
    off, _ = fragments(AssociateParams(confirm_by_b=False))
    assert off == {"agree": 1.0, "disagree": 1.0, "hidden": 1.0}, off


def test_a_static_overlap_seeds_and_matches_nothing():
    X = _plane()
    still = [X.copy() for _ in range(T)]  # nothing moves: no seeds on either side (none in a's chunk only)
    moving_a = [X + j * np.array([0.04, 0.0, 0.0]) * np.isin(np.arange(H * W), _blob(4, 4))[:, None]
                for j in range(T)]
    conf = [np.full(H * W, 3.0) for _ in range(T)]
    depth = X[:, 2].copy()
    S = Sim3(1.0, np.eye(3), np.zeros(3))
    for method in ("shared-frame", "tracklets"):
        p = AssociateParams(method=method)
        for tr_a in (still, moving_a):
            sp = associate_pair(tr_a, still, conf, conf, depth, depth, X, S, (H, W), p)
            assert len(sp.seeds_b) == 0 and len(sp.association.ia) == 0 and len(sp.pixel_a) == 0
            assert (len(sp.seeds_a) > 0) == (tr_a is moving_a)

