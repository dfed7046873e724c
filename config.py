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


WEIGHTINGS = ("distance", "inverse", "binary")
VARIANTS = ("textbook", "paper")


@dataclass(frozen=True)
class FeaturesConfig:
    """Dynamic geometric graphs, six centralities, behavior criteria (``mftraj.pipeline.features``).

    See ``docs/features.md`` for every formula, the paper's beside it, and why these defaults.
    """

    radius_m: float = 30.0  # edge where two agents are at most this far apart (m); ~100 ft as HLTP
    weighting: str = "distance"  # A_ij: "distance" (the paper's d_ij), "inverse" (1/d_ij), "binary"
    d_min_m: float = 1.0  # distances below this count as this (m), so coincident agents stay finite
    katz_alpha_rel: float = 0.5  # Katz alpha as a fraction of 1/lambda_max of the frame's graph
    degree: str = "textbook"  # "textbook" |N_i| per frame, "paper" cumulative along the track
    closeness: str = "textbook"  # "textbook" over shortest paths, "paper" over direct neighbours
    eigenvector: str = "textbook"  # "textbook" Perron vector, "paper" sum_j d_ij / lambda
    power: str = "textbook"  # "textbook" diag(exp(D^-1/2 A D^-1/2)), "paper" truncated sum_k A^k_ii / k!
    power_terms: int = 20  # K of the paper's truncated power series

    def __post_init__(self) -> None:
        if not self.radius_m > 0:
            raise ValueError(f"features: radius_m must be > 0, got {self.radius_m}")
        if self.weighting not in WEIGHTINGS:
            raise ValueError(f"features: weighting must be one of {WEIGHTINGS}, got {self.weighting!r}")
        for name in ("degree", "closeness", "eigenvector", "power"):
            if getattr(self, name) not in VARIANTS:
                raise ValueError(f"features: {name} must be one of {VARIANTS}, got {getattr(self, name)!r}")
        if not 0 < self.katz_alpha_rel < 1:
            raise ValueError(f"features: katz_alpha_rel must be in (0, 1), got {self.katz_alpha_rel}")
        if not self.d_min_m > 0 or self.power_terms < 1:
            raise ValueError("features: d_min_m must be > 0 and power_terms >= 1")


@dataclass(frozen=True)
class SamplesConfig:
    """Which (target, prediction time) pairs are samples, their windows, split and neighbours.

    ``None`` means the protocol default of the dataset: CS-LSTM for highway data (3 s history =
    16 steps at 5 Hz including t, 5 s future, split by vehicle id at 0.7 / 0.8 of the largest id
    of each recording, neighbours in the 13 x 3 grid), Argoverse's for Argoverse 1 (2 s / 3 s at
    10 Hz, one sample per scenario with the AGENT as target, split by folder, neighbours within
    50 m). See ``docs/samples.md``.
    """

    history_s: float | None = None  # observed window including t (s); 3.0 highway, 2.0 Argoverse
    future_s: float | None = None  # predicted window (s); 5.0 highway, 3.0 Argoverse
    full_future: bool = False  # highway: keep only samples whose whole future is observed
    split: str | None = None  # "vehicle-id" (CS-LSTM), "stdan" (rows, 70/10/20), "folder", "ordered"
    split_fractions: tuple[float, float] = (0.7, 0.8)  # vehicle-id / stdan cut points
    split_counts: tuple[int, int] = (1000, 200)  # "ordered": first N scenes train, next M val, rest test
    neighbours: str | None = None  # "grid" (CS-LSTM, highway default) or "radius" (Argoverse default)
    grid_half_length_m: float = 27.432  # grid reach along the road, 90 ft (13 cells of 15 ft)
    radius_m: float = 50.0  # "radius" neighbours: distance at t at most this (m)
    max_neighbours: int = 38  # cap, nearest first; 38 = the 13 x 3 grid's cells without the target's
    stride: int = 1  # highway: a sample every `stride` frames of each target
    seed: int = 0  # for the "stdan" row split

    def __post_init__(self) -> None:
        if self.split not in (None, "vehicle-id", "stdan", "folder", "ordered"):
            raise ValueError(f"samples: unknown split {self.split!r}")
        if self.neighbours not in (None, "grid", "radius"):
            raise ValueError(f"samples: neighbours must be grid or radius, got {self.neighbours!r}")
        if self.max_neighbours < 0 or self.stride < 1:
            raise ValueError("samples: max_neighbours must be >= 0 and stride >= 1")


@dataclass(frozen=True)
class PreprocessConfig:
    """Everything ``mftraj preprocess`` computes, stage by stage."""

    parse: ParseConfig = field(default_factory=ParseConfig)
    impute: ImputeConfig = field(default_factory=ImputeConfig)
    features: FeaturesConfig = field(default_factory=FeaturesConfig)
    samples: SamplesConfig = field(default_factory=SamplesConfig)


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
