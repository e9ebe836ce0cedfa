"""register: a Sim(3) S_a_b per adjacent chunk pair (a = k, b = k + 1), mapping chunk b's frame into a's.

The maths (static-aware overlap abstraction, eq. 1-2, and the fallback hierarchy) lives in
``stages.geometry.overlap_registration``; this wrapper reads both chunks' overlap rows P_tau(t), one source frame
tau at a time, reducing each to its track summary on the decode threads while the files are read (a chunk's 16
maps at 518x518 are 70 MB decoded), then writes the pair table and a Foxglove overlay of the first overlap
frame's static anchors (green) and dynamic supports (red).
"""

from __future__ import annotations

import numpy as np

from pipeline.stage import ArtifactSpec, Stage, StageContext
from schemas import foxglove as fx
from schemas import topics
from schemas.frames import chunk_frame
from schemas.mcap_io import McapArtifactWriter
from schemas.pairs import overlap
from schemas.tables import make_table, write_table
from stages.geometry.overlap_registration import PairRegistration, RegistrationParams, register_tracks, track_times
from stages.geometry.sim3 import Sim3
from stages.geometry.static_anchors import summarise_track
from stages.io.transforms import read_sim3s

ANCHOR_RGB = np.array([40, 200, 60], np.uint8)
SUPPORT_RGB = np.array([230, 40, 40], np.uint8)
OTHER_RGB = np.array([140, 140, 140], np.uint8)
OVERLAY_POINTS = 20000  # points of the Foxglove overlap overlay (a regular pixel grid)


def pair_row(index: int, a: int, b: int, n_frames: int, r: PairRegistration) -> dict:
    S = r.S_a_b
    return {"pair": [index], "chunk_a": [a], "chunk_b": [b], "method": [r.method],
            "fallback_level": [r.fallback_level], "fallback_reason": [r.fallback_reason], "scale": [S.scale],
            "quat_xyzw": S.quat_xyzw[None], "translation": np.asarray(S.t)[None], "overlap_frames": [n_frames],
            "n_anchors": [r.n_anchors], "n_supports": [r.n_supports], "residual_before": [r.residual_before],
            "residual_after": [r.residual_after], "inlier_ratio": [r.inlier_ratio]}


def read_pair_sim3(path) -> Sim3:
    """S_a_b from a committed pair.parquet."""
    return read_sim3s(path, "pair_transforms")[0]


class RegisterStage(Stage):
    name = "register"
    version = "4"
    Params = RegistrationParams
    upstream = ("chunk", "predict")
    unit_kind = "pair"
    concurrent_units = True  # a pair keeps 1.2-1.5 of 2 cores busy (decode threads, then one-core maths)
    outputs = {"pair": ArtifactSpec("pair.parquet", "parquet", "S_a_b with counts, residuals, fallback level"),
               "overlay": ArtifactSpec("overlap.mcap", "mcap", "static anchors / dynamic supports (Foxglove)")}

    def run(self, ctx: StageContext) -> dict:
        from concurrent.futures import ThreadPoolExecutor

        from stages.io.chunks import chunk_ranges
        from stages.io.pointmaps import DECODE_THREADS, read_cameras, read_rows

        p: RegistrationParams = ctx.params
        times, _, ranges = chunk_ranges(ctx)
        a, b = ctx.index, ctx.index + 1
        lo, hi = overlap(ranges[a], ranges[b])
        shared = list(range(lo, hi + 1))
        rows = {tau: track_times(p.method, shared, tau) for tau in shared}
        cams, pending = {}, {}
        with ThreadPoolExecutor(DECODE_THREADS) as pool:
            for c in (a, b):  # both chunks' rows are decoded and summarised on the pool while the files are read
                unit = f"chunk-{c:05d}"
                frames, _, T, _ = read_cameras(ctx.input("predict", unit, "cameras.parquet"))
                row = {int(f): j for j, f in enumerate(frames)}
                cams[c] = T[[row[f] for f in shared]]
                pending[c] = read_rows(ctx.input("predict", unit, "pointmaps.mcap"), rows, summarise_track, pool)
            tracks = {c: [pending[c][tau].result() for tau in shared] for c in (a, b)}
        r = register_tracks(shared, tracks[a], tracks[b], cams[a], cams[b], p)
        write_table(ctx.out / "pair.parquet", make_table("pair_transforms", pair_row(ctx.index, a, b, len(shared), r)))
        self._write_overlay(ctx, tracks[a][0].points, r, a, int(times[lo]))
        return {"method": r.method, "fallback_level": r.fallback_level, "fallback_reason": r.fallback_reason,
                "n_anchors": r.n_anchors, "n_supports": r.n_supports, "scale": r.S_a_b.scale}

    def _write_overlay(self, ctx: StageContext, points_a: np.ndarray, r: PairRegistration, a: int, lt: int) -> None:
        from stages.io.pointmaps import preview_indices

        # A regular grid, as the other previews: the full overlap at 518x518 was 4 MB per pair to inspect.
        idx = preview_indices(*points_a.shape[:2], OVERLAY_POINTS)
        anchor, support = r.anchor_mask.reshape(-1)[idx, None], r.support_mask.reshape(-1)[idx, None]
        rgb = np.where(anchor, ANCHOR_RGB, np.where(support, SUPPORT_RGB, OTHER_RGB)).astype(np.uint8)
        with McapArtifactWriter(ctx.out / "overlap.mcap", provenance=ctx.provenance(self.name)) as w:
            w.protobuf(topics.REGISTER_OVERLAP_CLOUD,
                       fx.point_cloud(points_a.reshape(-1, 3)[idx], rgb, chunk_frame(a), lt), lt)
            w.json(topics.REGISTER_PAIR, {"pair": ctx.index, "method": r.method, "fallback_level": r.fallback_level,
                                          "fallback_reason": r.fallback_reason, "n_anchors": r.n_anchors,
                                          "n_supports": r.n_supports, "scale": r.S_a_b.scale}, lt)
