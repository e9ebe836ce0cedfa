"""Read and write the predict stage's dense output (``pointmaps.mcap``) and camera table."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from schemas import foxglove as fx
from schemas import topics
from schemas.frames import CAMERA_FRAME, chunk_frame
from schemas.mcap_io import McapArtifactWriter, iter_decoded
from schemas.tables import column, make_table, pose_columns, poses_from_columns, read_table, write_table
from stages.predictors.base import ChunkInput, ChunkPrediction


def preview_indices(h: int, w: int, max_points: int) -> np.ndarray:
    """Flat pixel indices of a regular grid with at most ``max_points`` pixels (Foxglove previews)."""
    step = max(1, int(np.ceil(np.sqrt(h * w / max(max_points, 1)))))
    yy, xx = np.mgrid[0:h:step, 0:w:step]
    return (yy * w + xx).ravel()


def write_prediction(path: Path, table_path: Path, chunk: ChunkInput, pred: ChunkPrediction,
                     pairs: list[tuple[int, int]], provenance: dict, preview_points: int = 4000) -> None:
    """Dense P_i(t) / C_i(t) for ``pairs`` plus Foxglove previews of every frame at its own time."""
    pos = {int(f): j for j, f in enumerate(chunk.frames)}
    H, W = chunk.shape_hw
    frame_id = chunk_frame(chunk.chunk)
    idx = preview_indices(H, W, preview_points)
    with McapArtifactWriter(path, provenance=provenance) as w:
        for i, t in pairs:
            lt = int(chunk.log_time_ns[pos[t]])
            w.tensor(topics.PRED_POINTS, pred.points[(i, t)], lt, source_frame=i, target_frame=t)
            w.tensor(topics.PRED_CONFIDENCE, pred.confidence[(i, t)], lt, source_frame=i, target_frame=t)
            if i != t:
                continue
            j = pos[i]
            pts = pred.points[(i, t)].reshape(-1, 3)[idx]
            rgb = chunk.rgb[j].reshape(-1, 3)[idx]
            w.protobuf(topics.PRED_CLOUD, fx.point_cloud(pts, rgb, frame_id, lt), lt)
            w.protobuf(topics.PRED_CAMERA, fx.frame_transform(pred.T_chunk_cam[j], frame_id, CAMERA_FRAME, lt), lt)
            w.protobuf(topics.PRED_CONFIDENCE_IMAGE,
                       fx.raw_image(fx.confidence_preview(pred.confidence[(i, t)]), "mono8", CAMERA_FRAME, lt), lt)
            w.protobuf(topics.PRED_CALIBRATION, fx.camera_calibration(pred.K[j], W, H, CAMERA_FRAME, lt), lt)
    write_table(table_path, make_table("cameras", {
        "frame": chunk.frames, "log_time_ns": chunk.log_time_ns, **pose_columns(pred.T_chunk_cam),
        "K": pred.K.reshape(-1, 9)}, frame=frame_id))


def read_pointmaps(path: Path, pairs: set[tuple[int, int]] | None = None,
                   start_ns: int | None = None, end_ns: int | None = None
                   ) -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]:
    """(source, target) -> (points (H, W, 3) float32, confidence (H, W) float32), optionally filtered.

    ``start_ns``/``end_ns`` restrict by target log time through the MCAP index.
    """
    pts: dict[tuple[int, int], np.ndarray] = {}
    conf: dict[tuple[int, int], np.ndarray] = {}
    for topic, _lt, (arr, header) in iter_decoded(path, [topics.PRED_POINTS, topics.PRED_CONFIDENCE],
                                                  start_ns, end_ns):
        key = (int(header["source_frame"]), int(header["target_frame"]))
        if pairs is not None and key not in pairs:
            continue
        (pts if topic == topics.PRED_POINTS else conf)[key] = arr
    return {k: (pts[k], conf[k]) for k in pts if k in conf}


def read_cameras(table_path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """frames (S,), log_time_ns (S,), T_chunk_cam (S, 4, 4), K (S, 3, 3)."""
    t = read_table(table_path, "cameras")
    return (column(t, "frame").astype(int), column(t, "log_time_ns").astype(np.int64), poses_from_columns(t),
            column(t, "K").reshape(-1, 3, 3))
