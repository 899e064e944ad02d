"""YAML spec -> validated `model.Model`, with file, key path and line in every error.

PyYAML only composes the node tree (no construction, no tags, no aliases); this module
walks the nodes itself so it knows the line of every key and item, rejects duplicate
keys, anchors/aliases (billion-laughs bombs) and unknown keys, and turns every scalar
into an expression through `expr.py` (never Python's eval or SymPy's sympify).
"""

from __future__ import annotations

import hashlib
import keyword
import math
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np
import sympy as sp
import yaml

from . import expr
from .errors import SpecError
from .model import (ALGORITHMS, CONTROLLER_SETTINGS, VALIDATION_CHECKS, ControllerSettings, Model, Origin, ValidationSettings,
                    input_symbols, state_symbols)

MAX_FILE_BYTES = 1_000_000
MAX_STATES = 64
MAX_INPUTS = 64
MAX_TAYLOR_ORDER = 12
MAX_SERIES_ORDER = 40
MAX_ITERATIONS_CAP = 10 ** 9
MAX_NAME_CHARS = 64
MAX_SPEC_NAME_CHARS = 40
MAX_SAMPLES = 100_000
MAX_NMPC_HORIZON = 1000

TOP_KEYS = ("name", "description", "states", "inputs", "parameters", "dynamics", "cost",
            "expansion", "series", "controller", "validation")
SECTION_KEYS = {
    "dynamics": ("F", "G", "f"),
    "cost": ("Q", "R", "Q_f", "u_ref"),
    "expansion": ("order", "point"),
    "series": ("order",),
    "controller": tuple(s.key for s in CONTROLLER_SETTINGS),
    "validation": ("radius", "samples", "seed", "duration", "reference", "tolerances",
                   "nmpc_horizon"),
}
REQUIRED_TOP = ("name", "states", "inputs", "dynamics", "cost", "expansion", "series",
                "controller")

C_KEYWORDS = frozenset("""
auto break case char const continue default do double else enum extern float for goto if
inline int long register restrict return short signed sizeof static struct switch typedef
union unsigned void volatile while _Bool _Complex _Imaginary _Alignas _Alignof _Atomic
_Generic _Noreturn _Static_assert _Thread_local
""".split())
C_MACROS = frozenset("""
NULL EOF errno assert bool true false offsetof INFINITY NAN HUGE_VAL stdin stdout stderr
M_PI FLT_MAX DBL_MAX DBL_EPSILON EXIT_SUCCESS EXIT_FAILURE
""".split())
PY_KEYWORDS = frozenset(keyword.kwlist) | frozenset(getattr(keyword, "softkwlist", ()))
TIME_NAME = "t"   # the time variable of validation.reference (reserved for parameters only)

_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
_SPEC_NAME = re.compile(r"[a-z][a-z0-9_]*\Z")


# --- YAML with positions ------------------------------------------------------------

class _Loader(yaml.SafeLoader):
    """Composes nodes only; refuses aliases and anchors before any expansion happens."""

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            ev = self.peek_event()
            raise SpecError("YAML aliases (*name) are not allowed in a spec",
                            line=ev.start_mark.line + 1)
        ev = self.peek_event()
        if getattr(ev, "anchor", None) is not None:
            raise SpecError("YAML anchors (&name) are not allowed in a spec",
                            line=ev.start_mark.line + 1)
        return super().compose_node(parent, index)


_SAFE_TAGS = {
    "tag:yaml.org,2002:str", "tag:yaml.org,2002:int", "tag:yaml.org,2002:float",
    "tag:yaml.org,2002:bool", "tag:yaml.org,2002:null",
}


class _Ctx:
    """The file being read; formats errors."""

    def __init__(self, filename: str, loader: _Loader):
        self.filename = filename
        self.loader = loader

    def error(self, key: str | None, node_or_line, message: str) -> SpecError:
        line = node_or_line
        if isinstance(node_or_line, yaml.Node):
            line = node_or_line.start_mark.line + 1
        return SpecError(message, file=self.filename, key=key or None, line=line)

    def check_tag(self, node, key: str) -> None:
        """Explicit tags (!!python/..., !!set, ...) on lists and mappings are refused."""
        default = {yaml.MappingNode: "tag:yaml.org,2002:map",
                   yaml.SequenceNode: "tag:yaml.org,2002:seq"}.get(type(node))
        if default is not None and node.tag != default:
            raise self.error(key, node, f"YAML tag {node.tag!r} is not allowed in a spec")

    def scalar(self, node, key: str) -> Any:
        """A YAML scalar as str, int, float, bool or None."""
        self.check_tag(node, key)
        if not isinstance(node, yaml.ScalarNode):
            kind = "a list" if isinstance(node, yaml.SequenceNode) else "a mapping"
            raise self.error(key, node, f"expected a single value, got {kind}")
        if node.tag not in _SAFE_TAGS:
            if node.tag.startswith("tag:yaml.org,2002:") and not node.tag.startswith(
                    "tag:yaml.org,2002:python"):
                kind = node.tag.rsplit(":", 1)[-1]
                raise self.error(key, node, f"a YAML {kind} value is not allowed here; "
                                 "quote it to make it a string")
            raise self.error(key, node, f"YAML tag {node.tag!r} is not allowed in a spec")
        try:
            return self.loader.construct_object(node, deep=True)
        except (ValueError, yaml.YAMLError) as exc:
            raise self.error(key, node, f"cannot read this value ({exc})") from None

    def mapping(self, node, key: str, allowed: tuple[str, ...] | None) -> dict:
        """{name: (key_node, value_node)}; duplicate and unknown keys are errors."""
        self.check_tag(node, key)
        if not isinstance(node, yaml.MappingNode):
            raise self.error(key, node, "expected a mapping (key: value lines)")
        out: dict[str, tuple] = {}
        for knode, vnode in node.value:
            kpath = f"{key}." if key else ""
            if not isinstance(knode, yaml.ScalarNode) or knode.tag != "tag:yaml.org,2002:str":
                raise self.error(key, knode, "mapping keys must be plain names")
            name = knode.value
            if name in out:
                first = out[name][0].start_mark.line + 1
                raise self.error(kpath + name, knode,
                                 f"duplicate key {name!r} (first given at line {first})")
            if allowed is not None and name not in allowed:
                where = f"section '{key}'" if key else "the top level"
                raise self.error(kpath + name, knode,
                                 f"unknown key {name!r} in {where}; known keys: "
                                 + ", ".join(allowed))
            out[name] = (knode, vnode)
        return out

    def sequence(self, node, key: str, length: int | None = None, what: str = "items"):
        self.check_tag(node, key)
        if not isinstance(node, yaml.SequenceNode):
            want = f"a list of {length} {what}" if length is not None else f"a list of {what}"
            raise self.error(key, node, f"expected {want}")
        if length is not None and len(node.value) != length:
            raise self.error(key, node, f"expected a list of {length} {what}, "
                             f"got {len(node.value)}")
        return node.value


# --- names --------------------------------------------------------------------------

def _check_name(ctx: _Ctx, name: Any, key: str, node) -> str:
    if not isinstance(name, str):
        hint = ""
        if isinstance(name, bool):
            hint = " (YAML reads yes/no/on/off/true/false as booleans: quote it)"
        elif name is None:
            hint = " (YAML reads null/Null/NULL/~ as nothing: quote it)"
        raise ctx.error(key, node, f"expected a name, got {name!r}{hint}")
    if not name.isascii():
        raise ctx.error(key, node, f"name {name!r} is not ASCII; names must match "
                        "[A-Za-z_][A-Za-z0-9_]*")
    if not _IDENT.match(name):
        raise ctx.error(key, node, f"name {name!r} is not an identifier; names must match "
                        "[A-Za-z_][A-Za-z0-9_]*")
    if len(name) > MAX_NAME_CHARS:
        raise ctx.error(key, node, f"name {name!r} is longer than {MAX_NAME_CHARS} characters")
    if name in C_KEYWORDS or name in C_MACROS:
        raise ctx.error(key, node, f"name {name!r} is a C keyword or standard macro; "
                        "choose another name")
    if name in PY_KEYWORDS:
        raise ctx.error(key, node, f"name {name!r} is a Python keyword; choose another name")
    if name in expr.RESERVED:
        raise ctx.error(key, node, f"name {name!r} shadows the expression grammar "
                        f"(reserved: {', '.join(sorted(expr.RESERVED))})")
    return name


def _name_list(ctx: _Ctx, top: dict, section: str, cap: int) -> tuple[list[str], list]:
    knode, vnode = top[section]
    items = ctx.sequence(vnode, section, what="names")
    if not items:
        raise ctx.error(section, vnode, f"{section} needs at least 1 name")
    if len(items) > cap:
        raise ctx.error(section, vnode, f"at most {cap} {section} are supported, "
                        f"got {len(items)}")
    return [_check_name(ctx, ctx.scalar(n, f"{section}[{i}]"), f"{section}[{i}]", n)
            for i, n in enumerate(items)], items


# --- expressions --------------------------------------------------------------------

def _ast(ctx: _Ctx, node, key: str) -> tuple:
    value = ctx.scalar(node, key)
    if value is None or isinstance(value, bool):
        raise ctx.error(key, node, f"expected a number or an expression, got {value!r}")
    try:
        return expr.to_ast(value)
    except expr.ExprError as exc:
        raise ctx.error(key, node, f"{exc.reason}; in {_short(value)}") from None


def _check_names(ctx: _Ctx, ast, key: str, node, allowed: dict[str, str], text) -> None:
    """allowed: name -> role, e.g. {'q0': 'state'}; unknown names list what is allowed."""
    for name in sorted(expr.names(ast)):
        if name not in allowed:
            listed = ", ".join(sorted(allowed)) or "(none)"
            raise ctx.error(key, node, f"unknown name {name!r} in {_short(text)}; allowed here: "
                            f"{listed} (plus pi and the functions "
                            f"{' '.join(expr.FUNCTIONS)})")


def _sympy(ctx: _Ctx, ast, env: dict, key: str, node, text) -> sp.Expr:
    try:
        value = expr.to_sympy(ast, env)
    except expr.ExprError as exc:
        raise ctx.error(key, node, f"{exc.reason}; in {_short(text)}") from None
    if value.has(sp.zoo, sp.oo, -sp.oo, sp.nan):
        raise ctx.error(key, node, f"{_short(text)} is not finite (division by zero or log(0)?)")
    if value.has(sp.I):
        raise ctx.error(key, node, f"{_short(text)} is not real")
    return value


def _short(text) -> str:
    """The offending text, quoted, cut to a readable length."""
    r = repr(text)
    return r if len(r) <= 80 else r[:60] + " ... " + r[-15:]


def _text(ctx: _Ctx, node, key: str):
    return ctx.scalar(node, key)


def _constant(ctx: _Ctx, node, key: str, params: dict, params_ast: dict | None = None):
    """A number or constant expression (of parameters and pi) -> (exact value, ast)."""
    ast = _ast(ctx, node, key)
    text = _text(ctx, node, key)
    _check_names(ctx, ast, key, node, {p: "parameter" for p in params}, text)
    value = _sympy(ctx, ast, params, key, node, text)
    try:
        num = complex(sp.N(value, 30))
    except (TypeError, ValueError):
        raise ctx.error(key, node, f"{_short(text)} is not a number") from None
    if num.imag != 0 or not math.isfinite(num.real):
        raise ctx.error(key, node, f"{_short(text)} is not a finite real number")
    return value, ast


def _positive_float(ctx, node, key, params, *, strict=True) -> float:
    value, _ = _constant(ctx, node, key, params)
    v = float(value)
    if not (v > 0 if strict else v >= 0):
        raise ctx.error(key, node, f"expected a number {'>' if strict else '>='} 0, "
                        f"got {_text(ctx, node, key)!r}")
    return v


def _integer(ctx, node, key, lo: int, hi: int, what: str) -> int:
    value = ctx.scalar(node, key)
    if isinstance(value, bool) or not isinstance(value, int):
        raise ctx.error(key, node, f"{what} must be an integer between {lo} and {hi}, "
                        f"got {value!r}")
    if not lo <= value <= hi:
        raise ctx.error(key, node, f"{what} must be between {lo} and {hi}, got {value}")
    return value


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
        _check_names(ctx, ast, key, node, roles, text)
        return ast, _sympy(ctx, ast, env_, key, node, text)

    common = {"parameters": dict(params_float), "states": list(states),
              "inputs": list(inputs)}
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
    sections = {k: ctx.mapping(top[k][1], k, SECTION_KEYS[k])
                for k in SECTION_KEYS if k in top and k != "dynamics"}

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

    states, snodes = _name_list(ctx, top, "states", MAX_STATES)
    inputs, inodes = _name_list(ctx, top, "inputs", MAX_INPUTS)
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

    # Runtime parameters stay symbols p0, p1, ... in F, G, Q, R, Q_f (spec order); every
    # check below is made at their spec values, and every other key sees only those values.
    runtime = tuple((nm, sp.Symbol(f"p{i}", real=True), params_float[nm])
                    for i, nm in enumerate(runtime_names))
    params_sym = dict(params)
    params_sym.update({nm: sym for nm, sym, _ in runtime})
    F, G, dyn_ast, origins = _dynamics(ctx, top, states, inputs, params_sym, params_float)

    # cost
    cost = sections["cost"]
    for k in ("Q", "R"):
        if k not in cost:
            raise ctx.error(f"cost.{k}", top["cost"][0], f"missing required key 'cost.{k}'")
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
    u_ref = _u_ref(ctx, cost, m, params)

    # expansion and series
    ex = sections["expansion"]
    if "order" not in ex:
        raise ctx.error("expansion.order", top["expansion"][0],
                        "missing required key 'expansion.order' (N, the Taylor order)")
    N = _integer(ctx, ex["order"][1], "expansion.order", 1, MAX_TAYLOR_ORDER,
                 "expansion.order (N)")
    if "point" in ex:
        pts = ctx.sequence(ex["point"][1], "expansion.point", n, "numbers (one per state)")
        x_bar = tuple(_constant(ctx, nd, f"expansion.point[{i}]", params)[0]
                      for i, nd in enumerate(pts))
    else:
        x_bar = tuple(sp.Integer(0) for _ in range(n))
    se = sections["series"]
    if "order" not in se:
        raise ctx.error("series.order", top["series"][0],
                        "missing required key 'series.order' (M, the power-series terms)")
    M = _integer(ctx, se["order"][1], "series.order", 1, MAX_SERIES_ORDER, "series.order (M)")

    # controller: every key of model.CONTROLLER_SETTINGS, read by its kind
    co = sections["controller"]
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
            if v not in st.choices:
                raise ctx.error(key, node, f"{st.key} must be one of {', '.join(st.choices)}, got {v!r}")
            values[st.key] = v
    _newton_checks(ctx, co, values)
    controller = ControllerSettings(**values)

    validation = _validation(ctx, sections.get("validation", {}), n, params, params_ast)

    return Model(
        name=name, description=description, source=filename, source_sha256=sha256,
        states=tuple(states), inputs=tuple(inputs),
        parameters=tuple(params_float.items()),
        F=F, G=G, Q=Q, R=R, Q_f=Q_f, taylor_order=N, x_bar=x_bar, series_order=M,
        controller=controller, validation=validation, u_ref=u_ref, dynamics_ast=dyn_ast,
        origins=origins, runtime=runtime)


# --- algorithm newton (docs/newton.md): its own keys, read here only -----------------



def _u_ref(ctx: _Ctx, cost: dict, m: int, params: dict):
    """cost.u_ref: NU constant expressions (of parameters), or None."""
    if "u_ref" not in cost:
        return None
    items = ctx.sequence(cost["u_ref"][1], "cost.u_ref", m, "numbers (one per input)")
    return tuple(_constant(ctx, nd, f"cost.u_ref[{j}]", params)[0] for j, nd in enumerate(items))


def _newton_checks(ctx: _Ctx, co: dict, values: dict) -> None:
    """horizon >= sample_time (0, the default: 10 sample times, resolved here) and
    sub-intervals no shorter than a sample (the held input is the mean over the first)."""
    ts = values["sample_time"]
    if values["horizon"] == 0.0:
        values["horizon"] = 10.0 * ts
    elif values["horizon"] < ts * (1 - 1e-12):
        raise ctx.error("controller.horizon", co["horizon"][1],
                        f"horizon must be >= sample_time ({ts}), got {values['horizon']}")
    k = values["intervals"]
    if k and values["horizon"] / k < ts * (1 - 1e-12):
        raise ctx.error("controller.intervals", co["intervals"][1],
                        "intervals must leave sub-intervals >= sample_time (horizon / intervals "
                        ">= sample_time: the held input is the mean over the first one)")


def _validation(ctx: _Ctx, va: dict, n: int, params: dict, params_ast: dict):
    radius: tuple[float, ...] = (0.1,) * n
    if "radius" in va:
        node = va["radius"][1]
        if isinstance(node, yaml.SequenceNode):
            items = ctx.sequence(node, "validation.radius", n, "numbers (one per state)")
            radius = tuple(_positive_float(ctx, it, f"validation.radius[{i}]", params,
                                           strict=False) for i, it in enumerate(items))
        else:
            radius = (_positive_float(ctx, node, "validation.radius", params,
                                      strict=False),) * n
    samples = (_integer(ctx, va["samples"][1], "validation.samples", 1, MAX_SAMPLES,
                        "validation.samples") if "samples" in va else 6)
    seed = (_integer(ctx, va["seed"][1], "validation.seed", 0, 2 ** 32 - 1,
                     "validation.seed") if "seed" in va else 0)
    duration = (_positive_float(ctx, va["duration"][1], "validation.duration", params)
                if "duration" in va else 1.0)
    reference = None
    if "reference" in va:
        items = ctx.sequence(va["reference"][1], "validation.reference", n,
                             "expressions of t (one per state)")
        refs = []
        allowed = {p: "parameter" for p in params}
        allowed[TIME_NAME] = "time"
        env = dict(params)
        env[TIME_NAME] = sp.Symbol(TIME_NAME, real=True)
        for i, nd in enumerate(items):
            key = f"validation.reference[{i}]"
            ast = _ast(ctx, nd, key)
            text = _text(ctx, nd, key)
            _check_names(ctx, ast, key, nd, allowed, text)
            _sympy(ctx, ast, env, key, nd, text)
            refs.append(expr.substitute(ast, params_ast))
        reference = tuple(refs)
    tols = []
    if "tolerances" in va:
        tmap = ctx.mapping(va["tolerances"][1], "validation.tolerances", VALIDATION_CHECKS)
        for check, (_, tv) in tmap.items():
            tols.append((check, _positive_float(ctx, tv, f"validation.tolerances.{check}",
                                                params)))
    nmpc_horizon = (_integer(ctx, va["nmpc_horizon"][1], "validation.nmpc_horizon", 1,
                             MAX_NMPC_HORIZON, "validation.nmpc_horizon (NMPC baseline steps)")
                    if "nmpc_horizon" in va else None)
    return ValidationSettings(radius=radius, samples=samples, seed=seed, duration=duration,
                              reference=reference, tolerances=tuple(tols),
                              nmpc_horizon=nmpc_horizon)
