"""The rgbd-flow predictor recovers camera motion, point maps and moving pixels of synthetic RGB-D logs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.errors import InputError
from schemas.pairs import required_pairs
from stages.geometry.rest_pose import points_at_time
from stages.io.ground_truth import read_gt_frames
from stages.io.source_log import SourceLog
from stages.predictors.base import ChunkInput, validate_prediction
from stages.predictors.rgbd_flow import RgbdFlowParams, RgbdFlowPredictor

W, H, S = 128, 96, 16
FIRST = 100  # global index of the chunk's first frame: pairs use global frame numbers
PAIRS = required_pairs((FIRST, FIRST + S - 1), (FIRST - 12, FIRST + 3), (FIRST + 12, FIRST + 27))


def _chunk(path) -> ChunkInput:
    log = SourceLog(path)
    times = log.frame_times()
    frames = log.read_frames(int(times[0]), int(times[S - 1]))
    return ChunkInput(chunk=3, frames=np.arange(FIRST, FIRST + S), log_time_ns=np.asarray(times[:S]),
                      rgb=np.stack([f.rgb for f in frames]), depth_m=np.stack([f.depth_m for f in frames]),
                      K=np.stack([f.K for f in frames]), source_path=str(path))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """scene name -> (chunk, ground-truth frames, prediction, state), computed once per scene."""
    from stages.synth.writer import synthesize

    root = tmp_path_factory.mktemp("rgbd")
    cache = {}

    def get(name: str):
        if name not in cache:
            path = root / f"{name}.mcap"
            synthesize(str(path), name, S, 1, W, H, sensor="ideal")  # the accuracy bounds assume exact depth
            chunk = _chunk(path)
            gt = read_gt_frames(path, int(chunk.log_time_ns[0]), int(chunk.log_time_ns[-1]))
            pred, state = RgbdFlowPredictor(RgbdFlowParams(), num_threads=2).analyse(chunk, PAIRS)
            cache[name] = (chunk, gt, pred, state)
        return cache[name]

    return get


def _rot_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def _gt_points(gt, i: int, t: int) -> np.ndarray:
    """Ground truth P_i(t) in the chunk frame (first camera), metres, (H, W, 3) (the log's size)."""
    T_chunk_world = np.linalg.inv(gt[0].T_world_cam)
    X = points_at_time(gt[i].rest_xyz, gt[i].object_id, gt[t].world_from_rest).reshape(-1, 3)
    return (X @ T_chunk_world[:3, :3].T + T_chunk_world[:3, 3]).reshape(*gt[i].depth_m.shape, 3)


def _dynamic(g) -> np.ndarray:
    return np.isin(g.object_id, list(g.dynamic_ids))


@pytest.mark.parametrize("name", ["odyssey", "driving"])
def test_camera_poses_match_ground_truth(scene, name):
    chunk, gt, pred, _ = scene(name)
    validate_prediction(pred, chunk, PAIRS, "rgbd-flow")
    assert np.allclose(pred.T_chunk_cam[0], np.eye(4))
    T_gt = np.linalg.inv(gt[0].T_world_cam) @ np.stack([g.T_world_cam for g in gt])
    depth = float(np.median(gt[0].depth_m))
    for j in range(1, S):
        E = np.linalg.inv(T_gt[j]) @ pred.T_chunk_cam[j]  # metric: no scale to fit
        assert _rot_deg(E[:3, :3]) < 1.5, (name, j)
        assert np.linalg.norm(E[:3, 3]) < 0.05 * depth, (name, j)


@pytest.mark.parametrize("name", ["odyssey", "driving"])
def test_own_time_points_match_depth_lifted_ground_truth(scene, name):
    chunk, gt, pred, _ = scene(name)
    for j in range(S):
        g = gt[j]
        near = g.depth_m < 80.0  # the driving sky is beyond max_depth_m (clamped, confidence ~1)
        err = np.linalg.norm(pred.points[(FIRST + j, FIRST + j)] - _gt_points(gt, j, j), axis=-1) / g.depth_m
        assert np.median(err[near]) < 0.04, (name, j)
        assert np.mean(err[near] < 0.1) > 0.9, (name, j)
        assert np.all(pred.confidence[(FIRST + j, FIRST + j)][~near] < 1.01)


def test_reference_row_tracks_follow_the_points(scene):
    chunk, gt, pred, _ = scene("odyssey")
    dyn = _dynamic(gt[0])
    for t in (1, 4, 8, 15):
        c = pred.confidence[(FIRST, FIRST + t)]
        err = np.linalg.norm(pred.points[(FIRST, FIRST + t)] - _gt_points(gt, 0, t), axis=-1) / gt[0].depth_m
        confident = c > np.median(c)
        # at 128 x 96 the chunk-local drift grows by ~0.2 % of the depth per frame
        assert np.median(err[confident & ~dyn]) < 0.005 + 0.0025 * t, t
        # the confidence orders the errors: the least confident quarter is clearly worse
        q = np.quantile(c, [0.25, 0.75])
        assert err[c <= q[0]].mean() > 1.5 * err[c >= q[1]].mean(), t


def test_dynamic_flags_find_moving_objects(scene):
    chunk, gt, pred, state = scene("kubric")
    validate_prediction(pred, chunk, PAIRS, "rgbd-flow")
    flagged = state.dynamic
    truth = np.stack([_dynamic(g) for g in gt])
    precision = (flagged & truth).sum() / max(flagged.sum(), 1)
    recall = (flagged & truth).sum() / truth.sum()
    assert precision > 0.6 and precision > 1.5 * truth.mean(), (precision, truth.mean())
    assert recall > 0.3, recall
    # flagged pixels are less confident, and moving objects are less confident than the static scene
    own = np.stack([pred.confidence[(FIRST + j, FIRST + j)] for j in range(S)])
    assert np.median(own[flagged]) < 0.5 * np.median(own[~flagged])
    assert np.median(own[truth]) < np.median(own[~truth])


def test_moving_points_move_static_points_stay(scene):
    chunk, gt, pred, state = scene("kubric")
    for t in (1, 2):
        P, P0 = pred.points[(FIRST, FIRST + t)], pred.points[(FIRST, FIRST)]
        c = pred.confidence[(FIRST, FIRST + t)]
        moved = np.linalg.norm(P - P0, axis=-1) / gt[0].depth_m
        gt_moved = np.linalg.norm(_gt_points(gt, 0, t) - _gt_points(gt, 0, 0), axis=-1) / gt[0].depth_m
        tracked = c > 1.5  # not the static fall-back of a lost track
        static, moving = tracked & (gt_moved < 1e-6), tracked & (gt_moved > 0.05)
        # a sample, not a bound: movers' edge pixels, which the dynamic test cannot measure, are lost tracks
        assert moving.sum() > 50, t
        assert np.median(moved[static]) < 0.01, t
        # DIS under-estimates the fast kubric objects' flow (~0.5-0.7 of their motion at this size)
        assert np.median(moved[moving]) > 0.35 * np.median(gt_moved[moving]), t
        assert np.median(moved[moving]) > 5 * np.median(moved[static]), t


@pytest.fixture(scope="module")
def chained(scene):
    """scene name -> the same chunk's poses by chained frame-to-frame odometry (no window solve, window_gaps=())."""
    cache = {}

    def get(name: str):
        if name not in cache:
            cache[name] = RgbdFlowPredictor(RgbdFlowParams(window_gaps=()), num_threads=2).predict(
                scene(name)[0], PAIRS).T_chunk_cam
        return cache[name]

    return get


def _translation_errors(gt, T_chunk_cam: np.ndarray) -> tuple[float, float]:
    """Max position error over the chunk (m) and the chunk-end translation's length ratio along the truth."""
    T_gt = np.linalg.inv(gt[0].T_world_cam) @ np.stack([g.T_world_cam for g in gt])
    err = np.linalg.norm((np.linalg.inv(T_gt) @ T_chunk_cam)[:, :3, 3], axis=1).max()
    t_gt, t = T_gt[-1, :3, 3], T_chunk_cam[-1, :3, 3]
    return float(err), float(t @ t_gt / (t_gt @ t_gt))


@pytest.mark.parametrize("name", ["odyssey", "kubric"])
def test_window_solve_removes_the_moving_objects_translation_bias(scene, chained, name):
    # per frame pair the crowd / the kicked objects move about as far as the camera, inside the RANSAC
    # threshold: chained frame-to-frame odometry takes them in and comes out short (0.70-0.84 of the
    # translation here); the window solve's long-baseline static test keeps them out of its edges
    chunk, gt, pred, state = scene(name)
    err, gain = _translation_errors(gt, pred.T_chunk_cam)
    err_chained, gain_chained = _translation_errors(gt, chained(name))
    assert err < 0.5 * err_chained, (err, err_chained)
    assert abs(gain - 1) < 0.06 and abs(gain - 1) < 0.5 * abs(gain_chained - 1), (gain, gain_chained)
    edges = set(state.window_edges)  # every consecutive edge and the longest gap's were measured
    assert {(a, a + 1) for a in range(S - 1)} <= edges and (0, 8) in edges and len(edges) > 2 * (S - 1), edges
    assert np.array_equal(state.chained[0], np.eye(4))
    err_init, _ = _translation_errors(gt, state.chained)  # the solve, not its initialisation, removes the bias
    assert err < 0.5 * err_init, (err, err_init)


@pytest.mark.parametrize("name", ["odyssey", "kubric"])
def test_static_test_rejects_moving_pixels(scene, name):
    chunk, gt, pred, state = scene(name)
    usable = (state.depth_ok & ~state.edge).reshape(S, -1)
    dyn = np.stack([_dynamic(g) for g in gt]).reshape(S, -1)
    among_usable = np.mean([dyn[j][usable[j]].mean() for j in range(S)])
    among_static = np.mean([dyn[j][state.static_pixels[j]].mean() for j in range(S)])
    assert among_usable > 0.2, among_usable  # the scenes are dynamic-heavy
    assert among_static < 0.3 * among_usable, (among_static, among_usable)
    assert min(len(x) for x in state.static_pixels) > 100


def test_invalid_depth_is_filled_with_low_confidence(scene):
    chunk, gt, _, _ = scene("odyssey")
    depth = chunk.depth_m.copy()
    depth[:, 20:40, 30:60] = 0.0
    depth[3, :, :] = np.where(np.arange(W)[None] % 7 == 0, np.nan, depth[3])
    holed = dataclasses.replace(chunk, depth_m=depth)
    pred = RgbdFlowPredictor(RgbdFlowParams()).predict(holed, PAIRS)
    validate_prediction(pred, holed, PAIRS, "rgbd-flow")
    c = pred.confidence[(FIRST + 5, FIRST + 5)]
    assert np.all(c[20:40, 30:60] < 1.01) and np.median(c) > 5.0
    z = pred.points[(FIRST + 5, FIRST + 5)]
    assert np.isfinite(z).all()


@pytest.mark.parametrize("gaps", [(), (1, 4, 8)])
def test_a_frame_without_any_depth_is_survived_with_and_without_the_window_solve(scene, gaps):
    """A whole-frame depth dropout: no samples to track from it; the graph keeps its chained motion there."""
    chunk, gt, _, _ = scene("odyssey")
    depth = chunk.depth_m.copy()
    depth[5] = 0.0
    dropped = dataclasses.replace(chunk, depth_m=depth)
    pred = RgbdFlowPredictor(RgbdFlowParams(window_gaps=gaps)).predict(dropped, PAIRS)
    validate_prediction(pred, dropped, PAIRS, "rgbd-flow")
    assert np.isfinite(pred.T_chunk_cam).all()
    assert np.all(pred.confidence[(FIRST + 5, FIRST + 5)] < 1.01)


def test_missing_depth_or_intrinsics_raise_one_line_input_error(scene):
    chunk = scene("odyssey")[0]
    predictor = RgbdFlowPredictor(RgbdFlowParams())
    with pytest.raises(InputError, match="needs a depth topic; pass --depth-topic or use a monocular predictor"):
        predictor.predict(dataclasses.replace(chunk, depth_m=None), PAIRS)
    with pytest.raises(InputError, match="intrinsics"):
        predictor.predict(dataclasses.replace(chunk, K=None), PAIRS)


def test_deterministic_and_thread_count_independent(scene):
    chunk, _, pred, _ = scene("kubric")
    again = RgbdFlowPredictor(RgbdFlowParams(), num_threads=1).predict(chunk, PAIRS)
    assert np.array_equal(pred.T_chunk_cam, again.T_chunk_cam)
    for key in PAIRS:
        assert np.array_equal(pred.points[key], again.points[key]), key
        assert np.array_equal(pred.confidence[key], again.confidence[key]), key


def test_short_chunks(scene):
    chunk = scene("odyssey")[0]
    for n in (1, 2):
        short = dataclasses.replace(chunk, frames=chunk.frames[:n], log_time_ns=chunk.log_time_ns[:n],
                                    rgb=chunk.rgb[:n], depth_m=chunk.depth_m[:n], K=chunk.K[:n])
        pairs = required_pairs((FIRST, FIRST + n - 1), None, None)
        pred = RgbdFlowPredictor(RgbdFlowParams()).predict(short, pairs)
        validate_prediction(pred, short, pairs, "rgbd-flow")


def test_every_param_is_documented():
    from pipeline.params import describe_fields

    assert all(describe_fields(RgbdFlowParams).values())
    with pytest.raises(ValueError):
        RgbdFlowParams(min_depth_m=5.0, max_depth_m=1.0)
    with pytest.raises(ValueError, match="contain 1"):
        RgbdFlowParams(window_gaps=(2, 4))
    with pytest.raises(ValueError, match="icp_iterations"):
        RgbdFlowParams(icp_iterations=0)
    RgbdFlowParams(icp_iterations=0, window_gaps=())


@pytest.mark.parametrize("name", ["odyssey", "kubric"])
def test_static_tracks_stay_at_their_source_point_and_movers_move(scene, name):
    chunk, gt, pred, _ = scene(name)
    unsnapped = RgbdFlowPredictor(RgbdFlowParams(static_snap_rel=0), num_threads=2).predict(chunk, PAIRS)
    P0 = pred.points[(FIRST, FIRST)]
    for t in (1, 2, 4):
        P, Pu = pred.points[(FIRST, FIRST + t)], unsnapped.points[(FIRST, FIRST + t)]
        g = _gt_points(gt, 0, t)
        gt_moved = np.linalg.norm(g - _gt_points(gt, 0, 0), axis=-1) / gt[0].depth_m
        tracked = pred.confidence[(FIRST, FIRST + t)] > 1.5  # not the static fall-back of a lost track
        # moving: by half the 0.02 threshold or more (the odyssey crowd moves ~1 % of its depth per frame);
        # clearly moving: by 1.5 x the threshold
        static, moving = tracked & (gt_moved < 1e-6), tracked & (gt_moved > 0.01)
        kept = np.all(P == P0, axis=-1)
        assert kept[static].mean() > 0.8, (t, kept[static].mean())
        # few clearly moving pixels are held (with the dynamic test off, 0.55-0.74 are at t = 1, 2 on kubric)
        assert (kept & tracked)[gt_moved > 0.03].mean() < 0.2, t
        assert np.array_equal(P[~kept], Pu[~kept])  # everything else is the tracked point
        err = lambda Q: np.linalg.norm(Q - g, axis=-1) / gt[0].depth_m  # noqa: E731
        assert err(P)[static].mean() < 0.5 * err(Pu)[static].mean(), t
        # a slow mover held still errs by at most its motion, inside the threshold
        assert err(P)[moving].mean() < 1.2 * err(Pu)[moving].mean(), t


def test_working_resolution_keeps_rays_and_surfaces():
    """Planted: a tilted plane and a depth step rendered at 128 x 96, downsampled to work_max_side 32 / 64 / 96."""
    import cv2

    from stages.geometry.resample import Resample

    K = np.array([[100.0, 0.0, 63.2], [0.0, 101.0, 47.7], [0.0, 0.0, 1.0]])
    x = (np.arange(W) - K[0, 2]) / K[0, 0]
    xr = np.broadcast_to(x[None], (H, W))
    plane = 2.0 / (1.0 - 0.8 * xr)  # z = 2 + 0.8 X (tilted ~39 deg about the camera's y axis)
    step = np.where(np.arange(W)[None] < 63, 1.0, 3.0) * np.ones((H, 1))  # an edge inside a block at 1/2 scale
    depth = np.stack([plane, step]).astype(np.float32)
    depth[0, 8:16, 16:24] = 0.0  # a hole: blocks mostly unmeasured stay unmeasured
    chunk = ChunkInput(chunk=0, frames=np.arange(2), log_time_ns=np.arange(2), rgb=np.zeros((2, H, W, 3), np.uint8),
                       depth_m=depth, K=np.stack([K, K]), source_path="planted")
    for side in (32, 64, 96):
        work, scale = RgbdFlowPredictor(RgbdFlowParams(work_max_side=side))._working(chunk)
        h, w = work.depth_m.shape[1:]
        assert (w, h) == (side, side * H // W) and work.rgb.shape == (2, h, w, 3)
        Kw = work.K[0]
        # the working pixels' rays lifted with the working depth lie on the plane (z = 2 + 0.8 X)
        u, v = np.meshgrid(np.arange(w), np.arange(h))
        z = work.depth_m[0]
        X = (u - Kw[0, 2]) / Kw[0, 0] * z
        on = z > 0
        assert 0 < (~on).sum() <= (8 * side / W + 1) ** 2
        # (a block the hole cuts into gives its measured part's mean, off-centre: not tested)
        whole = cv2.resize((depth[0] > 0).astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) == 1
        # (OpenCV's area weights are exact at integer ratios only: at 3/4 a block's mean sits up to 1/12 px off)
        tol = 5e-4 if W % side == 0 else 2e-3  # (a wrong centre, c s, errs by >= 4e-3 at 1/2 and 1/4)
        assert np.abs(z - 2.0 - 0.8 * X)[whole].max() < tol * z[whole].max(), side
        # a block across the step takes the nearer surface: no mixed depth
        assert set(np.unique(work.depth_m[1])) == {1.0, 3.0}
        # a 3D point projects to the same place with both intrinsics (pixel centres: x_w = (x + 0.5) s - 0.5)
        P = np.array([[0.3, -0.2, 2.0], [-0.5, 0.4, 3.0]])
        full, wk = (P @ K.T)[:, :2] / P[:, 2:], (P @ Kw.T)[:, :2] / P[:, 2:]
        up = Resample((H, W), scale)
        back = up.to_full(wk[None].astype(np.float32))[0]
        assert np.allclose(back, full, atol=1e-4), side
    assert RgbdFlowPredictor(RgbdFlowParams(work_max_side=None))._working(chunk)[1] is None
    assert RgbdFlowParams(work_max_side=64).hashed() != RgbdFlowParams().hashed()


@pytest.fixture(scope="module")
def large(tmp_path_factory):
    """scene name -> (chunk, ground-truth frames, full-resolution prediction) of a 2W x 2H log (the test chunk's
    size is too small to halve: DIS and the window solve lose accuracy below ~160 x 120)."""
    from stages.synth.writer import synthesize

    root = tmp_path_factory.mktemp("rgbd_large")
    cache = {}

    def get(name: str):
        if name not in cache:
            path = root / f"{name}.mcap"
            synthesize(str(path), name, S, 1, 2 * W, 2 * H, sensor="ideal")  # exact depth, as above
            chunk = _chunk(path)
            gt = read_gt_frames(path, int(chunk.log_time_ns[0]), int(chunk.log_time_ns[-1]))
            pred = RgbdFlowPredictor(RgbdFlowParams(work_max_side=None), num_threads=2).predict(chunk, PAIRS)
            cache[name] = (chunk, gt, pred)
        return cache[name]

    return get


@pytest.mark.parametrize("name", ["odyssey", "kubric"])
def test_working_resolution_predicts_the_logs_shape_and_poses(large, name):
    """At half / three quarters of the log's resolution: maps of the log's shape lifted from its depth with its
    intrinsics, poses close to the full-resolution run's, moving pixels still moving and flagged."""
    chunk, gt, full = large(name)
    h, w = chunk.shape_hw
    T_gt = np.linalg.inv(gt[0].T_world_cam) @ np.stack([g.T_world_cam for g in gt])
    depth = float(np.median(gt[0].depth_m))
    err_full = np.linalg.norm((np.linalg.inv(T_gt) @ full.T_chunk_cam)[:, :3, 3], axis=1).max()
    for side in (w // 2, 3 * w // 4):
        pred, state = RgbdFlowPredictor(RgbdFlowParams(work_max_side=side), num_threads=2).analyse(chunk, PAIRS)
        validate_prediction(pred, chunk, PAIRS, "rgbd-flow")
        assert state.depth.shape == (S, side * h // w, side) and np.array_equal(pred.K, chunk.K)
        # measured at 256 x 192: 0.04-0.5 deg and 0.4-3 cm from the full-resolution poses (3.5-4.3 m depth)
        E = np.linalg.inv(full.T_chunk_cam) @ pred.T_chunk_cam
        assert max(_rot_deg(e[:3, :3]) for e in E) < 1.0, side
        assert np.linalg.norm(E[:, :3, 3], axis=1).max() < 0.015 * depth, side
        err = np.linalg.norm((np.linalg.inv(T_gt) @ pred.T_chunk_cam)[:, :3, 3], axis=1).max()
        assert err < max(2 * err_full, 0.015 * depth), (side, err, err_full)
        # own-time maps: the log's depth at each log pixel, lifted with the log's intrinsics
        u, v = np.meshgrid(np.arange(w), np.arange(h))
        for j in (0, 7, S - 1):
            z, Kj = chunk.depth_m[j], chunk.K[j]
            cam = np.stack([(u - Kj[0, 2]) / Kj[0, 0] * z, (v - Kj[1, 2]) / Kj[1, 1] * z, z], -1)
            expect = cam @ pred.T_chunk_cam[j][:3, :3].T + pred.T_chunk_cam[j][:3, 3]
            assert np.allclose(pred.points[(FIRST + j, FIRST + j)], expect, atol=1e-4 * depth), j
        if name == "kubric":  # at the log's pixels: the movers are flagged (less confident) and move
            truth = np.stack([_dynamic(g) for g in gt])
            own = np.stack([pred.confidence[(FIRST + j, FIRST + j)] for j in range(S)])
            assert np.median(own[truth]) < 0.5 * np.median(own[~truth]), side
            for t in (1, 2):
                P, P0 = pred.points[(FIRST, FIRST + t)], pred.points[(FIRST, FIRST)]
                moved = np.linalg.norm(P - P0, axis=-1) / gt[0].depth_m
                gt_moved = np.linalg.norm(_gt_points(gt, 0, t) - _gt_points(gt, 0, 0), axis=-1) / gt[0].depth_m
                # tracked: more confident than any lost track (1 + exp(conf_lost)); a moving pixel's own confidence
                # is lowered by design, so a fixed cut such as 1.5 counted the texture's flow quality instead
                tracked = pred.confidence[(FIRST, FIRST + t)] > 1 + np.exp(RgbdFlowParams().conf_lost)
                moving, static = tracked & (gt_moved > 0.05), tracked & (gt_moved < 1e-6)
                assert moving.sum() > 400, (side, t)
                assert np.median(moved[moving]) > 0.35 * np.median(gt_moved[moving]), (side, t)
                assert np.median(moved[static]) < 0.01, (side, t)
