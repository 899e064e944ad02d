"""taylor.py against SymPy's own univariate series, hand expansions and the remainder bound."""

import math
import sys
from pathlib import Path

import pytest
import sympy as sp

sys.path.insert(0, str(Path(__file__).parent))
from models import make_model, pendulum_model  # noqa: E402

from gdnmpc_gen import taylor  # noqa: E402
from gdnmpc_gen.errors import SpecError  # noqa: E402
from gdnmpc_gen.model import Origin, state_symbols  # noqa: E402

x0, x1 = state_symbols(2)


def test_polynomial_of_degree_at_most_n_is_unchanged():
    p = 3 * x0 ** 2 * x1 - x1 / 7 + sp.Rational(5, 2)
    for N in (3, 4, 8):
        out = taylor.taylor_polynomial(p, (x0, x1), (1, -2), N)
        assert sp.expand(out - p) == 0


def test_polynomial_above_n_drops_exactly_the_high_degree_terms_in_x_minus_xbar():
    p = x0 ** 3 * x1
    # around (1, 0): x0 = 1 + d0, x1 = d1: (1 + d0)^3 d1 = d1 + 3 d0 d1 + 3 d0^2 d1 + d0^3 d1
    out = taylor.taylor_polynomial(p, (x0, x1), (1, 0), 2)
    d0 = x0 - 1
    assert sp.expand(out - (x1 + 3 * d0 * x1)) == 0


@pytest.mark.parametrize("f", [sp.sin, sp.cos, sp.exp, sp.atan])
def test_univariate_matches_sympy_series(f):
    a = sp.Rational(3, 10)
    ref = sp.series(f(x0), x0, a, 7).removeO()
    out = taylor.taylor_polynomial(f(x0), (x0,), (a,), 6)
    for xv in (0.1, 0.3, 0.55):
        assert float(out.subs(x0, xv)) == pytest.approx(float(ref.subs(x0, xv)), rel=1e-14, abs=1e-15)


def test_multivariate_product_matches_hand_expansion():
    # exp(x0) cos(x1) at 0, total degree 3: 1 + x0 + x0^2/2 - x1^2/2 + x0^3/6 - x0 x1^2/2
    out = taylor.taylor_polynomial(sp.exp(x0) * sp.cos(x1), (x0, x1), (0, 0), 3)
    hand = 1 + x0 + x0 ** 2 / 2 - x1 ** 2 / 2 + x0 ** 3 / 6 - x0 * x1 ** 2 / 2
    for p in [(0.1, 0.2), (-0.3, 0.05)]:
        sub = {x0: p[0], x1: p[1]}
        assert float(out.subs(sub)) == pytest.approx(float(hand.subs(sub)), rel=1e-15)


@pytest.mark.parametrize("expr, point", [
    (sp.log(x0), (0, 0)), (sp.sqrt(x0), (0, 0)), (sp.Abs(x1), (0, 0)),
    (sp.acos(x0), (1, 0)), (1 / x0, (0, 0)), (sp.log(x0), (-1, 0)),
])
def test_not_analytic_at_xbar_is_a_spec_error_naming_the_entry(expr, point):
    m = make_model([expr, 0], [[1], [1]], x_bar=list(point), N=2)
    m = m.__class__(**{**m.__dict__, "origins": ((("F", 0), Origin("dynamics.F[0]", 7)),)})
    with pytest.raises(SpecError) as err:
        taylor.expand_model(m)
    msg = str(err.value)
    assert "dynamics.F[0]" in msg and ":7" in msg and "not analytic" in msg


def test_pendulum_model_error_falls_with_n_within_the_taylor_remainder():
    theta = 0.6  # a fixed point away from x-bar = 0
    errors = []
    for N in range(1, 8):
        m = pendulum_model(N=N)
        F, _ = taylor.expand_model(m)
        th, om = m.x
        sub = {th: theta, om: 0.4}
        err = abs(float(F[1].subs(sub)) - float(m.F[1].subs(sub)))
        errors.append(err)
        # Lagrange remainder of (g/l) sin: |.| <= (g/l) theta^(N+1) / (N+1)!
        assert err <= 19.62 * theta ** (N + 1) / math.factorial(N + 1) * (1 + 1e-12)
    # sin has only odd terms: the error falls at every odd N and stays at even N
    for N in (1, 3, 5):
        assert errors[N + 1] < 0.2 * errors[N - 1]
    assert errors[-1] < 1e-5


def test_high_power_polynomial_is_truncated_without_expanding_it():
    """(x0 + ... + x9)**40 would expand to C(49, 9) ~ 2e9 terms; the derivative path
    gives the truncated polynomial directly. At x-bar = 1/10 each: s = 1 + d, d = sum dx,
    so the Taylor polynomial of order 2 is 1 + 40 d + 780 d^2 (binomial, by hand)."""
    xs = state_symbols(10)
    s = sum(xs)
    out = taylor.taylor_polynomial(s ** 40, xs, (sp.Rational(1, 10),) * 10, 2)
    d = s - 1
    assert sp.expand(out - (1 + 40 * d + 780 * d ** 2)) == 0


def test_expansion_too_large_is_a_spec_error_naming_the_entry():
    xs = state_symbols(40)
    m = make_model([sp.sin(sum(xs))] + [0] * 39, [[1]] * 40, N=6)
    m = m.__class__(**{**m.__dict__, "origins": ((("F", 0), Origin("dynamics.F[0]", 9)),)})
    with pytest.raises(SpecError) as err:
        taylor.expand_model(m)
    msg = str(err.value)
    assert "dynamics.F[0]" in msg and ":9" in msg and "too large" in msg and "40 states to order 6" in msg


def test_runtime_parameters_stay_in_the_coefficients():
    """sin(l x)/m to order 3 at 0 is l x / m - l^3 x^3 / (6 m) (by hand); at x-bar = 1 the
    coefficients are sin(l)/m, l cos(l)/m, ...: kept as expressions of the symbols."""
    x0 = sp.Symbol("x0", real=True)
    m, l = sp.symbols("p0 p1", real=True)
    out = taylor.taylor_polynomial(sp.sin(l * x0) / m, (x0,), (0,), 3, frozenset({m, l}))
    assert sp.simplify(out - (l * x0 / m - l ** 3 * x0 ** 3 / (6 * m))) == 0
    out1 = taylor.taylor_polynomial(sp.sin(l * x0) / m, (x0,), (1,), 1, frozenset({m, l}))
    assert sp.simplify(out1 - (sp.sin(l) / m + l * sp.cos(l) / m * (x0 - 1))) == 0
    with pytest.raises(taylor.NotAnalytic):  # a symbol that is not a runtime parameter
        taylor.taylor_polynomial(sp.sin(l * x0) / m, (x0,), (1,), 1)
