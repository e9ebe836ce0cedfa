"""Issue 2's acceptance run: for each scene family, synth 240 frames at 192x144, run, export, rerun, re-fuse.

    .venv/bin/python benchmarks/foundation_check.py --out /tmp/foundation

Checks (exit 1 on any failure): `longdpm export --tum` has exactly one pose per frame; an identical second run
executes zero units; `--set fuse.preview_points=...` re-executes only fuse. Prints ATE/RPE per family.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

LONGDPM = [sys.executable, "-m", "workflows"]


def sh(*args: str) -> str:
    return subprocess.run([*LONGDPM, *args], check=True, capture_output=True, text=True).stdout


def executed(summary: Path) -> dict[str, int]:
    return {k: v["executed"] for k, v in json.loads(summary.read_text())["stages"].items()}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="/tmp/foundation")
    ap.add_argument("--frames", type=int, default=240)
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ok = True
    print("| scene | frames | TUM poses | rerun executed | fuse-param rerun executed | ATE | RPE trans | RPE rot deg |")
    print("|---|---|---|---|---|---|---|---|")
    for scene in ("kubric", "odyssey", "driving"):
        log, run = out / f"{scene}.mcap", out / f"run-{scene}"
        subprocess.run(["rm", "-rf", str(run)], check=True)
        sh("synth", str(log), "--scene", scene, "--frames", str(args.frames), "--seed", "0", "--width", "192",
           "--height", "144")
        sh("run", str(log), "--out", str(run), "--progress", "off")
        tum = out / f"{scene}.tum"
        sh("export", str(run), "--tum", str(tum))
        n_poses = sum(1 for line in tum.read_text().splitlines() if line and not line.startswith("#"))
        s2, s3 = out / f"{scene}-rerun.json", out / f"{scene}-fuse.json"
        sh("run", str(log), "--out", str(run), "--summary-json", str(s2), "--progress", "off")
        sh("run", str(log), "--out", str(run), "--set", "fuse.preview_points=1000", "--summary-json", str(s3),
           "--progress", "off")
        m = json.loads(sh("eval", str(run), "--json"))
        rerun, fuse_only = executed(s2), executed(s3)
        good = (n_poses == args.frames and sum(rerun.values()) == 0
                and fuse_only == {"chunk": 0, "predict": 0, "register": 0, "associate": 0, "fuse": 1})
        ok &= good
        print(f"| {scene} | {args.frames} | {n_poses} | {sum(rerun.values())} | "
              f"{', '.join(f'{k} {v}' for k, v in fuse_only.items() if v)} | {m['ate']:.4f} | "
              f"{m['rpe_trans']:.4f} | {m['rpe_rot_deg']:.3f} |{'' if good else ' FAILED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
