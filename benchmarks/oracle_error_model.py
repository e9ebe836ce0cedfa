"""Plot and tabulate the oracle's error structure (docs/oracle.md, docs/oracle_error_model.png).

    .venv/bin/python benchmarks/oracle_error_model.py --out docs/oracle_error_model.png

Synthesises one 120-frame 192x144 log per family (seed 100, not a benchmark seed) and prints the
workflows.oracle_report statistics as a markdown table.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from stages.chunk import plan_chunks  # noqa: E402
from stages.geometry.rest_pose import points_at_time  # noqa: E402
from stages.geometry.sim3 import umeyama_sim3  # noqa: E402
from stages.predictors.oracle import OracleParams  # noqa: E402
from stages.synth.writer import synthesize  # noqa: E402
from workflows.oracle_report import chunk_prediction, oracle_error_stats  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="docs/oracle_error_model.png")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    rows = {}
    for scene in ("kubric", "odyssey", "driving"):
        log = tmp / f"{scene}.mcap"
        synthesize(str(log), scene, 120, 100, 192, 144)
        rows[scene] = oracle_error_stats(str(log))
    keys = list(next(iter(rows.values())))
    print("| scene | " + " | ".join(keys) + " |")
    print("|---|" + "---|" * len(keys))
    for scene, st in rows.items():
        print(f"| {scene} | " + " | ".join(f"{st[k]:.3f}" for k in keys) + " |")

    log = str(tmp / "kubric.mcap")
    ranges = plan_chunks(120, 16, 4)
    pred, gt = chunk_prediction(log, ranges, 1, OracleParams())
    s = ranges[1][0]
    f = s + 13
    g = gt[13]
    T_cw = np.linalg.inv(gt[0].T_world_cam)
    X = points_at_time(g.rest_xyz, g.object_id, g.world_from_rest).reshape(-1, 3) @ T_cw[:3, :3].T + T_cw[:3, 3]
    P = pred.points[(f, f)].reshape(-1, 3).astype(np.float64)
    S = umeyama_sim3(P, X)
    err = np.linalg.norm(S.apply(P) - X, axis=1) / np.median(np.linalg.norm(X, axis=1))
    conf = pred.confidence[(f, f)].reshape(-1)
    dyn = np.isin(g.object_id, list(g.dynamic_ids)).reshape(-1)
    H, W = g.depth_m.shape
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.5))
    ax[0].imshow(err.reshape(H, W), cmap="magma", vmax=np.quantile(err, 0.98))
    ax[0].set_title(f"relative point error, kubric frame {f} (chunk 1)")
    ax[1].imshow(np.log(conf - 1 + 1e-6).reshape(H, W), cmap="viridis")
    ax[1].set_title("log(confidence - 1)")
    ax[2].scatter(np.log(conf[~dyn] - 1 + 1e-6), err[~dyn], s=1, alpha=0.2, label="static")
    ax[2].scatter(np.log(conf[dyn] - 1 + 1e-6), err[dyn], s=1, alpha=0.3, c="r", label="moving objects")
    ax[2].set_xlabel("log(confidence - 1)")
    ax[2].set_ylabel("relative error")
    ax[2].set_yscale("log")
    ax[2].legend(markerscale=8)
    ax[2].set_title("confidence is informative, but overconfident on some movers")
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=90)
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
