"""``mftraj plot``: pictures of predictions, in the manner of the paper's qualitative figures.

One PNG per sample and a contact sheet, in the target's frame (metres; Argoverse at equal axes,
rotated so the target heads along +x; highway data in the road frame with the lateral axis
stretched, each sample's PNG with its error along and across the lane against time beside it): the target in red, its
neighbours in blue, observed histories as lines, the ground-truth future dashed, the model's
most probable trajectory (a K > 1 model's other trajectories thin and faint) and constant
velocity's, and the graph's edges at t (agents at most the feature radius apart) as thin grey lines.

Samples are chosen by index (``ids``), or as the ``worst`` / ``best`` by the model's FDE, or as
``lane-change``: the largest lateral displacement of the ground-truth future (more than 2 m;
turns, on Argoverse), at most one sample per target. Every FDE is the most probable trajectory's. Worst and best look at up to 20,000 samples
of the split (a seeded subset when it has more).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import DATASET_REGISTRY, ConfigError, PlotConfig, config_hash
from ..pipeline.schema import InputError
from ..pipeline.stages import store
from .baselines import predict_cv
from .device import resolve_device
from .evaluate import default_split
from .metrics import order_modes
from .reader import ShardReader
from .pairing import open_run
from .train import model_predictor

POOL = 20_000
LANE_CHANGE_M = 2.0


def _predict(reader: ShardReader, idx: np.ndarray, predict, others: bool = False) -> dict[str, np.ndarray]:
    """The model's most probable trajectory (``predict``: batch -> (pred, prob)) and constant velocity's,
    ground truth and per-sample FDE for ``idx``; with ``others``, the model's other trajectories [N, K - 1, F, 2]."""
    out = {"model": [], "cv": [], "fut": [], "fut_mask": []} | ({"others": []} if others else {})
    for b in reader.batches(idx, 256):
        blind = {k: v for k, v in b.items() if k not in ("fut", "fut_mask")}
        pred, _ = order_modes(*predict(blind))
        out["model"].append(pred[:, 0])
        if others:
            out["others"].append(pred[:, 1:])
        out["cv"].append(predict_cv({**blind, "future_steps": reader.protocol.future})[:, 0])
        out["fut"].append(b["fut"])
        out["fut_mask"].append(b["fut_mask"])
    res = {k: np.concatenate(v) for k, v in out.items()}
    last = np.where(res["fut_mask"], np.arange(res["fut"].shape[1]), -1).max(1)
    ok = last >= 0
    i = np.arange(len(idx))
    fde = np.full(len(idx), np.nan)
    fde[ok] = np.linalg.norm(res["model"][i[ok], last[ok]] - res["fut"][i[ok], last[ok]], axis=-1)
    lateral = np.full(len(idx), np.nan)
    lateral[ok] = np.abs(res["fut"][i[ok], last[ok], 1])
    return {**res, "fde": fde, "lateral": lateral}


def choose(reader: ShardReader, split: str, predict, select: str, n: int, seed: int = 0) -> np.ndarray:
    """Sample indices for ``select`` (worst, best, lane-change) among the split's scored samples."""
    pool = reader.indices(split)
    if len(pool) > POOL:
        pool = np.sort(np.random.default_rng(seed).choice(pool, POOL, replace=False))
    r = _predict(reader, pool, predict)
    scored = ~np.isnan(r["fde"])
    if select == "lane-change":
        cand = np.flatnonzero(scored & (r["lateral"] > LANE_CHANGE_M))
        order = cand[np.argsort(-r["lateral"][cand], kind="stable")]
    else:
        cand = np.flatnonzero(scored)
        order = cand[np.argsort(r["fde"][cand] * (-1 if select == "worst" else 1), kind="stable")]
    # one sample per target: consecutive frames of one vehicle would otherwise fill the sheet
    target = np.asarray(reader.a["s_uid"])[pool[order]]
    _, first = np.unique(target, return_index=True)
    return pool[order[np.sort(first)][:n]]


def draw(ax, batch: dict, j: int, model_xy: np.ndarray, cv_xy: np.ndarray, radius_m: float, title: str = "",
         stretch: bool = False, others: np.ndarray | None = None) -> None:
    """One sample on ``ax`` (batch arrays in the target frame); ``model_xy`` the most probable trajectory,
    ``others`` [K - 1, F, 2] the model's other ones.

    ``stretch``: the lateral axis is not to scale (highway samples: at an equal aspect over the
    +-40 m of a sample the lanes are flat lines and a lane change or a lateral error is invisible).
    """
    hist, mask = batch["hist"][j], batch["mask"][j]
    present = np.flatnonzero(batch["agent_mask"][j])
    at_t = [a for a in present if mask[a, -1]]
    pos = hist[at_t, -1]
    for u in range(len(at_t)):  # the graph at t
        for v in range(u + 1, len(at_t)):
            if np.linalg.norm(pos[u] - pos[v]) <= radius_m:
                ax.plot(*np.stack([pos[u], pos[v]]).T, color="0.75", lw=0.5, zorder=1)
    for a in present[::-1]:
        h = hist[a][mask[a]]
        if len(h) == 0:
            continue
        color = "tab:red" if a == 0 else "tab:blue"
        ax.plot(h[:, 0], h[:, 1], color=color, lw=2.0 if a == 0 else 1.2, zorder=3 if a == 0 else 2)
        ax.plot(h[-1, 0], h[-1, 1], "o", color=color, ms=4 if a == 0 else 3, zorder=3)
    fm = batch["fut_mask"][j]
    fut = batch["fut"][j][fm]
    ax.plot(fut[:, 0], fut[:, 1], "--", color="k", lw=1.5, label="ground truth", zorder=4)
    for m, xy in enumerate(others if others is not None else ()):
        ax.plot(xy[:, 0], xy[:, 1], "-", color="tab:green", lw=0.8, alpha=0.4, zorder=4,
                label="MFTraj, other modes" if m == 0 else None)
    ax.plot(model_xy[:, 0], model_xy[:, 1], "-", color="tab:green", lw=1.8,
            label="MFTraj" if others is None or not len(others) else "MFTraj, most probable", zorder=5)
    ax.plot(cv_xy[:, 0], cv_xy[:, 1], ":", color="tab:orange", lw=1.8, label="constant velocity", zorder=5)
    if not stretch:
        ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.25)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m, stretched)" if stretch else "y (m)")
    if title:
        ax.set_title(title, fontsize=8)


def draw_errors(ax, batch: dict, j: int, model_xy: np.ndarray, cv_xy: np.ndarray, rate_hz: float) -> None:
    """Signed error against prediction time, along the lane (x) and across it (y), MFTraj and constant velocity."""
    fm = batch["fut_mask"][j]
    t = (np.arange(len(fm)) + 1)[fm] / rate_hz
    for xy, name, color in ((model_xy, "MFTraj", "tab:green"), (cv_xy, "constant velocity", "tab:orange")):
        err = xy[fm] - batch["fut"][j][fm]
        ax.plot(t, err[:, 0], "-", color=color, lw=1.6, label=f"{name} along (x)")
        ax.plot(t, err[:, 1], "--", color=color, lw=1.2, label=f"{name} across (y)")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.grid(alpha=0.25)
    ax.set_xlabel("prediction time (s)")
    ax.set_ylabel("prediction - truth (m)")
    ax.legend(fontsize=7, loc="best")


@dataclass(frozen=True)
class PlotResult:
    """What :func:`run_plot` drew."""

    folder: Path  # OUT_DIR/plots/<name>
    files: list[Path]  # one PNG per sample, then the contact sheet
    samples: list[int]  # the samples drawn, in the order of the files


def plot_name(run: str, checkpoint: str, split: str, select: str, n: int, ids: list[int] | None = None) -> str:
    """The default folder under ``OUT_DIR/plots/``: ``<run>-<checkpoint>-<split>-<select><n>``, or
    ``<run>-<checkpoint>-ids-<i>-<j>...`` for given samples (``ids-<hash>`` beyond six), so that no
    sheet of one checkpoint, split or choice overwrites another's."""
    if ids:
        return f"{run}-{checkpoint}-ids-" + ("-".join(map(str, ids)) if len(ids) <= 6 else config_hash(list(ids))[:10])
    return f"{run}-{checkpoint}-{split}-{select}{n}"


def run_plot(out_dir: Path, run: str, checkpoint: str = "best", ids: list[int] | None = None, select: str = "worst",
             n: int = 8, split: str | None = None, name: str | None = None, device: str = "auto") -> PlotResult:
    """Figures of ``run``'s predictions: one per sample and a contact sheet."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    PlotConfig(run=run, samples=tuple(ids) if ids else None, select=select, n=n)  # its checks, before any work
    dev = resolve_device(device)
    paired = open_run(out_dir, run, checkpoint, dev)  # the run's own data variant and statistics
    model, reader = paired.model, paired.reader
    predict = model_predictor(model, dev, probabilities=True)
    split = split or default_split(reader)
    if ids:
        bad = [i for i in ids if not 0 <= i < reader.n_samples]
        if bad:
            raise ConfigError(f"--samples: no sample {bad[0]} (the folder has 0 .. {reader.n_samples - 1})")
        chosen = np.asarray(ids, dtype=np.int64)
    else:
        chosen = choose(reader, split, predict, select, n)
    if len(chosen) == 0:
        raise InputError(f"{out_dir}: no {split} samples to plot for --select {select}")
    radius = reader.manifest.preprocess_config.features.radius_m
    batch = reader.batch(chosen)
    r = _predict(reader, chosen, predict, others=True)
    highway = DATASET_REGISTRY[reader.dataset].scenario is None
    folder = Path(out_dir) / "plots" / (name or plot_name(run, checkpoint, split, select, n, ids))
    files = []
    cols = min(4, len(chosen))
    rows = -(-len(chosen) // cols)
    sheet, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.4 * rows), dpi=110, squeeze=False)
    for j, i in enumerate(chosen):
        title = f"sample {i}: FDE MFTraj {r['fde'][j]:.2f} m"
        if highway:  # the map view with a stretched lateral axis, and the errors against time beside it
            fig, (ax, ax_err) = plt.subplots(1, 2, figsize=(11, 4.5), dpi=120, width_ratios=(3, 2))
            draw_errors(ax_err, batch, j, r["model"][j], r["cv"][j], reader.rate_hz)
        else:
            fig, ax = plt.subplots(figsize=(6, 4.5), dpi=120)
        draw(ax, batch, j, r["model"][j], r["cv"][j], radius, title, stretch=highway, others=r["others"][j])
        ax.legend(fontsize=7, loc="best")
        fig.tight_layout()
        files.append(store.atomic_savefig(fig, folder / f"sample-{i}.png"))
        plt.close(fig)
        draw(axes.flat[j], batch, j, r["model"][j], r["cv"][j], radius, title, stretch=highway, others=r["others"][j])
    for ax in axes.flat[len(chosen):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7, loc="best")
    sheet.suptitle(f"{reader.dataset} {split}: {run} ({checkpoint}), {'given samples' if ids else select}; "
                   "red target, blue neighbours, grey graph at t" + ("; lateral axes stretched" if highway else ""),
                   fontsize=10)
    sheet.tight_layout()
    files.append(store.atomic_savefig(sheet, folder / "contact.png"))
    plt.close(sheet)
    return PlotResult(folder, files, [int(i) for i in chosen])

