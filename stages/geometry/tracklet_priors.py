"""Cues association needs before matching: ray-compressed coordinates, the shared-frame misplacement prior, and
moving-blob areas (pure compute, no I/O).

Point-map predictors err mostly along the viewing ray (a depth error) and misplace each moving object rigidly and
differently per chunk. The first two functions turn both facts into coordinates where tracklets of the same
physical point lie close; the third filters scattered tracking noise from real moving objects.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
from scipy.spatial import cKDTree

from stages.geometry.vectors import finite_rows, norms


def ray_compress(x: np.ndarray, ref: float, kappa: float) -> np.ndarray:
    """Map points (..., 3) around the origin so that distances along the ray shrink by ``kappa`` against lateral ones.

    x' = x (ref / |x|)^(1 - 1/kappa): the range rho becomes ref^(1-1/kappa) rho^(1/kappa), so at every range the
    radial scale is 1/kappa of the lateral scale; lateral distances at range ref are unchanged.
    """
    rho = norms(x)[..., None]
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


def seed_side(tracks: Sequence[np.ndarray], conf: Sequence[np.ndarray], depth: np.ndarray, hw: tuple[int, int], p,
              min_region_share: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Seeds of one chunk's reference frame over the overlap: (seed pixels (n,), their regions (n,), every moving
    pixel (k,)). ``tracks``: one (P, 3) map per overlap time, ``conf`` one (P,) confidence map per time (float32
    or float64; computed in float64), ``depth`` (P,) own depths, all in the chunk's frame; ``p`` the
    AssociationParams; blobs under ``min_region_share`` of the image seed nothing."""
    from stages.geometry.tracklets import seed_tracklets

    H, W = hw
    # squared displacements in float64 by einsum (3x faster than norm), one time at a time: (P, 3) temporaries
    # instead of a (P, T, 3) stack, the same bits. A non-finite entry anywhere in a track makes its largest
    # displacement non-finite, one in the confidences their mean, so those give validity.
    base = np.asarray(tracks[0], np.float64)
    if len(tracks) > 1:
        d = np.empty(base.shape)
        disp2 = None
        for x in tracks[1:]:  # running maxima: max(axis=1) over a few columns is 15x slower
            e = np.einsum("pk,pk->p", np.subtract(x, base, out=d), d)
            disp2 = e if disp2 is None else np.maximum(disp2, e, out=disp2)
    else:
        disp2 = np.where(finite_rows(base), 0.0, np.nan)
    conf_mean = np.array(conf[0], np.float64)  # time by time: a (P, T) stack's mean(axis=1) bits, 5x faster
    for c in conf[1:]:
        conf_mean += c
    conf_mean /= len(conf)
    valid = np.isfinite(disp2) & np.isfinite(conf_mean) & (depth > 0)
    disp_rel = np.where(valid, np.sqrt(disp2) / np.where(depth > 0, depth, 1.0), 0.0)
    idx, region = seed_tracklets(conf_mean.reshape(H, W), disp_rel.reshape(H, W), valid.reshape(H, W), p)
    moving = disp_rel > p.min_displacement_rel
    keep = blob_area(moving.reshape(H, W))[idx] >= min_region_share * H * W
    return idx[keep], region[keep], np.flatnonzero(moving)


def associate_seeds(tr_a: np.ndarray, tr_b: np.ndarray, depth_a: np.ndarray, depth_b: np.ndarray,
                    region_a: np.ndarray, region_b: np.ndarray, shared_in_a: np.ndarray | None,
                    shared_in_b: np.ndarray, p, kappa: float):
    """Association of seed tracklets tr_a (n, T, 3) and tr_b (m, T, 3), both in chunk a's frame (its first camera at
    the origin), own depths in a's units: the shared-frame prior moves a's tracklets (``shared_in_a`` None: no prior;
    see :func:`shared_frame_offsets`), then both are compared ray-compressed by ``kappa``
    (``stages.geometry.tracklets.associate_tracklets``)."""
    from stages.geometry.tracklets import associate_tracklets

    ref = float(np.median(np.linalg.norm(tr_a[:, 0], axis=1))) if len(tr_a) else 1.0
    squash = lambda x: ray_compress(x, ref, kappa)  # noqa: E731
    if shared_in_a is not None and len(tr_a):
        tr_a = tr_a + shared_frame_offsets(tr_a[:, 0], shared_in_a, shared_in_b, squash)[:, None]
    # a depth maps like a range: the compressed frame's lateral scale at that depth
    depth_c = lambda d: d * (ref / np.maximum(d, 1e-12)) ** (1 - 1 / kappa)  # noqa: E731
    return associate_tracklets(squash(tr_a), squash(tr_b), depth_c(depth_a), depth_c(depth_b), region_a, region_b, p)
