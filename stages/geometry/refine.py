"""Refined overlap alignment from matched dynamic tracklets (LongDPM eq. 5-7; numpy only, no I/O).

:func:`refine_alignment` re-estimates ``S_a_b`` (maps chunk b's frame into chunk a's, ``p_a = s R p_b + t``, see
``schemas/frames.py``) of one adjacent chunk pair from the tracklets that association matched across the
boundary, and decides, on evidence it did not fit, whether the refinement beats the static registration.

Fit (eq. 5-7). ``L_ref = L_track + lambda_cam L_cam`` with

- ``L_track = sum_{m, tau} w_{m, tau} rho_{m, tau} ||s R x_b[m, tau] + t - x_a[m, tau]||^2`` over the matched
  tracklets ``m`` and overlap frames ``tau`` (a physical point seen by both chunks at the same time must land on
  itself, moving or not), where ``rho`` is a Cauchy weight ``1 / (1 + (r / (kernel_rel unit))^2)`` of the current
  residual ``r`` (IRLS, started from the static transform, so a few wrong matches barely move the fit);
- ``L_cam = sum_tau ||s R c_b[tau] + t - c_a[tau]||^2`` over the overlap camera centres, each camera weighted
  ``lambda_cam * (sum of the current track weights) / (number of cameras)``. This normalises the paper's
  ``lambda_cam``: it is the camera term's TOTAL weight relative to the track term's total weight, so 0.1 means
  "the cameras carry a tenth of what the tracks carry" whether 10 or 10000 tracklets were matched (the paper's
  raw sum would let the pose term vanish as matches grow and dominate when they are few).

Both are solved together by one weighted Umeyama / Kabsch on the union of the points and the camera centres.
``mode="se3"`` refits the rotation and translation only, the scale stays exactly ``S_static.scale`` ("scale stays
from the static fit": a few moving objects at one depth say little about scale); ``mode="sim3"`` refits the
scale too; ``mode="none"`` returns the static transform untouched.

Decision (held out). A predictor misplaces each moving object rigidly per chunk (its depth, say, is a bit off in
one chunk and differently off in the next), so every object's matches are consistent with a transform of their
own, biased by that object's misplacement. A residual measured on the same objects the fit used cannot reveal
such a biased fit: the fit absorbed the bias, and the in-sample residual always drops. A held-out object can.
So leave-one-region-out: for each region (object) with at least ``MIN_REGION_MATCHES`` matched tracklets, fit on
all the other regions (+ cameras) and measure the median residual, relative to ``unit``, of the held-out region's
correspondences under that fit and under ``S_static``. The refinement is used only if the mean over the held-out
regions of the refined residual is at most ``(1 - margin)`` times the mean static one; the returned transform is
then fitted on all matches. Everything else keeps the static transform and says why in ``reason``: fewer than
``min_matches`` matched tracklets, fewer than ``min_regions`` regions, collinear (degenerate) track points, a
non-finite fit, fewer than two regions that could be held out.

Validity: a correspondence ``(m, tau)`` enters only when ``x_a[m, tau]`` and ``x_b[m, tau]`` are finite and
``w[m, tau] > 0`` (NaN weights count as 0); a matched tracklet counts when it has at least one such
correspondence. Camera pairs enter when both centres are finite.

Defaults (recommended; the stage's config owns them, none were tuned on the reported seeds):

- ``mode = "se3"``: the static fit sees hundreds of thousands of anchors over the whole overlap depth range, a
  few objects at one depth pin scale far worse; ``sim3`` only when the overlap has (almost) no static anchors.
- ``lambda_cam = 0.1``: the overlap cameras (4 points on a short, often near-straight path) pin translation but
  hardly rotation; a tenth of the track weight stops sparse or one-sided matches from dragging the transform
  away from the poses without overriding dense, consistent evidence.
- ``kernel_rel = 0.02``: twice the static registration's ``irls_delta_rel`` (0.01): moving points are predicted
  less consistently between chunks than static ones, but a wrong match is typically tens of % of depth off.
- ``margin = 0.1``: the held-out residual must drop by 10 %, so noise-level "improvements" keep the static fit.
- ``min_matches = 50``: matched tracklets over all regions; below that the fold fits are too noisy to judge.
- ``min_regions = 2``: the fewest the leave-one-region-out test needs.

Limitation: a misplacement shared by every object (e.g. all foreground a bit too near in chunk b) is, on the
dynamic evidence alone, indistinguishable from a transform error; the held-out test accepts it and only the
camera term and the margin hold it back.

Cost: (held-out regions + 1) IRLS fits of at most IRLS_ITERATIONS weighted Umeyama solves on the valid
correspondences: ~20 ms for 400 matched tracklets x 4 frames, ~0.6 s for 40000 on the 2-core development VM.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.geometry.sim3 import Sim3, umeyama_sim3

__all__ = ["Refinement", "refine_alignment", "MIN_REGION_MATCHES", "MODES"]

MODES = ("none", "se3", "sim3")
MIN_REGION_MATCHES = 5
"""A region (object) counts, and can be held out, when it has at least this many matched tracklets; smaller
fragments still enter the fits but their median residual is too noisy to vote on the decision."""
IRLS_ITERATIONS = 10
"""Re-solves of the Cauchy IRLS (stops earlier once the transform changes by less than IRLS_TOL)."""
IRLS_TOL = 1e-10
MIN_SPREAD_RATIO = 1e-2
"""Track points whose second principal spread is below this fraction of the first (sqrt(l2 / l1)) are collinear:
the rotation about their line is then set by the cameras alone, so the fit is called degenerate (the static
registration's ``max_condition`` of 100 is the same bound)."""


@dataclass(frozen=True)
class Refinement:
    """The outcome of :func:`refine_alignment` for one chunk pair."""

    S_a_b: Sim3
    """The refined transform when ``used``, else exactly the static one passed in (the same object)."""
    used: bool
    reason: str
    """One line: what was done and why."""
    n_matches: int
    """Matched tracklets with at least one valid correspondence."""
    n_regions: int
    """Regions with at least MIN_REGION_MATCHES valid matched tracklets."""
    heldout_static: float
    """Mean over the held-out regions of their median residual under S_static, relative to ``unit`` (nan when the
    held-out test did not run)."""
    heldout_refined: float
    """The same under the fits that left each region out (nan when not evaluated)."""


class _FitError(ValueError):
    """A fit that cannot be trusted (degenerate or non-finite); the message is the reason."""


def _kept(S: Sim3, reason: str, n_matches: int, n_regions: int, h_s: float = np.nan,
          h_r: float = np.nan) -> Refinement:
    return Refinement(S, False, f"kept static: {reason}", n_matches, n_regions, float(h_s), float(h_r))


def _spread_ratio(p: np.ndarray, w: np.ndarray) -> float:
    """sqrt(l2 / l1) of the w-weighted covariance of the (N, 3) points ``p`` (0 for coincident points)."""
    u = w / w.sum()
    mu = u @ p
    d = p - mu
    C = (d * u[:, None]).T @ d
    ev = np.linalg.eigvalsh(C)  # ascending
    if not ev[2] > 0.0:
        return 0.0
    return float(np.sqrt(max(ev[1], 0.0) / ev[2]))


def _fit(S0: Sim3, src: np.ndarray, dst: np.ndarray, w: np.ndarray, cam_src: np.ndarray, cam_dst: np.ndarray,
         lambda_cam: float, delta: float, with_scale: bool) -> Sim3:
    """Cauchy IRLS of eq. 5-7 started from ``S0``: src (N, 3) chunk b points, dst (N, 3) chunk a points, w (N,) > 0,
    cam_src / cam_dst (K, 3) camera centres. Raises _FitError on degenerate or non-finite fits."""
    if src.shape[0] < 3:
        raise _FitError(f"{src.shape[0]} correspondences < 3")
    ratio = min(_spread_ratio(dst, w), _spread_ratio(src, w))
    if ratio < MIN_SPREAD_RATIO:
        raise _FitError(f"degenerate fit: track points collinear (spread ratio {ratio:.2g} < {MIN_SPREAD_RATIO:g})")
    s0 = S0.scale
    k = cam_src.shape[0]
    use_cam = k > 0 and lambda_cam > 0.0
    P = np.concatenate([src, cam_src]) if use_cam else src
    Q = np.concatenate([dst, cam_dst]) if use_cam else dst
    if not with_scale:
        P = s0 * P  # scale fixed to the static one: solve R, t of ||R (s0 p) + t - q||
    S = S0
    for _ in range(IRLS_ITERATIONS):
        r = np.linalg.norm(S.apply(src) - dst, axis=1)
        wt = w / (1.0 + (r / delta) ** 2)
        total = float(wt.sum())
        if not (np.isfinite(total) and total > 0.0):
            raise _FitError("non-finite fit (track weights vanished)")
        ww = np.concatenate([wt, np.full(k, lambda_cam * total / k)]) if use_cam else wt
        try:
            new = umeyama_sim3(P, Q, ww, with_scale=with_scale)
        except ValueError as e:
            raise _FitError(f"degenerate fit ({e})") from None
        if not with_scale:
            new = Sim3(s0, new.R, new.t)
        if not new.is_finite():
            raise _FitError("non-finite fit")
        ref = max(1.0, float(np.linalg.norm(S.t)))
        change = (abs(new.scale - S.scale) / S.scale + float(np.abs(new.R - S.R).max())
                  + float(np.abs(new.t - S.t).max()) / ref)
        S = new
        if change < IRLS_TOL:
            break
    return S


def refine_alignment(S_static: Sim3, x_a: np.ndarray, x_b: np.ndarray, w: np.ndarray, region: np.ndarray,
                     cam_a: np.ndarray, cam_b: np.ndarray, *, mode: str, lambda_cam: float, min_matches: int,
                     min_regions: int, kernel_rel: float, margin: float, unit: float) -> Refinement:
    """Refine ``S_static`` on matched dynamic tracklets and keep it only if it wins on held-out objects.

    ``x_a`` (M, T, 3): the matched tracklets in chunk a's frame over the overlap frames; ``x_b`` (M, T, 3): their
    partners in chunk b's OWN frame (not mapped by ``S_static``); ``w`` (M, T) >= 0 correspondence weights (e.g.
    ``sqrt(c_a c_b)``); ``region`` (M,) int label of the moving region (object) each match lies on; ``cam_a``,
    ``cam_b`` (K, 3): the overlap camera centres in each chunk's frame (K = T normally; non-finite rows dropped).
    ``mode``: "none", "se3" (scale kept exactly) or "sim3". ``lambda_cam`` >= 0: the camera term's total weight
    relative to the track term's (see the module docstring). ``kernel_rel`` > 0: Cauchy width relative to ``unit``.
    ``margin`` in [0, 1): the held-out residual must drop by at least this fraction. ``min_regions`` >= 2.
    ``unit`` > 0: the length unit of every residual (e.g. chunk a's median overlap depth).
    """
    if mode not in MODES:
        raise ValueError(f"refine_alignment: mode must be one of {MODES}, got {mode!r}")
    x_a = np.asarray(x_a, dtype=np.float64)
    x_b = np.asarray(x_b, dtype=np.float64)
    if x_a.ndim != 3 or x_a.shape[2] != 3 or x_b.shape != x_a.shape:
        raise ValueError(f"refine_alignment: x_a and x_b must both be (M, T, 3), got {x_a.shape} and {x_b.shape}")
    M, T = x_a.shape[:2]
    w = np.asarray(w, dtype=np.float64)
    if w.shape != (M, T):
        raise ValueError(f"refine_alignment: w must be ({M}, {T}), got {w.shape}")
    if np.any(w < 0):
        raise ValueError("refine_alignment: weights must be >= 0")
    region = np.asarray(region)
    if region.shape != (M,) or not (M == 0 or np.issubdtype(region.dtype, np.integer)):
        raise ValueError(f"refine_alignment: region must be ({M},) integers, got {region.shape} {region.dtype}")
    cam_a = np.asarray(cam_a, dtype=np.float64).reshape(-1, 3)
    cam_b = np.asarray(cam_b, dtype=np.float64).reshape(-1, 3)
    if cam_a.shape != cam_b.shape:
        raise ValueError(f"refine_alignment: cam_a and cam_b must match, got {cam_a.shape} and {cam_b.shape}")
    if not (np.isfinite(unit) and unit > 0):
        raise ValueError(f"refine_alignment: unit must be positive and finite, got {unit!r}")
    if not (np.isfinite(kernel_rel) and kernel_rel > 0):
        raise ValueError(f"refine_alignment: kernel_rel must be positive and finite, got {kernel_rel!r}")
    if not (np.isfinite(lambda_cam) and lambda_cam >= 0):
        raise ValueError(f"refine_alignment: lambda_cam must be >= 0, got {lambda_cam!r}")
    if not 0.0 <= margin < 1.0:
        raise ValueError(f"refine_alignment: margin must be in [0, 1), got {margin!r}")
    if min_regions < 2:
        raise ValueError(f"refine_alignment: min_regions must be >= 2 (leave-one-region-out), got {min_regions!r}")

    # Valid correspondences: both positions finite and a positive (finite) weight.
    ok = np.isfinite(x_a).all(axis=2) & np.isfinite(x_b).all(axis=2) & np.isfinite(w) & (w > 0)
    row_ok = ok.any(axis=1)
    n_matches = int(row_ok.sum())
    labels, counts = np.unique(region[row_ok], return_counts=True)
    big = labels[counts >= MIN_REGION_MATCHES]
    n_regions = int(big.size)

    if mode == "none":
        return Refinement(S_static, False, "refine=none", n_matches, n_regions, np.nan, np.nan)
    if n_matches < min_matches:
        return _kept(S_static, f"{n_matches} matches < refine_min_matches {min_matches}", n_matches, n_regions)
    if n_regions < min_regions:
        return _kept(S_static, f"{n_regions} regions (>= {MIN_REGION_MATCHES} matches each) < refine_min_regions "
                     f"{min_regions}", n_matches, n_regions)

    mi, ti = np.nonzero(ok)  # flattened valid correspondences
    src, dst, wv, reg = x_b[mi, ti], x_a[mi, ti], w[mi, ti], region[mi]
    cam_ok = np.isfinite(cam_a).all(axis=1) & np.isfinite(cam_b).all(axis=1)
    cs, cd = cam_b[cam_ok], cam_a[cam_ok]
    delta = kernel_rel * unit
    with_scale = mode == "sim3"

    def fit(sel: np.ndarray) -> Sim3:
        return _fit(S_static, src[sel], dst[sel], wv[sel], cs, cd, lambda_cam, delta, with_scale)

    def med_res(S: Sim3, sel: np.ndarray) -> float:
        return float(np.median(np.linalg.norm(S.apply(src[sel]) - dst[sel], axis=1))) / unit

    # Leave-one-region-out: a fit absorbs the rigid misplacement of the objects it saw; only an unseen object
    # tells whether the transform itself improved.
    h_static, h_refined, skipped = [], [], []
    for lab in big:
        held = reg == lab
        try:
            S_fold = fit(~held)
        except _FitError as e:
            skipped.append(f"region {lab}: {e}")
            continue
        h_static.append(med_res(S_static, held))
        h_refined.append(med_res(S_fold, held))
    if len(h_static) < 2:
        why = "; ".join(skipped) if skipped else "none"
        return _kept(S_static, f"only {len(h_static)} region(s) could be held out ({why})", n_matches, n_regions)
    hs, hr = float(np.mean(h_static)), float(np.mean(h_refined))
    summary = (f"{n_matches} matches over {n_regions} regions: held-out residual {hs:.3g} -> {hr:.3g}"
               f" ({len(h_static)} held out)")
    if not hr <= (1.0 - margin) * hs:
        return _kept(S_static, f"{summary} not below (1 - refine_margin {margin:g}) x {hs:.3g}", n_matches,
                     n_regions, hs, hr)
    try:
        S = fit(np.ones(src.shape[0], dtype=bool))
    except _FitError as e:
        return _kept(S_static, f"final fit on all matches failed: {e}", n_matches, n_regions, hs, hr)
    return Refinement(S, True, f"refined ({mode}) on {summary}", n_matches, n_regions, hs, hr)
