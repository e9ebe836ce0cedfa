"""``--predictor precomputed`` and ``longdpm predictions export`` on a tiny synthetic scene (3 chunks of 16 frames).

Round trip: oracle run -> export (npz, mcap) -> a fresh run with predictor=precomputed -> the same maps (bit for bit,
compact encoding included) and the same register / associate / fuse outputs and metrics. Every malformed input is
refused in one line naming the file, before predict commits anything.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader

from workflows.cli import main
from schemas import topics
from schemas.pairs import required_pairs
from stages.io.chunks import read_chunking
from stages.predictors.base import ChunkInput
from stages.predictors.precomputed import check_chunk_file, read_chunk_file

DOWNSTREAM = ("register", "associate", "fuse")


def run_cli(*args) -> int:
    return main([str(a) for a in args])


def precomputed_args(export_dir):
    return ["--predictor", "precomputed", "--set", f"predict.precomputed.dir={export_dir}", "--progress", "off"]


@pytest.fixture(scope="module")
def oracle(tiny_logs, tmp_path_factory):
    """The oracle run (default compact encoding) and its exports in both formats."""
    root = tmp_path_factory.mktemp("precomputed")
    log = tiny_logs("kubric")
    assert run_cli("run", log, "--out", root / "oracle", "--progress", "off") == 0
    for fmt in ("npz", "mcap"):
        assert run_cli("predictions", "export", root / "oracle", root / f"export-{fmt}", "--format", fmt) == 0
    return log, root


@pytest.fixture(scope="module")
def oracle_metrics(oracle):
    from workflows.evaluate import evaluate_run

    return evaluate_run(oracle[1] / "oracle", two_view=False)


@pytest.fixture(scope="module")
def replayed(oracle):
    """fmt -> a fresh run directory made from that export."""
    log, root = oracle
    out = {}
    for fmt in ("npz", "mcap"):
        assert run_cli("run", log, "--out", root / f"replay-{fmt}", *precomputed_args(root / f"export-{fmt}")) == 0
        out[fmt] = root / f"replay-{fmt}"
    return out


def tensor_payloads(path):
    """Every longdpm.tensor message's bytes, per topic, in file order."""
    out: dict[str, list[bytes]] = {}
    with open(path, "rb") as fh:
        for _s, channel, message in make_reader(fh).iter_messages(log_time_order=False):
            if channel.message_encoding == "longdpm.tensor":
                out.setdefault(channel.topic, []).append(message.data)
    return out


def assert_tables_match(a, b):
    """Same schema, rows and values (floats bit for bit, NaN equal to NaN)."""
    ta, tb = pq.read_table(a), pq.read_table(b)
    assert ta.schema == tb.schema and ta.num_rows == tb.num_rows, a
    for name in ta.column_names:
        kind = ta.schema.field(name).type
        kind = getattr(kind, "value_type", kind)   # list / fixed-size list columns: their items
        x, y = ta[name].to_pylist(), tb[name].to_pylist()
        if not pa.types.is_floating(kind):
            assert x == y, (a, name)
        else:
            assert np.array_equal(np.asarray(x, np.float64), np.asarray(y, np.float64), equal_nan=True), (a, name)


@pytest.mark.parametrize("fmt", ["npz", "mcap"])
def test_round_trip_reproduces_the_run(oracle, oracle_metrics, replayed, fmt):
    from workflows.evaluate import evaluate_run

    _, root = oracle
    src, dst = root / "oracle", replayed[fmt]
    _, _, ranges = read_chunking(src / "chunk/video/frames.parquet", src / "chunk/video/chunks.parquet")
    assert sorted(p.name for p in (root / f"export-{fmt}").iterdir()) == [f"chunk-{k:05d}.{fmt}" for k in range(3)]
    for k in range(len(ranges)):
        unit = f"predict/chunk-{k:05d}"
        # compact -> decode -> export -> precomputed -> compact: the same bytes for every map and confidence
        a, b = tensor_payloads(src / unit / "pointmaps.mcap"), tensor_payloads(dst / unit / "pointmaps.mcap")
        assert set(a) == {topics.PRED_POINTS, topics.PRED_CONFIDENCE} and a == b
        assert_tables_match(src / unit / "cameras.parquet", dst / unit / "cameras.parquet")
    for stage in DOWNSTREAM:
        for table in sorted((src / stage).rglob("*.parquet")):
            rel = table.relative_to(src)
            assert_tables_match(table, dst / rel)
    m_src, m_dst = oracle_metrics, evaluate_run(dst, two_view=False)
    assert m_src.keys() == m_dst.keys()
    for key, v in m_src.items():
        if isinstance(v, float):
            assert v == m_dst[key], key
        elif key != "report":
            assert v == m_dst[key], key


def test_rerun_is_cached_and_new_numbers_rerun_predict(oracle, replayed, tmp_path):
    from workflows import local

    log, root = oracle
    export = tmp_path / "export"
    shutil.copytree(root / "export-npz", export)   # another path, same files: still fresh

    def predict_plan():
        rs = local.setup(log, replayed["npz"], None, ["predict.predictor=precomputed",
                                                      f"predict.precomputed.dir={export}"])
        return local.plan_all(rs, local.n_chunks(rs.store))["predict"]

    assert [u.state for u in predict_plan()] == ["fresh"] * 3
    path = export / "chunk-00001.npz"
    with np.load(path) as z:
        arrays = dict(z)
    arrays["points_12_12"] = arrays["points_12_12"] * np.float32(1.01)   # a re-export with other numbers
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    plan = predict_plan()
    assert [u.state for u in plan] == ["stale"] * 3
    assert "predict.precomputed.files_sha256.chunk-00001.npz" in plan[0].cause


def tamper(export, run_dir, oracle_dir, change):
    """A copy of the npz export changed by ``change(arrays)`` in chunk 0, and a run directory holding the oracle
    run's committed chunking (so the failing run reaches predict at once)."""
    shutil.copytree(oracle_dir / "chunk", run_dir / "chunk")
    path = export / "chunk-00000.npz"
    if change is not None:
        with np.load(path) as z:
            arrays = dict(z)
        change(arrays)
        with open(path, "wb") as fh:
            np.savez(fh, **arrays)


def _shift_time(a):
    a["log_time_ns"] = a["log_time_ns"].copy()
    a["log_time_ns"][3] += 1_000_000


def _half_size(a):
    for k in list(a):
        if k.startswith(("points_", "confidence_")):
            a[k] = np.ascontiguousarray(a[k][::2, ::2])


def _nan(a):
    a["points_5_7"] = a["points_5_7"].copy()
    a["points_5_7"][7, 9, 1] = np.nan


def _zero_confidence(a):
    a["confidence_0_4"] = np.zeros_like(a["confidence_0_4"])


def _drop_map(a):
    del a["points_13_14"]


def _shift_frames(a):
    a["frames"] = a["frames"] + 1


@pytest.mark.parametrize("change, needle", [
    (_shift_time, "log_time_ns do not match the log: frame 3 is at"),
    (_half_size, "the log's images are 48x64"),
    (_nan, "P_5(7) has 1 NaN/inf values"),
    (_zero_confidence, "confidences must be > 0"),
    (_drop_map, "lacks 1 of the"),
    (_shift_frames, "frames are 1..16, this run's chunk 0 is frames 0..15"),
], ids=["times", "shape", "nan", "confidence", "missing-map", "frames"])
def test_malformed_chunk_file_is_one_line(oracle, tmp_path, capsys, change, needle):
    log, root = oracle
    export, run_dir = tmp_path / "export", tmp_path / "run"
    shutil.copytree(root / "export-npz", export)
    tamper(export, run_dir, root / "oracle", change)
    assert run_cli("run", log, "--out", run_dir, *precomputed_args(export)) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {export / 'chunk-00000.npz'}: ") and needle in err and "\n" not in err, err
    assert not (run_dir / "predict" / "chunk-00000").exists()   # nothing committed that looks complete
    assert not any((run_dir / s).exists() for s in DOWNSTREAM)


@pytest.mark.parametrize("files, needle", [
    (lambda d: (d / "chunk-00001.npz").unlink(), "chunk-00001.npz: missing (the folder has chunks 0, 2)"),
    (lambda d: (d / "chunk-00002.npz").unlink(), "2 chunk files (chunk-00002.npz and later are missing), but this run's "
                                                 "chunking has 3 chunks (frames 0..15, 12..27, 24..39)"),
    (lambda d: shutil.copy(d / "chunk-00002.npz", d / "chunk-00003.npz"), "4 chunk files, but this run's chunking "
                                                                           "has 3 chunks"),
    (lambda d: (d / "chunk-00000.npz").write_bytes(b"not a zip"), "chunk-00000.npz: not a readable npz"),
], ids=["missing-file", "too-few", "too-many", "unreadable"])
def test_wrong_file_set_is_one_line(oracle, tmp_path, capsys, files, needle):
    log, root = oracle
    export, run_dir = tmp_path / "export", tmp_path / "run"
    shutil.copytree(root / "export-npz", export)
    tamper(export, run_dir, root / "oracle", None)
    files(export)
    assert run_cli("run", log, "--out", run_dir, *precomputed_args(export)) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and needle in err and "\n" not in err, err
    assert not (run_dir / "predict").exists()


def test_folder_and_chunking_errors(oracle, tmp_path, capsys):
    log, root = oracle
    for args, needle in [(["--predictor", "precomputed"], "predict.precomputed.dir is not set"),
                         (precomputed_args(tmp_path / "nope"), "does not exist or is not a folder"),
                         # made with chunk.length 16: a run chunked by 12 has 5 chunks
                         ([*precomputed_args(root / "export-mcap"), "--set", "chunk.length=12"],
                          "3 chunk files (chunk-00003.mcap and later are missing), but this run's chunking has 5 chunks")]:
        assert run_cli("run", log, "--out", tmp_path / "run", *args) == 1
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and needle in err and "\n" not in err, err
    assert not (tmp_path / "run" / "predict").exists()


def test_mcap_file_is_checked_against_the_log(oracle):
    """The mcap reader feeds the same checks: a log whose frames are 1 ms later is refused, per frame and map."""
    _, root = oracle
    src = root / "oracle"
    times, _, ranges = read_chunking(src / "chunk/video/frames.parquet", src / "chunk/video/chunks.parquet")
    s, e = ranges[1]
    pairs = required_pairs(ranges[1], ranges[0], ranges[2], 5)
    f = read_chunk_file(root / "export-mcap" / "chunk-00001.mcap", "mcap", pairs)

    def chunk(log_time_ns):
        return ChunkInput(chunk=1, frames=np.arange(s, e + 1), log_time_ns=log_time_ns,
                          rgb=np.zeros((e - s + 1, 48, 64, 3), np.uint8), depth_m=None, K=None, source_path="")

    assert check_chunk_file(f, chunk(times[s:e + 1]), pairs) == []
    problems = check_chunk_file(f, chunk(times[s:e + 1] + 1_000_000), pairs)
    assert len(problems) == 2 and problems[0].startswith("log_time_ns do not match the log: frame 12")
    assert "is stored at log time" in problems[1] and "another log" in problems[1]


def test_export_refuses_pruned_runs_and_foreign_folders(oracle, tmp_path, capsys):
    _, root = oracle
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    assert run_cli("predictions", "export", root / "oracle", tmp_path / "mine") == 1
    assert "holds files that are not chunk files (notes.txt)" in capsys.readouterr().err
    assert (tmp_path / "mine" / "notes.txt").exists()
    run = tmp_path / "pruned"
    shutil.copytree(root / "oracle", run)
    assert run_cli("gc", run, "--keep", "results") == 0
    capsys.readouterr()
    assert run_cli("predictions", "export", run, tmp_path / "out") == 1
    err = capsys.readouterr().err.strip()
    assert "gc --keep results" in err and "\n" not in err and not (tmp_path / "out").exists()


def test_precomputed_is_cpu_work_and_listed_in_config(capsys):
    from pipeline.stage import Resources
    from stages.predict import PredictParams, predictor_resources

    params = PredictParams(predictor="precomputed", precomputed={"dir": "/x"})
    assert predictor_resources(params, "cuda") == Resources()
    assert run_cli("config", "show", "--json") == 0
    assert json.loads(capsys.readouterr().out)["predict"]["precomputed.dir"]["description"]


def test_npz_arrays_match_the_documented_contract(oracle):
    _, root = oracle
    with np.load(root / "export-npz" / "chunk-00000.npz") as z:
        assert z["frames"].dtype == np.int64 and z["frames"].tolist() == list(range(16))
        assert z["log_time_ns"].dtype == np.int64 and z["log_time_ns"].shape == (16,)
        assert z["T_chunk_cam"].shape == (16, 4, 4) and np.allclose(z["T_chunk_cam"][0], np.eye(4), atol=1e-12)
        assert z["K"].shape == (16, 3, 3) and z["K"].dtype == np.float64
        assert z["points_0_15"].shape == (48, 64, 3) and z["points_0_15"].dtype == np.float32
        assert z["confidence_0_15"].shape == (48, 64) and (z["confidence_0_15"] > 0).all()
    info = json.loads((root / "oracle" / "run.json").read_text())
    assert info["config"]["predict"]["track_every"] == 5   # the rows points_{0,5,10,15}_t above


def test_until_predict_stops_there_exports_and_a_full_run_reuses_it(oracle, tmp_path):
    """The GPU-machine half of the workflow: `run --until predict` writes chunk and predict only; the export of
    that run equals the full run's; a later plain run reuses predict and runs the rest."""
    log, root = oracle
    run_dir = tmp_path / "gpu"
    summary = tmp_path / "s.json"
    assert run_cli("run", log, "--out", run_dir, "--until", "predict", "--progress", "off",
                   "--summary-json", summary) == 0
    assert set(json.loads(summary.read_text())["stages"]) == {"chunk", "predict"}
    assert not any((run_dir / s).exists() for s in DOWNSTREAM)
    assert run_cli("predictions", "export", run_dir, tmp_path / "export", "--format", "mcap") == 0
    for f in sorted((root / "export-mcap").iterdir()):
        assert (tmp_path / "export" / f.name).read_bytes() == f.read_bytes(), f.name
    assert run_cli("run", log, "--out", run_dir, "--progress", "off", "--summary-json", summary) == 0
    stages = json.loads(summary.read_text())["stages"]
    assert stages["predict"]["executed"] == 0 and stages["predict"]["cached"] > 0
    assert all(stages[s]["executed"] > 0 for s in DOWNSTREAM)


def test_rays_round_trip_keeps_the_bytes_with_the_same_encoding(tiny_logs, tmp_path):
    """rays -> decode -> npz -> precomputed -> rays: re-encoding a decoded rays map gives the same payload."""
    log = tiny_logs("kubric")
    rays = ["--set", "predict.encoding=rays", "--progress", "off"]
    assert run_cli("run", log, "--out", tmp_path / "src", *rays, "--until", "predict") == 0
    assert run_cli("predictions", "export", tmp_path / "src", tmp_path / "npz", "--format", "npz") == 0
    assert run_cli("run", log, "--out", tmp_path / "dst", *precomputed_args(tmp_path / "npz"),
                   "--set", "predict.encoding=rays", "--until", "predict") == 0
    for unit in sorted(p.name for p in (tmp_path / "src" / "predict").glob("chunk-*")):
        a = tensor_payloads(tmp_path / "src" / "predict" / unit / "pointmaps.mcap")
        b = tensor_payloads(tmp_path / "dst" / "predict" / unit / "pointmaps.mcap")
        assert a == b
        assert any(b'"codec": "rays"' in m for m in a[topics.PRED_POINTS])
