"""The typed configuration of every stage: one frozen dataclass each, recorded next to its output.

Every choice the paper leaves open is a named field here, never a literal in the code, and each
option is declared once: its type (choices as ``Literal``), default, unit and help live in the
field (see :func:`option`); ``mftraj``'s command-line options are derived from these fields and
every check of a value is made here, in ``__post_init__``. A stage's cache key is the hash of its
own config plus its inputs' keys, so changing a field redoes exactly the stages that read it.
Fields that do not change outputs (workers, sharding) live outside these objects, in the
arguments of the ``run_*`` functions.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal


@dataclass(frozen=True)
class Scenario:
    """A per-scenario dataset's fixed protocol (Argoverse): default windows, target and prediction time."""

    history_s: float  # default history, t included
    future_s: float  # default future
    target_role: str
    # the prediction time, the last observed step of the official split; None: the last step of the
    # history window (the plain tracks table, whose scenes start at their window: history steps - 1)
    t_step: int | None
    steps: int | None  # steps of a train/val scenario (t_step + 1 + the official future); None: any


@dataclass(frozen=True)
class Recordings:
    """A drone recording family's protocol defaults (inD, rounD, exiD, uniD): samples at every frame
    as on highways, but split by whole recordings and with neighbours by radius (no lanes)."""

    history_s: float  # default history, on top of t (as highway data: 3 s = 16 steps at 5 Hz)
    future_s: float  # default future
    split: str = "recording"
    neighbours: str = "radius"


@dataclass(frozen=True)
class DatasetSpec:
    """One entry of :data:`DATASET_REGISTRY`: what the stages must agree on about a dataset.

    Its adapter is the module ``mftraj.pipeline.adapters.<name>`` (rate, listing, reading), its data
    manifest ``data_manifests/<name>.json``; adding a dataset is this entry plus those two files
    (``docs/architecture.md``). A dataset of another package (an entry point of the group
    ``mftraj.datasets``, :func:`load_plugins`) names its own modules in ``adapter``, ``manifest``
    and ``synth``.
    """

    aliases: tuple[str, ...] = ()  # other names a user may type (lower case)
    chunk_scenes: int = 1  # preprocess: scenes per chunk (a highway recording is large, a scenario small)
    # None: highway recordings under CS-LSTM's protocol; else one sample per scenario (docs/samples.md)
    scenario: Scenario | None = None
    scored_tracks: bool = False  # the scenes mark scored tracks (--train-targets scored)
    # preprocess: chunks never span two raw files and follow the file's order (WOMD: a chunk is
    # one TFRecord shard, read front to back), instead of cutting the name-sorted scene list
    chunk_by_file: bool = False
    # evaluate: also the Waymo Open Motion challenge's metrics at 3 / 5 / 8 s (model/womd_metrics.py)
    challenge_metrics: bool = False
    # predictions files name a target by ``agent``: the dataset's own (integer) track ids are the agents
    agent_ids: bool = False
    recordings: Recordings | None = None  # drone recordings: split by recording (docs/datasets.md)
    # the dataset's own options: a frozen config dataclass (SECTION, fields declared with option()),
    # held in ParseConfig.options; their command-line options follow from the fields
    options: type | None = None
    adapter: str = ""  # the adapter module (default: mftraj.pipeline.adapters.<name>)
    manifest: str = ""  # "package:file.json", the data manifest (default: mftraj's data_manifests/<name>.json)
    synth: str = ""  # "module:function(out_dir, cfg: SynthConfig) -> list[Path]" that writes raw files; "" none
    plugin: str = ""  # the distribution that registered it (set by load_plugins); "" built in


# The one dataset registry. Append only: the order seeds synth's generators (writers.recording_rng).
DATASET_REGISTRY: dict[str, DatasetSpec] = {
    "ngsim": DatasetSpec(),
    "highd": DatasetSpec(),
    # Argoverse 1: 20 observed + 30 predicted steps; Argoverse 2: 50 + 60
    "argoverse1": DatasetSpec(aliases=("argoverse", "av1"), chunk_scenes=256, scenario=Scenario(2.0, 3.0, "agent", 19, 50)),
    "argoverse2": DatasetSpec(aliases=("av2",), chunk_scenes=256, scenario=Scenario(5.0, 6.0, "focal", 49, 110),
                              scored_tracks=True),
    # Waymo Open Motion: 11 observed (t = step 10) + 80 predicted steps; targets = tracks_to_predict.
    # 128 scenarios (~600k rows, as 256 of Argoverse 2's) a chunk: a ~490-scenario shard is 4 chunks
    "waymo": DatasetSpec(aliases=("womd",), chunk_scenes=128, scenario=Scenario(1.1, 8.0, "target", 10, 91),
                         chunk_by_file=True, challenge_metrics=True, agent_ids=True),
    # INTERACTION's prediction challenge: cases of 10 observed + 30 predicted steps at 10 Hz
    "interaction": DatasetSpec(chunk_scenes=256, scenario=Scenario(1.0, 3.0, "agent", 9, 40)),
    # the levelXdata drone family: highD's triplets, 25 Hz, read at 5 Hz as highD
    "ind": DatasetSpec(recordings=Recordings(2.0, 5.0)),
    "round": DatasetSpec(aliases=("roundd",), recordings=Recordings(2.0, 5.0)),
    "exid": DatasetSpec(recordings=Recordings(2.0, 5.0)),
    "unid": DatasetSpec(recordings=Recordings(2.0, 5.0)),
}
DATASETS = tuple(DATASET_REGISTRY)
_ALIASES = {a: name for name, spec in DATASET_REGISTRY.items() for a in spec.aliases}
PLUGIN_GROUP = "mftraj.datasets"  # the entry-point group of datasets from other packages
PLUGIN_ERRORS: dict[str, str] = {}  # entry point -> why it was not registered (info and the unknown-name error say)


def canonical_name(dataset: str) -> str:
    """The registry's name for a dataset name or alias typed by a user (``av2`` -> ``argoverse2``)."""
    name = _ALIASES.get(dataset.lower(), dataset.lower())
    if name not in DATASET_REGISTRY:
        broken = "".join(f"; the plugin {ep} did not load: {why}" for ep, why in PLUGIN_ERRORS.items()
                         if ep.split(" ")[0] == name)
        raise ConfigError(f"unknown dataset {dataset!r}; choose one of {', '.join(DATASETS)}{broken}")
    return name


def dataset_options() -> dict[str, type]:
    """The datasets that declare options of their own, and the config dataclass of each."""
    return {name: spec.options for name, spec in DATASET_REGISTRY.items() if spec.options is not None}


class UserError(ValueError):
    """Bad input or options, not a bug in mftraj: the command line prints the message as one line.

    Raise a subclass: :class:`ConfigError` for options, ``pipeline.schema.InputError`` for data
    files and folders, ``optional.MissingExtra`` for an uninstalled extra. Any other exception
    reaching the command line is reported as a bug, with its traceback. A ``ValueError`` so that
    callers catching that still do.
    """


class ConfigError(UserError):
    """An option, or a combination of options, that cannot be used; the message names the option."""


def option(default: Any = dataclasses.MISSING, help: str = "", *, unit: str | None = None, flag: str | None = None,
           aliases: tuple[str, ...] = (), repeat: bool = False, cli: bool = True, ge: float | None = None,
           gt: float | None = None, lt: float | None = None, le: float | None = None, key_name: str | None = None,
           key_if_set: bool = False, absent: Any = dataclasses.MISSING) -> Any:
    """A config field with everything the CLI and the checks need, declared in one place.

    ``help`` and ``unit`` become the option's help; ``flag`` its name when the field's is not what
    users type (``--location`` for ``ngsim_locations``), ``aliases`` other names for it (``-o``);
    a field without a default is a required option; ``cli=False`` keeps it off the command line.
    A variable-length tuple is comma-separated text (``0,3,5``), or with ``repeat`` an option given
    once per value (``--location us-101 --location i-80``). ``ge``/``gt``/``lt``/``le`` are bounds
    (of each value, for a tuple) that ``__post_init__`` checks, as it checks a ``Literal`` field's
    choices and a tuple's length. ``key_name`` and ``key_if_set`` keep the cache keys of folders
    written before a field was renamed or added (see :func:`key_form`). ``absent`` is the value a
    record written before the field existed meant, where a later default differs from it (a run
    recorded before ``--winner`` trained with ``ade``): :func:`from_dict` reads a record without the
    field as that value, a user's file as the default.
    """
    meta = {"help": help, "unit": unit, "flag": flag, "aliases": aliases, "repeat": repeat, "cli": cli, "ge": ge,
            "gt": gt, "lt": lt, "le": le, "key_name": key_name, "key_if_set": key_if_set, "absent": absent}
    return field(default=default, metadata=meta)


def check_fields(cfg: Any) -> None:
    """The generic checks of a config dataclass: choices, tuple lengths, bounds (one ``ValueError``).

    A variable-length tuple may be empty only where its default is (``--hide``: nothing hidden).
    """
    section = cfg.SECTION
    hints = typing.get_type_hints(type(cfg))
    for f in dataclasses.fields(cfg):
        v, hint, meta = getattr(cfg, f.name), hints[f.name], f.metadata
        name = f"{f.name} (--{meta.get('flag') or f.name.replace('_', '-')})" if meta.get("cli") else f.name
        args = typing.get_args(hint)
        if v is None and type(None) in args:
            continue
        inner = [a for a in args if a is not type(None)] if typing.get_origin(hint) in (typing.Union, _UnionType) else [hint]
        base = inner[0] if len(inner) == 1 else hint
        if typing.get_origin(base) is Literal and v not in typing.get_args(base):
            raise ConfigError(f"{section}: {name} must be one of {', '.join(map(str, typing.get_args(base)))}, got {v!r}")
        values = (v,)
        if typing.get_origin(base) is tuple:
            targs = typing.get_args(base)
            fixed = not (len(targs) == 2 and targs[1] is Ellipsis)
            if not isinstance(v, tuple) or (fixed and len(v) != len(targs)):
                raise ConfigError(f"{section}: {name} takes {len(targs) if fixed else 'some'} values, got {v!r}")
            empty = not v and f.default not in ((), None)
            elem = targs[0]
            if typing.get_origin(elem) is Literal:
                bad = [x for x in v if x not in typing.get_args(elem)]
                if bad or empty:
                    raise ConfigError(f"{section}: {name} takes {', '.join(typing.get_args(elem))}; got "
                                     f"{','.join(map(str, v))!r}")
            elif empty:
                raise ConfigError(f"{section}: {name} takes some values, got none")
            values = v
        for bound, ok, word in (("ge", lambda a, b: a >= b, ">="), ("gt", lambda a, b: a > b, ">"),
                                ("le", lambda a, b: a <= b, "<="), ("lt", lambda a, b: a < b, "<")):
            if meta.get(bound) is not None and not all(ok(x, meta[bound]) for x in values):
                raise ConfigError(f"{section}: {name} must be {word} {meta[bound]:g}, got {v}")


_UnionType = type(int | None)


@dataclass(frozen=True)
class ParseConfig:
    """Raw files -> canonical table (``mftraj.pipeline.adapters``)."""

    SECTION: ClassVar[str] = "parse"

    dataset: Literal[DATASETS] = option("ngsim", "the raw files' dataset", cli=False)
    rate_hz: float | None = option(None, "canonical rate (default: 5 highway, 10 Argoverse)", unit="Hz", gt=0)
    ngsim_locations: tuple[str, ...] = option(("us-101", "i-80"), "NGSIM CSV: Location to keep (repeatable) "
                                              "(default: us-101, i-80)", flag="location", repeat=True)
    ngsim_merge_lanes_from: int = option(6, "US-101: merge Lane_ID >= this into it, as CS-LSTM (0 = off)",
                                         flag="merge_lanes_from", ge=0)
    skip_bad: bool = option(False, "go on past a scene that cannot be used (the default stops with its one-line "
                                   "error); each skipped scene and why is recorded in the manifest", key_if_set=True)
    # the options of a dataset that declares its own (DatasetSpec.options: the tracks table, a plugin's):
    # an instance of that class, its defaults if not given; None for the others (so their keys are as before)
    options: Any = option(None, "the dataset's own options (DatasetSpec.options)", cli=False, key_if_set=True)

    def __post_init__(self) -> None:
        check_fields(self)
        cls, opts = DATASET_REGISTRY[self.dataset].options, self.options
        if isinstance(opts, dict):  # as recorded (to_dict) or given in a config file
            if cls is None:
                raise ConfigError(f"parse: {self.dataset} has no options of its own, got {', '.join(sorted(opts))}")
            opts = from_dict(cls, opts, strict=True)
        elif opts is None and cls is not None:
            opts = cls()
        if opts is not None and (cls is None or not isinstance(opts, cls)):
            raise ConfigError(f"parse: options {type(opts).__name__} are not {self.dataset}'s "
                              f"({cls.__name__ if cls else 'it has none'})")
        object.__setattr__(self, "options", opts)


@dataclass(frozen=True)
class ImputeConfig:
    """Linear imputation of dropped frames (``mftraj.pipeline.impute``)."""

    SECTION: ClassVar[str] = "impute"

    max_gap_s: float = option(1.0, "longest gap bridged by linear imputation; longer gaps split the track",
                              unit="s", ge=0)

    def __post_init__(self) -> None:
        check_fields(self)


WEIGHTINGS = {"distance": 0, "inverse": 1, "binary": 2}  # name -> the kernels' weighting code
VARIANTS = ("textbook", "paper")
NODE_TYPES = ("dynamic", "all")


@dataclass(frozen=True)
class FeaturesConfig:
    """Dynamic geometric graphs, six centralities, behavior criteria (``mftraj.pipeline.features``).

    See ``docs/features.md`` for every formula, the paper's beside it, and why these defaults.
    """

    SECTION: ClassVar[str] = "features"

    radius_m: float = option(30.0, "graph edge where two agents are at most this far apart (~100 ft as HLTP)",
                             unit="m", gt=0)
    weighting: Literal[tuple(WEIGHTINGS)] = option("distance", "edge weight A_ij: distance (the paper's d_ij), "
                                                        "inverse (1/d_ij) or binary")
    d_min_m: float = option(1.0, "distances below this count as this, so coincident agents stay finite",
                            unit="m", gt=0)
    katz_alpha_rel: float = option(0.5, "Katz alpha as a fraction of 1/lambda_max of the frame's graph", gt=0, lt=1)
    degree: Literal[VARIANTS] = option("textbook", "textbook (|N_i| per frame) or paper (cumulative along the track)")
    closeness: Literal[VARIANTS] = option("textbook", "textbook (shortest paths) or paper (direct neighbours)")
    eigenvector: Literal[VARIANTS] = option("textbook", "textbook (Perron vector) or paper (sum_j d_ij / lambda)")
    power: Literal[VARIANTS] = option("textbook", "textbook (diag(exp(D^-1/2 A D^-1/2))) or paper "
                                                  "(truncated sum_k A^k_ii / k!)")
    power_terms: int = option(20, "K, terms of the paper's truncated power series", ge=1)
    node_types: Literal[NODE_TYPES] = option("dynamic", "graph nodes: dynamic (every agent but Argoverse 2's static, "
                                                         "background and construction objects) or all", key_if_set=True)
    frames: Literal["history", "all"] = option("history", "Argoverse: rows computed: history (those a sample at the "
                                               "prediction time can read, available <= t; the others are null) or all "
                                               "(the future frames too, read by no sample); highway: every row",
                                               key_if_set=True)

    def __post_init__(self) -> None:
        check_fields(self)


SPLITS = ("vehicle-id", "stdan", "folder", "ordered", "kfold", "recording")
WINDOWS = ("protocol", "paper")
PAPER_WINDOWS_S = (2.0, 4.0)  # the paper's text for highway data: 2 s observed, 4 s predicted


@dataclass(frozen=True)
class SamplesConfig:
    """Which (target, prediction time) pairs are samples, their windows, split and neighbours.

    ``None`` means the protocol default of the dataset: CS-LSTM for highway data (3 s history =
    16 steps at 5 Hz including t, 5 s future, split by vehicle id at 0.7 / 0.8 of the largest id
    of each recording, neighbours in the 13 x 3 grid), Argoverse's for Argoverse 1 (2 s / 3 s at
    10 Hz, one sample per scenario with the AGENT as target, split by folder, neighbours within
    50 m), and the same for Argoverse 2 with its official single-agent windows (5 s = 50 steps
    including t = step 49, 6 s future) and the focal track as target. See ``docs/samples.md``. ``windows`` picks the defaults of ``history_s``/``future_s``
    and is resolved with the dataset (:func:`mftraj.pipeline.samples.resolve`).
    """

    SECTION: ClassVar[str] = "samples"

    windows: Literal[WINDOWS] = option("protocol", "window defaults: protocol (3 s / 5 s highway, 2 s / 3 s "
                                                   "Argoverse) or paper (2 s / 4 s, highway only)", key_if_set=True)
    history_s: float | None = option(None, "observed window including t (default: by --windows)", unit="s", gt=0)
    future_s: float | None = option(None, "predicted window (default: by --windows)", unit="s", gt=0)
    full_future: bool = option(False, "highway: keep only samples whose whole future is observed")
    split: Literal[SPLITS] | None = option(None, "vehicle-id (CS-LSTM) or stdan (rows, 70/10/20) for highway; "
                                                 "folder, ordered or kfold for Argoverse and INTERACTION; "
                                                 "recording (whole recordings, the drone datasets' default) for "
                                                 "highway or drone recordings")
    split_fractions: tuple[float, float] = option((0.7, 0.8), "vehicle-id / stdan / recording: TRAIN,VAL cut points")
    split_counts: tuple[int, int] = option((1000, 200), "--split ordered: N_TRAIN,N_VAL scenes in sorted order")
    folds: int = option(5, "--split kfold: folds of the folder's scenes, by a hash of each scene's name", ge=2,
                        key_if_set=True)
    fold: int = option(0, "--split kfold: the fold held out as test (0 to FOLDS - 1); val is a FOLDS-th of the "
                          "others", ge=0, key_if_set=True)
    neighbours: Literal["grid", "radius"] | None = option(None, "grid (CS-LSTM 13x3, highway default) or radius "
                                                                "(Argoverse default)")
    grid_half_length_m: float = option(27.432, "grid reach along the road, 90 ft (13 cells of 15 ft)", unit="m", gt=0)
    # the key keeps the name this field had before the graph radius and it were told apart
    neighbour_radius_m: float = option(50.0, "--neighbours radius: distance at t at most this", unit="m", gt=0,
                                       key_name="radius_m")
    max_neighbours: int = option(38, "neighbours kept per sample, nearest first (38: the 13 x 3 grid's cells "
                                     "without the target's)", ge=0)
    stride: int = option(1, "highway: a sample every N frames of each target", ge=1)
    train_targets: Literal["agent", "moving", "scored"] = option(
        "agent", "Argoverse/WOMD training scenes: agent (the AGENT / Argoverse 2's focal track / WOMD's tracks_to_predict only), moving (also every "
                 "other complete, moving actor) or scored (Argoverse 2: also the scored tracks)")
    min_travel_m: float = option(2.0, "--train-targets moving: net displacement over the scenario "
                                      "(parked cars teach nothing)", unit="m", ge=0)
    heading_steps: int = option(1, "Argoverse: the target frame's heading is the direction from step t - N to t "
                                   "(1: HiVT's; more steps average out the sensor's jitter)", ge=1)
    # mftraj predict turns it off: a deployed predictor is asked at the last frames of a recording too
    need_future: bool = option(True, "highway: a sample needs an observed future step (false: every frame with a "
                                     "full history is one, as mftraj predict needs)", cli=False, key_if_set=True)
    seed: int = option(0, "seed of the stdan row split", flag="split_seed")

    def __post_init__(self) -> None:
        check_fields(self)
        if self.fold >= self.folds:
            raise ConfigError(f"samples: --fold {self.fold} of --folds {self.folds}: the folds are 0 to {self.folds - 1}")
        if self.split != "kfold" and (self.fold, self.folds) != (0, 5):
            raise ConfigError("samples: --fold and --folds are options of --split kfold")


@dataclass(frozen=True)
class PreprocessConfig:
    """Everything ``mftraj preprocess`` computes, stage by stage."""

    parse: ParseConfig = field(default_factory=ParseConfig)
    impute: ImputeConfig = field(default_factory=ImputeConfig)
    features: FeaturesConfig = field(default_factory=FeaturesConfig)
    samples: SamplesConfig = field(default_factory=SamplesConfig)


EXECUTORS = ("local", "ray")


def parse_shard(text: str) -> tuple[int, int]:
    """``"I/N"`` -> (I, N) with 0 <= I < N."""
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise ConfigError(f"--shard must look like I/N (e.g. 0/4), got {text!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise ConfigError(f"--shard {text}: need 0 <= I < N")
    return i, n


@dataclass(frozen=True)
class ExecutionConfig:
    """How ``preprocess`` (and ``run``) spread the work: processes, chunks, shards, machines.

    Not part of :class:`PreprocessConfig`: it says how the work is divided, not what a stage
    computes, so it is in no record and no cache key (the arguments of ``run_preprocess``).
    Which options go together (``--address`` and ``--executor ray``) is checked there, before any
    work, also for callers of the library.
    """

    SECTION: ClassVar[str] = "execution"

    workers: int | None = option(None, "processes working at once (default: all cores)")
    chunk_scenes: int | None = option(None, "scenes per output file (default: 1 highway, 256 Argoverse)")
    shard: str = option("0/1", "I/N: process only the I-th of N parts of the scenes")
    executor: Literal[EXECUTORS] = option("local", "local (processes here) or ray (one Ray task per chunk; needs the "
                                                   "ray extra of mftraj)")
    address: str | None = option(None, "--executor ray: the cluster's address (default: RAY_ADDRESS, else a cluster "
                                       "on this machine, else a new local one)")

    def __post_init__(self) -> None:
        check_fields(self)
        parse_shard(self.shard)


SPLIT_NAMES = Literal["train", "val", "test"]


@dataclass(frozen=True)
class MissingConfig:
    """``mftraj make-missing``: the paper's missing-frame protocol (``docs/missing.md``)."""

    SECTION: ClassVar[str] = "make-missing"

    drop: int = option(help="K: observed steps removed from every agent in every sample's window", ge=0)
    pattern: Literal["random", "burst"] = option("random", "random (K steps anywhere) or burst (one contiguous run of K)")
    seed: int = option(0, "seed of the drop choice: a hash of (seed, scene, t, agent[, frame])")
    splits: tuple[SPLIT_NAMES, ...] = option(("train", "val", "test"), "the splits whose samples (and windows) "
                                                                          "to derive")

    def __post_init__(self) -> None:
        check_fields(self)

    @property
    def folder(self) -> str:
        """The derived set's folder name inside the preprocessed one."""
        splits = "" if set(self.splits) == {"train", "val", "test"} else "-" + "+".join(sorted(self.splits))
        return f"missing-drop{self.drop}-{self.pattern}-seed{self.seed}{splits}"


ABLATIONS = ("A", "B", "C", "D", "E", "F")  # paper Table 4; "F" is the full model


@dataclass(frozen=True)
class ModelConfig:
    """Sizes and switches of :class:`MFTraj`; the defaults give ~1,961K parameters (paper Table 3).

    Only the variant and the number of modes are command-line options; the sizes are the paper's.
    """

    SECTION: ClassVar[str] = "model"

    feat_dim: int = option(18, "behavior features per agent and step (BMI, BTI, BCI of six centralities)", cli=False)
    future_steps: int = option(30, "F, predicted steps (30 Argoverse at 10 Hz, 25 highway at 5 Hz)", cli=False, ge=1)
    history_steps: int = option(20, "H, observed steps including t; set by the trainer", cli=False)
    linear_residual: bool = option(True, "the decoder's linear residual: a linear map from the target's own "
                                         "observed history to its future, added to the projection", cli=False)
    n_modes: int = option(1, "K, predicted trajectories (the paper reports K = 1); K > 1 adds a score head "
                             "(softmax over the K), trained winner-takes-all; K = 1 builds none", flag="modes", ge=1)
    score_weight: float = option(1.0, "K > 1: weight of the cross-entropy on which mode is closest", cli=False, ge=0)
    # absent=: what a run recorded before the option existed trained with (config.option)
    winner: Literal["ade", "fde"] = option("ade", "K > 1: the mode the regression trains, the closest by ade (mean "
                                                  "L2 error over the future) or fde (L2 error at its last step)",
                                           absent="ade")
    score_target: Literal["winner", "soft", "mixture"] = option(
        "winner", "K > 1: the score head's target, the winner's index, soft: softmax(-distance / "
                  "score-temperature) over the modes, the distance by --winner, or mixture: the likelihood "
                  "of the true final point under the modes as a Laplace mixture with learned scales "
                  "(the trajectories detached)", absent="winner")
    score_temperature: float = option(1.0, "K > 1: temperature of the soft score target", unit="m", gt=0, absent=1.0)
    score_input: Literal["context", "modes"] = option(
        "context", "K > 1: what the score head reads, the target's context or, per mode, the context and the "
                   "mode's trajectory (without gradient)", absent="context")
    scale_grad: bool = option(
        False, "K > 1, score-target mixture: let the likelihood's pull on the Laplace scales reach the "
               "context the decoder reads (off: the scale head reads it without gradient)", absent=False)
    top_weight: float = option(
        0.0, "K > 1: weight of a second regression term on the most probable mode (the argmax of the "
             "scores, chosen without gradient): the trajectory the single-guess metrics score", ge=0, absent=0.0)
    anchor_weight: float = option(
        1.0, "K > 1: weight of a regression of mode 0 on every sample, besides the winner's: an anchor mode "
             "trained as the K = 1 model is, toward the central future (0: winner-takes-all alone)",
        ge=0, absent=0.0)
    anchor: Literal["shared", "dedicated"] = option(
        "shared", "K > 1: shared, mode 0 is one of the decoder's K outputs and the winner-takes-all term "
                  "trains it too; dedicated, mode 0 is a K = 1 network's one trajectory trained by the anchor "
                  "term alone, and the other modes and the scores are heads on its context without gradient, "
                  "so they never change the single guess's network", absent="shared")
    history_mlp: int = option(
        0, "width of a two-layer MLP from the target's own observed history to its future, added beside the "
           "linear residual (0: none, the paper's decoder); --linear-init also fits it on the training split",
        ge=0)
    d_behavior: int = option(128, "width of O_behavior (the GRU after the VRNN)", cli=False)
    d_position: int = option(128, "width of O_position (the two-layer LSTM)", cli=False)
    vrnn_hidden: int = option(96, "VRNN recurrent state h_t and feature/latent embeddings", cli=False)
    vrnn_latent: int = option(16, "VRNN latent z_t", cli=False)
    gcn_layers: int = option(3, "adaptive structure-aware GCN layers (paper: k in [1, 3])", cli=False, ge=1)
    gcn_norm: bool = option(True, "LayerNorm after each GCN layer (for stability; not in the paper)", cli=False)
    n_heads: int = option(4, "Linformer attention heads", cli=False)
    lin_k: int = option(16, "Linformer projection length over the agent axis", cli=False)
    max_agents: int = option(64, "agent slots the Linformer projections cover", cli=False)
    d_ff: int = option(512, "Linformer feed-forward width", cli=False)
    gn_groups: int = option(8, "GroupNorm groups in the residual decoder", cli=False)
    kl_weight: float = option(1e-3, "weight of the VRNN KL term in the loss", cli=False)
    recon_weight: float = option(1e-3, "weight of the VRNN feature reconstruction term (0 = KL only)", cli=False)
    ablation: Literal[ABLATIONS] = option("F", "paper Table 4: A no behavior, B absolute positions, C no "
                                               "GCN/Linformer, D no Linformer, E standard GCN, F full")

    def __post_init__(self) -> None:
        check_fields(self)
        if self.scale_grad and self.score_target != "mixture":
            raise ConfigError("model: --scale-grad is a switch of --score-target mixture (the only target with scales)")
        if self.n_modes == 1 and self.anchor_weight:
            # K = 1's one mode is the anchor already: recorded as 0, so a K = 1 run's record (what
            # `mftraj run` and --resume compare) does not depend on an option it never reads
            object.__setattr__(self, "anchor_weight", 0.0)
        if self.n_modes == 1 and self.anchor != "shared":
            object.__setattr__(self, "anchor", "shared")  # as anchor_weight: K = 1 has no other modes to keep apart
        if self.anchor == "dedicated":
            if not self.anchor_weight:
                raise ConfigError("model: --anchor dedicated trains mode 0 by the anchor term alone: "
                                  "it needs --anchor-weight above 0")
            if self.top_weight or self.scale_grad:
                raise ConfigError("model: --anchor dedicated keeps the modes' terms off the anchor's network; "
                                  "--top-weight and --scale-grad would train it")
        if self.node_dim % self.n_heads or self.node_dim % self.gn_groups:
            raise ConfigError(f"model: node width {self.node_dim} must divide by n_heads and gn_groups")

    @property
    def node_dim(self) -> int:
        """Width of z^(0) = O_behavior || O_position (O_position alone without the behavior module)."""
        return self.d_position + (0 if self.ablation == "A" else self.d_behavior)


@dataclass(frozen=True)
class TrainConfig:
    """The optimisation; the paper's: Adam, batch 32, learning rates 1e-3 then 1e-4, smooth-L1."""

    SECTION: ClassVar[str] = "train"

    epochs: int = option(30, "passes over the training split", ge=1)
    batch_size: int = option(32, "samples per step (per process under torchrun)", ge=1)
    lr: float = option(1e-3, "first learning rate", gt=0)
    lr_final: float = option(1e-4, "second learning rate (the paper's two rates)", ge=0)
    schedule: Literal["step", "constant", "cosine"] = option(
        "step", "step (lr, then lr-final after lr-drop-at of the epochs), constant, or cosine (lr to lr-final per "
                "step over the epochs, or over max-minutes if that comes first)")
    lr_drop_at: float = option(0.7, "fraction of the epochs after which lr-final applies", ge=0, le=1)
    weight_decay: float = option(0.0, "Adam's L2 penalty", ge=0)
    grad_clip: float = option(5.0, "max global gradient norm (0 = off)", ge=0)
    seed: int = option(0, "seed of the weights, the shuffles and the VRNN's sampling")
    max_minutes: float = option(0.0, "stop when this wall time is spent (0 = no limit): one process ends the epoch "
                                     "in progress there, torchrun's ranks at the end of that epoch",
                                unit="min", ge=0)
    bucket: bool = option(True, "batch samples of similar agent counts together (less padding)")
    linear_init: bool = option(False, "start the model's linear residual at the ridge fit of the training split "
                                      "(and a --history-mlp at its fit to the ridge fit's residuals)")
    mirror: bool = option(False, "augment: reflect a random half of each batch across the target's heading (y -> -y)")

    def __post_init__(self) -> None:
        check_fields(self)


CHECKPOINTS = ("best", "last")  # best: lowest validation minFDE; last: the latest epoch
DEVICES = ("auto", "cpu", "cuda")  # auto: the GPU when there is one


def check_device(device: str) -> str:
    """``device`` if it is auto, cpu, cuda or cuda:N (the N-th GPU); else a one-line error."""
    kind, colon, index = device.partition(":")
    if kind not in DEVICES or (colon and (kind == "auto" or not index.isdigit())):
        raise ConfigError(f"--device must be one of {', '.join(DEVICES)} (or cuda:N), got {device!r}")
    return device


# ---- the options of the commands that use trained models ------------------------------------------
# In no record and no cache key: they pick what is scored, drawn or written and where, not what a
# stage computes. Each command builds its configs before any work, so a bad value costs nothing.


@dataclass(frozen=True)
class UseConfig:
    """How a command uses a trained model: the split it scores, the checkpoint it loads, the device.

    Whether this machine has the CUDA device asked for is for
    :func:`mftraj.model.device.resolve_device` to say (it needs torch).
    """

    SECTION: ClassVar[str] = "use"

    split: SPLIT_NAMES | None = option(None, "train, val or test (default: test, or val when test has no futures)")
    checkpoint: Literal[CHECKPOINTS] = option("best", "checkpoint of the run: best or last (best: lowest val minFDE)")
    device: str = option("auto", "where the model runs: auto, cpu, cuda (auto: the GPU if there is one)")

    def __post_init__(self) -> None:
        check_fields(self)
        check_device(self.device)


BASELINES = ("cv", "linear", "linear_features")  # every report's, as ``baseline_<name>``
# how evaluate and predict read a K > 1 predictor's probabilities: as given, or mapped to the ones
# that minimise brier-minFDE's expected term (mftraj.model.metrics.brier_optimal)
PROBABILITIES = ("given", "brier")
PROBABILITIES_HELP = ("K > 1: the probabilities as the predictor gives them (given), or mapped to those that minimise "
                      "brier-minFDE's expected term (brier: sharper, the same order; docs/samples.md)")


def reading_suffix(probabilities: str) -> str:
    """What a report folder's default name gets for a reading of the probabilities: nothing as given,
    ``-brier`` read for brier-minFDE, so that neither reading overwrites the other."""
    return "" if probabilities == "given" else f"-{probabilities}"


# a K > 1 predictor's single guess, scored under the K = 1 keys (mftraj.model.metrics.single_guess):
# its most probable mode, the probability-weighted mean of its modes (the least expected L2 error
# if the probabilities are right), or a model's anchor mode (mode 0 as the network gives it, which
# anchor_weight > 0 regresses on every sample as K = 1's one mode is: a K = 1 head trained with the
# modes); the best-of-k keys always score the K modes themselves
SINGLE_GUESSES = ("most-probable", "weighted-mean", "anchor")
SINGLE_GUESS_HELP = ("K > 1: the one trajectory scored under the K = 1 keys: the most probable mode, the "
                     "probability-weighted mean of the modes (weighted-mean) or a model's anchor mode (anchor: "
                     "mode 0, trained on every sample as a K = 1 model; others keep the most probable); "
                     "best-of-K keys score the modes")


def guess_suffix(single_guess: str) -> str:
    """What a report folder's default name gets for a single guess: nothing for the most probable
    mode, ``-weighted-mean`` / ``-anchor`` for the others, so that no reading overwrites another."""
    return "" if single_guess == "most-probable" else f"-{single_guess}"


BASELINE_CHOICES = BASELINES + ("knn",)  # knn: K nearest futures, beside a K > 1 model or when asked for
HIDEABLE = ("neighbours", "features")  # inputs a model can be scored without (mftraj.model.train.hide_inputs)


@dataclass(frozen=True)
class EvaluateConfig:
    """``mftraj evaluate``: what is scored beside (or instead of) the three baselines."""

    SECTION: ClassVar[str] = "evaluate"

    run: str | None = option(None, "score this trained run beside the baselines")
    baseline: Literal[BASELINE_CHOICES] | None = option(None, "score only this baseline: cv, linear, linear_features "
                                                              "or knn (6 nearest futures; default: the first three)")
    name: str | None = option(None, "report folder under OUT_DIR/eval/ (default: baselines or the baseline)")
    hide: tuple[Literal[HIDEABLE], ...] = option((), "--run, diagnosis: score without neighbours or with the behavior "
                                                     "features at their mean (repeatable)", repeat=True)
    predictions: Path | None = option(None, "score this predictions file (Parquet, the layout of mftraj predict: "
                                            "docs/predictions.md) beside the baselines")
    annotations: Path | None = option(None, "Argoverse 2: score the test split against the released test "
                                            "annotations (Parquet; docs/predictions.md)")
    probabilities: Literal[PROBABILITIES] = option("given", PROBABILITIES_HELP)
    single_guess: Literal[SINGLE_GUESSES] = option("most-probable", SINGLE_GUESS_HELP)

    def __post_init__(self) -> None:
        check_fields(self)
        if self.hide and not self.run:
            raise ConfigError("--hide needs --run")
        if self.run and self.baseline:
            raise ConfigError("--run and --baseline: give one of them")
        if self.predictions and (self.run or self.baseline):
            raise ConfigError(f"--predictions and --{'run' if self.run else 'baseline'}: give one of them")


SELECTIONS = ("worst", "best", "lane-change")


@dataclass(frozen=True)
class PlotConfig:
    """``mftraj plot``: which samples of a run are drawn (:mod:`mftraj.model.plot`)."""

    SECTION: ClassVar[str] = "plot"

    run: str = option(help="the trained run (OUT_DIR/runs/RUN)")
    samples: tuple[int, ...] | None = option(None, "comma-separated sample indices (instead of --select)", ge=0)
    select: Literal[SELECTIONS] = option("worst", "worst or best by the model's FDE, or lane-change")
    n: int = option(8, "--select: how many samples", ge=1)

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class RobustnessConfig:
    """``mftraj robustness``: a run and the missing-frame levels it is scored at (paper Table 1)."""

    SECTION: ClassVar[str] = "robustness"

    run: str = option(help="the trained run to score (OUT_DIR/runs/RUN)")
    drops: tuple[int, ...] = option((0, 3, 5, 8, 10), "comma-separated K values (0 = the preprocessed set)", ge=0)
    train_per_level: bool = option(False, "train one model per level (named RUN inside each level's folder) "
                                          "instead of scoring one")
    seeds: int = option(1, "score N models: RUN and N - 1 runs RUN-s<S> trained as RUN was, with its training seed "
                           "+ 1, + 2, ... (reused where they exist); each model cell the mean over them beside "
                           "their sd", ge=1)

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class AblateConfig:
    """``mftraj ablate``: the models of the paper's Table 4 to train and score."""

    SECTION: ClassVar[str] = "ablate"

    variants: tuple[Literal[ABLATIONS], ...] = option(ABLATIONS, "comma-separated models of paper Table 4 (the same "
                                                                 "training options for each)")
    seeds: int = option(1, "train every model with seeds --seed to --seed + N - 1 (ablation-<V>, then "
                           "ablation-<V>-s<S>); each cell the mean over the seeds beside their sd", ge=1)

    def __post_init__(self) -> None:
        # a,b means A,B; set before the checks (the class is frozen, hence object.__setattr__)
        object.__setattr__(self, "variants", tuple(v.upper() for v in self.variants))
        check_fields(self)


@dataclass(frozen=True)
class PredictConfig:
    """``mftraj predict``: the raw files' dataset and where the predictions (and scenes) go."""

    SECTION: ClassVar[str] = "predict"

    dataset: str | None = option(None, "the raw files' dataset (default: the checkpoint's)")
    output: Path = option(Path("predictions.parquet"), "predictions table (Parquet)", aliases=("-o",))
    work_dir: Path | None = option(None, "keep the preprocessed scenes here (default: a temporary folder)")
    probabilities: Literal[PROBABILITIES] = option("given", PROBABILITIES_HELP)
    # not the checkpoint's sample stride: a deployed predictor is asked at every frame
    stride: int = option(1, "highway data: predict at every N-th frame of each target (1: every frame)", ge=1)

    def __post_init__(self) -> None:
        check_fields(self)


def check_choice(value: str, choices: tuple[str, ...], option_name: str) -> str:
    """``value`` if it is one of ``choices``; else a one-line error naming the option."""
    if value not in choices:
        raise ConfigError(f"{option_name} must be one of {', '.join(choices)}, got {value!r}")
    return value


def to_dict(cfg: Any) -> dict:
    """A JSON-ready dict of a config dataclass (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def key_form(cfg: Any) -> Any:
    """What a config contributes to a cache key: its dict, with two rules that keep old keys valid.

    A field renamed after folders were written is hashed under its ``key_name``; a field added
    later with ``key_if_set`` is hashed only when it differs from its default (its default gives
    the outputs of before), so neither change recomputes what did not change.
    """
    if not dataclasses.is_dataclass(cfg):
        return cfg
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if f.metadata.get("key_if_set") and v == f.default:
            continue
        out[f.metadata.get("key_name") or f.name] = key_form(v) if dataclasses.is_dataclass(v) else v
    return json.loads(json.dumps(out))


def config_hash(*parts: Any) -> str:
    """A short, stable SHA-256 of config dataclasses, dicts or strings (keys sorted)."""
    blob = json.dumps([key_form(p) for p in parts], sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def from_dict(cls: type, d: dict, strict: bool = False) -> Any:
    """Rebuild a config dataclass (nested ones included) from :func:`to_dict`'s output.

    A field recorded under its former name (``key_name``: ``radius_m`` of the samples in
    manifests written before the rename) is read as the field. ``strict``: an unknown key is an
    error (files a user gives), not ignored (records of older versions); a record (not ``strict``)
    without a field that declares ``absent`` gets that value, the one it was written under.
    """
    hints = typing.get_type_hints(cls)
    fields = dataclasses.fields(cls)
    names = {f.name for f in fields} | {f.metadata.get("key_name") for f in fields if f.metadata.get("key_name")}
    unknown = sorted(set(d) - names)
    if strict and unknown:
        raise ConfigError(f"{getattr(cls, 'SECTION', cls.__name__)}: unknown option {unknown[0]!r}")
    kwargs = {}
    for f in fields:
        key = f.name if f.name in d else f.metadata.get("key_name")
        if key in d:
            v, hint = d[key], hints[f.name]
            if dataclasses.is_dataclass(hint):
                v = from_dict(hint, v, strict)
            elif isinstance(v, list):
                v = tuple(v)
            kwargs[f.name] = v
        elif not strict and f.metadata.get("absent", dataclasses.MISSING) is not dataclasses.MISSING:
            kwargs[f.name] = f.metadata["absent"]
    return cls(**kwargs)


def read_config_file(path: Path) -> dict[str, dict]:
    """The configs recorded in ``path``, by section: ``preprocess``, ``model``, ``train`` (those present).

    Takes the records the package writes, so any output can be reproduced from its own record:
    a preprocessed folder's ``manifest.json`` (its ``config``), a run's ``runs/NAME/config.json``
    (model, training and preprocessing configs), or a bare preprocessing config (``parse``,
    ``impute``, ``features``, ``samples``).
    """
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except json.JSONDecodeError as e:
        raise ConfigError(f"{path}: not JSON ({e.msg} at line {e.lineno}, column {e.colno})") from None
    if not isinstance(d, dict):
        raise ConfigError(f"{path}: a config file holds a JSON object")
    out = {}
    if "chunks" in d and "config" in d:  # a manifest
        out["preprocess"] = d["config"]
    elif {"model_config", "train_config"} & set(d):  # a run record
        out.update({k: d[f"{k}_config"] for k in ("preprocess", "model", "train") if f"{k}_config" in d})
    elif set(d) <= {f.name for f in dataclasses.fields(PreprocessConfig)} and d:
        out["preprocess"] = d
    else:
        raise ConfigError(f"{path}: not a manifest.json, a run's config.json or a preprocessing config")
    return out


# ---- datasets of other packages ----------------------------------------------------------------


def register_dataset(name: str, spec: DatasetSpec) -> None:
    """Add ``name`` to :data:`DATASET_REGISTRY` (after the built-in ones; order seeds synth).

    Only while this module is being imported (the built-ins below, then :func:`load_plugins`): the
    modules that read the registry take their tables of it when they are imported, after this one.
    """
    global DATASETS
    if not name.isidentifier() or name != name.lower():
        raise ConfigError(f"dataset name {name!r}: a lower-case identifier (it names the adapter module and files)")
    taken = set(DATASET_REGISTRY) | set(_ALIASES)
    clash = [n for n in (name, *spec.aliases) if n in taken]
    if clash:
        raise ConfigError(f"dataset {name}: the name {clash[0]!r} is taken by "
                          f"{_ALIASES.get(clash[0], clash[0])}")
    if spec.options is not None and not (dataclasses.is_dataclass(spec.options) and hasattr(spec.options, "SECTION")):
        raise ConfigError(f"dataset {name}: options must be a config dataclass with a SECTION (config.option fields)")
    DATASET_REGISTRY[name] = spec
    _ALIASES.update({a: name for a in spec.aliases})
    DATASETS = tuple(DATASET_REGISTRY)


def load_plugins() -> None:
    """Register the datasets of the installed packages' entry points (group ``mftraj.datasets``).

    An entry point ``name = module:SPEC`` names a :class:`DatasetSpec` whose module imports nothing of
    mftraj but this one (it loads while ``mftraj.config`` is imported, in every process that imports
    mftraj, Ray's workers included). Entry points load in name order, so the registry's order, and
    the seeds synth derives from it, do not depend on the installation order. One that fails to load
    or register is left out with a warning; its error is kept in :data:`PLUGIN_ERRORS`.
    """
    import importlib.metadata
    import warnings

    for ep in sorted(importlib.metadata.entry_points(group=PLUGIN_GROUP), key=lambda e: e.name):
        dist = getattr(ep, "dist", None)
        label = f"{ep.name} ({ep.value}{f', from {dist.name}' if dist is not None else ''})"
        try:
            spec = ep.load()
            if not isinstance(spec, DatasetSpec):
                raise ConfigError(f"{ep.value} is a {type(spec).__name__}, not a mftraj.config.DatasetSpec")
            if not spec.adapter:
                raise ConfigError(f"{ep.value}: a plugin's DatasetSpec names its adapter module (adapter=...)")
            register_dataset(ep.name, dataclasses.replace(spec, plugin=dist.name if dist is not None else ep.value))
        except Exception as e:  # a broken plugin must not break every command of mftraj
            PLUGIN_ERRORS[label] = f"{type(e).__name__}: {e}"
            warnings.warn(f"mftraj: dataset plugin {label} not loaded: {e}", stacklevel=2)


@dataclass(frozen=True)
class TracksOptions:
    """``mftraj preprocess tracks``: the plain tracks table's own options (``pipeline/adapters/tracks.py``)."""

    SECTION: ClassVar[str] = "tracks"

    tracks_max_speed_mps: float = option(
        100.0, "tracks table: a scene whose median moving speed is over this is an error (positions not in "
               "metres); 0: no check", unit="m/s", ge=0)
    # set from the FILE of `preprocess tracks FILE OUT` (its folder is the raw folder): read only it
    tracks_file: str | None = option(None, "the one table of the raw folder to read (default: every *.parquet "
                                           "and *.csv under it)", cli=False)

    def __post_init__(self) -> None:
        check_fields(self)


# a plain table (scene, agent, t or frame, x, y): one sample per scene and target at the last history
# step, 2 s of history and 3 s of future at 10 Hz unless told (docs/tracks.md); registered here, after
# the registry's entries, as its options are declared with option()
register_dataset("tracks", DatasetSpec(chunk_scenes=256, scenario=Scenario(2.0, 3.0, "agent", None, None),
                                       options=TracksOptions))
load_plugins()
