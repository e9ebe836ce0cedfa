"""Bytes of a run directory's dense maps by kind: P_i(i) and C_i(i), the rows P_f(t) and C_f(t) for t != f.

    .venv/bin/python benchmarks/map_bytes.py RUN_DIR

Counts each map's MCAP chunk record in every ``predict/chunk-*/pointmaps.mcap`` (one chunk per map, so the
record is the map's compressed bytes on disk), and prints count, MB and MB per frame of the video per kind.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mcap.reader import make_reader  # noqa: E402

from stages.io.pointmaps import open_index  # noqa: E402


def map_bytes(run_dir: Path) -> dict[tuple[str, str], list[int]]:
    """(kind, "own" | "row") -> [count, bytes]."""
    out: dict[tuple[str, str], list[int]] = collections.defaultdict(lambda: [0, 0])
    for path in sorted(run_dir.glob("predict/chunk-*/pointmaps.mcap")):
        with open(path, "rb") as fh:
            index, _ = open_index(fh, path)
            fh.seek(0)
            chunks = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
        for kind, i, t, _lt, n in index:  # message n is in chunk n
            entry = out[(kind, "own" if i == t else "row")]
            entry[0] += 1
            entry[1] += chunks[n].chunk_length
    return dict(out)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("run_dir", type=Path)
    args = ap.parse_args()
    frames = json.loads((args.run_dir / "chunk/video/manifest.json").read_text())["extra"]["n_frames"]
    rows = map_bytes(args.run_dir)
    total = sum(b for _, b in rows.values())
    print(f"{args.run_dir}: {frames} frames")
    for (kind, which), (n, b) in sorted(rows.items()):
        name = ("P" if kind == "points" else "C") + ("_i(i)" if which == "own" else "_f(t), t != f")
        print(f"  {name:15s} {n:5d} maps "
              f"{b / 1e6:8.1f} MB {b / 1e6 / frames:6.3f} MB/frame")
    print(f"  all maps {total / 1e6:.1f} MB, {total / 1e6 / frames:.3f} MB/frame")
    return 0


if __name__ == "__main__":
    sys.exit(main())
