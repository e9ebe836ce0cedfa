"""Tiny MCAP input logs of every kind :mod:`stages.io.source_log` reads, for tests.

:class:`LogWriter` writes any mix of Foxglove (protobuf or JSON) and ROS 2 (CDR) channels into one file;
:func:`write_video_log` writes a whole small RGB-D video of a chosen kind and returns the ground truth.

    truth = write_video_log(tmp_path / "v.mcap", image="ros.bgr8", depth="ros.16UC1", calibration="ros")
    truth.times, truth.rgb[i], truth.depth_m[i], truth.K
"""

from __future__ import annotations

import base64
import json
import struct
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema as register_protobuf_schema
from mcap_ros2._dynamic import serialize_dynamic
from rosbags.typesys import Stores, get_typestore

from schemas import foxglove as fx

W, H = 32, 24
BASE_NS = 1_700_000_000_000_000_000
PERIOD_NS = 33_333_333
K_DEFAULT = np.array([[30.0, 0.0, 15.5], [0.0, 31.0, 11.5], [0.0, 0.0, 1.0]])

#: kinds accepted by :func:`write_video_log`
IMAGE_KINDS = ("foxglove.jpeg", "foxglove.png", "foxglove.rgb8", "foxglove.bgr8", "foxglove.mono8",
               "ros.rgb8", "ros.bgr8", "ros.mono8", "ros.jpeg", "ros.png")
DEPTH_KINDS = ("foxglove.32FC1", "foxglove.16UC1", "ros.32FC1", "ros.16UC1", "ros.compressedDepth")
CALIBRATION_KINDS = ("foxglove", "ros")

_JSON_SCHEMA = json.dumps({"type": "object"}).encode()
_ROS_STORE = None


def frame_time(i: int) -> int:
    """Log time (ns) of frame ``i``."""
    return BASE_NS + i * PERIOD_NS


def rgb_pattern(i: int = 0, w: int = W, h: int = H) -> np.ndarray:
    """(h, w, 3) uint8 smooth colour gradients shifted by ``i`` (JPEG-friendly, distinct per channel)."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    r = 40 + 6 * x + 3 * i
    g = 30 + 8 * y + 2 * i
    b = 200 - 3 * x - 2 * y + i
    return np.clip(np.stack([r, g, b], axis=-1), 0, 255).astype(np.uint8)


def depth_pattern(i: int = 0, w: int = W, h: int = H) -> np.ndarray:
    """(h, w) float32 metres in [0.5, 4], with millimetre-exact values and an invalid (0) corner."""
    y, x = np.mgrid[0:h, 0:w]
    d = (500 + 50 * x + 30 * y + 7 * i).astype(np.float32) / 1000.0
    d[:2, :2] = 0.0
    return d


def encode_image(rgb: np.ndarray, fmt: str = "jpeg", quality: int = 95) -> bytes:
    """JPEG / PNG bytes of an RGB (h, w, 3) or grey (h, w) uint8 image."""
    img = rgb[:, :, ::-1] if rgb.ndim == 3 else rgb
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if fmt == "jpeg" else []
    ok, buf = cv2.imencode(".jpg" if fmt == "jpeg" else ".png", np.ascontiguousarray(img), params)
    assert ok
    return buf.tobytes()


def _ros_store():
    global _ROS_STORE
    if _ROS_STORE is None:
        _ROS_STORE = get_typestore(Stores.ROS2_HUMBLE)
    return _ROS_STORE


def _stamp(t: int) -> dict:
    return {"sec": t // 10**9, "nsec": t % 10**9}


def _ros_header(t: int, frame_id: str) -> dict:
    return {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": frame_id}


class LogWriter:
    """Context manager writing one tiny MCAP with any mix of Foxglove protobuf / JSON and ROS 2 CDR channels.

    ``chunk_size`` is small by default so that even a tiny log spans several chunks (exercising the index);
    ``writer_options`` go to :class:`mcap.writer.Writer` (e.g. ``index_types=IndexType.CHUNK`` for a file without
    message indexes, ``use_statistics=False``, ``use_chunking=False``).
    """

    def __init__(self, path: str | Path, chunk_size: int = 4096, compression: str = "zstd", **writer_options):
        self._fh = open(path, "wb")
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
        self._w = Writer(self._fh, chunk_size=chunk_size, compression=comp, **writer_options)
        self._w.start(profile="", library="longdpm-tests")
        self._schemas: dict[tuple[str, str], int] = {}
        self._channels: dict[str, int] = {}
        self._ros_encoders: dict[str, object] = {}

    def __enter__(self) -> "LogWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.finish()
        else:
            self._fh.close()

    def finish(self) -> None:
        if not self._fh.closed:
            self._w.finish()
            self._fh.close()

    # ---- low level

    def _channel(self, topic: str, schema_key: tuple[str, str], make_schema, message_encoding: str) -> int:
        if topic not in self._channels:
            if schema_key not in self._schemas:
                self._schemas[schema_key] = make_schema()
            self._channels[topic] = self._w.register_channel(topic, message_encoding, self._schemas[schema_key])
        return self._channels[topic]

    def add(self, topic: str, t: int, data: bytes, *, schema_name: str, message_encoding: str,
            schema_encoding: str, schema_data: bytes = b"") -> None:
        """A raw payload on a channel of any schema (for malformed or unsupported messages)."""
        cid = self._channel(topic, (schema_name, message_encoding),
                            lambda: self._w.register_schema(schema_name, schema_encoding, schema_data),
                            message_encoding)
        self._w.add_message(cid, log_time=int(t), publish_time=int(t), data=data)

    def protobuf(self, topic: str, t: int, msg) -> None:
        name = msg.DESCRIPTOR.full_name
        cid = self._channel(topic, (name, "protobuf"), lambda: register_protobuf_schema(self._w, type(msg)),
                            "protobuf")
        self._w.add_message(cid, log_time=int(t), publish_time=int(t), data=msg.SerializeToString())

    def json(self, topic: str, t: int, schema_name: str, obj: dict) -> None:
        cid = self._channel(topic, (schema_name, "json"),
                            lambda: self._w.register_schema(schema_name, "jsonschema", _JSON_SCHEMA), "json")
        self._w.add_message(cid, log_time=int(t), publish_time=int(t), data=json.dumps(obj).encode())

    def ros(self, topic: str, t: int, type_name: str, obj: dict) -> None:
        msgdef = _ros_store().generate_msgdef(type_name, ros_version=2)[0]
        cid = self._channel(topic, (type_name, "cdr"),
                            lambda: self._w.register_schema(type_name, "ros2msg", msgdef.encode()), "cdr")
        if type_name not in self._ros_encoders:
            self._ros_encoders[type_name] = serialize_dynamic(type_name, msgdef)[type_name]
        self._w.add_message(cid, log_time=int(t), publish_time=int(t), data=self._ros_encoders[type_name](obj))

    # ---- Foxglove

    def foxglove_compressed(self, topic: str, t: int, rgb: np.ndarray | None, fmt: str = "jpeg", *,
                            encoding: str = "protobuf", data: bytes | None = None, frame_id: str = "camera") -> None:
        """foxglove.CompressedImage of ``rgb`` (or the given ``data`` bytes verbatim)."""
        payload = encode_image(rgb, fmt) if data is None else data
        if encoding == "protobuf":
            self.protobuf(topic, t, fx.compressed_image(payload, fmt, frame_id, t))
        else:
            self.json(topic, t, "foxglove.CompressedImage", {"timestamp": _stamp(t), "frame_id": frame_id,
                      "format": fmt, "data": base64.b64encode(payload).decode()})

    def foxglove_raw(self, topic: str, t: int, array: np.ndarray, image_encoding: str, *,
                     encoding: str = "protobuf", frame_id: str = "camera") -> None:
        """foxglove.RawImage; ``image_encoding`` rgb8, bgr8, mono8, 16UC1 or 32FC1 (array already in it)."""
        arr = np.ascontiguousarray(array)
        if encoding == "protobuf":
            self.protobuf(topic, t, fx.raw_image(arr, image_encoding, frame_id, t))
        else:
            h, w = arr.shape[:2]
            self.json(topic, t, "foxglove.RawImage", {"timestamp": _stamp(t), "frame_id": frame_id, "width": w,
                      "height": h, "encoding": image_encoding, "step": arr.strides[0],
                      "data": base64.b64encode(arr.tobytes()).decode()})

    def foxglove_calibration(self, topic: str, t: int, K: np.ndarray = K_DEFAULT, width: int = W, height: int = H,
                             *, encoding: str = "protobuf", frame_id: str = "camera") -> None:
        if encoding == "protobuf":
            self.protobuf(topic, t, fx.camera_calibration(K, width, height, frame_id, t))
        else:
            P = np.zeros((3, 4))
            P[:, :3] = K
            self.json(topic, t, "foxglove.CameraCalibration", {"timestamp": _stamp(t), "frame_id": frame_id,
                      "width": width, "height": height, "distortion_model": "plumb_bob", "D": [0.0] * 5,
                      "K": [float(v) for v in np.ravel(K)], "R": [1, 0, 0, 0, 1, 0, 0, 0, 1],
                      "P": [float(v) for v in P.ravel()]})

    # ---- ROS 2

    def ros_image(self, topic: str, t: int, array: np.ndarray, image_encoding: str, *, pad: int = 0,
                  bigendian: bool = False, frame_id: str = "camera_optical") -> None:
        """sensor_msgs/msg/Image; ``pad`` extra bytes per row (step > width * bpp); big-endian if asked."""
        arr = np.ascontiguousarray(array)
        if bigendian:
            arr = arr.astype(arr.dtype.newbyteorder(">"))
        h, w = arr.shape[:2]
        rows = arr.reshape(h, -1).view(np.uint8)
        if pad:
            rows = np.concatenate([rows, np.full((h, pad), 0xAB, np.uint8)], axis=1)
        self.ros(topic, t, "sensor_msgs/msg/Image", {"header": _ros_header(t, frame_id), "height": h, "width": w,
                 "encoding": image_encoding, "is_bigendian": int(bigendian), "step": rows.shape[1],
                 "data": rows.tobytes()})

    def ros_compressed(self, topic: str, t: int, rgb: np.ndarray | None, fmt: str = "jpeg", *,
                       data: bytes | None = None, frame_id: str = "camera_optical") -> None:
        """sensor_msgs/msg/CompressedImage as image_transport writes it (format "rgb8; jpeg compressed bgr8")."""
        payload = encode_image(rgb, fmt) if data is None else data
        self.ros(topic, t, "sensor_msgs/msg/CompressedImage", {"header": _ros_header(t, frame_id),
                 "format": f"rgb8; {fmt} compressed bgr8", "data": payload})

    def ros_compressed_depth(self, topic: str, t: int, depth_m: np.ndarray, *, float32: bool = False,
                             frame_id: str = "camera_optical") -> None:
        """sensor_msgs/msg/CompressedImage as compressed_depth_image_transport writes it: a 12-byte header
        (format, depthQuantA, depthQuantB) + a 16-bit PNG of millimetres ("16UC1; compressedDepth png") or,
        with ``float32``, of quantised inverse depth ("32FC1; compressedDepth png", defaults z0=100, max=10 m)."""
        if float32:
            qa = 100.0 * 101.0
            qb = 1.0 - qa / 10.0
            inv = np.where(depth_m > 0, qa / np.maximum(depth_m, 1e-6) + qb, 0.0)
            raw, fmt = np.clip(np.round(inv), 0, 65535).astype(np.uint16), "32FC1; compressedDepth png"
        else:
            qa = qb = 0.0
            raw, fmt = np.round(depth_m * 1000.0).astype(np.uint16), "16UC1; compressedDepth png"
        ok, png = cv2.imencode(".png", raw)
        assert ok
        payload = struct.pack("<iff", 0, qa, qb) + png.tobytes()
        self.ros(topic, t, "sensor_msgs/msg/CompressedImage", {"header": _ros_header(t, frame_id),
                 "format": fmt, "data": payload})

    def ros_camera_info(self, topic: str, t: int, K: np.ndarray = K_DEFAULT, width: int = W, height: int = H, *,
                        frame_id: str = "camera_optical") -> None:
        P = np.zeros((3, 4))
        P[:, :3] = K
        self.ros(topic, t, "sensor_msgs/msg/CameraInfo", {"header": _ros_header(t, frame_id), "height": height,
                 "width": width, "distortion_model": "plumb_bob", "d": [0.0] * 5,
                 "k": [float(v) for v in np.ravel(K)], "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
                 "p": [float(v) for v in P.ravel()], "binning_x": 0, "binning_y": 0,
                 "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}})


@dataclass
class VideoTruth:
    """What :func:`write_video_log` wrote. ``rgb`` (h, w, 3) uint8 as stored (mono8: grey replicated);
    ``depth_m`` (h, w) float32 or None per frame."""

    path: Path
    times: np.ndarray
    rgb: list[np.ndarray]
    depth_m: list[np.ndarray | None] = field(default_factory=list)
    K: np.ndarray | None = None
    image_topic: str = ""
    depth_topic: str | None = None
    calibration_topic: str | None = None


def write_video_log(path: str | Path, n: int = 4, image: str = "foxglove.jpeg", depth: str | None = None,
                    calibration: str | None = None, *, encoding: str = "protobuf", w: int = W, h: int = H,
                    image_topic: str = "/camera/color", depth_topic: str = "/camera/depth",
                    calibration_topic: str = "/camera/calibration", depth_offset_ns: int = 0,
                    K: np.ndarray = K_DEFAULT, chunk_size: int = 4096, **writer_options) -> VideoTruth:
    """Write an ``n``-frame video: ``image`` in :data:`IMAGE_KINDS`, ``depth`` in :data:`DEPTH_KINDS` (at
    frame time + ``depth_offset_ns``), ``calibration`` in :data:`CALIBRATION_KINDS` (one message before the
    first frame). ``encoding`` (protobuf or json) applies to Foxglove channels; ``writer_options`` as for
    :class:`LogWriter`."""
    family, fmt = image.split(".")
    truth = VideoTruth(path=Path(path), times=np.array([frame_time(i) for i in range(n)], np.int64), rgb=[],
                       K=None if calibration is None else np.asarray(K, np.float64), image_topic=image_topic,
                       depth_topic=depth_topic if depth else None,
                       calibration_topic=calibration_topic if calibration else None)
    with LogWriter(path, chunk_size=chunk_size, **writer_options) as lw:
        if calibration == "foxglove":
            lw.foxglove_calibration(calibration_topic, frame_time(0) - 1000, K, w, h, encoding=encoding)
        elif calibration == "ros":
            lw.ros_camera_info(calibration_topic, frame_time(0) - 1000, K, w, h)
        for i, t in enumerate(truth.times.tolist()):
            rgb = rgb_pattern(i, w, h)
            if fmt == "mono8":
                grey = rgb[:, :, 1]
                rgb = np.repeat(grey[:, :, None], 3, axis=2)
                stored, enc = grey, "mono8"
            elif fmt == "bgr8":
                stored, enc = rgb[:, :, ::-1], "bgr8"
            else:
                stored, enc = rgb, fmt
            if family == "foxglove" and fmt in ("jpeg", "png"):
                lw.foxglove_compressed(image_topic, t, rgb, fmt, encoding=encoding)
            elif family == "foxglove":
                lw.foxglove_raw(image_topic, t, stored, enc, encoding=encoding)
            elif fmt in ("jpeg", "png"):
                lw.ros_compressed(image_topic, t, rgb, fmt)
            else:
                lw.ros_image(image_topic, t, stored, enc)
            truth.rgb.append(rgb)
            if depth is None:
                truth.depth_m.append(None)
                continue
            d = depth_pattern(i, w, h)
            dfam, denc = depth.split(".")
            td = t + depth_offset_ns
            if denc == "compressedDepth":
                lw.ros_compressed_depth(depth_topic, td, d)
            else:
                arr = np.round(d * 1000).astype(np.uint16) if denc == "16UC1" else d
                if dfam == "foxglove":
                    lw.foxglove_raw(depth_topic, td, arr, denc, encoding=encoding)
                else:
                    lw.ros_image(depth_topic, td, arr, denc)
            truth.depth_m.append(d)
    return truth
