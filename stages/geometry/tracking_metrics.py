"""Dense 3D tracking end-point error of a chunk's reference-frame tracks (the paper's tracking EPE; no I/O).

For a chunk with reference frame s, the prediction P_s(t) places every pixel of frame s at time t in the chunk
frame (frame s's camera). The ground truth is the same physical point at time t in the true camera-s frame.
V-DPM-style predictors live at an arbitrary per-chunk scale, so the estimate is scaled by the ratio of median
depths of P_s(s) and the ground truth (median scaling, as the DPM protocol normalises scale); a metric
predictor (RGB-D) is evaluated without it. Pixels of frame s farther than ``FAR_DEPTH_REL`` x its median true
depth (sky, horizon) are left out, as LiDAR-based benchmarks leave them out: a depth sensor clamps them.
"""

from __future__ import annotations

from dataclasses import astuple, dataclass

import numpy as np


FAR_DEPTH_REL = 4.0
"""Pixels beyond this multiple of the reference frame's median true depth are not scored."""


@dataclass(frozen=True)
class TrackingError:
    """Per-chunk sums behind the EPE, so chunks combine by pixel count (not by chunk)."""

    sum_all: float
    n_all: int
    sum_dynamic: float
    n_dynamic: int
    sum_no_motion: float
    """The same pixels' error if every point had stayed where P_s(s) puts it (the no-tracking reference)."""
    sum_no_motion_dynamic: float

    def __add__(self, o: "TrackingError") -> "TrackingError":
        return TrackingError(*(a + b for a, b in zip(astuple(self), astuple(o))))

    def metrics(self) -> dict[str, float]:
        div = lambda a, n: float(a / n) if n else float("nan")  # noqa: E731
        return {"tracking_epe": div(self.sum_all, self.n_all), "tracking_epe_dynamic": div(self.sum_dynamic, self.n_dynamic),
                "tracking_epe_no_motion": div(self.sum_no_motion, self.n_all),
                "tracking_epe_no_motion_dynamic": div(self.sum_no_motion_dynamic, self.n_dynamic),
                "tracking_points": float(self.n_all)}


def chunk_tracking_error(pred_tracks: np.ndarray, gt_tracks: np.ndarray, dynamic: np.ndarray,
                         gt_depth: np.ndarray, median_scale: bool) -> TrackingError:
    """EPE sums of one chunk's reference-frame tracks.

    :param pred_tracks: (T, H, W, 3) predicted P_s(t) for t = s..s+T-1 in the chunk frame; [0] is P_s(s).
    :param gt_tracks: (T, H, W, 3) ground-truth positions in the true camera-s frame; NaN where unknown.
    :param dynamic: (H, W) bool, pixels of frame s on moving objects.
    :param gt_depth: (H, W) true depth of frame s (the median-scaling reference).
    :param median_scale: scale the estimate by median(gt depth) / median(predicted z of P_s(s)).
    """
    T, H, W, _ = pred_tracks.shape
    if gt_tracks.shape != pred_tracks.shape or dynamic.shape != (H, W) or gt_depth.shape != (H, W):
        raise ValueError(f"tracking shapes differ: pred {pred_tracks.shape}, gt {gt_tracks.shape}, "
                         f"dynamic {dynamic.shape}, depth {gt_depth.shape}")
    pred = pred_tracks.astype(np.float64)
    if median_scale:
        z = pred[0, ..., 2]
        ok = np.isfinite(z) & (z > 0) & np.isfinite(gt_depth) & (gt_depth > 0)
        pred = pred * (np.median(gt_depth[ok]) / np.median(z[ok]) if ok.any() else 1.0)
    near = np.isfinite(gt_depth) & (gt_depth > 0) & (gt_depth <= FAR_DEPTH_REL * np.median(gt_depth))
    valid = np.isfinite(gt_tracks).all(axis=-1) & np.isfinite(pred).all(axis=-1) & near[None]   # (T, H, W)
    err = np.where(valid, np.linalg.norm(np.nan_to_num(pred - gt_tracks), axis=-1), 0.0)
    still = np.where(valid, np.linalg.norm(np.nan_to_num(pred[:1] - gt_tracks), axis=-1), 0.0)
    dyn = valid & dynamic[None]
    return TrackingError(float(err.sum()), int(valid.sum()), float(err[dyn].sum()), int(dyn.sum()),
                         float(still.sum()), float(still[dyn].sum()))
