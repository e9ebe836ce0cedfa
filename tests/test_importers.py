"""stages.io.importers: real dataset frames from shared/data imported and read back through SourceLog and
read_gt_poses (no mocks), plus the error paths.

shared/data has no TUM RGB-D *sequence* (no rgb.txt): the TUM test builds a tiny TUM-layout folder in tmp_path
from the one real TUM colour/depth pair (tum_single_frame_open3d, shifted per frame so frames differ) and real
fr1_xyz mocap timestamps/poses (tum_trajectories_evo).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.errors import ConfigError, InputError
from schemas import topics
from schemas.mcap_io import iter_decoded, read_provenance
from stages.io.ground_truth import has_ground_truth, read_gt_poses
from stages.io.importers import (LOG_TIME_START_NS, TUM_INTRINSICS, import_frames, import_sevenscenes, import_tum,
                                 tum_intrinsics_for)
from stages.io.source_log import SourceLog
from stages.io.tum import read_tum

REPO = Path(__file__).resolve().parents[1]
DATA_ROOT = Path(os.environ.get("LONGDPM_SHARED_DATA", REPO.parent / "shared" / "data"))
SEVEN = DATA_ROOT / "sevenscenes_redkitchen_tsdf_fusion"
TUM_PAIR = DATA_ROOT / "tum_single_frame_open3d" / "examples" / "test_data" / "RGBD" / "other_formats"
TUM_GT = DATA_ROOT / "tum_trajectories_evo" / "test" / "data" / "freiburg1_xyz-groundtruth.txt"
DAVIS = DATA_ROOT / "davis_lady_running_monst3r" / "demo_data" / "lady-running"
BEAR = DATA_ROOT / "cotracker_bear_mp4" / "gradio_demo" / "videos" / "bear.mp4"
N = 5


def need(*paths: Path) -> None:
    for p in paths:
        if not p.exists():
            pytest.skip(f"shared test data {p} is absent (set LONGDPM_SHARED_DATA to the shared/data folder)")


def all_frames(log: SourceLog):
    t = log.frame_times()
    return log.read_frames(int(t[0]), int(t[-1]))


def no_leftovers(folder: Path) -> None:
    assert not [p.name for p in folder.iterdir() if ".tmp-" in p.name or p.suffix == ".mcap"]


def project_rotation(T: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(T[:3, :3])
    return U @ Vt


# ---------------------------------------------------------------------------------------------- 7-Scenes


def test_sevenscenes_round_trip(tmp_path):
    need(SEVEN)
    out = tmp_path / "seven.mcap"
    s = import_sevenscenes(SEVEN, out, max_frames=N)
    assert (s["frames"], s["with_depth"], s["with_gt"], s["width"], s["height"]) == (N, N, N, 640, 480)
    assert s["intrinsics_source"] == "camera-intrinsics.txt" and s["depth_encoding"] == "16UC1"
    prov = read_provenance(out)
    assert prov["stage"] == "import" and prov["importer"] == "sevenscenes"
    assert prov["source"] == str((SEVEN / "data").resolve())

    log = SourceLog(out)
    assert log.selection.depth_topic and log.selection.calibration_topic
    assert log.image_size() == (640, 480)
    frames = all_frames(log)
    assert len(frames) == N
    assert [f.log_time_ns for f in frames] == [LOG_TIME_START_NS + i * 33_333_333 for i in range(N)]
    K = np.array([[585.0, 0, 320], [0, 585, 240], [0, 0, 1]])
    gt_t, gt_T = read_gt_poses(out)
    assert list(gt_t) == [f.log_time_ns for f in frames]
    for i, f in enumerate(frames):
        stem = SEVEN / "data" / f"frame-{i:06d}"
        src = cv2.imread(f"{stem}.color.jpg", cv2.IMREAD_COLOR)[:, :, ::-1]
        np.testing.assert_array_equal(f.rgb, src)  # JPEG passed through: same decode
        raw = cv2.imread(f"{stem}.depth.png", cv2.IMREAD_UNCHANGED).astype(np.float64)
        raw[raw == 65535] = 0
        assert np.abs(f.depth_m - raw / 1000.0).max() < 1e-3
        assert np.count_nonzero(f.depth_m) == np.count_nonzero(raw)
        np.testing.assert_allclose(f.K, K)
        T = np.loadtxt(f"{stem}.pose.txt")
        np.testing.assert_allclose(gt_T[i][:3, 3], T[:3, 3], atol=1e-9)
        np.testing.assert_allclose(gt_T[i][:3, :3], project_rotation(T), atol=1e-6)  # nearest rotation
        np.testing.assert_allclose(gt_T[i][:3, :3], T[:3, :3], atol=5e-4)  # the file is orthonormal to ~1e-4
    first_bytes = (SEVEN / "data" / "frame-000000.color.jpg").read_bytes()
    _, _, msg = next(iter_decoded(out, [topics.CAMERA_IMAGE]))
    assert msg.data == first_bytes and msg.format == "jpeg"


def _seven_copy(tmp_path: Path, n: int = 3) -> Path:
    d = tmp_path / "seq-01"
    d.mkdir()
    for i in range(n):
        for suffix in ("color.jpg", "depth.png", "pose.txt"):
            shutil.copy(SEVEN / "data" / f"frame-{i:06d}.{suffix}", d)
    return d


def test_sevenscenes_layouts_and_overrides(tmp_path):
    need(SEVEN)
    seq = _seven_copy(tmp_path)  # original 7-Scenes layout: scene/seq-01, no camera-intrinsics.txt
    s = import_sevenscenes(tmp_path, tmp_path / "a.mcap", fx=600.0)
    assert s["frames"] == 3 and s["intrinsics_source"] == "arguments+7-Scenes default"
    assert s["K"] == [[600.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]]
    s = import_sevenscenes(seq, tmp_path / "b.mcap")
    assert s["intrinsics_source"] == "7-Scenes default"


def test_sevenscenes_mismatched_counts(tmp_path):
    need(SEVEN)
    seq = _seven_copy(tmp_path)
    (seq / "frame-000001.depth.png").unlink()
    with pytest.raises(InputError, match=r"3 colour images but 2 depth.png files \(frame-000001.depth.png is missing"):
        import_sevenscenes(seq, tmp_path / "x.mcap")
    no_leftovers(tmp_path)


def test_corrupt_image_leaves_no_output(tmp_path):
    need(SEVEN)
    seq = _seven_copy(tmp_path)
    (seq / "frame-000002.color.jpg").write_bytes((seq / "frame-000002.color.jpg").read_bytes()[:200])
    with pytest.raises(InputError, match="frame-000002.color.jpg is a corrupt or truncated JPEG"):
        import_sevenscenes(seq, tmp_path / "x.mcap")
    no_leftovers(tmp_path)


# ---------------------------------------------------------------------------------------------- TUM


def _tum_folder(tmp_path: Path, name: str = "rgbd_dataset_freiburg1_xyz") -> tuple[Path, list[str], np.ndarray]:
    """A TUM-layout sequence: 6 rgb frames at real fr1_xyz mocap times (the last after the GT ends), depth at
    +7 ms except frame 2 (none within 0.02 s), groundtruth.txt copied; images from the real TUM pair."""
    root = tmp_path / name
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    shutil.copy(TUM_GT, root / "groundtruth.txt")
    gt_s, _ = read_tum(TUM_GT)
    stamps = [f"{gt_s[k]:.4f}" for k in (0, 3, 6, 9, 12)] + [f"{gt_s[-1] + 1.0:.4f}"]
    colour = cv2.imread(str(TUM_PAIR / "TUM_color.png"), cv2.IMREAD_UNCHANGED)
    depth = cv2.imread(str(TUM_PAIR / "TUM_depth.png"), cv2.IMREAD_UNCHANGED)
    rgb_lines, depth_lines, depths = ["# color images"], ["# depth maps"], []
    for i, st in enumerate(stamps):
        cv2.imwrite(str(root / "rgb" / f"{st}.png"), np.roll(colour, 7 * i, axis=1))
        rgb_lines.append(f"{st} rgb/{st}.png")
        d = np.roll(depth, 7 * i, axis=1)
        depths.append(d)
        if i != 2:
            dst = f"{float(st) + 0.007:.6f}"
            cv2.imwrite(str(root / "depth" / f"{dst}.png"), d)
            depth_lines.append(f"{dst} depth/{dst}.png")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    return root, stamps, np.array(depths)


def test_tum_round_trip(tmp_path):
    need(TUM_PAIR, TUM_GT)
    root, stamps, depths = _tum_folder(tmp_path)
    out = tmp_path / "tum.mcap"
    s = import_tum(root, out)
    assert (s["frames"], s["with_depth"], s["with_gt"]) == (6, 5, 5)
    assert s["camera"] == "fr1" and s["depth_encoding"] == "32FC1" and s["image_format"] == "png"
    assert read_provenance(out)["importer"] == "tum"

    log = SourceLog(out)
    frames = all_frames(log)
    times = [int(st.replace(".", "")) * 100_000 for st in stamps]  # 4 decimals -> ns, exactly
    assert [f.log_time_ns for f in frames] == times
    fx, fy, cx, cy, _ = TUM_INTRINSICS["fr1"]
    for i, f in enumerate(frames):
        src = cv2.imread(str(root / "rgb" / f"{stamps[i]}.png"), cv2.IMREAD_COLOR)[:, :, ::-1]
        np.testing.assert_array_equal(f.rgb, src)
        np.testing.assert_allclose(f.K, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
        if i == 2:
            assert f.depth_m is None
        else:
            assert np.abs(f.depth_m - depths[i] / 5000.0).max() < 1e-6
    gt_s, gt_T = read_tum(TUM_GT)
    t, T = read_gt_poses(out)
    assert list(t) == times[:5]
    for j, k in enumerate((0, 3, 6, 9, 12)):
        np.testing.assert_allclose(T[j], gt_T[k], rtol=0, atol=1e-7)  # via a quaternion


def test_tum_interpolation_overrides_and_subset(tmp_path):
    need(TUM_PAIR, TUM_GT)
    root, stamps, _ = _tum_folder(tmp_path, "my_capture")
    with pytest.raises(InputError, match="names no TUM Freiburg camera .* pass fx, fy, cx, cy"):
        import_tum(root, tmp_path / "x.mcap")
    # a frame between two mocap samples gets the interpolated pose
    gt_s, gt_T = read_tum(TUM_GT)
    mid = (gt_s[0] + gt_s[1]) / 2
    lines = (root / "rgb.txt").read_text().splitlines()
    lines.insert(2, f"{mid:.6f} rgb/{stamps[0]}.png")
    (root / "rgb.txt").write_text("\n".join(lines) + "\n")
    s = import_tum(root, tmp_path / "y.mcap", max_frames=3, fx=500.0)
    assert s["frames"] == 3 and s["camera"] == "custom"
    assert s["K"] == [[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]]
    _, T = read_gt_poses(tmp_path / "y.mcap")
    np.testing.assert_allclose(T[1][:3, 3], (gt_T[0][:3, 3] + gt_T[1][:3, 3]) / 2, atol=1e-9)
    assert tum_intrinsics_for("rgbd_dataset_freiburg3_walking_xyz")[0] == "fr3"
    assert tum_intrinsics_for("fr2_desk")[0] == "fr2"
    assert tum_intrinsics_for("freiburg12") is None


# ---------------------------------------------------------------------------------------------- frames / video


def test_image_folder_round_trip(tmp_path):
    need(DAVIS)
    out = tmp_path / "davis.mcap"
    s = import_frames(DAVIS, out, max_frames=N)
    assert (s["frames"], s["with_depth"], s["with_gt"], s["calibration"]) == (N, 0, 0, False)
    assert any("no calibration" in n for n in s["notes"])
    log = SourceLog(out)
    assert log.selection.calibration_topic is None and log.selection.depth_topic is None
    assert log.image_size() == (854, 480)
    frames = all_frames(log)
    assert [f.log_time_ns for f in frames] == [LOG_TIME_START_NS + i * 33_333_333 for i in range(N)]
    for i, f in enumerate(frames):
        src = cv2.imread(str(DAVIS / f"{i:05d}.jpg"), cv2.IMREAD_COLOR)[:, :, ::-1]
        np.testing.assert_array_equal(f.rgb, src)
        assert f.K is None and f.depth_m is None
    assert not has_ground_truth(out)

    s = import_frames(DAVIS, out, fx=700.0, fps=10, max_frames=2)
    assert s["K"] == [[700.0, 0.0, 426.5], [0.0, 700.0, 239.5], [0.0, 0.0, 1.0]] and s["period_ns"] == 100_000_000
    frames = all_frames(SourceLog(out))
    np.testing.assert_allclose(frames[1].K, s["K"])


def test_video_round_trip(tmp_path):
    need(BEAR)
    out = tmp_path / "bear.mcap"
    s = import_frames(BEAR, out, fx=600.0, max_frames=N)
    assert s["frames"] == N and s["kind"] == "video" and s["fps"] == pytest.approx(30.0)
    frames = all_frames(SourceLog(out))
    cap = cv2.VideoCapture(str(BEAR))
    for f in frames:
        ok, bgr = cap.read()
        assert ok
        err = np.abs(f.rgb.astype(np.int16) - bgr[:, :, ::-1].astype(np.int16))
        assert err.mean() < 2.0  # JPEG q95 re-encode
        np.testing.assert_allclose(f.K, [[600.0, 0, 426.5], [0, 600.0, 239.5], [0, 0, 1]])
    cap.release()
    assert f.rgb.shape == (480, 854, 3)


# ---------------------------------------------------------------------------------------------- errors


@pytest.mark.parametrize("fn", [import_tum, import_sevenscenes, import_frames])
def test_missing_and_empty_source(tmp_path, fn):
    with pytest.raises(InputError, match="does not exist"):
        fn(tmp_path / "nope", tmp_path / "x.mcap")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError) as info:
        fn(empty, tmp_path / "x.mcap")
    msg = str(info.value)
    assert "\n" not in msg and str(empty) in msg and "; " in msg
    no_leftovers(tmp_path)


def test_bad_arguments(tmp_path):
    with pytest.raises(ConfigError, match="max_frames"):
        import_frames(tmp_path, tmp_path / "x.mcap", max_frames=0)
    with pytest.raises(ConfigError, match="output directory"):
        import_frames(tmp_path, tmp_path / "no" / "x.mcap")
    with pytest.raises(ConfigError, match="fx"):
        import_frames(tmp_path, tmp_path / "x.mcap", fx=-1)
    not_video = tmp_path / "clip.mp4"
    not_video.write_bytes(b"not a video")
    with pytest.raises(InputError, match="clip.mp4"):
        import_frames(not_video, tmp_path / "x.mcap")
