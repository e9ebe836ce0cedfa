"""The chunking every stage after ``chunk`` reads: frame log times and each chunk's inclusive frame range."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from schemas.tables import column, read_table


def read_chunking(frames_path: Path, chunks_path: Path) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int]]]:
    """frame log times (N,), frame indices (N,), and the inclusive frame range of every chunk."""
    frames = read_table(frames_path, "frames")
    chunks = read_table(chunks_path, "chunks")
    ranges = [(int(s), int(e)) for s, e in zip(column(chunks, "start_frame"), column(chunks, "end_frame"))]
    return column(frames, "log_time_ns").astype(np.int64), column(frames, "frame").astype(int), ranges


def chunk_ranges(ctx) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int]]]:
    """:func:`read_chunking` of a StageContext's committed chunk unit."""
    return read_chunking(ctx.input("chunk", "video", "frames.parquet"), ctx.input("chunk", "video", "chunks.parquet"))
