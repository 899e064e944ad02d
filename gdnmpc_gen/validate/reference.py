"""The independent CasADi reference: exact model, exact PMP flow, shooting TPBVP solver.

Everything here is built from the spec's own expression ASTs (``model.dynamics_ast``)
folded into CasADi SX, never from SymPy, the Taylor module or the IR, so that it can
judge all of them. The truncated system (F~, G~) is re-derived here too, with CasADi's
own directional derivatives, so the "pure series error" check does not trust taylor.py.

PMP convention (paper eqs. 1-5): H = 1/2 x'Qx + 1/2 u'Ru + lam'(F + G u), so
u* = -R^-1 G' lam, xdot = dH/dlam, lamdot = -dH/dx, both at u = u*.
"""

from __future__ import annotations

import contextlib
import math
import os
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import casadi as ca
import numpy as np

from .. import expr
from ..errors import GdnmpcError
from .budget import protect

__all__ = [
    "CasadiReferenceError", "ShootingNotConverged", "casadi_lib", "fold", "System",
    "Shooter", "TPBVPSolution", "taylor_expand", "plant_integrator", "plant_grid_integrator", "quiet_stderr",
]


class CasadiReferenceError(GdnmpcError):
    """The CasADi reference could not be built or evaluated (e.g. a malformed AST)."""


class ShootingNotConverged(CasadiReferenceError):
    """The TPBVP solver did not reach its residual tolerance; carries the last iterate
    so a caller can report how far off it was, but it is never returned as a solution."""

    def __init__(self, message: str, *, lam: np.ndarray, residual: float, iterations: int):
        super().__init__(message)
        self.lam, self.residual, self.iterations = lam, residual, iterations


@protect  # validate's watchdog never interrupts the restore of fd 2
@contextlib.contextmanager
def quiet_stderr():
    """Silence SUNDIALS' own prints (fd 2) while a trial step may legitimately fail;
    the failure still arrives as a RuntimeError."""
    try:
        fd = os.dup(2)
    except OSError:
        yield
        return
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(fd, 2)
        os.close(fd)


# --------------------------------------------------------------------------------------
# AST -> CasADi

def _num(text):
    return float(text)


def casadi_lib() -> dict[str, Any]:
    """The CasADi library for ``expr.evaluate`` (works on SX, MX, DM and floats)."""
    return {
        "num": _num,
        "pi": math.pi,
        "neg": lambda a: -a,
        "add": lambda a, b: a + b,
        "sub": lambda a, b: a - b,
        "mul": lambda a, b: a * b,
        "div": lambda a, b: a / b,
        "pow": lambda a, b: a ** b,
        "sin": ca.sin, "cos": ca.cos, "tan": ca.tan,
        "asin": ca.asin, "acos": ca.acos, "atan": ca.atan, "atan2": ca.atan2,
        "sinh": ca.sinh, "cosh": ca.cosh, "tanh": ca.tanh,
        "exp": ca.exp, "log": ca.log, "sqrt": ca.sqrt, "abs": ca.fabs,
    }


_LIB = casadi_lib()


def fold(ast, env: Mapping[str, Any]):
    """Fold an expression AST (docs/architecture.md, "Expression AST") into CasADi with
    ``expr.evaluate`` (iterative, so a 5000-term sum does not hit the recursion limit);
    numbers may also appear bare (the spec allows ``0``)."""
    if isinstance(ast, bool):
        raise CasadiReferenceError(f"not an expression: {ast!r}")
    if isinstance(ast, (int, float)):
        return float(ast)
    if not isinstance(ast, tuple) or not ast:
        raise CasadiReferenceError(f"not an expression AST: {ast!r}")
    try:
        return expr.evaluate(ast, env, _LIB)
    except expr.ExprError as e:
        raise CasadiReferenceError(f"cannot build the reference: {e}") from e
    except (KeyError, IndexError, TypeError) as e:
        raise CasadiReferenceError(f"malformed expression AST {ast!r}: {e!r}") from e


# --------------------------------------------------------------------------------------
# Taylor re-expansion with CasADi (independent of SymPy's series)

def taylor_expand(expr: ca.SX, x: ca.SX, x_bar: Sequence[float], order: int) -> ca.SX:
    """Total-degree-`order` Taylor polynomial of `expr` (any shape) in x around x_bar:
    sum_k 1/k! D^k f(x_bar)[d, ..., d] with d = x - x_bar, by nested directional
    derivatives (jtimes), so no multi-index bookkeeping can go wrong."""
    n = x.numel()
    shape = expr.shape
    flat = ca.reshape(expr, -1, 1)
    xb = ca.SX.sym("xb", n)
    d = ca.SX.sym("d", n)
    g = ca.substitute(flat, x, xb)
    total = g
    fact = 1.0
    for k in range(1, order + 1):
        g = ca.jtimes(g, xb, d)
        fact *= k
        total = total + g / fact
    xbar = ca.DM(np.asarray(x_bar, dtype=float).reshape(n, 1))
    poly = ca.substitute(total, ca.vertcat(xb, d), ca.vertcat(xbar, x - xbar))
    return ca.reshape(poly, shape[0], shape[1])


# --------------------------------------------------------------------------------------
# The system and its PMP equations

def _matrix(a, n: int, name: str) -> np.ndarray:
    m = np.asarray(a, dtype=float)
    if m.ndim == 1:
        m = np.diag(m)
    if m.shape != (n, n):
        raise CasadiReferenceError(f"{name} must be {n}x{n}, got {m.shape}")
    return m


class System:
    """xdot = F(x) + G(x) u with the running cost 1/2 (x'Qx + u'Ru), in CasADi SX."""

    def __init__(self, x: ca.SX, F: ca.SX, G: ca.SX, Q, R, Q_f=None):
        self.x = x
        self.n = x.numel()
        self.F = ca.reshape(F, self.n, 1)
        self.G = ca.reshape(G, self.n, -1) if G.numel() else ca.SX(self.n, 0)
        self.m = self.G.shape[1]
        self.Q = _matrix(Q, self.n, "Q")
        self.R = _matrix(R, self.m, "R")
        self.Q_f = _matrix(np.eye(self.n) if Q_f is None else Q_f, self.n, "Q_f")
        self.R_inv = np.linalg.inv(self.R)
        self.lam = ca.SX.sym("lam", self.n)
        self.u = ca.SX.sym("u", self.m)
        self.Mx = self.G @ ca.DM(self.R_inv) @ self.G.T
        self.u_star = -ca.DM(self.R_inv) @ self.G.T @ self.lam
        H = (0.5 * ca.dot(self.x, ca.DM(self.Q) @ self.x)
             + 0.5 * ca.dot(self.u, ca.DM(self.R) @ self.u)
             + ca.dot(self.lam, self.F + self.G @ self.u))
        at_u = lambda e: ca.substitute(e, self.u, self.u_star)  # noqa: E731
        self.xdot = at_u(ca.jacobian(H, self.lam).T)
        self.lamdot = at_u(-ca.jacobian(H, self.x).T)
        self.F_fun = ca.Function("F", [self.x], [self.F])
        self.G_fun = ca.Function("G", [self.x], [self.G])
        self.M_fun = ca.Function("M", [self.x], [self.Mx])
        self.u_fun = ca.Function("u_star", [self.x, self.lam], [self.u_star])
        self.pmp_fun = ca.Function("pmp", [self.x, self.lam], [self.xdot, self.lamdot])
        self.plant_fun = ca.Function("plant", [self.x, self.u], [self.F + self.G @ self.u])

    # -- construction -------------------------------------------------------------------
    @classmethod
    def from_model(cls, model) -> "System":
        """The exact system of a validated spec, from its original expression ASTs."""
        ast = model.dynamics_ast
        if ast is None:
            raise CasadiReferenceError("the model carries no dynamics ASTs to build the reference from")
        n, m = model.nx, model.nu
        x = ca.SX.sym("x", n)
        u = ca.SX.sym("u", m)
        env: dict[str, Any] = {}
        params = ast.get("parameters") if isinstance(ast, Mapping) else None
        if params is None:
            params = dict(model.parameters)
        env.update({k: float(v) for k, v in dict(params).items()})
        env.update({name: x[i] for i, name in enumerate(model.states)})
        if "f" in ast:
            env_u = dict(env)
            env_u.update({name: u[j] for j, name in enumerate(model.inputs)})
            f = ca.vertcat(*[ca.SX(fold(e, env_u)) for e in ast["f"]])
            G = ca.jacobian(f, u)
            F = ca.substitute(f, u, ca.SX.zeros(m))
            G = ca.substitute(G, u, ca.SX.zeros(m))
        else:
            F = ca.vertcat(*[ca.SX(fold(e, env)) for e in ast["F"]])
            rows = [ca.horzcat(*[ca.SX(fold(e, env)) for e in row]) for row in ast["G"]]
            G = ca.vertcat(*rows) if rows else ca.SX(n, 0)
        if F.numel() != n or G.shape != (n, m):
            raise CasadiReferenceError(f"dynamics shape F {F.shape}, G {G.shape} does not match n={n}, m={m}")
        num = lambda M: np.array(M.tolist(), dtype=float)  # noqa: E731
        return cls(x, F, G, num(model.Q), num(model.R), num(model.Q_f))

    def truncated(self, x_bar: Sequence[float], order: int) -> "System":
        """The Taylor-truncated system F~, G~ of total degree `order` around x_bar."""
        return System(self.x, taylor_expand(self.F, self.x, x_bar, order),
                      taylor_expand(self.G, self.x, x_bar, order), self.Q, self.R, self.Q_f)

    # -- numeric helpers ----------------------------------------------------------------
    def f(self, x) -> np.ndarray:
        return np.array(self.F_fun(x)).reshape(self.n)

    def g(self, x) -> np.ndarray:
        return np.array(self.G_fun(x)).reshape(self.n, self.m)

    def M(self, x) -> np.ndarray:
        return np.array(self.M_fun(x)).reshape(self.n, self.n)

    def control(self, x, lam) -> np.ndarray:
        return np.array(self.u_fun(x, lam)).reshape(self.m)

    def preserves_norm(self, points: np.ndarray, tol: float = 1e-12) -> bool:
        """True when x'F(x) = 0 and x'G(x) = 0 at every point: the flow keeps |x|
        (the unit quaternion), so only points on the sphere are meaningful."""
        for p in points:
            scale = 1.0 + np.linalg.norm(p) ** 2
            if abs(p @ self.f(p)) > tol * scale or np.max(np.abs(p @ self.g(p)), initial=0.0) > tol * scale:
                return False
        return True


# --------------------------------------------------------------------------------------
# Shooting

@dataclass(frozen=True)
class TPBVPSolution:
    lam_o: np.ndarray
    residual: float          # |phi(lam_o) - x_f|_inf on the reference integrator
    iterations: int
    segments: int


def multiple_shooting(x_o, lam_base, V, K: int, segment, terminal):
    """The residual of a K-segment multiple-shooting TPBVP and its Jacobian, as a function
    F(w, with_jac) -> (r, J or None) of the unknowns w = [alpha, z_1, ..., z_{K-1}]:
    lam_o = lam_base + V alpha, z_k = (x_k, lam_k) the node at t = k h. `segment(z,
    with_jac)` flows one segment -> (z_f, dz_f/dz or None); `terminal(z_T)` -> (r, dr/dz_T)
    the boundary condition at the end. Continuity rows z_f(k) - z_{k+1} between nodes.
    Shared by the Algorithm-1 TPBVP (Shooter) and newton's tracking TPBVP (TrackingShooter)."""
    x_o = np.asarray(x_o, dtype=float)
    n, r0 = x_o.size, V.shape[1]

    def F(w, with_jac):
        zs = [np.concatenate([x_o, lam_base + V @ w[:r0]])]
        zs += [w[r0 + 2 * n * (k - 1): r0 + 2 * n * k] for k in range(1, K)]
        res, rows = [], []
        for k, z in enumerate(zs):
            zf, Jz = segment(z, with_jac)
            last = k == K - 1
            if last:
                r, dr = terminal(zf)
            else:
                r = zf - zs[k + 1]
            res.append(r)
            if with_jac:
                blk = np.zeros((r.size, w.size))
                Jk = dr @ Jz if last else Jz
                if k == 0:
                    blk[:, :r0] = Jk[:, n:] @ V
                else:
                    c0 = r0 + 2 * n * (k - 1)
                    blk[:, c0:c0 + 2 * n] = Jk
                if not last:
                    c1 = r0 + 2 * n * k
                    blk[:, c1:c1 + 2 * n] -= np.eye(2 * n)
                rows.append(blk)
        return np.concatenate(res), (np.vstack(rows) if with_jac else None)

    return F


class Shooter:
    """The PMP flow of a System with cvodes, the shooting map phi and the TPBVP solver.

    Time is scaled to [0, 1] with the horizon as a parameter, so one integrator serves
    every T and every segment length."""

    def __init__(self, system: System, *, abstol: float = 1e-12, reltol: float = 1e-12):
        self.sys = system
        n = system.n
        z = ca.vertcat(system.x, system.lam)
        T = ca.SX.sym("T")
        ode = T * ca.vertcat(system.xdot, system.lamdot)
        opts = {"abstol": abstol, "reltol": reltol, "max_num_steps": 100000}
        self._int = ca.integrator("pmp_flow", "cvodes", {"x": z, "p": T, "ode": ode}, 0.0, 1.0, opts)
        Z = ca.MX.sym("Z", 2 * n)
        P = ca.MX.sym("P")
        zf = self._int(x0=Z, p=P)["xf"]
        self._flow = ca.Function("flow", [Z, P], [zf])
        self._flow_jac = ca.Function("flow_jac", [Z, P], [zf, ca.jacobian(zf, Z)])

    # -- the flow -----------------------------------------------------------------------
    def flow(self, x_o, lam_o, T: float) -> tuple[np.ndarray, np.ndarray]:
        """(x(T), lam(T)) of the PMP equations from (x_o, lam_o)."""
        n = self.sys.n
        if T == 0:
            return np.array(x_o, dtype=float), np.array(lam_o, dtype=float)
        with quiet_stderr():
            zf = np.array(self._flow(np.concatenate([x_o, lam_o]), T)).reshape(2 * n)
        if not np.all(np.isfinite(zf)):
            raise CasadiReferenceError("the PMP flow left the finite numbers")
        return zf[:n], zf[n:]

    def phi(self, x_o, lam_o, T: float) -> np.ndarray:
        """The shooting map: the final state reached from (x_o, lam_o) after T."""
        return self.flow(x_o, lam_o, T)[0]

    def phi_jacobian(self, x_o, lam_o, T: float) -> tuple[np.ndarray, np.ndarray]:
        """(phi, dphi/dlam_o) from cvodes forward sensitivities."""
        n = self.sys.n
        with quiet_stderr():
            zf, J = self._flow_jac(np.concatenate([x_o, lam_o]), T)
        return np.array(zf).reshape(2 * n)[:n], np.array(J)[:n, n:]

    def _segment(self, z0, h):
        with quiet_stderr():
            zf, J = self._flow_jac(z0, h)
        return np.array(zf).reshape(-1), np.array(J)

    # -- the TPBVP ----------------------------------------------------------------------
    def solve_tpbvp(self, x_o, x_f, T: float, *, lam_guess=None, segments: int = 1,
                    tol: float = 1e-10, max_iterations: int = 60, basis=None,
                    tick: Callable[[str], None] | None = None) -> TPBVPSolution:
        """lam_o with phi(x_o, lam_o, T) = x_f, by Gauss-Newton with a minimum-norm
        (pseudo-inverse) step and backtracking; `segments` > 1 is multiple shooting.

        The pseudo-inverse makes singular maps work (the unit quaternion: lam along x
        moves nothing, and phi stays on the sphere); starting from lam_guess (zeros by
        default) the null-space part of lam stays near its start. Converged means
        |phi(lam_o) - x_f|_inf <= tol * max(1, |x_f|_inf), re-measured by single shooting
        over the whole horizon; otherwise ShootingNotConverged.

        `basis` (n x r, orthonormal columns) restricts lam_o to lam_guess + basis @ alpha:
        with the range of M(x_o) this is the subspace Algorithm 1 moves in, and it takes
        away the weakly determined directions of an under-actuated map. `tick(what)` is
        called before every Gauss-Newton iteration and every trial step (validate's budget:
        it may raise to stop)."""
        n = self.sys.n
        tick = tick or (lambda what: None)
        x_o = np.asarray(x_o, dtype=float)
        x_f = np.asarray(x_f, dtype=float)
        lam0 = np.zeros(n) if lam_guess is None else np.asarray(lam_guess, dtype=float)
        V = np.eye(n) if basis is None else np.asarray(basis, dtype=float).reshape(n, -1)
        r0 = V.shape[1]
        K = int(segments)
        if K < 1:
            raise CasadiReferenceError("segments must be >= 1")
        h = T / K
        bound = tol * max(1.0, float(np.max(np.abs(x_f))))

        def segment(z, with_jac):
            if with_jac:
                return self._segment(z, h)
            with quiet_stderr():
                return np.array(self._flow(z, h)).reshape(-1), None

        terminal_jac = np.hstack([np.eye(n), np.zeros((n, n))])
        residual = multiple_shooting(x_o, lam0, V, K, segment,
                                     lambda zf: (zf[:n] - x_f, terminal_jac))

        # initial nodes from a forward roll-out of the guess, so that they lie on any
        # invariant manifold of the flow (an interpolated x off the unit sphere makes
        # the linearised equations inconsistent); interpolation if the roll-out fails
        w = [np.zeros(r0)]
        z = np.concatenate([x_o, lam0])
        for k in range(1, K):
            try:
                with quiet_stderr():
                    z = np.array(self._flow(z, h)).reshape(-1)
                ok = np.all(np.isfinite(z))
            except RuntimeError:
                ok = False
            if not ok:
                z = np.concatenate([x_o + (x_f - x_o) * k / K, lam0])
            w.append(z)
        w = np.concatenate(w)

        def norm(r):
            return float(np.max(np.abs(r))) if np.all(np.isfinite(r)) else math.inf

        it = 0
        tick("CasADi shooting, Gauss-Newton iteration 0")
        try:
            r, J = residual(w, True)
            it = 0
            while it < max_iterations:
                if norm(r) <= bound * 0.1:
                    break
                it += 1
                tick(f"CasADi shooting, Gauss-Newton iteration {it}")
                step = -np.linalg.lstsq(J, r, rcond=1e-8)[0]
                alpha, improved = 1.0, False
                for j in range(40):
                    if j:
                        tick(f"CasADi shooting, Gauss-Newton iteration {it}, trial step {j + 1}")
                    w_try = w + alpha * step
                    try:
                        r_try, _ = residual(w_try, False)
                    except RuntimeError:
                        r_try = np.full_like(r, np.inf)
                    if norm(r_try) < norm(r) or norm(r_try) <= bound * 0.1:
                        improved = True
                        break
                    alpha *= 0.5
                if not improved:
                    break
                w = w_try
                r, J = residual(w, True)
        except RuntimeError:
            pass  # the flow blew up at an accepted iterate: judged below like any miss
        lam_o = lam0 + V @ w[:r0]
        try:
            final = norm(self.phi(x_o, lam_o, T) - x_f)
        except (RuntimeError, CasadiReferenceError):
            final = math.inf
        # multiple shooting converged on its nodes, but the single-shooting re-measure over
        # the whole horizon amplifies the nodes' rounding (an unstable flow, T = 3): a few
        # single-shooting Gauss-Newton steps on alpha finish it, accepted only if they help
        for _ in range(3 if K > 1 and math.isfinite(final) else 0):
            if final <= bound:
                break
            tick("CasADi shooting, single-shooting polish")
            try:
                phi, Jl = self.phi_jacobian(x_o, lam_o, T)
                trial = lam_o - V @ np.linalg.lstsq(Jl @ V, phi - x_f, rcond=1e-8)[0]
                f_try = norm(self.phi(x_o, trial, T) - x_f)
            except (RuntimeError, CasadiReferenceError):
                break
            if not f_try < final:
                break
            lam_o, final = trial, f_try
        if not final <= bound:
            raise ShootingNotConverged(
                f"TPBVP shooting did not converge: |phi(lam_o) - x_f| = {final:.3e} > {bound:.3e} "
                f"after {it} Gauss-Newton iterations ({K} segment(s), T = {T:g})",
                lam=lam_o, residual=final, iterations=it)
        return TPBVPSolution(lam_o=lam_o, residual=final, iterations=it, segments=K)


def plant_integrator(system: System, Ts: float, *, abstol: float = 1e-12,
                     reltol: float = 1e-12) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """The exact plant over one sample with the input held (zero-order hold)."""
    n, m = system.n, system.m
    u = ca.SX.sym("u_hold", m)
    ode = system.F + system.G @ u
    I = ca.integrator("plant", "cvodes", {"x": system.x, "p": u, "ode": ode}, 0.0, float(Ts),
                      {"abstol": abstol, "reltol": reltol, "max_num_steps": 100000})

    def step(x, u_val):
        return np.array(I(x0=np.asarray(x, float), p=np.asarray(u_val, float))["xf"]).reshape(n)

    return step


def plant_grid_integrator(system: System, Ts: float, steps: int, *, abstol: float = 1e-12,
                          reltol: float = 1e-12) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """The exact plant over `steps` samples under a given input sequence (zero-order hold,
    `us` (steps, m)) in ONE cvodes call (CasADi's piecewise-constant controls on the output
    grid): xs (steps, n), the state at the end of each sample. For open-loop runs (doing
    nothing, the feed-forward alone): 5000 samples in milliseconds instead of seconds.
    RuntimeError where cvodes gives up (the caller steps sample by sample to find where)."""
    n = system.n
    grid = (float(Ts) * np.arange(1, int(steps) + 1)).tolist()
    u = ca.SX.sym("u_grid", system.m)
    I = ca.integrator("plant_grid", "cvodes", {"x": system.x, "u": u, "ode": system.F + system.G @ u},
                      0.0, grid, {"abstol": abstol, "reltol": reltol, "max_num_steps": 100000})

    def run(x0, us):
        us = np.asarray(us, float).reshape(int(steps), system.m)
        with quiet_stderr():
            xf = I(x0=np.asarray(x0, float), u=us.T)["xf"]
        return np.array(xf).reshape(n, int(steps)).T

    return run


# --------------------------------------------------------------------------------------
# The tracking TPBVP of algorithm newton (docs/newton.md), built from the System alone

class TrackingShooter:
    """The tracking PMP flow of a System with cvodes: running cost 1/2 (x - r)'Q(x - r) +
    1/2 (u - u_ref)'R(u - u_ref), u* = u_ref - R^-1 G'lam, lamdot = -dH/dx at u*, and the
    residual lam(T) - Q_f (x(T) - r) ("weight") or x(T) - r ("hard"). Derived with CasADi's
    own differentiation, independent of pmp.py and the IR. With u_min / u_max, u* is the
    clip of that on the box (docs/limits.md, newton)."""

    def __init__(self, system: System, r, u_ref, terminal: str = "weight", *,
                 abstol: float = 1e-13, reltol: float = 1e-13, u_min=None, u_max=None,
                 max_num_steps: int = 200000, penalty=None):
        s = system
        self.sys, self.terminal = s, terminal
        self.r = np.asarray(r, dtype=float).reshape(s.n)
        self.u_ref = np.asarray(u_ref, dtype=float).reshape(s.m)
        r_, ur = ca.DM(self.r), ca.DM(self.u_ref)
        e, d = s.x - r_, s.u - ur
        H = (0.5 * ca.dot(e, ca.DM(s.Q) @ e) + 0.5 * ca.dot(d, ca.DM(s.R) @ d)
             + ca.dot(s.lam, s.F + s.G @ s.u))
        # state constraints (docs/constraints.md): penalty = (h, h_T, rho, beta), h and h_T
        # CasADi Functions of x (or None); rho softplus_beta(h) added to the running cost and
        # to the terminal one, differentiated by CasADi here
        self._terminal_pen = None
        if penalty is not None:
            h, hT, rho, beta = penalty
            sp_ = lambda v: rho / beta * ca.log(1 + ca.exp(beta * v))  # noqa: E731
            if h is not None:
                H = H + ca.sum1(sp_(h(s.x)))
            if hT is not None:
                V = ca.sum1(sp_(hT(s.x)))
                gV = ca.jacobian(V, s.x).T
                self._terminal_pen = ca.Function("terminal_pen", [s.x], [gV, ca.jacobian(gV, s.x)])
        u_star = ur - ca.DM(s.R_inv) @ s.G.T @ s.lam
        if u_min is not None or u_max is not None:
            # the minimiser over the box u_min <= u <= u_max (R diagonal, as the loader asks
            # for newton: the clip per input); lamdot keeps -dH/dx at u fixed (the box does not
            # depend on x). The flow is only piecewise smooth: cvodes resolves the kinks by
            # its error control.
            lo = np.full(s.m, -np.inf) if u_min is None else np.asarray(u_min, dtype=float)
            hi = np.full(s.m, np.inf) if u_max is None else np.asarray(u_max, dtype=float)
            u_star = ca.fmin(ca.fmax(u_star, ca.DM(np.maximum(lo, -1e300))), ca.DM(np.minimum(hi, 1e300)))
        at_u = lambda v: ca.substitute(v, s.u, u_star)  # noqa: E731
        self.u_fun = ca.Function("u_track", [s.x, s.lam], [u_star])
        z = ca.vertcat(s.x, s.lam)
        T = ca.SX.sym("T")
        ode = T * ca.vertcat(at_u(ca.jacobian(H, s.lam).T), at_u(-ca.jacobian(H, s.x).T))
        opts = {"abstol": abstol, "reltol": reltol, "max_num_steps": int(max_num_steps)}
        self._int = ca.integrator("track_flow", "cvodes", {"x": z, "p": T, "ode": ode}, 0.0, 1.0, opts)
        Z, P = ca.MX.sym("Z", 2 * s.n), ca.MX.sym("P")
        zf = self._int(x0=Z, p=P)["xf"]
        self._flow = ca.Function("flow", [Z, P], [zf])
        self._flow_jac = ca.Function("flow_jac", [Z, P], [zf, ca.jacobian(zf, Z)])

    def flow(self, x0, lam0, T: float, with_jac: bool = False):
        """z(T) = (x(T), lam(T)) and, with_jac, dz(T)/dz(0) (cvodes forward sensitivities)."""
        z0 = np.concatenate([np.asarray(x0, dtype=float), np.asarray(lam0, dtype=float)])
        with quiet_stderr():
            if with_jac:
                zf, J = self._flow_jac(z0, T)
                return np.array(zf).reshape(-1), np.array(J)
            return np.array(self._flow(z0, T)).reshape(-1), None

    def residual(self, zT) -> tuple[np.ndarray, np.ndarray]:
        """(res, d res / d z(T))."""
        n = self.sys.n
        if self.terminal == "hard":
            return zT[:n] - self.r, np.hstack([np.eye(n), np.zeros((n, n))])
        res, jac = zT[n:] - self.sys.Q_f @ (zT[:n] - self.r), np.hstack([-self.sys.Q_f, np.eye(n)])
        if self._terminal_pen is not None:
            g, Hs = (np.array(v) for v in self._terminal_pen(zT[:n]))
            res, jac = res - g.reshape(n), jac - np.hstack([Hs, np.zeros((n, n))])
        return res, jac

    def solve(self, x0, T: float, *, lam_guess=None, segments: int = 8, tol: float = 1e-13,
              max_iterations: int = 50, tick: Callable[[str], None] | None = None,
              info: dict | None = None, min_iterations: int = 0) -> tuple[np.ndarray, float]:
        """lam0 of the TPBVP by multiple shooting (`segments` nodes, Gauss-Newton with a
        least-squares step and backtracking on the residual's norm): (lam0, |res|_inf by
        single shooting over T at lam0). The nodes start on a roll-out of lam_guess (zeros by
        default; where the roll-out leaves cvodes' reach, the rest of the nodes hold the last
        point reached). `tick(what)` is called before every flow (validate's budget: it may
        raise to stop). `info`, when given, receives "multiple_shooting_residual" (|.|_inf of
        the continuity defects and the terminal residual at the end), "iterations" and
        "single_shooting_residual" (inf where cvodes cannot integrate the horizon in one go).
        `min_iterations` Gauss-Newton steps are taken even below `tol` (each accepted unless it
        takes the residual above max(its value, tol)): started from a candidate solution, the
        first step is the linearised error of the candidate."""
        n, K = self.sys.n, int(segments)
        h = T / K
        x0 = np.asarray(x0, dtype=float)
        lam = np.zeros(n) if lam_guess is None else np.asarray(lam_guess, dtype=float)
        tick = tick or (lambda what: None)
        w = [lam]
        z = np.concatenate([x0, lam])
        for k in range(1, K):
            tick(f"CasADi multiple shooting: roll-out, node {k}/{K}")
            try:
                z_new, _ = self.flow(z[:n], z[n:], h)
                if np.all(np.isfinite(z_new)):
                    z = z_new
            except RuntimeError:
                pass
            w.append(z)
        w = np.concatenate(w)

        def seg(z, jac):
            tick("CasADi multiple shooting")
            return self.flow(z[:n], z[n:], h, jac)

        F = multiple_shooting(x0, np.zeros(n), np.eye(n), K, seg, self.residual)

        def norm(r):
            return float(np.max(np.abs(r))) if np.all(np.isfinite(r)) else math.inf

        it = 0
        try:
            r, J = F(w, True)
        except RuntimeError:
            r, J = np.full(2 * n * (K - 1) + n, np.inf), None
        while J is not None and it < max_iterations:
            if norm(r) <= tol and it >= min_iterations:
                break
            accept = max(norm(r), tol) if it < min_iterations else norm(r)
            step = -np.linalg.lstsq(J, r, rcond=1e-12)[0]
            alpha = 1.0
            for _ in range(30):
                try:
                    r_try, _ = F(w + alpha * step, False)
                except RuntimeError:
                    r_try = np.full_like(r, np.inf)
                if norm(r_try) < accept or (it < min_iterations and norm(r_try) <= accept):
                    break
                alpha *= 0.5
            else:
                break
            w = w + alpha * step
            it += 1
            try:
                r, J = F(w, True)
            except RuntimeError:
                break
        lam0 = w[:n]
        try:
            zT, _ = self.flow(x0, lam0, T)
            single = norm(self.residual(zT)[0])
        except RuntimeError:
            single = math.inf
        if info is not None:
            info.update({"multiple_shooting_residual": norm(r), "iterations": it,
                         "single_shooting_residual": single})
        return lam0, single
