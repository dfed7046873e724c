"""The exiD adapter (German highway entries and exits; levelXdata's drone family): one recording triple -> one scene ``XX``.

The reading is :mod:`.levelx`'s, shared by the family; this module only names the dataset.
"""

from __future__ import annotations

from pathlib import Path

import polars as pl

from ...config import ParseConfig
from ..rawio import SceneRef
from . import levelx

DATASET = "exid"
RATE_HZ = levelx.RATE_HZ


def list_scenes(raw_dir: Path, cfg: ParseConfig) -> list[SceneRef]:
    """One scene per recording (see :func:`.levelx.list_scenes`)."""
    return levelx.list_scenes(raw_dir, cfg, DATASET)


def read_scene(raw_dir: Path, ref: SceneRef, cfg: ParseConfig) -> tuple[pl.DataFrame, dict]:
    """The recording of ``ref`` as the canonical table, and its stats (see :func:`.levelx.read_recording`)."""
    return levelx.read_scene(raw_dir, ref, cfg, DATASET)
