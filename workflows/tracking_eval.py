"""Tracking metrics of a run against its synthetic log's scene ground truth (protocols in docs/metrics.md).

- ``tracking_epe`` (``_dynamic``, ``_cross``, ``_cross_dynamic``, ``_within``): 10-frame snippets starting at every
  ``predict.track_every``-th frame, every pixel of the first frame, one Sim(3) per snippet fitted on its first
  frame (``stages.geometry.tracking_metrics``); ``_cross`` pools the snippets that straddle a chunk boundary.
- ``long_range_epe``: the same over snippets of 3 chunk lengths.
- ``id_continuity``, ``id_switches``, ``id_switch_rate``: at every junction a snippet crosses, the moving pixels of
  its first frame whose physical point is visible in the next chunk's reference frame: the share continued onto
  that point (same object, within ``ID_TOL_REL`` of its depth in the world at the reference frame's time), and
  how many land on another point.
- ``continued_by_association``, ``continued_by_rule``, ``ended``: shares of the pixels crossing a junction.
- ``assoc_precision``, ``assoc_recall``: association's matches scored against the ground truth (a match is correct
  when both seed tracklets follow the same point: same object, world distance at b's reference time within
  ``ID_TOL_REL`` of depth, at least one seed grid stride); recall divides the correct matches of moving a-seeds by
  the most such matches a one-to-one association could make (a maximum bipartite matching of the moving a-seeds
  onto the b-seeds that see the same point): where an object shrinks in view, several a-seeds share one partner.
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from pipeline.store import RunStore
from schemas.tables import column, read_table
from stages.geometry.continuation import BY_ASSOCIATION, BY_RULE, ENDED
from stages.geometry.tracking_metrics import TrackingError, snippet_tracking_error

TRACKING_SNIPPET = 10
"""Frames per dense-tracking snippet (the paper's and V-DPM's 10-frame tracking EPE)."""
LONG_RANGE_CHUNKS = 3
"""Long-range snippets span this many chunk lengths."""
ID_TOL_REL = 0.03
"""Two tracks follow the same physical point when they lie on the same object within this fraction of the point's
depth of each other at the same time: about the per-pixel depth error of the simulated predictor (2-3 % along the
ray at a chunk's ends), below which no geometric cue can tell neighbouring points apart. ``assoc_precision_2px``
and ``assoc_precision_object`` report the same matches at 2 pixel footprints and at "same object"."""


class GtCache:
    """Ground-truth frames by frame index, read by time range and kept for a while."""

    def __init__(self, source: str, times: np.ndarray, keep: int = 64):
        self.source, self.times, self.keep = source, times, keep
        self._frames: OrderedDict[int, object] = OrderedDict()

    def get(self, frames: list[int]) -> list:
        from stages.io.ground_truth import read_gt_frames

        missing = [f for f in frames if f not in self._frames]
        if missing:
            lo, hi = min(missing), max(missing)
            got = read_gt_frames(self.source, int(self.times[lo]), int(self.times[hi]))
            if len(got) != hi - lo + 1:
                from pipeline.errors import InputError

                raise InputError(f"{self.source}: {len(got)} ground-truth frames for frames {lo}..{hi}; "
                                 "the log has no complete scene ground truth")
            for f, g in zip(range(lo, hi + 1), got):
                self._frames[f] = g
        for f in frames:
            self._frames.move_to_end(f)
        while len(self._frames) > max(self.keep, len(frames)):
            self._frames.popitem(last=False)
        return [self._frames[f] for f in frames]


def gt_snippet(gt: list) -> np.ndarray:
    """(T, H, W, 3) ground-truth positions of gt[0]'s pixels at each frame's time, in the true camera-f frame."""
    from stages.geometry.rest_pose import points_at_time

    T_cam_world = np.linalg.inv(gt[0].T_world_cam)
    return np.stack([points_at_time(gt[0].rest_xyz, gt[0].object_id, g.world_from_rest).astype(np.float64)
                     @ T_cam_world[:3, :3].T + T_cam_world[:3, 3] for g in gt])


def _identity_keys(g, at) -> np.ndarray:
    """(P, 4) per pixel of frame g: its surface point in the world at frame ``at``'s time, and its object id
    (ids far apart, so the nearest key is on the same object)."""
    from stages.geometry.rest_pose import points_at_time

    ids = g.object_id.reshape(-1).astype(np.float64)
    xyz = points_at_time(g.rest_xyz, g.object_id, at.world_from_rest).reshape(-1, 3).astype(np.float64)
    return np.column_stack([xyz, ids * 1e6])


def same_point(g_a, pix_a: np.ndarray, g_b, pix_b: np.ndarray, tol: np.ndarray) -> np.ndarray:
    """(n,) bool: pixel pix_a of frame g_a and pix_b of frame g_b see the same physical point (within tol, metres,
    compared at g_b's time)."""
    ka, kb = _identity_keys(g_a, g_b)[pix_a], _identity_keys(g_b, g_b)[pix_b]
    return np.linalg.norm(ka - kb, axis=1) <= tol


def one_to_one_partners(g_a, pix_a: np.ndarray, g_b, candidates: np.ndarray, tol: np.ndarray) -> int:
    """The most pixels of ``pix_a`` (frame g_a) that can be matched one-to-one to pixels among ``candidates`` of
    frame g_b seeing the same point (within ``tol`` (n,), metres): the most correct matches a one-to-one
    association (eq. 4) can make, so the denominator of recall."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import maximum_bipartite_matching

    if len(candidates) == 0 or len(pix_a) == 0:
        return 0
    ka, kb = _identity_keys(g_a, g_b)[pix_a], _identity_keys(g_b, g_b)[candidates]
    near = cKDTree(kb).query_ball_point(ka, float(np.max(tol)))
    i = np.repeat(np.arange(len(pix_a)), [len(c) for c in near])
    j = np.fromiter((x for c in near for x in c), np.int64, count=int(i.size))
    ok = np.linalg.norm(ka[i] - kb[j], axis=1) <= tol[i]
    if not ok.any():
        return 0
    G = csr_matrix((np.ones(int(ok.sum())), (i[ok], j[ok])), shape=(len(pix_a), len(candidates)))
    return int((maximum_bipartite_matching(G, perm_type="column") >= 0).sum())


def footprint(g) -> np.ndarray:
    """(P,) one pixel's footprint on the surface (depth / fx) of every pixel of frame g."""
    return (g.depth_m.reshape(-1) / float(g.K[0, 0])).astype(np.float64)


def tolerance(g, stride: float = 1.0) -> np.ndarray:
    """(P,) same-point tolerance of every pixel of frame g: ID_TOL_REL x depth, at least ``stride`` footprints."""
    return np.maximum(ID_TOL_REL * g.depth_m.reshape(-1).astype(np.float64), stride * footprint(g))


def snippet_metrics(tracker, gts: GtCache, length: int) -> tuple[TrackingError, TrackingError, TrackingError, dict]:
    """Pooled (all, cross, within) errors of every snippet of ``length`` frames, and junction statistics."""
    total = cross = within = TrackingError(0.0, 0, 0.0, 0, 0.0, 0.0)
    hops = {"crossing": 0, BY_ASSOCIATION: 0, BY_RULE: 0, ENDED: 0, "id_denominator": 0, "id_correct": 0,
            "id_switches": 0, "id_continued": 0}
    trees: dict[int, tuple[np.ndarray, cKDTree]] = {}

    def frame_keys(frame: int) -> tuple[np.ndarray, cKDTree]:
        """A reference frame's identity keys and their KD-tree, built once: many snippets cross each junction."""
        if frame not in trees:
            g = gts.get([frame])[0]
            keys = _identity_keys(g, g)
            trees[frame] = (keys, cKDTree(keys))
        return trees[frame]
    for f in tracker.snippet_starts(length):
        track = tracker.track(f, length)
        gt = gts.get(list(range(f, f + length)))
        dynamic = np.isin(gt[0].object_id, sorted(gt[0].dynamic_ids))
        e = snippet_tracking_error(track.points_xyz_world, gt_snippet(gt), dynamic, gt[0].depth_m)
        total = total + e
        if track.hops:
            cross = cross + e
        else:
            within = within + e
        alive = np.ones(dynamic.size, bool)
        rows = np.flatnonzero(dynamic.reshape(-1))
        tol = tolerance(gt[0])[rows]
        for hop in track.hops:
            hops["crossing"] += int(alive.sum())
            for how in (BY_ASSOCIATION, BY_RULE):
                hops[how] += int((alive & (hop.how == how)).sum())
            hops[ENDED] += int((alive & (hop.how == ENDED)).sum())
            alive = hop.pixel >= 0
            keys_b, tree_b = frame_keys(hop.source_b)
            ka = _identity_keys(gt[0], gts.get([hop.source_b])[0])[rows]
            has = tree_b.query(ka, k=1)[0] <= tol          # the point is visible in b's reference frame
            v = hop.pixel[rows]
            cont = v >= 0
            ok = np.zeros(len(rows), bool)                   # continued onto that very point
            ok[cont] = np.linalg.norm(ka[cont] - keys_b[v[cont]], axis=1) <= tol[cont]
            hops["id_denominator"] += int(has.sum())
            hops["id_correct"] += int((ok & has).sum())
            hops["id_continued"] += int(cont.sum())
            hops["id_switches"] += int((cont & ~ok).sum())
    return total, cross, within, hops


def association_scores(store: RunStore, gts: GtCache, ranges: list[tuple[int, int]]) -> dict[str, float]:
    """Precision and recall of every junction's matches against the scene ground truth (pooled)."""
    correct = matched = found = with_partner = same_object = close_2px = 0
    for k in range(len(ranges) - 1):
        mpath = store.output("associate", f"pair-{k:05d}", "matches.parquet")
        spath = store.output("associate", f"pair-{k:05d}", "seeds.parquet")
        if not (mpath.exists() and spath.exists()):
            continue
        m, sd = read_table(mpath, "matches"), read_table(spath, "seeds")
        side, pix = column(sd, "side").astype(int), column(sd, "pixel").astype(np.int64)
        stride = float(column(sd, "grid_stride")[0]) if len(sd) else 1.0
        g_a, g_b = gts.get([ranges[k][0]])[0], gts.get([ranges[k + 1][0]])[0]
        seeds_a, seeds_b = pix[side == 0], pix[side == 1]
        pa, pb = column(m, "pixel_a").astype(np.int64), column(m, "pixel_b").astype(np.int64)
        tol_a = tolerance(g_a, stride)
        ok = same_point(g_a, pa, g_b, pb, tol_a[pa])
        correct += int(ok.sum())
        same_object += int((g_a.object_id.reshape(-1)[pa] == g_b.object_id.reshape(-1)[pb]).sum())
        close_2px += int(same_point(g_a, pa, g_b, pb, 2.0 * footprint(g_a)[pa]).sum())
        matched += len(pa)
        dyn_a = seeds_a[np.isin(g_a.object_id.reshape(-1)[seeds_a], sorted(g_a.dynamic_ids))]
        with_partner += one_to_one_partners(g_a, dyn_a, g_b, seeds_b, tol_a[dyn_a])
        found += int((ok & np.isin(pa, dyn_a)).sum())
    div = lambda a, n: a / n if n else float("nan")  # noqa: E731
    return {"assoc_precision": div(correct, matched), "assoc_precision_object": div(same_object, matched),
            "assoc_precision_2px": div(close_2px, matched),
            "assoc_recall": div(found, with_partner),
            "assoc_matches": float(matched), "assoc_partners": float(with_partner)}


def tracking_metrics(run_dir: str | Path, source: str) -> dict[str, float]:
    """Every tracking metric of the module docstring for one run (needs a log with scene ground truth)."""
    from workflows.dense_tracks import DenseTracker

    tracker = DenseTracker(run_dir)
    gts = GtCache(source, tracker.times)
    out: dict[str, float] = {}
    if tracker.n_frames < TRACKING_SNIPPET:
        return out
    total, cross, within, hops = snippet_metrics(tracker, gts, TRACKING_SNIPPET)
    out.update(total.metrics("tracking_epe"))
    for key, e in (("tracking_epe_cross", cross), ("tracking_epe_within", within)):
        m = e.metrics(key)
        out.update({k: m[k] for k in (key, f"{key}_dynamic", f"{key}_points", f"{key}_dynamic_points")})
    n = hops["crossing"]
    out.update({"continued_by_association": hops[BY_ASSOCIATION] / n if n else float("nan"),
                "continued_by_rule": hops[BY_RULE] / n if n else float("nan"),
                "ended": hops[ENDED] / n if n else float("nan"),
                "id_continuity": hops["id_correct"] / hops["id_denominator"] if hops["id_denominator"] else float("nan"),
                "id_switches": float(hops["id_switches"]),
                "id_switch_rate": hops["id_switches"] / hops["id_continued"] if hops["id_continued"] else float("nan")})
    L = int(tracker.store.read_run_info()["config"]["chunk"]["length"])
    long_len = LONG_RANGE_CHUNKS * L
    if tracker.n_frames >= long_len:
        lr, _, _, _ = snippet_metrics(tracker, gts, long_len)
        m = lr.metrics("long_range_epe")
        out.update({"long_range_epe": m["long_range_epe"], "long_range_epe_dynamic": m["long_range_epe_dynamic"],
                    "long_range_frames": float(long_len)})
    out.update(association_scores(tracker.store, gts, tracker.ranges))
    return out
