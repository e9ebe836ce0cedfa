"""7-Scenes sequences (``frame-XXXXXX.color/depth/pose``) as longdpm input logs."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from pipeline.errors import InputError
from stages.io.importers.common import (LOG_TIME_START_NS, Record, K_matrix, check_intrinsics, check_max_frames,
                                        check_out, depth_file, image_file, import_provenance, require_dir, write_log)

SEVENSCENES_PERIOD_NS = 33_333_333              # Kinect v1, 30 Hz
SEVENSCENES_K = (585.0, 585.0, 320.0, 240.0)    # 7-Scenes (fx, fy, cx, cy)
_SEVENSCENES_COLOUR = re.compile(r"^frame-(\d+)\.color\.(?:jpg|jpeg|png)$", re.IGNORECASE)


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
    out_p = check_out(out, name)
    max_frames = check_max_frames(max_frames, name)
    fx, fy, cx, cy = check_intrinsics(fx, fy, cx, cy, name)
    src_p = require_dir(Path(src), "7-Scenes folder", "pass a 7-Scenes seq-XX folder")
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
    K = K_matrix(fx or base[0], fy or base[1], base[2] if cx is None else cx, base[3] if cy is None else cy)
    given = (fx, fy, cx, cy) != (None, None, None, None)
    intrinsics_source = ("arguments" if given and all(v is not None for v in (fx, fy, cx, cy)) else
                         ("arguments+" if given else "") + ("camera-intrinsics.txt" if from_file else "7-Scenes default"))

    def records() -> Iterator[Record]:
        for i in numbers:
            data, fmt, size = image_file(colour[i])
            raw = depth_file(root / f"frame-{i:06d}.depth.png")
            raw = np.where(raw == 65535, 0, raw).astype(np.uint16)
            T = _pose_file(root / f"frame-{i:06d}.pose.txt")
            yield Record(LOG_TIME_START_NS + i * SEVENSCENES_PERIOD_NS, data, fmt, size, str(colour[i]),
                          (raw, "16UC1"), T)

    params = {"max_frames": max_frames, "fx": fx, "fy": fy, "cx": cx, "cy": cy}
    summary = write_log(out_p, import_provenance("sevenscenes", root, params), records(), K, None, gt_calibration=True)
    summary.update(intrinsics_source=intrinsics_source, period_ns=SEVENSCENES_PERIOD_NS, notes=[])
    return summary
