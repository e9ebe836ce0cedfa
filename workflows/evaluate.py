"""``longdpm export`` and ``longdpm eval``: camera poses out as TUM, metrics against ground truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pipeline.atomic import write_text_atomic
from pipeline.errors import InputError
from pipeline.store import RunStore
from schemas.tables import column, poses_from_columns, read_table


def run_poses(run_dir: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """log_time_ns (N,), T_world_cam (N, 4, 4), owning chunk (N,) from the committed fuse output."""
    t = read_table(RunStore(run_dir).output("fuse", "video", "poses.parquet"), "poses")
    return column(t, "log_time_ns").astype(np.int64), poses_from_columns(t), column(t, "chunk").astype(int)


def export_tum(run_dir: str | Path, path: str | Path) -> int:
    from stages.io.tum import write_tum

    times, T, _ = run_poses(run_dir)
    write_tum(path, times / 1e9, T)
    return len(times)


def boundary_jump(run_dir: str | Path) -> float:
    """Mean world-frame distance between the camera centres of each overlap frame as placed by both chunks.

    Needs no ground truth; in world units (the first chunk's arbitrary scale).
    """
    from stages.io.transforms import read_sim3s
    from stages.io.pointmaps import read_cameras

    store = RunStore(run_dir)
    chunks = read_table(store.output("chunk", "video", "chunks.parquet"), "chunks")
    n = len(chunks)
    if n < 2:
        return 0.0
    S_world = read_sim3s(store.output("fuse", "video", "chunk_to_world.parquet"), "chunk_to_world")
    placed = []
    for k in range(n):
        frames, _, T, _ = read_cameras(store.output("predict", f"chunk-{k:05d}", "cameras.parquet"))
        placed.append({int(f): S_world[k].apply_to_pose(T[j])[:3, 3] for j, f in enumerate(frames)})
    jumps = [np.linalg.norm(placed[k][f] - placed[k + 1][f]) for k in range(n - 1)
             for f in placed[k] if f in placed[k + 1]]
    return float(np.mean(jumps))


def evaluate_run(run_dir: str | Path, align: str = "sim3", tracking: bool = True, two_view: bool = True,
                 device: str = "cpu") -> dict:
    """Metrics of a run against its log's /gt/ poses; writes eval/metrics.json and eval/trajectory.png
    (eval/metrics_se3.json and eval/trajectory_se3.png for ``align="se3"``). On logs with scene ground truth
    (``longdpm synth``) and ``tracking``, the dense tracking and association metrics of
    ``workflows.tracking_eval`` too (each snippet is Sim(3)-fitted on its first frame, whatever ``align``), and with
    ``two_view`` the predictor's two-view EPE (``workflows.two_view_eval``, run on ``device``)."""
    from stages.eval.plot import plot_trajectory_topdown
    from stages.geometry.trajectory_metrics import evaluate_poses
    from stages.io.ground_truth import has_ground_truth, has_scene_ground_truth, read_gt_poses

    store = RunStore(run_dir)
    source = store.read_run_info()["source"]
    times, T_est, _ = run_poses(run_dir)
    if not has_ground_truth(source):
        raise InputError(f"{source} has no ground truth (/gt/ topics); compare TUM files instead with "
                         "`longdpm eval --gt-tum GT.txt --est-tum EST.txt`")
    gt_times, T_gt = read_gt_poses(source)
    try:
        ev = evaluate_poses(gt_times / 1e9, T_gt, times / 1e9, T_est, align=align)
    except ValueError as e:
        raise InputError(f"cannot evaluate {run_dir}: {e}") from e
    metrics = dict(ev.metrics, align=align)
    jump = boundary_jump(run_dir)
    metrics["boundary_jump_world"] = jump
    metrics["boundary_jump"] = jump * float(ev.alignment.scale)  # in ground-truth units (metres)
    if tracking and has_scene_ground_truth(source):
        from workflows.tracking_eval import tracking_metrics

        metrics.update(tracking_metrics(run_dir, source))
        if two_view:
            from workflows.two_view_eval import two_view_metrics

            metrics.update(two_view_metrics(run_dir, device))
    out = store.root / "eval"
    out.mkdir(parents=True, exist_ok=True)
    suffix = "" if align == "sim3" else f"_{align}"  # the default alignment keeps the plain names
    write_text_atomic(out / f"metrics{suffix}.json", json.dumps(metrics, indent=2, sort_keys=True))
    png = out / f"trajectory{suffix}.png"
    plot_trajectory_topdown(png, ev.positions_ref, ev.positions_est_aligned,
                            f"{Path(source).name}: estimate ({align}-aligned) vs ground truth", metrics)
    metrics["report"] = str(png)
    return metrics


def evaluate_tum_files(gt_path: str | Path, est_path: str | Path, align: str = "sim3") -> dict:
    from stages.geometry.trajectory_metrics import pose_metrics
    from stages.io.tum import read_tum

    t_gt, T_gt = read_tum(gt_path)
    t_est, T_est = read_tum(est_path)
    try:
        return pose_metrics(t_gt, T_gt, t_est, T_est, align=align)
    except ValueError as e:
        raise InputError(f"cannot compare {est_path} with {gt_path}: {e}") from e


def format_metrics(m: dict) -> str:
    rows = [("ATE (RMSE)", "ate"), ("RPE trans (RMSE)", "rpe_trans"), ("RPE rot (deg, RMSE)", "rpe_rot_deg"),
            ("boundary jump", "boundary_jump"), ("tracking EPE (10 frames)", "tracking_epe"),
            ("  on moving pixels", "tracking_epe_dynamic"), ("  across a boundary", "tracking_epe_cross"),
            ("  within a chunk", "tracking_epe_within"), ("  if nothing moved", "tracking_epe_no_motion"),
            ("long-range EPE", "long_range_epe"), ("id continuity", "id_continuity"),
            ("id switch rate", "id_switch_rate"), ("assoc precision", "assoc_precision"),
            ("assoc recall", "assoc_recall"), ("two-view EPE, margin 8", "two_view_epe_m8"),
            ("two-view EPE, margin 16", "two_view_epe_m16"),
            ("matched poses", "matched"), ("alignment scale", "scale")]
    lines = [f"{label:<26}{m[key]:.6g}" for label, key in rows if key in m]
    if "report" in m:
        lines.append(f"{'report':<26}{m['report']}")
    return "\n".join(lines)
