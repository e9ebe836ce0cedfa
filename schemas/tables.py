"""Parquet table schemas. Every table carries ``longdpm.schema`` and ``longdpm.schema_version`` metadata.

Pose-like columns: ``translation`` (3 float64) and ``quat_xyzw`` (4 float64) of the transform named in the
table's ``longdpm.convention`` metadata (e.g. ``T_world_cam``: camera-to-world, OpenCV optical camera).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.errors import ArtifactError

SCHEMA_VERSION = "1"

_vec3 = pa.list_(pa.float64(), 3)
_quat = pa.list_(pa.float64(), 4)
_mat3 = pa.list_(pa.float64(), 9)

SCHEMAS: dict[str, tuple[pa.Schema, str]] = {
    "frames": (pa.schema([("frame", pa.int32()), ("log_time_ns", pa.int64())]), "frame index -> log time"),
    "chunks": (pa.schema([("chunk", pa.int32()), ("start_frame", pa.int32()), ("end_frame", pa.int32()),
                          ("start_log_time_ns", pa.int64()), ("end_log_time_ns", pa.int64())]),
               "inclusive frame ranges"),
    "cameras": (pa.schema([("frame", pa.int32()), ("log_time_ns", pa.int64()), ("translation", _vec3),
                           ("quat_xyzw", _quat), ("rotation", _mat3), ("K", _mat3)]),
                "T_chunk_cam (rotation row-major, exact: a quaternion round trip is not), K row-major pixels"),
    "pair_transforms": (pa.schema([
        ("pair", pa.int32()), ("chunk_a", pa.int32()), ("chunk_b", pa.int32()), ("method", pa.string()),
        ("fallback_level", pa.int8()), ("fallback_reason", pa.string()), ("scale", pa.float64()),
        ("quat_xyzw", _quat), ("translation", _vec3), ("overlap_frames", pa.int32()),
        ("n_anchors", pa.int64()), ("n_supports", pa.int64()), ("residual_before", pa.float64()),
        ("residual_after", pa.float64()), ("inlier_ratio", pa.float64())]),
        "S_a_b: similarity mapping chunk b's frame into chunk a's (p_a = s R p_b + t)"),
    "matches": (pa.schema([("pair", pa.int32()), ("track_a", pa.int64()), ("track_b", pa.int64()),
                           ("pixel_a", pa.int64()), ("pixel_b", pa.int64()), ("region_a", pa.int32()),
                           ("cost", pa.float64()), ("traj_rel", pa.float64()), ("dir_deg", pa.float64())]),
                "local track ids are chunk * 2^32 + pixel (row-major) of the chunk's reference frame"),
    "seeds": (pa.schema([("pair", pa.int32()), ("side", pa.int8()), ("chunk", pa.int32()), ("pixel", pa.int64()),
                         ("region", pa.int32()), ("grid_stride", pa.int32()), ("track", pa.bool_())]),
              "candidate tracklets of a pair: side 0 = chunk a, 1 = chunk b; pixel of the chunk's reference frame; "
              "grid_stride: the seed grid's stride in pixels (at most); track: fuse keeps the seed as a track "
              "fragment (a dense side of candidates only on its own seed grid or where matched)"),
    "refinement": (pa.schema([
        ("pair", pa.int32()), ("register_fallback_level", pa.int8()), ("register_fallback_reason", pa.string()),
        ("refine", pa.string()), ("used", pa.bool_()), ("reason", pa.string()), ("n_matches", pa.int64()),
        ("n_regions", pa.int64()), ("heldout_static", pa.float64()), ("heldout_refined", pa.float64()),
        ("scale", pa.float64()), ("quat_xyzw", _quat), ("translation", _vec3)]),
        "S_a_b fuse chains: the trajectory-refined one when used, else register's (p_a = s R p_b + t)"),
    "tracks": (pa.schema([("track_id", pa.int64()), ("frame", pa.int32()), ("log_time_ns", pa.int64()),
                          ("xyz_world", _vec3), ("confidence", pa.float32()), ("chunk", pa.int32()),
                          ("dynamic", pa.bool_())]),
               "global 3D trajectories, sorted by track_id then frame; track_id = smallest local id of the chain"),
    "poses": (pa.schema([("frame", pa.int32()), ("log_time_ns", pa.int64()), ("chunk", pa.int32()),
                         ("translation", _vec3), ("quat_xyzw", _quat)]), "T_world_cam"),
    "chunk_to_world": (pa.schema([("chunk", pa.int32()), ("scale", pa.float64()), ("quat_xyzw", _quat),
                                  ("translation", _vec3)]), "S_world_chunk (p_world = s R p_chunk + t)"),
}


# numpy <-> Arrow through buffers, not pa.array / Array.to_numpy: pyarrow imports pandas on their first call, 0.4-0.5
# s of every process (a single-stage rerun, each Dask worker) that reads or writes a table
_NUMERIC = {pa.int8(): np.int8, pa.int32(): np.int32, pa.int64(): np.int64, pa.float32(): np.float32,
            pa.float64(): np.float64}


def _to_arrow(values: Any, type_: pa.DataType) -> pa.Array:
    """A 1-D sequence as an Arrow array of ``type_`` without nulls; integers must fit exactly (as in pa.array)."""
    if pa.types.is_string(type_):
        data = [v.encode() for v in values]  # str only: a None or a number is a bug in the caller
        offsets = np.zeros(len(data) + 1, np.int32)
        np.cumsum([len(b) for b in data], out=offsets[1:])
        return pa.Array.from_buffers(type_, len(data), [None, pa.py_buffer(offsets), pa.py_buffer(b"".join(data))])
    v = np.asarray(values).reshape(-1)
    if pa.types.is_boolean(type_):
        if v.dtype != bool:
            raise TypeError(f"a bool column needs bool values, got {v.dtype}")
        return pa.Array.from_buffers(type_, len(v), [None, pa.py_buffer(np.packbits(v, bitorder="little"))])
    out = np.ascontiguousarray(v, dtype=_NUMERIC[type_])
    if pa.types.is_integer(type_) and v.size and not np.array_equal(out, v):
        raise ValueError(f"values do not fit {type_} exactly")
    return pa.Array.from_buffers(type_, len(out), [None, pa.py_buffer(out)])


def _to_numpy(arr: pa.Array) -> np.ndarray:
    """Inverse of :func:`_to_arrow` (read-only for numbers, as Array.to_numpy); strings as an object array."""
    if arr.null_count:
        raise ArtifactError(f"a table column holds {arr.null_count} nulls; rerun `longdpm run` to rebuild it")
    n, t = len(arr), arr.type
    if pa.types.is_string(t):
        if n == 0:
            return np.zeros(0, object)
        offsets = np.frombuffer(arr.buffers()[1], np.int32, count=n + 1, offset=4 * arr.offset)
        data = arr.buffers()[2].to_pybytes()
        return np.array([data[a:b].decode() for a, b in zip(offsets[:-1].tolist(), offsets[1:].tolist())], object)
    if pa.types.is_boolean(t):
        if n == 0:
            return np.zeros(0, bool)
        bits = np.frombuffer(arr.buffers()[1], np.uint8)
        return np.unpackbits(bits, count=arr.offset + n, bitorder="little")[arr.offset:].astype(bool)
    dtype = np.dtype(_NUMERIC[t])
    if n == 0:
        return np.zeros(0, dtype)
    return np.frombuffer(arr.buffers()[1], dtype, count=n, offset=dtype.itemsize * arr.offset)


def _fixed(values: np.ndarray, width: int) -> pa.Array:
    return pa.FixedSizeListArray.from_arrays(_to_arrow(np.asarray(values, np.float64), pa.float64()), width)


def make_table(name: str, columns: dict[str, Any], **meta: str) -> pa.Table:
    """Build a table of schema ``name`` from numpy/list columns; (N, k) arrays fill fixed-size list columns."""
    schema, convention = SCHEMAS[name]
    arrays = []
    for f in schema:
        if f.name not in columns:
            raise KeyError(f"table {name} needs column {f.name}")
        v = columns[f.name]
        if pa.types.is_fixed_size_list(f.type):
            arrays.append(_fixed(np.asarray(v), f.type.list_size))
        else:
            arrays.append(_to_arrow(v, f.type))
    md = {"longdpm.schema": name, "longdpm.schema_version": SCHEMA_VERSION, "longdpm.convention": convention, **meta}
    return pa.Table.from_arrays(arrays, schema=schema).replace_schema_metadata(md)


def write_table(path: str | Path, table: pa.Table) -> None:
    """Write into a staging folder (the store makes the unit atomic)."""
    pq.write_table(table, str(path), compression="zstd")


def read_table(path: str | Path, name: str) -> pa.Table:
    """Read and check schema name, version and columns; a clear error otherwise."""
    try:
        table = pq.ParquetFile(str(path)).read()  # not pq.read_table: its first call imports pyarrow.dataset, 0.45 s
    except (OSError, pa.ArrowInvalid) as e:
        raise ArtifactError(f"{path} is not a readable Parquet file ({e}); rerun `longdpm run` to rebuild it") from e
    md = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}
    if md.get("longdpm.schema") != name or md.get("longdpm.schema_version") != SCHEMA_VERSION:
        raise ArtifactError(f"{path} holds table {md.get('longdpm.schema')!r} v{md.get('longdpm.schema_version')}, "
                            f"expected {name!r} v{SCHEMA_VERSION}; rerun `longdpm run` to rebuild it")
    expected = SCHEMAS[name][0]
    if table.schema.remove_metadata() != expected:
        raise ArtifactError(f"{path} does not match the {name} schema; rerun `longdpm run` to rebuild it")
    return table


def column(table: pa.Table, name: str) -> np.ndarray:
    """A column as numpy; fixed-size list columns come back as (N, k)."""
    col = table.column(name).combine_chunks()
    if pa.types.is_fixed_size_list(col.type):
        return _to_numpy(col.flatten()).reshape(len(col), col.type.list_size)
    return _to_numpy(col)


def pose_columns(T: np.ndarray) -> dict[str, np.ndarray]:
    """(N, 4, 4) rigid transforms -> translation (N, 3) and quat_xyzw (N, 4) columns."""
    from schemas.geometry_np import matrix_to_quat_xyzw

    return {"translation": T[:, :3, 3], "quat_xyzw": matrix_to_quat_xyzw(T[:, :3, :3])}


def poses_from_columns(table: pa.Table) -> np.ndarray:
    """Inverse of :func:`pose_columns`: (N, 4, 4); from the exact ``rotation`` entries where the table has them
    (cameras), else from ``quat_xyzw``."""
    from schemas.geometry_np import quat_xyzw_to_matrix

    t = column(table, "translation")
    T = np.tile(np.eye(4), (len(t), 1, 1))
    if len(t):
        exact = "rotation" in table.column_names
        T[:, :3, :3] = (column(table, "rotation").reshape(-1, 3, 3) if exact
                        else quat_xyzw_to_matrix(column(table, "quat_xyzw")))
        T[:, :3, 3] = t
    return T
