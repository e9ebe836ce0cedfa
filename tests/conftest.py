"""Shared fixtures: tiny synthetic logs (tens of pixels, a few chunks), generated once per session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

TINY = dict(frames=40, width=64, height=48)


@pytest.fixture(autouse=True, scope="session")
def _isolated_cache(tmp_path_factory):
    os.environ["XDG_CACHE_HOME"] = str(tmp_path_factory.mktemp("cache"))
    os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(scope="session")
def tiny_logs(tmp_path_factory):
    """scene name -> path of a tiny synthetic log (40 frames, 64x48: three chunks of 16 with overlap 4)."""
    from stages.synth.writer import synthesize

    root = tmp_path_factory.mktemp("logs")
    cache: dict[str, Path] = {}

    def get(scene: str = "kubric", seed: int = 1) -> Path:
        key = f"{scene}-{seed}"
        if key not in cache:
            path = root / f"{key}.mcap"
            synthesize(str(path), scene, seed=seed, **TINY)
            cache[key] = path
        return cache[key]

    return get
