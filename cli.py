"""The ``mftraj`` command: thin Typer wrappers over library functions that tests call directly.

Each command builds the stage configs from its options, calls one ``run_*`` function and prints
a short summary. Bad input is reported as one line ``error: ...`` and exit status 2.
"""

from __future__ import annotations

import os

# LAPACK's own threads fight numba's for the cores (the feature kernels call eigvalsh per frame):
# one BLAS thread per process, set before numpy loads. An explicit user setting wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import dataclasses
import functools
import inspect
import logging
from pathlib import Path
from typing import Annotated

import typer

from .config import (
    FeaturesConfig,
    ImputeConfig,
    ModelConfig,
    ParseConfig,
    PreprocessConfig,
    SamplesConfig,
    TrainConfig,
)

app = typer.Typer(
    help="MFTraj: map-free, behavior-driven trajectory prediction. Raw data -> cached features -> model.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

Dataset = Annotated[str, typer.Argument(help="ngsim, highd or argoverse1")]


def _friendly(fn):
    """Turn expected errors (bad input, bad options) into one line and exit status 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
        try:
            return fn(*args, **kwargs)
        except (ValueError, FileNotFoundError, NotADirectoryError) as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2) from None

    return wrapper


PREPROCESS_CONFIG_ARGS = ("dataset", "location", "rate_hz", "merge_lanes_from", "max_gap_s", "radius_m", "weighting",
                          "d_min_m", "katz_alpha_rel", "degree", "closeness", "eigenvector", "power", "power_terms",
                          "windows", "history_s", "future_s", "full_future", "split", "split_counts", "neighbours",
                          "neighbour_radius_m", "max_neighbours", "train_targets", "heading_steps")


def _preprocess_config(dataset, location, rate_hz, merge_lanes_from, max_gap_s, radius_m, weighting, d_min_m,
                       katz_alpha_rel, degree, closeness, eigenvector, power, power_terms, windows, history_s,
                       future_s, full_future, split, split_counts, neighbours, neighbour_radius_m, max_neighbours,
                       train_targets, heading_steps) -> PreprocessConfig:
    """The stage configs of ``mftraj preprocess``'s options (shared with ``mftraj run``)."""
    from .pipeline.adapters import canonical_name

    parse = ParseConfig(
        rate_hz=rate_hz,
        ngsim_locations=tuple(location) if location else ParseConfig.ngsim_locations,
        ngsim_merge_lanes_from=merge_lanes_from,
    )
    features = FeaturesConfig(
        radius_m=radius_m, weighting=weighting, d_min_m=d_min_m, katz_alpha_rel=katz_alpha_rel, degree=degree,
        closeness=closeness, eigenvector=eigenvector, power=power, power_terms=power_terms,
    )
    if windows not in ("protocol", "paper"):
        raise ValueError(f"--windows must be protocol or paper, got {windows!r}")
    paper = windows == "paper" and canonical_name(dataset) != "argoverse1"
    try:
        counts = tuple(int(v) for v in split_counts.split(","))
        assert len(counts) == 2
    except (ValueError, AssertionError):
        raise ValueError(f"--split-counts must be N_TRAIN,N_VAL, got {split_counts!r}") from None
    samples = SamplesConfig(
        history_s=history_s if history_s is not None else (2.0 if paper else None),
        future_s=future_s if future_s is not None else (4.0 if paper else None),
        full_future=full_future, split=split, split_counts=counts, neighbours=neighbours,
        radius_m=neighbour_radius_m, max_neighbours=max_neighbours, train_targets=train_targets,
        heading_steps=heading_steps,
    )
    return PreprocessConfig(parse=parse, impute=ImputeConfig(max_gap_s=max_gap_s), features=features, samples=samples)


@app.command()
@_friendly
def preprocess(
    dataset: Dataset,
    raw_dir: Annotated[Path, typer.Argument(help="folder of raw files")],
    out_dir: Annotated[Path, typer.Argument(help="output folder (created; reused as a cache)")],
    workers: Annotated[int | None, typer.Option(help="processes working at once (default: all cores)")] = None,
    shard: Annotated[str, typer.Option(help="I/N: process only the I-th of N parts of the scenes")] = "0/1",
    location: Annotated[list[str] | None, typer.Option(help="NGSIM CSV: Location to keep (repeatable) (default: us-101, i-80)")] = None,
    rate_hz: Annotated[float | None, typer.Option(help="canonical rate (default: 5 highway, 10 Argoverse)")] = None,
    merge_lanes_from: Annotated[int, typer.Option(help="US-101: merge Lane_ID >= this (0 = off)")] = ParseConfig.ngsim_merge_lanes_from,
    max_gap_s: Annotated[float, typer.Option(help="longest gap bridged by linear imputation (s); longer gaps split the track")] = ImputeConfig.max_gap_s,
    radius_m: Annotated[float, typer.Option(help="graph edge where agents are at most this far apart (m)")] = FeaturesConfig.radius_m,
    weighting: Annotated[str, typer.Option(help="edge weight: distance (the paper's), inverse or binary")] = FeaturesConfig.weighting,
    d_min_m: Annotated[float, typer.Option(help="distances below this count as this (m)")] = FeaturesConfig.d_min_m,
    katz_alpha_rel: Annotated[float, typer.Option(help="Katz alpha as a fraction of 1/lambda_max")] = FeaturesConfig.katz_alpha_rel,
    degree: Annotated[str, typer.Option(help="textbook (|N_i|) or paper (cumulative over time)")] = FeaturesConfig.degree,
    closeness: Annotated[str, typer.Option(help="textbook (shortest paths) or paper (direct neighbours)")] = FeaturesConfig.closeness,
    eigenvector: Annotated[str, typer.Option(help="textbook (Perron vector) or paper (sum of distances / lambda)")] = FeaturesConfig.eigenvector,
    power: Annotated[str, typer.Option(help="textbook (normalised subgraph centrality) or paper (truncated series)")] = FeaturesConfig.power,
    power_terms: Annotated[int, typer.Option(help="terms of the paper's power series")] = FeaturesConfig.power_terms,
    windows: Annotated[str, typer.Option(help="protocol (3 s / 5 s highway, 2 s / 3 s Argoverse) or paper (2 s / 4 s highway)")] = "protocol",
    history_s: Annotated[float | None, typer.Option(help="history window including t (s) (default: by --windows)")] = None,
    future_s: Annotated[float | None, typer.Option(help="future window (s) (default: by --windows)")] = None,
    full_future: Annotated[bool, typer.Option(help="highway: keep only samples with a fully observed future")] = False,
    split: Annotated[str | None, typer.Option(help="vehicle-id (CS-LSTM) or stdan for highway; folder or ordered for Argoverse")] = None,
    split_counts: Annotated[str, typer.Option(help="--split ordered: N_TRAIN,N_VAL scenes in sorted order")] = "1000,200",
    neighbours: Annotated[str | None, typer.Option(help="grid (CS-LSTM 13x3, highway default) or radius (Argoverse default)")] = None,
    neighbour_radius_m: Annotated[float, typer.Option(help="radius of --neighbours radius (m)")] = SamplesConfig.radius_m,
    max_neighbours: Annotated[int, typer.Option(help="neighbours kept per sample, nearest first")] = SamplesConfig.max_neighbours,
    train_targets: Annotated[str, typer.Option(help="Argoverse training scenes: agent, or moving (also every other complete, moving actor)")] = SamplesConfig.train_targets,
    heading_steps: Annotated[int, typer.Option(help="Argoverse: the target frame's heading is the direction from step t - N to t (1: HiVT's)")] = SamplesConfig.heading_steps,
    chunk_scenes: Annotated[int | None, typer.Option(help="scenes per output file (default: 1 highway, 256 Argoverse)")] = None,
    progress: Annotated[bool, typer.Option(help="show progress bars")] = True,
    executor: Annotated[str, typer.Option(help='local (processes here) or ray (one Ray task per chunk; needs the ray extra of mftraj)')] = "local",
    address: Annotated[str | None, typer.Option(help="--executor ray: the cluster's address (default: RAY_ADDRESS, else a cluster on this machine, else a new local one)")] = None,
) -> None:
    """Raw dataset -> canonical tracks -> imputed -> behavior features -> sample index (cached, resumable)."""
    from .pipeline.stages.preprocess import parse_shard, run_preprocess

    cfg = _preprocess_config(**{k: v for k, v in locals().items() if k in PREPROCESS_CONFIG_ARGS})
    res = run_preprocess(dataset, raw_dir, out_dir, cfg, workers=workers, shard=parse_shard(shard),
                         chunk_scenes=chunk_scenes, progress=progress, executor=executor, address=address)
    rows = sum(c["rows"] for c in res["chunks"])
    scenes = sum(len(c["scenes"]) for c in res["chunks"])
    done = ", ".join(f"{st} {n}" for st, n in res["computed"].items())
    typer.echo(f"{scenes} scenes, {rows} track rows in {out_dir} (chunks computed: {done})")
    if res["manifest"] is None:
        typer.echo(f"shard {shard} done; {out_dir}/manifest.json appears when every shard has finished")


TRAIN_CONFIG_ARGS = ("epochs", "batch_size", "lr", "lr_final", "schedule", "lr_drop_at", "seed", "max_minutes",
                     "weight_decay", "mirror", "ablation", "modes")


def _train_configs(epochs, batch_size, lr, lr_final, schedule, lr_drop_at, seed, max_minutes, weight_decay, mirror,
                   ablation, modes) -> tuple[ModelConfig, TrainConfig]:
    """The model and training configs of ``mftraj train``'s options (shared with ``run`` and ``ablate``)."""
    return ModelConfig(ablation=ablation, n_modes=modes), TrainConfig(
        epochs=epochs, batch_size=batch_size, lr=lr, lr_final=lr_final, schedule=schedule, lr_drop_at=lr_drop_at,
        seed=seed, max_minutes=max_minutes, weight_decay=weight_decay, mirror=mirror)


@app.command()
@_friendly
def train(
    out_dir: Annotated[Path, typer.Argument(help="a preprocessed output folder")],
    run: Annotated[str | None, typer.Option("--run", "--run-name", help="run name under OUT_DIR/runs/ (default: a timestamp); under torchrun write --run-name (torchrun takes --run for its own --run-path)")] = None,
    epochs: Annotated[int, typer.Option(help="passes over the training split")] = TrainConfig.epochs,
    batch_size: Annotated[int, typer.Option(help="samples per step (per process under torchrun)")] = TrainConfig.batch_size,
    lr: Annotated[float, typer.Option(help="first learning rate")] = TrainConfig.lr,
    lr_final: Annotated[float, typer.Option(help="second learning rate")] = TrainConfig.lr_final,
    schedule: Annotated[str, typer.Option(help="step (lr, then lr-final after lr-drop-at of the epochs) or constant")] = TrainConfig.schedule,
    lr_drop_at: Annotated[float, typer.Option(help="fraction of the epochs after which lr-final applies")] = TrainConfig.lr_drop_at,
    seed: Annotated[int, typer.Option(help="random seed")] = TrainConfig.seed,
    max_minutes: Annotated[float, typer.Option(help="stop after the epoch that crosses this wall time (0 = no limit)")] = 0.0,
    weight_decay: Annotated[float, typer.Option(help="Adam's L2 penalty")] = TrainConfig.weight_decay,
    mirror: Annotated[bool, typer.Option(help="augment: reflect a random half of each batch across the target's heading (y -> -y)")] = TrainConfig.mirror,
    ablation: Annotated[str, typer.Option(help="paper Table 4: A no behavior, B absolute positions, C no GCN/Linformer, D no Linformer, E standard GCN, F full")] = "F",
    modes: Annotated[int, typer.Option(help="predicted trajectories K")] = 1,
    resume: Annotated[bool, typer.Option(help="continue the run from its last checkpoint")] = False,
    device: Annotated[str, typer.Option(help="auto (GPU if there is one), cpu or cuda")] = "auto",
    print_model: Annotated[bool, typer.Option(help="print the parameter count per module and exit")] = False,
    progress: Annotated[bool, typer.Option(help="show progress bars")] = True,
) -> None:
    """Train MFTraj on a preprocessed folder (plain PyTorch; torchrun for several GPUs/processes)."""
    from .model.train import describe_model, run_train

    model_cfg, cfg = _train_configs(**{k: v for k, v in locals().items() if k in TRAIN_CONFIG_ARGS})
    if print_model:
        from .model.reader import ShardReader

        proto = ShardReader(out_dir).protocol
        typer.echo(describe_model(dataclasses.replace(model_cfg, future_steps=proto.future, history_steps=proto.history)))
        return
    res = run_train(out_dir, model_cfg, cfg, run=run, resume=resume, device=device, progress=progress)
    if res["epochs"]:
        last = res["epochs"][-1]
        typer.echo(f"run {res['run']}: {len(res['epochs'])} epochs, last train loss {last['train_loss']:.3f}, "
                   f"best val minFDE {res['best']['val_minFDE']:.3f} (epoch {res['best']['epoch']}) in {res['folder']}")


@app.command()
@_friendly
def evaluate(
    out_dir: Annotated[Path, typer.Argument(help="a preprocessed output folder")],
    run: Annotated[str | None, typer.Option(help="score this trained run beside the baselines")] = None,
    checkpoint: Annotated[str, typer.Option(help="--run: best (lowest val minFDE) or last")] = "best",
    baseline: Annotated[str | None, typer.Option(help="score only this baseline: cv or linear (default: both)")] = None,
    split: Annotated[str | None, typer.Option(help="train, val or test (default: test, or val when test has no futures)")] = None,
    name: Annotated[str | None, typer.Option(help="report folder under OUT_DIR/eval/ (default: baselines or the baseline)")] = None,
    hide: Annotated[list[str] | None, typer.Option(help="--run, diagnosis: score without neighbours or with the behavior features at their mean (repeatable)")] = None,
    progress: Annotated[bool, typer.Option(help="show progress bars")] = True,
) -> None:
    """Score predictors with the paper's metrics (RMSE by second, minADE/minFDE/MR), baselines side by side."""
    from .model.evaluate import run_evaluate

    if baseline not in (None, "cv", "linear"):
        raise ValueError(f"--baseline must be cv or linear, got {baseline!r}")
    baselines = (baseline,) if baseline else ("cv", "linear")
    if hide and not run:
        raise ValueError("--hide needs --run")
    if run:
        from .flows.run import eval_name, evaluate_run

        if baseline:
            raise ValueError("--run and --baseline: give one of them")
        if checkpoint not in ("best", "last"):
            raise ValueError(f"--checkpoint must be best or last, got {checkpoint!r}")
        res = evaluate_run(out_dir, run, checkpoint, split=split, hide=tuple(hide or ()), name=name, progress=progress)
        name = name or eval_name(run, checkpoint, tuple(hide or ()))
    else:
        name = name or (f"baseline-{baseline}" if baseline else "baselines")
        res = run_evaluate(out_dir, None, split=split, name=name, baselines=baselines, progress=progress)
    folder = out_dir / "eval" / name
    typer.echo((folder / "metrics.md").read_text())
    typer.echo(f"written: {folder}/metrics.json, metrics.md, horizon.png ({res['split']} split)")


def _ints(text: str, option: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise ValueError(f"{option} takes comma-separated integers, got {text!r}") from None


@app.command("make-missing")
@_friendly
def make_missing(
    out_dir: Annotated[Path | None, typer.Argument(help="a preprocessed folder (default: ./out if it holds one, else .)")] = None,
    drop: Annotated[int, typer.Option(help="K: observed steps removed from every agent in every sample's window")] = ...,
    seed: Annotated[int, typer.Option(help="seed of the drop choice")] = 0,
    pattern: Annotated[str, typer.Option(help="random (K steps anywhere) or burst (one contiguous run of K)")] = "random",
    splits: Annotated[str, typer.Option(help="comma-separated splits whose samples to derive")] = "train,val,test",
    progress: Annotated[bool, typer.Option(help="show progress bars")] = True,
) -> None:
    """Derive the missing-frame variant of a feature set: drop K steps per window, refill, recompute features."""
    from .config import MissingConfig
    from .pipeline.stages.make_missing import find_out_dir, run_make_missing, summary

    cfg = MissingConfig(drop=drop, pattern=pattern, seed=seed, splits=tuple(s.strip() for s in splits.split(",") if s.strip()))
    res = run_make_missing(find_out_dir(out_dir), cfg, progress=progress)
    typer.echo(summary(res["manifest"]))
    typer.echo(f"written: {res['folder']} ({res['computed']} chunks computed, {res['seconds']:.1f} s); "
               f"train or evaluate it like any preprocessed folder")


@app.command()
@_friendly
def robustness(
    out_dir: Annotated[Path, typer.Argument(help="a preprocessed folder")],
    run: Annotated[str, typer.Option(help="the trained run to score (OUT_DIR/runs/RUN)")] = ...,
    drops: Annotated[str, typer.Option(help="comma-separated K values (0 = the preprocessed set)")] = "0,3,5,8,10",
    pattern: Annotated[str, typer.Option(help="random or burst")] = "random",
    seed: Annotated[int, typer.Option(help="seed of the drop choice")] = 0,
    split: Annotated[str | None, typer.Option(help="train, val or test (default: test, or val when test has no futures)")] = None,
    checkpoint: Annotated[str, typer.Option(help="best or last")] = "best",
    train_per_level: Annotated[bool, typer.Option(help="train one model per level (named RUN inside each level's folder) instead of scoring one")] = False,
    epochs: Annotated[int, typer.Option(help="--train-per-level: epochs per model")] = TrainConfig.epochs,
    progress: Annotated[bool, typer.Option(help="show progress bars")] = True,
) -> None:
    """Score one model and the baselines across missing-frame levels: a table and a plot (paper Table 1)."""
    from .flows.robustness import run_robustness

    if checkpoint not in ("best", "last"):
        raise ValueError(f"--checkpoint must be best or last, got {checkpoint!r}")
    res = run_robustness(out_dir, run, _ints(drops, "--drops"), pattern=pattern, seed=seed, split=split,
                         checkpoint=checkpoint, train_per_level=train_per_level,
                         train_cfg=TrainConfig(epochs=epochs), progress=progress)
    typer.echo((res["folder"] / "robustness.md").read_text())
    typer.echo(f"written: {res['folder']}/robustness.json, robustness.md, robustness.png")


@app.command()
@_friendly
def check(
    dataset: Dataset,
    raw_dir: Annotated[Path, typer.Argument(help="folder of raw files")],
    location: Annotated[list[str] | None, typer.Option(help="NGSIM CSV: Location to keep (repeatable) (default: us-101, i-80)")] = None,
) -> None:
    """Validate a raw folder against the dataset's data manifest and print what is missing or wrong."""
    from .pipeline.adapters import canonical_name
    from .pipeline.check import run_check

    cfg = ParseConfig(dataset=canonical_name(dataset),
                      ngsim_locations=tuple(location) if location else ParseConfig.ngsim_locations)
    problems = run_check(dataset, raw_dir, cfg)
    for p in problems:
        typer.echo(p)
    if problems:
        raise typer.Exit(1)
    typer.echo(f"{raw_dir}: OK")


@app.command()
@_friendly
def verify(out_dir: Annotated[Path, typer.Argument(help="a preprocessed output folder")]) -> None:
    """Check a preprocessed folder: missing shards, missing or stale output files."""
    from .pipeline.stages.manifest import verify as run_verify

    problems = run_verify(out_dir)
    for p in problems:
        typer.echo(p)
    if problems:
        raise typer.Exit(1)
    typer.echo(f"{out_dir}: complete")


@app.command()
@_friendly
def synth(
    dataset: Annotated[str, typer.Argument(help="ngsim, highd or argoverse")],
    out_dir: Annotated[Path, typer.Argument(help="folder to write raw files into")],
    preset: Annotated[str, typer.Option(help="small or full (full NGSIM scale)")] = "small",
    seed: Annotated[int, typer.Option(help="random seed")] = 0,
    recordings: Annotated[int | None, typer.Option(help="recordings to write (default: the preset's)")] = None,
    duration_s: Annotated[float | None, typer.Option(help="length of each recording (s) (default: the preset's)")] = None,
    scenarios: Annotated[int | None, typer.Option(help="Argoverse: scenarios to write (default: the preset's)")] = None,
    layout: Annotated[str, typer.Option(help="NGSIM: txt (original files) or csv (data.transportation.gov export)")] = "txt",
) -> None:
    """Generate a seeded highway microsimulation (IDM + MOBIL) in a dataset's exact raw layout."""
    import dataclasses

    from .pipeline.synth.highway import PRESETS, run_synth

    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    changes = {"seed": seed}
    for name, value in (("n_recordings", recordings), ("duration_s", duration_s), ("n_scenarios", scenarios)):
        if value is not None:
            changes[name] = value
    cfg = dataclasses.replace(PRESETS[preset], **changes)
    files = run_synth(dataset, out_dir, cfg, layout=layout)
    typer.echo(f"wrote {len(files)} files to {out_dir}")

# ---- chains of stages and looking at results ------------------------------------------------------


def _options(fn, skip: set[str]) -> list[inspect.Parameter]:
    """A command's parameters (keyword-only), for commands that chain several stages."""
    return [p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for n, p in inspect.signature(fn, eval_str=True).parameters.items()
            if n not in skip]


def _scores_table(metrics: dict) -> str:
    rows = [("MFTraj", metrics), ("linear", metrics["baseline_linear"]), ("constant velocity", metrics["baseline_cv"])]
    lines = ["predictor            minADE (m)  minFDE (m)  MR (%)  samples"]
    lines += [f"{n:<20} {m['minADE']:>10.2f}  {m['minFDE']:>10.2f}  {100 * m['MR']:>6.1f}  {m['n_samples']:>7}"
              for n, m in rows]
    return "\n".join(lines)


def run(**opts) -> None:
    """Raw data -> preprocess -> train -> evaluate in one command, every stage cached (same options as each stage)."""
    from .flows.run import run_chain

    pcfg = _preprocess_config(**{k: opts[k] for k in PREPROCESS_CONFIG_ARGS})
    model_cfg, cfg = _train_configs(**{k: opts[k] for k in TRAIN_CONFIG_ARGS})
    res = run_chain(opts["dataset"], opts["raw_dir"], opts["out_dir"], pcfg, model_cfg, cfg, run=opts["run"],
                    checkpoint=opts["checkpoint"], workers=opts["workers"], chunk_scenes=opts["chunk_scenes"],
                    progress=opts["progress"])
    t = res["train"]
    typer.echo(f"run {opts['run']}: {'reused, ' if t['reused'] else ''}{len(t['epochs'])} epochs, best val minFDE "
               f"{t['best']['val_minFDE']:.3f} (epoch {t['best']['epoch']})")
    typer.echo(f"{res['metrics']['dataset']}, {res['metrics']['split']} split, {opts['checkpoint']} checkpoint:")
    typer.echo(_scores_table(res["metrics"]))
    typer.echo(f"written: {res['eval_folder']}/metrics.json, metrics.md, horizon.png")


_run_params = (_options(preprocess, {"shard", "progress", "executor", "address"})
               + _options(train, {"out_dir", "run", "resume", "device", "print_model", "progress"})
               + [inspect.Parameter("run", inspect.Parameter.KEYWORD_ONLY, default="mftraj",
                                    annotation=Annotated[str, typer.Option(help="run name under OUT_DIR/runs/ (a finished run with the same options is reused)")]),
                  inspect.Parameter("checkpoint", inspect.Parameter.KEYWORD_ONLY, default="best",
                                    annotation=Annotated[str, typer.Option(help="checkpoint to score: best (val minFDE) or last")]),
                  inspect.Parameter("progress", inspect.Parameter.KEYWORD_ONLY, default=True,
                                    annotation=Annotated[bool, typer.Option(help="show progress bars")])])
run.__signature__ = inspect.Signature(_run_params)
run.__annotations__ = {p.name: p.annotation for p in _run_params}
app.command("run")(_friendly(run))


@app.command()
@_friendly
def demo(
    folder: Annotated[Path, typer.Argument(help="working folder (raw sample, outputs)")] = Path("mftraj-demo"),
    epochs: Annotated[int, typer.Option(help="training epochs")] = 8,
    max_minutes: Annotated[float, typer.Option(help="training time budget (min)")] = 5.0,
    progress: Annotated[bool, typer.Option(help="show progress bars")] = True,
) -> None:
    """Generate a small NGSIM-like sample and run the whole chain on it: metrics side by side, plots."""
    from .flows.run import run_demo

    res = run_demo(folder, epochs=epochs, max_minutes=max_minutes, progress=progress)
    m = res["metrics"]
    typer.echo(f"demo: {m['dataset']} (generated), {m['split']} split, {len(res['train']['epochs'])} epochs "
               f"in {res['train_minutes']:.1f} min")
    typer.echo(_scores_table(m))
    typer.echo(f"metrics: {res['eval_folder']}/metrics.md; plots: {res['plots']}/contact.png "
               f"(and one PNG per sample); report: {res['report']}")


@app.command()
@_friendly
def plot(
    out_dir: Annotated[Path, typer.Argument(help="a preprocessed folder")],
    run: Annotated[str, typer.Option(help="the trained run (OUT_DIR/runs/RUN)")] = ...,
    samples: Annotated[str | None, typer.Option(help="comma-separated sample indices (instead of --select)")] = None,
    select: Annotated[str, typer.Option(help="worst or best by the model's FDE, or lane-change")] = "worst",
    n: Annotated[int, typer.Option(help="--select: how many samples")] = 8,
    split: Annotated[str | None, typer.Option(help="split to choose from (default: test, or val when test has no futures)")] = None,
    checkpoint: Annotated[str, typer.Option(help="best or last")] = "best",
) -> None:
    """Pictures of predictions: target red, neighbours blue, ground truth, MFTraj and constant velocity, graph at t."""
    from .model.plot import run_plot

    res = run_plot(out_dir, run, checkpoint, ids=list(_ints(samples, "--samples")) if samples else None,
                   select=select, n=n, split=split)
    typer.echo(f"samples {', '.join(map(str, res['samples']))}: {len(res['files']) - 1} figures and "
               f"{res['folder']}/contact.png")


@app.command()
@_friendly
def predict(
    checkpoint: Annotated[Path, typer.Argument(help="a checkpoint file (OUT_DIR/runs/NAME/best.pt)")],
    raw: Annotated[Path, typer.Argument(help="a raw file or a folder of raw files of unseen scenes")],
    dataset: Annotated[str | None, typer.Option(help="the raw files' dataset (default: the checkpoint's)")] = None,
    output: Annotated[Path, typer.Option("--output", "-o", help="predictions table (Parquet)")] = Path("predictions.parquet"),
    work_dir: Annotated[Path | None, typer.Option(help="keep the preprocessed scenes here (default: a temporary folder)")] = None,
    progress: Annotated[bool, typer.Option(help="show progress bars")] = True,
) -> None:
    """Apply a trained model to raw scenes: same parsing, imputation and features; one row per target and step."""
    from .flows.predict import run_predict

    table = run_predict(checkpoint, raw, output, dataset=dataset, work_dir=work_dir, progress=progress)
    n = table.select("scene", "agent", "t_frame").n_unique()
    typer.echo(f"{n} targets, {table['step'].max()} future steps each: {table.height} rows in {output}")


@app.command()
@_friendly
def ablate(
    out_dir: Annotated[Path, typer.Argument(help="a preprocessed folder")],
    variants: Annotated[str, typer.Option(help="comma-separated models of paper Table 4")] = "A,B,C,D,E,F",
    epochs: Annotated[int, typer.Option(help="epochs per model")] = TrainConfig.epochs,
    max_minutes: Annotated[float, typer.Option(help="time budget per model (min; 0 = none)")] = 0.0,
    batch_size: Annotated[int, typer.Option(help="samples per step")] = TrainConfig.batch_size,
    lr: Annotated[float, typer.Option(help="first learning rate")] = TrainConfig.lr,
    seed: Annotated[int, typer.Option(help="the same seed for every model")] = TrainConfig.seed,
    split: Annotated[str | None, typer.Option(help="split to score (default: test, or val when test has no futures)")] = None,
    checkpoint: Annotated[str, typer.Option(help="best or last")] = "best",
    progress: Annotated[bool, typer.Option(help="show progress bars")] = True,
) -> None:
    """Train and evaluate models A-F of the paper's Table 4 with one seed and budget; write the table."""
    from .config import ABLATIONS
    from .flows.run import run_ablation

    chosen = tuple(v.strip().upper() for v in variants.split(",") if v.strip())
    bad = [v for v in chosen if v not in ABLATIONS]
    if bad or not chosen:
        raise ValueError(f"--variants takes {', '.join(ABLATIONS)}, got {variants!r}")
    cfg = TrainConfig(epochs=epochs, max_minutes=max_minutes, batch_size=batch_size, lr=lr, seed=seed)
    res = run_ablation(out_dir, cfg, chosen, split=split, checkpoint=checkpoint, progress=progress)
    typer.echo((res["folder"] / "ablation.md").read_text())
    typer.echo(f"written: {res['folder']}/ablation.json, ablation.md")


@app.command()
@_friendly
def report(out_dir: Annotated[Path, typer.Argument(help="a preprocessed folder")]) -> None:
    """Collect every evaluation, robustness table, ablation and figure of a folder into OUT_DIR/report.md."""
    from .flows.report import write_report

    typer.echo(f"written: {write_report(out_dir)}")


@app.command()
@_friendly
def info(out_dir: Annotated[Path, typer.Argument(help="a preprocessed folder")]) -> None:
    """What is cached in a folder: stages, options, sizes, samples per split, missing-frame sets, runs."""
    from .flows.report import folder_info, format_info

    typer.echo(format_info(folder_info(out_dir)))


def main() -> None:
    app()


if __name__ == "__main__":
    main()
