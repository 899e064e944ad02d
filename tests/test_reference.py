"""The CasADi reference against closed forms: it is what every other check trusts."""

from __future__ import annotations

import math
from types import SimpleNamespace

import casadi as ca
import numpy as np
import pytest

from gdnmpc_gen.errors import GdnmpcError
from gdnmpc_gen.validate.reference import (
    CasadiReferenceError, Shooter, ShootingNotConverged, System, fold, plant_integrator,
    taylor_expand,
)


def expm(A: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring a 30-term Taylor series (no CasADi)."""
    norm = np.max(np.sum(np.abs(A), axis=1))
    s = max(0, int(math.ceil(math.log2(norm / 0.25))) if norm > 0.25 else 0)
    B = A / 2.0 ** s
    E = np.eye(A.shape[0])
    term = np.eye(A.shape[0])
    for k in range(1, 30):
        term = term @ B / k
        E = E + term
    for _ in range(s):
        E = E @ E
    return E


def linear_system(A, B, Q, R):
    n = A.shape[0]
    x = ca.SX.sym("x", n)
    return System(x, ca.DM(A) @ x, ca.SX(ca.DM(B)), Q, R)


def random_linear(seed, n=3, m=2):
    rng = np.random.default_rng(seed)
    A = 0.5 * rng.standard_normal((n, n))
    B = rng.standard_normal((n, m))
    L = rng.standard_normal((n, n))
    Q = 0.3 * L @ L.T
    R = np.diag(rng.uniform(0.5, 2.0, m))
    return A, B, Q, R, rng


def hamiltonian_lam(A, B, Q, R, x_o, x_f, T):
    """lam_o of the linear TPBVP from the Hamiltonian state-transition matrix."""
    n = A.shape[0]
    S = B @ np.linalg.inv(R) @ B.T
    H = np.block([[A, -S], [-Q, -A.T]])
    Phi = expm(H * T)
    return np.linalg.solve(Phi[:n, n:], x_f - Phi[:n, :n] @ x_o)


def test_expm_helper_matches_a_rotation():
    # exp([[0, w], [-w, 0]] t) is a rotation by w t: a closed form for the helper itself
    w, t = 2.3, 1.7
    R = expm(np.array([[0, w], [-w, 0]]) * t)
    c, s = math.cos(w * t), math.sin(w * t)
    assert np.allclose(R, [[c, s], [-s, c]], atol=1e-14, rtol=0)


def test_linear_tpbvp_single_shooting_matches_hamiltonian_transition():
    A, B, Q, R, rng = random_linear(1)
    sh = Shooter(linear_system(A, B, Q, R))
    x_o, x_f, T = rng.standard_normal(3), rng.standard_normal(3), 0.8
    sol = sh.solve_tpbvp(x_o, x_f, T)
    lam_ref = hamiltonian_lam(A, B, Q, R, x_o, x_f, T)
    assert np.max(np.abs(sol.lam_o - lam_ref)) <= 1e-9 * max(1.0, np.max(np.abs(lam_ref)))
    assert sol.residual <= 1e-10 * max(1.0, np.max(np.abs(x_f)))
    assert sol.segments == 1


def test_linear_tpbvp_multiple_shooting_matches_hamiltonian_transition():
    """Tolerances from the integrator's error, not from one machine's rounding. cvodes at
    reltol = abstol = 1e-12 makes local errors of relative size ~1e-12, carried to T by the
    transition matrix: a global error eps_int ~ 1e-12 |e^{HT}|_inf max_t |z(t)| (here 3.7e-9).
    The solver converges on the segments' defects, then re-measures phi(lam_o) - x_f by one
    integration over the whole horizon: two integrations' errors, a floor ~2 eps_int. Its
    default 1e-10 max(1, |x_f|) = 1.5e-10 lies below that floor (met here on one machine by
    cancellation, missed by 5.3e-10 on another, where LAPACK's lstsq step differs in the
    last bits), so tol = 10 x the floor. lam_o is then within |Phi_12^-1|_inf (residual +
    2 eps_int) of the closed form (x_f = Phi_11 x_o + Phi_12 lam_o), doubled for margin."""
    A, B, Q, R, rng = random_linear(2)
    n = 3
    sh = Shooter(linear_system(A, B, Q, R))
    x_o, x_f, T = rng.standard_normal(3), rng.standard_normal(3), 3.0
    lam_ref = hamiltonian_lam(A, B, Q, R, x_o, x_f, T)
    H = np.block([[A, -B @ np.linalg.inv(R) @ B.T], [-Q, -A.T]])
    Phi = expm(H * T)
    z_max = max(np.max(np.abs(expm(H * t) @ np.r_[x_o, lam_ref])) for t in np.linspace(0.0, T, 61))
    eps_int = 1e-12 * np.linalg.norm(Phi, np.inf) * z_max
    tol = 10.0 * 2.0 * eps_int / max(1.0, np.max(np.abs(x_f)))
    sol = sh.solve_tpbvp(x_o, x_f, T, segments=4, tol=tol)
    assert sol.segments == 4
    lam_tol = 2.0 * np.linalg.norm(np.linalg.inv(Phi[:n, n:]), np.inf) * (sol.residual + 2.0 * eps_int)
    assert np.max(np.abs(sol.lam_o - lam_ref)) <= lam_tol


def test_linear_tpbvp_with_q_zero_matches_controllability_gramian():
    # Q = 0: lam(t) = e^{-A't} lam_o, and x_f - e^{AT} x_o = -W(T) e^{-A'T} lam_o with
    # W(T) = int_0^T e^{As} S e^{A's} ds, so lam_o = -e^{A'T} W(T)^-1 (x_f - e^{AT} x_o).
    # (The formula lam = -W^-1 (x_f - e^{AT} x_o) is the costate at t = T, not at 0.)
    A, B, _, R, rng = random_linear(3)
    n = 3
    S = B @ np.linalg.inv(R) @ B.T
    T = 1.1
    nodes, weights = np.polynomial.legendre.leggauss(40)
    W = np.zeros((n, n))
    for s_, w_ in zip(nodes, weights):
        s = 0.5 * T * (s_ + 1.0)
        E = expm(A * s)
        W += 0.5 * T * w_ * E @ S @ E.T
    x_o, x_f = rng.standard_normal(n), rng.standard_normal(n)
    lam_T = -np.linalg.solve(W, x_f - expm(A * T) @ x_o)
    lam_ref = expm(A.T * T) @ lam_T
    sh = Shooter(linear_system(A, B, np.zeros((n, n)), R))
    sol = sh.solve_tpbvp(x_o, x_f, T)
    assert np.max(np.abs(sol.lam_o - lam_ref)) <= 1e-9 * max(1.0, np.max(np.abs(lam_ref)))
    # and the final costate of the flow is the Gramian formula itself
    _, lam_f = sh.flow(x_o, sol.lam_o, T)
    assert np.max(np.abs(lam_f - lam_T)) <= 1e-9 * max(1.0, np.max(np.abs(lam_T)))


def quaternion_system():
    x = ca.SX.sym("x", 4)
    G = 0.5 * ca.vertcat(
        ca.horzcat(-x[1], -x[2], -x[3]),
        ca.horzcat(x[0], -x[3], x[2]),
        ca.horzcat(x[3], x[0], -x[1]),
        ca.horzcat(-x[2], x[1], x[0]))
    return System(x, ca.SX.zeros(4), G, np.ones(4), [10.0, 15.0, 20.0])


def test_pmp_equations_match_paper_eq4_written_out_for_the_quaternion():
    # G is linear, G = sum_i x_i G_i; eq. (4) reads lamdot_i = -(Qx)_i + lam' G_i R^-1 G' lam
    sysq = quaternion_system()
    Gi = [sysq.g(e) for e in np.eye(4)]
    Rinv = np.diag([1 / 10, 1 / 15, 1 / 20])
    rng = np.random.default_rng(4)
    for _ in range(5):
        x, lam = rng.standard_normal(4), rng.standard_normal(4)
        G = sum(xi * g for xi, g in zip(x, Gi))
        xdot_ref = -G @ Rinv @ G.T @ lam
        lamdot_ref = -x + np.array([lam @ Gi[i] @ Rinv @ G.T @ lam for i in range(4)])
        xdot, lamdot = sysq.pmp_fun(x, lam)
        assert np.allclose(np.array(xdot).ravel(), xdot_ref, rtol=0, atol=1e-14)
        assert np.allclose(np.array(lamdot).ravel(), lamdot_ref, rtol=0, atol=1e-13)
        assert np.allclose(sysq.control(x, lam), -Rinv @ G.T @ lam, rtol=0, atol=1e-15)


def test_singular_quaternion_tpbvp_converges_and_unreachable_target_raises():
    sysq = quaternion_system()
    sh = Shooter(sysq)
    x_o = np.array([0.9, 0.1, -0.3, 0.2])
    x_o /= np.linalg.norm(x_o)
    lam_true = np.array([5.0, -40.0, 20.0, 60.0])
    T = 0.05
    x_f = sh.phi(x_o, lam_true, T)
    assert abs(np.linalg.norm(x_f) - 1.0) < 1e-11  # the flow keeps |q| = 1
    for K in (1, 3):
        sol = sh.solve_tpbvp(x_o, x_f, T, segments=K)
        assert np.max(np.abs(sh.phi(x_o, sol.lam_o, T) - x_f)) <= 1e-10
        # the solution is unique only up to lam along x_o: compare in the range of M
        P = sysq.M(x_o) @ np.linalg.pinv(sysq.M(x_o))
        assert np.max(np.abs(P @ (sol.lam_o - lam_true))) < 1e-6 * np.max(np.abs(lam_true))
    with pytest.raises(ShootingNotConverged) as err:
        sh.solve_tpbvp(x_o, 1.05 * x_f, T)  # off the unit sphere: no lam reaches it
    assert isinstance(err.value, GdnmpcError)
    assert err.value.residual > 1e-3
    assert sysq.preserves_norm(np.random.default_rng(0).standard_normal((4, 4)))
    assert not linear_system(*random_linear(0)[:4]).preserves_norm(np.ones((1, 3)))


def test_taylor_expand_matches_closed_forms():
    x = ca.SX.sym("x", 2)
    xb = np.array([0.3, -0.2])
    # exp(s), s = x0 + 2 x1: the total-degree-N polynomial is the 1-D Taylor polynomial in s
    f = ca.exp(x[0] + 2 * x[1])
    N = 4
    p = ca.Function("p", [x], [taylor_expand(f, x, xb, N)])
    sb = xb[0] + 2 * xb[1]
    for pt in ([0.5, 0.1], [-0.4, 0.3]):
        s = pt[0] + 2 * pt[1]
        ref = math.exp(sb) * sum((s - sb) ** k / math.factorial(k) for k in range(N + 1))
        assert abs(float(p(pt)) - ref) < 1e-13
    # x0^2 x1 to order 2 around (1, 2), by hand: with d = x - (1, 2),
    # x0^2 x1 = 2 + 4 d0 + d1 + 2 d0^2 + 2 d0 d1 + d0^2 d1, drop the cubic term
    g = x[0] ** 2 * x[1]
    q = ca.Function("q", [x], [taylor_expand(ca.vertcat(g, g), x, [1.0, 2.0], 2)])
    d0, d1 = 0.7 - 1.0, 2.4 - 2.0
    hand = 2 + 4 * d0 + d1 + 2 * d0 ** 2 + 2 * d0 * d1
    assert np.allclose(np.array(q([0.7, 2.4])).ravel(), [hand, hand], atol=1e-14, rtol=0)
    # order >= degree reproduces the polynomial
    r = ca.Function("r", [x], [taylor_expand(g, x, [1.0, 2.0], 3)])
    assert abs(float(r([0.7, 2.4])) - 0.7 ** 2 * 2.4) < 1e-14


def test_from_model_splits_f_into_F_and_G_and_folds_parameters():
    # f = [x1, -c sin(x0) + b u0 cos(x0)], parameters c, b: F = [x1, -c sin x0], G = [0; b cos x0]
    ast = {
        "f": [("name", "w"),
              ("add", ("neg", ("mul", ("name", "c"), ("call", "sin", (("name", "th"),)))),
               ("mul", ("mul", ("name", "b"), ("name", "tau")), ("call", "cos", (("name", "th"),))))],
        "parameters": {"c": 9.81, "b": 2.0},
    }
    model = SimpleNamespace(dynamics_ast=ast, nx=2, nu=1, states=("th", "w"), inputs=("tau",),
                            parameters=(("c", 9.81), ("b", 2.0)),
                            Q=np.eye(2), R=np.eye(1), Q_f=np.eye(2))
    s = System.from_model(model)
    pt = np.array([0.4, -1.3])
    assert np.allclose(s.f(pt), [-1.3, -9.81 * math.sin(0.4)], atol=1e-15, rtol=0)
    assert np.allclose(s.g(pt), [[0.0], [2.0 * math.cos(0.4)]], atol=1e-15, rtol=0)
    # F/G form with a bare number, pi and division
    ast2 = {"F": [0, ("div", ("pi",), ("num", "4"))], "G": [[("num", "1")], [("name", "th")]]}
    model2 = SimpleNamespace(**{**model.__dict__, "dynamics_ast": ast2, "parameters": ()})
    s2 = System.from_model(model2)
    assert np.allclose(s2.f(pt), [0.0, math.pi / 4]) and np.allclose(s2.g(pt), [[1.0], [0.4]])
    with pytest.raises(CasadiReferenceError):
        fold(("call", "eval", (("num", "1"),)), {})
    with pytest.raises(CasadiReferenceError):
        fold(("name", "os"), {})


def test_plant_integrator_zero_order_hold_matches_closed_form():
    # xdot = A x + B u with u held: x(Ts) = e^{A Ts} x + int_0^Ts e^{As} ds B u
    A, B, Q, R, rng = random_linear(5)
    step = plant_integrator(linear_system(A, B, Q, R), 0.05)
    x, u = rng.standard_normal(3), rng.standard_normal(2)
    aug = np.zeros((5, 5))
    aug[:3, :3], aug[:3, 3:] = A, B
    E = expm(aug * 0.05)
    ref = E[:3, :3] @ x + E[:3, 3:] @ u
    assert np.max(np.abs(step(x, u) - ref)) < 1e-10  # cvodes at 1e-12 local tolerance


def test_tpbvp_restricted_to_a_basis_matches_least_squares_closed_form():
    # under-actuated double integrator with damping: M = B R^-1 B' has rank 1; with
    # lam_o = V alpha the closed form is alpha = (Phi12 V)^+ (x_f - Phi11 x_o)
    A = np.array([[0.0, 1.0], [-2.0, -0.3]])
    B = np.array([[0.0], [1.5]])
    Q, R = np.diag([1.0, 0.2]), np.array([[0.7]])
    V = np.array([[0.0], [1.0]])
    sh = Shooter(linear_system(A, B, Q, R))
    x_o, T = np.array([0.3, -0.1]), 0.4
    S = B @ np.linalg.inv(R) @ B.T
    Phi = expm(np.block([[A, -S], [-Q, -A.T]]) * T)
    lam_true = V @ np.array([2.5])
    x_f = Phi[:2, :2] @ x_o + Phi[:2, 2:] @ lam_true
    alpha = np.linalg.lstsq(Phi[:2, 2:] @ V, x_f - Phi[:2, :2] @ x_o, rcond=None)[0]
    for K in (1, 2):
        sol = sh.solve_tpbvp(x_o, x_f, T, basis=V, segments=K)
        assert np.max(np.abs(sol.lam_o - V @ alpha)) < 1e-9
        assert sol.lam_o[0] == 0.0  # never leaves the basis


def test_fold_handles_deep_expressions_and_matches_a_hand_sum():
    # a 3000-term left-deep sum x + 1*x + 2*x ... (recursion would overflow), = x (1 + sum k)
    ast = ("name", "x")
    for k in range(1, 3000):
        ast = ("add", ast, ("mul", ("num", str(k)), ("name", "x")))
    x = ca.SX.sym("x")
    f = ca.Function("f", [x], [fold(ast, {"x": x})])
    assert float(f(0.5)) == 0.5 * (1 + sum(range(1, 3000)))


@pytest.mark.parametrize("fn, args, ref", [
    ("sin", (0.3,), math.sin(0.3)), ("cos", (0.3,), math.cos(0.3)), ("tan", (0.3,), math.tan(0.3)),
    ("asin", (0.3,), math.asin(0.3)), ("acos", (0.3,), math.acos(0.3)), ("atan", (0.3,), math.atan(0.3)),
    ("atan2", (-0.3, -0.7), math.atan2(-0.3, -0.7)), ("sinh", (0.3,), math.sinh(0.3)),
    ("cosh", (0.3,), math.cosh(0.3)), ("tanh", (0.3,), math.tanh(0.3)), ("exp", (0.3,), math.exp(0.3)),
    ("log", (0.3,), math.log(0.3)), ("sqrt", (0.3,), math.sqrt(0.3)), ("abs", (-0.3,), 0.3),
])
def test_every_whitelisted_function_folds_to_its_math_value(fn, args, ref):
    syms = [ca.SX.sym(f"a{i}") for i in range(len(args))]
    ast = ("call", fn, tuple(("name", f"a{i}") for i in range(len(args))))
    f = ca.Function("f", syms, [fold(ast, {f"a{i}": s for i, s in enumerate(syms)})])
    assert abs(float(f(*args)) - ref) <= 1e-15 * max(1.0, abs(ref))
    # power and pi too: pi ** 2 / 2
    assert abs(float(fold(("div", ("pow", ("pi",), ("num", "2")), ("num", "2")), {})) - math.pi ** 2 / 2) < 1e-15
