"""Where the shared-frame association looks, against the ground truth: one line per junction of a finished run.

For chunk a's reference-frame pixels, the association places each point in the overlap's first frame h through
a's own map of h (``stages.geometry.shared_frame_match.place_in_shared_frame``). This script scores that pixel
against the pixel of h that truly sees the point (scene ground truth of a ``longdpm synth`` log), and against the
projection through a's predicted camera of h, for static pixels (every 7th) and moving ones (on a moving object
and displaced by more than ``associate.min_displacement_rel`` over the chunk, as association's seeds are). Errors
are in pixels of h: the mean (dy, dx) shift and the median L1 size.

    .venv/bin/python benchmarks/assoc_lookup.py RUN_DIR LOG.mcap
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy.spatial import cKDTree

from stages.associate import AssociateParams
from stages.geometry.shared_frame_match import place_in_shared_frame
from stages.io.pointmaps import read_cameras, read_pointmaps
from workflows.dense_tracks import DenseTracker
from workflows.tracking_eval import GtCache, _identity_keys


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("log")
    args = ap.parse_args()
    p = AssociateParams()
    tracker = DenseTracker(args.run_dir)
    gts, store = GtCache(args.log, tracker.times), tracker.store
    print("junction | pixels | lookup mean (dy, dx), median |e| | camera mean (dy, dx), median |e|")
    for k in range(len(tracker.ranges) - 1):
        s_a, h = tracker.ranges[k][0], tracker.ranges[k + 1][0]
        g_a, g_h = gts.get([s_a])[0], gts.get([h])[0]
        H, W = g_h.depth_m.shape
        unit = f"chunk-{k:05d}"
        maps = read_pointmaps(store.output("predict", unit, "pointmaps.mcap"), {(s_a, s_a), (s_a, h), (h, h)})
        frames, _, T, K = read_cameras(store.output("predict", unit, "cameras.parquet"))
        j = list(frames).index(h)
        x = maps[(s_a, h)][0].reshape(-1, 3).astype(np.float64)
        shared = maps[(h, h)][0].reshape(-1, 3)
        disp = np.linalg.norm(x - maps[(s_a, s_a)][0].reshape(-1, 3), axis=1) / np.linalg.norm(x, axis=1)
        dynamic = np.isin(g_a.object_id.reshape(-1), sorted(g_a.dynamic_ids))
        _, true_px = cKDTree(_identity_keys(g_h, g_h)).query(_identity_keys(g_a, g_h))
        cells = []
        for name, pix in (("static", np.flatnonzero(~dynamic)[::7]),
                          ("moving", np.flatnonzero(dynamic & (disp > p.min_displacement_rel)))):
            if not len(pix):
                cells.append(f"{name}: none")
                continue
            ty, tx = true_px[pix] // W, true_px[pix] % W
            q, _ = place_in_shared_frame(x[pix], shared, p.ray_noise_ratio, p.shared_gate_rel, p.occlusion_rel)
            cam = np.linalg.inv(T[j]) @ np.c_[x[pix], np.ones(len(pix))].T
            uv = K[j] @ cam[:3]
            errs = []
            for ey, ex in ((q // W - ty, q % W - tx), (uv[1] / uv[2] - ty, uv[0] / uv[2] - tx)):
                e = np.c_[ey, ex]
                errs.append(f"({e[:, 0].mean():+.2f}, {e[:, 1].mean():+.2f}), {np.median(np.abs(e).sum(axis=1)):.1f}")
            cells.append(f"{name} {len(pix)}: {errs[0]} | {errs[1]}")
        print(f"{k} | " + " || ".join(cells))


if __name__ == "__main__":
    main()
