"""Dataset adapters: one small module per raw format, each producing the canonical track table.

The contract (every adapter module defines these three names):

``RATE_HZ: float``
    the canonical rate of the protocol (5 Hz highway, 10 Hz Argoverse).
``list_scenes(raw_dir: Path, cfg: ParseConfig) -> list[SceneRef]``
    the scenes of a raw folder, sorted by name; cheap (reads headers or one column at most);
    raises :class:`~mftraj.pipeline.schema.InputError` for a missing/empty folder or wrong files.
``read_scene(raw_dir: Path, ref: SceneRef, cfg: ParseConfig) -> tuple[pl.DataFrame, dict]``
    one scene as the canonical table (``schema.conform`` + ``schema.validate_tracks`` applied) and
    a dict of counts worth reporting (e.g. ``{"duplicates_dropped": 3}``).

Optional: ``read_scenes(raw_dir, refs, cfg) -> (table, {scene name: stats})``, the same as
``read_scene`` on each ref concatenated in order, for a format of many small scenes where
per-scene queries dominate (Argoverse 1 and 2); the preprocess uses it where an adapter has it.

Adapters are imported lazily by name so that one format's quirks never load for another. Which
datasets exist, and their aliases, is ``DATASET_REGISTRY`` in ``mftraj.config``; the adapter of a
dataset is the module of its name here, or the module its registry entry names (``DatasetSpec.adapter``:
a dataset of another package, registered through an entry point). An adapter imports nothing from this package's
``__init__`` (``SceneRef`` is in :mod:`mftraj.pipeline.rawio`), so that this module, which imports
them, is not imported by them: no cycle.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from ...config import DATASET_REGISTRY, DATASETS, canonical_name
from ..rawio import SceneRef

__all__ = ["ADAPTERS", "SceneRef", "canonical_name", "get_adapter"]

ADAPTERS = DATASETS  # one adapter module per registered dataset, named after it (or by its entry)


def get_adapter(dataset: str) -> ModuleType:
    """The adapter module of ``dataset`` (a name or alias of ``mftraj.config.DATASET_REGISTRY``)."""
    name = canonical_name(dataset)
    if DATASET_REGISTRY[name].adapter:  # a dataset of another package names its own module
        return importlib.import_module(DATASET_REGISTRY[name].adapter)
    return importlib.import_module(f"{__name__}.{name}")
