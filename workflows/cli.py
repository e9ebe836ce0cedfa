"""``longdpm`` command line. Imports are lazy so ``longdpm --help`` stays fast and torch-free.

User errors (LongdpmError) print one line and exit 1; anything else writes the traceback to a log file and
points to it (exit 2).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
import traceback
from pathlib import Path

from pipeline import allocator
from pipeline.errors import ConfigError, LongdpmError

DEMO_DIR = "longdpm-demo"


def _add_run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE.yaml", help="YAML with stage -> params")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="stage.param=value",
                   help="override one param (repeatable), e.g. --set chunk.length=16")


def _add_until_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--until", choices=["chunk", "predict", "register", "associate", "fuse"],
                   help="stop after this stage (e.g. predict on a GPU machine; `longdpm predictions export` then "
                   "carries the predictions to a CPU machine); default: every stage")


def _add_keep_arg(p: argparse.ArgumentParser, default: str) -> None:
    p.add_argument("--keep", choices=["all", "results"], default=default,
                   help="what the run directory keeps afterwards: all, or results (every table and fuse/video/*; "
                   "predict's overlap maps and register's overlays go, recomputed when register "
                   f"reruns; default {default})")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="longdpm", description="Long-range 4D reconstruction from MCAP video logs "
                                 "(chunk -> predict -> register -> associate -> fuse).")
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="run (or resume) the pipeline on one log")
    p.add_argument("input", help="input .mcap log")
    p.add_argument("--out", required=True, metavar="RUN_DIR", help="run directory (reused: fresh units are kept)")
    p.add_argument("--predictor", help="local predictor (same as --set predict.predictor=NAME)")
    p.add_argument("--image-topic")
    p.add_argument("--depth-topic")
    p.add_argument("--calibration-topic")
    p.add_argument("--device", default="cpu", help="torch device for predictors (not hashed)")
    p.add_argument("--summary-json", metavar="FILE", help="write per-stage executed/cached/seconds/cpu_seconds/outputs")
    p.add_argument("--progress", choices=["auto", "on", "off"], default="auto")
    _add_until_arg(p)
    _add_keep_arg(p, "all")
    _add_run_args(p)

    p = sub.add_parser("batch", help="run many logs into one store on Dask (nightly archives)")
    p.add_argument("inputs", nargs="+", metavar="INPUT", help=".mcap files, directories (recursive *.mcap) or globs")
    p.add_argument("--store", required=True, metavar="STORE", help="store folder: one run directory per video")
    p.add_argument("--workers", type=int, help="local Dask workers (default: one per core)")
    p.add_argument("--gpu-workers", type=int, help="of those, workers declaring GPU=1 (default: 1 when CUDA is "
                   "present and a predictor needs it, else 0)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="use an existing Dask cluster instead")
    p.add_argument("--device", default="cpu", help="torch device for model predictors on GPU workers (not hashed)")
    p.add_argument("--summary-json", metavar="FILE", help="write the batch summary (per video status, error, stages)")
    p.add_argument("--progress", choices=["auto", "on", "lines", "off"], default="auto",
                   help="auto: a bar on a terminal, plain lines with counts and ETA otherwise")
    p.add_argument("--dashboard", action="store_true", help="start the Dask dashboard (needs bokeh) and print its address")
    p.add_argument("--no-eval", action="store_true", help="skip metrics for logs with ground truth")
    p.add_argument("--max-active", type=int, metavar="N", help="videos in flight at once (default: 2 per worker, "
                   "at least 4); bounds the scheduler's task count on long archives")
    _add_until_arg(p)
    _add_keep_arg(p, "all")
    _add_run_args(p)

    p = sub.add_parser("gc", help="shrink a run directory to what export, eval, Foxglove and a fuse rerun need")
    p.add_argument("run_dir")
    _add_keep_arg(p, "results")

    p = sub.add_parser("status", help="fresh / stale / missing per stage, with the cause, and bytes per stage")
    p.add_argument("run_dir")
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("export", help="export camera poses")
    p.add_argument("run_dir")
    p.add_argument("--tum", required=True, metavar="FILE", help="TUM file: t tx ty tz qx qy qz qw (camera-to-world)")

    p = sub.add_parser("predictions", help="move predictions between machines (docs/predictions.md)")
    psub = p.add_subparsers(dest="predictions_command", required=True)
    pe = psub.add_parser("export", help="write a run's predictions, one file per chunk, for --predictor precomputed")
    pe.add_argument("run_dir")
    pe.add_argument("out_dir", help="folder to write chunk-00000.npz ... into (replaces a previous export there)")
    pe.add_argument("--format", choices=["npz", "mcap"], default="npz",
                    help="npz: float32 arrays (default); mcap: predict's pointmaps.mcap as stored (smaller)")

    p = sub.add_parser("eval", help="ATE / RPE against ground truth (a run dir, or two TUM files)")
    p.add_argument("run_dir", nargs="?")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--gt-tum", metavar="GT.txt")
    p.add_argument("--est-tum", metavar="EST.txt")
    p.add_argument("--se3", action="store_true", help="SE(3) alignment (metric RGB-D) instead of Sim(3)")
    p.add_argument("--no-two-view", action="store_true",
                   help="skip the predictor's two-view EPE (it runs the run's predictor on frame pairs)")
    p.add_argument("--device", default="cpu", help="torch device for the two-view predictions (model predictors)")

    p = sub.add_parser("synth", help="generate a synthetic dynamic scene with ground truth")
    p.add_argument("out", help="output .mcap")
    p.add_argument("--scene", choices=["kubric", "odyssey", "driving"], default="kubric")
    p.add_argument("--frames", type=int, default=120)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--width", type=int, default=192)
    p.add_argument("--height", type=int, default=144)
    p.add_argument("--image-format", choices=["jpeg", "png"], default="jpeg")
    p.add_argument("--no-depth", action="store_true", help="omit the sensor depth topic (a monocular log)")
    p.add_argument("--sensor", choices=["realsense", "kinect", "ideal"], default="realsense",
                   help="sensor model for /camera/*: realsense (D435, default), kinect (v1, the sensor of 7-Scenes) "
                        "or ideal (noise-free: GT depth, rendered colour); docs/sensors.md")
    p.add_argument("--motion-blur", action="store_true", help="average 5 renders over a half-frame shutter (5x slower)")

    p = sub.add_parser("import", help="convert a dataset folder or video into an MCAP log")
    isub = p.add_subparsers(dest="importer", required=True)
    for name, src_help in (("tum", "TUM RGB-D folder (rgb.txt, depth.txt, groundtruth.txt)"),
                           ("sevenscenes", "7-Scenes folder (frame-XXXXXX.color.jpg/.depth.png/.pose.txt)"),
                           ("frames", "image folder or video file (monocular)")):
        ip = isub.add_parser(name, help=src_help)
        ip.add_argument("src", help=src_help)
        ip.add_argument("out", help="output .mcap")
        ip.add_argument("--max-frames", type=int)
        for k in ("fx", "fy", "cx", "cy"):
            ip.add_argument(f"--{k}", type=float, help="intrinsics override (pixels)")
        if name == "frames":
            ip.add_argument("--fps", type=float, help="frame rate (default: the video's, or 30 for a folder)")

    p = sub.add_parser("bench", help="benchmarks (see docs/benchmarks.md)")
    bsub = p.add_subparsers(dest="bench_command", required=True)
    reg = bsub.add_parser("registration", help="register.method variants (a)-(e) on kubric/odyssey/driving")
    reg.add_argument("--out", required=True, metavar="DIR")
    reg.add_argument("--frames", type=int, default=300)
    reg.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    reg.add_argument("--width", type=int, default=128)
    reg.add_argument("--height", type=int, default=96)
    reg.add_argument("--scenes", nargs="+", default=["kubric", "odyssey", "driving"])
    reg.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                     help="extra param override for every run, e.g. predict.oracle.camera_dynamic_gain=0")

    abl = bsub.add_parser("ablation", help="base-window / overlap / full / full-sim3 on kubric/odyssey/driving")
    abl.add_argument("--out", required=True, metavar="DIR")
    abl.add_argument("--frames", type=int, default=300)
    abl.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    abl.add_argument("--lengths", type=int, nargs="+", default=[8, 16], help="chunk lengths L")
    abl.add_argument("--overlap", type=int, default=4)
    abl.add_argument("--width", type=int, default=128)
    abl.add_argument("--height", type=int, default=96)
    abl.add_argument("--scenes", nargs="+", default=["kubric", "odyssey", "driving"])
    abl.add_argument("--variants", nargs="+", default=["base-window", "overlap", "full", "full-sim3"])
    abl.add_argument("--jobs", type=int, default=2, help="(family, seed, length) runs in parallel")
    abl.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                     help="extra param override for every run, e.g. predict.oracle.camera_dynamic_gain=0")

    p = sub.add_parser("config", help="configuration")
    csub = p.add_subparsers(dest="config_command", required=True)
    show = csub.add_parser("show", help="print every stage's params with values and descriptions")
    show.add_argument("--json", action="store_true")
    _add_run_args(show)

    p = sub.add_parser("demo", help="synthesise a scene, run everything, evaluate, print a table")
    p.add_argument("--out", default=DEMO_DIR, help=f"demo folder (default ./{DEMO_DIR})")
    return ap


def main(argv: list[str] | None = None) -> int:
    # One BLAS thread: the stages' large matrix products are memory-bound, and OpenBLAS's spinning helper
    # threads steal the other core from the next unit (as Dask's nanny does; override by setting it).
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    allocator.tune()
    args = build_parser().parse_args(argv)
    try:
        return int(COMMANDS[args.command](args) or 0)
    except LongdpmError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except BrokenPipeError:  # output piped into `head` and closed: not an error
        sys.stderr.close()
        return 0
    except KeyboardInterrupt:
        print("interrupted: committed units are kept; rerun the same command to resume", file=sys.stderr)
        return 130
    except Exception:  # noqa: BLE001 - internal failure: keep the traceback, point to it
        log_dir = Path(getattr(args, "out", None) or getattr(args, "run_dir", None) or getattr(args, "store", None)
                       or tempfile.gettempdir())
        if not log_dir.is_dir():
            log_dir = Path(tempfile.gettempdir())
        log_dir = log_dir / "logs" if log_dir.name != "logs" else log_dir
        log_dir.mkdir(parents=True, exist_ok=True)
        path = log_dir / f"crash-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.log"
        path.write_text(f"argv: {sys.argv}\n\n{traceback.format_exc()}")
        print(f"internal error: {sys.exc_info()[1]!r}; traceback in {path}. Committed units are kept; "
              "rerun the same command to resume, and report the log if it persists", file=sys.stderr)
        return 2


def cmd_run(args) -> int:
    from pipeline.params import Runtime
    from workflows import local

    overrides = list(args.overrides)
    if args.predictor:
        overrides.append(f"predict.predictor={args.predictor}")
    for flag, key in (("image_topic", "image_topic"), ("depth_topic", "depth_topic"),
                      ("calibration_topic", "calibration_topic")):
        if getattr(args, flag):
            overrides.append(f"source.{key}={json.dumps(getattr(args, flag))}")
    rs = local.setup(args.input, args.out, args.config, overrides)
    summary = local.run(rs, Runtime(device=args.device, progress=args.progress), until=args.until)
    if args.keep != "all":
        from workflows.gc import gc, human_bytes

        summary["gc"] = gc(rs.store.root, args.keep,
                           on_wait=lambda holder: print(f"waiting: {rs.store.root} is in use by {holder}"))
        print(f"gc --keep {args.keep}: freed {human_bytes(summary['gc']['bytes_freed'])}, "
              f"{human_bytes(summary['gc']['bytes_after'])} kept")
    if args.until in (None, "fuse"):
        print(f"outputs in {rs.store.root} (open fuse/video/world.mcap in Foxglove with "
              f"workflows/layouts/world.json); peak RSS {summary['peak_rss_mb']:.0f} MB")
    else:
        print(f"outputs in {rs.store.root}, up to {args.until}; peak RSS {summary['peak_rss_mb']:.0f} MB")
    if args.summary_json:
        from pipeline.atomic import write_text_atomic

        write_text_atomic(args.summary_json, json.dumps(summary, indent=2))
    return 0


def cmd_batch(args) -> int:
    from workflows.batch import BatchOptions, run_batch

    opts = BatchOptions(store=Path(args.store), workers=args.workers, gpu_workers=args.gpu_workers,
                        scheduler=args.scheduler, config=args.config, overrides=tuple(args.overrides),
                        device=args.device, progress=args.progress, dashboard=args.dashboard,
                        evaluate=not args.no_eval, max_active=args.max_active, keep=args.keep,
                        until=args.until)
    summary = run_batch(args.inputs, opts)
    if args.summary_json:
        from pipeline.atomic import write_text_atomic

        write_text_atomic(args.summary_json, json.dumps(summary, indent=2))
    for name in summary["failed"]:
        print(f"failed: {name}: {summary['videos'][name]['error']}", file=sys.stderr)
    ok = len(summary["videos"]) - len(summary["failed"])
    print(f"{ok} ok, {len(summary['failed'])} failed; {summary['executed']} units executed, {summary['cached']} "
          f"reused in {summary['wall_seconds']:.1f} s; report {summary['reports']['markdown']}")
    return 1 if summary["failed"] else 0


def cmd_status(args) -> int:
    from workflows import local
    from workflows.gc import human_bytes, stage_bytes

    rs = local.setup_from_run_dir(args.run_dir)
    planned = local.plan_all(rs, local.n_chunks(rs.store))
    sizes = stage_bytes(rs.store.root)
    rows = {}
    for stage in local.STAGES:
        units = planned.get(stage.name)
        if units is None:
            rows[stage.name] = {"state": "missing", "cause": "upstream chunk not computed", "units": 0,
                                "bytes": sizes.get(stage.name, 0)}
            continue
        bad = [u for u in units if u.state != "fresh"]
        state = "fresh" if not bad else ("missing" if all(u.state == "missing" for u in bad) else "stale")
        rows[stage.name] = {"state": state, "cause": bad[0].cause if bad else "", "units": len(units),
                            "not_fresh": len(bad), "bytes": sizes.get(stage.name, 0)}
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        for name, r in rows.items():
            extra = f" ({r['cause']}; {r.get('not_fresh', 0)}/{r['units']} units" if r["state"] != "fresh" else \
                f" ({r['units']} units"
            print(f"{name}: {r['state']}{extra}, {human_bytes(r['bytes'])})")
        print(f"total: {human_bytes(sum(sizes.values()))}")
    return 0


def cmd_gc(args) -> int:
    from workflows.gc import gc, human_bytes

    r = gc(args.run_dir, args.keep, on_wait=lambda holder: print(f"waiting: {args.run_dir} is in use by {holder}"))
    for name, s in r["stages"].items():
        print(f"{name}: freed {human_bytes(s['freed'])} ({s['freed']} bytes; {human_bytes(s['before'])} -> "
              f"{human_bytes(s['after'])})")
    print(f"total: freed {human_bytes(r['bytes_freed'])} ({r['bytes_freed']} bytes; {human_bytes(r['bytes_before'])}"
          f" -> {human_bytes(r['bytes_after'])}), keep {r['keep']}")
    return 0


def cmd_export(args) -> int:
    from workflows.evaluate import export_tum

    n = export_tum(args.run_dir, args.tum)
    print(f"wrote {n} poses to {args.tum}")
    return 0


def cmd_predictions(args) -> int:
    from workflows.predictions import export_predictions

    r = export_predictions(args.run_dir, args.out_dir, args.format)
    print(f"wrote {r['chunks']} chunk files ({r['format']}, {r['bytes'] / 1e6:.1f} MB) to {r['out_dir']}; use them "
          f"with --predictor precomputed --set predict.precomputed.dir={r['out_dir']}")
    return 0


def cmd_eval(args) -> int:
    from workflows.evaluate import evaluate_run, evaluate_tum_files, format_metrics

    if args.gt_tum or args.est_tum:
        if not (args.gt_tum and args.est_tum):
            raise LongdpmError("pass both --gt-tum GT.txt and --est-tum EST.txt")
        metrics = evaluate_tum_files(args.gt_tum, args.est_tum, "se3" if args.se3 else "sim3")
    elif args.run_dir:
        metrics = evaluate_run(args.run_dir, "se3" if args.se3 else "sim3", two_view=not args.no_two_view,
                               device=args.device)
    else:
        raise LongdpmError("pass a RUN_DIR, or --gt-tum GT.txt --est-tum EST.txt")
    print(json.dumps(metrics) if args.json else format_metrics(metrics))
    return 0


def cmd_synth(args) -> int:
    from stages.synth.writer import synthesize

    info = synthesize(args.out, args.scene, args.frames, args.seed, args.width, args.height,
                      image_format=args.image_format, sensor_depth=not args.no_depth, sensor=args.sensor,
                      motion_blur=args.motion_blur)
    print(f"wrote {args.out}: {args.frames} frames of {args.scene} at {args.width}x{args.height} ({args.sensor}) "
          f"in {info['wall_seconds']:.1f} s ({info['synth_frames_per_second']:.0f} frames/s)")
    return 0


def cmd_config(args) -> int:
    from pipeline import config as config_mod
    from workflows.graph import sections

    params = config_mod.resolve(sections(), args.config, args.overrides)
    desc = config_mod.describe(params)
    if args.json:
        print(json.dumps(desc, indent=2))
        return 0
    for section, items in desc.items():
        print(f"{section}:")
        for name, d in items.items():
            print(f"  {name} = {json.dumps(d['value'])}  # {d['description']}")
    return 0


def cmd_import(args) -> int:
    from stages.io import importers

    kw = dict(max_frames=args.max_frames, fx=args.fx, fy=args.fy, cx=args.cx, cy=args.cy)
    if args.importer == "frames":
        kw["fps"] = args.fps
    fn = {"tum": importers.import_tum, "sevenscenes": importers.import_sevenscenes,
          "frames": importers.import_frames}[args.importer]
    info = fn(args.src, args.out, **kw)
    extras = ", ".join(k for k in ("with_depth", "with_gt") if info.get(k))
    print(f"wrote {args.out}: {info['frames']} frames {info['width']}x{info['height']}"
          f"{' (' + extras + ')' if extras else ''}" + "".join(f"; {n}" for n in info.get("notes") or []))
    return 0


def cmd_bench(args) -> int:
    if args.bench_command == "ablation":
        from workflows import bench_ablation

        unknown = sorted(set(args.variants) - set(bench_ablation.VARIANTS))
        if unknown:
            raise ConfigError(f"unknown --variants {', '.join(unknown)} (known: {', '.join(bench_ablation.VARIANTS)})")
        bench_ablation.run_benchmark(Path(args.out), args.frames, args.seeds, args.lengths, args.overlap, args.width,
                                     args.height, args.scenes, args.variants, args.overrides, args.jobs)
        print(f"wrote {Path(args.out) / 'ablation.md'} and ablation.png")
        return 0
    from workflows.bench_registration import run_benchmark

    run_benchmark(Path(args.out), args.frames, args.seeds, args.width, args.height, args.scenes,
                  overrides=args.overrides)
    print(f"wrote {Path(args.out) / 'registration.md'} and registration.png")
    return 0


def cmd_demo(args) -> int:
    from workflows.demo import run_demo

    run_demo(Path(args.out))
    return 0


COMMANDS = {"run": cmd_run, "batch": cmd_batch, "status": cmd_status, "export": cmd_export, "eval": cmd_eval, "synth": cmd_synth,
            "gc": cmd_gc, "config": cmd_config, "demo": cmd_demo, "bench": cmd_bench,
            "import": cmd_import, "predictions": cmd_predictions}
