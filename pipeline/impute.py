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

import polars as pl

from ..config import ImputeConfig
from .schema import OPTIONAL_SCHEMA, frame_time, schema_of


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
    by = ["scene", "agent"]
    obs = tracks.with_columns(
        gap=(pl.col("frame").shift(-1).over(by) - pl.col("frame") - 1),
        x_next=pl.col("x").shift(-1).over(by),
        y_next=pl.col("y").shift(-1).over(by),
    )
    # A new segment starts after every gap that is too long to bridge.
    obs = obs.with_columns(
        segment=(pl.col("gap").shift(1).over(by).fill_null(0) > limit).cum_sum().over(by).cast(pl.Int32)
    )
    fill = obs.filter((pl.col("gap") > 0) & (pl.col("gap") <= limit))
    if fill.height:
        fill = (
            fill.with_columns(k=pl.int_ranges(1, pl.col("gap") + 1))
            .explode("k")
            .with_columns(
                available=pl.col("frame") + pl.col("gap") + 1,
                frame=pl.col("frame") + pl.col("k"),
                observed=pl.lit(False),
            )
        )
        # The arithmetic is done in numpy, one operation at a time: polars may fuse a*b+c into an
        # FMA in some code paths and not others, and the same gap must give the same bits
        # whether or not later rows are in the table.
        w = fill["k"].to_numpy() / (fill["gap"].to_numpy() + 1)
        x0, y0 = fill["x"].to_numpy(), fill["y"].to_numpy()
        fill = fill.with_columns(
            x=pl.Series(x0 + (fill["x_next"].to_numpy() - x0) * w),
            y=pl.Series(y0 + (fill["y_next"].to_numpy() - y0) * w),
            t=frame_time(pl.col("frame"), rate_hz),
        )
    cols = list(schema_of(tracks))
    if fill.height:
        # heading/velocity are the source's measurements: an imputed row has none (schema.py)
        opt = [c for c in OPTIONAL_SCHEMA if c in cols]
        fill = fill.with_columns(pl.lit(None, OPTIONAL_SCHEMA[c]).alias(c) for c in opt) if opt else fill
    out = pl.concat([obs.select(cols), fill.select(cols)]) if fill.height else obs
    return out.select(cols).sort(["scene", "agent", "frame"])
