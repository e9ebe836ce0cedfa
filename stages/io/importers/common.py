"""What every importer shares: the frame record, argument checks, the atomic log writer, file readers."""

from __future__ import annotations

import os
from dataclasses import dataclass
from decimal import ROUND_HALF_EVEN, Decimal, InvalidOperation
from pathlib import Path
from typing import Any, Iterable

import cv2
import numpy as np

from pipeline.errors import ConfigError, InputError
from schemas import foxglove, topics
from schemas.frames import CAMERA_FRAME, WORLD_FRAME
from schemas.mcap_io import McapArtifactWriter

LOG_TIME_START_NS = 1_700_000_000_000_000_000   # same epoch base as `longdpm synth`
JPEG_QUALITY = 95
IMPORT_VERSION = "1"
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
_JPEG_MAGIC = b"\xff\xd8\xff"
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@dataclass
class Record:
    """One frame to write. ``depth`` is (array, encoding) or None; ``T_world_cam`` None without ground truth."""

    log_time_ns: int
    image: bytes
    image_format: str
    size: tuple[int, int]          # (width, height) of the decoded colour image
    label: str                     # source file / frame, for error messages
    depth: tuple[np.ndarray, str] | None = None
    T_world_cam: np.ndarray | None = None


def check_out(out: str | os.PathLike, importer: str) -> Path:
    p = Path(out)
    if not p.parent.is_dir():
        raise ConfigError(f"{importer}: output directory {str(p.parent)!r} does not exist; create it first")
    if p.is_dir():
        raise ConfigError(f"{importer}: output {str(p)!r} is a directory; pass the path of the .mcap to write")
    return p


def check_max_frames(max_frames: Any, importer: str) -> int | None:
    if max_frames is None:
        return None
    if isinstance(max_frames, bool) or not isinstance(max_frames, (int, np.integer)) or max_frames < 1:
        raise ConfigError(f"{importer}: max_frames={max_frames!r} is invalid; pass a positive integer or omit it")
    return int(max_frames)


def check_number(name: str, value: Any, importer: str, positive: bool) -> float | None:
    """None stays None; otherwise a finite float (and > 0 when ``positive``), else one-line ConfigError."""
    if value is None:
        return None
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = float("nan")
    if not np.isfinite(v) or (positive and v <= 0):
        raise ConfigError(f"{importer}: {name}={value!r} is invalid; pass a "
                          f"{'positive' if positive else 'finite'} number" + ("" if positive else " (pixels)"))
    return v


def check_intrinsics(fx: Any, fy: Any, cx: Any, cy: Any, importer: str) -> tuple[float | None, ...]:
    """Validated optional intrinsics overrides: focal lengths positive, principal point finite (pixels)."""
    return (check_number("fx", fx, importer, positive=True), check_number("fy", fy, importer, positive=True),
            check_number("cx", cx, importer, positive=False), check_number("cy", cy, importer, positive=False))


def K_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _calibration(K: np.ndarray, D: tuple[float, ...] | None, size: tuple[int, int], t_ns: int):
    msg = foxglove.camera_calibration(K, size[0], size[1], CAMERA_FRAME, t_ns)
    if D is not None and any(D):
        msg.D[:] = [float(v) for v in D]
    return msg


def write_log(out: Path, provenance: dict[str, Any], records: Iterable[Record], K: np.ndarray | None,
               D: tuple[float, ...] | None, gt_calibration: bool) -> dict[str, Any]:
    """Write ``records`` (increasing log times, one size) to ``out`` atomically; returns counts and times."""
    tmp = Path(f"{out}.tmp-{os.getpid()}")
    n = with_depth = with_gt = 0
    size: tuple[int, int] | None = None
    first_label = ""
    t_first = t_last = None
    formats: set[str] = set()
    depth_encodings: set[str] = set()
    try:
        with McapArtifactWriter(tmp, provenance=provenance) as w:
            for r in records:
                if size is None:
                    size, first_label = r.size, r.label
                elif r.size != size:
                    raise InputError(f"{r.label} is {r.size[0]}x{r.size[1]} but {first_label} is {size[0]}x{size[1]}; "
                                     f"every frame of a video must have the same size: resize or remove it")
                if t_last is not None and r.log_time_ns <= t_last:
                    raise InputError(f"{r.label}: log time {r.log_time_ns} ns is not after the previous frame's "
                                     f"{t_last} ns; fix the duplicate or unsorted timestamp")
                t = r.log_time_ns
                t_first = t if t_first is None else t_first
                t_last = t
                w.protobuf(topics.CAMERA_IMAGE, foxglove.compressed_image(r.image, r.image_format, CAMERA_FRAME, t), t)
                formats.add(r.image_format)
                if r.depth is not None:
                    depth, encoding = r.depth
                    if depth.shape != (size[1], size[0]):
                        raise InputError(f"{r.label}: depth is {depth.shape[1]}x{depth.shape[0]} but the colour "
                                         f"image is {size[0]}x{size[1]}; use depth registered to the colour camera")
                    w.protobuf(topics.CAMERA_DEPTH, foxglove.raw_image(depth, encoding, CAMERA_FRAME, t), t)
                    depth_encodings.add(encoding)
                    with_depth += 1
                if K is not None:
                    w.protobuf(topics.CAMERA_CALIBRATION, _calibration(K, D, size, t), t)
                if r.T_world_cam is not None:
                    w.protobuf(topics.GT_CAMERA_POSE,
                               foxglove.frame_transform(r.T_world_cam, WORLD_FRAME, CAMERA_FRAME, t), t)
                    if gt_calibration and K is not None:
                        w.protobuf(topics.GT_CALIBRATION, _calibration(K, D, size, t), t)
                    with_gt += 1
                n += 1
            if n == 0:
                raise InputError(f"{provenance['source']}: no frames to import; check the folder and max_frames")
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    assert size is not None
    return {"path": str(out), "importer": provenance["importer"], "source": provenance["source"], "frames": n,
            "with_depth": with_depth, "with_gt": with_gt, "width": size[0], "height": size[1],
            "image_format": "/".join(sorted(formats)), "depth_encoding": "/".join(sorted(depth_encodings)) or None,
            "calibration": K is not None, "K": None if K is None else K.tolist(),
            "start_ns": int(t_first), "end_ns": int(t_last), "bytes": out.stat().st_size}


def import_provenance(importer: str, source: Path, params: dict[str, Any]) -> dict[str, Any]:
    return {"stage": "import", "importer": importer, "source": str(source), "params": params,
            "version": IMPORT_VERSION}


def image_file(path: Path) -> tuple[bytes, str, tuple[int, int]]:
    """Bytes, "jpeg"/"png" (by content) and (width, height) of an image file; InputError if unusable."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read image {path} ({exc.strerror or exc}); check its permissions") from None
    if data.startswith(_JPEG_MAGIC):
        fmt = "jpeg"
    elif data.startswith(_PNG_MAGIC):
        fmt = "png"
    else:
        raise InputError(f"{path} is not a JPEG or PNG file (by its content); re-export it as .jpg/.png or "
                         f"remove it")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"{path} is a corrupt or truncated {fmt.upper()} (OpenCV cannot decode it); re-export "
                         f"or remove it")
    return data, fmt, (int(img.shape[1]), int(img.shape[0]))


def depth_file(path: Path) -> np.ndarray:
    """(H, W) uint16 of a 16-bit depth PNG; InputError if missing, undecodable or not one uint16 channel."""
    if not path.is_file():
        raise InputError(f"depth image {path} does not exist; restore it or re-extract the dataset")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise InputError(f"{path} is a corrupt or unreadable depth image; restore it or re-extract the dataset")
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise InputError(f"{path} is {raw.dtype} with shape {raw.shape}, not a one-channel 16-bit depth PNG; "
                         f"pass the dataset's original depth images")
    return raw


def seconds_to_ns(text: str, where: str) -> int:
    """Decimal seconds (as written in TUM lists) -> integer ns, exactly."""
    try:
        value = Decimal(text)
    except InvalidOperation:
        raise InputError(f"{where}: timestamp {text!r} is not a number; fix the line") from None
    if not value.is_finite() or value < 0:
        raise InputError(f"{where}: timestamp {text!r} is invalid; fix the line")
    return int((value * 1_000_000_000).to_integral_value(rounding=ROUND_HALF_EVEN))


def require_dir(path: Path, what: str, fix: str) -> Path:
    if not path.exists():
        raise InputError(f"{what} {path} does not exist; {fix}")
    if not path.is_dir():
        raise InputError(f"{what} {path} is not a directory; {fix}")
    return path.resolve()
