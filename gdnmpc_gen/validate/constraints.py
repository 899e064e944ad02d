"""The spec's state constraints on the validation side (docs/constraints.md): h(x) as CasADi
functions for the NMPC reference (hard constraints, IPOPT) and the violation of a run,
max over its states of max(0, h_i), per constraint."""

from __future__ import annotations

import casadi as ca
import numpy as np
import sympy as sp

_FUNCS = {sp.sin: ca.sin, sp.cos: ca.cos, sp.tan: ca.tan, sp.exp: ca.exp, sp.log: ca.log, sp.sinh: ca.sinh,
          sp.cosh: ca.cosh, sp.tanh: ca.tanh, sp.asin: ca.asin, sp.acos: ca.acos, sp.atan: ca.atan,
          sp.Abs: ca.fabs}


def to_casadi(e: sp.Expr, env: dict):
    """A SymPy expression of the loader's symbols as CasADi, node by node (no lambdify:
    nothing is evaluated as Python text)."""
    if e in env:
        return env[e]
    if e.is_Number or (e.is_number and not e.free_symbols):
        return float(e)
    if e.is_Add:
        out = 0
        for a in e.args:
            out = out + to_casadi(a, env)
        return out
    if e.is_Mul:
        out = 1
        for a in e.args:
            out = out * to_casadi(a, env)
        return out
    if e.is_Pow:
        return to_casadi(e.base, env) ** to_casadi(e.exp, env)
    if e.func is sp.atan2:
        return ca.atan2(to_casadi(e.args[0], env), to_casadi(e.args[1], env))
    if e.func in _FUNCS:
        return _FUNCS[e.func](to_casadi(e.args[0], env))
    raise ValueError(f"cannot take {e} to CasADi")


def functions(model):
    """(path h(x) -> k, terminal h_T(x) -> k_T) as CasADi Functions, None where there are none."""
    sc = getattr(model, "state_constraints", None)
    if sc is None:
        return None, None
    x = ca.SX.sym("x", model.nx)
    env = {s: x[i] for i, s in enumerate(model.x)}
    out = []
    for hs, name in ((sc.path, "h"), (sc.terminal, "hT")):
        out.append(ca.Function(name, [x], [ca.vertcat(*[to_casadi(h, env) for h in hs])]) if hs else None)
    return tuple(out)


def violations(model, xs) -> dict[str, float]:
    """label -> max over the rows of xs (states, (K, n)) of max(0, h(x)): the path constraints'
    violation of a run (the terminal ones are the horizon's, not the run's)."""
    h, _ = functions(model)
    if h is None:
        return {}
    xs = np.asarray(xs, dtype=float).reshape(-1, model.nx)
    vals = np.array(h.map(xs.shape[0])(xs.T)).reshape(-1, xs.shape[0])
    labels = model.state_constraints.labels
    return {lab: float(max(0.0, np.max(vals[i]))) for i, lab in enumerate(labels)}


def penalty(model):
    """(h, h_T, rho, beta) for reference.TrackingShooter, or None without state constraints."""
    sc = getattr(model, "state_constraints", None)
    if sc is None:
        return None
    h, hT = functions(model)
    return h, hT, float(sc.penalty), float(sc.smoothing)
