"""Multivariate Taylor polynomial of total degree N around x-bar (paper eq. 13).

Polynomial entries of degree <= N take an exact path (expansion in d = x - x-bar), so
they come back unchanged. Other entries (higher-degree polynomials included: expanding
them first could blow up) are expanded from their partial derivatives at x-bar; an entry whose derivatives are not
finite and real there (log at 0, sqrt at 0, abs at 0, ...) is rejected, because its
Taylor series does not exist and the controller's model would be meaningless.
"""

from __future__ import annotations

import math
from math import comb, factorial

import sympy as sp

from .errors import SpecError
from .model import Model

#: Digits kept for irrational coefficients (sin(0.3), ...) before the IR turns them into doubles.
DIGITS = 30

_NON_ANALYTIC_AT_ZERO = (sp.Abs, sp.sign, sp.Heaviside)

#: Most monomials one Taylor polynomial may have, C(free states + N, N): a hostile or
#: careless spec (many states in one entry, high N) is refused instead of hanging.
MAX_MONOMIALS = 5000


class NotAnalytic(ValueError):
    """Internal: raised by `taylor_polynomial`; `expand_model` adds the spec location."""


class TooLarge(ValueError):
    """Internal: the expansion would exceed MAX_MONOMIALS."""


class OutOfRange(TooLarge):
    """Internal: a Taylor coefficient is finite but past the double range."""


def degree_bound(expr: sp.Expr, xs) -> int | None:
    """An upper bound of the total degree of a polynomial, read off the tree without
    expanding it (expanding (x0 + ... + x9)**40 to find its degree would hang);
    None for a non-polynomial node."""
    if not expr.has(*xs):
        return 0
    if expr.is_Symbol:
        return 1
    if expr.is_Add:
        parts = [degree_bound(a, xs) for a in expr.args]
        return None if None in parts else max(parts)
    if expr.is_Mul:
        parts = [degree_bound(a, xs) for a in expr.args]
        return None if None in parts else sum(parts)
    if expr.is_Pow and expr.exp.is_Integer and expr.exp >= 0:
        d = degree_bound(expr.base, xs)
        return None if d is None else d * int(expr.exp)
    return None


def _shifted(xs, x_bar):
    ds = tuple(sp.Symbol(f"d{i}", real=True) for i in range(len(xs)))
    return ds, {x: xb + d for x, xb, d in zip(xs, x_bar, ds)}, {d: x - xb for x, xb, d in zip(xs, x_bar, ds)}


def _number(c: sp.Expr, params=frozenset()) -> sp.Expr:
    """An exact rational stays exact; anything else becomes a DIGITS-digit Float."""
    if c.has(sp.zoo, sp.nan, sp.oo, -sp.oo):
        raise NotAnalytic("a derivative is infinite or undefined at x-bar")
    if c.is_Rational:
        return c
    if not c.is_number:
        if c.free_symbols and c.free_symbols <= params:
            # a function of runtime parameters: kept symbolic (recomputed when they are set),
            # its numbers rounded as any other coefficient's
            return c.xreplace({n: _number(n) for n in c.atoms(sp.Number) if not n.is_Rational})
        raise NotAnalytic(f"coefficient {c} is not a number")
    v = sp.N(c, DIGITS)
    if v.has(sp.zoo, sp.nan, sp.oo, -sp.oo) or not v.is_real:
        raise NotAnalytic("a derivative is not finite and real at x-bar")
    return sp.Float(v, DIGITS)


def numeric(expr: sp.Expr) -> sp.Expr:
    """Every constant sub-expression (pi, sqrt(2), exp(1), pi/4 inside x - x-bar) as a
    DIGITS-digit Float, rationals kept exact: the IR lowering reads numbers only, and an
    exact irrational would reach it as a symbol-like factor."""
    if expr.is_Rational or expr.is_Float:
        return expr
    if expr.is_number:
        return _number(expr)
    if not expr.args:
        return expr
    return expr.func(*(numeric(a) for a in expr.args))


def _check_kinks(expr: sp.Expr, at: dict) -> None:
    for node in sp.preorder_traversal(expr):
        if isinstance(node, _NON_ANALYTIC_AT_ZERO) and sp.simplify(node.args[0].subs(at)) == 0:
            raise NotAnalytic(f"{node.func.__name__.lower()} of an argument that is zero at x-bar")


def _multi_indices(nvars: int, degree: int):
    """Exponent tuples of total degree exactly `degree`, in a fixed order."""
    if nvars == 0:
        if degree == 0:
            yield ()
        return
    for first in range(degree, -1, -1):
        for rest in _multi_indices(nvars - 1, degree - first):
            yield (first,) + rest


def taylor_polynomial(expr: sp.Expr, xs, x_bar, order: int, params=frozenset()) -> sp.Expr:
    """Taylor polynomial of `expr` (in the symbols `xs`) of total degree `order` at `x_bar`;
    its coefficients may be expressions of the runtime-parameter symbols `params`."""
    expr = sp.sympify(expr)  # an Expr already; never user text
    ds, to_d, to_x = _shifted(xs, x_bar)
    at = {x: xb for x, xb in zip(xs, x_bar)}
    free = [x for x in xs if x in expr.free_symbols]
    if not free:
        return _number(expr, params) if expr.is_number else expr
    size = comb(len(free) + order, order)
    if size > MAX_MONOMIALS:
        raise TooLarge(f"its Taylor polynomial in {len(free)} states to order {order} could have "
                       f"{size} terms (at most {MAX_MONOMIALS}); lower expansion.order or split the entry")
    bound = degree_bound(expr, free)
    if bound is not None and bound <= order:
        poly = sp.Poly(sp.expand(expr.subs(to_d)), *[ds[xs.index(x)] for x in free])
        kept = sp.Add(*(_number(c, params) * sp.Mul(*(g ** e for g, e in zip(poly.gens, mono)))
                        for mono, c in poly.terms() if sum(mono) <= order))
        return kept.subs(to_x)
    _check_kinks(expr, at)
    terms = []
    # derivative cache keyed by multi-index over the free variables
    cache = {(0,) * len(free): expr}
    for degree in range(order + 1):
        for alpha in _multi_indices(len(free), degree):
            if alpha not in cache:
                i = next(j for j, a in enumerate(alpha) if a > 0)
                parent = alpha[:i] + (alpha[i] - 1,) + alpha[i + 1:]
                cache[alpha] = sp.diff(cache[parent], free[i])
            value = _number(cache[alpha].subs(at), params)
            if value == 0:
                continue
            denom = 1
            mono = sp.Integer(1)
            for x, a in zip(free, alpha):
                denom *= factorial(a)
                mono *= (x - at[x]) ** a
            terms.append(value / denom * mono)
    return sp.Add(*terms)


def expand_model(model: Model) -> tuple[sp.ImmutableMatrix, sp.ImmutableMatrix]:
    """F~, G~ of the model; a non-analytic entry is a SpecError naming its spec key. With
    `expansion: exact` F and G themselves (constants as numbers, docs/exact.md)."""
    xs = model.x
    if model.exact:
        return (sp.ImmutableMatrix(model.F.applyfunc(numeric)), sp.ImmutableMatrix(model.G.applyfunc(numeric)))

    def one(expr, *entry):
        try:
            poly = numeric(taylor_polynomial(expr, xs, model.x_bar, model.taylor_order,
                                              frozenset(sym for _, sym, _ in model.runtime)))
            huge = [c for c in poly.atoms(sp.Number) if not math.isfinite(float(c))]
            if huge:
                raise OutOfRange(f"its Taylor coefficient {sp.N(max(huge, key=abs), 4)} at x-bar exceeds the double "
                               "range (about 1.8e308): the model is badly scaled; rescale the units so "
                               "states and inputs are of order 1")
            return poly
        except (NotAnalytic, TooLarge) as exc:
            origin = model.origin(*entry)
            what = (f"not analytic at the expansion point x-bar = {list(model.x_bar)}: {exc}"
                    if isinstance(exc, NotAnalytic) else str(exc) if isinstance(exc, OutOfRange)
                    else f"too large to expand: {exc}")
            raise SpecError(what, file=model.source, key=origin.key if origin else f"dynamics.{entry[0]}",
                            line=origin.line if origin else None) from None

    F = sp.ImmutableMatrix(model.nx, 1, [one(model.F[i], "F", i) for i in range(model.nx)])
    G = sp.ImmutableMatrix(model.nx, model.nu,
                           [one(model.G[i, j], "G", i, j) for i in range(model.nx) for j in range(model.nu)])
    return F, G
