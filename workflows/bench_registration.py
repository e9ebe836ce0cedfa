"""The registration benchmark: methods (a)-(e) on the three scene families, several seeds.

    longdpm bench registration --out DIR [--frames 300] [--seeds 0 1 2] [--width 128] [--height 96]
        [--scenes kubric odyssey driving] [--set KEY=VALUE ...]

Per family and seed: synthesise a log, run the pipeline once (predict is shared by every method), then for each
``register.method`` re-run (only register, associate and fuse execute) and evaluate against ground truth.
Writes DIR/registration.md (mean ± std over seeds) and DIR/registration.png. Seeds 0-2 are the reported
seeds; defaults were never tuned on them (use other seeds, e.g. 100+, for tuning). ``--set`` overrides apply
to every run (sensitivity studies, e.g. ``predict.oracle.camera_dynamic_gain=0``); row (e') is (e) with
``register.camera_centre_share=0``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pipeline.params import Runtime

METHODS = ["base-window", "all-pixels", "all-pixels-irls", "static", "static-irls", "static-irls-eq2"]
"""Variants: a ``register.method`` value, or ``static-irls-eq2`` = (e) with the anchor fit's own translation."""
VARIANT_SETS = {"static-irls-eq2": ["register.method=static-irls", "register.camera_centre_share=0"]}
LABELS = {"base-window": "(a) base-window pose chain", "all-pixels": "(b) all-pixel Sim(3), unweighted",
          "all-pixels-irls": "(c) all-pixel, conf-weighted + Huber IRLS (VGGT-Long)",
          "static": "(d) static-aware anchors (paper)", "static-irls": "(e) static-aware + IRLS",
          "static-irls-eq2": "(e') = (e), translation from the anchors alone (camera_centre_share=0)"}
SCENES = ["kubric", "odyssey", "driving"]
METRICS = ["ate", "rpe_trans", "rpe_rot_deg", "boundary_jump"]


def run_benchmark(out: Path, frames: int = 300, seeds: list[int] = (0, 1, 2), width: int = 128, height: int = 96,
                  scenes: list[str] = SCENES, methods: list[str] = METHODS, overrides: list[str] = (),
                  echo=print) -> dict:
    from stages.synth.writer import synthesize
    from workflows import local
    from workflows.evaluate import evaluate_run

    out.mkdir(parents=True, exist_ok=True)
    results: dict = {}
    quiet = lambda _msg: None  # noqa: E731
    for scene in scenes:
        for seed in seeds:
            log = out / f"{scene}-{seed}-{frames}-{width}x{height}.mcap"
            if not log.exists():
                synthesize(str(log), scene, frames, seed, width, height)
            run_dir = out / f"run-{log.stem}"
            for method in methods:
                sets = VARIANT_SETS.get(method, [f"register.method={method}"])
                rs = local.setup(log, run_dir, None, [*overrides, *sets])
                local.run(rs, Runtime(progress="off"), echo=quiet)
                m = evaluate_run(run_dir, tracking=False)
                levels = _fallback_levels(run_dir)
                results.setdefault(scene, {}).setdefault(method, []).append(
                    {**{k: m[k] for k in METRICS}, "seed": seed, "fallback_levels": levels})
                echo(f"{scene} seed {seed} {method:<16} ATE {m['ate']:.4f} RPEt {m['rpe_trans']:.4f} "
                     f"RPEr {m['rpe_rot_deg']:.3f} jump {m['boundary_jump']:.4f} levels {levels}")
    (out / "registration.json").write_text(json.dumps(results, indent=2))
    (out / "registration.md").write_text(markdown_table(results, frames, seeds, width, height))
    plot(results, out / "registration.png")
    return results


def _fallback_levels(run_dir: Path) -> dict[int, int]:
    import pyarrow.parquet as pq

    levels: dict[int, int] = {}
    for f in sorted((run_dir / "register").glob("pair-*/pair.parquet")):
        lv = int(pq.read_table(f, columns=["fallback_level"]).column(0)[0].as_py())
        levels[lv] = levels.get(lv, 0) + 1
    return levels


def markdown_table(results: dict, frames: int, seeds, width: int, height: int) -> str:
    lines = [f"{frames} frames at {width}x{height}, L=16, O=4, oracle predictor, seeds {list(seeds)}; "
             "mean ± std over seeds; ATE/RPE after Sim(3) alignment, boundary jump in ground-truth units.", ""]
    for scene, per_method in results.items():
        lines += [f"**{scene}**", "", "| method | ATE | RPE trans | RPE rot (deg) | boundary jump |",
                  "|---|---|---|---|---|"]
        for method, runs in per_method.items():
            cells = []
            for k in METRICS:
                v = np.array([r[k] for r in runs])
                cells.append(f"{v.mean():.4f} ± {v.std():.4f}" if k != "rpe_rot_deg" else
                             f"{v.mean():.3f} ± {v.std():.3f}")
            lines.append(f"| {LABELS[method]} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), figsize=(5 * len(results), 4), squeeze=False)
    for ax, (scene, per_method) in zip(axes[0], results.items()):
        names = list(per_method)
        means = [np.mean([r["ate"] for r in per_method[m]]) for m in names]
        stds = [np.std([r["ate"] for r in per_method[m]]) for m in names]
        ax.bar(range(len(names)), means, yerr=stds, color=["#999", "#bbb", "#888", "#2a7", "#1a5", "#7c9"][:len(names)])
        ax.set_xticks(range(len(names)), [LABELS[m].split(")")[0] + ")" for m in names])
        ax.set_title(f"{scene}: ATE (mean ± std over seeds)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
