"""``longdpm.tensor``: the message encoding of dense arrays (point maps, confidences) inside MCAP.

A message is ``uint32 little-endian header length | JSON header | array bytes``. The header holds ``dtype``
(numpy str, little-endian: the dtype of the *decoded* array), ``shape``, ``codec`` and any extra keys (e.g.
``source_frame``, ``target_frame``). Codecs:

- ``raw`` (also when the header has no codec): C-order bytes of the array.
- ``f16s``: float16, byte-shuffled (all low bytes, then all high bytes, so the file's zstd sees the slowly
  varying high bytes together). Error bound per value: ``|x' - x| <= 2**-11 * |x|`` (float16 round-to-nearest)
  plus ``2**-25`` absolute below float16's normal range. Used when every value is finite and ``|x| <= 65000``,
  else the array is stored ``raw``.
- ``qdelta``: for a point map P_i(t) against its reference P_i(i) (decoded, float32): int16 steps
  ``q = round((P - R) / step)`` with ``step = eps * ||R||`` per pixel, byte-shuffled. Error bound per
  coordinate: ``eps / 2 * ||R||`` (plus float32 rounding); with the default ``eps = 2**-9`` that is
  ``2**-10 * ||R||`` (9.8e-4 of the source pixel's distance from the chunk origin, about its depth). Static pixels move by less than a step
  between times and store zeros, which compress to almost nothing. When a step count would not fit in int16,
  the map is stored f16s instead. Decoding needs the reference: :func:`decode_tensor` takes it. Most steps fit
  in a byte (static pixels move by a few steps, a map is noise around zero), so when at most 1/32 of them do
  not, the map is ``qdelta8``: int8 steps, then the ``"wide"`` others as uint32 flat indices and int16
  values; half the bytes to decompress and no byte planes to interleave, the same decoded floats.
- ``rays``: for a point map P_i(i) in the chunk frame, in camera i (``T_chunk_cam`` and ``K`` in the header):
  each pixel's depth z as float16 and its point's offset from the pixel's ray, (x / z, y / z) minus the ray's
  normalised coordinates, as int16 steps of ``eps`` (default 2**-10), byte-shuffled. A predictor's point lies
  on or near its pixel's ray, so the offsets are small or zero and compress to almost nothing (a depth-sensor
  map is exactly on its rays). Error bound per point: ``|P' - P| <= 2**-11 (2 z + |X|)`` (plus float32
  rounding of the decoded value), X the point in camera i, z its depth: at most 3 x 2**-11 = 1.5e-3 of its
  distance from camera i. Used when the camera is rigid, K is a pinhole matrix, every point is finite,
  2**-14 < z <= 65000 and every step fits int16, else the map is stored f16s. Decoding needs nothing else.
- ``logq``: for positive arrays (confidences): uint16 steps of ``log2(x)`` of size ``delta``, byte-shuffled.
  Relative error bound ``2**(delta / 2) - 1``: 0.27 % for the default ``delta = 2**-7``. Downstream stages use
  confidences through their ordering and relative thresholds, which this keeps. A map's steps usually span
  fewer than 256 values: when at most 1/1024 fall outside the densest 256-step window, the map is ``logq8``,
  uint8 offsets from that window's ``"base"``, the others as ``"wide"`` exceptions as in ``qdelta8``.

The one-byte codecs have their own names so that an older longdpm refuses them (unknown codec) rather than
misreading them as two-byte planes; this version reads both.

Channels with this encoding have no schema, so Foxglove lists them without trying to decode them; every dense
channel has a Foxglove-viewable preview beside it.
"""

from __future__ import annotations

import json
import struct
from functools import lru_cache
from typing import Any

import numpy as np

from pipeline.errors import ArtifactError

MESSAGE_ENCODING = "longdpm.tensor"
F16_MAX = 65000.0
QDELTA_EPS = 2.0 ** -9
LOGQ_DELTA = 2.0 ** -7
RAYS_EPS = 2.0 ** -10


def _pack(header: dict[str, Any], payload: bytes) -> bytes:
    h = json.dumps(header, sort_keys=True).encode()
    return struct.pack("<I", len(h)) + h + payload


def _shuffle(a: np.ndarray) -> bytes:
    """Bytes of a 2-byte array, plane by plane (low bytes, then high bytes)."""
    return np.ascontiguousarray(a).view(np.uint8).reshape(-1, 2).T.tobytes()


def _unshuffle(buf, offset: int, dtype: str, shape: list[int], elements: np.ndarray | None = None) -> np.ndarray:
    """The byte-shuffled 2-byte array of ``shape`` (:func:`_shuffle`), or only its flat ``elements`` (n,)."""
    n = int(np.prod(shape, dtype=np.int64))
    planes = np.frombuffer(buf, dtype=np.uint8, count=2 * n, offset=offset).reshape(2, -1)
    hi, lo = (planes[1], planes[0]) if elements is None else (planes[1][elements], planes[0][elements])
    out = hi.astype("<u2")  # high << 8 | low: whole-plane integer passes, twice as fast as byte scatter
    out <<= 8
    out |= lo
    return out.view(dtype).reshape(shape) if elements is None else out.view(dtype)


# After zstd a wide exception costs about 3 bytes (its index does not compress), while dropping the high-byte
# plane saves a quarter to a third of a qdelta map (the sign of noise around zero fills it) but almost nothing of a
# logq map (its high bytes are nearly constant). Measured on oracle 518x518 and rgbd-flow 640x480 maps: qdelta8
# stays smaller up to ~5 % wide, logq8 at 11 % wide took twice the bytes of logq.
QDELTA8_MAX_WIDE = 32
"""A qdelta map is stored one byte per step when at most 1 / QDELTA8_MAX_WIDE of its steps are wide."""
LOGQ8_MAX_WIDE = 1024
"""A logq map is stored one byte per step when at most 1 / LOGQ8_MAX_WIDE of its steps are wide."""


def _narrow(steps: np.ndarray, offset: int, dtype: str, wide_dtype: str, max_wide: int) -> tuple[bytes, int] | None:
    """(payload, number of wide steps) of integer ``steps`` as one byte each, ``steps - offset`` in ``dtype``
    (``i1`` or ``u1``), then the steps outside that byte's range as uint32 flat indices and ``wide_dtype``
    values (their byte is 0); None when more than 1 / ``max_wide`` of them are wide."""
    flat = steps.reshape(-1)
    info = np.iinfo(dtype)
    small = flat.astype(np.int32) - offset
    wide = np.flatnonzero((small < info.min) | (small > info.max))
    if wide.size > flat.size // max_wide:
        return None
    small[wide] = 0
    return (small.astype(dtype).tobytes() + wide.astype("<u4").tobytes() + flat[wide].astype(wide_dtype).tobytes(),
            int(wide.size))


def _wide(buf, offset: int, n: int, n_wide: int, wide_dtype: str) -> tuple[np.ndarray, np.ndarray]:
    """(flat indices, values) of the wide exceptions after ``n`` one-byte steps."""
    idx = np.frombuffer(buf, "<u4", count=n_wide, offset=offset + n).astype(np.intp)
    return idx, np.frombuffer(buf, wide_dtype, count=n_wide, offset=offset + n + 4 * n_wide)


def encode_tensor(array: np.ndarray, **meta: Any) -> bytes:
    """``raw``: serialise ``array`` plus JSON-able ``meta`` into one message payload, losslessly."""
    arr = np.ascontiguousarray(array)
    if arr.dtype.byteorder == ">":
        arr = arr.astype(arr.dtype.newbyteorder("<"))
    return _pack({"dtype": arr.dtype.str, "shape": list(arr.shape), **meta}, arr.tobytes())


def f16_representable(array: np.ndarray) -> bool:
    return bool(np.isfinite(array).all() and (np.abs(array) <= F16_MAX).all())


def encode_f16(array: np.ndarray, **meta: Any) -> bytes:
    """``f16s`` (float arrays; falls back to ``raw`` outside float16's range). Decodes to float32."""
    if not f16_representable(array):
        return encode_tensor(np.asarray(array, np.float32), **meta)
    h = {"dtype": "<f4", "shape": list(array.shape), "codec": "f16s", **meta}
    return _pack(h, _shuffle(np.asarray(array).astype("<f2")))


def f16_roundtrip(array: np.ndarray) -> np.ndarray:
    """What :func:`encode_f16` then :func:`decode_tensor` give back (the reference a ``qdelta`` map is coded
    against)."""
    a = np.asarray(array)
    return a.astype("<f2").astype(np.float32) if f16_representable(a) else a.astype(np.float32)


def qdelta_step(reference: np.ndarray, eps: float) -> np.ndarray:
    """(H, W, 3) float32 step per pixel, eps * ||R|| (a tiny floor keeps a zero reference decodable), repeated
    over each pixel's coordinates: numpy multiplies by a size-1 last axis seven times slower than by a full one."""
    r = np.asarray(reference, np.float32)
    cols = r.reshape(-1, r.shape[-1])
    with np.errstate(over="ignore"):  # column adds, the order einsum took: 4x faster than einsum over 3 values
        norm = cols[:, 0] * cols[:, 0]
        for c in range(1, cols.shape[1]):
            norm += cols[:, c] * cols[:, c]
    np.sqrt(norm, out=norm)
    np.maximum(norm, np.float32(1e-9), out=norm)
    norm *= np.float32(eps)
    step = np.empty(r.shape, np.float32)
    for col in step.reshape(-1, r.shape[-1]).T:
        col[:] = norm
    return step


def encode_qdelta(array: np.ndarray, reference: np.ndarray, eps: float = QDELTA_EPS,
                  step: np.ndarray | None = None, **meta: Any) -> bytes:
    """``qdelta`` of (H, W, 3) ``array`` against the decoded (H, W, 3) float32 ``reference`` (``step``: its
    precomputed ``qdelta_step(reference, eps)``)."""
    step = qdelta_step(reference, eps) if step is None else step
    q = np.subtract(array, reference, dtype=np.float32)   # float32 holds step counts < 2**24 exactly
    q /= step
    np.rint(q, out=q)
    if not np.abs(q).max(initial=0) <= 32767:             # also false for NaN
        return encode_f16(array, **meta)
    h = {"dtype": "<f4", "shape": list(array.shape), "codec": "qdelta", "eps": eps, **meta}
    q16 = q.astype("<i2")
    narrow = _narrow(q16, 0, "i1", "<i2", QDELTA8_MAX_WIDE)
    if narrow is None:
        return _pack(h, _shuffle(q16))
    return _pack({**h, "codec": "qdelta8", "wide": narrow[1]}, narrow[0])


def encode_logq(array: np.ndarray, delta: float = LOGQ_DELTA, **meta: Any) -> bytes:
    """``logq`` of a positive array (falls back to ``f16s`` if any value is not positive and finite)."""
    a = np.asarray(array, np.float32)
    if not (np.isfinite(a).all() and (a > 0).all()):
        return encode_f16(a, **meta)
    q = np.rint(np.log2(a.astype(np.float64)) / delta) + 32768   # float64: log2 of large values keeps its digits
    h = {"dtype": "<f4", "shape": list(a.shape), "codec": "logq", "delta": delta, **meta}
    codes = np.clip(q, 0, 65535).astype("<u2")
    if codes.size:
        window = np.concatenate([[0], np.cumsum(np.bincount(codes.reshape(-1), minlength=65536))])
        base = int(np.argmax(window[256:] - window[:-256]))  # the densest 256 steps (the first of equals)
        narrow = _narrow(codes, base, "u1", "<u2", LOGQ8_MAX_WIDE)
        if narrow is not None:
            return _pack({**h, "codec": "logq8", "base": base, "wide": narrow[1]}, narrow[0])
    return _pack(h, _shuffle(codes))


def _pinhole(K: np.ndarray) -> bool:
    """K is a finite pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy != 0."""
    K = np.asarray(K, np.float64)
    return bool(K.shape == (3, 3) and np.isfinite(K).all() and K[1, 0] == 0 and (K[2] == [0, 0, 1]).all()
                and K[0, 0] != 0 and K[1, 1] != 0)


def _ray_planes(K: np.ndarray, shape: list[int], pixels: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) float32 normalised ray coordinates (K^-1 [u, v, 1])_x, _y of every pixel (u, v) of a pinhole K
    (or (n,) of the flat pixel indices ``pixels``: the same values).

    In closed form with element-wise operations (no LAPACK inverse, whose last bit may differ between
    machines): the writer and the reader compute the same planes."""
    H, W = shape[:2]
    (fx, s, cx), (_, fy, cy) = np.asarray(K, np.float64)[:2].tolist()
    if pixels is None:
        u, v = np.arange(W, dtype=np.float64)[None], np.arange(H, dtype=np.float64)[:, None]
    else:
        u, v = (pixels % W).astype(np.float64), (pixels // W).astype(np.float64)
    ry = (v - cy) / fy
    rx = (u - cx - s * ry) / fx
    return rx.astype(np.float32), np.broadcast_to(ry, rx.shape).astype(np.float32)


def encode_rays(array: np.ndarray, T_chunk_cam: np.ndarray, K: np.ndarray, eps: float = RAYS_EPS,
                **meta: Any) -> bytes:
    """``rays`` of an (H, W, 3) map seen by the camera at (4, 4) ``T_chunk_cam`` with (3, 3) intrinsics ``K``
    (falls back to ``f16s``: not an (H, W, 3) map, a camera that is not rigid or a K that is not a pinhole
    matrix, points behind or at the camera, non-finite values, steps beyond int16)."""
    T = np.asarray(T_chunk_cam, np.float64)
    Kf = np.asarray(K, np.float64)
    shape = list(np.shape(array))
    R = T[:3, :3] if T.shape == (4, 4) else np.full((3, 3), np.nan)
    # the decoder applies R to what R^T gave: exact only for a rotation
    if not (len(shape) == 3 and shape[2] == 3 and np.isfinite(T).all() and _pinhole(Kf)
            and np.abs(R.T @ R - np.eye(3)).max() <= 1e-6 and np.linalg.det(R) > 0):
        return encode_f16(array, **meta)
    # camera coordinates X = R^T (P - t), plane by plane in float64 (no BLAS, no (H, W, 3) temporaries)
    d = [np.asarray(array[..., k], np.float64) - T[k, 3] for k in range(3)]
    x, y, z = (T[0, c] * d[0] + T[1, c] * d[1] + T[2, c] * d[2] for c in range(3))
    with np.errstate(all="ignore"):
        if not (np.isfinite(x).all() and np.isfinite(y).all() and (z > 2.0 ** -14).all()
                and (z <= F16_MAX).all()):
            return encode_f16(array, **meta)
        rx, ry = _ray_planes(Kf, shape)
        inv = 1.0 / (eps * z)
        qx = np.rint(x * inv - rx / eps)
        qy = np.rint(y * inv - ry / eps)
    if not (np.abs(qx).max(initial=0) <= 32767 and np.abs(qy).max(initial=0) <= 32767):
        return encode_f16(array, **meta)
    planes = np.stack([z.astype("<f2").view("<u2"), qx.astype("<i2").view("<u2"), qy.astype("<i2").view("<u2")])
    h = {"dtype": "<f4", "shape": shape, "codec": "rays", "eps": eps, "T_chunk_cam": T.tolist(),
         "K": Kf.tolist(), **meta}
    return _pack(h, _shuffle(planes))


def _decode_rays(data, off: int, header: dict[str, Any], pixels: np.ndarray | None = None) -> np.ndarray:
    # element-wise float32 operations only (each exactly rounded, no BLAS or fused multiply-add): the decoded
    # map, the reference of the qdelta maps, is bitwise the same on the writer's and the reader's machines
    shape = header["shape"]
    if pixels is None:
        planes = _unshuffle(data, off, "<u2", [3, *shape[:2]])
        rx, ry = _ray_planes(np.asarray(header["K"]), shape)
    else:  # the same operations on those pixels' elements (ray planes: the same float64 formula per pixel)
        n = shape[0] * shape[1]
        planes = _unshuffle(data, off, "<u2", [3, n], (np.arange(3)[:, None] * n + pixels).ravel()).reshape(3, -1)
        rx, ry = _ray_planes(np.asarray(header["K"]), shape, pixels)
    z = _f16_to_f32(planes[0])
    eps = np.float32(header["eps"])
    X = ((rx + planes[1].view("<i2") * eps) * z, (ry + planes[2].view("<i2") * eps) * z, z)
    T = np.asarray(header["T_chunk_cam"], np.float64).astype(np.float32)
    out = np.empty((*z.shape, 3), np.float32)
    for i in range(3):
        out[..., i] = T[i, 0] * X[0] + T[i, 1] * X[1] + T[i, 2] * X[2] + T[i, 3]
    return out


def decode_pixels(data: bytes, pixels: np.ndarray) -> np.ndarray:
    """(n, C) float32: the pixels ``pixels`` (n,) (flat indices into the first two axes) of an (H, W, C) map
    stored ``raw`` (float32), ``f16s`` or ``rays`` (the codecs of a P_i(i)), bit for bit those rows of
    ``decode_tensor(data)[0].reshape(H * W, C)``, without converting the other pixels (a preview of 3000 of a
    518x518 map's pixels). Other codecs are decoded whole (a ``qdelta`` map needs its reference: ValueError)."""
    header, off = read_header(data)
    codec, shape = header.get("codec", "raw"), header["shape"]
    if len(shape) != 3:
        raise ValueError(f"decode_pixels takes an (H, W, C) map, got shape {shape}")
    n, c = shape[0] * shape[1], shape[2]
    pixels = np.asarray(pixels, np.intp)
    if pixels.size and (pixels.min() < 0 or pixels.max() >= n):
        raise IndexError(f"pixel indices outside the {shape[0]}x{shape[1]} map")
    if codec == "raw" and np.dtype(header["dtype"]) == np.float32:
        return np.frombuffer(data, "<f4", count=n * c, offset=off).reshape(n, c)[pixels].astype(np.float32)
    if codec == "f16s":
        elements = (pixels[:, None] * c + np.arange(c)).ravel()
        return _f16_to_f32(_unshuffle(data, off, "<u2", [n, c], elements)).reshape(len(pixels), c)
    if codec == "rays":
        return _decode_rays(data, off, header, pixels)
    return decode_tensor(data)[0].reshape(n, c)[pixels].astype(np.float32)  # the others: the whole map


@lru_cache(maxsize=1)
def _f16_table() -> np.ndarray:
    """(65536,) float32 value of every float16 bit pattern, from numpy's own cast (NaN payloads included): one
    gather decodes a map about 1.8x faster than ``astype``, whose float16 loop is not vectorised."""
    table = np.arange(65536, dtype=np.uint16).view("<f2").astype(np.float32)
    table.flags.writeable = False
    return table


def _f16_to_f32(bits: np.ndarray) -> np.ndarray:
    """float16 values given as their uint16 bit patterns -> float32, bit for bit ``astype(np.float32)``."""
    return np.asarray(np.take(_f16_table(), bits, mode="clip"))  # a 0-d input stays an array


@lru_cache(maxsize=8)
def _logq_table(delta: float) -> np.ndarray:
    """(65536,) float32 value of every ``logq`` step: decoding is one gather, not an exp2 per pixel."""
    with np.errstate(over="ignore"):  # steps beyond float32's range decode to inf, as they did per pixel
        table = np.exp2((np.arange(65536, dtype=np.float64) - 32768) * delta).astype(np.float32)
    table.flags.writeable = False
    return table


def read_header(data: bytes) -> tuple[dict[str, Any], int]:
    (n,) = struct.unpack_from("<I", data, 0)
    return json.loads(bytes(data[4 : 4 + n])), 4 + n


def decode_tensor(data: bytes, reference: np.ndarray | None = None, step: np.ndarray | None = None,
                  out: np.ndarray | None = None) -> tuple[np.ndarray, dict[str, Any]]:
    """Inverse of the encoders; returns ``(array, header)``. ``raw`` arrays are read-only views.

    A ``qdelta`` map needs its decoded ``reference``; without one, a ValueError says so. ``step`` may pass
    ``qdelta_step(reference, QDELTA_EPS)`` when several maps share a reference. ``out``, a float32 array of the
    decoded shape, receives a ``qdelta`` or ``logq`` array (a reader that decodes many maps of one size reuses
    its memory instead of faulting in fresh pages for each); the other codecs ignore it."""
    header, off = read_header(data)
    codec = header.get("codec", "raw")
    shape = header["shape"]
    if codec == "raw":
        return np.frombuffer(data, dtype=np.dtype(header["dtype"]), offset=off).reshape(shape), header
    if codec == "f16s":
        return _f16_to_f32(_unshuffle(data, off, "<u2", shape)), header
    if codec in ("qdelta", "qdelta8"):
        if reference is None:
            raise ValueError("a qdelta tensor decodes only against its reference map (P_i(i))")
        step = step if step is not None and header["eps"] == QDELTA_EPS else qdelta_step(reference, header["eps"])
        n = int(np.prod(shape, dtype=np.int64))
        one_byte = codec == "qdelta8"
        steps = (np.frombuffer(data, "i1", count=n, offset=off).reshape(shape) if one_byte
                 else _unshuffle(data, off, "<i2", shape))
        q = np.multiply(steps, step, out=out, dtype=np.float32)  # int -> float32 in the loop
        if one_byte and header["wide"]:
            idx, wide = _wide(data, off, n, header["wide"], "<i2")
            # the same float32 products as the two-byte path: float32(q) * step of the point's pixel
            q.reshape(-1)[idx] = wide.astype(np.float32) * step.reshape(-1)[idx]
        q += reference
        return q, header
    if codec == "rays":
        return _decode_rays(data, off, header), header
    if codec in ("logq", "logq8"):
        table = _logq_table(float(header["delta"]))
        if codec == "logq":
            return np.take(table, _unshuffle(data, off, "<u2", shape), out=out, mode="clip"), header
        n = int(np.prod(shape, dtype=np.int64))
        base = int(header["base"])
        c = np.take(table[base:base + 256], np.frombuffer(data, "u1", count=n, offset=off).reshape(shape), out=out,
                    mode="clip")  # every step is in the table: "clip" only skips the bounds check
        if header["wide"]:
            idx, wide = _wide(data, off, n, header["wide"], "<u2")
            c.reshape(-1)[idx] = table[wide]
        return c, header
    raise ArtifactError(f"unknown longdpm.tensor codec {codec!r}: the file was written by a newer longdpm; "
                        "rerun `longdpm run` with this version to recompute it")
