"""stages.io.source_log: real tiny MCAP logs of every supported kind, written and read back (no mocks)."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from logfactory import (DEPTH_KINDS, H, K_DEFAULT, W, LogWriter, depth_pattern, frame_time, rgb_pattern,
                        write_video_log)
from mcap.reader import make_reader
from mcap.writer import IndexType

from pipeline.errors import InputError
from stages.io import source_log
from stages.io.source_log import Frame, SourceLog, TopicSelection

JPEG_TOL = 12  # max abs pixel error of a q95 JPEG of the smooth test pattern

IMAGE_CASES = [  # (kind, message encoding)
    ("foxglove.jpeg", "protobuf"), ("foxglove.png", "protobuf"), ("foxglove.rgb8", "protobuf"),
    ("foxglove.bgr8", "protobuf"), ("foxglove.mono8", "protobuf"),
    ("foxglove.jpeg", "json"), ("foxglove.png", "json"), ("foxglove.rgb8", "json"),
    ("foxglove.bgr8", "json"), ("foxglove.mono8", "json"),
    ("ros.rgb8", "cdr"), ("ros.bgr8", "cdr"), ("ros.mono8", "cdr"), ("ros.jpeg", "cdr"), ("ros.png", "cdr"),
]
DEPTH_CASES = [(k, "protobuf") for k in DEPTH_KINDS if k.startswith("foxglove")] + \
              [(k, "json") for k in DEPTH_KINDS if k.startswith("foxglove")] + \
              [(k, "cdr") for k in DEPTH_KINDS if k.startswith("ros")]
CALIBRATION_CASES = [("foxglove", "protobuf"), ("foxglove", "json"), ("ros", "cdr")]


def _all_frames(log: SourceLog) -> list[Frame]:
    t = log.frame_times()
    return log.read_frames(int(t[0]), int(t[-1]))


def _message_error(fn) -> str:
    with pytest.raises(InputError) as info:
        fn()
    msg = str(info.value)
    assert "\n" not in msg
    return msg


def _chunk_spans(path) -> list[tuple[int, int, int, int]]:
    """(start_offset, length, first_time, last_time) of every chunk."""
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    return [(c.chunk_start_offset, c.chunk_length, c.message_start_time, c.message_end_time)
            for c in summary.chunk_indexes]


def _damage(path, offset: int, n: int = 64) -> None:
    data = bytearray(path.read_bytes())
    data[offset:offset + n] = bytes(b ^ 0x5A for b in data[offset:offset + n])
    path.write_bytes(bytes(data))


# ---------------------------------------------------------------------- round trips


@pytest.mark.parametrize("kind,encoding", IMAGE_CASES)
def test_image_round_trip(tmp_path, kind, encoding):
    truth = write_video_log(tmp_path / "v.mcap", 4, kind, encoding="json" if encoding == "json" else "protobuf")
    log = SourceLog(truth.path)
    assert log.selection == TopicSelection("/camera/color", None, None)
    np.testing.assert_array_equal(log.frame_times(), truth.times)
    assert log.frame_times().dtype == np.int64
    assert log.image_size() == (W, H)
    frames = _all_frames(log)
    assert [f.log_time_ns for f in frames] == truth.times.tolist()
    for f, rgb in zip(frames, truth.rgb):
        assert f.rgb.shape == (H, W, 3) and f.rgb.dtype == np.uint8
        assert f.depth_m is None and f.K is None
        if "jpeg" in kind:
            assert np.abs(f.rgb.astype(int) - rgb).max() <= JPEG_TOL
        else:
            np.testing.assert_array_equal(f.rgb, rgb)


@pytest.mark.parametrize("kind,encoding", DEPTH_CASES)
def test_depth_round_trip(tmp_path, kind, encoding):
    # depth stamped 3 ms after each image: associated by nearest time within half a frame period
    truth = write_video_log(tmp_path / "v.mcap", 4, "foxglove.png", kind,
                            encoding="json" if encoding == "json" else "protobuf", depth_offset_ns=3_000_000)
    log = SourceLog(truth.path)
    assert log.selection.depth_topic == "/camera/depth"
    for f, d in zip(_all_frames(log), truth.depth_m):
        assert f.depth_m.shape == (H, W) and f.depth_m.dtype == np.float32
        np.testing.assert_array_equal(f.depth_m, d)  # 16UC1 mm / 1000 is exact against the mm-quantised truth
        assert f.depth_m[0, 0] == 0.0


@pytest.mark.parametrize("kind,encoding", CALIBRATION_CASES)
def test_calibration_round_trip(tmp_path, kind, encoding):
    K = np.array([[41.5, 0.0, 16.25], [0.0, 42.0, 12.5], [0.0, 0.0, 1.0]])
    truth = write_video_log(tmp_path / "v.mcap", 3, "ros.bgr8" if kind == "ros" else "foxglove.rgb8",
                            calibration=kind, encoding="json" if encoding == "json" else "protobuf", K=K)
    log = SourceLog(truth.path)
    assert log.selection.calibration_topic == "/camera/calibration"
    for f in _all_frames(log):
        assert f.K.dtype == np.float64 and f.K.shape == (3, 3)
        np.testing.assert_array_equal(f.K, K)


def test_full_rgbd_ros_log(tmp_path):
    truth = write_video_log(tmp_path / "v.mcap", 5, "ros.jpeg", "ros.16UC1", "ros")
    log = SourceLog(truth.path)
    assert log.selection == TopicSelection("/camera/color", "/camera/depth", "/camera/calibration")
    frames = _all_frames(log)
    assert len(frames) == 5
    for f, rgb, d in zip(frames, truth.rgb, truth.depth_m):
        assert np.abs(f.rgb.astype(int) - rgb).max() <= JPEG_TOL
        np.testing.assert_array_equal(f.depth_m, d)
        np.testing.assert_array_equal(f.K, K_DEFAULT)


def test_ros_image_row_padding_and_big_endian(tmp_path):
    rgb, mm = rgb_pattern(), np.round(depth_pattern() * 1000).astype(np.uint16)
    with LogWriter(tmp_path / "v.mcap") as lw:
        lw.ros_image("/cam/image_raw", frame_time(0), rgb[:, :, ::-1], "bgr8", pad=5)
        lw.ros_image("/cam/depth/image_raw", frame_time(0), mm, "16UC1", pad=2, bigendian=True)
    (f,) = _all_frames(SourceLog(tmp_path / "v.mcap"))
    np.testing.assert_array_equal(f.rgb, rgb)
    np.testing.assert_array_equal(f.depth_m, mm.astype(np.float32) / 1000)


def test_invalid_depth_values_become_zero(tmp_path):
    d = depth_pattern()
    d[5, 5], d[5, 6], d[5, 7], d[5, 8] = np.nan, np.inf, -np.inf, -1.0
    with LogWriter(tmp_path / "v.mcap") as lw:
        lw.foxglove_raw("/camera/color", frame_time(0), rgb_pattern(), "rgb8")
        lw.foxglove_raw("/camera/depth", frame_time(0), d, "32FC1")
    (f,) = _all_frames(SourceLog(tmp_path / "v.mcap"))
    assert np.isfinite(f.depth_m).all()
    assert (f.depth_m[5, 5:9] == 0).all()
    assert f.depth_m[10, 10] == d[10, 10]


# ---------------------------------------------------------------------- time ranges and association


def test_read_frames_returns_exactly_the_frames_in_range(tmp_path):
    truth = write_video_log(tmp_path / "v.mcap", 12, "foxglove.png", "foxglove.32FC1", "foxglove")
    log = SourceLog(truth.path)
    assert len(_chunk_spans(truth.path)) > 3  # the range read really has an index to use
    t = truth.times
    got = [f.log_time_ns for f in log.read_frames(int(t[3]), int(t[7]))]  # inclusive on both ends
    assert got == t[3:8].tolist()
    got = [f.log_time_ns for f in log.read_frames(int(t[3]) + 1, int(t[7]) - 1)]
    assert got == t[4:7].tolist()
    assert log.read_frames(int(t[3]) + 1, int(t[3]) + 2) == []
    assert log.read_frames(int(t[7]), int(t[3])) == []
    assert [f.log_time_ns for f in log.read_frames(0, 2**63 - 2)] == t.tolist()
    for f in log.read_frames(int(t[3]), int(t[7])):
        i = int(np.searchsorted(t, f.log_time_ns))
        np.testing.assert_array_equal(f.rgb, truth.rgb[i])
        np.testing.assert_array_equal(f.depth_m, truth.depth_m[i])


@pytest.mark.parametrize("kind", ["foxglove.jpeg", "ros.jpeg", "foxglove.png", "ros.rgb8"])
def test_read_images_keep_a_jpeg_payload_as_it_is_and_decode_as_read_frames(tmp_path, kind):
    """read_images (fuse's world images) hands a JPEG payload on byte for byte (a JPEG that decodes to the same
    pixels, whatever its message's format string says) and decodes any image on demand as read_frames does."""
    truth = write_video_log(tmp_path / "v.mcap", 6, kind)
    log = SourceLog(truth.path)
    t = truth.times
    images = log.read_images(int(t[1]), int(t[4]))
    frames = log.read_frames(int(t[1]), int(t[4]))
    assert [im.log_time_ns for im in images] == [f.log_time_ns for f in frames] == t[1:5].tolist()
    stored = {m.log_time: m.data for _, _, m in log._iter([log.selection.image_topic])}
    for im, f in zip(images, frames):
        np.testing.assert_array_equal(im.rgb(), f.rgb)
        if "jpeg" in kind:  # the message's payload, byte for byte (the message's other fields around it)
            assert im.jpeg[:3] == b"\xff\xd8\xff" and im.jpeg in stored[im.log_time_ns]
            assert len(stored[im.log_time_ns]) - len(im.jpeg) < 200
        else:
            assert im.jpeg is None
    assert log.read_images(int(t[4]), int(t[1])) == []


def test_read_frames_uses_the_index_not_a_rescan(tmp_path):
    # Damage the last chunk: frames whose chunks are intact still read; only a range over it fails.
    truth = write_video_log(tmp_path / "v.mcap", 12, "foxglove.rgb8", compression="none")
    spans = _chunk_spans(truth.path)
    off, length, first, _ = spans[-1]
    _damage(truth.path, off + length // 2)
    log = SourceLog(truth.path)
    early = [t for t in truth.times.tolist() if t < first]
    assert len(early) >= 6
    assert [f.log_time_ns for f in log.read_frames(early[0], early[-1])] == early
    msg = _message_error(lambda: log.read_frames(int(truth.times[-1]), int(truth.times[-1])))
    assert "is corrupt" in msg and "mcap recover" in msg


def test_frame_times_reads_message_indexes_without_decompressing(tmp_path):
    # (compressed images: opening the log needs no message, unlike raw images whose encoding is peeked)
    truth = write_video_log(tmp_path / "v.mcap", 10, "foxglove.png", compression="none")
    for off, length, _, _ in _chunk_spans(truth.path):
        _damage(truth.path, off + length // 2)
    np.testing.assert_array_equal(SourceLog(truth.path).frame_times(), truth.times)


@pytest.mark.parametrize("options", [{"index_types": IndexType.CHUNK}, {"use_statistics": False},
                                     {"index_types": IndexType.CHUNK, "use_statistics": False}])
def test_files_without_message_indexes_or_statistics(tmp_path, options):
    truth = write_video_log(tmp_path / "v.mcap", 6, "ros.bgr8", "ros.32FC1", "ros", **options)
    log = SourceLog(truth.path)
    assert log.selection == TopicSelection("/camera/color", "/camera/depth", "/camera/calibration")
    np.testing.assert_array_equal(log.frame_times(), truth.times)
    frames = log.read_frames(int(truth.times[1]), int(truth.times[4]))
    assert [f.log_time_ns for f in frames] == truth.times[1:5].tolist()
    np.testing.assert_array_equal(frames[0].depth_m, truth.depth_m[1])


def test_depth_association_within_half_a_period(tmp_path):
    with LogWriter(tmp_path / "v.mcap") as lw:
        for i in range(6):
            lw.foxglove_raw("/camera/color", frame_time(i), rgb_pattern(i), "rgb8")
        lw.foxglove_raw("/camera/depth", frame_time(0) - 5_000_000, depth_pattern(0), "32FC1")   # 5 ms early
        lw.foxglove_raw("/camera/depth", frame_time(1) + 16_000_000, depth_pattern(1), "32FC1")  # < half period
        # frame 2: no depth; frame 3: depth 20 ms late (> half period) -> nearer to frame 4? no: 13 ms from 4
        lw.foxglove_raw("/camera/depth", frame_time(3) + 20_000_000, depth_pattern(4), "32FC1")
        lw.foxglove_raw("/camera/depth", frame_time(5) + 30_000_000, depth_pattern(5), "32FC1")   # too late
    log = SourceLog(tmp_path / "v.mcap")
    frames = _all_frames(log)
    np.testing.assert_array_equal(frames[0].depth_m, depth_pattern(0))
    np.testing.assert_array_equal(frames[1].depth_m, depth_pattern(1))
    assert frames[2].depth_m is None
    assert frames[3].depth_m is None
    np.testing.assert_array_equal(frames[4].depth_m, depth_pattern(4))
    assert frames[5].depth_m is None
    # a range read associates depth exactly as a full read does, even across the range boundary
    (f0,) = log.read_frames(frame_time(0), frame_time(0))
    np.testing.assert_array_equal(f0.depth_m, depth_pattern(0))
    (f4,) = log.read_frames(frame_time(4), frame_time(4))
    np.testing.assert_array_equal(f4.depth_m, depth_pattern(4))


def test_calibration_nearest_in_time(tmp_path):
    K2 = K_DEFAULT.copy()
    K2[0, 0] = 55.0
    uncalibrated = np.zeros((3, 3))
    with LogWriter(tmp_path / "v.mcap") as lw:
        lw.ros_camera_info("/info", frame_time(0) - 10, K_DEFAULT)
        lw.ros_camera_info("/info", frame_time(2), uncalibrated)  # ROS "uncalibrated": ignored
        lw.ros_camera_info("/info", frame_time(4) - 10, K2)
        for i in range(6):
            lw.ros_image("/image", frame_time(i), rgb_pattern(i), "rgb8")
    frames = _all_frames(SourceLog(tmp_path / "v.mcap"))
    Ks = [f.K[0, 0] for f in frames]
    assert Ks == [30.0, 30.0, 55.0, 55.0, 55.0, 55.0]  # frame 2 is 20 ns nearer the second calibration
    assert not frames[0].K.flags.writeable


@pytest.mark.parametrize("cache_max", [4096, 5])
def test_calibration_per_frame_read_in_windows(tmp_path, monkeypatch, cache_max):
    """A calibration per frame, changing every frame: each frame of every read range gets its own, whether the
    range is read once or in overlapping pieces (decoded calibrations are kept between calls, in a cache that
    starts again past its cap), and a read without depth leaves depth out."""
    monkeypatch.setattr(source_log, "_CAL_CACHE_MAX", cache_max)
    with LogWriter(tmp_path / "v.mcap", chunk_size=512) as lw:
        for i in range(40):
            K = K_DEFAULT.copy()
            K[0, 0] = 20.0 + i
            lw.foxglove_calibration("/camera/calibration", frame_time(i), K)
            lw.foxglove_compressed("/camera/color", frame_time(i), rgb_pattern(i), "png")
            lw.foxglove_raw("/camera/depth", frame_time(i), depth_pattern(i), "32FC1")
    log = SourceLog(tmp_path / "v.mcap")
    for a, b in [(0, 15), (12, 27), (24, 39), (5, 5), (0, 39)]:
        frames = log.read_frames(frame_time(a), frame_time(b))
        assert [f.K[0, 0] for f in frames] == [20.0 + i for i in range(a, b + 1)]
        assert all(f.depth_m is not None for f in frames)
    frames = SourceLog(tmp_path / "v.mcap").read_frames(frame_time(3), frame_time(9), depth=False)
    assert [f.K[0, 0] for f in frames] == [23.0 + i for i in range(7)]
    assert all(f.depth_m is None for f in frames)
    np.testing.assert_array_equal(frames[0].rgb, rgb_pattern(3))


def test_single_frame_log_gets_depth_at_any_offset(tmp_path):
    with LogWriter(tmp_path / "v.mcap") as lw:
        lw.foxglove_compressed("/camera/color", frame_time(0), rgb_pattern(), "png")
        lw.foxglove_raw("/camera/depth", frame_time(0) + 10**9, depth_pattern(), "32FC1")
    (f,) = _all_frames(SourceLog(tmp_path / "v.mcap"))
    np.testing.assert_array_equal(f.depth_m, depth_pattern())


def test_ros_compressed_depth_is_depth_not_colour(tmp_path):
    truth = write_video_log(tmp_path / "v.mcap", 3, "ros.jpeg", "ros.compressedDepth")
    log = SourceLog(truth.path)
    assert log.selection == TopicSelection("/camera/color", "/camera/depth", None)
    for f, d in zip(_all_frames(log), truth.depth_m):
        np.testing.assert_array_equal(f.depth_m, d)


def test_source_log_pickles(tmp_path):
    truth = write_video_log(tmp_path / "v.mcap", 3, "foxglove.png", "foxglove.16UC1", "foxglove")
    log = SourceLog(truth.path)
    _all_frames(log)  # populate caches and decoders
    clone = pickle.loads(pickle.dumps(log))
    assert clone.selection == log.selection
    (f,) = clone.read_frames(int(truth.times[1]), int(truth.times[1]))
    np.testing.assert_array_equal(f.rgb, truth.rgb[1])


def test_two_logs_in_one_process_decode_their_own_schemas(tmp_path):
    # Protobuf decoder caches are keyed by schema id, which differs per file: each log gets its own.
    a = write_video_log(tmp_path / "a.mcap", 2, "foxglove.rgb8", calibration="foxglove")
    with LogWriter(tmp_path / "b.mcap") as lw:
        lw.foxglove_compressed("/camera/color", frame_time(0), rgb_pattern(), "png")
    _all_frames(SourceLog(a.path))
    (f,) = _all_frames(SourceLog(tmp_path / "b.mcap"))
    np.testing.assert_array_equal(f.rgb, rgb_pattern())


# ---------------------------------------------------------------------- topic selection


def test_auto_detect_ignores_ground_truth_and_outputs(tmp_path):
    with LogWriter(tmp_path / "v.mcap") as lw:
        for i in range(3):
            t = frame_time(i)
            lw.foxglove_compressed("/camera/color/compressed", t, rgb_pattern(i), "jpeg")
            lw.foxglove_raw("/camera/depth", t, depth_pattern(i), "32FC1")
            lw.foxglove_calibration("/camera/calibration", t)
            lw.foxglove_raw("/gt/depth", t, depth_pattern(i), "32FC1")
            lw.foxglove_raw("/gt/dynamic_mask", t, np.zeros((H, W), np.uint8), "mono8")
            lw.foxglove_calibration("/gt/calibration", t)
            lw.foxglove_compressed("/longdpm/world/image", t, rgb_pattern(i), "jpeg")
            lw.json("/stats", t, "longdpm.Json", {"i": i})
    log = SourceLog(tmp_path / "v.mcap")
    assert log.selection == TopicSelection("/camera/color/compressed", "/camera/depth", "/camera/calibration")
    # ignored topics can still be named explicitly
    log = SourceLog(tmp_path / "v.mcap", depth_topic="/gt/depth", calibration_topic="/gt/calibration")
    assert log.selection == TopicSelection("/camera/color/compressed", "/gt/depth", "/gt/calibration")


def _ambiguous_log(path):
    with LogWriter(path) as lw:
        t = frame_time(0)
        lw.foxglove_compressed("/cam_a/compressed", t, rgb_pattern(), "jpeg")
        lw.ros_image("/cam_b/image_raw", t, rgb_pattern(), "rgb8")
        lw.ros_image("/cam_b/depth", t, depth_pattern(), "32FC1")
        lw.foxglove_raw("/cam_a/depth", t, depth_pattern(), "32FC1")
        lw.ros_camera_info("/cam_b/camera_info", t)
        lw.foxglove_calibration("/cam_a/calibration", t)


def test_ambiguous_topics_list_candidates(tmp_path):
    path = tmp_path / "v.mcap"
    _ambiguous_log(path)
    msg = _message_error(lambda: SourceLog(path))
    assert "several image topics: /cam_a/compressed, /cam_b/image_raw" in msg and "--image-topic" in msg
    msg = _message_error(lambda: SourceLog(path, image_topic="/cam_a/compressed"))
    assert "several depth topics: /cam_a/depth, /cam_b/depth" in msg and "--depth-topic" in msg
    msg = _message_error(lambda: SourceLog(path, image_topic="/cam_a/compressed", depth_topic="/cam_a/depth"))
    assert "several calibration topics: /cam_a/calibration, /cam_b/camera_info" in msg
    assert "--calibration-topic" in msg
    log = SourceLog(path, "/cam_b/image_raw", "/cam_b/depth", "/cam_b/camera_info")
    assert log.selection == TopicSelection("/cam_b/image_raw", "/cam_b/depth", "/cam_b/camera_info")
    (f,) = _all_frames(log)
    np.testing.assert_array_equal(f.rgb, rgb_pattern())


def test_no_image_topic_lists_what_the_log_has(tmp_path):
    with LogWriter(tmp_path / "v.mcap") as lw:
        lw.foxglove_raw("/camera/depth", frame_time(0), depth_pattern(), "32FC1")
        lw.json("/stats", frame_time(0), "longdpm.Json", {})
    msg = _message_error(lambda: SourceLog(tmp_path / "v.mcap"))
    assert "has no image topic" in msg
    assert "/camera/depth (foxglove.RawImage, 32FC1)" in msg and "/stats (longdpm.Json)" in msg


def test_named_topic_not_found_lists_topics(tmp_path):
    truth = write_video_log(tmp_path / "v.mcap", 2, "foxglove.jpeg", "foxglove.32FC1", "foxglove")
    for kw, flag in [("image_topic", "--image-topic"), ("depth_topic", "--depth-topic"),
                     ("calibration_topic", "--calibration-topic")]:
        msg = _message_error(lambda: SourceLog(truth.path, **{kw: "/nope"}))
        assert "'/nope'" in msg and flag in msg and "is not in" in msg
        assert "/camera/color (foxglove.CompressedImage)" in msg and "/camera/depth" in msg


def test_named_topic_of_the_wrong_kind(tmp_path):
    truth = write_video_log(tmp_path / "v.mcap", 2, "foxglove.jpeg", "foxglove.32FC1")
    msg = _message_error(lambda: SourceLog(truth.path, image_topic="/camera/depth"))
    assert "32FC1" in msg and "not a supported image stream" in msg and "/camera/color" in msg
    msg = _message_error(lambda: SourceLog(truth.path, depth_topic="/camera/color"))
    assert "not a supported depth stream" in msg


def test_no_messages_on_the_image_topic(tmp_path):
    with LogWriter(tmp_path / "v.mcap") as lw:
        lw.foxglove_raw("/camera/depth", frame_time(0), depth_pattern(), "32FC1")
        lw.foxglove_compressed("/camera/color", frame_time(0), rgb_pattern(), "png")
    # rewrite without the colour messages: register the channel but write none on it
    with LogWriter(tmp_path / "empty.mcap") as lw:
        lw.foxglove_raw("/camera/depth", frame_time(0), depth_pattern(), "32FC1")
        lw._channel("/camera/color", ("foxglove.CompressedImage", "protobuf"),
                    lambda: lw._w.register_schema("foxglove.CompressedImage", "protobuf", b""), "protobuf")
    msg = _message_error(lambda: SourceLog(tmp_path / "empty.mcap"))
    assert "no messages on image topic /camera/color" in msg and "--image-topic" in msg
    msg = _message_error(lambda: SourceLog(tmp_path / "empty.mcap", image_topic="/camera/color"))
    assert "no messages on image topic '/camera/color'" in msg


# ---------------------------------------------------------------------- bad files


def test_missing_path(tmp_path):
    msg = _message_error(lambda: SourceLog(tmp_path / "missing.mcap"))
    assert "does not exist" in msg and "missing.mcap" in msg
    assert "is not a file" in _message_error(lambda: SourceLog(tmp_path))


def test_not_an_mcap(tmp_path):
    (tmp_path / "x.db3").write_bytes(b"SQLite format 3\x00" + bytes(100))
    msg = _message_error(lambda: SourceLog(tmp_path / "x.db3"))
    assert "is not an MCAP file" in msg and "mcap convert" in msg
    (tmp_path / "e.mcap").write_bytes(b"")
    assert "is empty" in _message_error(lambda: SourceLog(tmp_path / "e.mcap"))


@pytest.mark.parametrize("fraction", [0.5, 0.9])
def test_truncated_file(tmp_path, fraction):
    truth = write_video_log(tmp_path / "v.mcap", 6, "foxglove.png", "foxglove.32FC1", "foxglove")
    data = truth.path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * fraction)])
    msg = _message_error(lambda: SourceLog(cut))
    assert "truncated" in msg and f"mcap recover {cut}" in msg


def test_corrupt_footer_or_summary(tmp_path):
    truth = write_video_log(tmp_path / "v.mcap", 4, "foxglove.png")
    data = bytearray(truth.path.read_bytes())
    data[-30:-9] = bytes(21)  # footer fields zeroed/garbled, trailing magic intact
    data[-29] = 0xFF
    truth.path.write_bytes(bytes(data))
    msg = _message_error(lambda: SourceLog(truth.path))
    assert "mcap recover" in msg


def test_unindexed_file(tmp_path):
    truth = write_video_log(tmp_path / "v.mcap", 3, "foxglove.png", use_chunking=False)
    msg = _message_error(lambda: SourceLog(truth.path))
    assert "no chunk index" in msg and "mcap recover" in msg


def test_undecodable_image_payload(tmp_path):
    with LogWriter(tmp_path / "v.mcap") as lw:
        lw.foxglove_compressed("/camera/color", frame_time(0), None, "jpeg", data=b"definitely not a jpeg")
    log = SourceLog(tmp_path / "v.mcap")
    msg = _message_error(lambda: log.read_frames(0, 2**62))
    assert "cannot decode" in msg and "'/camera/color'" in msg and str(frame_time(0)) in msg
    assert "cannot decode" in _message_error(log.image_size)


def test_raw_image_with_too_few_bytes(tmp_path):
    with LogWriter(tmp_path / "v.mcap") as lw:
        lw.ros_image("/image", frame_time(0), rgb_pattern(), "rgb8")
        lw.ros("/image", frame_time(1), "sensor_msgs/msg/Image", {
            "header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": ""}, "height": H, "width": W,
            "encoding": "rgb8", "is_bigendian": 0, "step": W * 3, "data": b"\x00" * 10})
    msg = _message_error(lambda: _all_frames(SourceLog(tmp_path / "v.mcap")))
    assert "cannot decode" in msg and "do not hold" in msg


def test_depth_and_calibration_size_mismatch(tmp_path):
    with LogWriter(tmp_path / "d.mcap") as lw:
        lw.foxglove_raw("/camera/color", frame_time(0), rgb_pattern(), "rgb8")
        lw.foxglove_raw("/camera/depth", frame_time(0), depth_pattern(w=16, h=12), "32FC1")
    msg = _message_error(lambda: _all_frames(SourceLog(tmp_path / "d.mcap")))
    assert "16x12" in msg and f"{W}x{H}" in msg and "--depth-topic" in msg
    with LogWriter(tmp_path / "c.mcap") as lw:
        lw.foxglove_raw("/camera/color", frame_time(0), rgb_pattern(), "rgb8")
        lw.foxglove_calibration("/camera/calibration", frame_time(0), K_DEFAULT, 640, 480)
    msg = _message_error(lambda: _all_frames(SourceLog(tmp_path / "c.mcap")))
    assert "640x480" in msg and "--calibration-topic" in msg



def test_unusable_channels_are_skipped_by_auto_detection(tmp_path):
    with LogWriter(tmp_path / "v.mcap") as lw:
        t = frame_time(0)
        lw.foxglove_compressed("/camera/color", t, rgb_pattern(), "png")
        lw.add("/ros1/image", t, b"\x00" * 16, schema_name="sensor_msgs/Image", message_encoding="ros1",
               schema_encoding="ros1msg")
        lw.add("/broken/image", t, b"\xff\xff\xff", schema_name="foxglove.RawImage", message_encoding="json",
               schema_encoding="jsonschema")
        lw.add("/cbor/image", t, b"\xa0", schema_name="foxglove.RawImage", message_encoding="cbor",
               schema_encoding="jsonschema")
        lw.ros_image("/camera/ir", t, np.zeros((H, W, 2), np.uint8), "yuv422")
    log = SourceLog(tmp_path / "v.mcap")
    assert log.selection == TopicSelection("/camera/color", None, None)
    msg = _message_error(lambda: SourceLog(tmp_path / "v.mcap", image_topic="/ros1/image"))
    assert "sensor_msgs/Image (ros1)" in msg and "not a supported image stream" in msg
    msg = _message_error(lambda: SourceLog(tmp_path / "v.mcap", image_topic="/cbor/image"))
    assert "unsupported message encoding 'cbor'" in msg
    msg = _message_error(lambda: SourceLog(tmp_path / "v.mcap", image_topic="/camera/ir"))
    assert "yuv422" in msg and "not a supported image stream" in msg
    msg = _message_error(lambda: SourceLog(tmp_path / "v.mcap", image_topic="/broken/image"))
    assert "cannot decode" in msg and "'/broken/image'" in msg


def test_ros_compressed_depth_32fc1_inverse_depth(tmp_path):
    d = depth_pattern()
    with LogWriter(tmp_path / "v.mcap") as lw:
        lw.ros_compressed("/camera/color/image_raw/compressed", frame_time(0), rgb_pattern())
        lw.ros_compressed_depth("/camera/depth/image_raw/compressedDepth", frame_time(0), d, float32=True)
    log = SourceLog(tmp_path / "v.mcap")
    assert log.selection.depth_topic == "/camera/depth/image_raw/compressedDepth"
    (f,) = _all_frames(log)
    assert f.depth_m[0, 0] == 0.0
    np.testing.assert_allclose(f.depth_m, d, atol=2e-3)  # quantisation step ~ z^2 / 10100 m


def test_rgba_and_bgra_drop_alpha(tmp_path):
    rgb = rgb_pattern()
    alpha = np.full((H, W, 1), 7, np.uint8)
    with LogWriter(tmp_path / "v.mcap") as lw:
        lw.ros_image("/a", frame_time(0), np.concatenate([rgb, alpha], axis=2), "rgba8")
        lw.foxglove_raw("/b", frame_time(0), np.concatenate([rgb[:, :, ::-1], alpha], axis=2), "bgra8",
                        encoding="json")
    for topic in ("/a", "/b"):
        (f,) = _all_frames(SourceLog(tmp_path / "v.mcap", image_topic=topic))
        np.testing.assert_array_equal(f.rgb, rgb)
