"""Writing and reading the MCAP files longdpm produces: Foxglove protobuf, JSON and ``longdpm.tensor`` channels.

:class:`McapArtifactWriter` records provenance (stage, fingerprint, params) as an MCAP metadata record so any
intermediate opened in Foxglove says what made it. Atomicity is the store's job: write into a staging path.
"""

from __future__ import annotations

import json
import struct
import threading
import zlib
from pathlib import Path
from typing import Any, Iterator

from mcap.decoder import DecoderFactory
from mcap.reader import make_reader
from mcap.stream_reader import CRCValidationError
from mcap.writer import CompressionType, Writer
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_protobuf.schema import register_schema as register_protobuf_schema
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

from schemas import topics
from schemas.tensor import MESSAGE_ENCODING as TENSOR_ENCODING
from schemas.tensor import decode_tensor, encode_tensor


class _JsonAndTensorDecoderFactory(DecoderFactory):
    """mcap ships no JSON decoder; ``longdpm.tensor`` is ours."""

    def decoder_for(self, message_encoding, schema):
        if message_encoding == "json":
            return lambda data: json.loads(data)
        if message_encoding == TENSOR_ENCODING:
            return decode_tensor
        return None


_JSON_SCHEMA = json.dumps({"type": "object"}).encode()


class McapArtifactWriter:
    """Context manager writing one MCAP with lazily registered channels.

    Usage::

        with McapArtifactWriter(path, provenance={...}) as w:
            w.protobuf(topics.WORLD_CLOUD, msg, log_time_ns)
            w.tensor(topics.PRED_POINTS, array, log_time_ns, source_frame=3, target_frame=3)
            w.json(topics.GT_OBJECTS, {"objects": [...]}, log_time_ns)
    """

    def __init__(self, path: str | Path, provenance: dict[str, Any] | None = None, compression: str = "zstd",
                 chunk_per_message: bool = False):
        self._fh = open(path, "wb")
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
        # One message per MCAP chunk: a reader decompresses only the messages it asks for (dense maps are
        # hundreds of KB each, so the per-chunk overhead is negligible).
        self._w = Writer(self._fh, compression=comp, chunk_size=1 if chunk_per_message else 1024 * 1024)
        self.chunk_per_message = chunk_per_message
        self._w.start(profile="", library="longdpm")
        self._channels: dict[str, int] = {}
        self._count = 0
        self._schemas: dict[str, int] = {}
        self._json_schema: int | None = None
        if provenance is not None:
            self._w.add_metadata(topics.PROVENANCE_METADATA,
                                 {k: v if isinstance(v, str) else json.dumps(v, sort_keys=True)
                                  for k, v in provenance.items()})

    def __enter__(self) -> "McapArtifactWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.finish()
        else:
            self._fh.close()

    def finish(self) -> None:
        """Write the summary and index (a file without them is not a complete artifact) and close."""
        if not self._fh.closed:
            self._w.finish()
            self._fh.close()

    def protobuf(self, topic: str, msg, log_time_ns: int) -> None:
        name = msg.DESCRIPTOR.full_name
        if topic not in self._channels:
            if name not in self._schemas:
                self._schemas[name] = register_protobuf_schema(self._w, type(msg))
            self._channels[topic] = self._w.register_channel(topic, "protobuf", self._schemas[name])
        self._add(topic, msg.SerializeToString(), log_time_ns)

    def json(self, topic: str, obj: dict, log_time_ns: int) -> None:
        if topic not in self._channels:
            if self._json_schema is None:
                self._json_schema = self._w.register_schema("longdpm.Json", "jsonschema", _JSON_SCHEMA)
            self._channels[topic] = self._w.register_channel(topic, "json", self._json_schema)
        self._add(topic, json.dumps(obj, sort_keys=True).encode(), log_time_ns)

    def tensor(self, topic: str, array, log_time_ns: int, **meta: Any) -> None:
        self.tensor_payload(topic, encode_tensor(array, **meta), log_time_ns)

    def tensor_payload(self, topic: str, payload: bytes, log_time_ns: int) -> int:
        """Add an encoded ``longdpm.tensor`` message; returns its ordinal among this file's messages (with
        ``chunk_per_message``, message n is in the n-th chunk that holds messages: :func:`summary_offsets`)."""
        if topic not in self._channels:
            self._channels[topic] = self._w.register_channel(topic, TENSOR_ENCODING, 0)
        self._add(topic, payload, log_time_ns)
        return self._count - 1

    def metadata(self, name: str, values: dict[str, str]) -> None:
        self._w.add_metadata(name, values)

    def _add(self, topic: str, data: bytes, log_time_ns: int) -> None:
        t = int(log_time_ns)
        self._w.add_message(self._channels[topic], log_time=t, publish_time=t, data=data)
        self._count += 1


def open_reader(fh):
    """An MCAP reader that decodes protobuf, ROS 2 CDR, JSON and ``longdpm.tensor`` messages.

    Fresh factories per reader: the protobuf and ROS 2 factories cache message classes by schema id, and ids
    are per file.
    """
    return make_reader(fh, decoder_factories=[ProtobufDecoderFactory(), Ros2DecoderFactory(),
                                              _JsonAndTensorDecoderFactory()])


def iter_decoded(path: str | Path, topics_: list[str], start_ns: int | None = None,
                 end_ns: int | None = None) -> Iterator[tuple[str, int, Any]]:
    """Yield ``(topic, log_time_ns, decoded)`` in log-time order for ``start_ns <= t <= end_ns`` (index-backed)."""
    with open(path, "rb") as fh:
        reader = open_reader(fh)
        for _schema, channel, message, decoded in reader.iter_decoded_messages(
                topics=topics_, starting_at=start_ns, ending_at=end_ns, log_time_order=True):
            yield channel.topic, message.log_time, decoded


_MAGIC = b"\x89MCAP0\r\n"
_FOOTER = 1 + 8 + 20  # opcode, record length, summary start, summary offset start, summary crc


def _summary_section(fh) -> memoryview | None:
    """The summary section's records (bytes), or None when the file has no footer or summary."""
    fh.seek(0, 2)
    size = fh.tell()
    if size < 2 * len(_MAGIC) + _FOOTER:
        return None
    fh.seek(size - len(_MAGIC) - _FOOTER)
    tail = fh.read(_FOOTER + len(_MAGIC))
    if tail[-len(_MAGIC):] != _MAGIC or tail[0] != 0x02:
        return None
    summary_start, offset_start = struct.unpack_from("<QQ", tail, 9)
    end = offset_start or size - len(_MAGIC) - _FOOTER
    if not 0 < summary_start <= end:
        return None
    fh.seek(summary_start)
    return memoryview(fh.read(end - summary_start))


def _records(data: memoryview) -> Iterator[tuple[int, int]]:
    """(opcode, body offset) of each record in ``data``."""
    pos = 0
    while pos + 9 <= len(data):
        opcode, length = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        yield opcode, pos + 9
        pos += 9 + length


def summary_offsets(fh) -> tuple[list[int], dict[str, tuple[int, int]]] | None:
    """(file offsets of the chunks that hold messages, in write order; metadata name -> (offset, length)) from
    the summary section alone, parsed with struct: what the mcap reader's summary and :func:`read_metadata`
    give, whose field-by-field parse of a few hundred chunk indexes cost 8 ms per file.
    None when the file has no footer or summary (it was cut short: a reader that needs the offsets cannot go on)."""
    data = _summary_section(fh)
    if data is None:
        return None
    chunks, metadata = [], {}
    for opcode, body in _records(data):
        if opcode == 0x08:  # chunk index: start/end time, chunk start offset, length, message index offsets map
            start, n_bytes = struct.unpack_from("<Q", data, body + 16)[0], struct.unpack_from("<I", data, body + 32)[0]
            if n_bytes:
                chunks.append(start)
        elif opcode == 0x0D:  # metadata index: offset, length, name
            offset, rec_len, n = struct.unpack_from("<QQI", data, body)
            metadata[bytes(data[body + 20:body + 20 + n]).decode()] = (offset, rec_len)
    return sorted(chunks), metadata


def summary_topic_chunks(fh, topics_: set[str]) -> dict[str, dict[int, int]] | None:
    """topic -> {log time: file offset of the chunk}, for the chunks that hold messages of one of ``topics_``
    only, keyed by their first message's log time: in a file written one message per chunk
    (``chunk_per_message``), where each message of those topics is. From the summary section's channel and
    chunk index records; None when the file has none (cut short)."""
    data = _summary_section(fh)
    if data is None:
        return None
    ids: dict[int, str] = {}
    chunks: list[tuple[int, int, int]] = []  # (channel id, start time, offset) of the one-channel chunks
    for opcode, body in _records(data):
        if opcode == 0x04:  # channel: id, schema id, topic, ...
            cid, _, n = struct.unpack_from("<HHI", data, body)
            topic = bytes(data[body + 8:body + 8 + n]).decode()
            if topic in topics_:
                ids[cid] = topic
        elif opcode == 0x08:  # chunk index: message start time, ..., chunk start offset, ..., {channel id: offset}
            start_time, offset = struct.unpack_from("<Q", data, body)[0], struct.unpack_from("<Q", data, body + 16)[0]
            (n_bytes,) = struct.unpack_from("<I", data, body + 32)
            channels = {struct.unpack_from("<H", data, body + 36 + k)[0] for k in range(0, n_bytes, 10)}
            if len(channels) == 1:
                chunks.append((channels.pop(), start_time, offset))
    out: dict[str, dict[int, int]] = {t: {} for t in topics_}
    for cid, start_time, offset in chunks:  # channels may come after the chunk indexes
        if cid in ids:
            out[ids[cid]][start_time] = offset
    return out


def metadata_at(fh, offset: int) -> dict[str, str]:
    """The key-value map of the Metadata record at ``offset`` (from :func:`summary_offsets`)."""
    fh.seek(offset)
    head = fh.read(9)
    if head[0] != 0x0C:
        raise ValueError(f"no metadata record at offset {offset}")
    data = memoryview(fh.read(struct.unpack_from("<Q", head, 1)[0]))
    (n,) = struct.unpack_from("<I", data, 0)
    pos = 4 + n  # the name
    (map_len,) = struct.unpack_from("<I", data, pos)
    pos += 4
    out, end = {}, pos + map_len
    while pos < end:
        (k,) = struct.unpack_from("<I", data, pos)
        key = bytes(data[pos + 4:pos + 4 + k]).decode()
        pos += 4 + k
        (v,) = struct.unpack_from("<I", data, pos)
        out[key] = bytes(data[pos + 4:pos + 4 + v]).decode()
        pos += 4 + v
    return out


def read_chunk(fh, offset: int):
    """The Chunk record that starts at ``offset``, still compressed (the file read alone)."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk

    fh.seek(offset + 1 + 8)  # opcode and record length
    return Chunk.read(ReadDataStream(fh))


def chunk_messages(chunk) -> list:
    """The Message records of a Chunk record (decompressed; needs no file, so it can run on another thread)."""
    from mcap.reader import breakup_chunk
    from mcap.records import Message

    return [r for r in breakup_chunk(chunk, validate_crc=True) if isinstance(r, Message)]


_ZSTD = threading.local()


def chunk_payloads(chunk) -> list[memoryview]:
    """The data of a Chunk record's messages, in order, as views into the decompressed chunk: what
    :func:`chunk_messages` gives as ``.data`` without copying each payload out of a stream (a dense map is
    megabytes; the copy was a tenth of its decode)."""
    from mcap.opcode import Opcode

    if chunk.compression == "zstd":
        dctx = getattr(_ZSTD, "dctx", None)
        if dctx is None:  # a context per thread: they are not thread-safe, and making one per call costs
            import zstandard

            dctx = _ZSTD.dctx = zstandard.ZstdDecompressor()
        data = memoryview(dctx.decompress(chunk.data, max_output_size=chunk.uncompressed_size))
    elif chunk.compression == "":
        data = memoryview(chunk.data)
    else:
        return [memoryview(m.data) for m in chunk_messages(chunk)]
    # zstd stores noise-like data in raw blocks, where a flipped bit decompresses without complaint: the chunk's
    # CRC (our writer sets it) is what catches it, for 0.3-0.8 ms per decompressed MB
    crc = zlib.crc32(data) if chunk.uncompressed_crc else 0  # 0: the writer stored no CRC
    if crc != chunk.uncompressed_crc:
        raise CRCValidationError(expected=chunk.uncompressed_crc, actual=crc, record=chunk)
    out, pos = [], 0
    while pos + 9 <= len(data):
        opcode, length = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        body = pos + 9
        if opcode == Opcode.MESSAGE:  # channel id u16, sequence u32, log and publish time u64, then the data
            out.append(data[body + 22:body + length])
        pos = body + length
    return out


def read_chunk_messages(fh, offset: int) -> list:
    """The Message records of the chunk that starts at ``offset`` (decompressed; nothing else is read)."""
    return chunk_messages(read_chunk(fh, offset))


def read_metadata(reader, name: str) -> dict[str, str] | None:
    """One metadata record by name, through the summary's metadata index (None if absent)."""
    for record in reader.iter_metadata():
        if record.name == name:
            return dict(record.metadata)
    return None


def read_provenance(path: str | Path) -> dict[str, str]:
    """The ``longdpm.provenance`` metadata record of an MCAP we wrote ({} if absent)."""
    with open(path, "rb") as fh:
        return read_metadata(open_reader(fh), topics.PROVENANCE_METADATA) or {}
