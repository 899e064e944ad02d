"""Whitelist parser of spec expressions.

Spec text is never handed to Python (`eval`, `sympify`, `parse_expr` would run it): a
small tokenizer and a recursive-descent parser accept exactly the grammar of
docs/api.md section 1 and produce the tuple AST of docs/architecture.md. Everything is
bounded (length, nesting, node count, literal size) so hostile text fails fast with a
message instead of hanging or blowing the Python stack.
"""

from __future__ import annotations

import math
import re
from fractions import Fraction
from typing import Any, Callable, Mapping

import sympy as sp

from .errors import SpecError

FUNCTIONS: dict[str, int] = {
    "sin": 1, "cos": 1, "tan": 1, "asin": 1, "acos": 1, "atan": 1, "atan2": 2,
    "sinh": 1, "cosh": 1, "tanh": 1, "exp": 1, "log": 1, "sqrt": 1, "abs": 1,
}
CONSTANTS = ("pi",)
RESERVED = frozenset(FUNCTIONS) | frozenset(CONSTANTS)

MAX_CHARS = 20000
MAX_DEPTH = 100          # nesting levels: parentheses, unary signs, powers, calls
MAX_NODES = 5000
MAX_EXPONENT10 = 308     # decimal exponent of a literal: the range of a double
MAX_POW_EXPONENT = 100   # |e| of a numeric exponent: keeps exact arithmetic finite


class ExprError(SpecError):
    """An expression that is not in the grammar; carries the 1-based column."""

    def __init__(self, message: str, *, column: int | None = None, text: str | None = None):
        self.column, self.text = column, text
        super().__init__(message)


_NUM = re.compile(r"(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_OPS = ("**", "+", "-", "*", "/", "(", ")", ",")


def _tokens(text: str) -> list[tuple[str, str, int]]:
    """(kind, text, column) triples; kinds: num, name, op, end."""
    out, i, n = [], 0, len(text)
    while i < n:
        c = text[i]
        if c in " \t\r\n":
            i += 1
            continue
        col = i + 1
        m = _NUM.match(text, i)
        if m and (c.isdigit() or c == "."):
            out.append(("num", m.group(), col))
            i = m.end()
            continue
        m = _NAME.match(text, i)
        if m:
            out.append(("name", m.group(), col))
            i = m.end()
            continue
        for op in _OPS:
            if text.startswith(op, i):
                out.append(("op", op, col))
                i += len(op)
                break
        else:
            what = "non-ASCII character" if ord(c) > 127 else "character"
            raise ExprError(f"{what} {c!r} at column {col} is not allowed in an expression "
                            "(allowed: numbers, names, + - * / ** ( ) , and the functions "
                            + " ".join(FUNCTIONS) + ")", column=col, text=c)
    out.append(("end", "", n + 1))
    return out


class _Parser:
    def __init__(self, text: str):
        self.text = text
        self.toks = _tokens(text)
        self.pos = 0
        self.depth = 0
        self.nodes = 0

    def peek(self):
        return self.toks[self.pos]

    def take(self):
        tok = self.toks[self.pos]
        self.pos += 1
        return tok

    def fail(self, tok, expected: str):
        kind, txt, col = tok
        got = "end of expression" if kind == "end" else repr(txt)
        raise ExprError(f"unexpected {got} at column {col}, expected {expected}",
                        column=col, text=txt)

    def node(self, *parts):
        self.nodes += 1
        if self.nodes > MAX_NODES:
            raise ExprError(f"expression has more than {MAX_NODES} nodes")
        return parts

    def expect(self, op: str):
        tok = self.take()
        if tok[0] != "op" or tok[1] != op:
            self.fail(tok, repr(op))

    # sum := product (('+'|'-') product)*
    def sum(self):
        left = self.product()
        while self.peek()[0] == "op" and self.peek()[1] in "+-":
            op = self.take()[1]
            left = self.node("add" if op == "+" else "sub", left, self.product())
        return left

    # product := unary (('*'|'/') unary)*
    def product(self):
        left = self.unary()
        while self.peek()[0] == "op" and self.peek()[1] in ("*", "/"):
            op = self.take()[1]
            left = self.node("mul" if op == "*" else "div", left, self.unary())
        return left

    # unary := ('-'|'+') unary | power     (so -x**2 == -(x**2), as in Python)
    def unary(self):
        self.depth += 1
        if self.depth > MAX_DEPTH:
            raise ExprError(f"expression nested deeper than {MAX_DEPTH} levels",
                            column=self.peek()[2])
        tok = self.peek()
        if tok[0] == "op" and tok[1] in "+-":
            self.take()
            inner = self.unary()
            result = self.node("neg", inner) if tok[1] == "-" else inner
        else:
            result = self.power()
        self.depth -= 1
        return result

    # power := atom ['**' unary]          (right-associative; 2**-1 allowed)
    def power(self):
        base = self.atom()
        if self.peek()[0] == "op" and self.peek()[1] == "**":
            self.take()
            return self.node("pow", base, self.unary())
        return base

    def atom(self):
        tok = self.take()
        kind, txt, col = tok
        if kind == "num":
            _check_literal(txt, col)
            return self.node("num", txt)
        if kind == "op" and txt == "(":
            inner = self.sum()
            self.expect(")")
            return inner
        if kind == "name":
            if txt == "pi":
                return self.node("pi")
            if txt in FUNCTIONS:
                nxt = self.peek()
                if not (nxt[0] == "op" and nxt[1] == "("):
                    self.fail(nxt, f"'(' after function {txt}")
                self.take()
                args = [self.sum()]
                while self.peek()[0] == "op" and self.peek()[1] == ",":
                    self.take()
                    args.append(self.sum())
                self.expect(")")
                if len(args) != FUNCTIONS[txt]:
                    want = FUNCTIONS[txt]
                    raise ExprError(f"function {txt} takes {want} argument{'s' * (want > 1)}, "
                                    f"got {len(args)} (at column {col})", column=col, text=txt)
                return self.node("call", txt, tuple(args))
            nxt = self.peek()
            if nxt[0] == "op" and nxt[1] == "(":
                raise ExprError(f"unknown function {txt!r} at column {col} (allowed: "
                                + " ".join(FUNCTIONS) + ")", column=col, text=txt)
            return self.node("name", txt)
        self.fail(tok, "a number, a name, a function call or '('")


def _check_literal(txt: str, col: int) -> None:
    mant, _, exp = txt.lower().partition("e")
    if exp and abs(int(exp)) > MAX_EXPONENT10:
        raise ExprError(f"number {txt} at column {col} is out of range (|exponent| <= "
                        f"{MAX_EXPONENT10})", column=col, text=txt)
    if len(mant) > 400:
        raise ExprError(f"number at column {col} has more than 400 digits", column=col)
    if math.isinf(float(txt)):
        raise ExprError(f"number {txt} at column {col} is too large for a double",
                        column=col, text=txt)


def parse(text: str) -> tuple:
    """Parse one expression; raises ExprError naming the column and offending text."""
    if not isinstance(text, str):
        raise ExprError(f"expected an expression string, got {type(text).__name__}")
    if len(text) > MAX_CHARS:
        raise ExprError(f"expression is longer than {MAX_CHARS} characters")
    if not text.strip():
        raise ExprError("empty expression")
    p = _Parser(text)
    try:
        tree = p.sum()
    except RecursionError:  # pragma: no cover - MAX_DEPTH keeps the stack far from the limit
        raise ExprError(f"expression nested deeper than {MAX_DEPTH} levels") from None
    if p.peek()[0] != "end":
        p.fail(p.peek(), "an operator or the end of the expression")
    return tree


def number_ast(value: int | float) -> tuple:
    """AST of a YAML number; a float goes through its repr, so 0.1 means 1/10 exactly."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ExprError(f"expected a number, got {type(value).__name__}")
    if isinstance(value, float) and not math.isfinite(value):
        raise ExprError(f"number {value!r} is not finite")
    if isinstance(value, int) and abs(value) > 10 ** MAX_EXPONENT10:
        raise ExprError("integer is out of range")
    text = repr(abs(value)) if isinstance(value, float) else str(abs(value))
    tree = ("num", text)
    return ("neg", tree) if value < 0 else tree


def to_ast(value: Any) -> tuple:
    """A YAML scalar (string or number) as an AST."""
    if isinstance(value, str):
        return parse(value)
    return number_ast(value)


def _walk(ast):
    """Every node, iteratively (depth-safe)."""
    stack = [ast]
    while stack:
        node = stack.pop()
        yield node
        kind = node[0]
        if kind in ("neg",):
            stack.append(node[1])
        elif kind in ("add", "sub", "mul", "div", "pow"):
            stack.extend((node[1], node[2]))
        elif kind == "call":
            stack.extend(node[2])


def names(ast) -> set[str]:
    """The free names of an expression (never `pi` or function names)."""
    return {node[1] for node in _walk(ast) if node[0] == "name"}


def _fold(ast, leaf: Callable, combine: Callable):
    """Post-order fold without recursion: a 5000-term sum is a 2500-deep left tree."""
    stack: list = [(ast, False)]
    values: list = []
    while stack:
        node, ready = stack.pop()
        kind = node[0]
        if kind in ("num", "name", "pi"):
            values.append(leaf(node))
        elif not ready:
            stack.append((node, True))
            children = node[2] if kind == "call" else node[1:]
            for child in reversed(children):
                stack.append((child, False))
        else:
            k = len(node[2]) if kind == "call" else len(node) - 1
            args = values[len(values) - k:]
            del values[len(values) - k:]
            values.append(combine(node, args))
    return values[0]


def substitute(ast, mapping: Mapping[str, tuple]):
    """Replace ('name', k) nodes by mapping[k] (other names stay)."""
    def leaf(node):
        return mapping.get(node[1], node) if node[0] == "name" else node

    def combine(node, args):
        if node[0] == "call":
            return ("call", node[1], tuple(args))
        return (node[0], *args)
    return _fold(ast, leaf, combine)


def evaluate(ast, env: Mapping[str, Any], lib: Mapping[str, Any]):
    """Fold an AST with `lib` (node kinds and function names -> callables)."""
    def leaf(node):
        kind = node[0]
        if kind == "num":
            return lib["num"](node[1])
        if kind == "pi":
            return lib["pi"]
        try:
            return env[node[1]]
        except KeyError:
            raise ExprError(f"unknown name {node[1]!r}", text=node[1]) from None

    def combine(node, args):
        return lib[node[1]](*args) if node[0] == "call" else lib[node[0]](*args)
    return _fold(ast, leaf, combine)


def rational(text: str) -> sp.Rational:
    """Exact value of a decimal literal as written ('0.001' -> 1/1000)."""
    f = Fraction(text)
    return sp.Rational(f.numerator, f.denominator)


def _sympy_pow(a, b):
    if b.is_Rational and abs(b) > MAX_POW_EXPONENT:
        raise ExprError(f"exponent {b} is too large (|exponent| <= {MAX_POW_EXPONENT} "
                        "when it is a number)")
    return sp.Pow(a, b)


SYMPY_LIB: dict[str, Callable | Any] = {
    "num": rational,
    "pi": sp.pi,
    "neg": lambda a: -a,
    "add": lambda a, b: a + b,
    "sub": lambda a, b: a - b,
    "mul": lambda a, b: a * b,
    "div": lambda a, b: a / b,
    "pow": _sympy_pow,
    "sin": sp.sin, "cos": sp.cos, "tan": sp.tan,
    "asin": sp.asin, "acos": sp.acos, "atan": sp.atan, "atan2": sp.atan2,
    "sinh": sp.sinh, "cosh": sp.cosh, "tanh": sp.tanh,
    "exp": sp.exp, "log": sp.log, "sqrt": sp.sqrt, "abs": sp.Abs,
}


def to_sympy(ast, env: Mapping[str, Any]) -> sp.Expr:
    """Exact SymPy expression; numbers become Rationals, `pi` sympy.pi."""
    result = evaluate(ast, env, SYMPY_LIB)
    if not isinstance(result, sp.Basic):
        raise ExprError(f"environment values must be SymPy objects, got {type(result).__name__}")
    return result
