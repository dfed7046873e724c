"""The baselines scored beside the model: constant velocity and two ridge linear fits (one guess
each, in every report), and nearest futures (K guesses, beside a model of K > 1 guesses).

Constant velocity, the linear fit and nearest futures read only the target's own observed
history (``hist[:, 0]``, ``mask[:, 0]``) in the target's frame; the linear fit with features adds
the standardised behavior features (``feat``) of the target and its neighbours up to t. None
sees the future of the sample being predicted. The fits and the bank of nearest futures come
from the training split only.
"""

from __future__ import annotations

import numpy as np

from ..pipeline.schema import InputError


def predict_cv(batch: dict) -> np.ndarray:
    """Constant velocity from the last two observed steps: [B, 1, F, 2] in the target's frame."""
    hist, mask = batch["hist"][:, 0], batch["mask"][:, 0]  # [B, H, 2], [B, H]
    v = np.where((mask[:, -1] & mask[:, -2])[:, None], hist[:, -1] - hist[:, -2], 0.0)  # per step
    F = batch["fut"].shape[1] if "fut" in batch else batch["future_steps"]
    k = np.arange(1, F + 1, dtype=np.float64)
    return (hist[:, -1][:, None, :] + k[None, :, None] * v[:, None, :])[:, None].astype(np.float32)


def own_history(batch: dict) -> np.ndarray:
    """The target's observed history as the linear fit, the linear residual and the history MLP read
    it: positions (0 where hidden), then the mask, [B, 3H]."""
    hist, mask = batch["hist"][:, 0], batch["mask"][:, 0]
    return np.concatenate([np.where(mask[..., None], hist, 0.0).reshape(len(hist), -1), mask.astype(np.float64)], 1)


def _design(batch: dict, features: bool = False) -> np.ndarray:
    cols = [own_history(batch), np.ones((len(batch["hist"]), 1))]
    if features:
        cols += behavior_summary(batch)
    return np.concatenate(cols, axis=1)


def behavior_summary(batch: dict) -> list[np.ndarray]:
    """The target's standardised features at t, their mean over its visible history steps, and their
    mean over the neighbours visible at t, each [B, X]; 0 (the training mean) where nothing is seen."""
    feat = batch["feat"].astype(np.float64)  # [B, A, H, X], already standardised and 0 where hidden
    mask = batch["mask"] & batch["agent_mask"][..., None]  # [B, A, H]
    own = np.where(mask[:, 0, -1, None], feat[:, 0, -1], 0.0)
    n_own = mask[:, 0].sum(1, keepdims=True)
    own_mean = np.where(mask[:, 0, :, None], feat[:, 0], 0.0).sum(1) / np.maximum(n_own, 1)
    at_t = mask[:, 1:, -1]  # [B, A - 1]
    nb = np.where(at_t[..., None], feat[:, 1:, -1], 0.0).sum(1) / np.maximum(at_t.sum(1, keepdims=True), 1)
    return [own, own_mean, nb]


class LinearBaseline:
    """Ridge regression from the target's observed history to each future step, fit per step.

    Inputs: the history positions (0 where missing), the history mask and a constant, and with
    ``features`` also the target's behavior features (:func:`behavior_summary`); outputs: the
    future position at each step, each step fit on the training samples where it is observed.
    ``ridge`` is relative to the mean diagonal of X^T X, so it does not depend on units.
    """

    def __init__(self, ridge: float = 1e-3, features: bool = False):
        self.ridge, self.features = ridge, features
        self.xtx: np.ndarray | None = None

    def partial_fit(self, batch: dict) -> None:
        x = _design(batch, self.features).astype(np.float64)  # [B, D]
        y = batch["fut"].astype(np.float64)  # [B, F, 2]
        m = batch["fut_mask"].astype(np.float64)  # [B, F]
        if self.xtx is None:
            F, D = y.shape[1], x.shape[1]
            self.xtx, self.xty = np.zeros((F, D, D)), np.zeros((F, D, 2))
        self.xtx += np.einsum("bf,bi,bj->fij", m, x, x)
        self.xty += np.einsum("bf,bi,bfk->fik", m, x, y)

    def finish(self) -> LinearBaseline:
        if self.xtx is None:
            raise InputError("linear baseline: no training samples to fit on")
        D = self.xtx.shape[1]
        lam = self.ridge * np.trace(self.xtx, axis1=1, axis2=2)[:, None, None] / D + 1e-9
        self.w = np.linalg.solve(self.xtx + lam * np.eye(D), self.xty)  # [F, D, 2]
        return self

    def predict(self, batch: dict) -> np.ndarray:
        """[B, 1, F, 2] in the target's frame."""
        return np.einsum("bi,fik->bfk", _design(batch, self.features), self.w)[:, None].astype(np.float32)


def history_descriptor(batch: dict) -> np.ndarray:
    """The target's observed history positions [B, 2H] in its frame, a step with no position taking
    the nearest earlier observed one (or, before the first, the first): the step at t is always observed."""
    hist, mask = batch["hist"][:, 0].astype(np.float64), batch["mask"][:, 0]  # [B, H, 2], [B, H]
    H = mask.shape[1]
    seen = np.where(mask, np.arange(H), -1)
    last = np.maximum.accumulate(seen, axis=1)  # the latest observed step up to h (-1: none yet)
    first = np.where(mask.any(1), mask.argmax(1), H - 1)
    src = np.where(last >= 0, last, first[:, None])
    return np.take_along_axis(hist, src[..., None], axis=1).reshape(len(hist), -1)


class NearestFutures:
    """K guesses: the futures of the K training samples whose target history is nearest (Argoverse's
    map-free nearest-neighbour baseline).

    The bank holds, for training samples whose every future step is observed, the history
    (:func:`history_descriptor`) and the future, both in each sample's own target frame, so a
    neighbour's future is read as the query's. Distance: the root mean square, over the history
    steps, of the distance between the two histories' positions (metres). Guesses in order of
    distance, nearest first; probabilities ``1 / (d + eps_m)`` normalised to sum to 1 (ties keep
    the earlier bank entry).
    """

    def __init__(self, k: int = 6, eps_m: float = 0.1):
        self.k, self.eps_m = k, eps_m
        self._x: list[np.ndarray] = []
        self._y: list[np.ndarray] = []

    def partial_fit(self, batch: dict) -> None:
        whole = batch["fut_mask"].all(1)
        self._x.append(history_descriptor(batch)[whole])
        self._y.append(batch["fut"][whole].astype(np.float32))

    def finish(self) -> NearestFutures:
        self.x = np.concatenate(self._x) if self._x else np.zeros((0, 0))
        self.y = np.concatenate(self._y) if self._y else np.zeros((0, 0, 2), np.float32)
        self._x, self._y = [], []
        if len(self.x) < self.k:
            raise InputError(f"nearest-futures baseline: {len(self.x)} training samples with a whole future, "
                             f"fewer than its {self.k} guesses")
        self.x2 = (self.x**2).sum(1)
        return self

    def predict(self, batch: dict, chunk_cells: int = 1 << 21) -> tuple[np.ndarray, np.ndarray]:
        """(pred [B, K, F, 2], prob [B, K]) in the target's frame, the nearest future first."""
        q = history_descriptor(batch)
        steps = q.shape[1] // 2
        idx, dist = np.zeros((len(q), self.k), np.int64), np.zeros((len(q), self.k))
        c = max(1, chunk_cells // len(self.x))  # queries per distance matrix: [c, bank] float64 at most 16 MB
        for i in range(0, len(q), c):
            qc = q[i : i + c]
            d2 = np.maximum((qc**2).sum(1)[:, None] + self.x2[None] - 2.0 * qc @ self.x.T, 0.0)  # [c, bank]
            near = np.argpartition(d2, self.k - 1, axis=1)[:, : self.k] if self.k < d2.shape[1] else \
                np.broadcast_to(np.arange(d2.shape[1]), d2.shape)
            dn = np.take_along_axis(d2, near, 1)
            order = np.lexsort((near, dn), axis=1)  # by distance, then bank position
            idx[i : i + c] = np.take_along_axis(near, order, 1)
            dist[i : i + c] = np.sqrt(np.take_along_axis(dn, order, 1) / steps)
        w = 1.0 / (dist + self.eps_m)
        return self.y[idx], w / w.sum(1, keepdims=True)
