"""Every kernel of a model, lowered to one `ir.Program` (Algorithm 1, steps 1-4)."""

from __future__ import annotations

import math

import sympy as sp

from . import __version__, ir, pmp as pmp_mod, taylor
from .decompose import Builder
from .errors import SpecError
from .model import Model
from .series import series_kernel, stage_inputs


def _kernel(name: str, doc: str, inputs: list[tuple[ir.Tensor, tuple]], b: Builder,
            outputs: list[tuple[ir.Tensor, list]]) -> ir.Kernel:
    body = list(b.stmts)
    for tensor, exprs in outputs:
        body += [ir.Store(tensor.name, i, op) for i, op in enumerate(exprs)]
    body, _ = ir.factor_common(ir.fold_scalings(tuple(body)), b.ntemps)
    ntemps, body = ir.compact(body)
    k = ir.Kernel(name=name, doc=doc, inputs=tuple(t for t, _ in inputs),
                  outputs=tuple(t for t, _ in outputs), body=body, ntemps=ntemps)
    ir.verify(k)
    return k


def _leaves(*pairs: tuple[str, tuple]) -> dict:
    return {s: ir.Elem(arg, i) for arg, syms in pairs for i, s in enumerate(syms)}


def scalar_kernels(p: pmp_mod.PMP) -> tuple[ir.Kernel, ...]:
    n, m = len(p.x), len(p.u)
    X = ir.Tensor("x", (n,))

    b = Builder(_leaves(("x", p.x)))
    F = _kernel("F", "F~(x): drift of the Taylor model.", [(X, p.x)], b,
                [(ir.Tensor("f", (n,)), [b.operand(e) for e in p.F])])

    b = Builder(_leaves(("x", p.x)))
    G = _kernel("G", "G~(x): input matrix of the Taylor model, row-major (NX, NU).", [(X, p.x)], b,
                [(ir.Tensor("g", (n, m)), [b.operand(p.G[i, j]) for i in range(n) for j in range(m)])])

    b = Builder(_leaves(("x", p.x)))
    Mx = p.M()
    M = _kernel("M", "M(x) = G~ R^-1 G~^T, row-major (NX, NX).", [(X, p.x)], b,
                [(ir.Tensor("m", (n, n)), [b.operand(Mx[i, j]) for i in range(n) for j in range(n)])])

    b = Builder(_leaves(("x", p.x), ("lam", p.lam)))
    u = stage_inputs(b, p)
    control = _kernel("control", "u = -R^-1 G~^T(x) lam (eq. 5).",
                      [(X, p.x), (ir.Tensor("lam", (n,)), p.lam)], b, [(ir.Tensor("u", (m,)), u)])

    # descent direction d = G~ (R^-1 (G~^T (Q_f (x_f - x_ref)))), evaluated at x_o, staged
    # right to left so M is never formed (see pmp.py for the sign).
    xf = tuple(sp.Symbol(f"xf{i}") for i in range(n))
    xr = tuple(sp.Symbol(f"xr{i}") for i in range(n))
    b = Builder(_leaves(("x_o", p.x), ("x_f", xf), ("x_ref", xr)))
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


def _numbers(k) -> list[float]:
    out = []
    for s in k.body:
        if isinstance(s, ir.Lin):
            out += [s.const] + [c for c, _ in s.terms]
        ops = [src for _, src in s.terms] if isinstance(s, ir.Lin) else \
            [s.a, s.b] if isinstance(s, ir.Mul) else [s.src]
        out += [o.value for o in ops if isinstance(o, ir.Const)]
    return out


def _check_finite(model: Model, kernels, series) -> None:
    """A coefficient past the double range (G = 1e200 gives M = 1e400) is the spec's
    scaling, reported as such instead of a non-finite constant in a template."""
    for k in (*kernels, series):
        bad = [v for v in _numbers(k) if not math.isfinite(v)]
        if bad:
            what = {"F": "F~", "G": "G~", "M": "M = G~ R^-1 G~^T", "control": "u = -R^-1 G~^T lam",
                    "descent": "the descent direction M Q_f (x_f - x_ref)"}.get(k.name, "the PMP equations")
            raise SpecError(f"a coefficient of {what} exceeds the double range (about 1.8e308): "
                            "the model is badly scaled; rescale the units so states and inputs "
                            "are of order 1 (and cost.Q, cost.R, cost.Q_f with them)",
                            file=model.source, key="dynamics")


def build(model: Model) -> ir.Program:
    Ft, Gt = taylor.expand_model(model)
    p = pmp_mod.derive(model, Ft, Gt)
    c = model.controller
    kernels, series = scalar_kernels(p), series_kernel(p, model.series_order)
    _check_finite(model, kernels, series)
    return ir.Program(
        name=model.name, description=model.description, tool_version=__version__,
        source=model.source, source_sha256=model.source_sha256,
        states=model.states, inputs=model.inputs,
        taylor_order=model.taylor_order, series_order=model.series_order,
        sample_time=float(c.sample_time), step_size=float(c.step_size), tolerance=float(c.tolerance),
        max_iterations=int(c.max_iterations), algorithm=c.algorithm,
        kernels=kernels, series=series,
        x_bar=tuple(float(v) for v in model.x_bar))
