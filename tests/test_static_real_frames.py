"""Static real frames (7-Scenes redkitchen, a still scene under a moving Kinect v1) give almost no dynamic tracks
with ``rgbd-flow``: the predictor holds the pixels its dynamic test measured as static, drops the motion of pixels
it could not test, and associate keeps a fragment of chunk a only where chunk b also predicts motion. Reads
``../shared/data`` (skipped without it)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from workflows.cli import main

REPO = Path(__file__).resolve().parents[1]
SEVEN = Path(os.environ.get("LONGDPM_SHARED_DATA", REPO.parent / "shared" / "data")) / \
    "sevenscenes_redkitchen_tsdf_fusion"


def test_static_real_frames_give_almost_no_dynamic_tracks(tmp_path):
    if not SEVEN.exists():
        pytest.skip(f"shared test data {SEVEN} is absent (set LONGDPM_SHARED_DATA to the shared/data folder)")
    log, run_dir = tmp_path / "7s.mcap", tmp_path / "run"
    assert main(["import", "sevenscenes", str(SEVEN), str(log), "--max-frames", "28"]) == 0
    assert main(["run", str(log), "--out", str(run_dir), "--predictor", "rgbd-flow", "--progress", "off"]) == 0
    seeds = pq.read_table(run_dir / "associate" / "pair-00000" / "seeds.parquet").to_pandas()
    tracks = pq.read_table(run_dir / "fuse" / "video" / "tracks.parquet")
    n_tracks = len(np.unique(tracks.column("track_id").to_numpy()))
    # before: 814 fragments, one per moving seed of the first chunk (flow drift at 12-15 frame baselines)
    assert n_tracks < 100, n_tracks
    assert (seeds.side == 1).sum() == 0  # the second chunk, predicting the overlap from near, sees no motion
    assert pq.read_table(run_dir / "associate" / "pair-00000" / "matches.parquet").num_rows == 0
