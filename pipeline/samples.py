"""Tracks -> the sample index: one row per (scene, target agent, prediction frame t), its split and neighbours.

The protocols (``docs/samples.md``):

* highway data (NGSIM, highD, MoCAD-like), CS-LSTM by default: every frame t at which the target
  is observed and has ``history`` steps of its current track segment up to t (3 s = 16 steps at
  5 Hz, t included) is a sample; its future is the next ``future`` steps (5 s = 25), of which at
  least one must be observed (all with ``full_future``). Split by vehicle id within each recording:
  id <= round(0.7 max id) train, <= round(0.8 max id) val, the rest test, so no vehicle is in two
  splits. Neighbours: the agents observed at t in the target's lane or an adjacent one within
  90 ft along the road (the 13 x 3 grid), nearest first.
* Argoverse 1: one sample per scenario, target = the AGENT, t = the last observed step (19),
  future = the 30 steps after it; neighbours = the actors seen at some step <= t whose last
  position seen by t (the row of the largest frame among those with ``available <= t``) is
  within 50 m of the target at t. Split = the folder of the scenario file (train / val / test),
  ``ordered`` counts, or ``kfold`` (:func:`scene_fold`: fold ``fold`` of ``folds`` is test).
* Argoverse 2 (the official single-agent protocol): the same with the focal track as target at
  t = step 49 (5 s of history, 50 steps including t) and the 60 steps after it; ``train_targets
  scored`` adds the scored tracks observed at t of the training scenes.
* Waymo Open Motion (the official motion-prediction protocol): targets = the ``tracks_to_predict``
  (role ``target``, up to 8 per scenario, every agent type) at t = step 10 (11 history steps,
  1.1 s), 80 future steps (8 s); neighbours by radius as on Argoverse; split by the folders
  ``training/``, ``validation/``, ``testing/``; ``train_targets moving`` widens training as on
  Argoverse 1.

Argoverse's t is the dataset's constant (:data:`PER_SCENARIO`), never derived from the windows:
a shorter ``history_s`` truncates the window that ends at t, a shorter ``future_s`` the one that
starts after it, and windows that do not fit the scenario are errors.

Only rows with ``available <= t`` are ever looked at for a sample at t, so imputed values that
depend on later observations never enter (the rule of :mod:`mftraj.pipeline.impute`). Which
agents are *training* targets may look at the future (``moving``: observed at every step of
both windows and travelling); what any sample sees never does.
This module is pure (tables and arrays in, a table out).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np
import polars as pl
import pyarrow as pa

from ..config import DATASET_REGISTRY, PAPER_WINDOWS_S, ConfigError, SamplesConfig
from .neighbours import GRID, RADIUS, compute_neighbours
from .schema import InputError

SPLITS = ("train", "val", "test")
# Waymo Open Motion's folder names (and their _interactive / _20s variants) for the three splits
FOLDER_SPLITS = {"training": "train", "validation": "val", "testing": "test"}
SAMPLE_SCHEMA = {
    "scene": pl.String(), "agent": pl.Int64(), "frame": pl.Int64(), "split": pl.String(),
    "n_future": pl.Int32(), "neighbours": pl.List(pl.Int64()),
}


@dataclass(frozen=True)
class Protocol:
    """A :class:`SamplesConfig` resolved for one dataset and rate (steps instead of seconds)."""

    per_scenario: bool  # Argoverse: one sample per scenario at a fixed t
    history: int  # steps of history including t
    future: int  # steps of future
    split: str
    neighbours: str
    full_future: bool
    heading_steps: int = 1  # Argoverse rotation: heading from step t - heading_steps to t
    target_role: str = "agent"  # per-scenario: the role of the target track
    t_step: int | None = None  # per-scenario: the prediction time, the dataset's constant step
    need_future: bool = True  # highway: a sample needs an observed future step (not for predict)


# Per-scenario datasets (Argoverse): their fixed protocol, from the registry (``config.py``).
PER_SCENARIO = {name: spec.scenario for name, spec in DATASET_REGISTRY.items() if spec.scenario}


def resolve(cfg: SamplesConfig, dataset: str, rate_hz: float) -> Protocol:
    """The protocol for ``dataset``: the config's values where given, the dataset's defaults elsewhere."""
    argo = dataset in PER_SCENARIO
    if argo and cfg.windows == "paper":
        raise ConfigError("samples: windows 'paper' (2 s / 4 s) is for highway data; Argoverse's scenarios have "
                         "their own windows (give history_s / future_s to change them)")
    scen = PER_SCENARIO.get(dataset)
    rec = DATASET_REGISTRY[dataset].recordings
    if scen:
        hist_default, fut_default, role = scen.history_s, scen.future_s, scen.target_role
    else:
        windows = (rec.history_s, rec.future_s) if rec else (3.0, 5.0)
        hist_default, fut_default = PAPER_WINDOWS_S if cfg.windows == "paper" else windows
        role = "agent"
    history_s = cfg.history_s if cfg.history_s is not None else hist_default
    future_s = cfg.future_s if cfg.future_s is not None else fut_default
    if cfg.train_targets == "scored" and not DATASET_REGISTRY[dataset].scored_tracks:
        raise ConfigError("samples: train_targets scored is for Argoverse 2 (the only dataset with scored tracks)")
    # CS-LSTM counts t on top of 3 s (16 steps); Argoverse's 2 s are 20 steps including t.
    history = round(history_s * rate_hz) + (0 if argo else 1)
    future = round(future_s * rate_hz)
    split = cfg.split or ("folder" if argo else rec.split if rec else "vehicle-id")
    if argo and split in ("vehicle-id", "stdan", "recording"):
        raise ConfigError(f"samples: split {split!r} is for highway and drone recordings; {dataset}'s scenarios take "
                          "folder, ordered or kfold")
    if not argo and split in ("folder", "ordered", "kfold"):
        raise ConfigError(f"samples: split {split!r} is for Argoverse-like scenarios (one sample each); {dataset} takes "
                          "vehicle-id, stdan or recording")
    if history < 2 or future < 1:
        raise ConfigError("samples: need at least 2 history steps and 1 future step")
    if argo and cfg.heading_steps >= history:
        raise ConfigError(f"samples: heading_steps must be below the {history} history steps")
    # a scene that starts at its window (the tracks table) predicts at the last history step
    t_step = None if not scen else scen.t_step if scen.t_step is not None else history - 1
    if scen and history > t_step + 1:
        raise ConfigError(f"samples: history_s {history_s:g} s is {history} steps; {dataset} predicts at step "
                          f"{t_step}, so at most {t_step + 1} steps (t included) are observed")
    if scen and scen.steps is not None and t_step + future >= scen.steps:
        raise ConfigError(f"samples: future_s {future_s:g} s is {future} steps; a {dataset} scenario has "
                          f"{scen.steps - t_step - 1} steps after t = step {t_step}")
    neighbours = cfg.neighbours or ("radius" if argo else rec.neighbours if rec else "grid")
    return Protocol(argo, history, future, split, neighbours, cfg.full_future,
                    cfg.heading_steps, role, t_step, cfg.need_future)


def scene_fold(scene: str, folds: int) -> tuple[int, bool]:
    """A scene's fold of ``folds`` and whether it is a validation scene when its fold is trained on.

    Both come from one SHA-256 of the scene's name, so they depend on nothing else: not on the
    other scenes of the folder, the machine, the process (Python's ``hash`` of a string is salted
    per process) or the order of the files. The fold is the hash modulo ``folds``; the next base-``folds``
    digit of it being 0 makes a validation scene, a ``folds``-th of the trained-on folds on average."""
    h = int.from_bytes(hashlib.sha256(scene.encode()).digest()[:8], "big")
    return h % folds, (h // folds) % folds == 0


def describe_protocol(cfg: SamplesConfig, dataset: str, rate_hz: float) -> str:
    """One line naming the protocol a folder was built with, for ``info`` and the reports.

    The name is the data manifest's (``protocol.name``, its sources in ``docs/datasets.md``);
    ``modified`` follows it where ``cfg`` or the rate changes the windows, split, neighbours or
    target from the dataset's defaults, and the values used follow in every case."""
    from .rawio import load_manifest  # the manifests are read only here and in the checks

    try:
        manifest = load_manifest(dataset)
        name, canonical = manifest["protocol"]["name"], manifest["canonical_rate_hz"]
    except (ConfigError, OSError, KeyError):  # a dataset without a data manifest, or one without a protocol (a plugin's)
        name, canonical = f"{dataset} defaults", rate_hz
    p = resolve(cfg, dataset, rate_hz)
    base = resolve(SamplesConfig(), dataset, canonical)
    keys = ("history", "future", "split", "neighbours", "full_future", "target_role")
    same = rate_hz == canonical and all(getattr(p, k) == getattr(base, k) for k in keys)
    same = same and (p.split not in ("vehicle-id", "stdan", "recording") or cfg.split_fractions == SamplesConfig().split_fractions)
    observed = p.history if p.per_scenario else p.history - 1  # highway: t on top of the history
    line = (f"{name}{'' if same else ', modified'}: {observed / rate_hz:g} s history "
            f"({p.history} steps{'' if p.per_scenario else ' with t'}), {p.future / rate_hz:g} s future "
            f"({p.future} steps) at {rate_hz:g} Hz, split {p.split}, neighbours {p.neighbours}")
    return line + (f", targets: role {p.target_role} at step {p.t_step}" if p.per_scenario else "")


def scene_splits(scenes: dict[str, list[str]], proto: Protocol, cfg: SamplesConfig) -> dict[str, str]:
    """Scene-level splits: by the folder of each scene's file, by sorted order, by k-fold
    (``kfold``: the scenes of fold ``cfg.fold`` are test, the others train or val by
    :func:`scene_fold`; over the folds every scene is test exactly once), or by whole recordings
    (``recording``, :func:`recording_splits`)."""
    names = sorted(scenes)
    if proto.split == "recording":
        return recording_splits(scenes, cfg.split_fractions)
    if proto.split == "ordered":
        n_train, n_val = cfg.split_counts
        return {s: "train" if i < n_train else "val" if i < n_train + n_val else "test" for i, s in enumerate(names)}
    if proto.split == "kfold":
        out = {}
        for s in names:
            fold, val = scene_fold(s, cfg.folds)
            out[s] = "test" if fold == cfg.fold else "val" if val else "train"
        return out
    out = {}
    for s in names:
        parts = [p.lower() for p in scenes[s][0].replace("\\", "/").split("/")[:-1]]
        parts = [FOLDER_SPLITS.get(p.split("_", 1)[0], p) for p in parts]
        found = [sp for p in parts for sp in SPLITS if p == sp or p.startswith(sp + "_")]
        if not found:
            raise InputError(
                f"samples: cannot tell the split of scenario {scenes[s][0]} from its folder (expected a "
                "train/, val/ or test/ folder); pass --split ordered --split-counts N_TRAIN,N_VAL"
            )
        out[s] = found[-1]
    return out


STRIDES = (3, 5, 7, 11, 13, 17, 19, 23)


def recording_splits(scenes: dict[str, list[str]], fractions: tuple[float, float]) -> dict[str, str]:
    """Whole recordings to train / val / test, so that no agent is in two splits.

    A recording is the first raw file of a scene (highD's two scenes of a recording go together).
    Of the n recordings, ``round((fractions[1] - fractions[0]) * n)`` are val and
    ``round((1 - fractions[1]) * n)`` test (each at least one from n = 3 on, so that a small
    folder still has a validation and a test recording), the rest train. Sorted by that path,
    recording i takes slot ``(i * s) mod n`` with ``s`` the first of :data:`STRIDES` coprime to n;
    the first slots are train, then val, then test. Each split is so spread over the whole list:
    the drone datasets number their recordings location by location, and a plain cut would leave
    whole locations out of the test split.
    """
    recs = sorted({files[0] for files in scenes.values()})
    n = len(recs)
    s = next((p for p in STRIDES if math.gcd(p, n) == 1), 1)
    lo, hi = fractions
    n_val, n_test = _round_half_up((hi - lo) * n), _round_half_up((1 - hi) * n)
    if n >= 3:
        n_val, n_test = max(1, n_val), max(1, n_test)
    n_train = max(0, n - n_val - n_test)

    def split(k: int) -> str:
        return "train" if k < n_train else "val" if k < n_train + n_val else "test"

    of = {r: split((i * s) % n) for i, r in enumerate(recs)}
    return {name: of[files[0]] for name, files in scenes.items()}


def _round_half_up(v: float) -> int:
    return int(math.floor(v + 0.5))


def _vehicle_id_split(tracks: pl.DataFrame, fractions: tuple[float, float]) -> pl.Expr:
    cuts = tracks.group_by("scene").agg(pl.col("agent").max().alias("max_id"))
    lo = {r["scene"]: _round_half_up(fractions[0] * r["max_id"]) for r in cuts.iter_rows(named=True)}
    hi = {r["scene"]: _round_half_up(fractions[1] * r["max_id"]) for r in cuts.iter_rows(named=True)}
    scene = pl.col("scene")
    return (
        pl.when(pl.col("agent") <= scene.replace_strict(lo, return_dtype=pl.Int64)).then(pl.lit("train"))
        .when(pl.col("agent") <= scene.replace_strict(hi, return_dtype=pl.Int64)).then(pl.lit("val"))
        .otherwise(pl.lit("test"))
    )


def _future_counts(tracks: pl.DataFrame, cand: pl.DataFrame, future: int) -> np.ndarray:
    """Observed rows of each candidate's agent in frames t+1 .. t+future (vectorised search)."""
    obs = tracks.filter(pl.col("observed")).select("scene", "agent", "frame")
    codes = pl.concat([obs["scene"], cand["scene"]]).cast(pl.Categorical).to_physical().to_numpy().astype(np.int64)
    ids = pl.concat([obs["agent"], cand["agent"]]).to_numpy()
    # one sortable int64 key per (scene, agent, frame): scene and agent ranks in the high bits.
    # The (scene, agent) pair is packed into one int64 first: np.unique on a 1-D array sorts
    # numbers, while axis=0 on pairs sorts row views and was most of this stage's time.
    ids = ids - ids.min() if ids.size else ids
    span = int(ids.max()) + 1 if ids.size else 1
    uid = np.unique(codes * span + ids, return_inverse=True)[1].ravel().astype(np.int64)
    key_obs = (uid[: obs.height] << 32) + obs["frame"].to_numpy()
    key_c = (uid[obs.height:] << 32) + cand["frame"].to_numpy()
    order = np.sort(key_obs)
    return np.searchsorted(order, key_c + future, side="right") - np.searchsorted(order, key_c, side="right")


def compute_samples(tracks: pl.DataFrame, proto: Protocol, cfg: SamplesConfig, splits: dict[str, str] | None = None) -> pl.DataFrame:
    """The sample index of one chunk of tracks.

    Parameters
    ----------
    tracks : canonical table (imputed rows included), sorted by (scene, agent, frame).
    proto : the resolved protocol; cfg : the config it came from (cut points, reach, cap, seed).
    splits : scene -> split, for scene-level splits (Argoverse).

    Returns
    -------
    Columns ``SAMPLE_SCHEMA``: scene, agent (the target), frame (t), split, n_future (observed
    future steps), neighbours (agent ids, nearest first), sorted by (scene, agent, frame).
    """
    if tracks.height == 0:
        return pl.DataFrame(schema=SAMPLE_SCHEMA)
    seg_start = pl.col("frame").min().over("scene", "agent", "segment")
    if proto.per_scenario:
        # t is the dataset's constant step: deriving it from the history (first frame + history - 1)
        # moved Argoverse 2's t to step 19 under --history-s 2, and off step 49 in a scenario
        # whose tracks all start late
        at_t = tracks.filter((pl.col("frame") == proto.t_step) & pl.col("observed"))
        cand = at_t.filter(pl.col("role") == proto.target_role).select("scene", "agent", "frame")
        if cfg.train_targets == "moving" and splits:
            cand = pl.concat([cand, _moving_targets(tracks, at_t, proto, cfg, splits)]).sort("scene", "agent")
        elif cfg.train_targets == "scored" and splits:
            train = [s for s, sp in splits.items() if sp == "train"]
            scored = at_t.filter((pl.col("role") == "scored") & pl.col("scene").is_in(train))
            cand = pl.concat([cand, scored.select("scene", "agent", "frame")]).sort("scene", "agent")
    else:
        cand = tracks.filter(
            pl.col("observed") & (pl.col("frame") - seg_start >= proto.history - 1) & (pl.col("frame") % cfg.stride == 0)
        ).select("scene", "agent", "frame")
    n_future = _future_counts(tracks, cand, proto.future)
    cand = cand.with_columns(n_future=pl.Series(n_future, dtype=pl.Int32))
    if not proto.per_scenario and proto.need_future:
        cand = cand.filter(pl.col("n_future") >= (proto.future if proto.full_future else 1))

    # splits
    if proto.split == "vehicle-id":
        cand = cand.with_columns(split=_vehicle_id_split(tracks, cfg.split_fractions))
    elif proto.split == "stdan":
        # STDAN/BAT style: rows shuffled and cut 70/10/20; vehicles leak between splits (comparison only)
        u = np.random.default_rng(cfg.seed).random(cand.height)
        lo, hi = cfg.split_fractions
        cand = cand.with_columns(split=pl.Series(np.where(u < lo, "train", np.where(u < hi, "val", "test"))))
    else:  # folder, ordered, recording: one split per scene
        cand = cand.with_columns(split=pl.col("scene").replace_strict(splits, return_dtype=pl.String))

    return cand.with_columns(neighbours=_neighbours(tracks, cand, proto, cfg)).select(list(SAMPLE_SCHEMA)).sort(
        ["scene", "agent", "frame"]
    )


def _last(col: str) -> pl.Expr:
    """A group's value of ``col`` at its largest frame: by frame, not by row order."""
    return pl.col(col).get(pl.col("frame").arg_max())


def _first(col: str) -> pl.Expr:
    return pl.col(col).get(pl.col("frame").arg_min())


def _moving_targets(tracks: pl.DataFrame, at_t: pl.DataFrame, proto: Protocol, cfg: SamplesConfig,
                    splits: dict[str, str]) -> pl.DataFrame:
    """Extra training targets (Argoverse, training scenes only): the other actors observed at every
    step of the sample's windows (t - history + 1 .. t + future) whose net displacement over them
    exceeds ``min_travel_m``."""
    train = [s for s, sp in splits.items() if sp == "train"]
    t = proto.t_step
    window = pl.col("frame").is_between(t - proto.history + 1, t + proto.future)
    full = (
        tracks.filter(pl.col("observed") & window & pl.col("scene").is_in(train))
        .group_by("scene", "agent")
        .agg(n=pl.len(), dx=_last("x") - _first("x"), dy=_last("y") - _first("y"))
        .filter((pl.col("n") == proto.history + proto.future)
                & ((pl.col("dx") ** 2 + pl.col("dy") ** 2).sqrt() > cfg.min_travel_m))
    )
    return (at_t.filter(pl.col("role") != proto.target_role).join(full.select("scene", "agent"), on=["scene", "agent"])
            .select("scene", "agent", "frame"))


def _neighbours(tracks: pl.DataFrame, cand: pl.DataFrame, proto: Protocol, cfg: SamplesConfig) -> pl.Series:
    if proto.per_scenario:
        # the last position of every actor seen by t: of its rows with available <= t, the one of
        # the largest frame, chosen by frame and not by row order (which neither the input's sort
        # nor a polars join promises); one "frame" (t) per scenario
        t = proto.t_step
        seen = (
            tracks.filter(pl.col("available") <= t)
            .group_by("scene", "agent")
            .agg(_last("x"), _last("y"), _last("lane"))
            .with_columns(frame=pl.lit(t, pl.Int64))
        )
    else:
        seen = tracks.filter(pl.col("observed")).select("scene", "agent", "frame", "x", "y", "lane")
    seen = seen.sort(["scene", "frame", "agent"]).with_row_index("_row")
    frame_key = seen.select(pl.struct("scene", "frame").rank("dense").alias("g") - 1)["g"].to_numpy().astype(np.int64)
    offsets = np.append(np.flatnonzero(np.diff(frame_key, prepend=-1)), seen.height).astype(np.int64)
    rows = cand.select("scene", "agent", "frame").join(seen.select("scene", "agent", "frame", "_row"),
                                                        on=["scene", "agent", "frame"], how="left", maintain_order="left")
    target_row = rows["_row"].to_numpy().astype(np.int64)
    mode, reach = (GRID, cfg.grid_half_length_m) if proto.neighbours == "grid" else (RADIUS, cfg.neighbour_radius_m)
    nb, counts = compute_neighbours(
        offsets, target_row, frame_key[target_row], seen["x"].to_numpy(), seen["y"].to_numpy(),
        seen["lane"].fill_null(-1).to_numpy(), mode, reach, cfg.max_neighbours,
    )
    agents = seen["agent"].to_numpy()
    flat = agents[nb[nb >= 0]] if nb.size else np.zeros(0, dtype=np.int64)
    offs = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
    lists = pa.ListArray.from_arrays(pa.array(offs), pa.array(flat, type=pa.int64()))
    return pl.Series("neighbours", pl.from_arrow(lists), dtype=pl.List(pl.Int64))


def train_feature_stats(features: pl.DataFrame, samples: pl.DataFrame) -> dict:
    """Sums for standardising features, over the feature rows of agents in training samples.

    The agents are the targets and neighbours of the chunk's training samples: what the model is
    fed while it trains; the rows, all of theirs that were computed (on Argoverse by default those
    a sample at t can read, see ``FeaturesConfig.frames``; the null rows are left out). Returned as
    count, sum and sum of squares per column (float64), so chunks and shards add up exactly in a
    fixed order; the manifest turns them into mean / std.
    """
    from .features import FEATURE_COLUMNS

    train = samples.filter(pl.col("split") == "train")
    agents = pl.concat([
        train.select("scene", "agent"),
        train.select("scene", pl.col("neighbours").alias("agent")).explode("agent").drop_nulls(),
    ]).unique()
    rows = features.join(agents, on=["scene", "agent"], how="semi").select(FEATURE_COLUMNS).drop_nulls()
    x = rows.to_numpy().astype(np.float64)
    return {"n": int(x.shape[0]), "sum": x.sum(0).tolist(), "sumsq": (x * x).sum(0).tolist()}
