"""Atomic commits: a failed or killed write never leaves a unit that looks complete."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

import pytest

from pipeline.store import Manifest, RunStore


def _manifest(**kw):
    base = dict(stage="s", unit="video", fingerprint="f" * 64, version="1", params={}, inputs={}, source={},
                outputs=["a.txt"])
    return Manifest(**{**base, **kw})


def test_commit_then_read(tmp_path):
    store = RunStore(tmp_path)
    with store.staging("s", "video") as staged:
        (staged / "a.txt").write_text("x")
        store.commit(staged, _manifest())
    assert store.manifest("s", "video").fingerprint == "f" * 64
    assert store.output("s", "video", "a.txt").read_text() == "x"
    assert not any((tmp_path / ".staging").iterdir())


def test_exception_mid_write_keeps_previous_unit(tmp_path):
    store = RunStore(tmp_path)
    with store.staging("s", "video") as staged:
        (staged / "a.txt").write_text("old")
        store.commit(staged, _manifest())
    with pytest.raises(RuntimeError):
        with store.staging("s", "video") as staged:
            (staged / "a.txt").write_text("half")
            raise RuntimeError("crash")
    assert store.output("s", "video", "a.txt").read_text() == "old"


def test_missing_declared_output_refuses_commit(tmp_path):
    store = RunStore(tmp_path)
    with pytest.raises(Exception, match="declared outputs"):
        with store.staging("s", "video") as staged:
            store.commit(staged, _manifest())
    assert store.manifest("s", "video") is None


def test_sigkill_during_predict_leaves_nothing_complete(tiny_logs, tmp_path):
    """Kill -9 the real pipeline while it writes a chunk's MCAP; then resume."""
    log = tiny_logs("kubric")
    run_dir = tmp_path / "run"
    script = textwrap.dedent(f"""
        import os, signal
        import stages.io.pointmaps as pm
        original = pm.write_prediction
        def write_then_die(path, *a, **kw):
            original(path, *a, **kw)
            with open(path, "r+b") as fh:
                fh.truncate(os.path.getsize(path) // 2)   # a half-written file, then the process dies
            os.kill(os.getpid(), signal.SIGKILL)
        pm.write_prediction = write_then_die
        from workflows.cli import main
        main(["run", {str(log)!r}, "--out", {str(run_dir)!r}])
    """)
    env = dict(os.environ)
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL
    store = RunStore(run_dir)
    assert store.manifest("chunk", "video") is not None          # committed before the crash: kept
    assert store.manifest("predict", "chunk-00000") is None       # nothing that looks complete
    assert not (run_dir / "predict" / "chunk-00000").exists()
    assert list((run_dir / ".staging").iterdir())                # the half-written file is only in staging
    from workflows.cli import main

    assert main(["run", str(log), "--out", str(run_dir)]) == 0
    assert store.manifest("fuse", "video") is not None
    assert not (run_dir / ".staging").exists() or not list((run_dir / ".staging").iterdir())
