"""associate: link the dynamic tracklets of adjacent chunks across their boundary (paper sections 3.3-3.4).

Per pair (a, b): the reference-row tracks of both chunks over the overlap times, P_{s_a}(t) and P_{s_b}(t), are
brought into chunk a's frame with register's S_a_b, seeded among confident moving pixels (a on a regular grid, b
on every such pixel up to ``max_seeds_b``), gated, scored and matched one-to-one: through chunk a's own map of the
overlap's first frame (``method`` shared-frame, ``stages.geometry.shared_frame_match``) or by comparing both chunks'
3D tracklets (tracklets, ``stages.geometry.tracklets``). The matches then refine S_a_b (eq. 5-7,
``stages.geometry.refine``) when they are numerous and a held-out residual says they help; the decision and its
reason go to ``refinement.parquet`` next to register's fallback record, and fuse chains that table's S_a_b.
"""

from __future__ import annotations

from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from pydantic import Field

from pipeline.stage import ArtifactSpec, Stage, StageContext
from schemas.pairs import overlap
from schemas.tables import column, make_table, read_table, write_table
from stages.geometry.refine import Refinement, refine_alignment
from stages.geometry.shared_frame_match import associate_through_shared_frame, place_in_shared_frame
from stages.geometry.sim3 import Sim3
from stages.geometry.tracklet_priors import associate_seeds, seed_side
from stages.geometry.tracklets import Association, AssociationParams, seed_stride
from stages.geometry.vectors import rows_over_time
from stages.register import read_pair_sim3

TRACK_ID_CHUNK_SHIFT = 32
ICP_PARAMS = ("search_rel", "inlier_rel", "fine_rel", "min_support", "min_normal_spread", "min_support_frac",
              "stay_margin", "vote_peaks", "segment_radius_rel", "segment_motion_rel")
"""Params of association's per-region ICP compensation, used only with ``compensate``."""


def local_track_id(chunk: int, pixel: np.ndarray) -> np.ndarray:
    """Local track id of pixels of a chunk's reference frame: chunk << 32 | pixel."""
    return (np.int64(chunk) << TRACK_ID_CHUNK_SHIFT) + np.asarray(pixel, dtype=np.int64)


SHARED_FRAME_ONLY = ("max_seeds_b", "pixel_radius", "shared_gate_rel", "occlusion_rel", "max_motion_rel",
                     "motion_neighbours", "confirm_by_b")
TRACKLETS_ONLY = ("gate_rel", "max_candidates", "max_traj_rel", "shared_frame_prior", "compensate", *ICP_PARAMS)
"""Params only one association method reads (the fingerprint leaves out the other method's)."""


class AssociateParams(AssociationParams):
    enabled: bool = True
    """false: no association, no refinement, no boundary continuity (the overlap-abstraction variant)."""
    method: Literal["shared-frame", "tracklets"] = "shared-frame"
    """shared-frame: a's own map of the overlap's first frame places a's tracklets on b's reference pixels, and
    motions are compared across chunks (``stages.geometry.shared_frame_match``); tracklets: both chunks' 3D
    tracklets compared after the shared-frame prior, with a KD-tree endpoint gate (``stages.geometry.tracklets``)."""
    max_seeds_b: int = Field(20000, ge=1)
    """shared-frame: most seeds on b's side (its reference frame's confident moving pixels; a keeps ``max_seeds``):
    a dense b side gives each a tracklet its own pixel rather than the nearest grid point."""
    pixel_radius: float = Field(1.0, gt=0)
    """shared-frame: b seeds within this many of b's seed-grid steps of the pixel a's map places a tracklet at are
    its candidates."""
    shared_gate_rel: float = Field(0.025, gt=0)
    """shared-frame: endpoint gate gamma_p, the gap inside chunk a between the tracklet at the overlap's first time
    and a's map of the candidate pixel (ray-compressed), x depth."""
    occlusion_rel: float = Field(0.04, ge=0)
    """shared-frame: a tracklet farther from the camera than a's map of the candidate pixel by more than this x depth
    is hidden at the overlap's first time (the candidate is its occluder) and is not matched to it."""
    max_motion_rel: float = Field(0.0075, gt=0)
    """shared-frame: trajectory-error limit, the RMS difference of the two motions over the overlap after the local
    median difference is removed, x depth."""
    motion_neighbours: int = Field(24, ge=1)
    """shared-frame: candidates whose motion differences are pooled (median) for each candidate's compensation."""
    confirm_by_b: bool = True
    """shared-frame: a's seed tracklet that is seen at the overlap's first frame h, where b predicts no moving pixel
    within a's seed-grid step of its pixel, is no track fragment (it stays a seed). b predicts the overlap from h,
    a from its own reference frame a chunk earlier, so such motion rests on a's longest baselines alone: on static
    scenes it is flow drift. A tracklet not seen at h (occluded, left the view) is kept."""
    ray_noise_ratio: float = Field(3.0, ge=1)
    """kappa: predicted points err mostly along their viewing ray (depth), so tracklets are compared where a
    distance along the ray from chunk a's first camera counts 1/kappa of the same distance across it (1: plain
    Euclidean)."""
    min_region_share: float = Field(0.002, ge=0, lt=1)
    """Moving regions (8-connected moving pixels) smaller than this share of the image seed nothing: a moving
    object covers a blob, tracking noise on a static scene scattered specks."""
    compensate: bool = False
    """Also run association's own per-region ICP compensation (after the shared-frame prior it lowered precision
    on the tuning logs, kubric/odyssey seed 100)."""
    shared_frame_prior: bool = True
    """Estimate each moving region's misplacement between the chunks through the overlap's first frame, which both
    chunks predict: chunk a's own map of that frame links a's tracklets to its pixels, which are b's reference
    pixels (a nearest neighbour inside one chunk, so the chunk's object errors cancel); the local median offset
    then moves a's tracklets before gating."""
    refine: Literal["none", "se3", "sim3"] = "se3"
    """Refinement of S_a_b on the matches (eq. 5-7): se3 keeps the static fit's scale, sim3 refits it."""
    lambda_cam: float = Field(0.1, ge=0)
    """Total weight of the overlap camera centres relative to the matched tracks' total weight (eq. 5)."""
    refine_min_matches: int = Field(50, ge=3)
    """Fewest matches for a refinement."""
    refine_min_regions: int = Field(2, ge=2)
    """Fewest moving regions with matches: each is held out in turn to test the refinement."""
    refine_kernel_rel: float = Field(0.02, gt=0)
    """Cauchy kernel width of the refinement's robust weights, relative to chunk a's median depth."""
    refine_margin: float = Field(0.1, ge=0, lt=1)
    """The held-out residual must fall by at least this fraction for the refinement to be used."""
    refine_static_tolerance: float = Field(0.2, ge=0)
    """...and the static residual of the overlap's first frame (its still pixels as both chunks predict them, which
    the refinement does not fit) may grow by at most this fraction: several objects misplaced alike would
    otherwise pass the held-out test while pulling the whole chunk off the static world."""

    def hashed(self) -> dict:
        # Only what changes results: nothing else when disabled, no ICP knobs while the compensation is off.
        if not self.enabled:
            return {"enabled": False}
        d = super().hashed()
        unused = TRACKLETS_ONLY if self.method == "shared-frame" else (
            SHARED_FRAME_ONLY + (() if self.compensate else ICP_PARAMS))
        return {k: v for k, v in d.items() if k not in unused}


def _own_depth(points_ref: np.ndarray) -> np.ndarray:
    """(P,) depth of a chunk's reference-frame points in the chunk frame (= that frame's camera): z."""
    return points_ref.reshape(-1, 3)[:, 2].astype(np.float64)


@dataclass(frozen=True)
class PairAssociation:
    seeds_a: np.ndarray
    """(n,) pixels of a's reference frame seeded; ``region_a`` (n,) their moving regions."""
    region_a: np.ndarray
    seeds_b: np.ndarray
    """(m,) pixels of b's reference frame seeded; ``region_b`` (m,) their moving regions."""
    region_b: np.ndarray
    moving_b: np.ndarray
    """(k,) every moving pixel of b's reference frame."""
    grid_stride: int
    """a's seed-grid step (the tolerance unit of the association metrics)."""
    association: Association
    track_a: np.ndarray
    """(n,) bool: a's seeds that become track fragments (``confirm_by_b``)."""
    track_b: np.ndarray
    """(m,) bool: b's seeds that become track fragments. A dense b side (shared-frame) is there to give each a
    tracklet its own candidate pixel; as tracks it keeps only b's own seed grid and its matched seeds, so a chunk's
    fragments are as dense as its grid wherever they come from."""

    @property
    def pixel_a(self) -> np.ndarray:
        return self.seeds_a[self.association.ia]

    @property
    def pixel_b(self) -> np.ndarray:
        return self.seeds_b[self.association.ib]


def associate_pair(tr_a: Sequence[np.ndarray], tr_b_own: Sequence[np.ndarray], conf_a: Sequence[np.ndarray],
                   conf_b: Sequence[np.ndarray], depth_a: np.ndarray, depth_b_own: np.ndarray, shared_in_a: np.ndarray,
                   S_a_b: Sim3, hw: tuple[int, int], p: AssociateParams) -> PairAssociation:
    """Seeding and association of one pair, no I/O: the reference-row tracks over the overlap, one (P, 3) map per
    overlap time in each chunk's own frame, their confidences (one (P,) map per time; float32 or float64,
    computed in float64) and own depths (P,), chunk a's map of the overlap's first frame (P, 3), register's
    S_a_b and the image size."""
    shared = p.method == "shared-frame"
    p_b = p.model_copy(update={"max_seeds": p.max_seeds_b}) if shared else p
    # b's seeding on a helper thread while a's seeds are placed in the shared frame (numpy and the KD-tree
    # release the GIL): the same results, about 20 % less wall time on two cores
    with ThreadPoolExecutor(1) as helper:
        side_b = helper.submit(seed_side, tr_b_own, conf_b, depth_b_own, hw, p_b, p.min_region_share)
        ia, ra, moving_a = seed_side(tr_a, conf_a, depth_a, hw, p, p.min_region_share)
        if shared:
            q, seen = place_in_shared_frame(tr_a[0][ia], shared_in_a, p.ray_noise_ratio, p.shared_gate_rel,
                                            p.occlusion_rel)
        ib, rb, moving_b = side_b.result()
    # seeds only, in float64 (Sim3.apply keeps float32 as float32)
    tr_b = S_a_b.apply(rows_over_time(tr_b_own, ib).astype(np.float64).reshape(-1, 3)).reshape(
        len(ib), len(tr_b_own), 3)
    track_a, track_b = np.ones(len(ia), bool), np.ones(len(ib), bool)
    if shared:
        stride_b = seed_stride(len(moving_b), p.max_seeds_b)
        m = associate_through_shared_frame(rows_over_time(tr_a, ia), shared_in_a, tr_b, ib, hw[1], stride_b, p,
                                           p.ray_noise_ratio,
                                           q=q)
        if p.confirm_by_b and len(ia):
            track_a = ~seen | _moving_near(moving_b, q, hw, seed_stride(len(moving_a), p.max_seeds))
            track_a[m.ia] = True
        s = seed_stride(len(ib) * stride_b ** 2, p.max_seeds)  # the grid b's own seeding (as chunk a) would use
        if s > stride_b:
            y, x = ib // hw[1], ib % hw[1]
            track_b = (y % s == s // 2) & (x % s == s // 2)
            track_b[m.ib] = True
    else:
        m = associate_seeds(rows_over_time(tr_a, ia).astype(np.float64), tr_b, depth_a[ia],
                            depth_b_own[ib] * S_a_b.scale, ra, rb, shared_in_a if p.shared_frame_prior else None,
                            S_a_b.apply(tr_b_own[0].astype(np.float64)), p, p.ray_noise_ratio)
    return PairAssociation(ia, ra, ib, rb, moving_b, seed_stride(max(len(moving_a), len(moving_b)), p.max_seeds), m,
                           track_a, track_b)


def _moving_near(moving: np.ndarray, q: np.ndarray, hw: tuple[int, int], radius: int) -> np.ndarray:
    """(n,) bool: a pixel of ``moving`` (flat indices of an (H, W) image) lies within ``radius`` px (a square) of each
    pixel q (n,); False where q < 0."""
    mask = np.zeros(hw[0] * hw[1], np.uint8)
    mask[moving] = 1
    k = 2 * max(int(radius), 0) + 1
    near = cv2.dilate(mask.reshape(hw), np.ones((k, k), np.uint8)).reshape(-1)
    return (q >= 0) & (near[np.maximum(q, 0)] > 0)


class AssociateStage(Stage):
    name = "associate"
    version = "5"
    Params = AssociateParams
    upstream = ("chunk", "predict", "register")
    unit_kind = "pair"
    concurrent_units = True  # a pair keeps 1.2-1.5 of 2 cores busy (decode threads, then one-core maths)
    outputs = {"matches": ArtifactSpec("matches.parquet", "parquet", "matched tracklets a <-> b with cues"),
               "seeds": ArtifactSpec("seeds.parquet", "parquet", "candidate seed tracklets of both chunks"),
               "refinement": ArtifactSpec("refinement.parquet", "parquet",
                                          "S_a_b for fuse, refined or static, with the decision")}

    def run(self, ctx: StageContext) -> dict:
        from stages.io.chunks import chunk_ranges
        from stages.io.pointmaps import read_cameras, read_pointmaps

        p: AssociateParams = ctx.params
        a, b = ctx.index, ctx.index + 1
        _, _, ranges = chunk_ranges(ctx)
        lo, hi = overlap(ranges[a], ranges[b])
        times = list(range(lo, hi + 1))
        pair_path = ctx.input("register", f"pair-{ctx.index:05d}", "pair.parquet")
        S_static = read_pair_sim3(pair_path)
        reg = read_table(pair_path, "pair_transforms")
        reg_level, reg_reason = int(column(reg, "fallback_level")[0]), str(column(reg, "fallback_reason")[0])
        if not p.enabled:
            self._write(ctx, a, b, np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64),
                        np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64), 1, None)
            self._write_refinement(ctx, reg_level, reg_reason, p.refine, Refinement(
                S_static, False, "associate.enabled=false: register's S_a_b", 0, 0, float("nan"), float("nan")))
            return {"enabled": False, "matches": 0, "refined": False}
        sa, sb = ranges[a][0], ranges[b][0]
        maps_a = read_pointmaps(ctx.input("predict", f"chunk-{a:05d}", "pointmaps.mcap"),
                                {(sa, t) for t in [sa, *times]} | {(sb, sb)})
        maps_b = read_pointmaps(ctx.input("predict", f"chunk-{b:05d}", "pointmaps.mcap"), {(sb, t) for t in times})
        H, W = maps_a[(sa, sa)][1].shape
        # per time and float32 as decoded (no (P, T, 3) stacks): associate_pair computes in float64
        tr_a = [maps_a[(sa, t)][0].reshape(-1, 3) for t in times]
        tr_b_own = [maps_b[(sb, t)][0].reshape(-1, 3) for t in times]
        conf_a = [maps_a[(sa, t)][1].reshape(-1) for t in times]
        conf_b = [maps_b[(sb, t)][1].reshape(-1) for t in times]
        depth_a, depth_b_own = _own_depth(maps_a[(sa, sa)][0]), _own_depth(maps_b[(sb, sb)][0])
        sp = associate_pair(tr_a, tr_b_own, conf_a, conf_b, depth_a, depth_b_own,
                            maps_a[(sb, sb)][0].reshape(-1, 3), S_static, (H, W), p)
        ia_seeds, ib_seeds, ra, m = sp.seeds_a, sp.seeds_b, sp.region_a, sp.association
        pa, pb = sp.pixel_a, sp.pixel_b
        self._write(ctx, a, b, ia_seeds, ib_seeds, ra, sp.region_b, pa, pb, sp.grid_stride, m, sp.track_a, sp.track_b)
        cams = {}
        for c in (a, b):
            frames, _, T, _ = read_cameras(ctx.input("predict", f"chunk-{c:05d}", "cameras.parquet"))
            row = {int(f): j for j, f in enumerate(frames)}
            cams[c] = T[[row[t] for t in times], :3, 3]
        w = np.sqrt(rows_over_time(conf_a, pa).astype(np.float64) * rows_over_time(conf_b, pb))
        unit = float(np.median(depth_a[depth_a > 0])) if (depth_a > 0).any() else 1.0
        r = refine_alignment(S_static, rows_over_time(tr_a, pa).astype(np.float64),
                             rows_over_time(tr_b_own, pb).astype(np.float64), w, ra[m.ia],
                             cams[a], cams[b], mode=p.refine, lambda_cam=p.lambda_cam, min_matches=p.refine_min_matches,
                             min_regions=p.refine_min_regions, kernel_rel=p.refine_kernel_rel, margin=p.refine_margin,
                             unit=unit)
        if r.used:
            r = self._static_guard(r, S_static, maps_a[(sb, sb)][0].reshape(-1, 3), tr_b_own[0], sp.moving_b,
                                   unit, p.refine_static_tolerance)
        self._write_refinement(ctx, reg_level, reg_reason, p.refine, r)
        return {"enabled": True, "seeds_a": int(len(ia_seeds)), "seeds_b": int(len(ib_seeds)),
                "matches": int(len(pa)), "refined": bool(r.used), "refine_reason": r.reason}

    @staticmethod
    def _static_guard(r: Refinement, S_static: Sim3, shared_in_a: np.ndarray, shared_in_b_own: np.ndarray,
                      moving_b: np.ndarray, unit: float, tolerance: float) -> Refinement:
        """Keep the static transform when the refined one misplaces the still pixels of the shared frame."""
        still = np.isfinite(shared_in_a).all(axis=1) & np.isfinite(shared_in_b_own).all(axis=1)
        still[moving_b] = False
        if still.sum() < 3:
            return r
        xa, xb = shared_in_a[still].astype(np.float64), shared_in_b_own[still].astype(np.float64)
        before = float(np.median(np.linalg.norm(S_static.apply(xb) - xa, axis=1))) / unit
        after = float(np.median(np.linalg.norm(r.S_a_b.apply(xb) - xa, axis=1))) / unit
        if after <= (1.0 + tolerance) * before:
            return r
        return Refinement(S_static, False, f"kept static: {r.reason}, but the shared frame's still pixels moved "
                          f"{before:.4f} -> {after:.4f} (> 1 + refine_static_tolerance {tolerance})",
                          r.n_matches, r.n_regions, r.heldout_static, r.heldout_refined)

    def _write(self, ctx, a, b, seeds_a, seeds_b, reg_a, reg_b, pa, pb, stride, m, track_a=None, track_b=None) -> None:
        n = len(pa)
        write_table(ctx.out / "matches.parquet", make_table("matches", {
            "pair": np.full(n, ctx.index), "track_a": local_track_id(a, pa), "track_b": local_track_id(b, pb),
            "pixel_a": pa, "pixel_b": pb, "region_a": np.asarray(reg_a)[m.ia] if m is not None else np.zeros(0),
            "cost": m.cost if m is not None else np.zeros(0),
            "traj_rel": m.traj_rel if m is not None else np.zeros(0),
            "dir_deg": m.dir_deg if m is not None else np.zeros(0)}))
        na, nb = len(seeds_a), len(seeds_b)
        write_table(ctx.out / "seeds.parquet", make_table("seeds", {
            "pair": np.full(na + nb, ctx.index), "side": np.r_[np.zeros(na), np.ones(nb)].astype(np.int8),
            "chunk": np.r_[np.full(na, a), np.full(nb, b)], "pixel": np.r_[seeds_a, seeds_b].astype(np.int64),
            "region": np.r_[reg_a, reg_b].astype(np.int32), "grid_stride": np.full(na + nb, stride),
            "track": np.r_[np.ones(na, bool) if track_a is None else track_a,
                           np.ones(nb, bool) if track_b is None else track_b]}))

    def _write_refinement(self, ctx, reg_level: int, reg_reason: str, mode: str, r: Refinement) -> None:
        S: Sim3 = r.S_a_b
        write_table(ctx.out / "refinement.parquet", make_table("refinement", {
            "pair": [ctx.index], "register_fallback_level": [reg_level], "register_fallback_reason": [reg_reason],
            "refine": [mode], "used": [bool(r.used)], "reason": [r.reason], "n_matches": [r.n_matches],
            "n_regions": [r.n_regions], "heldout_static": [r.heldout_static], "heldout_refined": [r.heldout_refined],
            "scale": [S.scale], "quat_xyzw": S.quat_xyzw[None], "translation": np.asarray(S.t)[None]}))

