"""``longdpm predictions export RUN_DIR OUT_DIR``: a run's predictions as one file per chunk
(docs/predictions.md), the input of ``--predictor precomputed`` on another machine.

- ``npz``: the decoded maps as float32 arrays, cameras from ``cameras.parquet`` (:func:`write_npz`, also the
  writer for producers outside longdpm).
- ``mcap``: predict's ``pointmaps.mcap`` copied byte for byte (maps as predict encoded them, compact or
  lossless; cameras in its per-frame FrameTransforms and calibrations).

Only committed predict units made from the run's committed chunking are exported, and only when they still
hold every map predict needs (``longdpm gc --keep results`` drops the overlap blocks). The folder is written
beside ``OUT_DIR`` and renamed into place: an export is complete or absent.
"""

from __future__ import annotations

import shutil
import uuid
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline.atomic import replace_dir
from pipeline.errors import ArtifactError, ConfigError
from pipeline.store import RunStore
from schemas.pairs import required_pairs
from stages.io.chunks import read_chunking
from stages.predictors.precomputed import FILE_RE, chunk_file_name, map_keys

ExportFormat = Literal["npz", "mcap"]


def write_npz(path: Path, frames: np.ndarray, log_time_ns: np.ndarray, T_chunk_cam: np.ndarray, K: np.ndarray,
              maps: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]) -> None:
    """One chunk's predictions as docs/predictions.md's npz: frames (S,) int64, log_time_ns (S,) int64,
    T_chunk_cam (S, 4, 4) float64, K (S, 3, 3) float64, and per (i, t) in ``maps`` points_i_t (H, W, 3) and
    confidence_i_t (H, W) float32. Writes ``path`` in place (callers stage it)."""
    arrays = {"frames": np.asarray(frames, np.int64), "log_time_ns": np.asarray(log_time_ns, np.int64),
              "T_chunk_cam": np.asarray(T_chunk_cam, np.float64), "K": np.asarray(K, np.float64)}
    for (i, t), (P, C) in maps.items():
        kp, kc = map_keys(i, t)
        arrays[kp], arrays[kc] = np.asarray(P, np.float32), np.asarray(C, np.float32)
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)  # uncompressed: float noise barely deflates; --format mcap is the small one


def _chunk_pairs(ranges: list[tuple[int, int]], k: int, track_every: int) -> list[tuple[int, int]]:
    return required_pairs(ranges[k], ranges[k - 1] if k > 0 else None,
                          ranges[k + 1] if k + 1 < len(ranges) else None, track_every)


def _check_out_dir(out: Path) -> None:
    """An export replaces a previous export wholesale (a stale extra chunk file would fail the chunk count), but
    never a folder holding anything else."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{out} exists and is not a folder; pass a new or empty folder as OUT_DIR")
    others = sorted(p.name for p in out.iterdir() if not FILE_RE.match(p.name)) if out.is_dir() else []
    if others:
        raise ConfigError(f"{out} holds files that are not chunk files ({', '.join(others[:3])}); pass a new or "
                          "empty folder as OUT_DIR (a previous export there is replaced)")


def export_predictions(run_dir: str | Path, out_dir: str | Path, fmt: ExportFormat = "npz") -> dict:
    """Write every chunk's predictions of ``run_dir`` into ``out_dir`` as ``chunk-{k:05d}.{fmt}``; returns
    {"chunks", "bytes", "format", "out_dir"}."""
    from stages.io.pointmaps import open_index, read_cameras, read_pointmaps

    store = RunStore(run_dir)
    store.read_run_info()  # a clear line when run_dir is not a run directory
    out = Path(out_dir)
    _check_out_dir(out)
    chunk = store.manifest("chunk", "video")
    if chunk is None:
        raise ArtifactError(f"{store.root} has no committed chunking; run `longdpm run LOG --out {store.root}` first")
    _times, _frames, ranges = read_chunking(store.output("chunk", "video", "frames.parquet"),
                                            store.output("chunk", "video", "chunks.parquet"))
    units = []
    for k in range(len(ranges)):
        unit = f"chunk-{k:05d}"
        m = store.manifest("predict", unit)
        if m is None:
            raise ArtifactError(f"{store.root}/predict/{unit} is missing or incomplete; run `longdpm run` on this "
                                "run directory until predict has finished every chunk, then export")
        if m.inputs.get("chunk/video") != chunk.fingerprint:
            raise ArtifactError(f"{store.root}/predict/{unit} was made from another chunking than the run's "
                                "committed one; rerun `longdpm run` on this run directory, then export")
        maps_path = store.output("predict", unit, "pointmaps.mcap")
        pairs = _chunk_pairs(ranges, k, int(m.params["track_every"]))
        with open(maps_path, "rb") as fh:
            stored = {(i, t) for kind, i, t, _lt, _n in open_index(fh, maps_path)[0] if kind == "points"}
        lacking = [p for p in pairs if p not in stored]
        if lacking:
            raise ArtifactError(f"{maps_path} lacks {len(lacking)} of its {len(pairs)} maps (P_{lacking[0][0]}"
                                f"({lacking[0][1]}), ...; `longdpm gc --keep results` drops the overlap blocks); "
                                "rerun `longdpm run` on this run directory to recompute them, then export")
        units.append((k, unit, maps_path, pairs))

    staged = out.parent / f".{out.name}.staging-{uuid.uuid4().hex[:8]}"
    staged.mkdir(parents=True)
    try:
        for k, unit, maps_path, pairs in units:
            dst = staged / chunk_file_name(k, fmt)
            if fmt == "mcap":
                shutil.copyfile(maps_path, dst)
                continue
            frames, log_time_ns, T_chunk_cam, K = read_cameras(store.output("predict", unit, "cameras.parquet"))
            write_npz(dst, frames, log_time_ns, T_chunk_cam, K, read_pointmaps(maps_path, set(pairs)))
        n_bytes = sum(p.stat().st_size for p in staged.iterdir())
        replace_dir(staged, out)
    finally:
        if staged.exists():
            shutil.rmtree(staged, ignore_errors=True)
    return {"chunks": len(units), "bytes": n_bytes, "format": fmt, "out_dir": str(out)}
