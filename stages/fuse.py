"""fuse: chain registered chunks into the world frame (the video's first camera) and write the outputs.

Outputs: per-frame camera poses T_world_cam (poses.parquet), chunk-to-world similarities
(chunk_to_world.parquet), and world.mcap with every frame's point map and confidence in the world frame plus
Foxglove channels (decimated coloured cloud, camera transforms, confidence image, calibration, source image).
Dense data streams one chunk at a time, so memory does not grow with the video length.
"""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np
from pydantic import Field

from pipeline.params import StageParams
from pipeline.stage import ArtifactSpec, Stage, StageContext
from schemas import foxglove as fx
from schemas import topics
from schemas.frames import CAMERA_FRAME, WORLD_FRAME
from schemas.mcap_io import McapArtifactWriter
from schemas.tables import make_table, pose_columns, write_table
from stages.geometry.fusion import chain_to_world, frame_owner
from stages.register import read_pair_sim3


class FuseParams(StageParams):
    frame_source: Literal["central", "earliest"] = "central"
    """Which chunk places a frame seen by two: the one whose centre is nearest, or the earliest."""
    preview_points: int = Field(3000, ge=1)
    """Points per frame in the Foxglove world cloud (a regular pixel grid)."""
    preview_min_confidence: float = Field(1.0, ge=0)
    """Preview points need at least this confidence (confidences are >= 1, V-DPM style)."""


class FuseStage(Stage):
    name = "fuse"
    version = "1"
    Params = FuseParams
    upstream = ("chunk", "predict", "register", "associate")
    unit_kind = "video"
    outputs = {"poses": ArtifactSpec("poses.parquet", "parquet", "T_world_cam per frame"),
               "chunk_to_world": ArtifactSpec("chunk_to_world.parquet", "parquet", "S_world_chunk per chunk"),
               "world": ArtifactSpec("world.mcap", "mcap", "world point maps, confidences, Foxglove preview")}

    def run(self, ctx: StageContext) -> dict:
        from stages.io.pointmaps import preview_indices, read_cameras, read_pointmaps
        from stages.io.source_log import SourceLog

        from stages.predict import chunk_ranges

        p: FuseParams = ctx.params
        times, frames, ranges = chunk_ranges(ctx)
        K_chunks = len(ranges)
        S_world = chain_to_world([read_pair_sim3(ctx.input("register", f"pair-{k:05d}", "pair.parquet"))
                                  for k in range(K_chunks - 1)])
        owner = frame_owner(ranges, len(times), p.frame_source)
        T_world_cam = np.zeros((len(times), 4, 4))
        log = SourceLog(ctx.source.path, ctx.source.image_topic, ctx.source.depth_topic,
                        ctx.source.calibration_topic)
        ctx.progress.start("fuse", K_chunks)
        with McapArtifactWriter(ctx.out / "world.mcap", provenance=ctx.provenance(self.name)) as w:
            for k in range(K_chunks):
                mine = np.flatnonzero(owner == k)
                unit = f"chunk-{k:05d}"
                cam_frames, _, T_chunk_cam, K = read_cameras(ctx.input("predict", unit, "cameras.parquet"))
                row = {int(f): j for j, f in enumerate(cam_frames)}
                maps = read_pointmaps(ctx.input("predict", unit, "pointmaps.mcap"), {(int(f), int(f)) for f in mine})
                src = {f.log_time_ns: f for f in log.read_frames(int(times[mine[0]]), int(times[mine[-1]]))}
                for f in mine:
                    j, lt = row[int(f)], int(times[f])
                    T_world_cam[f] = S_world[k].apply_to_pose(T_chunk_cam[j])
                    pts_chunk, conf = maps[(int(f), int(f))]
                    pts = S_world[k].apply(pts_chunk).astype(np.float32)
                    H, W = conf.shape
                    w.tensor(topics.WORLD_POINTS, pts, lt, frame=int(f), chunk=k)
                    w.tensor(topics.WORLD_CONFIDENCE, conf, lt, frame=int(f), chunk=k)
                    idx = preview_indices(H, W, p.preview_points)
                    idx = idx[conf.reshape(-1)[idx] >= p.preview_min_confidence]
                    rgb = src[lt].rgb if lt in src else np.full((H, W, 3), 200, np.uint8)
                    w.protobuf(topics.WORLD_CLOUD, fx.point_cloud(pts.reshape(-1, 3)[idx],
                                                                  rgb.reshape(-1, 3)[idx], WORLD_FRAME, lt), lt)
                    w.protobuf(topics.WORLD_CAMERA, fx.frame_transform(T_world_cam[f], WORLD_FRAME, CAMERA_FRAME,
                                                                       lt), lt)
                    w.protobuf(topics.WORLD_CONFIDENCE_IMAGE,
                               fx.raw_image(fx.confidence_preview(conf), "mono8", CAMERA_FRAME, lt), lt)
                    w.protobuf(topics.WORLD_CALIBRATION, fx.camera_calibration(K[j], W, H, CAMERA_FRAME, lt), lt)
                    ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
                    w.protobuf(topics.WORLD_IMAGE, fx.compressed_image(jpg.tobytes(), "jpeg", CAMERA_FRAME, lt), lt)
                ctx.progress.advance()
        ctx.progress.finish()
        write_table(ctx.out / "poses.parquet", make_table("poses", {
            "frame": frames, "log_time_ns": times, "chunk": owner, **pose_columns(T_world_cam)}))
        Ms = np.stack([S.as_matrix() for S in S_world])
        write_table(ctx.out / "chunk_to_world.parquet", make_table("chunk_to_world", {
            "chunk": np.arange(K_chunks), "scale": [S.scale for S in S_world],
            "quat_xyzw": np.stack([S.quat_xyzw for S in S_world]), "translation": Ms[:, :3, 3]}))
        return {"frames": int(len(times)), "chunks": K_chunks}
