"""predict: run the frozen local predictor on one chunk; store the (i, t) maps downstream needs."""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from pydantic import Field

from pipeline.errors import InputError
from pipeline.params import Runtime, StageParams
from pipeline.stage import ArtifactSpec, Resources, Stage, StageContext
from schemas.pairs import required_pairs
from stages.io.chunks import chunk_ranges
from stages.io.pointmaps import ENCODINGS
from stages.predictors.oracle import OracleParams
from stages.predictors.plugin import PluginParams
from stages.predictors.precomputed import PrecomputedParams
from stages.predictors.rgbd_flow import RgbdFlowParams
from stages.predictors.torch_model import TorchParams
from stages.predictors.vdpm import VdpmParams

PredictorName = Literal["oracle", "rgbd-flow", "torch", "vdpm", "plugin", "precomputed"]
ON_RAYS = frozenset({"rgbd-flow"})
"""Predictors whose P_i(i) lie on their pixels' rays by construction (``encoding: auto`` stores them as rays)."""


class PredictParams(StageParams):
    predictor: PredictorName = "oracle"
    """Local predictor run on each chunk: oracle (synthetic logs), rgbd-flow (RGB-D, no weights), torch, vdpm,
    plugin (your own class), precomputed (files made elsewhere, docs/predictions.md)."""
    oracle: OracleParams = OracleParams()
    """Params of the simulated `oracle` predictor (used when predictor=oracle)."""
    rgbd_flow: RgbdFlowParams = RgbdFlowParams()
    """Params of the weights-free `rgbd-flow` predictor (used when predictor=rgbd-flow)."""
    torch: TorchParams = TorchParams()
    """Params of the generic PyTorch point-map model (used when predictor=torch)."""
    vdpm: VdpmParams = VdpmParams()
    """Params of the V-DPM adapter (used when predictor=vdpm)."""
    plugin: PluginParams = PluginParams()
    """Your own predictor class (used when predictor=plugin)."""
    precomputed: PrecomputedParams = PrecomputedParams()
    """Folder of per-chunk prediction files made elsewhere (used when predictor=precomputed)."""
    preview_points: int = 4000
    """Points per frame in the Foxglove preview cloud of pointmaps.mcap."""
    encoding: Literal[("auto", *ENCODINGS)] = "auto"
    """How dense maps are stored: compact (float16 / quantised deltas, every coordinate within 2**-10 of the
    point's distance, confidences within 0.27 %; schemas/tensor.py), rays (as compact, but each P_i(i) as its
    depth in camera i plus int16 offsets from the pixel rays, every point within 1.5e-3 of its distance from
    camera i: smaller when the points lie near their rays), lossless float32 (about 4x the bytes), or auto:
    rays for the predictors in ``ON_RAYS`` (their P_i(i) is the sensor depth lifted along the rays, which rays
    stores in a tenth of the bytes), compact for the others."""
    track_every: int = Field(5, ge=0)
    """Every this many video frames, the frame's dense tracks P_f(t) to the chunk's end are stored (the dense
    tracking snippets start there, as in the paper's protocol); 0 stores only the reference row."""

    @property
    def selected(self) -> StageParams:
        return getattr(self, self.predictor.replace("-", "_"))

    @property
    def resolved_encoding(self) -> str:
        """``encoding`` with auto resolved for the selected predictor."""
        if self.encoding != "auto":
            return self.encoding
        return "rays" if self.predictor in ON_RAYS else "compact"

    def hashed(self) -> dict[str, Any]:
        # Only the selected predictor's params change results (its hashed() may hash weights by content).
        return {"predictor": self.predictor, self.predictor: self.selected.hashed(),
                "preview_points": self.preview_points, "track_every": self.track_every,
                "encoding": self.resolved_encoding}


_PREDICTORS: dict[str, Any] = {}


def make_predictor(params: PredictParams, device: str = "cpu"):
    """The predictor for these params, built once per process (model predictors load weights when built)."""
    from pipeline.fingerprint import fingerprint

    key = fingerprint([params.hashed(), device])
    if key not in _PREDICTORS:
        if params.predictor == "oracle":
            from stages.predictors.oracle import OraclePredictor

            _PREDICTORS[key] = OraclePredictor(params.oracle)
        elif params.predictor == "rgbd-flow":
            from stages.predictors.rgbd_flow import RgbdFlowPredictor

            _PREDICTORS[key] = RgbdFlowPredictor(params.rgbd_flow)
        elif params.predictor == "torch":
            from stages.predictors.torch_model import TorchPredictor

            _PREDICTORS[key] = TorchPredictor(params.torch, device)
        elif params.predictor == "vdpm":
            from stages.predictors.vdpm import VdpmPredictor

            _PREDICTORS[key] = VdpmPredictor(params.vdpm, device)
        elif params.predictor == "precomputed":
            from stages.predictors.precomputed import PrecomputedPredictor

            _PREDICTORS[key] = PrecomputedPredictor(params.precomputed)
        else:
            from stages.predictors import plugin

            _PREDICTORS[key] = plugin.build(params.plugin, device)
    return _PREDICTORS[key]


def predictor_resources(params: PredictParams, device: str) -> Resources:
    """What one chunk's prediction needs: the model predictors need a GPU when they run on CUDA, a plugin says
    so itself, oracle, rgbd-flow and precomputed (reading files) are CPU work."""
    if params.predictor in ("torch", "vdpm"):
        return Resources(gpu=1 if device.startswith("cuda") else 0)
    if params.predictor == "plugin":
        from stages.predictors.plugin import gpus_needed

        return Resources(gpu=gpus_needed(params.plugin))
    return Resources()


def predictor_requirements(params: PredictParams, source) -> str | None:
    """Why the selected predictor cannot run on ``source`` (a SourceSpec), or None."""
    if params.predictor == "oracle":
        from stages.io.ground_truth import has_scene_ground_truth

        if not has_scene_ground_truth(source.path):
            return (f"the oracle predictor simulates a predictor from per-pixel scene ground truth, which "
                    f"{source.path} lacks (logs from `longdpm synth` have it); for real RGB-D logs use --predictor rgbd-flow, for monocular logs a model "
                    "with local weights (--predictor torch or vdpm)")
    if params.predictor == "rgbd-flow" and source.depth_topic is None:
        return (f"the rgbd-flow predictor needs depth, and {source.path} has no depth topic; pass --depth-topic, "
                "or use a model with local weights for monocular logs (--predictor torch or vdpm)")
    if params.predictor in ("torch", "vdpm"):
        params.selected.hashed()  # raises a clear ConfigError when the weights path is unset or missing
    if params.predictor == "plugin":
        from stages.predictors.plugin import requirements

        return requirements(params.plugin, source.path)
    if params.predictor == "precomputed":
        from stages.predictors.precomputed import requirements

        return requirements(params.precomputed)
    return None


class PredictStage(Stage):
    name = "predict"
    version = "4"
    Params = PredictParams
    upstream = ("chunk",)
    unit_kind = "chunk"
    outputs = {"pointmaps": ArtifactSpec("pointmaps.mcap", "mcap", "P_i(t), C_i(t) in the chunk frame + previews"),
               "cameras": ArtifactSpec("cameras.parquet", "parquet", "T_chunk_cam and K per frame")}

    def resources_for(self, params: PredictParams, runtime: Runtime) -> Resources:
        return predictor_resources(params, runtime.device)

    def run(self, ctx: StageContext) -> dict:
        from stages.io.pointmaps import write_prediction
        from stages.io.source_log import SourceLog
        from stages.predictors.base import ChunkInput, validate_prediction

        p: PredictParams = ctx.params
        times, _, ranges = chunk_ranges(ctx)
        k = ctx.index
        s, e = ranges[k]
        log = SourceLog(ctx.source.path, ctx.source.image_topic, ctx.source.depth_topic,
                        ctx.source.calibration_topic)
        frames = log.read_frames(int(times[s]), int(times[e]))
        if len(frames) != e - s + 1:
            raise InputError(f"{ctx.source.path}: read {len(frames)} frames for chunk {k}, expected {e - s + 1}; "
                             "the log changed since chunking, rerun `longdpm run`")
        depth = [f.depth_m for f in frames]
        Ks = [f.K for f in frames]
        chunk = ChunkInput(chunk=k, frames=np.arange(s, e + 1), log_time_ns=times[s:e + 1],
                           rgb=np.stack([f.rgb for f in frames]),
                           depth_m=None if any(d is None for d in depth) else np.stack(depth),
                           K=None if any(K_ is None for K_ in Ks) else np.stack(Ks), source_path=ctx.source.path,
                           log_id=ctx.source.sha256)
        pairs = required_pairs(ranges[k], ranges[k - 1] if k > 0 else None,
                               ranges[k + 1] if k + 1 < len(ranges) else None, p.track_every)
        predictor = make_predictor(p, ctx.runtime.device)
        if p.predictor == "precomputed":  # files made elsewhere must match this run's chunking as a whole
            from stages.predictors.precomputed import check_chunk_count

            check_chunk_count(p.precomputed, ranges)
        pred = predictor.predict(chunk, pairs)
        validate_prediction(pred, chunk, pairs, p.predictor)
        write_prediction(ctx.out / "pointmaps.mcap", ctx.out / "cameras.parquet", chunk, pred, pairs,
                         ctx.provenance(self.name), p.preview_points, encoding=p.resolved_encoding)
        return {"pairs": len(pairs), "frames": [s, e]}
