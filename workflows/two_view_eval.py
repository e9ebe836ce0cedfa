"""Two-view 4D reconstruction EPE of a run's predictor (paper Table 1; the DPM / V-DPM protocol).

Given two frames t0 and t1 = t0 + margin of the log, the run's own predictor (its ``predict`` config) predicts the
four point maps P0(t0), P0(t1), P1(t0), P1(t1) from those two frames alone, in view 0's camera frame. Each is
scored against the scene ground truth in the true view-0 camera frame after one Sim(3) fitted on P0(t0)
(``stages.geometry.tracking_metrics.two_view_errors``). Pairs start every ``PAIR_STRIDE``-th frame; margins 8 and
16 as in the paper. ``two_view_epe_m{margin}`` is the mean of the four maps' EPEs (pooled over pairs by pixel);
``two_view_epe_m{margin}_{p0t0,p0t1,p1t0,p1t1}`` are the four.

This scores the local predictor only: no chunking, registration, association or fusion takes part, so every
variant of a run with the same predictor gets the same numbers. A ``precomputed`` predictor has files for the
run's chunks only and is not scored.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.store import RunStore

MARGINS = (8, 16)
"""Frame gaps of the two views (the paper's Table 1)."""
PAIR_STRIDE = 10
"""Two-view pairs start every this many frames."""
FIRST_TWO_VIEW_CHUNK = 1_000_000
"""Chunk numbers given to the two-frame inputs: simulated predictors key their errors on the chunk number, so
these draw errors unlike any of the run's own chunks."""


def two_view_metrics(run_dir: str | Path, device: str = "cpu") -> dict[str, float]:
    """Every ``two_view_epe_*`` key of the module docstring for one run on a log with scene ground truth."""
    from stages.geometry.rest_pose import points_at_time
    from stages.geometry.tracking_metrics import TWO_VIEW_MAPS, two_view_errors
    from stages.io.chunks import read_chunking
    from stages.io.source_log import SourceLog
    from stages.predict import PredictParams, make_predictor
    from stages.predictors.base import ChunkInput, validate_prediction
    from workflows.tracking_eval import GtCache

    store = RunStore(run_dir)
    info = store.read_run_info()
    params = PredictParams(**info["config"]["predict"])
    if params.predictor == "precomputed":
        return {}
    source, topics = info["source"], info["topics"]
    times, _, _ = read_chunking(store.output("chunk", "video", "frames.parquet"),
                                store.output("chunk", "video", "chunks.parquet"))
    log = SourceLog(source, topics["image_topic"], topics["depth_topic"], topics["calibration_topic"])
    predictor = make_predictor(params, device)
    gts = GtCache(source, times, keep=4)
    out: dict[str, float] = {}
    n_pair = 0
    for margin in MARGINS:
        sums = {k: [0.0, 0] for k in TWO_VIEW_MAPS}
        for t0 in range(0, len(times) - margin, PAIR_STRIDE):
            t1 = t0 + margin
            frames = log.read_frames(int(times[t0]), int(times[t0])) + log.read_frames(int(times[t1]), int(times[t1]))
            depth, Ks = [f.depth_m for f in frames], [f.K for f in frames]
            chunk = ChunkInput(chunk=FIRST_TWO_VIEW_CHUNK + n_pair, frames=np.array([t0, t1]),
                               log_time_ns=times[[t0, t1]], rgb=np.stack([f.rgb for f in frames]),
                               depth_m=None if any(d is None for d in depth) else np.stack(depth),
                               K=None if any(K is None for K in Ks) else np.stack(Ks), source_path=source,
                               log_id=info["source_sha256"])
            n_pair += 1
            pairs = [(t0, t0), (t0, t1), (t1, t0), (t1, t1)]
            pred = predictor.predict(chunk, pairs)
            validate_prediction(pred, chunk, pairs, params.predictor)
            g0, g1 = gts.get([t0, t1])
            T_cam0_world = np.linalg.inv(g0.T_world_cam)

            def in_view0(g, at) -> np.ndarray:
                x = points_at_time(g.rest_xyz, g.object_id, at.world_from_rest).astype(np.float64)
                return x @ T_cam0_world[:3, :3].T + T_cam0_world[:3, 3]

            gt = {"p0t0": in_view0(g0, g0), "p0t1": in_view0(g0, g1), "p1t0": in_view0(g1, g0),
                  "p1t1": in_view0(g1, g1)}
            got = {"p0t0": pred.points[(t0, t0)], "p0t1": pred.points[(t0, t1)], "p1t0": pred.points[(t1, t0)],
                   "p1t1": pred.points[(t1, t1)]}
            for k, (s, n) in two_view_errors(got, gt, g0.depth_m, g1.depth_m).items():
                sums[k][0] += s
                sums[k][1] += n
        if all(n == 0 for _, n in sums.values()):
            continue
        per = {k: s / n if n else float("nan") for k, (s, n) in sums.items()}
        out[f"two_view_epe_m{margin}"] = float(np.mean(list(per.values())))
        out.update({f"two_view_epe_m{margin}_{k}": float(v) for k, v in per.items()})
    return out
