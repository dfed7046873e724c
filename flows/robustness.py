"""``mftraj robustness``: one trained model (and the baselines) across missing-frame levels.

The shape of the paper's Table 1 "missing" rows: for each K in ``drops``, the derived set of
``mftraj make-missing --drop K`` (K = 0 is the preprocessed folder itself) is scored on the same
samples with the same checkpoint. Constant velocity sees the same refilled positions; the linear
fit is fit once on the complete training split and applied to every level, like the model.
With ``train_per_level`` a model is instead trained on each level's own training windows
(``<level folder>/runs/<run>``), every level with the model and training configuration recorded by
the base run (``OUT_DIR/runs/<run>``): the levels then differ only in their data. Level 0 is the
base run itself, reused as it is (trained first, with the given configs or the defaults, only
when there is none). The run is read on its own data variant (:func:`mftraj.model.pairing.open_run`);
the levels are derived from the folder's current variant, so a run trained on another one is
refused in one line. A level's run that already exists is reused only if its data and options are
those (the check of :func:`mftraj.flows.run.train_or_reuse`), else the table stops with a line.

Output under ``OUT_DIR/robustness/`` + :func:`robustness_name`: ``robustness.json``, ``.md``, ``.png``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..config import ConfigError, MissingConfig, ModelConfig, TrainConfig, from_dict
from ..model.baselines import predict_cv
from ..model.evaluate import default_split, fit_linear, score
from ..model.metrics import paired_bootstrap
from ..model.reader import ShardReader
from ..model.pairing import open_run, require_current
from ..model.train import model_predictor
from ..pipeline.samples import describe_protocol
from ..pipeline.stages import store
from ..pipeline.stages.make_missing import run_make_missing
from .run import check_use, interval, mean_sd, train_or_reuse

METRICS = ("minADE", "minFDE", "MR")


def level_configs(out_dir: Path, run: str, model_cfg: ModelConfig | None = None,
                  train_cfg: TrainConfig | None = None) -> tuple[ModelConfig, TrainConfig]:
    """The configs every level's model of ``--train-per-level`` is trained with: those given, else
    the base run's recorded ones (``OUT_DIR/runs/<run>/config.json``), else the defaults."""
    path = Path(out_dir) / "runs" / run / "config.json"
    rec = json.loads(path.read_text()) if path.exists() else {}
    model_cfg = model_cfg or (from_dict(ModelConfig, rec["model_config"]) if rec else ModelConfig())
    return model_cfg, train_cfg or (from_dict(TrainConfig, rec["train_config"]) if rec else TrainConfig())


@dataclass(frozen=True)
class RobustnessResult:
    """What :func:`run_robustness` wrote: ``table`` is ``robustness.json`` (one row per drop level)."""

    folder: Path
    table: dict


def run_robustness(out_dir: Path, run: str, drops: tuple[int, ...] = (0, 3, 5, 8, 10), pattern: str = "random",
                   seed: int = 0, split: str | None = None, checkpoint: str = "best", train_per_level: bool = False,
                   model_cfg: ModelConfig | None = None, train_cfg: TrainConfig | None = None,
                   progress: bool = True, device: str = "auto", seeds: int = 1) -> RobustnessResult:
    """Score ``run`` (or one model per level) and the baselines at every drop level; write the table and plot.

    ``seeds``: the model is ``run`` and ``seeds - 1`` runs ``<run>-s<S>`` beside it (S the base run's
    training seed + 1, + 2, ...), trained as the base run was (:func:`level_configs`) unless they exist;
    each model cell is then the mean over the seeds beside their standard deviation. Every row has the paired interval of the
    linear fit's error minus the model's (averaged over the seeds)."""
    # every option is checked before the first level is derived or a model trained: the checkpoint
    # and device here, the drops and the pattern in the levels' configs below (K = 0 included)
    dev = check_use(checkpoint, device)
    for k in drops:
        MissingConfig(drop=k, pattern=pattern, seed=seed)
    out_dir = Path(out_dir)
    if seeds < 1:
        raise ConfigError(f"--seeds: at least 1, got {seeds}")
    if train_per_level or seeds > 1:
        model_cfg, train_cfg = level_configs(out_dir, run, model_cfg, train_cfg)
    if train_per_level:
        if not (out_dir / "runs" / run / f"{checkpoint}.pt").exists():  # no base run: level 0 trains one too
            train_or_reuse(out_dir, model_cfg, train_cfg, run, progress=progress, device=str(dev))
    # level 0 is the run itself, on its own data variant (never retrained, nor compared with --epochs)
    paired = open_run(out_dir, run, checkpoint, dev)
    if any(drops):
        require_current(paired, run, "the missing-frame levels are derived from the current one")
    base = paired.reader
    split = split or default_split(base)
    splits = ("train", "val", "test") if train_per_level else (split,)
    levels = {k: MissingConfig(drop=k, pattern=pattern, seed=seed, splits=splits) for k in drops}
    linear = fit_linear(base, progress=progress).predict
    # the base run is the first seed's model; the others are trained beside it as it was (or reused)
    others = [(f"{run}-s{s}", s) for s in range(train_cfg.seed + 1, train_cfg.seed + seeds)] if seeds > 1 else []
    for name, s in others:
        train_or_reuse(out_dir, model_cfg, replace(train_cfg, seed=s), name, progress=progress, device=str(dev))
    runs = [run] + [name for name, _ in others]
    rest = [open_run(out_dir, name, checkpoint, dev) for name, _ in others]
    if any(drops):
        for name, p in zip(runs[1:], rest):
            require_current(p, name, "the missing-frame levels are derived from the current one")
    rows = []
    for k in drops:
        folder = run_make_missing(out_dir, levels[k], progress=progress).folder if k else out_dir
        if k == 0:
            models, reader = [paired.model] + [p.model for p in rest], base
        elif train_per_level:  # the level's own models, trained with the base run's configs, on its own data
            for name, s in [(run, None), *others]:
                cfg = train_cfg if s is None else replace(train_cfg, seed=s)
                train_or_reuse(folder, model_cfg, cfg, name, progress=progress, device=str(dev))
            level = [open_run(folder, name, checkpoint, dev) for name in runs]
            models, reader = [lv.model for lv in level], level[0].reader
        else:  # the base run's models on the level, standardised with its statistics (the seeds share its data)
            models = [paired.model] + [p.model for p in rest]
            reader = ShardReader(folder, feature_stats=paired.record.get("feature_stats") or base.manifest.feature_stats)
        # each model's modes by probability
        fns = {f"model:{name}": model_predictor(m, dev, dev.type == "cuda", probabilities=True)
               for name, m in zip(runs, models)}
        s = score(reader, reader.indices(split), {**fns, "cv": predict_cv, "linear": linear}, progress=progress)
        row = {"drop": k, "folder": str(folder.relative_to(out_dir)) if folder != out_dir else "."}
        for m in METRICS:
            vals = np.array([s[f][m] for f in fns], dtype=float)
            row[f"model_{m}"] = float(vals.mean())
            row[f"model_{m}_sd"] = float(vals.std(ddof=1)) if len(vals) > 1 else None
        row["model_rmse"] = [float(x) for x in np.mean([s[f]["rmse"] for f in fns], axis=0)]
        row.update({f"{p}_{m}": s[p][m] for p in ("cv", "linear") for m in METRICS})
        row.update({f"{p}_rmse": s[p]["rmse"] for p in ("cv", "linear")})
        row["model_per_seed_minFDE"] = [s[f]["minFDE"] for f in fns]
        row["model_vs_linear_minFDE"] = paired_bootstrap(
            s["linear"]["per_sample_FDE"], np.mean([s[f]["per_sample_FDE"] for f in fns], axis=0))
        row["n_samples"], row["n_scored"] = s["linear"]["n_samples"], s["linear"]["n_scored"]
        rows.append(row)
    result = {"dataset": base.dataset, "split": split, "run": run, "checkpoint": checkpoint, "pattern": pattern,
              "seed": seed, "train_per_level": train_per_level, "history": base.protocol.history,
              "runs": runs, "seeds": [train_cfg.seed + i for i in range(seeds)] if seeds > 1 else None, "rows": rows}
    result["protocol"] = describe_protocol(base.manifest.preprocess_config.samples, base.dataset, base.rate_hz)
    folder = out_dir / "robustness" / (robustness_name(run, checkpoint, split, pattern, seed, drops, train_per_level)
                                       + (f"-seeds{seeds}" if seeds > 1 else ""))
    store.atomic_write_json(folder / "robustness.json", result)
    store.atomic_write_bytes(folder / "robustness.md", markdown(result).encode())
    plot(result, folder / "robustness.png")
    return RobustnessResult(folder, result)


def robustness_name(run: str, checkpoint: str, split: str, pattern: str, seed: int, drops: tuple[int, ...],
                    train_per_level: bool = False) -> str:
    """The table's folder under ``OUT_DIR/robustness/``, named by everything that changes its rows, so that
    no table overwrites another: ``<run>-<checkpoint>-<split>-<pattern>-seed<S>-drops<i>-<j>...[-per-level]``."""
    return (f"{run}-{checkpoint}-{split}-{pattern}-seed{seed}-drops{'-'.join(map(str, drops))}"
            + ("-per-level" if train_per_level else ""))


def markdown(result: dict) -> str:
    """Rows: drop levels; columns: minADE / minFDE / MR of the model, constant velocity and linear."""
    preds = ("model", "cv", "linear")
    head = [f"{m} {p}" for p in preds for m in ("minADE", "minFDE", "MR %")]
    lines = [f"{result['dataset']}, {result['split']} split, run {result['run']} ({result['checkpoint']}), "
             f"{result['pattern']} drops of {result['history']} observed steps, seed {result['seed']}"
             + (", one model per level" if result["train_per_level"] else ""), "",
             "| dropped | " + " | ".join(head) + " | linear minus model minFDE (m), paired 95 % interval | samples | scored |",
             "|---" * (len(head) + 4) + "|"]
    if result.get("protocol"):  # older robustness.json files have none
        lines.insert(1, f"protocol: {result['protocol']}")
    for r in result["rows"]:
        cells = []
        for p in preds:
            cells += [mean_sd(r[f"{p}_{m}"], r.get(f"{p}_{m}_sd"), scale, digits)
                      for m, scale, digits in (("minADE", 1, 2), ("minFDE", 1, 2), ("MR", 100, 1))]
        edge = r.get("model_vs_linear_minFDE")
        lines.append(f"| {r['drop']} | " + " | ".join(cells) + f" | {interval(edge) if edge else '-'} | {r['n_samples']} | {r.get('n_scored', '-')} |")
    if result.get("seeds"):
        lines += ["", f"model: mean ± sd over the runs {', '.join(result['runs'])}; the interval is of the linear "
                  "fit's error minus the model's averaged over them."]
    return "\n".join(lines) + "\n"


def plot(result: dict, path: Path) -> None:
    """minADE and minFDE against the number of dropped steps, one line per predictor (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    drops = np.array([r["drop"] for r in result["rows"]])
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), dpi=120)
    for ax, m in zip(axes, ("minADE", "minFDE")):
        for p, style in (("model", "o-"), ("linear", "s--"), ("cv", "^:")):
            ax.plot(drops, [r[f"{p}_{m}"] for r in result["rows"]], style, label=p)
        ax.set_xlabel(f"observed steps dropped (of {result['history']})")
        ax.set_ylabel(f"{m} (m)")
        ax.set_xticks(drops)
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.suptitle(f"{result['dataset']} {result['split']}: {result['run']} under missing frames", fontsize=10)
    fig.tight_layout()
    store.atomic_savefig(fig, path)
    plt.close(fig)
