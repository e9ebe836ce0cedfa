"""Dense 3D tracking end-point error of one snippet (the paper's Table 3 tracking EPE), and the two-view EPE of
Table 1 (:func:`two_view_errors`); no I/O.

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
        """``key``, ``key_dynamic``, ``key_no_motion``, ``key_no_motion_dynamic``, ``key_points`` and
        ``key_dynamic_points``."""
        div = lambda a, n: float(a / n) if n else float("nan")  # noqa: E731
        return {key: div(self.sum_all, self.n_all), f"{key}_dynamic": div(self.sum_dynamic, self.n_dynamic),
                f"{key}_no_motion": div(self.sum_no_motion, self.n_all),
                f"{key}_no_motion_dynamic": div(self.sum_no_motion_dynamic, self.n_dynamic),
                f"{key}_points": float(self.n_all), f"{key}_dynamic_points": float(self.n_dynamic)}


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


TWO_VIEW_MAPS = ("p0t0", "p0t1", "p1t0", "p1t1")
"""The four point maps of a two-view prediction, P_i(t_j): each view's pixels at each view's time."""


def two_view_errors(pred: dict[str, np.ndarray], gt: dict[str, np.ndarray], gt_depth0: np.ndarray,
                    gt_depth1: np.ndarray) -> dict[str, tuple[float, int]]:
    """(error sum, pixel count) per map of one two-view pair (paper Table 1, DPM / V-DPM's protocol).

    :param pred: ``TWO_VIEW_MAPS`` -> (H, W, 3) predicted maps, in the prediction's frame (view 0's camera).
    :param gt: the same keys -> (H, W, 3) ground truth in the true view-0 camera frame; NaN where unknown.
    :param gt_depth0, gt_depth1: (H, W) true depths of view 0 and view 1 (each view's far-pixel test).
    One Sim(3), fitted (Umeyama, every scored pixel equally) on P0(t0) alone, maps all four maps onto the
    ground truth, as for the tracking snippets: scale and frame are removed, no cross-time map is fitted.
    """
    near = {}
    for v, d in ((0, gt_depth0), (1, gt_depth1)):
        near[v] = np.isfinite(d) & (d > 0) & (d <= FAR_DEPTH_REL * np.median(d))
    fit = near[0] & np.isfinite(gt["p0t0"]).all(axis=-1) & np.isfinite(pred["p0t0"]).all(axis=-1)
    if fit.sum() < 3:
        return {k: (0.0, 0) for k in TWO_VIEW_MAPS}
    S = umeyama_sim3(pred["p0t0"][fit].astype(np.float64), gt["p0t0"][fit].astype(np.float64))
    out = {}
    for k in TWO_VIEW_MAPS:
        x = S.apply(pred[k].reshape(-1, 3).astype(np.float64)).reshape(pred[k].shape)
        ok = near[int(k[1])] & np.isfinite(gt[k]).all(axis=-1) & np.isfinite(x).all(axis=-1)
        out[k] = (float(np.linalg.norm(x[ok] - gt[k][ok], axis=-1).sum()), int(ok.sum()))
    return out
