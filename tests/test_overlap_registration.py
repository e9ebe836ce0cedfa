"""Overlap registration (static-aware overlap abstraction, eq. 1-2, fallback hierarchy) on planted tiny scenes."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from pydantic import ValidationError
from scipy.spatial.transform import Rotation

from stages.geometry.overlap_registration import OverlapEvidence, RegistrationParams, register_pair
from stages.geometry.sim3 import Sim3
from stages.geometry.static_anchors import confidence_gate, rigidity_mask

H, W = 24, 32
METHODS = ["base-window", "all-pixels", "all-pixels-irls", "static", "static-irls"]
S_TRUE = Sim3(2.7, Rotation.from_rotvec([0.15, -0.3, 0.1]).as_matrix(), np.array([0.8, -1.5, 3.0]))
OBJ = np.zeros((H, W), bool)
OBJ[3:19, 6:26] = True  # 320 of 768 pixels: a large foreground object


def rot_err_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.rad2deg(Rotation.from_matrix(Ra @ Rb.T).magnitude()))


def planted(
    O: int = 4,
    *,
    seed: int = 0,
    obj: np.ndarray | None = OBJ,
    speed: float = 0.3,
    offset_b: tuple[float, float, float] = (0.0, 0.0, 1.2),
    all_dynamic: bool = False,
    conf: str = "normal",
    noise: float = 0.002,
    zero_motion: bool = False,
    S_ab: Sim3 = S_TRUE,
    cam_error_deg: float = 2.0,
    static_points=None,
) -> OverlapEvidence:
    """A planted overlap: chunk a's points, chunk b = S_ab^-1 (chunk a) + noise.

    Static background of random depths seen by O cameras; the object region ``obj`` moves by ``speed`` units per
    frame along t (so it fails the rigidity test) and is offset by ``offset_b`` (chunk a units) in chunk b
    (inconsistent placement between chunks, as a predictor does). ``all_dynamic`` moves every pixel.
    ``conf``: "normal" 1 + exp(N(1, 0.5)); "low" 1 + 1e-4 |N|; "ones" exactly 1.
    """
    rng = np.random.default_rng(seed)
    frames = list(range(50, 50 + O))
    f = 30.0
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - W / 2) / f, (v - H / 2) / f, np.ones_like(u)], axis=-1)
    T_a = np.tile(np.eye(4), (O, 1, 1))
    if not zero_motion:
        for j in range(O):
            T_a[j, :3, :3] = Rotation.from_rotvec([0.01 * j, 0.03 * j, 0.0]).as_matrix()
            T_a[j, :3, 3] = [0.15 * j, -0.05 * j, 0.05 * j]
    S_ba = S_ab.inverse()
    T_b = S_ba.apply_to_pose(T_a)
    for j in range(O):  # predicted cameras of chunk b are a bit off, so base-window is not exact
        T_b[j, :3, :3] = Rotation.from_rotvec(rng.normal(0, np.deg2rad(cam_error_deg), 3)).as_matrix() @ T_b[j, :3, :3]
    moving = np.ones((H, W), bool) if all_dynamic else (obj if obj is not None else np.zeros((H, W), bool))
    vel = speed * np.array([1.0, 0.2, 0.4])
    maps_a, maps_b = {}, {}
    depth0 = rng.uniform(3.0, 6.0, (H, W))
    for j, tau in enumerate(frames):
        depth = depth0 if zero_motion else rng.uniform(3.0, 6.0, (H, W))
        depth = np.where(moving & ~all_dynamic, 2.5 + 0.2 * rng.random((H, W)), depth)
        X = (rays * depth[..., None]) @ T_a[j, :3, :3].T + T_a[j, :3, 3]
        if static_points is not None:
            X = static_points(rng)
        if conf == "normal":
            ca = 1.0 + np.exp(rng.normal(1.0, 0.5, (H, W)))
            cb = 1.0 + np.exp(rng.normal(1.0, 0.5, (H, W)))
        elif conf == "low":
            ca = 1.0 + 1e-4 * np.abs(rng.normal(size=(H, W)))
            cb = 1.0 + 1e-4 * np.abs(rng.normal(size=(H, W)))
        else:
            ca = cb = np.ones((H, W))
        for k, t in enumerate(frames):
            Pa = X.copy()
            Pa[moving] += vel * (k - j)
            Pa = Pa + noise * rng.normal(size=Pa.shape)
            Pa_b = Pa.copy()
            Pa_b[moving] += np.asarray(offset_b)
            Pb = S_ba.apply(Pa_b + noise * rng.normal(size=Pa.shape))
            maps_a[(tau, t)] = (Pa.astype(np.float32), ca.astype(np.float32))
            maps_b[(tau, t)] = (Pb.astype(np.float32), cb.astype(np.float32))
    return OverlapEvidence(frames, maps_a, maps_b, T_a, T_b)


def run(ev: OverlapEvidence, method: str = "static", **kw):
    return register_pair(ev, RegistrationParams(method=method, **kw))


def assert_sane(r, shape=(H, W)) -> None:
    S = r.S_a_b
    assert S.is_finite() and S.scale > 0
    assert np.isfinite([r.residual_before, r.residual_after, r.inlier_ratio]).all()
    assert 0.0 <= r.inlier_ratio <= 1.0
    assert r.anchor_mask.shape == shape and r.anchor_mask.dtype == bool
    assert r.support_mask.shape == shape and r.support_mask.dtype == bool
    assert r.fallback_level in (0, 1, 2) and r.fallback_reason


# ------------------------------------------------------------------------------------------------ params
def test_params_defaults_and_validation():
    p = RegistrationParams()
    assert p.method == "static-irls" and p.irls_kernel == "cauchy" and p.irls_iterations == 5
    for bad in (dict(gamma_stat=0.0), dict(gamma_c=-0.1), dict(min_anchors=2), dict(min_spread=17),
                dict(method="icp"), dict(irls_kernel="tukey"), dict(max_points=0), dict(unknown=1)):
        with pytest.raises(ValidationError):
            RegistrationParams(**bad)
    with pytest.raises(ValidationError):
        p.gamma_c = 0.5  # frozen
    assert all(f.description for f in RegistrationParams.model_fields.values())


def test_missing_map_is_a_clear_error():
    ev = planted()
    maps_b = dict(ev.maps_b)
    del maps_b[(51, 53)]
    with pytest.raises(ValueError, match=r"chunk b is missing P_51\(53\)"):
        register_pair(OverlapEvidence(ev.frames, ev.maps_a, maps_b, ev.T_a_cam, ev.T_b_cam), RegistrationParams())


# ------------------------------------------------------------------------------------------------ building blocks
@pytest.mark.parametrize("O", [2, 3, 4, 5])
def test_rigidity_mask_is_the_exact_pairwise_diameter(O):
    rng = np.random.default_rng(O)
    base = rng.normal(size=(H, W, 3)).astype(np.float32)
    scale = rng.uniform(0.0, 0.2, (H, W, 1)).astype(np.float32)  # many pixels near the threshold
    track = [base + scale * rng.normal(size=(H, W, 3)).astype(np.float32) for _ in range(O)]
    thr = 0.15
    got = rigidity_mask(track, thr)
    diam = np.zeros((H, W))
    for i, j in itertools.combinations(range(O), 2):
        diam = np.maximum(diam, np.linalg.norm(track[i].astype(np.float64) - track[j], axis=-1))
    want = diam < thr
    near = np.abs(diam - thr) < 1e-5  # float32 rounding at the boundary
    assert np.array_equal(got[~near], want[~near])
    assert 0 < want.sum() < want.size
    assert np.array_equal(got, rigidity_mask(track[::-1], thr))  # the diameter does not depend on the order


def test_confidence_gate_is_scale_free_and_handles_uninformative_confidence():
    rng = np.random.default_rng(1)
    e = np.exp(rng.normal(0.0, 1.0, (4, H, W))).astype(np.float32)
    m1, i1 = confidence_gate(1.0 + e, 0.25)
    m2, i2 = confidence_gate(1.0 + 50.0 * e, 0.25)
    assert i1 and i2 and np.array_equal(m1, m2) and 0.5 < m1.mean() < 1.0
    assert confidence_gate(1.0 + e, 0.0)[0].all()
    ones, informative = confidence_gate(np.ones((4, H, W), np.float32), 0.25)
    assert ones.all() and not informative


# ------------------------------------------------------------------------------------------------ planted scenes
def test_static_recovers_planted_sim3_with_a_large_moving_object():
    ev = planted()
    r = run(ev, "static")
    assert_sane(r)
    assert r.fallback_level == 0, r.fallback_reason
    assert "anchors over 4 frames" in r.fallback_reason
    assert rot_err_deg(r.S_a_b.R, S_TRUE.R) < 0.5
    assert abs(r.S_a_b.scale / S_TRUE.scale - 1) < 0.01
    np.testing.assert_allclose(r.S_a_b.t, S_TRUE.t, atol=0.05)
    # the moving object is excluded from the anchors of every frame and forms the dynamic supports
    assert not r.anchor_masks[:, OBJ].any()
    assert r.support_masks[:, OBJ].mean() > 0.9
    assert r.anchor_masks[:, ~OBJ].mean() > 0.6
    assert r.n_anchors == int(r.anchor_masks.sum()) and r.n_supports == int(r.support_masks.sum())
    assert np.array_equal(r.anchor_mask, r.anchor_masks[0])
    assert r.residual_after < r.residual_before
    assert r.inlier_ratio > 0.95

    rs = run(ev, "static-irls")
    assert rs.fallback_level == 0
    assert rot_err_deg(rs.S_a_b.R, S_TRUE.R) < 0.5 and abs(rs.S_a_b.scale / S_TRUE.scale - 1) < 0.01

    # baseline (b) is visibly pulled by the consistently offset object
    ra = run(ev, "all-pixels")
    assert ra.fallback_level == 1 and ra.n_anchors == 0
    err_static = np.linalg.norm(r.S_a_b.apply(np.zeros(3)) - S_TRUE.t) + abs(r.S_a_b.scale / S_TRUE.scale - 1)
    err_all = np.linalg.norm(ra.S_a_b.apply(np.zeros(3)) - S_TRUE.t) + abs(ra.S_a_b.scale / S_TRUE.scale - 1)
    assert err_all > 10 * err_static and err_all > 0.1
    assert ra.residual_after > 3 * r.residual_after


def test_camera_centre_share_blends_the_translation_estimates():
    """share 0 is eq. 2 alone (blind to the cameras); share 1 places the overlap camera centres; 0.5 is midway."""
    ev = planted(noise=0.0005)
    shift_b = np.array([0.02, -0.01, 0.03])  # chunk b's predicted camera centres are off by a common shift
    T_b = ev.T_b_cam.copy()
    T_b[:, :3, 3] += shift_b
    ev = OverlapEvidence(ev.frames, ev.maps_a, ev.maps_b, ev.T_a_cam, T_b)
    fits = {share: run(ev, "static-irls", camera_centre_share=share).S_a_b for share in (0.0, 0.5, 1.0)}
    np.testing.assert_allclose(fits[0.0].t, S_TRUE.t, atol=0.01)
    S1 = fits[1.0]
    np.testing.assert_allclose(S1.t, (ev.T_a_cam[:, :3, 3] - S1.scale * T_b[:, :3, 3] @ S1.R.T).mean(axis=0), atol=1e-9)
    pulled = -S1.scale * S1.R @ shift_b  # the camera estimate absorbs the shift, mapped into chunk a
    np.testing.assert_allclose(S1.t - fits[0.0].t, pulled, atol=2e-3 * np.linalg.norm(pulled) + 1e-4)
    np.testing.assert_allclose(fits[0.5].t, 0.5 * (fits[0.0].t + fits[1.0].t), atol=1e-9)
    assert all(rot_err_deg(S.R, fits[0.0].R) < 1e-9 and S.scale == fits[0.0].scale for S in fits.values())
    assert "from the overlap camera centres" in run(ev, "static").fallback_reason


def test_identity_pair_is_recovered_exactly():
    ev = planted(S_ab=Sim3.identity(), noise=0.0, obj=None, cam_error_deg=0.0)
    for m in METHODS:
        r = run(ev, m)
        assert r.S_a_b.allclose(Sim3.identity(), atol=1e-4), (m, r.S_a_b)
        assert r.residual_after < 1e-5 and r.inlier_ratio == 1.0


def test_all_dynamic_overlap_falls_back_and_says_why():
    ev = planted(all_dynamic=True, offset_b=(0.0, 0.0, 0.0))
    for m in ("static", "static-irls"):
        r = run(ev, m)
        assert_sane(r)
        assert r.fallback_level >= 1
        assert "anchors" in r.fallback_reason and "min_anchors" in r.fallback_reason
        assert r.n_anchors == 0 and not r.anchor_mask.any() and r.support_mask.mean() > 0.5


def test_low_confidence_overlap_still_registers_on_rigidity():
    """All confidences ~1 (1 + 1e-4 |noise|): the relative gate still applies (it is scale-free) and drops the
    lowest-excess pixels at random; rigidity alone still finds the background."""
    r = run(planted(conf="low"), "static")
    assert_sane(r)
    assert r.fallback_level == 0 and "uninformative" not in r.fallback_reason
    assert rot_err_deg(r.S_a_b.R, S_TRUE.R) < 0.5 and abs(r.S_a_b.scale / S_TRUE.scale - 1) < 0.01


def test_exactly_uniform_confidence_disables_the_gate():
    r = run(planted(conf="ones"), "static")
    assert_sane(r)
    assert r.fallback_level == 0 and "uninformative" in r.fallback_reason
    assert rot_err_deg(r.S_a_b.R, S_TRUE.R) < 0.5 and abs(r.S_a_b.scale / S_TRUE.scale - 1) < 0.01
    for m in METHODS:
        assert_sane(run(planted(conf="ones"), m))


def test_single_frame_overlap():
    ev = planted(O=1, obj=None)
    for m in METHODS:
        r = run(ev, m)
        assert_sane(r)
    r = run(ev, "static")
    assert r.fallback_level == 1 and "single overlap frame 50" in r.fallback_reason
    assert r.n_anchors == 0 and r.anchor_masks.shape == (1, H, W)
    assert rot_err_deg(r.S_a_b.R, S_TRUE.R) < 0.5 and abs(r.S_a_b.scale / S_TRUE.scale - 1) < 0.01


def test_zero_camera_motion_and_identical_frames():
    ev = planted(zero_motion=True, obj=None, noise=0.0)
    for m in METHODS:
        r = run(ev, m)
        assert_sane(r)
    r = run(ev, "static")
    assert r.fallback_level == 0
    assert rot_err_deg(r.S_a_b.R, S_TRUE.R) < 0.1 and abs(r.S_a_b.scale / S_TRUE.scale - 1) < 1e-3


def test_anchors_in_one_corner_fail_the_spread_test():
    corner = np.ones((H, W), bool)
    corner[:5, :7] = False  # only inside grid cell (0, 0) is static
    r = run(planted(obj=corner), "static", min_anchors=10)
    assert_sane(r)
    assert r.fallback_level >= 1 and "grid cells" in r.fallback_reason and "min_spread" in r.fallback_reason


def test_collinear_anchors_fail_the_condition_test():
    def on_a_line(rng):
        lam = rng.uniform(2.0, 6.0, (H, W, 1))
        return lam * np.array([0.1, 0.2, 1.0])

    ev = planted(obj=OBJ, static_points=on_a_line, noise=0.0)
    r = run(ev, "static", min_spread=1)
    assert_sane(r)
    assert r.fallback_level >= 1 and "ill-conditioned" in r.fallback_reason


def test_insane_scale_falls_back_to_camera_poses():
    ev = planted(obj=None)
    T_b = ev.T_b_cam.copy()
    T_b[:, :3, 3] += [0.0, 0.0, -1e6]  # chunk b's predicted cameras put the depths at ~1e6: depth ratio ~1e-6
    r = register_pair(OverlapEvidence(ev.frames, ev.maps_a, ev.maps_b, ev.T_a_cam, T_b), RegistrationParams())
    assert_sane(r)
    assert r.fallback_level == 2 and "depth-ratio estimate" in r.fallback_reason
    assert "camera poses" in r.fallback_reason


def test_base_window_matches_the_pose_chain():
    from stages.geometry.pose_chain import camera_depths, depth_scale_ratio, sim3_from_shared_cameras

    ev = planted()
    r = run(ev, "base-window")
    assert r.fallback_level == 2 and r.residual_before == r.residual_after
    da = np.concatenate([camera_depths(ev.maps_a[(f, f)][0], ev.T_a_cam[j]) for j, f in enumerate(ev.frames)])
    db = np.concatenate([camera_depths(ev.maps_b[(f, f)][0], ev.T_b_cam[j]) for j, f in enumerate(ev.frames)])
    S = sim3_from_shared_cameras(ev.T_a_cam, ev.T_b_cam, depth_scale_ratio(da, db))
    assert r.S_a_b.allclose(S, rtol=1e-5, atol=1e-5)


def test_subsampling_is_deterministic_and_still_accurate():
    ev = planted()
    r1 = run(ev, "static-irls", max_points=300)
    r2 = run(ev, "static-irls", max_points=300)
    assert r1.S_a_b.allclose(r2.S_a_b, rtol=0, atol=0)
    assert r1.n_points == r1.n_anchors > 300
    assert rot_err_deg(r1.S_a_b.R, S_TRUE.R) < 0.5 and abs(r1.S_a_b.scale / S_TRUE.scale - 1) < 0.01


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("scene", ["planted", "all-dynamic", "low-conf", "one-frame", "zero-motion", "two-frames"])
def test_every_method_is_finite_everywhere(method, scene):
    ev = {
        "planted": lambda: planted(),
        "all-dynamic": lambda: planted(all_dynamic=True),
        "low-conf": lambda: planted(conf="low"),
        "one-frame": lambda: planted(O=1),
        "zero-motion": lambda: planted(zero_motion=True, noise=0.0),
        "two-frames": lambda: planted(O=2),
    }[scene]()
    r = run(ev, method)
    assert_sane(r)
    assert r.method == method
    assert r.anchor_masks.shape == (len(ev.frames), H, W)
