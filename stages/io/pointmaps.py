"""Read and write the predict stage's dense output (``pointmaps.mcap``) and camera table.

Layout (version 2): every dense map is its own zstd MCAP chunk. P_i(i) is ``f16s``, or ``rays`` (the default
for ``rgbd-flow``: ``predict.encoding``), P_i(t) for t != i is ``qdelta`` against the decoded P_i(i), confidences
are ``logq`` (``schemas/tensor.py`` states the bounds: every coordinate within 2**-10 of the source pixel's
distance from the chunk origin, a rays point within 1.5e-3 of its distance from camera i, confidences within
0.27 %). A metadata record
``longdpm.pointmap_index`` lists (kind, source, target, log time, message ordinal), so a reader that wants k
maps decompresses those k (plus the P_i(i) references of the qdelta ones) and nothing else: all at once
(:func:`read_pointmaps`) or a source frame's row at a time, each row reduced as soon as it is decoded
(:func:`read_rows`).
"""

from __future__ import annotations

import json
import struct
import threading
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, get_args

import numpy as np
import zstandard
from mcap.exceptions import McapError

from pipeline.errors import ArtifactError
from schemas import foxglove as fx
from schemas import topics
from schemas.frames import CAMERA_FRAME, chunk_frame
from schemas.mcap_io import (McapArtifactWriter, chunk_payloads, metadata_at, read_chunk, read_metadata,
                             summary_offsets, summary_topic_chunks)
from schemas.tensor import (QDELTA_EPS, decode_tensor, encode_f16, encode_logq, encode_qdelta, encode_rays,
                            encode_tensor, qdelta_step, read_header)

INDEX_METADATA = "longdpm.pointmap_index"
LAYOUT_VERSION = "2"
from schemas.tables import column, make_table, pose_columns, poses_from_columns, read_table, write_table
from stages.predictors.base import ChunkInput, ChunkPrediction


PREVIEW_MAX_SIDE = 320
"""Longest side of a confidence preview: a larger map is area-averaged to 1/f of its size, f = ceil(longer side /
320) (518x518 -> 259x259, 640x480 -> 320x240). The dense confidences stay in full; a full-size JPEG of noisy
confidences was larger than the colour image beside it (174 against 78 kB at 518x518). The preview is not paired
with the camera's calibration (which is for the full image) in the Foxglove layout."""


def confidence_image(confidence: np.ndarray, log_time_ns: int):
    """The Foxglove confidence preview of an (H, W) confidence map as a JPEG ``foxglove.CompressedImage``, at most
    ``PREVIEW_MAX_SIDE`` pixels on its longer side: confidences are noisy, so a raw mono8 image did not compress
    and was a tenth of a chunk's bytes."""
    import cv2

    H, W = confidence.shape
    f = -(-max(H, W) // PREVIEW_MAX_SIDE)
    if f > 1:
        confidence = cv2.resize(np.asarray(confidence, np.float32), (-(-W // f), -(-H // f)),
                                interpolation=cv2.INTER_AREA)
    ok, jpg = cv2.imencode(".jpg", fx.confidence_preview(confidence), [cv2.IMWRITE_JPEG_QUALITY, 90])
    return fx.compressed_image(jpg.tobytes(), "jpeg", CAMERA_FRAME, log_time_ns)


def preview_indices(h: int, w: int, max_points: int) -> np.ndarray:
    """Flat pixel indices of a regular grid with at most ``max_points`` pixels (Foxglove previews)."""
    step = max(1, int(np.ceil(np.sqrt(h * w / max(max_points, 1)))))
    yy, xx = np.mgrid[0:h:step, 0:w:step]
    return (yy * w + xx).ravel()


ENCODE_THREADS = 2
"""Maps encoded ahead on this many threads while the writer compresses earlier ones (numpy and zstd release
the GIL): writing a 640x480 chunk's 69 maps took 1.2 s on one thread, more than the rgbd-flow prediction."""
DECODE_THREADS = 2
"""Maps decompressed and decoded on this many threads while the reader reads the next records."""


def _ordered_map(pool: ThreadPoolExecutor, fn: Callable, items: Iterable, ahead: int = 4) -> Iterator:
    """``fn`` over ``items`` on ``pool``, results in order, at most ``ahead`` pending (bounded memory)."""
    pending: deque = deque()
    for item in items:
        pending.append(pool.submit(fn, item))
        if len(pending) >= ahead:
            yield pending.popleft().result()
    while pending:
        yield pending.popleft().result()


Encoding = Literal["compact", "rays", "lossless"]
"""How ``write_prediction`` stores the maps: P_i(i) as ``f16s`` (compact) or ``rays`` (rays), the other P_i(t)
as ``qdelta`` against it and confidences as ``logq``; or everything as float32 ``raw`` (lossless)."""
ENCODINGS: tuple[str, ...] = get_args(Encoding)


def write_prediction(path: Path, table_path: Path, chunk: ChunkInput, pred: ChunkPrediction,
                     pairs: list[tuple[int, int]], provenance: dict, preview_points: int = 4000,
                     encoding: str = "compact") -> None:
    """Dense P_i(t) / C_i(t) for ``pairs`` plus Foxglove previews of every frame at its own time, stored as
    ``encoding`` says (:data:`ENCODINGS`; the same layout for each)."""
    if encoding not in ENCODINGS:
        raise ValueError(f"unknown point-map encoding {encoding!r}; use one of {', '.join(ENCODINGS)}")
    lossless = encoding == "lossless"
    pos = {int(f): j for j, f in enumerate(chunk.frames)}
    H, W = chunk.shape_hw
    frame_id = chunk_frame(chunk.chunk)
    idx = preview_indices(H, W, preview_points)
    index: list[list] = []       # [kind, source, target, log_time_ns, message ordinal]
    own: dict[int, bytes] = {}   # i -> the P_i(i) payload, encoded once (also for its reference)
    refs: dict[int, np.ndarray] = {}
    sources = list(dict.fromkeys(i for i, t in pairs if i == t))

    def reference(i: int) -> np.ndarray:
        """P_i(i) as the reader will decode it from its payload: each P_i(t) is coded against that."""
        P, meta = pred.points[(i, i)], {"source_frame": i, "target_frame": i}
        own[i] = (encode_rays(P, pred.T_chunk_cam[pos[i]], pred.K[pos[i]], **meta) if encoding == "rays"
                  else encode_f16(P, **meta))
        return decode_tensor(own[i])[0]

    def encode(pair: tuple[int, int]) -> tuple[bytes, bytes, object]:
        """(points payload, confidence payload, the confidence preview of a P_i(i) or None)."""
        i, t = pair
        meta = {"source_frame": i, "target_frame": t}
        P, C = pred.points[(i, t)], pred.confidence[(i, t)]
        preview = confidence_image(C, int(chunk.log_time_ns[pos[t]])) if i == t else None
        if lossless:
            return encode_tensor(P.astype(np.float32), **meta), encode_tensor(C.astype(np.float32), **meta), preview
        points = own[i] if i == t else encode_qdelta(P, refs[i], step=steps[i], **meta)
        return points, encode_logq(C, **meta), preview

    with McapArtifactWriter(path, provenance=provenance, chunk_per_message=True) as w, \
            ThreadPoolExecutor(ENCODE_THREADS) as pool:
        if not lossless:
            refs.update(zip(sources, pool.map(reference, sources)))
        steps = {i: qdelta_step(r, QDELTA_EPS) for i, r in refs.items()}
        for (i, t), (payload, conf, preview) in zip(pairs, _ordered_map(pool, encode, pairs)):
            lt = int(chunk.log_time_ns[pos[t]])
            index.append(["points", i, t, lt, w.tensor_payload(topics.PRED_POINTS, payload, lt)])
            index.append(["confidence", i, t, lt, w.tensor_payload(topics.PRED_CONFIDENCE, conf, lt)])
            if i != t:
                continue
            j = pos[i]
            pts = pred.points[(i, t)].reshape(-1, 3)[idx]
            rgb = chunk.rgb[j].reshape(-1, 3)[idx]
            w.protobuf(topics.PRED_CLOUD, fx.point_cloud(pts, rgb, frame_id, lt), lt)
            w.protobuf(topics.PRED_CAMERA, fx.frame_transform(pred.T_chunk_cam[j], frame_id, CAMERA_FRAME, lt), lt)
            w.protobuf(topics.PRED_CONFIDENCE_IMAGE, preview, lt)
            w.protobuf(topics.PRED_CALIBRATION, fx.camera_calibration(pred.K[j], W, H, CAMERA_FRAME, lt), lt)
        # the exact camera matrices (JSON floats round-trip): replayed predictions reproduce the run bit for bit
        w.metadata(INDEX_METADATA, {"version": LAYOUT_VERSION, "maps": json.dumps(index),
                                    "T_chunk_cam": json.dumps(np.asarray(pred.T_chunk_cam, np.float64).tolist())})
    write_table(table_path, make_table("cameras", {
        "frame": chunk.frames, "log_time_ns": chunk.log_time_ns, **pose_columns(pred.T_chunk_cam),
        "rotation": pred.T_chunk_cam[:, :3, :3].reshape(-1, 9), "K": pred.K.reshape(-1, 9)}, frame=frame_id))


def corrupt(path: Path, what: str, exc: BaseException) -> ArtifactError:
    """The one-line error for a pointmaps.mcap whose record ``what`` does not read back (a bit flip, a disk
    error): the unit to delete and recompute."""
    return ArtifactError(f"{path} is corrupt ({what}: {type(exc).__name__}: {exc}); delete {path.parent} and rerun "
                         "`longdpm run` to recompute it")


def read_index(reader, path: Path) -> list[tuple[str, int, int, int, int]]:
    return _parse_index(read_metadata(reader, INDEX_METADATA), path)


def open_index(fh, path: Path) -> tuple[list[tuple[str, int, int, int, int]], list[int]]:
    """(the map index, the message chunks' offsets) of an open pointmaps.mcap, from its summary section (our
    writer ends every file with one; without it no map can be found)."""
    fast = summary_offsets(fh)
    if fast is None:
        raise ArtifactError(f"{path} is cut short (no MCAP summary at its end); delete {path.parent} and rerun "
                            "`longdpm run` to recompute it")
    offsets, metadata = fast
    meta = metadata_at(fh, metadata[INDEX_METADATA][0]) if INDEX_METADATA in metadata else None
    return _parse_index(meta, path), offsets


def _parse_index(meta: dict | None, path: Path) -> list[tuple[str, int, int, int, int]]:
    if meta is None or meta.get("version") != LAYOUT_VERSION:
        raise ArtifactError(f"{path} was written by an older longdpm (point-map layout "
                            f"{(meta or {}).get('version', '1')}, this version reads {LAYOUT_VERSION}); rerun "
                            "`longdpm run` to recompute predict")
    return [tuple(e) for e in json.loads(meta["maps"])]


def read_pointmaps(path: Path, pairs: set[tuple[int, int]] | None = None,
                   start_ns: int | None = None, end_ns: int | None = None
                   ) -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]:
    """(source, target) -> (points (H, W, 3) float32, confidence (H, W) float32), optionally filtered by pair
    and by target log time (``start_ns <= t <= end_ns``). Decompresses only the maps asked for and the P_i(i)
    they are coded against."""
    with open(path, "rb") as fh:
        index, offsets = open_index(fh, path)
        where = {(kind, i, t): n for kind, i, t, _lt, n in index}

        def wanted(i: int, t: int, lt: int) -> bool:
            return ((pairs is None or (i, t) in pairs) and (start_ns is None or lt >= start_ns)
                    and (end_ns is None or lt <= end_ns))

        keys = [(i, t) for kind, i, t, lt, _n in index if kind == "points" and wanted(i, t, lt)]
        sources = list(dict.fromkeys(i for i, _ in keys))

        def jobs(tasks, refs=None, steps=None):
            """(name, compressed record, reference, step) per (source, target, kind), read on the caller's
            thread."""
            for i, t, kind in tasks:
                ref = refs[i] if kind == "points" and i != t else None
                name = f"{kind} P_{i}({t})"
                record = _read_record(fh, offsets[where[(kind, i, t)]], path, name)
                yield name, record, ref, None if ref is None else steps[i]

        def decode(job) -> np.ndarray:
            name, *args = job
            return _decode_record(*args, path=path, name=name)

        # the file is read on this thread; zstd and numpy (which release the GIL) decode on DECODE_THREADS
        with ThreadPoolExecutor(DECODE_THREADS) as pool:
            refs = dict(zip(sources, _ordered_map(pool, decode, jobs([(i, i, "points") for i in sources]))))
            steps = {i: qdelta_step(refs[i], QDELTA_EPS) for i in {i for i, t in keys if i != t}}
            tasks = [(i, t, "points") for i, t in keys if i != t] + [(i, t, "confidence") for i, t in keys]
            decoded = dict(zip(tasks, _ordered_map(pool, decode, jobs(tasks, refs, steps))))
        return {(i, t): (refs[i] if i == t else decoded[(i, t, "points")], decoded[(i, t, "confidence")])
                for i, t in keys}


UNREADABLE = (ValueError, KeyError, IndexError, EOFError, struct.error, zstandard.ZstdError, McapError)
"""What a damaged record raises while it is read or decoded (unknown codecs are an ArtifactError already)."""


def _read_record(fh, offset: int, path: Path, name: str):
    try:
        return read_chunk(fh, offset)
    except UNREADABLE as e:
        raise corrupt(path, name, e) from e


def _decode_record(record, reference: np.ndarray | None = None, step: np.ndarray | None = None,
                   out: np.ndarray | None = None, *, path: Path, name: str) -> np.ndarray:
    """The array of a one-map Chunk record (``decode_tensor``'s reference, step and out); ``name`` the map, for
    the error a damaged record gives."""
    try:
        (data,) = chunk_payloads(record)
        return decode_tensor(data, reference, step, out)[0]
    except UNREADABLE as e:
        raise corrupt(path, name, e) from e


_SCRATCH = threading.local()


def _buffers(n: int, shape: tuple[int, ...]) -> list[np.ndarray]:
    """``n`` float32 arrays of ``shape`` owned by this thread, reused by its next call with that shape (fresh
    multi-MB arrays cost a page fault per 4 kB: a third of register's CPU at 518x518)."""
    bufs = _SCRATCH.__dict__.setdefault("bufs", {})
    have = bufs.get(tuple(shape), [])
    if len(have) < n:
        if len(bufs) >= 4:  # another image size: the old buffers go
            bufs.clear()
        have = bufs[tuple(shape)] = have + [np.empty(shape, np.float32) for _ in range(n - len(have))]
    return have[:n]


def read_rows(path: Path, rows: dict[int, list[int]], reduce: Callable[[dict, int], object],
              pool: ThreadPoolExecutor) -> dict[int, Future]:
    """Source frame i -> a future of ``reduce({t: (P_i(t), C_i(t))}, i)`` for t in ``rows[i]`` (i among them),
    computed on ``pool`` as soon as that row is decoded; the file is read on this thread. A row's maps live only
    while it is reduced, so a caller that keeps what ``reduce`` returns holds a few rows at a time, not a chunk:
    the maps of t != i are decoded into buffers the pool's thread reuses for its next row, so ``reduce`` must
    not keep them (P_i(i) and C_i(i) are its own)."""
    with open(path, "rb") as fh:
        index, offsets = open_index(fh, path)
        where = {(kind, i, t): n for kind, i, t, _lt, n in index}

        def record(kind: str, i: int, t: int):
            n = where.get((kind, i, t))
            if n is None:
                raise ArtifactError(f"{path} has no {kind} P_{i}({t}); rerun `longdpm run` to recompute predict")
            return _read_record(fh, offsets[n], path, f"{kind} P_{i}({t})")

        def job(i: int, targets: list[int], points: list, conf: list):
            def at(t, kind):
                return {"path": path, "name": f"{kind} P_{i}({t})"}

            ref = _decode_record(points[targets.index(i)], **at(i, "points"))
            step = qdelta_step(ref, QDELTA_EPS) if len(targets) > 1 else None
            pool_p, pool_c = _buffers(len(targets) - 1, ref.shape), _buffers(len(targets) - 1, ref.shape[:2])
            row, j = {}, 0
            for t, pr, cr in zip(targets, points, conf):
                if t == i:
                    row[t] = ref, _decode_record(cr, **at(t, "confidence"))
                else:
                    row[t] = (_decode_record(pr, ref, step, pool_p[j], **at(t, "points")),
                              _decode_record(cr, out=pool_c[j], **at(t, "confidence")))
                    j += 1
            return reduce(row, i)

        futures = {}
        for i, targets in rows.items():
            if i not in targets:
                raise ValueError(f"read_rows: row {i} must include its own time (its qdelta reference)")
            points = [record("points", i, t) for t in targets]
            conf = [record("confidence", i, t) for t in targets]
            futures[i] = pool.submit(job, i, list(targets), points, conf)
        return futures


@dataclass
class FramePreview:
    """What fuse shows of one frame (:func:`read_own_previews`)."""

    points_xyz_chunk: np.ndarray
    """(n, 3) float32 preview points of P_i(i), chunk frame."""
    rgb: np.ndarray | None
    """(n, 3) uint8 their colours (predict's preview cloud), or None (read at ``pixels``: the caller colours)."""
    pixels: np.ndarray | None
    """(n,) their flat pixel indices when read at given pixels, else None."""
    confidence: np.ndarray | None
    """(n,) float32 C_i(i) at ``pixels``, or None."""
    confidence_image: object
    """The ``foxglove.CompressedImage`` confidence preview predict made of C_i(i)."""


def read_own_previews(path: Path, frames: list[int], pool: ThreadPoolExecutor,
                      pixels: Callable[[int, int], np.ndarray] | None = None) -> dict[int, Future]:
    """Source frame i -> a future of its :class:`FramePreview` for each i of ``frames``, decoded on ``pool`` (the
    file is read on this thread). Without ``pixels`` the points are predict's preview cloud (no map decoded);
    with it, the pixels ``pixels(H, W)`` of P_i(i) (only those converted: :func:`schemas.tensor.decode_pixels`)
    and of C_i(i)."""
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from google.protobuf.message import DecodeError

    from schemas.tensor import decode_pixels

    wanted = {topics.PRED_CONFIDENCE_IMAGE} | ({topics.PRED_CLOUD} if pixels is None else set())
    with open(path, "rb") as fh:
        index, offsets = open_index(fh, path)
        where = {(kind, i): (lt, n) for kind, i, t, lt, n in index if i == t}
        try:
            by_time = summary_topic_chunks(fh, wanted)
        except (*UNREADABLE, UnicodeDecodeError) as e:
            raise corrupt(path, "its summary", e) from e

        def message(cls, record):
            msg = cls()
            msg.ParseFromString(bytes(chunk_payloads(record)[0]))
            return msg

        def job(i: int, records: dict) -> FramePreview:
            try:
                image = message(CompressedImage, records["image"])
                if pixels is None:
                    cloud = message(PointCloud, records["cloud"])
                    if cloud.point_stride != fx.POINT_DTYPE.itemsize:
                        raise ValueError(f"a preview cloud of stride {cloud.point_stride}, not our point layout")
                    pts = np.frombuffer(cloud.data, fx.POINT_DTYPE)
                    return FramePreview(np.stack([pts["x"], pts["y"], pts["z"]], -1),
                                        np.stack([pts["red"], pts["green"], pts["blue"]], -1), None, None, image)
                (p,) = chunk_payloads(records["points"])
                H, W = read_header(p)[0]["shape"][:2]
                idx = pixels(H, W)
                (c,) = chunk_payloads(records["confidence"])
                return FramePreview(decode_pixels(p, idx), None, idx, decode_tensor(c)[0].reshape(-1)[idx], image)
            except (*UNREADABLE, DecodeError) as e:
                raise corrupt(path, f"the preview of frame {i}", e) from e

        futures = {}
        for i in frames:
            if ("points", i) not in where or ("confidence", i) not in where:
                raise ArtifactError(f"{path} has no P_{i}({i}); delete {path.parent} and rerun `longdpm run` to "
                                    "recompute it")
            lt = where[("points", i)][0]
            chunks = {"image": by_time[topics.PRED_CONFIDENCE_IMAGE].get(lt)}
            if pixels is None:
                chunks["cloud"] = by_time[topics.PRED_CLOUD].get(lt)
            else:
                chunks.update({kind: offsets[where[(kind, i)][1]] for kind in ("points", "confidence")})
            if None in chunks.values():
                raise ArtifactError(f"{path} has no Foxglove preview of frame {i}; delete {path.parent} and rerun "
                                    "`longdpm run` to recompute it")
            futures[i] = pool.submit(job, i, {kind: _read_record(fh, off, path, f"{kind} of frame {i}")
                                              for kind, off in chunks.items()})
        return futures


def read_cameras(table_path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """frames (S,), log_time_ns (S,), T_chunk_cam (S, 4, 4), K (S, 3, 3)."""
    t = read_table(table_path, "cameras")
    return (column(t, "frame").astype(int), column(t, "log_time_ns").astype(np.int64), poses_from_columns(t),
            column(t, "K").reshape(-1, 3, 3))


def read_index_cameras(reader) -> np.ndarray | None:
    """(S, 4, 4) exact T_chunk_cam from the index record, None when it has none (a file from another producer)."""
    meta = read_metadata(reader, INDEX_METADATA) or {}
    return np.asarray(json.loads(meta["T_chunk_cam"]), np.float64).reshape(-1, 4, 4) if "T_chunk_cam" in meta else None
