"""The typed configuration of every stage: one frozen dataclass each, recorded next to its output.

Every choice the paper leaves open is a named field here, never a literal in the code. A stage's
cache key is the hash of its own config plus its inputs' keys, so changing a field redoes exactly
the stages that read it. Fields that do not change outputs (workers, sharding) live outside these
objects, in the arguments of the ``run_*`` functions.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import typing
from dataclasses import dataclass, field
from typing import Any

DATASETS = ("ngsim", "highd", "argoverse1")


@dataclass(frozen=True)
class ParseConfig:
    """Raw files -> canonical table (``mftraj.pipeline.adapters``)."""

    dataset: str = "ngsim"  # one of DATASETS
    rate_hz: float | None = None  # canonical rate; None = the protocol's (5 Hz highway, 10 Hz Argoverse)
    ngsim_locations: tuple[str, ...] = ("us-101", "i-80")  # CSV export: Location values kept
    ngsim_merge_lanes_from: int = 6  # US-101: Lane_ID >= this is merged into it (CS-LSTM); 0 = off


@dataclass(frozen=True)
class ImputeConfig:
    """Linear imputation of dropped frames (``mftraj.pipeline.impute``)."""

    max_gap_s: float = 1.0  # a gap of missing frames longer than this splits the track (seconds)


@dataclass(frozen=True)
class PreprocessConfig:
    """Everything ``mftraj preprocess`` computes, stage by stage."""

    parse: ParseConfig = field(default_factory=ParseConfig)
    impute: ImputeConfig = field(default_factory=ImputeConfig)


def to_dict(cfg: Any) -> dict:
    """A JSON-ready dict of a config dataclass (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def config_hash(*parts: Any) -> str:
    """A short, stable SHA-256 of config dataclasses, dicts or strings (keys sorted)."""
    blob = json.dumps([to_dict(p) if dataclasses.is_dataclass(p) else p for p in parts], sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def from_dict(cls: type, d: dict) -> Any:
    """Rebuild a config dataclass (nested ones included) from :func:`to_dict`'s output."""
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in d:
            v, hint = d[f.name], hints[f.name]
            if dataclasses.is_dataclass(hint):
                v = from_dict(hint, v)
            elif isinstance(v, list):
                v = tuple(v)
            kwargs[f.name] = v
    return cls(**kwargs)
