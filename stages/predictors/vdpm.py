"""``vdpm``: the real V-DPM model (eldar/vdpm) as the local predictor, from a user-installed package and local weights.

Nothing is installed or downloaded here. V-DPM has no pip package: clone https://github.com/eldar/vdpm, install its
requirements (they include facebookresearch/vggt, whose camera/DPT heads and ``pose_encoding_to_extri_intri`` it
uses) and put the clone on PYTHONPATH so that ``import dpm.model`` works; download its weights (``model.pt``, the
file the demos fetch from huggingface.co/edgarsucar/vdpm) yourself and pass ``--set predict.vdpm.weights=PATH``.
``torch`` is imported lazily, inside the predictor.

What runs, per chunk of S frames (as V-DPM's own demos do):

1. Preprocess (``plan_mapping`` + ``preprocess_frames``), mode "crop" (the demos' default): resize every frame to
   width ``width`` (518) and height round(H * width / W / 14) * 14 (aspect kept up to the rounding to the 14-pixel
   patch grid); if that height exceeds ``width`` (portrait), centre-crop it to ``width``. Mode "pad" (the gradio
   demo's alternative): the longer side becomes ``width``, the shorter is rounded to a multiple of 14, and the frame
   is centred on a white ``width`` x ``width`` canvas. Resampling: area averaging when shrinking, bicubic when
   enlarging (the demos use PIL bicubic, which also antialiases when shrinking). RGB in [0, 1].
2. ``model.inference(None, images=imgs[None])`` under ``torch.no_grad()`` (V-DPM's bf16 autocast is inside it).
3. Convert (``vdpm_outputs_to_prediction``, pure numpy, testable without V-DPM):
   * ``pose_enc`` -> camera-from-world extrinsics (world = V-DPM's first camera) -> inverted to camera-to-chunk
     poses; if T[0] is not the identity, poses and points are re-based onto the first camera, and T[0] is set
     exactly to the identity.
   * intrinsics back to the log's pixels: vggt's K has the principal point at (W/2, H/2), i.e. pixel *corners* at
     integer coordinates; the log's pixel centres are at integer coordinates (image centre (W-1)/2). So
     K_log = C @ inv(A) @ K_model with A the log->model scale + crop/pad offset in corner coordinates and
     C the half-pixel shift (-0.5).
   * point maps and confidences resampled back to the log's H x W by ``cv2.remap`` at each log pixel centre's
     position in the model image (bilinear by default, ``resample``; bilinear blends points across depth edges,
     nearest does not invent points but is blocky). Log pixels that fall outside the model image (rows cut off
     by the portrait crop) get the nearest edge's points and confidence exactly 1.0, below every real V-DPM
     confidence (1 + exp(x) > 1), so they rank last.
   Only the requested (i, t) pairs are converted: P_i(t) = pointmaps[t]["pts3d"][0, i] (target-major).
Scale is arbitrary per chunk (registration estimates Sim(3)). Fingerprint: every param but ``weights``, plus the
weights' sha256; the installed V-DPM code is not hashed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import cv2
import numpy as np
from pydantic import Field

from pipeline.errors import ConfigError, PredictionError
from pipeline.params import StageParams
from stages.predictors.base import ChunkInput, ChunkPrediction
from stages.predictors.torch_model import (apply_rigid, checkpoint_sha256, chunk_positions, rebase_to_first_camera,
                                           require_file)

SECTION = "predict.vdpm"
PATCH = 14
INSTALL_HINT = ("V-DPM is not installed: clone https://github.com/eldar/vdpm, pip install -r requirements.txt "
                "(it brings vggt), put the clone on PYTHONPATH so `import dpm.model` works, "
                f"and pass --set {SECTION}.weights=PATH to its model.pt")
OUTSIDE_CONF = 1.0  # confidence of log pixels outside the model image (V-DPM's own are 1 + exp(x) > 1)


class VdpmParams(StageParams):
    weights: str = ""
    """Local path of V-DPM's weights (model.pt from huggingface.co/edgarsucar/vdpm); its sha256 is hashed."""
    width: int = Field(518, ge=PATCH, multiple_of=PATCH)
    """Model input width in pixels (V-DPM/VGGT use 518); the height is rounded to a multiple of 14."""
    mode: Literal["crop", "pad"] = "crop"
    """Preprocessing: "crop" (width fixed, portrait frames centre-cropped, as V-DPM's demos) or "pad" (square)."""
    resample: Literal["bilinear", "nearest"] = "bilinear"
    """Interpolation of point maps and confidences back to the log's resolution."""
    decoder_depth: int = Field(4, ge=1)
    """V-DPM's decoder depth (configs/model/dpm.yaml: 4); must match the weights."""

    def hashed(self) -> dict[str, Any]:
        d = self.model_dump(mode="json")
        path = d.pop("weights")
        d["weights_sha256"] = checkpoint_sha256(path, f"{SECTION}.weights")
        return d


# ---------------------------------------------------------------------------------------------------- geometry
@dataclass(frozen=True)
class ImageMapping:
    """How a log frame becomes the model image: resize to ``resized_hw``, then place its top-left corner at
    ``offset_yx`` in a ``model_hw`` canvas (negative = cropped away, positive = padding)."""

    log_hw: tuple[int, int]
    resized_hw: tuple[int, int]
    offset_yx: tuple[int, int]
    model_hw: tuple[int, int]

    @property
    def scale_yx(self) -> tuple[float, float]:
        return self.resized_hw[0] / self.log_hw[0], self.resized_hw[1] / self.log_hw[1]

    @property
    def identity(self) -> bool:
        return self.log_hw == self.resized_hw == self.model_hw and self.offset_yx == (0, 0)

    def log_to_model_corner(self) -> np.ndarray:
        """3x3 A: log pixel-corner coordinates -> model pixel-corner coordinates (scale, then offset)."""
        sy, sx = self.scale_yx
        oy, ox = self.offset_yx
        return np.array([[sx, 0.0, ox], [0.0, sy, oy], [0.0, 0.0, 1.0]])

    def sample_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) float32 maps: the model-image position (pixel centres at integers) of every log pixel centre."""
        H, W = self.log_hw
        sy, sx = self.scale_yx
        oy, ox = self.offset_yx
        xs = ((np.arange(W) + 0.5) * sx - 0.5 + ox).astype(np.float32)
        ys = ((np.arange(H) + 0.5) * sy - 0.5 + oy).astype(np.float32)
        return np.broadcast_to(xs[None, :], (H, W)).copy(), np.broadcast_to(ys[:, None], (H, W)).copy()


def _round14(x: float) -> int:
    return max(PATCH, int(round(x / PATCH)) * PATCH)


def plan_mapping(log_hw: tuple[int, int], width: int = 518, mode: str = "crop") -> ImageMapping:
    """The resize + crop/pad V-DPM's demos apply to an H x W frame (see the module docstring)."""
    H, W = int(log_hw[0]), int(log_hw[1])
    if mode == "crop":
        rh, rw = _round14(H * width / W), width
        mh = min(rh, width)
        return ImageMapping((H, W), (rh, rw), (-((rh - mh) // 2), 0), (mh, width))
    if mode == "pad":
        if W >= H:
            rh, rw = _round14(H * width / W), width
        else:
            rh, rw = width, _round14(W * width / H)
        return ImageMapping((H, W), (rh, rw), ((width - rh) // 2, (width - rw) // 2), (width, width))
    raise ConfigError(f"{SECTION}.mode={mode!r} is unknown; use crop or pad")


def preprocess_frames(rgb: np.ndarray, mapping: ImageMapping) -> np.ndarray:
    """(S, H, W, 3) uint8 -> (S, 3, mh, mw) float32 RGB in [0, 1], resized and cropped/padded (white) per mapping."""
    rh, rw = mapping.resized_hw
    mh, mw = mapping.model_hw
    oy, ox = mapping.offset_yx
    shrink = rh * rw < mapping.log_hw[0] * mapping.log_hw[1]
    interp = cv2.INTER_AREA if shrink else cv2.INTER_CUBIC
    out = np.ones((len(rgb), mh, mw, 3), np.float32)
    # the part of the resized frame that lands on the canvas
    y0, x0 = max(0, -oy), max(0, -ox)
    y1, x1 = min(rh, mh - oy), min(rw, mw - ox)
    for s, frame in enumerate(rgb):
        img = frame if (rh, rw) == mapping.log_hw else cv2.resize(frame, (rw, rh), interpolation=interp)
        img = np.clip(img.astype(np.float32) / 255.0, 0.0, 1.0)
        out[s, y0 + oy:y1 + oy, x0 + ox:x1 + ox] = img[y0:y1, x0:x1]
    return np.ascontiguousarray(out.transpose(0, 3, 1, 2))


def model_K_to_log(K_model: np.ndarray, mapping: ImageMapping) -> np.ndarray:
    """(S, 3, 3) intrinsics in model pixels (vggt: pixel corners at integers) -> log pixels (centres at integers)."""
    C = np.array([[1.0, 0.0, -0.5], [0.0, 1.0, -0.5], [0.0, 0.0, 1.0]])
    return np.einsum("ij,sjk->sik", C @ np.linalg.inv(mapping.log_to_model_corner()),
                     np.asarray(K_model, np.float64))


def resample_to_log(image: np.ndarray, mapping: ImageMapping, interpolation: str = "bilinear",
                    grid: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """A (mh, mw[, C]) float32 model-resolution map sampled at every log pixel -> (H, W[, C]); edges replicated."""
    image = np.ascontiguousarray(image, dtype=np.float32)
    if mapping.identity:
        return image.copy()
    map_x, map_y = grid if grid is not None else mapping.sample_grid()
    flag = cv2.INTER_LINEAR if interpolation == "bilinear" else cv2.INTER_NEAREST
    out = cv2.remap(image, map_x, map_y, flag, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(mapping.log_hw + image.shape[2:])


def outside_mask(mapping: ImageMapping, grid: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """(H, W) bool: log pixels whose centre falls outside the model image (cropped away)."""
    map_x, map_y = grid if grid is not None else mapping.sample_grid()
    mh, mw = mapping.model_hw
    return (map_x < -0.5) | (map_x > mw - 0.5) | (map_y < -0.5) | (map_y > mh - 0.5)


def vdpm_outputs_to_prediction(outputs: dict[str, Any], frames: np.ndarray, pairs: list[tuple[int, int]],
                               mapping: ImageMapping, interpolation: str = "bilinear",
                               where: str = "predictor 'vdpm'") -> ChunkPrediction:
    """V-DPM's outputs (numpy, model resolution) -> ChunkPrediction in the log's pixels, for ``pairs`` only.

    ``outputs``:
        "pts3d":     indexable as pts3d[t][i] -> (mh, mw, 3): an (S_t, S_i, mh, mw, 3) array, or a list over target
                     time t of (S_i, mh, mw, 3) arrays (None for target times no pair needs); P_i(t) = pts3d[t][i];
        "conf":      the same layout, (mh, mw) per map;
        "extrinsic": (S, 3, 4) or (S, 4, 4) camera-from-world (world = V-DPM's first camera), OpenCV convention;
        "intrinsic": (S, 3, 3) in model pixels as vggt builds them (principal point (mw/2, mh/2)).
    Chunk positions are mapped to the global frame ids ``frames``; see the module docstring for the bookkeeping.
    """
    S = len(frames)
    mh, mw = mapping.model_hw
    E = np.asarray(outputs["extrinsic"], np.float64)
    Km = np.asarray(outputs["intrinsic"], np.float64)
    if E.shape not in ((S, 3, 4), (S, 4, 4)) or Km.shape != (S, 3, 3):
        raise PredictionError(f"{where}: extrinsic {E.shape} / intrinsic {Km.shape}, expected ({S}, 3, 4) / "
                              f"({S}, 3, 3)")
    E4 = np.tile(np.eye(4), (S, 1, 1))
    E4[:, :3, :] = E[:, :3, :]
    T, M = rebase_to_first_camera(np.linalg.inv(E4))
    K = model_K_to_log(Km, mapping)
    pos = chunk_positions(frames, pairs, where)
    grid = None if mapping.identity else mapping.sample_grid()
    outside = outside_mask(mapping, grid) if grid is not None else None
    any_outside = outside is not None and bool(outside.any())
    points, confidence = {}, {}
    for i, t in pairs:
        ji, jt = pos[i], pos[t]
        row_p, row_c = outputs["pts3d"][jt], outputs["conf"][jt]
        if row_p is None or row_c is None:
            raise PredictionError(f"{where}: no point maps for target time {t} (chunk position {jt})")
        p = np.asarray(row_p[ji], np.float32)
        c = np.asarray(row_c[ji], np.float32)
        if p.shape != (mh, mw, 3) or c.shape != (mh, mw):
            raise PredictionError(f"{where}: P_{i}({t}) has shape {p.shape} / conf {c.shape} at model resolution, "
                                  f"expected ({mh}, {mw}, 3) / ({mh}, {mw})")
        p = apply_rigid(M, resample_to_log(p, mapping, interpolation, grid))
        c = resample_to_log(c, mapping, interpolation, grid)
        if any_outside:
            c[outside] = OUTSIDE_CONF
        points[(i, t)] = p
        confidence[(i, t)] = c
    return ChunkPrediction(T_chunk_cam=T, K=K, points=points, confidence=confidence)


# ---------------------------------------------------------------------------------------------------- predictor
def _import_vdpm():
    """(VDPM class, pose_encoding_to_extri_intri) from the user's installation, or a ConfigError with the hint."""
    try:
        from dpm.model import VDPM
        from vggt.utils.pose_enc import pose_encoding_to_extri_intri
    except ImportError as e:
        missing = getattr(e, "name", None) or str(e)
        raise ConfigError(f"{INSTALL_HINT} (import failed: {missing})") from e
    return VDPM, pose_encoding_to_extri_intri


def _vdpm_config(decoder_depth: int):
    """The config object VDPM(cfg) reads (only cfg.model.decoder_depth); an OmegaConf one when available."""
    values = {"model": {"name": "dpm-video", "decoder_depth": int(decoder_depth)}}
    try:
        from omegaconf import OmegaConf

        return OmegaConf.create(values)
    except ImportError:
        from types import SimpleNamespace

        return SimpleNamespace(model=SimpleNamespace(**values["model"]))


class VdpmPredictor:
    """V-DPM behind the predictor contract; see the module docstring."""

    name = "vdpm"

    def __init__(self, params: VdpmParams, device: str = "cpu"):
        from pipeline.errors import first_line
        from stages.predictors.torch_model import load_weights, read_state_dict, resolve_device

        self.p = params
        VDPM, self._decode_pose = _import_vdpm()
        path = require_file(params.weights, f"{SECTION}.weights", "V-DPM weights file (model.pt)")
        self.device = resolve_device(device)
        try:
            model = VDPM(_vdpm_config(params.decoder_depth))
        except Exception as e:  # noqa: BLE001 - the user's installation
            raise ConfigError(f"building V-DPM failed ({first_line(e)}); check the V-DPM/vggt installation "
                              "(its requirements.txt) and predict.vdpm.decoder_depth") from e
        load_weights(model, read_state_dict(path, f"{SECTION}.weights"), path, f"{SECTION}.weights")
        self.model = model.to(self.device).eval()

    def predict(self, chunk: ChunkInput, pairs: list[tuple[int, int]]) -> ChunkPrediction:
        import torch

        where = f"predictor 'vdpm' on chunk {chunk.chunk}"
        mapping = plan_mapping(chunk.shape_hw, self.p.width, self.p.mode)
        images = torch.from_numpy(preprocess_frames(chunk.rgb, mapping)).to(self.device)
        pos = chunk_positions(chunk.frames, pairs, where)
        needed_t = {pos[t] for _, t in pairs}
        try:
            with torch.no_grad():  # V-DPM's inference() leaves autograd on; its demos wrap it like this
                res = self.model.inference(None, images=images[None])
                extri, intri = self._decode_pose(res["pose_enc"], mapping.model_hw)
                maps = res["pointmaps"]
                pts = [maps[j]["pts3d"][0].float().cpu().numpy() if j in needed_t else None for j in range(len(maps))]
                conf = [maps[j]["conf"][0].float().cpu().numpy() if j in needed_t else None for j in range(len(maps))]
                outputs = {"pts3d": pts, "conf": conf, "extrinsic": extri[0].double().cpu().numpy(),
                           "intrinsic": intri[0].double().cpu().numpy()}
        except torch.cuda.OutOfMemoryError as e:
            raise PredictionError(f"{where}: CUDA out of memory on {len(chunk.frames)} frames at "
                                  f"{mapping.model_hw[1]}x{mapping.model_hw[0]}; use shorter chunks "
                                  "(--set chunk.length=...) or a smaller predict.vdpm.width") from e
        finally:
            res = maps = None
            if self.device.type == "cuda":
                torch.cuda.empty_cache()
        if len(outputs["pts3d"]) != len(chunk.frames):
            raise PredictionError(f"{where}: V-DPM returned {len(outputs['pts3d'])} target times for "
                                  f"{len(chunk.frames)} frames; check the installed V-DPM version")
        return vdpm_outputs_to_prediction(outputs, chunk.frames, pairs, mapping, self.p.resample, where)
