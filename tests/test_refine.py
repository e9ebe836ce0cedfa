"""Refined overlap alignment (eq. 5-7): planted transforms, wrong and biased matches, held-out decision."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stages.geometry.refine import MIN_REGION_MATCHES, refine_alignment
from stages.geometry.sim3 import Sim3, umeyama_sim3

UNIT = 4.0  # chunk a's median overlap depth
T = 4
PARAMS = dict(mode="se3", lambda_cam=0.1, min_matches=50, min_regions=2, kernel_rel=0.02, margin=0.1, unit=UNIT)
CENTRES = np.array([[-1.0, 0.2, 4.0], [1.2, 0.5, 3.5], [0.1, -0.9, 5.0], [0.8, -0.4, 2.8]])


def small_rigid(rng, deg, trans):
    """A rigid error: rotation of `deg` degrees about a random axis through the scene centre, then `trans`."""
    axis = rng.normal(size=3)
    R = Rotation.from_rotvec(np.deg2rad(deg) * axis / np.linalg.norm(axis)).as_matrix()
    c = CENTRES[:3].mean(axis=0)
    return Sim3(1.0, R, c - R @ c + np.asarray(trans, dtype=float))


S_TRUE = Sim3(1.3, Rotation.from_euler("xyz", [10, -25, 40], degrees=True).as_matrix(), [0.4, -1.0, 0.3])


def scene(seed=0, n_obj=3, per_obj=120, noise=0.002, bias=None, wrong=None):
    """Matched tracklets of `n_obj` rigidly moving objects seen by both chunks.

    x_a: positions in chunk a (noisy); x_b: the same physical points in chunk b's own frame (x_b = S_TRUE^-1 x_a,
    noisy). ``bias[k]``: a rigid misplacement (Sim3 acting in chunk a's frame) of object k in chunk b's prediction;
    ``wrong[k]``: the same, meaning a wrong transform for that object's matches.
    """
    rng = np.random.default_rng(seed)
    xs, regs = [], []
    for k in range(n_obj):
        local = rng.normal(scale=0.25, size=(per_obj, 3))
        vel = rng.normal(scale=0.05, size=3)
        rot = Rotation.from_rotvec(rng.normal(scale=0.03, size=3))
        frames = [CENTRES[k] + vel * t + (rot ** t).apply(local) for t in range(T)]
        xs.append(np.stack(frames, axis=1))
        regs.append(np.full(per_obj, k))
    clean = np.concatenate(xs)
    region = np.concatenate(regs)
    seen_b = clean.copy()
    for errs in (bias or {}, wrong or {}):
        for k, E in errs.items():
            seen_b[region == k] = E.apply(seen_b[region == k])
    x_a = clean + rng.normal(scale=noise, size=clean.shape)
    x_b = S_TRUE.inverse().apply(seen_b) + rng.normal(scale=noise / S_TRUE.scale, size=clean.shape)
    w = rng.uniform(0.5, 1.5, size=clean.shape[:2])
    cam_a = np.stack([[0.1 * t, 0.05 * np.sin(t), 0.03 * t * t] for t in range(T)])
    cam_b = S_TRUE.inverse().apply(cam_a)
    return dict(x_a=x_a, x_b=x_b, w=w, region=region, cam_a=cam_a, cam_b=cam_b), clean


def err_to_truth(S, clean):
    """Mean ||S p - S_TRUE p|| over the scene's chunk-b points, relative to UNIT."""
    p = S_TRUE.inverse().apply(clean.reshape(-1, 3))
    return float(np.linalg.norm(S.apply(p) - S_TRUE.apply(p), axis=1).mean()) / UNIT


def run(S_static, data, **over):
    return refine_alignment(S_static, **data, **{**PARAMS, **over})


@pytest.fixture
def static_off():
    rng = np.random.default_rng(42)
    return small_rigid(rng, 1.0, [0.03, -0.02, 0.04]).compose(S_TRUE)


# ----------------------------------------------------------------------------------------- correct matches
@pytest.mark.parametrize("mode", ["se3", "sim3"])
def test_correct_matches_refine_towards_truth(static_off, mode):
    data, clean = scene(seed=1)
    res = run(static_off, data, mode=mode)
    assert res.used, res.reason
    assert res.reason.startswith("refined")
    assert res.n_matches == len(clean) and res.n_regions == 3
    assert res.heldout_refined <= 0.9 * res.heldout_static
    e_static, e_ref = err_to_truth(static_off, clean), err_to_truth(res.S_a_b, clean)
    assert e_ref < 0.2 * e_static, (e_static, e_ref)


def test_gross_outlier_matches_barely_move_the_fit(static_off):
    # 5 % of the matches pair a point with an unrelated one (metres off): the Cauchy IRLS all but ignores them.
    data, clean = scene(seed=13)
    rng = np.random.default_rng(13)
    M = len(data["region"])
    bad = rng.choice(M, size=M // 20, replace=False)
    data["x_b"][bad] = data["x_b"][rng.permutation(bad)]
    data["x_b"][bad] += rng.normal(scale=0.5, size=(len(bad), 1, 3))
    res = run(static_off, data)
    assert res.used, res.reason
    assert err_to_truth(res.S_a_b, clean) < 0.05 * err_to_truth(static_off, clean)


def test_margin_demands_a_clear_win(static_off):
    data, _ = scene(seed=1)
    res = run(static_off, data)
    assert res.used
    ratio = res.heldout_refined / res.heldout_static
    loose = run(static_off, data, margin=max(0.0, 1 - 1.5 * ratio))
    strict = run(static_off, data, margin=1 - 0.5 * ratio)
    assert loose.used and not strict.used
    assert "not below (1 - refine_margin" in strict.reason
    assert strict.heldout_refined == res.heldout_refined and strict.S_a_b is static_off


def test_mode_none_returns_static(static_off):
    data, _ = scene(seed=1)
    res = run(static_off, data, mode="none")
    assert res.S_a_b is static_off and not res.used and res.reason == "refine=none"


# ----------------------------------------------------------------------------------------- wrong matches
def test_matches_shuffled_between_objects_rejected(static_off):
    data, _ = scene(seed=2)
    reg = data["region"]
    x_b = data["x_b"].copy()
    x_b[reg == 0], x_b[reg == 1] = data["x_b"][reg == 1], data["x_b"][reg == 0]  # objects 0 and 1 swapped
    data["x_b"] = x_b
    res = run(static_off, data)
    assert not res.used and res.S_a_b is static_off
    assert res.reason.startswith("kept static") and "held-out residual" in res.reason
    assert res.heldout_refined > res.heldout_static


def test_one_object_with_a_wrong_transform_rejected():
    # The static fit is good (0.5 % of depth); object 1's matches agree with a transform 1.5 % off, inside the
    # kernel width, so IRLS cannot discard them: the matches contradict each other and the held-out test sees it.
    rng = np.random.default_rng(3)
    S_static = small_rigid(rng, 0.1, [0.02, 0.0, 0.0]).compose(S_TRUE)
    W = small_rigid(rng, 0.3, [0.0, 0.05, -0.03])
    data, _ = scene(seed=3, n_obj=2, wrong={1: W})
    res = run(S_static, data)
    assert not res.used, res.reason
    assert "not below" in res.reason
    assert np.isfinite(res.heldout_static) and np.isfinite(res.heldout_refined)


def test_per_object_misplacement_rejected_though_in_sample_improves():
    # The predictor misplaces each object rigidly in chunk b; the static transform is exact. A fit on all objects
    # absorbs their mean misplacement, so its residual on those same objects drops (an in-sample test would
    # accept), but it is a worse transform: the held-out objects reveal it.
    bias = {0: Sim3(1.0, np.eye(3), [0.04, 0, 0]), 1: Sim3(1.0, np.eye(3), [0, 0.04, 0]),
            2: Sim3(1.0, np.eye(3), [0, 0, 0.04])}
    data, clean = scene(seed=4, bias=bias)
    res = run(S_TRUE, data)
    pa, pb, w = data["x_a"].reshape(-1, 3), data["x_b"].reshape(-1, 3), data["w"].reshape(-1)
    S_all = umeyama_sim3(pb, pa, w)  # the least-squares fit on all matches
    in_sample = lambda S: np.median(np.linalg.norm(S.apply(pb) - pa, axis=1))  # noqa: E731
    assert in_sample(S_all) < 0.9 * in_sample(S_TRUE)  # an in-sample test would accept it
    assert not res.used, res.reason
    assert res.heldout_refined > res.heldout_static
    assert res.S_a_b is S_TRUE


# ----------------------------------------------------------------------------------------- gates
def test_too_few_matches_kept_static(static_off):
    data, _ = scene(seed=5, per_obj=10)
    res = run(static_off, data)
    assert not res.used and res.S_a_b is static_off
    assert res.n_matches == 30
    assert res.reason == "kept static: 30 matches < refine_min_matches 50"
    assert np.isnan(res.heldout_static) and np.isnan(res.heldout_refined)


def test_one_region_kept_static(static_off):
    data, _ = scene(seed=6)
    data["region"] = np.zeros_like(data["region"])
    res = run(static_off, data)
    assert not res.used and res.n_regions == 1
    assert "< refine_min_regions 2" in res.reason
    # A second "region" below MIN_REGION_MATCHES tracklets does not count either.
    data["region"][: MIN_REGION_MATCHES - 1] = 7
    res = run(static_off, data)
    assert not res.used and res.n_regions == 1


def test_collinear_points_kept_static(static_off):
    data, _ = scene(seed=7)
    rng = np.random.default_rng(7)
    s = rng.uniform(-1, 1, size=data["x_a"].shape[:2])[..., None]
    line_a = np.array([0.0, 0.0, 4.0]) + s * np.array([0.6, 0.3, 0.2])
    data["x_a"] = line_a
    data["x_b"] = S_TRUE.inverse().apply(line_a)
    res = run(static_off, data)
    assert not res.used and res.S_a_b is static_off
    assert "collinear" in res.reason


# ----------------------------------------------------------------------------------------- scale
def test_se3_keeps_scale_exactly_sim3_refits_it():
    rng = np.random.default_rng(8)
    E = small_rigid(rng, 1.0, [0.03, 0.0, -0.02])
    S_static = Sim3(S_TRUE.scale * 1.02, E.compose(S_TRUE).R, E.compose(S_TRUE).t)
    data, clean = scene(seed=8)
    se3 = run(S_static, data, mode="se3")
    assert se3.used, se3.reason
    assert se3.S_a_b.scale == S_static.scale
    assert err_to_truth(se3.S_a_b, clean) < err_to_truth(S_static, clean)
    sim3 = run(S_static, data, mode="sim3")
    assert sim3.used, sim3.reason
    assert abs(sim3.S_a_b.scale - S_TRUE.scale) < 0.1 * abs(S_static.scale - S_TRUE.scale)
    assert err_to_truth(sim3.S_a_b, clean) < err_to_truth(se3.S_a_b, clean)


# ----------------------------------------------------------------------------------------- camera term
def test_lambda_cam_pulls_towards_camera_centres(static_off):
    data, _ = scene(seed=9)
    rng = np.random.default_rng(9)
    C = small_rigid(rng, 0.3, [0.02, -0.01, 0.02])  # the cameras agree with a slightly different transform
    data["cam_b"] = C.compose(S_TRUE).inverse().apply(data["cam_a"])
    cam_res = []
    for lam in (0.0, 0.1, 1.0, 100.0):
        res = run(static_off, data, lambda_cam=lam)
        assert res.used, res.reason
        cam_res.append(float(np.linalg.norm(res.S_a_b.apply(data["cam_b"]) - data["cam_a"], axis=1).mean()))
    assert all(b < a for a, b in zip(cam_res, cam_res[1:])), cam_res
    assert cam_res[-1] < 0.1 * cam_res[0]


def test_lambda_cam_is_relative_to_track_weight(static_off):
    # Scaling every track weight by 1000 must not change the fit: the camera term's share is relative.
    data, _ = scene(seed=10)
    data["cam_b"] = data["cam_b"] + 0.01
    a = run(static_off, data, lambda_cam=0.5)
    data["w"] = data["w"] * 1000.0
    b = run(static_off, data, lambda_cam=0.5)
    assert a.used and b.used
    assert a.S_a_b.allclose(b.S_a_b, rtol=1e-9, atol=1e-9)


# ----------------------------------------------------------------------------------------- invalid rows
def test_zero_weight_and_nan_rows_ignored(static_off):
    data, _ = scene(seed=11)
    base = run(static_off, data)
    rng = np.random.default_rng(11)
    M = len(data["region"])
    aug = {k: v.copy() for k, v in data.items()}
    # A NaN inside a real row with positive weight == that correspondence at weight 0.
    aug["x_b"][5, 2] = np.nan
    data_w0 = {k: v.copy() for k, v in data.items()}
    data_w0["w"][5, 2] = 0.0
    # Garbage rows at weight 0 (their own region), NaN rows at positive weight.
    junk_a = rng.normal(scale=50, size=(40, T, 3))
    junk_b = rng.normal(scale=50, size=(40, T, 3))
    junk_b[20:] = np.nan
    junk_w = np.concatenate([np.zeros((20, T)), np.ones((20, T))])
    aug["x_a"] = np.concatenate([aug["x_a"], junk_a])
    aug["x_b"] = np.concatenate([aug["x_b"], junk_b])
    aug["w"] = np.concatenate([aug["w"], junk_w])
    aug["region"] = np.concatenate([aug["region"], np.full(40, 9)])
    ref = run(static_off, data_w0)
    res = run(static_off, aug)
    assert base.used and res.used
    assert res.n_matches == M and res.n_regions == 3
    assert res.S_a_b.allclose(ref.S_a_b, rtol=1e-12, atol=1e-12)
    assert res.heldout_refined == ref.heldout_refined and res.heldout_static == ref.heldout_static
    assert res.S_a_b.allclose(base.S_a_b, rtol=1e-4, atol=1e-4)  # one correspondence fewer


def test_input_validation(static_off):
    data, _ = scene(seed=12)
    with pytest.raises(ValueError):
        run(static_off, data, mode="affine")
    with pytest.raises(ValueError):
        run(static_off, data, min_regions=1)
    bad = dict(data, w=-data["w"])
    with pytest.raises(ValueError):
        run(static_off, bad)
    with pytest.raises(ValueError):
        run(static_off, dict(data, x_b=data["x_b"][:, :2]))
