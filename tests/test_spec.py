"""Spec loader: round trips of specs/, the f: split, and one test per error class.

Every error test asserts the file, the key path, the line and the reason; line numbers
refer to BASE below (counted by hand: line 1 is `name: demo`).
"""

from __future__ import annotations

import math
import random

import pytest
import sympy as sp
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gdnmpc_gen import expr
from gdnmpc_gen.errors import GdnmpcError, SpecError
from gdnmpc_gen.model import Model, input_symbols, state_symbols
from gdnmpc_gen.spec import load_spec, load_spec_text

from conftest import SPECS_DIR

BASE = """\
name: demo
states: [x, v]
inputs: [u]
parameters:
  k: 2.0
dynamics:
  F: [v, -k*x]
  G:
    - [0]
    - [1]
cost:
  Q: [1, 1]
  R: [1]
expansion:
  order: 3
series:
  order: 6
controller:
  sample_time: 0.01
  step_size: 1
"""
FILE = "demo.yaml"


def load(text: str) -> Model:
    return load_spec_text(text, FILE)


def err(text: str) -> SpecError:
    with pytest.raises(SpecError) as info:
        load_spec_text(text, FILE)
    return info.value


def edit(old: str, new: str, text: str = BASE) -> str:
    assert text.count(old) == 1, old
    return text.replace(old, new)


def check(e: SpecError, key: str | None, line: int | None, *fragments: str) -> None:
    assert e.file == FILE
    assert e.key == key
    assert e.line == line
    for frag in fragments:
        assert frag in e.reason, (frag, e.reason)
    assert str(e).startswith(f"{FILE}:{line}" if line else FILE)


# --- round trips of the shipped specs --------------------------------------------

def test_base_spec_loads_with_defaults():
    m = load(BASE)
    x, v = state_symbols(2)
    assert m.F == sp.ImmutableMatrix([v, -2 * x])
    assert m.G == sp.ImmutableMatrix([[0], [1]])
    assert m.Q_f == sp.eye(2) and m.x_bar == (0, 0)
    c = m.controller
    assert (c.tolerance, c.max_iterations, c.algorithm) == (1e-3, 100000, "simplified")
    assert m.validation.radius == (0.1, 0.1) and m.validation.samples == 6
    assert m.validation.seed == 0 and m.validation.duration == 1.0
    assert m.validation.reference is None
    assert m.parameters == (("k", 2.0),)


def test_quadrotor_round_trip():
    m = load_spec(SPECS_DIR / "quadrotor_attitude.yaml")
    q0, q1, q2, q3 = state_symbols(4)
    half = sp.Rational(1, 2)
    G = sp.Matrix([[-q1, -q2, -q3], [q0, -q3, q2], [q3, q0, -q1], [-q2, q1, q0]]) * half
    assert m.F == sp.zeros(4, 1)
    assert m.G == G
    assert m.G[3, 2] == q0 / 2          # the kinematics, not the paper's sign slip
    # |q| is conserved: q^T G = 0 (what the sign fix buys)
    assert sp.expand(sp.Matrix([[q0, q1, q2, q3]]) * m.G) == sp.zeros(1, 3)
    assert m.R == sp.diag(10, 15, 20) and m.Q == sp.eye(4) and m.Q_f == sp.eye(4)
    assert (m.taylor_order, m.series_order) == (3, 8)
    assert m.x_bar == (1, 0, 0, 0)
    c = m.controller
    assert (c.sample_time, c.step_size, c.tolerance) == (0.001, 200.0, 0.001)
    assert m.states == ("q0", "q1", "q2", "q3") and m.inputs == ("p", "q", "r")
    # the reference is a unit quaternion at any t (hand-checked formula)
    for t in (0.0, 0.3, 1.7):
        env = {"t": t}
        ref = [expr.evaluate(a, env, FLOAT_LIB) for a in m.validation.reference]
        assert math.isclose(sum(r * r for r in ref), 1.0, rel_tol=1e-12)
        assert math.isclose(ref[1], math.sin(0.15 * math.sin(2 * t)), rel_tol=1e-12)
    assert m.validation.radius == (0.2,) * 4


def test_coupled_tanks_round_trip():
    m = load_spec(SPECS_DIR / "coupled_tanks.yaml")
    h1, h2 = state_symbols(2)
    A, a1, a2, k, g = (sp.Rational(1, 1000), sp.Rational(4, 10000), sp.Rational(5, 10000),
                       sp.Rational(5, 10000), sp.Rational(981, 100))
    F = sp.Matrix([-a1 * sp.sqrt(2 * g * h1) / A,
                   (a1 * sp.sqrt(2 * g * h1) - a2 * sp.sqrt(2 * g * h2)) / A])
    assert sp.simplify(m.F - F) == sp.zeros(2, 1)
    assert m.G == sp.diag(k / A, k / A)
    assert m.R == sp.diag(sp.Rational(1, 4), sp.Rational(1, 4))
    assert m.G * m.R.inv() * m.G.T == sp.eye(2)      # M = I, as the spec's comment says
    assert m.x_bar == (sp.Rational(1, 2), sp.Rational(1, 2))
    assert m.validation.reference == (("num", "0.55"), ("num", "0.45"))
    # the operating point is reachable: the steady inputs are positive
    u_ss = [float(a1 * sp.sqrt(2 * g / 2) / k), float((a2 - a1) * sp.sqrt(2 * g / 2) / k)]
    Fv = m.F.subs({h1: sp.Rational(1, 2), h2: sp.Rational(1, 2)})
    Gv = m.G
    resid = [float(Fv[i] + sum(Gv[i, j] * u_ss[j] for j in range(2))) for i in range(2)]
    assert all(u > 0 for u in u_ss) and max(map(abs, resid)) < 1e-12


def test_damped_pendulum_round_trip():
    m = load_spec(SPECS_DIR / "damped_pendulum.yaml")
    th, om = state_symbols(2)
    mass, l, g, b = 1, sp.Rational(1, 2), sp.Rational(981, 100), sp.Rational(1, 10)
    assert m.F == sp.Matrix([om, -g / l * sp.sin(th) - b / (mass * l ** 2) * om])
    assert m.G == sp.Matrix([[0], [1 / (mass * l ** 2)]])
    assert (m.taylor_order, m.series_order, m.x_bar) == (5, 6, (0, 0))


def test_every_shipped_spec_loads(spec_path):
    m = load_spec(spec_path)
    assert m.source == str(spec_path)
    import hashlib
    assert m.source_sha256 == hashlib.sha256(spec_path.read_bytes()).hexdigest()
    assert m.F.shape == (m.nx, 1) and m.G.shape == (m.nx, m.nu)
    runtime = {sym for _, sym, _ in m.runtime}
    assert set().union(*(e.free_symbols for e in m.G)) <= set(state_symbols(m.nx)) | runtime


def test_runtime_parameters_stay_symbols_and_fold_to_the_baked_model():
    """pendulum_runtime: m, l, r are symbols p0, p1, p2 in F, G and R; `at` folds them and
    gives exactly damped_pendulum's model (same m, l, g, b), and at other values the model
    written by hand."""
    rt = load_spec(SPECS_DIR / "pendulum_runtime.yaml")
    assert [(n, str(s), v) for n, s, v in rt.runtime] == [("m", "p0", 1.0), ("l", "p1", 0.5), ("r", "p2", 1.0)]
    p0, p1, p2 = (s for _, s, _ in rt.runtime)
    assert rt.R == sp.Matrix([[p2]]) and rt.G == sp.Matrix([[0], [1 / (p0 * p1 ** 2)]])
    baked = load_spec(SPECS_DIR / "damped_pendulum.yaml")
    at = rt.at()
    assert (at.F, at.G, at.R, at.Q, at.Q_f) == (baked.F, baked.G, baked.R, baked.Q, baked.Q_f)
    th, om = state_symbols(2)
    other = rt.at({"m": 2.0, "l": 0.25, "r": 3.0})
    assert other.G == sp.Matrix([[0], [8]]) and other.R == sp.Matrix([[3]])
    assert sp.simplify(other.F[1] - (-sp.Rational(981, 25) * sp.sin(th) - sp.Rational(4, 5) * om)) == 0
    assert dict(other.parameters)["m"] == 2.0 and other.runtime == ()


@pytest.mark.parametrize("text,why", [
    ("m: {value: 1.0, runtime: yes please}", "runtime must be true or false"),
    ("m: {runtime: true}", "needs 'value'"),
    ("m: {value: 1.0, runtime: true, unit: kg}", "unit"),
])
def test_runtime_parameter_errors(tmp_path, text, why):
    body = (SPECS_DIR / "pendulum_runtime.yaml").read_text().replace("m: {value: 1.0, runtime: true}   # kg", text)
    path = tmp_path / "bad.yaml"
    path.write_text(body)
    with pytest.raises(SpecError, match=why):
        load_spec(path)


# --- the f: split -----------------------------------------------------------------

SPLIT = """\
name: split
states: [a, b]
inputs: [F, M]
parameters: {c: 3}
dynamics:
  f:
    - sin(a)*F + c*b**2 - M/(1 + a**2)
    - (a + F)*(b - M) + F*M - exp(b)
cost: {Q: [1, 1], R: [1, 1]}
expansion: {order: 2}
series: {order: 4}
controller: {sample_time: 0.1, step_size: 1}
"""


def test_f_split_against_hand_written_F_G():
    m = load(SPLIT)
    a, b = state_symbols(2)
    # hand expansion of row 2: a*b - a*M + F*b - F*M + F*M - exp(b)
    F = sp.Matrix([3 * b ** 2, a * b - sp.exp(b)])
    G = sp.Matrix([[sp.sin(a), -1 / (1 + a ** 2)], [b, -a]])
    assert sp.expand(m.F - F) == sp.zeros(2, 1)
    assert sp.expand(m.G - G) == sp.zeros(2, 2)
    assert m.inputs == ("F", "M")        # user names F, M are legal
    assert m.origin("G", 1, 0).key == "dynamics.f[1]"
    assert m.origin("G", 1, 0).line == 8 and m.origin("F", 0).line == 7


FLOAT_LIB = {
    "num": float, "pi": math.pi, "neg": lambda a: -a, "add": lambda a, b: a + b,
    "sub": lambda a, b: a - b, "mul": lambda a, b: a * b, "div": lambda a, b: a / b,
    "pow": lambda a, b: a ** b, "sin": math.sin, "cos": math.cos, "tan": math.tan,
    "asin": math.asin, "acos": math.acos, "atan": math.atan, "atan2": math.atan2,
    "sinh": math.sinh, "cosh": math.cosh, "tanh": math.tanh, "exp": math.exp,
    "log": math.log, "sqrt": math.sqrt, "abs": abs,
}


@pytest.mark.parametrize("path", sorted(SPECS_DIR.glob("*.yaml")) + ["SPLIT"],
                         ids=lambda p: getattr(p, "stem", p))
def test_dynamics_ast_rebuilds_original_equations(path):
    """F + G u from SymPy equals the spec's own ASTs evaluated in plain floats."""
    m = load(SPLIT) if path == "SPLIT" else load_spec(path).at()  # runtime parameters at their values
    d = m.dynamics_ast
    rng = random.Random(1)
    xs, us = state_symbols(m.nx), input_symbols(m.nu)
    for _ in range(5):
        x = [float(m.x_bar[i]) + rng.uniform(-0.1, 0.1) for i in range(m.nx)]
        u = [rng.uniform(-1, 1) for _ in range(m.nu)]
        env = dict(d["parameters"])
        env.update(zip(d["states"], x))
        env.update(zip(d["inputs"], u))
        sub = dict(zip(xs, x))
        for i in range(m.nx):
            if "f" in d:
                want = expr.evaluate(d["f"][i], env, FLOAT_LIB)
            else:
                want = expr.evaluate(d["F"][i], env, FLOAT_LIB) + sum(
                    expr.evaluate(d["G"][i][j], env, FLOAT_LIB) * u[j] for j in range(m.nu))
            got = float(m.F[i].subs(sub)) + sum(float(m.G[i, j].subs(sub)) * u[j]
                                                for j in range(m.nu))
            assert math.isclose(got, want, rel_tol=1e-12, abs_tol=1e-12)


def test_f_not_affine_names_entry_and_input():
    e = err(edit("  F: [v, -k*x]\n  G:\n    - [0]\n    - [1]\n",
                 "  f:\n    - v\n    - -k*x + u**2\n"))
    check(e, "dynamics.f[1]", 9, "dynamics.f[1] is not affine in input 'u'", "2*u")


def test_f_not_affine_product_of_inputs():
    text = edit("inputs: [u]", "inputs: [u, w]", edit("R: [1]", "R: [1, 1]", edit(
        "  F: [v, -k*x]\n  G:\n    - [0]\n    - [1]\n", "  f:\n    - u*w\n    - v\n")))
    check(err(text), "dynamics.f[0]", 8, "not affine in input 'u'", "depends on w")


def test_f_not_affine_inside_function():
    text = edit("  F: [v, -k*x]\n  G:\n    - [0]\n    - [1]\n",
                "  f:\n    - sin(u)\n    - v\n")
    check(err(text), "dynamics.f[0]", 8, "not affine in input 'u'", "cos(u)")


# --- one test per error class ------------------------------------------------------

def test_unknown_name_lists_allowed():
    check(err(edit("- [0]", "- [w]")), "dynamics.G[0][0]", 9,
          "unknown name 'w' in 'w'; allowed here: k, v, x")


def test_input_in_F_is_an_error():
    check(err(edit("F: [v, -k*x]", "F: [v + u, -k*x]")), "dynamics.F[0]", 7,
          "input 'u' cannot appear in F")


def test_unknown_function():
    check(err(edit("F: [v, -k*x]", "F: [v, 'foo(x)']")), "dynamics.F[1]", 7,
          "unknown function 'foo' at column 1")


@pytest.mark.parametrize("text,msg", [
    ("sin(x, v)", "function sin takes 1 argument, got 2"),
    ("atan2(x)", "function atan2 takes 2 arguments, got 1"),
])
def test_wrong_arity(text, msg):
    check(err(edit("F: [v, -k*x]", f"F: [v, '{text}']")), "dynamics.F[1]", 7, msg)


def test_attribute_access_and_python_are_rejected(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    canary = tmp_path / "CANARY"
    hostile = f"__import__('os').system('touch {canary}')"
    text = edit("F: [v, -k*x]", "F: [v, " + yaml.safe_dump(hostile, default_style='"').strip() + "]")
    e = err(text)
    check(e, "dynamics.F[1]", 7, "is not allowed in an expression", "column 12")
    assert not canary.exists()
    check(err(edit("F: [v, -k*x]", "F: [v, '().__class__']")), "dynamics.F[1]", 7,
          "character '.' at column 3 is not allowed")
    check(err(edit("F: [v, -k*x]", "F: [v, 'x.real']")), "dynamics.F[1]", 7,
          "character '.' at column 2 is not allowed")


def test_syntax_error_names_column_and_text():
    check(err(edit("F: [v, -k*x]", "F: [v, '2*x +* v']")), "dynamics.F[1]", 7,
          "unexpected '*' at column 6", "'2*x +* v'")


@pytest.mark.parametrize("old,new,key,line,msg", [
    ("F: [v, -k*x]", "F: [v, -k*x, 0]", "dynamics.F", 7,
     "expected a list of 2 expressions (one per state), got 3"),
    ("    - [1]\n", "    - [1, 0]\n", "dynamics.G[1]", 10,
     "expected a list of 1 expressions (one per input), got 2"),
    ("    - [1]\n", "    - [1]\n    - [2]\n", "dynamics.G", 9,
     "expected a list of 2 rows (one per state), got 3"),
    ("    - [1]\n", "    - 1\n", "dynamics.G[1]", 10, "expected a list of 1 expressions"),
    ("Q: [1, 1]", "Q: [1, 1, 1]", "cost.Q", 12, "Q must have 2 entries (diagonal) or 2 rows, got 3"),
    ("Q: [1, 1]", "Q: [[1, 0], [0, 1, 0]]", "cost.Q[1]", 12, "expected a list of 2 numbers, got 3"),
    ("R: [1]", "R: 1", "cost.R", 13, "R must be a list of 1 numbers (diagonal)"),
    ("Q: [1, 1]", "Q: [1, 1]\n  Q_f: [1]", "cost.Q_f", 13, "Q_f must have 2 entries"),
])
def test_wrong_shapes(old, new, key, line, msg):
    check(err(edit(old, new)), key, line, msg)


def test_R_not_positive_definite():
    check(err(edit("R: [1]", "R: [0]")), "cost.R", 13,
          "R must be symmetric positive definite; its smallest eigenvalue is 0")
    check(err(edit("R: [1]", "R: [-2]")), "cost.R", 13, "smallest eigenvalue is -2")


def test_R_not_symmetric():
    text = edit("inputs: [u]", "inputs: [u, w]", edit("    - [0]\n    - [1]\n",
                                                      "    - [0, 0]\n    - [1, 1]\n"))
    text = edit("R: [1]", "R: [[2, 1], [0, 2]]", text)
    check(err(text), "cost.R", 13, "R must be symmetric: entry [0][1] = 1 but [1][0] = 0")


def test_Q_not_psd():
    # [[1, 2], [2, 1]] has eigenvalues 3 and -1 (hand calculation)
    check(err(edit("Q: [1, 1]", "Q: [[1, 2], [2, 1]]")), "cost.Q", 12,
          "Q must be symmetric positive semidefinite; its smallest eigenvalue is -1")


def test_Q_f_not_psd():
    check(err(edit("Q: [1, 1]", "Q: [1, 1]\n  Q_f: [1, -0.5]")), "cost.Q_f", 13,
          "Q_f must be symmetric positive semidefinite; its smallest eigenvalue is -0.5")


def test_Q_zero_and_semidefinite_are_accepted():
    m = load(edit("Q: [1, 1]", "Q: [[1, 1], [1, 1]]"))   # eigenvalues 0 and 2
    assert m.Q == sp.Matrix([[1, 1], [1, 1]])


@pytest.mark.parametrize("old,new,key,line,msg", [
    ("  order: 3", "  order: 0", "expansion.order", 15, "expansion.order (N) must be between 1 and 12, got 0"),
    ("  order: 3", "  order: 13", "expansion.order", 15, "must be between 1 and 12, got 13"),
    ("  order: 3", "  order: 2.5", "expansion.order", 15, "must be an integer between 1 and 12, got 2.5"),
    ("  order: 6", "  order: 0", "series.order", 17, "series.order (M) must be between 1 and 40, got 0"),
    ("  order: 6", "  order: 41", "series.order", 17, "must be between 1 and 40, got 41"),
])
def test_orders_out_of_range(old, new, key, line, msg):
    check(err(edit(old, new)), key, line, msg)


def test_expansion_point_length():
    check(err(edit("  order: 3", "  order: 3\n  point: [1]")), "expansion.point", 16,
          "expected a list of 2 numbers (one per state), got 1")


def test_expansion_point_values_are_exact():
    m = load(edit("  order: 3", "  order: 3\n  point: [0.1, pi/k]"))
    assert m.x_bar == (sp.Rational(1, 10), sp.pi / 2)


@pytest.mark.parametrize("states,key,msg", [
    ("[x, 2v]", "states[1]", "name '2v' is not an identifier"),
    ("[x, v.y]", "states[1]", "name 'v.y' is not an identifier"),
    ("[x, ẋ]", "states[1]", "name 'ẋ' is not ASCII"),
    ("[x, on]", "states[1]", "expected a name, got True (YAML reads yes/no/on/off"),
    ("[x, 1]", "states[1]", "expected a name, got 1"),
    ("[x, int]", "states[1]", "name 'int' is a C keyword or standard macro"),
    ("[x, 'NULL']", "states[1]", "name 'NULL' is a C keyword or standard macro"),
    ("[x, NULL]", "states[1]", "expected a name, got None (YAML reads null"),
    ("[x, lambda]", "states[1]", "name 'lambda' is a Python keyword"),
    ("[x, match]", "states[1]", "name 'match' is a Python keyword"),
    ("[x, pi]", "states[1]", "name 'pi' shadows the expression grammar"),
    ("[x, sqrt]", "states[1]", "name 'sqrt' shadows the expression grammar"),
    ("[x, " + "a" * 65 + "]", "states[1]", "is longer than 64 characters"),
    ("[]", "states", "states needs at least 1 name"),
    ("[" + ", ".join(f"s{i}" for i in range(65)) + "]", "states", "at most 64 states"),
])
def test_bad_state_names(states, key, msg):
    check(err(edit("states: [x, v]", f"states: {states}")), key, 2, msg)


def test_duplicate_names_across_sections():
    check(err(edit("inputs: [u]", "inputs: [x]")), "inputs[0]", 3,
          "duplicate name 'x': already used in states[0]")
    check(err(edit("  k: 2.0", "  v: 2.0")), "parameters.v", 5,
          "duplicate name 'v': already used in states[1]")
    check(err(edit("states: [x, v]", "states: [x, x]")), "states[1]", 2,
          "duplicate name 'x': already used in states[0]")


def test_t_is_reserved_for_parameters_only():
    check(err(edit("  k: 2.0", "  t: 2.0")), "parameters.t", 5,
          "parameter name 't' is reserved for the time variable")
    m = load(edit("states: [x, v]", "states: [t, v]", edit("-k*x", "-k*t")))
    assert m.F[1] == -2 * state_symbols(2)[0]


def test_user_names_that_look_internal_are_fine():
    m = load(edit("states: [x, v]", "states: [x1, x0]", edit("F: [v, -k*x]", "F: [x0, -k*x1]")))
    x0, x1 = state_symbols(2)       # user x1 is internal x0
    assert m.F == sp.Matrix([x1, -2 * x0])


@pytest.mark.parametrize("name,msg", [
    ("Demo", "name 'Demo' must match [a-z][a-z0-9_]*"),
    ("my-sys", "must match [a-z][a-z0-9_]*"),
    ("a" * 41, "name is longer than 40 characters"),
    ("while", "name 'while' is a C or Python keyword"),
    ("math", "would shadow the Python module 'math'"),
])
def test_bad_spec_name(name, msg):
    check(err(edit("name: demo", f"name: {name}")), "name", 1, msg)


def test_expression_limits():
    long = "+".join(["x"] * 10001)
    check(err(edit("F: [v, -k*x]", f"F: [v, '{long}']")), "dynamics.F[1]", 7,
          "expression is longer than 20000 characters")
    deep = "(" * 100 + "x" + ")" * 100
    check(err(edit("F: [v, -k*x]", f"F: [v, '{deep}']")), "dynamics.F[1]", 7,
          "expression nested deeper than 100 levels")
    many = "+".join(["x*v"] * 1700)
    check(err(edit("F: [v, -k*x]", f"F: [v, '{many}']")), "dynamics.F[1]", 7,
          "expression has more than 5000 nodes")
    check(err(edit("F: [v, -k*x]", "F: [v, '10**10**10']")), "dynamics.F[1]", 7,
          "exponent 10000000000 is too large")
    check(err(edit("F: [v, -k*x]", "F: [v, 1.0e+999]")), "dynamics.F[1]", 7,
          "number inf is not finite")       # a YAML float
    check(err(edit("F: [v, -k*x]", "F: [v, 1.0e999]")), "dynamics.F[1]", 7,
          "number 1.0e999 at column 1 is out of range")   # YAML 1.1: a string


def test_not_finite_and_not_real():
    check(err(edit("F: [v, -k*x]", "F: [v, 'x/0']")), "dynamics.F[1]", 7,
          "'x/0' is not finite")
    check(err(edit("F: [v, -k*x]", "F: [v, 'sqrt(-1)*x']")), "dynamics.F[1]", 7,
          "'sqrt(-1)*x' is not real")


@pytest.mark.parametrize("old,new,key,line,msg", [
    ("sample_time: 0.01", "sample_time: 0", "controller.sample_time", 19, "expected a number > 0, got 0"),
    ("sample_time: 0.01", "sample_time: .inf", "controller.sample_time", 19, "not finite"),
    ("sample_time: 0.01", "sample_time: fast", "controller.sample_time", 19, "unknown name 'fast'"),
    ("step_size: 1", "step_size: -1", "controller.step_size", 20, "expected a number > 0, got -1"),
    ("step_size: 1", "step_size: 1\n  tolerance: 0", "controller.tolerance", 21, "expected a number > 0"),
    ("step_size: 1", "step_size: 1\n  max_iterations: 0", "controller.max_iterations", 21,
     "max_iterations must be between 1 and 1000000000, got 0"),
    ("step_size: 1", "step_size: 1\n  max_iterations: 1000000001", "controller.max_iterations",
     21, "must be between 1 and 1000000000"),
    ("step_size: 1", "step_size: 1\n  algorithm: gauss", "controller.algorithm", 21,
     "algorithm must be one of simplified, series, newton, got 'gauss'"),
    ("step_size: 1", "step_size: 1\n  algorithm: newton\n  horizon: 0.0001", "controller.horizon", 22,
     "horizon must be >= sample_time"),
    ("step_size: 1", "step_size: 1\n  terminal: soft", "controller.terminal", 21,
     "terminal must be one of weight, hard, got 'soft'"),
    ("step_size: 1", "step_size: 1\n  newton_iterations: 0", "controller.newton_iterations", 21,
     "must be between 1 and 100"),
    ("step_size: 1", "step_size: 1\n  algorithm: newton\n  horizon: 0.01\n  intervals: 20", "controller.intervals", 23,
     "intervals must leave sub-intervals >= sample_time"),
    ("step_size: 1", "step_size: 1\n  algorithm: newton\n  jacobian_order: 9", "controller.jacobian_order", 22,
     "jacobian_order must be <= series.order (6), got 9"),
])
def test_controller_settings(old, new, key, line, msg):
    check(err(edit(old, new)), key, line, msg)


def test_numbers_as_yaml_strings_are_exact():
    # YAML 1.1 reads 1e-3 (no dot) as a string: it still means 1/1000
    m = load(edit("sample_time: 0.01", "sample_time: 1e-3", edit("  k: 2.0", "  k: 1e-3")))
    assert m.controller.sample_time == 0.001
    assert m.F[1] == -sp.Rational(1, 1000) * state_symbols(2)[0]


@pytest.mark.parametrize("value,msg", [
    ("abc", "parameter 'k' must be a number, got 'abc' (parameters cannot refer to names)"),
    ("[1, 2]", "expected a single value, got a list"),
    ("", "parameter 'k' must be a number, got None"),
    ("yes", "parameter 'k' must be a number, got True"),
])
def test_non_numeric_parameter(value, msg):
    check(err(edit("  k: 2.0", f"  k: {value}")), "parameters.k", 5, msg)


def test_dynamics_both_or_neither():
    check(err(edit("  F: [v, -k*x]", "  f: [v, u]\n  F: [v, -k*x]")), "dynamics", 7,
          "give either F and G, or f, not both")
    check(err(edit("  F: [v, -k*x]\n  G:\n    - [0]\n    - [1]\n", "  {}\n")), "dynamics", 7,
          "expected F and G (xdot = F(x) + G(x) u) or f")
    check(err(edit("  G:\n    - [0]\n    - [1]\n", "")), "dynamics", 7,
          "dynamics has F but no G")


def test_unknown_keys_list_known_ones():
    check(err(edit("cost:", "cots:")), "cots", 11,
          "unknown key 'cots' in the top level; known keys: name, description, states")
    check(err(edit("  R: [1]", "  RR: [1]")), "cost.RR", 13,
          "unknown key 'RR' in section 'cost'; known keys: Q, R, Q_f")


def test_missing_required_keys():
    check(err(edit("  step_size: 1\n", "")), "controller.step_size", 18,
          "missing required key 'controller.step_size'")
    check(err(edit("name: demo\n", "")), "name", 1, "missing required key 'name'")
    check(err(edit("  R: [1]\n", "")), "cost.R", 11, "missing required key 'cost.R'")


def test_duplicate_key():
    check(err(edit("  R: [1]", "  R: [1]\n  R: [2]")), "cost.R", 14,
          "duplicate key 'R' (first given at line 13)")


def test_yaml_bombs_and_tags_are_rejected():
    bomb = "a: &a [x, x]\nb: &b [*a, *a]\nc: [*b, *b]\n"
    e = err(bomb)
    assert e.file == FILE and e.line == 1 and "anchors (&name) are not allowed" in e.reason
    e = err(edit("states: [x, v]", "states: [x, *v]"))
    assert e.line == 2 and "aliases (*name) are not allowed" in e.reason
    check(err(edit("F: [v, -k*x]", "F: [v, !!python/object/apply:os.system ['true']]")),
          "dynamics.F[1]", 7, "YAML tag 'tag:yaml.org,2002:python/object/apply:os.system'"
          " is not allowed")
    check(err(edit("F: [v, -k*x]", "F: [v, !!python/name:os.system x]")),
          "dynamics.F[1]", 7, "YAML tag 'tag:yaml.org,2002:python/name:os.system' is not")
    check(err(edit("F: [v, -k*x]", "F: [v, 2001-12-14]")), "dynamics.F[1]", 7,
          "a YAML timestamp value is not allowed here; quote it")


@pytest.mark.parametrize("text,line,msg", [
    ("", None, "spec is empty"),
    ("[1, 2]\n", 1, "expected a mapping"),
    ("name: [\n", 2, "not valid YAML"),
])
def test_not_a_spec(text, line, msg):
    e = err(text)
    assert e.file == FILE and e.line == line and msg in e.reason


@pytest.mark.parametrize("extra,key,line,msg", [
    ("  reference: [sin(t)]", "validation.reference", 22,
     "expected a list of 2 expressions of t (one per state), got 1"),
    ("  reference: [sin(t), x]", "validation.reference[1]", 22,
     "unknown name 'x' in 'x'; allowed here: k, t"),
    ("  radius: -1", "validation.radius", 22, "expected a number >= 0, got -1"),
    ("  radius: [1, 2, 3]", "validation.radius", 22, "expected a list of 2 numbers"),
    ("  samples: 0", "validation.samples", 22, "validation.samples must be between 1"),
    ("  duration: 0", "validation.duration", 22, "expected a number > 0, got 0"),
    ("  tolerances: {closed_loop: 0}", "validation.tolerances.closed_loop", 22,
     "expected a number > 0"),
    ("  seeds: 1", "validation.seeds", 22, "unknown key 'seeds' in section 'validation'"),
])
def test_validation_section_errors(extra, key, line, msg):
    check(err(BASE + "validation:\n" + extra + "\n"), key, line, msg)


def test_validation_section_values():
    m = load(BASE + "validation:\n  radius: [0.1, 0.3]\n  samples: 3\n  seed: 7\n"
             "  duration: 2\n  reference: [k*sin(t), 0]\n  tolerances: {series: 1e-6}\n")
    v = m.validation
    assert (v.radius, v.samples, v.seed, v.duration) == ((0.1, 0.3), 3, 7, 2.0)
    # parameters are substituted into the reference: only t stays free
    assert expr.names(v.reference[0]) == {"t"}
    assert expr.evaluate(v.reference[0], {"t": 0.5}, FLOAT_LIB) == pytest.approx(2 * math.sin(0.5))
    assert v.tolerance("series", 1.0) == 1e-6 and v.tolerance("model", 1.0) == 1.0


def test_file_errors(tmp_path):
    with pytest.raises(SpecError, match="cannot read spec"):
        load_spec(tmp_path / "missing.yaml")
    bad = tmp_path / "bin.yaml"
    bad.write_bytes(b"name: \xff\n")
    with pytest.raises(SpecError, match="not UTF-8"):
        load_spec(bad)


# --- property tests: hostile input never runs code ----------------------------------

HOSTILE = [
    "__import__('os').system('touch {canary}')",
    "open('{canary}', 'w')",
    "().__class__.__bases__[0].__subclasses__()",
    "lambda: __import__('os').system('touch {canary}')",
    "f'{{__import__(\"os\").system(\"touch {canary}\")}}'",
    "exec('import os; os.system(\"touch {canary}\")')",
    "eval('1')", "x if v else 1", "[x for x in ()]", "x; import os", "x.__class__",
    "Symbol('x')", "x == v", "x @ v", "x % v", "x // v", "not x", "x and v", "~x",
    "1_000", "0x10", "1j", "S('x')", "Integer(1)", "N", "E", "I", "oo", "zoo",
]

_atoms = st.sampled_from(["x", "v", "k", "pi", "1", "0.5", "2.0e-3", "u", "w", "t"])


@st.composite
def _grammar(draw, depth=0):
    if depth > 3 or draw(st.booleans()):
        return draw(_atoms)
    kind = draw(st.sampled_from(["bin", "neg", "call", "paren"]))
    if kind == "bin":
        op = draw(st.sampled_from(["+", "-", "*", "/", "**"]))
        return f"{draw(_grammar(depth + 1))} {op} {draw(_grammar(depth + 1))}"
    if kind == "neg":
        return "-" + draw(_grammar(depth + 1))
    if kind == "paren":
        return "(" + draw(_grammar(depth + 1)) + ")"
    fn = draw(st.sampled_from(sorted(expr.FUNCTIONS) + ["foo", "eval"]))
    nargs = draw(st.integers(0, 3))
    return f"{fn}({', '.join(draw(_grammar(depth + 1)) for _ in range(nargs))})"


_junk = st.text(alphabet=st.characters(codec="utf-8"), max_size=12)
_expr_text = st.one_of(
    _grammar(),
    st.tuples(_grammar(), _junk, _grammar()).map("".join),
    st.sampled_from(HOSTILE),
    _junk,
)


def _hostile(tmp_path, text: str) -> str:
    return text.replace("{canary}", str(tmp_path / "CANARY"))


@settings(max_examples=200, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(text=_expr_text, slot=st.sampled_from(["F", "G", "Q", "ts", "param"]))
def test_random_expressions_in_spec(tmp_path, text, slot):
    canary = tmp_path / "CANARY"
    text = _hostile(tmp_path, text)
    quoted = yaml.safe_dump(text, default_style='"').strip()  # any text as a YAML string
    slots = {"F": ("F: [v, -k*x]", f"F: [v, {quoted}]"),
             "G": ("- [1]", f"- [{quoted}]"),
             "Q": ("Q: [1, 1]", f"Q: [1, {quoted}]"),
             "ts": ("sample_time: 0.01", f"sample_time: {quoted}"),
             "param": ("k: 2.0", f"k: {quoted}")}
    spec = edit(*slots[slot])
    try:
        m = load_spec_text(spec, FILE)
        assert isinstance(m, Model)
    except SpecError as e:
        assert e.file == FILE and e.line is not None and e.reason
    assert not canary.exists()


_yaml_scalar = st.one_of(st.none(), st.booleans(), st.integers(-10 ** 6, 10 ** 6),
                         st.floats(allow_nan=True), _expr_text)
_yaml_value = st.recursive(_yaml_scalar, lambda inner: st.one_of(
    st.lists(inner, max_size=4),
    st.dictionaries(st.sampled_from(["F", "G", "f", "Q", "R", "order", "point",
                                     "sample_time", "step_size", "x", "junk"]), inner,
                    max_size=4)), max_leaves=12)
_top = st.dictionaries(
    st.sampled_from(["name", "states", "inputs", "parameters", "dynamics", "cost",
                     "expansion", "series", "controller", "validation"]),
    _yaml_value, max_size=11)


@settings(max_examples=200, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(doc=_top, base=st.booleans())
def test_random_yaml_documents(tmp_path, doc, base):
    canary = tmp_path / "CANARY"
    if base:   # perturb a valid spec, so that deep sections get reached
        data = yaml.safe_load(BASE)
        data.update(doc)
    else:
        data = doc
    text = _hostile(tmp_path, yaml.safe_dump(data, allow_unicode=True))
    try:
        assert isinstance(load_spec_text(text, FILE), Model)
    except SpecError as e:
        assert e.file == FILE and e.reason
    assert not canary.exists()


@settings(max_examples=200, deadline=None)
@given(text=st.text(max_size=300))
def test_random_text(text):
    try:
        assert isinstance(load_spec_text(text, FILE), Model)
    except SpecError as e:
        assert e.file == FILE and e.reason
    except GdnmpcError as e:  # pragma: no cover - would be a wrong error type
        pytest.fail(f"not a SpecError: {e!r}")


def test_docs_example_is_a_valid_spec():
    """The annotated example in docs/spec-format.md loads and is the shipped pendulum."""
    import re
    doc = (SPECS_DIR.parent / "docs" / "spec-format.md").read_text()
    block = re.search(r"```yaml\n(.*?)```", doc, re.S).group(1)
    m = load_spec_text(block, "spec-format.md")
    ref = load_spec(SPECS_DIR / "damped_pendulum.yaml")
    assert (m.F, m.G, m.R, m.taylor_order, m.series_order) == (
        ref.F, ref.G, ref.R, ref.taylor_order, ref.series_order)
    assert m.validation.tolerances == (("closed_loop", 0.5),)
    assert m.validation.initial_state == (0.1, 0.0) and m.validation.starts == 2
    assert m.validation.budget == 120.0


def test_unknown_tolerance_key_is_rejected_at_load_time():
    text = (SPECS_DIR / "coupled_tanks.yaml").read_text()
    text = text.replace("validation:\n", "validation:\n  tolerances: {seires: 1.0e-9}\n", 1)
    with pytest.raises(SpecError) as err:
        load_spec_text(text, "tanks.yaml")
    msg = str(err.value)
    assert "tanks.yaml:" in msg and "validation.tolerances" in msg and "seires" in msg and "series_total" in msg


def test_nmpc_horizon_must_be_an_integer_in_range():
    text = (SPECS_DIR / "coupled_tanks.yaml").read_text()
    for bad, shown in (("0", "got 0"), ("1001", "got 1001"), ("2.5", "got 2.5"), ("ten", "got 'ten'")):
        with pytest.raises(SpecError) as err:
            load_spec_text(text.replace("validation:\n", f"validation:\n  nmpc_horizon: {bad}\n", 1),
                           "tanks.yaml")
        msg = str(err.value)
        assert "tanks.yaml:" in msg and "validation.nmpc_horizon" in msg, msg
        assert "between 1 and 1000" in msg and shown in msg, msg
    ok = load_spec_text(text.replace("validation:\n", "validation:\n  nmpc_horizon: 1000\n", 1), "t.yaml")
    assert ok.validation.nmpc_horizon == 1000


# --- algorithm newton: settings combinations compile would refuse are refused here ----

NEWTON = edit("step_size: 1", "step_size: 1\n  algorithm: newton\n  horizon: 10")   # lines 21, 22
BOX = "constraints: {u_min: [-1], u_max: [1]}\n"
RUNTIME = ("parameters:\n  k: 2.0", "parameters:\n  k: {value: 2.0, runtime: true}")


@pytest.mark.parametrize("extra,tail,key,line,msg", [
    ("\n  shooting: multiple\n  intervals: 20\n  nodes: 3", "", "controller.nodes", 25,
     "nodes = 3 must divide controller.intervals = 20"),
    ("\n  intervals: 20\n  nodes: 3", "", "controller.nodes", 24,      # auto may pick multiple
     "nodes = 3 must divide controller.intervals = 20"),
])
def test_newton_combinations_are_refused_by_the_loader(extra, tail, key, line, msg):
    check(err(edit("horizon: 10", "horizon: 10" + extra, NEWTON) + tail), key, line, msg)


def test_newton_multiple_shooting_with_runtime_parameters_loads():
    text = edit(*RUNTIME, edit("horizon: 10", "horizon: 10\n  shooting: multiple", NEWTON))
    assert load(text).controller.shooting == "multiple"


@pytest.mark.parametrize("extra,tail", [
    ("\n  jacobian_order: 6", BOX),                       # = series.order: the exact Jacobian
    ("\n  jacobian_order: 3", BOX),                       # an inexact Jacobian with the box
    ("\n  shooting: single\n  jacobian_order: 3", ""),
    ("\n  shooting: multiple\n  intervals: 20\n  nodes: 4", ""),
    ("\n  shooting: auto", BOX),                          # auto picks multiple (below)
    ("\n  shooting: single\n  nodes: 3\n  intervals: 20", ""),   # nodes: multiple shooting's only
    ("\n  shooting: multiple\n  nodes: 4\n  intervals: 20", BOX),   # multiple shooting with the box
])
def test_newton_combinations_that_are_built_load(extra, tail):
    load(edit("horizon: 10", "horizon: 10" + extra, NEWTON) + tail)


def test_auto_shooting_never_picks_a_refused_combination():
    """rho T of the demo oscillator over 10 s is above the multiple-shooting threshold, so
    auto picks multiple, with a box and with runtime parameters too (both are built), and
    says nothing."""
    import warnings

    import numpy as np

    from gdnmpc_gen import program
    # rho = the largest |eigenvalue| of [[A, -B R^-1 B'], [-Q, -A']] at x = 0 (by hand: A =
    # [[0, 1], [-k, 0]], B = [0, 1]', Q = I, R = 1, k = 2), independent of program's SymPy
    A = np.array([[0.0, 1.0], [-2.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    H = np.block([[A, -B @ B.T], [-np.eye(2), -A.T]])
    rho_t = 10 * max(abs(np.linalg.eigvals(H)))
    assert rho_t > program.MULTIPLE_SHOOTING_RATE
    text = edit("horizon: 10", "horizon: 10\n  intervals: 20", NEWTON)
    with warnings.catch_warnings():
        warnings.simplefilter("error", program.ShootingNote)   # none without a refused setting
        assert dict(program.build(load(text)).settings)["shooting"] == "multiple"
    for variant in (text + BOX, edit(*RUNTIME, text)):
        with warnings.catch_warnings():
            warnings.simplefilter("error", program.ShootingNote)
            s = dict(program.build(load(variant)).settings)
        assert s["shooting"] == "multiple" and 20 % s["nodes"] == 0 and s["nodes"] > 1
