"""How much a Newton solve amplifies rounding: the factor the C self-test (emit/c.py's golden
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
