"""TUM RGB-D sequence folders (``rgb.txt``, ``depth.txt``, ``groundtruth.txt``) as longdpm input logs."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.errors import InputError
from stages.io.importers.common import (Record, K_matrix, check_intrinsics, check_max_frames, check_out, depth_file,
                                        image_file, import_provenance, require_dir, seconds_to_ns, write_log)
from stages.io.source_log import nearest_index
from stages.io.tum import read_tum

TUM_DEPTH_FACTOR = 5000.0                       # TUM depth PNG units per metre
TUM_ASSOC_TOL_NS = 20_000_000                   # 0.02 s: depth <-> rgb and ground truth <-> rgb
# TUM RGB-D colour-camera intrinsics (https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats):
# (fx, fy, cx, cy, plumb_bob distortion k1 k2 p1 p2 k3). fr1/fr2 images are distorted; fr3 ones are not.
TUM_INTRINSICS: dict[str, tuple[float, float, float, float, tuple[float, ...]]] = {
    "fr1": (517.3, 516.5, 318.6, 255.3, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "fr2": (520.9, 521.0, 325.1, 249.7, (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "fr3": (535.4, 539.2, 320.1, 247.6, (0.0, 0.0, 0.0, 0.0, 0.0)),
}
_TUM_SEQUENCE = re.compile(r"(?:freiburg|fr)_?([123])(?![0-9])", re.IGNORECASE)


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
        entries.append((seconds_to_ns(fields[0], f"{path}:{lineno}"), fields[1]))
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
    out_p = check_out(out, name)
    max_frames = check_max_frames(max_frames, name)
    fx, fy, cx, cy = check_intrinsics(fx, fy, cx, cy, name)
    src_p = require_dir(Path(src), "TUM sequence folder", "pass the extracted rgbd_dataset_freiburg* folder")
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

    first_size = image_file(root / rgb[0][1])[2]
    if camera is not None:
        key, (dfx, dfy, dcx, dcy, D) = camera
        K = K_matrix(fx or dfx, fy or dfy, dcx if cx is None else cx, dcy if cy is None else cy)
        cam_name = key if (fx, fy, cx, cy) == (None, None, None, None) else f"{key}+overrides"
        D_used = D if (fx, fy, cx, cy) == (None, None, None, None) else None
        if D_used is None and any(D):
            notes.append(f"intrinsics overridden: the {key} distortion is not written")
    else:
        w, h = first_size
        K = K_matrix(fx, fy or fx, (w - 1) / 2 if cx is None else cx, (h - 1) / 2 if cy is None else cy)
        cam_name, D_used = "custom", None

    def records() -> Iterator[Record]:
        for t, rel in rgb:
            path = root / rel
            if not path.is_file():
                raise InputError(f"{path} (listed in rgb.txt) does not exist; re-extract the sequence")
            data, fmt, size = image_file(path)
            depth = None
            j = nearest_index(depth_times, t)
            if j is not None and abs(int(depth_times[j]) - t) <= TUM_ASSOC_TOL_NS:
                raw = depth_file(root / depth_list[j][1])
                depth = ((raw.astype(np.float32) / np.float32(TUM_DEPTH_FACTOR)).astype(np.float32), "32FC1")
            yield Record(t, data, fmt, size, str(path), depth, gt.at(t) if gt is not None else None)

    params = {"max_frames": max_frames, "fx": fx, "fy": fy, "cx": cx, "cy": cy}
    summary = write_log(out_p, import_provenance("tum", root, params), records(), K, D_used, gt_calibration=True)
    summary.update(camera=cam_name, notes=notes)
    return summary
