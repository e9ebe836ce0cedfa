"""TUM RGB-D trajectory files: one pose per line, ``timestamp tx ty tz qx qy qz qw``.

``timestamp`` is float seconds, ``t`` the camera position in the world and ``q`` the camera-to-world rotation
as a scalar-last quaternion, so each line is one ``T_world_cam``. Lines that are blank or start with ``#`` are
skipped, as is anything after a ``#`` on a line. Fields are separated by any whitespace.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from pipeline.atomic import write_text_atomic
from pipeline.errors import InputError
from schemas.geometry_np import matrix_to_quat_xyzw, quat_xyzw_to_matrix

__all__ = ["read_tum", "write_tum"]

TUM_HEADER = "# timestamp tx ty tz qx qy qz qw"


def _parse_line(path: Path, lineno: int, line: str) -> list[float]:
    fields = line.split()
    if len(fields) != 8:
        raise InputError(
            f"{path}:{lineno}: expected 8 fields 'timestamp tx ty tz qx qy qz qw', got {len(fields)}: {line.strip()!r}"
        )
    try:
        values = [float(f) for f in fields]
    except ValueError:
        raise InputError(f"{path}:{lineno}: non-numeric field in {line.strip()!r}") from None
    if not all(np.isfinite(values)):
        raise InputError(f"{path}:{lineno}: NaN or inf in {line.strip()!r}")
    qn = float(np.linalg.norm(values[4:8]))
    if not qn > 1e-6:
        raise InputError(f"{path}:{lineno}: quaternion (qx qy qz qw) has zero norm: {line.strip()!r}")
    return values


def read_tum(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory: ``(timestamps_s (N,) float64, T_world_cam (N, 4, 4) float64)`` in file order.

    Quaternions are normalised. A file with no pose lines gives empty arrays ``(0,)``, ``(0, 4, 4)``.
    Raises :class:`InputError` naming the file (and line number) for a missing/unreadable file or a
    malformed line (not 8 fields, non-numeric, NaN/inf, zero quaternion).
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{p}: TUM trajectory file not found; check the path") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{p}: cannot read TUM trajectory file: {e}") from None

    fields: list[str] = []
    linenos: list[int] = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0]
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 8:
            _parse_line(p, lineno, line)  # raises with the line's details
        fields.extend(parts)
        linenos.append(lineno)

    n = len(linenos)
    if n == 0:
        return np.zeros(0, dtype=np.float64), np.zeros((0, 4, 4), dtype=np.float64)
    try:
        data = np.array(fields, dtype=np.float64).reshape(n, 8)
    except ValueError:
        data = None
    bad = None
    if data is None:
        bad = 0  # find the offending line below
    else:
        ok = np.all(np.isfinite(data), axis=1) & (np.linalg.norm(data[:, 4:8], axis=1) > 1e-6)
        if not np.all(ok):
            bad = int(np.argmin(ok))
    if bad is not None:
        lines = text.splitlines()
        for k in range(bad, n):
            ln = linenos[k]
            _parse_line(p, ln, lines[ln - 1].split("#", 1)[0])
        raise InputError(f"{p}: malformed TUM trajectory file")  # unreachable: _parse_line raised
    T = np.zeros((n, 4, 4), dtype=np.float64)
    T[:, :3, :3] = quat_xyzw_to_matrix(data[:, 4:8])  # scipy normalises the quaternions
    T[:, :3, 3] = data[:, 1:4]
    T[:, 3, 3] = 1.0
    return data[:, 0].copy(), T


def _fmt(x: float) -> str:
    # Shortest string that round-trips the float64 exactly.
    return repr(float(x))


def write_tum(path: str | os.PathLike, timestamps_s: np.ndarray, T_world_cam: np.ndarray) -> Path:
    """Write ``T_world_cam`` (N, 4, 4) at ``timestamps_s`` (N,) float seconds as a TUM file, atomically.

    Times are written with 9 decimals (nanosecond resolution), positions and quaternions with the shortest
    representation that round-trips float64 exactly. Quaternions are scalar last with ``qw >= 0``. The
    rotation block must be a rotation (it is converted with scipy, which projects to the nearest one).
    The file is written to a temporary file in the same directory and moved into place with
    ``os.replace``, so readers never see a partial file. Returns the path.
    """
    p = Path(path)
    t = np.asarray(timestamps_s, dtype=np.float64).reshape(-1)
    T = np.asarray(T_world_cam, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"write_tum: T_world_cam must have shape (N, 4, 4), got {T.shape}")
    if t.shape[0] != T.shape[0]:
        raise ValueError(f"write_tum: {t.shape[0]} timestamps for {T.shape[0]} poses")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(T))):
        raise ValueError("write_tum: timestamps or poses contain NaN or inf")

    q = matrix_to_quat_xyzw(T[:, :3, :3]) if T.shape[0] else np.zeros((0, 4))
    xyz = T[:, :3, 3]
    lines = [TUM_HEADER]
    for k in range(T.shape[0]):
        vals = " ".join(_fmt(v) for v in (*xyz[k], *q[k]))
        lines.append(f"{t[k]:.9f} {vals}")
    payload = "\n".join(lines) + "\n"

    write_text_atomic(p, payload)
    return p
