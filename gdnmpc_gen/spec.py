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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import sympy as sp
import yaml

from . import expr, settings
from .errors import SpecError
from .model import (CONTROLLER_SETTINGS, VALIDATION_CHECKS, ControllerSettings, InputLimits, Model,
                    Origin, ValidationSettings, input_symbols, state_symbols)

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
MAX_STARTS = 100
MAX_DEFINITIONS = 200
MAX_INLINED_NODES = 4 * expr.MAX_NODES   # an expression after definitions are inlined
MAX_INLINED_DEPTH = 2 * expr.MAX_DEPTH

# --- the key table: what the loader accepts, and what `gdnmpc-gen schema` emits ------
#
# Every key of a spec, its kind, whether it is required, its default and its range live
# here once. The loader reads the known/required keys, integer ranges, defaults and
# choices from this table (`KEY[...]`), and `schema.py` generates the JSON Schema from the
# same rows, so the two cannot drift. Kinds (their JSON Schema is in schema.py):
#   spec_name    [a-z][a-z0-9_]*, at most MAX_SPEC_NAME_CHARS, not a keyword
#   text         free text
#   names        list of lo..hi unique names (the name rules of _check_name)
#   constants    mapping name -> number or constant expression (parameters)
#   expressions  mapping name -> expression, in order (definitions)
#   section      mapping of the keys below it
#   expr_list    list of expressions
#   expr_rows    list of rows (lists) of expressions
#   weight       list of constants (diagonal) or list of rows of constants
#   const_list   list of constants
#   integer      YAML integer lo..hi
#   positive     constant > 0
#   nonnegative_or_list  constant >= 0, or a list of them
#   choice       one of `choices`
#   tolerances   mapping check name (one of `choices`) -> positive constant
#   bound_list   list of constants, null or +-inf (an input box side)
#   boolean      YAML true or false

@dataclass(frozen=True)
class Key:
    path: str                 # dotted key path, e.g. "controller.sample_time"
    kind: str
    doc: str
    required: bool = False
    default: Any = None       # the value the loader uses when the key is absent
    lo: Any = None            # integer range, or item count of `names`
    hi: Any = None
    choices: tuple = ()
    label: str = ""           # how messages name the value, e.g. "expansion.order (N)"
    hint: str = ""            # appended to the missing-required-key message

    @property
    def section(self) -> str:
        return self.path.rpartition(".")[0]

    @property
    def name(self) -> str:
        return self.path.rpartition(".")[2]


#: the kinds of model.CONTROLLER_SETTINGS (one table for the controller section, read by
#: the loader, the IR and the schema alike) in this table's words
_SETTING_KIND = {"positive": "positive", "int": "integer", "choice": "choice"}

KEYS: tuple[Key, ...] = (
    Key("name", "spec_name", "prefixes every generated C symbol and names the Python module",
        required=True),
    Key("description", "text", "free text, copied into the generated headers", default=""),
    Key("states", "names", "state names; n = len(states)", required=True, lo=1, hi=MAX_STATES),
    Key("inputs", "names", "input names; m = len(inputs)", required=True, lo=1, hi=MAX_INPUTS),
    Key("parameters", "constants", "name: number (or constant expression), substituted "
        "exactly into every expression", default={}),
    Key("definitions", "expressions", "name: expression of states, inputs, parameters and "
        "earlier definitions, evaluated in order and inlined wherever the name is used "
        "(dynamics, and constants and validation.reference when it uses parameters only)",
        default={}, hi=MAX_DEFINITIONS),
    Key("dynamics", "section", "xdot = F(x) + G(x) u: either f, or F and G", required=True),
    Key("dynamics.F", "expr_list", "n expressions of states and parameters"),
    Key("dynamics.G", "expr_rows", "n rows of m expressions of states and parameters"),
    Key("dynamics.f", "expr_list", "n expressions of states, inputs and parameters, affine "
        "in the inputs; split by the tool into F + G u"),
    Key("cost", "section", "weights of the quadratic cost", required=True),
    Key("cost.Q", "weight", "n numbers (diagonal) or n rows of n; symmetric PSD",
        required=True),
    Key("cost.R", "weight", "m numbers (diagonal) or m rows of m; symmetric positive "
        "definite", required=True),
    Key("cost.Q_f", "weight", "final-state weight, n numbers or n rows of n; symmetric PSD; "
        "default identity"),
    Key("cost.u_ref", "const_list", "algorithm newton: the input R penalises u about, m "
        "numbers or expressions of parameters (e.g. a hover thrust); default zeros"),
    Key("expansion", "section", "the Taylor expansion of F and G", required=True),
    Key("expansion.order", "integer", "N, total Taylor degree of F and G", required=True,
        lo=1, hi=MAX_TAYLOR_ORDER, label="expansion.order (N)", hint=" (N, the Taylor order)"),
    Key("expansion.point", "const_list", "x-bar, n numbers; default zeros"),
    Key("series", "section", "the power series of the PMP flow", required=True),
    Key("series.order", "integer", "M, power-series terms", required=True, lo=1,
        hi=MAX_SERIES_ORDER, label="series.order (M)", hint=" (M, the power-series terms)"),
    Key("controller", "section", "settings of the generated controller", required=True),
    *(Key(f"controller.{st.key}", _SETTING_KIND[st.kind], settings.describe(st), required=st.default is None,
          default=st.default, lo=st.lo if st.kind == "int" else None,
          hi=st.hi if st.kind == "int" else None, choices=st.choices, label=st.key)
      for st in CONTROLLER_SETTINGS),
    Key("validation", "section", "how `gdnmpc-gen validate` checks the generated code",
        default={}),
    Key("validation.radius", "nonnegative_or_list", "half-width of the box of initial "
        "states around x-bar: one number for all states or n numbers", default=0.1),
    Key("validation.samples", "integer", "number of sample points", default=6, lo=1,
        hi=MAX_SAMPLES, label="validation.samples"),
    Key("validation.seed", "integer", "seed of the sampler", default=0, lo=0, hi=2 ** 32 - 1,
        label="validation.seed"),
    Key("validation.duration", "positive", "closed-loop horizon in seconds", default=1.0),
    Key("validation.reference", "expr_list", "x_ref(t): n expressions of t and parameters"),
    Key("validation.tolerances", "tolerances", "check name -> positive bound",
        default={}, choices=VALIDATION_CHECKS),
    Key("validation.nmpc_horizon", "integer", "steps of the NMPC baseline; default "
        "max(20, 0.1 duration / Ts) capped at 60", lo=1, hi=MAX_NMPC_HORIZON,
        label="validation.nmpc_horizon (NMPC baseline steps)"),
    Key("validation.initial_state", "const_list", "an extra closed-loop start, n numbers"),
    Key("validation.starts", "integer", "seeded closed-loop starts off the reference, "
        "x_ref(0) + s radius with |s_i| in [0.5, 1], after initial_state when given", default=2,
        lo=1, hi=MAX_STARTS, label="validation.starts (closed-loop runs from off-reference states)"),
    Key("validation.budget", "positive", "seconds the whole validate run may take, compile "
        "included; the checks share what is left and one that runs short reports it", default=120.0),
    Key("constraints", "section", "input limits: a box u_min <= u <= u_max (docs/limits.md)",
        default={}),
    Key("constraints.u_min", "bound_list", "lower bounds, one per input: a number or an "
        "expression of parameters (runtime ones included); null or -inf for none"),
    Key("constraints.u_max", "bound_list", "upper bounds, one per input: a number or an "
        "expression of parameters (runtime ones included); null or inf for none"),
    Key("constraints.anti_windup", "boolean", "conditional integration of lam along saturated "
        "inputs", default=True),
)
KEY: dict[str, Key] = {k.path: k for k in KEYS}

TOP_KEYS = tuple(k.path for k in KEYS if not k.section)
SECTION_KEYS = {s: tuple(k.name for k in KEYS if k.section == s)
                for s in TOP_KEYS if KEY[s].kind == "section"}
REQUIRED_TOP = tuple(k.path for k in KEYS if not k.section and k.required)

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
        # definitions: name -> AST with earlier definitions inlined (only states, inputs
        # and parameters left); roles: name -> 'state' | 'input' | 'parameter'
        self.definitions: dict[str, tuple] = {}
        self.roles: dict[str, str] = {}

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
        self._split_call(node, key)
        if length is not None and len(node.value) != length:
            raise self.error(key, node, f"expected a list of {length} {what}, "
                             f"got {len(node.value)}")
        return node.value


    def _split_call(self, node, key: str) -> None:
        """YAML splits a flow list at every comma, so an unquoted atan2(y, x) inside
        [...] arrives as 'atan2(y' and 'x)': say so (and how to fix it) instead of a
        wrong count or a parse error of half an expression."""
        if not node.flow_style:
            return
        items = node.value
        for i, it in enumerate(items):
            if not (isinstance(it, yaml.ScalarNode) and it.style is None and isinstance(it.value, str)):
                continue
            depth = it.value.count("(") - it.value.count(")")
            if depth > 0:
                j = i + 1
                while j < len(items) and depth > 0 and isinstance(items[j], yaml.ScalarNode):
                    depth += items[j].value.count("(") - items[j].value.count(")")
                    j += 1
                parts = [str(x.value) for x in items[i:j]]
                whole = ", ".join(parts)
                raise self.error(key, it, f"YAML split the unquoted expression {whole!r} at its "
                                 f"comma{'s' if len(parts) > 2 else ''} (a flow list [...] separates "
                                 f"items at every comma, so it read {parts!r}); quote it: "
                                 f'"{whole}", or write the list as a block list (one "- item" per line)')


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


def _name_list(ctx: _Ctx, top: dict, section: str) -> tuple[list[str], list]:
    cap_lo, cap = KEY[section].lo, KEY[section].hi
    knode, vnode = top[section]
    items = ctx.sequence(vnode, section, what="names")
    if len(items) < cap_lo:
        raise ctx.error(section, vnode, f"{section} needs at least {cap_lo} name")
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
        if name not in allowed and name in ctx.definitions:
            dep = next((d for d in sorted(expr.names(ctx.definitions[name]))
                        if allowed.get(d) != ctx.roles.get(d)), "?")
            listed = ", ".join(sorted(allowed)) or "(none)"
            role = ctx.roles.get(dep, "name")
            raise ctx.error(key, node, f"definition {name!r} depends on {role} {dep!r}, which "
                            f"cannot appear here (in {_short(text)}); allowed here: {listed}")
        if name not in allowed:
            listed = ", ".join(sorted(allowed)) or "(none)"
            raise ctx.error(key, node, f"unknown name {name!r} in {_short(text)}; allowed here: "
                            f"{listed} (plus pi and the functions "
                            f"{' '.join(expr.FUNCTIONS)})")


def _with_definitions(ctx: _Ctx, allowed: dict[str, str]) -> dict[str, str]:
    """`allowed` plus every definition that depends on allowed names only."""
    out = dict(allowed)
    for name, ast in ctx.definitions.items():
        if name not in out and all(allowed.get(d) == ctx.roles.get(d) for d in expr.names(ast)):
            out[name] = "definition"
    return out


def _inline(ctx: _Ctx, ast, key: str, node, text):
    """`ast` with every definition replaced by its (already inlined) AST; the result is
    bounded in nodes and depth, counted with multiplicity, so chains of definitions cannot
    blow up the later stages."""
    if not ctx.definitions or not (expr.names(ast) & ctx.definitions.keys()):
        return ast
    out = expr.substitute(ast, ctx.definitions)
    size, depth = _tree_size(out)
    if size > MAX_INLINED_NODES:
        raise ctx.error(key, node, f"expression has more than {MAX_INLINED_NODES} nodes once "
                        f"its definitions are inlined; in {_short(text)}")
    if depth > MAX_INLINED_DEPTH:
        raise ctx.error(key, node, f"expression is nested deeper than {MAX_INLINED_DEPTH} "
                        f"levels once its definitions are inlined; in {_short(text)}")
    return out


def _tree_size(ast) -> tuple[int, int]:
    """(nodes, depth) of an AST whose subtrees may be shared, without recursion."""
    memo: dict[int, tuple[int, int]] = {}
    stack = [(ast, False)]
    while stack:
        node, ready = stack.pop()
        if id(node) in memo:
            continue
        kind = node[0]
        kids = () if kind in ("num", "name", "pi") else (node[2] if kind == "call" else node[1:])
        if not ready and kids:
            stack.append((node, True))
            stack.extend((k, False) for k in kids if id(k) not in memo)
            continue
        sizes = [memo[id(k)] for k in kids]
        memo[id(node)] = (1 + sum(a for a, _ in sizes), 1 + max((b for _, b in sizes), default=0))
    return memo[id(ast)]


def _definitions(ctx: _Ctx, top: dict, states, inputs, params: dict, seen: dict) -> None:
    """Parse `definitions:` in order into ctx.definitions (ASTs with earlier definitions
    inlined). A definition may use states, inputs, parameters and earlier definitions;
    where it may be used follows from what it depends on (see _with_definitions)."""
    if "definitions" not in top:
        return
    dnode = top["definitions"][1]
    if isinstance(dnode, yaml.ScalarNode) and ctx.scalar(dnode, "definitions") is None:
        return
    dmap = ctx.mapping(dnode, "definitions", None)
    cap = KEY["definitions"].hi
    if len(dmap) > cap:
        raise ctx.error("definitions", top["definitions"][0],
                        f"at most {cap} definitions are supported, got {len(dmap)}")
    xs, us = state_symbols(len(states)), input_symbols(len(inputs))
    env = dict(params)
    env.update(zip(states, xs))
    env.update(zip(inputs, us))
    later = set(dmap)
    for dname, (dk, dv) in dmap.items():
        key = f"definitions.{dname}"
        _check_name(ctx, dname, key, dk)
        if dname == TIME_NAME:
            raise ctx.error(key, dk, "definition name 't' is reserved for the time variable "
                            "of validation.reference")
        if dname in seen:
            raise ctx.error(key, dk, f"duplicate name {dname!r}: already used in {seen[dname]}")
        later.discard(dname)
        ast = _ast(ctx, dv, key)
        text = _text(ctx, dv, key)
        used = expr.names(ast)
        if dname in used:
            raise ctx.error(key, dv, f"definition {dname!r} refers to itself in {_short(text)}")
        ahead = sorted(used & later)
        if ahead:
            raise ctx.error(key, dv, f"definition {dname!r} uses {ahead[0]!r}, which is defined "
                            f"after it (definitions are evaluated in order: move "
                            f"{ahead[0]!r} above {dname!r})")
        allowed = {p: "parameter" for p in params}
        allowed.update({x: "state" for x in states})
        allowed.update({u: "input" for u in inputs})
        allowed.update({d: "definition" for d in ctx.definitions})
        _check_names(ctx, ast, key, dv, allowed, text)
        inlined = _inline(ctx, ast, key, dv, text)
        _sympy(ctx, inlined, env, key, dv, text)
        ctx.definitions[dname] = inlined
        seen[dname] = key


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
    _check_names(ctx, ast, key, node, _with_definitions(ctx, {p: "parameter" for p in params}),
                 text)
    ast = _inline(ctx, ast, key, node, text)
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


def _require(ctx: _Ctx, top: dict, section: str, sec: dict) -> None:
    """The table's required keys of `section` are present."""
    for k in KEYS:
        if k.section == section and k.required and k.name not in sec:
            raise ctx.error(k.path, top[section][0], f"missing required key {k.path!r}{k.hint}")


def _int_key(ctx: _Ctx, sec: dict, path: str) -> int | None:
    """An integer key with the table's range and default."""
    k = KEY[path]
    if k.name not in sec:
        return k.default
    return _integer(ctx, sec[k.name][1], path, k.lo, k.hi, k.label or path)


def _positive_key(ctx: _Ctx, sec: dict, path: str, params: dict) -> float:
    """A constant > 0 with the table's default."""
    k = KEY[path]
    if k.name not in sec:
        return k.default
    return _positive_float(ctx, sec[k.name][1], path, params)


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
    ex = sections["expansion"]
    _require(ctx, top, "expansion", ex)
    N = _int_key(ctx, ex, "expansion.order")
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
    values = _controller(ctx, top, co, params, M, "constraints" in top, bool(runtime))
    controller = ControllerSettings(**values)

    validation = _validation(ctx, sections.get("validation", {}), n, params, params_ast)
    limits = (_constraints(ctx, sections["constraints"], inputs, params, params_sym)
              if "constraints" in top else None)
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
        origins=origins, runtime=runtime, limits=limits)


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
                runtime: bool) -> dict:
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
            if v not in st.choices:
                raise ctx.error(key, node, f"{st.key} must be one of {', '.join(st.choices)}, got {v!r}")
            values[st.key] = v
    facts = settings.resolve(settings_facts(values, order, limits, runtime))
    broken = settings.violations(facts, co)
    if broken:
        key, message = broken[0]
        node = co[key][1] if key in co else top["controller"][0]
        raise ctx.error(f"controller.{key}", node, message)
    return {st.key: facts[st.key] for st in CONTROLLER_SETTINGS}


def settings_facts(values: dict, series_order: int, limits: bool, runtime: bool) -> dict:
    """What the settings' rules read (settings.Fact): the controller values, the series
    order, and whether the spec has input limits and runtime parameters."""
    return dict(values, series_order=series_order, constraints=limits, runtime=runtime)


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
            ast = _ast(ctx, nd, key)
            text = _text(ctx, nd, key)
            _check_names(ctx, ast, key, nd, allowed, text)
            ast = _inline(ctx, ast, key, nd, text)
            _sympy(ctx, ast, env, key, nd, text)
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
