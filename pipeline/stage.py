"""The stage contract: what every stage declares, and the context it runs in.

A stage is a thin wrapper: it reads its inputs from committed upstream units, calls pure compute functions in
``stages/``, writes its outputs into the staging folder it is given, and returns extra manifest info.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal

from pipeline.params import Runtime, StageParams
from pipeline.progress import Progress
from pipeline.store import RunStore

UnitKind = Literal["video", "chunk", "pair"]


@dataclass(frozen=True)
class ArtifactSpec:
    """A named output file of a stage unit."""

    filename: str
    kind: Literal["parquet", "mcap", "json"]
    description: str


@dataclass(frozen=True)
class Resources:
    """What one unit needs; ``longdpm batch`` submits a unit with gpu > 0 to workers declaring ``GPU`` only."""

    cpu: int = 1
    gpu: int = 0


@dataclass(frozen=True)
class SourceSpec:
    """The input log as every stage sees it. ``identity`` enters every fingerprint."""

    path: str
    sha256: str
    image_topic: str
    depth_topic: str | None
    calibration_topic: str | None

    @property
    def identity(self) -> dict[str, Any]:
        return {"sha256": self.sha256, "image_topic": self.image_topic, "depth_topic": self.depth_topic,
                "calibration_topic": self.calibration_topic}


@dataclass(frozen=True)
class UnitRef:
    stage: str
    key: str

    def __str__(self) -> str:
        return f"{self.stage}/{self.key}"


@dataclass
class StageContext:
    """Everything a unit's ``run`` may touch."""

    store: RunStore
    source: SourceSpec
    unit: str
    index: int                     # chunk k for chunk units, k for pair (k, k+1), 0 for video units
    params: StageParams
    runtime: Runtime
    out: Path                      # staging folder: write outputs here
    fingerprint: str
    deps: list[UnitRef] = field(default_factory=list)
    progress: Progress = field(default_factory=Progress.disabled)

    def input(self, stage: str, unit: str, filename: str) -> Path:
        """A committed upstream output file."""
        return self.store.output(stage, unit, filename)

    def provenance(self, stage: str) -> dict[str, Any]:
        """Metadata every MCAP we write carries (Foxglove shows it)."""
        return {"stage": stage, "unit": self.unit, "fingerprint": self.fingerprint,
                "params": self.params.hashed(), "source_sha256": self.source.sha256,
                "source_path": self.source.path, "inputs": [str(d) for d in self.deps]}


class Stage:
    """Base class. Subclasses set the class attributes and implement :meth:`run`."""

    name: ClassVar[str]
    version: ClassVar[str]
    Params: ClassVar[type[StageParams]]
    upstream: ClassVar[tuple[str, ...]] = ()
    unit_kind: ClassVar[UnitKind] = "video"
    outputs: ClassVar[dict[str, ArtifactSpec]] = {}
    resources: ClassVar[Resources] = Resources()
    concurrent_units: ClassVar[bool] = False
    """Its units are independent CPU work that leaves a core idle part of the time: the in-process executor runs
    several at once (Dask workers run units side by side anyway)."""

    def resources_for(self, params: StageParams, runtime: Runtime) -> Resources:
        """What one unit needs with these params (a predictor on CUDA needs a GPU; the rest is CPU work)."""
        return self.resources

    def run(self, ctx: StageContext) -> dict[str, Any]:
        """Compute one unit; write every declared output into ``ctx.out``; return extra manifest info."""
        raise NotImplementedError
