"""Neighbour selection kernels for the sample index: numba over arrays, no I/O.

For every sample (a target row in a frame), the agents of the same frame inside the target's
sensing range, nearest first, capped. Two ranges: the CS-LSTM grid (the target's lane and the two
adjacent lanes, a longitudinal reach of 90 ft either way) for highway data, and a radius.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

GRID = 0
RADIUS = 1


@njit(cache=True, parallel=True)
def _count_and_fill(frame_offsets, sample_row, sample_group, x, y, lane, mode, reach_m, cap, out, counts):
    for s in prange(sample_row.shape[0]):
        i = sample_row[s]
        g = sample_group[s]
        lo, hi = frame_offsets[g], frame_offsets[g + 1]
        m = hi - lo
        dist = np.empty(m)
        idx = np.empty(m, dtype=np.int64)
        k = 0
        for j in range(lo, hi):
            if j == i:
                continue
            dx = x[j] - x[i]
            dy = y[j] - y[i]
            if mode == GRID and (abs(dx) >= reach_m or lane[i] < 0 or lane[j] < 0 or abs(lane[j] - lane[i]) > 1):
                continue
            d = np.sqrt(dx * dx + dy * dy)
            if mode == RADIUS and d > reach_m:
                continue
            dist[k] = d
            idx[k] = j
            k += 1
        order = np.argsort(dist[:k], kind="mergesort")  # stable: ties keep row order
        n = min(k, cap)
        for q in range(n):
            out[s, q] = idx[order[q]]
        counts[s] = n


def compute_neighbours(
    frame_offsets: np.ndarray,
    sample_row: np.ndarray,
    sample_group: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    lane: np.ndarray,
    mode: int,
    reach_m: float,
    cap: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Rows of each sample's neighbours, nearest first.

    Parameters
    ----------
    frame_offsets : int64 (G+1,), rows ``frame_offsets[g]:frame_offsets[g+1]`` are one frame.
    sample_row : int64 (S,), the target's row of each sample; ``sample_group`` int64 (S,) its frame.
    x, y : float64 (M,) positions (m); lane : int64 (M,) lane id, -1 where unknown.
    mode : ``GRID`` (|dx| < reach and |lane difference| <= 1; x is along the road) or ``RADIUS``
        (Euclidean distance <= reach).
    cap : at most this many per sample.

    Returns
    -------
    rows : int64 (S, cap), -1 padded; counts : int64 (S,).
    """
    s = sample_row.shape[0]
    out = np.full((s, max(cap, 1)), -1, dtype=np.int64)
    counts = np.zeros(s, dtype=np.int64)
    if s:
        _count_and_fill(frame_offsets.astype(np.int64), sample_row.astype(np.int64), sample_group.astype(np.int64),
                        x.astype(np.float64), y.astype(np.float64), lane.astype(np.int64), mode, float(reach_m),
                        cap, out, counts)
    return out[:, :cap], counts
