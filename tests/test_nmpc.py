"""The tracking NMPC baseline: closed-form QP, hand-computed feed-forward, the tanks."""

from __future__ import annotations

import math
from pathlib import Path

import casadi as ca
import numpy as np

from gdnmpc_gen.spec import load_spec, load_spec_text
from gdnmpc_gen.validate.nmpc import (NMPC, TrackingReference, closed_loop, feedforward,
                                      horizon_steps)
from gdnmpc_gen.validate.reference import System, plant_integrator

SPECS = Path(__file__).resolve().parent.parent / "specs"


def rk4_matrices(A, B, h):
    """One RK4 step of xdot = A x + B u with u held, written out by hand:
    x+ = (I + hA + (hA)^2/2 + (hA)^3/6 + (hA)^4/24) x + h (I + hA/2 + (hA)^2/6 + (hA)^3/24) B u."""
    I = np.eye(A.shape[0])
    hA = h * A
    Ad = I + hA + hA @ hA / 2 + hA @ hA @ hA / 6 + hA @ hA @ hA @ hA / 24
    Bd = h * (I + hA / 2 + hA @ hA / 6 + hA @ hA @ hA / 24) @ B
    return Ad, Bd


def batch_qp_first_input(Ad, Bd, Q, R, P, Ts, x0, refs, urefs):
    """Minimise sum_{k<N} Ts (e_k'Qe_k + d_k'Rd_k) + e_N'P e_N, d_k = u_k - uref_k, over U
    by normal equations."""
    n, m = Bd.shape
    N = refs.shape[1] - 1
    # x_k = Ad^k x0 + sum_{j<k} Ad^{k-1-j} Bd u_j  =  c_k + S_k U
    H = np.zeros((m * N, m * N))
    gvec = np.zeros(m * N)
    for k in range(1, N + 1):
        c = np.linalg.matrix_power(Ad, k) @ x0
        S = np.zeros((n, m * N))
        for j in range(k):
            S[:, j * m:(j + 1) * m] = np.linalg.matrix_power(Ad, k - 1 - j) @ Bd
        W = P if k == N else Ts * Q
        H += S.T @ W @ S
        gvec += S.T @ W @ (c - refs[:, k])
    Rbig = Ts * np.kron(np.eye(N), R)
    H += Rbig
    gvec -= Rbig @ urefs.T.ravel()
    U = np.linalg.solve(H, -gvec)
    return U[:m]


def test_first_input_matches_unconstrained_finite_horizon_qp():
    rng = np.random.default_rng(11)
    n, m, N, Ts = 3, 2, 8, 0.1
    A = 0.6 * rng.standard_normal((n, n))
    B = rng.standard_normal((n, m))
    Q = np.diag([1.0, 2.0, 0.5])
    R = np.diag([0.3, 0.7])
    Qf = np.diag([4.0, 1.0, 2.0])
    x = ca.SX.sym("x", n)
    sysl = System(x, ca.DM(A) @ x, ca.SX(ca.DM(B)), Q, R, Qf)
    mpc = NMPC(sysl, Ts, horizon=N, tol=1e-12)
    np.testing.assert_array_equal(mpc.P, N * Ts * Qf)  # the documented terminal weight
    Ad, Bd = rk4_matrices(A, B, Ts)
    P = N * Ts * Qf
    x0 = rng.standard_normal(n)
    refs = rng.standard_normal((n, N + 1))
    urefs = rng.standard_normal((m, N))
    u0 = mpc.step(x0, refs, urefs)
    u_qp = batch_qp_first_input(Ad, Bd, Q, R, P, Ts, x0, refs, urefs)
    assert np.max(np.abs(u0 - u_qp)) <= 1e-7 * max(1.0, np.max(np.abs(u_qp)))
    # a second (warm-started) solve from another state, without feed-forward (absolute
    # input penalised), is still the closed form
    x1 = rng.standard_normal(n)
    u1 = mpc.step(x1, refs)
    u_qp1 = batch_qp_first_input(Ad, Bd, Q, R, P, Ts, x1, refs, np.zeros((m, N)))
    assert np.max(np.abs(u1 - u_qp1)) <= 1e-7 * max(1.0, np.max(np.abs(u_qp1)))
    assert len(mpc.stats.solve_times) == 2 and mpc.stats.failures == 0
    assert all(t > 0 for t in mpc.stats.solve_times)


def _linear(A, B, R):
    x = ca.SX.sym("x", 2)
    return System(x, ca.DM(A) @ x, ca.SX(ca.DM(B)), np.eye(2), R)


def test_feedforward_is_the_hand_computed_steady_state_input():
    A = np.array([[0.0, 1.0], [-2.0, -3.0]])
    t = ca.SX.sym("t")
    # one input: 0 = A x* + B u at x* = (1, 0): second row -2*1 - 3*0 + u = 0, so u = 2
    one = _linear(A, np.array([[0.0], [1.0]]), np.array([[1.0]]))
    np.testing.assert_allclose(feedforward(one, [1.0, 0.0], [0.0, 0.0]), [2.0], rtol=0, atol=1e-13)
    # through the reference (xdot_ref of a constant by CasADi differentiation is 0)
    tr = TrackingReference(one, t, ca.DM([1.0, 0.0]))
    np.testing.assert_allclose(tr.xdot(0.7), [0.0, 0.0], atol=0)
    np.testing.assert_allclose(tr.u(0.7), [2.0], rtol=0, atol=1e-13)
    # two inputs on the same row, R = diag(1, 4): u1 + u2 = 2 has many solutions; the
    # R-weighted minimum norm one minimises u1^2 + 4 u2^2: u1 = 4 u2, so u = (1.6, 0.4)
    two = _linear(A, np.array([[0.0, 0.0], [1.0, 1.0]]), np.diag([1.0, 4.0]))
    np.testing.assert_allclose(feedforward(two, [1.0, 0.0], [0.0, 0.0]), [1.6, 0.4], rtol=0, atol=1e-13)
    # a moving consistent reference x_ref = (sin t, cos t): xdot_ref = (cos t, -sin t);
    # row 1 holds by itself (x2' ... x1' = x2), row 2: -sin t = -2 sin t - 3 cos t + u,
    # so u = sin t + 3 cos t
    trm = TrackingReference(one, t, ca.vertcat(ca.sin(t), ca.cos(t)))
    for tt in (0.0, 0.4, 2.5):
        np.testing.assert_allclose(trm.xdot(tt), [math.cos(tt), -math.sin(tt)], rtol=0, atol=1e-14)
        np.testing.assert_allclose(trm.u(tt), [math.sin(tt) + 3 * math.cos(tt)], rtol=0, atol=1e-13)


def test_tracking_nmpc_holds_and_reaches_the_tanks_reference():
    """The old baseline (absolute input in the cost) let the levels drain by 0.3-0.5 m.
    Reference (0.55, 0.45) m; the pumps that hold it, from the spec's parameters
    (A = 1e-3, a1 = 4e-4, a2 = 5e-4, k = 5e-4, g = 9.81):
    u1 = a1 sqrt(2 g h1) / k1, u2 = (a2 sqrt(2 g h2) - a1 sqrt(2 g h1)) / k2."""
    model = load_spec(SPECS / "coupled_tanks.yaml")
    system = System.from_model(model)
    Ts = float(model.controller.sample_time)
    h1, h2 = 0.55, 0.45
    q1, q2 = 4e-4 * math.sqrt(2 * 9.81 * h1), 5e-4 * math.sqrt(2 * 9.81 * h2)
    u_hand = np.array([q1 / 5e-4, (q2 - q1) / 5e-4])
    t = ca.SX.sym("t")
    tr = TrackingReference(system, t, ca.DM([h1, h2]))
    plant = plant_integrator(system, Ts)

    mpc = NMPC.for_model(model, system)
    steps = 200
    refs, urefs = tr.sample(Ts * np.arange(steps + mpc.N + 1))
    np.testing.assert_allclose(urefs, np.tile(u_hand, (len(urefs), 1)), rtol=1e-12, atol=0)
    # from the reference, as `validate` starts: f(x_ref, u_ref) = 0 makes every RK4 stage
    # zero, so U = u_ref is optimal with zero cost and the levels stay put (only IPOPT's
    # tolerance 1e-8 and cvodes' 1e-12 are left)
    xs, us = closed_loop(mpc, plant, [h1, h2], refs, urefs, 30)
    assert np.max(np.abs(xs - [h1, h2])) < 1e-8
    np.testing.assert_allclose(us[-1], u_hand, rtol=0, atol=1e-6)
    # from 5 cm off: the feed-forward alone (u = u_ref, no feedback) lets the error decay
    # at the outflow rates d(a sqrt(2 g h))/dh / A = 1.19 and 1.65 1/s of the linearised,
    # lower-triangular tanks: from e0 = (-0.05, 0.05), e1(2 s) = -0.05 e^-2.38 = -4.6e-3,
    # e2(2 s) = 0.179 e^-3.30 - 0.129 e^-2.38 = -5.4e-3 (hand calc). The NMPC's feedback
    # must do clearly better than its own feed-forward: compared with that open-loop run
    # on the exact plant (itself checked against the hand value). The old baseline ended
    # 0.46 m off.
    mpc2 = NMPC.for_model(model, system)
    xs, us = closed_loop(mpc2, plant, [0.5, 0.5], refs, urefs, steps)
    err = np.max(np.abs(xs - refs[:steps + 1]), axis=1)
    x_ff = np.array([0.5, 0.5])
    for _ in range(steps):
        x_ff = plant(x_ff, u_hand)
    err_ff = float(np.max(np.abs(x_ff - [h1, h2])))
    assert 4.5e-3 < err_ff < 6.0e-3  # the hand calculation above (5.25e-3 on the nonlinear plant)
    assert abs(err[0] - 0.05) < 1e-12 and err[-1] < 0.7 * err_ff  # measured 0.56
    assert np.all(np.diff(err[50:]) <= 1e-12)  # settling, no drain
    assert np.max(np.abs(us[-1] - u_hand)) < 0.02
    assert mpc.stats.failures == 0 and mpc2.stats.failures == 0


def test_spec_key_nmpc_horizon_sets_the_horizon():
    text = (SPECS / "coupled_tanks.yaml").read_text()
    default = load_spec_text(text, "tanks.yaml")
    custom = load_spec_text(text.replace("validation:\n", "validation:\n  nmpc_horizon: 7\n", 1),
                            "tanks.yaml")
    assert default.validation.nmpc_horizon is None and custom.validation.nmpc_horizon == 7
    # automatic: Ts = 0.01, duration 1 s -> max(20, 0.1 * 1 / 0.01 = 10) = 20 steps
    a, b = NMPC.for_model(default), NMPC.for_model(custom)
    assert (a.N, b.N) == (20, 7)
    n, m = 2, 2  # the NLP itself changed size: (m + n) unknowns per step
    assert a._solver.size1_in(0) == (n + m) * 20 and b._solver.size1_in(0) == (n + m) * 7
    # hand values of the automatic rule max(20 Ts, 0.1 D) / Ts capped at 60
    assert horizon_steps(0.001, 1.0) == 60          # 100 -> cap
    assert horizon_steps(0.01, 5.0) == 50
    assert horizon_steps(0.1, 1.0) == 20
    assert horizon_steps(0.001, 1.0, 5) == 5
