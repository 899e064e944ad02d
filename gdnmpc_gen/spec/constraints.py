"""constraints.x_min, x_max, path, terminal, penalty, smoothing (docs/constraints.md): the
state and path constraints h(x) <= 0, read by the whitelist parser and checked here."""

from __future__ import annotations

import math

import sympy as sp

from .. import expr
from ..model import StateConstraints, input_symbols, state_symbols
from .expressions import _parsed, _positive_float, _with_definitions
from .sections import _bound
from .yamlctx import _Ctx

#: the keys that make a constraints section carry state constraints
STATE_KEYS = ("x_min", "x_max", "path", "terminal")
#: the keys of the input box (model.InputLimits)
BOX_KEYS = ("u_min", "u_max", "anti_windup")
#: the default penalty weight rho and smoothing beta (docs/constraints.md: rho must exceed twice
#: the constraint's multiplier; the margin inside the constraint is ~ ln(rho / mu) / beta)
PENALTY, SMOOTHING = 1.0e4, 50.0
#: constraints.multiplier_floor's default: the shifts m >= -5, the force at h = 0 at least
#: rho sigma(-5) ~ 6.7e-3 rho where a constraint has been inactive (docs/constraints.md: a lower
#: floor re-activates the multiplier too slowly, the constraint overshoots: 4.8e-3 at 20)
MULTIPLIER_FLOOR = 5.0
#: constraints.multiplier_step's default: a shift moves at most 0.1 per sample (the multiplier
#: by e^0.1): a larger change leaves single shooting's warm start behind (docs/constraints.md)
MULTIPLIER_STEP = 0.1


def _expressions(ctx: _Ctx, sec: dict, key: str, states, inputs, params: dict, runtime_names,
                 terminal: bool) -> tuple[list, list[str]]:
    """The h_i of constraints.path or .terminal: expressions of states (not inputs: mixed
    constraints change u* and are not built; docs/constraints.md) and compile-time parameters,
    each depending on a state."""
    items = ctx.sequence(sec[key][1], f"constraints.{key}", what="expressions (each h <= 0)")
    allowed = {p: "parameter" for p in params}
    allowed.update({s: "state" for s in states})
    allowed.update({u: "input" for u in inputs})
    allowed = _with_definitions(ctx, allowed)
    env = dict(params)
    env.update(zip(states, state_symbols(len(states))))
    env.update(zip(inputs, input_symbols(len(inputs))))
    xs, us = set(state_symbols(len(states))), set(input_symbols(len(inputs)))
    out, labels = [], []
    for i, nd in enumerate(items):
        k = f"constraints.{key}[{i}]"
        ast, h, text = _parsed(ctx, nd, k, allowed, env)
        used = h.free_symbols
        rt = sorted(set(runtime_names) & expr.names(ast))
        if rt:
            raise ctx.error(k, nd, f"{text!r} uses the runtime parameter {rt[0]!r}: constraints take "
                            "compile-time parameters only")
        if used & us:
            name = inputs[sorted(int(str(u)[1:]) for u in used & us)[0]]
            what = "a terminal constraint cannot depend on an input" if terminal else (
                "mixed input-state path constraints are not built (they change u*; docs/constraints.md): "
                "bound inputs with u_min/u_max")
            raise ctx.error(k, nd, f"{text!r} depends on input {name!r}: {what}")
        if not used & xs:
            raise ctx.error(k, nd, f"{text!r} depends on no state (a constraint on parameters only is "
                            "always met or never)")
        out.append(h)
        labels.append(k)
    return out, labels


def state_constraints(ctx: _Ctx, top: dict, sec: dict, states, inputs, params: dict, params_sym: dict,
                      runtime_names, algorithm: str, terminal_mode: str = "weight") -> StateConstraints | None:
    """The section's state constraints, or None when it has none (u_min, u_max only)."""
    present = [k for k in STATE_KEYS if k in sec]
    if not present:
        for k in ("penalty", "smoothing", "multipliers", "multiplier_floor", "multiplier_gain", "multiplier_step"):
            if k in sec:
                raise ctx.error(f"constraints.{k}", sec[k][1], f"constraints.{k} prices state constraints: "
                                "give x_min, x_max, path or terminal, or leave it out")
        return None
    first = present[0]
    if algorithm != "newton":
        raise ctx.error(f"constraints.{first}", sec[first][1], "state, path and terminal constraints need "
                        f"algorithm newton; algorithm {algorithm} (Algorithms 1-3) does not take them "
                        "(docs/constraints.md)")
    n = len(states)
    xs = state_symbols(n)
    path, labels = [], []
    lo, hi, nodes = [-math.inf] * n, [math.inf] * n, {}
    for k, sign, vals in (("x_min", -1.0, lo), ("x_max", 1.0, hi)):
        if k not in sec:
            continue
        items = ctx.sequence(sec[k][1], f"constraints.{k}", n, "bounds (one per state; .inf or null for none)")
        for i, nd in enumerate(items):
            v, e = _bound(ctx, nd, f"constraints.{k}[{i}]", params, params_sym, sign)
            if e is not None and e.free_symbols:
                raise ctx.error(f"constraints.{k}[{i}]", nd, "state bounds take compile-time parameters only")
            vals[i] = v
            nodes[(k, i)] = nd
    for i in range(n):
        if not lo[i] < hi[i] or lo[i] == math.inf or hi[i] == -math.inf:
            key = "x_max" if ("x_max", i) in nodes else "x_min"
            raise ctx.error(f"constraints.{key}[{i}]", nodes[(key, i)],
                            f"state {states[i]!r}: x_min = {lo[i]:g} must be below x_max = {hi[i]:g}")
    for i in range(n):
        if math.isfinite(hi[i]):
            path.append(xs[i] - sp.Rational(repr(hi[i])))
            labels.append(f"constraints.x_max[{i}]")
        if math.isfinite(lo[i]):
            path.append(sp.Rational(repr(lo[i])) - xs[i])
            labels.append(f"constraints.x_min[{i}]")
    if "path" in sec:
        h, lab = _expressions(ctx, sec, "path", states, inputs, params, runtime_names, False)
        path += h
        labels += lab
    terminal, tlabels = [], []
    if "terminal" in sec:
        terminal, tlabels = _expressions(ctx, sec, "terminal", states, inputs, params, runtime_names, True)
    if not path and not terminal:
        raise ctx.error(f"constraints.{first}", sec[first][1], "no finite bound and no constraint: "
                        "leave the key out")
    if terminal and terminal_mode == "hard":
        raise ctx.error("constraints.terminal", sec["terminal"][1], "terminal constraints need controller."
                        "terminal: weight (a hard terminal x(T) = r leaves nothing to constrain)")
    rho, beta = PENALTY, SMOOTHING
    if "penalty" in sec:
        rho = float(_positive_float(ctx, sec["penalty"][1], "constraints.penalty", params))
    if "smoothing" in sec:
        beta = float(_positive_float(ctx, sec["smoothing"][1], "constraints.smoothing", params))
    mult, floor = False, MULTIPLIER_FLOOR
    if "multipliers" in sec:
        mult = ctx.scalar(sec["multipliers"][1], "constraints.multipliers")
        if not isinstance(mult, bool):
            raise ctx.error("constraints.multipliers", sec["multipliers"][1],
                            f"multipliers must be true or false, got {mult!r}")
        if mult and not path:
            raise ctx.error("constraints.multipliers", sec["multipliers"][1], "multipliers shift the path "
                            "constraints' penalty: give x_min, x_max or path (terminal ones keep the penalty)")
    got = {}
    for k in ("multiplier_floor", "multiplier_gain", "multiplier_step"):
        if k in sec:
            if not mult:
                raise ctx.error(f"constraints.{k}", sec[k][1], f"{k} needs multipliers: true")
            got[k] = float(_positive_float(ctx, sec[k][1], f"constraints.{k}", params))
    floor = got.get("multiplier_floor", floor)
    return StateConstraints(path=tuple(path), terminal=tuple(terminal), labels=tuple(labels),
                            terminal_labels=tuple(tlabels), penalty=rho, smoothing=beta,
                            multipliers=mult, multiplier_floor=-floor,
                            multiplier_gain=got.get("multiplier_gain", 0.0),
                            multiplier_step=got.get("multiplier_step", MULTIPLIER_STEP))
