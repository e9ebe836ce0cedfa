"""Open3D RGB-D odometry chained frame to frame over an MCAP log: the peer baseline of ``bench_rgbd.py``.

Benchmark-only dependency (not a project requirement): ``apt-get install -y libusb-1.0-0`` and
``.venv/bin/pip install open3d-cpu`` (measured with open3d-cpu 0.20.0).

    .venv/bin/python benchmarks/open3d_odometry.py LOG.mcap OUT.tum [--depth-trunc 4.0] [--json]

For each consecutive frame pair (k, k+1) of the log's colour topic this runs
``open3d.pipelines.odometry.compute_rgbd_odometry`` with ``RGBDOdometryJacobianFromHybridTerm`` (photometric +
geometric) and the default ``OdometryOption`` (depth_max is raised to ``--depth-trunc`` when that is above the
default 4 m, so that outdoor logs keep their far points; pass ``--option-depth-max`` to override), on RGB-D
images built from the log's colour and depth (depth in metres as stored: depth_scale 1, truncated at
``--depth-trunc``) and the log's intrinsics K of the source frame. Source = frame k+1, target = frame k, so the
returned transform maps frame k+1's points into frame k, i.e. it is ``T_k_{k+1}`` and the chain is
``T_world_cam[k+1] = T_world_cam[k] @ T_k_{k+1}`` with the first camera as the world (identity). When odometry
fails for a pair (success False or a non-finite transform) the relative motion is identity (the pose is held)
and the failure is counted. Poses are written camera-to-world in TUM format, timestamp = log_time_ns / 1e9.
Prints one line (or one JSON object with ``--json``): frames, failures, seconds, frames/s.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stages.io.source_log import SourceLog  # noqa: E402
from stages.io.tum import write_tum  # noqa: E402

BATCH = 32  # frames read from the log at a time (bounded memory on long logs)


def _rgbd(o3d, rgb: np.ndarray, depth_m: np.ndarray, depth_trunc: float):
    depth = np.ascontiguousarray(depth_m, dtype=np.float32).copy()
    depth[~np.isfinite(depth)] = 0.0
    return o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(np.ascontiguousarray(rgb, dtype=np.uint8)), o3d.geometry.Image(depth),
        depth_scale=1.0, depth_trunc=depth_trunc, convert_rgb_to_intensity=True)


def _intrinsic(o3d, K: np.ndarray, width: int, height: int):
    return o3d.camera.PinholeCameraIntrinsic(width, height, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]),
                                             float(K[1, 2]))


def run_odometry(log_path: str, out_tum: str, depth_trunc: float = 4.0,
                 option_depth_max: float | None = None) -> dict:
    import open3d as o3d

    log = SourceLog(log_path)
    times = np.asarray(log.frame_times(), dtype=np.int64)
    option = o3d.pipelines.odometry.OdometryOption()
    if option_depth_max is not None:
        option.depth_max = float(option_depth_max)
    elif depth_trunc > option.depth_max:
        option.depth_max = float(depth_trunc)
    jacobian = o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm()

    poses = [np.eye(4)]
    failures = 0
    prev = None  # (rgbd image, K, (w, h)) of the previous frame
    t0 = time.perf_counter()
    for b in range(0, len(times), BATCH):
        frames = log.read_frames(int(times[b]), int(times[min(b + BATCH, len(times)) - 1]))
        for f in frames:
            if f.depth_m is None or f.K is None:
                raise SystemExit(f"{log_path}: frame {f.log_time_ns} has no depth or no intrinsics "
                                 f"(Open3D RGB-D odometry needs both)")
            h, w = f.rgb.shape[:2]
            cur = (_rgbd(o3d, f.rgb, f.depth_m, depth_trunc), f.K, (w, h))
            if prev is not None:
                # source = current frame (k+1), target = previous (k): trans = T_k_{k+1}
                ok, trans, _ = o3d.pipelines.odometry.compute_rgbd_odometry(
                    cur[0], prev[0], _intrinsic(o3d, cur[1], w, h), np.eye(4), jacobian, option)
                trans = np.asarray(trans, dtype=np.float64)
                if not ok or not np.all(np.isfinite(trans)):
                    failures += 1
                    trans = np.eye(4)
                poses.append(poses[-1] @ trans)
            prev = cur
    seconds = time.perf_counter() - t0
    T = np.stack(poses)
    if len(T) != len(times):
        raise SystemExit(f"{log_path}: read {len(T)} frames for {len(times)} log times")
    write_tum(out_tum, times / 1e9, T)
    return {"log": str(log_path), "out": str(out_tum), "frames": int(len(T)), "pairs": int(len(T) - 1),
            "failures": int(failures), "seconds": round(seconds, 3),
            "frames_per_s": round((len(T) - 1) / seconds, 3) if seconds > 0 else None,
            "depth_trunc": depth_trunc, "option_depth_max": float(option.depth_max),
            "open3d": o3d.__version__, "load_avg_1m": round(os.getloadavg()[0], 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("log")
    ap.add_argument("out_tum")
    ap.add_argument("--depth-trunc", type=float, default=4.0, help="metres (4 indoor; larger for driving)")
    ap.add_argument("--option-depth-max", type=float, default=None,
                    help="OdometryOption.depth_max (default: Open3D's 4 m, raised to --depth-trunc)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    res = run_odometry(args.log, args.out_tum, args.depth_trunc, args.option_depth_max)
    if args.json:
        print(json.dumps(res))
    else:
        print(f"open3d {res['open3d']}: {res['frames']} frames, {res['failures']} failed pairs, "
              f"{res['seconds']:.1f} s ({res['frames_per_s']} pairs/s) -> {res['out']}")


if __name__ == "__main__":
    main()
