"""Dense 3D tracking end-point error of one snippet (the paper's Table 3 tracking EPE; no I/O).

A snippet places every pixel of its first frame f at each of its frames t in the world frame (inside a chunk and,
where it straddles a boundary, across it). The ground truth is the same physical point at time t in the true
camera-f frame ("the world frame of the first view"). One Sim(3) per snippet, fitted on the snippet's first
frame only (its points at their own time, every scored pixel equally), maps the estimate onto the ground truth:
the same for every variant, so chunk scale and world placement are removed but no later frame is fitted.
Pixels of frame f farther than ``FAR_DEPTH_REL`` x its median true depth (sky, horizon) are left out, as
LiDAR-based benchmarks leave them out: a depth sensor clamps them.
"""

from __future__ import annotations

from dataclasses import astuple, dataclass

import numpy as np

from stages.geometry.sim3 import umeyama_sim3


FAR_DEPTH_REL = 4.0
"""Pixels beyond this multiple of the reference frame's median true depth are not scored."""


@dataclass(frozen=True)
class TrackingError:
    """Per-snippet sums behind the EPE, so snippets combine by pixel count (not by snippet)."""

    sum_all: float
    n_all: int
    sum_dynamic: float
    n_dynamic: int
    sum_no_motion: float
    """The same pixels' error if every point had stayed where frame f puts it (the no-tracking reference)."""
    sum_no_motion_dynamic: float

    def __add__(self, o: "TrackingError") -> "TrackingError":
        return TrackingError(*(a + b for a, b in zip(astuple(self), astuple(o))))

    def metrics(self, key: str = "tracking_epe") -> dict[str, float]:
        """``key``, ``key_dynamic``, ``key_no_motion``, ``key_no_motion_dynamic`` and ``key_points``."""
        div = lambda a, n: float(a / n) if n else float("nan")  # noqa: E731
        return {key: div(self.sum_all, self.n_all), f"{key}_dynamic": div(self.sum_dynamic, self.n_dynamic),
                f"{key}_no_motion": div(self.sum_no_motion, self.n_all),
                f"{key}_no_motion_dynamic": div(self.sum_no_motion_dynamic, self.n_dynamic),
                f"{key}_points": float(self.n_all)}


def snippet_tracking_error(pred_tracks: np.ndarray, gt_tracks: np.ndarray, dynamic: np.ndarray,
                           gt_depth: np.ndarray) -> TrackingError:
    """EPE sums of one snippet.

    :param pred_tracks: (T, H, W, 3) estimated positions of frame f's pixels at t = f..f+T-1 (any frame).
    :param gt_tracks: (T, H, W, 3) ground-truth positions in the true camera-f frame; NaN where unknown.
    :param dynamic: (H, W) bool, pixels of frame f on moving objects.
    :param gt_depth: (H, W) true depth of frame f (the far-pixel test).
    """
    T, H, W, _ = pred_tracks.shape
    if gt_tracks.shape != pred_tracks.shape or dynamic.shape != (H, W) or gt_depth.shape != (H, W):
        raise ValueError(f"tracking shapes differ: pred {pred_tracks.shape}, gt {gt_tracks.shape}, "
                         f"dynamic {dynamic.shape}, depth {gt_depth.shape}")
    near = np.isfinite(gt_depth) & (gt_depth > 0) & (gt_depth <= FAR_DEPTH_REL * np.median(gt_depth))
    fit = near & np.isfinite(gt_tracks[0]).all(axis=-1) & np.isfinite(pred_tracks[0]).all(axis=-1)
    if fit.sum() < 3:
        return TrackingError(0.0, 0, 0.0, 0, 0.0, 0.0)
    S = umeyama_sim3(pred_tracks[0][fit], gt_tracks[0][fit])
    pred = S.apply(pred_tracks.reshape(-1, 3)).reshape(pred_tracks.shape)
    valid = np.isfinite(gt_tracks).all(axis=-1) & np.isfinite(pred).all(axis=-1) & fit[None]   # (T, H, W)
    err = np.where(valid, np.linalg.norm(np.nan_to_num(pred - gt_tracks), axis=-1), 0.0)
    still = np.where(valid, np.linalg.norm(np.nan_to_num(pred[:1] - gt_tracks), axis=-1), 0.0)
    dyn = valid & dynamic[None]
    return TrackingError(float(err.sum()), int(valid.sum()), float(err[dyn].sum()), int(dyn.sum()),
                         float(still.sum()), float(still[dyn].sum()))
