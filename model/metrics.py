"""The paper's metrics, with explicit masks for missing future steps.

* NGSIM / highD / MoCAD (Table 2): RMSE in metres at the end of each second,
  ``sqrt(sum_i m_ik ||yhat_ik - y_ik||^2 / sum_i m_ik)`` over all samples, k = rate, 2 rate, ...
* Argoverse (Table 1): minADE / minFDE over K guesses (the guess with the lowest FDE is chosen and
  its ADE reported) and MR, the share of samples whose minFDE exceeds 2.0 m.
* Argoverse 2's leaderboard (:func:`ranked_metrics`): the same three over the k most probable
  guesses (k = 1 and k = 6), and brier-minFDE at k = 6.
"""

from __future__ import annotations

import numpy as np

MISS_THRESHOLD_M = 2.0


def l2_errors(pred: np.ndarray, fut: np.ndarray) -> np.ndarray:
    """Euclidean errors [N, K, F] of predictions [N, K, F, 2] against the truth [N, F, 2]."""
    return np.linalg.norm(pred - fut[:, None], axis=-1)


def rmse_by_step(err: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """RMSE [F] of the first guess: errors [N, K, F] (or [N, F]), mask [N, F]; NaN where no sample."""
    e = err[:, 0] if err.ndim == 3 else err
    n = mask.sum(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt((np.where(mask, e, 0.0) ** 2).sum(0) / n)


def rmse_at_seconds(err: np.ndarray, mask: np.ndarray, rate_hz: float) -> list[float]:
    """RMSE at the end of each whole second of the horizon (steps rate, 2 rate, ...)."""
    per_step = rmse_by_step(err, mask)
    steps = int(round(rate_hz))
    return [float(per_step[k - 1]) for k in range(steps, len(per_step) + 1, steps)]


def per_sample_min_fde(err: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """minFDE of each sample whose last future step is observed (the samples ``min_ade_fde`` scores)."""
    return err[mask[:, -1], :, -1].min(1)


def paired_bootstrap(a: np.ndarray, b: np.ndarray, n: int = 10_000, seed: int = 0) -> dict[str, float]:
    """Mean of ``a - b`` over paired samples and its 95 % percentile bootstrap interval."""
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, len(d), (n, len(d)))].mean(1) if len(d) else np.zeros(1)
    return {"mean": float(d.mean()) if len(d) else float("nan"), "ci95": [float(np.percentile(means, 2.5)),
            float(np.percentile(means, 97.5))], "share_positive": float((d > 0).mean()) if len(d) else float("nan")}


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
    of them). Probabilities must lie in [0, 1] (:func:`check_probabilities`).

    Only the samples whose last future step is observed are scored (as :func:`min_ade_fde`); the
    ADE averages over their observed steps (every step in Argoverse 2's val split).
    """
    valid = mask[:, -1]
    e, m = err[valid], mask[valid]
    p = check_probabilities(prob, len(err), err.shape[1])[valid]
    if len(e) == 0:
        return {"minADE": float("nan"), "minFDE": float("nan"), "MR": float("nan"), "brier_minFDE": float("nan")}
    top = np.argsort(-p, axis=1, kind="stable")[:, :k]  # [N, k'], most probable first
    rows = np.arange(len(e))[:, None]
    fde = e[rows, top, -1]  # [N, k']
    pk = p[rows, top]
    pk = pk / pk.sum(1, keepdims=True)
    j = fde.argmin(1)
    r = np.arange(len(e))
    best = top[r, j]
    ade = np.where(m, e[r, best], 0.0).sum(1) / m.sum(1)
    min_fde = fde[r, j]
    return {"minADE": float(ade.mean()), "minFDE": float(min_fde.mean()),
            "MR": float((min_fde > MISS_THRESHOLD_M).mean()),
            "brier_minFDE": float((min_fde + (1.0 - pk[r, j]) ** 2).mean())}


def leaderboard_metrics(err: np.ndarray, prob: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    """The JSON keys of Argoverse 2's leaderboard: ``minADE_k1``, ``minFDE_k1``, ``MR_k1`` for every
    predictor; ``minADE_k6``, ``minFDE_k6``, ``MR_k6``, ``brier_minFDE_k6`` only for one that gives
    more than one trajectory (for a single one they would repeat K = 1, with a Brier term of 0)."""
    one = ranked_metrics(err, prob, mask, 1)
    out = {f"{n}_k1": one[n] for n in ("minADE", "minFDE", "MR")}
    if err.shape[1] > 1:
        six = ranked_metrics(err, prob, mask, 6)
        out |= {f"{n}_k6": six[n] for n in ("minADE", "minFDE", "MR", "brier_minFDE")}
    return out
