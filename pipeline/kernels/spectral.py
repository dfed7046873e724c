"""Spectral centralities of one component: the Perron pair (eigenvector), power and Katz.

Pure numba over a component's local CSR (no I/O); the definitions, the error bounds and why each
remaining path earns its place are in ``docs/features.md``.
"""

import math

import numpy as np
from numba import njit

CHEB_DEGREE = 12  # Chebyshev degree of exp(A_hat); truncation < sum_{k>12} 2 I_k(1) < 4.2e-14
POWER_FULL_ROWS = 64  # components up to this size run the power series over whole rows (_cheb_full_rows)

_DBL_MAX = 1.7976931348623157e308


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
    and the caller takes eigh. Otherwise sigma = theta_1 + margin with margin >= 1e-8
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
    CHEB_DEGREE = 12: error < sum_{k>12} 2 I_k(1) < 4.2e-14 (|T_k(A_hat)_ii| <= 1) against a value
    >= 1/e. With T_j (dense, symmetric, by the recurrence T_(j+1) = 2 A_hat T_j - T_(j-1) on the
    sparse A_hat), diag T_(2j) = 2 sum_c T_j[i, c]^2 - 1 and diag T_(2j-1) = 2 sum_c T_(j-1)[i, c]
    T_j[i, c] - A_hat_ii (= 0: no self-loops), so T_1..T_6 (5 products) give every degree <= 12.
    """
    nc = lptr.shape[0] - 1
    ahat = _normalised(lptr, lnbr, lw)
    if nc <= POWER_FULL_ROWS:
        _cheb_full_rows(lptr, lnbr, ahat, out)
    else:
        _cheb_banded(lptr, lnbr, ahat, out)


@njit(cache=True)
def _normalised(lptr, lnbr, lw):
    """A_hat = D^-1/2 A D^-1/2 on the local CSR: each edge's weight over the root of its ends' strengths."""
    nc = lptr.shape[0] - 1
    strength = np.zeros(nc)
    for a in range(nc):
        for p in range(lptr[a], lptr[a + 1]):
            strength[a] += lw[p]
    ahat = np.empty(lw.shape[0])
    for a in range(nc):
        for p in range(lptr[a], lptr[a + 1]):
            ahat[p] = lw[p] / math.sqrt(strength[a] * strength[lnbr[p]])
    return ahat


@njit(cache=True)
def _cheb_full_rows(lptr, lnbr, ahat, out):
    """``_power_cheb``'s series over whole rows of T_j: loops of fixed length from 0, which LLVM
    vectorises; on a small component that beats skipping the zeros (``_cheb_banded``), whose
    per-row slices cost more than the arithmetic they save (bench/kernels.py)."""
    nc = lptr.shape[0] - 1
    prev = np.zeros((nc, nc))  # T_0 = I
    cur = np.zeros((nc, nc))  # T_1 = A_hat
    nxt = np.empty((nc, nc))
    for a in range(nc):
        prev[a, a] = 1.0
        for p in range(lptr[a], lptr[a + 1]):
            cur[a, lnbr[p]] = ahat[p]
    acc = np.empty(nc)
    for a in range(nc):  # degrees 0, 1 (diag T_1 = 0), 2
        even = 0.0
        for c in range(nc):
            even += cur[a, c] * cur[a, c]
        acc[a] = _CHEB_EXP[0] + _CHEB_EXP[2] * (2.0 * even - 1.0)
    for j in range(2, CHEB_DEGREE // 2 + 1):  # nxt = T_j = 2 A_hat T_(j-1) - T_(j-2); then degrees 2j - 1, 2j
        for a in range(nc):
            for c in range(nc):
                nxt[a, c] = -prev[a, c]
            for p in range(lptr[a], lptr[a + 1]):
                b = lnbr[p]
                coef = 2.0 * ahat[p]
                for c in range(nc):
                    nxt[a, c] += coef * cur[b, c]
            odd = 0.0
            even = 0.0
            for c in range(nc):
                odd += cur[a, c] * nxt[a, c]
                even += nxt[a, c] * nxt[a, c]
            acc[a] += _CHEB_EXP[2 * j - 1] * (2.0 * odd) + _CHEB_EXP[2 * j] * (2.0 * even - 1.0)
        prev, cur, nxt = cur, nxt, prev
    for a in range(nc):
        out[a] = acc[a]


@njit(cache=True)
def _cheb_banded(lptr, lnbr, ahat, out):
    """``_power_cheb``'s series on a large component, row i of T_j only where it can be non-zero.

    Row i of T_j lives in columns lo_j[i]..hi_j[i] (the index range reached in <= j hops, widened to
    contain that of T_(j-1)); only those are computed, so a banded A_hat (agents sorted by x, a
    highway frame) costs O(n b j) per product instead of O(n^2 deg).
    """
    nc = lptr.shape[0] - 1
    half = CHEB_DEGREE // 2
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
def _katz(lptr, lnbr, lw, first, alpha, work, out):
    """Katz x = sum_k (alpha A)^k 1 = (I - alpha A)^-1 1 of one component into ``out``.

    alpha lambda_1 of the component is <= katz_alpha_rel < 1, so I - alpha A is positive definite
    with eigenvalues >= 1 - katz_alpha_rel; it is solved by the envelope Cholesky (``work`` an
    (n, n) scratch matrix). That factorisation fails only when 1 - katz_alpha_rel is within
    rounding (~1e-13) of 0; the dense LU solve then still gives a finite answer.
    """
    nc = first.shape[0]
    for a in range(nc):
        for b in range(first[a], a + 1):
            work[a, b] = 0.0
        work[a, a] = 1.0
        for p in range(lptr[a], lptr[a + 1]):
            b = lnbr[p]
            if b < a:
                work[a, b] = -alpha * lw[p]
    x = np.ones(nc)
    if _env_cholesky(work, first):
        _env_solve(work, first, x)
    else:
        x = np.linalg.solve(np.eye(nc) - alpha * _dense(lptr, lnbr, lw), x)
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
def _dense(lptr, lnbr, lw):
    """The component's A as a dense matrix."""
    nc = lptr.shape[0] - 1
    adj = np.zeros((nc, nc))
    for a in range(nc):
        for p in range(lptr[a], lptr[a + 1]):
            adj[a, lnbr[p]] = lw[p]
    return adj


@njit(cache=True)
def _spectrum(lptr, lnbr, lw, first, paper_power, power_terms, power):
    """(lambda_1, Perron vector) of a component's A (size >= 2); its power column into ``power``.

    Weights > 0 on a connected component: lambda_1 is simple and its eigenvector positive. Textbook
    power: the Perron pair by ``_perron_sparse``, or ``eigh`` of the dense A where that does not
    settle (a nearly degenerate root); power by the Chebyshev series. Paper power: one ``eigh``
    serves the Perron pair and sum_m V_im^2 e_K(lambda_m).
    """
    nc = first.shape[0]
    if paper_power:
        lam, vec = np.linalg.eigh(_dense(lptr, lnbr, lw))
        for a in range(nc):
            total = 0.0
            for b in range(nc):
                total += vec[a, b] * vec[a, b] * _truncated_exp(lam[b], power_terms)
            power[a] = min(max(total, -_DBL_MAX), _DBL_MAX)
        return lam[nc - 1], vec[:, nc - 1].copy()
    ok, lam1, v1 = _perron_sparse(lptr, lnbr, lw, first, np.empty((nc, nc)))
    if not ok:
        lam, vec = np.linalg.eigh(_dense(lptr, lnbr, lw))
        lam1 = lam[nc - 1]
        v1 = vec[:, nc - 1].copy()
    _power_cheb(lptr, lnbr, lw, power)
    return lam1, v1
