"""Expression parser: precedence against Python's own parser, exact numbers, limits.

The reference for precedence and associativity is CPython's `ast.parse` (it only parses;
nothing is executed), converted to our tuple AST.
"""

from __future__ import annotations

import ast as pyast
import math

import pytest
import sympy as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from gdnmpc_gen import expr
from gdnmpc_gen.errors import SpecError


def from_python(text: str):
    """Our AST built from CPython's parse tree (numbers compared as floats)."""
    ops = {pyast.Add: "add", pyast.Sub: "sub", pyast.Mult: "mul", pyast.Div: "div",
           pyast.Pow: "pow"}

    def conv(node):
        if isinstance(node, pyast.BinOp):
            return (ops[type(node.op)], conv(node.left), conv(node.right))
        if isinstance(node, pyast.UnaryOp):
            inner = conv(node.operand)
            return ("neg", inner) if isinstance(node.op, pyast.USub) else inner
        if isinstance(node, pyast.Constant):
            return ("num", float(node.value))
        if isinstance(node, pyast.Name):
            return ("pi",) if node.id == "pi" else ("name", node.id)
        if isinstance(node, pyast.Call):
            return ("call", node.func.id, tuple(conv(a) for a in node.args))
        raise AssertionError(node)
    return conv(pyast.parse(text, mode="eval").body)


def floats(tree):
    """Our AST with number texts as floats, for comparison with from_python."""
    kind = tree[0]
    if kind == "num":
        return ("num", float(tree[1]))
    if kind in ("name", "pi"):
        return tree
    if kind == "call":
        return ("call", tree[1], tuple(floats(a) for a in tree[2]))
    return (kind, *(floats(a) for a in tree[1:]))


@pytest.mark.parametrize("text", [
    "-x**2", "2**-1", "2**3**2", "-2**-x", "a - b - c", "a / b / c", "a - b * c + d / e",
    "+x - -y", "-(x + y) * z", "sin(x)**2 + cos(x)**2", "atan2(y, x) / pi",
    "a * -b", "a ** b * c", "(a + b) ** (c - d)", "1.0e-3 * x + .5 - 3.",
    "exp(-x / 2) * sqrt(abs(y))", "--x", "x**-y**z",
])
def test_precedence_matches_python(text):
    assert floats(expr.parse(text)) == from_python(text)


def test_hand_checked_trees():
    assert expr.parse("-x**2") == ("neg", ("pow", ("name", "x"), ("num", "2")))
    assert expr.parse("2**3**2") == ("pow", ("num", "2"), ("pow", ("num", "3"), ("num", "2")))
    assert expr.parse("a-b-c") == ("sub", ("sub", ("name", "a"), ("name", "b")), ("name", "c"))
    assert expr.parse(" pi ") == ("pi",)
    assert expr.parse("atan2(y, 1.0e-3)") == ("call", "atan2", (("name", "y"), ("num", "1.0e-3")))


_names = st.sampled_from(["x", "y", "z", "pi", "1", "2.5", "0.5e1", "3"])


@st.composite
def grammar(draw, depth=0):
    if depth > 4 or draw(st.integers(0, 2)) == 0:
        return draw(_names)
    kind = draw(st.integers(0, 3))
    if kind == 0:
        op = draw(st.sampled_from(["+", "-", "*", "/", "**"]))
        return f"{draw(grammar(depth + 1))}{op}{draw(grammar(depth + 1))}"
    if kind == 1:
        return draw(st.sampled_from(["-", "+"])) + draw(grammar(depth + 1))
    if kind == 2:
        return "(" + draw(grammar(depth + 1)) + ")"
    fn = draw(st.sampled_from(sorted(expr.FUNCTIONS)))
    args = [draw(grammar(depth + 1)) for _ in range(expr.FUNCTIONS[fn])]
    return f"{fn}({', '.join(args)})"


@settings(max_examples=200, deadline=None)
@given(text=grammar())
def test_random_grammar_matches_python(text):
    assert floats(expr.parse(text)) == from_python(text)


@settings(max_examples=200, deadline=None)
@given(text=st.text(max_size=60))
def test_random_text_parses_or_raises_spec_error(text):
    try:
        tree = expr.parse(text)
    except SpecError as e:
        assert e.reason
    else:
        assert isinstance(tree, tuple)


@pytest.mark.parametrize("text,value", [
    ("0.001", sp.Rational(1, 1000)), ("1.0e-3", sp.Rational(1, 1000)),
    ("2.5E2", sp.Integer(250)), (".5", sp.Rational(1, 2)), ("3.", sp.Integer(3)),
    ("0.1", sp.Rational(1, 10)), ("123456789012345678901234567890",
                                  sp.Integer(123456789012345678901234567890)),
])
def test_numbers_are_exact(text, value):
    got = expr.to_sympy(expr.parse(text), {})
    assert got == value and got.is_Rational


def test_yaml_numbers_go_through_repr():
    assert expr.to_sympy(expr.number_ast(0.1), {}) == sp.Rational(1, 10)
    assert expr.to_sympy(expr.number_ast(-2.5e-07), {}) == -sp.Rational(25, 10 ** 8)
    assert expr.to_sympy(expr.number_ast(7), {}) == 7
    with pytest.raises(SpecError, match="not finite"):
        expr.number_ast(float("nan"))


def test_to_sympy_functions_and_pi():
    x = sp.Symbol("x")
    got = expr.to_sympy(expr.parse("sin(x)*cos(x) + atan2(1, x) - abs(x) + pi/4"), {"x": x})
    assert got == sp.sin(x) * sp.cos(x) + sp.atan2(1, x) - sp.Abs(x) + sp.pi / 4


@pytest.mark.parametrize("text", ["x", "x + 2*y", "sqrt(x**2 + y**2)", "-x**2/3 + exp(y)"])
def test_evaluate_float_lib_matches_math(text):
    lib = {"num": float, "pi": math.pi, "neg": lambda a: -a, "add": lambda a, b: a + b,
           "sub": lambda a, b: a - b, "mul": lambda a, b: a * b,
           "div": lambda a, b: a / b, "pow": lambda a, b: a ** b,
           "sqrt": math.sqrt, "exp": math.exp}
    env = {"x": 0.7, "y": -1.3}
    x, y = env["x"], env["y"]
    want = {"x": x, "x + 2*y": x + 2 * y, "sqrt(x**2 + y**2)": math.hypot(x, y),
            "-x**2/3 + exp(y)": -(x ** 2) / 3 + math.exp(y)}[text]
    assert expr.evaluate(expr.parse(text), env, lib) == pytest.approx(want, rel=1e-15)


def test_names():
    assert expr.names(expr.parse("sin(a) * b + pi - atan2(c, a)")) == {"a", "b", "c"}


def test_substitute():
    tree = expr.substitute(expr.parse("k*sin(t) + k"), {"k": ("num", "2")})
    assert tree == expr.parse("2*sin(t) + 2")


@pytest.mark.parametrize("text,msg", [
    ("", "empty expression"),
    ("x +", "unexpected end of expression at column 4"),
    ("(x", "unexpected end of expression at column 3, expected ')'"),
    ("x)", "unexpected ')' at column 2"),
    ("sin x", "unexpected 'x' at column 5, expected '(' after function sin"),
    ("sin()", "unexpected ')' at column 5"),
    ("foo(x)", "unknown function 'foo' at column 1"),
    ("x.y", "character '.' at column 2 is not allowed"),
    ("x # c", "character '#' at column 3"),
    ("x²", "non-ASCII character '²' at column 2"),
    ("1e400", "number 1e400 at column 1 is out of range"),
    ("2**101", "exponent 101 is too large"),
    ("cos(x, y)", "function cos takes 1 argument, got 2"),
    ("atan2(x, y, z)", "function atan2 takes 2 arguments, got 3"),
])
def test_parse_errors(text, msg):
    with pytest.raises(SpecError) as info:
        expr.to_sympy(expr.parse(text), {"x": sp.Symbol("x"), "y": sp.Symbol("y"),
                                         "z": sp.Symbol("z")})
    assert msg in info.value.reason


def test_depth_limit_is_exact_and_hostile_input_is_safe():
    ok = "(" * (expr.MAX_DEPTH - 1) + "x" + ")" * (expr.MAX_DEPTH - 1)
    assert expr.parse(ok) == ("name", "x")
    for bad in ["(" * expr.MAX_DEPTH + "x" + ")" * expr.MAX_DEPTH, "-" * 150 + "x",
                "x" + "**x" * 150, "(" * 19000]:
        with pytest.raises(SpecError, match="nested deeper than 100 levels"):
            expr.parse(bad)
    with pytest.raises(SpecError, match="longer than 20000 characters"):
        expr.parse("(" * 100000)


def test_long_flat_sum_does_not_recurse():
    """2500 terms make a 2500-deep left tree; folding it must not hit the stack limit."""
    text = "+".join(["x"] * 2500)
    x = sp.Symbol("x")
    assert expr.to_sympy(expr.parse(text), {"x": x}) == 2500 * x
    with pytest.raises(SpecError, match="more than 5000 nodes"):
        expr.parse("+".join(["x"] * 2501))
