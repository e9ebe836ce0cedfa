"""Naive chunk registration through the predicted cameras of shared frames (the base-window baseline)."""

from __future__ import annotations

import numpy as np

from stages.geometry.sim3 import Sim3


def rotation_mean(Rs: np.ndarray) -> np.ndarray:
    """Chordal L2 mean of (N, 3, 3) rotations: the nearest rotation to their arithmetic mean."""
    U, _, Vt = np.linalg.svd(Rs.mean(axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def camera_depths(points_chunk: np.ndarray, T_chunk_cam: np.ndarray) -> np.ndarray:
    """z of (H, W, 3) chunk-frame points in the camera T_chunk_cam (4, 4): (H*W,)."""
    T_cam_chunk = np.linalg.inv(T_chunk_cam)
    pts = points_chunk.reshape(-1, 3).astype(np.float64)
    return pts @ T_cam_chunk[2, :3] + T_cam_chunk[2, 3]


def sim3_from_shared_cameras(T_a_cam: np.ndarray, T_b_cam: np.ndarray, scale_a_over_b: float) -> Sim3:
    """S_a_b from the poses (N, 4, 4) of the same N frames in chunks a and b, given the scale ratio.

    Rotation: chordal mean of R_a R_b^T; translation: mean of t_a - s R t_b (camera centres agree on average).
    """
    R = rotation_mean(np.einsum("nij,nkj->nik", T_a_cam[:, :3, :3], T_b_cam[:, :3, :3]))
    s = float(scale_a_over_b)
    return Sim3(scale=s, R=R, t=shared_camera_translation(T_a_cam, T_b_cam, s, R))


def shared_camera_translation(T_a_cam: np.ndarray, T_b_cam: np.ndarray, s: float, R: np.ndarray) -> np.ndarray:
    """(3,) translation of S_a_b = (s, R, t) under which the N shared cameras' centres agree on average:
    mean of t_a - s R t_b over the poses (N, 4, 4) of the same frames in chunks a and b."""
    return (T_a_cam[:, :3, 3] - s * T_b_cam[:, :3, 3] @ R.T).mean(axis=0)


def depth_scale_ratio(depths_a: np.ndarray, depths_b: np.ndarray) -> float:
    """Ratio of median positive depths of the same pixels in two chunks (1.0 if undefined)."""
    ok = (depths_a > 0) & (depths_b > 0) & np.isfinite(depths_a) & np.isfinite(depths_b)
    if ok.sum() < 3:
        return 1.0
    return float(np.median(depths_a[ok]) / np.median(depths_b[ok]))
