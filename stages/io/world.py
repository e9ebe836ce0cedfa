"""Dense world-frame point maps of a finished run, without a second dense copy on disk.

``world.mcap`` keeps what Foxglove shows (decimated clouds, cameras, images, confidence previews, tracks);
the dense map of frame f is predict's P_f(f) of the chunk fuse took the frame from (``poses.parquet``'s
``chunk`` column), mapped by that chunk's S_world_chunk.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.store import RunStore
from schemas.tables import column, read_table
from stages.io.pointmaps import read_pointmaps
from stages.io.transforms import read_sim3s


def world_points(run_dir: str | Path, frame: int) -> tuple[np.ndarray, np.ndarray]:
    """(points_xyz_world (H, W, 3) float32, confidence (H, W) float32) of video frame ``frame``."""
    store = RunStore(run_dir)
    poses = read_table(store.output("fuse", "video", "poses.parquet"), "poses")
    frames, chunks = column(poses, "frame").astype(int), column(poses, "chunk").astype(int)
    hit = np.flatnonzero(frames == frame)
    if not len(hit):
        raise InputError(f"{run_dir} has frames 0..{frames.max()}; frame {frame} does not exist")
    k = int(chunks[hit[0]])
    S_world_chunk = read_sim3s(store.output("fuse", "video", "chunk_to_world.parquet"), "chunk_to_world")[k]
    maps = read_pointmaps(store.output("predict", f"chunk-{k:05d}", "pointmaps.mcap"), {(frame, frame)})
    P, C = maps[(frame, frame)]
    return S_world_chunk.apply(P.astype(np.float32)), C
