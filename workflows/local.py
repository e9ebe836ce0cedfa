"""The local runner: plan every unit, execute the stale and missing ones in order, report what happened."""

from __future__ import annotations

import resource
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from pipeline import config as config_mod
from pipeline.errors import ConfigError, InputError
from pipeline.fingerprint import file_sha256
from pipeline.params import Runtime, SourceParams, StageParams
from pipeline.plan import PlannedUnit, plan_stage
from pipeline.progress import Progress
from pipeline.stage import SourceSpec, StageContext, UnitRef
from pipeline.store import Manifest, RunStore
from workflows.graph import BY_NAME, STAGES, sections


@dataclass
class RunSetup:
    store: RunStore
    source: SourceSpec
    params: dict[str, StageParams]


def resolve_source(path: str | Path, sel: SourceParams) -> SourceSpec:
    """Validate the log, detect its topics and hash its content (cached by path, size and mtime)."""
    from stages.io.source_log import SourceLog

    p = Path(path)
    if not p.exists():
        raise InputError(f"input log {p} does not exist; pass the path of an .mcap file")
    if p.is_dir():
        raise InputError(f"input {p} is a directory; pass an .mcap file (import folders with `longdpm import`)")
    log = SourceLog(p, sel.image_topic, sel.depth_topic, sel.calibration_topic)
    s = log.selection
    return SourceSpec(path=str(p.resolve()), sha256=file_sha256(p), image_topic=s.image_topic,
                      depth_topic=s.depth_topic, calibration_topic=s.calibration_topic)


def setup(source_path: str | Path, run_dir: str | Path, config_file: str | None = None,
          overrides: list[str] | None = None) -> RunSetup:
    params = config_mod.resolve(sections(), config_file, overrides)
    source = resolve_source(source_path, params["source"])
    check_predictor_inputs(params["predict"], source)
    return RunSetup(RunStore(run_dir), source, params)


def check_predictor_inputs(predict: StageParams, source: SourceSpec) -> None:
    """Refuse before any work when the chosen predictor cannot run on this log."""
    from stages.predict import predictor_requirements

    problem = predictor_requirements(predict, source)
    if problem:
        raise ConfigError(problem)


def setup_from_run_dir(run_dir: str | Path) -> RunSetup:
    """Re-create the setup of the latest run in ``run_dir`` (for status, eval, export)."""
    store = RunStore(run_dir)
    info = store.read_run_info()
    params = config_mod.resolve(sections(), None, None)
    params = {name: type(params[name])(**info["config"].get(name, {})) for name in params}
    return RunSetup(store, resolve_source(info["source"], params["source"]), params)


def n_chunks(store: RunStore) -> int | None:
    m = store.manifest("chunk", "video")
    return None if m is None else int(m.extra["n_chunks"])


def plan_all(rs: RunSetup, n: int | None) -> dict[str, list[PlannedUnit]]:
    """Plan every stage whose units can be enumerated (downstream of chunk needs the chunk count)."""
    fps: dict[UnitRef, str] = {}
    out: dict[str, list[PlannedUnit]] = {}
    for stage in STAGES:
        if stage.name != "chunk" and n is None:
            break
        out[stage.name] = plan_stage(stage, rs.params[stage.name].hashed(), rs.source, n or 0, fps, BY_NAME,
                                     rs.store)
    return out


def execute_unit(rs: RunSetup, pu: PlannedUnit, runtime: Runtime, progress: Progress) -> None:
    stage = pu.stage
    params = rs.params[stage.name]
    with rs.store.staging(stage.name, pu.key) as staged:
        ctx = StageContext(store=rs.store, source=rs.source, unit=pu.key, index=pu.index, params=params,
                           runtime=runtime, out=staged, fingerprint=pu.fingerprint, deps=pu.deps, progress=progress)
        extra = stage.run(ctx) or {}
        manifest = Manifest(stage=stage.name, unit=pu.key, fingerprint=pu.fingerprint, version=stage.version,
                            params=pu.hash_input["params"], inputs=pu.hash_input["inputs"],
                            source=rs.source.identity, outputs=[a.filename for a in stage.outputs.values()],
                            extra=extra)
        rs.store.commit(staged, manifest)


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run(rs: RunSetup, runtime: Runtime = Runtime(), echo: Callable[[str], None] = print) -> dict[str, Any]:
    """Execute what is stale or missing; returns the summary (see the CLI's --summary-json)."""
    store = rs.store
    store.root.mkdir(parents=True, exist_ok=True)
    store.clean_staging()
    store.write_run_info({"source": rs.source.path, "source_sha256": rs.source.sha256,
                          "topics": rs.source.identity,
                          "config": {k: v.model_dump(mode="json") for k, v in rs.params.items()}})
    progress = Progress.from_setting(runtime.progress)
    summary: dict[str, Any] = {"stages": {}}
    fps: dict[UnitRef, str] = {}
    n: int | None = None
    for stage in STAGES:
        t0 = time.perf_counter()
        planned = plan_stage(stage, rs.params[stage.name].hashed(), rs.source, n or 0, fps, BY_NAME, store)
        todo = [u for u in planned if u.state != "fresh"]
        causes = sorted({f"{u.state} ({u.cause})" for u in todo})
        # Many units: one bar over them. A single unit gets the bar to report its own inner progress.
        per_unit = len(todo) > 1
        if per_unit:
            progress.start(stage.name, len(todo))
        for u in todo:
            execute_unit(rs, u, runtime, Progress.disabled() if per_unit else progress)
            if per_unit:
                progress.advance()
        if per_unit:
            progress.finish()
        seconds = time.perf_counter() - t0
        outputs = [str(store.unit_dir(stage.name, u.key) / a.filename) for u in planned
                   for a in stage.outputs.values()]
        summary["stages"][stage.name] = {"executed": len(todo), "cached": len(planned) - len(todo),
                                         "seconds": round(seconds, 3), "outputs": outputs,
                                         "causes": causes}
        state = "; ".join(causes) if todo else "fresh"
        echo(f"{stage.name}: {state}: executed {len(todo)}, cached {len(planned) - len(todo)} "
             f"unit(s) in {seconds:.2f} s")
        if stage.name == "chunk":
            n = n_chunks(store)
    summary["peak_rss_mb"] = round(peak_rss_mb(), 1)
    summary["run_dir"] = str(store.root)
    return summary
