"""End to end on tiny scenes through the real CLI: caching, invalidation, exports, eval, errors."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from workflows.cli import main
from stages.predictors.oracle import OraclePredictor


class CallCounter:
    """Counts real predictor calls (the expensive step) without replacing them."""

    def __init__(self, monkeypatch):
        self.calls = 0
        original = OraclePredictor.predict

        def counted(predictor, chunk, pairs):
            self.calls += 1
            return original(predictor, chunk, pairs)

        monkeypatch.setattr(OraclePredictor, "predict", counted)


def run_cli(*args) -> int:
    return main([str(a) for a in args])


def summary_of(path):
    return json.loads(path.read_text())["stages"]


@pytest.fixture(scope="module")
def kubric_run(tiny_logs, tmp_path_factory):
    log = tiny_logs("kubric")
    run_dir = tmp_path_factory.mktemp("run") / "kubric"
    summary = run_dir.parent / "summary.json"
    assert run_cli("run", log, "--out", run_dir, "--summary-json", summary) == 0
    return log, run_dir, summary


def test_first_run_executes_every_unit(kubric_run):
    _, run_dir, summary = kubric_run
    s = summary_of(summary)
    assert [k for k in s] == ["chunk", "predict", "register", "associate", "fuse"]
    assert s["chunk"]["executed"] == 1 and s["predict"]["executed"] == 3
    assert s["register"]["executed"] == 2 and s["associate"]["executed"] == 2 and s["fuse"]["executed"] == 1
    assert all(v["cached"] == 0 for v in s.values())
    assert json.loads(summary.read_text())["peak_rss_mb"] > 0
    # process CPU per stage: positive wherever units ran
    assert all(v["cpu_seconds"] > 0 for v in s.values()), s
    for v in s.values():
        for out in v["outputs"]:
            assert (run_dir / out).exists() or __import__("pathlib").Path(out).exists()


def test_identical_rerun_executes_nothing(kubric_run, monkeypatch, tmp_path):
    log, run_dir, _ = kubric_run
    counter = CallCounter(monkeypatch)
    summary = tmp_path / "s.json"
    assert run_cli("run", log, "--out", run_dir, "--summary-json", summary) == 0
    s = summary_of(summary)
    assert counter.calls == 0
    assert all(v["executed"] == 0 and v["cpu_seconds"] == 0 for v in s.values()), s


def test_fuse_param_reexecutes_only_fuse(kubric_run, monkeypatch, tmp_path, capsys):
    log, run_dir, _ = kubric_run
    work = tmp_path / "run"
    shutil.copytree(run_dir, work)
    counter = CallCounter(monkeypatch)
    summary = tmp_path / "s.json"
    assert run_cli("run", log, "--out", work, "--set", "fuse.preview_points=500", "--summary-json", summary) == 0
    s = summary_of(summary)
    assert counter.calls == 0
    assert {k: v["executed"] for k, v in s.items()} == {"chunk": 0, "predict": 0, "register": 0, "associate": 0,
                                                        "fuse": 1}
    assert "fuse.preview_points None -> 500" in capsys.readouterr().out


def test_world_images_are_the_logs_jpegs_and_predicts_confidence_previews(kubric_run, monkeypatch, tmp_path):
    """world.mcap's colour image of each frame is the log's own JPEG byte for byte and its confidence image the
    preview predict wrote of that frame; by default fuse decodes no pixel of the frames it places, with its own
    grid it does."""
    import schemas.tensor as tensor
    from schemas import topics
    from schemas.mcap_io import iter_decoded

    log, run_dir, _ = kubric_run
    world = {t: {lt: m.data for tt, lt, m in iter_decoded(run_dir / "fuse/video/world.mcap", [t]) if tt == t}
             for t in (topics.WORLD_IMAGE, topics.WORLD_CONFIDENCE_IMAGE)}
    source = {lt: m.data for _, lt, m in iter_decoded(log, [topics.CAMERA_IMAGE])}
    assert len(world[topics.WORLD_IMAGE]) == len(source) > 10
    assert all(world[topics.WORLD_IMAGE][lt] == data for lt, data in source.items())
    previews: dict[int, list[bytes]] = {}
    for path in sorted((run_dir / "predict").glob("chunk-*/pointmaps.mcap")):
        for _, lt, m in iter_decoded(path, [topics.PRED_CONFIDENCE_IMAGE]):
            previews.setdefault(lt, []).append(m.data)
    assert all(data in previews[lt] for lt, data in world[topics.WORLD_CONFIDENCE_IMAGE].items())

    calls = []
    original = tensor.decode_pixels
    monkeypatch.setattr(tensor, "decode_pixels", lambda *a: calls.append(1) or original(*a))
    for sets, decoded in (([], False), (["--set", "fuse.preview_points=500"], True)):
        work = tmp_path / f"decoded-{decoded}"
        shutil.copytree(run_dir, work, ignore=shutil.ignore_patterns("fuse"))
        calls.clear()
        assert run_cli("run", log, "--out", work, *sets) == 0
        assert bool(calls) == decoded


def test_a_log_without_jpegs_gets_encoded_world_images(tmp_path):
    """A PNG colour topic (not passed through): fuse encodes each frame as a JPEG of its pixels."""
    import cv2

    from logfactory import write_video_log
    from schemas import topics
    from schemas.mcap_io import iter_decoded

    truth = write_video_log(tmp_path / "png.mcap", 20, "foxglove.png", "foxglove.32FC1", "foxglove", w=64, h=48)
    run = tmp_path / "run"
    assert run_cli("run", truth.path, "--out", run, "--predictor", "rgbd-flow", "--progress", "off") == 0
    images = [(lt, m) for _, lt, m in iter_decoded(run / "fuse/video/world.mcap", [topics.WORLD_IMAGE])]
    assert [lt for lt, _ in images] == truth.times.tolist()
    for (_, m), rgb in zip(images, truth.rgb):
        assert m.format == "jpeg" and m.data[:3] == b"\xff\xd8\xff"
        got = cv2.cvtColor(cv2.imdecode(np.frombuffer(m.data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        assert got.shape == rgb.shape and np.abs(got.astype(int) - rgb).mean() < 8


def test_world_cloud_reuses_predicts_preview_and_a_grid_of_its_own_agrees(kubric_run, tmp_path):
    """By default the world cloud is predict's preview cloud mapped to the world (no map decoded); a grid of
    fuse's own (here predict's size, so the same pixels) decodes those pixels of P_i(i) and colours them from the
    source image: the same points within the maps' error bound, the same colours. A higher confidence floor
    keeps fewer points."""
    from schemas import topics
    from schemas.foxglove import POINT_DTYPE
    from schemas.mcap_io import iter_decoded

    log, run_dir, _ = kubric_run

    def clouds(run):
        return [np.frombuffer(m.data, POINT_DTYPE)
                for _, _, m in iter_decoded(run / "fuse/video/world.mcap", [topics.WORLD_CLOUD])]

    runs = {}
    for name, sets in (("grid", ["fuse.preview_points=4000"]), ("floor", ["fuse.preview_min_confidence=1.5"])):
        work = tmp_path / name
        shutil.copytree(run_dir, work, ignore=shutil.ignore_patterns("fuse"))
        assert run_cli("run", log, "--out", work, *[x for s in sets for x in ("--set", s)]) == 0
        runs[name] = clouds(work)
    default = clouds(run_dir)
    assert len(default) == len(runs["grid"]) > 10
    for a, b in zip(default, runs["grid"]):
        xyz = lambda c: np.stack([c["x"], c["y"], c["z"]], -1).astype(np.float64)  # noqa: E731
        assert len(a) == len(b) > 100
        assert np.all(np.linalg.norm(xyz(a) - xyz(b), axis=1) <= 2e-3 * np.linalg.norm(xyz(a), axis=1) + 1e-6)
        assert all(np.array_equal(a[c], b[c]) for c in ("red", "green", "blue"))
    assert sum(map(len, runs["floor"])) < sum(map(len, default))


def test_register_param_reexecutes_register_and_dependents(kubric_run, tmp_path, capsys):
    log, run_dir, _ = kubric_run
    work = tmp_path / "run"
    shutil.copytree(run_dir, work)
    summary = tmp_path / "s.json"
    assert run_cli("run", log, "--out", work, "--set", "register.inlier_threshold_rel=0.1",
                   "--summary-json", summary) == 0
    s = summary_of(summary)
    assert {k: v["executed"] for k, v in s.items()} == {"chunk": 0, "predict": 0, "register": 2, "associate": 2,
                                                        "fuse": 1}
    out = capsys.readouterr().out
    assert "register: stale (param register.inlier_threshold_rel 0.05 -> 0.1)" in out
    assert "associate: stale (upstream register changed)" in out
    assert run_cli("status", work) == 0
    assert "register: fresh" in capsys.readouterr().out


def test_associate_units_start_beside_register_units_they_do_not_read(kubric_run, monkeypatch, tmp_path):
    """In `longdpm run` an associate unit starts once its own register pair is committed, beside the register
    units still running: register's pair 1 waits for associate's pair 0 to start (which a stage-by-stage
    executor never does, so the wait would time out) and the run still matches the stage-by-stage outputs."""
    import threading

    from stages.associate import AssociateStage
    from stages.register import RegisterStage
    from workflows import driver

    log, run_dir, _ = kubric_run
    started = threading.Event()
    waited: list[bool] = []
    reg, assoc = RegisterStage.run, AssociateStage.run

    def register(stage, ctx):
        if ctx.unit == "pair-00001":
            waited.append(started.wait(timeout=60))
        return reg(stage, ctx)

    def associate(stage, ctx):
        if ctx.unit == "pair-00000":
            started.set()
        return assoc(stage, ctx)

    monkeypatch.setattr(RegisterStage, "run", register)
    monkeypatch.setattr(AssociateStage, "run", associate)
    monkeypatch.setattr(driver, "UNIT_THREADS", 2)
    work = tmp_path / "interleaved"
    shutil.copytree(run_dir, work, ignore=shutil.ignore_patterns("register", "associate", "fuse"))
    assert run_cli("run", log, "--out", work) == 0
    assert waited == [True]
    for st in ("register", "associate", "fuse"):
        for p in sorted((run_dir / st).rglob("*")):
            if p.is_file() and p.name != "manifest.json":
                assert (work / p.relative_to(run_dir)).read_bytes() == p.read_bytes(), p


def test_a_failed_unit_beside_another_stops_the_graph_and_lets_the_running_one_commit(kubric_run, monkeypatch,
                                                                                      tmp_path, capsys):
    """register's pair 1 fails while pair 0 runs beside it: one line, exit 1, pair 0 is committed, and nothing
    that needs pair 1 (associate's pair 1, fuse) runs."""
    import threading

    from pipeline.errors import InputError
    from pipeline.store import RunStore
    from stages.register import RegisterStage
    from workflows import driver

    log, run_dir, _ = kubric_run
    failed = threading.Event()
    reg = RegisterStage.run

    def register(stage, ctx):
        if ctx.unit == "pair-00001":
            failed.set()
            raise InputError("boom in pair 1; fix the input")
        failed.wait(timeout=60)  # pair 0 is still running when pair 1 fails
        return reg(stage, ctx)

    monkeypatch.setattr(RegisterStage, "run", register)
    monkeypatch.setattr(driver, "UNIT_THREADS", 2)
    work = tmp_path / "failing"
    shutil.copytree(run_dir, work, ignore=shutil.ignore_patterns("register", "associate", "fuse"))
    capsys.readouterr()
    assert run_cli("run", log, "--out", work) == 1
    err = capsys.readouterr().err.strip()
    assert "boom in pair 1" in err and err.count("\n") == 0, err
    store = RunStore(work)
    assert store.manifest("register", "pair-00000") is not None
    assert store.manifest("register", "pair-00001") is None
    assert store.manifest("associate", "pair-00001") is None and store.manifest("fuse", "video") is None


def test_pair_units_run_side_by_side_with_the_outputs_of_one_at_a_time(kubric_run, monkeypatch, tmp_path):
    """register and associate units run two at a time in `longdpm run` (concurrent_units): their units overlap
    in time, and every register, associate and fuse file is the same byte for byte as with one unit at a time."""
    import threading
    import time

    from stages.register import RegisterStage
    from workflows import driver

    log, run_dir, _ = kubric_run
    spans: list[tuple[float, float, str]] = []
    original = RegisterStage.run

    def timed(stage, ctx):
        t0 = time.perf_counter()
        try:
            return original(stage, ctx)
        finally:
            spans.append((t0, time.perf_counter(), threading.current_thread().name))

    monkeypatch.setattr(RegisterStage, "run", timed)
    outs = {}
    for threads in (2, 1):
        monkeypatch.setattr(driver, "UNIT_THREADS", threads)
        work = tmp_path / f"threads-{threads}"
        shutil.copytree(run_dir, work, ignore=shutil.ignore_patterns("register", "associate", "fuse"))
        spans.clear()
        summary = tmp_path / f"s{threads}.json"
        assert run_cli("run", log, "--out", work, "--summary-json", summary) == 0
        s = summary_of(summary)
        assert s["register"]["executed"] == 2 and s["associate"]["executed"] == 2
        (a0, a1, ta), (b0, b1, tb) = sorted(spans)
        assert (b0 < a1 and ta != tb) == (threads == 2), spans  # overlapping, on two threads
        outs[threads] = {p.relative_to(work): p.read_bytes() for st in ("register", "associate", "fuse")
                         for p in sorted((work / st).rglob("*")) if p.is_file() and p.name != "manifest.json"}
    assert outs[2].keys() == outs[1].keys() and len(outs[1]) > 10
    assert all(outs[2][k] == outs[1][k] for k in outs[1]), [k for k in outs[1] if outs[2][k] != outs[1][k]]


def test_export_tum_one_pose_per_frame_and_eval(kubric_run, tmp_path, capsys):
    from stages.io.tum import read_tum

    _, run_dir, _ = kubric_run
    tum = tmp_path / "est.txt"
    assert run_cli("export", run_dir, "--tum", tum) == 0
    t, T = read_tum(tum)
    assert len(t) == 40 and np.all(np.diff(t) > 0)
    capsys.readouterr()
    assert run_cli("eval", run_dir, "--json") == 0
    metrics = json.loads(capsys.readouterr().out)
    assert {"ate", "rpe_trans", "rpe_rot_deg", "boundary_jump"} <= set(metrics)
    assert all(np.isfinite(metrics[k]) for k in ("ate", "rpe_trans", "rpe_rot_deg"))
    assert (run_dir / "eval" / "trajectory.png").stat().st_size > 1000
    assert metrics["align"] == "sim3"
    assert run_cli("eval", run_dir, "--json", "--se3") == 0
    se3 = json.loads(capsys.readouterr().out)
    assert se3["align"] == "se3" and (run_dir / "eval" / "metrics_se3.json").exists()
    assert json.loads((run_dir / "eval" / "metrics.json").read_text())["align"] == "sim3"


def test_world_mcap_opens_and_carries_provenance(kubric_run):
    from schemas import topics
    from schemas.mcap_io import iter_decoded, read_provenance

    _, run_dir, _ = kubric_run
    world = run_dir / "fuse" / "video" / "world.mcap"
    prov = read_provenance(world)
    assert prov["stage"] == "fuse" and len(prov["fingerprint"]) == 64
    seen = {topic for topic, _, _ in iter_decoded(world, [topics.WORLD_CLOUD, topics.WORLD_CAMERA,
                                                           topics.WORLD_CALIBRATION])}
    assert seen == {topics.WORLD_CLOUD, topics.WORLD_CAMERA, topics.WORLD_CALIBRATION}


def test_dense_world_points_come_from_predict_and_the_chunk_transform(kubric_run):
    """world.mcap holds no second dense copy; the reader maps P_f(f) of the chunk fuse used into the world."""
    from stages.io.pointmaps import read_pointmaps
    from stages.io.transforms import read_sim3s
    from stages.io.world import world_points

    _, run_dir, _ = kubric_run
    for frame, chunk in ((0, 0), (20, 1), (39, 2)):
        pts, conf = world_points(run_dir, frame)
        P, C = read_pointmaps(run_dir / f"predict/chunk-{chunk:05d}/pointmaps.mcap", {(frame, frame)})[(frame, frame)]
        S = read_sim3s(run_dir / "fuse/video/chunk_to_world.parquet", "chunk_to_world")[chunk]
        np.testing.assert_allclose(pts, S.apply(P.astype(np.float64)), rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(conf, C)
    with pytest.raises(Exception, match="does not exist"):
        world_points(run_dir, 40)


@pytest.mark.parametrize("args, needle", [
    (["run", "/nonexistent.mcap", "--out", "{tmp}/r"], "does not exist"),
    (["run", "{tmp}/notmcap.mcap", "--out", "{tmp}/r"], "not an MCAP"),
    (["run", "{log}", "--out", "{tmp}/r", "--set", "chunk.length=4", "--set", "chunk.overlap=4"], "overlap"),
    (["run", "{log}", "--out", "{tmp}/r", "--set", "register.nope=1"], "unknown param register.nope"),
    (["run", "{log}", "--out", "{tmp}/r", "--image-topic", "/nope"], "/nope"),
    (["status", "{tmp}/never"], "not a longdpm run directory"),
    (["run", "{tmp}/truncated.mcap", "--out", "{tmp}/r"], "truncated"),
    (["run", "{log}", "--out", "{tmp}/r", "--predictor", "nope"], "predict.predictor"),
])
def test_user_errors_are_one_line_exit_1(args, needle, tiny_logs, tmp_path, capsys):
    (tmp_path / "notmcap.mcap").write_text("hello")
    log = tiny_logs("kubric")
    data = log.read_bytes()
    (tmp_path / "truncated.mcap").write_bytes(data[: len(data) // 2])
    argv = [a.format(tmp=tmp_path, log=log) for a in args]
    assert main(argv) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and needle in err and "\n" not in err
    assert not (tmp_path / "r" / "fuse").exists()


def test_config_show_lists_every_param(capsys):
    assert main(["config", "show", "--json"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["chunk"]["length"]["value"] == 16 and cfg["chunk"]["overlap"]["value"] == 4
    assert all(d["description"] for section in cfg.values() for d in section.values())


def test_nan_prediction_is_one_line_and_commits_nothing(tiny_logs, tmp_path, monkeypatch, capsys):
    original = OraclePredictor.predict

    def diverged(predictor, chunk, pairs):
        pred = original(predictor, chunk, pairs)
        if chunk.chunk == 1:
            key = pairs[0]
            pred.points[key] = pred.points[key].copy()
            pred.points[key][3, 5] = np.nan
        return pred

    monkeypatch.setattr(OraclePredictor, "predict", diverged)
    run_dir = tmp_path / "r"
    assert main(["run", str(tiny_logs("kubric")), "--out", str(run_dir)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "NaN" in err and "chunk 1" in err and "\n" not in err
    assert (run_dir / "predict" / "chunk-00000" / "manifest.json").exists()
    assert not (run_dir / "predict" / "chunk-00001").exists()
    assert not (run_dir / "fuse").exists()
