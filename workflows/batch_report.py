"""The batch report in the store: JSON (everything), markdown (a table a person reads), PNG (several videos)."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

from pipeline.atomic import write_text_atomic
from workflows.graph import STAGES

REPORT_METRICS = ("ate", "rpe_trans", "tracking_epe", "assoc_precision")


def write_reports(store: Path, summary: dict[str, Any], t_start: float) -> dict[str, str]:
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(t_start))
    base = store / "reports" / f"batch-{stamp}-{os.getpid()}"
    paths = {"json": str(base.with_suffix(".json")), "markdown": str(base.with_suffix(".md"))}
    write_text_atomic(paths["markdown"], markdown(summary))
    if len(summary["videos"]) > 1:
        paths["png"] = str(base.with_suffix(".png"))
        overview_png(summary, paths["png"])
    write_text_atomic(paths["json"], json.dumps({**summary, "reports": paths}, indent=2))
    return paths


def markdown(summary: dict[str, Any]) -> str:
    names = [s.name for s in STAGES]
    lines = [f"# longdpm batch: {len(summary['videos'])} video(s), {len(summary['failed'])} failed",
             "", f"{summary['executed']} units executed, {summary['cached']} reused, "
             f"{summary['wall_seconds']:.1f} s wall.", "",
             "| video | status | executed / cached | " + " | ".join(f"{n} s" for n in names) + " | "
             + " | ".join(REPORT_METRICS) + " | error |",
             "|---|---|---|" + "---|" * (len(names) + len(REPORT_METRICS)) + "---|"]
    for path, v in summary["videos"].items():
        st = v["stages"]
        ex = sum(s["executed"] for s in st.values())
        ca = sum(s["cached"] for s in st.values())
        secs = [f"{st[n]['seconds']:.2f}" if n in st else "" for n in names]
        m = v.get("metrics") or {}
        mets = [f"{m[k]:.4g}" if isinstance(m.get(k), (int, float)) else "" for k in REPORT_METRICS]
        err = (v["error"] or "").replace("|", "\\|")
        lines.append(f"| {Path(path).name} | {v['status']} | {ex} / {ca} | " + " | ".join(secs) + " | "
                     + " | ".join(mets) + f" | {err} |")
    workers = summary.get("worker_peak_rss_mb") or {}
    if workers:
        lines += ["", "Peak RSS per worker (MB): " + ", ".join(f"{k} {v:.0f}" for k, v in sorted(workers.items()))]
    return "\n".join(lines) + "\n"


def overview_png(summary: dict[str, Any], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    videos = list(summary["videos"].items())
    names = [s.name for s in STAGES]
    fig, ax = plt.subplots(figsize=(8, 0.4 * len(videos) + 1.5))
    left = [0.0] * len(videos)
    for n, colour in zip(names, plt.cm.tab10.colors):
        widths = [v["stages"].get(n, {}).get("seconds", 0.0) for _, v in videos]
        ax.barh(range(len(videos)), widths, left=left, color=colour, label=n)
        left = [a + b for a, b in zip(left, widths)]
    ax.set_yticks(range(len(videos)))
    ax.set_yticklabels([Path(p).name + ("" if v["status"] == "ok" else "  (failed)") for p, v in videos])
    for tick, (_, v) in zip(ax.get_yticklabels(), videos):
        if v["status"] != "ok":
            tick.set_color("red")
    ax.invert_yaxis()
    ax.set_xlabel("unit seconds per stage (summed over units)")
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(f"longdpm batch: {summary['executed']} executed, {summary['cached']} reused units")
    fig.tight_layout()
    tmp = Path(path).with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, path)
