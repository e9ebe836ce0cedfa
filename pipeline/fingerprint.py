"""Canonical JSON and sha256 fingerprints; the source-log content hash, cached by (path, size, mtime)."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

from pipeline.atomic import write_text_atomic


def canonical_json(obj: Any) -> str:
    """JSON with sorted keys, no whitespace, and floats in repr form: equal values give equal strings."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False)


def fingerprint(obj: Any) -> str:
    """sha256 hex digest of the canonical JSON of ``obj``."""
    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()


def _cache_path() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "longdpm" / "source-hashes.json"


def file_sha256(path: str | Path, *, use_cache: bool = True) -> str:
    """Content hash of a file; reused while its (resolved path, size, mtime_ns) are unchanged."""
    p = Path(path).resolve()
    st = p.stat()
    key = f"{p}|{st.st_size}|{st.st_mtime_ns}"
    cache_file = _cache_path()
    cache: dict[str, str] = {}
    if use_cache and cache_file.exists():
        try:
            cache = json.loads(cache_file.read_text())
        except (OSError, ValueError):
            cache = {}  # a damaged cache only costs a rehash
        if key in cache:
            return cache[key]
    h = hashlib.sha256()
    with open(p, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 22), b""):
            h.update(block)
    digest = h.hexdigest()
    if use_cache:
        stale = [k for k in cache if k.split("|", 1)[0] == str(p)]
        for k in stale:
            del cache[k]
        cache[key] = digest
        cache_file.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(cache_file, json.dumps(cache, indent=0, sort_keys=True))
    return digest
