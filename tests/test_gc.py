"""Keep policies (`longdpm gc`): what results keeps, that results and reruns read it right, and planning a pruned
predict unit."""

from __future__ import annotations

import hashlib
import json
import shutil

import numpy as np
import pytest

from workflows.cli import main
from pipeline.store import RunStore


def run_cli(*args) -> int:
    return main([str(a) for a in args])


def executed(summary_path) -> dict[str, int]:
    return {k: v["executed"] for k, v in json.loads(summary_path.read_text())["stages"].items()}


def snapshot(run_dir) -> dict[str, str]:
    """sha256 of every file of the stage folders."""
    return {str(p.relative_to(run_dir)): hashlib.sha256(p.read_bytes()).hexdigest()
            for stage in ("chunk", "predict", "register", "associate", "fuse") for p in (run_dir / stage).rglob("*")
            if p.is_file()}


@pytest.fixture(scope="module")
def base_run(tiny_logs, tmp_path_factory):
    """A finished tiny run (never gc'd); tests work on copies."""
    from pipeline.params import Runtime
    from workflows import local

    log = tiny_logs("kubric")
    run_dir = tmp_path_factory.mktemp("gc") / "base"
    local.run(local.setup(log, run_dir), Runtime(progress="off"), echo=lambda _line: None)
    return log, run_dir


@pytest.fixture
def work(base_run, tmp_path):
    log, run_dir = base_run
    dst = tmp_path / "run"
    shutil.copytree(run_dir, dst)
    return log, dst


def test_results_frees_bytes_and_keeps_what_results_read(work, capsys):
    from schemas import topics
    from schemas.mcap_io import iter_decoded, read_provenance
    from stages.io.chunks import read_chunking
    from stages.io.pointmaps import read_pointmaps
    from workflows.gc import kept_pairs, stage_bytes

    _, run = work
    store = RunStore(run)
    before = stage_bytes(run)
    _, _, ranges = read_chunking(run / "chunk/video/frames.parquet", run / "chunk/video/chunks.parquet")
    old_maps, old_prov, old_fp = {}, {}, {}
    for k in range(len(ranges)):
        path = run / f"predict/chunk-{k:05d}/pointmaps.mcap"
        old_maps[k] = read_pointmaps(path)
        old_prov[k] = read_provenance(path)
        old_fp[k] = store.manifest("predict", f"chunk-{k:05d}").fingerprint
    previews = [topics.PRED_CLOUD, topics.PRED_CAMERA, topics.PRED_CONFIDENCE_IMAGE, topics.PRED_CALIBRATION]
    old_previews = [[(t, lt) for t, lt, _ in iter_decoded(run / f"predict/chunk-{k:05d}/pointmaps.mcap", previews)]
                    for k in range(len(ranges))]

    capsys.readouterr()
    assert run_cli("gc", run, "--keep", "results") == 0
    lines = capsys.readouterr().out.strip().splitlines()
    after = stage_bytes(run)
    freed = before["predict"] - after["predict"]
    assert freed > 0 and "predict: freed" in lines[1] and f"({freed} bytes;" in lines[1]
    assert before["register"] > after["register"] and after["fuse"] == before["fuse"]
    assert after["chunk"] == before["chunk"] and after["associate"] == before["associate"]
    total = sum(before.values()) - sum(after.values())
    assert len(lines) == 6 and lines[-1].startswith("total: freed") and f"({total} bytes;" in lines[-1]

    track_every = json.loads((run / "run.json").read_text())["config"]["predict"]["track_every"]
    for k, rng in enumerate(ranges):
        path = run / f"predict/chunk-{k:05d}/pointmaps.mcap"
        new = read_pointmaps(path)
        keep = kept_pairs(rng, track_every)
        assert set(new) == keep and keep < set(old_maps[k])
        for key, (P, C) in new.items():  # copied as encoded: bit-identical after decoding
            assert np.array_equal(P, old_maps[k][key][0], equal_nan=True)
            assert np.array_equal(C, old_maps[k][key][1], equal_nan=True)
        assert read_provenance(path) == old_prov[k]
        assert [(t, lt) for t, lt, _ in iter_decoded(path, previews)] == old_previews[k]
        m = store.manifest("predict", f"chunk-{k:05d}")
        assert m.fingerprint == old_fp[k] and m.extra["kept"] == "results"
    for k in range(len(ranges) - 1):
        assert not (run / f"register/pair-{k:05d}/overlap.mcap").exists()
        assert "overlap.mcap" not in store.manifest("register", f"pair-{k:05d}").outputs
        assert store.output("register", f"pair-{k:05d}", "pair.parquet").exists()

    assert run_cli("status", run) == 0
    out = capsys.readouterr().out
    assert "predict: fresh (3 units, " in out and "total: " in out
    assert run_cli("status", run, "--json") == 0
    rows = json.loads(capsys.readouterr().out)
    assert {name: r["bytes"] for name, r in rows.items()} == after


def test_export_and_eval_identical_after_gc(work, tmp_path, capsys):
    _, run = work
    assert run_cli("export", run, "--tum", tmp_path / "before.txt") == 0
    capsys.readouterr()
    assert run_cli("eval", run, "--json") == 0
    before = json.loads(capsys.readouterr().out)
    assert run_cli("gc", run) == 0
    assert run_cli("export", run, "--tum", tmp_path / "after.txt") == 0
    capsys.readouterr()
    assert run_cli("eval", run, "--json") == 0
    after = json.loads(capsys.readouterr().out)
    assert (tmp_path / "after.txt").read_text() == (tmp_path / "before.txt").read_text()
    assert {"ate", "rpe_trans", "tracking_epe", "tracking_epe_cross", "id_continuity", "assoc_precision"} <= set(after)
    assert after == before


def test_fuse_param_after_gc_reexecutes_only_fuse(work, tmp_path, capsys):
    log, run = work
    assert run_cli("gc", run) == 0
    summary = tmp_path / "s.json"
    assert run_cli("run", log, "--out", run, "--set", "fuse.preview_points=1000", "--summary-json", summary) == 0
    assert executed(summary) == {"chunk": 0, "predict": 0, "register": 0, "associate": 0, "fuse": 1}
    assert "fuse.preview_points None -> 1000" in capsys.readouterr().out
    assert RunStore(run).manifest("predict", "chunk-00000").extra["kept"] == "results"


def test_associate_param_after_gc_needs_no_prediction(work, tmp_path):
    """Associate reads only kept maps (reference rows and own-frame maps), so the pruned predictions serve it."""
    log, run = work
    assert run_cli("gc", run) == 0
    summary = tmp_path / "s.json"
    assert run_cli("run", log, "--out", run, "--set", "associate.lambda_cam=0.2", "--summary-json", summary) == 0
    assert executed(summary) == {"chunk": 0, "predict": 0, "register": 0, "associate": 2, "fuse": 1}


def test_register_param_after_gc_recomputes_pruned_predict_first(work, tmp_path, monkeypatch, capsys):
    import workflows.driver as driver
    from workflows.evaluate import run_poses

    log, run = work
    never = tmp_path / "never-gc"
    shutil.copytree(run, never)
    assert run_cli("gc", run) == 0
    order: list[str] = []
    real = driver.execute

    def recorded(task, progress=None):
        order.append(task.ref)
        real(task, progress)

    monkeypatch.setattr(driver, "execute", recorded)
    param = "register.inlier_threshold_rel=0.1"
    summary = tmp_path / "s.json"
    capsys.readouterr()
    assert run_cli("run", log, "--out", run, "--set", param, "--summary-json", summary) == 0
    assert executed(summary) == {"chunk": 0, "predict": 3, "register": 2, "associate": 2, "fuse": 1}
    assert ("predict: stale (pruned by `longdpm gc --keep results`; register needs its overlap maps)"
            in capsys.readouterr().out)
    stages = [ref.split("/")[0] for ref in order]
    assert stages == ["predict"] * 3 + ["register"] * 2 + ["associate"] * 2 + ["fuse"]
    assert "kept" not in RunStore(run).manifest("predict", "chunk-00001").extra

    assert run_cli("run", log, "--out", never, "--set", param, "--summary-json", summary) == 0
    assert executed(summary)["predict"] == 0
    t_gc, T_gc, _ = run_poses(run)
    t_never, T_never, _ = run_poses(never)
    assert np.array_equal(t_gc, t_never) and np.array_equal(T_gc, T_never)


def test_gc_twice_is_idempotent_and_all_is_a_no_op(work, tmp_path):
    from workflows.gc import gc, stage_bytes

    log, run = work
    files = snapshot(run)
    r = gc(run, "all")
    assert r["bytes_freed"] == 0 and r["rewritten"] == [] and snapshot(run) == files
    assert r["bytes_before"] == sum(stage_bytes(run).values()) > 0
    first = gc(run, "results")
    assert first["bytes_freed"] > 0 and len(first["rewritten"]) == 5
    files = snapshot(run)
    second = gc(run, "results")
    assert second["bytes_freed"] == 0 and second["rewritten"] == [] and snapshot(run) == files
    assert second["bytes_before"] == first["bytes_after"]
    summary = tmp_path / "s.json"
    assert run_cli("run", log, "--out", run, "--keep", "results", "--summary-json", summary) == 0
    assert sum(executed(summary).values()) == 0 and snapshot(run) == files
    assert json.loads(summary.read_text())["gc"]["bytes_freed"] == 0


def test_gc_user_errors(tmp_path, capsys):
    from pipeline.errors import ConfigError
    from workflows.gc import gc

    assert run_cli("gc", tmp_path / "never") == 1
    assert "not a longdpm run directory" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="unknown keep policy"):
        gc(tmp_path, "nothing")  # type: ignore[arg-type]


def test_gc_of_a_damaged_file_names_the_unit_and_changes_nothing(work, capsys):
    """A map chunk damaged in the middle (the summary intact): one line naming the unit to delete, exit 1."""
    _log, run = work
    unit = run / "predict" / "chunk-00000"
    bad = unit / "pointmaps.mcap"
    data = bytearray(bad.read_bytes())
    mid = len(data) // 3
    data[mid:mid + 4096] = bytes(b ^ 0x5A for b in data[mid:mid + 4096])
    bad.write_bytes(bytes(data))
    before = {p.name: p.read_bytes() for p in unit.iterdir()}
    assert run_cli("gc", run) == 1
    err = capsys.readouterr().err
    assert "is corrupt" in err and f"delete {unit}" in err and len(err.strip().splitlines()) == 1
    assert {p.name: p.read_bytes() for p in unit.iterdir()} == before


def test_gc_of_a_file_cut_short_names_the_unit_and_changes_nothing(work, capsys):
    """A pointmaps.mcap cut short (a crash, a full disk): one line naming the unit to delete, exit 1; that unit's
    files are left as they are (units before it are pruned, each on its own) and no copy is left behind."""
    _log, run = work
    unit = run / "predict" / "chunk-00001"
    cut = unit / "pointmaps.mcap"
    cut.write_bytes(cut.read_bytes()[: cut.stat().st_size * 2 // 3])
    before = {p.name: p.read_bytes() for p in unit.iterdir()}
    assert run_cli("gc", run) == 1
    err = capsys.readouterr().err
    assert "cut short" in err and f"delete {unit}" in err and len(err.strip().splitlines()) == 1
    assert {p.name: p.read_bytes() for p in unit.iterdir()} == before
