"""What every check shares: the figures' dict, the sample points and references drawn
from the spec's validation section (`Context`), the default tolerances."""

from __future__ import annotations
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable
import casadi as ca
import numpy as np
from .budget import CheckTimedOut, cut_short
from .nmpc import TrackingReference, feedforward
from .reference import CasadiReferenceError, Shooter, System, fold


MOTION = 0.05


TAIL = 0.2        # closed loop: the error is judged over the last 20 % of the run


DIVERGED = 100.0  # closed loop: |x - x_ref| beyond 100 x max(start error, radius) is divergence


CHUNK = 20000     # offline_init iterations between two budget checks


TPBVP_ITERATIONS = 200000   # Algorithm 1 at the safe step size, to a 1e-9 relative lam


AGREEMENT_ITERATIONS = 500  # offline_init iterations compared between C and Python


#: The series of the exact model against cvodes over Ts (issue 19): no truncation to allow for
EXACT_SERIES_TOLERANCE = 1e-10

DEFAULT_TOLERANCES = {
    "model": 1e-4,          # max |F~ - F|, |G~ - G| over the region / max(1, |F|, |G|)
    "series": 1e-9,         # generated series vs CasADi on the truncated PMP system, at Ts
    "series_total": 1e-4,   # generated series vs CasADi on the exact PMP system, at Ts
    "tpbvp": 1e-6,          # |P (lam_offline - lam_casadi)| / |P lam_casadi| on the truncated model
    "tpbvp_exact": 1e-3,    # the same against the exact model (Taylor error / motion enters)
    "tpbvp_residual": 1e-9, # |phi(lam_casadi) - x_f| / max(1, |x_f|)
    "descent": 0.0,         # min cos(angle(descent step, -grad J)) must exceed this
    "agreement": 1e-12,     # C vs Python, relative, every function
    "closed_loop": 1.0,     # per start: RMS |e|_Q over the last TAIL of the run / over the first, strict
    "closed_loop_nmpc": math.inf,   # per start: tracking cost / the NMPC's (not gated unless set)
    "closed_loop_nothing": 1.0,     # per start: tracking cost / min(u = 0, feed-forward alone), strict
    "closed_loop_constraints": 1e-3,  # per start and state constraint: max(0, h) over the run (docs/constraints.md)
    "parameters": 1.0,      # model and closed_loop at perturbed runtime parameters: max figure / its tolerance
    "newton_tpbvp": 1e-8,   # algorithm newton: |P (lam0_generated - lam0_casadi)| / |P lam0_casadi|, truncated model
}


#: A check's status: PASS and FAIL judge the generated code; N/A (the check does not apply
#: to this spec, e.g. Algorithm 1's TPBVP for algorithm newton) and NO_REFERENCE (the
#: independent reference itself did not converge, so nothing of ours was judged) never
#: decide the verdict, and are shown as such, never as a pass.
PASS, FAIL, NOT_APPLICABLE, NO_REFERENCE = "pass", "fail", "n/a", "reference did not converge"


def result(name: str, figure: float, tolerance: float, passed: bool, *, figures=None,
           note: str = "", plot=None, status: str | None = None) -> dict[str, Any]:
    """One row of the report. `status` defaults to PASS / FAIL from `passed`; N/A and
    NO_REFERENCE rows count as not failed (`passed` True) but say what they are."""
    if status is None:
        status = PASS if passed else FAIL
    return {"name": name, "figure": float(figure), "tolerance": float(tolerance),
            "passed": status != FAIL, "status": status, "figures": figures or {}, "note": note,
            "plot": plot}


def not_applicable(name: str, why: str, tolerance: float = math.nan) -> dict[str, Any]:
    """A row for a check that does not apply to this spec: no figure (nan), never a verdict."""
    return result(name, math.nan, tolerance, True, note=f"not applicable: {why}", status=NOT_APPLICABLE,
                  figures={"applicable": False})


def is_newton(py) -> bool:
    return getattr(py, "ALGORITHM", None) == "newton"


def _rel(a, b) -> float:
    """|a - b|_inf / |b|_inf (0 when both vanish)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    den = float(np.max(np.abs(b), initial=0.0))
    num = float(np.max(np.abs(a - b), initial=0.0))
    if not (math.isfinite(num) and math.isfinite(den)):
        return math.inf
    if den == 0.0:
        return 0.0 if num == 0.0 else math.inf
    return num / den


@dataclass
class Context:
    """Everything the checks share: the model, the references and the generated code."""
    model: Any
    py: Any                          # the generated Python module
    c: Any = None                    # cbuild.CModule, or None when the build failed
    c_error: str = ""
    loop_c: Any = None               # the CModule the closed loop runs (default: c)
    loop_parameters: Any = None      # runtime parameters set on the closed loop's C controller
    progress: Callable[[str], None] = lambda msg: None
    seed: int = 0
    samples: int = 6
    exact: System = field(init=False)
    trunc: System = field(init=False)
    sh_exact: Shooter = field(init=False)
    sh_trunc: Shooter = field(init=False)

    def __post_init__(self):
        m = self.model
        self.Ts = float(m.controller.sample_time)
        self.x_bar = np.array([float(v) for v in m.x_bar], dtype=float)
        self.radius = np.array(m.validation.radius, dtype=float)
        self.exact = System.from_model(m)
        # expansion: exact: the controller's model is the exact one (no truncation to check)
        exact = getattr(m, "exact", False)
        self.trunc = self.exact if exact else self.exact.truncated(self.x_bar, int(m.taylor_order))
        # with the exact model the series is compared at 1e-10 (docs/exact.md): cvodes tighter
        self.sh_exact = Shooter(self.exact, abstol=1e-14, reltol=1e-14) if exact else Shooter(self.exact)
        self.sh_trunc = self.sh_exact if exact else Shooter(self.trunc)
        self.rng = np.random.default_rng(self.seed)
        probe = self.x_bar + self.radius * self.rng.uniform(-1, 1, (8, self.exact.n))
        self.on_sphere = bool(np.linalg.norm(self.x_bar) > 0 and self.exact.preserves_norm(probe))
        self.points = self.draw(self.samples)

    deadline: float | None = None
    doing: str = ""
    parent: Any = None               # the Context whose check this one's sub-checks are part of

    def now_doing(self, doing: str) -> None:
        """What the check is doing (the watchdog's and a cut-short row's "cut short at")."""
        self.doing = doing
        if self.parent is not None:
            self.parent.now_doing(doing)

    def tick(self, doing: str = "") -> None:
        """Called in every loop of a check: past the deadline the check stops, cut short,
        reporting the last thing it was doing."""
        if doing:
            self.now_doing(doing)
        if self.deadline is not None and time.perf_counter() > self.deadline:
            raise CheckTimedOut(self.doing)

    def remaining(self) -> float:
        """Seconds to this check's deadline (inf without one; negative past it)."""
        return math.inf if self.deadline is None else self.deadline - time.perf_counter()

    def late(self, extra: float = 0.0) -> bool:
        """True when `extra` more seconds would go past the deadline."""
        return self.deadline is not None and time.perf_counter() + extra > self.deadline

    def offline_init(self, x0, target, *, step_size=None, tolerance=None, max_iterations=None):
        """Algorithm 1 (the generated C when it built, else the Python) in chunks of CHUNK
        iterations with a budget check between them. Returns (lam, "" or why not)."""
        mu = float(self.py.STEP_SIZE if step_size is None else step_size)
        eps = float(self.py.TOLERANCE if tolerance is None else tolerance)
        left = int(self.py.MAX_ITERATIONS if max_iterations is None else max_iterations)
        lam, done = None, 0
        while left > 0:
            self.tick()
            k = min(CHUNK, left)
            if self.c is not None:
                rc, lam_new, it = self.c.offline_init_ex(x0, target, lam, mu, eps, k)
                lam_new = np.asarray(lam_new, dtype=float)
                if rc < 0:
                    return np.zeros(self.exact.n), "offline_init rejected its input"
                converged = rc == 0
            else:
                try:
                    lam_new, converged = np.asarray(self.py.offline_init(
                        x0, target, lam, step_size=mu, tolerance=eps, max_iterations=k)), True
                except RuntimeError as e:  # NotConverged
                    lam_new, converged = np.asarray(getattr(e, "lam", np.full(self.exact.n, np.nan))), False
            if not np.all(np.isfinite(lam_new)):
                return np.zeros(self.exact.n), f"offline_init diverged (mu = {mu:g})"
            lam, left, done = lam_new, left - k, done + k
            if converged:
                return lam, ""
        return lam, f"offline_init did not converge in {done} iterations (mu = {mu:g})"

    def closed_loop_starts(self, x_ref0) -> list[tuple[str, np.ndarray]]:
        """`validation.initial_state`, then `validation.starts` seeded states off x_ref(0)."""
        v = self.model.validation
        rng = np.random.default_rng([self.seed, 7])  # its own stream: the other checks' draws stay put
        out = []
        if v.initial_state is not None:
            out.append(("validation.initial_state", np.array(v.initial_state, dtype=float)))
        for i in range(int(v.starts)):
            s = rng.uniform(0.5, 1.0, self.exact.n) * rng.choice([-1.0, 1.0], self.exact.n)
            x0 = np.asarray(x_ref0, dtype=float) + self.radius * s
            if self.on_sphere:
                x0 = x0 * (np.linalg.norm(x_ref0) / np.linalg.norm(x0))
            out.append((f"seeded start {i + 1}", x0))
        return out

    def tol(self, check: str) -> float:
        default = DEFAULT_TOLERANCES[check]
        if check == "series" and getattr(self.model, "exact", False):
            default = EXACT_SERIES_TOLERANCE
        if default is None:
            default = float(np.max(self.radius))
        return float(self.model.validation.tolerance(check, default))

    def draw(self, k: int) -> np.ndarray:
        pts = self.x_bar + self.radius * self.rng.uniform(-1.0, 1.0, (k, self.exact.n))
        if self.on_sphere:
            r = np.linalg.norm(self.x_bar)
            pts = pts * (r / np.linalg.norm(pts, axis=1, keepdims=True))
        return pts

    def costate(self, x0: np.ndarray, in_range: bool = False) -> np.ndarray:
        """A random lam0 that moves the state by MOTION * |radius| over Ts."""
        M = self.exact.M(x0)
        v = self.rng.standard_normal(self.exact.n)
        if in_range:
            v = M @ v
        move = self.Ts * np.max(np.abs(M @ v))
        if move == 0.0:
            return np.zeros_like(v)
        return v * (MOTION * float(np.max(self.radius)) / move)

    def step_size(self, x0: np.ndarray) -> float:
        """1 / (Ts lambda_max(M Q_f M)): a gradient step that cannot overshoot."""
        M = self.exact.M(x0)
        lmax = float(np.max(np.linalg.eigvalsh(M @ self.exact.Q_f @ M)))
        return 1.0 / (self.Ts * lmax) if lmax > 0 else 0.0

    def reference(self) -> tuple[TrackingReference, str]:
        """x_ref(t), xdot_ref(t), the feed-forward u_ref(t) on the exact model, and a line
        saying which reference it is. The spec's `validation.reference` when given (with a
        note when the plant cannot follow it); otherwise the equilibrium nearest x-bar,
        held constant with its feed-forward input, which every plant can follow."""
        t = ca.SX.sym("t")
        ref = self.model.validation.reference
        if ref is not None:
            env = {"t": t}
            env.update({k: float(v) for k, v in dict(self.model.parameters).items()})
            track = TrackingReference(self.exact, t, ca.vertcat(*[ca.SX(fold(e, env)) for e in ref]))
            D = float(self.model.validation.duration)
            worst = 0.0
            for tt in np.linspace(0.0, D, 21):
                x, xd = track.x(tt), track.xdot(tt)
                miss = xd - self.exact.f(x) - self.exact.g(x) @ track.u(tt)
                worst = max(worst, float(np.max(np.abs(miss))) / max(1.0, float(np.max(np.abs(xd)))))
            kind = "validation.reference (spec)"
            if worst > 1e-6:
                kind += (f"; NOT a trajectory of the plant: max |xdot_ref - F - G u_ref| = {worst:.3g} "
                         "(relative), no controller can track it exactly")
            return track, kind
        x_e, u_e, miss = equilibrium(self.exact, self.x_bar)
        if miss > 1e-8:
            raise CasadiReferenceError(
                f"no equilibrium found near x-bar (residual {miss:.3g}): give validation.reference, "
                "a trajectory the plant can follow")
        track = TrackingReference(self.exact, t, ca.SX(ca.DM(x_e)) + 0 * t)
        return track, ("equilibrium nearest x-bar, x_e = [" + ", ".join(f"{v:.6g}" for v in x_e)
                       + "], held with u_e = [" + ", ".join(f"{v:.6g}" for v in u_e) + "]")


def equilibrium(system: System, x_bar, *, iterations: int = 50) -> tuple[np.ndarray, np.ndarray, float]:
    """(x_e, u_e, residual) with F(x_e) + G(x_e) u_e = 0, x_e nearest x_bar: x_bar itself
    when an input holds it, else Gauss-Newton with minimum-norm steps in (x, u) from
    (x_bar, feed-forward), which stays near the start."""
    x = np.asarray(x_bar, dtype=float).copy()
    u = feedforward(system, x, np.zeros(system.n))
    J = ca.Function("J", [system.x, system.u], [ca.jacobian(system.F + system.G @ system.u,
                                                            ca.vertcat(system.x, system.u))])
    scale = max(1.0, float(np.max(np.abs(system.f(x)))))
    for _ in range(iterations):
        r = system.f(x) + system.g(x) @ u
        if float(np.max(np.abs(r))) <= 1e-13 * scale:
            break
        dz = -np.linalg.pinv(np.array(J(x, u)), rcond=1e-12) @ r
        x, u = x + dz[:system.n], u + dz[system.n:]
    r = system.f(x) + system.g(x) @ u
    return x, u, float(np.max(np.abs(r))) / scale
