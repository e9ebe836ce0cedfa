"""Pairwise chunk registration from the shared overlap frames (LongDPM "Static-Aware Overlap Abstraction").

Pure numpy, no I/O. :func:`register_pair` estimates ``S_a_b`` (maps chunk b's frame into chunk a's, ``p_a = s R
p_b + t``, see ``schemas/frames.py``) for one adjacent chunk pair from :class:`OverlapEvidence`: the point maps
``P_tau(t)`` of every (source tau, target t) pair inside the overlap Omega in both chunks, their confidences, and
the predicted camera-to-chunk poses of the overlap frames.

Methods (``RegistrationParams.method``):

- ``base-window``: the pose chain through the predicted overlap cameras, scale from the ratio of median overlap
  depths (``stages.geometry.pose_chain``); fallback level 2 by design. Same result as the naive register stage.
- ``all-pixels``: baseline (b), unweighted Umeyama on every pixel of the own-time maps ``P_tau(tau)`` of all overlap
  frames, no confidence gate. Level 1.
- ``all-pixels-irls``: baseline (c), VGGT-Long's ``weighted_align_point_maps``: keep pixels whose own-time
  confidences both exceed ``0.1 x min(median c_a, median c_b)``, weights ``sqrt(c_a c_b)``, VGGT-Long's Huber IRLS
  (delta 0.1 x median depth, 5 iterations; fixed, it is the baseline's definition). Level 1.
- ``static``: eq. 1-2 of the paper, closed-form weighted Umeyama on the static anchors, with the fallback hierarchy.
- ``static-irls``: ``static`` whose fits (level 0 and level 1) are refined by IRLS (``irls_kernel``,
  ``irls_delta_rel``, ``irls_iterations``).

Translation of the static methods (``camera_centre_share``). The anchor fit pivots at the anchors' centroid,
metres in front of the cameras, so its rotation error moves the overlap cameras by lever arm x angle; the
predicted overlap camera centres give a second estimate of t for the fit's s and R, ``mean_tau(c_a - s R c_b)``
(the pose term of the paper's joint refinement, eq. 8, "prevents the refined transform from drifting"), which
carries the camera head's error instead. The returned t is ``(1 - share) t_anchors + share t_cameras``; 0 is eq. 2
alone, 1 the camera centres alone.

Static anchors (eq. 1), per chunk k in {a, b}, for every source frame tau in Omega and pixel u:

- confidence: the mean confidence of the track over the overlap, ``cbar = mean_t c_tau(t)[u]``, enters through its
  *excess* over V-DPM's floor, ``e = max(cbar - 1, 0)`` (V-DPM confidences are ``1 + exp(x)``, so ``e`` is
  ``exp(x)`` averaged). The pixel passes when ``e >= gamma_c * median(e)`` (median over all (tau, u) of the overlap
  in that chunk). Why: the gate is scale-free (invariant to any rescaling of ``exp(x)``, i.e. to an additive shift
  of the model's log-confidence, so it transfers between predictors and scenes), does not assume [0, 1], and is
  not blinded by the ``1 +`` floor: a relative gate on the raw confidence ``c`` itself removes nothing when
  confidences sit near 1 (the oracle predictor's are ~1.1, real V-DPM's often < 3). When the confidence carries no
  information (``median(e) <= 1e-6``, e.g. all confidences exactly 1), the gate is disabled and the reason says so.
- rigidity: the same physical point (pixel u of source frame tau) tracked over t in Omega must stay put:
  ``max_{t, t'} ||P_tau(t)[u] - P_tau(t')[u]|| < gamma_stat * (chunk k's median overlap depth)``.

A correspondence ``(tau, u)`` is a static anchor when it passes both tests in BOTH chunks; it then contributes
``P^b_tau(tau)[u] -> P^a_tau(tau)[u]`` with weight ``sqrt(c^a_tau(tau)[u] c^b_tau(tau)[u])`` (eq. 2; the same pixel
of the same frame is the same physical point in both chunks). Confident (tau, u) that fail the rigidity test in
either chunk are dynamic supports. ``n_anchors`` / ``n_supports`` count (tau, u) correspondences over all overlap
frames. ``anchor_mask`` / ``support_mask`` are the (H, W) masks of the FIRST overlap frame Omega[0] (chunk b's
reference image, a pixel-exact overlay for it); ``anchor_masks`` / ``support_masks`` hold all (|Omega|, H, W).

Fallback hierarchy of the static methods (the reason of every step is recorded in ``fallback_reason``):

0. static anchors: at least ``min_anchors``, spread over at least ``min_spread`` cells of a 4 x 4 image grid (a
   cell counts when >= 1 % of its (tau, pixel) slots are anchors), well conditioned (``sqrt(l1 / l2)`` of the
   weighted covariance of the anchor points, the ratio of the two largest principal spreads, <= ``max_condition``:
   collinear anchors fail, planar ones pass since a plane fixes a Sim(3)), and the fit is finite with a sane scale;
1. all confident overlap pixels (the gate above, no rigidity test), own-time correspondences, ``sqrt(c c)``
   weights; at least 3 points, well conditioned, finite, sane scale;
2. the predicted camera poses (``base-window``), always finite for finite poses.

"Sane scale": ``s / s_depth`` within ``[1 / max_scale_ratio, max_scale_ratio]`` where ``s_depth`` is the ratio of
median overlap depths (a over b). A single overlap frame carries no rigidity evidence (eq. 1 needs two times): the
static methods then register at level 1 on all confident pixels and say so.

Residuals: ``residual_before`` / ``residual_after`` are the unweighted RMS of ``||S p_b - p_a||`` over the points
of the final fit (the subsample actually used; for level 2 all own-time overlap pixels, subsampled), with ``S`` the
base-window estimate (before) and the returned ``S_a_b`` (after), divided by chunk a's median overlap depth.
``inlier_ratio`` is the share of those points whose after-residual is below ``inlier_threshold_rel`` x that depth.

Defaults: ``gamma_c = 0.25`` drops tracks whose excess confidence is under a quarter of the typical one (log-
confidence > 1.4 below the median: occlusion boundaries and flagged foreground in the oracle model, ~0.3 % of
ordinary pixels under its jitter); ``gamma_stat = 0.01`` sits above the static jitter of same-point maps (oracle:
0.2 % per time along the ray, so ~0.3 % between two times and ~0.6 % for the max over the 6 pairs of a 4-frame
overlap) and well below the displacement of a walking person over 4 frames at 30 fps (~3 % of depth), so slow
movers are caught too (chosen on the tuning seed 100, never on the reported seeds 0-2: on odyssey 0.02 -> 0.01
lowered static-irls ATE from 0.053 to 0.047); ``min_anchors = 200`` / ``min_spread = 4`` of 16 cells reject a corner patch;
``irls_kernel = cauchy`` with ``irls_delta_rel = 0.01`` (= ``gamma_stat``: a static point seen by both chunks
disagrees by about 1 % of depth, a misplaced slow mover that passed the rigidity test by several %, and the
redescending kernel all but ignores it; VGGT-Long's Huber at 0.1 x depth keeps it at full weight) and
``camera_centre_share = 0.5`` (equal weight to the two translation estimates, no prior on which errs more) were
chosen on the tuning seeds 100-102 of odyssey (static-irls ATE 0.058 -> 0.048 for the kernel, -> 0.043 with the
share; base-window 0.046), never on the reported seeds 0-2; ``max_points = 1e5``
keeps the statistical error of a fit far below the predictor's (~1e-4 relative) at ~5 ms per Umeyama.

What registration uses of a chunk's maps is, per source frame tau, a ``static_anchors.TrackSummary``: P_tau(tau),
its confidence, the squared diameter ``max_{t, t'} ||P_tau(t) - P_tau(t')||^2`` of the track and its mean confidence.
Neither statistic depends on a threshold, so the register stage takes them on its decode threads while it reads a
chunk, one source frame at a time, and drops the other times' maps (``static_anchors.summarise_track``);
:func:`register_pair` takes the same summaries of the full maps of :class:`OverlapEvidence`. Fits use at most
``max_points`` correspondences, picked deterministically (evenly spaced in (tau, row, column) order).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import Field

from pipeline.params import StageParams
from stages.geometry.pose_chain import shared_camera_translation, sim3_from_shared_cameras
from stages.geometry.sim3 import Sim3, irls_sim3, umeyama_sim3
from stages.geometry.static_anchors import TrackSummary, confidence_gate, rigid, summarise_track
from stages.geometry.vectors import as_f32, median, sq_norms

__all__ = ["OverlapEvidence", "PairRegistration", "RegistrationParams", "STATIC_METHODS", "register_pair",
           "register_tracks", "track_times"]

Method = Literal["base-window", "all-pixels", "all-pixels-irls", "static", "static-irls"]
STATIC_METHODS = ("static", "static-irls")
"""The methods that test each track over the overlap times (eq. 1); the others use each P_tau(tau) alone."""


def track_times(method: str, frames: list[int], tau: int) -> list[int]:
    """The overlap times t whose P_tau(t) the track summary of source frame ``tau`` needs under ``method``."""
    return list(frames) if method in STATIC_METHODS else [tau]

SPREAD_GRID = 4
"""Anchor spread is measured on a SPREAD_GRID x SPREAD_GRID grid of image cells."""
SPREAD_CELL_FRACTION = 0.01
"""A grid cell is occupied when at least this share of its (tau, pixel) slots are anchors."""
VGGT_LONG_CONF_FACTOR = 0.1
"""VGGT-Long's confidence gate: both confidences > 0.1 x min(median c_a, median c_b) (baseline all-pixels-irls)."""
VGGT_LONG_IRLS = {"kernel": "huber", "delta_rel": 0.1, "iterations": 5}
"""VGGT-Long's IRLS Sim(3) (Huber, delta 0.1 in units of ~ the mean depth, at most 5 iterations): baseline (c)."""


class RegistrationParams(StageParams):
    """Overlap registration of one adjacent chunk pair (see the module docstring for the exact semantics)."""

    method: Method = "static-irls"
    """base-window (camera pose chain), all-pixels (unweighted Umeyama, baseline b), all-pixels-irls (VGGT-Long,
    baseline c), static (eq. 1-2 weighted Umeyama on static anchors), static-irls (static + robust IRLS)."""
    gamma_c: float = Field(0.25, ge=0.0, le=10.0)
    """Confidence gate: a (tau, u) track passes when its mean excess confidence over the overlap, mean_t c - 1, is at
    least gamma_c x the overlap's median excess (in both chunks). Scale-free; 0 disables the gate."""
    gamma_stat: float = Field(0.01, gt=0.0)
    """Rigidity threshold relative to the chunk's median overlap depth: a point is static when the largest
    displacement of the same physical point between two overlap times is below gamma_stat x median depth."""
    min_anchors: int = Field(200, ge=3)
    """Fewest static anchor correspondences (tau, u) over all overlap frames for a level-0 (static) fit."""
    min_spread: int = Field(4, ge=1, le=SPREAD_GRID * SPREAD_GRID)
    """Fewest occupied cells of the 4 x 4 image grid that the static anchors must cover for a level-0 fit."""
    max_condition: float = Field(100.0, ge=1.0)
    """Largest allowed sqrt(l1 / l2) of the weighted covariance of the fit points (ratio of the two largest
    principal spreads): near-collinear point sets do not determine the rotation and fall to the next level."""
    max_scale_ratio: float = Field(1e3, gt=1.0)
    """A fit is sane when its scale is within [1/max_scale_ratio, max_scale_ratio] x the median-depth ratio."""
    irls_kernel: Literal["huber", "cauchy"] = "cauchy"
    """Robust kernel of static-irls (all-pixels-irls always uses VGGT-Long's Huber)."""
    irls_delta_rel: float = Field(0.01, gt=0.0)
    """static-irls kernel width relative to chunk a's median overlap depth (all-pixels-irls: VGGT-Long's 0.1)."""
    irls_iterations: int = Field(5, ge=0)
    """static-irls re-solves after the initial weighted Umeyama (all-pixels-irls: VGGT-Long's 5)."""
    camera_centre_share: float = Field(0.5, ge=0.0, le=1.0)
    """Weight of the overlap camera centres' translation estimate against the anchor fit's in the static methods'
    translation (0: eq. 2 alone, 1: camera centres alone; see the module docstring)."""
    inlier_threshold_rel: float = Field(0.05, gt=0.0)
    """A fit point is an inlier when its residual is below this fraction of chunk a's median overlap depth."""
    max_points: int = Field(100_000, ge=3)
    """Most correspondences a fit uses; more are subsampled deterministically (evenly in (tau, row, col) order)."""


@dataclass(frozen=True)
class OverlapEvidence:
    """Everything registration needs about one adjacent pair (a, b) and its shared frames Omega."""

    frames: list[int]
    """Omega: global frame ids of the shared frames, sorted ascending, at least one."""
    maps_a: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]
    """(tau, t) -> (P^a_tau(t) (H, W, 3) float32, confidence (H, W) float32) in chunk a's frame, all tau, t in Omega."""
    maps_b: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]
    """The same in chunk b's frame."""
    T_a_cam: np.ndarray
    """(|Omega|, 4, 4) predicted camera-to-chunk-a poses of the overlap frames, in ``frames`` order."""
    T_b_cam: np.ndarray
    """(|Omega|, 4, 4) predicted camera-to-chunk-b poses."""


@dataclass(frozen=True)
class PairRegistration:
    """The registration of one pair and the evidence behind it."""

    S_a_b: Sim3
    method: str
    fallback_level: int
    """0 static anchors, 1 all (confident) overlap pixels, 2 predicted camera poses."""
    fallback_reason: str
    n_anchors: int
    """Static anchor correspondences (tau, u) over all overlap frames (0 for the non-static methods)."""
    n_supports: int
    """Dynamic supports: confident (tau, u) that failed the rigidity test (0 for the non-static methods)."""
    residual_before: float
    residual_after: float
    inlier_ratio: float
    anchor_mask: np.ndarray
    """(H, W) bool static anchors of the first overlap frame Omega[0]."""
    support_mask: np.ndarray
    """(H, W) bool dynamic supports of the first overlap frame Omega[0]."""
    anchor_masks: np.ndarray
    """(|Omega|, H, W) bool static anchors of every overlap frame."""
    support_masks: np.ndarray
    """(|Omega|, H, W) bool dynamic supports of every overlap frame."""
    n_points: int
    """Correspondences available to the final fit before subsampling (0 for level 2)."""
    median_depth_a: float
    """Chunk a's median overlap depth: the unit of every relative threshold and residual."""
    scale_depth_ratio: float
    """Ratio of median overlap depths a / b: base-window's scale and the reference of the scale sanity check."""


# ------------------------------------------------------------------------------------------------ helpers
def _validate_frames(frames_in, T_a_cam, T_b_cam) -> list[int]:
    frames = [int(f) for f in frames_in]
    if not frames:
        raise ValueError("register_pair: the overlap has no frames")
    if frames != sorted(set(frames)):
        raise ValueError(f"register_pair: overlap frames must be sorted and unique, got {frames}")
    O = len(frames)
    for name, T in (("T_a_cam", T_a_cam), ("T_b_cam", T_b_cam)):
        if np.shape(T) != (O, 4, 4):
            raise ValueError(f"register_pair: {name} has shape {np.shape(T)}, expected ({O}, 4, 4)")
    return frames


def _validate(ev: OverlapEvidence) -> list[int]:
    frames = _validate_frames(ev.frames, ev.T_a_cam, ev.T_b_cam)
    p0, _ = ev.maps_a.get((frames[0], frames[0]), (None, None))
    if p0 is None:
        raise ValueError(f"register_pair: chunk a has no map P_{frames[0]}({frames[0]})")
    H, W = int(p0.shape[0]), int(p0.shape[1])
    for chunk, maps in (("a", ev.maps_a), ("b", ev.maps_b)):
        for tau in frames:
            for t in frames:
                item = maps.get((tau, t))
                if item is None:
                    raise ValueError(f"register_pair: chunk {chunk} is missing P_{tau}({t}) (needs every tau, t in "
                                     f"the overlap {frames[0]}..{frames[-1]})")
                p, c = item
                if p.shape != (H, W, 3) or c.shape != (H, W):
                    raise ValueError(f"register_pair: chunk {chunk} P_{tau}({t}) has shape {p.shape} / conf "
                                     f"{c.shape}, expected ({H}, {W}, 3) / ({H}, {W})")
    return frames


def _validate_tracks(frames: list[int], tracks_a: list[TrackSummary], tracks_b: list[TrackSummary]
                     ) -> tuple[int, int]:
    if len(tracks_a) != len(frames) or len(tracks_b) != len(frames):
        raise ValueError(f"register_pair: {len(tracks_a)} / {len(tracks_b)} track summaries for {len(frames)} "
                         "overlap frames")
    H, W = (int(n) for n in tracks_a[0].points.shape[:2])
    for chunk, tracks in (("a", tracks_a), ("b", tracks_b)):
        for tau, tr in zip(frames, tracks):
            shapes = (tr.points.shape, tr.confidence.shape, tr.diameter_sq.shape, tr.mean_confidence.shape)
            if shapes != ((H, W, 3), (H, W), (H, W), (H, W)):
                raise ValueError(f"register_pair: chunk {chunk} frame {tau}'s track summary has shapes {shapes}, "
                                 f"expected ({H}, {W}, 3) for the points and ({H}, {W}) for the rest")
    return H, W


def _own_depths(points: list[np.ndarray], T_cam: np.ndarray) -> np.ndarray:
    """Camera z of each own-time map in its own camera, concatenated: (|Omega| * H * W,) float32."""
    n = points[0].shape[0]
    out = np.empty(len(points) * n, np.float32)
    for j, (p, T) in enumerate(zip(points, np.asarray(T_cam, dtype=np.float64))):
        T_cam_chunk = np.linalg.inv(T)
        r = T_cam_chunk[2, :3].astype(np.float32)
        z = out[j * n:(j + 1) * n]
        np.multiply(p[:, 0], r[0], out=z)
        z += p[:, 1] * r[1]
        z += p[:, 2] * r[2]
        z += np.float32(T_cam_chunk[2, 3])
    return out


def _median_depths(own_a: list[np.ndarray], own_b: list[np.ndarray], T_a: np.ndarray,
                   T_b: np.ndarray) -> tuple[float, float, float]:
    """(median depth a, median depth b, ratio a / b) over pixels with positive depth in both chunks.

    The ratio is ``pose_chain.depth_scale_ratio`` (1.0 when fewer than 3 pixels qualify). Without enough positive
    depths the medians fall back to the median distance of the points from the chunk origin (never 0).
    """
    da, db = _own_depths(own_a, T_a), _own_depths(own_b, T_b)
    ok = (da > 0) & (db > 0)
    if int(ok.sum()) >= 3:
        ma, mb = median(da[ok], overwrite=True), median(db[ok], overwrite=True)
        return ma, mb, ma / mb
    tiny = 1e-12
    ma = max(median(np.linalg.norm(np.concatenate(own_a), axis=1)), tiny)
    mb = max(median(np.linalg.norm(np.concatenate(own_b), axis=1)), tiny)
    return ma, mb, 1.0


def _apply(S: Sim3, x: np.ndarray) -> np.ndarray:
    """``S.apply`` for (N, 3) points in float64 without BLAS (``stages.geometry.vectors`` says why)."""
    A = S.scale * S.R
    x = x.astype(np.float64, copy=False)
    return x[:, 0:1] * A[:, 0] + x[:, 1:2] * A[:, 1] + x[:, 2:3] * A[:, 2] + S.t


def _gather(views: list[np.ndarray], idx: np.ndarray, n_pix: int) -> np.ndarray:
    """Rows ``idx`` (sorted flat (tau, pixel) indices) of the per-frame arrays ``views`` (each (n_pix, ...))."""
    bounds = np.searchsorted(idx, np.arange(len(views) + 1) * n_pix)
    parts = [views[j][idx[bounds[j]:bounds[j + 1]] - j * n_pix] for j in range(len(views))]
    return np.concatenate(parts)


def _subsample(idx: np.ndarray, max_points: int) -> np.ndarray:
    if idx.size <= max_points:
        return idx
    return idx[np.linspace(0, idx.size - 1, max_points).astype(np.int64)]


def _condition(src: np.ndarray, w: np.ndarray | None) -> float:
    """sqrt(l1 / l2) of the (weighted) covariance of ``src``: inf for collinear or coincident points.

    Estimated on at most 20 000 evenly spaced points (a 3 x 3 covariance needs no more), without BLAS.
    """
    sub = _subsample(np.arange(len(src)), 20_000)
    x = src[sub].astype(np.float64)
    u = np.full(len(x), 1.0 / len(x)) if w is None else w[sub] / w[sub].sum()
    if not np.isfinite(u).all():
        return float("inf")
    mu = np.einsum("n,nk->k", u, x)
    xc = x - mu
    C = np.einsum("n,ni,nj->ij", u, xc, xc)
    lam = np.linalg.eigvalsh(C)  # ascending
    if not (np.all(np.isfinite(lam)) and lam[1] > 1e-12 * max(lam[2], np.finfo(float).tiny)):
        return float("inf")
    return float(np.sqrt(lam[2] / lam[1]))


@dataclass
class _Fit:
    S: Sim3 | None
    src: np.ndarray
    dst: np.ndarray
    why_not: str  # "" when S is usable


def _rms_rel(src: np.ndarray, dst: np.ndarray, S: Sim3, unit: float) -> tuple[float, np.ndarray]:
    r = _apply(S, src) - dst
    rel = np.sqrt(sq_norms(r)) / unit
    return float(np.sqrt(np.mean(rel ** 2))), rel


def _fit(src: np.ndarray, dst: np.ndarray, w: np.ndarray | None, irls: dict | None, p: RegistrationParams,
         med_a: float, s_ref: float, check_condition: bool = True) -> _Fit:
    """Weighted Umeyama (or IRLS with ``irls`` = kernel, delta_rel, iterations), then the finite / scale /
    conditioning checks; never raises for bad data."""
    if len(src) < 3:
        return _Fit(None, src, dst, f"only {len(src)} points")
    if check_condition:
        cond = _condition(src, w)
        if not cond <= p.max_condition:
            return _Fit(None, src, dst, f"ill-conditioned (principal spread ratio {cond:.3g} > max_condition "
                                        f"{p.max_condition:g})")
    try:
        if irls:
            S, _ = irls_sim3(src, dst, w, kernel=irls["kernel"], delta=irls["delta_rel"] * med_a,
                             iterations=irls["iterations"])
        else:
            S = umeyama_sim3(src, dst, w)
    except ValueError as exc:
        return _Fit(None, src, dst, f"fit failed ({exc})")
    if not S.is_finite():
        return _Fit(None, src, dst, "fit is not finite")
    ratio = S.scale / s_ref
    if not (1.0 / p.max_scale_ratio <= ratio <= p.max_scale_ratio):
        return _Fit(None, src, dst, f"scale {S.scale:.3g} is {ratio:.3g} x the depth-ratio estimate {s_ref:.3g} "
                                    f"(outside 1/{p.max_scale_ratio:g}..{p.max_scale_ratio:g})")
    return _Fit(S, src, dst, "")


def _blend_camera_translation(S: Sim3, T_a: np.ndarray, T_b: np.ndarray, share: float) -> Sim3:
    """``S`` with t = (1 - share) t + share mean_tau(c_a - s R c_b); ``T_a``, ``T_b``: (|Omega|, 4, 4) poses."""
    t_cam = shared_camera_translation(T_a, T_b, S.scale, S.R)
    return Sim3(S.scale, S.R, (1.0 - share) * np.asarray(S.t) + share * t_cam)


# ------------------------------------------------------------------------------------------------ main
def register_pair(ev: OverlapEvidence, params: RegistrationParams) -> PairRegistration:
    """``S_a_b`` for one adjacent chunk pair from its overlap evidence (see the module docstring)."""
    frames = _validate(ev)
    tracks = [[summarise_track({t: maps[(tau, t)] for t in track_times(params.method, frames, tau)}, tau)
               for tau in frames] for maps in (ev.maps_a, ev.maps_b)]
    return register_tracks(frames, tracks[0], tracks[1], ev.T_a_cam, ev.T_b_cam, params)


def register_tracks(frames: list[int], tracks_a: list[TrackSummary], tracks_b: list[TrackSummary],
                    T_a_cam: np.ndarray, T_b_cam: np.ndarray, params: RegistrationParams) -> PairRegistration:
    """:func:`register_pair` from the two chunks' track summaries of the overlap frames ``frames`` (in order) and
    their (|Omega|, 4, 4) camera-to-chunk poses. The non-static methods use only the summaries' P_tau(tau) and
    c_tau(tau)."""
    p = params
    frames = _validate_frames(frames, T_a_cam, T_b_cam)
    H, W = _validate_tracks(frames, tracks_a, tracks_b)
    O, N = len(frames), H * W
    own_a = [as_f32(tr.points).reshape(N, 3) for tr in tracks_a]
    own_b = [as_f32(tr.points).reshape(N, 3) for tr in tracks_b]
    T_a = np.asarray(T_a_cam, dtype=np.float64)
    T_b = np.asarray(T_b_cam, dtype=np.float64)
    med_a, med_b, s_depth = _median_depths(own_a, own_b, T_a, T_b)
    S_bw = sim3_from_shared_cameras(T_a, T_b, s_depth)
    if not S_bw.is_finite():  # cannot happen for finite rigid poses; never return NaN anyway
        S_bw = Sim3(s_depth, np.eye(3), np.zeros(3))

    n_anchors = n_supports = 0
    anchors, supports = np.zeros((O, H, W), bool), np.zeros((O, H, W), bool)
    all_idx = np.arange(O * N)

    def all_pixel_pairs() -> tuple[np.ndarray, np.ndarray]:
        sub = _subsample(all_idx, p.max_points)
        return _gather(own_b, sub, N), _gather(own_a, sub, N)

    def own_conf(tracks: list[TrackSummary], idx: np.ndarray) -> np.ndarray:
        return _gather([as_f32(tr.confidence).reshape(N) for tr in tracks], idx, N).astype(np.float64)

    def weighted_pairs(idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        sub = _subsample(idx, p.max_points)
        w = np.sqrt(own_conf(tracks_a, sub) * own_conf(tracks_b, sub))
        return _gather(own_b, sub, N), _gather(own_a, sub, N), w

    fit: _Fit | None = None
    level = 2
    n_points = 0
    reasons: list[str] = []

    if p.method == "base-window":
        reasons.append("base-window: predicted overlap camera poses by design")
    elif p.method == "all-pixels":
        src, dst = all_pixel_pairs()
        fit = _fit(src, dst, None, None, p, med_a, s_depth, check_condition=False)
        n_points, level = O * N, 1
        reasons.append(f"all-pixels: unweighted Umeyama on all {O * N} overlap pixels of {O} frame(s), no "
                       "confidence gate")
    elif p.method == "all-pixels-irls":
        ca = np.stack([as_f32(tr.confidence) for tr in tracks_a]).reshape(-1)
        cb = np.stack([as_f32(tr.confidence) for tr in tracks_b]).reshape(-1)
        thr = VGGT_LONG_CONF_FACTOR * min(median(ca), median(cb))
        idx = np.flatnonzero((ca > thr) & (cb > thr))
        src, dst, w = weighted_pairs(idx)
        fit = _fit(src, dst, w, VGGT_LONG_IRLS, p, med_a, s_depth, check_condition=False)
        n_points, level = idx.size, 1
        reasons.append(f"all-pixels-irls (VGGT-Long): {idx.size} of {O * N} pixels with both confidences > "
                       f"{VGGT_LONG_CONF_FACTOR:g} x min median confidence ({thr:.3g}), sqrt(c_a c_b) weights, "
                       f"{VGGT_LONG_IRLS['kernel']} IRLS delta {VGGT_LONG_IRLS['delta_rel']:g} x median depth, "
                       f"{VGGT_LONG_IRLS['iterations']} iterations")
    else:  # static, static-irls
        irls = ({"kernel": p.irls_kernel, "delta_rel": p.irls_delta_rel, "iterations": p.irls_iterations}
                if p.method == "static-irls" else None)
        cbar_a = np.stack([tr.mean_confidence for tr in tracks_a])
        cbar_b = np.stack([tr.mean_confidence for tr in tracks_b])
        ok_a, inf_a = confidence_gate(cbar_a, p.gamma_c)
        ok_b, inf_b = confidence_gate(cbar_b, p.gamma_c)
        confident = ok_a & ok_b
        n_conf = int(confident.sum())
        gate_note = ""
        if not (inf_a and inf_b):
            which = " and ".join(c for c, i in (("a", inf_a), ("b", inf_b)) if not i)
            gate_note = f" (confidence of chunk {which} is uninformative: gate disabled)"
        level1_reason = ""
        if O == 1:
            level1_reason = (f"single overlap frame {frames[0]}: no rigidity evidence (eq. 1 needs >= 2 shared "
                             "frames)")
        else:
            rigid_ab = np.stack([rigid(tr_a.diameter_sq, p.gamma_stat * med_a)
                                 & rigid(tr_b.diameter_sq, p.gamma_stat * med_b)
                                 for tr_a, tr_b in zip(tracks_a, tracks_b)])
            anchors = confident & rigid_ab
            supports = confident & ~rigid_ab
            n_anchors, n_supports = int(anchors.sum()), int(supports.sum())
            moved = 100.0 * n_supports / max(n_conf, 1)
            cells = _occupied_cells(anchors)
            if n_anchors < p.min_anchors:
                level1_reason = (f"only {n_anchors} static anchors (< min_anchors {p.min_anchors}): {moved:.0f}% of "
                                 f"{n_conf} confident pixels moved more than gamma_stat {p.gamma_stat:g} x median "
                                 f"depth{gate_note}")
            elif cells < p.min_spread:
                level1_reason = (f"{n_anchors} static anchors cover only {cells} of {SPREAD_GRID ** 2} grid cells "
                                 f"(< min_spread {p.min_spread})")
            else:
                idx = np.flatnonzero(anchors)
                src, dst, w = weighted_pairs(idx)
                fit = _fit(src, dst, w, irls, p, med_a, s_depth)
                if fit.S is not None:
                    level, n_points = 0, n_anchors
                    reasons.append(f"{p.method}: {n_anchors} anchors over {O} frames ({100 - moved:.0f}% of "
                                   f"{n_conf} confident pixels static), {cells}/{SPREAD_GRID ** 2} grid cells"
                                   f"{gate_note}")
                else:
                    level1_reason = f"{n_anchors} static anchors: {fit.why_not}"
        if level1_reason:
            idx = np.flatnonzero(confident)
            src, dst, w = weighted_pairs(idx)
            fit = _fit(src, dst, w, irls, p, med_a, s_depth)
            if fit.S is not None:
                level, n_points = 1, n_conf
                reasons.append(f"{level1_reason}; fell back to all {n_conf} confident overlap pixels"
                               f"{' with IRLS' if irls else ''}{gate_note if O == 1 else ''}")
            else:
                reasons.append(f"{level1_reason}; all {n_conf} confident pixels: {fit.why_not}")

    if fit is not None and fit.S is not None:
        S, src, dst = fit.S, fit.src, fit.dst
        if p.method in STATIC_METHODS and p.camera_centre_share > 0:
            S = _blend_camera_translation(S, T_a, T_b, p.camera_centre_share)
            reasons.append(f"translation {p.camera_centre_share:g} from the overlap camera centres")
    else:
        if fit is not None and p.method in ("all-pixels", "all-pixels-irls"):
            reasons.append(fit.why_not)
        if p.method != "base-window":
            reasons.append("fell back to predicted camera poses (base-window)")
            level = 2
        S = S_bw
        n_points = 0
        src, dst = all_pixel_pairs()

    before, _ = _rms_rel(src, dst, S_bw, med_a)
    after, per_point = _rms_rel(src, dst, S, med_a)
    return PairRegistration(
        S_a_b=S, method=p.method, fallback_level=level, fallback_reason="; ".join(reasons),
        n_anchors=n_anchors, n_supports=n_supports, residual_before=before, residual_after=after,
        inlier_ratio=float(np.mean(per_point < p.inlier_threshold_rel)),
        anchor_mask=anchors[0].copy(), support_mask=supports[0].copy(), anchor_masks=anchors, support_masks=supports,
        n_points=int(n_points), median_depth_a=float(med_a), scale_depth_ratio=float(s_depth))


def _occupied_cells(anchors: np.ndarray) -> int:
    """Cells of the SPREAD_GRID x SPREAD_GRID image grid where >= SPREAD_CELL_FRACTION of the (tau, pixel) slots
    are anchors."""
    O, H, W = anchors.shape
    counts = anchors.sum(axis=0, dtype=np.int64)
    rows = np.linspace(0, H, SPREAD_GRID + 1).astype(int)
    cols = np.linspace(0, W, SPREAD_GRID + 1).astype(int)
    n = 0
    for i in range(SPREAD_GRID):
        for j in range(SPREAD_GRID):
            area = (rows[i + 1] - rows[i]) * (cols[j + 1] - cols[j]) * O
            if area == 0:
                continue
            c = int(counts[rows[i]:rows[i + 1], cols[j]:cols[j + 1]].sum())
            if c > 0 and c >= SPREAD_CELL_FRACTION * area:
                n += 1
    return n
