"""Chains of stages: raw data -> preprocess -> train -> evaluate (``mftraj run``, ``demo``, ``ablate``).

Each chain only calls the stages' own functions, so every stage keeps its cache: a second
``run`` with the same options preprocesses nothing, reuses a finished training run (or resumes an
interrupted one) and only re-scores. A run is reused only when its data and every option are those
asked for now; a changed preprocessing option (new features) or model option stops with a line
saying what differs.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..config import (ABLATIONS, ConfigError, EvaluateConfig, ModelConfig, PreprocessConfig, TrainConfig, UseConfig,
                      from_dict, key_form)
from ..model.device import resolve_device
from ..model.evaluate import EvaluateResult, default_split, report_name, run_evaluate
from ..model.pairing import open_run
from ..model.reader import ShardReader
from ..model.train import (TrainResult, config_differences, fitted_model_config, model_predictor, run_differences,
                           run_record, run_train)
from ..pipeline.jit import uncompiled_kernels
from ..pipeline.stages import store
from ..pipeline.stages.preprocess import PreprocessResult, resolved_config, run_preprocess


@dataclass(frozen=True)
class TrainedRun:
    """A training run, trained now or found finished (``reused``)."""

    run: str
    folder: Path
    epochs: list[dict]  # the lines of metrics.jsonl
    best: dict  # epoch and val_minFDE of best.pt
    reused: bool


@dataclass(frozen=True)
class RunResult:
    """What :func:`run_chain` did: each stage's result and the evaluation's metrics (``metrics.json``)."""

    preprocess: PreprocessResult
    train: TrainedRun
    metrics: dict
    eval_folder: Path


def _trained(res: TrainResult, reused: bool) -> TrainedRun:
    return TrainedRun(res.run, res.folder, res.epochs, res.best, reused)


def check_use(checkpoint: str = "best", device: str = "auto") -> torch.device:
    """The device to run on, once a bad checkpoint or device (or a CUDA device this machine lacks)
    has been refused: the chains call it before their first stage, so that a typo costs nothing."""
    UseConfig(checkpoint=checkpoint, device=device)
    return resolve_device(device)


def run_exists(folder: Path, differs: str) -> ConfigError:
    """The refusal of a run name taken by a run with other options or data (``differs``: what differs)."""
    return ConfigError(f"{folder}: a run of this name exists with other options or data ({differs}); "
                       "choose another --run name (or remove the folder) to train a new model")


def train_or_reuse(out_dir: Path, model_cfg: ModelConfig, cfg: TrainConfig, run: str, progress: bool = True,
                   device: str = "auto") -> TrainedRun:
    """Train ``run`` unless it has finished with these options on this data; resume it if it was interrupted.

    A finished (or interrupted) run is reused only if everything it depends on is what is asked
    for now: the data it was trained on (the cache keys of its shards and the feature statistics),
    the whole model configuration and the training one, checked as ``--resume`` checks them
    (:func:`mftraj.model.train.run_differences`). Otherwise it is a one-line error saying what
    differs, never a silent reuse of a model trained on other features or with other options.
    """
    folder = Path(out_dir) / "runs" / run
    if (folder / "last.pt").exists():
        ck = torch.load(folder / "last.pt", map_location="cpu", weights_only=False)
        reader = ShardReader(out_dir)
        differs = run_differences(ck, run_record(reader, fitted_model_config(model_cfg, reader), cfg))
        if differs:
            raise run_exists(folder, differs)
        if ck.get("finished", ck["epoch"] + 1 >= cfg.epochs):
            return TrainedRun(run, folder, ck["history"], ck["best"], reused=True)
        return _trained(run_train(out_dir, model_cfg, cfg, run=run, resume=True, device=device, progress=progress),
                        reused=False)
    return _trained(run_train(out_dir, model_cfg, cfg, run=run, device=device, progress=progress), reused=False)


def evaluate_run(out_dir: Path, run: str, checkpoint: str = "best", split: str | None = None,
                 hide: tuple[str, ...] = (), name: str | None = None, progress: bool = True,
                 device: str = "auto", annotations: Path | None = None, probabilities: str = "given",
                 single_guess: str = "most-probable") -> EvaluateResult:
    """Score a run's checkpoint beside the baselines (``OUT_DIR/eval/`` + :func:`eval_name`), a K > 1 model
    also beside the K nearest futures; ``single_guess``: what a K > 1 model's single-guess keys score
    (:func:`mftraj.model.evaluate.score`).

    ``hide``: inputs the model is scored without (see :func:`mftraj.model.train.hide_inputs`);
    ``annotations``: Argoverse 2's test annotations (:mod:`mftraj.model.annotations`);
    ``probabilities``: ``brier`` reads every predictor's probabilities for brier-minFDE
    (:func:`mftraj.model.evaluate.score`).
    """
    EvaluateConfig(run=run, hide=tuple(hide))  # its check of the hidden inputs' names
    dev = resolve_device(device)
    paired = open_run(out_dir, run, checkpoint, dev, annotations)  # the run's own data, never the folder's latest
    model, reader = paired.model, paired.reader
    if single_guess == "anchor" and not (model.cfg.n_modes > 1 and model.cfg.anchor_weight > 0):
        raise ConfigError(f"run {run}: --single-guess anchor needs a K > 1 model trained with an anchor mode "
                          f"(it has K = {model.cfg.n_modes}, anchor weight {model.cfg.anchor_weight})")
    suffix = "".join(f"-no-{h}" for h in hide)
    preds = {f"mftraj:{run}:{checkpoint}{suffix}": model_predictor(model, dev, hide=hide, probabilities=True)}
    split = split or default_split(reader)
    return run_evaluate(out_dir, preds, split=split,
                        name=name or eval_name(run, checkpoint, split, hide, annotations, probabilities, single_guess),
                        progress=progress, knn_modes=model.cfg.n_modes, reader=reader, probabilities=probabilities,
                        single_guess=single_guess)


def eval_name(run: str, checkpoint: str, split: str, hide: tuple[str, ...] = (), annotations: Path | None = None,
              probabilities: str = "given", single_guess: str = "most-probable") -> str:
    """The report folder of a run's evaluation under ``OUT_DIR/eval/``:
    ``<run>-<checkpoint>-<split>[-no-<input>][-annotations-<stem>][-brier][-weighted-mean | -anchor]``, one per
    everything that changes its numbers (:func:`mftraj.model.evaluate.report_name`), never overwritten by another."""
    return report_name(f"{run}-{checkpoint}", split, hide, annotations, probabilities, single_guess)


def check_run_data(dataset: str, raw_dir: Path, out_dir: Path, pcfg: PreprocessConfig | None, run: str) -> None:
    """Refuse, before any preprocessing, a chain whose run exists trained on other preprocessing
    options: :func:`train_or_reuse` would refuse it anyway, after the new variant had been computed
    for nothing. The message is that refusal's."""
    path = Path(out_dir) / "runs" / run / "config.json"
    had = json.loads(path.read_text()).get("preprocess_config") if path.exists() else None
    if had is None:
        return
    _, want = resolved_config(dataset, raw_dir, pcfg)
    differs = config_differences(key_form(from_dict(PreprocessConfig, had)), key_form(want))
    if differs:
        raise run_exists(path.parent, "the data: " + "; ".join(differs[:3]))


def run_chain(dataset: str, raw_dir: Path, out_dir: Path, pcfg: PreprocessConfig | None = None,
              model_cfg: ModelConfig | None = None, train_cfg: TrainConfig | None = None, run: str = "mftraj",
              checkpoint: str = "best", workers: int | None = None, chunk_scenes: int | None = None,
              progress: bool = True, device: str = "auto") -> RunResult:
    """Preprocess, train and evaluate with each stage's defaults (or the given configs)."""
    check_use(checkpoint, device)
    check_run_data(dataset, raw_dir, out_dir, pcfg, run)
    pre = run_preprocess(dataset, raw_dir, out_dir, pcfg, workers=workers, chunk_scenes=chunk_scenes, progress=progress)
    trained = train_or_reuse(out_dir, model_cfg or ModelConfig(), train_cfg or TrainConfig(), run, progress, device)
    ev = evaluate_run(out_dir, run, checkpoint, progress=progress, device=device)
    return RunResult(pre, trained, ev.metrics, ev.folder)


@dataclass(frozen=True)
class AblationResult:
    """What :func:`run_ablation` wrote: ``table`` is ``ablation.json`` (one row per variant)."""

    folder: Path
    table: dict


def run_ablation(out_dir: Path, train_cfg: TrainConfig, variants: tuple[str, ...] = ABLATIONS,
                 model_cfg: ModelConfig | None = None, split: str | None = None, checkpoint: str = "best",
                 progress: bool = True, device: str = "auto", seeds: int = 1) -> AblationResult:
    """Models A-F of the paper's Table 4, same budget; the table in
    ``OUT_DIR/ablation/<checkpoint>-<split>-<variants>[-seeds<N>]/`` (one folder per table: none overwrites another).

    ``seeds``: every variant is trained with seeds ``train_cfg.seed`` to ``train_cfg.seed + seeds - 1``
    (runs ``ablation-<V>`` for the first, ``ablation-<V>-s<S>`` for the others) and its cells are the means over the
    seeds beside their standard deviation, since a seed alone moves minFDE by tenths of a metre; its
    paired interval is of the linear fit's error minus the model's averaged over the seeds.
    """
    check_use(checkpoint, device)
    if seeds < 1:
        raise ConfigError(f"--seeds: at least 1, got {seeds}")
    from ..model.model import MFTraj, param_counts

    order = list(range(train_cfg.seed, train_cfg.seed + seeds))
    rows = []
    for v in variants:
        cfg = dataclasses.replace(model_cfg or ModelConfig(), ablation=v)
        runs = [f"ablation-{v}"] + [f"ablation-{v}-s{s}" for s in order[1:]]  # the first seed's: as without --seeds
        epochs = [len(train_or_reuse(out_dir, cfg, dataclasses.replace(train_cfg, seed=s), run, progress, device).epochs)
                  for s, run in zip(order, runs)]
        ev = evaluate_runs(out_dir, runs, checkpoint, split=split, progress=progress, device=device)
        rows.append({"variant": v, "run": runs[0], "runs": runs, "seeds": order, "epochs": epochs[0],
                     "parameters": param_counts(MFTraj(cfg))["total"], **ev})
    m = rows[0]
    result = {"split": m.pop("split"), "dataset": m.pop("dataset"), "checkpoint": checkpoint, "seeds": order,
              "train_config": dataclasses.asdict(train_cfg), "rows": rows}
    result["protocol"] = m.pop("protocol", None)
    for r in rows[1:]:
        r.pop("split"), r.pop("dataset"), r.pop("protocol", None)
    folder = (Path(out_dir) / "ablation"
              / (f"{checkpoint}-{result['split']}-{''.join(variants)}" + (f"-seeds{seeds}" if seeds > 1 else "")))
    store.atomic_write_json(folder / "ablation.json", result)
    store.atomic_write_bytes(folder / "ablation.md", ablation_markdown(result).encode())
    return AblationResult(folder, result)


SEED_METRICS = ("minADE", "minFDE", "MR")


def evaluate_runs(out_dir: Path, runs: list[str], checkpoint: str = "best", split: str | None = None,
                  name: str | None = None, progress: bool = True, device: str = "auto") -> dict:
    """Score runs of one recipe trained with different seeds, in one report beside the baselines: each
    metric's mean over the runs and its standard deviation (``<metric>_sd``, None for one run), every
    run's own (``per_seed``), and the paired interval of the linear fit's error minus the runs' mean
    error (``vs_linear_minFDE``: per sample, the most probable guess's FDE averaged over the runs)."""
    if len(runs) == 1:
        res = evaluate_run(out_dir, runs[0], checkpoint, split=split, name=name, progress=progress, device=device)
        per = [res.metrics]
    else:
        dev = resolve_device(device)
        preds, k, reader = {}, None, None
        for run in runs:
            paired = open_run(out_dir, run, checkpoint, dev)  # each run's own data variant
            reader = reader or paired.reader
            preds[f"mftraj:{run}:{checkpoint}"] = model_predictor(paired.model, dev, probabilities=True)
            k = paired.model.cfg.n_modes
        split = split or default_split(reader)
        name = name or report_name(f"{runs[0]}-seeds{len(runs)}-{checkpoint}", split)
        res = run_evaluate(out_dir, preds, split=split, name=name, progress=progress, knn_modes=k, reader=reader)
        per = [res.metrics[p] for p in preds]
    from ..model.metrics import paired_bootstrap

    lin = res.scores["baseline_linear"]["per_sample_FDE"]
    mean_fde = np.mean([res.scores[p]["per_sample_FDE"] for p in res.scores if not p.startswith("baseline_")], axis=0)
    out = {"split": res.metrics["split"], "dataset": res.metrics["dataset"], "protocol": res.metrics.get("protocol")}
    for key in SEED_METRICS:
        vals = np.array([m[key] for m in per], dtype=float)
        out[key], out[f"{key}_sd"] = float(vals.mean()), (float(vals.std(ddof=1)) if len(vals) > 1 else None)
    out["rmse"] = [float(x) for x in np.mean([m["rmse"] for m in per], axis=0)]
    out["per_seed"] = [{key: m[key] for key in SEED_METRICS} for m in per]
    out["vs_linear_minFDE"] = paired_bootstrap(lin, mean_fde)
    out["n_samples"], out["n_scored"] = per[0]["n_samples"], per[0]["n_scored"]
    out["linear_minFDE"] = res.metrics["baseline_linear"]["minFDE"]
    out["cv_minFDE"] = res.metrics["baseline_cv"]["minFDE"]
    out["eval"] = res.folder.name
    return out


ABLATION_NAMES = {"A": "without the behavior module", "B": "absolute positions", "C": "without GCN and Linformer",
                  "D": "without Linformer", "E": "standard GCN", "F": "full model"}


def mean_sd(value: float, sd: float | None, scale: float = 1.0, digits: int = 2) -> str:
    """A cell: the mean over seeds, and their standard deviation beside it when there are several."""
    return f"{scale * value:.{digits}f}" + (f" ± {scale * sd:.{digits}f}" if sd is not None else "")


def interval(edge: dict) -> str:
    lo, hi = edge["ci95"]
    return f"{edge['mean']:+.2f} [{lo:+.2f}, {hi:+.2f}]"


def ablation_markdown(result: dict) -> str:
    t = result["train_config"]
    seeds = result.get("seeds", [t["seed"]])
    lines = [f"{result['dataset']}, {result['split']} split, {result['checkpoint']} checkpoints; every model: "
             + (f"seed {seeds[0]}" if len(seeds) == 1 else f"seeds {seeds[0]}-{seeds[-1]} (mean ± sd over the {len(seeds)})")
             + f", {t['epochs']} epochs" + (f" or {t['max_minutes']} min" if t["max_minutes"] else "")
             + f", batch {t['batch_size']}, lr {t['lr']} -> {t['lr_final']}", "",
             "| model | variant | parameters | epochs | minADE (m) | minFDE (m) | MR (%) | linear minus model minFDE "
             "(m), paired 95 % interval | samples | scored |", "|---" * 10 + "|"]
    if result.get("protocol"):  # older ablation.json files have none
        lines.insert(1, f"protocol: {result['protocol']}")
    for r in result["rows"]:
        lines.append(f"| {r['variant']} | {ABLATION_NAMES[r['variant']]} | {r['parameters']:,} | {r['epochs']} | "
                     f"{mean_sd(r['minADE'], r.get('minADE_sd'))} | {mean_sd(r['minFDE'], r.get('minFDE_sd'))} | "
                     f"{mean_sd(r['MR'], r.get('MR_sd'), 100, 1)} | {interval(r['vs_linear_minFDE'])} | "
                     f"{r.get('n_samples', '-')} | {r.get('n_scored', '-')} |")
    r0 = result["rows"][0]
    lines += ["", f"Same samples: constant velocity minFDE {r0['cv_minFDE']:.2f} m, linear {r0['linear_minFDE']:.2f} m."]
    if len(seeds) > 1:
        lines.append("The interval is of the linear fit's error minus the model's averaged over the seeds; the sd is "
                     "the spread of the seeds' own numbers: a difference between variants smaller than both is noise.")
    return "\n".join(lines) + "\n"


# The demo's traffic: the small preset made dense, with a strong speed-limited zone inside the
# section (2 to 7 m/s there), so the queue and its stop-and-go waves reach most targets and a
# vehicle's future depends on its leaders, which the linear fit on its own history cannot see.
# Chosen on the validation split (val minFDE, these settings): the model 2.16 m against linear 2.45 m
# here (paired bootstrap interval of the edge [+0.20, +0.39] m); 3.04 m against 2.98 m on the light
# preset it replaces.
DEMO_TRAFFIC = {"duration_s": 180.0, "inflow_veh_per_h": 7500.0, "bottleneck_start_m": 200.0,
                "bottleneck_length_m": 160.0, "bottleneck_speed_factor": 0.35}
DEMO_STRIDE = 6  # a sample every 6th frame (1.2 s) of each vehicle: ~9,000 training samples, less alike
# A quarter-width network (~125K parameters, about 3x the default's samples/s on one core), its linear
# residual started at the ridge fit, and a cosine decay over the epochs or the budget, whichever ends
# first, so that a slow machine stopped by the budget still ends at the low rate.
DEMO_MODEL = ModelConfig(d_behavior=32, d_position=32, vrnn_hidden=32, vrnn_latent=8, d_ff=128, gcn_layers=2,
                         gn_groups=4)


def demo_train_config(epochs: int, max_minutes: float) -> TrainConfig:
    return TrainConfig(epochs=epochs, max_minutes=max_minutes, lr=2e-3, lr_final=1e-5, schedule="cosine",
                       linear_init=True)


@dataclass(frozen=True)
class DemoResult:
    """What :func:`run_demo` did: the chain's result, its wall time, the plots and the report."""

    chain: RunResult
    minutes: float  # preprocessing, training and evaluation
    plots: Path
    report: Path


def run_demo(folder: Path, epochs: int = 2, max_minutes: float = 3.0, progress: bool = True,
             device: str = "auto") -> DemoResult:
    """The whole chain on a small generated NGSIM-like recording (``mftraj synth ngsim``), then plots and a report.

    One 3-minute recording of dense traffic on the small preset's 300 m of US-101-like road (see
    ``DEMO_TRAFFIC``), a small network that fits its epochs in the budget on one laptop core;
    everything is cached under ``folder``, so a second demo only re-scores.
    """
    import time

    from ..config import SamplesConfig
    from ..model.plot import run_plot
    from ..pipeline.synth import PRESETS, run_synth
    from .report import write_report

    check_use(device=device)
    train_cfg = demo_train_config(epochs, max_minutes)  # its checks, before the recording is generated
    folder = Path(folder)
    raw, out = folder / "raw", folder / "out"
    if uncompiled_kernels():
        print("first run: compiling the numba kernels of synth, the features and the batch reader (cached "
              "afterwards; about 1 to 2 minutes on one core)", flush=True)
    if not any(raw.glob("*.txt")):
        run_synth("ngsim", raw, dataclasses.replace(PRESETS["small"], **DEMO_TRAFFIC))
    t0 = time.time()
    res = run_chain("ngsim", raw, out, PreprocessConfig(samples=SamplesConfig(stride=DEMO_STRIDE)), DEMO_MODEL,
                    train_cfg, run="demo", progress=progress, device=device)
    minutes = (time.time() - t0) / 60
    plots = run_plot(out, "demo", select="worst", n=8, device=device)
    return DemoResult(res, minutes, plots.folder, write_report(out))
