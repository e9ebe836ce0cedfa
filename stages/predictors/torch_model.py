"""``torch``: run a user-supplied PyTorch point-map model (any ``nn.Module`` given as "package.module:Class").

Nothing is downloaded: the class must be importable (installed, or on PYTHONPATH) and the weights are a local file.
``torch`` is imported lazily (inside the predictor), so importing this module, ``stages.predict`` or ``pipeline``
never pulls it in.

Model contract
--------------
The class is built as ``Class(**init_kwargs)``, loaded with the checkpoint's state dict (every key must match:
missing, unexpected or wrongly shaped tensors are a ConfigError), put in ``eval()`` mode and called once per chunk,
under ``torch.inference_mode()`` (and ``torch.autocast`` on CUDA when ``autocast`` is bf16/fp16)::

    out = model(images)        # images: Tensor[S, 3, H, W] float32, RGB in [0, 1], at the log's resolution

S frames of the chunk in time order; H x W is the log's image size (resize inside the model if it needs a fixed
input size; its outputs must come back at H x W). ``out`` must be a dict (Tensors or numpy arrays) with

    "pts3d":       [S_t, S_i, H, W, 3]  target-major, like V-DPM: pts3d[t, i] = P_i(t), the pixels of source
                                        frame i placed at time t, in the chunk frame (the first camera);
    "conf":        [S_t, S_i, H, W]     confidence of each map, > 0 (V-DPM style 1 + exp(x); only the order
                                        matters downstream);
    "T_chunk_cam": [S, 4, 4]            camera-to-chunk poses (OpenCV cameras: x right, y down, z forward);
    "K":           [S, 3, 3]            intrinsics in the log's pixels (pixel centres at integer coordinates).

Simpler variant for static (per-frame) models such as a depth or point-map network: "pts3d" [S, H, W, 3] and
"conf" [S, H, W] give each frame's map at its own time, and P_i(t) = P_i(i) is used for every t.
Indices are chunk positions 0..S-1; the predictor maps them to global frame ids (``chunk.frames``), converts only
the requested (i, t) pairs to float32 numpy (indexing on the device first), and returns a ChunkPrediction. If
T_chunk_cam[0] is not the identity, poses and points are re-based onto the first camera.

Checkpoints: ``*.safetensors`` (needs the ``safetensors`` package) or anything else as a ``torch.save`` file read
with ``weights_only=True``: a state dict, or a dict holding one under "state_dict" / "model" / "model_state_dict";
a "module." prefix on every key (DistributedDataParallel) is stripped.
Fingerprint: the class spec, init_kwargs, autocast, version and the checkpoint's sha256 (not its path or mtime).
The class's code is not hashed: change ``version`` when it changes.
"""

from __future__ import annotations

import contextlib
import importlib
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from pydantic import field_validator

from pipeline.errors import ConfigError, PredictionError, first_line
from pipeline.params import StageParams, json_values
from stages.predictors.base import ChunkInput, ChunkPrediction

if TYPE_CHECKING:  # pragma: no cover
    import torch

SECTION = "predict.torch"


class TorchParams(StageParams):
    model: str = ""
    """The model class as "package.module:Class" (importable: installed or on PYTHONPATH)."""
    checkpoint: str = ""
    """Local path of the weights: a torch.save state dict (.pt/.pth) or a .safetensors file; its sha256 is hashed."""
    init_kwargs: dict[str, Any] = {}
    """Keyword arguments for the class constructor (JSON values), e.g. {"depth": 4}."""
    autocast: Literal["off", "bf16", "fp16"] = "off"
    """Mixed precision of the forward pass on CUDA (ignored on CPU); outputs are cast to float32."""
    version: str = ""
    """Free-form tag of the model's code: change it to recompute cached predictions after editing the class."""

    @field_validator("init_kwargs")
    @classmethod
    def _json_able(cls, v: dict[str, Any]) -> dict[str, Any]:
        return json_values(v, "init_kwargs")

    def hashed(self) -> dict[str, Any]:
        d = self.model_dump(mode="json")
        path = d.pop("checkpoint")
        d["checkpoint_sha256"] = checkpoint_sha256(path, f"{SECTION}.checkpoint")
        return d


# ---------------------------------------------------------------------------------------------------- helpers
def require_file(path: str, key: str, what: str) -> Path:
    """The existing local file ``path`` names, or a ConfigError telling which --set to pass."""
    if not path:
        raise ConfigError(f"{key} is not set: pass --set {key}=PATH to the local {what}")
    p = Path(path).expanduser()
    if not p.is_file():
        raise ConfigError(f"{key}={path} does not exist or is not a file: pass --set {key}=PATH to the local {what}")
    return p


def checkpoint_sha256(path: str, key: str) -> str:
    """Content hash of a weights file (cached by path, size, mtime), for fingerprints."""
    from pipeline.fingerprint import file_sha256

    return file_sha256(require_file(path, key, "weights file"))


def import_class(spec: str, key: str = f"{SECTION}.model") -> type:
    """Import "package.module:Class"; one-line ConfigError naming the fix on any failure."""
    mod_name, sep, cls_name = spec.partition(":")
    if not sep or not mod_name.strip() or not cls_name.strip() or ":" in cls_name:
        raise ConfigError(f"{key}={spec!r} is not \"package.module:Class\": pass e.g. "
                          f"--set {key}=my_models.net:PointNet")
    mod_name, cls_name = mod_name.strip(), cls_name.strip()
    try:
        module = importlib.import_module(mod_name)
    except ModuleNotFoundError as e:
        if e.name and (mod_name == e.name or mod_name.startswith(e.name + ".")):
            raise ConfigError(f"{key}: module {mod_name!r} not found; install it or add its folder to PYTHONPATH, "
                              "and check the spelling of \"package.module:Class\"") from e
        raise ConfigError(f"{key}: importing {mod_name!r} failed ({first_line(e)}); install the missing "
                          "dependency") from e
    except Exception as e:  # noqa: BLE001 - any error while executing the user's module
        raise ConfigError(f"{key}: importing {mod_name!r} failed ({first_line(e)}); fix the module") from e
    obj = module
    for part in cls_name.split("."):
        if not hasattr(obj, part):
            raise ConfigError(f"{key}: module {mod_name!r} has no {cls_name!r}; check the class name after the ':'")
        obj = getattr(obj, part)
    if not isinstance(obj, type):
        raise ConfigError(f"{key}: {spec!r} is a {type(obj).__name__}, not a class; name the nn.Module subclass")
    return obj


def resolve_device(device: str) -> torch.device:
    """``torch.device`` for the --device string, checking that it is usable here."""
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError) as e:
        raise ConfigError(f"--device {device!r} is not a torch device ({first_line(e)}); use cpu, cuda or cuda:N") from e
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"--device {device} but torch {torch.__version__} sees no CUDA GPU; "
                              "install a CUDA build of torch or pass --device cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ConfigError(f"--device {device} but only {torch.cuda.device_count()} CUDA device(s) exist; "
                              "pass --device cuda:0")
    elif dev.type == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(f"--device {device} but MPS is not available; pass --device cpu")
    return dev


def autocast_context(device: torch.device, mode: str):
    """torch.autocast for bf16/fp16 on CUDA; a no-op otherwise."""
    import torch

    if mode == "off" or device.type != "cuda":
        return contextlib.nullcontext()
    return torch.autocast("cuda", dtype={"bf16": torch.bfloat16, "fp16": torch.float16}[mode])


def read_state_dict(path: Path, key: str) -> dict[str, torch.Tensor]:
    """Tensors of a .safetensors or torch.save checkpoint, on the CPU (never downloads, never unpickles code)."""
    import torch

    if path.suffix == ".safetensors":
        try:
            from safetensors.torch import load_file
        except ImportError as e:
            raise ConfigError(f"{key}={path} is a .safetensors file but the safetensors package is not installed: "
                              "pip install safetensors, or save a .pt state dict with torch.save") from e
        try:
            return dict(load_file(str(path), device="cpu"))
        except Exception as e:  # noqa: BLE001
            raise ConfigError(f"{key}={path}: not a readable safetensors file ({first_line(e)}); re-export it") from e
    try:
        obj = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - pickle errors, truncated zip, foreign objects
        raise ConfigError(f"{key}={path}: cannot read it as a plain torch state dict ({first_line(e)}); "
                          "save it with torch.save(model.state_dict(), PATH)") from e
    if isinstance(obj, Mapping) and not all(isinstance(v, torch.Tensor) for v in obj.values()):
        for wrapper in ("state_dict", "model", "model_state_dict"):
            if isinstance(obj.get(wrapper), Mapping):
                obj = obj[wrapper]
                break
    if not isinstance(obj, Mapping) or not obj or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise ConfigError(f"{key}={path} holds no state dict of tensors; save it with "
                          "torch.save(model.state_dict(), PATH)")
    sd = {str(k): v for k, v in obj.items()}
    if all(k.startswith("module.") for k in sd):
        sd = {k[len("module."):]: v for k, v in sd.items()}
    return sd


def _few(keys: list[str], n: int = 4) -> str:
    return ", ".join(keys[:n]) + (f", ... ({len(keys)} in all)" if len(keys) > n else "")


def load_weights(module: torch.nn.Module, state_dict: dict[str, torch.Tensor], path: Path, key: str) -> None:
    """Strict load: every parameter/buffer present with its shape, nothing extra; else one ConfigError."""
    name = type(module).__name__
    own = module.state_dict()
    bad_shape = [f"{k} {tuple(v.shape)} vs {tuple(own[k].shape)}" for k, v in state_dict.items()
                 if k in own and tuple(v.shape) != tuple(own[k].shape)]
    if bad_shape:
        raise ConfigError(f"{key}={path} does not fit {name}: shape mismatch (checkpoint vs model) in "
                          f"{_few(bad_shape, 3)}; check init_kwargs or use the checkpoint saved from this model")
    try:
        result = module.load_state_dict(state_dict, strict=False)
    except RuntimeError as e:
        raise ConfigError(f"{key}={path} does not fit {name} ({first_line(e)}); check init_kwargs or use the "
                          "checkpoint saved from this model") from e
    missing = list(getattr(result, "missing_keys", []))
    unexpected = list(getattr(result, "unexpected_keys", []))
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing key(s) ({_few(missing)})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected key(s) ({_few(unexpected)})")
        raise ConfigError(f"{key}={path} does not match {name}: {'; '.join(parts)}; use the checkpoint saved "
                          "from this class with the same init_kwargs")


def rebase_to_first_camera(T_chunk_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """(poses with T[0] exactly the identity, the 4x4 to apply to points) — None when no re-basing is needed."""
    T = np.asarray(T_chunk_cam, dtype=np.float64).copy()
    M = None
    if not np.allclose(T[0], np.eye(4), atol=1e-6):
        M = np.linalg.inv(T[0])
        T = np.einsum("ij,sjk->sik", M, T)
    T[0] = np.eye(4)
    return T, M


def apply_rigid(M: np.ndarray | None, points: np.ndarray) -> np.ndarray:
    """points (..., 3) transformed by the 4x4 ``M`` (identity when None), float32."""
    if M is None:
        return np.asarray(points, dtype=np.float32)
    return (points @ M[:3, :3].T.astype(np.float32) + M[:3, 3].astype(np.float32)).astype(np.float32)


def chunk_positions(frames: np.ndarray, pairs: list[tuple[int, int]], where: str) -> dict[int, int]:
    """global frame index -> chunk position, checking that every requested frame belongs to the chunk."""
    pos = {int(f): j for j, f in enumerate(np.asarray(frames).tolist())}
    outside = sorted({f for pair in pairs for f in pair if f not in pos})
    if outside:
        raise PredictionError(f"{where}: requested frames {outside[:5]} are not in the chunk "
                              f"(frames {min(pos)}..{max(pos)}); the pair list does not match the chunk")
    return pos


def _to_numpy(x: Any, dtype=np.float32) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach()
        if x.is_floating_point() and dtype == np.float32:
            x = x.float()
        elif x.is_floating_point():
            x = x.double()
        return x.cpu().numpy().astype(dtype, copy=False)
    return np.asarray(x, dtype=dtype)


def model_outputs_to_prediction(out: Any, frames: np.ndarray, pairs: list[tuple[int, int]],
                                log_hw: tuple[int, int], where: str) -> ChunkPrediction:
    """Convert a model's output dict (see the module docstring) to a ChunkPrediction for ``pairs`` only."""
    S, (H, W) = len(frames), log_hw
    contract = "see the model contract in stages/predictors/torch_model.py"
    if not isinstance(out, Mapping):
        raise PredictionError(f"{where}: the model returned a {type(out).__name__}, expected a dict with keys "
                              f"pts3d, conf, T_chunk_cam, K; {contract}")
    missing = [k for k in ("pts3d", "conf", "T_chunk_cam", "K") if k not in out]
    if missing:
        raise PredictionError(f"{where}: the model output lacks {', '.join(missing)} (has {', '.join(map(str, out))}); "
                              f"{contract}")
    pts, conf = out["pts3d"], out["conf"]
    shape = lambda x: tuple(int(n) for n in x.shape)  # noqa: E731
    if shape(pts) == (S, S, H, W, 3) and shape(conf) == (S, S, H, W):
        static = False
    elif shape(pts) == (S, H, W, 3) and shape(conf) == (S, H, W):
        static = True
    else:
        raise PredictionError(f"{where}: the model returned pts3d {shape(pts)} / conf {shape(conf)}, expected "
                              f"({S}, {S}, {H}, {W}, 3) / ({S}, {S}, {H}, {W}) (target-major) or the static "
                              f"({S}, {H}, {W}, 3) / ({S}, {H}, {W}); {contract}")
    if shape(out["T_chunk_cam"]) != (S, 4, 4) or shape(out["K"]) != (S, 3, 3):
        raise PredictionError(f"{where}: the model returned T_chunk_cam {shape(out['T_chunk_cam'])} / K "
                              f"{shape(out['K'])}, expected ({S}, 4, 4) / ({S}, 3, 3); {contract}")
    pos = chunk_positions(frames, pairs, where)
    T, M = rebase_to_first_camera(_to_numpy(out["T_chunk_cam"], np.float64))
    K = _to_numpy(out["K"], np.float64)
    points, confidence = {}, {}
    for i, t in pairs:
        ji, jt = pos[i], pos[t]
        p, c = (pts[ji], conf[ji]) if static else (pts[jt, ji], conf[jt, ji])
        points[(i, t)] = apply_rigid(M, _to_numpy(p))
        confidence[(i, t)] = _to_numpy(c)
    return ChunkPrediction(T_chunk_cam=T, K=K, points=points, confidence=confidence)


def rgb_to_tensor(rgb: np.ndarray, device: torch.device) -> torch.Tensor:
    """(S, H, W, 3) uint8 -> Tensor[S, 3, H, W] float32 in [0, 1] on ``device`` (uint8 travels, then converts)."""
    import torch

    rgb = np.ascontiguousarray(rgb)
    x = torch.from_numpy(rgb if rgb.flags.writeable else rgb.copy()).to(device)
    return x.permute(0, 3, 1, 2).float().div_(255.0)


# ---------------------------------------------------------------------------------------------------- predictor
class TorchPredictor:
    """A user's nn.Module behind the predictor contract; see the module docstring."""

    name = "torch"

    def __init__(self, params: TorchParams, device: str = "cpu"):
        import torch

        self.p = params
        path = require_file(params.checkpoint, f"{SECTION}.checkpoint", "weights file")
        cls = import_class(params.model, f"{SECTION}.model")
        if not issubclass(cls, torch.nn.Module):
            raise ConfigError(f"{SECTION}.model: {params.model} is not a torch.nn.Module subclass; "
                              "name the model class")
        self.device = resolve_device(device)
        try:
            model = cls(**params.init_kwargs)
        except Exception as e:  # noqa: BLE001 - the user's constructor
            raise ConfigError(f"{SECTION}.init_kwargs: {cls.__name__}(**{params.init_kwargs}) failed "
                              f"({first_line(e)}); fix --set {SECTION}.init_kwargs=...") from e
        load_weights(model, read_state_dict(path, f"{SECTION}.checkpoint"), path, f"{SECTION}.checkpoint")
        self.model = model.to(self.device).eval()

    def predict(self, chunk: ChunkInput, pairs: list[tuple[int, int]]) -> ChunkPrediction:
        import torch

        where = f"predictor 'torch' ({self.p.model}) on chunk {chunk.chunk}"
        images = rgb_to_tensor(chunk.rgb, self.device)
        with torch.inference_mode(), autocast_context(self.device, self.p.autocast):
            try:
                out = self.model(images)
            except torch.cuda.OutOfMemoryError as e:
                raise PredictionError(f"{where}: CUDA out of memory ({first_line(e)}); use shorter chunks "
                                      "(--set chunk.length=...) or autocast=bf16") from e
            return model_outputs_to_prediction(out, chunk.frames, pairs, chunk.shape_hw, where)
