"""A plugin predictor for the batch tests: the oracle, declaring that it needs a GPU.

``options={"crash_once": PATH}`` makes the worker process die (``os._exit``) in the middle of chunk 1's prediction
the first time, as a GPU node lost mid-unit would; PATH records that it happened.
"""

from __future__ import annotations

import os
from pathlib import Path

from stages.predictors.oracle import OracleParams, OraclePredictor


class GpuOracle:
    name = "gpu-oracle"
    version = "1"
    gpu = 1

    @staticmethod
    def requirements(source_path: str) -> str | None:
        from stages.io.ground_truth import has_scene_ground_truth

        return None if has_scene_ground_truth(source_path) else f"{source_path} is not a synth log"

    def __init__(self, options: dict, device: str):
        self.inner = OraclePredictor(OracleParams())
        self.crash_once = options.get("crash_once")

    def predict(self, chunk, pairs):
        if self.crash_once and chunk.chunk == 1 and not Path(self.crash_once).exists():
            Path(self.crash_once).write_text(str(os.getpid()))
            os._exit(3)
        return self.inner.predict(chunk, pairs)
