"""Moving rest-frame points to another time: the ground truth of "where is pixel u of frame i at time t" (no I/O)."""

from __future__ import annotations

import numpy as np


def points_at_time(rest_xyz: np.ndarray, object_id: np.ndarray,
                   world_from_rest: dict[int, np.ndarray]) -> np.ndarray:
    """World positions at time t of the surface points seen in frame i.

    :param rest_xyz: (H, W, 3) float32, frame i's hit points in their object's rest frame.
    :param object_id: (H, W) uint16, frame i's object id per pixel.
    :param world_from_rest: object id -> (3, 4) affine at time t (``x_world = A[:, :3] @ x_rest + A[:, 3]``).
    :returns: (H, W, 3) float32 world points at time t; NaN where the pixel's id has no affine.
    """
    rest = np.asarray(rest_xyz)
    ids = np.asarray(object_id)
    if rest.shape[:-1] != ids.shape or rest.shape[-1] != 3:
        raise ValueError(f"rest_xyz {rest.shape} and object_id {ids.shape} must be (H, W, 3) and (H, W)")
    if not world_from_rest:
        return np.full(rest.shape, np.nan, dtype=np.float32)
    keys = np.array(sorted(world_from_rest), dtype=np.int64)
    A = np.stack([np.asarray(world_from_rest[int(k)], dtype=np.float64) for k in keys])    # (n, 3, 4)
    flat_ids = ids.reshape(-1).astype(np.int64)
    pos = np.clip(np.searchsorted(keys, flat_ids), 0, len(keys) - 1)
    known = keys[pos] == flat_ids
    G = A[pos]                                                                              # (N, 3, 4)
    p = rest.reshape(-1, 3).astype(np.float64)
    out = G[:, :, 3] + G[:, :, 0] * p[:, 0:1] + G[:, :, 1] * p[:, 1:2] + G[:, :, 2] * p[:, 2:3]
    out[~known] = np.nan
    return out.reshape(rest.shape).astype(np.float32)
