"""Time ``register_pair`` on one 518 x 518 pair with a 4-frame overlap (16 (tau, t) maps per chunk, ~1M candidates).

Random but structured data: a static background of smooth random depth seen by 4 moving cameras, a moving object
covering ~15 % of the image that is placed inconsistently in the two chunks, chunk b = S_a_b^-1 (chunk a) plus
noise, V-DPM-style confidences 1 + exp(x). Prints the median wall time of >= 7 runs per method, then the error of
the recovered S_a_b against the planted one.

    .venv/bin/python benchmarks/bench_register_pair.py [--size 518] [--overlap 4] [--runs 9] [--method static]
        [--blas-threads 1|N|env]

``--blas-threads N`` (default 1) sets OPENBLAS_NUM_THREADS / OMP_NUM_THREADS before numpy loads, as dask's nanny
does for every pipeline worker (distributed.yaml ``pre-spawn-environ``); ``--blas-threads env`` keeps the
environment. With multithreaded OpenBLAS on a 2-core machine shared with other processes, a worker thread
busy-waits (~2^28 cycles) after each large BLAS call (the Umeyama moments in ``sim3.py``) and steals the free core
from the single-threaded ufunc work: ~1.7x slower there; on an idle machine both settings time alike.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

if __name__ == "__main__":  # must happen before numpy is imported
    _n = sys.argv[sys.argv.index("--blas-threads") + 1] if "--blas-threads" in sys.argv else "1"
    if _n != "env":
        os.environ["OPENBLAS_NUM_THREADS"] = os.environ["OMP_NUM_THREADS"] = _n

import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from stages.geometry.overlap_registration import OverlapEvidence, RegistrationParams, register_pair  # noqa: E402
from stages.geometry.sim3 import Sim3  # noqa: E402


def make_pair(size: int = 518, O: int = 4, seed: int = 0) -> tuple[OverlapEvidence, Sim3]:
    rng = np.random.default_rng(seed)
    H = W = size
    f = 0.8 * W
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    rays = np.stack([(u - W / 2) / f, (v - H / 2) / f, np.ones_like(u)], axis=-1)  # (H, W, 3)
    S_ab = Sim3(2.7, Rotation.from_rotvec([0.1, -0.2, 0.05]).as_matrix(), np.array([0.5, -1.0, 2.0]))
    S_ba = S_ab.inverse()
    frames = list(range(100, 100 + O))
    T_a = np.tile(np.eye(4), (O, 1, 1))
    for j in range(O):
        T_a[j, :3, :3] = Rotation.from_rotvec([0.0, 0.02 * j, 0.0]).as_matrix()
        T_a[j, :3, 3] = [0.1 * j, 0.0, 0.02 * j]
    T_b = S_ba.apply_to_pose(T_a)
    obj = np.zeros((H, W), bool)
    obj[H // 4: H // 4 + int(0.4 * H), W // 3: W // 3 + int(0.4 * W)] = True
    maps_a, maps_b = {}, {}
    for j, tau in enumerate(frames):
        yy = np.linspace(0, 2 * np.pi, H, dtype=np.float32)[:, None]
        xx = np.linspace(0, 2 * np.pi, W, dtype=np.float32)[None, :]
        depth = 4.0 + np.sin(yy * 1.3 + j) * np.cos(xx * 0.7) + 0.05 * rng.standard_normal((H, W), np.float32)
        depth[obj] = 2.5
        cam = (rays * depth[..., None]).reshape(-1, 3)
        X = (cam @ T_a[j, :3, :3].T.astype(np.float32) + T_a[j, :3, 3].astype(np.float32)).reshape(H, W, 3)
        conf_a = (1.0 + np.exp(rng.normal(1.0, 0.7, (H, W)))).astype(np.float32)
        conf_b = (1.0 + np.exp(rng.normal(1.0, 0.7, (H, W)))).astype(np.float32)
        for k, t in enumerate(frames):
            Pa = X.copy()
            Pa[obj] += np.float32(0.15 * (k - j)) * np.array([1.0, 0.0, 0.3], np.float32)
            Pa += 0.002 * rng.standard_normal((H, W, 3), np.float32)
            Pb_in_a = Pa.copy()
            Pb_in_a[obj] += np.array([0.0, 0.0, 0.4], np.float32)  # inconsistent object placement
            Pb = S_ba.apply(Pb_in_a + 0.002 * rng.standard_normal((H, W, 3), np.float32))
            maps_a[(tau, t)] = (Pa.astype(np.float32), conf_a)
            maps_b[(tau, t)] = (Pb.astype(np.float32), conf_b)
    return OverlapEvidence(frames, maps_a, maps_b, T_a, T_b), S_ab


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=518)
    ap.add_argument("--overlap", type=int, default=4)
    ap.add_argument("--runs", type=int, default=9)
    ap.add_argument("--method", action="append", help="methods to time (default: all)")
    ap.add_argument("--blas-threads", default="1", help="OPENBLAS_NUM_THREADS, or 'env' (default 1, as dask workers)")
    args = ap.parse_args()
    ev, S_true = make_pair(args.size, args.overlap)
    methods = args.method or ["static", "static-irls", "all-pixels", "all-pixels-irls", "base-window"]
    blas = os.environ.get("OPENBLAS_NUM_THREADS", "default")
    print(f"{args.size}x{args.size}, overlap {args.overlap}, {max(args.runs, 7)} runs, {os.cpu_count()} CPUs, "
          f"OPENBLAS_NUM_THREADS={blas}")
    for m in methods:
        p = RegistrationParams(method=m)
        register_pair(ev, p)  # warm-up
        times = []
        for _ in range(max(args.runs, 7)):
            t0 = time.perf_counter()
            r = register_pair(ev, p)
            times.append(time.perf_counter() - t0)
        rot = np.rad2deg(Rotation.from_matrix(r.S_a_b.R @ S_true.R.T).magnitude())
        print(f"{m:16s} median {1e3 * np.median(times):7.1f} ms  (min {1e3 * min(times):6.1f})  level "
              f"{r.fallback_level}  scale err {abs(r.S_a_b.scale / S_true.scale - 1):.2e}  rot err {rot:.3f} deg  "
              f"anchors {r.n_anchors}")


if __name__ == "__main__":
    main()
