"""The oracle's errors stay within their documented bounds and have the structure docs/oracle.md states."""

import numpy as np
import pytest

from stages.predictors.oracle import OracleParams
from workflows.oracle_report import oracle_error_stats

EXACT = OracleParams(pose_rot_deg=0, pose_trans_rel=0, camera_rot_deg=0, camera_trans_rel=0, iid_std=0, field_std=0, scale_drift=0, boundary_std=0,
                     dynamic_std=0, dynamic_offset_rel=0, dynamic_rot_deg=0, temporal_jitter=0, focal_error=0)


@pytest.fixture(scope="module")
def stats(tiny_logs):
    return oracle_error_stats(str(tiny_logs("kubric")), OracleParams(), max_chunks=3)


def test_zero_error_knobs_reproduce_ground_truth_up_to_sim3(tiny_logs):
    s = oracle_error_stats(str(tiny_logs("kubric")), EXACT, max_chunks=2)
    assert s["epe"] < 1e-5 and s["cross_chunk_static"] < 1e-5 and s["cross_chunk_dynamic"] < 1e-5


def test_epe_is_of_the_order_vdpm_reaches(stats):
    assert 0.01 < stats["epe"] < 0.06, stats


def test_moving_points_disagree_across_chunks(stats):
    assert stats["cross_chunk_dynamic"] > 3 * stats["cross_chunk_static"], stats


def test_confidence_informative_but_overconfident_on_moving_foreground(stats):
    assert stats["conf_informative"] > 1.3, stats
    assert stats["overconfident_share"] > 0.1, stats


def test_errors_correlated_in_space_and_time(stats):
    assert stats["spatial_corr"] > 0.3, stats
    assert stats["temporal_corr"] > 0.3, stats


def test_same_seed_same_errors(tiny_logs):
    from workflows.oracle_report import chunk_prediction
    from stages.chunk import plan_chunks

    ranges = plan_chunks(40, 16, 4)
    a, _ = chunk_prediction(str(tiny_logs("kubric")), ranges, 1, OracleParams(seed=3))
    b, _ = chunk_prediction(str(tiny_logs("kubric")), ranges, 1, OracleParams(seed=3))
    c, _ = chunk_prediction(str(tiny_logs("kubric")), ranges, 1, OracleParams(seed=4))
    key = (12, 12)
    assert np.array_equal(a.points[key], b.points[key]) and not np.array_equal(a.points[key], c.points[key])


def test_camera_head_absorbs_a_share_of_the_moving_objects_motion(tiny_logs):
    """camera_dynamic_gain: exact cameras at gain 0; the error grows with the gain (linearly for small motions),
    is zero at the chunk's first frame and leaves the point maps untouched."""
    from workflows.oracle_report import chunk_prediction
    from stages.chunk import plan_chunks

    ranges = plan_chunks(40, 16, 4)
    preds = {g: chunk_prediction(str(tiny_logs("kubric")), ranges, 1, EXACT.model_copy(
        update={"camera_dynamic_gain": g, "scale_range": (1.0, 1.0)})) for g in (0.0, 0.5, 1.0)}
    gt = preds[0.0][1]
    T_true = np.linalg.inv(gt[0].T_world_cam) @ np.stack([g.T_world_cam for g in gt])
    err = {g: np.linalg.norm(p.T_chunk_cam[:, :3, 3] - T_true[:, :3, 3], axis=1) for g, (p, _) in preds.items()}
    assert err[0.0].max() < 1e-9
    assert err[1.0][0] < 1e-9 and err[1.0][-1] > 1e-3
    np.testing.assert_allclose(err[0.5][1:], 0.5 * err[1.0][1:], rtol=0.05)
    key = next(iter(preds[1.0][0].points))
    assert np.array_equal(preds[0.0][0].points[key], preds[1.0][0].points[key])
