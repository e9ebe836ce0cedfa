"""Eq. 1's per-track statistics: the rigidity and confidence tests of the static anchors (pure compute).

A track is one source frame tau's maps P_tau(t) at every time t of an overlap. Registration reduces each track to
a :class:`TrackSummary` while it reads a chunk and tests the summaries against its thresholds
(``stages.geometry.overlap_registration``); tracklet seeding applies the same confidence gate
(``stages.geometry.tracklets``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.geometry.vectors import as_f32, median, sq_norms

__all__ = ["TrackSummary", "confidence_gate", "rigid", "rigidity_mask", "summarise_track", "track_diameter_sq",
           "UNINFORMATIVE_EXCESS"]

UNINFORMATIVE_EXCESS = 1e-6
"""Median excess confidence (cbar - 1) at or below which the confidence gate is disabled (carries no information)."""


@dataclass(frozen=True)
class TrackSummary:
    """What registration uses of one source frame tau's maps in one chunk (:func:`summarise_track`)."""

    points: np.ndarray
    """P_tau(tau) (H, W, 3) float32 in the chunk's frame."""
    confidence: np.ndarray
    """c_tau(tau) (H, W) float32."""
    diameter_sq: np.ndarray
    """(H, W) float32 ``max_{t, t'} ||P_tau(t) - P_tau(t')||^2`` over the overlap times (eq. 1 rigidity)."""
    mean_confidence: np.ndarray
    """(H, W) float32 ``mean_t c_tau(t)`` over the overlap times (eq. 1 confidence)."""


def track_diameter_sq(track: list[np.ndarray]) -> np.ndarray:
    """Eq. 1's rigidity statistic of one source frame tau: (H, W) float32 ``max_{t, t'} ||P(t) - P(t')||^2`` over
    ``track``, its maps P_tau(t) (H, W, 3) at every overlap time (zeros for a single time)."""
    H, W = track[0].shape[:2]
    d2 = np.zeros(H * W, np.float32)
    # scratch reused across the pairs: fresh multi-MB temporaries cost page faults
    buf, norms = np.empty((H, W, 3), np.float32), np.empty(H * W, np.float32)
    for i in range(len(track)):
        for j in range(i + 1, len(track)):
            np.maximum(d2, sq_norms(np.subtract(track[i], track[j], out=buf), out=norms), out=d2)
    return d2.reshape(H, W)


def rigid(diameter_sq: np.ndarray, threshold: float) -> np.ndarray:
    """Eq. 1 rigidity from a track's squared diameter (:func:`track_diameter_sq`): True where the diameter is
    below ``threshold``, compared in float32 squares."""
    return diameter_sq < np.float32(threshold) ** 2


def rigidity_mask(track: list[np.ndarray], threshold: float) -> np.ndarray:
    """Eq. 1 rigidity of one source frame: (H, W) True where ``max_{t, t'} ||P(t) - P(t')|| < threshold``."""
    return rigid(track_diameter_sq(track), threshold)


def summarise_track(row: dict[int, tuple[np.ndarray, np.ndarray]], tau: int) -> TrackSummary:
    """The :class:`TrackSummary` of source frame ``tau`` from ``row``: t -> (P_tau(t) (H, W, 3), c_tau(t) (H, W))
    for every overlap time t, tau among them (the mean confidence sums them in ``row``'s order)."""
    points = [as_f32(p) for p, _ in row.values()]
    mean_conf = sum(as_f32(c) for _, c in row.values()) / np.float32(len(row))
    return TrackSummary(as_f32(row[tau][0]), as_f32(row[tau][1]), track_diameter_sq(points), mean_conf)


def confidence_gate(cbar: np.ndarray, gamma_c: float) -> tuple[np.ndarray, bool]:
    """Eq. 1 confidence test on mean overlap confidences ``cbar`` (any shape): ``(passes, informative)``.

    Passes when ``max(cbar - 1, 0) >= gamma_c * median(max(cbar - 1, 0))``; when that median is
    <= ``UNINFORMATIVE_EXCESS`` the confidence carries no information and everything passes (informative False).
    """
    e = np.maximum(cbar - np.float32(1.0), np.float32(0.0))
    flat = e.reshape(-1)
    med = median(flat[:: max(1, flat.size // (1 << 18))])  # a deterministic subsample is plenty for a gate
    if not med > UNINFORMATIVE_EXCESS:
        return np.ones(e.shape, bool), False
    return e >= np.float32(gamma_c * med), True
