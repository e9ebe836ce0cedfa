"""Bring your own predictor: any class with the predictor contract, named by import path.

    --set predict.predictor=plugin --set predict.plugin.predictor=my_pkg.preds:MyPredictor
    --set 'predict.plugin.options={"stride": 2}'

The class is built as ``cls(options: dict, device: str)`` and must provide ``predict(chunk, pairs)`` as in
:mod:`stages.predictors.base`. Class attributes it may set:

    name: str            shown in errors (default: the class name)
    version: str         hashed: change it to recompute cached predictions after editing the class
    gpu: int             GPUs one chunk needs (0 or 1); ``longdpm batch`` places such units on GPU workers only
    requirements(source_path) -> str | None   (staticmethod) why it cannot run on a log, checked before any work

The module must be importable on every Dask worker (installed, or its folder on PYTHONPATH).
"""

from __future__ import annotations

from typing import Any

from pydantic import field_validator

from pipeline.params import StageParams, json_values
from stages.predictors.torch_model import import_class

SECTION = "predict.plugin"


class PluginParams(StageParams):
    predictor: str = ""
    """The predictor class as "package.module:Class" (importable on every worker)."""
    options: dict[str, Any] = {}
    """Keyword options passed to the class as one dict (JSON values); hashed."""

    @field_validator("options")
    @classmethod
    def _json_able(cls, v: dict[str, Any]) -> dict[str, Any]:
        return json_values(v, "options")

    def load(self) -> type:
        return import_class(self.predictor, f"{SECTION}.predictor")

    def hashed(self) -> dict[str, Any]:
        return {**self.model_dump(mode="json"), "version": str(getattr(self.load(), "version", ""))}


def gpus_needed(params: PluginParams) -> int:
    return int(getattr(params.load(), "gpu", 0))


def requirements(params: PluginParams, source_path: str) -> str | None:
    check = getattr(params.load(), "requirements", None)
    return check(source_path) if callable(check) else None


def build(params: PluginParams, device: str):
    return params.load()(dict(params.options), device)
