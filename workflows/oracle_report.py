"""Measure the oracle predictor's error model against ground truth: the numbers docs/oracle.md promises.

For chunks of a synthetic log it reports, relative to the chunk's median GT depth, over pixels nearer than
``far_depth_rel`` x the median depth (sky excluded, as LiDAR-based benchmarks do):
- ``epe``: mean end-point error of the own-time maps P_i(i) after the best Sim(3) to ground truth;
- ``cross_chunk_static`` / ``cross_chunk_dynamic``: after aligning chunk k+1 onto chunk k with a Sim(3) fitted
  on ground-truth-static pixels of the shared frames, the mean disagreement of static and of moving points away
  from occlusion boundaries (moving objects must disagree far more: the error does not average out);
- ``overconfident_share``: the share of the moving-object error (summed over pixels) carried by pixels whose
  confidence is at least the static median confidence;
- ``conf_informative``: mean error of the least-confident quartile / of the most-confident quartile (> 1);
- ``spatial_corr`` / ``temporal_corr``: correlation of the static relative depth error between horizontally
  adjacent pixels and between consecutive frames' maps, away from occlusion boundaries (whose extra noise is
  independent by design).
"""

from __future__ import annotations

import numpy as np

from pipeline.fingerprint import file_sha256
from stages.chunk import plan_chunks
from stages.geometry.rest_pose import points_at_time
from stages.geometry.sim3 import umeyama_sim3
from stages.io.ground_truth import read_gt_frames, read_gt_poses
from stages.io.source_log import SourceLog
from stages.predictors.base import ChunkInput
from stages.predictors.oracle import OracleParams, OraclePredictor, _boundary_mask
from schemas.pairs import required_pairs


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / max(np.sqrt((a * a).sum() * (b * b).sum()), 1e-30))


def chunk_prediction(log_path: str, ranges: list[tuple[int, int]], k: int, params: OracleParams):
    log = SourceLog(log_path)
    times = log.frame_times()
    s, e = ranges[k]
    frames = log.read_frames(int(times[s]), int(times[e]))
    chunk = ChunkInput(chunk=k, frames=np.arange(s, e + 1), log_time_ns=np.asarray(times[s:e + 1]),
                       rgb=np.stack([f.rgb for f in frames]), depth_m=None, K=None, source_path=str(log_path),
                       log_id=file_sha256(log_path))
    pairs = required_pairs(ranges[k], ranges[k - 1] if k else None, ranges[k + 1] if k + 1 < len(ranges) else None)
    gt = read_gt_frames(log_path, int(times[s]), int(times[e]))
    return OraclePredictor(params).predict(chunk, pairs), gt


def oracle_error_stats(log_path: str, params: OracleParams = OracleParams(), length: int = 16,
                       overlap: int = 4, max_chunks: int = 4) -> dict[str, float]:
    t_gt, _ = read_gt_poses(log_path)
    ranges = plan_chunks(len(t_gt), length, overlap)[:max_chunks]
    stats: dict[str, list[float]] = {k: [] for k in ("epe", "cross_chunk_static", "cross_chunk_dynamic",
                                                      "overconfident_share", "conf_informative",
                                                      "spatial_corr", "temporal_corr")}
    prev = None
    for k in range(len(ranges)):
        pred, gt = chunk_prediction(log_path, ranges, k, params)
        s, e = ranges[k]
        T_chunk_world = np.linalg.inv(gt[0].T_world_cam)
        own_pred, own_gt, conf, dyn = [], [], [], []
        for j, f in enumerate(range(s, e + 1)):
            g = gt[j]
            X = points_at_time(g.rest_xyz, g.object_id, g.world_from_rest).reshape(-1, 3)
            own_gt.append(X @ T_chunk_world[:3, :3].T + T_chunk_world[:3, 3])
            own_pred.append(pred.points[(f, f)].reshape(-1, 3).astype(np.float64))
            conf.append(pred.confidence[(f, f)].reshape(-1))
            dyn.append(np.isin(g.object_id, list(g.dynamic_ids)).reshape(-1))
        near = np.concatenate([(g.depth_m < params.far_depth_rel * np.median(g.depth_m)).reshape(-1) for g in gt])
        P, G = np.concatenate(own_pred), np.concatenate(own_gt)
        C_all, D_all = np.concatenate(conf), np.concatenate(dyn)
        S = umeyama_sim3(P[near], G[near])
        err_all = np.linalg.norm(S.apply(P) - G, axis=1)
        depth = float(np.median(np.linalg.norm(G, axis=1)))
        stats["epe"].append(float(err_all[near].mean() / depth))
        C, D, err = C_all[near], D_all[near], err_all[near]
        if D.sum() > 20:
            confident = C[D] >= np.median(C[~D])
            stats["overconfident_share"].append(float(err[D][confident].sum() / max(err[D].sum(), 1e-12)))
        q = np.quantile(C, [0.25, 0.75])
        stats["conf_informative"].append(float(err[C <= q[0]].mean() / max(err[C >= q[1]].mean(), 1e-12)))
        # signed relative range error of static, near, non-boundary pixels
        n = len(own_pred)
        H, W = gt[0].depth_m.shape
        signed = (np.linalg.norm(S.apply(P), axis=1) / np.maximum(np.linalg.norm(G, axis=1), 1e-9) - 1).reshape(n, H, W)
        boundary = np.stack([_boundary_mask(g.depth_m, params.boundary_px) for g in gt])
        st = (~D_all & near).reshape(n, H, W) & ~boundary
        both = st[:, :, 1:] & st[:, :, :-1]
        stats["spatial_corr"].append(_corr(signed[:, :, 1:][both], signed[:, :, :-1][both]))
        bt = st[1:] & st[:-1]
        stats["temporal_corr"].append(_corr(signed[1:][bt], signed[:-1][bt]))
        if prev is not None:
            pp, pgt, pranges = prev
            lo, hi = max(s, pranges[0]), min(e, pranges[1])
            A, B, dm, nr = [], [], [], []
            for f in range(lo, hi + 1):
                A.append(pp.points[(f, f)].reshape(-1, 3).astype(np.float64))
                B.append(pred.points[(f, f)].reshape(-1, 3).astype(np.float64))
                g = gt[f - s]
                dm.append(np.isin(g.object_id, list(g.dynamic_ids)).reshape(-1))
                nr.append(((g.depth_m < params.far_depth_rel * np.median(g.depth_m))
                           & ~_boundary_mask(g.depth_m, params.boundary_px)).reshape(-1))
            A, B, dm, nr = np.concatenate(A), np.concatenate(B), np.concatenate(dm), np.concatenate(nr)
            A, B, dm = A[nr], B[nr], dm[nr]
            S_ab = umeyama_sim3(B[~dm], A[~dm])
            gap = np.linalg.norm(S_ab.apply(B) - A, axis=1)
            scale_a = float(np.median(np.linalg.norm(A, axis=1)))
            stats["cross_chunk_static"].append(float(gap[~dm].mean() / scale_a))
            if dm.sum() > 20:
                stats["cross_chunk_dynamic"].append(float(gap[dm].mean() / scale_a))
        prev = (pred, gt, ranges[k])
    return {k: float(np.mean(v)) if v else float("nan") for k, v in stats.items()}
