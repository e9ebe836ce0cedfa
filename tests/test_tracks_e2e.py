"""The 4D result end to end on tiny synthetic logs: exact when the predictor is, global tracks in Parquet and
Foxglove, association that matters, and a dense-tracking metric that crosses chunk boundaries."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest

from workflows.cli import main
from schemas import topics
from schemas.tables import column, read_table

ZERO = ["pose_rot_deg", "pose_trans_rel", "camera_rot_deg", "camera_trans_rel", "camera_dynamic_gain", "iid_std",
        "field_std", "scale_drift", "boundary_std", "dynamic_std", "dynamic_offset_rel", "dynamic_rot_deg",
        "temporal_jitter", "focal_error"]
ZERO_SETS = [a for k in ZERO for a in ("--set", f"predict.oracle.{k}=0")] + ["--set", "predict.encoding=lossless"]


def run(log, run_dir, *sets) -> None:
    assert main(["run", str(log), "--out", str(run_dir), "--progress", "off", *map(str, sets)]) == 0


def evaluate(run_dir, capsys) -> dict:
    capsys.readouterr()
    assert main(["eval", str(run_dir), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


@pytest.fixture(scope="module")
def exact_run(tiny_logs, tmp_path_factory):
    log = tiny_logs("kubric")
    run_dir = tmp_path_factory.mktemp("exact") / "run"
    run(log, run_dir, *ZERO_SETS)
    return log, run_dir


def mean_footprint(log) -> float:
    """Mean pixel footprint (depth / fx) over the log's frames: the scale of the dense rule's floor."""
    from stages.io.ground_truth import read_gt_frames

    gt = read_gt_frames(str(log), 0, 2**62)
    return float(np.mean([np.median(g.depth_m) / g.K[0, 0] for g in gt]))


def test_compact_encoding_error_stays_a_small_fraction_of_a_pixel(exact_run, tmp_path, capsys):
    """The default compact maps: the same error-free run is exact up to the encoding's bound (2**-10 of a point's
    distance, schemas/tensor.py)."""
    log, _ = exact_run
    run(log, tmp_path / "compact", *ZERO_SETS[:-2])
    m = evaluate(tmp_path / "compact", capsys)
    foot = mean_footprint(log)
    assert m["ate"] < 1e-4 and m["tracking_epe_within"] < 0.05 * foot and m["tracking_epe_within_dynamic"] < 0.05 * foot


def test_error_free_predictor_gives_exact_poses_and_tracks_and_the_crossing_floor(exact_run, capsys):
    log, run_dir = exact_run
    m = evaluate(run_dir, capsys)
    assert m["ate"] < 1e-6 and m["tracking_epe_within"] < 1e-6 and m["tracking_epe_within_dynamic"] < 1e-6
    foot = mean_footprint(log)
    # The floor of a hand-over: the nearest sample of the next chunk's first frame, about half a pixel
    # footprint from the true point for points visible there (docs/metrics.md).
    assert 0 < m["tracking_epe_cross"] <= foot, (m["tracking_epe_cross"], foot)
    assert m["tracking_epe_cross_points"] > 0 and m["tracking_epe_no_motion_dynamic"] > 10 * m["tracking_epe_cross"]
    assert m["assoc_precision"] >= 0.95 and m["assoc_recall"] >= 0.7
    assert m["continued_by_association"] > 0 and m["ended"] < 0.05
    # the predictor alone on two frames 8 and 16 apart: all four maps exact
    assert all(m[f"two_view_epe_m{g}_{k}"] < 1e-6 for g in (8, 16) for k in ("p0t0", "p0t1", "p1t0", "p1t1"))


def test_shuffled_matches_at_one_junction_raise_the_crossing_error(exact_run, tmp_path, capsys):
    _, run_dir = exact_run
    good = evaluate(run_dir, capsys)
    copy = tmp_path / "shuffled"
    shutil.copytree(run_dir, copy)
    path = copy / "associate" / "pair-00000" / "matches.parquet"
    t = pq.read_table(path)
    pixel_b = t.column("pixel_b").to_numpy().copy()
    np.random.default_rng(0).shuffle(pixel_b)
    t = t.set_column(t.schema.get_field_index("pixel_b"), "pixel_b", [pixel_b])
    pq.write_table(t, path)
    bad = evaluate(copy, capsys)
    assert bad["tracking_epe_cross_dynamic"] > 1.5 * good["tracking_epe_cross_dynamic"]
    assert bad["tracking_epe_within"] == pytest.approx(good["tracking_epe_within"])
    assert bad["assoc_precision"] < 0.8 * good["assoc_precision"]


def test_global_tracks_span_junctions_and_open_in_foxglove(exact_run):
    from mcap_protobuf.decoder import DecoderFactory
    from mcap.reader import make_reader

    _, run_dir = exact_run
    t = read_table(run_dir / "fuse" / "video" / "tracks.parquet", "tracks")
    tid, frame, chunk = column(t, "track_id"), column(t, "frame"), column(t, "chunk")
    assert np.all(np.diff(tid) >= 0) and len(tid) > 0  # one track is one contiguous run
    same = tid[1:] == tid[:-1]
    assert np.all(np.diff(frame)[same] == 1)             # no repeated or missing frame inside a track
    spans = {i: len(np.unique(chunk[tid == i])) for i in np.unique(tid)}
    assert max(spans.values()) == 3                       # some identity survives both boundaries
    assert np.isfinite(column(t, "xyz_world")).all()
    with open(run_dir / "fuse" / "video" / "world.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        seen = {}
        for _, channel, _, msg in reader.iter_decoded_messages(
                topics=[topics.WORLD_TRACKS, topics.WORLD_CAMERA_PATH, topics.WORLD_STATIC_MAP]):
            seen[channel.topic] = msg
    assert len(seen[topics.WORLD_TRACKS].entities) > 0
    assert all(e.lines[0].type == 0 and len(e.lines[0].points) >= 2 for e in seen[topics.WORLD_TRACKS].entities)
    assert len(seen[topics.WORLD_CAMERA_PATH].entities[0].lines[0].points) == 40
    assert len(seen[topics.WORLD_STATIC_MAP].data) > 0


def test_association_params_reach_the_fused_result(tiny_logs, tmp_path):
    log = tiny_logs("kubric")
    on, off = tmp_path / "on", tmp_path / "off"
    run(log, on)
    shutil.copytree(on, off)
    run(log, off, "--set", "associate.enabled=false")
    t_on, t_off = (read_table(d / "fuse" / "video" / "tracks.parquet", "tracks") for d in (on, off))
    tid, chunk = column(t_on, "track_id"), column(t_on, "chunk")
    assert max(len(np.unique(chunk[tid == i])) for i in np.unique(tid)) > 1
    assert len(t_off) == 0  # without association there are no tracklets to link
    ref = read_table(off / "associate" / "pair-00000" / "refinement.parquet", "refinement")
    assert column(ref, "reason")[0].startswith("associate.enabled=false")


def test_two_view_epe_scores_the_predictor_alone_and_can_be_skipped(tiny_logs, tmp_path, capsys):
    log = tiny_logs("kubric")
    run_dir = tmp_path / "run"
    run(log, run_dir)
    m = evaluate(run_dir, capsys)
    keys = [f"two_view_epe_m{g}_{k}" for g in (8, 16) for k in ("p0t0", "p0t1", "p1t0", "p1t1")]
    assert all(m[k] > 1e-3 for k in keys)  # the simulated errors show
    assert m["two_view_epe_m8"] == pytest.approx(np.mean([m[k] for k in keys[:4]]))
    # the cross-chunk stages take no part: disabling association changes every tracking number but not these
    run(log, run_dir, "--set", "associate.enabled=false", "--set", "register.method=base-window")
    other = evaluate(run_dir, capsys)
    assert all(other[k] == m[k] for k in keys) and other["ate"] != m["ate"]
    capsys.readouterr()
    assert main(["eval", str(run_dir), "--json", "--no-two-view"]) == 0
    assert not any(k.startswith("two_view") for k in json.loads(capsys.readouterr().out))


def test_dense_candidates_of_the_second_chunk_become_tracks_only_on_its_grid_or_matched(exact_run, tmp_path):
    log, _ = exact_run
    run_dir = tmp_path / "run"
    run(log, run_dir, *ZERO_SETS, "--set", "associate.max_seeds=40")
    W = 64
    tracked_per_chunk: dict[int, set] = {}
    links = 0
    thinned = 0
    for pair in sorted((run_dir / "associate").glob("pair-*")):
        sd, m = read_table(pair / "seeds.parquet", "seeds"), read_table(pair / "matches.parquet", "matches")
        side, pix, chunk = column(sd, "side"), column(sd, "pixel"), column(sd, "chunk")
        track = column(sd, "track").astype(bool)
        assert track[side == 0].all()
        b, tb = pix[side == 1], track[side == 1]
        matched = set(column(m, "pixel_b").tolist())
        assert matched <= set(b[tb].tolist())                      # every matched seed is a track
        s = int(np.ceil(np.sqrt(len(b) / 40)))
        on_grid = ((b // W) % s == s // 2) & ((b % W) % s == s // 2)
        assert np.all(tb == (on_grid | np.isin(b, list(matched))))  # the rest are candidates only
        thinned += int((~tb).sum())
        links += len(matched)
        for c, p_, t_ in zip(chunk, pix, track):
            if t_:
                tracked_per_chunk.setdefault(int(c), set()).add(int(p_))
    assert thinned > 0
    t = read_table(run_dir / "fuse" / "video" / "tracks.parquet", "tracks")
    assert len(np.unique(column(t, "track_id"))) == sum(map(len, tracked_per_chunk.values())) - links
