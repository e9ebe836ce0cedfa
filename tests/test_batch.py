"""``longdpm batch`` on a real Dask cluster (worker processes) over real MCAP logs.

The GPU worker is a worker declaring GPU=1 (this machine has no GPU); the predictor is the oracle wrapped as a
plugin that declares it needs one (tests/gpu_test_predictor.py), so placement is checked from where each unit ran.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from workflows.cli import main
from pipeline.lock import RunLock
from pipeline.store import RunStore

TESTS = Path(__file__).parent
GPU_PLUGIN = ["--set", "predict.predictor=plugin", "--set", "predict.plugin.predictor=gpu_test_predictor:GpuOracle"]


@pytest.fixture(autouse=True)
def _workers_import_tests(monkeypatch):
    # Worker processes import the plugin predictor by name.
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]))


@pytest.fixture(scope="module")
def archive(tiny_logs, tmp_path_factory):
    """Two good synth logs (one in a sub-folder) and one truncated log."""
    root = tmp_path_factory.mktemp("archive")
    (root / "night2").mkdir()
    shutil.copy(tiny_logs("kubric", 1), root / "a.mcap")
    shutil.copy(tiny_logs("odyssey", 1), root / "night2" / "b.mcap")
    (root / "night2" / "broken.mcap").write_bytes((root / "a.mcap").read_bytes()[:4000])
    return root


def batch(*args, summary: Path) -> tuple[int, dict]:
    rc = main(["batch", *map(str, args), "--summary-json", str(summary), "--progress", "lines"])
    return rc, json.loads(summary.read_text())


def executed_by_stage(video: dict) -> dict[str, int]:
    return {k: v["executed"] for k, v in video["stages"].items()}


@pytest.fixture(scope="module")
def first_batch(archive, tmp_path_factory):
    store = tmp_path_factory.mktemp("store")
    mp = pytest.MonkeyPatch()
    mp.setenv("PYTHONPATH", str(TESTS))
    try:
        rc, s = batch(archive, "--store", store, "--workers", 2, "--gpu-workers", 1, *GPU_PLUGIN,
                      summary=store.parent / "first.json")
    finally:
        mp.undo()
    return archive, store, rc, s


def test_corrupt_log_fails_alone_and_gpu_units_run_on_the_gpu_worker(first_batch, capsys):
    archive, store, rc, s = first_batch
    assert rc == 1
    status = {Path(k).name: v["status"] for k, v in s["videos"].items()}
    assert status == {"a.mcap": "ok", "b.mcap": "ok", "broken.mcap": "failed"}
    assert s["failed"] == [str(archive / "night2" / "broken.mcap")]
    error = s["videos"][s["failed"][0]]["error"]
    assert "truncated" in error and "\n" not in error
    for name in ("a.mcap", "b.mcap"):
        v = next(v for k, v in s["videos"].items() if Path(k).name == name)
        assert executed_by_stage(v) == {"chunk": 1, "predict": 3, "register": 2, "associate": 2, "fuse": 1}
        assert v["metrics"]["ate"] < 0.2       # evaluated against the log's ground truth
        assert (Path(v["run_dir"]) / "fuse" / "video" / "world.mcap").exists()
    units = s["units"]
    assert len(units) == 18 and all(u["ok"] for u in units)
    assert all(u["cpu_seconds"] > 0 for u in units)  # measured in the worker process that ran the unit
    placed = {(u["unit"].split("/")[0], u["worker"]) for u in units}
    assert {w for st, w in placed if st == "predict"} == {"gpu-0"}
    assert {w for st, w in placed if st != "predict"} == {"cpu-0"}   # CPU units stay off the GPU worker
    reports = s["reports"]
    assert Path(reports["json"]).exists() and Path(reports["png"]).stat().st_size > 1000
    md = Path(reports["markdown"]).read_text()
    assert "broken.mcap | failed" in md and "truncated" in md


def test_identical_rerun_executes_zero_units(first_batch):
    archive, store, _, _ = first_batch
    rc, s = batch(archive, "--store", store, "--workers", 2, "--gpu-workers", 1, *GPU_PLUGIN,
                  summary=store.parent / "again.json")
    assert rc == 1 and s["executed"] == 0 and s["cached"] == 18


def test_renamed_log_reuses_its_artifacts(first_batch, tmp_path):
    archive, store, _, _ = first_batch
    renamed = tmp_path / "renamed.mcap"
    shutil.copy(archive / "a.mcap", renamed)
    rc, s = batch(renamed, "--store", store, "--workers", 1, "--gpu-workers", 1, *GPU_PLUGIN,
                  summary=tmp_path / "s.json")
    assert rc == 0 and s["executed"] == 0 and s["cached"] == 9
    assert s["videos"][str(renamed)]["video_id"].startswith("a-")


def test_param_change_reexecutes_exactly_the_dependent_units(first_batch):
    archive, store, _, _ = first_batch
    rc, s = batch(archive, "--store", store, "--workers", 2, "--gpu-workers", 1, *GPU_PLUGIN,
                  "--set", "associate.lambda_cam=0.2", summary=store.parent / "param.json")
    for v in s["videos"].values():
        if v["status"] == "ok":
            assert executed_by_stage(v) == {"chunk": 0, "predict": 0, "register": 0, "associate": 2, "fuse": 1}
            assert any("associate.lambda_cam 0.1 -> 0.2" in c for c in v["stages"]["associate"]["causes"])
    assert s["executed"] == 6


def test_gpu_unit_without_gpu_worker_fails_fast(tiny_logs, tmp_path):
    t0 = time.perf_counter()
    rc, s = batch(tiny_logs("kubric", 1), "--store", tmp_path / "store", "--workers", 1, "--gpu-workers", 0,
                  *GPU_PLUGIN, summary=tmp_path / "s.json")
    assert rc == 1 and time.perf_counter() - t0 < 60
    (v,) = s["videos"].values()
    assert v["status"] == "failed" and "no worker in the cluster declares one" in v["error"]
    assert v["stages"]["chunk"]["executed"] == 1 and v["stages"]["fuse"]["executed"] == 0


def test_worker_killed_mid_unit_loses_nothing(tiny_logs, tmp_path):
    """The GPU worker process dies inside chunk 1's prediction; the nanny restarts it, the scheduler reruns the
    unit, and the batch completes with every unit committed once and no staging left over."""
    marker = tmp_path / "crashed"
    store = tmp_path / "store"
    opts = [*GPU_PLUGIN, "--set", f'predict.plugin.options={{"crash_once": "{marker}"}}']
    rc, s = batch(tiny_logs("kubric", 1), "--store", store, "--workers", 2, "--gpu-workers", 1, *opts,
                  summary=tmp_path / "s.json")
    assert marker.exists(), "the worker was not killed"
    assert rc == 0, s["videos"]
    (v,) = s["videos"].values()
    run = RunStore(v["run_dir"])
    assert all(run.manifest("predict", f"chunk-{k:05d}") is not None for k in range(3))
    assert not any((run.root / ".staging").glob("*"))
    rc, again = batch(tiny_logs("kubric", 1), "--store", store, "--workers", 1, "--gpu-workers", 1, *opts,
                      summary=tmp_path / "again.json")
    assert rc == 0 and again["executed"] == 0


def _outputs(store: Path) -> dict[str, str]:
    """unit -> (fingerprint, hashes of its output files), for every committed unit in a store."""
    out = {}
    for manifest in sorted(store.glob("videos/*/*/*/manifest.json")):
        m = json.loads(manifest.read_text())
        files = {o: hashlib.sha256((manifest.parent / o).read_bytes()).hexdigest() for o in m["outputs"]}
        out[str(manifest.parent.relative_to(store))] = json.dumps([m["fingerprint"], files], sort_keys=True)
    return out


def test_two_concurrent_batches_end_with_the_artifacts_of_one(archive, tmp_path):
    logs = [archive / "a.mcap", archive / "night2" / "b.mcap"]
    shared, single = tmp_path / "shared", tmp_path / "single"
    cmd = [sys.executable, "-m", "workflows", "batch", *map(str, logs), "--workers", "1", "--progress", "off",
           "--no-eval"]
    procs = [subprocess.Popen([*cmd, "--store", str(shared), "--summary-json", str(tmp_path / f"s{i}.json")],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in range(2)]
    outs = [p.communicate(timeout=300)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    runs = [json.loads((tmp_path / f"s{i}.json").read_text()) for i in range(2)]
    # Every unit was computed by exactly one of the two processes.
    assert runs[0]["executed"] + runs[1]["executed"] == 18, outs
    # The reference: one process, and one video in flight at a time (the bound on a long archive).
    rc = main(["batch", *map(str, logs), "--store", str(single), "--workers", "2", "--progress", "off", "--no-eval",
               "--max-active", "1", "--summary-json", str(tmp_path / "single.json")])
    assert rc == 0
    assert _outputs(shared) == _outputs(single)
    spans = {}
    for u in json.loads((tmp_path / "single.json").read_text())["units"]:
        a, b = spans.get(u["video"], (float("inf"), 0.0))
        spans[u["video"]] = (min(a, u["started_unix"]), max(b, u["finished_unix"]))
    (a0, a1), (b0, b1) = spans.values()
    assert a1 <= b0 or b1 <= a0, spans


def test_run_waits_for_a_directory_another_process_holds(tiny_logs, tmp_path):
    from pipeline.params import Runtime
    from workflows import local

    run_dir = tmp_path / "run"
    lock = RunLock(run_dir)
    assert lock.try_acquire()
    messages: list[str] = []
    rs = local.setup(tiny_logs("kubric", 1), run_dir)
    worker = threading.Thread(target=lambda: local.run(rs, Runtime(progress="off"), echo=messages.append))
    worker.start()
    time.sleep(1.0)
    assert run_dir.joinpath("chunk").exists() is False, "the run wrote while the lock was held"
    assert any(m.startswith(f"waiting: {run_dir} is in use by pid {os.getpid()}") for m in messages), messages
    lock.release()
    worker.join(timeout=120)
    assert not worker.is_alive() and any(m.startswith("fuse:") for m in messages)


def test_discover_expands_directories_and_globs(archive, tmp_path):
    from workflows.batch import discover

    found = discover([str(archive), str(archive / "*.mcap"), str(archive / "a.mcap")])
    assert [Path(p).name for p in found] == ["a.mcap", "b.mcap", "broken.mcap"]
    assert discover([str(tmp_path / "missing.mcap")]) == [str(tmp_path / "missing.mcap")]  # fails as a video
    with pytest.raises(Exception, match="no .mcap logs found"):
        discover([str(tmp_path / "*.mcap")])


def test_nightly_example_config_resolves():
    from pipeline import config as config_mod
    from workflows.graph import sections

    params = config_mod.resolve(sections(), str(TESTS.parent / "workflows" / "nightly.yaml"), [])
    assert params["predict"].predictor == "rgbd-flow" and params["chunk"].length == 16


def test_plugin_predictor_runs_in_process_and_bad_specs_are_one_line(tiny_logs, tmp_path, capsys):
    log = tiny_logs("kubric", 1)
    assert main(["run", str(log), "--out", str(tmp_path / "run"), "--progress", "off", *GPU_PLUGIN]) == 0
    assert RunStore(tmp_path / "run").manifest("fuse", "video") is not None
    capsys.readouterr()
    rc = main(["run", str(log), "--out", str(tmp_path / "bad"), "--set", "predict.predictor=plugin",
               "--set", "predict.plugin.predictor=no_such_module:Pred"])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and err.count("\n") == 0 and "predict.plugin.predictor" in err and "not found" in err
