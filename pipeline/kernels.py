"""Numba kernels for MFTraj's behaviour features: graph centralities per frame, criteria per track.

This module owns the arithmetic of the behaviour-aware module (paper section 3.2): the dynamic
geometric graph of each frame, its six centralities, and the magnitude / tendency / curvature
indices (BMI, BTI, BCI) along each track. It is pure: arrays in, arrays out, no I/O, no logging,
no global state; it imports only numpy and numba (plus ``math`` and ``warnings`` from the standard
library). Batching uses CSR offsets: frame ``k`` is rows ``frame_offsets[k]:frame_offsets[k+1]``,
track ``k`` is rows ``track_offsets[k]:track_offsets[k+1]``. The batch kernels are
``parallel=True`` with ``prange`` over frames (tracks); each iteration writes only its own rows, so
the output is bit-identical for any thread count. Definitions, options and every deviation from the
paper are in ``docs/features.md``. Set ``OPENBLAS_NUM_THREADS=1`` before numpy/scipy load: LAPACK
threads inside the prange threads oversubscribe the cores.

Without numba the same code runs as plain Python (one warning at import, orders of magnitude
slower).
"""

import math
import warnings

import numpy as np

try:
    import numba
    from numba import njit, prange
except ImportError:  # pragma: no cover - exercised by a subprocess test
    numba = None
    prange = range

    def njit(*args, **kwargs):
        """Stand-in for ``numba.njit``: return the function unchanged."""
        if len(args) == 1 and callable(args[0]) and not kwargs:
            return args[0]
        return lambda f: f

    warnings.warn(
        "numba is not installed: feature kernels run in pure Python, orders of magnitude slower; "
        "pip install numba",
        RuntimeWarning,
        stacklevel=2,
    )

__all__ = [
    "BINARY",
    "CENTRALITY_COLUMNS",
    "CHEB_DEGREE",
    "CRITERIA_COLUMNS",
    "DEFAULT_D_MIN_M",
    "DEFAULT_KATZ_ALPHA_REL",
    "DEFAULT_POWER_TERMS",
    "DEFAULT_RADIUS_M",
    "DISTANCE",
    "INVERSE",
    "TIE_RTOL",
    "WEIGHTING_NAMES",
    "compute_behavior_criteria",
    "compute_frame_centralities",
    "get_threads",
    "set_threads",
]

# Edge weighting codes (A_ij for an edge, d_ij <= r, i != j; d = max(d_ij, d_min)).
DISTANCE = 0  # A_ij = d, the paper's eq. (5); edge length d
INVERSE = 1  # A_ij = 1 / d; edge length d
BINARY = 2  # A_ij = 1; edge length 1 (hops)
WEIGHTING_NAMES = ("distance", "inverse", "binary")  # index = code

CENTRALITY_COLUMNS = ("degree", "closeness", "eigenvector", "betweenness", "power", "katz")
CRITERIA_COLUMNS = tuple(f"{index}_{name}" for index in ("bmi", "bti", "bci") for name in CENTRALITY_COLUMNS)

DEFAULT_RADIUS_M = 30.0  # proximity threshold r (~100 ft, HLTP's choice)
DEFAULT_D_MIN_M = 1.0  # distances below this are read as d_min (weights and lengths)
DEFAULT_KATZ_ALPHA_REL = 0.5  # Katz alpha = katz_alpha_rel / lambda_max(A of the frame)
DEFAULT_POWER_TERMS = 20  # K of the paper-literal power series (even: the sum is positive)
TIE_RTOL = 1e-12  # two path lengths within this relative gap are equally short
CHEB_DEGREE = 14  # Chebyshev degree of exp(A_hat); truncation < sum_{k>14} 2 I_k(1) < 5e-17

_DBL_MAX = 1.7976931348623157e308


# ----------------------------------------------------------------------------------- graph helpers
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
def _heap_push(key, node, size, k, v):
    """Push (k, v) on a binary min-heap stored in ``key``/``node``; return the new size."""
    i = size
    while i > 0:
        parent = (i - 1) // 2
        if key[parent] < k or (key[parent] == k and node[parent] < v):
            break
        key[i] = key[parent]
        node[i] = node[parent]
        i = parent
    key[i] = k
    node[i] = v
    return size + 1


@njit(cache=True)
def _heap_pop(key, node, size):
    """Pop the minimum of the heap; return (key, node, new size)."""
    top_k, top_v = key[0], node[0]
    size -= 1
    k, v = key[size], node[size]
    i = 0
    while True:
        child = 2 * i + 1
        if child >= size:
            break
        if child + 1 < size and (
            key[child + 1] < key[child] or (key[child + 1] == key[child] and node[child + 1] < node[child])
        ):
            child += 1
        if k < key[child] or (k == key[child] and v < node[child]):
            break
        key[i] = key[child]
        node[i] = node[child]
        i = child
    if size > 0:
        key[i] = k
        node[i] = v
    return top_k, top_v, size


@njit(cache=True)
def _paths_dial(members, indptr, nbr, length, width, nring, closeness, betweenness):
    """_paths with the bucket queue: a ring of ``nring`` (a power of two) buckets of ``width``.

    Absolute bucket b = int(d / width) lives in slot b & (nring - 1). Popping from bucket ``cur``
    (d_v < (cur + 1) width) pushes only into buckets cur + 2 .. cur + 2 + lmax / width, so with
    nring >= lmax / width + 4 no two live buckets share a slot and every bucket, and every entry
    inside it (LIFO), comes out in the same order as with one array slot per bucket. Lengths are
    >= l_min = 2 width > TIE_RTOL * any distance here, so a settled u never passes the relaxation
    test. The component is first copied to a local CSR (local indices, same neighbour order) with
    unsigned indices: numba then emits no negative-index wraparound in the inner loops.
    """
    nc = members.shape[0]
    one = np.uint64(1)
    zero = np.uint64(0)
    lptr = np.empty(nc + 1, np.uint64)
    local = np.empty(indptr.shape[0] - 1, np.uint64)
    lptr[0] = zero
    for a in range(nc):
        v = members[a]
        local[v] = np.uint64(a)
        lptr[a + 1] = lptr[a] + np.uint64(indptr[v + 1] - indptr[v])
    mc = lptr[nc]
    lnbr = np.empty(mc, np.uint64)
    llen = np.empty(mc, np.float64)
    p = zero
    for a in range(nc):
        v = members[a]
        for e in range(indptr[v], indptr[v + 1]):
            lnbr[p] = local[nbr[e]]
            llen[p] = length[e]
            p += one
    mask = np.uint64(nring - 1)
    head = np.full(nring, -1, np.int64)  # bucket slot b: entries head[b], link[head[b]], ... (-1 ends)
    link = np.empty(mc + one, np.int64)
    qnode = np.empty(mc + one, np.uint64)
    dist = np.empty(nc)
    sigma = np.empty(nc)
    delta = np.empty(nc)
    settled = np.empty(nc, np.bool_)
    order = np.empty(nc, np.uint64)  # settle order
    pend = np.empty(nc, np.uint64)  # predecessors of a: preds[lptr[a]:pend[a]]
    preds = np.empty(mc, np.uint64)
    unc = np.uint64(nc)
    for s in range(nc):
        us = np.uint64(s)
        for a in range(nc):
            dist[a] = np.inf
            delta[a] = 0.0
            sigma[a] = 0.0
            settled[a] = False
            pend[a] = lptr[a]
        dist[us] = 0.0
        sigma[us] = 1.0
        nset = zero
        qnode[0] = us
        link[0] = -1
        head[0] = 0
        used = one
        cur = zero
        while nset < unc:
            while head[cur & mask] < 0:
                cur += one
            slot = cur & mask
            entry = np.uint64(head[slot])
            head[slot] = link[entry]
            v = qnode[entry]
            if settled[v]:
                continue  # stale entry: v was settled from a shorter one
            settled[v] = True
            order[nset] = v
            nset += one
            dv = dist[v]
            sv = sigma[v]
            for e in range(lptr[v], lptr[v + one]):
                u = lnbr[e]
                nd = dv + llen[e]
                du = dist[u]
                if nd <= du + TIE_RTOL * du:  # as short as the best so far, or shorter
                    if du == np.inf or nd < du - TIE_RTOL * du:  # strictly shorter: a new best
                        pend[u] = lptr[u]
                        sigma[u] = 0.0
                    if nd < du:
                        dist[u] = nd
                        b = np.uint64(int(nd / width)) & mask
                        qnode[used] = u
                        link[used] = head[b]
                        head[b] = np.int64(used)
                        used += one
                    preds[pend[u]] = v
                    pend[u] += one
                    sigma[u] += sv
        head[:] = -1  # drop stale entries
        total_dist = 0.0
        for k in range(nset):
            total_dist += dist[order[k]]
        closeness[members[s]] = (nc - 1) / total_dist
        for k in range(nc - 1, 0, -1):
            w = order[np.uint64(k)]
            coeff = (1.0 + delta[w]) / sigma[w]
            for q in range(lptr[w], pend[w]):
                u = preds[q]
                delta[u] += sigma[u] * coeff
            betweenness[members[w]] += 0.5 * delta[w]  # undirected: each unordered pair counted once


@njit(cache=True)
def _paths(members, indptr, nbr, length, closeness, betweenness):
    """Closeness and Brandes betweenness of one component (size >= 2), written at global rows.

    Dijkstra from every source s. Relaxing the edge v -> u from a settled v, a length within
    ``TIE_RTOL`` of u's best so far makes v one more shortest-path predecessor of u (sigma_u +=
    sigma_v); a strictly shorter one makes v the only one. Only settled nodes relax, so the
    predecessor graph is acyclic whatever the lengths; then Brandes' backward pass accumulates
    delta_s(v) = sum_{w: v in P(w)} sigma_v / sigma_w (1 + delta_s(w)), and closeness is
    (n_c - 1) / sum_t dist(s, t).

    The queue is a bucket queue (Dial) of width w = l_min / 2: a node in the lowest non-empty bucket
    has its final distance, since any other path to it leaves a node of that bucket or later by an
    edge >= l_min > w, and each of its predecessors lies >= l_min (1 - tiny) closer, in an earlier
    bucket. A push costs O(1) where a binary heap (the fallback, when the buckets would be too many
    or too narrow for the tie tolerance) costs O(log m). Bucket mode runs in ``_paths_dial`` (a
    ring of buckets, local unsigned CSR; same settle order, bit-identical results); the loop below
    is the heap fallback.
    """
    n = indptr.shape[0] - 1
    nc = members.shape[0]
    lmin = np.inf
    lmax = 0.0
    mc = 0
    for v in members:
        mc += indptr[v + 1] - indptr[v]
        for e in range(indptr[v], indptr[v + 1]):
            lmin = min(lmin, length[e])
            lmax = max(lmax, length[e])
    width = 0.5 * lmin
    bound = nc * lmax  # any tentative distance: a shortest path (< nc edges) plus one edge
    use_buckets = TIE_RTOL * bound < 0.25 * lmin and bound / width < 8.0 * mc + 1024.0
    if use_buckets:
        nring = 8
        while nring < lmax / width + 4.0:
            nring *= 2
        _paths_dial(members, indptr, nbr, length, width, nring, closeness, betweenness)
        return
    # heap fallback: lengths too short or too spread for the bucket width
    qnode = np.empty(mc + 1, np.int64)
    qkey = np.empty(mc + 1, np.float64)
    dist = np.full(n, np.inf)
    sigma = np.zeros(n)
    delta = np.zeros(n)
    settled = np.zeros(n, np.bool_)
    order = np.empty(nc, np.int64)  # settle order
    npred = np.zeros(n, np.int64)  # predecessors of v: preds[indptr[v]:indptr[v] + npred[v]]
    preds = np.empty(indptr[n], np.int64)
    for s in members:
        for v in members:
            dist[v] = np.inf
            delta[v] = 0.0
            sigma[v] = 0.0
            npred[v] = 0
            settled[v] = False
        dist[s] = 0.0
        sigma[s] = 1.0
        nset = 0
        used = _heap_push(qkey, qnode, 0, 0.0, s)
        while nset < nc and used > 0:
            _, v, used = _heap_pop(qkey, qnode, used)
            if settled[v]:
                continue  # stale entry: v was settled from a shorter one
            settled[v] = True
            order[nset] = v
            nset += 1
            dv = dist[v]
            sv = sigma[v]
            for e in range(indptr[v], indptr[v + 1]):
                u = nbr[e]
                nd = dv + length[e]
                du = dist[u]
                if nd <= du + TIE_RTOL * du:  # as short as the best so far, or shorter
                    if settled[u]:
                        continue  # (only with lengths below the tie tolerance)
                    if du == np.inf or nd < du - TIE_RTOL * du:  # strictly shorter: a new best
                        npred[u] = 0
                        sigma[u] = 0.0
                    if nd < du:
                        dist[u] = nd
                        used = _heap_push(qkey, qnode, used, nd, u)
                    preds[indptr[u] + npred[u]] = v
                    npred[u] += 1
                    sigma[u] += sv
        total_dist = 0.0
        for k in range(nset):
            total_dist += dist[order[k]]
        closeness[s] = (nset - 1) / total_dist
        for k in range(nset - 1, 0, -1):
            w = order[k]
            coeff = (1.0 + delta[w]) / sigma[w]
            for p in range(indptr[w], indptr[w] + npred[w]):
                u = preds[p]
                delta[u] += sigma[u] * coeff
            betweenness[w] += 0.5 * delta[w]  # undirected: each unordered pair counted once


@njit(cache=True)
def _cholesky_solve(chol, b):
    """Solve L L^T x = b for a lower-triangular Cholesky factor L."""
    n = b.shape[0]
    y = np.empty(n)
    for i in range(n):  # L y = b
        total = b[i]
        for j in range(i):
            total -= chol[i, j] * y[j]
        y[i] = total / chol[i, i]
    for i in range(n - 1, -1, -1):  # L^T x = y, column-oriented, in place
        y[i] /= chol[i, i]
        for j in range(i):
            y[j] -= chol[i, j] * y[i]
    return y


@njit(cache=True)
def _perron(adj, lam1, lam2):
    """Perron vector of an irreducible non-negative symmetric ``adj`` by inverse iteration.

    Shift sigma = lam1 (1 + 1e-8): sigma I - adj is positive definite with margin 1e-8 lam1, far
    above LAPACK's eigenvalue error (~n eps lam1), so one Cholesky factorisation serves every step.
    Each step shrinks the other eigen-directions by rho = (sigma - lam1) / (sigma - lam2); the
    caller guarantees lam1 - lam2 >= 1e-6 lam1 (rho < 0.01), and the steps run until
    rho^k < 1e-18 with one more for the start vector (uniform, so never orthogonal to the positive
    Perron vector). All iterates stay positive: (sigma I - adj)^-1 is a positive matrix.
    """
    nc = adj.shape[0]
    delta = 1e-8 * lam1
    rho = delta / (lam1 - lam2 + delta)
    steps = 2 + math.ceil(math.log(1e-18) / math.log(rho))
    shifted = -adj
    for a in range(nc):
        shifted[a, a] += lam1 + delta
    chol = np.linalg.cholesky(shifted)
    x = np.full(nc, 1.0 / math.sqrt(nc))
    for _ in range(steps):
        y = _cholesky_solve(chol, x)
        norm = 0.0
        for i in range(nc):
            norm += y[i] * y[i]
        norm = math.sqrt(norm)
        for i in range(nc):
            x[i] = y[i] / norm
    return x


# ----------------------------------------------------------------- sparse / envelope linear algebra
def _bessel_i(k, x):
    """Modified Bessel function I_k(x) by its power series (import time only, plain Python)."""
    total = 0.0
    term = (0.5 * x) ** k / math.factorial(k)
    j = 0
    while term > 1e-40 * total or j < 5:
        total += term
        j += 1
        term *= (0.25 * x * x) / (j * (j + k))
    return total


# exp(x) = I_0(1) + 2 sum_k I_k(1) T_k(x) on [-1, 1]: coefficients of T_0..T_CHEB_DEGREE
_CHEB_EXP = tuple((1.0 if k == 0 else 2.0) * _bessel_i(k, 1.0) for k in range(CHEB_DEGREE + 1))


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
def _env_cholesky(mat, first):
    """In-place Cholesky L L^T of the lower envelope of ``mat`` (row a: columns first[a]..a).

    The factor keeps the envelope (no fill before first[a]); cost sum_a (a - first[a])^2 / 2, i.e.
    n b^2 / 2 for half-bandwidth b, and n^3 / 6 when the envelope is full. Returns False at a
    pivot <= 0 (not positive definite) or a non-finite one.
    """
    n = first.shape[0]
    for i in range(n):
        fi = first[i]
        for j in range(fi, i + 1):
            k0 = max(fi, first[j])
            total = mat[i, j]
            for k in range(k0, j):
                total -= mat[i, k] * mat[j, k]
            if j < i:
                mat[i, j] = total / mat[j, j]
            else:
                if not total > 0.0 or not math.isfinite(total):
                    return False
                mat[i, i] = math.sqrt(total)
    return True


@njit(cache=True)
def _env_solve(chol, first, x):
    """Solve L L^T y = x in place for an envelope Cholesky factor from ``_env_cholesky``."""
    n = first.shape[0]
    for i in range(n):  # L y = x
        total = x[i]
        for k in range(first[i], i):
            total -= chol[i, k] * x[k]
        x[i] = total / chol[i, i]
    for i in range(n - 1, -1, -1):  # L^T y = x, column-oriented
        x[i] /= chol[i, i]
        xi = x[i]
        for k in range(first[i], i):
            x[k] -= chol[i, k] * xi


@njit(cache=True)
def _matvec(lptr, lnbr, lw, x, y):
    """y = A x on the local CSR."""
    for a in range(lptr.shape[0] - 1):
        total = 0.0
        for p in range(lptr[a], lptr[a + 1]):
            total += lw[p] * x[lnbr[p]]
        y[a] = total


@njit(cache=True)
def _perron_sparse(lptr, lnbr, lw, first, work):
    """Perron pair (ok, lambda_1, v) of a component's A by Lanczos, then shifted inverse iteration.

    Lanczos (full reorthogonalisation, uniform start, up to 48 steps) gives Ritz values
    theta_1 >= theta_2 and the Ritz vector; theta_1 <= lambda_1 (Ritz values lie inside the
    spectrum). If theta_1 - theta_2 < 1e-6 theta_1 the root may be nearly degenerate: ok = False
    and the caller takes the dense path. Otherwise sigma = theta_1 + margin with margin >= 1e-8
    theta_1 (four times the Ritz error estimate r^2 / gap): the envelope Cholesky of sigma I - A
    succeeds only if sigma > lambda_1 (else the margin grows tenfold, at most 6 times). Inverse
    iteration from the Ritz vector then shrinks the other eigen-directions by rho = (sigma -
    lambda_1) / (sigma - lambda_2) per step; it stops one step after the change of the (unit)
    iterate fell below 1e-13 and below 0.05 times the previous change (so rho < 0.05 and the error
    < 1e-13 * 0.05^2), else after 40 steps with ok = False. lambda_1 is the Rayleigh quotient of
    the result (error ~ the square of the vector's). ``work`` is an (n, n) scratch matrix; only the
    envelope is touched.
    """
    nc = first.shape[0]
    msteps = min(nc, 48)
    basis = np.empty((msteps + 1, nc))
    alpha = np.zeros(msteps)
    beta = np.zeros(msteps)
    w = np.empty(nc)
    for i in range(nc):
        basis[0, i] = 1.0 / math.sqrt(nc)
    k = 0
    theta1 = 0.0
    theta2 = -np.inf
    resid = np.inf
    ritz = np.empty(nc)
    scale = 0.0
    for p in range(lw.shape[0]):
        scale = max(scale, lw[p])
    while True:
        _matvec(lptr, lnbr, lw, basis[k], w)
        a_k = 0.0
        for i in range(nc):
            a_k += basis[k, i] * w[i]
        alpha[k] = a_k
        for _ in range(2):  # classical Gram-Schmidt twice against every Lanczos vector
            for j in range(k + 1):
                dot = 0.0
                for i in range(nc):
                    dot += basis[j, i] * w[i]
                for i in range(nc):
                    w[i] -= dot * basis[j, i]
        b_k = 0.0
        for i in range(nc):
            b_k += w[i] * w[i]
        b_k = math.sqrt(b_k)
        beta[k] = b_k
        k += 1
        breakdown = b_k <= 1e-12 * scale * nc
        if breakdown or k == msteps or k % 8 == 0:
            tri = np.zeros((k, k))
            for j in range(k):
                tri[j, j] = alpha[j]
                if j + 1 < k:
                    tri[j, j + 1] = beta[j]
                    tri[j + 1, j] = beta[j]
            lam, vec = np.linalg.eigh(tri)
            theta1 = lam[k - 1]
            theta2 = lam[k - 2] if k > 1 else -np.inf
            resid = 0.0 if breakdown else b_k * abs(vec[k - 1, k - 1])
            if breakdown or k == msteps or resid <= 1e-4 * theta1:
                for i in range(nc):
                    total = 0.0
                    for j in range(k):
                        total += basis[j, i] * vec[j, k - 1]
                    ritz[i] = total
                break
        for i in range(nc):
            basis[k, i] = w[i] / b_k
    if not theta1 > 0.0:
        return False, 0.0, ritz
    gap = theta1 - theta2
    if k > 1 and gap < 1e-6 * theta1:
        return False, 0.0, ritz
    margin = 1e-8 * theta1
    if k > 1:
        margin = max(margin, 4.0 * resid * resid / gap)
    ok = False
    for _ in range(7):
        sigma = theta1 + margin
        for a in range(nc):
            for b in range(first[a], a + 1):
                work[a, b] = 0.0
            work[a, a] = sigma
            for p in range(lptr[a], lptr[a + 1]):
                b = lnbr[p]
                if b < a:
                    work[a, b] = -lw[p]
        if _env_cholesky(work, first):
            ok = True
            break
        margin *= 10.0
    if not ok:
        return False, 0.0, ritz
    x = ritz
    total = 0.0
    norm = 0.0
    for i in range(nc):
        total += x[i]
        norm += x[i] * x[i]
    norm = math.sqrt(norm)
    if total < 0.0:
        norm = -norm
    for i in range(nc):
        x[i] /= norm
    y = np.empty(nc)
    prev_change = np.inf
    done = False
    for _ in range(40):
        for i in range(nc):
            y[i] = x[i]
        _env_solve(work, first, y)
        norm = 0.0
        for i in range(nc):
            norm += y[i] * y[i]
        norm = math.sqrt(norm)
        change = 0.0
        for i in range(nc):
            y[i] /= norm
            change += (y[i] - x[i]) * (y[i] - x[i])
            x[i] = y[i]
        change = math.sqrt(change)
        if done:
            break
        done = change <= 1e-13 and change <= 0.05 * prev_change
        prev_change = change
    if not done:
        return False, 0.0, x
    _matvec(lptr, lnbr, lw, x, y)
    lam1 = 0.0
    for i in range(nc):
        lam1 += x[i] * y[i]
    return True, lam1, x


@njit(cache=True)
def _power_cheb(lptr, lnbr, lw, out):
    """diag(expm(A_hat)), A_hat = D^-1/2 A D^-1/2, of one component by a Chebyshev series.

    exp(x) = I_0(1) + 2 sum_k I_k(1) T_k(x) on [-1, 1] (A_hat's spectrum), truncated at degree
    CHEB_DEGREE = 14: error < sum_{k>14} 2 I_k(1) < 5e-17 (|T_k(A_hat)_ii| <= 1) against a value
    >= 1/e. With T_j (dense, symmetric, by the recurrence T_(j+1) = 2 A_hat T_j - T_(j-1) on the
    sparse A_hat), diag T_(2j) = 2 sum_c T_j[i, c]^2 - 1 and diag T_(2j-1) = 2 sum_c T_(j-1)[i, c]
    T_j[i, c] - A_hat_ii (= 0: no self-loops), so T_1..T_7 (6 products) give every degree <= 14.
    Row i of T_j lives in columns lo_j[i]..hi_j[i] (the index range reached in <= j hops, widened to
    contain that of T_(j-1)); only those are computed, so a banded A_hat (agents sorted by x) costs
    O(n b j) per product instead of O(n^2 deg).
    """
    nc = lptr.shape[0] - 1
    half = CHEB_DEGREE // 2
    strength = np.zeros(nc)
    for a in range(nc):
        for p in range(lptr[a], lptr[a + 1]):
            strength[a] += lw[p]
    ahat = np.empty(lw.shape[0])
    for a in range(nc):
        for p in range(lptr[a], lptr[a + 1]):
            ahat[p] = lw[p] / math.sqrt(strength[a] * strength[lnbr[p]])
    lo = np.empty((half + 1, nc), np.int64)
    hi = np.empty((half + 1, nc), np.int64)
    for a in range(nc):
        lo[0, a] = a
        hi[0, a] = a
    for j in range(half):
        for a in range(nc):
            low = lo[j, a]
            high = hi[j, a]
            for p in range(lptr[a], lptr[a + 1]):
                b = lnbr[p]
                low = min(low, lo[j, b])
                high = max(high, hi[j, b])
            lo[j + 1, a] = low
            hi[j + 1, a] = high
    prev = np.empty((nc, nc))
    cur = np.empty((nc, nc))
    nxt = np.empty((nc, nc))  # three buffers rotate; only each row's [lo, hi] is ever read or written
    for a in range(nc):  # prev = T_0 = I, cur = T_1 = A_hat
        prev[a, a] = 1.0
        for c in range(lo[1, a], hi[1, a] + 1):
            cur[a, c] = 0.0
        for p in range(lptr[a], lptr[a + 1]):
            cur[a, lnbr[p]] = ahat[p]
    acc = np.empty(nc)
    for a in range(nc):  # degrees 0, 1 (diag T_1 = 0), 2
        even = 0.0
        for c in range(lo[1, a], hi[1, a] + 1):
            even += cur[a, c] * cur[a, c]
        acc[a] = _CHEB_EXP[0] + _CHEB_EXP[2] * (2.0 * even - 1.0)
    for j in range(2, half + 1):  # nxt = T_j = 2 A_hat T_(j-1) - T_(j-2); then degrees 2j - 1, 2j
        for a in range(nc):
            # row slices (views) with 0-based loops: no negative-index wraparound, so LLVM vectorises
            row = nxt[a, lo[j, a]:hi[j, a] + 1]
            for c in range(row.shape[0]):
                row[c] = 0.0
            two_back = prev[a, lo[j - 2, a]:hi[j - 2, a] + 1]
            dst = nxt[a, lo[j - 2, a]:hi[j - 2, a] + 1]
            for c in range(dst.shape[0]):
                dst[c] = -two_back[c]
            for p in range(lptr[a], lptr[a + 1]):
                b = lnbr[p]
                coef = 2.0 * ahat[p]
                src = cur[b, lo[j - 1, b]:hi[j - 1, b] + 1]
                dst = nxt[a, lo[j - 1, b]:hi[j - 1, b] + 1]
                for c in range(src.shape[0]):
                    dst[c] += coef * src[c]
            odd = 0.0
            one_back = cur[a, lo[j - 1, a]:hi[j - 1, a] + 1]
            dst = nxt[a, lo[j - 1, a]:hi[j - 1, a] + 1]
            for c in range(dst.shape[0]):
                odd += one_back[c] * dst[c]
            even = 0.0
            for c in range(row.shape[0]):
                even += row[c] * row[c]
            acc[a] += _CHEB_EXP[2 * j - 1] * (2.0 * odd) + _CHEB_EXP[2 * j] * (2.0 * even - 1.0)
        prev, cur, nxt = cur, nxt, prev
    for a in range(nc):
        out[a] = acc[a]


@njit(cache=True)
def _katz_sparse(lptr, lnbr, lw, first, alpha, rho, work, out):
    """Katz x = sum_k (alpha A)^k 1 = (I - alpha A)^-1 1 of one component into ``out``.

    rho = alpha lambda_1 of the component (<= katz_alpha_rel < 1). I - alpha A is positive
    definite with eigenvalues in [1 - rho, 1 + rho]; it is solved by the envelope Cholesky
    (``work`` an (n, n) scratch matrix) when that is cheaper than the Neumann series, and always
    above rho = 0.9. The Neumann series on the sparse A has all terms >= 0 (no cancellation):
    ||(alpha A)^j t|| <= rho^j ||t||, so stopping once ||t|| rho / (1 - rho) <= 1e-17 ||x|| bounds
    the tail's 2-norm by 1e-17 ||x||.
    """
    nc = first.shape[0]
    nnz = lptr[nc]
    chol_cost = 0.0
    for a in range(nc):
        width = a - first[a] + 1.0
        chol_cost += 0.5 * width * width + 2.0 * width
    neumann_cost = 2.0 * nnz * (2.0 + math.log(1e-17 * (1.0 - rho)) / math.log(max(rho, 1e-300)))
    if rho > 0.9 or chol_cost < neumann_cost:
        for a in range(nc):
            for b in range(first[a], a + 1):
                work[a, b] = 0.0
            work[a, a] = 1.0
            for p in range(lptr[a], lptr[a + 1]):
                b = lnbr[p]
                if b < a:
                    work[a, b] = -alpha * lw[p]
        x = np.ones(nc)
        if _env_cholesky(work, first):  # always, in exact arithmetic (eigenvalues >= 1 - rho)
            _env_solve(work, first, x)
            for a in range(nc):
                out[a] = x[a]
            return
    x = np.ones(nc)
    term = np.ones(nc)
    nxt = np.empty(nc)
    xnorm = math.sqrt(nc)
    tnorm = xnorm
    while tnorm * rho > 1e-17 * (1.0 - rho) * xnorm:
        _matvec(lptr, lnbr, lw, term, nxt)
        tnorm = 0.0
        for a in range(nc):
            nxt[a] *= alpha
            tnorm += nxt[a] * nxt[a]
        tnorm = math.sqrt(tnorm)
        xnorm = 0.0
        for a in range(nc):
            term[a] = nxt[a]
            x[a] += nxt[a]
            xnorm += x[a] * x[a]
        xnorm = math.sqrt(xnorm)
    for a in range(nc):
        out[a] = x[a]


@njit(cache=True)
def _truncated_exp(x, terms):
    """sum_{k=0..terms} x^k / k!, each partial sum clipped to +-DBL_MAX (never inf or NaN)."""
    total = 1.0
    term = 1.0
    for k in range(1, terms + 1):
        term = min(max(term * (x / k), -_DBL_MAX), _DBL_MAX)
        total = min(max(total + term, -_DBL_MAX), _DBL_MAX)
    return total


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
        # weights > 0 on a connected component: lambda_1 is simple, its eigenvector positive
        if paper_power:
            adj = np.zeros((nc, nc))
            for a in range(nc):
                for p in range(lptr[a], lptr[a + 1]):
                    adj[a, lnbr[p]] = lw[p]
            lam, vec = np.linalg.eigh(adj)
            v1 = vec[:, nc - 1].copy()
            lam1s[c] = lam[nc - 1]
            for a in range(nc):
                total = 0.0
                for b in range(nc):
                    total += vec[a, b] * vec[a, b] * _truncated_exp(lam[b], power_terms)
                power[mem[a]] = min(max(total, -_DBL_MAX), _DBL_MAX)
        else:
            work = np.empty((nc, nc))
            ok, lam1, v1 = _perron_sparse(lptr, lnbr, lw, first, work)
            if ok:
                lam1s[c] = lam1
            else:  # dense path (nearly degenerate root, or the sparse iteration did not settle)
                adj = np.zeros((nc, nc))
                for a in range(nc):
                    for p in range(lptr[a], lptr[a + 1]):
                        adj[a, lnbr[p]] = lw[p]
                lam = np.linalg.eigvalsh(adj)
                if lam[nc - 1] - lam[nc - 2] >= 1e-6 * lam[nc - 1]:
                    v1 = _perron(adj, lam[nc - 1], lam[nc - 2])
                else:  # nearly degenerate: inverse iteration would crawl
                    lam, vec = np.linalg.eigh(adj)
                    v1 = vec[:, nc - 1].copy()
                lam1s[c] = lam[nc - 1]
            pw = np.empty(nc)
            _power_cheb(lptr, lnbr, lw, pw)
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
            _katz_sparse(lptr, lnbr, lw, first, alpha, alpha * lam1s[c], np.empty((nc, nc)), kz)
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


@njit(cache=True, parallel=True)
def _frames(positions, frame_offsets, radius_m, weighting, d_min_m, katz_alpha_rel, paper_closeness,
            paper_eigenvector, paper_power, power_terms, out):
    """Batch driver: one prange iteration per frame, each writing only its own rows of ``out``."""
    for k in prange(frame_offsets.shape[0] - 1):
        a = frame_offsets[k]
        b = frame_offsets[k + 1]
        _frame(positions[a:b], radius_m, weighting, d_min_m, katz_alpha_rel, paper_closeness,
               paper_eigenvector, paper_power, power_terms, out[a:b])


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


# ------------------------------------------------------------------------------------- public API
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
    r"""Six centralities of every agent in the dynamic geometric graph of its frame.

    The graph of a frame has one node per row of the frame and an edge (i, j), i != j, wherever
    the Euclidean distance :math:`d_{ij} \le r` (paper eqs. 3-5); no self-loops. Every distance
    below ``d_min_m`` is read as ``d_min_m``: :math:`\tilde d_{ij} = \max(d_{ij}, d_{min})`.
    Weights :math:`A_{ij}` are :math:`\tilde d_{ij}` (``DISTANCE``, the paper's eq. 5),
    :math:`1/\tilde d_{ij}` (``INVERSE``) or 1 (``BINARY``); path lengths :math:`\ell_{ij}` are
    :math:`\tilde d_{ij}` for ``DISTANCE`` and ``INVERSE``, 1 (hops) for ``BINARY``. The floor
    keeps coincident agents (duplicates, a glitch; real vehicle centres are never < 1 m apart) from
    giving zero-length paths or zero weights, so every quantity below stays finite and unique.

    Columns (textbook definitions, per connected component where it matters):

    0. degree :math:`|N_i|` (the paper's cumulative sum over time is ``compute_behavior_criteria``'s
       ``cumulative_degree``).
    1. closeness :math:`(n_c - 1) / \sum_j \mathrm{dist}(i, j)` over the :math:`n_c - 1` nodes of
       i's component, shortest-path distances with lengths :math:`\ell`; 0 for an isolated node
       (networkx ``closeness_centrality(G, distance=..., wf_improved=False)``).
       With ``paper_closeness``: the paper's :math:`(|N_i| - 1) / \sum_{j \in N_i} \ell_{ij}`
       over direct neighbours only, 0 when :math:`N_i` is empty.
    2. eigenvector: the Perron eigenvector of the component's A, sign made positive, unit L2 norm
       per component; 0 for an isolated node (networkx ``eigenvector_centrality_numpy`` on the
       component). With ``paper_eigenvector``: the paper's
       :math:`\sum_{j \in N_i} A_{ij} / \lambda_1`, :math:`\lambda_1` the largest eigenvalue of
       the component's A (the paper leaves which eigenvalue open); 0 for an isolated node.
       Computed by Lanczos on the sparse A (Ritz values :math:`\theta_1, \theta_2`), then
       inverse iteration with one envelope Cholesky factorisation of :math:`\sigma I - A`,
       :math:`\sigma > \lambda_1` (``_perron_sparse``); the dense path (``eigvalsh`` and
       ``_perron``, or ``eigh`` when :math:`\lambda_1 - \lambda_2 < 10^{-6} \lambda_1`) when
       :math:`\theta_1 - \theta_2 < 10^{-6} \theta_1` or the iteration does not settle.
    3. betweenness: Brandes, lengths :math:`\ell`, unnormalised, each unordered pair (s, t) counted
       once: :math:`\sum_{s<t} \sigma_{st}(i) / \sigma_{st}` (networkx
       ``betweenness_centrality(G, weight=..., normalized=False)``). Two path lengths within a
       relative ``TIE_RTOL`` = 1e-12 count as equally short, so mathematically equal paths
       (collinear agents, symmetric detours) tie although their float sums differ in the last bit;
       sums of <= 300 float lengths err by < 4e-14 relative.
    4. power (subgraph centrality of the normalised graph): :math:`\mathrm{diag}(\exp \hat A)`,
       :math:`\hat A = D^{-1/2} A D^{-1/2}`, D the weighted degrees. Its eigenvalues lie in
       [-1, 1], so the value lies in [1/e, e] and never overflows; isolated node exp(0) = 1.
       Computed by the Chebyshev series of exp to degree ``CHEB_DEGREE`` = 14 with banded sparse
       products (error < 5e-17, see ``_power_cheb``; cheaper than a second eigendecomposition, of
       :math:`\hat A \ne A`). With ``paper_power``: the paper's :math:`\sum_{k=0}^{K} (A^k)_{ii}/k!`
       with the raw A truncated at K = ``power_terms``, evaluated as
       :math:`\sum_m V_{im}^2 e_K(\lambda_m)` from the eigendecomposition of A. Finiteness: all
       :math:`|\lambda_m| \le \lambda_1 \le (n-1) \max A_{ij}`, which is <= 299 * 100 = 29,900 for
       300 agents and r <= 100 m (DISTANCE; INVERSE and BINARY: <= 299 / d_min and 299); for
       :math:`|x| \ge K`, :math:`|e_K(x)| \le (K+1) |x|^K / K!` (the terms grow up to k = |x|),
       i.e. < 3e72 at K = 20 and |x| <= 29,900, and :math:`|e_K(x)| \le e^K` below; since
       :math:`\sum_m V_{im}^2 = 1` the sum obeys the same bound (finite up to |x| ~ 1e16). For even K, :math:`e_K(x) > 0` for
       every real x, so no cancellation occurs. Outside these bounds each partial sum is clipped
       to +-1.797e308 (no inf, no NaN).
    5. Katz: :math:`x = (I - \alpha A)^{-1} \beta \mathbf 1`, :math:`\beta = 1`,
       :math:`\alpha` = ``katz_alpha_rel`` / :math:`\lambda_{max}` (A of the whole frame), so
       :math:`\alpha \lambda_{max} < 1` always and :math:`1 \le x_i \le \sqrt{n_c}/(1-rel)`
       (finite); isolated node 1 (networkx ``katz_centrality_numpy(G, alpha, beta=1,
       normalized=False)``). The paper's series :math:`\sum_k \sum_j \alpha^k A^k_{ij}` is the
       same quantity summed in closed form; its :math:`\beta^k` is read as :math:`\beta = 1`.
       Solved by the envelope Cholesky of :math:`I - \alpha A` or summed as its Neumann series
       on the sparse A (all terms >= 0), whichever is cheaper; Cholesky always when
       :math:`\alpha\lambda_1 > 0.9` (see ``_katz_sparse``).

    Per component one Perron pair of A (``_perron_sparse``; ``eigh`` for paper power) serves
    eigenvector, Katz's :math:`\lambda_{max}` and paper power; one Dijkstra per source (a bucket
    queue) serves closeness and betweenness. Agents are ordered by x inside each frame first, so
    a road's adjacency is banded (outputs come back in the input's row order).

    Threads: the batch runs ``prange`` over frames. LAPACK's own threads (OpenBLAS) inside those
    threads oversubscribe the cores (measured: 2 numba threads slower than 1); run with
    ``OPENBLAS_NUM_THREADS=1`` set before numpy/scipy are first imported.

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
        ``DISTANCE`` (0), ``INVERSE`` (1) or ``BINARY`` (2).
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
    if weighting not in (DISTANCE, INVERSE, BINARY):
        raise ValueError(f"weighting must be DISTANCE (0), INVERSE (1) or BINARY (2), got {weighting}")
    if not 0.0 <= katz_alpha_rel < 1.0:
        raise ValueError(f"katz_alpha_rel must lie in [0, 1), got {katz_alpha_rel}")
    if int(power_terms) != power_terms or power_terms < 0:
        raise ValueError(f"power_terms must be an integer >= 0, got {power_terms}")
    out = np.zeros((pos.shape[0], len(CENTRALITY_COLUMNS)), np.float64)
    _frames(pos, offsets, float(radius_m), int(weighting), float(d_min_m), float(katz_alpha_rel),
            bool(paper_closeness), bool(paper_eigenvector), bool(paper_power), int(power_terms), out)
    return out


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


def set_threads(n):
    """Set the number of threads of the parallel kernels (``numba.set_num_threads``).

    Parameters
    ----------
    n : int
        Between 1 and ``numba.config.NUMBA_NUM_THREADS``.

    Returns
    -------
    int
        The previous thread count (1 without numba, where this is a no-op).
    """
    if numba is None:
        return 1
    if not 1 <= int(n) <= numba.config.NUMBA_NUM_THREADS:
        raise ValueError(f"threads must lie in [1, {numba.config.NUMBA_NUM_THREADS}], got {n}")
    previous = numba.get_num_threads()
    numba.set_num_threads(int(n))
    return previous


def get_threads():
    """Number of threads the parallel kernels use now (1 without numba)."""
    return 1 if numba is None else numba.get_num_threads()
