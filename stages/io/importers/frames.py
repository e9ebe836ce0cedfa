"""Monocular video (a folder of frames or a video file) as a longdpm input log."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np

from pipeline.errors import ConfigError, InputError
from stages.io.importers.common import (IMAGE_SUFFIXES, JPEG_QUALITY, LOG_TIME_START_NS, Record, K_matrix,
                                        check_intrinsics, check_max_frames, check_number, check_out, image_file,
                                        import_provenance, write_log)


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
    out_p = check_out(out, name)
    max_frames = check_max_frames(max_frames, name)
    fx, fy, cx, cy = check_intrinsics(fx, fy, cx, cy, name)
    fps = check_number("fps", fps, name, positive=True)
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
        first_size = image_file(files[0])[2]

        def frames() -> Iterator[tuple[bytes, str, tuple[int, int], str]]:
            for p in files:
                data, fmt, size = image_file(p)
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
        K = K_matrix(fx, fy or fx, (w - 1) / 2 if cx is None else cx, (h - 1) / 2 if cy is None else cy)
    else:
        K = None
        notes.append("no intrinsics given: no calibration written (pass fx, and optionally fy, cx, cy)")

    def records() -> Iterator[Record]:
        for i, (data, fmt, size, label) in enumerate(frames()):
            yield Record(LOG_TIME_START_NS + i * period_ns, data, fmt, size, label)

    params = {"max_frames": max_frames, "fx": fx, "fy": fy, "cx": cx, "cy": cy, "fps": fps}
    summary = write_log(out_p, import_provenance("frames", src_p, params), records(), K, None, gt_calibration=False)
    summary.update(kind=kind, fps=fps, period_ns=period_ns, notes=notes)
    return summary
