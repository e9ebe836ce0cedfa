"""Chaining pairwise similarities into chunk-to-world transforms, picking which chunk places each frame, and the
static test and candidates of the fused static map."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.geometry.sim3 import Sim3
from stages.geometry.vectors import finite_rows, sq_norms


def chain_to_world(S_a_b: list[Sim3]) -> list[Sim3]:
    """S_world_chunk for every chunk: world = chunk 0's frame (the video's first camera)."""
    out = [Sim3.identity()]
    for S in S_a_b:
        out.append(out[-1].compose(S))
    return out


def frame_owner(ranges: list[tuple[int, int]], n_frames: int, rule: str) -> np.ndarray:
    """(N,) chunk index that places each frame.

    ``central``: the chunk whose window centre is nearest (predictors err most at chunk ends);
    ``earliest``: the first chunk containing the frame.
    """
    owner = np.full(n_frames, -1, dtype=np.int64)
    best = np.full(n_frames, np.inf)
    for k, (s, e) in enumerate(ranges):
        f = np.arange(s, e + 1)
        d = np.abs(f - (s + e) / 2.0) if rule == "central" else np.full(len(f), float(k))
        better = d < best[f]
        owner[f[better]] = k
        best[f[better]] = d[better]
    return owner


STILL_MARGIN = 1e-4
"""Relative margin of the float32 pass of :func:`still_pixels`: its squared distances are within 3e-7 of the float64
ones, so only pixels this close to the threshold are decided in float64."""


def still_pixels(track: list[np.ndarray], threshold2: np.ndarray) -> np.ndarray:
    """(N,) bool: ``max_t ||P_t - P_0||^2 < threshold2`` for the maps ``track`` (each (H, W, 3) or (N, 3), P_0 =
    ``track[0]``), the distance computed in float64. Decided in float32 where the margin is clear (7x faster at
    640x480) and in float64 for the pixels near the threshold or not finite: the float64 answer everywhere."""
    base = track[0].reshape(-1, 3)
    moved = np.zeros(len(base), np.float32)  # a running max: no (L, N) stack
    d = np.empty(base.shape, np.float32)
    s = np.empty(len(base), np.float32)
    with np.errstate(over="ignore", invalid="ignore"):  # an overflow is an inf, decided in float64 below
        for P in track[1:]:
            np.subtract(P.reshape(-1, 3), base, out=d, dtype=np.float32)
            np.maximum(moved, sq_norms(d, out=s), out=moved)
        sure_still = moved < threshold2 * (1.0 - STILL_MARGIN)
        sure_moved = moved >= threshold2 * (1.0 + STILL_MARGIN)
    near = np.flatnonzero(~(sure_still | sure_moved) | ~np.isfinite(moved))
    if near.size:
        base64 = base[near].astype(np.float64)
        moved64 = np.zeros(near.size)
        for P in track[1:]:
            d = P.reshape(-1, 3)[near] - base64
            np.maximum(moved64, np.einsum("ij,ij->i", d, d), out=moved64)
        sure_still[near] = moved64 < threshold2[near]
    return sure_still


@dataclass
class StaticCandidates:
    """A chunk's static-map candidates: its reference frame's confident still pixels."""

    pixel: np.ndarray
    """(n,) flat pixel indices of the reference frame."""
    points_xyz_world: np.ndarray
    """(n, 3) float64."""
    depth_world: np.ndarray
    """(n,) their depths in camera s_k times the chunk's world scale (the first chunk's set the voxel size)."""


def static_candidates(S_world: Sim3, ref: list, static_rel: float) -> StaticCandidates:
    """The reference row ``ref`` ([(P_s(t) (H, W, 3), C_s(t) (H, W))] for the chunk's t, P_s(s) first): pixels
    that are finite, move less than ``static_rel`` x depth over the chunk and have at least the median
    confidence (pure compute)."""
    P0, C0 = ref[0]
    pts0 = P0.reshape(-1, 3).astype(np.float64)
    depth = np.maximum(pts0[:, 2], 1e-9)
    conf = C0.reshape(-1)
    ok = (finite_rows(P0.reshape(-1, 3)) & still_pixels([P for P, _ in ref], (static_rel * depth) ** 2)
          & (conf >= np.median(conf)))
    return StaticCandidates(np.flatnonzero(ok), S_world.apply(pts0[ok]), S_world.scale * depth[ok])
