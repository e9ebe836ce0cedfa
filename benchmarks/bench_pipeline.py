"""Synth speed, per-stage wall time and peak RSS of `longdpm run` for several video lengths.

    .venv/bin/python benchmarks/bench_pipeline.py --frames 200 1000 --scene kubric --out /tmp/bench_pipeline

Each run is a fresh process (`longdpm run ... --summary-json`), so peak RSS is that run's own.
Prints a markdown table for docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

STAGES = ["chunk", "predict", "register", "associate", "fuse"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, nargs="+", default=[200, 1000])
    ap.add_argument("--scene", default="kubric")
    ap.add_argument("--width", type=int, default=192)
    ap.add_argument("--height", type=int, default=144)
    ap.add_argument("--out", default="/tmp/bench_pipeline")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    longdpm = [sys.executable, "-m", "workflows"]
    rows = []
    for n in args.frames:
        log = out / f"{args.scene}-{n}.mcap"
        t0 = time.perf_counter()
        subprocess.run([*longdpm, "synth", str(log), "--scene", args.scene, "--frames", str(n), "--seed", "0",
                        "--width", str(args.width), "--height", str(args.height)], check=True,
                       stdout=subprocess.DEVNULL)
        synth_s = time.perf_counter() - t0
        run_dir = out / f"run-{args.scene}-{n}"
        subprocess.run(["rm", "-rf", str(run_dir)], check=True)
        summary = out / f"summary-{n}.json"
        t0 = time.perf_counter()
        subprocess.run([*longdpm, "run", str(log), "--out", str(run_dir), "--summary-json", str(summary),
                        "--progress", "off"], check=True, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        s = json.loads(summary.read_text())
        rows.append((n, synth_s, wall, s))
    print(f"| frames | synth frames/s (process) | " + " | ".join(f"{st} s" for st in STAGES)
          + " | run wall s | peak RSS MB |")
    print("|" + "---|" * (len(STAGES) + 4))
    for n, synth_s, wall, s in rows:
        print(f"| {n} | {n / synth_s:.1f} | " + " | ".join(f"{s['stages'][st]['seconds']:.2f}" for st in STAGES)
              + f" | {wall:.1f} | {s['peak_rss_mb']:.0f} |")
    if len(rows) >= 2:
        growth = rows[-1][3]["peak_rss_mb"] / rows[0][3]["peak_rss_mb"] - 1
        print(f"\npeak RSS growth {rows[0][0]} -> {rows[-1][0]} frames: {100 * growth:+.1f} %")


if __name__ == "__main__":
    main()
