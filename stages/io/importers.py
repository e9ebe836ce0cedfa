"""Importers: turn public RGB-D / video datasets on disk into one longdpm input MCAP each.

Every importer writes the same standard Foxglove channels as ``longdpm synth`` (frame id ``camera``), per frame at
its ``log_time_ns``:

- ``/camera/color/compressed`` ``foxglove.CompressedImage``. JPEG and PNG sources are copied byte for byte (the
  format is taken from the file's magic bytes, not its extension); video frames are encoded as JPEG quality 95.
- ``/camera/depth`` ``foxglove.RawImage`` when the dataset has depth: TUM as ``32FC1`` metres (raw / 5000, exact
  in float32), 7-Scenes as ``16UC1`` millimetres (the raw PNG values, lossless; 65535 -> 0). 0 = invalid.
- ``/camera/calibration`` ``foxglove.CameraCalibration`` on every frame, when intrinsics are known.
- ``/gt/camera_pose`` ``foxglove.FrameTransform`` ``world`` -> ``camera`` (``T_world_cam``, camera-to-world, in
  the dataset's world frame) and ``/gt/calibration`` when the dataset has ground truth.

Log times are the dataset's own timestamps when it has them (TUM), else ``LOG_TIME_START_NS + i * period_ns``
(``i`` the frame number in the file name for 7-Scenes, the 0-based frame index otherwise). The MCAP carries a
``longdpm.provenance`` record ``{"stage": "import", "importer", "source", "params", "version"}``. It is written to
``<out>.tmp-<pid>`` and moved into place with ``os.replace`` only when complete; on any failure the temp file is
deleted, so there is never a partial output.

Problems with the input are :class:`~pipeline.errors.InputError`, bad arguments
:class:`~pipeline.errors.ConfigError`; each is one line naming the problem and the fix.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from decimal import ROUND_HALF_EVEN, Decimal, InvalidOperation
from pathlib import Path
from typing import Any, Iterable, Iterator

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.errors import ConfigError, InputError
from schemas import foxglove, topics
from schemas.frames import CAMERA_FRAME, WORLD_FRAME
from schemas.mcap_io import McapArtifactWriter
from stages.io.source_log import nearest_index
from stages.io.tum import read_tum

__all__ = ["LOG_TIME_START_NS", "TUM_INTRINSICS", "import_frames", "import_sevenscenes", "import_tum",
           "tum_intrinsics_for"]

LOG_TIME_START_NS = 1_700_000_000_000_000_000   # same epoch base as `longdpm synth`
JPEG_QUALITY = 95
IMPORT_VERSION = "1"
TUM_DEPTH_FACTOR = 5000.0                       # TUM depth PNG units per metre
TUM_ASSOC_TOL_NS = 20_000_000                   # 0.02 s: depth <-> rgb and ground truth <-> rgb
SEVENSCENES_PERIOD_NS = 33_333_333              # Kinect v1, 30 Hz
SEVENSCENES_K = (585.0, 585.0, 320.0, 240.0)    # 7-Scenes (fx, fy, cx, cy)
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")

# TUM RGB-D colour-camera intrinsics (https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats):
# (fx, fy, cx, cy, plumb_bob distortion k1 k2 p1 p2 k3). fr1/fr2 images are distorted; fr3 ones are not.
TUM_INTRINSICS: dict[str, tuple[float, float, float, float, tuple[float, ...]]] = {
    "fr1": (517.3, 516.5, 318.6, 255.3, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "fr2": (520.9, 521.0, 325.1, 249.7, (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "fr3": (535.4, 539.2, 320.1, 247.6, (0.0, 0.0, 0.0, 0.0, 0.0)),
}
_TUM_SEQUENCE = re.compile(r"(?:freiburg|fr)_?([123])(?![0-9])", re.IGNORECASE)
_SEVENSCENES_COLOUR = re.compile(r"^frame-(\d+)\.color\.(?:jpg|jpeg|png)$", re.IGNORECASE)
_JPEG_MAGIC = b"\xff\xd8\xff"
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# ---------------------------------------------------------------------------------------------- shared writer


@dataclass
class _Record:
    """One frame to write. ``depth`` is (array, encoding) or None; ``T_world_cam`` None without ground truth."""

    log_time_ns: int
    image: bytes
    image_format: str
    size: tuple[int, int]          # (width, height) of the decoded colour image
    label: str                     # source file / frame, for error messages
    depth: tuple[np.ndarray, str] | None = None
    T_world_cam: np.ndarray | None = None


def _check_out(out: str | os.PathLike, importer: str) -> Path:
    p = Path(out)
    if not p.parent.is_dir():
        raise ConfigError(f"{importer}: output directory {str(p.parent)!r} does not exist; create it first")
    if p.is_dir():
        raise ConfigError(f"{importer}: output {str(p)!r} is a directory; pass the path of the .mcap to write")
    return p


def _check_max_frames(max_frames: Any, importer: str) -> int | None:
    if max_frames is None:
        return None
    if isinstance(max_frames, bool) or not isinstance(max_frames, (int, np.integer)) or max_frames < 1:
        raise ConfigError(f"{importer}: max_frames={max_frames!r} is invalid; pass a positive integer or omit it")
    return int(max_frames)


def _check_number(name: str, value: Any, importer: str, positive: bool) -> float | None:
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


def _check_intrinsics(fx: Any, fy: Any, cx: Any, cy: Any, importer: str) -> tuple[float | None, ...]:
    """Validated optional intrinsics overrides: focal lengths positive, principal point finite (pixels)."""
    return (_check_number("fx", fx, importer, positive=True), _check_number("fy", fy, importer, positive=True),
            _check_number("cx", cx, importer, positive=False), _check_number("cy", cy, importer, positive=False))


def _K(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _calibration(K: np.ndarray, D: tuple[float, ...] | None, size: tuple[int, int], t_ns: int):
    msg = foxglove.camera_calibration(K, size[0], size[1], CAMERA_FRAME, t_ns)
    if D is not None and any(D):
        msg.D[:] = [float(v) for v in D]
    return msg


def _write_log(out: Path, provenance: dict[str, Any], records: Iterable[_Record], K: np.ndarray | None,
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


def _provenance(importer: str, source: Path, params: dict[str, Any]) -> dict[str, Any]:
    return {"stage": "import", "importer": importer, "source": str(source), "params": params,
            "version": IMPORT_VERSION}


# ---------------------------------------------------------------------------------------------- file readers


def _image_file(path: Path) -> tuple[bytes, str, tuple[int, int]]:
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


def _depth_file(path: Path) -> np.ndarray:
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


def _seconds_to_ns(text: str, where: str) -> int:
    """Decimal seconds (as written in TUM lists) -> integer ns, exactly."""
    try:
        value = Decimal(text)
    except InvalidOperation:
        raise InputError(f"{where}: timestamp {text!r} is not a number; fix the line") from None
    if not value.is_finite() or value < 0:
        raise InputError(f"{where}: timestamp {text!r} is invalid; fix the line")
    return int((value * 1_000_000_000).to_integral_value(rounding=ROUND_HALF_EVEN))


def _require_dir(path: Path, what: str, fix: str) -> Path:
    if not path.exists():
        raise InputError(f"{what} {path} does not exist; {fix}")
    if not path.is_dir():
        raise InputError(f"{what} {path} is not a directory; {fix}")
    return path.resolve()


# ---------------------------------------------------------------------------------------------- TUM RGB-D


def tum_intrinsics_for(name: str) -> tuple[str, tuple[float, float, float, float, tuple[float, ...]]] | None:
    """``("fr1"|"fr2"|"fr3", (fx, fy, cx, cy, D))`` for a TUM sequence name such as
    ``rgbd_dataset_freiburg3_walking_xyz`` or ``fr1_desk``; None when the name names no Freiburg camera."""
    m = _TUM_SEQUENCE.search(name)
    if m is None:
        return None
    key = f"fr{m.group(1)}"
    return key, TUM_INTRINSICS[key]


def _tum_list(path: Path) -> list[tuple[int, str]]:
    """``(log_time_ns, relative file)`` of a TUM ``rgb.txt`` / ``depth.txt`` in file order."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(f"cannot read {path} ({exc.strerror or exc}); check the file") from None
    except UnicodeDecodeError:
        raise InputError(f"{path} is not a text file; pass the TUM sequence's original {path.name}") from None
    entries = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        fields = raw.split("#", 1)[0].split()
        if not fields:
            continue
        if len(fields) != 2:
            raise InputError(f"{path}:{lineno}: expected 'timestamp filename', got {raw.strip()!r}; fix the line")
        entries.append((_seconds_to_ns(fields[0], f"{path}:{lineno}"), fields[1]))
    return entries


def _tum_root(src: Path) -> Path:
    """The folder holding rgb.txt: ``src`` itself, or its only subfolder that has one (an extracted archive)."""
    if (src / "rgb.txt").is_file():
        return src
    inner = sorted(p for p in src.iterdir() if p.is_dir() and (p / "rgb.txt").is_file())
    if len(inner) == 1:
        return inner[0]
    if len(inner) > 1:
        raise InputError(f"{src} holds several TUM sequences ({', '.join(p.name for p in inner)}); pass one of them")
    raise InputError(f"{src} has no rgb.txt, so it is not a TUM RGB-D sequence folder; pass the extracted "
                     f"rgbd_dataset_freiburg* folder (with rgb.txt, depth.txt, groundtruth.txt)")


class _GtTrack:
    """TUM ground truth sampled at arbitrary times: interpolated (slerp + linear) between the two bracketing
    poses when both are within the tolerance, else the nearest one within it, else None."""

    def __init__(self, path: Path):
        t_s, T = read_tum(path)
        order = np.argsort(t_s, kind="stable")
        self.times = np.round(t_s[order] * 1e9).astype(np.int64)
        self.T = T[order]

    def at(self, t: int) -> np.ndarray | None:
        times = self.times
        if len(times) == 0:
            return None
        i = int(np.searchsorted(times, t))
        if i < len(times) and times[i] == t:
            return self.T[i].copy()
        if 0 < i < len(times) and t - times[i - 1] <= TUM_ASSOC_TOL_NS and times[i] - t <= TUM_ASSOC_TOL_NS:
            a = (t - times[i - 1]) / (times[i] - times[i - 1])
            T0, T1 = self.T[i - 1], self.T[i]
            r0, r1 = Rotation.from_matrix(T0[:3, :3]), Rotation.from_matrix(T1[:3, :3])
            out = np.eye(4)
            out[:3, :3] = (r0 * Rotation.from_rotvec(a * (r0.inv() * r1).as_rotvec())).as_matrix()
            out[:3, 3] = (1 - a) * T0[:3, 3] + a * T1[:3, 3]
            return out
        j = nearest_index(times, t)
        if j is not None and abs(int(times[j]) - t) <= TUM_ASSOC_TOL_NS:
            return self.T[j].copy()
        return None


def import_tum(src: str | os.PathLike, out: str | os.PathLike, max_frames: int | None = None,
               fx: float | None = None, fy: float | None = None, cx: float | None = None,
               cy: float | None = None) -> dict[str, Any]:
    """Import a TUM RGB-D sequence folder (``rgb.txt``, optional ``depth.txt`` and ``groundtruth.txt``).

    - Frames are the entries of ``rgb.txt`` (sorted by time; the first ``max_frames``), ``log_time_ns`` = their
      timestamps (exact decimal -> ns). Colour PNGs are copied unchanged.
    - Depth: the ``depth.txt`` entry nearest each rgb time within 0.02 s, written at the rgb frame's log time as
      ``32FC1`` metres (raw / 5000; 0 = invalid). Frames with no depth within 0.02 s get none.
    - Ground truth: ``groundtruth.txt`` interpolated at the rgb time (slerp / linear between the bracketing mocap
      poses, both within 0.02 s), else the nearest pose within 0.02 s, else none for that frame.
    - Intrinsics: the Freiburg 1/2/3 colour camera named by the folder (``freiburgN`` / ``frN``), distortion
      included in the CameraCalibration's ``D`` (the pipeline uses ``K`` only; fr3 images are undistorted), each
      overridden by ``fx``/``fy``/``cx``/``cy``. A folder naming no Freiburg camera needs ``fx`` (``fy`` defaults
      to ``fx``, ``cx``/``cy`` to the image centre).

    :returns: summary dict: path, importer, source, frames, with_depth, with_gt, width, height, image_format,
        depth_encoding, calibration, K, start_ns, end_ns, bytes, camera ("fr1"/"fr2"/"fr3"/"custom"), notes.
    """
    name = "import-tum"
    out_p = _check_out(out, name)
    max_frames = _check_max_frames(max_frames, name)
    fx, fy, cx, cy = _check_intrinsics(fx, fy, cx, cy, name)
    src_p = _require_dir(Path(src), "TUM sequence folder", "pass the extracted rgbd_dataset_freiburg* folder")
    root = _tum_root(src_p)

    rgb = sorted(_tum_list(root / "rgb.txt"))
    if not rgb:
        raise InputError(f"{root / 'rgb.txt'} lists no frames; pass a complete TUM sequence")
    if max_frames is not None:
        rgb = rgb[:max_frames]
    depth_list = sorted(_tum_list(root / "depth.txt")) if (root / "depth.txt").is_file() else []
    depth_times = np.array([t for t, _ in depth_list], dtype=np.int64)
    gt = _GtTrack(root / "groundtruth.txt") if (root / "groundtruth.txt").is_file() else None

    camera = tum_intrinsics_for(root.name) or tum_intrinsics_for(src_p.name)
    notes: list[str] = []
    if not depth_list:
        notes.append("no depth.txt: imported without depth")
    if gt is None:
        notes.append("no groundtruth.txt: imported without ground-truth poses")
    if camera is None and fx is None:
        raise InputError(f"{root.name!r} names no TUM Freiburg camera (freiburg1/2/3), so its intrinsics are "
                         f"unknown; pass fx, fy, cx, cy (--fx --fy --cx --cy)")

    first_size = _image_file(root / rgb[0][1])[2]
    if camera is not None:
        key, (dfx, dfy, dcx, dcy, D) = camera
        K = _K(fx or dfx, fy or dfy, dcx if cx is None else cx, dcy if cy is None else cy)
        cam_name = key if (fx, fy, cx, cy) == (None, None, None, None) else f"{key}+overrides"
        D_used = D if (fx, fy, cx, cy) == (None, None, None, None) else None
        if D_used is None and any(D):
            notes.append(f"intrinsics overridden: the {key} distortion is not written")
    else:
        w, h = first_size
        K = _K(fx, fy or fx, (w - 1) / 2 if cx is None else cx, (h - 1) / 2 if cy is None else cy)
        cam_name, D_used = "custom", None

    def records() -> Iterator[_Record]:
        for t, rel in rgb:
            path = root / rel
            if not path.is_file():
                raise InputError(f"{path} (listed in rgb.txt) does not exist; re-extract the sequence")
            data, fmt, size = _image_file(path)
            depth = None
            j = nearest_index(depth_times, t)
            if j is not None and abs(int(depth_times[j]) - t) <= TUM_ASSOC_TOL_NS:
                raw = _depth_file(root / depth_list[j][1])
                depth = ((raw.astype(np.float32) / np.float32(TUM_DEPTH_FACTOR)).astype(np.float32), "32FC1")
            yield _Record(t, data, fmt, size, str(path), depth, gt.at(t) if gt is not None else None)

    params = {"max_frames": max_frames, "fx": fx, "fy": fy, "cx": cx, "cy": cy}
    summary = _write_log(out_p, _provenance("tum", root, params), records(), K, D_used, gt_calibration=True)
    summary.update(camera=cam_name, notes=notes)
    return summary


# ---------------------------------------------------------------------------------------------- 7-Scenes


def _sevenscenes_root(src: Path) -> Path:
    """The folder holding ``frame-XXXXXX.color.*``: ``src``, ``src/data`` (tsdf-fusion demo layout) or the only
    ``seq-XX`` subfolder (original 7-Scenes scene folder)."""
    def has_frames(p: Path) -> bool:
        return p.is_dir() and any(_SEVENSCENES_COLOUR.match(f.name) for f in p.iterdir())

    if has_frames(src):
        return src
    if has_frames(src / "data"):
        return src / "data"
    seqs = sorted(p for p in src.iterdir() if p.is_dir() and p.name.startswith("seq-") and has_frames(p))
    if len(seqs) == 1:
        return seqs[0]
    if len(seqs) > 1:
        raise InputError(f"{src} holds several 7-Scenes sequences ({', '.join(p.name for p in seqs)}); pass one "
                         f"seq-XX folder")
    raise InputError(f"no frame-XXXXXX.color.jpg/png files in {src} (or its data/ or seq-XX/ folders); pass a "
                     f"7-Scenes sequence folder")


def _sevenscenes_intrinsics_file(root: Path) -> tuple[float, float, float, float] | None:
    for p in (root / "camera-intrinsics.txt", root.parent / "camera-intrinsics.txt"):
        if p.is_file():
            try:
                K = np.loadtxt(p, dtype=np.float64)
            except ValueError as exc:
                raise InputError(f"{p} is not a 3x3 matrix ({exc}); fix it or pass fx, fy, cx, cy") from None
            if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
                raise InputError(f"{p} is not a valid 3x3 intrinsics matrix; fix it or pass fx, fy, cx, cy")
            return float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    return None


def _pose_file(path: Path) -> np.ndarray | None:
    """4x4 camera-to-world of a 7-Scenes pose.txt; None for a non-finite (invalid) pose."""
    try:
        T = np.loadtxt(path, dtype=np.float64)
    except (ValueError, OSError) as exc:
        raise InputError(f"{path} is not a 4x4 matrix ({exc}); restore it from the dataset") from None
    if T.shape != (4, 4):
        raise InputError(f"{path} holds a {T.shape} array, not a 4x4 camera-to-world matrix; restore it")
    if not np.all(np.isfinite(T)):
        return None
    det = np.linalg.det(T[:3, :3])
    if not 0.9 < det < 1.1:
        raise InputError(f"{path}: rotation block has determinant {det:.3g}, not a rigid pose; restore it")
    return T


def import_sevenscenes(src: str | os.PathLike, out: str | os.PathLike, max_frames: int | None = None,
                       fx: float | None = None, fy: float | None = None, cx: float | None = None,
                       cy: float | None = None) -> dict[str, Any]:
    """Import a 7-Scenes sequence: ``frame-XXXXXX.color.(jpg|png)``, ``frame-XXXXXX.depth.png`` (uint16 mm; 0 and
    65535 invalid -> 0) and ``frame-XXXXXX.pose.txt`` (4x4 camera-to-world) per frame.

    ``src`` may be the sequence folder itself, a folder with the frames under ``data/`` (andyzeng/tsdf-fusion
    demo layout, with ``data/camera-intrinsics.txt``) or a scene folder with a single ``seq-XX``. Every colour
    frame needs its depth and pose (else InputError). Frames are sorted by number (the first ``max_frames``);
    ``log_time_ns = LOG_TIME_START_NS + number * 33_333_333`` (30 Hz). Colour files are copied unchanged, depth
    written as ``16UC1`` millimetres (lossless), poses as ground truth (a non-finite pose: no GT for that frame).
    Intrinsics: ``fx``/``fy``/``cx``/``cy`` where given, else ``camera-intrinsics.txt`` (in the frame folder or
    its parent) when present, else the 7-Scenes values 585, 585, 320, 240. 7-Scenes depth is not exactly
    registered to colour (a few pixels at depth edges).

    :returns: summary dict as :func:`import_tum` (without ``camera``), plus ``intrinsics_source``.
    """
    name = "import-sevenscenes"
    out_p = _check_out(out, name)
    max_frames = _check_max_frames(max_frames, name)
    fx, fy, cx, cy = _check_intrinsics(fx, fy, cx, cy, name)
    src_p = _require_dir(Path(src), "7-Scenes folder", "pass a 7-Scenes seq-XX folder")
    root = _sevenscenes_root(src_p)

    colour: dict[int, Path] = {}
    depth_idx, pose_idx = set(), set()
    for f in root.iterdir():
        m = _SEVENSCENES_COLOUR.match(f.name)
        if m:
            i = int(m.group(1))
            if i in colour:
                raise InputError(f"frame {i} has two colour images ({colour[i].name}, {f.name}) in {root}; "
                                 f"remove one")
            colour[i] = f
        elif (m := re.match(r"^frame-(\d+)\.depth\.png$", f.name)):
            depth_idx.add(int(m.group(1)))
        elif (m := re.match(r"^frame-(\d+)\.pose\.txt$", f.name)):
            pose_idx.add(int(m.group(1)))
    numbers = sorted(colour)
    for what, have in (("depth.png", depth_idx), ("pose.txt", pose_idx)):
        missing = sorted(set(numbers) - have)
        extra = sorted(have - set(numbers))
        if missing or extra:
            detail = (f"frame-{missing[0]:06d}.{what} is missing" if missing
                      else f"frame-{extra[0]:06d}.{what} has no colour image")
            raise InputError(f"{root}: {len(numbers)} colour images but {len(have)} {what} files ({detail}); "
                             f"restore the missing files or remove the unmatched ones")
    if max_frames is not None:
        numbers = numbers[:max_frames]

    from_file = _sevenscenes_intrinsics_file(root)
    base = from_file or SEVENSCENES_K
    K = _K(fx or base[0], fy or base[1], base[2] if cx is None else cx, base[3] if cy is None else cy)
    given = (fx, fy, cx, cy) != (None, None, None, None)
    intrinsics_source = ("arguments" if given and all(v is not None for v in (fx, fy, cx, cy)) else
                         ("arguments+" if given else "") + ("camera-intrinsics.txt" if from_file else "7-Scenes default"))

    def records() -> Iterator[_Record]:
        for i in numbers:
            data, fmt, size = _image_file(colour[i])
            raw = _depth_file(root / f"frame-{i:06d}.depth.png")
            raw = np.where(raw == 65535, 0, raw).astype(np.uint16)
            T = _pose_file(root / f"frame-{i:06d}.pose.txt")
            yield _Record(LOG_TIME_START_NS + i * SEVENSCENES_PERIOD_NS, data, fmt, size, str(colour[i]),
                          (raw, "16UC1"), T)

    params = {"max_frames": max_frames, "fx": fx, "fy": fy, "cx": cx, "cy": cy}
    summary = _write_log(out_p, _provenance("sevenscenes", root, params), records(), K, None, gt_calibration=True)
    summary.update(intrinsics_source=intrinsics_source, period_ns=SEVENSCENES_PERIOD_NS, notes=[])
    return summary


# ---------------------------------------------------------------------------------------------- image folder / video


def _natural_key(p: Path) -> list:
    return [int(s) if s.isdigit() else s.lower() for s in re.split(r"(\d+)", p.name)]


def _image_folder(src: Path) -> list[Path]:
    files = sorted((p for p in src.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES),
                   key=_natural_key)
    if not files:
        raise InputError(f"no .jpg/.jpeg/.png images in {src}; pass a folder of video frames or a video file")
    if any(".depth." in p.name for p in files) and any(".color." in p.name for p in files):
        raise InputError(f"{src} holds *.color.* and *.depth.* images (an RGB-D dataset); import it with "
                         f"import-sevenscenes, or pass a folder with colour frames only")
    return files


def _video_frames(src: Path, max_frames: int | None) -> Iterator[tuple[bytes, tuple[int, int], str]]:
    cap = cv2.VideoCapture(str(src))
    try:
        if not cap.isOpened():
            raise InputError(f"OpenCV cannot open {src} as a video; pass an mp4/avi/mov/mkv file or a folder of "
                             f"images")
        i = 0
        while max_frames is None or i < max_frames:
            ok, bgr = cap.read()
            if not ok or bgr is None:
                break
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            if not ok:
                raise InputError(f"{src}: frame {i} could not be encoded as JPEG; check the video")
            yield buf.tobytes(), (int(bgr.shape[1]), int(bgr.shape[0])), f"{src} frame {i}"
            i += 1
        if i == 0:
            raise InputError(f"{src}: no frame could be decoded (empty or unsupported codec); re-encode it as H.264 "
                             f"mp4 or extract its frames to a folder")
    finally:
        cap.release()


def import_frames(src: str | os.PathLike, out: str | os.PathLike, fx: float | None = None,
                  fy: float | None = None, cx: float | None = None, cy: float | None = None,
                  fps: float | None = None, max_frames: int | None = None) -> dict[str, Any]:
    """Import a monocular video: a folder of ``.jpg``/``.jpeg``/``.png`` frames (natural sort order, files copied
    unchanged) or a video file (decoded with ``cv2.VideoCapture``, frames encoded as JPEG quality 95).

    ``log_time_ns = LOG_TIME_START_NS + i * round(1e9 / fps)``; ``fps`` defaults to 30 for a folder and to the
    container's frame rate for a video (30 when it reports none). Calibration is written only when ``fx`` is
    given (``fy`` defaults to ``fx``, ``cx``/``cy`` to the image centre ``((W - 1) / 2, (H - 1) / 2)``); without
    ``fx`` the log has no calibration topic and the summary's ``notes`` say so. No ground truth, no depth.

    :returns: summary dict as :func:`import_tum` (without ``camera``), plus ``kind`` ("folder"/"video"), ``fps``
        and ``period_ns``.
    """
    name = "import-frames"
    out_p = _check_out(out, name)
    max_frames = _check_max_frames(max_frames, name)
    fx, fy, cx, cy = _check_intrinsics(fx, fy, cx, cy, name)
    fps = _check_number("fps", fps, name, positive=True)
    if fx is None and (fy, cx, cy) != (None, None, None):
        raise ConfigError(f"{name}: fy/cx/cy were given without fx; pass fx too (or none of them)")
    src_p = Path(src)
    if not src_p.exists():
        raise InputError(f"{src_p} does not exist; pass a folder of images or a video file")
    src_p = src_p.resolve()
    notes: list[str] = []

    if src_p.is_dir():
        kind = "folder"
        files = _image_folder(src_p)[:max_frames]
        fps = fps or 30.0
        first_size = _image_file(files[0])[2]

        def frames() -> Iterator[tuple[bytes, str, tuple[int, int], str]]:
            for p in files:
                data, fmt, size = _image_file(p)
                yield data, fmt, size, str(p)
    else:
        if src_p.suffix.lower() in IMAGE_SUFFIXES:
            raise InputError(f"{src_p} is a single image; pass the folder that holds the video's frames")
        kind = "video"
        if fps is None:
            cap = cv2.VideoCapture(str(src_p))
            rate = cap.get(cv2.CAP_PROP_FPS) if cap.isOpened() else 0.0
            cap.release()
            fps = float(rate) if np.isfinite(rate) and 0 < rate < 1000 else 30.0
            if not (np.isfinite(rate) and 0 < rate < 1000):
                notes.append("the video reports no frame rate: 30 fps assumed (pass fps)")
        first = next(_video_frames(src_p, 1))
        first_size = first[1]

        def frames() -> Iterator[tuple[bytes, str, tuple[int, int], str]]:
            for data, size, label in _video_frames(src_p, max_frames):
                yield data, "jpeg", size, label

    period_ns = int(round(1e9 / fps))
    if fx is not None:
        w, h = first_size
        K = _K(fx, fy or fx, (w - 1) / 2 if cx is None else cx, (h - 1) / 2 if cy is None else cy)
    else:
        K = None
        notes.append("no intrinsics given: no calibration written (pass fx, and optionally fy, cx, cy)")

    def records() -> Iterator[_Record]:
        for i, (data, fmt, size, label) in enumerate(frames()):
            yield _Record(LOG_TIME_START_NS + i * period_ns, data, fmt, size, label)

    params = {"max_frames": max_frames, "fx": fx, "fy": fy, "cx": cx, "cy": cy, "fps": fps}
    summary = _write_log(out_p, _provenance("frames", src_p, params), records(), K, None, gt_calibration=False)
    summary.update(kind=kind, fps=fps, period_ns=period_ns, notes=notes)
    return summary
