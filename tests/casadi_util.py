"""Test-side bridge: a SymPy polynomial/elementary expression as a CasADi expression,
and a cvodes integrator, so tests can integrate equations exactly (independent of the IR)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import sympy as sp

_FUNCS = {sp.sin: ca.sin, sp.cos: ca.cos, sp.exp: ca.exp, sp.log: ca.log, sp.tan: ca.tan,
          sp.sqrt: ca.sqrt}


def to_casadi(expr: sp.Expr, env: dict):
    if expr.is_Number:
        return float(expr)
    if expr.is_Symbol:
        return env[expr]
    if expr.is_Add:
        out = 0
        for a in expr.args:
            out = out + to_casadi(a, env)
        return out
    if expr.is_Mul:
        out = 1
        for a in expr.args:
            out = out * to_casadi(a, env)
        return out
    if expr.is_Pow:
        return to_casadi(expr.base, env) ** to_casadi(expr.exp, env)
    if expr.func in _FUNCS:
        return _FUNCS[expr.func](to_casadi(expr.args[0], env))
    raise TypeError(f"no CasADi translation for {expr.func}")


def integrate(symbols, rhs, y0, t, tol=1e-13):
    """y(t) of y' = rhs(y) with CasADi cvodes at abstol = reltol = tol."""
    y = ca.SX.sym("y", len(symbols))
    env = {s: y[i] for i, s in enumerate(symbols)}
    ode = ca.vertcat(*[to_casadi(e, env) for e in rhs])
    integ = ca.integrator("I", "cvodes", {"x": y, "ode": ode}, 0.0, float(t),
                          {"abstol": tol, "reltol": tol, "max_num_steps": 100000})
    return np.array(integ(x0=np.asarray(y0, dtype=float))["xf"]).ravel()
