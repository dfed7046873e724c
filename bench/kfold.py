"""K-fold over a folder's scenes: every scene scored once, by models that never trained on it.

For each fold I of ``--folds`` the folder is preprocessed with ``--split kfold --fold I``
(``docs/samples.md``: fold I's scenes are the test split, a ``folds``-th of the others validation
for ``best.pt``, the rest training), then one model per ``--modes`` value and seed is trained on it
and scored on fold I's test split, beside the linear fit (fit on the same fold's training split)
and, when a K > 1 model is trained, the six nearest futures (best of six only); with ``--history-mlp``
also ``history-fit``, the ridge fit plus the history MLP fit that ``--linear-init`` starts the models
from, without their network. A K > 1 model is
scored once per single-guess reading (``--single-guess``: the most probable mode, the
probability-weighted mean of the modes and the anchor mode, ``mftraj.model.metrics.single_guess``);
the readings share the one trained model, and its best-of-K keys are the same under each.

Printed and written to ``OUT/kfold.json`` / ``OUT/kfold.md``, per predictor:

* minADE / minFDE / MR pooled over every scene (each scored once), the mean over folds and the
  fold-to-fold standard deviation; with several seeds, the mean and standard deviation over seeds
  of the pooled numbers;
* paired bootstrap intervals over all scenes (``mftraj.model.metrics.paired_bootstrap``, seed 0) of
  the per-scene FDE differences: each single guess against the K = 1 model, the linear fit and
  (``--history-mlp``) the history fit.

Usage::

    python bench/kfold.py RAW_DIR OUT [--folds 5] [--modes 1,6] [--epochs 14] [--seeds 1] [--mirror]
        [--train-targets moving] [--heading-steps 5] [--checkpoint best] [--scenes N] [--linear-init]
        [--anchor shared,dedicated] [--history-mlp 128]
        [--threads T] [--train-only] [--summary-only]

``--scenes N`` scales the protocol down: the first N scenario files of RAW_DIR in sorted order
(linked into ``OUT/raw``) instead of all. Runs are named ``k<K>-s<seed>`` (``k<K>-<anchor>-s<seed>``
with ``--anchor``) inside ``OUT/fold<I>/runs/`` and reused when finished with the same options
(``mftraj.flows.run.train_or_reuse``), so a second call only re-scores. Each fold's scores are
kept in ``OUT/fold<I>/kfold-scores.pkl``; ``--summary-only`` trains and scores nothing and pools
the folds scored so far (the table then names them: a partial k-fold, not every scene).
``--checkpoint last`` scores the runs' ``last.pt`` instead of ``best.pt`` (chosen by the most
probable mode's validation minFDE, whichever reading is scored), its scores and tables kept apart
(``kfold-scores-last.pkl``, ``OUT/kfold-last.json`` / ``.md``), as are those of each ``--anchor``
list (``kfold-scores-shared-dedicated.pkl``, ``OUT/kfold-shared-dedicated.md``).
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import time
from pathlib import Path

import numpy as np
import torch
from mftraj.config import SINGLE_GUESSES, ModelConfig, PreprocessConfig, SamplesConfig, TrainConfig
from mftraj.flows.run import train_or_reuse
from mftraj.model.baselines import own_history
from mftraj.model.evaluate import fit_knn, fit_linear, score
from mftraj.model.metrics import LEADERBOARD_K, paired_bootstrap
from mftraj.model.reader import ShardReader
from mftraj.model.train import fit_history, load_run, model_predictor
from mftraj.pipeline.stages.preprocess import run_preprocess

KEYS = ("minADE", "minFDE", "MR", "minFDE_k6", "MR_k6")


def scene_subset(raw: Path, out: Path, n: int | None) -> Path:
    """RAW_DIR itself, or ``OUT/raw`` holding links to its first ``n`` files in sorted order."""
    if n is None:
        return raw
    files = sorted(p for p in raw.iterdir() if p.is_file())[:n]
    sub = out / "raw"
    sub.mkdir(parents=True, exist_ok=True)
    have = {p.name for p in sub.iterdir()}
    if have - {f.name for f in files}:
        raise SystemExit(f"{sub} holds other scenes than the first {n} of {raw}: remove it or use another OUT")
    for f in files:
        if f.name not in have:
            os.symlink(f.resolve(), sub / f.name)
    return sub


def preprocess_fold(raw: Path, out: Path, fold: int, args) -> Path:
    """``OUT/fold<I>``, preprocessed with fold I held out."""
    folder = out / f"fold{fold}"
    samples = SamplesConfig(split="kfold", folds=args.folds, fold=fold, train_targets=args.train_targets,
                            heading_steps=args.heading_steps)
    t0 = time.time()
    run_preprocess(args.dataset, raw, folder, PreprocessConfig(samples=samples), workers=args.workers, progress=False)
    r = ShardReader(folder)
    print(f"fold {fold}: {', '.join(f'{s} {len(r.indices(s))}' for s in ('train', 'val', 'test'))} samples "
          f"({time.time() - t0:.0f} s)", flush=True)
    return folder


def model_names(args) -> list[tuple[int, str | None, str]]:
    """(K, anchor, predictor name) of each model: ``k1``, ``k6`` (the default anchor) or ``k6-<anchor>``."""
    return [(k, a, f"k{k}" + (f"-{a}" if k > 1 and a else ""))
            for k in args.modes for a in (args.anchor if k > 1 else [None])]


def train_fold(folder: Path, args) -> dict[tuple[str, int], tuple[int, str]]:
    """(predictor name, seed) -> (K, run name) of each model trained (or reused) on the fold."""
    runs = {}
    for k, anchor, base in model_names(args):
        for seed in range(args.seed, args.seed + args.seeds):
            model_cfg = ModelConfig(n_modes=k, history_mlp=args.history_mlp, **({"anchor": anchor} if anchor else {}))
            name = f"{base}-s{seed}"
            t0 = time.process_time()
            tr = train_or_reuse(folder, model_cfg,
                                TrainConfig(epochs=args.epochs, mirror=args.mirror, seed=seed, batch_size=args.batch_size,
                                            linear_init=args.linear_init), name, progress=False, device="cpu")
            print(f"  {folder.name} {name}: {'reused' if tr.reused else f'trained, {time.process_time() - t0:.0f} s CPU'}"
                  f", best val minFDE {tr.best['val_minFDE']:.3f} (epoch {tr.best['epoch']})", flush=True)
            runs[(base, seed)] = (k, name)
    return runs


def once(predict):
    """``predict`` computed once per batch (by its sample indices): the readings of one model share its forwards."""
    memo = {}

    def cached(batch):
        key = batch["index"].tobytes()
        if key not in memo:
            memo[key] = predict(batch)
        return memo[key]

    cached.anchor_mode = getattr(predict, "anchor_mode", False)
    return cached


def score_fold(folder: Path, runs: dict[tuple[str, int], tuple[int, str]], args) -> dict[str, dict]:
    """Per predictor name (``linear``, ``knn6``, ``k1@s0``, ``k6:most-probable@s0``...) the fold's
    test metrics and per-scene FDEs (the single guess's; ``knn6``: the best of six's)."""
    reader = ShardReader(folder)
    idx = reader.indices("test")
    lin = fit_linear(reader)
    out = {"linear": score(reader, idx, {"linear": lin.predict})["linear"]}
    if args.history_mlp:  # the models' kinematic start alone: the ridge fit plus the fitted history MLP
        out["history-fit"] = score(reader, idx, {"history-fit": history_fit(reader, lin, args)})["history-fit"]
    if any(k > 1 for k in args.modes):
        knn = score(reader, idx, {"knn6": fit_knn(reader, LEADERBOARD_K).predict})["knn6"]
        out["knn6"] = knn | {"per_sample_FDE": knn["per_sample_minFDE"]}
    for (base, seed), (k, run) in runs.items():
        model, _ = load_run(folder, run, args.checkpoint, "cpu")
        pred = once(model_predictor(model, torch.device("cpu"), probabilities=True))
        for guess in (SINGLE_GUESSES[:1] if k == 1 else args.single_guess):
            name = base if k == 1 else f"{base}:{guess}"
            got = score(reader, idx, {name: pred}, single_guess=guess)[name]
            if k > 1 and got["single_guess"] != guess:
                raise SystemExit(f"{folder}/runs/{run}: scored by {got['single_guess']}, not {guess}")
            out[f"{name}@s{seed}"] = got
    return out


def history_fit(reader: ShardReader, lin, args):
    """The ridge fit plus the history MLP that ``--linear-init`` fits before training (seed ``--seed``):
    what a model with ``--history-mlp`` starts from, without its network."""
    net = fit_history(reader, lin, args.history_mlp, args.seed)

    def predict(batch):
        with torch.no_grad():
            extra = net(torch.from_numpy(own_history(batch)).float()).view(len(batch["hist"]), 1, -1, 2).numpy()
        return lin.predict(batch) + extra

    return predict


def summarise(folds: list[dict[str, dict]]) -> dict:
    table = {}
    for name in folds[0]:
        per_fold = [f[name] for f in folds]
        n = np.array([p["n_scored"] for p in per_fold])
        row = {"n_scored": int(n.sum()), "folds": len(folds), "n_scored_by_fold": n.tolist()}
        for key in KEYS:
            if key not in per_fold[0]:
                continue
            v = np.array([p[key] for p in per_fold])
            row[key] = float((v * n).sum() / n.sum())  # pooled: every scene once
            row[f"{key}_by_fold"] = v.tolist()
            row[f"{key}_fold_mean"] = float(v.mean())
            row[f"{key}_fold_sd"] = float(v.std(ddof=1)) if len(v) > 1 else None
        row["per_scene_FDE"] = np.concatenate([p["per_sample_FDE"] for p in per_fold])
        table[name] = row
    # over seeds: each predictor's pooled numbers, mean and standard deviation
    by_base: dict[str, list[dict]] = {}
    for name, row in table.items():
        by_base.setdefault(name.split("@")[0], []).append(row)
    summary = {}
    for base, rows in by_base.items():
        s = {"seeds": len(rows), "n_scored": rows[0]["n_scored"]}
        for key in KEYS:
            if key in rows[0]:
                v = np.array([r[key] for r in rows])
                s[key] = float(v.mean())
                s[f"{key}_seed_sd"] = float(v.std(ddof=1)) if len(v) > 1 else None
                sds = [r[f"{key}_fold_sd"] for r in rows if r[f"{key}_fold_sd"] is not None]
                s[f"{key}_fold_sd"] = float(np.mean(sds)) if sds else None
                s[f"{key}_fold_mean"] = float(np.mean([r[f"{key}_fold_mean"] for r in rows]))
        summary[base] = s
    # paired intervals over all scenes, seed by seed: the reference's FDE minus the single guess's
    paired = {}
    for name, row in table.items():
        if "@" not in name:
            continue
        base, seed = name.split("@")
        refs = {r: table[r]["per_scene_FDE"] for r in ("linear", "history-fit") if r in table}
        if not base.startswith("k1") and f"k1@{seed}" in table:
            refs[f"k1@{seed}"] = table[f"k1@{seed}"]["per_scene_FDE"]
        shared = base.replace("-dedicated:", "-shared:")  # the two anchors' models, reading by reading
        if shared != base and f"{shared}@{seed}" in table:
            refs[f"{shared}@{seed}"] = table[f"{shared}@{seed}"]["per_scene_FDE"]
        for ref, fde in refs.items():
            paired[f"{ref} - {name}"] = paired_bootstrap(fde, row["per_scene_FDE"])
        if "knn6" in table and "minFDE_k6" in row:  # best of six against the six nearest futures
            mine = np.concatenate([f[name]["per_sample_minFDE"] for f in folds])
            paired[f"knn6 - {base.split(':')[0]}@{seed} (best of six)"] = paired_bootstrap(
                table["knn6"]["per_scene_FDE"], mine)
    for row in table.values():
        row.pop("per_scene_FDE")
    return {"per_run": table, "summary": summary, "paired_FDE": paired}


def _f(v, scale=1.0, digits=2):
    return "-" if v is None else f"{scale * v:.{digits}f}"


def markdown(res: dict, args) -> str:
    n = res["summary"]["linear"]["n_scored"]
    part = "" if len(args.done) == args.folds else f" (only folds {', '.join(map(str, args.done))} scored)"
    lines = [f"k-fold, {args.folds} folds{part}, {n} scored scenes each scored once by a model that did not train on "
             f"it; epochs {args.epochs}, seeds {args.seed}..{args.seed + args.seeds - 1}, checkpoint "
             f"{args.checkpoint}" + (", linear init" if args.linear_init else "")
             + (f", anchor {' / '.join(args.anchor)}" if args.anchor != [None] else ""), "",
             "| predictor | minADE (m) | minFDE (m) | MR (%) | minFDE fold mean (sd) | minFDE by fold | "
             "minFDE seed sd | minFDE K=6 (m) | MR K=6 (%) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, s in res["summary"].items():
        by_fold = ", ".join(f"{v:.2f}" for v in res["per_run"][name if name in res["per_run"] else
                                                               f"{name}@s{args.seed}"]["minFDE_by_fold"])
        single = ["-", "-", "-"] if name == "knn6" else [_f(s["minADE"]), _f(s["minFDE"]), _f(s["MR"], 100, 1)]
        lines.append(f"| {name} | " + " | ".join(single) + f" | {_f(s['minFDE_fold_mean'])} "
                     f"({_f(s['minFDE_fold_sd'])}) | {by_fold} | {_f(s['minFDE_seed_sd'])} | "
                     f"{_f(s.get('minFDE_k6'))} | {_f(s.get('MR_k6'), 100, 1)} |")
    lines.append("")
    for key, b in res["paired_FDE"].items():
        lines.append(f"- FDE {key}: {b['mean']:+.2f} m, paired bootstrap 95 % [{b['ci95'][0]:+.2f}, "
                     f"{b['ci95'][1]:+.2f}] m (positive: the second is closer)")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("raw", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--dataset", default="argoverse1")
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--only-folds", default=None, help="comma-separated folds to run (default: all)")
    ap.add_argument("--scenes", type=int, default=None, help="the first N scenario files only (scaled down)")
    ap.add_argument("--modes", type=lambda s: [int(v) for v in s.split(",")], default=[1, 6])
    ap.add_argument("--single-guess", type=lambda s: s.split(","), default=list(SINGLE_GUESSES))
    ap.add_argument("--epochs", type=int, default=14)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--mirror", action="store_true")
    ap.add_argument("--linear-init", action="store_true", help="start each model's linear residual at the ridge fit")
    ap.add_argument("--history-mlp", type=int, default=0,
                    help="ModelConfig.history_mlp: width of the MLP on the target's own history (0: none)")
    ap.add_argument("--anchor", type=lambda s: s.split(","), default=[None],
                    help="K > 1: comma-separated forms of the anchor mode (ModelConfig.anchor: shared, "
                         "dedicated), one model each, named k<K>-<anchor> (default: one model, k<K>, its default)")
    ap.add_argument("--train-targets", default="moving")
    ap.add_argument("--heading-steps", type=int, default=5)
    ap.add_argument("--checkpoint", default="best")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--train-only", action="store_true")
    ap.add_argument("--summary-only", action="store_true",
                    help="train nothing: pool the folds already scored (each fold's OUT/fold<I>/kfold-scores.pkl)")
    args = ap.parse_args()
    bad = set(args.single_guess) - set(SINGLE_GUESSES)
    if bad:
        ap.error(f"--single-guess: choose from {', '.join(SINGLE_GUESSES)}, got {', '.join(sorted(bad))}")
    if args.anchor != [None] and set(args.anchor) - {"shared", "dedicated"}:
        ap.error(f"--anchor: choose from shared, dedicated, got {','.join(args.anchor)}")
    if args.threads:
        torch.set_num_threads(args.threads)
    folds = [int(v) for v in args.only_folds.split(",")] if args.only_folds else list(range(args.folds))
    # each checkpoint's and each set of anchor forms' scores and tables apart
    tag = ("" if args.checkpoint == "best" else f"-{args.checkpoint}") + (
        "" if args.anchor == [None] else "-" + "-".join(args.anchor))
    raw = scene_subset(args.raw, args.out, args.scenes)
    cpu0 = time.process_time()
    scored, done = [], []
    for fold in folds:
        saved = args.out / f"fold{fold}" / f"kfold-scores{tag}.pkl"  # a fold's scores, for --summary-only
        if args.summary_only:
            if saved.exists():
                scored.append(pickle.loads(saved.read_bytes()))
                done.append(fold)
            continue
        folder = preprocess_fold(raw, args.out, fold, args)
        runs = train_fold(folder, args)
        if not args.train_only:
            scored.append(score_fold(folder, runs, args))
            tmp = saved.with_suffix(".tmp")
            tmp.write_bytes(pickle.dumps(scored[-1]))
            tmp.replace(saved)
            done.append(fold)
    print(f"CPU {time.process_time() - cpu0:.0f} s in this process (preprocessing workers not counted)", flush=True)
    if args.train_only:
        return
    if not scored:
        raise SystemExit("no fold scored yet")
    args.done = done
    res = summarise(scored)
    res["folds_scored"] = done
    res["args"] = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    (args.out / f"kfold{tag}.json").write_text(json.dumps(res, indent=1))
    md = markdown(res, args)
    (args.out / f"kfold{tag}.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
