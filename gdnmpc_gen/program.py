"""Every kernel of a model, lowered to one `ir.Program` (Algorithm 1, steps 1-4)."""

from __future__ import annotations

import sympy as sp

from . import __version__, algorithms, ir, pmp as pmp_mod, taylor
from .decompose import Builder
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


def limit_kernels(p: pmp_mod.PMP, model: Model) -> tuple[ir.Kernel, ...]:
    """For a spec with constraints: `limits` (the box; a missing bound is +-NO_BOUND),
    `input_weight` (R, only when it is not diagonal: the box projection needs it),
    `input_descent` (z, the descent step in input coordinates) and `lift` (d = G~(x) z),
    which the anti-windup rule of algorithms.py works with."""
    lim = model.limits
    if lim is None:
        return ()
    n, m = len(p.x), len(p.u)
    b = Builder({})
    bound = lambda v: ir.Const(float(min(max(v, -NO_BOUND), NO_BOUND)))  # noqa: E731
    out = [_kernel("limits", "The input box u_min <= u <= u_max of the spec (a missing bound is "
                   f"+-{NO_BOUND!r}, the largest float).", [], b,
                   [(ir.Tensor("u_min", (m,)), [bound(v) for v in lim.u_min]),
                    (ir.Tensor("u_max", (m,)), [bound(v) for v in lim.u_max])])]
    R = sp.Matrix(model.R)
    if any(R[i, j] != 0 for i in range(m) for j in range(m) if i != j):
        b = Builder({})
        out.append(_kernel("input_weight", "R, row-major (NU, NU): the metric of the box projection.", [], b,
                           [(ir.Tensor("r", (m, m)), [ir.Const(float(R[i, j])) for i in range(m) for j in range(m)])]))
    xf = tuple(sp.Symbol(f"xf{i}") for i in range(n))
    xr = tuple(sp.Symbol(f"xr{i}") for i in range(n))
    b = Builder(_leaves(("x_o", p.x), ("x_f", xf), ("x_ref", xr)))
    z = [b.operand(zj) for zj in _input_descent(p, b, xf, xr)]
    out.append(_kernel("input_descent", "z = R^-1 G~^T(x_o) Q_f (x_f - x_ref): the descent step in input "
                       "coordinates (descent = G~(x_o) z).",
                       [(ir.Tensor("x_o", (n,)), p.x), (ir.Tensor("x_f", (n,)), xf),
                        (ir.Tensor("x_ref", (n,)), xr)], b, [(ir.Tensor("z", (m,)), z)]))
    zs = tuple(sp.Symbol(f"z{j}") for j in range(m))
    b = Builder(_leaves(("x", p.x), ("z", zs)))
    d = [b.operand(sum((p.G[i, j] * zs[j] for j in range(m)), sp.Integer(0))) for i in range(n)]
    out.append(_kernel("lift", "d = G~(x) z: an input-space step as a costate step.",
                       [(ir.Tensor("x", (n,)), p.x), (ir.Tensor("z", (m,)), zs)], b,
                       [(ir.Tensor("d", (n,)), d)]))
    return tuple(out)


def build(model: Model) -> ir.Program:
    Ft, Gt = taylor.expand_model(model)
    p = pmp_mod.derive(model, Ft, Gt)
    c = model.controller
    return algorithms.attach(ir.Program(
        name=model.name, description=model.description, tool_version=__version__,
        source=model.source, source_sha256=model.source_sha256,
        states=model.states, inputs=model.inputs,
        taylor_order=model.taylor_order, series_order=model.series_order,
        sample_time=float(c.sample_time), step_size=float(c.step_size), tolerance=float(c.tolerance),
        max_iterations=int(c.max_iterations), algorithm=c.algorithm,
        kernels=scalar_kernels(p) + limit_kernels(p, model), series=series_kernel(p, model.series_order),
        x_bar=tuple(float(v) for v in model.x_bar),
        limits=() if model.limits is None else (model.limits.u_min, model.limits.u_max,
                                                 model.limits.anti_windup)))
