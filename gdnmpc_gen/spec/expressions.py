"""Names, expressions (through expr.py, never eval or sympify), definitions inlined and
bounded, and the scalar readers (constants, positive numbers, integers) of the loader."""

from __future__ import annotations

import math
from typing import Any

import sympy as sp
import yaml

from .. import expr
from ..model import input_symbols, state_symbols
from .keys import (C_KEYWORDS, C_MACROS, KEY, KEYS, MAX_INLINED_DEPTH, MAX_INLINED_NODES, MAX_NAME_CHARS,
                   PY_KEYWORDS, TIME_NAME, _IDENT)
from .yamlctx import _Ctx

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


def _parsed(ctx: _Ctx, node, key: str, allowed: dict[str, str], env: dict):
    """One expression of the spec -> (its inlined ast, its SymPy value, its text): parsed by
    the whitelist parser, its names checked against `allowed` (name -> role), the
    definitions inlined, then built over `env`; every error names `key`."""
    ast = _ast(ctx, node, key)
    text = _text(ctx, node, key)
    _check_names(ctx, ast, key, node, allowed, text)
    ast = _inline(ctx, ast, key, node, text)
    return ast, _sympy(ctx, ast, env, key, node, text), text


def _constant(ctx: _Ctx, node, key: str, params: dict, params_ast: dict | None = None):
    """A number or constant expression (of parameters and pi) -> (exact value, ast)."""
    ast, value, text = _parsed(ctx, node, key, _with_definitions(ctx, {p: "parameter" for p in params}), params)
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
