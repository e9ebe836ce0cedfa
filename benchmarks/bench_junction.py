"""Compute time of one junction's associate + refine + boundary fusion at 518x518, and the stage times with I/O.

    .venv/bin/python benchmarks/bench_junction.py [--size 518] [--scene kubric] [--repeats 7] [--out DIR]

Synthesises a 28-frame log (two chunks of L=16, O=4), runs the pipeline once, then times on arrays already in
memory, on the stage's own path (``stages.associate.associate_pair``): seeding both chunks and association (gates,
cost, assignment) together, refinement and the boundary continuity of the linked tracklets (medians over repeats).
Also prints the associate and fuse stage wall times of a fresh run (I/O included).
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.params import Runtime  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=518)
    ap.add_argument("--scene", default="kubric")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    from stages.associate import AssociateParams, _own_depth, associate_pair, local_track_id
    from stages.geometry.continuation import TrackAssembler
    from stages.geometry.refine import refine_alignment
    from stages.geometry.vectors import rows_over_time
    from stages.io.pointmaps import read_cameras, read_pointmaps
    from stages.register import read_pair_sim3
    from stages.synth.writer import synthesize
    from workflows import local

    out = Path(args.out or tempfile.mkdtemp(prefix="bench_junction_"))
    out.mkdir(parents=True, exist_ok=True)
    log = out / "log.mcap"
    synthesize(str(log), args.scene, 28, 0, args.size, args.size)
    run_dir = out / "run"
    summary = local.run(local.setup(log, run_dir), Runtime(progress="off"), echo=lambda _m: None)
    st = summary["stages"]
    print(f"stage wall time with I/O: associate {st['associate']['seconds']:.3f} s per pair, "
          f"fuse {st['fuse']['seconds']:.3f} s for {28} frames")
    p = AssociateParams()
    sa, sb, times = 0, 12, list(range(12, 16))
    ma = read_pointmaps(run_dir / "predict/chunk-00000/pointmaps.mcap", {(sa, t) for t in [sa, *times]} | {(sb, sb)})
    mb = read_pointmaps(run_dir / "predict/chunk-00001/pointmaps.mcap", {(sb, t) for t in times})
    S = read_pair_sim3(run_dir / "register/pair-00000/pair.parquet")
    H, W = ma[(sa, sa)][1].shape
    tr_a = [ma[(sa, t)][0].reshape(-1, 3).astype(np.float64) for t in times]
    tr_b_own = [mb[(sb, t)][0].reshape(-1, 3).astype(np.float64) for t in times]
    ca = [ma[(sa, t)][1].reshape(-1).astype(np.float64) for t in times]
    cb = [mb[(sb, t)][1].reshape(-1).astype(np.float64) for t in times]
    da, db = _own_depth(ma[(sa, sa)][0]), _own_depth(mb[(sb, sb)][0])
    cams = [read_cameras(run_dir / f"predict/chunk-{c:05d}/cameras.parquet")[2] for c in (0, 1)]
    cam_a, cam_b = cams[0][12:16, :3, 3], cams[1][0:4, :3, 3]
    parts: dict[str, list[float]] = {"seed + associate": [], "refine": [], "boundary": [], "total": []}
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        sp = associate_pair(tr_a, tr_b_own, ca, cb, da, db, ma[(sb, sb)][0].reshape(-1, 3), S, (H, W), p)
        t2 = time.perf_counter()
        ia, ib, ra, m = sp.seeds_a, sp.seeds_b, sp.region_a, sp.association
        pa, pb = sp.pixel_a, sp.pixel_b
        unit = float(np.median(da[da > 0]))
        r = refine_alignment(S, rows_over_time(tr_a, pa), rows_over_time(tr_b_own, pb),
                             np.sqrt(rows_over_time(ca, pa) * rows_over_time(cb, pb)), ra[m.ia], cam_a, cam_b,
                             mode=p.refine, lambda_cam=p.lambda_cam, min_matches=p.refine_min_matches,
                             min_regions=p.refine_min_regions, kernel_rel=p.refine_kernel_rel,
                             margin=p.refine_margin, unit=unit)
        t3 = time.perf_counter()
        # b's seeds in a's frame, for the boundary
        tr_b = S.apply(rows_over_time(tr_b_own, ib).reshape(-1, 3)).reshape(len(ib), len(tr_b_own), 3)
        asm = TrackAssembler([(0, 15), (12, 27)], 4, 1.0)
        pos_a = np.repeat(tr_a[0][ia][:, None], 16, axis=1)
        asm.add(0, local_track_id(0, ia), pos_a, np.ones(pos_a.shape[:2]), (np.zeros(0, int),) * 2)
        pos_b = np.repeat(tr_b[:, :1], 16, axis=1)
        asm.add(1, local_track_id(1, ib), pos_b, np.ones(pos_b.shape[:2]), (m.ia, m.ib))
        asm.finish()
        t4 = time.perf_counter()
        for k, v in zip(parts, (t2 - t0, t3 - t2, t4 - t3, t4 - t0)):
            parts[k].append(1000 * v)
    print(f"{args.size}x{args.size} {args.scene}: seeds {len(ia)} + {len(ib)}, matches {len(pa)}, "
          f"refined {r.used} ({r.reason})")
    print(" | ".join(f"{k} {statistics.median(v):.1f} ms" for k, v in parts.items()) + " (medians)")
    if args.out is None:
        shutil.rmtree(out)


if __name__ == "__main__":
    main()
