"""The graph of each frame, its connected components, and the batch driver of the six centralities.

Pure numba over CSR-batched arrays (no I/O, no logging, no global state): frame ``k`` is rows
``frame_offsets[k]:frame_offsets[k+1]``. ``_run_frames`` hands blocks of frames to threads and each
frame writes only its own rows, so the output is bit-identical for any thread count. Every definition,
option and deviation from the paper is specified once, in ``docs/features.md``; the shortest-path
measures are in ``paths.py``, the spectral ones in ``spectral.py``. Set
``OPENBLAS_NUM_THREADS=1`` before numpy/scipy load: LAPACK threads inside the kernel threads
oversubscribe the cores.
"""

import math
from concurrent.futures import ThreadPoolExecutor

import numba
import numpy as np
from numba import njit

from ...config import WEIGHTINGS
from .paths import _paths
from .spectral import _katz, _spectrum

# Edge weighting codes, owned by config.WEIGHTINGS (A_ij for an edge, d_ij <= r, i != j;
# d = max(d_ij, d_min)); numba compiles them in as constants.
DISTANCE = WEIGHTINGS["distance"]  # A_ij = d, the paper's eq. (5); edge length d
INVERSE = WEIGHTINGS["inverse"]  # A_ij = 1 / d; edge length d
BINARY = WEIGHTINGS["binary"]  # A_ij = 1; edge length 1 (hops)

CENTRALITY_COLUMNS = ("degree", "closeness", "eigenvector", "betweenness", "power", "katz")

DEFAULT_RADIUS_M = 30.0  # proximity threshold r (~100 ft, HLTP's choice)
DEFAULT_D_MIN_M = 1.0  # distances below this are read as d_min (weights and lengths)
DEFAULT_KATZ_ALPHA_REL = 0.5  # Katz alpha = katz_alpha_rel / lambda_max(A of the frame)
DEFAULT_POWER_TERMS = 20  # K of the paper-literal power series (even: the sum is positive)


@njit(cache=True)
def _build_graph(pos, radius_m, weighting, d_min_m):
    """Neighbour lists of one frame (CSR, ascending neighbour index) with weights and lengths."""
    n = pos.shape[0]
    count = np.zeros(n, np.int64)
    for i in range(n):
        for j in range(i + 1, n):
            dx = pos[j, 0] - pos[i, 0]
            dy = pos[j, 1] - pos[i, 1]
            if math.sqrt(dx * dx + dy * dy) <= radius_m:
                count[i] += 1
                count[j] += 1
    indptr = np.zeros(n + 1, np.int64)
    for i in range(n):
        indptr[i + 1] = indptr[i] + count[i]
    nbr = np.empty(indptr[n], np.int64)
    weight = np.empty(indptr[n], np.float64)
    length = np.empty(indptr[n], np.float64)
    fill = indptr[:n].copy()
    for i in range(n):
        for j in range(i + 1, n):
            dx = pos[j, 0] - pos[i, 0]
            dy = pos[j, 1] - pos[i, 1]
            d = math.sqrt(dx * dx + dy * dy)
            if d <= radius_m:
                d = max(d, d_min_m)
                if weighting == DISTANCE:
                    w, ell = d, d
                elif weighting == INVERSE:
                    w, ell = 1.0 / d, d
                else:
                    w, ell = 1.0, 1.0
                for a, b in ((i, j), (j, i)):
                    nbr[fill[a]] = b
                    weight[fill[a]] = w
                    length[fill[a]] = ell
                    fill[a] += 1
    return indptr, nbr, weight, length


@njit(cache=True)
def _components(indptr, nbr):
    """Connected components: ``members`` grouped by component (ascending inside), ``comp_ptr``."""
    n = indptr.shape[0] - 1
    label = np.full(n, -1, np.int64)
    queue = np.empty(n, np.int64)
    ncomp = 0
    for s in range(n):
        if label[s] >= 0:
            continue
        label[s] = ncomp
        queue[0] = s
        head, tail = 0, 1
        while head < tail:
            v = queue[head]
            head += 1
            for e in range(indptr[v], indptr[v + 1]):
                w = nbr[e]
                if label[w] < 0:
                    label[w] = ncomp
                    queue[tail] = w
                    tail += 1
        ncomp += 1
    comp_ptr = np.zeros(ncomp + 1, np.int64)
    for v in range(n):
        comp_ptr[label[v] + 1] += 1
    for c in range(ncomp):
        comp_ptr[c + 1] += comp_ptr[c]
    members = np.empty(n, np.int64)
    fill = comp_ptr[:ncomp].copy()
    for v in range(n):
        members[fill[label[v]]] = v
        fill[label[v]] += 1
    return members, comp_ptr


@njit(cache=True)
def _local_graph(members, local, indptr, nbr, weight):
    """The component's A as a local CSR (local indices) and its envelope: first[a] = min(a, N(a))."""
    nc = members.shape[0]
    lptr = np.empty(nc + 1, np.int64)
    lptr[0] = 0
    for a in range(nc):
        lptr[a + 1] = lptr[a] + indptr[members[a] + 1] - indptr[members[a]]
    lnbr = np.empty(lptr[nc], np.int64)
    lw = np.empty(lptr[nc], np.float64)
    first = np.empty(nc, np.int64)
    for a in range(nc):
        f = a
        p = lptr[a]
        for e in range(indptr[members[a]], indptr[members[a] + 1]):
            b = local[nbr[e]]
            lnbr[p] = b
            lw[p] = weight[e]
            p += 1
            f = min(f, b)
        first[a] = f
    return lptr, lnbr, lw, first


@njit(cache=True)
def _frame(pos, radius_m, weighting, d_min_m, katz_alpha_rel, paper_closeness, paper_eigenvector,
           paper_power, power_terms, out):
    """All six centralities of one frame into ``out`` (n, 6); see compute_frame_centralities.

    The agents are first ordered by x (a stable sort; results go back to the input rows): along a
    road the adjacency is then banded, which the envelope Cholesky and the banded power series
    exploit, and neighbours sit close in memory.
    """
    n = pos.shape[0]
    if n == 0:
        return
    order = np.argsort(pos[:, 0], kind="mergesort")
    spos = np.empty((n, 2))
    for i in range(n):
        spos[i, 0] = pos[order[i], 0]
        spos[i, 1] = pos[order[i], 1]
    indptr, nbr, weight, length = _build_graph(spos, radius_m, weighting, d_min_m)
    members, comp_ptr = _components(indptr, nbr)
    ncomp = comp_ptr.shape[0] - 1
    local = np.empty(n, np.int64)
    for c in range(ncomp):
        for a in range(comp_ptr[c + 1] - comp_ptr[c]):
            local[members[comp_ptr[c] + a]] = a
    closeness = np.zeros(n)
    betweenness = np.zeros(n)
    eigen = np.zeros(n)
    power = np.ones(n)  # isolated node: exp(0) = 1
    katz = np.ones(n)  # isolated node: (1 - alpha 0)^-1 1 = 1
    lam1s = np.zeros(ncomp)  # largest eigenvalue of each component's A
    for c in range(ncomp):
        mem = members[comp_ptr[c]:comp_ptr[c + 1]]
        nc = mem.shape[0]
        if nc == 1:
            continue
        lptr, lnbr, lw, first = _local_graph(mem, local, indptr, nbr, weight)
        pw = np.empty(nc)
        lam1s[c], v1 = _spectrum(lptr, lnbr, lw, first, paper_power, power_terms, pw)
        for a in range(nc):
            power[mem[a]] = pw[a]
        if paper_eigenvector:
            for a in range(nc):
                strength = 0.0
                for p in range(lptr[a], lptr[a + 1]):
                    strength += lw[p]
                eigen[mem[a]] = strength / lam1s[c]
        else:
            total = 0.0
            norm = 0.0
            for a in range(nc):
                total += v1[a]
                norm += v1[a] * v1[a]
            scale = 1.0 / math.sqrt(norm)
            if total < 0.0:
                scale = -scale
            for a in range(nc):
                eigen[mem[a]] = v1[a] * scale
        _paths(mem, indptr, nbr, length, closeness, betweenness)
        if paper_closeness:
            for a in range(nc):
                v = mem[a]
                total = 0.0
                for e in range(indptr[v], indptr[v + 1]):
                    total += length[e]
                closeness[v] = (indptr[v + 1] - indptr[v] - 1) / total
    lam_frame = 0.0
    for c in range(ncomp):
        lam_frame = max(lam_frame, lam1s[c])
    alpha = katz_alpha_rel / lam_frame if lam_frame > 0.0 else 0.0
    for c in range(ncomp):
        mem = members[comp_ptr[c]:comp_ptr[c + 1]]
        nc = mem.shape[0]
        if nc > 1:
            lptr, lnbr, lw, first = _local_graph(mem, local, indptr, nbr, weight)
            kz = np.empty(nc)
            _katz(lptr, lnbr, lw, first, alpha, np.empty((nc, nc)), kz)
            for a in range(nc):
                katz[mem[a]] = kz[a]
    for i in range(n):
        r = order[i]
        out[r, 0] = indptr[i + 1] - indptr[i]
        out[r, 1] = closeness[i]
        out[r, 2] = eigen[i]
        out[r, 3] = betweenness[i]
        out[r, 4] = power[i]
        out[r, 5] = katz[i]


@njit(cache=True, nogil=True)
def _frames(positions, frame_offsets, k0, k1, radius_m, weighting, d_min_m, katz_alpha_rel, paper_closeness,
            paper_eigenvector, paper_power, power_terms, out):
    """Frames ``k0:k1``, each writing only its own rows of ``out``; releases the GIL for the thread pool."""
    for k in range(k0, k1):
        a = frame_offsets[k]
        b = frame_offsets[k + 1]
        _frame(positions[a:b], radius_m, weighting, d_min_m, katz_alpha_rel, paper_closeness,
               paper_eigenvector, paper_power, power_terms, out[a:b])


# Blocks of frames per thread: several, taken in turn, so that a block of large frames does not leave
# the other threads idle at the end.
BLOCKS_PER_THREAD = 4


def _run_frames(pos, offsets, args, out):
    """``_frames`` over all frames on ``get_threads()`` threads: blocks of about equal rows from a pool.

    Python threads rather than a numba ``prange``: the same speed (``bench/features.py``), but the
    ``parallel=True`` driver took ~20 s to compile on every cold start (a fresh install, each CI
    process) against ~7 s for this sequential one; the kernels below it are compiled either way.
    """
    n_frames = offsets.shape[0] - 1
    threads = min(get_threads(), n_frames)
    if threads <= 1:
        _frames(pos, offsets, 0, n_frames, *args, out)
        return
    bounds = np.unique(np.searchsorted(offsets, np.linspace(0, offsets[-1], BLOCKS_PER_THREAD * threads + 1)))
    bounds[0], bounds[-1] = 0, n_frames
    with ThreadPoolExecutor(threads) as pool:
        for f in [pool.submit(_frames, pos, offsets, a, b, *args, out) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]:
            f.result()


def _offsets(offsets, n_rows, name):
    """Validate CSR offsets: int64, (K+1,), offsets[0] == 0, non-decreasing, offsets[-1] == n_rows."""
    arr = np.asarray(offsets)
    if arr.ndim != 1 or arr.shape[0] < 1:
        raise ValueError(f"{name} must be a 1-D array of K+1 >= 1 offsets, got shape {arr.shape}")
    if arr.shape[0] > 1 and not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{name} must hold integers, got dtype {arr.dtype}")
    arr = np.ascontiguousarray(arr, dtype=np.int64)
    if arr[0] != 0 or arr[-1] != n_rows or np.any(np.diff(arr) < 0):
        raise ValueError(f"{name} must start at 0, never decrease and end at the row count {n_rows}")
    return arr


def compute_frame_centralities(
    positions,
    frame_offsets,
    radius_m=DEFAULT_RADIUS_M,
    weighting=DISTANCE,
    d_min_m=DEFAULT_D_MIN_M,
    katz_alpha_rel=DEFAULT_KATZ_ALPHA_REL,
    paper_closeness=False,
    paper_eigenvector=False,
    paper_power=False,
    power_terms=DEFAULT_POWER_TERMS,
):
    """Six centralities of every agent in the dynamic geometric graph of its frame.

    Columns ``CENTRALITY_COLUMNS``: degree, closeness, eigenvector, betweenness, power, Katz. Their
    definitions (textbook by default, the paper's with the ``paper_*`` options), the graph (edge
    iff d_ij <= r, the d_min floor, the weightings), the numerics and the finiteness bounds are
    specified in ``docs/features.md``; the networkx oracles in ``tests/test_kernels.py`` check them.

    Parameters
    ----------
    positions : ndarray, shape (M, 2), float64
        Agent positions in metres, rows grouped by frame. Must be finite.
    frame_offsets : ndarray, shape (F + 1,), int64
        Frame k is rows ``frame_offsets[k]:frame_offsets[k+1]``; ``frame_offsets[0] == 0``,
        ``frame_offsets[-1] == M``. Empty frames (equal offsets) and F = 0 are allowed.
    radius_m : float
        Proximity threshold r in metres, > 0 and finite (edge iff d <= r).
    weighting : int
        ``DISTANCE``, ``INVERSE`` or ``BINARY`` (the codes of ``config.WEIGHTINGS``).
    d_min_m : float
        Distance floor d_min in metres, > 0 and finite.
    katz_alpha_rel : float
        Katz decay relative to 1 / lambda_max of the frame, in [0, 1).
    paper_closeness, paper_eigenvector, paper_power : bool
        Use the paper-literal formula for that column instead of the textbook one.
    power_terms : int
        K of the paper-literal power series, >= 0 (even K keeps it positive).

    Returns
    -------
    ndarray, shape (M, 6), float64
        Columns ``CENTRALITY_COLUMNS``, row-aligned with ``positions``. Finite for any finite
        input. A one-agent frame gives (0, 0, 0, 0, 1, 1).

    Raises
    ------
    ValueError
        On a wrong shape, non-finite positions, inconsistent offsets or an out-of-range option.
    """
    pos = np.ascontiguousarray(positions, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != 2:
        raise ValueError(f"positions must have shape (M, 2), got {pos.shape}")
    if not np.all(np.isfinite(pos)):
        raise ValueError("positions must be finite (impute or drop NaN rows before the kernels)")
    offsets = _offsets(frame_offsets, pos.shape[0], "frame_offsets")
    if not (math.isfinite(radius_m) and radius_m > 0.0):
        raise ValueError(f"radius_m must be finite and > 0, got {radius_m}")
    if not (math.isfinite(d_min_m) and d_min_m > 0.0):
        raise ValueError(f"d_min_m must be finite and > 0, got {d_min_m}")
    if weighting not in WEIGHTINGS.values():
        raise ValueError(f"weighting must be one of the codes {WEIGHTINGS}, got {weighting}")
    if not 0.0 <= katz_alpha_rel < 1.0:
        raise ValueError(f"katz_alpha_rel must lie in [0, 1), got {katz_alpha_rel}")
    if int(power_terms) != power_terms or power_terms < 0:
        raise ValueError(f"power_terms must be an integer >= 0, got {power_terms}")
    out = np.zeros((pos.shape[0], len(CENTRALITY_COLUMNS)), np.float64)
    _run_frames(pos, offsets, (float(radius_m), int(weighting), float(d_min_m), float(katz_alpha_rel),
                               bool(paper_closeness), bool(paper_eigenvector), bool(paper_power), int(power_terms)), out)
    return out


def set_threads(n):
    """Set the number of threads of the parallel kernels (``numba.set_num_threads``).

    Parameters
    ----------
    n : int
        Between 1 and ``numba.config.NUMBA_NUM_THREADS``.

    Returns
    -------
    int
        The previous thread count.
    """
    if not 1 <= int(n) <= numba.config.NUMBA_NUM_THREADS:
        raise ValueError(f"threads must lie in [1, {numba.config.NUMBA_NUM_THREADS}], got {n}")
    previous = numba.get_num_threads()
    numba.set_num_threads(int(n))
    return previous


def get_threads():
    """Number of threads the parallel kernels use now."""
    return numba.get_num_threads()
