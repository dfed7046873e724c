"""Behaviour criteria along each track: magnitude (BMI), 1st and 2nd backward derivative (BTI, BCI).

Pure numba over CSR-batched arrays (no I/O); the formulas and the paper's beside them are in
``docs/features.md``.
"""

import numpy as np
from numba import njit, prange

from .graph import CENTRALITY_COLUMNS, _offsets

CRITERIA_COLUMNS = tuple(f"{index}_{name}" for index in ("bmi", "bti", "bci") for name in CENTRALITY_COLUMNS)


@njit(cache=True, parallel=True)
def _criteria(values, times_s, track_offsets, cumulative_degree, out):
    """Batch driver of compute_behavior_criteria: one prange iteration per track."""
    ncol = values.shape[1]
    for k in prange(track_offsets.shape[0] - 1):
        start = track_offsets[k]
        stop = track_offsets[k + 1]
        for c in range(ncol):
            cumulative = 0.0
            j_prev = 0.0
            g_prev = 0.0
            for t in range(start, stop):
                j = values[t, c]
                if c == 0 and cumulative_degree:
                    cumulative += j
                    j = cumulative
                out[t, c] = abs(j)
                if t > start:
                    h1 = times_s[t] - times_s[t - 1]
                    g = (j - j_prev) / h1
                    out[t, ncol + c] = abs(g)
                    if t > start + 1:
                        h2 = times_s[t - 1] - times_s[t - 2]
                        out[t, 2 * ncol + c] = abs(2.0 * (g - g_prev) / (h1 + h2))
                    g_prev = g
                j_prev = j


def compute_behavior_criteria(values, times_s, track_offsets, cumulative_degree=False):
    r"""Behaviour magnitude, tendency and curvature indices (BMI, BTI, BCI) along each track.

    For each track and each of the six centrality columns J, with backward differences over the
    real steps :math:`h_1 = t_i - t_{i-1}`, :math:`h_2 = t_{i-1} - t_{i-2}`:

    .. math::

        \mathrm{BMI} = |J_i|, \quad
        \mathrm{BTI} = \left|\frac{J_i - J_{i-1}}{h_1}\right|, \quad
        \mathrm{BCI} = \left|\frac{2}{h_1 + h_2}\left(\frac{J_i - J_{i-1}}{h_1}
                       - \frac{J_{i-1} - J_{i-2}}{h_2}\right)\right|

    (paper eqs. 12-14, whose second-derivative formula has a typo). Only the current and earlier
    rows enter, so no output depends on the future. At a track's start BTI = 0 on its first row and
    BCI = 0 on its first two rows. With ``cumulative_degree`` column 0 is first replaced by the
    paper's :math:`J_t(D) = |N_t| + J_{t-1}(D)` (a running sum from the track's first row).

    Parameters
    ----------
    values : ndarray, shape (M, 6), float64
        Centralities (``compute_frame_centralities`` output re-ordered by track, then time).
    times_s : ndarray, shape (M,), float64
        Time of each row in seconds, strictly increasing inside each track.
    track_offsets : ndarray, shape (T + 1,), int64
        Track k (one continuous segment) is rows ``track_offsets[k]:track_offsets[k+1]``.
    cumulative_degree : bool
        Use the paper's cumulative degree for column 0.

    Returns
    -------
    ndarray, shape (M, 18), float64
        Columns ``CRITERIA_COLUMNS``: BMI (6), BTI (6), BCI (6), in ``CENTRALITY_COLUMNS`` order.

    Raises
    ------
    ValueError
        On a wrong shape, non-finite values or times, inconsistent offsets, or a time step <= 0
        inside a track.
    """
    vals = np.ascontiguousarray(values, dtype=np.float64)
    if vals.ndim != 2 or vals.shape[1] != len(CENTRALITY_COLUMNS):
        raise ValueError(f"values must have shape (M, {len(CENTRALITY_COLUMNS)}), got {vals.shape}")
    times = np.ascontiguousarray(times_s, dtype=np.float64)
    if times.shape != (vals.shape[0],):
        raise ValueError(f"times_s must have shape ({vals.shape[0]},), got {times.shape}")
    if not (np.all(np.isfinite(vals)) and np.all(np.isfinite(times))):
        raise ValueError("values and times_s must be finite")
    offsets = _offsets(track_offsets, vals.shape[0], "track_offsets")
    inside = np.ones(max(vals.shape[0] - 1, 0), np.bool_)  # step i -> i+1 lies inside a track
    starts = offsets[1:-1]
    inside[starts[(starts > 0) & (starts < vals.shape[0])] - 1] = False
    if np.any(np.diff(times)[inside] <= 0.0):
        raise ValueError("times_s must be strictly increasing inside each track")
    out = np.zeros((vals.shape[0], len(CRITERIA_COLUMNS)), np.float64)
    _criteria(vals, times, offsets, bool(cumulative_degree), out)
    return out
