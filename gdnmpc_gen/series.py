"""Power-series recurrences of the PMP system (paper eq. 8, Algorithm 2) as an IR kernel.

With x(t) = sum a_k t^k and lam(t) = sum b_k t^k, matching powers of t in
xdot = f(x, lam) gives a_{k+1} = [f]_k / (k+1), where [f]_k is the k-th Taylor
coefficient of the right-hand side. Lowering the right-hand side into elementary
operations (decompose.py) makes [f]_k computable from a_0..a_k, b_0..b_k one operation at
a time: sums coefficient-wise, products as Cauchy products. The input u(t) rides along
as one of those operations, so its series comes out of the same loop.

Staging keeps the structure: w = G~^T lam, then u = -R^-1 w, then the right-hand sides
in terms of u. F = 0 contributes nothing, a constant G~ makes u a linear combination
of costates (no products at all), a diagonal R keeps u_j a single term.
"""

from __future__ import annotations

import dataclasses

import sympy as sp

from . import ir
from .decompose import Builder
from .pmp import PMP


def stage_inputs(b: Builder, pmp: PMP) -> list[ir.Operand]:
    """Lower u* = -R^-1 (G~^T lam) in two stages and bind the input symbols to it."""
    m = len(pmp.u)
    w = [sp.Symbol(f"w{l}") for l in range(m)]
    for wl, expr in zip(w, pmp.GT_lam):
        b.define(wl, expr)
    return [b.define(pmp.u[j], -sum((pmp.R_inv[j, l] * w[l] for l in range(m)), sp.Integer(0)))
            for j in range(m)]


def series_kernel(pmp: PMP, order: int, coefs=None) -> ir.SeriesKernel:
    n, m = len(pmp.x), len(pmp.u)
    leaves = {xi: ir.Elem("x", i) for i, xi in enumerate(pmp.x)}
    leaves.update({li: ir.Elem("lam", i) for i, li in enumerate(pmp.lam)})
    b = Builder(leaves, series=True, coefficients=coefs)
    u_ops = stage_inputs(b, pmp)
    xdot = [b.operand(e) for e in pmp.xdot]
    lamdot = [b.operand(e) for e in pmp.lamdot]
    stores = tuple(ir.Store("c", j, op) for j, op in enumerate(u_ops))
    body = ir.fold_scalings(tuple(b.stmts) + tuple(ir.Rate("x", i, op) for i, op in enumerate(xdot))
                            + tuple(ir.Rate("lam", i, op) for i, op in enumerate(lamdot)) + stores)
    body, _ = ir.factor_common(body, b.ntemps)
    final = tuple(ir.live(body, (ir.Store,)))  # u's statements: all that runs at k = M
    ntemps, body, final = ir.compact(body, final)
    kernel = ir.pmp_series(
        "series_kernel", "Power-series coefficients of x(t), lam(t) and u(t) of the PMP system (6)-(7).",
        order, n, m, body, final, ntemps)
    if coefs is not None and coefs.active:
        kernel = dataclasses.replace(kernel, inputs=kernel.inputs + (ir.theta_input(),))
    kernel = ir.allocate(kernel)
    ir.verify(kernel)
    return kernel


# ---------------------------------------------------------------------------------------
# Algorithm newton (docs/newton.md): the tracking PMP system's kernel and its tangent


def newton_series_kernel(tr, order: int, coefs=None, limited: bool = False) -> ir.SeriesKernel:
    """The tracking PMP system (pmp.Tracking) as a series kernel: x0, lam0, r, u_ref in
    (r, u_ref constant inputs: constant series), a, b, c out, as the PMP kernel; theta
    last with runtime parameters (`coefs`), as series_kernel.

    ``limited`` (a box on the inputs, diagonal R; docs/limits.md, newton): two more
    constant inputs, `free` (1 for an input inside the box, 0 for a saturated one) and
    `ubnd` (the saturated input's bound), fixed over the series (one active set per
    piece, decided by the procedure), and one more output `v`, the unconstrained
    minimiser's series (what the procedure watches for the next switch). The input is
    u_j = ubnd_j + free_j (v_j - ubnd_j): v_j where free, the bound where saturated; the
    costate equation keeps the envelope form with that u (the box does not depend on x),
    and the tangent of a saturated input is 0 (free_j = 0 scales it away)."""
    n, m = len(tr.x), len(tr.u)
    leaves = {xi: ir.Elem("x", i) for i, xi in enumerate(tr.x)}
    leaves.update({li: ir.Elem("lam", i) for i, li in enumerate(tr.lam)})
    leaves.update({ri: ir.Elem("r", i) for i, ri in enumerate(tr.r)})
    leaves.update({uj: ir.Elem("uref", j) for j, uj in enumerate(tr.u_ref)})
    leaves.update({mi: ir.Elem("mb", i) for i, mi in enumerate(tr.mult)})
    b = Builder(leaves, series=True, coefficients=coefs)
    w = [sp.Symbol(f"w{l}") for l in range(m)]
    for wl, expr in zip(w, tr.GT_lam):
        b.define(wl, expr)
    u_ops, v_ops = [], []
    for j in range(m):
        # u_j = u_ref_j - (R^-1 w)_j
        op = b.operand(-sum((tr.R_inv[j, l] * w[l] for l in range(m)), sp.Integer(0)))
        op = b.lin(0.0, [(1.0, ir.Elem("uref", j)), (1.0, op)])
        if limited:
            v_ops.append(op)
            gap = b.lin(0.0, [(1.0, op), (-1.0, ir.Elem("ubnd", j))])
            op = b.lin(0.0, [(1.0, ir.Elem("ubnd", j)), (1.0, b.mul(ir.Elem("free", j), gap))])
        b.leaves[tr.u[j]] = op
        u_ops.append(op)
    xdot = [b.operand(e) for e in tr.xdot]
    lamdot = [b.operand(e) for e in tr.lamdot]
    stores = tuple(ir.Store("c", j, op) for j, op in enumerate(u_ops))
    stores += tuple(ir.Store("v", j, op) for j, op in enumerate(v_ops))
    body = ir.fold_scalings(tuple(b.stmts) + tuple(ir.Rate("x", i, op) for i, op in enumerate(xdot))
                            + tuple(ir.Rate("lam", i, op) for i, op in enumerate(lamdot)) + stores)
    body, _ = ir.factor_common(body, b.ntemps)
    final = tuple(ir.live(body, (ir.Store,)))
    ntemps, body, final = ir.compact(body, final)
    m1 = order + 1
    box_in = (ir.Tensor("free", (m,)), ir.Tensor("ubnd", (m,))) if limited else ()
    box_out = (ir.Tensor("v", (m1, m)),) if limited else ()
    kernel = ir.SeriesKernel(
        name="newton_series",
        doc="Power series of x(t), lam(t), u(t) of the tracking PMP system (algorithm newton) "
            "from x0, lam0, the reference r and the input offset uref.",
        order=order,
        inputs=(ir.Tensor("x0", (n,)), ir.Tensor("lam0", (n,)), ir.Tensor("r", (n,)),
                ir.Tensor("uref", (m,))) + ((ir.Tensor("mb", (len(tr.mult),)),) if tr.mult else ()) + box_in,
        outputs=(ir.Tensor("a", (m1, n)), ir.Tensor("b", (m1, n)), ir.Tensor("c", (m1, m))) + box_out,
        series=(ir.SeriesVar("x", "x0", "a", n), ir.SeriesVar("lam", "lam0", "b", n)),
        body=body, final=final, ntemps=ntemps)
    if coefs is not None and coefs.active:
        kernel = dataclasses.replace(kernel, inputs=kernel.inputs + (ir.theta_input(),))
    kernel = ir.allocate(kernel)
    ir.verify(kernel)
    return kernel
