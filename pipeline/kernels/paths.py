"""Shortest-path centralities of one component: closeness and Brandes betweenness.

Pure numba over CSR arrays (no I/O); the definitions, the tie rule and why two queues remain are in
``docs/features.md``.
"""

import numpy as np
from numba import njit

TIE_RTOL = 1e-12  # two path lengths within this relative gap are equally short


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
