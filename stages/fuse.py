"""fuse: chain the chunks into the world frame (the video's first camera), build global tracks, write outputs.

The chain uses each pair's S_a_b from associate's ``refinement.parquet`` (trajectory-refined where that was
accepted, else register's). Global tracks: every junction's one-to-one matches chain tracklets into global ids
(a chain keeps its first tracklet's id), a linked tracklet hands over at the junction frame with the boundary
continuity of eq. 8 over a short window, unmatched fragments keep their own id (``stages.geometry.continuation``).

Outputs: per-frame camera poses T_world_cam (poses.parquet), chunk-to-world similarities
(chunk_to_world.parquet), global 3D trajectories (tracks.parquet, sorted by track id), and world.mcap with the
Foxglove channels (decimated coloured cloud per frame, camera transforms, confidence image, calibration, source
image, trajectories and the camera path as line strips, a decimated static map); dense world points come from
predict's maps and chunk_to_world (``stages.io.world.world_points``). The per-frame previews reuse what predict
made: its preview cloud mapped to the world (unless ``preview_points`` or ``preview_min_confidence`` ask for
another grid: those pixels of P_i(i) are decoded), its confidence preview, and the source's own JPEG (other
images are encoded). Dense data streams one chunk at a time: a helper thread reads the next two ahead, and the
reference row is reduced on the decode threads as it is decoded (to the seeds' tracks and the static map's
candidates), two chunks' rows at a time, one per decode thread. In memory at most: three chunks' reductions and
previews (with the source frames' JPEGs and a decoded reference image each), two chunks' compressed reference
rows and preview records, and each decode thread's reused row buffers.
The track samples spill to disk and are sorted one id bucket at a time (``stages.io.tracks``): memory flat in
video length.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import Literal

import cv2
import numpy as np
from pydantic import Field

from pipeline.errors import ArtifactError
from pipeline.params import StageParams
from pipeline.stage import ArtifactSpec, Stage, StageContext
from schemas import foxglove as fx
from schemas import topics
from schemas.frames import CAMERA_FRAME, WORLD_FRAME
from schemas.mcap_io import McapArtifactWriter
from schemas.tables import column, make_table, pose_columns, read_table, write_table
from stages.associate import local_track_id
from stages.geometry.continuation import TrackAssembler
from stages.geometry.fusion import StaticCandidates, chain_to_world, frame_owner, static_candidates
from stages.geometry.vectors import all3
from stages.io.transforms import read_sim3s


class FuseParams(StageParams):
    frame_source: Literal["central", "earliest"] = "central"
    """Which chunk places a frame seen by two: the one whose centre is nearest, or the earliest."""
    preview_points: int | None = Field(None, ge=1)
    """Points per frame in the Foxglove world cloud (a regular pixel grid); None: predict's preview grid
    (``predict.preview_points``), taken from its preview cloud without decoding a map."""
    preview_min_confidence: float = Field(0.0, ge=0)
    """Preview points need at least this confidence (confidences are >= 1, V-DPM style); 0 keeps every point.
    Above 0, fuse decodes the grid's pixels of P_i(i) and C_i(i) (predict's grid unless ``preview_points``) and
    colours them from the source image, instead of reusing predict's preview cloud."""
    boundary_window: int = Field(4, ge=0)
    """B: frames around each junction where linked tracks are re-solved for continuity (eq. 8); 0 = hard switch."""
    lambda_sm: float = Field(1.0, ge=0)
    """Smoothness weight of eq. 8 against the two chunks' positions."""
    handover_seed_radius_rel: float = Field(0.05, gt=0)
    """Dense tracks crossing a junction use a match within this fraction of the point's depth (continuation)."""
    handover_nn_radius_rel: float = Field(0.1, gt=0)
    """A crossing dense track ends when no pixel of the next chunk lies within this fraction of its depth."""
    track_preview: int = Field(400, ge=0)
    """Most trajectories drawn in world.mcap (the longest); tracks.parquet keeps all."""
    static_map_points: int = Field(200_000, ge=0)
    """Most points of the accumulated static map in world.mcap (voxel-decimated)."""


class FuseStage(Stage):
    name = "fuse"
    version = "6"
    Params = FuseParams
    upstream = ("chunk", "predict", "register", "associate")
    unit_kind = "video"
    outputs = {"poses": ArtifactSpec("poses.parquet", "parquet", "T_world_cam per frame"),
               "chunk_to_world": ArtifactSpec("chunk_to_world.parquet", "parquet", "S_world_chunk per chunk"),
               "tracks": ArtifactSpec("tracks.parquet", "parquet", "global 3D trajectories"),
               "world": ArtifactSpec("world.mcap", "mcap", "Foxglove view: clouds, cameras, images, tracks")}

    def run(self, ctx: StageContext) -> dict:
        from stages.io.pointmaps import DECODE_THREADS, preview_indices, read_cameras, read_own_previews, read_rows
        from stages.io.source_log import SourceLog
        from stages.io.tracks import TrackSpill

        from stages.io.chunks import chunk_ranges

        p: FuseParams = ctx.params
        times, frames, ranges = chunk_ranges(ctx)
        K_chunks = len(ranges)
        S_world = chain_to_world([read_sim3s(ctx.input("associate", f"pair-{k:05d}", "refinement.parquet"),
                                             "refinement")[0] for k in range(K_chunks - 1)])
        seeds, links, ids = self._seed_graph(ctx, K_chunks)
        tracks = TrackAssembler(ranges, p.boundary_window, p.lambda_sm)
        # samples go to disk as they are assembled (removed before the unit commits): memory flat in video length
        spill = TrackSpill(ctx.out / ".track-spill", ids, [e - s + 1 for s, e in ranges])
        static_map = VoxelMap(p.static_map_points)
        owner = frame_owner(ranges, len(times), p.frame_source)
        T_world_cam = np.zeros((len(times), 4, 4))
        log = SourceLog(ctx.source.path, ctx.source.image_topic, ctx.source.depth_topic,
                        ctx.source.calibration_topic)
        ctx.progress.start("fuse", K_chunks)

        # the world cloud is predict's preview cloud mapped to the world, unless it is another grid or filtered
        n_preview = p.preview_points
        if n_preview is None and p.preview_min_confidence > 0:
            n_preview = int(ctx.store.manifest("predict", "chunk-00000").params["preview_points"])
        grid = None if n_preview is None else (lambda h, w: preview_indices(h, w, n_preview))

        def start(k: int, static: bool, pool: ThreadPoolExecutor) -> tuple:
            """Queue chunk k's decoding on ``pool``: the reference row reduced to the seeds' tracks (and its
            static-map candidates when ``static``), each owned frame's preview (read here, decoded there)."""
            mine = [int(f) for f in np.flatnonzero(owner == k)]
            unit = f"chunk-{k:05d}"
            s_k, e_k = ranges[k]
            S, nodes = S_world[k], seeds[k]

            def reduce(row: dict, i: int) -> dict:
                ref = [row[t] for t in range(s_k, e_k + 1)]
                return {"pos": np.stack([S.apply(P.reshape(-1, 3)[nodes]) for P, _ in ref], axis=1),
                        "conf": np.stack([C.reshape(-1)[nodes] for _, C in ref], axis=1),
                        "static": static_candidates(S, ref, STATIC_REL) if static else None,
                        "shape": ref[0][0].shape[:2]}

            maps = ctx.input("predict", unit, "pointmaps.mcap")
            pending = read_rows(maps, {s_k: list(range(s_k, e_k + 1))}, reduce, pool)[s_k]
            # Only the previews are mapped: dense world points come from stages.io.world.world_points.
            return k, static, mine, pending, read_own_previews(maps, mine, pool, grid)

        def finish(queued: tuple) -> tuple:
            """Chunk k's cameras, reduced reference row and, per owned frame, its preview cloud in the world
            frame, the confidence preview predict made of it and its source image as JPEG."""
            k, static, mine, pending, own = queued
            s_k, S = ranges[k][0], S_world[k]
            cam_frames, _, T_chunk_cam, K = read_cameras(ctx.input("predict", f"chunk-{k:05d}", "cameras.parquet"))
            # from s_k, not the first owned frame: the static map takes the reference frame's colours
            images = {im.log_time_ns: im for im in log.read_images(int(times[s_k]), int(times[mine[-1]]))}
            ref = pending.result()
            H, W = ref["shape"]
            reference = images.get(int(times[s_k])) if static else None
            ref["static_rgb"] = None if reference is None else reference.rgb()
            clouds, jpegs = {}, {}
            for f in mine:
                pv, im = own[f].result(), images.get(int(times[f]))
                # decoded only where needed: a grid of fuse's own, or an image that is not a JPEG
                pixels = None if im is None or (pv.pixels is None and im.jpeg is not None) else im.rgb()
                rgb = pv.rgb  # predict's preview cloud is coloured
                if pv.pixels is not None:
                    keep = pv.confidence >= p.preview_min_confidence
                    pv.points_xyz_chunk = pv.points_xyz_chunk[keep]
                    rgb = None if pixels is None else pixels.reshape(-1, 3)[pv.pixels[keep]]
                n = len(pv.points_xyz_chunk)
                clouds[f] = (S.apply(pv.points_xyz_chunk).astype(np.float32),
                             np.full((n, 3), 200, np.uint8) if rgb is None else rgb, pv.confidence_image)
                # the source's own JPEG as it is; other images (or none: grey) encoded
                jpegs[f] = im.jpeg if im is not None and im.jpeg is not None else _jpeg(
                    pixels if pixels is not None else np.full((H, W, 3), 200, np.uint8))
            return mine, cam_frames, T_chunk_cam, K, ref, clouds, jpegs

        with McapArtifactWriter(ctx.out / "world.mcap", provenance=ctx.provenance(self.name)) as w, \
                ThreadPoolExecutor(1) as reader, ThreadPoolExecutor(DECODE_THREADS) as pool:
            # The reader thread queues chunk k + 2's decoding and finishes chunk k + 1 while chunk k is fused:
            # the decode threads work on two chunks' reference rows, one each (see the module docstring for
            # what is in memory).
            started = {k: reader.submit(start, k, not static_map.full, pool) for k in range(min(2, K_chunks))}
            ahead = reader.submit(lambda f=started.pop(0): finish(f.result()))
            for k in range(K_chunks):
                mine, cam_frames, T_chunk_cam, K, ref, clouds, jpegs = ahead.result()
                # whether chunk k + 2 needs static candidates is decided before chunk k is merged: candidates
                # computed for a map that is full by then are not used, so the outcome is deterministic
                if k + 2 < K_chunks:
                    started[k + 2] = reader.submit(start, k + 2, not static_map.full, pool)
                if k + 1 < K_chunks:
                    ahead = reader.submit(lambda f=started.pop(k + 1): finish(f.result()))
                row = {int(f): j for j, f in enumerate(cam_frames)}
                for done in tracks.add(k, ids[k], ref["pos"], ref["conf"],
                                       links[k - 1] if k else (np.zeros(0, int),) * 2):
                    spill.add(done)
                if ref["static"] is not None:
                    static_map.add(ref["static"], ref["static_rgb"])
                H, W = ref["shape"]
                for f in mine:
                    j, lt = row[f], int(times[f])
                    T_world_cam[f] = S_world[k].apply_to_pose(T_chunk_cam[j])
                    pts, rgb, conf_image = clouds[f]
                    w.protobuf(topics.WORLD_CLOUD, fx.point_cloud(pts, rgb, WORLD_FRAME, lt), lt)
                    w.protobuf(topics.WORLD_CAMERA, fx.frame_transform(T_world_cam[f], WORLD_FRAME, CAMERA_FRAME,
                                                                       lt), lt)
                    w.protobuf(topics.WORLD_CONFIDENCE_IMAGE, conf_image, lt)
                    w.protobuf(topics.WORLD_CALIBRATION, fx.camera_calibration(K[j], W, H, CAMERA_FRAME, lt), lt)
                    w.protobuf(topics.WORLD_IMAGE, fx.compressed_image(jpegs[f], "jpeg", CAMERA_FRAME, lt), lt)
                ctx.progress.advance()
            for done in tracks.finish():
                spill.add(done)
            n_tracks, longest = spill.write(ctx.out / "tracks.parquet", times, p.track_preview)
            self._write_scene(w, longest, T_world_cam, static_map, int(times[0]))
        ctx.progress.finish()
        write_table(ctx.out / "poses.parquet", make_table("poses", {
            "frame": frames, "log_time_ns": times, "chunk": owner, **pose_columns(T_world_cam)}))
        Ms = np.stack([S.as_matrix() for S in S_world])
        write_table(ctx.out / "chunk_to_world.parquet", make_table("chunk_to_world", {
            "chunk": np.arange(K_chunks), "scale": [S.scale for S in S_world],
            "quat_xyzw": np.stack([S.quat_xyzw for S in S_world]), "translation": Ms[:, :3, 3]}))
        return {"frames": int(len(times)), "chunks": K_chunks, "tracks": int(n_tracks),
                "links": int(sum(len(a) for a, _ in links))}

    def _seed_graph(self, ctx: StageContext, K: int):
        """Per chunk: seed pixels (its reference frame's), their global ids, and per junction the matched rows."""
        from stages.geometry.continuation import chain_track_ids

        per_chunk: list[list[np.ndarray]] = [[] for _ in range(K)]
        matches = []
        for k in range(K - 1):
            sd = read_table(ctx.input("associate", f"pair-{k:05d}", "seeds.parquet"), "seeds")
            chunk, pixel = column(sd, "chunk").astype(int), column(sd, "pixel").astype(np.int64)
            track = column(sd, "track").astype(bool)
            for c in (k, k + 1):
                per_chunk[c].append(pixel[(chunk == c) & track])
            m = read_table(ctx.input("associate", f"pair-{k:05d}", "matches.parquet"), "matches")
            matches.append((column(m, "pixel_a").astype(np.int64), column(m, "pixel_b").astype(np.int64)))
        # A chunk's seeds are the union of its tracked seeds in both of its pairs (sorted, for searchsorted below).
        seeds = [np.unique(np.concatenate(s)) if s else np.zeros(0, np.int64) for s in per_chunk]
        links = [(np.searchsorted(seeds[k], a), np.searchsorted(seeds[k + 1], b)) for k, (a, b) in enumerate(matches)]
        try:
            ids = chain_track_ids([local_track_id(k, seeds[k]) for k in range(K)], links)
        except ValueError as e:
            raise ArtifactError(f"associate's matches.parquet: {e}; rerun `longdpm run` to recompute associate") from e
        return seeds, links, ids

    def _write_scene(self, w, longest: list[tuple[int, np.ndarray]], T_world_cam: np.ndarray,
                     static_map: "VoxelMap", lt0: int) -> None:
        """Trajectories (``longest``: (track_id, xyz (T, 3)), longest first) and the camera path as line strips,
        the static map cloud."""
        strips = [xyz for _, xyz in longest if len(xyz) >= 2]
        keep = [t for t, xyz in longest if len(xyz) >= 2]
        w.protobuf(topics.WORLD_TRACKS, fx.line_strips(strips, [f"track-{t}" for t in keep],
                                                       [fx.id_colour(t) for t in keep], WORLD_FRAME, lt0), lt0)
        w.protobuf(topics.WORLD_CAMERA_PATH, fx.line_strips([T_world_cam[:, :3, 3]], ["camera"], [(1.0, 1.0, 1.0)],
                                                            WORLD_FRAME, lt0, 3.0), lt0)
        pts, rgb = static_map.points()
        w.protobuf(topics.WORLD_STATIC_MAP, fx.point_cloud(pts, rgb, WORLD_FRAME, lt0), lt0)


def _jpeg(rgb: np.ndarray) -> bytes:
    """(H, W, 3) uint8 RGB as a quality-90 JPEG."""
    ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
    return jpg.tobytes()


STATIC_REL = 0.01
"""A reference pixel joins the static map when its track moves less than this fraction of its depth over the
chunk."""
VOXEL_REL = 0.01
"""The static map's voxel side: this fraction of the first chunk's median static depth in the world frame."""


class VoxelMap:
    """Accumulated static points of every chunk's reference frame, one point per voxel, at most ``limit``."""

    def __init__(self, limit: int):
        self.limit, self.voxel = limit, None
        self._seen = np.zeros(0, np.int64)                   # occupied voxel keys (packed, see _pack), sorted
        self._pts: list[np.ndarray] = []                     # per chunk, gathered (not views of its arrays)
        self._rgb: list[np.ndarray] = []

    @property
    def full(self) -> bool:
        return self.limit == 0 or len(self._seen) >= self.limit

    def add(self, candidates: StaticCandidates, rgb: np.ndarray | None) -> None:
        """Merge one chunk's candidates (chunks in order: the first point of a voxel stays); ``rgb`` (H, W, 3)
        uint8 is the chunk's reference source image (colours; None: grey)."""
        if self.full:
            return
        world = candidates.points_xyz_world
        if self.voxel is None:
            self.voxel = (VOXEL_REL * float(np.median(candidates.depth_world))
                          if len(world) else 1.0)
        rgb = (rgb.reshape(-1, 3)[candidates.pixel] if rgb is not None
               else np.full((len(world), 3), 200, np.uint8))
        keys = np.floor(world / self.voxel)
        inside = all3(np.abs(keys) < self._HALF)
        world, rgb = world[inside], rgb[inside]
        uniq, first = np.unique(self._pack(keys[inside].astype(np.int64)), return_index=True)
        at = np.searchsorted(self._seen, uniq)  # both sorted: a merge, not np.isin's and np.union1d's sorts
        seen = np.zeros(len(uniq), bool)
        inner = at < len(self._seen)
        seen[inner] = self._seen[at[inner]] == uniq[inner]
        new = np.flatnonzero(~seen)[:self.limit - len(self._seen)]
        self._pts.append(world[first[new]])  # in key order
        self._rgb.append(rgb[first[new]])
        self._seen = np.insert(self._seen, at[new], uniq[new])

    _HALF = 1 << 20
    """Voxel keys span +-2**20 voxels per axis (10**4 times the first chunk's median depth); points beyond are
    left out of the map."""

    @classmethod
    def _pack(cls, keys: np.ndarray) -> np.ndarray:
        """(N, 3) int64 voxel keys -> (N,) int64, ordered as the rows are lexicographically (a 1-D unique is
        several times faster than a row-wise one)."""
        k = keys + cls._HALF
        return (k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]

    def points(self) -> tuple[np.ndarray, np.ndarray]:
        if not len(self._seen):
            return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
        return np.concatenate(self._pts), np.concatenate(self._rgb).astype(np.uint8)
