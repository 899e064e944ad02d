"""A conventional tracking NMPC baseline in CasADi: multiple shooting, RK4, IPOPT.

It answers "what would an acados/CasADi user write with the same model and weights", so
the closed-loop check can put the generated controller's cost and tracking next to it.
Over the horizon (times t_i + k Ts) it minimises

    J = Ts sum_{k<N} (e_k' Q e_k + d_k' R d_k) + e_N' P e_N,
    e_k = x_k - x_ref(t_i + k Ts),   d_k = u_k - u_ref(t_i + k Ts),

i.e. the paper's running cost about the reference, with the input measured from the
feed-forward u_ref that holds the reference on the exact model (`feedforward`): with the
absolute input in the cost, a plant that needs a non-zero input to hold its state (the
tanks' pumps) is let drift to save input, and a large R freezes the quadrotor.

Terminal weight P = N Ts Q_f by default: the cost of holding the final error for one more
horizon, weighted with the spec's boundary-value weight Q_f (eq. 9; the identity unless
the spec says otherwise, Q's scale in the shipped specs). It approximates the cost-to-go
without a Riccati solve, which has no stabilisable solution for the unit quaternion (the
norm direction cannot be moved). The model is the EXACT system (reference.System),
discretised with `substeps` RK4 steps per sample under a held input.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import casadi as ca
import numpy as np

from .budget import MIN_SOLVE_S, CheckTimedOut
from .reference import CasadiReferenceError, System

#: automatic horizon: max(MIN_STEPS Ts, HORIZON_FRACTION duration), at most MAX_STEPS steps
MIN_STEPS = 20
MAX_STEPS = 60
HORIZON_FRACTION = 0.1


def horizon_steps(Ts: float, duration: float, override: int | None = None) -> int:
    """The NMPC horizon in samples: the spec's `validation.nmpc_horizon` when given, else
    long enough to matter (a tenth of the run, at least 20 samples), capped so that the
    baseline stays a few seconds per validation."""
    if override is not None:
        return int(override)
    return int(min(MAX_STEPS, max(MIN_STEPS, round(HORIZON_FRACTION * float(duration) / float(Ts)))))


def feedforward(system: System, x_ref, xdot_ref, *, rcond: float = 1e-10) -> np.ndarray:
    """u_ref with G(x_ref) u = xdot_ref - F(x_ref) in the least-squares sense, R-weighted
    minimum norm among the least-squares solutions: u = R^-1 G' (G R^-1 G')^+ b.

    (With v = R^(1/2) u this is the pseudo-inverse solution of G R^(-1/2) v = b.) For a
    fully actuated or consistent reference (the quaternion: xdot_ref tangent to the
    sphere) it holds the reference exactly; otherwise it is the best the inputs can do."""
    x_ref = np.asarray(x_ref, dtype=float)
    b = np.asarray(xdot_ref, dtype=float) - system.f(x_ref)
    G = system.g(x_ref)
    Ri = system.R_inv
    return Ri @ G.T @ (np.linalg.pinv(G @ Ri @ G.T, rcond=rcond, hermitian=True) @ b)


class TrackingReference:
    """x_ref(t), xdot_ref(t) (CasADi differentiation in t) and u_ref(t) of one expression."""

    def __init__(self, system: System, t: ca.SX, expr):
        expr = ca.reshape(ca.SX(expr), -1, 1)
        if expr.numel() != system.n:
            raise CasadiReferenceError(f"reference has {expr.numel()} entries, the system {system.n} states")
        self.system = system
        self._fun = ca.Function("x_ref", [t], [expr, ca.jacobian(expr, t)])
        self._pos = ca.Function("x_ref_only", [t], [expr])
        self._maps: dict[int, ca.Function] = {}
        #: True when the reference moves (depends on t): the closed loop then drives
        #: algorithm newton's preview form with it
        self.varying = bool(ca.depends_on(expr, t))

    def positions(self, times) -> np.ndarray:
        """x_ref at each time, shape (len, n), in one CasADi call (the preview form's nodes)."""
        times = np.asarray(times, dtype=float).reshape(-1)
        k = times.size
        if k not in self._maps:
            self._maps[k] = self._pos.map(k)
        return np.array(self._maps[k](times.reshape(1, k))).T.reshape(k, self.system.n)

    def x(self, t: float) -> np.ndarray:
        return np.array(self._fun(float(t))[0]).reshape(-1)

    def xdot(self, t: float) -> np.ndarray:
        return np.array(self._fun(float(t))[1]).reshape(-1)

    def u(self, t: float) -> np.ndarray:
        r, rd = self._fun(float(t))
        return feedforward(self.system, np.array(r).reshape(-1), np.array(rd).reshape(-1))

    def sample(self, times) -> tuple[np.ndarray, np.ndarray]:
        """(x_ref, u_ref) at each time, shapes (len, n) and (len, m). A constant reference
        is evaluated once (the closed loop's 5000 samples took 4 s, one CasADi call and one
        pseudo-inverse each, out of validate's budget); the same numbers."""
        times = [float(tt) for tt in times]
        if not self.varying and times:
            r, rd = self._fun(times[0])
            r, rd = np.array(r).reshape(-1), np.array(rd).reshape(-1)
            u = feedforward(self.system, r, rd)
            k = len(times)
            return np.tile(r, (k, 1)).reshape(k, self.system.n), np.tile(u, (k, 1)).reshape(k, self.system.m)
        xs, us = [], []
        for tt in times:
            r, rd = self._fun(tt)
            r, rd = np.array(r).reshape(-1), np.array(rd).reshape(-1)
            xs.append(r)
            us.append(feedforward(self.system, r, rd))
        return np.array(xs).reshape(len(xs), self.system.n), np.array(us).reshape(len(us), self.system.m)


def tracking_cost(Q, R, P, Ts: float, xs, refs, us, urefs) -> float:
    """Ts sum_k (e'Qe + d'Rd) over the K inputs + e_K' P e_K: the NMPC's own objective,
    evaluated on a whole closed-loop run (xs has K+1 rows)."""
    xs, refs, us, urefs = (np.asarray(a, dtype=float) for a in (xs, refs, us, urefs))
    K = len(us)
    e = xs[:K] - refs[:K]
    d = us - urefs[:K]
    J = Ts * float(np.sum(np.einsum("ki,ij,kj->k", e, Q, e)) + np.sum(np.einsum("ki,ij,kj->k", d, R, d)))
    eK = xs[K] - refs[K]
    return J + float(eK @ P @ eK)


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


#: IPOPT's return statuses of a solve stopped by its time limit or by _DeadlineCallback
TIMED_OUT = ("Maximum_WallTime_Exceeded", "Maximum_CpuTime_Exceeded", "User_Requested_Stop")


class _DeadlineCallback(ca.Callback):
    """IPOPT's iteration callback: 1 (stop) once the NMPC's deadline has passed. IPOPT's
    own max_wall_time is fixed when the solver is built; this follows the deadline as it
    is at every iteration. `calls` counts the iterations it saw."""

    def __init__(self, mpc: "NMPC", nx: int, ng: int):
        ca.Callback.__init__(self)
        self.mpc, self.nx, self.ng, self.calls = mpc, nx, ng, 0
        self.construct("nmpc_deadline", {})

    def get_n_in(self):
        return ca.nlpsol_n_out()

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ca.nlpsol_out(i)

    def get_name_out(self, i):
        return "stop"

    def get_sparsity_in(self, i):
        name = ca.nlpsol_out(i)
        if name == "f":
            return ca.Sparsity.scalar()
        if name in ("x", "lam_x"):
            return ca.Sparsity.dense(self.nx)
        if name in ("g", "lam_g"):
            return ca.Sparsity.dense(self.ng)
        return ca.Sparsity(0, 0)

    def eval(self, arg):
        self.calls += 1
        d = self.mpc.deadline
        return [1 if d is not None and self.mpc.clock() > d else 0]


class NMPC:
    """Receding-horizon tracking NMPC; `step(x, refs, urefs)` returns the first input.
    With `deadline` set, every solve ends by it (IPOPT's max_wall_time) or raises
    budget.CheckTimedOut."""

    def __init__(self, system: System, Ts: float, horizon: int = MIN_STEPS, *, substeps: int = 1,
                 terminal_weight=None, tol: float = 1e-8, max_iter: int = 200, u_min=None, u_max=None,
                 path=None, terminal=None, deadline: float | None = None,
                 clock: Callable[[], float] = time.perf_counter):
        if horizon < 1:
            raise CasadiReferenceError("NMPC horizon must be >= 1")
        n, m, N = system.n, system.m, int(horizon)
        self.n, self.m, self.N, self.Ts = n, m, N, float(Ts)
        self.Q, self.R = np.asarray(system.Q, float), np.asarray(system.R, float)
        self.P = (N * self.Ts * np.asarray(system.Q_f, float) if terminal_weight is None
                  else np.asarray(terminal_weight, float).reshape(n, n))
        step = rk4_step(system, substeps, Ts)
        U = ca.SX.sym("U", m, N)
        X = ca.SX.sym("X", n, N)          # x_1 .. x_N
        x0 = ca.SX.sym("x0", n)
        ref = ca.SX.sym("ref", n, N + 1)  # x_ref at t_i + k Ts, k = 0..N
        uref = ca.SX.sym("uref", m, N)    # u_ref at t_i + k Ts, k = 0..N-1
        Q, R, P = ca.DM(self.Q), ca.DM(self.R), ca.DM(self.P)
        J = 0
        g = []
        xk = x0
        for k in range(N):
            e = xk - ref[:, k]
            d = U[:, k] - uref[:, k]
            J = J + Ts * (ca.dot(e, Q @ e) + ca.dot(d, R @ d))
            g.append(X[:, k] - step(xk, U[:, k]))
            xk = X[:, k]
        eN = xk - ref[:, N]
        J = J + ca.dot(eN, P @ eN)
        # state constraints (docs/constraints.md), hard: path h(x_k) <= 0 at x_1..x_N (x_0 is
        # measured), terminal h_T(x_N) <= 0
        hard = [path(X[:, k]) for k in range(N)] if path is not None else []
        if terminal is not None:
            hard.append(terminal(X[:, N - 1]))
        self._nh = int(sum(h.numel() for h in hard))
        g += hard
        w = ca.vertcat(ca.vec(U), ca.vec(X))
        p = ca.vertcat(x0, ca.vec(ref), ca.vec(uref))
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.tol": tol, "ipopt.max_iter": max_iter, "ipopt.honor_original_bounds": "yes"}
        # input box (spec section constraints): lbx/ubx on every U[:, k], X free; IPOPT's
        # final point is projected onto the original bounds (honor_original_bounds, no
        # longer the default since Ipopt 3.14: bound_relax_factor widens the box by 1e-8)
        self.u_min = np.full(m, -np.inf) if u_min is None else np.asarray(u_min, float).reshape(m)
        self.u_max = np.full(m, np.inf) if u_max is None else np.asarray(u_max, float).reshape(m)
        self._lbx = np.concatenate([np.tile(self.u_min, N), np.full(n * N, -np.inf)])
        self._ubx = np.concatenate([np.tile(self.u_max, N), np.full(n * N, np.inf)])
        #: validate's budget: a time.perf_counter time (`clock`'s) no solve may run past;
        #: None: no limit. Given at construction, IPOPT gets the time to it as its own
        #: max_wall_time, and an iteration callback stops a solve at the deadline as it is
        #: then (moved per closed-loop start); set later, it is checked before every solve.
        self.clock: Callable[[], float] = clock
        self.deadline: float | None = deadline
        self.ipopt_wall_time: float | None = None
        if deadline is not None:
            self.ipopt_wall_time = max(MIN_SOLVE_S, deadline - clock())
            self._stopper = _DeadlineCallback(self, w.numel(), sum(e.numel() for e in g))
            opts.update({"ipopt.max_wall_time": self.ipopt_wall_time, "iteration_callback": self._stopper})
        self._solver = ca.nlpsol("nmpc", "ipopt", {"x": w, "p": p, "f": J, "g": ca.vertcat(*g)}, opts)
        self._step = step
        self._w = None
        self._lam_g = None
        self.stats = NMPCStats()

    @classmethod
    def for_model(cls, model, system: System | None = None, **kw) -> "NMPC":
        """The baseline `validate` runs for a spec: exact system, the spec's Ts, Q, R, Q_f
        and horizon (`validation.nmpc_horizon`, else `horizon_steps`)."""
        system = System.from_model(model) if system is None else system
        Ts = float(model.controller.sample_time)
        v = model.validation
        N = horizon_steps(Ts, float(v.duration), getattr(v, "nmpc_horizon", None))
        limits = getattr(model, "limits", None)
        if limits is not None:
            kw.setdefault("u_min", limits.u_min)
            kw.setdefault("u_max", limits.u_max)
        if getattr(model, "state_constraints", None) is not None:
            from .constraints import functions
            h, hT = functions(model)
            kw.setdefault("path", h)
            kw.setdefault("terminal", hT)
        return cls(system, Ts, N, **kw)

    def solve(self, x, refs, urefs=None) -> tuple[np.ndarray, np.ndarray, float]:
        """Optimal (U (m, N), X (n, N), cost) from state x with refs (n, N+1) and the
        feed-forward urefs (m, N; zeros when None: the absolute input is penalised)."""
        n, m, N = self.n, self.m, self.N
        x = np.asarray(x, dtype=float)
        refs = np.asarray(refs, dtype=float).reshape(n, N + 1)
        urefs = np.zeros((m, N)) if urefs is None else np.asarray(urefs, dtype=float).reshape(m, N)
        if self._w is None:
            # cold start: the feed-forward input, state held
            w0 = np.concatenate([np.clip(urefs.T, self.u_min, self.u_max).ravel(), np.tile(x, N)])
        else:
            # warm start: previous solution shifted by one sample
            Uo = self._w[:m * N].reshape(N, m)
            Xo = self._w[m * N:].reshape(N, n)
            w0 = np.concatenate([np.vstack([Uo[1:], Uo[-1:]]).ravel(), np.vstack([Xo[1:], Xo[-1:]]).ravel()])
        lbg = np.concatenate([np.zeros(n * N), np.full(self._nh, -np.inf)])
        args = {"x0": w0, "p": np.concatenate([x, refs.T.ravel(), urefs.T.ravel()]), "lbg": lbg, "ubg": 0,
                "lbx": self._lbx, "ubx": self._ubx}
        if self._lam_g is not None:
            args["lam_g0"] = self._lam_g
        if self.deadline is not None and self.deadline - self.clock() <= MIN_SOLVE_S:
            raise CheckTimedOut(f"the NMPC's IPOPT solve {len(self.stats.solve_times) + 1} (no time left for it)")
        t0 = time.perf_counter()
        sol = self._solver(**args)
        self.stats.solve_times.append(time.perf_counter() - t0)
        st = self._solver.stats()
        if not st.get("success", False):
            if self.deadline is not None and (st.get("return_status") in TIMED_OUT
                                              or self.clock() > self.deadline):
                # stopped by its max_wall_time (or validate's watchdog): not a solution
                raise CheckTimedOut(f"the NMPC's IPOPT solve {len(self.stats.solve_times)} "
                                    f"({st.get('return_status')})")
            self.stats.failures += 1
        w = np.array(sol["x"]).ravel()
        self._w = w
        self._lam_g = np.array(sol["lam_g"]).ravel()
        U = w[:m * N].reshape(N, m).T
        X = w[m * N:].reshape(N, n).T
        return U, X, float(sol["f"])

    def step(self, x, refs, urefs=None) -> np.ndarray:
        """The input to hold over the next sample."""
        return self.solve(x, refs, urefs)[0][:, 0]


def closed_loop(mpc: NMPC, plant: Callable, x0, refs, urefs, steps: int):
    """Run the NMPC on `plant(x, u)` for `steps` samples; refs (steps+N+1, n), urefs
    (steps+N, m). Returns (xs (steps+1, n), us (steps, m))."""
    N = mpc.N
    xs, us = [np.asarray(x0, dtype=float)], []
    for k in range(steps):
        u = mpc.step(xs[-1], refs[k:k + N + 1].T, urefs[k:k + N].T)
        us.append(u)
        xs.append(np.asarray(plant(xs[-1], u), dtype=float))
        if not np.all(np.isfinite(xs[-1])):
            break
    return np.array(xs), np.array(us)


__all__ = ["NMPC", "NMPCStats", "TrackingReference", "closed_loop", "feedforward",
           "horizon_steps", "rk4_step", "tracking_cost"]
