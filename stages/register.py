"""register: a Sim(3) S_a_b per adjacent chunk pair (a = k, b = k + 1), mapping chunk b's frame into a's.

This issue ships the ``base-window`` method: chain through the predicted camera poses of the overlap frames,
with scale from the ratio of overlap depths.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from pipeline.params import StageParams
from pipeline.stage import ArtifactSpec, Stage, StageContext
from schemas.pairs import overlap
from schemas.tables import make_table, write_table
from stages.geometry.pose_chain import camera_depths, depth_scale_ratio, sim3_from_shared_cameras
from stages.geometry.sim3 import Sim3


class RegisterParams(StageParams):
    method: Literal["base-window"] = "base-window"
    """Registration method: base-window chains predicted overlap camera poses (scale from overlap depths)."""
    inlier_threshold_rel: float = Field(0.05, gt=0)
    """A point counts as an inlier when its residual is below this fraction of chunk a's median depth."""


def overlap_residuals(pa_list: list[np.ndarray], pb_list: list[np.ndarray],
                      S: Sim3) -> tuple[float, float, np.ndarray]:
    """RMS of |p_a - p_b| (before) and |p_a - S p_b| (after), and the per-point after-residuals, all relative
    to chunk a's median point distance."""
    pa = np.concatenate([p.reshape(-1, 3) for p in pa_list]).astype(np.float64)
    pb = np.concatenate([p.reshape(-1, 3) for p in pb_list]).astype(np.float64)
    scale_ref = max(float(np.median(np.linalg.norm(pa, axis=1))), 1e-12)
    before = np.linalg.norm(pa - pb, axis=1) / scale_ref
    after = np.linalg.norm(pa - S.apply(pb), axis=1) / scale_ref
    return float(np.sqrt(np.mean(before ** 2))), float(np.sqrt(np.mean(after ** 2))), after


class RegisterStage(Stage):
    name = "register"
    version = "1"
    Params = RegisterParams
    upstream = ("chunk", "predict")
    unit_kind = "pair"
    outputs = {"pair": ArtifactSpec("pair.parquet", "parquet", "S_a_b with counts, residuals, fallback level")}

    def run(self, ctx: StageContext) -> dict:
        from stages.io.pointmaps import read_cameras, read_pointmaps
        from stages.predict import chunk_ranges

        p: RegisterParams = ctx.params
        a, b = ctx.index, ctx.index + 1
        _, _, ranges = chunk_ranges(ctx)
        lo, hi = overlap(ranges[a], ranges[b])
        shared = list(range(lo, hi + 1))
        cams = {}
        maps = {}
        for c in (a, b):
            unit = f"chunk-{c:05d}"
            frames, _, T, _ = read_cameras(ctx.input("predict", unit, "cameras.parquet"))
            row = {int(f): j for j, f in enumerate(frames)}
            cams[c] = T[[row[f] for f in shared]]
            maps[c] = read_pointmaps(ctx.input("predict", unit, "pointmaps.mcap"), {(f, f) for f in shared})
        depths_a = np.concatenate([camera_depths(maps[a][(f, f)][0], cams[a][n]) for n, f in enumerate(shared)])
        depths_b = np.concatenate([camera_depths(maps[b][(f, f)][0], cams[b][n]) for n, f in enumerate(shared)])
        S = sim3_from_shared_cameras(cams[a], cams[b], depth_scale_ratio(depths_a, depths_b))
        before, after, per_point = overlap_residuals([maps[a][(f, f)][0] for f in shared],
                                                     [maps[b][(f, f)][0] for f in shared], S)
        write_table(ctx.out / "pair.parquet", make_table("pair_transforms", {
            "pair": [ctx.index], "chunk_a": [a], "chunk_b": [b], "method": [p.method], "fallback_level": [2],
            "fallback_reason": ["base-window: predicted overlap camera poses by design"],
            "scale": [S.scale], "quat_xyzw": S.quat_xyzw[None], "translation": S.t[None],
            "overlap_frames": [len(shared)], "n_anchors": [0], "n_supports": [0],
            "residual_before": [before], "residual_after": [after],
            "inlier_ratio": [float(np.mean(per_point < p.inlier_threshold_rel))]}))
        return {"scale": S.scale, "residual_after": after}
