"""The component ablation (paper Table 4) on the three scene families, several seeds, two chunk lengths.

    longdpm bench ablation --out DIR [--frames 300] [--seeds 0 1 2] [--lengths 8 16] [--overlap 4]
        [--width 128] [--height 96] [--scenes kubric odyssey driving] [--variants ...] [--jobs 2]
        [--set KEY=VALUE ...]

Variants (all on the same predictions; only the cross-chunk stages differ):

- ``base-window``: chunks chained by their predicted camera poses, no association;
- ``overlap``: + static-aware overlap abstraction (``register.method=static-irls``), no association
  (``associate.enabled=false``): every pixel crosses a junction by the dense nearest-neighbour rule alone;
- ``full``: + association, refinement (``se3``) and boundary continuity;
- ``full-sim3``: ``full`` with ``associate.refine=sim3``.

Per (family, seed, chunk length): synthesise the log once, run every variant in one run directory (predict runs
once), evaluate each, delete the run directory. Writes DIR/ablation.json, DIR/ablation.md, DIR/ablation.png.
Seeds 0-2 are the reported seeds; tune on others (e.g. 100-101). ``--set`` applies to every run (sensitivity).
"""

from __future__ import annotations

import json
import shutil
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

VARIANTS = {"base-window": ["register.method=base-window", "associate.enabled=false"],
            "overlap": ["register.method=static-irls", "associate.enabled=false"],
            "full": ["register.method=static-irls", "associate.enabled=true", "associate.refine=se3"],
            "full-sim3": ["register.method=static-irls", "associate.enabled=true", "associate.refine=sim3"]}
LABELS = {"base-window": "base-window", "overlap": "+ overlap abstraction",
          "full": "+ association and fusion (full)", "full-sim3": "full, sim3 refinement"}
SCENES = ["kubric", "odyssey", "driving"]
METRICS = ["tracking_epe", "tracking_epe_dynamic", "tracking_epe_cross", "tracking_epe_cross_dynamic",
           "long_range_epe", "id_continuity", "assoc_precision", "assoc_recall", "ate"]
HEADERS = ["EPE", "EPE dyn", "EPE cross", "EPE cross dyn", "long-range EPE", "id continuity", "assoc P",
           "assoc R", "ATE"]


def _one(job: dict) -> list[dict]:
    """Every variant of one (scene, seed, chunk length); returns one record per variant."""
    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from pipeline.params import Runtime
    from workflows import local
    from workflows.evaluate import evaluate_run

    out, log = Path(job["out"]), Path(job["log"])
    run_dir = out / f"run-{log.stem}-L{job['length']}"
    base = [*job["overrides"], f"chunk.length={job['length']}", f"chunk.overlap={job['overlap']}"]
    records = []
    try:
        for variant in job["variants"]:
            rs = local.setup(log, run_dir, None, [*base, *VARIANTS[variant]])
            local.run(rs, Runtime(progress="off"), echo=lambda _m: None)
            m = evaluate_run(run_dir, two_view=False)  # the predictor's own score: the same for every variant
            records.append({"scene": job["scene"], "seed": job["seed"], "length": job["length"], "variant": variant,
                            **{k: float(m.get(k, float("nan"))) for k in METRICS},
                            "continued_by_association": float(m.get("continued_by_association", float("nan"))),
                            "refined_pairs": _refined_pairs(run_dir)})
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)  # run directories are large; the metrics are kept
    return records


def _refined_pairs(run_dir: Path) -> list[int]:
    """[refined, total] pairs of the run's associate stage."""
    import pyarrow.parquet as pq

    files = sorted((run_dir / "associate").glob("pair-*/refinement.parquet"))
    used = sum(bool(pq.read_table(f, columns=["used"]).column(0)[0].as_py()) for f in files)
    return [int(used), len(files)]


def run_benchmark(out: Path, frames: int = 300, seeds=(0, 1, 2), lengths=(8, 16), overlap: int = 4,
                  width: int = 128, height: int = 96, scenes=SCENES, variants=tuple(VARIANTS), overrides=(),
                  jobs: int = 2, echo=print) -> list[dict]:
    from stages.synth.writer import synthesize

    out.mkdir(parents=True, exist_ok=True)
    todo = []
    for scene in scenes:
        for seed in seeds:
            log = out / f"{scene}-{seed}-{frames}-{width}x{height}.mcap"
            if not log.exists():
                synthesize(str(log), scene, frames, seed, width, height)
            for L in lengths:
                todo.append({"out": str(out), "log": str(log), "scene": scene, "seed": seed, "length": L,
                             "overlap": overlap, "variants": list(variants), "overrides": list(overrides)})
    records: list[dict] = []
    with ProcessPoolExecutor(max_workers=max(1, jobs)) as pool:
        for recs in pool.map(_one, todo):
            for r in recs:
                echo(f"{r['scene']} seed {r['seed']} L={r['length']} {r['variant']:<12} "
                     f"EPE {r['tracking_epe']:.4f} cross {r['tracking_epe_cross']:.4f} "
                     f"cross-dyn {r['tracking_epe_cross_dynamic']:.4f} ATE {r['ate']:.4f} "
                     f"P {r['assoc_precision']:.3f} R {r['assoc_recall']:.3f}")
            records += recs
    for log in out.glob("*.mcap"):
        log.unlink()
    (out / "ablation.json").write_text(json.dumps(records, indent=2))
    (out / "ablation.md").write_text(markdown_table(records, frames, seeds, width, height, overlap, overrides))
    plot(records, out / "ablation.png")
    return records


def _mean(records: list[dict], key: str) -> float:
    v = np.array([r[key] for r in records], dtype=float)
    return float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")


def markdown_table(records: list[dict], frames: int, seeds, width: int, height: int, overlap: int,
                   overrides=()) -> str:
    extra = f"; overrides {' '.join(overrides)}" if overrides else ""
    lines = [f"{frames} frames at {width}x{height}, O={overlap}, oracle predictor, seeds {list(seeds)}, mean over "
             f"seeds{extra}. EPE: 10-frame snippets every 5th frame, one Sim(3) per snippet on its first frame "
             "(metres); cross: the snippets that straddle a boundary.", ""]
    for L in sorted({r["length"] for r in records}):
        for scene in [s for s in SCENES if any(r["scene"] == s for r in records)]:
            rows = [r for r in records if r["length"] == L and r["scene"] == scene]
            lines += [f"**{scene}, L={L}**", "", "| variant | " + " | ".join(HEADERS) + " |",
                      "|---" * (len(HEADERS) + 1) + "|"]
            for v in [v for v in VARIANTS if any(r["variant"] == v for r in rows)]:
                mine = [r for r in rows if r["variant"] == v]
                lines.append(f"| {LABELS[v]} | " + " | ".join(f"{_mean(mine, k):.4f}" for k in METRICS) + " |")
            full, ovl = ([r for r in rows if r["variant"] == v] for v in ("full", "overlap"))
            if full and ovl:
                lines.append(f"\nfull / overlap abstraction on cross-boundary EPE: "
                             f"{_mean(full, 'tracking_epe_cross') / _mean(ovl, 'tracking_epe_cross'):.3f} "
                             f"(moving pixels {_mean(full, 'tracking_epe_cross_dynamic') / _mean(ovl, 'tracking_epe_cross_dynamic'):.3f})")
            lines.append("")
    return "\n".join(lines)


def plot(records: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lengths = sorted({r["length"] for r in records})
    scenes = [s for s in SCENES if any(r["scene"] == s for r in records)]
    fig, axes = plt.subplots(len(lengths), len(scenes), figsize=(4.5 * len(scenes), 3.5 * len(lengths)),
                             squeeze=False)
    for i, L in enumerate(lengths):
        for j, scene in enumerate(scenes):
            ax = axes[i][j]
            names = [v for v in VARIANTS if any(r["variant"] == v and r["scene"] == scene for r in records)]
            rows = [[r for r in records if r["variant"] == v and r["scene"] == scene and r["length"] == L]
                    for v in names]
            ax.bar(range(len(names)), [_mean(rs, "tracking_epe_cross") for rs in rows],
                   color=["#999", "#7ab", "#1a5", "#6c8"][:len(names)])
            ax.set_xticks(range(len(names)), names, fontsize=8)
            ax.set_title(f"{scene}, L={L}: cross-boundary EPE", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
