"""Batch scaling: N synthetic videos through ``longdpm batch`` with 1 and 2 local Dask workers.

    .venv/bin/python benchmarks/bench_batch.py --out /tmp/bench-batch [--videos 8 --frames 240 --repeats 3]

Reports (medians over repeats, each repeat a fresh store, configurations interleaved so machine noise hits both):
wall time per worker count and the speedup; the same videos run one after another in one process (``longdpm
run``'s path) as the no-Dask reference, whose difference to one worker is Dask's cost per task (cluster start,
scheduling, pickling); peak RSS per worker; and the share of CPU-stage unit time (register, associate, fuse)
that ran while another video's predict unit was running.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.params import Runtime  # noqa: E402
from stages.synth.writer import synthesize  # noqa: E402
from workflows import local  # noqa: E402
from workflows.batch import BatchOptions, run_batch  # noqa: E402

SCENES = ("kubric", "odyssey", "driving")
CPU_STAGES = ("register", "associate", "fuse")


def make_logs(root: Path, n: int, frames: int, width: int, height: int) -> list[str]:
    root.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(n):
        p = root / f"{SCENES[i % 3]}-{i}.mcap"
        if not p.exists():
            synthesize(str(p), SCENES[i % 3], frames=frames, seed=i, width=width, height=height)
        paths.append(str(p))
    return paths


def overlap_share(units: list[dict]) -> float:
    """Of the CPU-stage unit seconds, the share spent while a predict unit of another video was running."""
    predicts = [(u["started_unix"], u["finished_unix"], u["video"]) for u in units if u["unit"].startswith("predict/")]
    total = covered = 0.0
    for u in units:
        if u["unit"].split("/")[0] not in CPU_STAGES:
            continue
        a, b = u["started_unix"], u["finished_unix"]
        total += b - a
        spans = sorted((max(a, s), min(b, e)) for s, e, v in predicts if v != u["video"] and s < b and e > a)
        end = a
        for s, e in spans:  # union of the overlapping predict intervals
            s = max(s, end)
            if e > s:
                covered += e - s
                end = e
    return covered / total if total else 0.0


def serial(paths: list[str], root: Path) -> float:
    t0 = time.perf_counter()
    for i, p in enumerate(paths):
        local.run(local.setup(p, root / f"v{i}"), Runtime(progress="off"), echo=lambda _m: None)
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--videos", type=int, default=8)
    ap.add_argument("--frames", type=int, default=240)
    ap.add_argument("--width", type=int, default=192)
    ap.add_argument("--height", type=int, default=144)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--configs", nargs="+", default=["serial", "1", "2"], choices=["serial", "1", "2"])
    args = ap.parse_args()
    paths = make_logs(args.out / "logs", args.videos, args.frames, args.width, args.height)
    rows: dict[str, list[dict]] = {c: [] for c in args.configs}
    for rep in range(args.repeats):
        for config in args.configs:
            store = args.out / f"store-{config}-{rep}"
            shutil.rmtree(store, ignore_errors=True)
            if config == "serial":
                rows[config].append({"wall_s": serial(paths, store)})
            else:
                s = run_batch(paths, BatchOptions(store=store, workers=int(config), gpu_workers=0, progress="off",
                                                  evaluate=False), echo=lambda _m: None)
                assert not s["failed"], s["failed"]
                rows[config].append({"wall_s": s["wall_seconds"], "units": len(s["units"]),
                                     "unit_s": sum(u["seconds"] for u in s["units"]),
                                     "rss": s["worker_peak_rss_mb"], "overlap": overlap_share(s["units"])})
            shutil.rmtree(store, ignore_errors=True)
            print(config, rep, json.dumps(rows[config][-1]), flush=True)
    med = {k: statistics.median(r["wall_s"] for r in v) for k, v in rows.items()}
    result = {"videos": args.videos, "frames": args.frames, "size": f"{args.width}x{args.height}",
              "wall_s": med, "repeats": args.repeats}
    if "1" in rows and "2" in rows:
        result["speedup_2_over_1"] = med["1"] / med["2"]
        result["overlap_share_2_workers"] = statistics.median(r["overlap"] for r in rows["2"])
    if "1" in rows and "serial" in rows:
        result["dask_cost_per_task_ms"] = 1000 * (med["1"] - med["serial"]) / rows["1"][0]["units"]
    result["worker_peak_rss_mb"] = {k: max(max(r["rss"].values()) for r in rows[k]) for k in rows if k != "serial"}
    (args.out / "batch.json").write_text(json.dumps({"result": result, "rows": rows}, indent=2))
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
