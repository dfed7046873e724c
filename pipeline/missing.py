"""The missing-frame protocol: drop K observed steps of every agent in every sample's window, refill.

The paper's Table 1 drops 3, 5, 8 or 10 of Argoverse's 20 observed steps and fills them by linear
interpolation; it does not say which steps, nor what happens at the window's ends. Our rule
(``docs/missing.md``):

* A *window* is the H observed steps ``t-H+1 .. t`` of a prediction time t in a scene. All
  samples with the same (scene, t) share it (Argoverse: one window per scenario; highway data:
  one per frame that has samples, whatever the number of targets at that frame).
* In every window, each agent loses ``min(K, n)`` of its ``n`` eligible steps: its observed
  steps in the window, except a target's step at t, which is never dropped (every sample keeps its
  reference position). ``random`` picks them uniformly (a hash of seed, scene, t, agent, frame),
  ``burst`` a contiguous run of the eligible steps (start from a hash of seed, scene, t, agent).
  The choice depends on nothing but these names, so it is the same however the data is chunked.
* The remaining steps of the window are the only inputs to the refill: between two of them,
  linear interpolation in time; before the first or after the last, linear extrapolation from the
  two nearest remaining steps (one remaining step is held). The refill covers the agent's span of
  original observations in the window, per track segment; nothing outside the window, and so
  nothing after t, is ever read. An agent with no remaining step is absent from the window.
* The graph of each window frame is rebuilt from these positions (every refilled agent is a node)
  and the behavior criteria are recomputed along the window, which starts a new segment (BTI = 0 at
  its first step, BCI = 0 at its first two).

This module is pure: tables and arrays in, tables out. :mod:`mftraj.pipeline.stages.make_missing`
does the I/O.
"""

from __future__ import annotations

import zlib

import numpy as np
import polars as pl
from numba import njit

from ..config import FeaturesConfig, MissingConfig
from .features import _codes, _run_starts, compute_features

_GOLD = np.uint64(0x9E3779B97F4A7C15)


@njit(cache=True)
def _mix(h, v):
    """One splitmix64 round of ``h`` combined with ``v`` (both uint64)."""
    z = h + v * _GOLD + _GOLD
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@njit(cache=True)
def _flagged(flag, lo, hi):
    """The rows in ``lo .. hi - 1`` where ``flag`` is set (array and count)."""
    rows = np.empty(hi - lo, dtype=np.int64)
    n = 0
    for r in range(lo, hi):
        if flag[r]:
            rows[n] = r
            n += 1
    return rows, n


@njit(cache=True)
def choose_drops(offsets, frame, eligible, scene_code, t, agent, seed, k, burst):
    """Which rows to drop: ``min(k, eligible)`` of each group's eligible rows.

    Rows are grouped (CSR ``offsets``) by window and agent and sorted by frame within a group;
    ``scene_code``, ``t`` and ``agent`` are per group. Returns a bool per row.
    """
    drop = np.zeros(frame.shape[0], dtype=np.bool_)
    for g in range(offsets.shape[0] - 1):
        rows, n = _flagged(eligible, offsets[g], offsets[g + 1])
        m = min(k, n)
        if m == 0:
            continue
        h = _mix(_mix(_mix(np.uint64(seed), np.uint64(scene_code[g])), np.uint64(t[g])), np.uint64(agent[g]))
        if burst:
            start = h % np.uint64(n - m + 1)
            for i in range(m):
                drop[rows[start + np.uint64(i)]] = True
        else:
            keys = np.empty(n, dtype=np.uint64)
            for i in range(n):
                keys[i] = _mix(h, np.uint64(frame[rows[i]]))
            for i in np.argsort(keys)[:m]:
                drop[rows[i]] = True
    return drop


@njit(cache=True)
def refill(offsets, frame, x, y, kept):
    """Positions of every frame of each group's span from its kept rows only.

    Groups (CSR ``offsets``, one per window, agent and segment, rows sorted by frame) cover the
    frames ``frame[lo] .. frame[hi - 1]``. Returns (group, frame, x, y, kept) of the output rows;
    a group without a kept row has none.
    """
    total = 0
    for g in range(offsets.shape[0] - 1):
        lo, hi = offsets[g], offsets[g + 1]
        for r in range(lo, hi):
            if kept[r]:
                total += frame[hi - 1] - frame[lo] + 1
                break
    og = np.empty(total, dtype=np.int64)
    of = np.empty(total, dtype=np.int64)
    ox = np.empty(total)
    oy = np.empty(total)
    ok = np.zeros(total, dtype=np.bool_)
    o = 0
    for g in range(offsets.shape[0] - 1):
        lo, hi = offsets[g], offsets[g + 1]
        ks, n = _flagged(kept, lo, hi)
        if n == 0:
            continue
        j = 0  # index into ks of the last kept row at or before f
        for f in range(frame[lo], frame[hi - 1] + 1):
            while j + 1 < n and frame[ks[j + 1]] <= f:
                j += 1
            if n == 1:
                a, b = ks[0], ks[0]
            elif f < frame[ks[0]]:
                a, b = ks[0], ks[1]  # before the first kept step: extrapolate back
            elif j == n - 1:
                a, b = ks[n - 2], ks[n - 1]  # at or after the last: extrapolate forward
            else:
                a, b = ks[j], ks[j + 1]
            if a == b:
                px, py = x[a], y[a]
            else:
                w = (f - frame[a]) / (frame[b] - frame[a])
                px, py = x[a] + (x[b] - x[a]) * w, y[a] + (y[b] - y[a]) * w
            og[o], of[o], ox[o], oy[o] = g, f, px, py
            ok[o] = frame[ks[j]] == f
            o += 1
    return og, of, ox, oy, ok


def scene_codes(scenes: pl.Series) -> np.ndarray:
    """A stable integer per scene name (CRC-32): the drop choice must not depend on chunking."""
    names, inverse = np.unique(scenes.to_numpy().astype(str), return_inverse=True)
    return np.array([zlib.crc32(s.encode()) for s in names], dtype=np.uint64)[inverse.ravel()]


def window_name(scene: pl.Expr, t: pl.Expr) -> pl.Expr:
    """The derived set's scene name of a window: ``<scene>@<t>``, t zero-padded so names sort by t."""
    return pl.concat_str([scene, pl.lit("@"), t.cast(pl.String).str.zfill(6)])


def window_rows(tracks: pl.DataFrame, windows: pl.DataFrame, history: int) -> pl.DataFrame:
    """The observed rows of every window: columns scene, t, agent, frame, x, y, segment.

    ``windows`` holds (scene, t, agent) for the targets of each window; a row of agent a at frame
    f belongs to every window with ``t - history < f <= t``. Sorted by (scene, t, agent, frame).
    """
    ts = windows.select("scene", "t").unique()
    obs = tracks.filter(pl.col("observed")).select("scene", "agent", "frame", "x", "y", "segment")
    rows = (
        obs.with_columns(t=pl.int_ranges(pl.col("frame"), pl.col("frame") + history))
        .explode("t")
        .join(ts, on=["scene", "t"], how="semi")
    )
    targets = windows.select("scene", "t", "agent", is_target=pl.lit(True))
    return (rows.join(targets, on=["scene", "t", "agent"], how="left")
            .with_columns(pl.col("is_target").fill_null(False))
            .sort("scene", "t", "agent", "frame"))


def drop_and_refill(rows: pl.DataFrame, cfg: MissingConfig) -> pl.DataFrame:
    """Apply the drop and refill rule to :func:`window_rows` output.

    Returns scene, t, agent, frame, x, y, segment, kept (True where the step was observed and not
    dropped), sorted by (scene, t, agent, frame).
    """
    if rows.height == 0:
        return rows.select("scene", "t", "agent", "frame", "x", "y", "segment").with_columns(kept=pl.lit(True))
    scene, agent = _codes(rows["scene"]), rows["agent"].to_numpy()
    frame, t = rows["frame"].to_numpy().astype(np.int64), rows["t"].to_numpy().astype(np.int64)
    offsets = _run_starts(scene, t, agent)  # one group per window and agent
    starts = offsets[:-1]
    eligible = ~(rows["is_target"].to_numpy() & (frame == t))
    drop = choose_drops(offsets, frame, eligible, scene_codes(rows["scene"][starts]), t[starts],
                        agent[starts].astype(np.int64), cfg.seed, cfg.drop, cfg.pattern == "burst")
    # refill groups: an agent's rows of one window, split where its track segment changes
    g_off = _run_starts(scene, t, agent, rows["segment"].to_numpy())
    seg_starts = g_off[:-1]
    g, f, x, y, kept = refill(g_off, frame, rows["x"].to_numpy().astype(np.float64),
                              rows["y"].to_numpy().astype(np.float64), ~drop)
    head = rows[seg_starts].select("scene", "t", "agent", "segment")[g]
    return head.with_columns(frame=pl.Series(f), x=pl.Series(x), y=pl.Series(y), kept=pl.Series(kept)).select(
        "scene", "t", "agent", "frame", "x", "y", "segment", "kept")


def window_features(filled: pl.DataFrame, rate_hz: float, cfg: FeaturesConfig) -> pl.DataFrame:
    """The behavior criteria of every refilled row, each window its own graph sequence and segment."""
    from .schema import frame_time

    tbl = filled.with_columns(scene=window_name(pl.col("scene"), pl.col("t")), observed=pl.lit(True),
                              available=pl.col("t"), t=frame_time(pl.col("frame"), rate_hz))
    tbl = tbl.sort("scene", "agent", "frame")
    return compute_features(tbl, cfg)

