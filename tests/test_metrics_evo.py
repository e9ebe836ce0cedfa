"""ATE / RPE agree with evo 1.38 (Python API) on real TUM trajectories and on synthetic pairs; TUM I/O; plot."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.errors import InputError
from stages.geometry.sim3 import Sim3
from stages.geometry.trajectory_metrics import (
    associate_timestamps,
    ate_rmse,
    evaluate_poses,
    pose_metrics,
    rpe,
)
from stages.io.tum import read_tum, write_tum

TOL = 1e-6
REPO = Path(__file__).resolve().parents[1]
DATA_ROOT = Path(os.environ.get("LONGDPM_SHARED_DATA", REPO.parent / "shared" / "data"))
TUM_DIR = DATA_ROOT / "tum_trajectories_evo" / "test" / "data"
# (reference, estimate) pairs shipped in shared/data/tum_trajectories_evo (see shared/data/PROVENANCE.md)
TUM_PAIRS = [
    ("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt"),
    ("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-ORB_kf_mono.txt"),
    ("fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt"),
    ("fr2_desk_groundtruth.txt", "fr2_desk_ORB_kf_mono.txt"),
]


@pytest.fixture(scope="module")
def evo(tmp_path_factory):
    """evo's modules, imported with HOME in a temp dir (evo may create ~/.evo)."""
    pytest.importorskip("evo", reason="evo is not installed (pip install -e '.[test]')")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("HOME", str(tmp_path_factory.mktemp("evo_home")))
        from evo.core import metrics, sync
        from evo.core.trajectory import PoseTrajectory3D
        from evo.core.units import Unit
        from evo.tools import file_interface

        ns = type("Evo", (), {})()
        ns.metrics, ns.sync, ns.Unit, ns.file_interface, ns.PoseTrajectory3D = (
            metrics,
            sync,
            Unit,
            file_interface,
            PoseTrajectory3D,
        )
        yield ns


def evo_numbers(evo, traj_ref, traj_est, align: str, max_diff: float = 0.01, delta: int = 1) -> dict:
    """evo_ape / evo_rpe (-as / -a / none, delta in frames, consecutive pairs) through the Python API."""
    ref, est = evo.sync.associate_trajectories(traj_ref, traj_est, max_diff=max_diff)
    scale = 1.0
    if align != "none":
        _, _, scale = est.align(ref, correct_scale=(align == "sim3"))
    m = evo.metrics
    ape = m.APE(m.PoseRelation.translation_part)
    ape.process_data((ref, est))
    out = {"ate": ape.get_statistic(m.StatisticsType.rmse), "matched": ref.num_poses, "scale": float(scale)}
    for key, rel in (("rpe_trans", m.PoseRelation.translation_part), ("rpe_rot_deg", m.PoseRelation.rotation_angle_deg)):
        r = m.RPE(rel, delta=delta, delta_unit=evo.Unit.frames, all_pairs=False)
        r.process_data((ref, est))
        out[key] = r.get_statistic(m.StatisticsType.rmse)
    out["t_ref"], out["t_est"] = ref.timestamps, est.timestamps
    return out


def assert_agree(mine: dict, theirs: dict) -> float:
    assert mine["matched"] == theirs["matched"]
    worst = 0.0
    for k in ("ate", "rpe_trans", "rpe_rot_deg", "scale"):
        d = abs(mine[k] - theirs[k])
        assert d < TOL, f"{k}: mine {mine[k]!r} vs evo {theirs[k]!r}"
        worst = max(worst, d)
    return worst


# ------------------------------------------------------------------------------------------------ real data
@pytest.mark.parametrize("align", ["sim3", "se3", "none"])
@pytest.mark.parametrize("ref_name,est_name", TUM_PAIRS)
def test_agrees_with_evo_on_tum(evo, ref_name, est_name, align):
    if not TUM_DIR.is_dir():
        pytest.skip(f"test data not found at {TUM_DIR} (shared/data/tum_trajectories_evo; set LONGDPM_SHARED_DATA)")
    ref_path, est_path = TUM_DIR / ref_name, TUM_DIR / est_name
    theirs = evo_numbers(
        evo,
        evo.file_interface.read_tum_trajectory_file(str(ref_path)),
        evo.file_interface.read_tum_trajectory_file(str(est_path)),
        align,
    )
    t_ref, T_ref = read_tum(ref_path)
    t_est, T_est = read_tum(est_path)
    ev = evaluate_poses(t_ref, T_ref, t_est, T_est, align=align)
    np.testing.assert_array_equal(t_ref[ev.idx_ref], theirs["t_ref"])
    np.testing.assert_array_equal(t_est[ev.idx_est], theirs["t_est"])
    assert_agree(ev.metrics, theirs)
    assert pose_metrics(t_ref, T_ref, t_est, T_est, align=align) == ev.metrics


def test_read_tum_matches_evo_reader(evo):
    if not TUM_DIR.is_dir():
        pytest.skip(f"test data not found at {TUM_DIR}")
    for path in sorted(TUM_DIR.glob("*.txt")):
        t, T = read_tum(path)
        traj = evo.file_interface.read_tum_trajectory_file(str(path))
        np.testing.assert_array_equal(t, traj.timestamps)
        np.testing.assert_allclose(T, np.array(traj.poses_se3), atol=1e-12)


# ------------------------------------------------------------------------------------------------ synthetic
def smooth_trajectory(t: np.ndarray) -> np.ndarray:
    """A wiggly 3D camera path with turning orientation, (N, 4, 4) T_world_cam."""
    T = np.tile(np.eye(4), (t.shape[0], 1, 1))
    T[:, :3, 3] = np.c_[2.0 * np.cos(0.3 * t), 1.5 * np.sin(0.45 * t), 0.3 * np.sin(1.1 * t) + 0.05 * t]
    T[:, :3, :3] = Rotation.from_rotvec(np.c_[0.2 * np.sin(t), 0.5 * t, 0.1 * np.cos(0.7 * t)]).as_matrix()
    return T


def make_synthetic_pair(seed: int = 0):
    rng = np.random.default_rng(seed)
    t_ref = 1.3e9 + np.arange(1500) / 100.0  # 100 Hz mocap
    t_ref[700] = t_ref[699]  # a duplicate stamp, as in fr2_desk_groundtruth.txt
    T_ref = smooth_trajectory(t_ref - t_ref[0])
    # estimate: 30 Hz, own offset/jitter, a gap, and in its own Sim(3) frame at scale 0.4
    t_est = t_ref[0] + 0.25 + np.arange(400) / 30.0 + 0.003 + rng.uniform(-0.004, 0.004, 400)
    t_est = np.sort(np.delete(t_est, np.s_[100:130]))
    T_true = smooth_trajectory(t_est - t_ref[0])
    T_est_world = T_true.copy()
    T_est_world[:, :3, 3] += rng.normal(size=(t_est.shape[0], 3)) * 0.01
    noise = Rotation.from_rotvec(rng.normal(size=(t_est.shape[0], 3)) * np.deg2rad(0.5)).as_matrix()
    T_est_world[:, :3, :3] = T_est_world[:, :3, :3] @ noise
    est_from_world = Sim3.from_quat(0.4, Rotation.random(random_state=seed).as_quat(), [3.0, -1.0, 2.0])
    T_est = est_from_world.apply_to_pose(T_est_world)
    return t_ref, T_ref, t_est, T_est, est_from_world


def to_evo(evo, t: np.ndarray, T: np.ndarray):
    return evo.PoseTrajectory3D(poses_se3=list(T.copy()), timestamps=t.copy())


@pytest.mark.parametrize("align", ["sim3", "se3", "none"])
def test_agrees_with_evo_on_synthetic_pair(evo, align, tmp_path):
    t_ref, T_ref, t_est, T_est, est_from_world = make_synthetic_pair()
    theirs = evo_numbers(evo, to_evo(evo, t_ref, T_ref), to_evo(evo, t_est, T_est), align)
    mine = pose_metrics(t_ref, T_ref, t_est, T_est, align=align)
    assert_agree(mine, theirs)
    if align == "sim3":
        assert mine["scale"] == pytest.approx(1.0 / est_from_world.scale, rel=1e-2)
        assert mine["ate"] < 0.02
    # same through TUM files read by both readers
    write_tum(tmp_path / "ref.txt", t_ref, T_ref)
    write_tum(tmp_path / "est.txt", t_est, T_est)
    theirs_f = evo_numbers(
        evo,
        evo.file_interface.read_tum_trajectory_file(str(tmp_path / "ref.txt")),
        evo.file_interface.read_tum_trajectory_file(str(tmp_path / "est.txt")),
        align,
    )
    mine_f = pose_metrics(*read_tum(tmp_path / "ref.txt"), *read_tum(tmp_path / "est.txt"), align=align)
    assert_agree(mine_f, theirs_f)
    # RPE over a longer frame delta
    theirs_5 = evo_numbers(evo, to_evo(evo, t_ref, T_ref), to_evo(evo, t_est, T_est), align, delta=5)
    assert_agree(pose_metrics(t_ref, T_ref, t_est, T_est, align=align, delta=5), theirs_5)


def _evo_indices(evo, t_ref, t_est, max_diff, offset=0.0):
    """evo's association, returning indices (the x coordinate of each pose carries its index)."""

    def traj(t):
        xyz = np.c_[np.arange(t.shape[0], dtype=float), np.zeros((t.shape[0], 2))]
        quat = np.tile([1.0, 0.0, 0.0, 0.0], (t.shape[0], 1))
        return evo.PoseTrajectory3D(xyz, quat, t.copy())

    try:
        a, b = evo.sync.associate_trajectories(traj(t_ref), traj(t_est), max_diff=max_diff, offset_2=offset)
    except evo.sync.SyncException:
        return np.zeros(0, int), np.zeros(0, int)
    return a.positions_xyz[:, 0].astype(int), b.positions_xyz[:, 0].astype(int)


@pytest.mark.parametrize("case", range(12))
def test_association_matches_evo(evo, case):
    rng = np.random.default_rng(100 + case)
    n_ref, n_est = [(50, 80), (80, 50), (60, 60), (1, 5), (40, 40), (70, 30)][case % 6]
    # coarse grids produce exact ties, duplicates and equal distances
    t_ref = np.sort(rng.integers(0, 40, n_ref) * 0.01)
    t_est = np.sort(rng.integers(0, 40, n_est) * 0.01 + rng.choice([0.0, 0.005, 0.0051], n_est))
    if case >= 6:  # unsorted: evo falls back to linear search
        rng.shuffle(t_ref)
        rng.shuffle(t_est)
    for max_diff, offset in ((0.01, 0.0), (0.005, 0.0), (0.0, 0.0), (0.01, 0.02), (0.003, -0.005)):
        i_ref, i_est = associate_timestamps(t_ref, t_est, max_diff=max_diff, offset_est=offset)
        e_ref, e_est = _evo_indices(evo, t_ref, t_est, max_diff, offset)
        np.testing.assert_array_equal(i_ref, e_ref, err_msg=f"max_diff={max_diff} offset={offset}")
        np.testing.assert_array_equal(i_est, e_est, err_msg=f"max_diff={max_diff} offset={offset}")


def test_rpe_explicit_alignment_and_delta():
    t_ref, T_ref, t_est, T_est, _ = make_synthetic_pair(1)
    ev = evaluate_poses(t_ref, T_ref, t_est, T_est, align="sim3")
    ref, est = T_ref[ev.idx_ref], T_est[ev.idx_est]
    tr, rr = rpe(ref, est, delta=1, alignment="sim3")
    tr2, rr2 = rpe(ref, est, delta=1, alignment=ev.alignment)
    assert (tr, rr) == pytest.approx((ev.metrics["rpe_trans"], ev.metrics["rpe_rot_deg"]), abs=1e-12)
    assert (tr2, rr2) == pytest.approx((tr, rr), abs=1e-12)
    # the alignment's rotation/translation cancel in RPE, only its scale matters
    tr3, rr3 = rpe(ref, est, alignment=Sim3(ev.alignment.scale, np.eye(3), np.zeros(3)))
    assert (tr3, rr3) == pytest.approx((tr, rr), abs=1e-12)
    assert ate_rmse(ev.positions_ref, ev.positions_est_aligned) == pytest.approx(ev.metrics["ate"], abs=1e-15)
    assert ate_rmse(ev.positions_ref, est[:, :3, 3], ev.alignment) == pytest.approx(ev.metrics["ate"], abs=1e-12)


def test_too_few_matches_raise():
    t_ref, T_ref, _, _, _ = make_synthetic_pair()
    with pytest.raises(ValueError, match="need at least 3"):
        pose_metrics(t_ref, T_ref, t_ref[:2] + 1e-4, T_ref[:2])
    with pytest.raises(ValueError, match="need at least 3"):
        pose_metrics(t_ref, T_ref, t_ref + 1000.0, T_ref)
    with pytest.raises(ValueError, match="align"):
        pose_metrics(t_ref, T_ref, t_ref, T_ref, align="sim2")


def test_identical_trajectories_score_zero():
    t_ref, T_ref, _, _, _ = make_synthetic_pair()
    m = pose_metrics(t_ref, T_ref, t_ref, T_ref)
    assert m["ate"] < 1e-12 and m["rpe_trans"] < 1e-12 and m["rpe_rot_deg"] < 1e-5
    assert m["matched"] == t_ref.shape[0] and m["scale"] == pytest.approx(1.0)


# ------------------------------------------------------------------------------------------------ TUM I/O
def test_tum_round_trip(tmp_path):
    t_ref, T_ref, _, _, _ = make_synthetic_pair()
    t = t_ref + 0.123456789  # nanosecond digits survive
    path = write_tum(tmp_path / "sub" / "traj.txt", t, T_ref)
    assert path.exists() and [p.name for p in path.parent.iterdir()] == ["traj.txt"]  # no temp file left
    t2, T2 = read_tum(path)
    np.testing.assert_allclose(t2, t, atol=5e-10, rtol=0)
    np.testing.assert_allclose(T2, T_ref, atol=1e-13)
    first = path.read_text().splitlines()[1].split()
    assert len(first) == 8 and first[0].split(".")[1].__len__() == 9 and float(first[7]) >= 0  # qw >= 0
    # overwrite atomically
    write_tum(path, t[:3], T_ref[:3])
    assert read_tum(path)[0].shape == (3,)


def test_read_tum_comments_blank_lines_and_errors(tmp_path):
    good = tmp_path / "good.txt"
    good.write_text("# header\n\n1.0 0 0 0 0 0 0 1\n   \n2.5 1 2 3 0 0 0.7071068 0.7071068  # trailing\n")
    t, T = read_tum(good)
    np.testing.assert_array_equal(t, [1.0, 2.5])
    np.testing.assert_allclose(T[1, :3, 3], [1, 2, 3])
    np.testing.assert_allclose(T[1, :3, :3], Rotation.from_euler("z", 90, degrees=True).as_matrix(), atol=1e-6)
    empty = tmp_path / "empty.txt"
    empty.write_text("# nothing\n")
    assert read_tum(empty)[0].shape == (0,) and read_tum(empty)[1].shape == (0, 4, 4)
    for name, body, line in [
        ("short.txt", "1 0 0 0 0 0 0 1\n# c\n2 0 0 0 0 0 1\n", 3),
        ("text.txt", "1 0 0 0 0 0 0 1\n2 0 0 x 0 0 0 1\n", 2),
        ("nan.txt", "\n1 0 0 nan 0 0 0 1\n", 2),
        ("zeroq.txt", "1 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n3 0 0 0 0 0 0 0\n", 3),
    ]:
        bad = tmp_path / name
        bad.write_text(body)
        with pytest.raises(InputError, match=rf"{name}:{line}:"):
            read_tum(bad)
    with pytest.raises(InputError, match="not found"):
        read_tum(tmp_path / "missing.txt")


# ------------------------------------------------------------------------------------------------ plot
def test_plot_trajectory_topdown(tmp_path):
    from stages.eval.plot import plot_trajectory_topdown, topdown_axes

    t_ref, T_ref, t_est, T_est, _ = make_synthetic_pair()
    ev = evaluate_poses(t_ref, T_ref, t_est, T_est)
    out = plot_trajectory_topdown(tmp_path / "traj.png", ev.positions_ref, ev.positions_est_aligned, "synthetic", ev.metrics)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in tmp_path.iterdir()] == ["traj.png"]
    plot_trajectory_topdown(tmp_path / "est_only.png", None, ev.positions_est_aligned, "no reference", {})
    assert (tmp_path / "est_only.png").stat().st_size > 1000
    assert topdown_axes(np.c_[np.zeros(10), np.arange(10), 0.1 * np.arange(10)]) == (1, 2)
    with pytest.raises(ValueError):
        plot_trajectory_topdown(tmp_path / "x.png", None, np.zeros((0, 3)), "empty", {})
