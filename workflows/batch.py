"""``longdpm batch``: many logs, one store, one Dask graph at unit granularity.

Store layout::

    STORE/videos/<slug>-<sha12>/     one run directory per video content (sha256 of the log; the slug is the
                                     file name when first seen, so a renamed log finds its artifacts again)
    STORE/reports/batch-<UTC>.json|md|png

Each video is planned by the same driver as ``longdpm run`` and its stale units are submitted as Dask tasks:
predict per chunk, register and associate per adjacent pair, fuse per video. A video's lock is held by this
process from planning until its last unit finished, so concurrent batches (or a ``run``) never write the same
units; the later one waits, then finds them fresh.
"""

from __future__ import annotations

import glob
import json
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from pipeline import config as config_mod
from pipeline.errors import InputError, LongdpmError, first_line
from pipeline.params import Runtime
from workflows.driver import VideoJob, drive
from workflows.graph import STAGES, sections
from workflows.local import setup_source
from workflows.units import UnitResult

VIDEOS = "videos"
REPORTS = "reports"


def discover(inputs: list[str]) -> list[str]:
    """Files as given, directories searched recursively for ``*.mcap``, globs expanded; order kept, no repeats."""
    found: list[str] = []
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            hits = sorted(str(x) for x in p.rglob("*.mcap") if x.is_file())
        elif p.exists() or not glob.has_magic(item):
            hits = [item]                               # a missing file fails as its own video
        else:
            hits = sorted(glob.glob(item, recursive=True))
        found.extend(h for h in hits if h not in found)
    if not found:
        raise InputError(f"no .mcap logs found in {' '.join(inputs)}; pass log files, directories or globs")
    return found


def slug(path: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "-", Path(path).stem).strip("-.")[:48] or "video"


def video_dir(store: Path, path: str, sha256: str) -> Path:
    """The run directory of a log's content: an existing one for that content wins over a new slug."""
    existing = sorted((store / VIDEOS).glob(f"*-{sha256[:12]}"))
    return existing[0] if existing else store / VIDEOS / f"{slug(path)}-{sha256[:12]}"


def setup_jobs(paths: list[str], store: Path, params: dict, runtime: Runtime,
               until: str | None = None) -> list[VideoJob]:
    """One job per input (up to stage ``until``); a log that cannot be read fails its own job with one line, and
    nothing else."""
    jobs = []
    for path in paths:
        job = VideoJob(name=path, runtime=runtime, until=until)
        try:
            job.rs = setup_source(path, params, lambda source: video_dir(store, path, source.sha256))
        except LongdpmError as e:
            job.error = str(e).splitlines()[0]
        jobs.append(job)
    return jobs


class BatchProgress:
    """Counts over the whole batch: a bar on a terminal, else a plain line every ``every_s`` seconds and whenever
    a video finishes (for cron and log files)."""

    def __init__(self, mode: str, jobs: list[VideoJob], stream=None, every_s: float = 10.0):
        self.stream = stream or sys.stdout
        tty = self.stream.isatty()
        self.mode = "off" if mode == "off" else ("bar" if (tty and mode != "lines") else "lines")
        self.jobs, self.every_s = jobs, every_s
        self.t0 = time.perf_counter()
        self._last = 0.0

    def counts(self) -> dict[str, int]:
        done = sum(1 for j in self.jobs for r in j.results.values() if not r.skipped)
        total = sum(j.units_total for j in self.jobs)
        return {"done": done, "total": total, "videos_done": sum(j.state == "done" for j in self.jobs),
                "videos": len(self.jobs), "failed": sum(j.state == "done" and j.status == "failed" for j in self.jobs)}

    def line(self) -> str:
        c = self.counts()
        elapsed = time.perf_counter() - self.t0
        left = c["total"] - c["done"]
        planned = all(len(j.planned) == len(j.stages) or j.state == "done" for j in self.jobs)
        eta = ("ETA 0 s" if left == 0 else f"ETA {elapsed / c['done'] * left:.0f} s" + ("" if planned else "+")) \
            if c["done"] else "ETA ?"
        return (f"batch: {c['done']}/{c['total']} units run, {c['videos_done']}/{c['videos']} videos done "
                f"({c['failed']} failed), {elapsed:.0f} s elapsed, {eta}")

    def update(self, force: bool = False) -> None:
        if self.mode == "off":
            return
        now = time.perf_counter()
        if self.mode == "bar":
            # counts() walks every result of the batch: redraw at most 5 times a second, not once per unit
            if not force and now - self._last < 0.2:
                return
            self._last = now
            c = self.counts()
            frac = c["done"] / c["total"] if c["total"] else 0.0
            self.stream.write(f"\r[{'#' * int(30 * frac):<30}] {self.line()}   ")
        elif force or now - self._last >= self.every_s:
            self.stream.write(self.line() + "\n")
            self._last = now
        self.stream.flush()

    def close(self) -> None:
        if self.mode == "bar":
            self.stream.write("\n")
            self.stream.flush()


def evaluate_video(run_dir: str) -> dict[str, Any] | None:
    """Metrics of a finished video when its log has ground truth, cached beside it per fuse fingerprint."""
    from pipeline.atomic import write_text_atomic
    from pipeline.store import RunStore
    from stages.io.ground_truth import has_ground_truth
    from workflows.evaluate import evaluate_run

    store = RunStore(run_dir)
    source = store.read_run_info()["source"]
    fuse = store.manifest("fuse", "video")
    if fuse is None or not has_ground_truth(source):
        return None
    cache = Path(run_dir) / "eval" / "batch.json"
    try:
        cached = json.loads(cache.read_text())
        if cached["fuse_fingerprint"] == fuse.fingerprint:
            return cached["metrics"]
    except (OSError, ValueError, KeyError):
        pass
    metrics = {k: v for k, v in evaluate_run(run_dir, tracking=True, two_view=False).items()
               if isinstance(v, (int, float))}
    write_text_atomic(cache, json.dumps({"fuse_fingerprint": fuse.fingerprint, "metrics": metrics}, indent=2))
    return metrics


@dataclass
class BatchOptions:
    store: Path
    workers: int | None = None
    gpu_workers: int | None = None
    scheduler: str | None = None
    config: str | None = None
    overrides: tuple[str, ...] = ()
    device: str = "cpu"
    progress: str = "auto"
    dashboard: bool = False
    evaluate: bool = True
    max_active: int | None = None     # videos in flight at once (default: 2 per worker, at least 4)
    keep: str = "all"                 # keep policy applied to each ok video afterwards (workflows.gc)
    until: str | None = None          # the last stage to run (None: every stage; metrics need fuse)


def needs_gpu(jobs: list[VideoJob], runtime: Runtime) -> bool:
    return any(s.resources_for(j.rs.params[s.name], runtime).gpu for j in jobs if j.rs is not None for s in STAGES)


def run_batch(inputs: list[str], opts: BatchOptions, echo: Callable[[str], None] = print) -> dict[str, Any]:
    """Process every input; returns the summary (also written to the store's reports)."""
    from workflows import dask_exec
    from workflows.batch_report import write_reports

    t_start = time.time()
    params = config_mod.resolve(sections(), opts.config, list(opts.overrides))   # bad params: nothing runs
    runtime = Runtime(device=opts.device, progress="off")
    paths = discover(inputs)
    store = opts.store
    store.mkdir(parents=True, exist_ok=True)
    jobs = setup_jobs(paths, store, params, runtime, opts.until)
    gpu_workers = opts.gpu_workers
    if gpu_workers is None and not opts.scheduler and not needs_gpu(jobs, runtime):
        gpu_workers = 0           # no unit needs one: every local worker takes CPU units
    client, cluster = dask_exec.connect(opts.scheduler, opts.workers, gpu_workers, opts.dashboard)
    metrics: dict[str, Any] = {}
    try:
        if opts.dashboard or opts.scheduler:
            link = client.dashboard_link if "dashboard" in client.scheduler_info().get("services", {}) else None
            if link:
                echo(f"Dask dashboard: {link}")
        executor = dask_exec.DaskExecutor(client)
        echo(f"batch: {len(jobs)} video(s) on {executor.n_workers} Dask worker(s) "
             f"({'GPU worker present' if executor.has_gpu else 'no GPU worker'}); store {store}")
        progress = BatchProgress(opts.progress, jobs)
        eval_futures: dict[str, Any] = {}

        def done(job: VideoJob) -> None:
            if opts.evaluate and job.status == "ok" and opts.until in (None, "fuse"):
                eval_futures[job.name] = client.submit(evaluate_video, str(job.rs.store.root), pure=False,
                                                       resources={"CPU": 1} if executor.cpu_resource else None)
            progress.update(force=True)

        max_active = opts.max_active or max(4, 2 * executor.n_workers)
        drive(jobs, executor, on_result=lambda j, r: progress.update(), on_done=done, max_active=max_active,
              on_wait=lambda j, holder: echo(f"waiting: {j.rs.store.root} is in use by {holder}"))
        progress.close()
        for name, fut in eval_futures.items():
            try:
                metrics[name] = fut.result()
            except Exception as e:  # noqa: BLE001 - a failed evaluation never fails the video
                metrics[name] = {"error": first_line(e)}
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    summary = batch_summary(jobs, metrics, time.time() - t_start)
    if opts.keep != "all":  # once the evaluations, which read the run directories, are done
        from workflows.gc import gc

        for job in jobs:
            if job.status == "ok":
                v = summary["videos"][job.name]
                try:
                    v["bytes_freed"] = gc(job.rs.store.root, opts.keep)["bytes_freed"]
                except LongdpmError as e:  # the video's results are complete; only the clean-up failed
                    v["gc_error"] = str(e).splitlines()[0]
    summary["reports"] = write_reports(store, summary, t_start)
    return summary


def batch_summary(jobs: list[VideoJob], metrics: dict[str, Any], wall_s: float) -> dict[str, Any]:
    videos: dict[str, Any] = {}
    workers: dict[str, float] = {}
    for job in jobs:
        stages = job.summary() if job.rs is not None else {}
        videos[job.name] = {"status": job.status, "error": job.error,
                            "video_id": job.rs.store.root.name if job.rs else None,
                            "run_dir": str(job.rs.store.root) if job.rs else None,
                            "stages": stages, "seconds": round(job.finished - job.started, 3) if job.started else 0.0,
                            "metrics": metrics.get(job.name)}
        for r in job.results.values():
            if r.worker:
                workers[r.worker] = max(workers.get(r.worker, 0.0), round(r.peak_rss_mb, 1))
    return {"videos": videos,
            "executed": sum(s["executed"] for v in videos.values() for s in v["stages"].values()),
            "cached": sum(s["cached"] for v in videos.values() for s in v["stages"].values()),
            "failed": sorted(k for k, v in videos.items() if v["status"] == "failed"),
            "wall_seconds": round(wall_s, 3), "worker_peak_rss_mb": workers,
            "units": [unit_record(job.name, r) for job in jobs for r in job.results.values()]}


def unit_record(video: str, r: UnitResult) -> dict[str, Any]:
    return {"video": video, "unit": r.ref, "ok": r.ok, "skipped": r.skipped, "worker": r.worker,
            "seconds": round(r.seconds, 4), "cpu_seconds": round(r.cpu_seconds, 4), "started_unix": r.started_unix,
            "finished_unix": r.finished_unix}
