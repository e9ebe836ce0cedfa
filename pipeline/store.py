"""The run directory: one folder per (stage, unit), committed atomically, manifest written last.

Layout::

    RUN_DIR/run.json                       source path and resolved config of the latest run
    RUN_DIR/<stage>/<unit>/manifest.json   commit marker: fingerprint, params, inputs, outputs
    RUN_DIR/<stage>/<unit>/<outputs>       Parquet tables and MCAP files
    RUN_DIR/.staging/                      units being written; never read as results
    RUN_DIR/logs/                          tracebacks of internal failures

A unit is complete iff its manifest exists, parses, and says ``status: ok``. The manifest is written into the
staging folder after every output file is closed, and the folder is renamed into place, so a crash at any point
leaves either the previous complete unit or nothing.
"""

from __future__ import annotations

import json
import shutil
import time
import uuid
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

from pipeline.atomic import replace_dir, write_text_atomic
from pipeline.errors import ArtifactError

MANIFEST = "manifest.json"
MANIFEST_SCHEMA_VERSION = 1


@dataclass
class Manifest:
    stage: str
    unit: str
    fingerprint: str
    version: str
    params: dict[str, Any]
    inputs: dict[str, str]
    source: dict[str, Any]
    outputs: list[str] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)
    status: str = "ok"
    created_unix: float = 0.0
    schema_version: int = MANIFEST_SCHEMA_VERSION

    def to_json(self) -> str:
        return json.dumps(self.__dict__, indent=2, sort_keys=True)

    @classmethod
    def from_path(cls, path: Path) -> "Manifest | None":
        try:
            data = json.loads(path.read_text())
            return cls(**data)
        except (OSError, ValueError, TypeError):
            return None


class RunStore:
    """Committed units of one run directory."""

    def __init__(self, run_dir: str | Path):
        self.root = Path(run_dir)

    def unit_dir(self, stage: str, unit: str) -> Path:
        return self.root / stage / unit

    def manifest(self, stage: str, unit: str) -> Manifest | None:
        """The committed manifest of a unit, or None when the unit is missing or incomplete."""
        m = Manifest.from_path(self.unit_dir(stage, unit) / MANIFEST)
        return m if m is not None and m.status == "ok" else None

    def output(self, stage: str, unit: str, name: str) -> Path:
        """Path of a committed output file; a clear error if the unit is not complete."""
        m = self.manifest(stage, unit)
        if m is None:
            raise ArtifactError(f"{stage}/{unit} in {self.root} is missing or incomplete; run `longdpm run` first")
        path = self.unit_dir(stage, unit) / name
        if name not in m.outputs or not path.exists():
            raise ArtifactError(f"{path} is not an output of the committed {stage}/{unit}; rerun `longdpm run`")
        return path

    @contextmanager
    def staging(self, stage: str, unit: str) -> Iterator[Path]:
        """A fresh staging folder; the caller writes outputs there, then :meth:`commit` moves it into place.

        On any exception the staging folder is deleted, and the committed unit (if any) is left untouched.
        """
        staged = self.root / ".staging" / f"{stage}-{unit}-{uuid.uuid4().hex[:10]}"
        staged.mkdir(parents=True)
        try:
            yield staged
        finally:
            if staged.exists():
                shutil.rmtree(staged, ignore_errors=True)

    def commit(self, staged: Path, manifest: Manifest) -> None:
        """Write the manifest last, then rename the staged folder into place."""
        missing = [o for o in manifest.outputs if not (staged / o).exists()]
        if missing:
            raise ArtifactError(f"{manifest.stage}/{manifest.unit} did not write its declared outputs {missing}")
        manifest.created_unix = time.time()
        write_text_atomic(staged / MANIFEST, manifest.to_json())
        replace_dir(staged, self.unit_dir(manifest.stage, manifest.unit))

    def clean_staging(self) -> None:
        """Remove leftovers of crashed writes (they were never committed)."""
        shutil.rmtree(self.root / ".staging", ignore_errors=True)
        for trash in self.root.glob("*/.trash-*"):
            shutil.rmtree(trash, ignore_errors=True)

    def write_run_info(self, info: dict[str, Any]) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        write_text_atomic(self.root / "run.json", json.dumps(info, indent=2, sort_keys=True))

    def read_run_info(self) -> dict[str, Any]:
        path = self.root / "run.json"
        if not path.exists():
            raise ArtifactError(f"{self.root} is not a longdpm run directory (no run.json); "
                                f"create one with `longdpm run INPUT.mcap --out {self.root}`")
        return json.loads(path.read_text())

