"""A conventional NMPC baseline in CasADi: multiple shooting, RK4, IPOPT.

It answers "what would a standard solver do with the same model and weights", so the
closed-loop check can put the generated controller's cost and tracking next to it.
Tracking cost over the horizon (times t_i + k Ts):

    J = sum_{k<N} Ts (e_k' Q e_k + u_k' R u_k) + e_N' Q_f e_N,   e_k = x_k - x_ref(t_i + k Ts)

i.e. the paper's running cost about the reference instead of about 0, plus the
boundary-value weight Q_f of eq. (9) on the last node. The model is the EXACT system
(reference.System), discretised with `substeps` RK4 steps per sample under a held input.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .reference import ReferenceError, System


@dataclass
class NMPCStats:
    solve_times: list[float] = field(default_factory=list)
    failures: int = 0          # solves IPOPT did not report as successful

    @property
    def mean_time(self) -> float:
        return float(np.mean(self.solve_times)) if self.solve_times else float("nan")


def rk4_step(system: System, substeps: int, Ts: float) -> ca.Function:
    """x+ = RK4 flow of F + G u over Ts with u held, as an SX function."""
    x, u = ca.SX.sym("x", system.n), ca.SX.sym("u", system.m)
    f = lambda xx: ca.substitute(system.F + system.G @ u, system.x, xx)  # noqa: E731
    h = Ts / substeps
    xn = x
    for _ in range(substeps):
        k1 = f(xn)
        k2 = f(xn + h / 2 * k1)
        k3 = f(xn + h / 2 * k2)
        k4 = f(xn + h * k3)
        xn = xn + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("rk4", [x, u], [xn])


class NMPC:
    """Receding-horizon tracking NMPC; `step(x, refs)` returns the first input."""

    def __init__(self, system: System, Ts: float, horizon: int = 20, *, substeps: int = 1,
                 tol: float = 1e-8, max_iter: int = 200):
        if horizon < 1:
            raise ReferenceError("NMPC horizon must be >= 1")
        n, m, N = system.n, system.m, horizon
        self.n, self.m, self.N, self.Ts = n, m, N, float(Ts)
        step = rk4_step(system, substeps, Ts)
        U = ca.SX.sym("U", m, N)
        X = ca.SX.sym("X", n, N)          # x_1 .. x_N
        x0 = ca.SX.sym("x0", n)
        ref = ca.SX.sym("ref", n, N + 1)  # x_ref at t_i + k Ts, k = 0..N
        Q, R, Qf = ca.DM(system.Q), ca.DM(system.R), ca.DM(system.Q_f)
        J = 0
        g = []
        xk = x0
        for k in range(N):
            e = xk - ref[:, k]
            J = J + Ts * (ca.dot(e, Q @ e) + ca.dot(U[:, k], R @ U[:, k]))
            g.append(X[:, k] - step(xk, U[:, k]))
            xk = X[:, k]
        eN = xk - ref[:, N]
        J = J + ca.dot(eN, Qf @ eN)
        w = ca.vertcat(ca.vec(U), ca.vec(X))
        p = ca.vertcat(x0, ca.vec(ref))
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.tol": tol, "ipopt.max_iter": max_iter}
        self._solver = ca.nlpsol("nmpc", "ipopt", {"x": w, "p": p, "f": J, "g": ca.vertcat(*g)}, opts)
        self._step = step
        self._w = None
        self._lam_g = None
        self.stats = NMPCStats()

    def solve(self, x, refs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Optimal (U (m, N), X (n, N), cost) from state x with refs (n, N+1)."""
        n, m, N = self.n, self.m, self.N
        x = np.asarray(x, dtype=float)
        refs = np.asarray(refs, dtype=float).reshape(n, N + 1)
        if self._w is None:
            # cold start: zero input, state held
            w0 = np.concatenate([np.zeros(m * N), np.tile(x, N)])
        else:
            # warm start: previous solution shifted by one sample
            Uo = self._w[:m * N].reshape(N, m)
            Xo = self._w[m * N:].reshape(N, n)
            w0 = np.concatenate([np.vstack([Uo[1:], Uo[-1:]]).ravel(), np.vstack([Xo[1:], Xo[-1:]]).ravel()])
        args = {"x0": w0, "p": np.concatenate([x, refs.T.ravel()]), "lbg": 0, "ubg": 0}
        if self._lam_g is not None:
            args["lam_g0"] = self._lam_g
        t0 = time.perf_counter()
        sol = self._solver(**args)
        self.stats.solve_times.append(time.perf_counter() - t0)
        if not self._solver.stats().get("success", False):
            self.stats.failures += 1
        w = np.array(sol["x"]).ravel()
        self._w = w
        self._lam_g = np.array(sol["lam_g"]).ravel()
        U = w[:m * N].reshape(N, m).T
        X = w[m * N:].reshape(N, n).T
        return U, X, float(sol["f"])

    def step(self, x, refs) -> np.ndarray:
        """The input to hold over the next sample."""
        return self.solve(x, refs)[0][:, 0]
