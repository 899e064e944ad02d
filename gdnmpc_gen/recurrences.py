"""Taylor-mode recurrences of the exact model's functions (ir.Func, docs/exact.md).

The reference arithmetic: interp calls `series_func`, the Python printer copies it into
the generated module, and the C printer's helpers (emit/c.py CPrinter.func_helpers) sum in
the same order, so the three agree to the last bit. Coefficient k of a function comes
from coefficients 0..k of its operands and 0..k-1 of its own (and of its companion,
``aux``: cos for sin, cosh for sinh, 1 + t^2 for tan, 1 - t^2 for tanh).
"""

from __future__ import annotations

import math

_INF, _NAN = float("inf"), float("nan")


def scalar_func(kind: str, c: float, *x: float) -> float:
    """kind(x) as C's math.h gives it (a domain error is a NaN, an overflow an inf)."""
    try:
        if kind == "pow":
            return math.pow(x[0], c)
        if kind == "abs":
            return math.fabs(x[0])
        if kind == "atan2":
            return math.atan2(x[0], x[1])
        return getattr(math, kind)(x[0])
    except OverflowError:
        return _INF if kind in ("exp", "cosh", "pow") else math.copysign(_INF, x[0])
    except ValueError:
        if kind == "log" and x[0] == 0.0:
            return -_INF
        return _NAN


def series_func(kind: str, c: float, k: int, own, aux, args):
    """(coefficient k of kind(args), and of its companion or None). ``own``/``aux`` hold
    coefficients 0..k-1, each of ``args`` 0..k."""
    a = args[0]
    if kind == "abs":  # sign(a_0) b: |a| while a keeps its sign (b = a), its tangent (b = da)
        return (-args[1][k] if a[0] < 0.0 else args[1][k]), None
    if k == 0:
        if kind == "div":
            return _q(a[0], args[1][0]), None
        if kind == "sqrt":
            return scalar_func("sqrt", 0.0, a[0]), None
        if kind in ("sin", "sinh"):
            return scalar_func(kind, 0.0, a[0]), scalar_func("cos" if kind == "sin" else "cosh", 0.0, a[0])
        if kind in ("tan", "tanh"):
            t = scalar_func(kind, 0.0, a[0])
            return t, (1.0 + t * t if kind == "tan" else 1.0 - t * t)
        if kind == "atan2":
            return scalar_func("atan2", 0.0, a[0], args[1][0]), None
        return scalar_func(kind, c, a[0]), None
    fk = float(k)
    if kind == "div":
        b = args[1]
        acc = a[k]
        for j in range(1, k + 1):
            acc = acc - b[j] * own[k - j]
        return _q(acc, b[0]), None
    if kind in ("pow", "sqrt"):
        e = 0.5 if kind == "sqrt" else c
        acc = 0.0
        for j in range(k):
            acc = acc + (e * float(k - j) - float(j)) * a[k - j] * own[j]
        return _q(acc, fk * a[0]), None
    if kind == "exp":
        acc = 0.0
        for j in range(1, k + 1):
            acc = acc + float(j) * a[j] * own[k - j]
        return acc / fk, None
    if kind == "log":
        acc = 0.0
        for j in range(1, k):
            acc = acc + float(j) * own[j] * a[k - j]
        return _q(a[k] - acc / fk, a[0]), None
    if kind in ("sin", "sinh"):
        acs, acc = 0.0, 0.0
        for j in range(1, k + 1):
            acs = acs + float(j) * a[j] * aux[k - j]
            acc = acc + float(j) * a[j] * own[k - j]
        return acs / fk, (-acc / fk if kind == "sin" else acc / fk)
    if kind in ("tan", "tanh"):
        acc = 0.0
        for j in range(1, k + 1):
            acc = acc + float(j) * a[j] * aux[k - j]
        t = acc / fk
        hist = list(own[:k]) + [t]
        sq = 0.0
        for j in range(k + 1):
            sq = sq + hist[j] * hist[k - j]
        return t, (sq if kind == "tan" else -sq)
    if kind in ("asin", "acos", "atan"):
        w = args[1]
        acc = 0.0
        for j in range(1, k + 1):
            acc = acc + float(j) * a[j] * w[k - j]
        return (-acc / fk if kind == "acos" else acc / fk), None
    if kind == "atan2":
        x, P, N = args[1], args[2], args[3]
        acc = 0.0
        for j in range(1, k + 1):
            acc = acc + float(j) * (a[j] * P[k - j] - x[j] * N[k - j])
        return acc / fk, None
    raise ValueError(f"unknown series function {kind}")


def _q(a: float, b: float) -> float:
    """a / b with IEEE semantics (C's), not Python's ZeroDivisionError."""
    try:
        return a / b
    except ZeroDivisionError:
        return _NAN if a == 0.0 or a != a else math.copysign(_INF, a) * math.copysign(1.0, b)
