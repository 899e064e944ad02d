"""Every kernel of a model, lowered to one `ir.Program` (Algorithm 1, steps 1-4)."""

from __future__ import annotations

import dataclasses
import math

import sympy as sp

from . import __version__, algorithms, ir, pmp as pmp_mod, taylor
from .decompose import Builder
from .errors import DerivationError, SpecError
from .model import Model
from .series import series_kernel, stage_inputs


class Coefficients:
    """Runtime parameters: every coefficient of the model's polynomials that depends on
    them becomes a slot theta[k], computed from the parameters by the `parameters` kernel
    (when they are set, never per step); the step's kernels read theta as an input.

    `split(expr)`: expr (a polynomial in states, costates, ... with coefficients in the
    parameter symbols) with each such coefficient replaced by a slot symbol. Slots are
    shared between kernels and deduplicated up to sign."""

    def __init__(self, symbols):
        self.symbols = frozenset(symbols)
        self.slots: list[sp.Expr] = []
        self.index: dict[sp.Symbol, int] = {}
        self._by_expr: dict[sp.Expr, sp.Symbol] = {}

    @property
    def active(self) -> bool:
        return bool(self.symbols)

    def _slot(self, c: sp.Expr) -> sp.Expr:
        if c in self._by_expr:
            return self._by_expr[c]
        if -c in self._by_expr:
            return -self._by_expr[-c]
        sym = sp.Symbol(f"theta{len(self.slots)}", real=True)
        self.index[sym] = len(self.slots)
        self.slots.append(c)
        self._by_expr[c] = sym
        return sym

    def split(self, expr: sp.Expr) -> sp.Expr:
        if not self.symbols or not (expr.free_symbols & self.symbols):
            return expr
        gens = sorted(expr.free_symbols - self.symbols, key=str)
        if not gens:
            return self._slot(expr)
        poly = sp.Poly(sp.expand(expr), *gens)
        out = sp.Integer(0)
        for mono, c in poly.terms():
            c = sp.sympify(c)
            coef = self._slot(c) if c.free_symbols & self.symbols else c
            out += coef * sp.Mul(*(g ** e for g, e in zip(gens, mono)))
        return out


def _kernel(name: str, doc: str, inputs: list[tuple[ir.Tensor, tuple]], b: Builder,
            outputs: list[tuple[ir.Tensor, list]]) -> ir.Kernel:
    body = list(b.stmts)
    for tensor, exprs in outputs:
        body += [ir.Store(tensor.name, i, op) for i, op in enumerate(exprs)]
    body, _ = ir.factor_common(ir.fold_scalings(tuple(body)), b.ntemps)
    ntemps, body = ir.compact(body)
    if b.coefficients is not None and b.coefficients.active:
        inputs = list(inputs) + [(THETA_PLACEHOLDER, ())]
    k = ir.Kernel(name=name, doc=doc, inputs=tuple(t for t, _ in inputs),
                  outputs=tuple(t for t, _ in outputs), body=body, ntemps=ntemps)
    ir.verify(k)
    return k


# theta's size is known once every kernel is lowered; `build` fixes it afterwards.
THETA_PLACEHOLDER = ir.Tensor("theta", (1 << 20,), "coefficients that depend on runtime parameters")


def _leaves(*pairs: tuple[str, tuple]) -> dict:
    return {s: ir.Elem(arg, i) for arg, syms in pairs for i, s in enumerate(syms)}


def scalar_kernels(p: pmp_mod.PMP, coefs: Coefficients | None = None) -> tuple[ir.Kernel, ...]:
    n, m = len(p.x), len(p.u)
    X = ir.Tensor("x", (n,))

    b = Builder(_leaves(("x", p.x)), coefficients=coefs)
    F = _kernel("F", "F~(x): drift of the Taylor model.", [(X, p.x)], b,
                [(ir.Tensor("f", (n,)), [b.operand(e) for e in p.F])])

    b = Builder(_leaves(("x", p.x)), coefficients=coefs)
    G = _kernel("G", "G~(x): input matrix of the Taylor model, row-major (NX, NU).", [(X, p.x)], b,
                [(ir.Tensor("g", (n, m)), [b.operand(p.G[i, j]) for i in range(n) for j in range(m)])])

    b = Builder(_leaves(("x", p.x)), coefficients=coefs)
    Mx = p.M()
    M = _kernel("M", "M(x) = G~ R^-1 G~^T, row-major (NX, NX).", [(X, p.x)], b,
                [(ir.Tensor("m", (n, n)), [b.operand(Mx[i, j]) for i in range(n) for j in range(n)])])

    b = Builder(_leaves(("x", p.x), ("lam", p.lam)), coefficients=coefs)
    u = stage_inputs(b, p)
    control = _kernel("control", "u = -R^-1 G~^T(x) lam (eq. 5).",
                      [(X, p.x), (ir.Tensor("lam", (n,)), p.lam)], b, [(ir.Tensor("u", (m,)), u)])

    # descent direction d = G~ (R^-1 (G~^T (Q_f (x_f - x_ref)))), evaluated at x_o, staged
    # right to left so M is never formed (see pmp.py for the sign).
    xf = tuple(sp.Symbol(f"xf{i}") for i in range(n))
    xr = tuple(sp.Symbol(f"xr{i}") for i in range(n))
    b = Builder(_leaves(("x_o", p.x), ("x_f", xf), ("x_ref", xr)), coefficients=coefs)
    e = [sp.Symbol(f"e{i}") for i in range(n)]
    for i in range(n):
        b.define(e[i], xf[i] - xr[i])
    v = [sp.Symbol(f"v{i}") for i in range(n)]
    for i in range(n):
        b.define(v[i], sum((p.Q_f[i, j] * e[j] for j in range(n)), sp.Integer(0)))
    w = [sp.Symbol(f"w{l}") for l in range(m)]
    for l in range(m):
        b.define(w[l], sum((p.G[i, l] * v[i] for i in range(n)), sp.Integer(0)))
    z = [sp.Symbol(f"z{l}") for l in range(m)]
    for j in range(m):
        b.define(z[j], sum((p.R_inv[j, l] * w[l] for l in range(m)), sp.Integer(0)))
    d = [b.operand(sum((p.G[i, j] * z[j] for j in range(m)), sp.Integer(0))) for i in range(n)]
    descent = _kernel("descent", "d = M(x_o) Q_f (x_f - x_ref); Algorithms 1-3 step lam <- lam + mu d.",
                      [(ir.Tensor("x_o", (n,)), p.x), (ir.Tensor("x_f", (n,)), xf),
                       (ir.Tensor("x_ref", (n,)), xr)], b, [(ir.Tensor("d", (n,)), d)])
    return (F, G, M, control, descent)


def _check_finite(model: Model, kernels, series) -> None:
    """A coefficient past the double range (G = 1e200 gives M = 1e400) is the spec's
    scaling, reported as such instead of a non-finite constant in a template."""
    for k in (*kernels, series):
        bad = [v for stmt in k.body for v in ir.numbers(stmt) if not math.isfinite(v)]
        if bad:
            what = {"F": "F~", "G": "G~", "M": "M = G~ R^-1 G~^T", "control": "u = -R^-1 G~^T lam",
                    "descent": "the descent direction M Q_f (x_f - x_ref)"}.get(k.name, "the PMP equations")
            raise SpecError(f"a coefficient of {what} exceeds the double range (about 1.8e308): "
                            "the model is badly scaled; rescale the units so states and inputs "
                            "are of order 1 (and cost.Q, cost.R, cost.Q_f with them)",
                            file=model.source, key="dynamics")


#: Stands for a missing bound in the kernel `limits`: the largest finite float, so that a
#: float build holds it exactly and no generated constant is infinite.
NO_BOUND = 3.4028234663852886e38


def _input_descent(p: pmp_mod.PMP, b: Builder, xf, xr) -> list:
    """z = R^-1 G~^T(x_o) Q_f (x_f - x_ref), staged right to left: the descent step in
    input coordinates (d = G~(x_o) z)."""
    n, m = len(p.x), len(p.u)
    e = [sp.Symbol(f"e{i}") for i in range(n)]
    for i in range(n):
        b.define(e[i], xf[i] - xr[i])
    v = [sp.Symbol(f"v{i}") for i in range(n)]
    for i in range(n):
        b.define(v[i], sum((p.Q_f[i, j] * e[j] for j in range(n)), sp.Integer(0)))
    w = [sp.Symbol(f"w{l}") for l in range(m)]
    for l in range(m):
        b.define(w[l], sum((p.G[i, l] * v[i] for i in range(n)), sp.Integer(0)))
    return [sum((p.R_inv[j, l] * w[l] for l in range(m)), sp.Integer(0)) for j in range(m)]


def limit_kernels(p: pmp_mod.PMP, model: Model, coefs: Coefficients | None = None) -> tuple[ir.Kernel, ...]:
    """For a spec with constraints: `limits` (the box; a missing bound is +-NO_BOUND),
    `input_weight` (R, only when it is not diagonal: the box projection needs it),
    `input_descent` (z, the descent step in input coordinates) and `lift` (d = G~(x) z),
    which the anti-windup rule of algorithms.py works with. Bounds and R may depend on
    runtime parameters: those kernels then read theta like every other."""
    lim = model.limits
    if lim is None:
        return ()
    n, m = len(p.x), len(p.u)
    b = Builder({}, coefficients=coefs)

    def bound(expr, value, sign):
        if expr is None or not math.isfinite(value):
            return ir.Const(sign * NO_BOUND)
        return b.operand(sp.sympify(expr))

    lo_e = lim.u_min_expr or (None,) * m
    hi_e = lim.u_max_expr or (None,) * m
    lo = [bound(e, v, -1.0) if lim.u_min_expr else ir.Const(float(max(v, -NO_BOUND)))
          for e, v in zip(lo_e, lim.u_min)]
    hi = [bound(e, v, 1.0) if lim.u_max_expr else ir.Const(float(min(v, NO_BOUND)))
          for e, v in zip(hi_e, lim.u_max)]
    out = [_kernel("limits", "The input box u_min <= u <= u_max of the spec (a missing bound is "
                   f"+-{NO_BOUND!r}, the largest float).", [], b,
                   [(ir.Tensor("u_min", (m,)), lo), (ir.Tensor("u_max", (m,)), hi)])]
    R = sp.Matrix(model.R)
    if any(R[i, j] != 0 for i in range(m) for j in range(m) if i != j):
        b = Builder({}, coefficients=coefs)
        out.append(_kernel("input_weight", "R, row-major (NU, NU): the metric of the box projection.", [], b,
                           [(ir.Tensor("r", (m, m)), [b.operand(sp.sympify(R[i, j]))
                                                     for i in range(m) for j in range(m)])]))
    xf = tuple(sp.Symbol(f"xf{i}") for i in range(n))
    xr = tuple(sp.Symbol(f"xr{i}") for i in range(n))
    b = Builder(_leaves(("x_o", p.x), ("x_f", xf), ("x_ref", xr)), coefficients=coefs)
    z = [b.operand(zj) for zj in _input_descent(p, b, xf, xr)]
    out.append(_kernel("input_descent", "z = R^-1 G~^T(x_o) Q_f (x_f - x_ref): the descent step in input "
                       "coordinates (descent = G~(x_o) z).",
                       [(ir.Tensor("x_o", (n,)), p.x), (ir.Tensor("x_f", (n,)), xf),
                        (ir.Tensor("x_ref", (n,)), xr)], b, [(ir.Tensor("z", (m,)), z)]))
    zs = tuple(sp.Symbol(f"z{j}") for j in range(m))
    b = Builder(_leaves(("x", p.x), ("z", zs)), coefficients=coefs)
    d = [b.operand(sum((p.G[i, j] * zs[j] for j in range(m)), sp.Integer(0))) for i in range(n)]
    out.append(_kernel("lift", "d = G~(x) z: an input-space step as a costate step.",
                       [(ir.Tensor("x", (n,)), p.x), (ir.Tensor("z", (m,)), zs)], b,
                       [(ir.Tensor("d", (n,)), d)]))
    return tuple(out)


def parameter_kernel(model: Model, coefs: Coefficients, p: pmp_mod.PMP) -> ir.Kernel:
    """theta (every runtime-dependent coefficient) and R, row-major, from the parameters:
    run by set_parameters and controller_init, never by a step."""
    from .errors import SpecError
    syms = [sym for _, sym, _ in model.runtime]
    b = Builder({sym: ir.Elem("p", i) for i, sym in enumerate(syms)})
    m = model.nu
    try:
        theta = [b.operand(c) for c in coefs.slots]
        R = [b.operand(sp.sympify(model.R[i, j])) for i in range(m) for j in range(m)]
    except DerivationError as e:
        raise SpecError(f"runtime parameters may enter the model only through + - * / and "
                        f"integer powers (set_parameters runs without libm): {e}",
                        file=model.source, key="parameters") from None
    return _kernel("parameters", "theta (coefficients that depend on the runtime parameters) and R "
                   "from the parameters p.", [(ir.Tensor("p", (len(syms),)), ())], b,
                   [(ir.Tensor("theta", (len(theta),)), theta), (ir.Tensor("r", (m, m)), R)])


def _fix_theta(k, n: int):
    if not any(t.name == "theta" for t in k.inputs):
        return k
    inputs = tuple(ir.Tensor("theta", (n,), THETA_PLACEHOLDER.doc) if t.name == "theta" else t
                   for t in k.inputs)
    k = dataclasses.replace(k, inputs=inputs)
    ir.verify(k)
    return k


def build(model: Model) -> ir.Program:
    Ft, Gt = taylor.expand_model(model)
    p = pmp_mod.derive(model, Ft, Gt)
    c = model.controller
    coefs = Coefficients(sym for _, sym, _ in model.runtime)
    kernels = scalar_kernels(p, coefs) + limit_kernels(p, model, coefs)
    series = series_kernel(p, model.series_order, coefs)
    _check_finite(model, kernels, series)
    if coefs.active:
        if not coefs.slots:  # declared runtime but used nowhere: keep theta non-empty
            coefs.slots.append(sp.Integer(0))
        n = len(coefs.slots)
        kernels = tuple(_fix_theta(k, n) for k in kernels) + (parameter_kernel(model, coefs, p),)
        series = _fix_theta(series, n)
    return algorithms.attach(ir.Program(
        name=model.name, description=model.description, tool_version=__version__,
        source=model.source, source_sha256=model.source_sha256,
        states=model.states, inputs=model.inputs,
        taylor_order=model.taylor_order, series_order=model.series_order,
        settings=c.items(),
        kernels=kernels, series=series,
        x_bar=tuple(float(v) for v in model.x_bar),
        parameters=tuple((name, float(v)) for name, _, v in model.runtime),
        ntheta=len(coefs.slots),
        limits=() if model.limits is None else (model.limits.u_min, model.limits.u_max,
                                                 model.limits.anti_windup)))

