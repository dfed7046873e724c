"""The baselines every report scores beside the model: constant velocity and two ridge linear fits.

Constant velocity and the linear fit read only the target's own observed history (``hist[:, 0]``,
``mask[:, 0]``) in the target's frame; the linear fit with features adds the standardised behavior
features (``feat``) of the target and its neighbours up to t. None sees the future of the sample
being predicted. The linear fits are learnt from the training split only.
"""

from __future__ import annotations

import numpy as np


def predict_cv(batch: dict) -> np.ndarray:
    """Constant velocity from the last two observed steps: [B, 1, F, 2] in the target's frame."""
    hist, mask = batch["hist"][:, 0], batch["mask"][:, 0]  # [B, H, 2], [B, H]
    v = np.where((mask[:, -1] & mask[:, -2])[:, None], hist[:, -1] - hist[:, -2], 0.0)  # per step
    F = batch["fut"].shape[1] if "fut" in batch else batch["future_steps"]
    k = np.arange(1, F + 1, dtype=np.float64)
    return (hist[:, -1][:, None, :] + k[None, :, None] * v[:, None, :])[:, None].astype(np.float32)


def _design(batch: dict, features: bool = False) -> np.ndarray:
    hist, mask = batch["hist"][:, 0], batch["mask"][:, 0]
    x = np.where(mask[..., None], hist, 0.0).reshape(len(hist), -1)
    cols = [x, mask.astype(np.float64), np.ones((len(hist), 1))]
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
            raise ValueError("linear baseline: no training samples to fit on")
        D = self.xtx.shape[1]
        lam = self.ridge * np.trace(self.xtx, axis1=1, axis2=2)[:, None, None] / D + 1e-9
        self.w = np.linalg.solve(self.xtx + lam * np.eye(D), self.xty)  # [F, D, 2]
        return self

    def predict(self, batch: dict) -> np.ndarray:
        """[B, 1, F, 2] in the target's frame."""
        return np.einsum("bi,fik->bfk", _design(batch, self.features), self.w)[:, None].astype(np.float32)
