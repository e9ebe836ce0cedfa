"""pipeline.allocator: the malloc settings take effect in a fresh process, yield to the user's, and reach Dask
workers."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline import allocator
from workflows.dask_exec import nanny_environ

# Three 3.2 MB maps (a 518x518 float32 point map each) written and freed, 20 times: with glibc's defaults the
# freed heap top exceeds its adaptive trim threshold (twice the largest freed mapping) and goes back to the
# kernel, so each round faults the pages in again; with the settings they are reused.
MAP_BYTES = 518 * 518 * 3 * 4
PROBE = """
import json, resource, sys
import numpy as np
from pipeline import allocator
tuned = allocator.tune() if sys.argv[1] == "tune" else False
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(20):
    maps = [np.empty(518 * 518 * 3, np.float32) for _ in range(3)]
    for m in maps:
        m.fill(1.0)
    del maps, m
print(json.dumps({"tuned": tuned, "faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before}))
"""


def probe(mode: str, **env: str) -> dict:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_") and k != "GLIBC_TUNABLES"}
    out = subprocess.run([sys.executable, "-c", PROBE, mode], env={**clean, **env}, check=True,
                         capture_output=True, text=True, cwd=os.path.dirname(os.path.dirname(__file__)))
    return json.loads(out.stdout)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_tuned_process_reuses_large_blocks_instead_of_faulting_them_in_again():
    plain, tuned = probe("plain"), probe("tune")
    assert tuned["tuned"] and not plain["tuned"]
    pages = 3 * MAP_BYTES // 4096
    assert plain["faults"] > 10 * pages      # faulted in anew round after round
    assert tuned["faults"] < 3 * pages       # the first round, then reused


THREAD_PROBE = """
import json, resource, sys, threading
import numpy as np
from pipeline import allocator
tuned = allocator.tune() if sys.argv[1] == "tune" else False
hold = threading.Event()
neighbour = threading.Thread(target=hold.wait)  # a busy thread holds its arena, as a stage's neighbours do
neighbour.start()
maps = [np.ones(518 * 518 * 3, np.float32) for _ in range(8)]  # a previous stage's maps, freed on this thread
del maps
faults = []
def decode():  # a new decode thread of the next stage allocates maps of the same size
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    maps = [np.ones(518 * 518 * 3, np.float32) for _ in range(8)]
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
worker = threading.Thread(target=decode)
worker.start(); worker.join(); hold.set(); neighbour.join()
print(json.dumps({"tuned": tuned, "faults": faults[0]}))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_a_new_thread_reuses_what_another_thread_freed():
    """With ARENA_MAX arenas the threads share, a new thread's maps reuse what the main thread freed; with glibc's
    default a new thread gets an arena of its own and faults every page in."""
    def run(mode: str) -> dict:
        clean = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_") and k != "GLIBC_TUNABLES"}
        out = subprocess.run([sys.executable, "-c", THREAD_PROBE, mode], env=clean, check=True, capture_output=True,
                             text=True, cwd=os.path.dirname(os.path.dirname(__file__)))
        return json.loads(out.stdout)

    pages = 8 * MAP_BYTES // 4096
    plain, tuned = run("plain"), run("tune")
    assert tuned["tuned"] and plain["faults"] > 0.9 * pages and tuned["faults"] < 0.2 * pages, (plain, tuned)


def test_the_users_malloc_settings_win():
    assert probe("tune", MALLOC_TRIM_THRESHOLD_="131072")["tuned"] is False
    assert probe("tune", GLIBC_TUNABLES="glibc.malloc.arena_max=2")["tuned"] is False


def _worker_malloc_env() -> dict[str, str | None]:
    return {k: os.environ.get(k) for k in allocator.environ()}


def test_dask_workers_get_the_same_settings_or_the_users(monkeypatch):
    from distributed import Client

    from workflows.dask_exec import local_cluster

    saved = dict(os.environ)  # an in-process nanny sets its workers' variables in this process too
    for k in allocator.environ():
        monkeypatch.delenv(k, raising=False)
    monkeypatch.delenv("GLIBC_TUNABLES", raising=False)
    try:
        cluster = local_cluster(1, 0)  # a real worker process, started by its nanny
        try:
            with Client(cluster) as client:
                (seen,) = client.run(_worker_malloc_env).values()
        finally:
            cluster.close()
    finally:
        os.environ.clear()
        os.environ.update(saved)
    assert seen == allocator.environ()  # and not the nanny's own MALLOC_TRIM_THRESHOLD_=65536
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "131072")  # inherited by the workers; the nanny adds nothing
    assert set(nanny_environ().values()) == {None}
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_")
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.trim_threshold=131072")
    assert set(nanny_environ().values()) == {None}


def test_the_config_for_hand_started_workers_carries_the_same_settings():
    import yaml

    cfg = yaml.safe_load((Path(__file__).resolve().parents[1] / "workflows/dask/longdpm.yaml").read_text())
    assert cfg["distributed"]["nanny"]["pre-spawn-environ"] == allocator.environ()
