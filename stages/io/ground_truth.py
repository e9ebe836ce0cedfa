"""Reading the ground truth (``/gt/...`` topics) of synthetic and imported logs.

Reads go through the MCAP summary and chunk index (:func:`schemas.mcap_io.iter_decoded` with a time range), so a
window of frames costs only the chunks that hold it, never a rescan of the whole file.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import InputError
from schemas import topics
from schemas.geometry_np import quat_xyzw_to_matrix
from schemas.mcap_io import iter_decoded, open_reader

FRAME_TOPICS = (topics.GT_CAMERA_POSE, topics.GT_CALIBRATION, topics.GT_DEPTH, topics.GT_OBJECT_ID,
                topics.GT_REST_XYZ, topics.GT_OBJECTS)
_RAW_DTYPES = {"32FC1": np.dtype("<f4"), "16UC1": np.dtype("<u2"), "mono8": np.dtype("u1")}


@dataclass(frozen=True)
class GtFrame:
    """Ground truth of one frame.

    T_world_cam: (4, 4) float64 camera-to-world (OpenCV optical). K: (3, 3) float64. depth_m: (H, W) float32
    camera z in metres. object_id: (H, W) uint16. rest_xyz: (H, W, 3) float32 hit point in its object's rest frame.
    world_from_rest: object id -> (3, 4) float64 affine at this frame's time. dynamic_ids: ids of moving objects.
    """

    log_time_ns: int
    T_world_cam: np.ndarray
    K: np.ndarray
    depth_m: np.ndarray
    object_id: np.ndarray
    rest_xyz: np.ndarray
    world_from_rest: dict[int, np.ndarray]
    dynamic_ids: frozenset[int]


def _gt_topics(path: str | Path) -> set[str]:
    """Topics under ``/gt/`` listed in the MCAP summary."""
    try:
        with open(path, "rb") as fh:
            summary = open_reader(fh).get_summary()
    except FileNotFoundError:
        raise InputError(f"{path}: no such file; pass the path of an MCAP log") from None
    except Exception as exc:  # mcap raises several types for non-MCAP or truncated files
        raise InputError(f"{path}: not a readable MCAP ({exc}); pass a complete MCAP log") from None
    if summary is None:
        raise InputError(f"{path}: MCAP has no summary (truncated?); re-record or run `mcap recover` on it")
    return {ch.topic for ch in summary.channels.values() if ch.topic.startswith(topics.GT_PREFIX)}


def has_ground_truth(path: str | Path) -> bool:
    """True when the MCAP's summary lists ground-truth camera poses. Raises InputError for an unreadable file."""
    return topics.GT_CAMERA_POSE in _gt_topics(path)


def has_scene_ground_truth(path: str | Path) -> bool:
    """True when the log has the full per-pixel scene ground truth of `longdpm synth` (what `oracle` needs)."""
    return set(FRAME_TOPICS) <= _gt_topics(path)


def _require(path: str | Path, needed: tuple[str, ...]) -> None:
    present = _gt_topics(path)
    if not present:
        raise InputError(f"{path} has no ground truth (/gt/ topics); use a log from `longdpm synth` or an importer")
    missing = [t for t in needed if t not in present]
    if missing:
        raise InputError(f"{path} lacks ground-truth topics {missing}; re-create it with `longdpm synth`")


def _pose(msg) -> np.ndarray:
    T = np.eye(4)
    r, p = msg.rotation, msg.translation
    T[:3, :3] = quat_xyzw_to_matrix([r.x, r.y, r.z, r.w])
    T[:3, 3] = p.x, p.y, p.z
    return T


def _raw_image(msg) -> np.ndarray:
    dtype = _RAW_DTYPES.get(msg.encoding)
    if dtype is None:
        raise InputError(f"ground-truth image has encoding {msg.encoding!r}; expected one of {sorted(_RAW_DTYPES)}")
    rows = np.frombuffer(msg.data, dtype=np.uint8).reshape(msg.height, msg.step)
    return rows[:, : msg.width * dtype.itemsize].copy().view(dtype).reshape(msg.height, msg.width)


def _frame(path: str | Path, log_time_ns: int, parts: dict[str, Any]) -> GtFrame:
    missing = [t for t in FRAME_TOPICS if t not in parts]
    if missing:
        raise InputError(f"{path}: ground truth at log time {log_time_ns} lacks {missing}; the log is incomplete")
    rest, _header = parts[topics.GT_REST_XYZ]
    objects = parts[topics.GT_OBJECTS]["objects"]
    return GtFrame(
        log_time_ns=int(log_time_ns),
        T_world_cam=_pose(parts[topics.GT_CAMERA_POSE]),
        K=np.array(parts[topics.GT_CALIBRATION].K, dtype=np.float64).reshape(3, 3),
        depth_m=_raw_image(parts[topics.GT_DEPTH]),
        object_id=_raw_image(parts[topics.GT_OBJECT_ID]),
        rest_xyz=np.array(rest, dtype=np.float32),
        world_from_rest={int(o["id"]): np.array(o["world_from_rest"], dtype=np.float64) for o in objects},
        dynamic_ids=frozenset(int(o["id"]) for o in objects if o["dynamic"]),
    )


def read_gt_frames(path: str | Path, start_ns: int, end_ns: int) -> list[GtFrame]:
    """Ground-truth frames with ``start_ns <= log_time_ns <= end_ns``, sorted by time (index-backed read)."""
    _require(path, FRAME_TOPICS)
    parts: dict[int, dict[str, Any]] = {}
    for topic, t_ns, decoded in iter_decoded(path, list(FRAME_TOPICS), int(start_ns), int(end_ns)):
        parts.setdefault(int(t_ns), {})[topic] = decoded
    return [_frame(path, t, parts[t]) for t in sorted(parts)]


def read_gt_poses(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """All ground-truth camera poses: (N,) int64 log_time_ns and (N, 4, 4) float64 T_world_cam, sorted by time."""
    _require(path, (topics.GT_CAMERA_POSE,))
    times, poses = [], []
    for _topic, t_ns, msg in iter_decoded(path, [topics.GT_CAMERA_POSE]):
        times.append(int(t_ns))
        poses.append(_pose(msg))
    return np.array(times, dtype=np.int64), np.array(poses, dtype=np.float64).reshape(-1, 4, 4)
