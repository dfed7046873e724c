"""The ``mftraj`` command: thin Typer wrappers over library functions that tests call directly.

Each command builds the stage configs from its options, calls one ``run_*`` function and prints
a short summary. Bad input is reported as one line ``error: ...`` and exit status 2; a bug as its
traceback, a line asking to report it, and exit status 1 (see :func:`_friendly`).
"""

from __future__ import annotations

import os
import dataclasses
import difflib
import functools
import inspect
import logging
import traceback
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import typer
from typer.core import TyperGroup

from . import api
from .version import __version__
from .config import (
    DATASET_REGISTRY,
    ConfigError,
    AblateConfig,
    EvaluateConfig,
    ExecutionConfig,
    MissingConfig,
    ModelConfig,
    ParseConfig,
    PlotConfig,
    PredictConfig,
    PreprocessConfig,
    RobustnessConfig,
    TrainConfig,
    UseConfig,
    UserError,
    canonical_name,
    dataset_options,
    from_dict,
    read_config_file,
    to_dict,
)
from .pipeline.synth.config import SynthOptions

class _Commands(TyperGroup):
    """The app's command group: an option that no command has is answered with the closest one it has
    (``--radius`` -> ``--radius-m``), not click's list of near matches."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except Exception as e:
            if type(e).__name__ == "NoSuchOption" and getattr(e, "ctx", None) is not None:
                best = closest_option(e.option_name, e.ctx.command)
                if best:
                    e.message, e.possibilities = f"No such option: {e.option_name}. Did you mean {best}?", None
            raise


def closest_option(typed: str, command) -> str | None:
    """The option of ``command`` meant by a misspelt ``typed``: the only one it begins, else the closest."""
    names = sorted({o for p in command.params for o in (*p.opts, *p.secondary_opts) if o.startswith("--")})
    begun = [n for n in names if n.startswith(typed)]
    if len(begun) == 1:
        return begun[0]
    close = difflib.get_close_matches(typed, names, n=1, cutoff=0.6)
    return close[0] if close else None


app = typer.Typer(
    cls=_Commands,
    help="MFTraj: map-free, behavior-driven trajectory prediction. Raw data -> cached features -> model.\n\n"
         "Example: mftraj demo (a generated recording, preprocessed, a model trained and scored), then "
         "mftraj info mftraj-demo/out",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


DEBUG_ENV = "MFTRAJ_DEBUG"


_DEBUG = {"flag": False}  # --debug of this invocation (set by the app's callback on every call)


def _debug() -> bool:
    return _DEBUG["flag"] or os.environ.get(DEBUG_ENV, "").strip().lower() not in ("", "0", "false", "no")


# click's own usage errors (typer.BadParameter and its kin) are typer's to print. typer >= 0.2x vendors
# click instead of depending on it, so the class is found through typer, never imported as `click`.
_CLICK_ERROR = next(c for c in typer.BadParameter.__mro__ if c.__name__ == "ClickException")


def _friendly(fn):
    """Bad input or options (:class:`~mftraj.config.UserError`, a missing file or folder among them) become one
    line ``error: ...`` and exit status 2; anything else is a bug: its traceback, a line asking to
    report it, and exit status 1. With ``--debug`` (or ``MFTRAJ_DEBUG=1``) every error shows its
    traceback. A bug reads differently from bad input, so an internal shape error is never
    mistaken for a fault in the user's files."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
        try:
            own_process(fn.__name__)
            return fn(*args, **kwargs)
        except (typer.Exit, typer.Abort, _CLICK_ERROR):
            raise
        except UserError as e:  # every path the user names is checked where it is read (InputError)
            if _debug():
                traceback.print_exc()
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2) from None
        except Exception as e:
            traceback.print_exc()
            typer.echo(f"internal error ({type(e).__name__}): this is a bug in mftraj {__version__}, not a problem "
                       "with your input; please report it, with the traceback above", err=True)
            raise typer.Exit(1) from None

    return wrapper


# What the command sets for its own process, and only the command (the library sets none of it, and
# offers each as an explicit step: docs/data.md, "What the command sets for its process").
# (by the commands' function names; set as a command starts, so never for its --help)
TRAINING_COMMANDS = ("train", "run_command", "demo", "ablate", "robustness")  # training steps reuse freed memory
FEATURE_COMMANDS = ("preprocess", "run_command", "demo")  # they run the feature kernels


def own_process(command: str | None) -> None:
    """Set what the ``mftraj`` process needs for ``command``: one BLAS thread (LAPACK's own threads
    fight numba's for the cores: the spectral kernels call eigh on a Lanczos tridiagonal per
    component), set before numpy loads, an explicit user setting winning; the trainer's allocator
    policy (:func:`mftraj.model.memory.keep_freed_memory`) for the commands that train; and the
    kernels' numba caches dropped when their sources changed (:func:`mftraj.pipeline.kernels.refresh_caches`)
    for the commands that compute features."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    if command in TRAINING_COMMANDS:
        from .model.memory import keep_freed_memory

        keep_freed_memory()
    if command in FEATURE_COMMANDS:
        from .pipeline.kernels import refresh_caches

        refresh_caches()


@app.callback()
def _options(debug: Annotated[bool, typer.Option(
        "--debug", help=f"show the traceback of every error, bad input included (or set {DEBUG_ENV}=1)")] = False) -> None:
    """MFTraj: map-free, behavior-driven trajectory prediction. Raw data -> cached features -> model."""
    _DEBUG["flag"] = debug


# ---- options derived from the config dataclasses ---------------------------------------------------


@dataclass(frozen=True)
class _Option:
    """One command-line option derived from one config field."""

    path: tuple[str, ...]  # the field inside its config: ("samples", "neighbour_radius_m")
    param: inspect.Parameter
    hint: Any

    def value(self, raw: Any) -> Any:
        """The field's value of what the user typed."""
        base = _strip_none(self.hint)
        if typing.get_origin(base) is not tuple or raw is None:
            return raw
        if isinstance(raw, (list, tuple)):  # a repeatable option
            return tuple(raw)
        args = typing.get_args(base)
        elem = str if typing.get_origin(args[0]) is Literal else args[0]
        flag = "--" + self.param.name.replace("_", "-")
        try:
            return tuple(elem(v.strip()) for v in raw.split(",") if v.strip())
        except ValueError:
            raise ConfigError(f"{flag} takes comma-separated {elem.__name__} values, got {raw!r}") from None


def _strip_none(hint: Any) -> Any:
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    return args[0] if type(None) in typing.get_args(hint) and len(args) == 1 else hint


def _cli_type(hint: Any, default: Any, repeat: bool) -> tuple[Any, Any]:
    """The type Typer parses and its default, for a field's type hint and default.

    Choices (``Literal``) are typed as text and checked by the dataclass, so that every check of
    a value lives in one place; a tuple is comma-separated text (``1000,200``, ``train,val``),
    or with ``repeat`` an option given once per value.
    """
    optional = type(None) in typing.get_args(hint)
    base = _strip_none(hint)
    if typing.get_origin(base) is Literal:
        return (str | None if optional else str), default
    if typing.get_origin(base) is tuple:
        if repeat:
            return list[str] | None, None
        if default is None or default is ...:
            return (str | None if optional else str), default
        return str, ",".join(map(str, default))
    return hint, default


def config_options(cls: type, only: set[str] | None = None, path: tuple[str, ...] = ()) -> list[_Option]:
    """The command-line options of a config dataclass's fields (nested configs included).

    A field's option is named after the field (or its ``flag``), typed after it, with its default,
    help and unit; a field without a default is a required option; fields marked ``cli=False``
    have none. ``only``: keep just these options.
    """
    hints = typing.get_type_hints(cls)
    out: list[_Option] = []
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        if dataclasses.is_dataclass(hint):
            out += config_options(hint, only, path + (f.name,))
            continue
        if not f.metadata.get("cli", False):
            continue
        name = f.metadata.get("flag") or f.name
        if only is not None and name not in only:
            continue
        default = f.default if f.default is not dataclasses.MISSING else ...
        typ, cli_default = _cli_type(hint, default, f.metadata["repeat"])
        unit = f.metadata.get("unit")
        help_ = f.metadata["help"] + (f" ({unit})" if unit else "")
        names = ("--" + name.replace("_", "-"), *f.metadata["aliases"]) if f.metadata["aliases"] else ()
        param = inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=cli_default,
                                  annotation=Annotated[typ, typer.Option(*names, help=help_)])
        out.append(_Option(path + (f.name,), param, hint))
    return out


def _with_options(*groups: list[_Option]):
    """Add the derived options to a command's own parameters (the command gets them in ``**opts``)."""

    def deco(fn):
        own = [p for p in inspect.signature(fn, eval_str=True).parameters.values() if p.kind != p.VAR_KEYWORD]
        params = own + [o.param for g in groups for o in g]
        names = [p.name for p in params]
        assert len(names) == len(set(names)), f"{fn.__name__}: an option is declared twice"
        fn.__signature__ = inspect.Signature(params)
        fn.__annotations__ = {p.name: p.annotation for p in params}
        return fn

    return deco


def _given(ctx: typer.Context, name: str) -> bool:
    """Whether the user gave option ``name`` (on the command line or in the environment), not its default."""
    source = ctx.get_parameter_source(name)
    return source is not None and source.name not in ("DEFAULT", "DEFAULT_MAP")


def build_config(ctx: typer.Context, opts: dict, options: list[_Option], cls: type, recorded: dict | None = None) -> Any:
    """``cls`` from a recorded config (or its defaults), with the options given on the command line applied.

    Built in one go from the merged values, so that a check of one field against another (``--hide``
    needs ``--run``) sees the values the user asked for, not a half-applied state.
    """
    values = to_dict(from_dict(cls, recorded, strict=True)) if recorded is not None else {}
    for o in options:
        if _given(ctx, o.param.name):
            inner = values
            for key in o.path[:-1]:
                inner = inner.setdefault(key, {})
            inner[o.path[-1]] = o.value(opts[o.param.name])
    return from_dict(cls, values, strict=True)  # what is not given is the default, never a record's ``absent``


PREPROCESS_OPTIONS = config_options(PreprocessConfig)
EXECUTION_OPTIONS = config_options(ExecutionConfig)
MODEL_OPTIONS = config_options(ModelConfig)
TRAIN_OPTIONS = config_options(TrainConfig)
# --split, --checkpoint and --device; each command builds its configs first, so a bad value costs nothing
USE_OPTIONS = config_options(UseConfig)
DEVICE_OPTION = config_options(UseConfig, only={"device"})


def _dataset_option_groups() -> dict[str, list[_Option]]:
    """The options of each dataset that declares its own (the tracks table, a plugin's), as options of
    preprocess, check and run. A plugin's option named like one already there is left out, with a warning."""
    import warnings

    # every name the commands that take them already use: a clash would break the whole command line
    taken = {o.param.name for g in (PREPROCESS_OPTIONS, EXECUTION_OPTIONS, MODEL_OPTIONS, TRAIN_OPTIONS, USE_OPTIONS)
             for o in g} | {"ctx", "dataset", "raw_dir", "out_dir", "config", "run", "progress", "debug", "help"}
    groups = {}
    for name, cls in dataset_options().items():
        group = config_options(cls)
        clash = [o.param.name for o in group if o.param.name in taken]
        if clash:
            warnings.warn(f"mftraj: the options of dataset {name} are left out: --{clash[0].replace('_', '-')} is "
                          "another option's name", stacklevel=2)
            continue
        taken |= {o.param.name for o in group}
        groups[name] = group
    return groups


DATASET_OPTION_GROUPS = _dataset_option_groups()
DATASET_OPTIONS = [o for g in DATASET_OPTION_GROUPS.values() for o in g]


def with_dataset_options(ctx: typer.Context, opts: dict, dataset: str, cfg: PreprocessConfig) -> PreprocessConfig:
    """``cfg`` for ``dataset``, its own options (recorded in ``cfg`` or its defaults) with those given applied;
    an option of another dataset is an error."""
    name = canonical_name(dataset)
    for other, group in DATASET_OPTION_GROUPS.items():
        given = [o.param.name for o in group if _given(ctx, o.param.name)]
        if other != name and given:
            raise ConfigError(f"--{given[0].replace('_', '-')} is an option of the dataset {other}, not {name}")
    own = None
    if name in DATASET_OPTION_GROUPS:
        rec = to_dict(cfg.parse.options) if cfg.parse.dataset == name and cfg.parse.options is not None else None
        own = build_config(ctx, opts, DATASET_OPTION_GROUPS[name], dataset_options()[name], rec)
    return dataclasses.replace(cfg, parse=dataclasses.replace(cfg.parse, dataset=name, options=own))


# shared by the commands that have them: I/O plumbing, one definition each
# from the registry, so that a dataset registered there (or by an installed plugin) is named here too
_DATASET_NAMES = ", ".join(n + (f" (alias {', '.join(s.aliases)})" if s.aliases else "") + (f" (from {s.plugin})" if s.plugin else "")
                           for n, s in DATASET_REGISTRY.items())
Dataset = Annotated[str, typer.Argument(help=f"the dataset: {_DATASET_NAMES} (docs/datasets.md)")]
RawDir = Annotated[Path, typer.Argument(help="folder of raw files (tracks: also one table file)")]
NewOutDir = Annotated[Path, typer.Argument(help="output folder (created; reused as a cache)")]
OutDir = Annotated[Path, typer.Argument(help="a preprocessed folder")]
ConfigFile = Annotated[Path | None, typer.Option(
    "--config", help="start from the configuration recorded in a manifest.json (preprocessing) or a run's config.json "
                     "(preprocessing, model and training) (options given on the command line override it)")]
Progress = Annotated[bool, typer.Option(help="show progress bars")]


def _recorded(config: Path | None, *sections: str) -> dict[str, dict | None]:
    found = read_config_file(config) if config else {}
    if config and not any(s in found for s in sections):
        raise ConfigError(f"{config}: holds no {' or '.join(sections)} configuration")
    return {s: found.get(s) for s in sections}


@app.command()
@_friendly
@_with_options(PREPROCESS_OPTIONS, DATASET_OPTIONS, EXECUTION_OPTIONS)
def preprocess(
    ctx: typer.Context,
    dataset: Dataset,
    raw_dir: RawDir,
    out_dir: NewOutDir,
    config: ConfigFile = None,
    progress: Progress = True,
    **opts,
) -> None:
    """Raw dataset -> canonical tracks -> imputed -> behavior features -> sample index (cached, resumable).

    Example: mftraj preprocess ngsim raw/ngsim out/ngsim --workers 2
    """
    ex = build_config(ctx, opts, EXECUTION_OPTIONS, ExecutionConfig)
    cfg = build_config(ctx, opts, PREPROCESS_OPTIONS, PreprocessConfig, _recorded(config, "preprocess")["preprocess"])
    cfg = with_dataset_options(ctx, opts, dataset, cfg)
    res = api.preprocess(dataset, raw_dir, out_dir, cfg, ex, progress=progress)
    done = ", ".join(f"{st} {n}" for st, n in res.computed.items())
    typer.echo(f"{res.n_scenes} scenes, {res.rows} track rows in {out_dir} (chunks computed: {done})")
    if res.skipped:
        typer.echo(f"skipped {len(res.skipped)} of the {res.n_scenes} scenes as unusable (--skip-bad); "
                   f"mftraj verify {out_dir} lists them and why")
    if res.manifest is None:
        typer.echo(f"shard {ex.shard} done; {out_dir}/manifest.json appears when every shard has finished")


@app.command()
@_friendly
@_with_options(MODEL_OPTIONS, TRAIN_OPTIONS, DEVICE_OPTION)
def train(
    ctx: typer.Context,
    out_dir: OutDir,
    run: Annotated[str | None, typer.Option("--run", "--run-name", help="run name under OUT_DIR/runs/ (default: a timestamp); under torchrun write --run-name (torchrun takes --run for its own --run-path)")] = None,
    config: ConfigFile = None,
    resume: Annotated[bool, typer.Option(help="continue the run from its last checkpoint")] = False,
    print_model: Annotated[bool, typer.Option(help="print the parameter count per module and exit")] = False,
    progress: Progress = True,
    seeds: Annotated[int, typer.Option(min=1, help="train the recipe with seeds --seed to --seed + N - 1 (runs <run> for the first, <run>-s<seed> for the others, as robustness and ablate --seeds name them) and report the mean and spread of their validation numbers (OUT_DIR/seeds/<run>.json, .md)")] = 1,
    **opts,
) -> None:
    """Train MFTraj on a preprocessed folder (plain PyTorch; torchrun for several GPUs/processes).

    Example: mftraj train out/ngsim --run first --epochs 10
    """
    rec = _recorded(config, "model", "train")
    model_cfg = build_config(ctx, opts, MODEL_OPTIONS, ModelConfig, rec["model"])
    cfg = build_config(ctx, opts, TRAIN_OPTIONS, TrainConfig, rec["train"])
    use = build_config(ctx, opts, DEVICE_OPTION, UseConfig)
    if print_model:
        from .model.reader import ShardReader
        from .model.train import describe_model

        proto = ShardReader(out_dir).protocol
        typer.echo(describe_model(dataclasses.replace(model_cfg, future_steps=proto.future, history_steps=proto.history)))
        return
    if seeds > 1:
        from .flows.seeds import train_seeds

        many = train_seeds(out_dir, model_cfg, cfg, seeds, run=run, resume=resume, device=use.device,
                           progress=progress)
        typer.echo(many.path.with_suffix(".md").read_text())
        typer.echo(f"written: {many.path} and .md ({', '.join(r.run for r in many.runs)})")
        return
    res = api.train(out_dir, model_cfg, cfg, run=run, resume=resume, device=use.device, progress=progress)
    if res.epochs:
        typer.echo(f"run {res.run}: {len(res.epochs)} epochs, last train loss {res.epochs[-1]['train_loss']:.3f}, "
                   f"best val minFDE {res.best['val_minFDE']:.3f} (epoch {res.best['epoch']}) in {res.folder}")


EVALUATE_OPTIONS = config_options(EvaluateConfig)


@app.command()
@_friendly
@_with_options(EVALUATE_OPTIONS, USE_OPTIONS)
def evaluate(ctx: typer.Context, out_dir: OutDir, progress: Progress = True, **opts) -> None:
    """Score predictors with the paper's metrics (RMSE by second, minADE/minFDE/MR), baselines side by side.

    Example: mftraj evaluate out/ngsim --run first --split val
    """
    use = build_config(ctx, opts, USE_OPTIONS, UseConfig)
    cfg = build_config(ctx, opts, EVALUATE_OPTIONS, EvaluateConfig)
    res = api.evaluate(out_dir, cfg, use, progress=progress)
    typer.echo((res.folder / "metrics.md").read_text())
    typer.echo(f"written: {res.folder}/metrics.json, metrics.md, horizon.png ({res.metrics['split']} split)")


MISSING_OPTIONS = config_options(MissingConfig)


@app.command("make-missing")
@_friendly
@_with_options(MISSING_OPTIONS)
def make_missing(
    ctx: typer.Context,
    out_dir: Annotated[Path | None, typer.Argument(help="a preprocessed folder (default: ./out if it holds one, else .)")] = None,
    progress: Progress = True,
    **opts,
) -> None:
    """Derive the missing-frame variant of a feature set: drop K steps per window, refill, recompute features.

    Example: mftraj make-missing out/ngsim --drop 5
    """
    from .pipeline.stages.make_missing import find_out_dir, run_make_missing, summary

    cfg = build_config(ctx, opts, MISSING_OPTIONS, MissingConfig)
    res = run_make_missing(find_out_dir(out_dir), cfg, progress=progress)
    typer.echo(summary(res.manifest))
    typer.echo(f"written: {res.folder} ({res.computed} chunks computed, {res.seconds:.1f} s); "
               f"train or evaluate it like any preprocessed folder")


ROBUSTNESS_OPTIONS = config_options(RobustnessConfig)
# --pattern and --seed: the drop choice of make-missing; --epochs: per model of --train-per-level (the
# base run's recorded training options otherwise)
ROBUSTNESS_MISSING = config_options(MissingConfig, only={"pattern", "seed"})
ROBUSTNESS_TRAIN = config_options(TrainConfig, only={"epochs"})


@app.command()
@_friendly
@_with_options(ROBUSTNESS_OPTIONS, ROBUSTNESS_MISSING, ROBUSTNESS_TRAIN, USE_OPTIONS)
def robustness(ctx: typer.Context, out_dir: OutDir, progress: Progress = True, **opts) -> None:
    """Score one model and the baselines across missing-frame levels: a table and a plot (paper Table 1).

    Example: mftraj robustness out/ngsim --run first --drops 0,3,5,8,10 --seeds 3
    """
    from .flows.robustness import level_configs, run_robustness

    use = build_config(ctx, opts, USE_OPTIONS, UseConfig)
    cfg = build_config(ctx, opts, ROBUSTNESS_OPTIONS, RobustnessConfig)
    drop = build_config(ctx, opts, ROBUSTNESS_MISSING, MissingConfig, {"drop": 0})  # checked as make-missing's
    # --train-per-level trains every level as the base run was trained (level_configs), --epochs aside
    train_cfg = build_config(ctx, opts, ROBUSTNESS_TRAIN, TrainConfig, to_dict(level_configs(out_dir, cfg.run)[1]))
    train_cfg = train_cfg if _given(ctx, "epochs") else None
    res = run_robustness(out_dir, cfg.run, cfg.drops, pattern=drop.pattern, seed=drop.seed, split=use.split,
                         checkpoint=use.checkpoint, train_per_level=cfg.train_per_level, train_cfg=train_cfg,
                         progress=progress, device=use.device, seeds=cfg.seeds)
    typer.echo((res.folder / "robustness.md").read_text())
    typer.echo(f"written: {res.folder}/robustness.json, robustness.md, robustness.png")


CHECK_OPTIONS = config_options(ParseConfig, only={"location", "rate_hz"})  # rate: the tracks table's t


@app.command()
@_friendly
@_with_options(CHECK_OPTIONS, DATASET_OPTIONS)
def check(ctx: typer.Context, dataset: Dataset, raw_dir: RawDir, **opts) -> None:
    """Validate a raw folder against the dataset's data manifest and print what is missing or wrong.

    Example: mftraj check ngsim raw/ngsim
    """
    from .pipeline.check import run_check

    base = PreprocessConfig(parse=build_config(ctx, opts, CHECK_OPTIONS, ParseConfig))
    cfg = with_dataset_options(ctx, opts, dataset, base).parse
    problems = run_check(dataset, raw_dir, cfg)
    for p in problems:
        typer.echo(p)
    if problems:
        raise typer.Exit(1)
    typer.echo(f"{raw_dir}: OK")


@app.command()
@_friendly
def verify(out_dir: OutDir) -> None:
    """Check a preprocessed folder: missing shards, missing or stale output files; list the skipped scenes.

    Example: mftraj verify out/ngsim
    """
    from .pipeline.stages.manifest import skipped_lines
    from .pipeline.stages.manifest import verify as run_verify

    problems = run_verify(out_dir)
    for p in problems:
        typer.echo(p)
    if problems:
        raise typer.Exit(1)
    for line in skipped_lines(out_dir):
        typer.echo(line)
    typer.echo(f"{out_dir}: complete")


SYNTH_OPTIONS = config_options(SynthOptions)


@app.command()
@_friendly
@_with_options(SYNTH_OPTIONS)
def synth(
    ctx: typer.Context,
    dataset: Dataset,
    out_dir: Annotated[Path, typer.Argument(help="folder to write raw files into")],
    **opts,
) -> None:
    """Generate a seeded highway microsimulation (IDM + MOBIL) in a dataset's exact raw layout.

    Example: mftraj synth ngsim raw/gen --recordings 1 --duration-s 60
    """
    from .pipeline.synth import run_synth

    o = build_config(ctx, opts, SYNTH_OPTIONS, SynthOptions)
    files = run_synth(dataset, out_dir, o.config(dataset), layout=o.layout)
    typer.echo(f"wrote {len(files)} files to {out_dir}")


# ---- chains of stages and looking at results ------------------------------------------------------


def _scores_table(metrics: dict) -> str:
    rows = [("MFTraj", metrics), ("linear", metrics["baseline_linear"]), ("constant velocity", metrics["baseline_cv"])]
    lines = ["predictor            minADE (m)  minFDE (m)  MR (%)  samples  scored"]
    lines += [f"{n:<20} {m['minADE']:>10.2f}  {m['minFDE']:>10.2f}  {100 * m['MR']:>6.1f}  {m['n_samples']:>7}  "
              f"{m['n_scored']:>6}" for n, m in rows]
    return "\n".join(lines)


RUN_EXECUTION = config_options(ExecutionConfig, only={"workers", "chunk_scenes"})
RUN_USE = config_options(UseConfig, only={"checkpoint", "device"})  # --split is the preprocessing's here


@app.command("run")
@_friendly
@_with_options(PREPROCESS_OPTIONS, DATASET_OPTIONS, MODEL_OPTIONS, TRAIN_OPTIONS, RUN_EXECUTION, RUN_USE)
def run_command(
    ctx: typer.Context,
    dataset: Dataset,
    raw_dir: RawDir,
    out_dir: NewOutDir,
    config: ConfigFile = None,
    run: Annotated[str, typer.Option(help="run name under OUT_DIR/runs/ (a finished run with the same options is reused)")] = "mftraj",
    progress: Progress = True,
    **opts,
) -> None:
    """Raw data -> preprocess -> train -> evaluate in one command, every stage cached (same options as each stage).

    Example: mftraj run ngsim raw/ngsim out/ngsim --run first --epochs 10
    """
    from .flows.run import run_chain

    use = build_config(ctx, opts, RUN_USE, UseConfig)
    ex = build_config(ctx, opts, RUN_EXECUTION, ExecutionConfig)
    rec = _recorded(config, "preprocess", "model", "train")
    pcfg = with_dataset_options(ctx, opts, dataset,
                                build_config(ctx, opts, PREPROCESS_OPTIONS, PreprocessConfig, rec["preprocess"]))
    model_cfg = build_config(ctx, opts, MODEL_OPTIONS, ModelConfig, rec["model"])
    cfg = build_config(ctx, opts, TRAIN_OPTIONS, TrainConfig, rec["train"])
    res = run_chain(dataset, raw_dir, out_dir, pcfg, model_cfg, cfg, run=run, checkpoint=use.checkpoint,
                    workers=ex.workers, chunk_scenes=ex.chunk_scenes, progress=progress, device=use.device)
    t = res.train
    typer.echo(f"run {run}: {'reused, ' if t.reused else ''}{len(t.epochs)} epochs, best val minFDE "
               f"{t.best['val_minFDE']:.3f} (epoch {t.best['epoch']})")
    typer.echo(f"{res.metrics['dataset']}, {res.metrics['split']} split, {use.checkpoint} checkpoint:")
    typer.echo(_scores_table(res.metrics))
    typer.echo(f"written: {res.eval_folder}/metrics.json, metrics.md, horizon.png")


@app.command()
@_friendly
@_with_options(DEVICE_OPTION)
def demo(
    ctx: typer.Context,
    folder: Annotated[Path, typer.Argument(help="working folder (raw sample, outputs)")] = Path("mftraj-demo"),
    epochs: Annotated[int, typer.Option(help="training epochs")] = 2,
    max_minutes: Annotated[float, typer.Option(help="training time budget (min)")] = 3.0,
    progress: Progress = True,
    **opts,
) -> None:
    """Generate a small NGSIM-like sample and run the whole chain on it: metrics side by side, plots.

    Example: mftraj demo mftraj-demo
    """
    from .flows.run import run_demo

    use = build_config(ctx, opts, DEVICE_OPTION, UseConfig)
    res = run_demo(folder, epochs=epochs, max_minutes=max_minutes, progress=progress, device=use.device)
    m = res.chain.metrics
    typer.echo(f"demo: {m['dataset']} (generated), {m['split']} split, {len(res.chain.train.epochs)} epochs "
               f"in {res.minutes:.1f} min")
    typer.echo(_scores_table(m))
    b = m["vs_linear_minFDE"]
    typer.echo(f"MFTraj's minFDE edge over the linear fit: {b['mean']:+.2f} m, paired bootstrap 95 % interval "
               f"[{b['ci95'][0]:+.2f}, {b['ci95'][1]:+.2f}] m")
    typer.echo(f"metrics: {res.chain.eval_folder}/metrics.md; plots: {res.plots}/contact.png "
               f"(and one PNG per sample); report: {res.report}")


PLOT_OPTIONS = config_options(PlotConfig)


@app.command()
@_friendly
@_with_options(PLOT_OPTIONS, USE_OPTIONS)
def plot(ctx: typer.Context, out_dir: OutDir, **opts) -> None:
    """Pictures of predictions: target red, neighbours blue, ground truth, MFTraj and constant velocity, graph at t.

    Example: mftraj plot out/ngsim --run first --select worst
    """
    from .model.plot import run_plot

    use = build_config(ctx, opts, USE_OPTIONS, UseConfig)
    cfg = build_config(ctx, opts, PLOT_OPTIONS, PlotConfig)
    res = run_plot(out_dir, cfg.run, use.checkpoint, ids=list(cfg.samples) if cfg.samples else None, select=cfg.select,
                   n=cfg.n, split=use.split, device=use.device)
    typer.echo(f"samples {', '.join(map(str, res.samples))}: {len(res.files) - 1} figures and {res.folder}/contact.png")


PREDICT_OPTIONS = config_options(PredictConfig)


@app.command()
@_friendly
@_with_options(PREDICT_OPTIONS, DEVICE_OPTION)
def predict(
    ctx: typer.Context,
    checkpoint: Annotated[Path, typer.Argument(help="a checkpoint file (OUT_DIR/runs/NAME/best.pt)")],
    raw: Annotated[Path, typer.Argument(help="a raw file or a folder of raw files of unseen scenes")],
    progress: Progress = True,
    **opts,
) -> None:
    """Apply a trained model to raw scenes: same parsing, imputation and features; one row per target and step.

    Example: mftraj predict out/av2/runs/first/best.pt raw/av2/test --dataset av2 -o predictions.parquet
    """
    use = build_config(ctx, opts, DEVICE_OPTION, UseConfig)
    cfg = build_config(ctx, opts, PREDICT_OPTIONS, PredictConfig)
    res = api.predict(checkpoint, raw, cfg, device=use.device, progress=progress)
    typer.echo(f"{res.targets} targets, {res.modes} trajectories of {res.steps} future steps each (mode 0 the most "
               f"probable): {res.rows} rows in {res.path}")


ABLATE_OPTIONS = config_options(AblateConfig)
ABLATE_TRAIN = config_options(TrainConfig, only={"epochs", "max_minutes", "batch_size", "lr", "seed"})


@app.command()
@_friendly
@_with_options(ABLATE_OPTIONS, ABLATE_TRAIN, USE_OPTIONS)
def ablate(ctx: typer.Context, out_dir: OutDir, progress: Progress = True, **opts) -> None:
    """Train and evaluate models A-F of the paper's Table 4 with one budget (and N seeds); write the table.

    Example: mftraj ablate out/ngsim --epochs 5 --seeds 3
    """
    from .flows.run import run_ablation

    use = build_config(ctx, opts, USE_OPTIONS, UseConfig)
    abl = build_config(ctx, opts, ABLATE_OPTIONS, AblateConfig)
    cfg = build_config(ctx, opts, ABLATE_TRAIN, TrainConfig)
    res = run_ablation(out_dir, cfg, abl.variants, split=use.split, checkpoint=use.checkpoint, progress=progress,
                       device=use.device, seeds=abl.seeds)
    typer.echo((res.folder / "ablation.md").read_text())
    typer.echo(f"written: {res.folder}/ablation.json, ablation.md")


@app.command()
@_friendly
def report(out_dir: OutDir) -> None:
    """Collect every evaluation, robustness table, ablation and figure of a folder into OUT_DIR/report.md.

    Example: mftraj report out/ngsim
    """
    from .flows.report import write_report

    typer.echo(f"written: {write_report(out_dir)}")


@app.command()
@_friendly
def info(out_dir: OutDir) -> None:
    """What is cached in a folder: stages, options, sizes, samples per split, data variants, missing-frame sets, runs.

    Example: mftraj info out/ngsim
    """
    from .flows.report import folder_info, format_info, next_command

    found = folder_info(out_dir)
    typer.echo(format_info(found))
    typer.echo("\n" + next_command(found))


@app.command()
@_friendly
def clean(
    out_dir: OutDir,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="list what would be removed, remove nothing")] = False,
) -> None:
    """Remove the data variants of a folder that no run uses (the current one is kept); --dry-run lists them.

    Example: mftraj clean out/ngsim --dry-run
    """
    from .flows.variants import clean_folder

    res = clean_folder(out_dir, dry_run=dry_run)
    for v in res.variants:
        typer.echo(f"{'would remove' if dry_run else 'removed'} variant {v['key'][:10]} "
                   f"({'; '.join(v['options']) or 'the current options, other raw files'}): {v['own'] / 1e6:,.1f} MB")
    typer.echo(f"{out_dir}: {len(res.variants)} unused variants, {res.freed / 1e6:,.1f} MB "
               + ("would be freed (--dry-run)" if dry_run else "freed"))


def main() -> None:
    app()


if __name__ == "__main__":
    main()
