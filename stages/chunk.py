"""chunk: split the video into K overlapping chunks of at most L frames (s_{k+1} = e_k - O + 1)."""

from __future__ import annotations

import numpy as np
from pydantic import Field, model_validator

from pipeline.errors import ConfigError, InputError
from pipeline.params import StageParams
from pipeline.stage import ArtifactSpec, Stage, StageContext
from schemas.tables import make_table, write_table


class ChunkParams(StageParams):
    length: int = Field(16, ge=2)
    """L: the most frames in one chunk (the predictor's window; memory grows with it)."""
    overlap: int = Field(4, ge=1)
    """O: frames shared by adjacent chunks; the registration evidence. Must be < length."""

    @model_validator(mode="after")
    def _overlap_below_length(self) -> "ChunkParams":
        if self.overlap >= self.length:
            raise ValueError(f"chunk.overlap ({self.overlap}) must be smaller than chunk.length ({self.length}); "
                             f"e.g. --set chunk.length=16 --set chunk.overlap=4")
        return self


def plan_chunks(n_frames: int, length: int, overlap: int) -> list[tuple[int, int]]:
    """Inclusive (start, end) frame ranges.

    Chunks start every L - O frames. When they do not reach the video's end, one more chunk does: anchored at
    the end with full length L if that overlaps the previous chunk by at most 2 O frames, otherwise starting
    at the regular stride and shorter than L (at least O + 1 frames), so the last overlap is always within
    O..2O and a short tail never re-predicts most of its neighbour. Videos of at most L frames are one chunk.
    """
    if length <= overlap:
        raise ConfigError(f"chunk.length ({length}) must exceed chunk.overlap ({overlap})")
    if n_frames < 2:
        raise InputError(f"the video has {n_frames} frame(s); longdpm needs at least 2 (check the image topic)")
    if n_frames <= length:
        return [(0, n_frames - 1)]
    stride = length - overlap
    starts = list(range(0, n_frames - length + 1, stride))
    ranges = [(s, s + length - 1) for s in starts]
    if ranges[-1][1] < n_frames - 1:
        prev_end = ranges[-1][1]
        anchored = n_frames - length
        start = anchored if prev_end - anchored + 1 <= 2 * overlap else starts[-1] + stride
        ranges.append((start, n_frames - 1))
    return ranges


class ChunkStage(Stage):
    name = "chunk"
    version = "2"
    Params = ChunkParams
    unit_kind = "video"
    outputs = {"frames": ArtifactSpec("frames.parquet", "parquet", "frame index -> log_time_ns"),
               "chunks": ArtifactSpec("chunks.parquet", "parquet", "chunk -> inclusive frame and time ranges")}

    def run(self, ctx: StageContext) -> dict:
        from stages.io.source_log import SourceLog

        log = SourceLog(ctx.source.path, ctx.source.image_topic, ctx.source.depth_topic,
                        ctx.source.calibration_topic)
        times = np.asarray(log.frame_times(), dtype=np.int64)
        if len(times) and np.any(np.diff(times) <= 0):
            raise InputError(f"{ctx.source.path}: image topic {ctx.source.image_topic} has repeated or unordered "
                             "log times; frames are identified by log time, so re-record or re-stamp the log")
        p: ChunkParams = ctx.params
        ranges = plan_chunks(len(times), p.length, p.overlap)
        write_table(ctx.out / "frames.parquet",
                    make_table("frames", {"frame": np.arange(len(times)), "log_time_ns": times}))
        s = np.array([r[0] for r in ranges])
        e = np.array([r[1] for r in ranges])
        write_table(ctx.out / "chunks.parquet", make_table("chunks", {
            "chunk": np.arange(len(ranges)), "start_frame": s, "end_frame": e,
            "start_log_time_ns": times[s], "end_log_time_ns": times[e]}))
        return {"n_frames": int(len(times)), "n_chunks": len(ranges)}
