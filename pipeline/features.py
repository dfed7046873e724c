"""Tracks -> behavior features: the graph of every frame, six centralities, 18 criteria per agent-frame.

This module turns a canonical track table into arrays, calls the numba kernels of
:mod:`mftraj.pipeline.kernels` and turns their output back into a table keyed like the tracks
(scene, agent, frame) with the same ``available`` column. It does no I/O.

Causality. The graph of frame f has one node per agent *observed* at f. An agent whose position
at f was imputed is not a node: that position depends on its next observation, after f. Its
centralities at f are instead interpolated linearly between those at its two anchor observations,
exactly like its position, so they carry the same ``available`` frame. The criteria are backward
differences along each track segment, so a feature row depends only on rows at or before it, and
the tracks' rule carries over unchanged: a sample at frame t uses a feature row only if
``available <= t``.

Node types. With ``node_types="dynamic"`` (the default) rows whose ``agent_type`` is one of
:data:`~mftraj.pipeline.schema.STATIC_TYPES` (Argoverse 2's static, background, construction
objects) are no nodes of any graph; their centralities are 0 at every frame, so their criteria
are 0. The highway datasets and Argoverse 1 have no such types: their features are unchanged.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from ..config import WEIGHTINGS, FeaturesConfig
from . import kernels
from .schema import STATIC_TYPES, sort_order

# bump when a kernel's output changes (2: sparse Lanczos/Chebyshev spectral paths; 3: the power series to
# degree 12, over whole rows on components of up to 64 agents: last bits)
KERNEL_VERSION = 3
# bump when the stage's output changes, a kernel's included (2: KERNEL_VERSION 2; 3: KERNEL_VERSION 3, and on
# Argoverse the rows no sample can read are null, frames="history")
FEATURES_VERSION = 3
FEATURE_COLUMNS: list[str] = list(kernels.CRITERIA_COLUMNS)
KEY_COLUMNS = ["scene", "agent", "frame", "available"]


def _run_starts(*keys: np.ndarray) -> np.ndarray:
    """Offsets (CSR) of the runs of equal consecutive key tuples, including the end."""
    n = len(keys[0])
    change = np.zeros(n, dtype=bool)
    if n:
        change[0] = True
        for k in keys:
            change[1:] |= k[1:] != k[:-1]
    return np.append(np.flatnonzero(change), n).astype(np.int64)


def _codes(s: pl.Series) -> np.ndarray:
    """Integer codes of a column, equal where the values are equal (for run detection)."""
    return s.cast(pl.Categorical).to_physical().to_numpy() if s.dtype == pl.String else s.to_numpy()


def compute_centralities(obs: pl.DataFrame, cfg: FeaturesConfig) -> np.ndarray:
    """The six centralities of every row of ``obs`` (observed rows sorted by scene, frame, agent)."""
    positions = obs.select("x", "y").to_numpy()
    return _centralities(positions, _run_starts(_codes(obs["scene"]), obs["frame"].to_numpy()), cfg)


def _centralities(positions: np.ndarray, offsets: np.ndarray, cfg: FeaturesConfig) -> np.ndarray:
    return kernels.compute_frame_centralities(
        np.ascontiguousarray(positions, dtype=np.float64),
        offsets,
        radius_m=cfg.radius_m,
        weighting=WEIGHTINGS[cfg.weighting],
        d_min_m=cfg.d_min_m,
        katz_alpha_rel=cfg.katz_alpha_rel,
        paper_closeness=cfg.closeness == "paper",
        paper_eigenvector=cfg.eigenvector == "paper",
        paper_power=cfg.power == "paper",
        power_terms=cfg.power_terms,
    )


def compute_features(tracks: pl.DataFrame, cfg: FeaturesConfig, until: int | None = None) -> pl.DataFrame:
    """The 18 behavior criteria (BMI, BTI, BCI of six centralities) of every row of ``tracks``.

    Parameters
    ----------
    tracks : canonical track table (imputed rows included), sorted by (scene, agent, frame).
    cfg : graph and centrality options.
    until : compute only the rows with ``available <= until`` (Argoverse: the prediction time, the
        one frame every sample predicts from); the others are null. ``None``: every row.

    Returns
    -------
    ``scene, agent, frame, available`` and the float64 columns ``FEATURE_COLUMNS``
    (``bmi_degree`` ... ``bci_katz``), one row per row of ``tracks``, in the same order.

    Why ``until`` changes no computed value: the rows with ``available <= until`` are every node
    of each frame up to ``until`` (an observed row's ``available`` is its frame) and, per track
    segment, a prefix of its rows (``available`` does not decrease along a segment), so each
    frame's graph and each backward difference is the one the whole table gives.
    """
    if until is None:
        criteria = _criteria(tracks, cfg)
    else:
        keep = tracks["available"].to_numpy() <= until
        criteria = np.full((tracks.height, len(FEATURE_COLUMNS)), np.nan)
        criteria[keep] = _criteria(tracks.filter(pl.Series(keep)), cfg)
    feats = pl.DataFrame([pl.Series(name, criteria[:, i], nan_to_null=True) for i, name in enumerate(FEATURE_COLUMNS)])
    return pl.concat([tracks.select(KEY_COLUMNS), feats], how="horizontal")


def _criteria(tracks: pl.DataFrame, cfg: FeaturesConfig) -> np.ndarray:
    """[n, 18] criteria of every row of ``tracks`` (see :func:`compute_features`)."""
    n = tracks.height
    cent = np.zeros((n, 6), dtype=np.float64)
    have = np.zeros(n, dtype=bool)
    node = tracks["observed"].to_numpy().copy()
    if cfg.node_types == "dynamic":
        static = tracks["agent_type"].is_in(list(STATIC_TYPES)).to_numpy()
        have[static] = True  # not nodes: centralities stay 0 and are not interpolated
        node &= ~static
    # The nodes ordered by (scene, frame, agent), by numpy on integer keys: the rows are sorted by
    # scene, so a scene's run number orders scenes as their names do (a polars sort on the string
    # column cost a fifth of this function on Argoverse 2 chunks).
    scene_run = tracks["scene"].rle_id().to_numpy()
    agent, frame = tracks["agent"].to_numpy(), tracks["frame"].to_numpy()
    obs_rows = np.flatnonzero(node)
    obs_rows = obs_rows[sort_order(scene_run[obs_rows], frame[obs_rows], agent[obs_rows])]
    if obs_rows.size:
        positions = tracks.select("x", "y").to_numpy()[obs_rows]
        cent[obs_rows] = _centralities(positions, _run_starts(scene_run[obs_rows], frame[obs_rows]), cfg)
        have[obs_rows] = True

    # Imputed rows lie strictly inside a segment, between two observed rows of the same agent:
    # interpolate their centralities between those anchors, one numpy operation at a time.
    imp = np.flatnonzero(~have)
    if imp.size:
        idx = np.arange(n)
        prev_obs = np.maximum.accumulate(np.where(have, idx, -1))
        next_obs = np.minimum.accumulate(np.where(have, idx, n)[::-1])[::-1]
        a, b = prev_obs[imp], next_obs[imp]
        w = ((frame[imp] - frame[a]) / (frame[b] - frame[a]))[:, None]
        cent[imp] = cent[a] + (cent[b] - cent[a]) * w

    track_offsets = _run_starts(scene_run, agent, tracks["segment"].to_numpy())
    return kernels.compute_behavior_criteria(
        cent, tracks["t"].to_numpy().astype(np.float64), track_offsets, cumulative_degree=cfg.degree == "paper"
    )
