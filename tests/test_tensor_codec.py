"""The compact dense encoding: stated error bounds (property tests), and reads that touch only what they ask for."""

from __future__ import annotations

import io

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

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
    if header.get("codec") == "qdelta":
        assert np.all(np.abs(y - x) <= QDELTA_EPS / 2 * norm + 1e-6 * np.abs(x) + 1e-30)
    else:  # the steps would overflow int16: the map is stored f16s
        assert np.all(np.abs(y - x) <= 2.0 ** -11 * np.abs(x) + 2.0 ** -25)
    assert np.all(np.abs(y - x) <= 2.0 ** -10 * np.maximum(norm, np.abs(x)) + 1e-6 * np.abs(x) + 2.0 ** -25)


@settings(max_examples=60, deadline=None)
@given(scale=st.sampled_from([1e-30, 1e-3, 1.0, 1.14, 40.0, 1e30]), seed=st.integers(0, 2**31 - 1))
def test_logq_relative_error_bound_and_order(scale, seed):
    from schemas.tensor import LOGQ_DELTA, encode_logq

    rng = np.random.default_rng(seed)
    c = (scale * (1 + rng.exponential(1.0, (9, 11)))).astype(np.float32)
    y, header = decode_tensor(encode_logq(c))
    assert header["codec"] == "logq"
    assert np.all(np.abs(y / c - 1) <= 2 ** (LOGQ_DELTA / 2) - 1 + 1e-6)
    order = np.argsort(c, axis=None, kind="stable")
    assert np.all(np.diff(y.reshape(-1)[order]) >= 0)          # never reorders confidences
    bad = c.copy()
    bad[0, 0] = 0.0
    assert read_header(encode_logq(bad))[0].get("codec", "raw") != "logq"     # non-positive: f16s or raw


def test_static_pixels_store_zero_steps_and_compress():
    import zstandard

    rng = np.random.default_rng(0)
    ref = f16_roundtrip((rng.random((96, 128, 3)) * 4 + [0, 0, 2]).astype(np.float32))
    x = ref.copy()
    x[:10, :10] += 0.3                           # a moving object
    data = encode_qdelta(x, ref)
    assert read_header(data)[0]["codec"] == "qdelta"
    raw = encode_tensor(x)
    assert len(zstandard.compress(data)) < 0.05 * len(zstandard.compress(raw))


def test_qdelta_needs_its_reference_and_raw_is_unchanged():
    x = maps(2.0, 1)
    with pytest.raises(ValueError, match="reference"):
        decode_tensor(encode_qdelta(x, f16_roundtrip(x) + 0.01))
    y, h = decode_tensor(encode_tensor(x.astype(np.float64), frame=3))   # the lossless codec stays exact
    assert np.array_equal(y, x.astype(np.float64)) and h["frame"] == 3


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
