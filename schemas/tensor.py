"""``longdpm.tensor``: the message encoding of dense arrays (point maps, confidences) inside MCAP.

A message is ``uint32 little-endian header length | JSON header | raw C-order array bytes``. The header holds
``dtype`` (numpy str, little-endian), ``shape`` and any extra keys (e.g. ``source_frame``, ``target_frame``).
Channels with this encoding have no schema, so Foxglove lists them without trying to decode them; every dense
channel has a Foxglove-viewable preview beside it.
"""

from __future__ import annotations

import json
import struct
from typing import Any

import numpy as np

MESSAGE_ENCODING = "longdpm.tensor"


def encode_tensor(array: np.ndarray, **meta: Any) -> bytes:
    """Serialise ``array`` plus JSON-able ``meta`` into one message payload."""
    arr = np.ascontiguousarray(array)
    if arr.dtype.byteorder == ">":
        arr = arr.astype(arr.dtype.newbyteorder("<"))
    header = json.dumps({"dtype": arr.dtype.str, "shape": list(arr.shape), **meta}, sort_keys=True).encode()
    return struct.pack("<I", len(header)) + header + arr.tobytes()


def decode_tensor(data: bytes) -> tuple[np.ndarray, dict[str, Any]]:
    """Inverse of :func:`encode_tensor`; returns ``(array, header)``. The array is a read-only view."""
    (n,) = struct.unpack_from("<I", data, 0)
    header = json.loads(bytes(data[4 : 4 + n]))
    arr = np.frombuffer(data, dtype=np.dtype(header["dtype"]), offset=4 + n)
    return arr.reshape(header["shape"]), header
