"""Colour and depth image messages as arrays: ``foxglove.CompressedImage`` / ``RawImage`` (protobuf, or JSON with
base64 ``data``) and ROS 2 ``sensor_msgs/msg/Image`` / ``CompressedImage`` (CDR), including ROS
``compressedDepth`` (pure decoding: the messages come decoded by their schema, no file is read)."""

from __future__ import annotations

import base64
import struct
from typing import Any

import cv2
import numpy as np

COMPRESSED_SCHEMAS = ("foxglove.CompressedImage", "sensor_msgs/msg/CompressedImage")
RAW_SCHEMAS = ("foxglove.RawImage", "sensor_msgs/msg/Image")
COLOUR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")
DEPTH_ENCODINGS = ("32FC1", "16UC1")
_RAW_LAYOUT = {"rgb8": ("u1", 3), "bgr8": ("u1", 3), "rgba8": ("u1", 4), "bgra8": ("u1", 4), "mono8": ("u1", 1),
               "32FC1": ("f4", 1), "16UC1": ("u2", 1)}


class Undecodable(Exception):
    """A payload that is not a valid image / calibration (turned into an InputError with context)."""


def field(msg: Any, *names: str) -> Any:
    """A field of a decoded message: protobuf / CDR object attribute or JSON dict key (first name present)."""
    for n in names:
        if isinstance(msg, dict):
            if n in msg:
                return msg[n]
        elif hasattr(msg, n):
            return getattr(msg, n)
    raise Undecodable(f"no field {'/'.join(names)}")


def has_field(msg: Any, name: str) -> bool:
    return name in msg if isinstance(msg, dict) else hasattr(msg, name)


def payload(msg: Any) -> bytes:
    data = field(msg, "data")
    if isinstance(data, str):  # JSON encoding: base64
        return base64.b64decode(data)
    return bytes(data)


def raw_array(msg: Any) -> tuple[np.ndarray, str]:
    """(H, W, C) array of a RawImage / sensor_msgs Image honouring ``step`` and ``is_bigendian``."""
    encoding = str(field(msg, "encoding"))
    if encoding not in _RAW_LAYOUT:
        raise Undecodable(f"unsupported raw encoding {encoding!r}")
    code, c = _RAW_LAYOUT[encoding]
    w, h = int(field(msg, "width")), int(field(msg, "height"))
    big = bool(field(msg, "is_bigendian")) if has_field(msg, "is_bigendian") else False
    dtype = np.dtype(code).newbyteorder(">" if big else "<")
    data = payload(msg)
    step = int(field(msg, "step") or 0) or w * c * dtype.itemsize
    if w <= 0 or h <= 0 or step < w * c * dtype.itemsize or len(data) < step * (h - 1) + w * c * dtype.itemsize:
        raise Undecodable(f"{len(data)} bytes do not hold a {w}x{h} {encoding} image with step {step}")
    arr = np.ndarray((h, w, c), dtype=dtype, buffer=data, strides=(step, c * dtype.itemsize, dtype.itemsize))
    return arr.astype(dtype.newbyteorder("="), copy=True), encoding


def colour_array(msg: Any, schema_name: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a compressed or raw colour image."""
    if schema_name in COMPRESSED_SCHEMAS:
        img = cv2.imdecode(np.frombuffer(payload(msg), np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise Undecodable(f"OpenCV cannot decode the {field(msg, 'format')!r} payload")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)  # the same bytes as img[:, :, ::-1], 10x faster
    arr, encoding = raw_array(msg)
    if encoding == "mono8":
        return np.repeat(arr, 3, axis=2)
    rgb = arr[:, :, 2::-1] if encoding.startswith("bgr") else arr[:, :, :3]
    return np.ascontiguousarray(rgb)


def depth_array(msg: Any, schema_name: str) -> np.ndarray:
    """(H, W) float32 metres, 0 where invalid (NaN, inf, negative)."""
    if schema_name in COMPRESSED_SCHEMAS:  # ROS compressed_depth_image_transport: 12-byte header + PNG
        fmt = str(field(msg, "format"))
        data = payload(msg)
        if "png" not in fmt.lower() or len(data) <= 12:
            raise Undecodable(f"unsupported compressedDepth format {fmt!r} (only png)")
        _, qa, qb = struct.unpack("<iff", data[:12])
        raw = cv2.imdecode(np.frombuffer(data, np.uint8, offset=12), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.ndim != 2:
            raise Undecodable("the compressedDepth PNG does not decode to one channel")
        if fmt.split(";")[0].strip() == "32FC1":  # quantised inverse depth
            with np.errstate(divide="ignore"):
                depth = np.where(raw > 0, qa / (raw.astype(np.float32) - qb), 0.0)
        else:
            depth = raw.astype(np.float32) / 1000.0
    else:
        arr, encoding = raw_array(msg)
        if encoding not in DEPTH_ENCODINGS:
            raise Undecodable(f"{encoding!r} is not a depth encoding")
        depth = arr[:, :, 0].astype(np.float32)
        if encoding == "16UC1":
            depth /= 1000.0
    depth = np.asarray(depth, dtype=np.float32)
    depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    return depth
