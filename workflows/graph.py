"""The five-stage graph, wired by stage name. Each stage enumerates its units (video, chunk or pair), so the
same plan runs on the local runner or, unit by unit, on Dask."""

from __future__ import annotations

from pipeline.params import SourceParams, StageParams
from pipeline.stage import Stage
from stages.associate import AssociateStage
from stages.chunk import ChunkStage
from stages.fuse import FuseStage
from stages.predict import PredictStage
from stages.register import RegisterStage

STAGES: list[Stage] = [ChunkStage(), PredictStage(), RegisterStage(), AssociateStage(), FuseStage()]
BY_NAME: dict[str, Stage] = {s.name: s for s in STAGES}


def sections() -> dict[str, type[StageParams]]:
    """Config sections in order: source topic selection, then one per stage."""
    return {"source": SourceParams, **{s.name: s.Params for s in STAGES}}
