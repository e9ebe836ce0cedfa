"""Units on Dask: one task per unit, GPU units on GPU workers, a local cluster sized to the machine.

Tasks get paths, not arrays: a unit reads its inputs from the store and returns a small ``UnitResult``.
Resources are set at submit time (graph optimisation can drop annotations, dask/dask#7036). When the cluster
has workers declaring ``CPU``, CPU units ask for it, so cheap dependents do not pile onto the GPU worker through
data locality. A unit that needs a GPU in a cluster with no GPU worker fails at once: Dask would otherwise keep it
pending forever.
"""

from __future__ import annotations

import logging
import os
import time
from typing import Any

from pipeline import allocator
from pipeline.errors import ConfigError, first_line
from workflows.units import UnitResult, UnitTask, run_unit


def worker_resources(workers: int, gpu_workers: int) -> list[tuple[str, dict[str, int]]]:
    """(name, resources) of each local worker: GPU workers do GPU units only, unless no other worker is left."""
    if gpu_workers > workers:
        raise ConfigError(f"--gpu-workers {gpu_workers} exceeds --workers {workers}; pass --workers "
                          f"{gpu_workers} or more")
    if gpu_workers and gpu_workers == workers:
        return [(f"gpu-{i}", {"GPU": 1, "CPU": 1}) for i in range(workers)]
    return [(f"gpu-{i}", {"GPU": 1}) for i in range(gpu_workers)] + \
        [(f"cpu-{i}", {"CPU": 1}) for i in range(workers - gpu_workers)]


def cuda_devices() -> int:
    """How many CUDA devices this machine has (0 without torch or CUDA)."""
    try:
        import torch
    except ImportError:
        return 0
    return int(torch.cuda.device_count()) if torch.cuda.is_available() else 0


def nanny_environ() -> dict[str, str | None]:
    """The MALLOC_* variables of ``allocator.environ`` each worker starts with (None: not set by the nanny).

    Dask's nanny sets MALLOC_TRIM_THRESHOLD_=65536 in every worker, which turns off glibc's adaptive mmap
    threshold: each large temporary array is then mapped and unmapped again, and predict ran 1.7x slower in a
    worker than in-process. Workers get the settings ``longdpm`` itself runs with (``pipeline.allocator``), or,
    where the user chose their own (``allocator.user_settings``), only the user's, which they inherit."""
    users = allocator.user_settings()
    return {k: None if users else v for k, v in allocator.environ().items()}


def local_cluster(workers: int, gpu_workers: int, dashboard: bool = False):
    """A cluster of ``workers`` single-threaded worker processes on this machine (a LocalCluster with mixed
    resources, which LocalCluster itself cannot give)."""
    import dask
    from distributed import Nanny, Scheduler, SpecCluster

    dask.config.set({f"distributed.nanny.pre-spawn-environ.{k}": v for k, v in nanny_environ().items()})
    if workers < 1:
        raise ConfigError(f"--workers {workers}: pass 1 or more")
    if dashboard:
        try:
            import bokeh  # noqa: F401
        except ImportError as e:
            raise ConfigError("the Dask dashboard needs bokeh: pip install 'bokeh>=3.1', or drop --dashboard") from e
    spec = {name: {"cls": Nanny, "options": {"nthreads": 1, "host": "127.0.0.1", "resources": res,
                                             "silence_logs": logging.ERROR}}
            for name, res in worker_resources(workers, gpu_workers)}
    scheduler = {"cls": Scheduler, "options": {"host": "127.0.0.1", "dashboard": dashboard,
                                               "dashboard_address": ":8787" if dashboard else ":0"}}
    return SpecCluster(workers=spec, scheduler=scheduler, silence_logs=logging.ERROR, name="longdpm")


class DaskExecutor:
    """Submits unit tasks to a ``distributed.Client``; results come back as they finish."""

    def __init__(self, client):
        self.client = client
        self.futures: dict[str, Any] = {}
        self._tasks: dict[str, UnitTask] = {}
        self._pending: dict[str, Any] = {}
        self._failed_now: list[tuple[str, UnitResult]] = []
        self._failed_keys: set[str] = set()
        self.refresh_workers()

    def refresh_workers(self) -> None:
        workers = self.client.scheduler_info(n_workers=-1)["workers"].values()
        self.has_gpu = any(w.get("resources", {}).get("GPU", 0) >= 1 for w in workers)
        self.cpu_resource = any("CPU" in w.get("resources", {}) for w in workers)
        self.n_workers = len(workers)

    def submit(self, tasks: list[UnitTask], deps: dict[str, list[str]]) -> None:
        for t in tasks:
            key = t.task_key
            bad = [d for d in deps[key] if d in self._failed_keys]
            if t.resources.get("GPU") and not self.has_gpu:
                self._fail(key, t, f"{t.ref} needs a GPU (predict.predictor={t.params.predictor} on "
                                   f"{t.runtime.device}) but no worker in the cluster declares one; start a worker "
                                   "with `dask worker SCHEDULER --resources GPU=1`, or use --gpu-workers 1 on a "
                                   "machine with CUDA", skipped=False)
                continue
            if bad:
                self._fail(key, t, "an upstream unit failed", skipped=True)
                continue
            resources = dict(t.resources) or ({"CPU": 1} if self.cpu_resource else None)
            fut = self.client.submit(run_unit, t, *[self.futures[d] for d in deps[key]], key=key,
                                     resources=resources, pure=False)
            self.futures[key], self._pending[key], self._tasks[key] = fut, fut, t

    def _fail(self, key: str, t: UnitTask, error: str, skipped: bool) -> None:
        self._failed_keys.add(key)
        self._failed_now.append((key, UnitResult(t.stage, t.key, ok=False, error=error, skipped=skipped)))

    def wait(self, timeout: float) -> list[tuple[str, UnitResult]]:
        from distributed import wait

        out, self._failed_now = self._failed_now, []
        if out or not self._pending:
            if not out:
                time.sleep(timeout)  # nothing in flight: the driver is waiting for another process's lock
            return out
        try:
            done, _ = wait(list(self._pending.values()), timeout=timeout, return_when="FIRST_COMPLETED")
        except TimeoutError:
            return out
        for fut in done:
            key = fut.key
            self._pending.pop(key, None)
            if fut.status == "finished":
                r = fut.result()
            else:  # the unit's worker died too often (KilledWorker), or the task could not be deserialised
                t = self._tasks[key]
                r = UnitResult(t.stage, t.key, ok=False, error=f"the Dask task failed: {first_line(fut.exception())}")
            if not r.ok:
                self._failed_keys.add(key)
            out.append((key, r))
        return out

    def forget(self, keys: list[str]) -> None:
        for k in keys:
            self.futures.pop(k, None)
            self._pending.pop(k, None)
            self._tasks.pop(k, None)


def connect(scheduler: str | None, workers: int | None, gpu_workers: int | None, dashboard: bool):
    """(client, cluster or None): an existing scheduler, or a local cluster (one GPU worker when CUDA is here)."""
    from distributed import Client

    if scheduler:
        try:
            client = Client(scheduler, timeout="20s")
        except OSError as e:
            raise ConfigError(f"cannot reach the Dask scheduler at {scheduler} ({first_line(e)}); start it with "
                              "`dask scheduler` and pass its tcp://HOST:PORT") from e
        return client, None
    n = workers or os.cpu_count() or 1
    g = gpu_workers if gpu_workers is not None else min(1, cuda_devices())
    cluster = local_cluster(n, g, dashboard)
    return Client(cluster), cluster
