"""The sections read after the model: constraints, the controller settings (their rules
checked in one pass: settings.violations), newton's cost.u_ref and box checks, validation."""

from __future__ import annotations

import math

import numpy as np
import sympy as sp
import yaml

from .. import expr, settings
from ..model import CONTROLLER_SETTINGS, InputLimits, ValidationSettings, state_symbols
from .expressions import (_ast, _constant, _inline, _int_key, _integer, _positive_float,
                          _parsed, _positive_key, _sympy, _text, _with_definitions)
from .keys import KEY, TIME_NAME
from .yamlctx import _Ctx

_INF_TEXT = {"inf": math.inf, "+inf": math.inf, "-inf": -math.inf}


def _bound(ctx: _Ctx, node, key: str, params: dict, params_sym: dict, sign: float):
    """One entry of u_min (sign -1) or u_max (+1) -> (value at the spec's parameter values,
    expression in the runtime-parameter symbols or None): null, inf/-inf (or YAML .inf)
    for no bound, else a constant expression of parameters (runtime ones included)."""
    raw = ctx.scalar(node, key)
    if raw is None:
        return sign * math.inf, None
    if isinstance(raw, float) and math.isinf(raw):
        return raw, None
    if isinstance(raw, str) and raw.strip().lower() in _INF_TEXT:
        return _INF_TEXT[raw.strip().lower()], None
    value = float(_constant(ctx, node, key, params)[0])
    return value, _sympy(ctx, _ast(ctx, node, key), params_sym, key, node, _text(ctx, node, key))


def _constraints(ctx: _Ctx, sec: dict, inputs: list[str], params: dict, params_sym: dict) -> InputLimits:
    """constraints: {u_min: [...], u_max: [...], anti_windup: true}: a box on the inputs,
    one entry per input (null or +-inf: none); u_min < u_max entry by entry (at the
    spec's values of runtime parameters)."""
    m = len(inputs)
    lo, hi = [-math.inf] * m, [math.inf] * m
    exprs = {"u_min": [None] * m, "u_max": [None] * m}
    nodes = {}
    for k, sign, out in (("u_min", -1.0, lo), ("u_max", 1.0, hi)):
        if k not in sec:
            continue
        items = ctx.sequence(sec[k][1], f"constraints.{k}", m, "bounds (one per input; null for none)")
        for j, nd in enumerate(items):
            out[j], exprs[k][j] = _bound(ctx, nd, f"constraints.{k}[{j}]", params, params_sym, sign)
            nodes[(k, j)] = nd
    for j in range(m):
        if not lo[j] < hi[j] or lo[j] == math.inf or hi[j] == -math.inf:
            key = "u_max" if ("u_max", j) in nodes else "u_min"
            raise ctx.error(f"constraints.{key}[{j}]", nodes[(key, j)],
                            f"input {inputs[j]!r}: u_min = {lo[j]:g} must be below u_max = {hi[j]:g}")
    anti_windup = True
    if "anti_windup" in sec:
        anti_windup = ctx.scalar(sec["anti_windup"][1], "constraints.anti_windup")
        if not isinstance(anti_windup, bool):
            raise ctx.error("constraints.anti_windup", sec["anti_windup"][1],
                            f"anti_windup must be true or false, got {anti_windup!r}")
    return InputLimits(tuple(lo), tuple(hi), anti_windup, tuple(exprs["u_min"]), tuple(exprs["u_max"]))


def _reference_inside(ctx: _Ctx, node, limits: InputLimits, F, G, reference, inputs, runtime: dict) -> None:
    """u_ref inside the box: a constant validation.reference that is an equilibrium of the
    model is held by u = the least-squares solution of G u = -F there; that u must lie in
    the box (a time-varying reference may ask for more than the box: validate reports it)."""
    if reference is None or any(expr.names(a) for a in reference):
        return
    n = len(reference)
    xs = state_symbols(n)
    sub = dict(runtime)
    sub.update({x: float(expr.to_sympy(a, {})) for x, a in zip(xs, reference)})
    try:
        Fv = np.array(F.xreplace(sub).evalf(), dtype=float).reshape(n)
        Gv = np.array(G.xreplace(sub).evalf(), dtype=float).reshape(n, len(inputs))
    except (TypeError, ValueError, ArithmeticError):
        return   # not a real number there (sqrt of a negative level, ...): nothing to hold
    if not (np.all(np.isfinite(Fv)) and np.all(np.isfinite(Gv))):
        return
    u, *_ = np.linalg.lstsq(Gv, -Fv, rcond=None)
    if np.linalg.norm(Gv @ u + Fv) > 1e-9 * (1.0 + np.linalg.norm(Fv)):
        return   # not an equilibrium: no input holds it
    for j, name in enumerate(inputs):
        if not limits.u_min[j] <= u[j] <= limits.u_max[j]:
            raise ctx.error("constraints", node, f"validation.reference is held by {name} = {u[j]:.6g}, "
                            f"outside [{limits.u_min[j]:g}, {limits.u_max[j]:g}] (u_ref must lie inside the box)")


# --- controller: the rows of settings.CONTROLLER_SETTINGS ---------------------------

def _controller(ctx: _Ctx, top: dict, co: dict, params: dict, order: int, limits: bool,
                runtime: bool, terminal: bool = False, multipliers: bool = False) -> dict:
    """The controller values by key: each read by its row's kind, the automatic values the
    loader can choose chosen (settings.resolve), then every row's requires and conflicts
    checked (settings.violations); the first broken rule is the error, at its key's line."""
    values = {}
    for st in CONTROLLER_SETTINGS:
        key = f"controller.{st.key}"
        if st.key not in co:
            if st.default is None:
                raise ctx.error(key, top["controller"][0], f"missing required key '{key}'")
            values[st.key] = st.default
            continue
        node = co[st.key][1]
        if st.kind == "positive":
            values[st.key] = _positive_float(ctx, node, key, params)
        elif st.kind == "int":
            values[st.key] = _integer(ctx, node, key, st.lo, st.hi, st.key)
        else:
            v = ctx.scalar(node, key)
            if isinstance(v, bool) and set(st.choices) == {"on", "off"}:
                v = "on" if v else "off"  # YAML 1.1 reads a bare on/off as a boolean
            if v not in st.choices:
                raise ctx.error(key, node, f"{st.key} must be one of {', '.join(st.choices)}, got {v!r}")
            values[st.key] = v
    facts = settings.resolve(settings_facts(values, order, limits, runtime, terminal, multipliers))
    broken = settings.violations(facts, co)
    if broken:
        key, message = broken[0]
        node = co[key][1] if key in co else top["controller"][0]
        raise ctx.error(f"controller.{key}", node, message)
    return {st.key: facts[st.key] for st in CONTROLLER_SETTINGS}


def settings_facts(values: dict, series_order: int, limits: bool, runtime: bool, terminal: bool = False,
                   multipliers: bool = False) -> dict:
    """What the settings' rules read (settings.Fact): the controller values, the series
    order, and whether the spec has input limits, runtime parameters, terminal constraints
    (multiple shooting's sweep has no relation for them; path constraints it takes)."""
    return dict(values, series_order=series_order, constraints=limits, runtime=runtime,
                terminal_constraints=terminal, multipliers=multipliers)


# --- algorithm newton (docs/newton.md): its own keys, read here only -----------------



def _u_ref(ctx: _Ctx, cost: dict, m: int, params: dict, params_sym: dict | None = None):
    """cost.u_ref: NU constant expressions (of parameters), or None. Checked at the spec's
    values; with runtime parameters (params_sym) the entries stay expressions of their
    symbols (a hover thrust m g / 6 follows set_parameters)."""
    if "u_ref" not in cost:
        return None
    items = ctx.sequence(cost["u_ref"][1], "cost.u_ref", m, "numbers (one per input)")
    values = tuple(_constant(ctx, nd, f"cost.u_ref[{j}]", params)[0] for j, nd in enumerate(items))
    if params_sym is None:
        return values
    out = []
    for j, nd in enumerate(items):
        key = f"cost.u_ref[{j}]"
        text = _text(ctx, nd, key)
        ast = _inline(ctx, _ast(ctx, nd, key), key, nd, text)
        out.append(_sympy(ctx, ast, params_sym, key, nd, text))
    return tuple(out)


def _newton_limits(ctx: _Ctx, node, limits: InputLimits, R, u_ref, inputs, runtime: dict) -> None:
    """newton with a box: R diagonal (the saturated minimiser inside the series is the
    clamp per input; a full R couples the free inputs to the saturated ones, not built)
    and cost.u_ref inside the box (the tracking cost's rest input must be admissible), at
    the spec's values of runtime parameters."""
    m = len(inputs)
    if any(R[i, j] != 0 for i in range(m) for j in range(m) if i != j):
        raise ctx.error("constraints", node, "input limits with algorithm newton need a diagonal cost.R "
                        "(docs/limits.md, newton)")
    for j, name in enumerate(inputs):
        v = 0.0 if u_ref is None else float(sp.sympify(u_ref[j]).xreplace(runtime))
        if not limits.u_min[j] <= v <= limits.u_max[j]:
            raise ctx.error("constraints", node, f"cost.u_ref of {name} = {v:g} is outside "
                            f"[{limits.u_min[j]:g}, {limits.u_max[j]:g}] (u_ref must lie inside the box)")


def _validation(ctx: _Ctx, va: dict, n: int, params: dict, params_ast: dict):
    radius: tuple[float, ...] = (KEY["validation.radius"].default,) * n
    if "radius" in va:
        node = va["radius"][1]
        if isinstance(node, yaml.SequenceNode):
            items = ctx.sequence(node, "validation.radius", n, "numbers (one per state)")
            radius = tuple(_positive_float(ctx, it, f"validation.radius[{i}]", params,
                                           strict=False) for i, it in enumerate(items))
        else:
            radius = (_positive_float(ctx, node, "validation.radius", params,
                                      strict=False),) * n
    samples = _int_key(ctx, va, "validation.samples")
    seed = _int_key(ctx, va, "validation.seed")
    duration = _positive_key(ctx, va, "validation.duration", params)
    reference = None
    if "reference" in va:
        items = ctx.sequence(va["reference"][1], "validation.reference", n,
                             "expressions of t (one per state)")
        refs = []
        allowed = _with_definitions(ctx, {p: "parameter" for p in params})
        allowed[TIME_NAME] = "time"
        env = dict(params)
        env[TIME_NAME] = sp.Symbol(TIME_NAME, real=True)
        for i, nd in enumerate(items):
            key = f"validation.reference[{i}]"
            ast, _, _ = _parsed(ctx, nd, key, allowed, env)
            refs.append(expr.substitute(ast, params_ast))
        reference = tuple(refs)
    tols = []
    if "tolerances" in va:
        tmap = ctx.mapping(va["tolerances"][1], "validation.tolerances",
                           KEY["validation.tolerances"].choices)
        for check, (_, tv) in tmap.items():
            tols.append((check, _positive_float(ctx, tv, f"validation.tolerances.{check}",
                                                params)))
    nmpc_horizon = _int_key(ctx, va, "validation.nmpc_horizon")
    initial_state = None
    if "initial_state" in va:
        items = ctx.sequence(va["initial_state"][1], "validation.initial_state", n,
                             "numbers (one per state)")
        initial_state = tuple(float(_constant(ctx, it, f"validation.initial_state[{i}]", params)[0])
                              for i, it in enumerate(items))
    starts = _int_key(ctx, va, "validation.starts")
    budget = _positive_key(ctx, va, "validation.budget", params)
    return ValidationSettings(radius=radius, samples=samples, seed=seed, duration=duration,
                              reference=reference, tolerances=tuple(tols),
                              nmpc_horizon=nmpc_horizon, initial_state=initial_state,
                              starts=starts, budget=budget)
