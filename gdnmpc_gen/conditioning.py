"""How much a Newton solve amplifies rounding: the factor the C self-test (selftest.py's golden
vectors) and `validate`'s agreement check allow between two implementations of newton.

The error analysis (docs/newton.md, "Self-test tolerances"): where the Newton iteration
converges (each step contracts the residual), C and the interpreter solve the same shooting
map to rounding, and their solutions differ by J^-1 d_res, with d_res the rounding of the
residual: the end of K chained series of M+1 terms each, whose errors of random sign add up
like a random walk, sqrt(K (M+1)) units of the working precision, relative to the residual's
own size. So |lam_C - lam_interp| / |lam| <~ cond(J) sqrt(K (M+1)) eps. Pure numbers only:
this module imports neither the compiler's emitters nor validate."""

from __future__ import annotations

import math

import numpy as np


def cond_factor(cond: float) -> float:
    """cond rounded up to a power of ten (>= 1); inf where cond is not finite."""
    if not math.isfinite(cond):
        return math.inf
    return 10.0 ** max(0, math.ceil(math.log10(max(cond, 1.0))))


def chain_factor(intervals: int, series_order: int) -> float:
    """sqrt(K (M+1)): how rounding grows along the residual of K sub-intervals of a series
    of M+1 terms each, chained (errors of random sign add up like a random walk)."""
    return math.sqrt(int(intervals) * (int(series_order) + 1))


def rounding_factor(cond: float, intervals: int, series_order: int) -> float:
    """cond(J) sqrt(K (M+1)) rounded up to a power of ten: the factor on the working
    precision's tolerance by which a converged Newton solution may differ between two
    implementations."""
    return cond_factor(cond * chain_factor(intervals, series_order))


# ---------------------------------------------------------------------------------------
# Order-defined linear algebra for the self-test's well-posedness figures (selftest.py):
# elementwise numpy and sums written out row by row, never LAPACK, BLAS or a numpy
# reduction, whose summation order depends on the CPU, so the figures printed into the
# generated self-test are the same bytes on every machine.


def _colsums(X, Y):
    """sum_i X[i, j] Y[i, j] per column j, by a fixed pairwise tree over the rows (row i
    plus row i + half, the odd last row carried): elementwise additions only."""
    acc = X * Y
    while acc.shape[0] > 1:
        half = acc.shape[0] // 2
        top = acc[:half] + acc[half:2 * half]
        acc = top if acc.shape[0] % 2 == 0 else np.vstack([top, acc[2 * half:]])
    return acc[0]


def singular_values(A, sweeps: int = 60):
    """(sigma, U): the singular values of A (m x n, m >= n) in descending order and the
    matching left singular vectors (columns of U), by one-sided Jacobi (Hestenes) with the
    round-robin order, n / 2 disjoint column pairs rotated at once. Relative accuracy on
    small singular values, so cond(J) = 1e12 is measured, not lost to squaring as in J'J."""
    W = np.array(A, dtype=float)
    m, n = W.shape
    top = float(np.max(np.abs(W), initial=0.0))
    # scaled by a power of two (exact) so the largest entry is in [1/2, 1): no sum of
    # squares overflows; the singular values scale back exactly
    scale = math.ldexp(1.0, -math.frexp(top)[1]) if 0.0 < top < math.inf else 1.0
    W = W * scale
    if n % 2:
        W = np.hstack([W, np.zeros((m, 1))])
    with np.errstate(all="ignore"):   # (the caller's may raise on overflow: none here matters)
        sigma, U = _hestenes(W, n, sweeps)
    return sigma / scale, U


def _hestenes(W, n: int, sweeps: int):
    cols = W.shape[1]
    order = list(range(cols))
    for _ in range(sweeps):
        moved = False
        for _ in range(cols - 1):
            P = np.array(order[: cols // 2])
            Q = np.array(order[cols // 2:][::-1])
            X, Y = W[:, P], W[:, Q]
            a, b, c = _colsums(X, X), _colsums(Y, Y), _colsums(X, Y)
            turn = np.abs(c) > 1e-12 * np.sqrt(a) * np.sqrt(b)   # sigma then to ~1e-14: the error is quadratic
            if turn.any():
                moved = True
                cc = np.where(turn, c, 1.0)
                zeta = (b - a) / (2.0 * cc)
                t = np.where(zeta >= 0.0, 1.0, -1.0) / (np.abs(zeta) + _root(zeta))
                cs = np.where(turn, 1.0 / np.sqrt(1.0 + t * t), 1.0)
                sn = np.where(turn, cs * t, 0.0)
                W[:, P], W[:, Q] = cs * X - sn * Y, sn * X + cs * Y
            order = [order[0], order[-1]] + order[1:-1]   # round robin, the first fixed
        if not moved:
            break
    W = W[:, :n]
    sigma = np.sqrt(_colsums(W, W))
    rank = sorted(range(n), key=lambda j: (-sigma[j], j))
    sigma = sigma[rank]
    U = W[:, rank] / np.where(sigma > 0.0, sigma, 1.0)
    return sigma, U


def _root(zeta):
    """sqrt(1 + zeta^2) without overflow (|zeta| where 1 is below its rounding)."""
    big = np.abs(zeta) > 1e150
    z = np.where(big, 0.0, zeta)
    return np.where(big, np.abs(zeta), np.sqrt(1.0 + z * z))


def cond2(A) -> float:
    """cond(A) in the 2-norm, sigma_max / sigma_min; 1e300 when singular or not finite (or
    beyond ~1e150, where the smallest column's squares underflow)."""
    A = np.asarray(A, dtype=float)
    if not np.all(np.isfinite(A)):
        return 1e300
    sigma = singular_values(A)[0]
    if not sigma[-1] > 0.0:
        return 1e300
    cond = float(sigma[0] / sigma[-1])
    return cond if math.isfinite(cond) and cond <= 1e300 else 1e300


def largest_eigenvalue(S, sweeps: int = 60) -> float:
    """The largest eigenvalue of the symmetric S (n x n) by the cyclic Jacobi method, each
    rotation written out row by row."""
    S = np.array(S, dtype=float)
    with np.errstate(all="ignore"):
        return _cyclic_jacobi(S, S.shape[0], sweeps)


def _cyclic_jacobi(S, n: int, sweeps: int) -> float:
    for _ in range(sweeps):
        off = 0.0
        for p in range(n):
            for q in range(p + 1, n):
                off += S[p, q] * S[p, q]
        scale = 0.0
        for p in range(n):
            scale += S[p, p] * S[p, p]
        if not off > 1e-30 * scale:
            break
        for p in range(n - 1):
            for q in range(p + 1, n):
                if S[p, q] == 0.0:
                    continue
                zeta = (S[q, q] - S[p, p]) / (2.0 * S[p, q])
                t = (1.0 if zeta >= 0.0 else -1.0) / (abs(zeta) + float(_root(np.float64(zeta))))
                c = 1.0 / math.sqrt(1.0 + t * t)
                s = c * t
                Sp, Sq = S[:, p].copy(), S[:, q].copy()
                S[:, p], S[:, q] = c * Sp - s * Sq, s * Sp + c * Sq
                Sp, Sq = S[p, :].copy(), S[q, :].copy()
                S[p, :], S[q, :] = c * Sp - s * Sq, s * Sp + c * Sq
    return max(float(S[i, i]) for i in range(n))


def norm(v) -> float:
    """|v|, summed in order."""
    acc = 0.0
    for x in [float(y) for y in (v.reshape(-1) if hasattr(v, "reshape") else v)]:
        acc += x * x
    return math.sqrt(acc)
