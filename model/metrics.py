"""The paper's metrics, with explicit masks for missing future steps, accumulated batch by batch.

* NGSIM / highD / MoCAD (Table 2): RMSE in metres at the end of each second,
  ``sqrt(sum_i m_ik ||yhat_ik - y_ik||^2 / sum_i m_ik)`` over all samples, k = rate, 2 rate, ...
* Argoverse (Table 1): minADE / minFDE over K guesses (the guess with the lowest FDE is chosen and
  its ADE reported) and MR, the share of samples whose minFDE exceeds 2.0 m.
* Argoverse 2's leaderboard (:func:`ranked_metrics`): the same three over the k most probable
  guesses (k = 1 and k = 6), and brier-minFDE at k = 6.
* Whether the probabilities mean what they say: the expected calibration error of the k most
  probable guesses' probabilities (:func:`calibration_error`), and, since brier-minFDE's term is not
  a proper score, the probabilities that minimise its expectation (:func:`brier_optimal`).

A predictor's K guesses are put in order of probability first (:func:`order_modes`), so mode 0 is
the most probable. Every single-guess number (RMSE, minADE / minFDE / MR without a suffix, the
``_k1`` keys) is that mode's, or, when asked for, the probability-weighted mean of the K modes
(:func:`single_guess`: the guess of least expected L2 error if the probabilities are right) or a
model's anchor mode; a best-of-k number carries ``_k<k>`` in its name and always scores the modes themselves
(:class:`MetricSums`). Nothing here holds an [N, K, F] array over a split: :class:`MetricSums`
keeps sums and two scalars per scored sample, :func:`paired_bootstrap` draws its resamples in
blocks of bounded size.
"""

from __future__ import annotations

import numpy as np

from ..config import SINGLE_GUESSES, check_choice

MISS_THRESHOLD_M = 2.0
BOOTSTRAP_BLOCK = 1 << 21  # resample draws held at once: 2 M int64 indices and their 2 M values, 32 MB
LEADERBOARD_K = 6  # Argoverse 2's best-of-k
CALIBRATION_BINS = 10  # equal-width bins of p for the expected calibration error


def l2_errors(pred: np.ndarray, fut: np.ndarray) -> np.ndarray:
    """Euclidean errors [N, K, F] of predictions [N, K, F, 2] against the truth [N, F, 2]."""
    return np.linalg.norm(pred - fut[:, None], axis=-1)


def order_modes(pred: np.ndarray, prob: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``pred`` [N, K, ...] and ``prob`` [N, K] with each sample's guesses in order of falling
    probability (ties keep the earlier guess, as the official ranking does): mode 0 is the most probable."""
    order = np.argsort(-np.asarray(prob), axis=1, kind="stable")
    rows = np.arange(len(order))[:, None]
    return pred[rows, order], prob[rows, order]


def order_then_map(pred: np.ndarray, prob: np.ndarray, brier: bool) -> tuple[np.ndarray, np.ndarray]:
    """:func:`order_modes` by the given probabilities, then, with ``brier``, :func:`brier_optimal`
    of them: the guesses keep the order of the probabilities the predictor gave. Mapping first would
    rank the guesses it sets to 0 (tied) by their index, and so choose another six of K > 6."""
    pred, prob = order_modes(pred, prob)
    return pred, (brier_optimal(prob) if brier else prob)


def single_guess(pred: np.ndarray, prob: np.ndarray, how: str = "most-probable") -> np.ndarray:
    """One trajectory [N, F, 2] of the K guesses ``pred`` [N, K, F, 2] with probabilities ``prob`` [N, K].

    ``most-probable``: the guess of the highest probability (ties: the earlier, as :func:`order_modes`);
    ``weighted-mean``: sum_k p_k pred_k with p normalised to sum to 1 per sample. Of all single
    answers the weighted mean has the least expected squared error at every step if the future is one
    of the modes with the given probabilities; it need not lie on any mode (between two modes that
    split a turn from going straight it is neither). ``anchor``: guess 0 in the order given, which
    means something only for a model whose mode 0 is trained as an anchor (``anchor_weight`` > 0)
    and whose guesses are not yet put in order of probability."""
    check_choice(how, SINGLE_GUESSES, "single guess")
    if how == "anchor":
        return pred[:, 0]
    p = np.asarray(prob, dtype=np.float64)
    if how == "most-probable":
        return pred[np.arange(len(pred)), np.argmax(p, axis=1)]  # argmax: the first of ties
    p = p / p.sum(1, keepdims=True)
    return np.einsum("nk,nkfd->nfd", p, pred.astype(np.float64))


def rmse_by_step(err: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """RMSE [F] of the first guess: errors [N, K, F] (or [N, F]), mask [N, F]; NaN where no sample.

    The first guess is the most probable one once the guesses are ordered (:func:`order_modes`)."""
    e = err[:, 0] if err.ndim == 3 else err
    n = mask.sum(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt((np.where(mask, e, 0.0) ** 2).sum(0) / n)


def rmse_at_seconds(err: np.ndarray, mask: np.ndarray, rate_hz: float) -> list[float]:
    """RMSE at the end of each whole second of the horizon (steps rate, 2 rate, ...)."""
    return seconds(rmse_by_step(err, mask), rate_hz)


def seconds(per_step: np.ndarray, rate_hz: float) -> list[float]:
    """The values of ``per_step`` [F] at the end of each whole second (steps rate, 2 rate, ...)."""
    steps = int(round(rate_hz))
    return [float(per_step[k - 1]) for k in range(steps, len(per_step) + 1, steps)]


def paired_bootstrap(a: np.ndarray, b: np.ndarray, n: int = 10_000, seed: int = 0,
                     block: int = BOOTSTRAP_BLOCK) -> dict[str, float]:
    """Mean of ``a - b`` over paired samples and its 95 % percentile bootstrap interval.

    The ``n`` resamples of the N differences are drawn from one generator seeded by ``seed``, in
    the order of an [n, N] matrix of indices, but at most ``block`` indices at a time: whole
    resamples when N <= ``block``, else each resample in pieces of ``block``. The generator's
    stream does not depend on how it is cut, so the interval is the one of the whole matrix
    (bit for bit when N <= ``block``), in O(n + block) memory instead of O(n N).
    """
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    N = len(d)
    if N == 0:
        return {"mean": float("nan"), "ci95": [0.0, 0.0], "share_positive": float("nan")}
    rng = np.random.default_rng(seed)
    means = np.empty(n)
    rows = block // N
    if rows:
        for i in range(0, n, rows):
            r = min(rows, n - i)
            means[i : i + r] = d[rng.integers(0, N, (r, N))].mean(1)
    else:
        for i in range(n):
            total = 0.0
            for j in range(0, N, block):
                total += d[rng.integers(0, N, min(block, N - j))].sum()
            means[i] = total / N
    return {"mean": float(d.mean()), "ci95": [float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))],
            "share_positive": float((d > 0).mean())}


def min_ade_fde(err: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    """minADE, minFDE and MR over the samples whose last future step is observed.

    ``err`` [N, K, F], ``mask`` [N, F]. The guess with the lowest final error is chosen per sample,
    and its mean error over the observed steps is its ADE.
    """
    valid = mask[:, -1]
    e, m = err[valid], mask[valid]
    if len(e) == 0:
        return {"minADE": float("nan"), "minFDE": float("nan"), "MR": float("nan"), "n_scored": 0}
    fde = e[:, :, -1]  # [N, K]
    best = fde.argmin(1)
    rows = np.arange(len(e))
    ade = (np.where(m, e[rows, best], 0.0)).sum(1) / m.sum(1)
    min_fde = fde[rows, best]
    return {"minADE": float(ade.mean()), "minFDE": float(min_fde.mean()),
            "MR": float((min_fde > MISS_THRESHOLD_M).mean()), "n_scored": len(e)}


def check_probabilities(prob: np.ndarray, n: int, k: int, name: str = "predictor") -> np.ndarray:
    """``prob`` as float64 [n, k], or a one-line ValueError naming the first bad sample.

    Like the official ``_compute_brier_score``, every value must lie in [0, 1]; a row must also not
    sum to 0, since it is normalised afterwards.
    """
    p = np.asarray(prob, dtype=np.float64)
    if p.shape != (n, k):
        raise ValueError(f"{name}: probabilities of shape {p.shape}, expected [{n}, {k}] (one per trajectory)")
    bad = ~np.isfinite(p).all(1) | (p < 0).any(1) | (p > 1).any(1) | (p.sum(1) <= 0)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{name}: sample {i} has probabilities {p[i].tolist()}; each must lie in [0, 1], "
                         "and not all may be 0")
    return p


def ranked_per_sample(err: np.ndarray, prob: np.ndarray, mask: np.ndarray, k: int) -> dict[str, np.ndarray]:
    """Per scored sample, over the ``k`` most probable guesses: ``ade``, ``fde`` (the best guess's),
    ``brier`` (its brier-minFDE) and ``hit`` (the most probable guess is a best one), each [N'];
    ``p`` [N', k'] the kept probabilities (normalised, most probable first) and ``won`` [N'] the
    column of the best guess among them; see :func:`ranked_metrics` for the rules."""
    valid = mask[:, -1]
    e, m = err[valid], mask[valid]
    p = check_probabilities(prob, len(err), err.shape[1])[valid]
    top = np.argsort(-p, axis=1, kind="stable")[:, :k]  # [N', k'], most probable first
    rows = np.arange(len(e))[:, None]
    fde = e[rows, top, -1]  # [N', k']
    pk = p[rows, top]
    pk = pk / pk.sum(1, keepdims=True)
    j = fde.argmin(1)
    r = np.arange(len(e))
    best = top[r, j]
    ade = np.where(m, e[r, best], 0.0).sum(1) / m.sum(1)
    min_fde = fde[r, j]
    return {"ade": ade, "fde": min_fde, "brier": min_fde + (1.0 - pk[r, j]) ** 2, "hit": fde[:, 0] <= min_fde,
            "p": pk, "won": j}


def calibration_bins(p: np.ndarray, won: np.ndarray, bins: int = CALIBRATION_BINS) -> np.ndarray:
    """[bins, 3] sums over every (sample, guess) probability of ``p`` [N, k]: how many fell in each
    equal-width bin of p, their summed p and how many of them were the sample's best guess (column
    ``won`` [N]). Sums, so that batches add up (:class:`MetricSums`)."""
    p = np.asarray(p, dtype=np.float64)
    hit = np.arange(p.shape[1]) == np.asarray(won)[:, None]
    b = np.minimum((p * bins).astype(np.int64), bins - 1).ravel()
    return np.stack([np.bincount(b, minlength=bins), np.bincount(b, p.ravel(), bins),
                     np.bincount(b, hit.ravel(), bins)], 1).astype(np.float64)


def calibration_error(sums: np.ndarray) -> float:
    """Expected calibration error from :func:`calibration_bins`' sums: over the bins, the share of
    probabilities in the bin times |their mean p - how often those guesses were the best|. 0: a guess
    given p is the best one with frequency p; it says nothing of how sharp the probabilities are."""
    n = sums[:, 0]
    if n.sum() == 0:
        return float("nan")
    used = n > 0
    return float(np.sum(np.abs(sums[used, 1] - sums[used, 2])) / n.sum())


def brier_optimal(prob: np.ndarray) -> np.ndarray:
    """The probabilities [N, K] that minimise brier-minFDE's expected term given ``prob`` [N, K].

    If guess k is the best one with probability q_k, the expected term of answering p is
    sum_k q_k (1 - p_k)^2. That is not a proper score: it is least not at p = q but at
    p_k = max(0, 1 - c / q_k), c > 0 making them sum to 1 (the Lagrange conditions of a strictly
    convex problem on the simplex; the guesses kept are those with q_k > c). So a calibrated head
    loses brier-minFDE to a sharpened copy of itself. The map keeps the order of the guesses (the
    most probable guess, every single-guess number and every best-of-k set are unchanged); its
    output is no longer calibrated. Rows are normalised first, as brier-minFDE does. For K > 6 the
    map is over all K guesses, and brier-minFDE at k = 6 renormalises the six most probable of its
    output, which is close to but not the optimum for those six (exact for K <= 6).

    The guesses the map sets to 0 tie: a caller that ranks them (the six most probable of K > 6)
    ranks by the given ``prob`` first and maps after (:func:`order_then_map`), never by the output.
    """
    q = np.asarray(prob, dtype=np.float64)
    q = q / q.sum(1, keepdims=True)
    order = np.argsort(-q, axis=1, kind="stable")
    r = np.take_along_axis(q, order, 1)  # most probable first
    with np.errstate(divide="ignore"):
        inv = np.cumsum(1.0 / r, axis=1)  # inf once a q is 0: such a guess is never kept
    m = np.arange(1, q.shape[1] + 1)
    c_m = (m - 1) / inv  # c if the first m guesses are kept
    keep = (r > c_m).sum(1)  # the kept guesses are a prefix; the first always satisfies it (c_1 = 0)
    c = c_m[np.arange(len(q)), keep - 1][:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        p_sorted = np.where(m <= keep[:, None], 1.0 - c / r, 0.0)
    out = np.empty_like(q)
    np.put_along_axis(out, order, p_sorted, 1)
    return out


def ranked_metrics(err: np.ndarray, prob: np.ndarray, mask: np.ndarray, k: int) -> dict[str, float]:
    """minADE, minFDE, MR and brier-minFDE over the ``k`` most probable guesses, as Argoverse 2 scores them.

    ``err`` [N, K, F] Euclidean errors, ``prob`` [N, K] the guesses' probabilities, ``mask`` [N, F].
    As the official ``av2.datasets.motion_forecasting.eval.metrics`` functions: the guesses are ranked
    by probability (ties keep the earlier guess) and the first ``min(k, K)`` kept; of those, the one
    with the lowest final displacement error (FDE) is the best, and its FDE is the sample's minFDE,
    its mean error over the future its minADE (not the lowest ADE of any guess), MR the share of
    samples with minFDE > 2.0 m, and brier-minFDE = minFDE + (1 - p)^2 with p the best guess's
    probability after the kept probabilities are **normalised to sum to 1** (the leaderboard calls
    ``compute_brier_fde(..., normalize=True)``; a model with fewer than k guesses is scored on all
    of them). Probabilities must lie in [0, 1] (:func:`check_probabilities`). ``top1_hit``: the
    share of samples whose most probable guess is a best one (its FDE is the minFDE).

    Only the samples whose last future step is observed are scored (as :func:`min_ade_fde`); the
    ADE averages over their observed steps (every step in Argoverse 2's val split).
    """
    s = ranked_per_sample(err, prob, mask, k)
    if len(s["fde"]) == 0:
        return {"minADE": float("nan"), "minFDE": float("nan"), "MR": float("nan"), "brier_minFDE": float("nan"),
                "top1_hit": float("nan")}
    return {"minADE": float(s["ade"].mean()), "minFDE": float(s["fde"].mean()),
            "MR": float((s["fde"] > MISS_THRESHOLD_M).mean()), "brier_minFDE": float(s["brier"].mean()),
            "top1_hit": float(s["hit"].mean())}


def leaderboard_metrics(err: np.ndarray, prob: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    """The JSON keys of Argoverse 2's leaderboard: ``minADE_k1``, ``minFDE_k1``, ``MR_k1`` for every
    predictor; ``minADE_k6``, ``minFDE_k6``, ``MR_k6``, ``brier_minFDE_k6`` for one that gives at
    least six trajectories (for a single one they would repeat K = 1, with a Brier term of 0). A
    predictor of 1 < K < 6 trajectories gets the same four keys named by the K actually scored
    (``_k3``): a best of three is never reported as a best of six."""
    one = ranked_metrics(err, prob, mask, 1)
    out = {f"{n}_k1": one[n] for n in ("minADE", "minFDE", "MR")}
    if err.shape[1] > 1:
        kk = min(LEADERBOARD_K, err.shape[1])
        six = ranked_metrics(err, prob, mask, kk)
        out |= {f"{n}_k{kk}": six[n] for n in ("minADE", "minFDE", "MR", "brier_minFDE")}
    return out


def best_of(k: int) -> tuple[int, ...]:
    """The best-of-k sets scored for a predictor of ``k`` guesses: the leaderboard's 6 (when it has
    six) and all ``k``; none for one guess. Each set is named by its size (``_k<k>``), so a model of
    three guesses has ``_k3`` keys and no ``_k6`` ones: its best of three is not comparable with
    another's best of six."""
    return () if k == 1 else tuple(sorted({min(LEADERBOARD_K, k), k}))


class MetricSums:
    """One predictor's metrics over a split, accumulated batch by batch (memory: O(F) plus two
    floats per scored sample, whatever K and F).

    :meth:`add` takes each batch's errors [B, K, F] with the guesses in order of probability
    (:func:`order_modes`), their probabilities [B, K], the future mask [B, F] and, optionally, the
    errors [B, F] of the single guess (default: the most probable guess's, ``err[:, 0]``); ``single_guess``
    names it (:func:`single_guess`) and is reported for K > 1 as ``single_guess``.
    :meth:`result` gives every single-guess number of that single guess (``rmse``,
    ``rmse_by_step``, ``minADE``, ``minFDE``, ``MR``, ``n_scored`` and the leaderboard's ``_k1``
    keys, which are equal to them), and for K > 1, for each k of :func:`best_of`, the best of
    the k most probable guesses: ``minADE_k<k>``, ``minFDE_k<k>``, ``MR_k<k>``,
    ``brier_minFDE_k<k>``, ``top1_hit_k<k>`` (:func:`ranked_metrics`) and ``ece_k<k>``, the
    expected calibration error of those k probabilities (:func:`calibration_error`). ``fde`` and ``min_fde``
    hold each scored sample's FDE of the most probable guess and of the best of all K, in
    sample order, for paired comparisons.
    """

    def __init__(self, k: int, future: int, single_guess: str = "most-probable"):
        check_choice(single_guess, SINGLE_GUESSES, "single guess")
        self.k, self.ks, self.single_guess = k, best_of(k), single_guess
        self.sq, self.n_step = np.zeros(future), np.zeros(future, np.int64)
        self.n_samples = 0
        self.sums = {kk: np.zeros(5) for kk in (1, *self.ks)}  # ade, fde, misses, brier, hits
        self.calibration = {kk: np.zeros((CALIBRATION_BINS, 3)) for kk in self.ks}
        self._fde: list[np.ndarray] = []
        self._min_fde: list[np.ndarray] = self._fde if k == 1 else []  # the best of one guess is that guess

    def add(self, err: np.ndarray, prob: np.ndarray, mask: np.ndarray, single: np.ndarray | None = None) -> None:
        one = err[:, 0] if single is None else single
        self.n_samples += len(err)
        self.sq += (np.where(mask, one, 0.0) ** 2).sum(0)
        self.n_step += mask.sum(0)
        for kk in self.sums:
            # K = 1 keys: the single guess alone (probability 1, so no Brier term); best of k: the modes
            s = (ranked_per_sample(one[:, None], np.ones((len(one), 1)), mask, 1) if kk == 1
                 else ranked_per_sample(err, prob, mask, kk))
            self.sums[kk] += [s["ade"].sum(), s["fde"].sum(), (s["fde"] > MISS_THRESHOLD_M).sum(), s["brier"].sum(),
                              s["hit"].sum()]
            if kk in self.calibration:
                self.calibration[kk] += calibration_bins(s["p"], s["won"])
            if kk == 1:
                self._fde.append(s["fde"])
            elif kk == self.k:
                self._min_fde.append(s["fde"])

    @property
    def fde(self) -> np.ndarray:
        return np.concatenate(self._fde) if self._fde else np.zeros(0)

    @property
    def min_fde(self) -> np.ndarray:
        return np.concatenate(self._min_fde) if self._min_fde else np.zeros(0)

    def result(self, rate_hz: float) -> dict:
        n = sum(len(f) for f in self._fde)
        with np.errstate(invalid="ignore", divide="ignore"):
            per_step = np.sqrt(self.sq / self.n_step)
            mean = {kk: v / n for kk, v in self.sums.items()}
        ade, fde, mr = (float(v) for v in mean[1][:3])
        out = {"rmse": seconds(per_step, rate_hz), "rmse_by_step": [float(v) for v in per_step],
               "minADE": ade, "minFDE": fde, "MR": mr, "n_scored": n,
               "minADE_k1": ade, "minFDE_k1": fde, "MR_k1": mr}
        for kk in self.ks:
            out |= {f"{name}_k{kk}": float(v) for name, v in zip(("minADE", "minFDE", "MR", "brier_minFDE", "top1_hit"),
                                                                 mean[kk])}
            out[f"ece_k{kk}"] = calibration_error(self.calibration[kk])
        if self.k > 1:
            out["single_guess"] = self.single_guess
        return out | {"n_samples": self.n_samples, "k": self.k}


# How best.pt is chosen, by name (model/train.py): the lowest validation minFDE of the most probable mode (for
# K = 1, the one mode), or the last epoch when there is no validation split. Runs trained before f322f22
# chose it by the best of K modes, under the same key val_minFDE and the same file name; their
# checkpoints carry no criterion (best_criterion reads them).
BEST_CRITERION = "val_minFDE_k1"
OLD_BEST_OF_K = "val_minFDE_best_of_k"
LAST_EPOCH = "last_epoch"


def best_criterion(ck: dict) -> str:
    """The criterion ``best.pt`` of checkpoint record ``ck`` was chosen by: the one it records, or,
    for a checkpoint from before the record, what its trainer used. No epoch line with a
    ``val_minFDE``: the last epoch (no validation split). One mode: its minFDE (the best of one).
    Else ``val_minFDE`` was the best of K before f322f22: its lines hold no ``val_minFDE_k1`` or
    a lower ``val_minFDE`` than it; since then the two are equal (the most probable mode's)."""
    best = ck.get("best") or {}
    if "criterion" in best:
        return best["criterion"]
    lines = [h for h in ck.get("history") or [] if "val_minFDE" in h]
    if not lines:
        return LAST_EPOCH
    if (ck.get("model_config") or {}).get("n_modes", 1) == 1:
        return BEST_CRITERION
    if all("val_minFDE_k1" in h and h["val_minFDE"] == h["val_minFDE_k1"] for h in lines):
        return BEST_CRITERION
    return OLD_BEST_OF_K
