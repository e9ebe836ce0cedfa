"""Units as tasks: what one (stage, unit) needs to run anywhere, and the function a worker calls.

A :class:`UnitTask` carries paths and small values only (the run directory, the source spec, the stage's params),
never arrays: upstream outputs are read from the committed store by the unit itself. The same tasks run in this
process (``longdpm run``) or on Dask workers (``longdpm batch``).
"""

from __future__ import annotations

import os
import resource
import socket
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.errors import LongdpmError
from pipeline.params import Runtime, StageParams
from pipeline.plan import PlannedUnit
from pipeline.progress import Progress
from pipeline.stage import SourceSpec, StageContext, UnitRef
from pipeline.store import Manifest, RunStore


@dataclass(frozen=True)
class UnitTask:
    run_dir: str
    source: SourceSpec
    stage: str
    key: str
    index: int
    deps: tuple[str, ...]            # upstream units as "stage/key"
    fingerprint: str
    hash_input: dict
    params: StageParams
    runtime: Runtime
    resources: dict[str, int] = field(default_factory=dict)   # {"GPU": 1} for units that need a GPU

    @property
    def ref(self) -> str:
        return f"{self.stage}/{self.key}"

    @property
    def task_key(self) -> str:
        """The Dask key: durable and unique (the fingerprint names the video, the unit and everything upstream)."""
        return f"{self.stage}-{self.key}-{self.fingerprint[:16]}"


@dataclass
class UnitResult:
    stage: str
    key: str
    ok: bool
    error: str | None = None          # one line
    skipped: bool = False             # not run because an upstream unit failed
    seconds: float = 0.0
    cpu_seconds: float = 0.0          # CPU time of the process that ran it (all its threads) while it ran; units
                                      # run side by side in one process share their group's by wall time
    started_unix: float = 0.0
    finished_unix: float = 0.0
    worker: str = ""
    peak_rss_mb: float = 0.0          # of the process that ran it, when it finished

    @property
    def ref(self) -> str:
        return f"{self.stage}/{self.key}"


def make_task(run_dir: Path, source: SourceSpec, pu: PlannedUnit, params: StageParams, runtime: Runtime,
              resources: dict[str, int]) -> UnitTask:
    return UnitTask(run_dir=str(run_dir), source=source, stage=pu.stage.name, key=pu.key, index=pu.index,
                    deps=tuple(str(d) for d in pu.deps), fingerprint=pu.fingerprint, hash_input=pu.hash_input,
                    params=params, runtime=runtime, resources=resources)


def execute(task: UnitTask, progress: Progress | None = None) -> None:
    """Compute one unit and commit it atomically (outputs first, manifest last). Raises on failure."""
    from workflows.graph import BY_NAME

    stage = BY_NAME[task.stage]
    store = RunStore(task.run_dir)
    deps = [UnitRef(*d.split("/", 1)) for d in task.deps]
    with store.staging(stage.name, task.key) as staged:
        ctx = StageContext(store=store, source=task.source, unit=task.key, index=task.index, params=task.params,
                           runtime=task.runtime, out=staged, fingerprint=task.fingerprint, deps=deps,
                           progress=progress or Progress.disabled())
        extra = stage.run(ctx) or {}
        manifest = Manifest(stage=stage.name, unit=task.key, fingerprint=task.fingerprint, version=stage.version,
                            params=task.hash_input["params"], inputs=task.hash_input["inputs"],
                            source=task.source.identity, outputs=[a.filename for a in stage.outputs.values()],
                            extra=extra)
        store.commit(staged, manifest)


def worker_name() -> str:
    try:
        from distributed import get_worker

        return str(get_worker().name)
    except (ImportError, ValueError):
        return f"local:{socket.gethostname()}:{os.getpid()}"


def run_unit(task: UnitTask, *upstream: UnitResult) -> UnitResult:
    """The Dask task: run one unit unless an upstream unit failed; never raises for a unit's own failure.

    A user error (bad input, NaN prediction) becomes the result's one-line ``error`` so Dask does not retry a
    deterministic failure; an internal error also writes its traceback to ``RUN_DIR/logs/``. A lost worker is
    not an error here: the scheduler reruns the task elsewhere, and the atomic commit means a unit cut short left
    nothing but a staging folder."""
    failed = next((u for u in upstream if not u.ok), None)
    if failed is not None:
        return UnitResult(task.stage, task.key, ok=False, skipped=True, worker=worker_name(),
                          error=failed.error)
    started = time.time()
    t0, c0 = time.perf_counter(), time.process_time()
    error = None
    try:
        execute(task)
    except LongdpmError as e:
        error = str(e).splitlines()[0] if str(e) else type(e).__name__
    except Exception as e:  # noqa: BLE001 - keep the traceback beside the run, report one line
        log_dir = Path(task.run_dir) / "logs"
        log_dir.mkdir(parents=True, exist_ok=True)
        path = log_dir / f"crash-{task.stage}-{task.key}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.log"
        path.write_text(f"unit: {task.ref}\n\n{traceback.format_exc()}")
        error = f"internal error in {task.ref}: {e!r}; traceback in {path}"
    return UnitResult(task.stage, task.key, ok=error is None, error=error, seconds=time.perf_counter() - t0,
                      cpu_seconds=time.process_time() - c0,
                      started_unix=started, finished_unix=time.time(), worker=worker_name(),
                      peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)
