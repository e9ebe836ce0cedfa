"""Cues association needs before matching: ray-compressed coordinates, the shared-frame misplacement prior, and
moving-blob areas (pure compute, no I/O).

Point-map predictors err mostly along the viewing ray (a depth error) and misplace each moving object rigidly and
differently per chunk. The first two functions turn both facts into coordinates where tracklets of the same
physical point lie close; the third filters scattered tracking noise from real moving objects.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial import cKDTree


def ray_compress(x: np.ndarray, ref: float, kappa: float) -> np.ndarray:
    """Map points (..., 3) around the origin so that distances along the ray shrink by ``kappa`` against lateral ones.

    x' = x (ref / |x|)^(1 - 1/kappa): the range rho becomes ref^(1-1/kappa) rho^(1/kappa), so at every range the
    radial scale is 1/kappa of the lateral scale; lateral distances at range ref are unchanged.
    """
    rho = np.linalg.norm(x, axis=-1, keepdims=True)
    return x * (ref / np.maximum(rho, 1e-12)) ** (1.0 - 1.0 / kappa)


PRIOR_NEIGHBOURS = 12
"""Seeds whose offsets are pooled (median) into each seed's shared-frame prior: a local, robust estimate."""


def shared_frame_offsets(x_a: np.ndarray, shared_in_a: np.ndarray, shared_in_b: np.ndarray, squash) -> np.ndarray:
    """(n, 3) local misplacement of chunk b against chunk a at the overlap's first frame h, per a-seed.

    :param x_a: (n, 3) a's seed tracklets at h (a's frame).
    :param shared_in_a: (P, 3) chunk a's own map of frame h, P^a_h(h); ``shared_in_b``: (P, 3) chunk b's map of
        the same pixels (b's reference frame is h), mapped into a's frame.
    The nearest pixel of P^a_h(h) to each seed is found inside chunk a (compared in ``squash``-ed coordinates,
    where one chunk's object errors cancel); that pixel's position in chunk b minus its position in chunk a is the
    seed's offset, and each seed takes the median offset of its PRIOR_NEIGHBOURS nearest seeds (a moving object
    is misplaced rigidly, so its offset field is smooth, while per-pixel depth noise is not).
    """
    ok = np.isfinite(shared_in_a).all(axis=1) & np.isfinite(shared_in_b).all(axis=1)
    if not ok.any() or len(x_a) == 0:
        return np.zeros_like(x_a)
    idx = np.flatnonzero(ok)
    z = squash(x_a)
    _, j = cKDTree(squash(shared_in_a[idx])).query(z, k=1)
    delta = shared_in_b[idx[j]] - shared_in_a[idx[j]]
    k = min(PRIOR_NEIGHBOURS, len(x_a))
    _, nb = cKDTree(z).query(z, k=k)
    return np.median(delta[np.asarray(nb).reshape(len(x_a), k)], axis=1)


def blob_area(mask: np.ndarray) -> np.ndarray:
    """(H*W,) pixel count of the 8-connected component of ``mask`` (H, W) each pixel lies in (0 off the mask)."""
    _, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    area = stats[:, cv2.CC_STAT_AREA].copy()
    area[0] = 0
    return area[lab.reshape(-1)]
