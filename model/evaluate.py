"""``mftraj evaluate``: score predictors on a split with the paper's protocol, baselines side by side.

Any predictor is a function ``batch -> [B, K, F, 2]`` (future positions in the target's frame),
or ``batch -> (pred [B, K, F, 2], prob [B, K])`` when its K trajectories have probabilities (an
array alone counts as K equally likely ones); it gets the batch without ``fut``/``fut_mask``, so
no ground truth reaches it. Batches come in the index's order, none is dropped, the last one is
kept. Each batch's guesses are put in order of probability and added to running sums
(:class:`mftraj.model.metrics.MetricSums`): memory grows with the batch, not the split.

Every report scores constant velocity, the ridge linear fit and the ridge linear fit with
behavior features (one guess each, fit on the training split only) on the same samples; beside
a model of K > 1 guesses, also nearest futures with K guesses (``baseline_knn``). Single-guess
numbers (RMSE, minADE / minFDE / MR, ``_k1``) are the most probable guess's and are compared with
the single-guess baselines (``vs_linear_minFDE``); best-of-k numbers carry ``_k<k>`` and are
compared with the K-guess baseline only (``vs_knn_minFDE_k<K>``). ``probabilities="brier"``
scores every predictor's probabilities mapped by :func:`mftraj.model.metrics.brier_optimal` (the
same guesses in the same order, so only brier-minFDE and the calibration error change); the report
records which reading it scored. ``single_guess="weighted-mean"`` scores, under the single-guess
keys, the probability-weighted mean of a K > 1 predictor's modes instead of its most probable one
(:func:`mftraj.model.metrics.single_guess`, from the probabilities as given), ``"anchor"`` a
model's anchor mode (:func:`guess_of`); the best-of-k keys score the modes either way, and each
K > 1 predictor's ``single_guess`` says which was scored.
Output under ``OUT_DIR/eval/<name>/``: ``metrics.json``, ``metrics.md`` and ``horizon.png``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from ..config import (BASELINE_CHOICES, BASELINES, DATASET_REGISTRY, PROBABILITIES, SINGLE_GUESSES, ConfigError,
                      check_choice, guess_suffix, reading_suffix)
from ..pipeline.samples import describe_protocol
from ..pipeline.schema import InputError
from ..pipeline.stages import store
from .baselines import LinearBaseline, NearestFutures, predict_cv
from .metrics import LEADERBOARD_K, MetricSums, check_probabilities, l2_errors, order_then_map, paired_bootstrap
from .metrics import single_guess as single_guess_of
from .reader import ShardReader
from .womd_metrics import WaymoMetricSums, target_states
from .womd_metrics import markdown as womd_markdown

Predictor = Callable[[dict], np.ndarray | tuple[np.ndarray, np.ndarray]]  # pred, or (pred, prob)
HIDDEN = ("fut", "fut_mask")


def fit_linear(reader: ShardReader, batch_size: int = 512, progress: bool = False,
               features: tuple[bool, ...] = (False,)) -> LinearBaseline | list[LinearBaseline]:
    """The linear baseline fit on the training split of ``reader``; with ``features=(False, True)``
    the fit without and the fit with behavior features, in one pass over the training split."""
    train = reader.indices("train")
    if len(train) == 0:
        raise InputError(f"{reader.out_dir}: no training samples to fit the linear baseline on")
    fits = [LinearBaseline(features=f) for f in features]
    for b in tqdm(reader.batches(train, batch_size), total=-(-len(train) // batch_size), desc="fit linear",
                  disable=not progress):
        for lin in fits:
            lin.partial_fit(b)
    fits = [lin.finish() for lin in fits]
    return fits[0] if features == (False,) else fits


def default_split(reader: ShardReader) -> str:
    """``test`` when its samples have a future to score against, else ``val`` (Argoverse's test has none)."""
    test = reader.indices("test")
    has_future = len(test) and reader.batch(test[:256])["fut_mask"].any()
    reader.release()
    return "test" if has_future else "val"


def fit_knn(reader: ShardReader, k: int, bank: int = 100_000, seed: int = 0, batch_size: int = 512,
            progress: bool = False) -> NearestFutures:
    """The nearest-futures baseline of ``k`` guesses, its bank from at most ``bank`` training samples
    (a seeded subset of the training split when it has more: the bank's memory is bounded)."""
    train = reader.indices("train")
    if len(train) > bank:
        train = np.sort(np.random.default_rng(seed).choice(train, bank, replace=False))
    knn = NearestFutures(k)
    for b in tqdm(reader.batches(train, batch_size), total=-(-len(train) // batch_size), desc="fit nearest futures",
                  disable=not progress):
        knn.partial_fit(b)
    return knn.finish()


def check_reading(predictors: dict[str, Predictor], probabilities: str) -> dict[str, bool]:
    """Which predictors' probabilities are mapped for brier already (their ``brier_read``); a
    :class:`ConfigError` if one is to be read as ``given``: they are not the given ones."""
    check_choice(probabilities, PROBABILITIES, "probabilities")
    mapped = {name: bool(getattr(fn, "brier_read", False)) for name, fn in predictors.items()}
    if probabilities == "given" and any(mapped.values()):
        name = next(n for n, m in mapped.items() if m)
        raise ConfigError(f"{getattr(predictors[name], 'path', name)}: its probabilities are mapped for brier-minFDE "
                          "(mftraj predict --probabilities brier), not given; score it with --probabilities brier, "
                          "which reads the baselines' the same way and the file's as they are")
    return mapped


def score(reader: ShardReader, idx: np.ndarray, predictors: dict[str, Predictor], batch_size: int = 256,
          progress: bool = False, probabilities: str = "given", single_guess: str = "most-probable") -> dict[str, dict]:
    """Metrics of every predictor on samples ``idx``: the keys of
    :meth:`mftraj.model.metrics.MetricSums.result` (the most probable guess's RMSE by second, minADE,
    minFDE, MR, the leaderboard's ``_k1`` keys; for K > 1 the best-of-k keys), and, for paired
    comparisons, ``per_sample_FDE`` and ``per_sample_minFDE`` (most probable guess, best of all K).
    ``probabilities``: ``given``, or ``brier`` to score each predictor's probabilities through
    :func:`~mftraj.model.metrics.brier_optimal` (but a predictor whose ``brier_read`` attribute is
    true, whose probabilities are mapped already; such a predictor is refused with ``given``, since
    its probabilities are not the given ones). The guesses are ranked by the probabilities as the
    predictor gave them, then mapped (:func:`~mftraj.model.metrics.order_then_map`). On Waymo Open
    Motion also ``challenge``, the challenge's minADE / minFDE / miss rate / mAP at 3, 5 and 8 s by agent
    type (:class:`mftraj.model.womd_metrics.WaymoMetricSums`, of the K modes). ``single_guess``:
    what a K > 1 predictor's single-guess keys score, its most probable mode, the weighted mean of
    its modes (by the probabilities it gave, before any ``brier`` map) or its anchor mode
    (:func:`guess_of`); each K > 1 predictor's ``single_guess`` says which was scored."""
    mapped = check_reading(predictors, probabilities)
    check_choice(single_guess, SINGLE_GUESSES, "single guess")
    sums: dict[str, MetricSums] = {}
    F = reader.protocol.future
    # Waymo Open Motion: also the challenge's metrics, which need the targets' headings and speeds
    # from the tracks (a derived missing-frame set keeps only its windows' history there)
    spec = DATASET_REGISTRY.get(getattr(reader, "dataset", None))  # a reader-like object may name none
    challenge = bool(spec and spec.challenge_metrics) and not getattr(reader, "derived", True) and F >= 80
    wsums: dict[str, WaymoMetricSums] = {}
    ctx = target_states(reader.out_dir, reader.manifest.chunks, idx, F) if challenge else {}
    at = 0
    for b in tqdm(reader.batches(idx, batch_size), total=-(-len(idx) // batch_size), desc="evaluate",
                  disable=not progress):
        blind = {k: v for k, v in b.items() if k not in HIDDEN}
        blind["future_steps"] = F
        for name, fn in predictors.items():
            got = fn(blind)
            pred = np.asarray(got[0] if isinstance(got, tuple) else got)
            if pred.ndim != 4 or pred.shape[0] != len(b["index"]) or pred.shape[2:] != (F, 2):
                raise ValueError(f"predictor {name} returned shape {pred.shape}, expected [B, K, {F}, 2]")
            n, k = pred.shape[:2]
            if name in sums and sums[name].k != k:
                raise ValueError(f"predictor {name} returned {k} trajectories, {sums[name].k} before")
            prob = np.asarray(got[1], dtype=np.float64) if isinstance(got, tuple) else np.full((n, k), 1.0 / k)
            prob = check_probabilities(prob, n, k, f"predictor {name}")
            fut = b["fut"].astype(np.float64)
            guess = guess_of(fn, k, single_guess)
            one = None  # the most probable mode: column 0 once ordered
            if guess != "most-probable":  # from the network's own mode order and given probabilities
                if guess == "weighted-mean" and mapped[name]:
                    raise ConfigError(f"predictor {name}: its probabilities are mapped for brier-minFDE, so they "
                                      "cannot weight a weighted-mean single guess; score the file of given ones")
                one = np.linalg.norm(single_guess_of(pred, prob, guess) - fut, axis=-1)
            # a file mapped by predict is read as it is; sorted by its own (mapped) probabilities
            pred, prob = order_then_map(pred, prob, brier=probabilities == "brier" and not mapped[name])
            sums.setdefault(name, MetricSums(k, F, guess)).add(
                l2_errors(pred.astype(np.float64), fut), prob, b["fut_mask"], one)
            if challenge:  # the errors back in the scene frame (scene = origin + local @ rotation.T)
                local = pred.astype(np.float64) - b["fut"].astype(np.float64)[:, None]
                sl = slice(at, at + n)
                wsums.setdefault(name, WaymoMetricSums(k)).add(
                    np.einsum("bkfi,bji->bkfj", local, b["rotation"]), b["fut_mask"], ctx["heading"][sl],
                    ctx["speed"][sl], ctx["agent_type"][sl], prob, ctx["trajectory_type"][sl])
        at += len(b["index"])
    out = {}
    for name in predictors:
        acc = sums.get(name) or MetricSums(1, F)
        out[name] = {**acc.result(reader.rate_hz), "per_sample_FDE": acc.fde, "per_sample_minFDE": acc.min_fde}
        if name in wsums:
            out[name]["challenge"] = wsums[name].result()
    return out


def guess_of(predictor: Predictor, k: int, single_guess: str) -> str:
    """The single guess a predictor of ``k`` guesses is scored by when ``single_guess`` is asked for:
    ``anchor`` only where the predictor says its guess 0 is one (``anchor_mode``, set by
    :func:`mftraj.model.train.model_predictor` for a model trained with ``anchor_weight`` > 0),
    the most probable guess of the others; one guess is that guess."""
    if k == 1 or (single_guess == "anchor" and not getattr(predictor, "anchor_mode", False)):
        return "most-probable"
    return single_guess


@dataclass(frozen=True)
class EvaluateResult:
    """What :func:`run_evaluate` wrote: the report folder and its ``metrics.json``.

    ``metrics``: the dataset, split and rate; each predictor's metrics at the top level when there
    is exactly one model (else under its name), the baselines under ``baseline_cv`` /
    ``baseline_linear`` / ``baseline_linear_features``.
    """

    folder: Path  # OUT_DIR/eval/<name>
    metrics: dict
    # each predictor's scores with its per-sample errors (``per_sample_FDE``, ``per_sample_minFDE``),
    # for pooling several runs' errors (``mftraj ablate --seeds``)
    scores: dict | None = None


def compare(reader: ShardReader, predictors: dict[str, Predictor] | None = None, split: str | None = None,
            baselines: tuple[str, ...] = BASELINES, knn_modes: int | None = None, progress: bool = True,
            probabilities: str = "given", single_guess: str = "most-probable") -> tuple[str, dict[str, dict]]:
    """``(split, scores)``: :func:`score` of ``predictors`` and the baselines on a split (default
    :func:`default_split`), each model's paired bootstrap against them under ``vs_linear_minFDE`` (and
    ``vs_knn_minFDE_k<K>``), the per-sample errors kept. What ``mftraj evaluate`` and
    :meth:`mftraj.Folder.score` report; see :func:`run_evaluate` for the arguments."""
    if any(b not in BASELINE_CHOICES for b in baselines):
        raise ConfigError(f"baselines: choose from {', '.join(BASELINE_CHOICES)}, got {', '.join(baselines)}")
    split = split or default_split(reader)
    idx = reader.indices(split)
    if len(idx) == 0:
        raise InputError(f"{reader.out_dir}: no {split} samples to evaluate")
    preds = dict(predictors or {})
    if "cv" in baselines:
        preds["baseline_cv"] = predict_cv
    linear = tuple(b for b in ("linear", "linear_features") if b in baselines)
    if linear:
        fits = fit_linear(reader, progress=progress, features=tuple(b == "linear_features" for b in linear))
        preds |= {f"baseline_{b}": fit.predict for b, fit in zip(linear, fits)}
    knn_k = knn_modes if knn_modes and knn_modes > 1 else (LEADERBOARD_K if "knn" in baselines else None)
    if knn_k:
        preds["baseline_knn"] = fit_knn(reader, knn_k, progress=progress).predict
    scores = score(reader, idx, preds, progress=progress, probabilities=probabilities, single_guess=single_guess)
    if scores[next(iter(scores))]["n_scored"] == 0:
        raise InputError(f"{reader.out_dir}: the {split} split has no samples with an observed future to score")
    # is a model's edge over a baseline more than the noise of these samples? Like with like: the
    # most probable guess against the one-guess linear fit, the best of K against the K nearest futures
    for k in (k for k in scores if not k.startswith("baseline_")):
        if "baseline_linear" in scores:
            scores[k]["vs_linear_minFDE"] = paired_bootstrap(scores["baseline_linear"]["per_sample_FDE"],
                                                             scores[k]["per_sample_FDE"])
        if knn_k and scores[k]["k"] == knn_k:
            scores[k][f"vs_knn_minFDE_k{knn_k}"] = paired_bootstrap(scores["baseline_knn"]["per_sample_minFDE"],
                                                                    scores[k]["per_sample_minFDE"])
    return split, scores


def metrics_record(dataset: str, rate_hz: float, split: str, scores: dict[str, dict], probabilities: str = "given",
                   single_guess: str = "most-probable") -> dict:
    """What ``metrics.json`` holds for :func:`compare`'s scores (the per-sample errors left out)."""
    scores = {k: {m: v for m, v in s.items() if not m.startswith("per_sample_")} for k, s in scores.items()}
    models = [k for k in scores if not k.startswith("baseline_")]
    result: dict = {"dataset": dataset, "split": split, "rate_hz": rate_hz, "probabilities": probabilities,
                    "single_guess": single_guess}
    if len(models) == 1:
        result.update(scores[models[0]])
        result["model"] = models[0]
    else:
        result.update({k: scores[k] for k in models})
    result.update({k: v for k, v in scores.items() if k.startswith("baseline_")})
    return result


def report_name(stem: str, split: str, hide: tuple[str, ...] = (), annotations: Path | None = None,
                probabilities: str = "given", single_guess: str = "most-probable") -> str:
    """A report folder's default name: ``stem`` (what is scored: ``<run>-<checkpoint>``, ``baselines``,
    ``predictions-<file stem>``) and everything else that changes its numbers, so that no report
    overwrites another: ``<stem>-<split>[-no-<input>...][-annotations-<file stem>][-brier][-weighted-mean | -anchor]``."""
    return (f"{stem}-{split}" + "".join(f"-no-{h}" for h in hide)
            + (f"-annotations-{Path(annotations).stem}" if annotations else "") + reading_suffix(probabilities)
            + guess_suffix(single_guess))


def run_evaluate(out_dir: Path, predictors: dict[str, Predictor] | None = None, split: str | None = None,
                 name: str | None = None, baselines: tuple[str, ...] = BASELINES, knn_modes: int | None = None,
                 progress: bool = True, reader: ShardReader | None = None,
                 probabilities: str = "given", single_guess: str = "most-probable") -> EvaluateResult:
    """Score ``predictors`` (and the baselines) on a split; write metrics.json, metrics.md, horizon.png.

    ``knn_modes``: the guesses of the nearest-futures baseline, scored when it is above 1 or
    ``baselines`` names ``knn`` (default there: 6); pass a K > 1 model's K to score it beside that model.
    ``reader``: the folder's reader when the caller has one (or one whose futures come from elsewhere,
    :class:`mftraj.model.annotations.AnnotatedReader`); default ``ShardReader(out_dir)``.
    ``probabilities``: how every predictor's probabilities are read (:func:`score`), recorded in metrics.json.
    ``name``: the report folder under ``OUT_DIR/eval/``; default :func:`report_name` of ``baselines``;
    ``single_guess``: what the single-guess keys of a K > 1 predictor score (:func:`score`), recorded
    in metrics.json (top level and each K > 1 predictor's ``single_guess``) and metrics.md.
    """
    if any(b not in BASELINE_CHOICES for b in baselines):
        raise ConfigError(f"baselines: choose from {', '.join(BASELINE_CHOICES)}, got {', '.join(baselines)}")
    check_reading(predictors or {}, probabilities)  # score's refusal, before the baselines are fit
    check_choice(single_guess, SINGLE_GUESSES, "single guess")
    reader = reader or ShardReader(out_dir)
    split, scores = compare(reader, predictors, split, baselines, knn_modes, progress, probabilities, single_guess)
    result = metrics_record(reader.dataset, reader.rate_hz, split, scores, probabilities, single_guess)
    protocol = describe_protocol(reader.manifest.preprocess_config.samples, reader.dataset, reader.rate_hz)
    result["protocol"] = protocol
    folder = Path(out_dir) / "eval" / (name or report_name("baselines", split, probabilities=probabilities,
                                                                single_guess=single_guess))
    store.atomic_write_json(folder / "metrics.json", result)
    store.atomic_write_bytes(folder / "metrics.md", markdown_table(scores, split, reader.dataset, probabilities,
                                                                      protocol, single_guess=single_guess).encode())
    plot_horizon(scores, reader.rate_hz, folder / "horizon.png")
    return EvaluateResult(folder, result, scores)


@dataclass(frozen=True)
class Scores:
    """Predictors scored beside the baselines on one split (:meth:`mftraj.Folder.score`): the numbers
    of ``mftraj evaluate``'s ``metrics.md``, without writing a report.

    ``scores[name]``: the keys of :meth:`mftraj.model.metrics.MetricSums.result` (``minADE``,
    ``minFDE``, ``MR``, ``rmse`` by second, ...), a model's paired bootstrap against the linear fit
    under ``vs_linear_minFDE``, and the per-sample errors ``per_sample_FDE`` / ``per_sample_minFDE``.
    In a notebook the object shows as its table.
    """

    dataset: str
    split: str
    rate_hz: float
    scores: dict[str, dict]
    probabilities: str = "given"
    single_guess: str = "most-probable"
    protocol: str | None = None  # the folder's protocol, as metrics.json and metrics.md name it (describe_protocol)

    def __getitem__(self, name: str) -> dict:
        return self.scores[name]

    def table(self) -> str:
        """The markdown table of ``mftraj evaluate`` (one row per predictor, then each model's paired edge)."""
        return markdown_table(self.scores, self.split, self.dataset, self.probabilities, self.protocol,
                              single_guess=self.single_guess)

    def to_dict(self) -> dict:
        """What ``mftraj evaluate`` writes to ``metrics.json`` for these scores (JSON-ready)."""
        record = metrics_record(self.dataset, self.rate_hz, self.split, self.scores, self.probabilities, self.single_guess)
        return {**record, "protocol": self.protocol} if self.protocol is not None else record

    def _repr_markdown_(self) -> str:
        return self.table()

    def __str__(self) -> str:
        return self.table()


def markdown_table(scores: dict[str, dict], split: str, dataset: str, probabilities: str = "given",
                   protocol: str | None = None, single_guess: str = "most-probable") -> str:
    """One row per predictor: RMSE at each second, minADE, minFDE, MR (the most probable trajectory),
    samples and how many of them were scored (an observed last future step); when a predictor gives
    several trajectories, also K and the best of the 6 most probable: minFDE, MR, brier-minFDE, the top-1 hit rate and the probabilities' expected calibration
    error. Then each model's paired edges."""
    secs = max(len(s["rmse"]) for s in scores.values())
    multi = any(s["k"] > 1 for s in scores.values())
    extra = ["K", "minFDE K=6 (m)", "MR K=6 (%)", "brier-minFDE K=6 (m)", "top-1 hit K=6 (%)", "ECE K=6"] if multi else []
    # scored: the samples with an observed last future step, over which minADE / minFDE / MR are taken
    head = [f"RMSE {k + 1}s (m)" for k in range(secs)] + ["minADE (m)", "minFDE (m)", "MR (%)"] + extra + ["samples",
                                                                                                           "scored"]
    lines = [f"{dataset}, {split} split" + (f"; protocol: {protocol}" if protocol else ""), "",
             "| predictor | " + " | ".join(head) + " |",
             "|---" * (len(head) + 1) + "|"]
    for name, s in scores.items():
        cells = [f"{v:.2f}" for v in s["rmse"]] + [f"{s['minADE']:.2f}", f"{s['minFDE']:.2f}", f"{100 * s['MR']:.1f}"]
        if multi:
            cells += [str(s["k"])] + ([f"{s['minFDE_k6']:.2f}", f"{100 * s['MR_k6']:.1f}", f"{s['brier_minFDE_k6']:.2f}",
                                       f"{100 * s['top1_hit_k6']:.1f}", f"{s['ece_k6']:.3f}"]
                                      if "minFDE_k6" in s else ["-"] * 5)
        lines.append(f"| {name} | " + " | ".join(cells + [str(s["n_samples"]), str(s["n_scored"])]) + " |")
    for name, s in scores.items():
        if 1 < s["k"] < LEADERBOARD_K:  # its best of k is not a best of six: its own line, named by its k
            k = s["k"]
            lines.append(f"\n{name} gives {k} trajectories, not 6: its K=6 cells are empty; the best of its {k}: "
                         f"minFDE {s[f'minFDE_k{k}']:.2f} m, MR {100 * s[f'MR_k{k}']:.1f} %, brier-minFDE "
                         f"{s[f'brier_minFDE_k{k}']:.2f} m (metrics.json: _k{k}), comparable only with other bests of {k}")
    if multi:
        one = {"most-probable": "the most probable trajectory",
               "weighted-mean": "the single guess weighted-mean (the probability-weighted mean of the trajectories)",
               "anchor": "the single guess anchor (a model's mode 0, trained on every sample as a K=1 model's "
                         "one mode; the most probable trajectory of a predictor without one)"}[single_guess]
        lines.append(f"\nRMSE, minADE, minFDE and MR: {one} of each predictor (the "
                     "leaderboard's K=1); K=6: the best of its 6 most probable, compared only with each other. "
                     "ECE: expected calibration error of those 6 probabilities (0: a trajectory given p is the "
                     "best one with frequency p).")
        if probabilities == "brier":
            lines.append("\nProbabilities read for brier-minFDE (--probabilities brier): each predictor's mapped to "
                         "those that minimise brier-minFDE's expected term; sharper than calibrated, the same order.")
    for name, s in scores.items():
        if "challenge" in s:
            lines += womd_markdown(name, s["challenge"])
    for name, s in scores.items():
        if "vs_linear_minFDE" in s:
            b = s["vs_linear_minFDE"]
            lines.append(f"\n{name}: linear minus model minFDE {b['mean']:+.2f} m, paired bootstrap 95 % interval "
                         f"[{b['ci95'][0]:+.2f}, {b['ci95'][1]:+.2f}] m; the model is closer on "
                         f"{100 * b['share_positive']:.0f} % of the samples")
        for key in (k for k in s if k.startswith("vs_knn_minFDE_k")):
            b, k = s[key], key.rsplit("_k", 1)[1]
            lines.append(f"\n{name}: nearest futures minus model minFDE, best of {k} each, {b['mean']:+.2f} m, paired "
                         f"bootstrap 95 % interval [{b['ci95'][0]:+.2f}, {b['ci95'][1]:+.2f}] m; the model is closer "
                         f"on {100 * b['share_positive']:.0f} % of the samples")
    return "\n".join(lines) + "\n"


def plot_horizon(scores: dict[str, dict], rate_hz: float, path: Path) -> None:
    """RMSE of the most probable trajectory against prediction horizon for every predictor (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    for name, s in scores.items():
        r = np.asarray(s["rmse_by_step"])
        ax.plot(np.arange(1, len(r) + 1) / rate_hz, r, label=name, marker=".")
    ax.set_xlabel("prediction horizon (s)")
    ax.set_ylabel("RMSE (m)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    store.atomic_savefig(fig, path)
    plt.close(fig)
