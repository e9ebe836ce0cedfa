"""Chaining pairwise similarities into chunk-to-world transforms, and picking which chunk places each frame."""

from __future__ import annotations

import numpy as np

from stages.geometry.sim3 import Sim3


def chain_to_world(S_a_b: list[Sim3]) -> list[Sim3]:
    """S_world_chunk for every chunk: world = chunk 0's frame (the video's first camera)."""
    out = [Sim3.identity()]
    for S in S_a_b:
        out.append(out[-1].compose(S))
    return out


def frame_owner(ranges: list[tuple[int, int]], n_frames: int, rule: str) -> np.ndarray:
    """(N,) chunk index that places each frame.

    ``central``: the chunk whose window centre is nearest (predictors err most at chunk ends);
    ``earliest``: the first chunk containing the frame.
    """
    owner = np.full(n_frames, -1, dtype=np.int64)
    best = np.full(n_frames, np.inf)
    for k, (s, e) in enumerate(ranges):
        f = np.arange(s, e + 1)
        d = np.abs(f - (s + e) / 2.0) if rule == "central" else np.full(len(f), float(k))
        better = d < best[f]
        owner[f[better]] = k
        best[f[better]] = d[better]
    return owner
