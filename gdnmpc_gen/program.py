"""Every kernel of a model, lowered to one `ir.Program` (Algorithm 1, steps 1-4)."""

from __future__ import annotations

import math

import sympy as sp

from . import __version__, algorithms, ir, pmp as pmp_mod, taylor
from .decompose import Builder
from .errors import DerivationError, SpecError
from .model import NEWTON_SETTINGS, Model
from .settings import COMPILE_SETTINGS
from .plan import (FIRST_ITERATIONS, INTERVAL_TOLERANCE, LINE_SEARCH_STEPS, MULTIPLE_SHOOTING_RATE,  # noqa: F401
                   NEWTON_DAMPING, NODE_GROWTH, RESIDUAL_TOLERANCE, SWITCH_BISECTIONS, SWITCH_SAMPLES,
                   SWITCHES_PER_INPUT, Plan, ShootingNote, hamiltonian_rate, newton_intervals, newton_nodes,
                   newton_plan, residual_scale)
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
        inputs = list(inputs) + [(ir.theta_input(), ())]
    k = ir.Kernel(name=name, doc=doc, inputs=tuple(t for t, _ in inputs),
                  outputs=tuple(t for t, _ in outputs), body=body, ntemps=ntemps)
    ir.verify(k)
    return k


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
    z = [sp.Symbol(f"z{l}") for l in range(m)]
    for j, zj in enumerate(_input_descent(p, b, xf, xr)):
        b.define(z[j], zj)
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
    input coordinates (d = G~(x_o) z). The kernels `descent` and `input_descent` (the
    anti-windup rule's) both build on it."""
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
    which the anti-windup rule of algorithms/limits.py works with. Bounds and R may depend on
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
    b = Builder({sym: ir.Elem("p", i) for i, sym in enumerate(syms)}, functions=False)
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
                   [(ir.Tensor(ir.THETA, (len(theta),), role=ir.THETA), theta), (ir.Tensor("r", (m, m)), R)])


def build(model: Model) -> ir.Program:
    Ft, Gt = taylor.expand_model(model)
    p = pmp_mod.derive(model, Ft, Gt)
    c = model.controller
    coefs = Coefficients(sym for _, sym, _ in model.runtime)
    kernels = scalar_kernels(p, coefs) + limit_kernels(p, model, coefs)
    series = series_kernel(p, model.series_order, coefs)
    _check_finite(model, kernels, series)
    settings = tuple((k, v) for k, v in c.items() if k not in NEWTON_SETTINGS + COMPILE_SETTINGS)
    plan = ()
    if c.algorithm == "newton":  # before theta's size is known: its kernels add slots
        more, newton = build_newton(model, Ft, Gt, p, coefs)
        kernels, settings, plan = kernels + more, newton.settings, newton.record()
    if coefs.active:
        if not coefs.slots:  # declared runtime but used nowhere: keep theta non-empty
            coefs.slots.append(sp.Integer(0))
        dims = {"NTH": len(coefs.slots)}  # theta's kernels were sized symbolically until now
        kernels = tuple(ir.resolve(k, dims) for k in kernels) + (parameter_kernel(model, coefs, p),)
        series = ir.resolve(series, dims)
    return _within_step_flops(model, algorithms.attach(ir.Program(
        name=model.name, description=model.description, tool_version=__version__,
        source=model.source, source_sha256=model.source_sha256,
        states=model.states, inputs=model.inputs,
        taylor_order=model.taylor_order, series_order=model.series_order,
        settings=settings,
        kernels=kernels, series=series,
        x_bar=tuple(float(v) for v in model.x_bar),
        parameters=tuple((name, float(v)) for name, _, v in model.runtime),
        ntheta=len(coefs.slots),
        plan=plan,
        limits=() if model.limits is None else (model.limits.u_min, model.limits.u_max,
                                                 model.limits.anti_windup))))


def _within_step_flops(model: Model, program: ir.Program) -> ir.Program:
    """The program, unless its worst-case step (ir/cost.py) exceeds controller.max_step_flops."""
    limit = model.controller.max_step_flops
    if limit:
        from .ir import cost
        sf = cost.step_flops(program)
        if sf.max > limit:
            raise SpecError(f"the worst-case controller step takes {sf.max} floating-point operations "
                            f"(warm {sf.warm}, cold {sf.cold}; <NAME>_STEP_FLOPS_MAX, ir/cost.py), more than "
                            f"max_step_flops = {limit}", file=model.source, key="controller.max_step_flops",
                            line=_key_line(model.source, "max_step_flops"))
    return program


def _key_line(source: str, key: str) -> int | None:
    """The line of `key:` in the spec file (its first), for the message; None if unread."""
    import re
    try:
        with open(source, encoding="utf-8") as fh:
            for n, text in enumerate(fh, 1):
                if re.match(rf"\s*{key}\s*:", text):
                    return n
    except (OSError, TypeError, UnicodeDecodeError):
        pass
    return None



# ---------------------------------------------------------------------------------------
# Algorithm newton (docs/newton.md)

def newton_kernels(model: Model, tr: pmp_mod.Tracking, coefs: Coefficients | None = None,
                   multiple: bool = False) -> tuple[ir.Kernel, ...]:
    """Straight-line kernels of the Newton step: the start of the tangent block, the
    terminal residual and its Jacobian, the input offset (the damped normal equations are
    statements: algorithms.normal_procedure).
    With runtime parameters, newton_uref (a u_ref of them) and the weight terminal's
    residual and Jacobian (a Q_f of them) read theta; the others never do."""
    n, m = len(tr.x), len(tr.u)
    hard = model.controller.terminal == "hard"
    NN = ir.Tensor

    def depends(exprs) -> Coefficients | None:
        if coefs is None or not coefs.active:
            return None
        return coefs if any(sp.sympify(e).free_symbols & coefs.symbols for e in exprs) else None

    b = Builder({})
    start = _kernel("newton_start", "Tangent block at t = 0: d x0/d lam0 = 0, d lam0/d lam0 = I.", [], b,
                    [(NN("sa0", (n * n,)), [ir.Const(0.0)] * (n * n)),
                     (NN("sb0", (n * n,)), [ir.Const(1.0 if i == j else 0.0) for i in range(n) for j in range(n)])])

    ur = model.u_ref or (sp.Integer(0),) * m
    b = Builder({}, coefficients=depends(ur))
    uref = _kernel("newton_uref", "cost.u_ref: the input the tracking cost penalises u about.", [], b,
                   [(NN("uref", (m,)), [b.operand(sp.sympify(v)) for v in ur])])

    xs = tuple(sp.Symbol(f"x{i}") for i in range(n))
    ls = tuple(sp.Symbol(f"l{i}") for i in range(n))
    rs = tuple(sp.Symbol(f"r{i}") for i in range(n))
    Qf = tr.Q_f
    qf = None if hard else depends(Qf)
    b = Builder(_leaves(("x", xs), ("lam", ls), ("r", rs)), coefficients=qf)
    sc = model.state_constraints
    tgrad = thess = None
    if sc is not None and sc.terminal:  # the terminal penalty's gradient and Hessian at x(T)
        _, tgrad = pmp_mod.penalty(sc, tuple(h.xreplace(dict(zip(tr.x, xs))) for h in sc.terminal), xs)
        thess = [[sp.diff(tgrad[i], xs[k]) for k in range(n)] for i in range(n)]
    if hard:
        res = [b.operand(xs[i] - rs[i]) for i in range(n)]
        what = "x(T) - r (hard terminal)"
    else:
        res = [b.operand(ls[i] - sum((Qf[i, j] * (xs[j] - rs[j]) for j in range(n)), sp.Integer(0))
                         - (tgrad[i] if tgrad else 0)) for i in range(n)]
        what = "lam(T) - Q_f (x(T) - r) (terminal weight)" + (
            " - d/dx of the terminal constraints' penalty" if tgrad else "")
    residual = _kernel("newton_residual", f"Terminal residual {what}.",
                       [(NN("x", (n,)), xs), (NN("lam", (n,)), ls), (NN("r", (n,)), rs)], b,
                       [(NN("res", (n,)), res)])

    sx = tuple(sp.Symbol(f"sx{i}") for i in range(n * n))
    sl = tuple(sp.Symbol(f"sl{i}") for i in range(n * n))
    b = Builder(_leaves(("sx", sx), ("sl", sl)) | (_leaves(("x", xs)) if thess else {}), coefficients=qf)
    # the tangent block is direction-major (ir.tangent): sx[j NX + k] = d x_k(T) / d lam0_j
    if hard:
        jac = [b.operand(sx[j * n + i]) for i in range(n) for j in range(n)]
    else:
        W = [[Qf[i, k] + (thess[i][k] if thess else 0) for k in range(n)] for i in range(n)]
        jac = [b.operand(sl[j * n + i] - sum((W[i][k] * sx[j * n + k] for k in range(n)), sp.Integer(0)))
               for i in range(n) for j in range(n)]
    jacobian = _kernel("newton_jacobian", "d res / d lam0, row-major (NX, NX), from the tangent block at T "
                       "(direction-major: sx[j NX + k] = d x_k / d lam0_j)" + (", and x(T) (the terminal "
                       "constraints' penalty Hessian)." if thess else "."),
                       ([(NN("x", (n,)), xs)] if thess else []) + [(NN("sx", (n * n,)), sx), (NN("sl", (n * n,)), sl)],
                       b, [(NN("jac", (n * n,)), jac)])

    out = (start, uref, residual, jacobian)
    if model.state_constraints is not None and model.state_constraints.path:
        out += (violation_kernel(model.state_constraints, tr.x),)
        if model.state_constraints.multipliers:
            out += (multiplier_kernel(model.state_constraints, tr.x),)
    if multiple and not hard:
        b = Builder({}, coefficients=qf)  # (a Q_f of runtime parameters reads theta)
        out += (_kernel("newton_qf", "Q_f, row-major (NX, NX): the multiple-shooting sweep's terminal relation "
                        "dlam(T) = Q_f dx(T) - res.", [], b,
                        [(NN("qf", (n * n,)), [b.operand(sp.sympify(Qf[i, j])) for i in range(n) for j in range(n)])]),)
    if model.limits is not None:
        b = Builder(_leaves(("x", tr.x), ("lam", tr.lam), ("uref", tr.u_ref)), coefficients=depends(tr.u_star))
        out += (_kernel("newton_control", "v = u_ref - R^-1 G~^T(x) lam: the unconstrained minimiser of the "
                        "tracking Hamiltonian (its projection on the box is u*).",
                        [(NN("x", (n,)), tr.x), (NN("lam", (n,)), tr.lam), (NN("uref", (m,)), tr.u_ref)], b,
                        [(NN("v", (m,)), [b.operand(e) for e in tr.u_star])]),)
    return out


def violation_kernel(sc, x) -> ir.Kernel:
    """max(0, h_1(x), ..., h_k(x)) of the path constraints (x_min/x_max first): the
    `violation` a newton step reports (docs/constraints.md), max(a, b) = (a + b + |a - b|)/2;
    and 1 (`one`: the step reads the scalar out with a Dot)."""
    n = len(x)
    b = Builder(_leaves(("x", x)))
    m = ir.Const(0.0)
    for h in sc.path:
        op = b.operand(h)
        if isinstance(op, ir.Const):  # (the loader refuses a constant h)
            raise AssertionError("constant path constraint")
        d = b.lin(0.0, [(1.0, m), (-1.0, op)])
        a = b.func("abs", (d,))[0]
        m = b.lin(0.0, [(0.5, m), (0.5, op), (0.5, a)])
    return _kernel("newton_violation", "max(0, h_i(x)) over the path constraints (x_min, x_max first).",
                   [(ir.Tensor("x", (n,)), x)], b, [(ir.Tensor("viol", (1,)), [m]), (ir.Tensor("one", (1,)), [ir.Const(1.0)])])


def multiplier_kernel(sc, x) -> ir.Kernel:
    """The multiplier update of constraints.multipliers (docs/constraints.md): mn_i =
    clamp(m_i + clamp(beta h_i, -step, step), floor, ceiling), h_i the larger of h_i at the
    sub-interval's start node xa and its end node x (the penalty prices the whole sub-interval):
    the exponential method of multipliers (mu <- mu e^(beta h), mu = rho sigma(m) the force at
    h = 0), at most a factor e^step per sample; the clamps by min/max = (a + b -+ |a - b|) / 2."""
    n, k = len(x), len(sc.path)
    ms = tuple(sp.Symbol(f"m{i}") for i in range(k))
    xa = tuple(sp.Symbol(f"xa{i}", real=True) for i in range(n))
    b = Builder(_leaves(("x", x), ("xa", xa), ("m", ms)))
    lo, hi, beta = float(sc.multiplier_floor), float(sc.multiplier_ceiling), float(sc.smoothing)
    outs = []
    cap, gain = float(sc.multiplier_step), float(sc.multiplier_gain or beta)
    for i, h in enumerate(sc.path):
        ha, hb = b.operand(h.xreplace(dict(zip(x, xa)))), b.operand(h)
        d = b.lin(0.0, [(1.0, ha), (-1.0, hb)])                     # max(h(xa), h(x))
        hm = b.lin(0.0, [(0.5, ha), (0.5, hb), (0.5, b.func("abs", (d,))[0])])
        s = b.lin(0.0, [(gain, hm)])                                # gain h, clamped to +-cap
        d = b.lin(cap, [(1.0, s)])                                  # max(s, -cap)
        s = b.lin(-0.5 * cap, [(0.5, s), (0.5, b.func("abs", (d,))[0])])
        d = b.lin(-cap, [(1.0, s)])                                 # min(s, cap)
        s = b.lin(0.5 * cap, [(0.5, s), (-0.5, b.func("abs", (d,))[0])])
        v = b.lin(0.0, [(1.0, ir.Elem("m", i)), (1.0, s)])
        d = b.lin(-lo, [(1.0, v)])                                  # max(v, lo)
        v = b.lin(0.5 * lo, [(0.5, v), (0.5, b.func("abs", (d,))[0])])
        d = b.lin(-hi, [(1.0, v)])                                  # min(v, hi)
        v = b.lin(0.5 * hi, [(0.5, v), (-0.5, b.func("abs", (d,))[0])])
        outs.append(v)
    return _kernel("newton_mult", "clamp(m + clamp(beta h(x), -step, step), floor, ceiling) per path constraint: the "
                   "multiplier shifts' update at a sub-interval's end node.",
                   [(ir.Tensor("xa", (n,)), xa), (ir.Tensor("x", (n,)), x), (ir.Tensor("m", (k,)), ms)], b,
                   [(ir.Tensor("mn", (k,)), outs)])


def build_newton(model: Model, Ft, Gt, p: pmp_mod.PMP, coefs: Coefficients | None = None) -> tuple[tuple, Plan]:
    """(kernels, plan) of algorithm newton: the plan (plan.newton_plan) resolves every
    automatic setting and adds the derived ones its procedures read. With runtime
    parameters (`coefs`) the kernels read theta as the others do; the automatic number of
    sub-intervals is chosen at the spec's values."""
    from .series import newton_series_kernel
    tr = pmp_mod.derive_tracking(model, Ft, Gt)
    lim = model.limits is not None
    prim = newton_series_kernel(tr, model.series_order, coefs, limited=lim)
    plan = newton_plan(model, Ft, Gt, tr)
    # the Jacobian's sensitivities with their own series (one call per sub-interval); at a
    # lower jacobian_order (an inexact Jacobian; with limits box_segment calls both) of a
    # lower-order copy of the primal
    jo = plan.value("jacobian_order")
    tang = ir.tangent(prim if jo == model.series_order else newton_series_kernel(tr, jo, coefs, limited=lim),
                      "newton_tangent", model.nx, fused=True)
    multiple = plan.value("shooting") == "multiple"
    if multiple and not lim:  # the shooting reads the blocks at the sub-interval's end only (with the
        tang = ir.at_point(tang, plan.value("sub_interval"))  # box: at each switch, box_segment)
    return (prim, tang) + newton_kernels(model, tr, coefs, multiple=multiple), plan
