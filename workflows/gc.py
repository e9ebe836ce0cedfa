"""``longdpm gc``: shrink a finished run directory to what its results need.

Keep policies:

- ``all``: nothing is removed (only the bytes per stage are reported).
- ``results``: what ``longdpm export``, ``longdpm eval`` (``workflows.tracking_eval``, ``workflows.dense_tracks``),
  Foxglove viewing of ``fuse/video/world.mcap`` and a rerun of fuse read. Every Parquet table and
  ``fuse/video/*`` stay; each ``predict/chunk-*/pointmaps.mcap`` is rewritten with only the maps of
  :func:`kept_pairs` and the Foxglove previews; ``register/*/overlap.mcap`` (an inspection overlay) is deleted.

The dropped maps are the overlap blocks P_tau(t) that only register reads (``schemas.pairs`` rule 2; they grow
with the square of the overlap). A pruned predict unit keeps its fingerprint and says ``extra["kept"] = "results"`` in its
manifest, so planning re-executes it before a register unit that reruns
(``workflows.driver._force_pruned``). Map payloads are copied as encoded (never re-quantised); the small
protobuf previews are parsed and written back unchanged through their own schema.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Callable, Literal

from pipeline.atomic import write_text_atomic
from pipeline.errors import ArtifactError, ConfigError
from pipeline.lock import RunLock
from pipeline.store import MANIFEST, Manifest, RunStore
from schemas import topics
from schemas.mcap_io import McapArtifactWriter, open_reader, read_chunk_messages
from schemas.pairs import required_pairs
from schemas.tensor import MESSAGE_ENCODING as TENSOR_ENCODING
from workflows.graph import STAGES

Keep = Literal["all", "results"]
KEEP_POLICIES: tuple[str, ...] = ("all", "results")
KEPT = "kept"
"""Manifest ``extra`` key a pruned unit carries (value: the policy)."""
GC_METADATA = "longdpm.gc"
"""MCAP metadata record of a pruned pointmaps.mcap: which policy dropped maps, so a file opened alone says so."""


def stage_bytes(run_dir: str | Path) -> dict[str, int]:
    """Bytes of the committed files under each stage's folder (staging leftovers and eval/ not counted)."""
    root = Path(run_dir)
    out = {}
    for name in (s.name for s in STAGES):
        total = 0
        for dirpath, dirnames, filenames in os.walk(root / name):
            dirnames[:] = [d for d in dirnames if not d.startswith(".trash-")]
            total += sum(os.path.getsize(os.path.join(dirpath, f)) for f in filenames)
        out[name] = total
    return out


def human_bytes(n: int) -> str:
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if abs(n) >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n} B"


def kept_pairs(chunk: tuple[int, int], track_every: int) -> set[tuple[int, int]]:
    """The maps the results need in one chunk: every P_i(i) (dense world points, ``stages.io.world``; fuse's own
    preview grid with any ``fuse.frame_source``; the reference every kept qdelta map is coded against), the
    reference row P_s(t) (fuse, associate, dense tracks)
    and the ``track_every`` rows P_f(t), t >= f (dense tracks, tracking eval): ``required_pairs`` without the
    overlap blocks, which only register reads."""
    return set(required_pairs(chunk, None, None, track_every))


def gc(run_dir: str | Path, keep: Keep = "results", on_wait: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Apply a keep policy to a run directory; returns bytes per stage before and after, and bytes freed.

    Holds the run directory's lock, so it never rewrites a file a running ``longdpm run`` or ``batch`` reads.
    Idempotent: a second call finds nothing to drop."""
    if keep not in KEEP_POLICIES:
        raise ConfigError(f"unknown keep policy {keep!r}; use one of {', '.join(KEEP_POLICIES)}")
    store = RunStore(run_dir)
    store.read_run_info()  # a clear error for a folder that is not a run directory
    before = stage_bytes(store.root)
    rewritten: list[str] = []
    if keep == "results":
        lock = RunLock(store.root)
        lock.acquire(on_wait)
        try:
            rewritten = _prune_results(store)
        finally:
            lock.release()
    after = stage_bytes(store.root)
    return {"run_dir": str(store.root), "keep": keep, "rewritten": rewritten,
            "stages": {s: {"before": before[s], "after": after[s], "freed": before[s] - after[s]} for s in before},
            "bytes_before": sum(before.values()), "bytes_after": sum(after.values()),
            "bytes_freed": sum(before.values()) - sum(after.values())}


def _prune_results(store: RunStore) -> list[str]:
    from stages.io.chunks import read_chunking

    chunk = store.manifest("chunk", "video")
    if chunk is None:
        return []
    _, _, ranges = read_chunking(store.output("chunk", "video", "frames.parquet"),
                                 store.output("chunk", "video", "chunks.parquet"))
    done = []
    for k, rng in enumerate(ranges):
        key = f"chunk-{k:05d}"
        m = store.manifest("predict", key)
        if m is not None and _prune_pointmaps(store, key, m, kept_pairs(rng, int(m.params.get("track_every", 0)))):
            done.append(f"predict/{key}")
    for k in range(len(ranges) - 1):
        key = f"pair-{k:05d}"
        m = store.manifest("register", key)
        if m is not None and _drop_output(store, m, "overlap.mcap"):
            done.append(f"register/{key}")
    return done


def _mark(store: RunStore, m: Manifest, outputs: list[str] | None = None) -> None:
    """Record the policy in the unit's manifest (fingerprint unchanged: the unit stays fresh for fuse)."""
    if m.extra.get(KEPT) == "results" and (outputs is None or outputs == m.outputs):
        return
    m.extra[KEPT] = "results"
    if outputs is not None:
        m.outputs = outputs
    write_text_atomic(store.unit_dir(m.stage, m.unit) / MANIFEST, m.to_json())


def _drop_output(store: RunStore, m: Manifest, name: str) -> bool:
    path = store.unit_dir(m.stage, m.unit) / name
    _mark(store, m, [o for o in m.outputs if o != name])   # manifest first: it never names a missing file
    if not path.exists():
        return False
    path.unlink()
    return True


def _prune_pointmaps(store: RunStore, unit: str, m: Manifest, keep: set[tuple[int, int]]) -> bool:
    """Rewrite one pointmaps.mcap with the maps in ``keep`` and every preview; False when nothing was dropped.

    Order: the pruned copy is written beside the file, then the manifest is marked, then the copy replaces the
    file. A crash between the last two leaves a marked unit with its full file (safe: it is only recomputed
    sooner than needed); the next gc finishes the job."""
    from stages.io.pointmaps import INDEX_METADATA, LAYOUT_VERSION, UNREADABLE, corrupt, open_index

    path = store.unit_dir("predict", unit) / "pointmaps.mcap"
    for old in path.parent.glob(f".{path.name}.*.tmp"):
        old.unlink()  # a copy a crashed gc left
    with open(path, "rb") as fh:
        index, offsets = open_index(fh, path)  # a file cut short stops here, with the unit to delete
        if all((i, t) in keep for _kind, i, t, _lt, _n in index):
            return False  # pruned already (the manifest was marked first), or nothing to drop
        fh.seek(0)
        reader = open_reader(fh)
        summary = reader.get_summary()
        metadata = {r.name: dict(r.metadata) for r in reader.iter_metadata() if r.name != INDEX_METADATA}
        by_ordinal = {n: (kind, i, t, lt) for kind, i, t, lt, n in index}
        tmp = path.parent / f".{path.name}.{os.getpid()}.tmp"
        try:
            new_index: list[list] = []
            copy = _MessageCopier(summary)
            with McapArtifactWriter(tmp, provenance=metadata.pop(topics.PROVENANCE_METADATA, None),
                                    chunk_per_message=True) as w:
                ordinal = 0
                for offset in offsets:
                    try:
                        messages = read_chunk_messages(fh, offset)
                    except UNREADABLE as e:
                        raise corrupt(path, f"the chunk at byte {offset}", e) from e
                    for msg in messages:
                        entry = by_ordinal.get(ordinal)
                        ordinal += 1
                        if entry is None:
                            copy(w, msg)  # a Foxglove preview
                        elif (entry[1], entry[2]) in keep:
                            new_index.append([*entry, copy(w, msg)])
                if summary.statistics and ordinal != summary.statistics.message_count:
                    raise ArtifactError(f"{path}: read {ordinal} messages, its summary lists "
                                        f"{summary.statistics.message_count}; rerun predict")
                for name, values in metadata.items():
                    w.metadata(name, values)
                w.metadata(GC_METADATA, {"kept": "results", "maps_before": str(len(index) // 2),
                                         "maps_after": str(len(new_index) // 2)})
                w.metadata(INDEX_METADATA, {"version": LAYOUT_VERSION, "maps": json.dumps(new_index)})
            _mark(store, m)
            os.replace(tmp, path)
        finally:
            if tmp.exists():
                tmp.unlink()
    return True


class _MessageCopier:
    """Writes a read Message into another file on the same topic: tensor payloads as they are (no re-encoding),
    protobuf previews through the file's own schema, JSON as JSON. Returns a tensor's new ordinal."""

    def __init__(self, summary):
        from mcap_protobuf.decoder import DecoderFactory

        self.channels, self.schemas = summary.channels, summary.schemas
        self._protobuf = DecoderFactory()
        self._decoders: dict[int, Callable[[bytes], Any]] = {}

    def __call__(self, w: McapArtifactWriter, msg) -> int | None:
        ch = self.channels[msg.channel_id]
        if ch.message_encoding == TENSOR_ENCODING:
            return w.tensor_payload(ch.topic, msg.data, msg.log_time)
        if ch.message_encoding == "json":
            w.json(ch.topic, json.loads(msg.data), msg.log_time)
        elif ch.message_encoding == "protobuf":
            if ch.id not in self._decoders:
                self._decoders[ch.id] = self._protobuf.decoder_for(ch.message_encoding, self.schemas[ch.schema_id])
            w.protobuf(ch.topic, self._decoders[ch.id](msg.data), msg.log_time)
        else:
            raise ArtifactError(f"cannot copy channel {ch.topic} ({ch.message_encoding}); rerun predict")
        return None
