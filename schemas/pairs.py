"""Which (source frame i, target time t) point maps P_i(t) the predict stage materialises per chunk.

V-DPM predicts all S x S maps of a chunk; downstream needs only these, so only these are stored:

1. every frame at its own time, (i, i): the frame's point map, used by fuse and by base-window scale;
2. every (tau, t) with tau, t both inside the overlap with the previous chunk and inside the overlap with the
   next chunk: static anchors need the same physical point at several times (rigidity test, eq. 1) and the
   per-frame maps of the shared frames in both chunks (eq. 2);
3. the reference row (s_k, t) for every t in the chunk: the chunk-local dense tracks of the reference frame's
   pixels, which association links across boundaries and fusion continues into the next chunk;
4. every ``track_every``-th video frame f in the chunk (f % track_every == 0), the row (f, t) for t = f..e_k:
   the dense tracks of the frames where the 10-frame tracking snippets start (tracked forward to the chunk's end,
   then continued across the boundary through the next chunk's reference row).

Frame numbers are global video frame indices.
"""

from __future__ import annotations


def overlap(a: tuple[int, int], b: tuple[int, int]) -> tuple[int, int] | None:
    """Inclusive frame range shared by two inclusive ranges, or None."""
    lo, hi = max(a[0], b[0]), min(a[1], b[1])
    return (lo, hi) if lo <= hi else None


def required_pairs(chunk: tuple[int, int], prev_chunk: tuple[int, int] | None,
                   next_chunk: tuple[int, int] | None, track_every: int = 0) -> list[tuple[int, int]]:
    """Sorted (source, target) pairs for the chunk with inclusive range ``chunk``; ``track_every`` 0: no rows 4."""
    s, e = chunk
    pairs = {(i, i) for i in range(s, e + 1)}
    pairs |= {(s, t) for t in range(s, e + 1)}
    if track_every > 0:
        pairs |= {(f, t) for f in range(s, e + 1) if f % track_every == 0 for t in range(f, e + 1)}
    for other in (prev_chunk, next_chunk):
        ov = overlap(chunk, other) if other is not None else None
        if ov is not None:
            pairs |= {(tau, t) for tau in range(ov[0], ov[1] + 1) for t in range(ov[0], ov[1] + 1)}
    return sorted(pairs)
