"""The layering the README states: pipeline/ is the core, below stages/ and workflows/, and never imports torch."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_pipeline_imports_neither_stages_workflows_nor_torch():
    modules = sorted(f"pipeline.{p.stem}" for p in (ROOT / "pipeline").glob("*.py") if p.stem != "__init__")
    code = (f"import sys, importlib; [importlib.import_module(m) for m in {modules!r}]; "
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('stages', 'workflows', 'torch')); "
            "assert not bad, bad")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_geometry_does_no_io():
    """stages/geometry/ is pure compute: no reading or writing of artifacts."""
    io_modules = ("mcap", "pyarrow", "stages.io", "pipeline.store", "pipeline.atomic")
    offenders = []
    for path in sorted((ROOT / "stages" / "geometry").glob("*.py")):
        for line in path.read_text().splitlines():
            s = line.strip()
            if (s.startswith("import ") or s.startswith("from ")) and any(
                    s.split()[1] == m or s.split()[1].startswith(m + ".") for m in io_modules):
                offenders.append(f"{path.name}: {s}")
    assert not offenders, offenders
