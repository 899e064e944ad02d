"""pmp.py against the paper's explicit formulas (3)-(4) and the true flow (CasADi cvodes)."""

import sys
from pathlib import Path

import numpy as np
import pytest
import sympy as sp

sys.path.insert(0, str(Path(__file__).parent))
from casadi_util import integrate  # noqa: E402
from models import make_model, quaternion_model  # noqa: E402

from gdnmpc_gen import interp, pmp, program, taylor  # noqa: E402
from gdnmpc_gen.model import state_symbols  # noqa: E402


def _random_system():
    """Non-trivial polynomial F, G (3 states, 2 inputs), full R, non-diagonal Q."""
    a, b, c = state_symbols(3)
    F = [b - a ** 2 / 3, a * c - c, 2 * a * b + c ** 3]
    G = [[1 + b ** 2, c], [a * b, 2 - a], [c, a + b * c]]
    Q = sp.Matrix([[2, 1, 0], [1, 3, 1], [0, 1, 1]])
    R = sp.Matrix([[4, 1], [1, 2]])
    return make_model(F, G, Q=Q, R=R, N=3)


def test_pmp_matches_explicit_formulas_3_4():
    m = _random_system()
    F, G = taylor.expand_model(m)
    p = pmp.derive(m, F, G)
    xdot, lamdot = p.closed()
    X, L = sp.Matrix(p.x), sp.Matrix(p.lam)
    Rinv = sp.Matrix(m.R).inv()
    Mx = G * Rinv * G.T
    # eq. (3): xdot = F - G R^-1 G^T lam
    ref_x = F - Mx * L
    # eq. (4): lamdot = -Q x - dF/dx^T lam + [lam^T dG/dx_i R^-1 G^T lam]_i
    JF = F.jacobian(X)
    ref_l = -sp.Matrix(m.Q) * X - JF.T * L + sp.Matrix(
        [(L.T * G.diff(xi) * Rinv * G.T * L)[0, 0] for xi in p.x])
    for i in range(3):
        assert sp.expand(xdot[i] - ref_x[i]) == 0
        assert sp.expand(lamdot[i] - ref_l[i]) == 0
    # u* of eq. (5)
    ref_u = -Rinv * G.T * L
    assert all(sp.expand(p.u_star[j] - ref_u[j]) == 0 for j in range(2))


def test_m_is_g_rinv_gt_and_symmetric():
    m = _random_system()
    F, G = taylor.expand_model(m)
    p = pmp.derive(m, F, G)
    Mx = p.M()
    assert Mx.shape == (3, 3)
    assert sp.expand(Mx - Mx.T) == sp.zeros(3, 3)


def _exact_phi(model, x0, lam0, T):
    """x(T) of the exact PMP flow (3)-(4) of the ORIGINAL model, integrated by cvodes."""
    F, G = model.F, model.G
    p = pmp.derive(model, F, G)
    xdot, lamdot = p.closed()
    y = integrate(p.x + p.lam, xdot + lamdot, np.r_[x0, lam0], T)
    return y[: model.nx]


@pytest.mark.parametrize("which", ["quaternion", "random"])
def test_corrected_descent_lowers_j_and_the_papers_literal_sign_raises_it(which):
    model = quaternion_model() if which == "quaternion" else _random_system()
    P = program.build(model)
    n = model.nx
    rng = np.random.default_rng(3)
    T = 0.05
    if which == "quaternion":
        x0 = np.array([0.96, 0.2, -0.1, 0.15]); x0 /= np.linalg.norm(x0)
        x_ref = np.array([0.9, 0.3, 0.2, -0.1]); x_ref /= np.linalg.norm(x_ref)
    else:
        x0 = rng.uniform(-0.2, 0.2, n)
        x_ref = x0 + rng.uniform(-0.1, 0.1, n)
    lam = rng.uniform(-0.5, 0.5, n)
    Qf = np.array(model.Q_f, dtype=float)

    def J(l):
        e = _exact_phi(model, x0, l, T) - x_ref
        return float(e @ Qf @ e)

    x_f = _exact_phi(model, x0, lam, T)
    d = interp.run_kernel(P.kernel("descent"), x_o=x0, x_f=x_f, x_ref=x_ref)["d"]
    h = 1e-2 / np.linalg.norm(d)
    J0 = J(lam)
    assert J(lam + h * d) < J0          # corrected: lam + mu M Q_f (x_f - x_ref)
    assert J(lam - h * d) > J0          # the paper's literal lam - mu grad
