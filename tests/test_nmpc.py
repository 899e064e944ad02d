"""The NMPC baseline against the closed-form finite-horizon solution of a linear system."""

from __future__ import annotations

import casadi as ca
import numpy as np

from gdnmpc_gen.validate.nmpc import NMPC
from gdnmpc_gen.validate.reference import System


def rk4_matrices(A, B, h):
    """One RK4 step of xdot = A x + B u with u held, written out by hand:
    x+ = (I + hA + (hA)^2/2 + (hA)^3/6 + (hA)^4/24) x + h (I + hA/2 + (hA)^2/6 + (hA)^3/24) B u."""
    I = np.eye(A.shape[0])
    hA = h * A
    Ad = I + hA + hA @ hA / 2 + hA @ hA @ hA / 6 + hA @ hA @ hA @ hA / 24
    Bd = h * (I + hA / 2 + hA @ hA / 6 + hA @ hA @ hA / 24) @ B
    return Ad, Bd


def batch_qp_first_input(Ad, Bd, Q, R, Qf, Ts, x0, refs):
    """Minimise sum_{k<N} Ts (e_k'Qe_k + u_k'Ru_k) + e_N'Qf e_N over U by normal equations."""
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
        W = Qf if k == N else Ts * Q
        H += S.T @ W @ S
        gvec += S.T @ W @ (c - refs[:, k])
    H += Ts * np.kron(np.eye(N), R)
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
    x0 = rng.standard_normal(n)
    refs = rng.standard_normal((n, N + 1))
    u0 = mpc.step(x0, refs)
    Ad, Bd = rk4_matrices(A, B, Ts)
    u_ref = batch_qp_first_input(Ad, Bd, Q, R, Qf, Ts, x0, refs)
    assert np.max(np.abs(u0 - u_ref)) <= 1e-7 * max(1.0, np.max(np.abs(u_ref)))
    # a second (warm-started) solve from another state is still the closed form
    x1 = rng.standard_normal(n)
    u1 = mpc.step(x1, refs)
    assert np.max(np.abs(u1 - batch_qp_first_input(Ad, Bd, Q, R, Qf, Ts, x1, refs))) <= 1e-7 * max(1.0, np.max(np.abs(u1)))
    assert len(mpc.stats.solve_times) == 2 and mpc.stats.failures == 0
    assert all(t > 0 for t in mpc.stats.solve_times)
