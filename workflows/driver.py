"""The one code path from plans to committed units, for ``longdpm run`` and ``longdpm batch``.

For each video the driver takes the run directory's lock, plans every unit (fingerprints computed before anything
runs), hands the stale and missing units to an executor with their dependencies, and collects one result per
unit. The chunk count is only known once the chunk unit exists, so a video is planned in two steps: the chunk unit,
then everything downstream of it. Executors: :class:`InProcessExecutor` (this process, dependency order) and
``workflows.dask_exec.DaskExecutor`` (one Dask task per unit, GPU units on GPU workers).
"""

from __future__ import annotations

import os
import time
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

from pipeline.lock import RunLock
from pipeline.params import Runtime
from pipeline.plan import PlannedUnit, plan_stage
from pipeline.progress import Progress
from pipeline.stage import UnitRef
from workflows.graph import BY_NAME, STAGES
from workflows.units import UnitResult, UnitTask, execute, make_task


class Executor(Protocol):
    def submit(self, tasks: list[UnitTask], deps: dict[str, list[str]]) -> None:
        """Queue tasks (in dependency order); ``deps`` maps a task key to the keys it waits for."""

    def wait(self, timeout: float) -> list[tuple[str, UnitResult]]:
        """Results that arrived, as (task key, result); may be empty after ``timeout`` seconds."""

    def forget(self, keys: list[str]) -> None:
        """The driver no longer needs these tasks' results."""


@dataclass
class VideoJob:
    """One video: its setup (or the error that prevented it), its plan and its units' results."""

    name: str                                   # the input as the user gave it
    rs: Any = None                              # workflows.local.RunSetup, None when setup failed
    error: str | None = None                    # first failure, one line
    runtime: Runtime = Runtime()
    until: str | None = None                    # the last stage to run (None: every stage)
    lock: RunLock | None = None
    state: str = "waiting"                      # waiting (for its lock) -> running -> done
    planned: dict[str, list[PlannedUnit]] = field(default_factory=dict)
    fingerprints: dict[UnitRef, str] = field(default_factory=dict)
    results: dict[str, UnitResult] = field(default_factory=dict)      # by unit ref "stage/key"
    todo: dict[str, list[str]] = field(default_factory=dict)          # stage -> refs submitted
    keys: dict[str, str] = field(default_factory=dict)                # unit ref -> task key
    pending: set[str] = field(default_factory=set)                    # task keys not finished
    echoed: set[str] = field(default_factory=set)
    waiting_since: float = 0.0
    started: float = 0.0
    finished: float = 0.0

    @property
    def stages(self) -> list:
        """The stages this job runs: all, or up to ``until``."""
        names = [st.name for st in STAGES]
        return STAGES if self.until is None else STAGES[:names.index(self.until) + 1]

    @property
    def status(self) -> str:
        return "ok" if self.error is None else "failed"

    @property
    def units_total(self) -> int:
        return sum(len(v) for v in self.todo.values())

    def stage_summary(self, name: str) -> dict[str, Any]:
        units = self.planned[name]
        refs = set(self.todo.get(name, []))
        done = [self.results[r] for r in refs if r in self.results]
        ran = [r for r in done if r.started_unix]  # not the ones skipped for an upstream failure
        executed = sum(1 for r in done if r.ok)
        first = min((r.started_unix for r in ran), default=0.0)
        last = max((r.finished_unix for r in ran), default=0.0)
        stage = BY_NAME[name]
        causes = sorted({f"{u.state} ({u.cause})" for u in units if str(u.ref) in refs})
        return {"executed": executed, "cached": len(units) - len(refs),
                "failed": sum(1 for r in done if not r.ok and not r.skipped),
                "seconds": round(sum(r.seconds for r in done), 3),
                "cpu_seconds": round(sum(r.cpu_seconds for r in done), 3),
                # first start to last end: below ``seconds`` when units ran side by side
                "wall_seconds": round(last - first, 3), "started_unix": first, "finished_unix": last,
                "outputs": [str(self.rs.store.unit_dir(name, u.key) / a.filename) for u in units
                            for a in stage.outputs.values()],
                "causes": causes}

    def summary(self) -> dict[str, Any]:
        return {name: self.stage_summary(name) for name in self.planned}


def _plan(job: VideoJob, stages, n: int) -> list[UnitTask]:
    rs = job.rs
    tasks = []
    for stage in stages:
        params = rs.params[stage.name]
        units = plan_stage(stage, params.hashed(), rs.source, n, job.fingerprints, BY_NAME, rs.store)
        job.planned[stage.name] = units
        job.todo[stage.name] = []
        for u in units:
            if u.state != "fresh":
                tasks.append(_task(job, u))
    return tasks


def _task(job: VideoJob, u: PlannedUnit) -> UnitTask:
    rs, params = job.rs, job.rs.params[u.stage.name]
    res = u.stage.resources_for(params, job.runtime)
    t = make_task(rs.store.root, rs.source, u, params, job.runtime, {"GPU": res.gpu} if res.gpu else {})
    job.todo[u.stage.name].append(str(u.ref))
    job.keys[str(u.ref)] = t.task_key
    return t


def _force_pruned(job: VideoJob, tasks: list[UnitTask]) -> list[UnitTask]:
    """A predict unit ``longdpm gc --keep results`` pruned is fresh (same fingerprint) but lacks the overlap maps:
    re-execute it, before its dependents, when a register unit reading it reruns. Associate and fuse read only
    kept maps (reference rows, own-frame maps), so their reruns never recompute predict."""
    needed = {d.key for u in job.planned.get("register", []) if u.state != "fresh"
              for d in u.deps if d.stage == "predict"}
    forced = []
    for u in job.planned.get("predict", []):
        m = job.rs.store.manifest("predict", u.key) if u.state == "fresh" and u.key in needed else None
        if m is not None and m.extra.get("kept") == "results":
            u.state, u.cause = "stale", "pruned by `longdpm gc --keep results`; register needs its overlap maps"
            forced.append(_task(job, u))
    if not forced:
        return tasks
    # tasks are in stage order: the forced predict units go after the planned ones, before any register unit
    first = [t for t in tasks if t.stage == "predict"]
    return sorted(first + forced, key=lambda t: t.index) + [t for t in tasks if t.stage != "predict"]


def _submit(job: VideoJob, tasks: list[UnitTask], executor: Executor, owner: dict[str, VideoJob]) -> None:
    # A dependency that is fresh is already on disk; only units submitted in this drive are waited for.
    deps = {t.task_key: [job.keys[d] for d in t.deps if d in job.keys] for t in tasks}
    for t in tasks:
        owner[t.task_key] = job
        job.pending.add(t.task_key)
    if tasks:
        executor.submit(tasks, deps)


def _start(job: VideoJob, executor: Executor, owner: dict[str, VideoJob]) -> None:
    """The lock is held: clean leftovers of crashed writes, record the run, plan the chunk unit."""
    from workflows.local import record_run

    job.state, job.started = "running", time.perf_counter()
    job.rs.store.clean_staging()
    record_run(job.rs)
    tasks = _plan(job, STAGES[:1], 0)
    _submit(job, tasks, executor, owner)
    if not tasks:
        _plan_downstream(job, executor, owner)


def _plan_downstream(job: VideoJob, executor: Executor, owner: dict[str, VideoJob]) -> None:
    from workflows.local import n_chunks

    n = n_chunks(job.rs.store)
    _submit(job, _force_pruned(job, _plan(job, job.stages[1:], n or 0)), executor, owner)


def drive(jobs: list[VideoJob], executor: Executor, on_result: Callable[[VideoJob, UnitResult], None] | None = None,
          on_wait: Callable[[VideoJob, str], None] | None = None, on_done: Callable[[VideoJob], None] | None = None,
          poll_s: float = 0.2, max_active: int | None = None) -> None:
    """Run every job to completion (ok or failed). A job whose run directory another process holds waits for it,
    then plans what that process left (usually nothing). At most ``max_active`` videos are planned and in flight
    at once, so the scheduler's task count stays bounded however long the archive is."""
    owner: dict[str, VideoJob] = {}

    def finish(job: VideoJob) -> None:
        job.state, job.finished = "done", time.perf_counter()
        if job.rs is not None and job.lock is not None and job.lock.held:
            job.rs.store.clean_staging()  # units cut short by a lost worker left staging folders
            job.lock.release()
        executor.forget([job.keys[r] for refs in job.todo.values() for r in refs])
        if on_done:
            on_done(job)

    for job in jobs:
        if job.rs is None:
            finish(job)
    try:
        while any(j.state != "done" for j in jobs):
            active = sum(j.state == "running" for j in jobs)
            for job in jobs:
                if job.state != "waiting":
                    continue
                if max_active is not None and active >= max_active:
                    break
                if job.lock is None:
                    job.lock = RunLock(job.rs.store.root)
                if job.lock.try_acquire():
                    _start(job, executor, owner)
                    active += 1
                    if not job.pending:
                        finish(job)
                        active -= 1
                elif not job.waiting_since:
                    job.waiting_since = time.perf_counter()
                    if on_wait:
                        on_wait(job, job.lock.holder())
            for key, r in executor.wait(poll_s):
                job = owner.pop(key, None)
                if job is None:
                    continue
                job.pending.discard(key)
                job.results[r.ref] = r
                if not r.ok and job.error is None:
                    job.error = f"{r.ref}: {r.error}"
                if r.ok and r.stage == STAGES[0].name and job.error is None:
                    _plan_downstream(job, executor, owner)
                if on_result:
                    on_result(job, r)
                if not job.pending and job.state == "running":
                    finish(job)
    finally:
        for job in jobs:
            if job.lock is not None:
                job.lock.release()


UNIT_THREADS = os.cpu_count() or 1
"""Most units of ``concurrent_units`` stages the in-process executor runs at once."""


class InProcessExecutor:
    """Runs each submitted task at once, in this process, in the order given (the plan's dependency order).
    Consecutive ``concurrent_units`` stages run as one dependency graph on up to ``UNIT_THREADS`` threads: when a
    thread is free, the earliest unit in plan order whose inputs are committed starts, so every register unit
    starts before any associate unit and associate's first pairs run beside register's last (a unit's outputs do
    not depend on what runs beside it). Other units run alone.

    Errors propagate as they are (one line for a user error at the CLI) once the units already running have
    finished; a unit that runs alone (no other unit in its stage, or its group of concurrent stages) gets the
    progress bar."""

    def __init__(self, progress: Progress):
        self.progress = progress
        self._done: list[tuple[str, UnitResult]] = []

    def submit(self, tasks: list[UnitTask], deps: dict[str, list[str]]) -> None:
        segments: list[list[UnitTask]] = []  # runs of tasks: one non-concurrent stage, or consecutive concurrent
        for t in tasks:
            side_by_side = BY_NAME[t.stage].concurrent_units and UNIT_THREADS > 1
            prev = segments[-1] if segments else None
            if prev and (prev[-1].stage == t.stage or (side_by_side and BY_NAME[prev[-1].stage].concurrent_units)):
                prev.append(t)
            else:
                segments.append([t])
        for group in segments:
            if len(group) == 1:
                self._done.append(self._run(group[0], self.progress))
                continue
            self.progress.start("+".join(dict.fromkeys(t.stage for t in group)), len(group))
            if not BY_NAME[group[0].stage].concurrent_units or UNIT_THREADS == 1:
                for t in group:
                    self._done.append(self._run(t, Progress.disabled()))
                    self.progress.advance()
            else:
                self._done.extend(self._run_graph(group, deps))
            self.progress.finish()

    def _run_graph(self, group: list[UnitTask], deps: dict[str, list[str]]) -> list[tuple[str, UnitResult]]:
        """The tasks of ``group`` on up to ``UNIT_THREADS`` threads, each once the tasks of ``group`` it depends on
        are done; of the ready ones, the earliest in ``group``'s order first."""
        import heapq

        c0, results = time.process_time(), []
        order = {t.task_key: n for n, t in enumerate(group)}
        blocking = {t.task_key: sum(d in order for d in deps.get(t.task_key, ())) for t in group}
        dependents: dict[str, list[str]] = {}
        for t in group:
            for d in deps.get(t.task_key, ()):
                if d in order:
                    dependents.setdefault(d, []).append(t.task_key)
        ready = [order[k] for k, n in blocking.items() if n == 0]
        heapq.heapify(ready)
        with ThreadPoolExecutor(min(len(group), UNIT_THREADS), thread_name_prefix="unit") as pool:
            running: set = set()
            try:
                while ready or running:
                    while ready and len(running) < UNIT_THREADS:
                        running.add(pool.submit(self._run, group[heapq.heappop(ready)], Progress.disabled()))
                    done, running = wait(running, return_when=FIRST_COMPLETED)
                    for f in done:
                        key, r = f.result()
                        results.append((key, r))
                        self.progress.advance()
                        for k in dependents.get(key, ()):
                            blocking[k] -= 1
                            if blocking[k] == 0:
                                heapq.heappush(ready, order[k])
                if len(results) < len(group):
                    raise RuntimeError("units wait for units that were not submitted")
            except BaseException:  # a failed unit or Ctrl-C: start no other, let the running ones commit
                pool.shutdown(wait=True, cancel_futures=True)
                raise
        # each unit's process CPU time counted its neighbours' too: share the group's among them
        cpu, wall = time.process_time() - c0, sum(r.seconds for _, r in results)
        for _, r in results:
            r.cpu_seconds = cpu * r.seconds / wall if wall > 0 else cpu / len(results)
        return results

    @staticmethod
    def _run(t: UnitTask, progress: Progress) -> tuple[str, UnitResult]:
        started, t0, c0 = time.time(), time.perf_counter(), time.process_time()
        execute(t, progress)
        return t.task_key, UnitResult(t.stage, t.key, ok=True, seconds=time.perf_counter() - t0,
                                      cpu_seconds=time.process_time() - c0, started_unix=started,
                                      finished_unix=time.time(), worker="local")

    def wait(self, timeout: float) -> list[tuple[str, UnitResult]]:
        done, self._done = self._done, []
        if not done:
            time.sleep(timeout)  # only while waiting for another process's lock
        return done

    def forget(self, keys: list[str]) -> None:
        pass
