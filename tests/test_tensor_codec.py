"""The compact dense encoding: stated error bounds (property tests), and reads that touch only what they ask for."""

from __future__ import annotations

import dataclasses
import io
import json
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.errors import ArtifactError

from schemas.tensor import (QDELTA_EPS, decode_tensor, encode_f16, encode_qdelta, encode_tensor, f16_roundtrip,
                            read_header)

SHAPE = (6, 7, 3)


def maps(draw_scale: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.standard_normal(SHAPE) * draw_scale).astype(np.float32)


@settings(max_examples=60, deadline=None)
@given(scale=st.sampled_from([1e-7, 1e-3, 1.0, 40.0, 3e4, 1e6]), seed=st.integers(0, 2**31 - 1))
def test_f16_error_bound(scale, seed):
    x = maps(scale, seed)
    y, header = decode_tensor(encode_f16(x, source_frame=1))
    assert y.dtype == np.float32 and y.shape == x.shape and header["source_frame"] == 1
    # 2**-11 relative, plus float16's subnormal spacing; values beyond float16's range are stored losslessly
    assert np.all(np.abs(y - x) <= 2.0 ** -11 * np.abs(x) + 2.0 ** -25)
    if np.abs(x).max() > 65000:
        assert header.get("codec", "raw") == "raw" and np.array_equal(x, y)


def test_f16_decodes_every_bit_pattern_as_numpys_cast():
    # every float16 pattern (subnormals, infinities, NaN payloads) through the f16s codec's decode
    codes = np.arange(65536, dtype=np.uint16)
    payload = encode_tensor(np.zeros(1, np.float32))  # a valid header to swap the codec into
    header = read_header(payload)[0]
    header.update(codec="f16s", shape=[65536], dtype="float32")
    h = json.dumps(header).encode()
    planes = codes.view(np.uint8).reshape(-1, 2).T.tobytes()  # low bytes, then high bytes
    y, _ = decode_tensor(struct.pack("<I", len(h)) + h + planes)
    assert np.array_equal(y.view(np.uint32), codes.view("<f2").astype(np.float32).view(np.uint32))


@settings(max_examples=60, deadline=None)
@given(scale=st.sampled_from([1e-3, 1.0, 40.0, 3e3]), motion=st.sampled_from([0.0, 1e-4, 0.05, 2.0, 100.0]),
       seed=st.integers(0, 2**31 - 1))
def test_qdelta_error_bound(scale, motion, seed):
    rng = np.random.default_rng(seed)
    ref_true = maps(scale, seed)
    ref = f16_roundtrip(ref_true)
    moving = rng.random(SHAPE[:2]) < 0.3
    x = (ref_true + motion * scale * moving[..., None] * rng.standard_normal(SHAPE)).astype(np.float32)
    data = encode_qdelta(x, ref)
    y, header = decode_tensor(data, reference=ref)
    norm = np.linalg.norm(ref, axis=-1, keepdims=True)
    if header.get("codec") in ("qdelta", "qdelta8"):
        assert np.all(np.abs(y - x) <= QDELTA_EPS / 2 * norm + 1e-6 * np.abs(x) + 1e-30)
    else:  # the steps would overflow int16: the map is stored f16s
        assert np.all(np.abs(y - x) <= 2.0 ** -11 * np.abs(x) + 2.0 ** -25)
    assert np.all(np.abs(y - x) <= 2.0 ** -10 * np.maximum(norm, np.abs(x)) + 1e-6 * np.abs(x) + 2.0 ** -25)


def camera_map(seed: int, depth_scale: float, lateral_px: float, hw=(12, 17)):
    """(points (H, W, 3) float32 in a chunk frame, T_chunk_cam, K, points in the camera): pixels' rays at random
    depths, moved off their rays by ``lateral_px`` pixels (normal), seen by a rotated, shifted camera."""
    rng = np.random.default_rng(seed)
    H, W = hw
    f = rng.uniform(20, 900)
    K = np.array([[f, rng.uniform(-1, 1), W / 2 + rng.normal()], [0, f * rng.uniform(0.9, 1.1), H / 2], [0, 0, 1]])
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    rays[..., :2] += rng.normal(0, lateral_px / f, (H, W, 2))
    z = depth_scale * np.exp(rng.normal(0, 1, (H, W)))
    X = rays * z[..., None]
    a = rng.normal(size=3)
    A = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    R = np.linalg.qr(np.eye(3) + A)[0]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, rng.normal(0, 3 * depth_scale, 3)
    return (X @ R.T + T[:3, 3]).astype(np.float32), T, K, X


@settings(max_examples=60, deadline=None)
@given(depth=st.sampled_from([1e-3, 0.5, 4.0, 300.0, 2e4]), lateral=st.sampled_from([0.0, 0.3, 5.0, 200.0]),
       seed=st.integers(0, 2**31 - 1))
def test_rays_error_bound(depth, lateral, seed):
    from schemas.tensor import encode_rays

    P, T, K, _ = camera_map(seed, depth, lateral)
    y, header = decode_tensor(encode_rays(P, T, K, source_frame=2))
    assert y.dtype == np.float32 and y.shape == P.shape and header["source_frame"] == 2
    # the bound of the float32 map itself (X recomputed from it), plus float32 rounding of the decoded value
    X = (P.astype(np.float64) - T[:3, 3]) @ T[:3, :3]
    err = np.linalg.norm(y.astype(np.float64) - P, axis=-1)
    slack = 2e-6 * (np.linalg.norm(P, axis=-1) + np.linalg.norm(T[:3, 3]) + np.linalg.norm(X, axis=-1))
    if header.get("codec") == "rays":
        assert np.all(err <= 2.0 ** -11 * (2 * X[..., 2] + np.linalg.norm(X, axis=-1)) + slack)
    else:  # a depth outside float16's normal range, or lateral steps beyond int16: stored f16s (or raw)
        H, W = P.shape[:2]
        u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
        on_ray = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
        with np.errstate(all="ignore"):
            steps = np.abs(X[..., :2] / X[..., 2:] - on_ray[..., :2]) / 2.0 ** -10
        assert X[..., 2].min() <= 2.0 ** -14 or X[..., 2].max() > 65000 or steps.max() > 32767 - 1
        assert np.all(np.abs(y - P) <= 2.0 ** -11 * np.abs(P) + 2.0 ** -25)  # raw: exact


@settings(max_examples=40, deadline=None)
@given(depth=st.sampled_from([1e-3, 0.5, 4.0, 2e4, 1e6]), lateral=st.sampled_from([0.0, 0.3, 200.0]),
       codec=st.sampled_from(["rays", "f16s", "raw"]), n=st.sampled_from([0, 1, 50, 10_000]),
       seed=st.integers(0, 2**31 - 1))
def test_a_pixel_subset_decodes_bit_for_bit_as_those_pixels_of_the_whole_map(depth, lateral, codec, n, seed):
    """decode_pixels (fuse's previews) gives the same float32 bits as the full decode at those pixels, for every
    codec a P_i(i) may have (including rays' and f16s' fall-backs: a depth beyond float16 is stored raw)."""
    from schemas.tensor import decode_pixels, encode_rays

    P, T, K, _ = camera_map(seed, depth, lateral)
    data = {"rays": lambda: encode_rays(P, T, K), "f16s": lambda: encode_f16(P), "raw": lambda: encode_tensor(P)}[codec]()
    pixels = np.random.default_rng(seed).integers(0, P.shape[0] * P.shape[1], n)
    full = decode_tensor(data)[0].reshape(-1, 3)[pixels]
    part = decode_pixels(data, pixels)
    assert part.dtype == np.float32 and part.shape == (n, 3)
    assert np.array_equal(part.view(np.uint32), full.view(np.uint32))


def test_a_pixel_subset_checks_its_pixels_and_decodes_other_codecs_whole():
    from schemas.tensor import decode_pixels, encode_logq

    P = np.full((4, 5, 3), 1.5, np.float32)
    with pytest.raises(IndexError):
        decode_pixels(encode_f16(P), np.array([20]))
    assert np.array_equal(decode_pixels(encode_logq(P), np.array([3, 0])), decode_tensor(encode_logq(P))[0].reshape(-1, 3)[[3, 0]])
    with pytest.raises(ValueError, match="reference"):
        decode_pixels(encode_qdelta(P + 0.01, P), np.array([0]))


def test_rays_on_their_rays_store_only_depth_and_fall_back_behind_the_camera():
    import zstandard

    from schemas.tensor import encode_rays

    P, T, K, X = camera_map(3, 2.0, 0.0, hw=(96, 128))
    on_rays = encode_rays(P, T, K)
    noisy = encode_rays(camera_map(3, 2.0, 3.0, hw=(96, 128))[0], T, K)
    packed = lambda b: len(zstandard.ZstdCompressor(level=3).compress(b))  # noqa: E731
    assert read_header(on_rays)[0]["codec"] == read_header(noisy)[0]["codec"] == "rays"
    # zero offsets compress away: depth alone, about a third of the float16 map
    assert packed(on_rays) < 0.5 * packed(encode_f16(P))
    assert packed(on_rays) < packed(noisy)
    behind = P.copy()
    behind[5, 7] = (T[:3, :3] @ (-X[5, 7]) + T[:3, 3]).astype(np.float32)  # the point mirrored behind the camera
    assert read_header(encode_rays(behind, T, K))[0]["codec"] == "f16s"
    nan = P.copy()
    nan[0, 0, 1] = np.nan
    assert read_header(encode_rays(nan, T, K))[0].get("codec", "raw") == "raw"
    # what the decoder could not invert exactly: a camera that is not rigid, a K that is not a pinhole matrix,
    # a map that is not (H, W, 3)
    squashed = T.copy()
    squashed[:3, :3] *= 1.01
    skewed = K.copy()
    skewed[1, 0] = 0.5
    four = np.concatenate([P, P[..., :1]], axis=-1)
    for args in ((P, squashed, K), (P, T, skewed), (four, T, K)):
        data = encode_rays(*args)
        assert read_header(data)[0]["codec"] == "f16s"
        assert np.allclose(decode_tensor(data)[0], args[0], rtol=2.0 ** -10)


@settings(max_examples=60, deadline=None)
@given(scale=st.sampled_from([1e-30, 1e-3, 1.0, 1.14, 40.0, 1e30]), seed=st.integers(0, 2**31 - 1))
def test_logq_relative_error_bound_and_order(scale, seed):
    from schemas.tensor import LOGQ_DELTA, encode_logq

    rng = np.random.default_rng(seed)
    c = (scale * (1 + rng.exponential(1.0, (9, 11)))).astype(np.float32)
    y, header = decode_tensor(encode_logq(c))
    assert header["codec"] in ("logq", "logq8")
    assert np.all(np.abs(y / c - 1) <= 2 ** (LOGQ_DELTA / 2) - 1 + 1e-6)
    order = np.argsort(c, axis=None, kind="stable")
    assert np.all(np.diff(y.reshape(-1)[order]) >= 0)          # never reorders confidences
    bad = c.copy()
    bad[0, 0] = 0.0
    assert read_header(encode_logq(bad))[0].get("codec", "raw") not in ("logq", "logq8")     # non-positive: f16s or raw


def test_static_pixels_store_zero_steps_and_compress():
    import zstandard

    rng = np.random.default_rng(0)
    ref = f16_roundtrip((rng.random((96, 128, 3)) * 4 + [0, 0, 2]).astype(np.float32))
    x = ref.copy()
    x[:10, :10] += 0.3                           # a moving object
    data = encode_qdelta(x, ref)
    assert read_header(data)[0]["codec"] in ("qdelta", "qdelta8")
    raw = encode_tensor(x)
    assert len(zstandard.compress(data)) < 0.05 * len(zstandard.compress(raw))


def test_a_codec_from_a_newer_version_is_a_clear_artifact_error():
    data = encode_f16(np.ones((2, 2, 3), np.float32))
    header, off = read_header(data)
    other = json.dumps({**header, "codec": "f8z"}).encode()
    with pytest.raises(ArtifactError, match="unknown longdpm.tensor codec 'f8z'.*newer longdpm"):
        decode_tensor(struct.pack("<I", len(other)) + other + bytes(data[off:]))


def test_qdelta_needs_its_reference_and_raw_is_unchanged():
    x = maps(2.0, 1)
    with pytest.raises(ValueError, match="reference"):
        decode_tensor(encode_qdelta(x, f16_roundtrip(x) + 0.01))
    y, h = decode_tensor(encode_tensor(x.astype(np.float64), frame=3))   # the lossless codec stays exact
    assert np.array_equal(y, x.astype(np.float64)) and h["frame"] == 3


@settings(max_examples=60, deadline=None)
@given(spread=st.sampled_from([0, 1, 3, 100, 127, 128, 200, 5000, 32767]), wide_share=st.sampled_from([0.0, 0.01, 0.1, 0.2]),
       seed=st.integers(0, 2**31 - 1))
def test_one_byte_steps_decode_to_the_same_floats_as_two_byte_steps(spread, wide_share, seed):
    """qdelta / logq steps stored one byte each, with the wide steps as exceptions, decode bit for bit to what the
    two-byte planes give; more wide steps than the codec's limit keep the two-byte planes."""
    from schemas import tensor

    rng = np.random.default_rng(seed)
    shape = (23, 29, 3)
    ref = f16_roundtrip((rng.standard_normal(shape) * 3 + [0, 0, 5]).astype(np.float32))
    step = tensor.qdelta_step(ref, QDELTA_EPS)
    q = rng.integers(-2, 3, shape) * (rng.random(shape) < 0.5)
    wide = rng.random(shape) < wide_share
    q[wide] = rng.integers(-spread, spread + 1, int(wide.sum()))
    x = (ref + q * step).astype(np.float32)
    conf = np.exp2(rng.normal(0.2, 0.05, shape[:2]) + wide[..., 0] * rng.uniform(-1, 1) * spread / 1000)
    conf = conf.astype(np.float32)
    one = encode_qdelta(x, ref), tensor.encode_logq(conf)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(tensor, "_narrow", lambda *a: None)   # the two-byte planes of older files
        two = encode_qdelta(x, ref), tensor.encode_logq(conf)
    for a, b, reference, max_wide in zip(one, two, (ref, None), (tensor.QDELTA8_MAX_WIDE, tensor.LOGQ8_MAX_WIDE)):
        ha, hb = read_header(a)[0], read_header(b)[0]
        assert hb["codec"] in ("qdelta", "logq", "f16s", "raw")
        if ha["codec"] not in ("qdelta8", "logq8"):
            assert a == b
            continue
        ya, yb = decode_tensor(a, reference)[0], decode_tensor(b, reference)[0]
        assert ya.dtype == yb.dtype == np.float32 and np.array_equal(ya.view(np.uint32), yb.view(np.uint32))
        assert ha["wide"] <= ya.size // max_wide and len(a) < len(b)


@settings(max_examples=40, deadline=None)
@given(scale=st.sampled_from([0.0, 1e-20, 1e-6, 1.0, 40.0, 1e4, 1e19]), seed=st.integers(0, 2**31 - 1))
def test_qdelta_steps_are_bitwise_those_older_files_were_written_with(scale, seed):
    """A qdelta map decodes against steps computed by the reader: they must be the writer's to the bit, and
    earlier versions computed them with einsum."""
    from schemas.tensor import qdelta_step

    rng = np.random.default_rng(seed)
    ref = (rng.standard_normal((19, 23, 3)) * scale * np.exp(rng.normal(0, 3, (19, 23, 1)))).astype(np.float32)
    with np.errstate(over="ignore"):
        norm = np.sqrt(np.einsum("...k,...k->...", ref, ref, dtype=np.float32))
        want = np.repeat((np.float32(QDELTA_EPS) * np.maximum(norm, np.float32(1e-9)))[..., None], 3, axis=-1)
    got = qdelta_step(ref, QDELTA_EPS)
    assert got.dtype == np.float32 and np.array_equal(got.view(np.uint32), want.astype(np.float32).view(np.uint32))


class CountingFile(io.FileIO):
    read_bytes = 0

    def read(self, n=-1):
        data = super().read(n)
        CountingFile.read_bytes += len(data)
        return data

    def readinto(self, b):
        n = super().readinto(b)
        CountingFile.read_bytes += n or 0
        return n


def test_reading_one_map_touches_a_bounded_number_of_bytes(tiny_logs, tmp_path, monkeypatch):
    """In a chunk's pointmaps.mcap, one map costs its own chunk, its reference's and the summary: not the file."""
    import builtins

    from pipeline.params import Runtime
    from stages.io import pointmaps
    from workflows import local

    run = tmp_path / "run"
    local.run(local.setup(tiny_logs("kubric", 1), run), Runtime(progress="off"), echo=lambda _m: None)
    path = run / "predict" / "chunk-00001" / "pointmaps.mcap"
    everything = pointmaps.read_pointmaps(path)
    assert len(everything) > 40
    real_open = builtins.open

    def counting_open(p, mode="r", *a, **k):
        return io.BufferedReader(CountingFile(p, "r")) if str(p) == str(path) and "b" in mode else \
            real_open(p, mode, *a, **k)

    monkeypatch.setattr(builtins, "open", counting_open)
    CountingFile.read_bytes = 0
    one = pointmaps.read_pointmaps(path, {(12, 20)})
    touched = CountingFile.read_bytes
    monkeypatch.undo()
    size = path.stat().st_size
    assert set(one) == {(12, 20)}
    np.testing.assert_array_equal(one[(12, 20)][0], everything[(12, 20)][0])
    assert touched < 0.25 * size, (touched, size)


def test_older_artifacts_are_recomputed_with_a_clear_cause_never_misread(tiny_logs, tmp_path, capsys):
    """A run directory of the previous layout (raw float32 maps, no index, predict version 1): the plan says why
    it recomputes, and a direct read of such a file names the fix."""
    import json

    from workflows.cli import main
    from schemas import topics
    from schemas.mcap_io import McapArtifactWriter
    from stages.io.pointmaps import read_pointmaps

    log, run = tiny_logs("kubric", 1), tmp_path / "run"
    assert main(["run", str(log), "--out", str(run), "--progress", "off"]) == 0
    unit = run / "predict" / "chunk-00000"
    old = unit / "pointmaps.mcap"
    with McapArtifactWriter(old, provenance={"stage": "predict"}) as w:    # the version-1 layout
        w.tensor(topics.PRED_POINTS, np.zeros((48, 64, 3), np.float32), 1, source_frame=0, target_frame=0)
    with pytest.raises(Exception, match="older longdpm .* rerun `longdpm run` to recompute predict"):
        read_pointmaps(old)
    m = json.loads((unit / "manifest.json").read_text())
    m["version"], m["fingerprint"] = "1", "0" * 64
    (unit / "manifest.json").write_text(json.dumps(m))
    capsys.readouterr()
    assert main(["run", str(log), "--out", str(run), "--progress", "off"]) == 0
    out = capsys.readouterr().out
    from stages.predict import PredictStage

    assert f"predict: stale (code version 1 -> {PredictStage.version}): executed 1, cached 2" in out
    assert len(read_pointmaps(old)) > 10


@pytest.mark.parametrize("shape, preview", [((518, 518), (259, 259)), ((480, 640), (240, 320)), ((48, 64), (48, 64))])
def test_confidence_preview_is_area_averaged_to_at_most_its_max_side(shape, preview):
    import cv2

    from stages.io.pointmaps import confidence_image

    rng = np.random.default_rng(0)
    conf = np.exp(rng.normal(0.2, 0.3, shape)).astype(np.float32)
    conf[: shape[0] // 2] *= 4.0  # a bright top half must stay bright after averaging
    img = cv2.imdecode(np.frombuffer(confidence_image(conf, 7).data, np.uint8), cv2.IMREAD_GRAYSCALE)
    assert img.shape == preview
    top, bottom = img[: preview[0] // 2 - 1].mean(), img[preview[0] // 2 + 1:].mean()
    assert top > bottom + 60


@pytest.mark.parametrize("encoding", ["compact", "rays"])
def test_written_maps_read_back_within_their_codecs_bounds(tmp_path, encoding):
    """write_prediction -> read_pointmaps: P_i(i) within its codec's bound, P_i(t) within qdelta's of the decoded
    P_i(i) it is coded against, confidences within logq's."""
    from mcap.reader import make_reader

    from schemas import topics
    from stages.io.pointmaps import open_index, read_pointmaps, write_prediction
    from stages.predictors.base import ChunkInput, ChunkPrediction

    S, H, W = 3, 24, 32
    rng = np.random.default_rng(5)
    _, T1, K, _ = camera_map(11, 3.0, 0.4, hw=(H, W))
    Ts = np.stack([np.eye(4), T1, T1 @ T1])
    points, conf = {}, {}
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    for j in range(S):
        # near camera j's pixel rays (0.4 px off), at random depths
        Xj = (rays + rng.normal(0, 0.4 / K[0, 0], rays.shape) * [1, 1, 0]) * rng.uniform(1, 6, (H, W, 1))
        Pj = (Xj @ Ts[j][:3, :3].T + Ts[j][:3, 3]).astype(np.float32)
        points[(j, j)] = Pj
        for t in range(S):
            if t != j:
                points[(j, t)] = (Pj + rng.normal(0, 0.02, Pj.shape)).astype(np.float32)
    pairs = sorted(points)
    for pr in pairs:
        conf[pr] = (1 + rng.exponential(1.0, (H, W))).astype(np.float32)
    chunk = ChunkInput(chunk=0, frames=np.arange(S), log_time_ns=np.arange(S) * 10**8,
                       rgb=np.zeros((S, H, W, 3), np.uint8), depth_m=None, K=np.stack([K] * S), source_path="")
    pred = ChunkPrediction(T_chunk_cam=Ts, K=np.stack([K] * S), points=points, confidence=conf)
    write_prediction(tmp_path / "p.mcap", tmp_path / "c.parquet", chunk, pred, pairs, {"stage": "predict"},
                     encoding=encoding)
    got = read_pointmaps(tmp_path / "p.mcap")
    assert sorted(got) == pairs
    with open(tmp_path / "p.mcap", "rb") as fh:
        codecs = {read_header(m.data)[0].get("codec")
                  for _, _, m in make_reader(fh).iter_messages(topics=[topics.PRED_POINTS])}
    assert codecs - {"qdelta"} == {"qdelta8", "rays" if encoding == "rays" else "f16s"}
    for (i, t), (P, C) in got.items():
        ref = got[(i, i)][0].astype(np.float64)
        if i == t:
            X = (points[(i, i)].astype(np.float64) - Ts[i][:3, 3]) @ Ts[i][:3, :3]
            bound = (2.0 ** -11 * (2 * X[..., 2] + np.linalg.norm(X, axis=-1)) if encoding == "rays"
                     else 2.0 ** -11 * np.sqrt(3) * np.linalg.norm(points[(i, i)], axis=-1)) + 1e-5
            assert np.all(np.linalg.norm(P - points[(i, t)], axis=-1) <= bound)
        else:
            assert np.all(np.abs(P - points[(i, t)]) <= QDELTA_EPS / 2 * np.linalg.norm(ref, axis=-1)[..., None] + 1e-5)
        assert np.all(np.abs(C / conf[(i, t)] - 1) <= 2 ** (2.0 ** -7 / 2) - 1 + 1e-6)
    # read_rows, the row-at-a-time reader, gives the same arrays bit for bit; the maps of t != i live in reused
    # buffers, so a reduce that keeps copies sees every row right, and P_i(i), C_i(i) are never buffers
    from concurrent.futures import ThreadPoolExecutor

    from stages.io.pointmaps import read_rows

    kept: dict = {}

    def keep(row, i):
        for t, (P, C) in row.items():
            kept[(i, t)] = (P.copy(), C.copy())
        return row[i]

    with ThreadPoolExecutor(2) as pool:
        futures = read_rows(tmp_path / "p.mcap", {i: list(range(S))[::-1] for i in range(S)}, keep, pool)
        own = {i: f.result() for i, f in futures.items()}
    assert sorted(kept) == pairs
    for key, (P, C) in got.items():
        assert np.array_equal(kept[key][0], P) and np.array_equal(kept[key][1], C)
    for i, (P, C) in own.items():
        assert np.array_equal(P, got[(i, i)][0]) and np.array_equal(C, got[(i, i)][1])
    with pytest.raises(ArtifactError, match="no points P_0"):
        with ThreadPoolExecutor(1) as pool:
            read_rows(tmp_path / "p.mcap", {0: [0, 7]}, keep, pool)
    # a file cut short (a crash, a full disk) is named with the fix, by either reader
    cut = tmp_path / "unit" / "pointmaps.mcap"
    cut.parent.mkdir()
    cut.write_bytes((tmp_path / "p.mcap").read_bytes()[:-100])
    with pytest.raises(ArtifactError, match=r"cut short .*delete .*unit and rerun `longdpm run`"):
        read_pointmaps(cut)
    with pytest.raises(ArtifactError, match="cut short"):
        with ThreadPoolExecutor(1) as pool:
            read_rows(cut, {0: [0]}, keep, pool)
    # a damaged map (a bit flip, a disk error; the summary intact) names the map and the unit to delete
    bad = tmp_path / "bad" / "pointmaps.mcap"
    bad.parent.mkdir()
    with open(tmp_path / "p.mcap", "rb") as fh:
        index, offsets = open_index(fh, tmp_path / "p.mcap")
        fh.seek(0)
        chunks = {c.chunk_start_offset: c for c in make_reader(fh).get_summary().chunk_indexes}
    n = next(n for kind, i, t, _lt, n in index if (kind, i, t) == ("points", 1, 2))
    c = chunks[offsets[n]]
    data = bytearray((tmp_path / "p.mcap").read_bytes())
    mid = c.chunk_start_offset + c.chunk_length // 2
    data[mid:mid + 64] = bytes(b ^ 0x5A for b in data[mid:mid + 64])
    bad.write_bytes(bytes(data))
    with pytest.raises(ArtifactError, match=r"bad/pointmaps.mcap is corrupt \(points P_1\(2\): .*\); delete .*bad "
                                            r"and rerun `longdpm run`"):
        read_pointmaps(bad)
    with pytest.raises(ArtifactError, match=r"is corrupt \(points P_1\(2\)"):
        with ThreadPoolExecutor(1) as pool:
            [f.result() for f in read_rows(bad, {1: [1, 2]}, keep, pool).values()]
    other = next(k for k in pairs if k[0] != 1)
    assert read_pointmaps(bad, {other}).keys() == {other}  # the other maps still read


@pytest.mark.parametrize("compression", ["zstd", "none"])
@pytest.mark.parametrize("per_message", [True, False])
def test_chunk_payloads_are_the_messages_data(tmp_path, compression, per_message):
    """The zero-copy payload views equal the mcap library's decoded messages, chunk by chunk, also when a chunk
    holds schema and channel records and several messages."""
    from schemas.mcap_io import (McapArtifactWriter, chunk_messages, chunk_payloads, metadata_at, open_reader,
                                 read_chunk, summary_offsets)

    rng = np.random.default_rng(3)
    path = tmp_path / "m.mcap"
    with McapArtifactWriter(path, provenance={"stage": "x"}, compression=compression,
                            chunk_per_message=per_message) as w:
        w.metadata("longdpm.other", {"k": "v" * 300, "": "é"})
        for j in range(5):
            w.tensor("/a", rng.standard_normal((4 + j, 3)).astype(np.float32), j, source_frame=j)
            w.json("/b", {"j": j, "pad": "x" * (j * 100)}, j)
    with open(path, "rb") as fh:
        reader = open_reader(fh)
        # the chunks that hold messages, in write order, as the mcap library reads them from the summary
        offsets = [ci.chunk_start_offset for ci in sorted(reader.get_summary().chunk_indexes,
                                                          key=lambda c: c.chunk_start_offset) if ci.message_index_offsets]
        # the struct parse of the summary section finds what the mcap reader finds
        fast_offsets, metadata = summary_offsets(fh)
        assert fast_offsets == offsets
        assert {n: metadata_at(fh, o) for n, (o, _len) in metadata.items()} == \
            {m.name: dict(m.metadata) for m in reader.iter_metadata()} and "longdpm.provenance" in metadata
        seen = 0
        for off in offsets:
            record = read_chunk(fh, off)
            got = [bytes(v) for v in chunk_payloads(record)]
            assert got == [m.data for m in chunk_messages(record)]
            seen += len(got)
            if compression == "none":  # a flipped byte decompresses (as in a zstd raw block): the CRC catches it
                from mcap.stream_reader import CRCValidationError
                data = bytearray(record.data)
                data[len(data) // 2] ^= 1
                with pytest.raises(CRCValidationError):
                    chunk_payloads(dataclasses.replace(record, data=bytes(data)))
    assert seen == 10 and len(offsets) == (10 if per_message else 1)
    cut = tmp_path / "cut.mcap"  # no footer: None (the pointmaps readers then say the file is cut short)
    cut.write_bytes(path.read_bytes()[:-20])
    with open(cut, "rb") as fh:
        assert summary_offsets(fh) is None
