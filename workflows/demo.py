"""``longdpm demo``: synthesise a sample scene, run the whole pipeline, evaluate, print a short table."""

from __future__ import annotations

from pathlib import Path

from pipeline.params import Runtime

DEMO_SCENE = dict(scene="kubric", frames=96, seed=7, width=128, height=96)


def run_demo(out: Path) -> dict:
    from stages.synth.writer import synthesize
    from workflows import local
    from workflows.evaluate import evaluate_run, export_tum, format_metrics

    out.mkdir(parents=True, exist_ok=True)
    log = out / "kubric.mcap"
    if not log.exists():
        print(f"synthesising {log} ({DEMO_SCENE['frames']} frames, {DEMO_SCENE['width']}x{DEMO_SCENE['height']})")
        synthesize(str(log), **DEMO_SCENE)
    run_dir = out / "run"
    rs = local.setup(log, run_dir)
    summary = local.run(rs, Runtime())
    metrics = evaluate_run(run_dir)
    n = export_tum(run_dir, out / "poses_tum.txt")
    method = rs.params["register"].method
    print(f"\nLongDPM demo ({rs.params['predict'].predictor} predictor, {method} registration), "
          "metrics vs ground truth:")
    print(format_metrics(metrics))
    print(f"\n{n} poses in {out / 'poses_tum.txt'}; peak RSS {summary['peak_rss_mb']:.0f} MB")
    print(f"Foxglove: open {run_dir / 'fuse/video/world.mcap'} with layout workflows/layouts/world.json;"
          f" per-chunk predictions in {run_dir / 'predict'}")
    return metrics
