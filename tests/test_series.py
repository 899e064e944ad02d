"""series.py: the recurrence kernel against SymPy's own series (repeated differentiation
of the ODE) and against CasADi cvodes integration of the truncated PMP equations."""

import dataclasses
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import sympy as sp

sys.path.insert(0, str(Path(__file__).parent))
from casadi_util import integrate  # noqa: E402
from models import make_model, pendulum_model, quaternion_model  # noqa: E402

from gdnmpc_gen import interp, ir, pmp, program, taylor  # noqa: E402
from gdnmpc_gen.model import state_symbols  # noqa: E402
from gdnmpc_gen.spec import load_spec  # noqa: E402


def _truncated_pmp(model):
    F, G = taylor.expand_model(model)
    p = pmp.derive(model, F, G)
    xdot, lamdot = p.closed()
    return p, list(p.x + p.lam), list(xdot + lamdot)


def _lie_coefficients(symbols, rhs, point, order):
    """Taylor coefficients y_k = y^(k)(0) / k! by repeated differentiation of y' = f(y)."""
    f = [sp.Poly(sp.expand(e), *symbols) for e in rhs]
    coefs = [np.array([float(v) for v in point])]
    D = [sp.Poly(s, *symbols) for s in symbols]
    for k in range(1, order + 1):
        D = [sum((d.diff(s) * fs for s, fs in zip(symbols, f)), sp.Poly(0, *symbols)) for d in D]
        coefs.append(np.array([float(d.eval(tuple(point))) for d in D]) / math.factorial(k))
    return np.array(coefs)


def _two_state_cubic():
    a, b = state_symbols(2)
    return make_model([b, -a - a ** 3 / 3 + a * b], [[a / 2], [1 + a * b]], N=3, M=6,
                      Q=sp.Matrix([[2, sp.Rational(1, 2)], [sp.Rational(1, 2), 1]]), R=[[3]])


@pytest.mark.parametrize("make, x0, lam0", [
    (_two_state_cubic, [0.3, -0.2], [0.5, -0.4]),
    (lambda: pendulum_model(N=5, M=6, x_bar=[sp.Rational(3, 10), 0]), [0.5, 0.25], [0.3, 1.1]),
])
def test_coefficients_match_repeated_differentiation(make, x0, lam0):
    model = make()
    p, syms, rhs = _truncated_pmp(model)
    P = program.build(model)
    out = interp.run_series(P.series, x0, lam0)
    ref = _lie_coefficients(syms, rhs, list(x0) + list(lam0), model.series_order)
    got = np.hstack([out["a"], out["b"]])
    scale = np.maximum(1.0, np.abs(ref))
    assert np.max(np.abs(got - ref) / scale) <= 1e-12
    # the input series is the series of u* = -R^-1 G~^T(x(t)) lam(t)
    u_sym = sp.Matrix(p.u_star)
    t = 1e-3
    x_t = interp.evaluate_series(out["a"], t)
    l_t = interp.evaluate_series(out["b"], t)
    u_t = np.array([float(e.xreplace({**dict(zip(p.x, x_t)), **dict(zip(p.lam, l_t))})) for e in u_sym])
    assert np.allclose(interp.evaluate_series(out["c"], t), u_t, rtol=1e-12, atol=1e-15)


QUAD_SPEC = Path(__file__).resolve().parents[1] / "specs" / "quadrotor_attitude.yaml"


def _quadrotor(M):
    """specs/quadrotor_attitude.yaml with series order M."""
    return dataclasses.replace(load_spec(QUAD_SPEC), series_order=M)


def test_quadrotor_series_at_ts_matches_cvodes_and_error_falls_with_m():
    base = load_spec(QUAD_SPEC)
    x0 = np.array([0.9, 0.3, -0.2, 0.25]); x0 /= np.linalg.norm(x0)
    lam0 = np.array([40.0, -120.0, 90.0, 60.0])  # inputs of a few rad/s
    p, syms, rhs = _truncated_pmp(base)
    Ts = base.controller.sample_time
    assert Ts == 0.001
    y_ts = integrate(syms, rhs, np.r_[x0, lam0], Ts, tol=1e-13)
    for M in (6, 8):
        P = program.build(_quadrotor(M))
        out = interp.run_series(P.series, x0, lam0)
        y = np.r_[interp.evaluate_series(out["a"], Ts), interp.evaluate_series(out["b"], Ts)]
        assert np.linalg.norm(y - y_ts) / np.linalg.norm(y_ts) <= 1e-10
    # the truncation error falls with M (measured at 20 Ts, where it is above round-off)
    T = 40 * Ts
    y_T = integrate(syms, rhs, np.r_[x0, lam0], T, tol=1e-13)
    errs = []
    for M in (2, 4, 6, 8):
        P = program.build(_quadrotor(M))
        out = interp.run_series(P.series, x0, lam0)
        y = np.r_[interp.evaluate_series(out["a"], T), interp.evaluate_series(out["b"], T)]
        errs.append(np.linalg.norm(y - y_T) / np.linalg.norm(y_T))
    assert all(e2 < 0.1 * e1 for e1, e2 in zip(errs, errs[1:])), errs


def _muls(k):
    return sum(isinstance(s, ir.Mul) for s in k.body)


def test_structure_makes_smaller_programs():
    a, b, c = state_symbols(3)
    lin_G = [[1 + a, b], [c, 2 - a], [a + b, 1]]
    const_G = [[1, 0], [0, 2], [1, 1]]
    cubic_F = [b * c, a ** 2 - c, a * b * c]
    full_R = sp.Matrix([[2, 1], [1, 3]])
    P_full = program.build(make_model(cubic_F, lin_G, R=full_R, M=8))
    P_zero_F = program.build(make_model([0, 0, 0], lin_G, R=full_R, M=8))
    P_const_G = program.build(make_model([0, 0, 0], const_G, R=full_R, M=8))
    P_diag_R = program.build(make_model([0, 0, 0], lin_G, R=sp.diag(2, 3), M=8))
    f = lambda P: ir.flops(P.series)
    assert f(P_zero_F) < f(P_full)
    assert _muls(P_const_G.series) == 0 and f(P_const_G) < f(P_zero_F) / 3
    assert f(P_diag_R) < f(P_zero_F)
    assert ir.flops(P_diag_R.kernel("control")) < ir.flops(P_zero_F.kernel("control"))


def test_series_cost_grows_as_m_squared_and_code_size_is_independent_of_m():
    sizes, costs = [], []
    for M in (4, 8, 16):
        P = program.build(quaternion_model(M=M))
        sizes.append(ir.size(P.series))
        costs.append(ir.flops(P.series))
    assert sizes[0] == sizes[1] == sizes[2]
    # Cauchy products dominate: doubling M at most ~quadruples the flops
    assert costs[2] / costs[1] < 4.2 and costs[1] / costs[0] < 4.2
