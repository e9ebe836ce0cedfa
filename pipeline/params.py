"""Typed, validated params: pydantic v2 models, frozen, unknown keys rejected, a docstring per field.

``StageParams`` fields are all hashed into the fingerprint unless a model overrides :meth:`hashed`.
``Runtime`` holds knobs that never change results (device, workers, progress) and is never hashed.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict


class StageParams(BaseModel):
    """Base of every stage's params."""

    model_config = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True, validate_default=True)

    def hashed(self) -> dict[str, Any]:
        """The params that change results, as plain JSON (what the fingerprint sees)."""
        return self.model_dump(mode="json")


class Runtime(BaseModel):
    """Execution knobs. Never hashed: changing them never re-executes anything."""

    model_config = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True)

    device: str = "cpu"
    """Torch device for predictors that use one ("cpu", "cuda", "cuda:1")."""
    progress: Literal["auto", "on", "off"] = "auto"
    """Progress bars on stderr: "auto" shows them when stderr is a terminal."""


def json_values(v: dict[str, Any], name: str) -> dict[str, Any]:
    """``v`` unchanged if it is plain JSON (it is hashed and passed to user code); else a ValueError naming ``name``."""
    import json

    try:
        json.dumps(v, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} must be plain JSON values ({e})") from e
    return v


def describe_fields(model: type[BaseModel]) -> dict[str, str]:
    """field name -> one-line description (the docstring under each field)."""
    return {name: (f.description or "").strip().split("\n")[0] for name, f in model.model_fields.items()}


class SourceParams(StageParams):
    """Which topics of the input log to read. The resolved topics enter every fingerprint."""

    image_topic: str | None = None
    """Colour image topic; None auto-detects it when the log has exactly one."""
    depth_topic: str | None = None
    """Depth image topic (32FC1 metres or 16UC1 millimetres); None auto-detects (optional)."""
    calibration_topic: str | None = None
    """CameraCalibration / CameraInfo topic; None auto-detects (optional)."""
