"""Run-directory bytes per stage and per frame, stage times and ATE, for one log run with default settings.

    .venv/bin/python benchmarks/bench_disk.py --out /tmp/bench-disk --synth kubric --frames 52 --size 518
    .venv/bin/python benchmarks/bench_disk.py --out /tmp/bench-disk --sevenscenes ../shared/data/sevenscenes_redkitchen_tsdf_fusion --frames 100

Run it from another checkout (``cd OLD && python benchmarks/bench_disk.py ...``) to measure an earlier version
on the same logs: the logs are made once under ``--out`` and reused.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

STAGES = ["chunk", "predict", "register", "associate", "fuse"]


def dir_bytes(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.exists() else 0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--synth", choices=["kubric", "odyssey", "driving"])
    ap.add_argument("--sevenscenes", type=Path)
    ap.add_argument("--frames", type=int, default=52)
    ap.add_argument("--size", type=int, default=518, help="synth width = height")
    ap.add_argument("--tag", default="current")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    longdpm = [sys.executable, "-m", "workflows"]
    if args.synth:
        log = args.out / f"{args.synth}-{args.frames}-{args.size}.mcap"
        if not log.exists():
            subprocess.run([*longdpm, "synth", str(log), "--scene", args.synth, "--frames", str(args.frames),
                            "--width", str(args.size), "--height", str(args.size)], check=True,
                           stdout=subprocess.DEVNULL)
        extra = []
    else:
        log = args.out / f"sevenscenes-{args.frames}.mcap"
        if not log.exists():
            subprocess.run([*longdpm, "import", "sevenscenes", str(args.sevenscenes), str(log), "--max-frames",
                            str(args.frames)], check=True, stdout=subprocess.DEVNULL)
        extra = ["--predictor", "rgbd-flow"]
    run_dir = args.out / f"run-{log.stem}-{args.tag}"
    shutil.rmtree(run_dir, ignore_errors=True)
    summary = args.out / f"summary-{log.stem}-{args.tag}.json"
    t0 = time.perf_counter()
    subprocess.run([*longdpm, "run", str(log), "--out", str(run_dir), "--summary-json", str(summary),
                    "--progress", "off", *extra, *[x for o in args.overrides for x in ("--set", o)]],
                   check=True, stdout=subprocess.DEVNULL)
    run_wall = time.perf_counter() - t0
    s = json.loads(summary.read_text())["stages"]

    def wall(stage: str) -> float:
        return s[stage].get("wall_seconds", s[stage]["seconds"])

    cross = ("register", "associate", "fuse")
    if all("started_unix" in s[st] for st in cross):  # first register start to fuse's end (stages overlap)
        cross_wall = s["fuse"]["finished_unix"] - min(s[st]["started_unix"] for st in cross if s[st]["executed"])
    else:  # an older summary: the stages ran one after the other
        cross_wall = sum(wall(st) for st in cross)

    ev = subprocess.run([*longdpm, "eval", str(run_dir), "--json", *([] if args.synth else ["--se3"])],
                        check=True, capture_output=True, text=True)
    m = json.loads(ev.stdout)
    frames = json.loads((run_dir / "chunk/video/manifest.json").read_text())["extra"]["n_frames"]
    sizes = {st: dir_bytes(run_dir / st) for st in STAGES}
    total = dir_bytes(run_dir)
    row = {"tag": args.tag, "log": log.name, "frames": frames, "log_MB": log.stat().st_size / 1e6,
           "MB_per_frame": total / 1e6 / frames, **{f"{st}_MB": b / 1e6 for st, b in sizes.items()},
           **{f"{st}_s": s[st]["seconds"] for st in STAGES},
           # a stage's wall time is its first unit's start to its last unit's end (`longdpm run` runs register's
           # and associate's units two at a time, associate's beside register's; an older summary without it
           # had one unit at a time)
           "register_s_per_pair": wall("register") / max(1, s["register"]["executed"]),
           "cross_chunk_frames_per_s": frames / cross_wall,
           # what the stages cost in CPU time (all threads), beside their wall time
           "cross_chunk_cpu_ms_per_frame": 1000 * sum(s[st].get("cpu_seconds", 0.0)
                                                      for st in cross) / frames,
           "wall_s": run_wall, "ate": m["ate"], "rpe_trans": m["rpe_trans"],
           **{k: m[k] for k in ("tracking_epe", "tracking_epe_cross", "assoc_precision") if k in m}}
    print(json.dumps(row))
    with open(args.out / "rows.jsonl", "a") as fh:
        fh.write(json.dumps(row) + "\n")
    shutil.rmtree(run_dir, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
