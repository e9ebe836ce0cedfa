"""Camera-trajectory metrics (ATE, RPE) defined exactly as evo 1.38's ``evo_ape`` / ``evo_rpe`` (numpy only).

The numbers agree with evo run as::

    evo_ape tum REF EST -as                                  # ATE  (align="sim3")
    evo_rpe tum REF EST -as --delta 1 --delta_unit f         # RPE translation
    evo_rpe tum REF EST -as --delta 1 --delta_unit f -r angle_deg   # RPE rotation (degrees)

(``-a`` alone for ``align="se3"``, neither flag for ``align="none"``). Poses are camera-to-world
``T_world_cam`` 4x4 matrices; timestamps are float seconds (TUM). Definitions:

Association (:func:`associate_timestamps`, = ``evo.core.sync.associate_trajectories`` with
``SyncMethod.nearest_time``; ``evo_ape``/``evo_rpe`` call it with the reference first):
    Let *short* be the trajectory with fewer poses and *long* the other one; on a tie (equal counts) the
    **estimate** is *short*. Every *short* timestamp ``t`` (in file order) is matched to its nearest *long*
    timestamp if ``|t - t_long| <= max_diff`` (inclusive); *short* poses without such a neighbour are dropped.
    When the *long* timestamps are sorted (non-decreasing) this is evo's binary search: with ``k`` the
    ``searchsorted(..., side="right")`` insertion index of ``t``, the later neighbour ``k`` wins only if
    strictly closer, the earlier ``k - 1`` wins ties (so among equal *long* timestamps the last one is
    taken; ``k`` is clamped to the last index). When they are not sorted, the first index of the minimum
    ``|t - t_long|`` is taken (evo's linear fallback). Each *short* pose is used at most once, but one
    *long* pose can be matched by several *short* poses (duplicates are kept, as in evo). The matched pairs
    keep the order of the *short* trajectory. ``offset_est`` is evo's ``offset_2`` (added to the estimate's
    timestamps for the association only).

Alignment (``align``), computed on the matched positions only (the translation parts ``p_i`` of the poses):
    - ``"sim3"``: Umeyama with scale, estimate onto reference: ``(s, R, t) = argmin sum_i ||s R p_est_i + t -
      p_ref_i||^2`` (uniform weights), i.e. ``traj_est.align(traj_ref, correct_scale=True)``;
    - ``"se3"``: the same with ``s = 1`` (``correct_scale=False``);
    - ``"none"``: identity.
    The alignment is applied to every matched estimated pose as ``T' = [R R_i | s R p_i + t]``: the rotation
    is rotated, the position is scaled and moved, the pose stays rigid (evo: ``scale(s)`` then
    ``transform(se3(R, t))``).

ATE (``"ate"``): RMSE over all N matched poses of the position error after alignment,
    ``sqrt(1/N sum_i ||p'_est_i - p_ref_i||^2)`` (evo APE, ``PoseRelation.translation_part``, rmse).

RPE (``"rpe_trans"``, ``"rpe_rot_deg"``): evo RPE with ``delta`` frames, consecutive pairs
    (``all_pairs=False``): index pairs ``(i, j) = (k delta, (k + 1) delta)`` for all ``j < N`` over the
    matched, aligned sequence. For each pair ``E = (Q_i^-1 Q_j)^-1 (P'_i^-1 P'_j)`` with ``Q`` reference and
    ``P'`` aligned estimate. ``rpe_trans`` = RMSE over pairs of ``||translation(E)||`` (so the estimate's
    relative translations carry the alignment scale ``s``; the alignment rotation and translation cancel);
    ``rpe_rot_deg`` = RMSE over pairs of the rotation angle of ``rotation(E)`` in degrees, the norm of its
    rotation vector (``scipy Rotation.from_matrix(...).magnitude()``, as ``evo.core.lie_algebra.so3_log_angle``).

``"matched"`` is N and ``"scale"`` the alignment scale ``s`` (1.0 for ``"se3"``/``"none"``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from stages.geometry.sim3 import Sim3, umeyama_sim3

__all__ = [
    "associate_timestamps",
    "align_sim3",
    "align_positions",
    "ate_rmse",
    "rpe",
    "PoseEvaluation",
    "evaluate_poses",
    "pose_metrics",
]

AlignMode = Literal["sim3", "se3", "none"]
_ALIGN_MODES = ("sim3", "se3", "none")
_LINEAR_CHUNK = 1 << 22  # elements per block of the unsorted (brute-force) association


def _nearest_matches(
    stamps_1: np.ndarray, stamps_2: np.ndarray, max_diff: float
) -> tuple[np.ndarray, np.ndarray]:
    """evo ``sync.matching_time_indices`` (stamps_2 already offset), vectorised with identical decisions."""
    n1, n2 = stamps_1.shape[0], stamps_2.shape[0]
    empty = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))
    if n1 == 0 or n2 == 0:
        return empty
    if not np.all(np.diff(stamps_2) >= 0):
        # evo's linear fallback: first index of the minimum absolute difference.
        best = np.empty(n1, dtype=np.int64)
        best_diff = np.empty(n1, dtype=np.float64)
        rows = max(1, _LINEAR_CHUNK // n2)
        for a in range(0, n1, rows):
            d = np.abs(stamps_2[None, :] - stamps_1[a : a + rows, None])
            k = np.argmin(d, axis=1)
            best[a : a + rows] = k
            best_diff[a : a + rows] = d[np.arange(k.shape[0]), k]
        keep = best_diff <= max_diff
        return np.nonzero(keep)[0].astype(np.int64), best[keep]

    in_range = ~((stamps_1 < stamps_2[0] - max_diff) | (stamps_1 > stamps_2[-1] + max_diff))
    k = np.searchsorted(stamps_2, stamps_1, side="right")
    k = np.minimum(k, n2 - 1)
    diff_ub = stamps_2[k] - stamps_1
    diff_lb = np.where(k > 0, stamps_1 - stamps_2[np.maximum(k - 1, 0)], np.inf)
    take_ub = (diff_ub <= max_diff) & (diff_ub < diff_lb)
    take_lb = ~take_ub & (diff_lb <= max_diff) & (diff_lb <= diff_ub)
    keep = in_range & (take_ub | take_lb)
    best = np.where(take_ub, k, k - 1)
    return np.nonzero(keep)[0].astype(np.int64), best[keep].astype(np.int64)


def associate_timestamps(
    t_ref: np.ndarray, t_est: np.ndarray, max_diff: float = 0.01, offset_est: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(idx_ref, idx_est)`` of matched poses, as ``evo.core.sync.associate_trajectories(ref, est)``.

    See the module docstring for the exact rule. Returns two int64 arrays of equal length (possibly 0).
    """
    t_ref = np.asarray(t_ref, dtype=np.float64).reshape(-1)
    t_est = np.asarray(t_est, dtype=np.float64).reshape(-1)
    if not (np.isfinite(max_diff) and max_diff >= 0):
        raise ValueError(f"associate_timestamps: max_diff must be a finite number >= 0, got {max_diff!r}")
    est_longer = t_est.shape[0] > t_ref.shape[0]  # evo: second_longer
    if est_longer:
        idx_ref, idx_est = _nearest_matches(t_ref, t_est + offset_est, max_diff)
    else:
        idx_est, idx_ref = _nearest_matches(t_est, t_ref - offset_est, max_diff)
    return idx_ref, idx_est


def _check_positions(p: np.ndarray, name: str) -> np.ndarray:
    p = np.asarray(p, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {p.shape}")
    return p


def _check_poses(T: np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"{name} must have shape (N, 4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name} contains NaN or inf")
    return T


def align_positions(positions_est: np.ndarray, positions_ref: np.ndarray, align: AlignMode = "sim3") -> Sim3:
    """The alignment ``T_ref_est`` of the estimate onto the reference (see module docstring)."""
    if align not in _ALIGN_MODES:
        raise ValueError(f"align must be one of {_ALIGN_MODES}, got {align!r}")
    est = _check_positions(positions_est, "positions_est")
    ref = _check_positions(positions_ref, "positions_ref")
    if est.shape != ref.shape:
        raise ValueError(f"positions_est {est.shape} and positions_ref {ref.shape} differ in shape")
    if align == "none":
        return Sim3.identity()
    return umeyama_sim3(est, ref, None, with_scale=(align == "sim3"))


def align_sim3(positions_est: np.ndarray, positions_ref: np.ndarray) -> Sim3:
    """Umeyama with scale, estimate onto reference (``evo traj_est.align(traj_ref, correct_scale=True)``)."""
    return align_positions(positions_est, positions_ref, "sim3")


def ate_rmse(positions_ref: np.ndarray, positions_est: np.ndarray, alignment: Sim3 | None = None) -> float:
    """``sqrt(mean_i ||A(p_est_i) - p_ref_i||^2)``, ``A`` = ``alignment`` (identity when ``None``).

    Pass the already aligned estimate with ``alignment=None``, or the raw one with its alignment.
    """
    ref = _check_positions(positions_ref, "positions_ref")
    est = _check_positions(positions_est, "positions_est")
    if est.shape != ref.shape or ref.shape[0] == 0:
        raise ValueError(f"ate_rmse needs two non-empty (N, 3) arrays of equal shape, got {ref.shape}, {est.shape}")
    if alignment is not None:
        est = alignment.apply(est)
    d = est - ref
    return float(np.sqrt(np.mean(np.einsum("ij,ij->i", d, d))))


def _relative(T_i: np.ndarray, T_j: np.ndarray) -> np.ndarray:
    """``T_i^-1 T_j`` for rigid (N, 4, 4) stacks (evo ``lie.relative_se3``)."""
    Ri_t = np.swapaxes(T_i[:, :3, :3], 1, 2)
    out = np.zeros_like(T_i)
    out[:, :3, :3] = Ri_t @ T_j[:, :3, :3]
    out[:, :3, 3] = np.einsum("nab,nb->na", Ri_t, T_j[:, :3, 3] - T_i[:, :3, 3])
    out[:, 3, 3] = 1.0
    return out


def rpe(
    poses_ref: np.ndarray,
    poses_est: np.ndarray,
    delta: int = 1,
    alignment: AlignMode | Sim3 = "sim3",
) -> tuple[float, float]:
    """``(trans_rmse, rot_rmse_deg)`` of evo's RPE over matched, equally long pose sequences.

    ``alignment``: ``"sim3"``/``"se3"``/``"none"`` (computed from the positions, as evo's ``-as``/``-a``) or
    an explicit :class:`Sim3` ``T_ref_est`` applied to the estimate first. Pairs ``(k delta, (k+1) delta)``.
    """
    ref = _check_poses(poses_ref, "poses_ref")
    est = _check_poses(poses_est, "poses_est")
    if ref.shape != est.shape:
        raise ValueError(f"poses_ref {ref.shape} and poses_est {est.shape} must have the same shape")
    if int(delta) != delta or delta < 1:
        raise ValueError(f"rpe: delta must be a positive integer (frames), got {delta!r}")
    delta = int(delta)
    if isinstance(alignment, str):
        alignment = align_positions(est[:, :3, 3], ref[:, :3, 3], alignment)  # type: ignore[arg-type]
    est = alignment.apply_to_pose(est)
    ids = np.arange(0, ref.shape[0], delta)
    if ids.shape[0] < 2:
        raise ValueError(f"rpe: {ref.shape[0]} poses give no pose pair at delta = {delta} frames")
    i, j = ids[:-1], ids[1:]
    E = _relative(_relative(ref[i], ref[j]), _relative(est[i], est[j]))
    trans = np.linalg.norm(E[:, :3, 3], axis=1)
    rot_deg = np.rad2deg(Rotation.from_matrix(E[:, :3, :3]).magnitude())
    return float(np.sqrt(np.mean(trans**2))), float(np.sqrt(np.mean(rot_deg**2)))


@dataclass(frozen=True, eq=False)
class PoseEvaluation:
    """Everything :func:`evaluate_poses` computed (``metrics`` is the :func:`pose_metrics` dict)."""

    idx_ref: np.ndarray  # (N,) indices into the reference of the matched pairs
    idx_est: np.ndarray  # (N,) indices into the estimate
    alignment: Sim3  # T_ref_est applied to the estimate
    positions_ref: np.ndarray  # (N, 3) matched reference positions
    positions_est_aligned: np.ndarray  # (N, 3) matched estimate positions after alignment
    metrics: dict


def evaluate_poses(
    t_ref: np.ndarray,
    poses_ref: np.ndarray,
    t_est: np.ndarray,
    poses_est: np.ndarray,
    align: AlignMode = "sim3",
    max_diff: float = 0.01,
    delta: int = 1,
    offset_est: float = 0.0,
) -> PoseEvaluation:
    """Associate, align and score (see the module docstring); also returns the matched, aligned positions."""
    if align not in _ALIGN_MODES:
        raise ValueError(f"align must be one of {_ALIGN_MODES}, got {align!r}")
    t_ref = np.asarray(t_ref, dtype=np.float64)
    t_est = np.asarray(t_est, dtype=np.float64)
    poses_ref = _check_poses(poses_ref, "poses_ref")
    poses_est = _check_poses(poses_est, "poses_est")
    if t_ref.shape != (poses_ref.shape[0],):
        raise ValueError(f"t_ref {t_ref.shape} does not match poses_ref {poses_ref.shape}")
    if t_est.shape != (poses_est.shape[0],):
        raise ValueError(f"t_est {t_est.shape} does not match poses_est {poses_est.shape}")
    idx_ref, idx_est = associate_timestamps(t_ref, t_est, max_diff=max_diff, offset_est=offset_est)
    n = int(idx_ref.shape[0])
    if n < 3:
        raise ValueError(
            f"only {n} of {min(len(t_ref), len(t_est))} poses match within max_diff = {max_diff} s "
            f"(reference {len(t_ref)} poses, estimate {len(t_est)}); need at least 3. Check that both "
            "trajectories use the same clock and unit (seconds), or raise max_diff"
        )
    ref = poses_ref[idx_ref]
    est = poses_est[idx_est]
    try:
        alignment = align_positions(est[:, :3, 3], ref[:, :3, 3], align)
    except ValueError as e:
        raise ValueError(f"cannot {align}-align the estimate onto the reference over {n} matched poses: {e}") from e
    est_aligned = alignment.apply_to_pose(est)
    p_ref = ref[:, :3, 3].copy()
    p_est = est_aligned[:, :3, 3].copy()
    ate = ate_rmse(p_ref, p_est)
    rpe_t, rpe_r = rpe(ref, est_aligned, delta=delta, alignment=Sim3.identity())
    metrics = {"ate": ate, "rpe_trans": rpe_t, "rpe_rot_deg": rpe_r, "matched": n, "scale": float(alignment.scale)}
    return PoseEvaluation(idx_ref, idx_est, alignment, p_ref, p_est, metrics)


def pose_metrics(
    t_ref: np.ndarray,
    poses_ref: np.ndarray,
    t_est: np.ndarray,
    poses_est: np.ndarray,
    align: AlignMode = "sim3",
    max_diff: float = 0.01,
    delta: int = 1,
) -> dict:
    """``{"ate", "rpe_trans", "rpe_rot_deg", "matched", "scale"}`` as evo (see the module docstring).

    ``t_*``: (N,) float seconds; ``poses_*``: (N, 4, 4) ``T_world_cam``. Raises ``ValueError`` if fewer than 3
    poses match or the matched positions are degenerate for the alignment.
    """
    return evaluate_poses(t_ref, poses_ref, t_est, poses_est, align=align, max_diff=max_diff, delta=delta).metrics
