"""Dense tracking EPE of a snippet: planted errors come back exactly, the first-frame Sim(3) removes only what it
should; the error-free oracle run end to end is in test_tracks_e2e.py."""

from __future__ import annotations

import numpy as np
import pytest

from stages.geometry.sim3 import Sim3
from stages.geometry.tracking_metrics import snippet_tracking_error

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
