"""Similarities stored in Parquet tables (``scale``, ``quat_xyzw``, ``translation`` columns)."""

from __future__ import annotations

from schemas.tables import column, read_table
from stages.geometry.sim3 import Sim3


def read_sim3s(path, schema: str) -> list[Sim3]:
    """Every row's Sim(3) of a committed table of ``schema`` (pair_transforms, refinement, chunk_to_world)."""
    t = read_table(path, schema)
    return [Sim3.from_quat(s, q, x) for s, q, x in zip(column(t, "scale"), column(t, "quat_xyzw"),
                                                       column(t, "translation"))]
