"""associate: link the dynamic tracklets of adjacent chunks across their boundary (paper section 3.3).

Per pair (a, b): the reference-row tracks of both chunks over the overlap times, P_{s_a}(t) and P_{s_b}(t),
are brought into chunk a's frame with the registered S_a_b, filtered to confident moving candidates,
subsampled, gated by endpoint distance and matched one-to-one on the multi-cue cost.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from pipeline.params import StageParams
from pipeline.stage import ArtifactSpec, Stage, StageContext
from schemas.pairs import overlap
from schemas.tables import make_table, write_table
from stages.geometry.tracklets import associate, dynamic_candidates
from stages.register import read_pair_sim3

TRACK_ID_CHUNK_SHIFT = 32


class AssociateParams(StageParams):
    max_seeds: int = Field(2000, ge=1)
    """Most candidate tracklets per chunk and pair (subsampled on a regular pixel grid)."""
    min_confidence: float = Field(1.5, gt=0)
    """Candidates need a mean confidence over the overlap above this (confidences are >= 1, V-DPM style)."""
    min_displacement_rel: float = Field(0.01, ge=0)
    """Candidates must move more than this fraction of the median depth over the overlap (drops static ones)."""
    gate_rel: float = Field(0.05, gt=0)
    """Endpoint gate radius gamma_p, as a fraction of the median depth."""
    max_cost: float = Field(0.5, gt=0)
    """Pairs costing more than this are never matched."""
    w_traj: float = Field(1.0, ge=0)
    """lambda_traj: weight of the mean trajectory gap (relative to median depth)."""
    w_vel: float = Field(1.0, ge=0)
    """lambda_vel: weight of the speed difference (relative to median depth per frame)."""
    w_dir: float = Field(0.5, ge=0)
    """lambda_dir: weight of the direction mismatch (1 - cos) / 2."""


def reference_tracklets(maps: dict, ref_frame: int, times: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """(H*W, T, 3) tracks of the reference frame's pixels over ``times`` and their mean confidence (H*W,)."""
    tracks = np.stack([maps[(ref_frame, t)][0].reshape(-1, 3) for t in times], axis=1)
    conf = np.mean([maps[(ref_frame, t)][1].reshape(-1) for t in times], axis=0)
    return tracks, conf


class AssociateStage(Stage):
    name = "associate"
    version = "1"
    Params = AssociateParams
    upstream = ("chunk", "predict", "register")
    unit_kind = "pair"
    outputs = {"matches": ArtifactSpec("matches.parquet", "parquet", "track_a <-> track_b with cost")}

    def run(self, ctx: StageContext) -> dict:
        from stages.io.pointmaps import read_pointmaps
        from stages.predict import chunk_ranges

        p: AssociateParams = ctx.params
        a, b = ctx.index, ctx.index + 1
        _, _, ranges = chunk_ranges(ctx)
        lo, hi = overlap(ranges[a], ranges[b])
        times = list(range(lo, hi + 1))
        S_a_b = read_pair_sim3(ctx.input("register", f"pair-{ctx.index:05d}", "pair.parquet"))
        sa, sb = ranges[a][0], ranges[b][0]
        maps_a = read_pointmaps(ctx.input("predict", f"chunk-{a:05d}", "pointmaps.mcap"), {(sa, t) for t in times})
        maps_b = read_pointmaps(ctx.input("predict", f"chunk-{b:05d}", "pointmaps.mcap"), {(sb, t) for t in times})
        tracks_a, conf_a = reference_tracklets(maps_a, sa, times)
        tracks_b, conf_b = reference_tracklets(maps_b, sb, times)
        tracks_b = S_a_b.apply(tracks_b)
        scale = max(float(np.median(np.linalg.norm(tracks_a[:, 0], axis=1))), 1e-12)
        cand = []
        for tracks, conf in ((tracks_a, conf_a), (tracks_b, conf_b)):
            idx = dynamic_candidates(tracks, conf, p.min_confidence, p.min_displacement_rel * scale)
            stride = max(1, int(np.ceil(len(idx) / p.max_seeds)))
            cand.append(idx[::stride])
        ia, ib, cost = associate(tracks_a[cand[0]], tracks_b[cand[1]], scale, p.gate_rel * scale, p.max_cost,
                                 p.w_traj, p.w_vel, p.w_dir)
        pa, pb = cand[0][ia], cand[1][ib]
        dist = np.linalg.norm(tracks_a[pa] - tracks_b[pb], axis=2).mean(axis=1) / scale if len(pa) else np.zeros(0)
        write_table(ctx.out / "matches.parquet", make_table("matches", {
            "pair": np.full(len(pa), ctx.index), "track_a": (a << TRACK_ID_CHUNK_SHIFT) + pa.astype(np.int64),
            "track_b": (b << TRACK_ID_CHUNK_SHIFT) + pb.astype(np.int64), "cost": cost, "distance_rel": dist}))
        return {"candidates_a": int(len(cand[0])), "candidates_b": int(len(cand[1])), "matches": int(len(pa))}
