"""Dense tracking EPE of a snippet: planted errors come back exactly, the first-frame Sim(3) removes only what it
should; the error-free oracle run end to end is in test_tracks_e2e.py."""

from __future__ import annotations

import numpy as np
import pytest

from stages.geometry.sim3 import Sim3
from stages.geometry.tracking_metrics import TWO_VIEW_MAPS, snippet_tracking_error, two_view_errors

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


def test_planted_later_offset_is_the_epe_and_the_first_frame_similarity_removes_scale_and_placement():
    gt, dynamic, depth = planted_tracks()
    pred = gt.copy()
    pred[1:] += np.array([0.03, 0.0, 0.04])  # every later position 5 cm off; the first frame is exact
    e = snippet_tracking_error(pred, gt, dynamic, depth).metrics()
    assert e["tracking_epe"] == pytest.approx(0.05 * (T - 1) / T) and e["tracking_epe_points"] == T * H * W
    assert e["tracking_epe_dynamic"] == pytest.approx(0.05 * (T - 1) / T)
    assert e["tracking_epe_dynamic_points"] == T * dynamic.sum()
    # the no-motion reference is the object's mean displacement on moving pixels, zero elsewhere
    still = snippet_tracking_error(gt.copy(), gt, dynamic, depth).metrics()
    speed = np.linalg.norm([0.1, 0.0, 0.05])
    assert still["tracking_epe"] < 1e-12
    assert still["tracking_epe_no_motion_dynamic"] == pytest.approx(np.mean(np.arange(T)) * speed)
    assert still["tracking_epe_no_motion"] == pytest.approx(np.mean(np.arange(T)) * speed * dynamic.mean())
    S = Sim3.from_quat(3.7, np.array([0.1, -0.2, 0.05, 0.97]) / np.linalg.norm([0.1, -0.2, 0.05, 0.97]),
                       np.array([1.0, -2.0, 0.5]))
    moved = S.apply(gt.reshape(-1, 3)).reshape(gt.shape)  # another world frame and scale: the same tracks
    assert snippet_tracking_error(moved, gt, dynamic, depth).metrics()["tracking_epe"] < 1e-9
    # a later-frame scale error is not absorbed: only the first frame is fitted
    late = moved.copy()
    late[-1] *= 1.1
    assert snippet_tracking_error(late, gt, dynamic, depth).metrics()["tracking_epe"] > 0.01


def test_unknown_ground_truth_is_skipped_and_shapes_are_checked():
    gt, dynamic, depth = planted_tracks()
    gt[2, 0, 0] = np.nan
    e = snippet_tracking_error(gt.copy(), gt, dynamic, depth)
    assert e.n_all == T * H * W - 1 and e.sum_all < 1e-9
    with pytest.raises(ValueError, match="tracking shapes"):
        snippet_tracking_error(gt[:2], gt, dynamic, depth)


def test_far_pixels_are_not_scored():
    gt, dynamic, depth = planted_tracks()
    depth[0, 0] = 100.0 * np.median(depth)  # sky: a sensor clamps it, the metric leaves it out
    pred = gt.copy()
    pred[:, 0, 0] += 50.0
    e = snippet_tracking_error(pred, gt, dynamic, depth)
    assert e.n_all == T * (H * W - 1) and e.sum_all < 1e-9


def test_two_view_planted_offset_of_one_cross_time_map_is_its_epe_and_only_p0t0_is_fitted():
    gt_tracks, _, depth = planted_tracks()
    gt = {"p0t0": gt_tracks[0], "p0t1": gt_tracks[3], "p1t0": gt_tracks[1] + 0.2, "p1t1": gt_tracks[4] + 0.2}
    S = Sim3.from_quat(0.4, np.array([0.0, 0.3, 0.0, 0.95]) / np.linalg.norm([0.0, 0.3, 0.0, 0.95]),
                       np.array([0.5, 0.0, -1.0]))
    pred = {k: S.inverse().apply(v.reshape(-1, 3)).reshape(v.shape) for k, v in gt.items()}  # another frame
    exact = two_view_errors(pred, gt, depth, depth)
    assert set(exact) == set(TWO_VIEW_MAPS) and all(s < 1e-9 * n and n == H * W for s, n in exact.values())
    off = dict(pred)
    off["p1t0"] = S.inverse().apply((gt["p1t0"] + np.array([0.0, 0.06, 0.08])).reshape(-1, 3)).reshape(depth.shape + (3,))
    e = two_view_errors(off, gt, depth, depth)
    assert e["p1t0"][0] / e["p1t0"][1] == pytest.approx(0.1) and e["p0t1"][0] < 1e-9 * H * W
    late = dict(pred)
    late["p0t1"] = pred["p0t1"] * 1.2  # a scale error of a later map is not absorbed
    assert two_view_errors(late, gt, depth, depth)["p0t1"][0] / (H * W) > 0.1
    far = depth.copy()
    far[0, 0] = 100.0
    assert two_view_errors(pred, gt, far, depth)["p0t1"][1] == H * W - 1  # view 0's far pixel is not scored
