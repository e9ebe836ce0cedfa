"""Evaluation plots (matplotlib, Agg canvas only: no display, no pyplot global state)."""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from pipeline.atomic import write_bytes_atomic

__all__ = ["plot_trajectory_topdown", "topdown_axes"]

_AXIS_NAMES = ("x", "y", "z")


def topdown_axes(positions: np.ndarray) -> tuple[int, int]:
    """The two coordinate axes (ascending order) with the largest spread (standard deviation)."""
    p = np.asarray(positions, dtype=np.float64)
    spread = np.nanstd(p, axis=0) if p.shape[0] else np.zeros(3)
    spread = np.where(np.isfinite(spread), spread, 0.0)
    i, j = sorted(int(k) for k in np.argsort(-spread, kind="stable")[:2])
    return i, j


def _fmt_value(v: object) -> str:
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return f"{float(v):.4g}"
    return str(v)


def _save_atomic(fig: Figure, path: Path, dpi: int) -> None:
    buf = io.BytesIO()
    FigureCanvasAgg(fig)
    fig.savefig(buf, format="png", dpi=dpi)
    write_bytes_atomic(path, buf.getvalue())


def plot_trajectory_topdown(
    path_png: str | os.PathLike,
    positions_ref: np.ndarray | None,
    positions_est_aligned: np.ndarray,
    title: str,
    metrics: dict | None = None,
    dpi: int = 120,
) -> Path:
    """One-page top-down PNG of an (aligned) estimated camera path over the reference path.

    The view plane is spanned by the two axes with the largest spread of the reference (of the estimate when
    there is no reference). ``metrics`` (e.g. the :func:`~stages.geometry.trajectory_metrics.pose_metrics`
    dict) is printed in a text box. Written atomically (temp file + ``os.replace``). Returns the path.
    """
    est = np.asarray(positions_est_aligned, dtype=np.float64)
    if est.ndim != 2 or est.shape[1] != 3 or est.shape[0] == 0:
        raise ValueError(f"positions_est_aligned must be a non-empty (N, 3) array, got shape {est.shape}")
    ref = None
    if positions_ref is not None:
        ref = np.asarray(positions_ref, dtype=np.float64)
        if ref.ndim != 2 or ref.shape[1] != 3 or ref.shape[0] == 0:
            raise ValueError(f"positions_ref must be a non-empty (N, 3) array or None, got shape {ref.shape}")
    i, j = topdown_axes(ref if ref is not None else est)

    fig = Figure(figsize=(7.0, 7.0), layout="constrained")
    ax = fig.add_subplot(1, 1, 1)
    if ref is not None:
        ax.plot(ref[:, i], ref[:, j], color="0.6", lw=3.0, alpha=0.8, label="reference")
    ax.plot(est[:, i], est[:, j], color="tab:blue", lw=1.3, label="estimate (aligned)")
    ax.plot(est[0, i], est[0, j], "o", color="tab:green", ms=6, label="start")
    ax.plot(est[-1, i], est[-1, j], "s", color="tab:red", ms=6, label="end")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(f"{_AXIS_NAMES[i]} (world)")
    ax.set_ylabel(f"{_AXIS_NAMES[j]} (world)")
    ax.grid(True, lw=0.4, alpha=0.5)
    ax.legend(loc="lower right", fontsize=8, framealpha=0.85)

    metrics = metrics or {}
    summary = ", ".join(
        f"{k} {_fmt_value(metrics[k])}" for k in ("ate", "rpe_trans", "rpe_rot_deg") if k in metrics
    )
    ax.set_title(f"{title}\n{summary}" if summary else title, fontsize=11)
    if metrics:
        text = "\n".join(f"{k}: {_fmt_value(v)}" for k, v in metrics.items())
        ax.text(
            0.02,
            0.98,
            text,
            transform=ax.transAxes,
            va="top",
            ha="left",
            fontsize=8,
            family="monospace",
            bbox={"boxstyle": "round", "facecolor": "white", "alpha": 0.85, "edgecolor": "0.7"},
        )
    out = Path(path_png)
    _save_atomic(fig, out, dpi)
    return out
