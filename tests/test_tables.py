"""Parquet tables: every schema's columns round-trip through a real file, and the table I/O never imports pandas."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.errors import ArtifactError
from schemas.tables import SCHEMAS, column, make_table, read_table, write_table

ROOT = Path(__file__).resolve().parents[1]


def _random_columns(name: str, n: int, rng: np.random.Generator) -> dict:
    cols = {}
    for f in SCHEMAS[name][0]:
        t = f.type
        if pa.types.is_fixed_size_list(t):
            cols[f.name] = rng.normal(size=(n, t.list_size)) * 10.0 ** rng.integers(-300, 300, size=(n, 1))
        elif pa.types.is_string(t):
            cols[f.name] = [("é" * int(k)) + "x" if k % 3 else "" for k in rng.integers(0, 9, n)]
        elif pa.types.is_boolean(t):
            cols[f.name] = rng.random(n) < 0.5
        elif pa.types.is_floating(t):
            x = rng.normal(size=n) * 10.0 ** rng.integers(-30, 30, size=n)
            cols[f.name] = x.astype(np.float32) if t == pa.float32() else x
        else:
            info = np.iinfo({8: np.int8, 32: np.int32, 64: np.int64}[t.bit_width])
            cols[f.name] = rng.integers(info.min, info.max, size=n, endpoint=True)
    return cols


@settings(max_examples=25, deadline=None)
@given(name=st.sampled_from(sorted(SCHEMAS)), n=st.integers(0, 40), seed=st.integers(0, 2**32 - 1))
def test_every_schema_round_trips_through_a_file(tmp_path_factory, name, n, seed):
    cols = _random_columns(name, n, np.random.default_rng(seed))
    path = tmp_path_factory.mktemp("t") / "t.parquet"
    write_table(path, make_table(name, cols))
    table = read_table(path, name)
    ref = make_table(name, cols)
    for f in SCHEMAS[name][0]:
        got = column(table, f.name)
        # the reference reading is pyarrow's own conversion
        col = ref.column(f.name).combine_chunks()
        want = (col.flatten().to_numpy(zero_copy_only=False).reshape(len(col), f.type.list_size)
                if pa.types.is_fixed_size_list(f.type) else col.to_numpy(zero_copy_only=False))
        assert got.dtype == want.dtype and got.shape == want.shape, f.name
        assert np.array_equal(got, want), f.name
        if not pa.types.is_string(f.type):
            assert np.array_equal(got, np.asarray(cols[f.name]).reshape(got.shape)), f.name


def test_sliced_columns_respect_their_offset():
    cols = _random_columns("seeds", 30, np.random.default_rng(3))
    table = make_table("seeds", cols).slice(7, 13)
    for name in ("pixel", "track", "side"):
        assert np.array_equal(column(table, name), np.asarray(cols[name])[7:20])
    t = make_table("refinement", _random_columns("refinement", 9, np.random.default_rng(4))).slice(2, 5)
    assert list(column(t, "reason")) == t.column("reason").to_pylist()
    assert np.array_equal(column(t, "quat_xyzw"), np.array(t.column("quat_xyzw").to_pylist()))


def test_values_that_do_not_fit_are_refused():
    cols = _random_columns("frames", 3, np.random.default_rng(0))
    with pytest.raises(ValueError, match="int32"):
        make_table("frames", {**cols, "frame": np.array([0, 1, 2**40])})
    with pytest.raises(ValueError, match="int32"):
        make_table("frames", {**cols, "frame": np.array([0.0, 1.5, 2.0])})
    with pytest.raises(TypeError, match="bool"):
        make_table("seeds", {**_random_columns("seeds", 3, np.random.default_rng(0)), "track": np.array([0, 1, 2])})


def test_a_column_with_nulls_is_an_artifact_error(tmp_path):
    table = make_table("frames", {"frame": np.arange(3), "log_time_ns": np.arange(3)})
    bad = table.set_column(0, SCHEMAS["frames"][0].field("frame"), pa.array([0, None, 2], pa.int32()))
    with pytest.raises(ArtifactError, match="nulls"):
        column(bad, "frame")


def test_table_io_does_not_import_pandas(tmp_path):
    code = f"""
import sys, numpy as np
sys.path.insert(0, {str(ROOT)!r})
from schemas.tables import make_table, write_table, read_table, column, SCHEMAS
p = {str(tmp_path / "t.parquet")!r}
write_table(p, make_table("refinement", {{"pair": [0], "register_fallback_level": [0],
    "register_fallback_reason": ["ok"], "refine": ["auto"], "used": [True], "reason": ["r"], "n_matches": [1],
    "n_regions": [1], "heldout_static": [0.1], "heldout_refined": [0.1], "scale": [1.0],
    "quat_xyzw": np.array([[0, 0, 0, 1.0]]), "translation": np.zeros((1, 3))}}))
t = read_table(p, "refinement")
[column(t, f.name) for f in SCHEMAS["refinement"][0]]
print("pandas" in sys.modules)
"""
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout
    assert out.strip() == "False"
