"""Rotation conversions needed by schemas and pipeline without pulling in stages/ (numpy only)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def matrix_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions, scalar last, w >= 0."""
    q = Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat()
    return np.where(q[..., 3:4] < 0, -q, q)


def quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions, scalar last -> (..., 3, 3) rotation matrices."""
    return Rotation.from_quat(np.asarray(q, dtype=np.float64)).as_matrix()
