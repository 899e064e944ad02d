"""Weights (diagonal or full, symmetric, definite) and the dynamics (F and G, or f split
into F + G u, checked affine in the inputs)."""

from __future__ import annotations

import numpy as np
import sympy as sp
import yaml

from .. import expr
from ..model import Origin, input_symbols, state_symbols
from .expressions import _ast, _check_names, _constant, _inline, _short, _sympy, _text, _with_definitions
from .keys import SECTION_KEYS
from .yamlctx import _Ctx

# --- matrices -----------------------------------------------------------------------

def _weight(ctx: _Ctx, node, key: str, size: int, params: dict, label: str,
            sym: dict | None = None) -> sp.ImmutableMatrix:
    """list of `size` numbers = diagonal; `size` lists of `size` numbers = full. With `sym`
    (parameters, runtime ones as symbols) the entries are expressions of those symbols,
    each checked to be a finite number at the spec's values first."""
    def entry(it, k):
        value = _constant(ctx, it, k, params)[0]
        return value if sym is None else _sympy(ctx, _ast(ctx, it, k), sym, k, it, _text(ctx, it, k))

    ctx.check_tag(node, key)
    if not isinstance(node, yaml.SequenceNode):
        raise ctx.error(key, node, f"{label} must be a list of {size} numbers (diagonal) "
                        f"or {size} lists of {size} numbers (full matrix)")
    ctx._split_call(node, key)
    items = node.value
    if len(items) != size:
        raise ctx.error(key, node, f"{label} must have {size} entries (diagonal) or {size} "
                        f"rows, got {len(items)}")
    if all(isinstance(it, yaml.ScalarNode) for it in items):
        diag = [entry(it, f"{key}[{i}]") for i, it in enumerate(items)]
        return sp.ImmutableMatrix(sp.diag(*diag))
    rows = []
    for i, row in enumerate(items):
        cells = ctx.sequence(row, f"{key}[{i}]", size, "numbers")
        rows.append([entry(c, f"{key}[{i}][{j}]") for j, c in enumerate(cells)])
    return sp.ImmutableMatrix(rows)


def _definiteness(ctx: _Ctx, mat: sp.ImmutableMatrix, key: str, node, label: str,
                  strict: bool) -> None:
    for i in range(mat.rows):
        for j in range(i + 1, mat.cols):
            d = mat[i, j] - mat[j, i]
            if d != 0 and abs(complex(sp.N(d))) > 1e-14 * (1 + abs(complex(sp.N(mat[i, j])))):
                raise ctx.error(key, node, f"{label} must be symmetric: entry [{i}][{j}] = "
                                f"{mat[i, j]} but [{j}][{i}] = {mat[j, i]}")
    eig = np.linalg.eigvalsh(np.array(mat.evalf(), dtype=float))
    scale = float(np.max(np.abs(eig))) if eig.size else 0.0
    tol = 1e-12 * scale
    lo = float(eig.min())
    if strict and not (lo > tol):
        raise ctx.error(key, node, f"{label} must be symmetric positive definite; its "
                        f"smallest eigenvalue is {lo:.6g}")
    if not strict and lo < -tol:
        raise ctx.error(key, node, f"{label} must be symmetric positive semidefinite; its "
                        f"smallest eigenvalue is {lo:.6g}")


# --- dynamics -----------------------------------------------------------------------

def _dynamics(ctx, top, states, inputs, params, params_float):
    knode, dnode = top["dynamics"]
    sec = ctx.mapping(dnode, "dynamics", SECTION_KEYS["dynamics"])
    n, m = len(states), len(inputs)
    xs, us = state_symbols(n), input_symbols(m)
    env = dict(params)
    env.update(zip(states, xs))
    env_u = dict(env)
    env_u.update(zip(inputs, us))
    roles_x = {p: "parameter" for p in params}
    roles_x.update({s: "state" for s in states})
    roles_xu = dict(roles_x)
    roles_xu.update({u: "input" for u in inputs})
    has_fg = "F" in sec or "G" in sec
    if has_fg and "f" in sec:
        raise ctx.error("dynamics", dnode, "give either F and G, or f, not both")
    if not has_fg and "f" not in sec:
        raise ctx.error("dynamics", dnode, "expected F and G (xdot = F(x) + G(x) u) or f "
                        "(xdot = f(x, u), split by the tool)")
    origins = []

    def entry(node, key, roles, env_):
        ast = _ast(ctx, node, key)
        text = _text(ctx, node, key)
        for name in sorted(expr.names(ast)):
            if roles is roles_x and name in inputs:
                raise ctx.error(key, node, f"input {name!r} cannot appear in {key.split('.')[1][0]}"
                                f" ({_short(text)}); F and G depend on states and parameters only "
                                "(write the whole right-hand side as f: to have it split)")
            dep = (sorted(expr.names(ctx.definitions[name]) & set(inputs))
                   if roles is roles_x and name in ctx.definitions else [])
            if dep:
                raise ctx.error(key, node, f"definition {name!r} uses input {dep[0]!r}, so it "
                                f"cannot appear in {key.split('.')[1][0]} ({_short(text)}); F "
                                "and G depend on states and parameters only (write the whole "
                                "right-hand side as f: to have it split)")
        _check_names(ctx, ast, key, node, _with_definitions(ctx, roles), text)
        ast = _inline(ctx, ast, key, node, text)
        return ast, _sympy(ctx, ast, env_, key, node, text)

    common = {"parameters": dict(params_float), "states": list(states),
              "inputs": list(inputs), "definitions": dict(ctx.definitions)}
    if has_fg:
        for k in ("F", "G"):
            if k not in sec:
                raise ctx.error("dynamics", dnode, f"dynamics has {'G' if k == 'F' else 'F'}"
                                f" but no {k}; both F and G are required")
        fnodes = ctx.sequence(sec["F"][1], "dynamics.F", n, "expressions (one per state)")
        F_ast, F = [], []
        for i, nd in enumerate(fnodes):
            a, v = entry(nd, f"dynamics.F[{i}]", roles_x, env)
            F_ast.append(a)
            F.append(v)
            origins.append((("F", i), Origin(f"dynamics.F[{i}]", nd.start_mark.line + 1)))
        gnodes = ctx.sequence(sec["G"][1], "dynamics.G", n, "rows (one per state)")
        G_ast, G = [], []
        for i, row in enumerate(gnodes):
            cells = ctx.sequence(row, f"dynamics.G[{i}]", m, "expressions (one per input)")
            ra, rv = [], []
            for j, nd in enumerate(cells):
                a, v = entry(nd, f"dynamics.G[{i}][{j}]", roles_x, env)
                ra.append(a)
                rv.append(v)
                origins.append((("G", i, j), Origin(f"dynamics.G[{i}][{j}]",
                                                    nd.start_mark.line + 1)))
            G_ast.append(ra)
            G.append(rv)
        dyn_ast = {"F": F_ast, "G": G_ast, **common}
        return sp.ImmutableMatrix(n, 1, F), sp.ImmutableMatrix(G), dyn_ast, tuple(origins)

    fnodes = ctx.sequence(sec["f"][1], "dynamics.f", n, "expressions (one per state)")
    f_ast, F, G = [], [], []
    zero_u = {u: 0 for u in us}
    for i, nd in enumerate(fnodes):
        key = f"dynamics.f[{i}]"
        a, fi = entry(nd, key, roles_xu, env_u)
        f_ast.append(a)
        row = [sp.diff(fi, u) for u in us]
        for j, gij in enumerate(row):
            dep = sorted(gij.free_symbols & set(us), key=lambda s: us.index(s))
            if dep:
                other = [inputs[us.index(s)] for s in dep]
                raise ctx.error(key, nd, f"{key} is not affine in input {inputs[j]!r}: its "
                                f"coefficient {_user(gij, xs, us, states, inputs)} depends on "
                                f"{', '.join(other)}")
        Fi = fi.subs(zero_u, simultaneous=True)
        resid = sp.expand(fi - Fi - sum((g * u for g, u in zip(row, us)), sp.Integer(0)))
        if resid != 0:
            raise ctx.error(key, nd, f"{key} is not affine in the inputs "
                            f"({', '.join(inputs)}): f - F - G u = "
                            f"{_user(resid, xs, us, states, inputs)} is not 0")
        F.append(Fi)
        G.append(row)
        line = nd.start_mark.line + 1
        origins.append((("F", i), Origin(key, line)))
        origins.extend((("G", i, j), Origin(key, line)) for j in range(m))
    dyn_ast = {"f": f_ast, **common}
    return sp.ImmutableMatrix(n, 1, F), sp.ImmutableMatrix(G), dyn_ast, tuple(origins)


def _user(e, xs, us, states, inputs) -> str:
    """An internal expression printed with the user's names."""
    sub = {s: sp.Symbol(nm) for s, nm in zip(xs, states)}
    sub.update({s: sp.Symbol(nm) for s, nm in zip(us, inputs)})
    out = str(e.xreplace(sub))
    return out if len(out) <= 80 else out[:60] + " ... " + out[-15:]
