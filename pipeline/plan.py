"""Planning: enumerate units, compute fingerprints before anything runs, explain staleness.

A unit's fingerprint is sha256 of the canonical JSON of {stage, version, unit, params (hashed), source identity,
upstream fingerprints}. Upstream fingerprints are *computed*, not read from disk, so the whole plan is known
before execution and a change reaches exactly the dependent units.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

from pipeline.config import flatten
from pipeline.fingerprint import fingerprint
from pipeline.stage import SourceSpec, Stage, UnitRef
from pipeline.store import Manifest, RunStore

State = Literal["fresh", "stale", "missing"]


def unit_keys(kind: str, n_chunks: int) -> list[tuple[str, int]]:
    """(key, index) of every unit of a kind, for a video of ``n_chunks`` chunks."""
    if kind == "video":
        return [("video", 0)]
    if kind == "chunk":
        return [(f"chunk-{k:05d}", k) for k in range(n_chunks)]
    if kind == "pair":
        return [(f"pair-{k:05d}", k) for k in range(n_chunks - 1)]
    raise ValueError(kind)


def dependencies(kind: str, index: int, upstream: Stage, n_chunks: int) -> list[UnitRef]:
    """Which units of ``upstream`` a unit (kind, index) reads."""
    up = upstream.unit_kind
    if up == "video":
        return [UnitRef(upstream.name, "video")]
    if kind == "video":
        return [UnitRef(upstream.name, key) for key, _ in unit_keys(up, n_chunks)]
    if up == "chunk":
        ks = [index] if kind == "chunk" else [index, index + 1]
        return [UnitRef(upstream.name, f"chunk-{k:05d}") for k in ks]
    if up == "pair" and kind == "pair":
        return [UnitRef(upstream.name, f"pair-{index:05d}")]
    raise ValueError(f"a {kind} unit cannot depend on {up} units of {upstream.name}")


@dataclass
class PlannedUnit:
    stage: Stage
    key: str
    index: int
    deps: list[UnitRef]
    fingerprint: str
    hash_input: dict[str, Any]
    state: State = "missing"
    cause: str = ""

    @property
    def ref(self) -> UnitRef:
        return UnitRef(self.stage.name, self.key)


@dataclass
class Plan:
    units: list[PlannedUnit] = field(default_factory=list)

    def by_stage(self, name: str) -> list[PlannedUnit]:
        return [u for u in self.units if u.stage.name == name]


def plan_stage(stage: Stage, params_hashed: dict[str, Any], source: SourceSpec, n_chunks: int,
               fingerprints: dict[UnitRef, str], stages: dict[str, Stage], store: RunStore) -> list[PlannedUnit]:
    """Plan every unit of one stage; ``fingerprints`` must hold every upstream unit already."""
    out = []
    for key, index in unit_keys(stage.unit_kind, n_chunks):
        deps = [d for up in stage.upstream for d in dependencies(stage.unit_kind, index, stages[up], n_chunks)]
        hash_input = {"stage": stage.name, "version": stage.version, "unit": key, "params": params_hashed,
                      "source": source.identity, "inputs": {str(d): fingerprints[d] for d in deps}}
        pu = PlannedUnit(stage, key, index, deps, fingerprint(hash_input), hash_input)
        pu.state, pu.cause = assess(store.manifest(stage.name, key), pu, stage.name)
        fingerprints[pu.ref] = pu.fingerprint
        out.append(pu)
    return out


def assess(m: Manifest | None, pu: PlannedUnit, section: str) -> tuple[State, str]:
    """Fresh, stale or missing, with the first cause a user would want to read."""
    if m is None:
        return "missing", "not computed yet"
    if m.fingerprint == pu.fingerprint:
        return "fresh", ""
    if m.version != pu.stage.version:
        return "stale", f"code version {m.version} -> {pu.stage.version}"
    if m.source.get("sha256") != pu.hash_input["source"]["sha256"]:
        return "stale", "source log content changed"
    if m.source != pu.hash_input["source"]:
        return "stale", "source topic selection changed"
    old, new = flatten(m.params), flatten(pu.hash_input["params"])
    changed = [f"{section}.{k} {old.get(k, '<unset>')} -> {new.get(k, '<unset>')}"
               for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]
    if changed:
        return "stale", "param " + ", ".join(changed)
    changed_inputs = sorted(k for k, v in pu.hash_input["inputs"].items() if m.inputs.get(k) != v)
    if changed_inputs:
        ups = sorted({k.split("/")[0] for k in changed_inputs})
        return "stale", f"upstream {', '.join(ups)} changed"
    return "stale", "fingerprint changed"
