"""Linear imputation of dropped frames inside each track, as the paper does, and the rule that keeps it causal.

A frame missing between two observations of an agent at frames ``a < f < b`` is filled by linear
interpolation between them. Its value depends on the observation at ``b``, which lies *after* ``f``:
a sample predicting at frame ``t`` with ``f <= t < b`` would see a position computed from the
future. So every imputed row records ``available = b``, the first frame at which it can be known,
and the rule every consumer follows is:

    **a sample predicting at frame t may use a row only if ``available <= t``.**

Under that rule, imputing the full table and then keeping the rows a sample may use gives exactly
what imputing only the data up to ``t`` would give (``tests/test_impute.py`` checks this for every
``t``). Observed rows have ``available = frame``. A gap of more than ``max_gap_s`` seconds is not
bridged: the track is split and the next piece gets a new ``segment`` number.

This module is a pure table -> table function; it does no I/O.
"""

from __future__ import annotations

import math

import numpy as np
import polars as pl

from ..config import ImputeConfig
from .schema import OPTIONAL_SCHEMA, SORT_KEY, frame_time, is_strictly_sorted, schema_of


def max_gap_frames(cfg: ImputeConfig, rate_hz: float) -> int:
    """The longest run of missing frames that is bridged (frames), from the limit in seconds."""
    # The limit is on the missing time g / rate; the epsilon keeps 1.0 s at 5 Hz = 5, not 4.
    return max(0, math.floor(cfg.max_gap_s * rate_hz + 1e-9))


def compute_imputed(tracks: pl.DataFrame, cfg: ImputeConfig, rate_hz: float) -> pl.DataFrame:
    """Fill dropped frames of every track linearly; split tracks at gaps longer than the limit.

    Parameters
    ----------
    tracks : canonical table with only observed rows (``observed`` all true), sorted by the key.
    cfg : the imputation limit.
    rate_hz : the canonical rate of the table (frames per second); ``t = frame / rate_hz``.

    Returns
    -------
    The canonical table with the filled rows added (``observed`` false, ``available`` = the frame
    of the next observation, other attributes carried from the previous observation, which is
    causal) and ``segment`` numbering the continuous pieces of each agent, sorted by the key.
    """
    limit = max_gap_frames(cfg, rate_hz)
    cols = list(schema_of(tracks))
    if not is_strictly_sorted(tracks):
        tracks = tracks.sort(SORT_KEY)  # (duplicated keys stay, for validate_tracks to name)
    n = tracks.height
    if n == 0:
        return tracks.with_columns(segment=pl.lit(0, pl.Int32)).select(cols)
    # Per row, in numpy on the sorted keys (polars' windowed shifts over (scene, agent) cost most of
    # this function on Argoverse 2 chunks): does the next row continue this track, and the gap to it.
    run = tracks["scene"].rle_id().to_numpy()
    agent, frame = tracks["agent"].to_numpy(), tracks["frame"].to_numpy()
    same = (run[1:] == run[:-1]) & (agent[1:] == agent[:-1])  # rows i and i + 1: one track
    gap = np.zeros(n, np.int64)  # missing frames after row i, 0 at a track's last row
    gap[:-1] = np.where(same, frame[1:] - frame[:-1] - 1, 0)
    # A new segment starts after every gap that is too long to bridge.
    brk = np.zeros(n, np.int64)
    brk[1:] = same & (gap[:-1] > limit)
    total = np.cumsum(brk)
    first = np.flatnonzero(np.r_[True, ~same])  # each track's first row
    segment = total - np.repeat(total[first], np.diff(np.r_[first, n]))
    obs = tracks.with_columns(segment=pl.Series(segment, dtype=pl.Int32))
    src = np.flatnonzero((gap > 0) & (gap <= limit))
    if not src.size:
        return obs.select(cols)
    count = gap[src]
    rows = np.repeat(src, count)  # the previous observation of each filled frame
    k = np.arange(rows.size) - np.repeat(np.cumsum(count) - count, count) + 1  # 1..gap
    # The arithmetic is done in numpy, one operation at a time: polars may fuse a*b+c into an FMA
    # in some code paths and not others, and the same gap must give the same bits whether or not
    # later rows are in the table.
    w = k / (gap[rows] + 1)
    x, y = tracks["x"].to_numpy(), tracks["y"].to_numpy()
    x0, y0 = x[rows], y[rows]
    fill = obs[rows].with_columns(
        available=pl.Series(frame[rows] + gap[rows] + 1),
        frame=pl.Series(frame[rows] + k),
        observed=pl.lit(False),
        x=pl.Series(x0 + (x[rows + 1] - x0) * w),
        y=pl.Series(y0 + (y[rows + 1] - y0) * w),
    ).with_columns(t=frame_time(pl.col("frame"), rate_hz))
    # heading/velocity are the source's measurements: an imputed row has none (schema.py)
    opt = [c for c in OPTIONAL_SCHEMA if c in cols]
    fill = fill.with_columns(pl.lit(None, OPTIONAL_SCHEMA[c]).alias(c) for c in opt) if opt else fill
    # Each filled frame goes right after its previous observation, in frame order: a permutation
    # of the concatenation instead of a sort.
    shift = np.zeros(n, np.int64)
    shift[src] = count  # filled frames after each row
    at_obs = np.arange(n) + np.r_[0, np.cumsum(shift)[:-1]]
    order = np.empty(n + rows.size, np.int64)
    order[at_obs] = np.arange(n)
    order[at_obs[rows] + k] = n + np.arange(rows.size)
    return pl.concat([obs.select(cols), fill.select(cols)])[order]
