"""Time the ``rgbd-flow`` predictor on one 16-frame chunk of a synthetic RGB-D log (default 320 x 240) or of a log.

The chunk is frames 0..15 with the pairs the predict stage requests for a first chunk followed by an overlapping
one, ``required_pairs((0, 15), None, (12, 27), track_every)``: every (i, i), the reference row (0, t), the 4 x 4
overlap block and, with the stage's default ``--track-every 5``, the dense-tracking rows (69 maps; 43 with
``--track-every 0``). ``--write`` also times writing the chunk's artifacts as the predict stage does (rgbd-flow's
encoding, ``rays``, into ``pointmaps.mcap`` plus the camera table): the stage's work per chunk but reading the frames. Prints the median wall time of ``--runs`` runs (after one warm-up) as frames per second, the
CPU time, the machine's load average (other processes on a 2-core machine slow every number down), and the
accuracy of the chunk's camera poses against ground truth.

    .venv/bin/python benchmarks/bench_rgbd_flow.py [--scene odyssey] [--width 320] [--height 240] [--runs 7]
        [--threads 2] [--preset medium] [--blas-threads 1|N|env] [--set field=value ...] [--log LOG.mcap]
        [--track-every 5] [--write]

``--threads`` is OpenCV's thread count while predicting (default: all cores); ``--blas-threads N`` (default 1)
sets OPENBLAS_NUM_THREADS / OMP_NUM_THREADS before numpy loads, as the pipeline's dask workers do. ``--set``
overrides ``RgbdFlowParams`` fields (YAML values), e.g. ``--set window_gaps=[]`` times the chained
frame-to-frame odometry without the window solve, ``--set work_max_side=null`` the log's full resolution.
``--plain-malloc`` keeps glibc's malloc defaults instead of the settings ``longdpm`` runs with
(``pipeline.allocator``). ``--log`` times the first 16 frames of a log with depth instead (e.g. ``longdpm import sevenscenes``'s 640 x 480;
pose errors against its /gt/ camera poses when it has them).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

if __name__ == "__main__":  # must happen before numpy is imported
    _n = sys.argv[sys.argv.index("--blas-threads") + 1] if "--blas-threads" in sys.argv else "1"
    if _n != "env":
        os.environ["OPENBLAS_NUM_THREADS"] = os.environ["OMP_NUM_THREADS"] = _n
    if "--plain-malloc" not in sys.argv:
        from pipeline import allocator

        allocator.tune()  # as `longdpm` runs the predictor

import numpy as np  # noqa: E402

from schemas.pairs import required_pairs  # noqa: E402
from stages.io.ground_truth import read_gt_frames, read_gt_poses  # noqa: E402
from stages.io.pointmaps import write_prediction  # noqa: E402
from stages.io.source_log import SourceLog  # noqa: E402
from stages.predict import PredictParams  # noqa: E402
from stages.predictors.base import ChunkInput, validate_prediction  # noqa: E402
from stages.predictors.rgbd_flow import RgbdFlowPredictor  # noqa: E402
from stages.synth.writer import synthesize  # noqa: E402

from rgbd_diagnose import load_chunk, rgbd_params, rot_deg  # noqa: E402  (benchmarks/, the script's folder)

FRAMES = 16


def pose_errors(path: str, chunk: ChunkInput, T_pred: np.ndarray, synthetic: bool
                ) -> tuple[float, float, float] | None:
    """Max rotation error (deg), max translation error (m) over the chunk, and the median depth (m) of its
    first frame; None for a log without ground-truth poses."""
    if synthetic:
        gt = read_gt_frames(path, int(chunk.log_time_ns[0]), int(chunk.log_time_ns[-1]))
        T_world = np.stack([g.T_world_cam for g in gt])
    else:
        try:
            times, poses = read_gt_poses(path)
        except Exception:  # noqa: BLE001  (no /gt/ topic: timing only)
            return None
        at = {int(t): P for t, P in zip(times, poses)}
        if not all(int(t) in at for t in chunk.log_time_ns):
            return None
        T_world = np.stack([at[int(t)] for t in chunk.log_time_ns])
    T_gt = np.linalg.inv(T_world[0]) @ T_world
    E = np.linalg.inv(T_gt) @ T_pred
    rot = rot_deg(E[:, :3, :3])
    z = chunk.depth_m[0]
    return float(rot.max()), float(np.linalg.norm(E[:, :3, 3], axis=1).max()), float(np.median(z[z > 0]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", default="odyssey", choices=["kubric", "odyssey", "driving"])
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="OpenCV threads while predicting")
    ap.add_argument("--preset", default=None, choices=["ultrafast", "fast", "medium"], help="DIS preset")
    ap.add_argument("--blas-threads", default="1", help="OpenBLAS threads (set before numpy loads), or env")
    ap.add_argument("--set", action="append", default=[], help="RgbdFlowParams field=value (repeatable)")
    ap.add_argument("--log", default=None, help="time this log's first 16 frames instead of a synthetic scene")
    ap.add_argument("--track-every", type=int, default=PredictParams().track_every,
                    help="dense-tracking rows requested (the predict stage's default)")
    ap.add_argument("--write", action="store_true", help="also time writing the artifacts as the stage does")
    ap.add_argument("--plain-malloc", action="store_true", help="glibc's malloc defaults, not pipeline.allocator's")
    args = ap.parse_args()

    params = rgbd_params(args.set + ([f"dis_preset={args.preset}"] if args.preset is not None else []))
    with tempfile.TemporaryDirectory() as tmp:
        path = args.log or os.path.join(tmp, f"{args.scene}.mcap")
        if args.log is None:
            synthesize(path, args.scene, FRAMES, 1, args.width, args.height)
        log = SourceLog(path)
        chunk = load_chunk(log, np.asarray(log.frame_times(), np.int64), 0, FRAMES - 1, 0)
        pairs = required_pairs((0, FRAMES - 1), None, (12, 27), args.track_every)
        predictor = RgbdFlowPredictor(params, num_threads=args.threads)
        encoding = PredictParams(predictor="rgbd-flow").resolved_encoding  # what the predict stage writes
        pred = predictor.predict(chunk, pairs)  # warm-up
        validate_prediction(pred, chunk, pairs, predictor.name)
        wall, cpu, write = [], [], []
        load0 = os.getloadavg()[0]
        for _ in range(args.runs):
            t0, c0 = time.perf_counter(), time.process_time()
            pred = predictor.predict(chunk, pairs)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
            if args.write:
                t0 = time.perf_counter()
                write_prediction(Path(tmp) / "pointmaps.mcap", Path(tmp) / "cameras.parquet", chunk, pred, pairs,
                                 {"stage": "predict"}, encoding=encoding)
                write.append(time.perf_counter() - t0)
        errors = pose_errors(path, chunk, pred.T_chunk_cam, args.log is None)
    med = float(np.median(wall))
    H, W = chunk.shape_hw
    print(f"rgbd-flow {args.log or args.scene} {W}x{H}, {FRAMES} frames, {len(pairs)} maps, "
          f"work_max_side {params.work_max_side}, preset {params.dis_preset}, {args.threads} OpenCV threads, "
          f"{os.cpu_count()} cores"
          + (f", sets {args.set}" if args.set else ""))
    print(f"  wall median {med * 1000:.0f} ms (min {min(wall) * 1000:.0f}, max {max(wall) * 1000:.0f}, "
          f"{args.runs} runs), CPU median {np.median(cpu) * 1000:.0f} ms, "
          f"load average {load0:.2f} -> {os.getloadavg()[0]:.2f}")
    print(f"  {FRAMES / med:.1f} frames/s")
    if write:
        w = float(np.median(write))
        print(f"  writing median {w * 1000:.0f} ms: predict + write {FRAMES / (med + w):.1f} frames/s")
    if errors is not None:
        rot, trans, depth = errors
        print(f"  pose error vs ground truth: max rotation {rot:.3f} deg, max translation {trans * 100:.1f} cm "
              f"(median depth {depth:.1f} m)")


if __name__ == "__main__":
    main()
