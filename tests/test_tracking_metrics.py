"""Dense tracking EPE: planted errors come back exactly, and an error-free oracle run scores zero end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest

from stages.geometry.tracking_metrics import chunk_tracking_error

T, H, W = 5, 6, 8


def planted_tracks(seed: int = 0):
    rng = np.random.default_rng(seed)
    depth = rng.uniform(2.0, 4.0, (H, W))
    v, u = np.mgrid[0:H, 0:W]
    X0 = np.stack([(u - W / 2) / 5 * depth, (v - H / 2) / 5 * depth, depth], axis=-1)
    dynamic = np.zeros((H, W), bool)
    dynamic[1:4, 2:6] = True
    gt = np.repeat(X0[None], T, axis=0)
    gt[:, dynamic] += np.arange(T)[:, None, None] * np.array([0.1, 0.0, 0.05])  # the object moves
    return gt, dynamic, depth


def test_planted_offset_is_the_epe_and_median_scaling_removes_the_chunk_scale():
    gt, dynamic, depth = planted_tracks()
    pred = gt + np.array([0.03, 0.0, 0.04])  # every point 5 cm off
    e = chunk_tracking_error(pred, gt, dynamic, depth, median_scale=False).metrics()
    assert e["tracking_epe"] == pytest.approx(0.05) and e["tracking_epe_dynamic"] == pytest.approx(0.05)
    assert e["tracking_points"] == T * H * W
    # the no-motion reference is the object's mean displacement on moving pixels, zero elsewhere
    still = chunk_tracking_error(gt.copy(), gt, dynamic, depth, median_scale=False).metrics()
    speed = np.linalg.norm([0.1, 0.0, 0.05])
    assert still["tracking_epe"] == 0.0
    assert still["tracking_epe_no_motion_dynamic"] == pytest.approx(np.mean(np.arange(T)) * speed)
    assert still["tracking_epe_no_motion"] == pytest.approx(np.mean(np.arange(T)) * speed * dynamic.mean())
    exact = chunk_tracking_error(3.7 * gt, gt, dynamic, depth, median_scale=True).metrics()
    assert exact["tracking_epe"] < 1e-9
    assert chunk_tracking_error(3.7 * gt, gt, dynamic, depth, median_scale=False).metrics()["tracking_epe"] > 1.0


def test_unknown_ground_truth_is_skipped_and_shapes_are_checked():
    gt, dynamic, depth = planted_tracks()
    gt[2, 0, 0] = np.nan
    e = chunk_tracking_error(gt.copy(), gt, dynamic, depth, median_scale=False)
    assert e.n_all == T * H * W - 1 and e.sum_all == 0.0
    with pytest.raises(ValueError, match="tracking shapes"):
        chunk_tracking_error(gt[:2], gt, dynamic, depth, median_scale=False)


def test_error_free_oracle_run_tracks_exactly(tiny_logs, tmp_path, capsys):
    from pipeline.cli import main

    log, run_dir = tiny_logs("kubric"), tmp_path / "exact"
    zero = ["pose_rot_deg", "pose_trans_rel", "camera_rot_deg", "camera_trans_rel", "camera_dynamic_gain", "iid_std",
            "field_std", "scale_drift", "boundary_std", "dynamic_std", "dynamic_offset_rel", "dynamic_rot_deg",
            "temporal_jitter", "focal_error"]
    sets = [a for k in zero for a in ("--set", f"predict.oracle.{k}=0")]
    assert main(["run", str(log), "--out", str(run_dir), "--progress", "off", *sets]) == 0
    capsys.readouterr()
    assert main(["eval", str(run_dir), "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["tracking_epe"] < 1e-4 and m["tracking_epe_dynamic"] < 1e-4
    assert m["tracking_epe_no_motion_dynamic"] > 100 * max(m["tracking_epe_dynamic"], 1e-6)


def test_far_pixels_are_not_scored():
    gt, dynamic, depth = planted_tracks()
    depth[0, 0] = 100.0 * np.median(depth)  # sky: a sensor clamps it, the metric leaves it out
    pred = gt.copy()
    pred[:, 0, 0] += 50.0
    e = chunk_tracking_error(pred, gt, dynamic, depth, median_scale=False)
    assert e.n_all == T * (H * W - 1) and e.sum_all == 0.0
