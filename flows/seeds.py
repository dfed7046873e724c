"""One training recipe over several seeds (``mftraj train --seeds N``): the mean and spread of its
validation numbers, so that no number rests on one seed.

The seed moves a run's validation minFDE by 0.2-0.4 m on the 200 validation scenes of the real
Argoverse 1 excerpt (issue 42), as much as many of the options compared there; a recipe read from
one run says as much about its seed as about the recipe. Each seed is a run of its own, seeds
``cfg.seed`` to ``cfg.seed + N - 1``: the first is ``OUT_DIR/runs/<run>`` (the run ``mftraj train``
without ``--seeds`` would write), each other seed S ``<run>-s<S>``, the names ``mftraj robustness
--seeds`` and ``mftraj ablate --seeds`` give, so that one reuses the runs the other trained. The
summary, of each run's ``best.pt`` epoch, goes to ``OUT_DIR/seeds/<run>.json`` and ``.md``.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import ModelConfig, TrainConfig
from ..model.train import TrainResult, run_train
from ..pipeline.stages import store

# the validation keys summarised, where every run has them (the _k6 ones: K > 1 models)
SEED_KEYS = ("val_minADE", "val_minFDE", "val_MR", "val_minFDE_k6", "val_MR_k6", "val_brier_minFDE_k6")


@dataclass(frozen=True)
class SeedsResult:
    """What :func:`train_seeds` did: each seed's run and the summary written to ``path`` (JSON)."""

    runs: list[TrainResult]
    summary: dict
    path: Path


def best_line(res: TrainResult) -> dict:
    """The metrics.jsonl line of the epoch ``best.pt`` holds (the last one if none was chosen by validation)."""
    e = res.best.get("epoch", -1)
    return res.epochs[e - 1] if 1 <= e <= len(res.epochs) else res.epochs[-1]


def seed_summary(lines: list[dict], keys: tuple[str, ...] = SEED_KEYS) -> dict[str, dict]:
    """Per key that every line has: the values in seed order, their mean, the sample standard
    deviation over seeds (None for one seed: one run gives no spread), min and max."""
    out = {}
    for key in keys:
        if not lines or any(key not in ln for ln in lines):
            continue
        v = np.array([float(ln[key]) for ln in lines])
        out[key] = {"values": v.tolist(), "mean": float(v.mean()), "sd": float(v.std(ddof=1)) if len(v) > 1 else None,
                    "min": float(v.min()), "max": float(v.max())}
    return out


def markdown(name: str, seeds: list[int], summary: dict[str, dict]) -> str:
    lines = [f"run {name}, seeds {', '.join(map(str, seeds))} (best.pt of each, validation split)", "",
             "| metric | mean | sd over seeds | min | max | per seed |", "|---|---|---|---|---|---|"]
    for key, s in summary.items():
        pct = 100.0 if key.startswith("val_MR") else 1.0  # miss rates in per cent, as the evaluate tables
        sd = "-" if s["sd"] is None else f"{pct * s['sd']:.3f}"
        lines.append(f"| {key} | {pct * s['mean']:.3f} | {sd} | {pct * s['min']:.3f} | {pct * s['max']:.3f} | "
                     + ", ".join(f"{pct * v:.3f}" for v in s["values"]) + " |")
    return "\n".join(lines) + "\n\nMR in per cent, distances in metres; sd: the sample standard deviation (N - 1).\n"


def train_seeds(out_dir: Path, model_cfg: ModelConfig | None, cfg: TrainConfig, seeds: int, run: str | None = None,
                resume: bool = False, device: str = "auto", progress: bool = True) -> SeedsResult:
    """Train the recipe once per seed (``<run>`` for the first, ``<run>-s<seed>`` for the others, each as
    :func:`mftraj.model.train.run_train` would, ``resume`` resuming each) and write the summary over
    seeds of their ``best.pt`` epochs."""
    if seeds < 1:
        raise ValueError(f"seeds: at least 1, got {seeds}")
    name = run or time.strftime("%Y%m%d-%H%M%S")
    order = list(range(cfg.seed, cfg.seed + seeds))
    names = [name] + [f"{name}-s{s}" for s in order[1:]]
    runs = [run_train(out_dir, model_cfg, dataclasses.replace(cfg, seed=s), run=n, resume=resume,
                      device=device, progress=progress) for s, n in zip(order, names)]
    summary = seed_summary([best_line(r) for r in runs if r.epochs])
    doc = {"run": name, "seeds": order, "runs": [r.run for r in runs],
           "best_epochs": [r.best.get("epoch") for r in runs], "summary": summary}
    path = Path(out_dir) / "seeds" / f"{name}.json"
    store.atomic_write_json(path, doc)
    store.atomic_write_bytes(path.with_suffix(".md"), markdown(name, order, summary).encode())
    return SeedsResult(runs, summary, path)
