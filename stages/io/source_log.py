"""The input video log: an MCAP with a colour image topic and, optionally, depth and calibration topics.

Supported channels (schema name, message encoding):

- colour: ``foxglove.CompressedImage`` (jpeg, png, anything OpenCV decodes) and ``foxglove.RawImage``
  (rgb8, bgr8, rgba8, bgra8, mono8) in ``protobuf`` or ``json`` (``data`` base64); ROS 2 ``sensor_msgs/msg/Image``
  (same encodings) and ``sensor_msgs/msg/CompressedImage`` (format "jpeg", "rgb8; jpeg compressed bgr8", ...)
  in ``cdr``;
- depth: raw images with ``32FC1`` (metres) or ``16UC1`` (millimetres), and ROS ``compressedDepth`` images;
- calibration: ``foxglove.CameraCalibration`` (``K``) and ``sensor_msgs/msg/CameraInfo`` (``k``). A K with a zero
  focal length (ROS's "uncalibrated") is ignored.

Topics are auto-detected from schema names (raw images: from the encoding of their first message), ignoring
``/gt/`` and ``/longdpm/``. Frames are read by time through the MCAP chunk index; frame times come from the
per-chunk message indexes (no chunk is decompressed) when the file has them. Every problem with the input is
an :class:`~pipeline.errors.InputError` whose message names the problem and the fix.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.summary import Summary
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

from pipeline.errors import InputError
from stages.io.image_messages import (COLOUR_ENCODINGS, COMPRESSED_SCHEMAS, DEPTH_ENCODINGS, RAW_SCHEMAS, colour_array,
                                      depth_array, field, payload)

MCAP_MAGIC = b"\x89MCAP0\r\n"
IGNORED_PREFIXES = ("/gt/", "/longdpm/")
CALIBRATION_SCHEMAS = ("foxglove.CameraCalibration", "sensor_msgs/msg/CameraInfo")
_MESSAGE_INDEX_OPCODE = 0x07
_CAL_CACHE_MAX = 4096
"""Decoded calibrations a reader keeps between calls (by log time); beyond that the cache starts again."""
_ROLE_FLAG = {"image": "--image-topic", "depth": "--depth-topic", "calibration": "--calibration-topic"}


@dataclass(frozen=True)
class TopicSelection:
    """The topics a :class:`SourceLog` reads; ``None`` for an absent optional stream."""

    image_topic: str
    depth_topic: str | None
    calibration_topic: str | None


@dataclass(frozen=True)
class Frame:
    """One colour frame with its associated depth and intrinsics.

    ``rgb`` (H, W, 3) uint8 RGB; ``depth_m`` (H, W) float32 metres with 0 = invalid, or None; ``K`` (3, 3)
    float64 (read-only, shared between frames), or None without a calibration topic.
    """

    log_time_ns: int
    rgb: np.ndarray
    depth_m: np.ndarray | None
    K: np.ndarray | None


@dataclass
class SourceImage:
    """One colour message of the log (:meth:`SourceLog.read_images`): ``jpeg`` its payload when it is a JPEG file
    (else None); ``rgb()`` decodes it to (H, W, 3) uint8 RGB, once."""

    log_time_ns: int
    jpeg: bytes | None
    _decode: Callable[[], np.ndarray]
    _rgb: np.ndarray | None = None

    def rgb(self) -> np.ndarray:
        if self._rgb is None:
            self._rgb = self._decode()
        return self._rgb


@dataclass(frozen=True)
class _ChannelInfo:
    id: int
    topic: str
    schema_name: str
    message_encoding: str
    kind: str | None     # "colour", "depth", "calibration", "empty" (no messages) or None (not usable)
    detail: str          # raw image encoding / compressed format / why unusable, for messages


class SourceLog:
    """Reader of one input video log. Cheap to construct (reads the summary and one message per raw-image
    channel); picklable (no open file handle is kept: each call opens the file)."""

    def __init__(self, path: str | Path, image_topic: str | None = None, depth_topic: str | None = None,
                 calibration_topic: str | None = None):
        self.path = Path(path)
        self._check_file()
        self._summary = self._read_summary()
        self._decoders: dict[int, Callable[[bytes], Any]] = {}
        counts = self._summary.statistics.channel_message_counts if self._summary.statistics else None
        self._counts: dict[int, int] | None = dict(counts) if counts is not None else None
        self._channels = {c.topic: self._classify(c) for c in self._summary.channels.values()}
        self.selection = TopicSelection(
            image_topic=self._resolve("image", "colour", image_topic, required=True),
            depth_topic=self._resolve("depth", "depth", depth_topic, required=False),
            calibration_topic=self._resolve("calibration", "calibration", calibration_topic, required=False))
        image = self._channels[self.selection.image_topic]
        if self._count(image.id) == 0:
            raise InputError(f"{self.path} has no messages on image topic {image.topic!r}; "
                             f"pass --image-topic with a topic that has frames ({self._listing()})")
        self._times: np.ndarray | None = None
        self._calibration: tuple[np.ndarray, list[tuple[np.ndarray, tuple[int, int]]]] | None = None
        self._cal_cache: dict[int, list[tuple[np.ndarray, tuple[int, int]]]] = {}
        self._size: tuple[int, int] | None = None

    # ------------------------------------------------------------------ public API

    def frame_times(self) -> np.ndarray:
        """(N,) int64 sorted log times of the image topic (read-only, cached). Uses the chunks' message indexes
        when present (no decompression), else one undecoded pass over the image channel."""
        if self._times is None:
            image = self._channels[self.selection.image_topic]
            times = self._indexed_times(image.id)
            if times is None:
                times = np.array([m.log_time for _, _, m in self._iter([image.topic])], dtype=np.int64)
            self._times = np.sort(times)
            self._times.setflags(write=False)  # the cached array is shared
            if len(self._times) == 0:
                raise InputError(f"{self.path} has no messages on image topic {image.topic!r}; "
                                 f"pass --image-topic with a topic that has frames ({self._listing()})")
        return self._times

    def read_frames(self, start_ns: int, end_ns: int, depth: bool = True) -> list[Frame]:
        """Frames with ``start_ns <= log_time_ns <= end_ns`` in time order, read through the index. Depth is
        the nearest depth message within half the median frame period (``depth=False``: not read, None); K the
        nearest calibration."""
        if end_ns < start_ns:
            return []
        sel = self.selection
        if not depth:
            sel = replace(sel, depth_topic=None)
        tol = self._depth_tolerance_ns()
        topics = [sel.image_topic] + ([sel.depth_topic] if sel.depth_topic else [])
        if sel.depth_topic is None:
            lo, hi = start_ns, end_ns
        elif tol is None:
            lo, hi = None, None  # single-frame log: the nearest depth at any distance
        else:
            lo, hi = start_ns - tol, end_ns + tol  # every depth within tol of a frame in range
        if sel.calibration_topic is not None:
            self._load_calibration(start_ns, end_ns)
        images, depths = [], []
        for _, channel, message in self._iter(topics, lo, hi):
            if channel.topic == sel.image_topic:
                if start_ns <= message.log_time <= end_ns:
                    images.append(message)
            else:
                depths.append(message)
        depth_times = np.array([m.log_time for m in depths], dtype=np.int64)
        frames = []
        for message in images:
            t = message.log_time
            rgb = self._decode(sel.image_topic, message)
            depth = None
            j = nearest_index(depth_times, t)
            if j is not None and (tol is None or abs(int(depth_times[j]) - t) <= tol):
                depth = self._decode(sel.depth_topic, depths[j])
                if depth.shape != rgb.shape[:2]:
                    raise InputError(
                        f"{self.path}: depth topic {sel.depth_topic!r} is {depth.shape[1]}x{depth.shape[0]} but "
                        f"image topic {sel.image_topic!r} is {rgb.shape[1]}x{rgb.shape[0]}; pass --depth-topic "
                        f"with depth aligned to the colour camera (e.g. an aligned_depth_to_color topic)")
            frames.append(Frame(log_time_ns=int(t), rgb=rgb, depth_m=depth, K=self._K_at(t, rgb.shape)))
        return frames

    def read_images(self, start_ns: int, end_ns: int) -> list["SourceImage"]:
        """The colour messages with ``start_ns <= log_time_ns <= end_ns`` in time order, not decoded yet: each
        keeps its JPEG payload when it is one (``jpeg``, for a viewer that shows it as it is) and decodes its
        pixels on demand (``rgb()``, as :meth:`read_frames` does)."""
        if end_ns < start_ns:
            return []
        topic = self.selection.image_topic
        info = self._channels[topic]
        out = []
        for _, _, message in self._iter([topic], start_ns, end_ns):
            if not start_ns <= message.log_time <= end_ns:
                continue
            jpeg = None
            try:
                msg = self._decoder(info.id)(message.data)
                if info.schema_name in COMPRESSED_SCHEMAS:
                    data = payload(msg)
                    jpeg = data if data[:3] == b"\xff\xd8\xff" else None  # the JPEG start-of-image marker
            except Exception as exc:
                raise self._undecodable(topic, info.schema_name, message.log_time, exc) from exc
            out.append(SourceImage(int(message.log_time), jpeg, partial(self._colour, msg, message.log_time)))
        return out

    def _colour(self, msg: Any, log_time: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of a decoded message of the image topic."""
        info = self._channels[self.selection.image_topic]
        try:
            return colour_array(msg, info.schema_name)
        except InputError:
            raise
        except Exception as exc:
            raise self._undecodable(info.topic, info.schema_name, log_time, exc) from exc

    def image_size(self) -> tuple[int, int]:
        """(width, height) of the first frame."""
        if self._size is None:
            t0 = int(self.frame_times()[0])
            for _, channel, message in self._iter([self.selection.image_topic], t0, t0):
                h, w = self._decode(channel.topic, message).shape[:2]
                self._size = (int(w), int(h))
                break
        return self._size

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_decoders"] = {}  # generated protobuf / CDR classes do not pickle; rebuilt on demand
        return state

    # ------------------------------------------------------------------ file and index

    def _check_file(self) -> None:
        p = self.path
        if not p.exists():
            raise InputError(f"input log {p} does not exist; check the path")
        if not p.is_file():
            raise InputError(f"input log {p} is not a file; pass the path of an .mcap file")
        size = p.stat().st_size
        with open(p, "rb") as fh:
            head = fh.read(len(MCAP_MAGIC))
            fh.seek(max(size - len(MCAP_MAGIC), 0))
            tail = fh.read(len(MCAP_MAGIC))
        if size == 0:
            raise InputError(f"input log {p} is empty (0 bytes); the recording or copy failed, record or copy it "
                             f"again")
        if head != MCAP_MAGIC:
            raise InputError(f"{p} is not an MCAP file (it does not start with the MCAP magic bytes); pass an "
                             f".mcap recording (convert ROS 1 / ROS 2 bags with `mcap convert <bag> out.mcap`)")
        if tail != MCAP_MAGIC or size < 2 * len(MCAP_MAGIC):
            raise InputError(f"{p} is truncated (no MCAP footer at its end: the recording was interrupted or the "
                             f"copy is incomplete); rebuild it with `mcap recover {p} -o {self._recovered()}`")

    def _recovered(self) -> Path:
        return self.path.with_name(f"{self.path.stem}-recovered.mcap")

    def _read_summary(self) -> Summary:
        p = self.path
        try:
            with open(p, "rb") as fh:
                summary = make_reader(fh).get_summary()
        except Exception as exc:  # anything mcap / decompression raises on a damaged footer or summary
            raise self._corrupt(exc) from exc
        if summary is None:
            raise InputError(f"{p} has no summary section (no index), so frames cannot be read by time; "
                             f"rewrite it with `mcap recover {p} -o {self._recovered()}`")
        has_messages = summary.statistics is None or summary.statistics.message_count > 0
        if has_messages and not summary.chunk_indexes:
            raise InputError(f"{p} has no chunk index (unchunked or unindexed MCAP), so frames cannot be read by "
                             f"time; rewrite it with `mcap recover {p} -o {self._recovered()}`")
        return summary

    def _corrupt(self, exc: BaseException) -> InputError:
        p = self.path
        return InputError(f"{p} is corrupt or truncated ({type(exc).__name__}: {exc}); try "
                          f"`mcap recover {p} -o {self._recovered()}`")

    def _iter(self, topics: list[str], start_ns: int | None = None,
              end_ns: int | None = None) -> Iterator[tuple[Any, Channel, Message]]:
        """Undecoded ``(schema, channel, message)`` of ``topics`` with ``start_ns <= t <= end_ns``, in log-time
        order, through the chunk index. mcap's own errors become one InputError."""
        with open(self.path, "rb") as fh:
            reader = make_reader(fh, validate_crcs=True)
            if hasattr(reader, "_summary"):
                reader._summary = self._summary  # reuse the parsed index instead of re-reading it per call
            it = reader.iter_messages(topics=topics, starting_at=None if start_ns is None else max(start_ns, 0),
                                      ending_at=end_ns, log_time_order=True)
            while True:
                try:
                    item = next(it)
                except StopIteration:
                    return
                except Exception as exc:  # corrupt chunk: CRC, decompression, bad record
                    raise self._corrupt(exc) from exc
                yield item

    def _indexed_times(self, channel_id: int, start_ns: int | None = None,
                       end_ns: int | None = None) -> np.ndarray | None:
        """Sorted log times of a channel from the per-chunk MessageIndex records (nothing decompressed), or None
        if the file lacks them; with a window, only ``start_ns <= t <= end_ns`` (only the chunks that overlap it
        are looked at)."""
        window = start_ns is not None
        chunks = [ci for ci in self._summary.chunk_indexes
                  if not window or (ci.message_end_time >= start_ns and ci.message_start_time <= end_ns)]
        offsets = [ci.message_index_offsets.get(channel_id) for ci in chunks]
        if (not offsets and not window) or any(not ci.message_index_offsets for ci in chunks):
            return None
        parts = []
        try:
            with open(self.path, "rb") as fh:
                for off in offsets:
                    if off is None:
                        continue
                    fh.seek(off)
                    opcode, _length, cid, nbytes = struct.unpack("<BQHI", fh.read(15))
                    if opcode != _MESSAGE_INDEX_OPCODE or cid != channel_id:
                        return None
                    parts.append(np.frombuffer(fh.read(nbytes), dtype="<u8").reshape(-1, 2)[:, 0])
        except (struct.error, ValueError, OSError):
            return None
        times = np.sort(np.concatenate(parts).astype(np.int64)) if parts else np.zeros(0, np.int64)
        if window:
            return times[(times >= start_ns) & (times <= end_ns)]
        if self._counts is not None and len(times) != self._counts.get(channel_id, 0):
            return None
        return times

    def _count(self, channel_id: int) -> int:
        """Messages on a channel: from the statistics record, else whether a first message exists (0 or 1)."""
        if self._counts is not None:
            return self._counts.get(channel_id, 0)
        return int(self._first(self._summary.channels[channel_id].topic) is not None)

    def _first(self, topic: str) -> Message | None:
        for _, _, message in self._iter([topic]):
            return message
        return None

    # ------------------------------------------------------------------ topics

    def _classify(self, channel: Channel, peek: bool | None = None) -> _ChannelInfo:
        """Kind of a channel from its schema name; raw images (and ROS compressed images, which may be
        compressedDepth) are peeked at their first message unless ``peek`` is False (default: not under
        ``/gt/`` or ``/longdpm/``)."""
        schema = self._summary.schemas.get(channel.schema_id)
        name = schema.name if schema is not None else ""
        enc = channel.message_encoding
        base = dict(id=channel.id, topic=channel.topic, schema_name=name or "(no schema)", message_encoding=enc)
        readable = (name.startswith("foxglove.") and enc in ("protobuf", "json")) or \
                   (name.startswith("sensor_msgs/msg/") and enc == "cdr")
        if name not in CALIBRATION_SCHEMAS + COMPRESSED_SCHEMAS + RAW_SCHEMAS:
            return _ChannelInfo(**base, kind=None, detail="")
        if not readable:
            return _ChannelInfo(**base, kind=None, detail=f"unsupported message encoding {enc!r}")
        if self._counts is not None and not self._counts.get(channel.id):
            return _ChannelInfo(**base, kind="empty", detail="")
        if name in CALIBRATION_SCHEMAS:
            return _ChannelInfo(**base, kind="calibration", detail="")
        if name == "foxglove.CompressedImage":
            return _ChannelInfo(**base, kind="colour", detail="")
        if peek is False or (peek is None and channel.topic.startswith(IGNORED_PREFIXES)):
            return _ChannelInfo(**base, kind=None, detail="")
        first = self._first(channel.topic)
        if first is None:
            return _ChannelInfo(**base, kind="empty", detail="")
        try:
            msg = self._decoder(channel.id)(first.data)
            detail = str(field(msg, "format" if name in COMPRESSED_SCHEMAS else "encoding"))
        except Exception as exc:
            if peek:  # a topic the user named: say why it cannot be used
                raise self._undecodable(channel.topic, base["schema_name"], first.log_time, exc) from exc
            return _ChannelInfo(**base, kind=None, detail="first message undecodable")
        if name in COMPRESSED_SCHEMAS:
            return _ChannelInfo(**base, kind="depth" if "compresseddepth" in detail.lower() else "colour",
                                detail=detail)
        kind = "colour" if detail in COLOUR_ENCODINGS else "depth" if detail in DEPTH_ENCODINGS else None
        return _ChannelInfo(**base, kind=kind, detail=detail)

    def _resolve(self, role: str, kind: str, requested: str | None, required: bool) -> str | None:
        flag = _ROLE_FLAG[role]
        candidates = sorted(c.topic for c in self._channels.values()
                            if c.kind == kind and not c.topic.startswith(IGNORED_PREFIXES))
        if requested is not None:
            channel = next((c for c in self._summary.channels.values() if c.topic == requested), None)
            if channel is None:
                raise InputError(f"{role} topic {requested!r} ({flag}) is not in {self.path}; "
                                 f"its topics are: {self._listing()}")
            info = self._channels[requested] = self._classify(channel, peek=True)
            if info.kind not in (kind, "empty"):
                what = f"{info.schema_name} ({info.message_encoding}{', ' + info.detail if info.detail else ''})"
                raise InputError(f"{role} topic {requested!r} ({flag}) carries {what}, which is not a supported "
                                 f"{role} stream; {role} candidates in the log: {', '.join(candidates) or 'none'}")
            return requested
        if len(candidates) == 1:
            return candidates[0]
        if len(candidates) > 1:
            raise InputError(f"{self.path} has several {role} topics: {', '.join(candidates)}; "
                             f"pass {flag} to choose one")
        if not required:
            return None
        empty = sorted(c.topic for c in self._channels.values() if c.kind == "empty"
                       and c.schema_name not in CALIBRATION_SCHEMAS and not c.topic.startswith(IGNORED_PREFIXES))
        if empty:
            raise InputError(f"{self.path} has no messages on image topic {', '.join(empty)}; "
                             f"pass --image-topic with a topic that has frames ({self._listing()})")
        raise InputError(f"{self.path} has no image topic (foxglove.CompressedImage/RawImage or "
                         f"sensor_msgs/msg/Image/CompressedImage with a colour encoding); its topics are: "
                         f"{self._listing()}; record one or pass --image-topic")

    def _listing(self) -> str:
        items = [f"{c.topic} ({c.schema_name}{', ' + c.detail if c.detail else ''})"
                 for c in sorted(self._channels.values(), key=lambda c: c.topic)]
        return ", ".join(items) or "none"

    # ------------------------------------------------------------------ decoding

    def _decoder(self, channel_id: int) -> Callable[[bytes], Any]:
        if channel_id not in self._decoders:
            channel = self._summary.channels[channel_id]
            schema = self._summary.schemas.get(channel.schema_id)
            if channel.message_encoding == "json":
                fn = json.loads
            else:  # fresh factories: their class caches are keyed by schema id, which is per file
                fn = (ProtobufDecoderFactory().decoder_for(channel.message_encoding, schema)
                      or Ros2DecoderFactory().decoder_for(channel.message_encoding, schema))
            if fn is None:
                raise InputError(f"{self.path}: topic {channel.topic!r} uses message encoding "
                                 f"{channel.message_encoding!r}, which longdpm cannot decode")
            self._decoders[channel_id] = fn
        return self._decoders[channel_id]

    def _undecodable(self, topic: str, schema: str, log_time: int, exc: BaseException) -> InputError:
        return InputError(f"{self.path}: cannot decode the {schema} on {topic!r} at log time {log_time} ns "
                          f"({exc}); the payload is corrupt or in an unsupported format (colour: jpeg/png or raw "
                          f"{'/'.join(COLOUR_ENCODINGS)}; depth: {'/'.join(DEPTH_ENCODINGS)} or compressedDepth)")

    def _decode(self, topic: str, message: Message) -> np.ndarray:
        """Colour (H, W, 3) uint8 RGB or depth (H, W) float32 metres, per the channel's kind."""
        info = self._channels[topic]
        try:
            msg = self._decoder(info.id)(message.data)
            if info.kind == "depth":
                return depth_array(msg, info.schema_name)
            return colour_array(msg, info.schema_name)
        except InputError:
            raise
        except Exception as exc:
            raise self._undecodable(topic, info.schema_name, message.log_time, exc) from exc

    def _load_calibration(self, start_ns: int, end_ns: int) -> None:
        """The calibrations the frames in [start, end] use: the nearest valid one in [start - 1 s, end + 1 s], else
        the nearest one before or after. Reading only that window keeps a chunk's read cost independent of the
        video length; with message indexes only the nearest messages are decompressed (and kept for the next
        call), not the whole window, whose chunks may also carry ground truth."""
        topic = self.selection.calibration_topic
        window = 1_000_000_000
        candidates = self._indexed_times(self._channels[topic].id, start_ns - window, end_ns + window)
        if candidates is None or len(candidates) == 0:
            self._calibration = self._calibration_from(self._calibration_messages(start_ns, end_ns, window))
            return
        if len(self._cal_cache) > _CAL_CACHE_MAX:
            self._cal_cache.clear()  # bounded: memory stays flat in video length (before this call's lookups)
        frames = self.frame_times()
        wanted = np.unique(np.concatenate([frames[(frames >= start_ns) & (frames <= end_ns)], [start_ns, end_ns]]))
        while True:  # the nearest candidate of every wanted time; an invalid one leaves the candidates
            need = {int(candidates[nearest_index(candidates, int(t))]) for t in wanted} if len(candidates) else set()
            self._decode_calibrations(sorted(t for t in need if t not in self._cal_cache))
            invalid = [t for t in need if not self._cal_cache[t]]
            if not invalid:
                break
            candidates = candidates[~np.isin(candidates, invalid)]
        pairs = [(t, c) for t in sorted(need) for c in self._cal_cache[t]]
        self._calibration = (np.array([t for t, _ in pairs], dtype=np.int64), [c for _, c in pairs])

    def _calibration_messages(self, start_ns: int, end_ns: int, window: int) -> list[Message]:
        """Every calibration message in the window, else the nearest one before and after (a file without
        message indexes, or no calibration near the range)."""
        topic = self.selection.calibration_topic
        messages = list(m for _, _, m in self._iter([topic], start_ns - window, end_ns + window))
        if not messages:
            before = next(self._iter_reverse([topic], start_ns), None)
            after = next((m for _, _, m in self._iter([topic], end_ns, None)), None)
            messages = [m for m in (before, after) if m is not None]
        return messages

    def _decode_calibrations(self, times: list[int]) -> None:
        """Decode the calibration messages at exactly these log times (one pass) into ``_cal_cache``."""
        if not times:
            return
        wanted = set(times)
        for t in times:
            self._cal_cache[t] = []
        for _, _, message in self._iter([self.selection.calibration_topic], times[0], times[-1]):
            if message.log_time in wanted:
                parsed = self._parse_calibration(message)
                if parsed is not None:
                    self._cal_cache[message.log_time].append(parsed)

    def _calibration_from(self, messages: list[Message]) -> tuple[np.ndarray, list]:
        times, Ks = [], []
        for message in messages:
            parsed = self._parse_calibration(message)
            if parsed is not None:
                times.append(message.log_time)
                Ks.append(parsed)
        return np.array(times, dtype=np.int64), Ks

    def _parse_calibration(self, message: Message) -> tuple[np.ndarray, tuple[int, int]] | None:
        """(K, (width, height)) of one calibration message; None for an uncalibrated one."""
        topic = self.selection.calibration_topic
        try:
            msg = self._decoder(self._channels[topic].id)(message.data)
            K = np.asarray(field(msg, "K", "k"), dtype=np.float64).reshape(3, 3)
            size = (int(field(msg, "width") or 0), int(field(msg, "height") or 0))
        except Exception as exc:
            raise self._undecodable(topic, self._channels[topic].schema_name, message.log_time, exc) from exc
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            return None  # ROS: an all-zero K means "uncalibrated"
        K.setflags(write=False)
        return K, size

    def _iter_reverse(self, topics: list[str], end_ns: int) -> Iterator[Message]:
        """Messages at or before ``end_ns``, newest first (for the nearest earlier calibration)."""
        with open(self.path, "rb") as fh:
            reader = make_reader(fh, validate_crcs=True)
            if hasattr(reader, "_summary"):
                reader._summary = self._summary
            try:
                for _, _, message in reader.iter_messages(topics=topics, ending_at=end_ns, log_time_order=True,
                                                          reverse=True):
                    yield message
            except Exception as exc:
                raise self._corrupt(exc) from exc

    def _K_at(self, t: int, shape: tuple[int, ...]) -> np.ndarray | None:
        topic = self.selection.calibration_topic
        if topic is None:
            return None
        if self._calibration is None:
            self._load_calibration(t, t)
        times, Ks = self._calibration
        j = nearest_index(times, t)
        if j is None:
            return None
        K, (w, h) = Ks[j]
        if w and h and (w, h) != (shape[1], shape[0]):
            raise InputError(f"{self.path}: calibration topic {topic!r} is for {w}x{h} images but image topic "
                             f"{self.selection.image_topic!r} is {shape[1]}x{shape[0]}; pass --calibration-topic "
                             f"with the colour camera's calibration")
        return K

    def _depth_tolerance_ns(self) -> int | None:
        """Half the median frame period; None (any distance) for a single-frame log."""
        times = self.frame_times()
        return None if len(times) < 2 else int(np.median(np.diff(times)) // 2)


def nearest_index(times: np.ndarray, t: int) -> int | None:
    """Index of the sorted ``times`` entry nearest ``t`` (earlier wins ties), None if empty."""
    if len(times) == 0:
        return None
    i = int(np.searchsorted(times, t))
    if i == 0:
        return 0
    if i == len(times):
        return i - 1
    return i if times[i] - t < t - times[i - 1] else i - 1


__all__ = ["Frame", "SourceLog", "TopicSelection"]
