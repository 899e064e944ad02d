"""YAML spec -> validated `model.Model`, with file, key path and line in every error.

PyYAML only composes the node tree (no construction, no tags, no aliases); this module
walks the nodes itself so it knows the line of every key and item, rejects duplicate
keys, anchors/aliases (billion-laughs bombs) and unknown keys, and turns every scalar
into an expression through `expr.py` (never Python's eval or SymPy's sympify).

The package: keys.py (the key table and name rules), yamlctx.py (YAML with positions),
expressions.py (names, expressions, definitions, scalars), dynamics.py (weights and
dynamics), sections.py (constraints, controller settings, newton, validation); this
module reads a file and builds the Model.
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path
from typing import Any

import sympy as sp
import yaml

from .. import expr
from ..errors import SpecError
from ..model import ControllerSettings, Model
from .dynamics import _definiteness, _dynamics, _weight
from .expressions import (_check_name, _constant, _definitions, _int_key, _name_list, _require)
from .keys import (C_KEYWORDS, C_MACROS, KEY, KEYS, MAX_DEFINITIONS, MAX_FILE_BYTES, MAX_INLINED_DEPTH,  # noqa: F401
                   MAX_INLINED_NODES, MAX_INPUTS, MAX_ITERATIONS_CAP, MAX_NAME_CHARS, MAX_NMPC_HORIZON,
                   MAX_SAMPLES, MAX_SERIES_ORDER, MAX_SPEC_NAME_CHARS, MAX_STARTS, MAX_STATES, MAX_TAYLOR_ORDER,
                   PY_KEYWORDS, REQUIRED_TOP, SECTION_KEYS, TIME_NAME, TOP_KEYS, Key, _SPEC_NAME)
from .constraints import BOX_KEYS, state_constraints
from .sections import (_constraints, _controller, _newton_limits, _reference_inside, _u_ref, _validation,
                       settings_facts)  # noqa: F401
from .yamlctx import _Ctx, _Loader

# --- the whole spec -----------------------------------------------------------------

def load_spec(path) -> Model:
    """Read and validate a spec file."""
    p = Path(path)
    try:
        size = p.stat().st_size
        if size > MAX_FILE_BYTES:
            raise SpecError(f"spec file is larger than {MAX_FILE_BYTES} bytes", file=str(path))
        data = p.read_bytes()
    except OSError as exc:
        raise SpecError(f"cannot read spec: {exc.strerror}", file=str(path)) from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SpecError(f"spec is not UTF-8 text (byte {exc.start})", file=str(path)) from None
    return load_spec_text(text, str(path), sha256=hashlib.sha256(data).hexdigest())


def load_spec_text(text: str, filename: str = "<spec>", *, sha256: str | None = None) -> Model:
    """Validate spec text; `filename` is used in messages and as Model.source."""
    if sha256 is None:
        sha256 = hashlib.sha256(text.encode("utf-8", "surrogatepass")).hexdigest()
    if len(text) > MAX_FILE_BYTES:
        raise SpecError(f"spec is larger than {MAX_FILE_BYTES} characters", file=filename)
    loader = None
    try:
        try:
            loader = _Loader(text)
            ctx = _Ctx(filename, loader)
            root = loader.get_single_node()
        except SpecError as exc:
            raise SpecError(exc.reason, file=filename, line=exc.line) from None
        except yaml.reader.ReaderError as exc:
            raise SpecError(f"not valid YAML: character {chr(exc.character)!r} is not allowed "
                            "in YAML text", file=filename) from None
        except yaml.MarkedYAMLError as exc:
            line = exc.problem_mark.line + 1 if exc.problem_mark else None
            raise SpecError(f"not valid YAML: {exc.problem or exc}", file=filename,
                            line=line) from None
        except yaml.YAMLError as exc:
            raise SpecError(f"not valid YAML: {exc}", file=filename) from None
        if root is None:
            raise SpecError("spec is empty", file=filename)
        return _build(ctx, root, filename, sha256)
    finally:
        if loader is not None:
            loader.dispose()


def _build(ctx: _Ctx, root, filename: str, sha256: str) -> Model:
    top = ctx.mapping(root, "", TOP_KEYS)
    for k in REQUIRED_TOP:
        if k not in top:
            raise ctx.error(k, root, f"missing required key {k!r}")
    exact = _exact(ctx, top)
    sections = {k: ctx.mapping(top[k][1], k, SECTION_KEYS[k])
                for k in SECTION_KEYS if k in top and k != "dynamics" and not (k == "expansion" and exact)}

    # name and description
    nnode = top["name"][1]
    name = ctx.scalar(nnode, "name")
    if not isinstance(name, str) or not _SPEC_NAME.match(name):
        raise ctx.error("name", nnode, f"name {name!r} must match [a-z][a-z0-9_]* (it prefixes "
                        "every generated C symbol and names the Python module)")
    if len(name) > MAX_SPEC_NAME_CHARS:
        raise ctx.error("name", nnode, f"name is longer than {MAX_SPEC_NAME_CHARS} characters")
    if name in C_KEYWORDS or name in PY_KEYWORDS or name in C_MACROS:
        raise ctx.error("name", nnode, f"name {name!r} is a C or Python keyword")
    if name in getattr(sys, "stdlib_module_names", ()) or name in ("numpy", "casadi", "sympy"):
        raise ctx.error("name", nnode, f"name {name!r} would shadow the Python module "
                        f"{name!r} when the generated {name}.py is imported")
    description = ""
    if "description" in top:
        d = ctx.scalar(top["description"][1], "description")
        if d is not None and not isinstance(d, str):
            raise ctx.error("description", top["description"][1], "description must be text")
        description = d or ""

    states, snodes = _name_list(ctx, top, "states")
    inputs, inodes = _name_list(ctx, top, "inputs")
    n, m = len(states), len(inputs)

    # parameters
    params: dict[str, sp.Expr] = {}
    params_float: dict[str, float] = {}
    params_ast: dict[str, tuple] = {}
    pnodes: dict[str, Any] = {}
    runtime_names: list[str] = []
    if "parameters" in top and not (isinstance(top["parameters"][1], yaml.ScalarNode)
                                    and ctx.scalar(top["parameters"][1], "parameters") is None):
        pmap = ctx.mapping(top["parameters"][1], "parameters", None)
        for pname, (pk, pv) in pmap.items():
            key = f"parameters.{pname}"
            _check_name(ctx, pname, key, pk)
            if pname == TIME_NAME:
                raise ctx.error(key, pk, "parameter name 't' is reserved for the time "
                                "variable of validation.reference")
            runtime = False
            if isinstance(pv, yaml.MappingNode):
                pm = ctx.mapping(pv, key, ("value", "runtime"))
                if "value" not in pm:
                    raise ctx.error(key, pv, f"parameter {pname!r}: a mapping needs 'value' "
                                    "(and optionally 'runtime: true')")
                if "runtime" in pm:
                    runtime = ctx.scalar(pm["runtime"][1], f"{key}.runtime")
                    if not isinstance(runtime, bool):
                        raise ctx.error(f"{key}.runtime", pm["runtime"][1],
                                        f"runtime must be true or false, got {runtime!r}")
                pv = pm["value"][1]
                key = f"{key}.value"
            raw = ctx.scalar(pv, key)
            if isinstance(raw, bool) or raw is None or (
                    not isinstance(raw, (int, float, str))):
                raise ctx.error(key, pv, f"parameter {pname!r} must be a number, got {raw!r}")
            try:
                ast = expr.to_ast(raw)
            except expr.ExprError as exc:
                raise ctx.error(key, pv, f"parameter {pname!r} must be a number: "
                                f"{exc.reason}") from None
            if expr.names(ast):
                raise ctx.error(key, pv, f"parameter {pname!r} must be a number, got {raw!r} "
                                "(parameters cannot refer to names)")
            value, _ = _constant(ctx, pv, key, {})
            params[pname], params_float[pname], params_ast[pname] = value, float(value), ast
            pnodes[pname] = pk
            if runtime:
                runtime_names.append(pname)
    seen: dict[str, str] = {}
    for kind, names_, nodes_ in (("states", states, snodes), ("inputs", inputs, inodes),
                                 ("parameters", list(params), [pnodes[p] for p in params])):
        for i, nm in enumerate(names_):
            key = f"{kind}[{i}]" if kind != "parameters" else f"parameters.{nm}"
            if nm in seen:
                raise ctx.error(key, nodes_[i], f"duplicate name {nm!r}: already used in "
                                f"{seen[nm]}")
            seen[nm] = kind if kind == "parameters" else f"{kind}[{i}]"
    ctx.roles = {**{p: "parameter" for p in params}, **{x: "state" for x in states},
                 **{u: "input" for u in inputs}}
    _definitions(ctx, top, states, inputs, params, seen)

    # Runtime parameters stay symbols p0, p1, ... in F, G, Q, R, Q_f (spec order); every
    # check below is made at their spec values, and every other key sees only those values.
    runtime = tuple((nm, sp.Symbol(f"p{i}", real=True), params_float[nm])
                    for i, nm in enumerate(runtime_names))
    params_sym = dict(params)
    params_sym.update({nm: sym for nm, sym, _ in runtime})
    F, G, dyn_ast, origins = _dynamics(ctx, top, states, inputs, params_sym, params_float)

    # cost
    cost = sections["cost"]
    _require(ctx, top, "cost", cost)
    Q = _weight(ctx, cost["Q"][1], "cost.Q", n, params, "Q")
    _definiteness(ctx, Q, "cost.Q", cost["Q"][1], "Q", strict=False)
    R = _weight(ctx, cost["R"][1], "cost.R", m, params, "R")
    _definiteness(ctx, R, "cost.R", cost["R"][1], "R", strict=True)
    if runtime:
        Q = _weight(ctx, cost["Q"][1], "cost.Q", n, params, "Q", params_sym)
        R = _weight(ctx, cost["R"][1], "cost.R", m, params, "R", params_sym)
    if "Q_f" in cost:
        Q_f = _weight(ctx, cost["Q_f"][1], "cost.Q_f", n, params, "Q_f")
        _definiteness(ctx, Q_f, "cost.Q_f", cost["Q_f"][1], "Q_f", strict=False)
        if runtime:
            Q_f = _weight(ctx, cost["Q_f"][1], "cost.Q_f", n, params, "Q_f", params_sym)
    else:
        Q_f = sp.ImmutableMatrix(sp.eye(n))
    u_ref = _u_ref(ctx, cost, m, params, params_sym if runtime else None)

    # expansion and series
    ex = {} if exact else sections["expansion"]
    if not exact:
        _require(ctx, top, "expansion", ex)
    N = 0 if exact else _int_key(ctx, ex, "expansion.order")
    if exact and runtime:
        raise ctx.error("expansion", top["expansion"][1], "expansion: exact does not take runtime "
                        "parameters yet (make them constants, or use the Taylor expansion)")
    if exact:
        _exact_terms(filename, F, G, origins)
    if "point" in ex:
        pts = ctx.sequence(ex["point"][1], "expansion.point", n, "numbers (one per state)")
        x_bar = tuple(_constant(ctx, nd, f"expansion.point[{i}]", params)[0]
                      for i, nd in enumerate(pts))
    else:
        x_bar = tuple(sp.Integer(0) for _ in range(n))
    se = sections["series"]
    _require(ctx, top, "series", se)
    M = _int_key(ctx, se, "series.order")

    # controller: every key of settings.CONTROLLER_SETTINGS, read by its kind, then every
    # row's rules in one pass (the facts they read are all known here)
    co = sections["controller"]
    _require(ctx, top, "controller", co)
    terminal_keys = "terminal" in sections.get("constraints", {})
    cs = sections.get("constraints", {})
    multipliers = "multipliers" in cs and ctx.scalar(cs["multipliers"][1], "constraints.multipliers") is True
    values = _controller(ctx, top, co, params, M, "constraints" in top, bool(runtime), terminal_keys, multipliers)
    controller = ControllerSettings(**values)

    validation = _validation(ctx, sections.get("validation", {}), n, params, params_ast)
    if exact and validation.reference is not None:
        x_bar = _reference_start(validation.reference, params) or x_bar
    csec = sections.get("constraints", {})
    state_con = (state_constraints(ctx, top, csec, states, inputs, params, params_sym, runtime_names,
                                   values["algorithm"], values["terminal"]) if "constraints" in top else None)
    # a section with state constraints only has no input box (the box path stays off)
    limits = (_constraints(ctx, csec, inputs, params, params_sym)
              if "constraints" in top and (state_con is None or any(k in csec for k in BOX_KEYS)) else None)
    if limits is not None and values["algorithm"] == "newton":
        _newton_limits(ctx, top["constraints"][0], limits, R, u_ref, inputs,
                       {sym: params_float[nm] for nm, sym in params_sym.items() if isinstance(sym, sp.Symbol)})
    if limits is not None:
        _reference_inside(ctx, top["constraints"][0], limits, F, G, validation.reference, inputs,
                          {sym: params_float[nm] for nm, sym in params_sym.items() if isinstance(sym, sp.Symbol)})

    return Model(
        name=name, description=description, source=filename, source_sha256=sha256,
        states=tuple(states), inputs=tuple(inputs),
        parameters=tuple(params_float.items()),
        F=F, G=G, Q=Q, R=R, Q_f=Q_f, taylor_order=N, x_bar=x_bar, series_order=M,
        controller=controller, validation=validation, u_ref=u_ref, dynamics_ast=dyn_ast,
        origins=origins, runtime=runtime, limits=limits, exact=exact, state_constraints=state_con)


def _exact(ctx: _Ctx, top) -> bool:
    """`expansion: exact` (the string in place of the mapping): no Taylor step."""
    if "expansion" not in top or not isinstance(top["expansion"][1], yaml.ScalarNode):
        return False
    node = top["expansion"][1]
    if node.tag != "tag:yaml.org,2002:str" or node.value != "exact":
        raise ctx.error("expansion", node, f"expansion must be a mapping (order, point) or the word "
                        f"exact, not {node.value!r}")
    return True


def _reference_start(reference, params) -> tuple | None:
    """validation.reference at t = 0: where the self-test and validate sample the exact
    model (it has no expansion point; zeros would be outside a model such as the tanks')."""
    env = {k: sp.sympify(v) for k, v in params.items()}
    env["t"] = sp.Integer(0)
    try:
        vals = tuple(expr.to_sympy(a, env) for a in reference)
    except Exception:  # noqa: BLE001 - a reference this cannot evaluate: the zeros stay
        return None
    return vals if all(v.is_real and v.is_finite for v in vals) else None


def _exact_terms(filename: str, F, G, origins) -> None:
    """Every term of the exact model must have a Taylor-mode recurrence (docs/exact.md):
    the first one that has none is a SpecError naming its key."""
    from ..decompose import FUNCTIONS
    where = dict(origins)
    entries = [(("F", i), F[i]) for i in range(F.rows)]
    entries += [(("G", i, j), G[i, j]) for i in range(G.rows) for j in range(G.cols)]
    for entry, e in entries:
        for node in sp.preorder_traversal(e):
            bad = None
            if isinstance(node, sp.Function) and node.func not in FUNCTIONS:
                bad = node
            elif isinstance(node, (sp.Piecewise, sp.Min, sp.Max)) or node.has(sp.zoo, sp.nan, sp.I, sp.oo):
                bad = node
            elif node.is_Pow and not node.exp.is_number and not (node.base.is_number and node.base.is_positive):
                bad = node
            if bad is not None:
                o = where.get(entry)
                raise SpecError(f"expansion: exact: the power-series recurrences cannot take the term "
                                f"{bad} (functions: + - * /, constant powers, sqrt, exp, log, sin, cos, "
                                "tan, sinh, cosh, tanh, asin, acos, atan, atan2, abs; docs/exact.md)",
                                file=filename, key=o.key if o else f"dynamics.{entry[0]}",
                                line=o.line if o else None)
