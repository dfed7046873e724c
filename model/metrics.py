"""The paper's metrics, with explicit masks for missing future steps.

* NGSIM / highD / MoCAD (Table 2): RMSE in metres at the end of each second,
  ``sqrt(sum_i m_ik ||yhat_ik - y_ik||^2 / sum_i m_ik)`` over all samples, k = rate, 2 rate, ...
* Argoverse (Table 1): minADE / minFDE over K guesses (the guess with the lowest FDE is chosen and
  its ADE reported) and MR, the share of samples whose minFDE exceeds 2.0 m.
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
