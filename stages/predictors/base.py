"""The predictor contract: one chunk in, V-DPM-style dynamic point maps out, in the chunk's own frame.

Inputs (:class:`ChunkInput`), S frames of H x W pixels:
    rgb (S, H, W, 3) uint8; depth_m (S, H, W) float32 metres or None; K (S, 3, 3) or None.
Outputs (:class:`ChunkPrediction`), all in the chunk frame ``chunk_k`` = the chunk's first camera, at an
arbitrary scale:
    T_chunk_cam (S, 4, 4): camera-to-chunk poses (rigid; T_chunk_cam[0] is the identity);
    K (S, 3, 3): intrinsics in the log's pixels;
    points[(i, t)] (H, W, 3) float32: P_i(t), where the point seen at pixel u of source frame i is at time t;
    confidence[(i, t)] (H, W) float32 > 0 (V-DPM's 1 + exp(x) >= 1; only the ordering matters downstream).
(i, t) are global frame indices; only the pairs in ``schemas.pairs.required_pairs`` are requested.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from pipeline.errors import PredictionError


@dataclass(frozen=True)
class ChunkInput:
    chunk: int
    frames: np.ndarray            # (S,) int global frame indices
    log_time_ns: np.ndarray       # (S,) int64
    rgb: np.ndarray               # (S, H, W, 3) uint8
    depth_m: np.ndarray | None    # (S, H, W) float32
    K: np.ndarray | None          # (S, 3, 3) float64
    source_path: str              # the log (simulated predictors read its /gt/ channels)
    log_id: str = ""              # content hash of the log (keys per-frame randomness of simulated predictors)

    @property
    def shape_hw(self) -> tuple[int, int]:
        return int(self.rgb.shape[1]), int(self.rgb.shape[2])


@dataclass
class ChunkPrediction:
    T_chunk_cam: np.ndarray                                   # (S, 4, 4)
    K: np.ndarray                                             # (S, 3, 3)
    points: dict[tuple[int, int], np.ndarray] = field(default_factory=dict)
    confidence: dict[tuple[int, int], np.ndarray] = field(default_factory=dict)


class Predictor(Protocol):
    name: str

    def predict(self, chunk: ChunkInput, pairs: list[tuple[int, int]]) -> ChunkPrediction: ...


def validate_prediction(pred: ChunkPrediction, chunk: ChunkInput, pairs: list[tuple[int, int]],
                        predictor: str) -> None:
    """Check shapes and finiteness at the stage boundary; one clear error naming the chunk and pair."""
    S = len(chunk.frames)
    H, W = chunk.shape_hw
    where = f"predictor {predictor!r} on chunk {chunk.chunk}"
    if pred.T_chunk_cam.shape != (S, 4, 4) or pred.K.shape != (S, 3, 3):
        raise PredictionError(f"{where}: poses {pred.T_chunk_cam.shape} / intrinsics {pred.K.shape}, "
                              f"expected ({S}, 4, 4) / ({S}, 3, 3)")
    if not (np.isfinite(pred.T_chunk_cam).all() and np.isfinite(pred.K).all()):
        raise PredictionError(f"{where}: camera poses or intrinsics contain NaN/inf; check the model and weights")
    for pair in pairs:
        p, c = pred.points.get(pair), pred.confidence.get(pair)
        if p is None or c is None:
            raise PredictionError(f"{where}: missing point map P_{pair[0]}({pair[1]})")
        if p.shape != (H, W, 3) or c.shape != (H, W):
            raise PredictionError(f"{where}: P_{pair[0]}({pair[1]}) has shape {p.shape} / conf {c.shape}, "
                                  f"expected ({H}, {W}, 3) / ({H}, {W})")
        if not (np.isfinite(p).all() and np.isfinite(c).all()):
            bad = int((~np.isfinite(p)).any(axis=-1).sum() + (~np.isfinite(c)).sum())
            raise PredictionError(f"{where}: P_{pair[0]}({pair[1]}) has {bad} NaN/inf values; "
                                  "the predictor diverged (check inputs, weights, or use --set predict.predictor=...)")
        if (c <= 0).any():
            raise PredictionError(f"{where}: confidence of P_{pair[0]}({pair[1]}) must be > 0")
