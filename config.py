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

DATASETS = ("ngsim", "highd", "argoverse1", "argoverse2")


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


WEIGHTINGS = {"distance": 0, "inverse": 1, "binary": 2}  # name -> the kernels' weighting code
VARIANTS = ("textbook", "paper")
NODE_TYPES = ("dynamic", "all")
# Marks a field added after outputs were cached: at its default it is left out of to_dict, and so
# of every cache key and manifest, so those outputs keep their keys and bytes.
KEY_NEUTRAL = {"key_neutral_default": True}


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
    node_types: str = field(default="dynamic", metadata=KEY_NEUTRAL)  # graph nodes: "dynamic" = agents whose
    #   agent_type is not static/background/construction (Argoverse 2's non-agents), "all" = every row

    def __post_init__(self) -> None:
        if self.node_types not in NODE_TYPES:
            raise ValueError(f"features: node_types must be one of {NODE_TYPES}, got {self.node_types!r}")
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
    50 m), and the same for Argoverse 2 with its official single-agent windows (5 s = 50 steps
    including t = step 49, 6 s future) and the focal track as target. See ``docs/samples.md``.
    """

    history_s: float | None = None  # observed window including t (s); 3.0 highway, 2.0 Argoverse 1, 5.0 AV2
    future_s: float | None = None  # predicted window (s); 5.0 highway, 3.0 Argoverse 1, 6.0 Argoverse 2
    full_future: bool = False  # highway: keep only samples whose whole future is observed
    split: str | None = None  # "vehicle-id" (CS-LSTM), "stdan" (rows, 70/10/20), "folder", "ordered"
    split_fractions: tuple[float, float] = (0.7, 0.8)  # vehicle-id / stdan cut points
    split_counts: tuple[int, int] = (1000, 200)  # "ordered": first N scenes train, next M val, rest test
    neighbours: str | None = None  # "grid" (CS-LSTM, highway default) or "radius" (Argoverse default)
    grid_half_length_m: float = 27.432  # grid reach along the road, 90 ft (13 cells of 15 ft)
    radius_m: float = 50.0  # "radius" neighbours: distance at t at most this (m)
    max_neighbours: int = 38  # cap, nearest first; 38 = the 13 x 3 grid's cells without the target's
    stride: int = 1  # highway: a sample every `stride` frames of each target
    train_targets: str = "agent"  # Argoverse training scenes: "agent" (the AGENT / Argoverse 2's focal track
    #                               only), "moving": also every other actor seen at all steps that travels
    #                               > min_travel_m, "scored": also Argoverse 2's scored tracks
    min_travel_m: float = 2.0  # "moving": net displacement over the scenario (m); parked cars teach nothing
    heading_steps: int = 1  # Argoverse: the target frame's +x is the direction from step t - heading_steps to t
    #                         (1 = HiVT's t-1 -> t; more steps average out the sensor's position jitter)
    seed: int = 0  # for the "stdan" row split

    def __post_init__(self) -> None:
        if self.split not in (None, "vehicle-id", "stdan", "folder", "ordered"):
            raise ValueError(f"samples: unknown split {self.split!r}")
        if self.neighbours not in (None, "grid", "radius"):
            raise ValueError(f"samples: neighbours must be grid or radius, got {self.neighbours!r}")
        if self.train_targets not in ("agent", "moving", "scored"):
            raise ValueError(f"samples: train_targets must be agent, moving or scored, got {self.train_targets!r}")
        if self.max_neighbours < 0 or self.stride < 1 or self.heading_steps < 1:
            raise ValueError("samples: max_neighbours must be >= 0, stride and heading_steps >= 1")


@dataclass(frozen=True)
class PreprocessConfig:
    """Everything ``mftraj preprocess`` computes, stage by stage."""

    parse: ParseConfig = field(default_factory=ParseConfig)
    impute: ImputeConfig = field(default_factory=ImputeConfig)
    features: FeaturesConfig = field(default_factory=FeaturesConfig)
    samples: SamplesConfig = field(default_factory=SamplesConfig)


@dataclass(frozen=True)
class MissingConfig:
    """``mftraj make-missing``: the paper's missing-frame protocol (``docs/missing.md``)."""

    drop: int  # K, observed steps removed from every agent in every window
    pattern: str = "random"  # random: K steps anywhere; burst: one contiguous run of K
    seed: int = 0  # the drop choice is a hash of (seed, scene, t, agent[, frame])
    splits: tuple[str, ...] = ("train", "val", "test")  # the samples (and windows) to derive

    def __post_init__(self) -> None:
        if self.drop < 0:
            raise ValueError(f"make-missing: --drop must be >= 0, got {self.drop}")
        if self.pattern not in ("random", "burst"):
            raise ValueError(f"make-missing: --pattern must be random or burst, got {self.pattern!r}")
        bad = [s for s in self.splits if s not in ("train", "val", "test")]
        if bad or not self.splits:
            raise ValueError(f"make-missing: --splits takes train, val, test; got {','.join(self.splits)!r}")

    @property
    def folder(self) -> str:
        """The derived set's folder name inside the preprocessed one."""
        splits = "" if set(self.splits) == {"train", "val", "test"} else "-" + "+".join(sorted(self.splits))
        return f"missing-drop{self.drop}-{self.pattern}-seed{self.seed}{splits}"


ABLATIONS = ("A", "B", "C", "D", "E", "F")  # paper Table 4; "F" is the full model


@dataclass(frozen=True)
class ModelConfig:
    """Sizes and switches of :class:`MFTraj`; the defaults give ~1,961K parameters (paper Table 3)."""

    feat_dim: int = 18  # behavior features per agent and step (BMI, BTI, BCI of six centralities)
    future_steps: int = 30  # F, predicted steps (30 Argoverse at 10 Hz, 25 highway at 5 Hz)
    history_steps: int = 20  # H, observed steps including t (20 Argoverse, 16 highway); set by the trainer
    linear_residual: bool = True  # the decoder's "linear residual": a linear map from the target's own
    #                               observed history to its future, added to the projection (our reading)
    n_modes: int = 1  # K, predicted trajectories (the paper reports K = 1; `--modes`). K > 1 adds a score head
    #                   (softmax over the K), trained winner-takes-all; K = 1 builds no score head
    score_weight: float = 1.0  # K > 1: weight of the cross-entropy on which mode is closest (no effect at K = 1)
    d_behavior: int = 128  # width of O_behavior (the GRU after the VRNN)
    d_position: int = 128  # width of O_position (the two-layer LSTM)
    vrnn_hidden: int = 96  # VRNN recurrent state h_t and feature/latent embeddings
    vrnn_latent: int = 16  # VRNN latent z_t
    gcn_layers: int = 3  # adaptive structure-aware GCN layers (paper: k in [1, 3])
    gcn_norm: bool = True  # LayerNorm after each GCN layer (not in the paper's equation; for stability)
    n_heads: int = 4  # Linformer attention heads
    lin_k: int = 16  # Linformer projection length over the agent axis
    max_agents: int = 64  # agent slots the Linformer projections cover (A must not exceed it)
    d_ff: int = 512  # Linformer feed-forward width
    gn_groups: int = 8  # GroupNorm groups in the residual decoder
    kl_weight: float = 1e-3  # weight of the VRNN KL term in the loss
    recon_weight: float = 1e-3  # weight of the VRNN feature reconstruction term (0 = KL only)
    ablation: str = "F"  # one of ABLATIONS: A no behavior, B absolute positions, C no GCN/Linformer,
    #                      D no Linformer, E standard GCN, F full

    def __post_init__(self) -> None:
        if self.ablation not in ABLATIONS:
            raise ValueError(f"model: ablation must be one of {ABLATIONS}, got {self.ablation!r}")
        if self.n_modes < 1 or self.future_steps < 1 or self.gcn_layers < 1:
            raise ValueError("model: n_modes (--modes), future_steps and gcn_layers must be >= 1")
        if not self.score_weight >= 0:
            raise ValueError(f"model: score_weight must be >= 0, got {self.score_weight}")
        if self.node_dim % self.n_heads or self.node_dim % self.gn_groups:
            raise ValueError(f"model: node width {self.node_dim} must divide by n_heads and gn_groups")

    @property
    def node_dim(self) -> int:
        """Width of z^(0) = O_behavior || O_position (O_position alone without the behavior module)."""
        return self.d_position + (0 if self.ablation == "A" else self.d_behavior)


@dataclass(frozen=True)
class TrainConfig:
    """The optimisation; the paper's: Adam, batch 32, learning rates 1e-3 then 1e-4, smooth-L1."""

    epochs: int = 30  # passes over the training split
    batch_size: int = 32  # samples per step (per process under torchrun)
    lr: float = 1e-3  # first learning rate
    lr_final: float = 1e-4  # second learning rate (the paper's two rates)
    schedule: str = "step"  # "step": lr, then lr_final after lr_drop_at of the epochs; "constant"; "cosine":
    #                         lr to lr_final per step over the epochs, or over max_minutes if that comes first
    lr_drop_at: float = 0.7  # fraction of the epochs after which lr_final applies
    weight_decay: float = 0.0  # Adam's L2 penalty
    grad_clip: float = 5.0  # max global gradient norm (0 = off)
    seed: int = 0  # weights, shuffles and the VRNN's sampling
    max_minutes: float = 0.0  # stop after the epoch that crosses this wall time (0 = no limit)
    bucket: bool = True  # batch samples of similar agent counts together (less padding), see epoch_order
    linear_init: bool = False  # start the model's linear residual at the ridge fit of the training split
    mirror: bool = False  # reflect a random half of each batch across the target's heading axis (y -> -y)

    def __post_init__(self) -> None:
        if self.schedule not in ("step", "constant", "cosine"):
            raise ValueError(f"train: schedule must be step, constant or cosine, got {self.schedule!r}")
        if self.epochs < 1 or self.batch_size < 1 or not self.lr > 0:
            raise ValueError("train: epochs and batch_size must be >= 1 and lr > 0")


def to_dict(cfg: Any) -> dict:
    """A JSON-ready dict of a config dataclass (tuples become lists), without KEY_NEUTRAL defaults."""
    return json.loads(json.dumps(_asdict(cfg)))


def _asdict(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _asdict(getattr(obj, f.name)) for f in dataclasses.fields(obj)
                if not (f.metadata.get("key_neutral_default") and getattr(obj, f.name) == f.default)}
    if isinstance(obj, (list, tuple)):
        return [_asdict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: _asdict(v) for k, v in obj.items()}
    return obj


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
