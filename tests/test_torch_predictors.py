"""The ``torch`` predictor (real loading path: "module:Class" + checkpoint) and V-DPM's output conversion."""

from __future__ import annotations

import shutil
import subprocess
import sys
import types
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from pipeline.errors import ConfigError, PredictionError
from schemas.pairs import required_pairs
from stages.predictors.base import ChunkInput, validate_prediction
from stages.predictors.torch_model import TorchParams, TorchPredictor, model_outputs_to_prediction
from stages.predictors.vdpm import (OUTSIDE_CONF, VdpmParams, VdpmPredictor, plan_mapping, preprocess_frames,
                                    vdpm_outputs_to_prediction)

TESTS = Path(__file__).parent
SPEC = "tiny_pointmap_model:TinyPointmapModel"


@pytest.fixture(autouse=True)
def _tests_on_path(monkeypatch):
    monkeypatch.syspath_prepend(str(TESTS))


def make_chunk(frames, H=12, W=16, seed=0) -> ChunkInput:
    rng = np.random.default_rng(seed)
    S = len(frames)
    return ChunkInput(chunk=1, frames=np.asarray(frames), log_time_ns=np.arange(S, dtype=np.int64) * 10**8,
                      rgb=rng.integers(0, 256, (S, H, W, 3), dtype=np.uint8), depth_m=None, K=None,
                      source_path="unused.mcap")


def tiny_checkpoint(path: Path, hidden: int = 4, seed: int = 0):
    from tiny_pointmap_model import TinyPointmapModel

    torch.manual_seed(seed)
    model = TinyPointmapModel(hidden=hidden).eval()
    torch.save(model.state_dict(), path)
    return model


# ------------------------------------------------------------------------------------------------ torch predictor
def _check_against_direct_run(pred_obj, model, chunk, pairs):
    pred = pred_obj.predict(chunk, pairs)
    validate_prediction(pred, chunk, pairs, "torch")
    assert sorted(pred.points) == sorted(pairs) == sorted(pred.confidence)
    images = torch.from_numpy(chunk.rgb).permute(0, 3, 1, 2).float() / 255
    with torch.no_grad():
        ref = model(images)
    pos = {int(f): j for j, f in enumerate(chunk.frames)}
    for i, t in pairs:
        assert pred.points[(i, t)].dtype == np.float32 and pred.confidence[(i, t)].dtype == np.float32
        np.testing.assert_allclose(pred.points[(i, t)], ref["pts3d"][pos[t], pos[i]].numpy(), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(pred.confidence[(i, t)], ref["conf"][pos[t], pos[i]].numpy(), rtol=1e-5)
    np.testing.assert_allclose(pred.T_chunk_cam, ref["T_chunk_cam"].numpy(), atol=1e-6)
    np.testing.assert_allclose(pred.K, ref["K"].numpy(), rtol=1e-6)
    # target-major indexing: P_i(t) drifts by motion * (t - i) along x
    i, t = pairs[0][0], max(t for _, t in pairs)
    d = pred.points[(i, t)][..., 0] - pred.points[(i, i)][..., 0]
    np.testing.assert_allclose(d, model.motion * (pos[t] - pos[i]), atol=1e-5)


def test_torch_predictor_loads_pt_checkpoint_and_matches_the_model(tmp_path):
    model = tiny_checkpoint(tmp_path / "w.pt")
    frames = list(range(20, 26))
    pairs = required_pairs((20, 25), (16, 21), (24, 29))
    pred_obj = TorchPredictor(TorchParams(model=SPEC, checkpoint=str(tmp_path / "w.pt"), init_kwargs={"hidden": 4}),
                              "cpu")
    assert not pred_obj.model.training
    _check_against_direct_run(pred_obj, model, make_chunk(frames), pairs)


def test_torch_predictor_unwraps_training_checkpoints_and_ignores_autocast_on_cpu(tmp_path):
    model = tiny_checkpoint(tmp_path / "plain.pt")
    torch.save({"model": {f"module.{k}": v for k, v in model.state_dict().items()}, "epoch": 3}, tmp_path / "ckpt.pth")
    pred_obj = TorchPredictor(TorchParams(model=SPEC, checkpoint=str(tmp_path / "ckpt.pth"), autocast="bf16"), "cpu")
    _check_against_direct_run(pred_obj, model, make_chunk([0, 1, 2]), [(0, 0), (0, 2), (1, 1), (2, 2)])


def test_torch_predictor_loads_safetensors(tmp_path):
    st = pytest.importorskip("safetensors.torch")
    model = tiny_checkpoint(tmp_path / "w.pt")
    st.save_file(dict(model.state_dict()), str(tmp_path / "w.safetensors"))
    pred_obj = TorchPredictor(TorchParams(model=SPEC, checkpoint=str(tmp_path / "w.safetensors")), "cpu")
    _check_against_direct_run(pred_obj, model, make_chunk([5, 6, 7]), [(5, 5), (5, 7), (6, 6), (7, 7)])


def test_safetensors_without_the_package_is_a_config_error(tmp_path, monkeypatch):
    (tmp_path / "w.safetensors").write_bytes(b"\0" * 16)
    monkeypatch.setitem(sys.modules, "safetensors", None)
    monkeypatch.setitem(sys.modules, "safetensors.torch", None)
    with pytest.raises(ConfigError, match="pip install safetensors"):
        TorchPredictor(TorchParams(model=SPEC, checkpoint=str(tmp_path / "w.safetensors")), "cpu")


def test_checkpoint_key_mismatch_is_a_config_error_listing_keys(tmp_path):
    model = tiny_checkpoint(tmp_path / "w.pt")
    sd = dict(model.state_dict())
    del sd["conv2.bias"]
    sd["extra.weight"] = torch.zeros(2)
    torch.save(sd, tmp_path / "bad.pt")
    with pytest.raises(ConfigError) as e:
        TorchPredictor(TorchParams(model=SPEC, checkpoint=str(tmp_path / "bad.pt")), "cpu")
    msg = str(e.value)
    assert "conv2.bias" in msg and "extra.weight" in msg and "missing" in msg and "unexpected" in msg
    assert "\n" not in msg
    with pytest.raises(ConfigError, match="shape mismatch.*conv1.weight"):  # hidden=8 model, hidden=4 weights
        TorchPredictor(TorchParams(model=SPEC, checkpoint=str(tmp_path / "w.pt"), init_kwargs={"hidden": 8}), "cpu")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match="torch.save"):
        TorchPredictor(TorchParams(model=SPEC, checkpoint=str(tmp_path / "junk.pt")), "cpu")


def test_bad_model_specs_and_paths_are_one_line_config_errors(tmp_path, monkeypatch):
    tiny_checkpoint(tmp_path / "w.pt")
    (tmp_path / "broken_model_mod.py").write_text("import not_installed_dep_xyz\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    ck = str(tmp_path / "w.pt")
    cases = {"no_colon_here": "package.module:Class",
             "no_such_module_xyz:Net": "not found",
             "broken_model_mod:Net": "not_installed_dep_xyz",
             "tiny_pointmap_model:NoSuchClass": "has no 'NoSuchClass'",
             "tiny_pointmap_model:torch": "not a class",
             "collections:OrderedDict": "not a torch.nn.Module"}
    for spec, needle in cases.items():
        with pytest.raises(ConfigError) as e:
            TorchPredictor(TorchParams(model=spec, checkpoint=ck), "cpu")
        assert needle in str(e.value) and "\n" not in str(e.value), (spec, str(e.value))
    with pytest.raises(ConfigError, match="--set predict.torch.checkpoint=PATH"):
        TorchPredictor(TorchParams(model=SPEC, checkpoint=str(tmp_path / "missing.pt")), "cpu")
    with pytest.raises(ConfigError, match="init_kwargs"):
        TorchPredictor(TorchParams(model=SPEC, checkpoint=ck, init_kwargs={"no_such_arg": 1}), "cpu")
    with pytest.raises(ConfigError, match="--device"):
        TorchPredictor(TorchParams(model=SPEC, checkpoint=ck), "not-a-device")


def test_fingerprint_follows_checkpoint_content_not_path(tmp_path):
    tiny_checkpoint(tmp_path / "a.pt", seed=0)
    shutil.copy(tmp_path / "a.pt", tmp_path / "b.pt")
    ha = TorchParams(model=SPEC, checkpoint=str(tmp_path / "a.pt")).hashed()
    hb = TorchParams(model=SPEC, checkpoint=str(tmp_path / "b.pt")).hashed()
    assert ha == hb and "checkpoint" not in ha and len(ha["checkpoint_sha256"]) == 64
    tiny_checkpoint(tmp_path / "a.pt", seed=1)  # new weights, same path
    assert TorchParams(model=SPEC, checkpoint=str(tmp_path / "a.pt")).hashed() != ha
    assert TorchParams(model=SPEC, checkpoint=str(tmp_path / "b.pt"), version="v2").hashed() != ha
    with pytest.raises(ConfigError, match="predict.torch.checkpoint is not set"):
        TorchParams(model=SPEC).hashed()


def test_static_variant_rebasing_and_bad_shapes():
    S, H, W = 3, 4, 5
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(S, H, W, 3)).astype(np.float32)
    G = np.eye(4)
    G[:3, :3] = cv2.Rodrigues(np.array([0.1, -0.2, 0.3]))[0]
    G[:3, 3] = [1.0, 2.0, 3.0]
    T = np.stack([G @ np.diag([1.0, 1.0, 1.0, 1.0]) for _ in range(S)])
    T[:, 0, 3] += np.arange(S)
    out = {"pts3d": pts, "conf": np.ones((S, H, W), np.float32) * 2, "T_chunk_cam": T, "K": np.tile(np.eye(3), (S, 1, 1))}
    pred = model_outputs_to_prediction(out, np.array([4, 5, 6]), [(4, 4), (4, 6), (5, 5)], (H, W), "test")
    np.testing.assert_allclose(pred.T_chunk_cam[0], np.eye(4), atol=1e-12)
    Ginv = np.linalg.inv(T[0])
    np.testing.assert_allclose(pred.T_chunk_cam[2], Ginv @ T[2], atol=1e-12)
    np.testing.assert_allclose(pred.points[(4, 6)], pts[0] @ Ginv[:3, :3].T + Ginv[:3, 3], atol=1e-5)
    np.testing.assert_allclose(pred.points[(4, 6)], pred.points[(4, 4)])
    with pytest.raises(PredictionError, match="expected"):
        model_outputs_to_prediction({**out, "pts3d": pts[:, :2]}, np.array([4, 5, 6]), [(4, 4)], (H, W), "test")
    with pytest.raises(PredictionError, match="lacks K"):
        model_outputs_to_prediction({k: v for k, v in out.items() if k != "K"}, np.array([4, 5, 6]), [(4, 4)],
                                    (H, W), "test")


def test_predictor_modules_do_not_import_torch_at_import_time():
    code = ("import sys, stages.predict, stages.predictors.torch_model, stages.predictors.vdpm, workflows.cli; "
            "assert 'torch' not in sys.modules, 'torch imported'")
    r = subprocess.run([sys.executable, "-c", code], cwd=TESTS.parent, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


# ------------------------------------------------------------------------------------------------ V-DPM conversion
def test_plan_mapping_follows_the_demo():
    m = plan_mapping((48, 64), 518, "crop")
    assert m.resized_hw == (392, 518) and m.model_hw == (392, 518) and m.offset_yx == (0, 0)
    assert plan_mapping((1080, 1920)).model_hw == (294, 518)
    p = plan_mapping((96, 64), 518, "crop")  # portrait: 784 rows, centre-cropped to 518
    assert p.resized_hw == (784, 518) and p.model_hw == (518, 518) and p.offset_yx == (-133, 0)
    q = plan_mapping((96, 64), 518, "pad")
    assert q.resized_hw == (518, 350) and q.model_hw == (518, 518) and q.offset_yx == (0, 84)
    rgb = np.zeros((2, 96, 64, 3), np.uint8)
    x = preprocess_frames(rgb, q)
    assert x.shape == (2, 3, 518, 518) and x.dtype == np.float32
    assert (x[..., :84] == 1.0).all() and (x[..., 84:434] == 0.0).all() and (x[..., 434:] == 1.0).all()
    assert preprocess_frames(rgb, p).shape == (2, 3, 518, 518)


def _rot(v):
    return cv2.Rodrigues(np.asarray(v, np.float64).reshape(3, 1))[0]


def fake_vdpm_scene(mapping, T_world_cam, depths, motion, fl=0.8):
    """What V-DPM would output at model resolution for fronto-parallel planes at ``depths`` before each camera:
    pts3d (S_t, S_i, mh, mw, 3), conf, extrinsic (S, 3, 4) camera-from-world, vggt-style model intrinsics."""
    S = len(T_world_cam)
    mh, mw = mapping.model_hw
    sy, sx = mapping.scale_yx
    f = fl * mapping.log_hw[1]  # log focal length (pixels)
    Km = np.array([[f * sx, 0, mw / 2], [0, f * sy, mh / 2], [0, 0, 1.0]])
    v, u = np.mgrid[0:mh, 0:mw].astype(np.float64)
    rays = np.stack([(u + 0.5 - Km[0, 2]) / Km[0, 0], (v + 0.5 - Km[1, 2]) / Km[1, 1], np.ones_like(u)], -1)
    pts = np.empty((S, S, mh, mw, 3), np.float32)
    conf = np.empty((S, S, mh, mw), np.float32)
    for i in range(S):
        X = (depths[i] * rays) @ T_world_cam[i][:3, :3].T + T_world_cam[i][:3, 3]
        for t in range(S):
            pts[t, i] = X + np.asarray(motion) * (t - i)
            conf[t, i] = 2.0 + 10 * t + i + 0.001 * u  # linear in u: bilinear resampling stays exact
    E = np.linalg.inv(T_world_cam)[:, :3, :]
    return pts, conf, E, np.tile(Km, (S, 1, 1))


def _check_projection(pred, mapping, pairs, frames, depths, motion, fl=0.8):
    """Each returned point P_i(t), minus the known motion, projects with pred.K / pred.T to its own log pixel."""
    H, W = mapping.log_hw
    pos = {f: j for j, f in enumerate(frames)}
    grid_x, grid_y = mapping.sample_grid()
    mh, mw = mapping.model_hw
    exact = (grid_x >= 0) & (grid_x <= mw - 1) & (grid_y >= 0) & (grid_y <= mh - 1)
    assert exact.sum() > 0.5 * H * W
    vv, uu = np.mgrid[0:H, 0:W]
    for i, t in pairs:
        P = pred.points[(i, t)].astype(np.float64) - np.asarray(motion) * (pos[t] - pos[i])
        Tci = np.linalg.inv(pred.T_chunk_cam[pos[i]])
        Xc = P @ Tci[:3, :3].T + Tci[:3, 3]
        proj = Xc @ pred.K[pos[i]].T
        np.testing.assert_allclose(Xc[..., 2][exact], depths[pos[i]], rtol=1e-4)
        np.testing.assert_allclose((proj[..., 0] / proj[..., 2])[exact], uu[exact], atol=2e-3)
        np.testing.assert_allclose((proj[..., 1] / proj[..., 2])[exact], vv[exact], atol=2e-3)
        c = pred.confidence[(i, t)]
        np.testing.assert_allclose(c[exact], (2.0 + 10 * pos[t] + pos[i] + 0.001 * grid_x)[exact], rtol=1e-5)
        inside = ~((grid_x < -0.5) | (grid_x > mw - 0.5) | (grid_y < -0.5) | (grid_y > mh - 0.5))
        assert (c[~inside] == OUTSIDE_CONF).all() and (c[inside] > OUTSIDE_CONF).all()
    np.testing.assert_allclose(pred.K[:, 0, 0], fl * W, rtol=1e-6)
    np.testing.assert_allclose(pred.K[:, 1, 1], fl * W, rtol=1e-6)
    np.testing.assert_allclose(pred.K[:, 0, 2], (W - 1) / 2, atol=1e-6)
    np.testing.assert_allclose(pred.K[:, 1, 2], (H - 1) / 2, atol=1e-6)


@pytest.mark.parametrize("log_hw,mode", [((48, 64), "crop"), ((96, 64), "crop"), ((96, 64), "pad"),
                                         ((60, 1036), "crop")])
def test_vdpm_conversion_poses_intrinsics_and_point_maps(log_hw, mode):
    mapping = plan_mapping(log_hw, 518, mode)
    S, frames = 3, [30, 31, 32]
    T = np.tile(np.eye(4), (S, 1, 1))
    for j in range(1, S):
        T[j, :3, :3] = _rot([0.02 * j, -0.03 * j, 0.01])
        T[j, :3, 3] = [0.2 * j, -0.05 * j, 0.1 * j]
    depths, motion = [2.0, 2.5, 3.0], [0.01, 0.02, -0.03]
    pts, conf, E, Km = fake_vdpm_scene(mapping, T, depths, motion)
    pairs = [(30, 30), (30, 31), (30, 32), (31, 31), (32, 30), (32, 32)]
    out = {"pts3d": pts, "conf": conf, "extrinsic": E, "intrinsic": Km}
    pred = vdpm_outputs_to_prediction(out, np.array(frames), pairs, mapping)
    assert sorted(pred.points) == sorted(pairs)
    np.testing.assert_array_equal(pred.T_chunk_cam[0], np.eye(4))
    np.testing.assert_allclose(pred.T_chunk_cam, T, atol=1e-9)  # camera-from-world inverted to camera-to-chunk
    assert all(p.shape == log_hw + (3,) and p.dtype == np.float32 for p in pred.points.values())
    _check_projection(pred, mapping, pairs, frames, depths, motion)

    # V-DPM's world not exactly its first camera: everything is re-based, the result is the same
    G = np.eye(4)
    G[:3, :3], G[:3, 3] = _rot([0.2, 0.1, -0.3]), [0.5, -1.0, 2.0]
    moved = {"pts3d": pts @ G[:3, :3].T.astype(np.float32) + G[:3, 3].astype(np.float32),
             "conf": conf, "extrinsic": np.linalg.inv(G @ T)[:, :3, :], "intrinsic": Km}
    pred2 = vdpm_outputs_to_prediction(moved, np.array(frames), pairs, mapping)
    np.testing.assert_allclose(pred2.T_chunk_cam, T, atol=1e-9)
    for pair in pairs:
        np.testing.assert_allclose(pred2.points[pair], pred.points[pair], atol=1e-4)


def test_vdpm_conversion_indexes_target_major_and_skips_unneeded_times():
    mapping = plan_mapping((14, 28), 28, "crop")  # already model-sized: no resampling
    assert mapping.identity
    S, frames = 3, np.array([10, 11, 12])
    pts = [np.full((S, 14, 28, 3), 0.0, np.float32) for _ in range(S)]
    conf = [np.full((S, 14, 28), 1.5, np.float32) for _ in range(S)]
    for t in range(S):
        for i in range(S):
            pts[t][i, ..., 2] = 100 * t + i
    pts[1] = conf[1] = None  # no pair targets frame 11
    out = {"pts3d": pts, "conf": conf, "extrinsic": np.tile(np.eye(4), (S, 1, 1))[:, :3],
           "intrinsic": np.tile(np.array([[20.0, 0, 14], [0, 20.0, 7], [0, 0, 1]]), (S, 1, 1))}
    pairs = [(10, 10), (10, 12), (11, 12), (12, 10), (12, 12)]
    pred = vdpm_outputs_to_prediction(out, frames, pairs, mapping)
    for i, t in pairs:
        assert (pred.points[(i, t)][..., 2] == 100 * (t - 10) + (i - 10)).all()
    assert sorted(pred.points) == pairs
    np.testing.assert_allclose(pred.K[0], [[20.0, 0, 13.5], [0, 20.0, 6.5], [0, 0, 1]])
    with pytest.raises(PredictionError, match="target time 11"):
        vdpm_outputs_to_prediction(out, frames, [(10, 11)], mapping)


def test_vdpm_predictor_without_the_package_names_the_install(tmp_path, monkeypatch):
    (tmp_path / "model.pt").write_bytes(b"x")
    for name in ("dpm", "dpm.model"):
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(ConfigError) as e:
        VdpmPredictor(VdpmParams(weights=str(tmp_path / "model.pt")), "cpu")
    assert "https://github.com/eldar/vdpm" in str(e.value) and "predict.vdpm.weights=PATH" in str(e.value)
    assert "\n" not in str(e.value)
    shutil.copy(tmp_path / "model.pt", tmp_path / "other.pt")
    assert VdpmParams(weights=str(tmp_path / "model.pt")).hashed() == VdpmParams(weights=str(tmp_path / "other.pt")).hashed()


class _FakeVDPM(torch.nn.Module):
    """Stands in for dpm.model.VDPM: same constructor, load_state_dict filter and inference() output layout."""

    scene = None  # (T_world_cam, depths, motion), set by the test

    def __init__(self, cfg):
        super().__init__()
        assert cfg.model.decoder_depth == 4
        self.head = torch.nn.Linear(2, 2)

    def load_state_dict(self, ckpt, **kw):
        ckpt = {k: v for k, v in ckpt.items() if k.split(".")[0] not in ("depth_head", "track_head")}
        return super().load_state_dict(ckpt, **kw)

    def inference(self, views, images=None):
        assert views is None and images.ndim == 5 and images.shape[0] == 1
        assert 0.0 <= float(images.min()) and float(images.max()) <= 1.0
        _, S, _, mh, mw = images.shape
        assert mw == 518 and mh % 14 == 0
        T, depths, motion = self.scene
        mapping = plan_mapping(self.log_hw, 518, "crop")
        assert mapping.model_hw == (mh, mw)
        pts, conf, E, Km = fake_vdpm_scene(mapping, T, depths, motion)
        fov_w = 2 * np.arctan((mw / 2) / Km[:, 0, 0])
        fov_h = 2 * np.arctan((mh / 2) / Km[:, 1, 1])
        enc = np.concatenate([E[:, :, 3], np.tile([0, 0, 0, 1.0], (S, 1)), fov_h[:, None], fov_w[:, None]], 1)
        return {"pointmaps": [{"pts3d": torch.from_numpy(pts[t])[None], "conf": torch.from_numpy(conf[t])[None]}
                              for t in range(S)],
                "pose_enc": torch.from_numpy(enc)[None].float()}


def _fake_pose_decoder(pose_enc, hw):
    """vggt's pose_encoding_to_extri_intri for identity quaternions."""
    H, W = hw
    S = pose_enc.shape[1]
    extri = torch.cat([torch.eye(3).expand(1, S, 3, 3), pose_enc[..., :3, None]], -1)
    intri = torch.zeros(1, S, 3, 3)
    intri[..., 0, 0] = (W / 2) / torch.tan(pose_enc[..., 8] / 2)
    intri[..., 1, 1] = (H / 2) / torch.tan(pose_enc[..., 7] / 2)
    intri[..., 0, 2], intri[..., 1, 2], intri[..., 2, 2] = W / 2, H / 2, 1.0
    return extri, intri


def test_vdpm_predictor_end_to_end_with_a_stand_in_package(tmp_path, monkeypatch):
    dpm, dpm_model = types.ModuleType("dpm"), types.ModuleType("dpm.model")
    dpm_model.VDPM = _FakeVDPM
    vggt, vggt_utils, pose_mod = (types.ModuleType(n) for n in ("vggt", "vggt.utils", "vggt.utils.pose_enc"))
    pose_mod.pose_encoding_to_extri_intri = _fake_pose_decoder
    for name, mod in {"dpm": dpm, "dpm.model": dpm_model, "vggt": vggt, "vggt.utils": vggt_utils,
                      "vggt.utils.pose_enc": pose_mod}.items():
        monkeypatch.setitem(sys.modules, name, mod)
    with pytest.raises(ConfigError, match="predict.vdpm.weights is not set"):
        VdpmPredictor(VdpmParams(), "cpu")
    sd = {**_FakeVDPM(types.SimpleNamespace(model=types.SimpleNamespace(decoder_depth=4))).state_dict(),
          "depth_head.w": torch.zeros(1)}  # the released weights carry heads VDPM drops
    torch.save(sd, tmp_path / "model.pt")
    predictor = VdpmPredictor(VdpmParams(weights=str(tmp_path / "model.pt")), "cpu")
    S, frames = 4, [40, 41, 42, 43]
    T = np.tile(np.eye(4), (S, 1, 1))
    T[:, :3, 3] = np.arange(S)[:, None] * np.array([0.1, 0.0, 0.05])
    depths, motion = [2.0, 2.2, 2.4, 2.6], [0.0, 0.01, 0.0]
    chunk = make_chunk(frames, H=48, W=64)
    predictor.model.scene, predictor.model.log_hw = (T, depths, motion), (48, 64)
    pairs = required_pairs((40, 43), (38, 41), None)
    pred = predictor.predict(chunk, pairs)
    validate_prediction(pred, chunk, pairs, "vdpm")
    np.testing.assert_allclose(pred.T_chunk_cam, T, atol=1e-6)
    _check_projection(pred, plan_mapping((48, 64)), pairs, frames, depths, motion)
