"""Dense world-frame tracks of any frame's pixels, across chunk boundaries, from a committed run.

``DenseTracker(run_dir).track(f, length)`` places every pixel of frame f at each of the frames f..f+length-1 in
the world frame: inside a chunk by the chunk's own tracks P_f(t) (stored for every ``predict.track_every``-th
frame), across a junction by :func:`stages.geometry.continuation.continue_across` (through the junction's
associated tracklets where a pixel is near one, else by the 3D nearest neighbour at the junction frame), then
along the next chunk's reference row. With association enabled, the junction window is smoothed by the boundary
continuity of eq. 8 (:func:`stages.geometry.boundary.blend_boundary`); without it the handover is a hard switch.
The snippet starts in the chunk that contains f and reaches furthest, so a snippet crosses a boundary only when
no chunk holds it whole.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.store import RunStore
from schemas.tables import column, poses_from_columns, read_table
from stages.geometry.continuation import ENDED, continue_across, junction_frame


@dataclass
class Hop:
    """One junction crossing of a dense track."""

    chunk_b: int
    frame_h: int
    """The handover frame (middle of the overlap)."""
    source_b: int
    """Chunk b's reference frame: the continued pixels are pixels of this frame."""
    pixel: np.ndarray
    """(P,) pixel of ``source_b`` each original pixel continues as, -1 once ended."""
    how: np.ndarray
    """(P,) int8 BY_ASSOCIATION / BY_RULE / ENDED (ended earlier counts as ENDED)."""


@dataclass
class DenseTrack:
    start: int
    points_xyz_world: np.ndarray
    """(length, H, W, 3) float64; a pixel whose track ended holds its last position."""
    chunk: int
    """The chunk the snippet starts in."""
    hops: list[Hop] = field(default_factory=list)


class DenseTracker:
    """Reads one run's chunking, fused chunk-to-world transforms, matches and point maps (a few chunks cached)."""

    def __init__(self, run_dir: str | Path, cache_chunks: int = 3):
        from stages.associate import AssociateParams
        from stages.fuse import FuseParams
        from stages.io.transforms import read_sim3s
        from stages.io.chunks import read_chunking

        self.store = RunStore(run_dir)
        info = self.store.read_run_info()
        config = info["config"]
        self.track_every = int(config["predict"]["track_every"])
        self.assoc = AssociateParams(**config["associate"]).enabled
        fuse = FuseParams(**config["fuse"])
        self.seed_radius_rel, self.nn_radius_rel = fuse.handover_seed_radius_rel, fuse.handover_nn_radius_rel
        self.window, self.lambda_sm = fuse.boundary_window, fuse.lambda_sm
        self.times, _, self.ranges = read_chunking(self.store.output("chunk", "video", "frames.parquet"),
                                                   self.store.output("chunk", "video", "chunks.parquet"))
        self.S_world = read_sim3s(self.store.output("fuse", "video", "chunk_to_world.parquet"), "chunk_to_world")
        poses = read_table(self.store.output("fuse", "video", "poses.parquet"), "poses")
        self.cam_centre = poses_from_columns(poses)[:, :3, 3]
        self._cache: OrderedDict[int, dict] = OrderedDict()
        self._cache_chunks = cache_chunks
        self._matches: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    @property
    def n_frames(self) -> int:
        return len(self.times)

    def snippet_starts(self, length: int) -> list[int]:
        """Frames where snippets of ``length`` frames start: every ``track_every``-th frame that fits."""
        if self.track_every <= 0:
            raise InputError(f"{self.store.root}: predict.track_every is 0, so no dense tracks were stored; "
                             "rerun with --set predict.track_every=5")
        return [f for f in range(0, self.n_frames - length + 1, self.track_every)]

    def _maps(self, k: int) -> dict:
        from stages.io.pointmaps import read_pointmaps

        if k not in self._cache:
            s, e = self.ranges[k]
            rows = {s} | {f for f in range(s, e + 1) if self.track_every and f % self.track_every == 0}
            wanted = {(i, t) for i in rows for t in range(i, e + 1)}
            self._cache[k] = read_pointmaps(self.store.output("predict", f"chunk-{k:05d}", "pointmaps.mcap"), wanted)
            if len(self._cache) > self._cache_chunks:
                self._cache.popitem(last=False)
        self._cache.move_to_end(k)
        return self._cache[k]

    def _world(self, k: int, src: int, t: int) -> np.ndarray:
        """(P, 3) world positions at t of source frame src's pixels as chunk k tracks them."""
        maps = self._maps(k)
        if (src, t) not in maps:
            raise InputError(f"{self.store.root}: chunk {k} lacks the dense track P_{src}({t}); rerun predict "
                             f"(predict.track_every={self.track_every})")
        return self.S_world[k].apply(maps[(src, t)][0].reshape(-1, 3).astype(np.float64))

    def matched_seeds(self, pair: int) -> tuple[np.ndarray, np.ndarray]:
        """(pixel_a, pixel_b) of the junction's matches (empty when association is disabled)."""
        if pair not in self._matches:
            if not self.assoc:
                self._matches[pair] = (np.zeros(0, np.int64), np.zeros(0, np.int64))
            else:
                t = read_table(self.store.output("associate", f"pair-{pair:05d}", "matches.parquet"), "matches")
                self._matches[pair] = (column(t, "pixel_a").astype(np.int64), column(t, "pixel_b").astype(np.int64))
        return self._matches[pair]

    def start_chunk(self, f: int) -> int:
        holding = [k for k, (s, e) in enumerate(self.ranges) if s <= f <= e]
        return max(holding, key=lambda k: self.ranges[k][1])

    def track(self, f: int, length: int) -> DenseTrack:
        end = f + length - 1
        if end >= self.n_frames:
            raise ValueError(f"snippet {f}..{end} runs past the video's {self.n_frames} frames")
        k = self.start_chunk(f)
        H, W = self._maps(k)[(f, f)][0].shape[:2]
        P = H * W
        out = np.full((length, P, 3), np.nan)
        result = DenseTrack(start=f, points_xyz_world=out.reshape(length, H, W, 3), chunk=k)
        src, pix = f, np.arange(P)
        alive = np.ones(P, bool)
        t0, pending = f, None
        while True:
            s_k, e_k = self.ranges[k]
            b = k + 1
            stop = end if end <= e_k else junction_frame(self.ranges[k], self.ranges[b])
            for t in range(t0, stop + 1):
                out[t - f, alive] = self._world(k, src, t)[pix[alive]]
            # chunk k's own positions at the handover frame, taken before the previous junction's blend
            x_h = np.where(alive[:, None], out[stop - f], np.nan)
            if pending is not None:
                self._blend(out, f, *pending)
                pending = None
            if stop == end:
                break
            h, s_b = stop, self.ranges[b][0]
            pa, pb = self.matched_seeds(k)
            dense_b = self._world(b, s_b, h)
            depth = np.linalg.norm(x_h - self.cam_centre[h], axis=1)
            v, how = continue_across(x_h, self._world(k, s_k, h)[pa], dense_b[pb], dense_b,
                                     self.seed_radius_rel * depth, self.nn_radius_rel * depth)
            how[~alive] = ENDED
            ended = alive & (v < 0)
            out[h - f + 1:, ended] = x_h[ended]  # an ended track holds its last position
            alive &= v >= 0
            v = np.where(alive, v, 0)
            result.hops.append(Hop(chunk_b=b, frame_h=h, source_b=s_b, pixel=np.where(alive, v, -1), how=how))
            if self.assoc and self.window > 0 and alive.any():
                pending = (k, src, pix, b, s_b, v, alive.copy())
            k, src, pix, t0 = b, s_b, v, h + 1
        return result

    def _blend(self, out, f, k, src, pix, b, s_b, v, alive) -> None:
        """Eq. 8 over the window centred on junction (k, b), clipped to the overlap and the snippet."""
        from stages.geometry.boundary import blend_boundary, junction_weights

        end = f + len(out) - 1
        (lo_ov, hi_ov) = self.ranges[b][0], self.ranges[k][1]
        middle = (lo_ov + hi_ov) / 2.0
        h = junction_frame(self.ranges[k], self.ranges[b])
        lo = max(lo_ov, h - self.window // 2 + 1, f)
        hi = min(hi_ov, h + self.window // 2, end)
        if hi < lo:
            return
        win = list(range(lo, hi + 1))
        x_a = np.stack([self._world(k, src, t)[pix[alive]] for t in win], axis=1)
        x_b = np.stack([self._world(b, s_b, t)[v[alive]] for t in win], axis=1)
        before = out[lo - 1 - f, alive] if lo - 1 >= f else None
        after = out[hi + 1 - f, alive] if hi + 1 <= end else None
        alpha = junction_weights(np.array(win), middle, self.window)
        blended = blend_boundary(x_a, x_b, alpha, self.lambda_sm, before, after)
        for j, t in enumerate(win):
            out[t - f, alive] = blended[:, j]
