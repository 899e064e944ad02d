"""The validation checks: generated code (a black box) against the CasADi reference.

Each check returns a dict ``{name, figure, figures, tolerance, passed, note}`` (plus a
``plot`` entry of arrays for report.py, dropped from the JSON). Sample points are drawn,
seeded, from the box x-bar +- radius of the spec's ``validation:`` section.

Decisions, documented here because they change what a figure means:

* Norm-preserving systems (x'F = 0 and x'G = 0 on the samples, e.g. the unit quaternion)
  have their sample points projected onto the sphere |x| = |x-bar|: the real plant never
  leaves it, and points off it would test the model where it is never used.
* Costates lam0 are drawn so that the state moves by about ``MOTION`` (5 %) of the
  validation radius over one sample Ts (|Ts M(x0) lam0|_inf = 0.05 |radius|_inf): the
  regime the controller actually runs in. For the TPBVP and descent checks lam is drawn in
  the range of M(x0) (the part of lam that moves anything).
* Tolerances are relative unless the name says otherwise; every one can be set in the
  spec under ``validation.tolerances`` with the keys of DEFAULT_TOLERANCES.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import casadi as ca
import numpy as np

from .limits import bound_figures, input_bounds
from .nmpc import NMPC, TrackingReference, feedforward, tracking_cost
from ..conditioning import chain_factor, cond_factor
from .reference import (CasadiReferenceError, Shooter, ShootingNotConverged, System, TrackingShooter, fold,
                        plant_grid_integrator, plant_integrator)

from ..model import VALIDATION_CHECKS  # noqa: E402

MOTION = 0.05
TAIL = 0.2        # closed loop: the error is judged over the last 20 % of the run
DIVERGED = 100.0  # closed loop: |x - x_ref| beyond 100 x max(start error, radius) is divergence
                  # (10 x called the newton cart-pole's first cart move, 0.1 m, divergence)
CHUNK = 20000     # offline_init iterations between two budget checks
TPBVP_ITERATIONS = 200000   # Algorithm 1 at the safe step size, to a 1e-9 relative lam
AGREEMENT_ITERATIONS = 500  # offline_init iterations compared between C and Python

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
    "parameters": 1.0,      # model and closed_loop at perturbed runtime parameters: max figure / its tolerance
    "newton_tpbvp": 1e-8,   # algorithm newton: |P (lam0_generated - lam0_casadi)| / |P lam0_casadi|, truncated model
}


class CheckTimedOut(Exception):
    """A check ran past its budget (validation.budget); carries what it was doing."""

assert tuple(DEFAULT_TOLERANCES) == VALIDATION_CHECKS  # the spec loader accepts exactly these keys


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
        self.trunc = self.exact.truncated(self.x_bar, int(m.taylor_order))
        self.sh_exact = Shooter(self.exact)
        self.sh_trunc = Shooter(self.trunc)
        self.rng = np.random.default_rng(self.seed)
        probe = self.x_bar + self.radius * self.rng.uniform(-1, 1, (8, self.exact.n))
        self.on_sphere = bool(np.linalg.norm(self.x_bar) > 0 and self.exact.preserves_norm(probe))
        self.points = self.draw(self.samples)

    deadline: float | None = None
    doing: str = ""

    def tick(self, doing: str = "") -> None:
        """Called in every loop of a check: past the deadline the check stops with
        `timed out`, reporting the last thing it was doing."""
        if doing:
            self.doing = doing
        if self.deadline is not None and time.perf_counter() > self.deadline:
            raise CheckTimedOut(self.doing)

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


# --------------------------------------------------------------------------------------

def check_model(ctx: Context) -> dict:
    """(a) the Taylor truncation error of the generated F~, G~ against the exact F, G."""
    pts = np.vstack([ctx.points, ctx.draw(8 * ctx.samples)])  # cheap: more points
    eF = eG = 0.0
    scale = 1.0
    for x in pts:
        F, G = ctx.exact.f(x), ctx.exact.g(x)
        eF = max(eF, float(np.max(np.abs(np.asarray(ctx.py.F(x)) - F), initial=0.0)))
        eG = max(eG, float(np.max(np.abs(np.asarray(ctx.py.G(x)) - G), initial=0.0)))
        scale = max(scale, float(np.max(np.abs(F), initial=0.0)), float(np.max(np.abs(G), initial=0.0)))
    fig = max(eF, eG) / scale
    tol = ctx.tol("model")
    return result("model", fig, tol, fig <= tol,
                  figures={"max_abs_F_error": eF, "max_abs_G_error": eG, "scale": scale,
                           "points": int(len(pts)), "taylor_order": int(ctx.model.taylor_order)},
                  note=f"|F~-F|, |G~-G| over {len(pts)} points of the region, relative to max(1,|F|,|G|)")


def _zrel(x, lam, xr, lr) -> float:
    return max(_rel(x, xr), _rel(lam, lr))


def check_series(ctx: Context) -> list[dict]:
    """(b) generated series(x0, lam0, Ts) vs CasADi on the truncated and the exact PMP."""
    pure, total = [], []
    t_grid = np.linspace(0.0, ctx.Ts, 11)[1:]
    err_t = np.zeros_like(t_grid)
    M = int(ctx.model.series_order)
    err_m = np.zeros(M + 1)
    for i, x0 in enumerate(ctx.points):
        lam0 = ctx.costate(x0)
        xg, lg = ctx.py.series(x0, lam0, ctx.Ts)
        xt, lt = ctx.sh_trunc.flow(x0, lam0, ctx.Ts)
        xe, le = ctx.sh_exact.flow(x0, lam0, ctx.Ts)
        pure.append(_zrel(xg, lg, xt, lt))
        total.append(_zrel(xg, lg, xe, le))
        if i == 0:
            for j, t in enumerate(t_grid):
                xgt, lgt = ctx.py.series(x0, lam0, t)
                xtt, ltt = ctx.sh_trunc.flow(x0, lam0, t)
                err_t[j] = _zrel(xgt, lgt, xtt, ltt)
            a, b = ctx.py.series_coefficients(x0, lam0)
            a, b = np.asarray(a), np.asarray(b)
            powers = ctx.Ts ** np.arange(M + 1)
            for k in range(M + 1):
                xk = powers[:k + 1] @ a[:k + 1]
                lk = powers[:k + 1] @ b[:k + 1]
                err_m[k] = _zrel(xk, lk, xt, lt)
    tp, tt = ctx.tol("series"), ctx.tol("series_total")
    plot = {"t": t_grid.tolist(), "err_t": err_t.tolist(), "orders": list(range(M + 1)),
            "err_m": err_m.tolist()}
    r1 = result("series", max(pure), tp, max(pure) <= tp,
                figures={"max_rel_error_truncated_pmp": max(pure), "per_sample": pure,
                         "series_order": M},
                note="series at t = Ts vs cvodes on the truncated PMP system (pure series error)",
                plot=plot)
    r2 = result("series_total", max(total), tt, max(total) <= tt,
                figures={"max_rel_error_exact_pmp": max(total), "per_sample": total},
                note="series at t = Ts vs cvodes on the exact PMP system (Taylor + series error)")
    return [r1, r2]


def range_basis(M: np.ndarray) -> np.ndarray:
    """Orthonormal basis (n x r) of the range of the symmetric PSD matrix M."""
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    return V[:, w > 1e-10 * max(float(np.max(np.abs(w))), 1e-300)]


def check_tpbvp(ctx: Context) -> list[dict]:
    """(c) offline_init (Algorithm 1) vs the CasADi shooting lam_o*, and the residuals.

    Targets are reachable by construction: x_f = phi(x0, lam_true), lam_true in range M(x0).
    Both solvers look for lam in range M(x0) (Algorithm 1 never leaves it from lam = 0,
    and outside it the map is flat or weakly determined). `tpbvp` uses the truncated
    model (what the generated code is meant to solve: algorithm + series error only);
    `tpbvp_exact` the exact model (adds the Taylor error, relative to the motion).

    Not applicable (three N/A rows) for algorithm newton, whose controller never runs
    Algorithm 1 (newton_tpbvp checks its TPBVP), and for Q_f = 0, where Algorithm 1's
    objective e'Q_f e vanishes identically; a sample point where M Q_f M = 0 is skipped."""
    why = _algorithm_1_not_applicable(ctx)
    if why:
        return [not_applicable(n, why, ctx.tol(n)) for n in ("tpbvp", "tpbvp_exact", "tpbvp_residual")]
    out = {"trunc": [], "exact": []}
    resid, hits, notes = [], [], []
    failed = False           # any failure, offline_init included
    shooting_failed = False  # the CasADi reference itself did not converge
    for x0 in ctx.points:
        lam_true = ctx.costate(x0, in_range=True)
        V = range_basis(ctx.exact.M(x0))
        mu = ctx.step_size(x0)
        if not mu > 0.0 or not math.isfinite(mu):
            notes.append("a sample point where M Q_f M = 0 skipped (Algorithm 1 cannot move lam there)")
            continue
        # |d| ~ Ts lmax |dlam| = |dlam| / mu: stop when lam is good to ~1e-9 relative
        eps = 1e-9 * float(np.max(np.abs(lam_true))) / mu
        for kind, sh in (("trunc", ctx.sh_trunc), ("exact", ctx.sh_exact)):
            x_f = sh.phi(x0, lam_true, ctx.Ts)
            try:
                sol = sh.solve_tpbvp(x0, x_f, ctx.Ts, basis=V)
            except ShootingNotConverged as e:
                notes.append(f"{kind}: {e}")
                failed = shooting_failed = True
                resid.append(e.residual)
                continue
            resid.append(sol.residual / max(1.0, float(np.max(np.abs(x_f)))))
            ctx.tick(f"tpbvp, {kind} model, sample {len(out[kind]) + 1}/{len(ctx.points)}")
            lam_off, why = ctx.offline_init(x0, x_f, step_size=mu, tolerance=eps,
                                            max_iterations=TPBVP_ITERATIONS)
            if why:
                notes.append(f"offline_init ({kind}): {why}")
                failed = True
                continue
            P = V @ V.T
            out[kind].append(_rel(P @ lam_off, P @ sol.lam_o))
            if kind == "exact":
                hit = ctx.sh_exact.phi(x0, lam_off, ctx.Ts)
                hits.append(float(np.max(np.abs(hit - x_f))) / float(np.max(np.abs(x_f - x0))))
    res = []
    for name, kind, what in (("tpbvp", "trunc", "truncated"), ("tpbvp_exact", "exact", "exact")):
        tol = ctx.tol(name)
        fig = max(out[kind]) if out[kind] and not failed else math.inf
        figures = {"max_rel_lam_difference_in_range_M": fig, "per_sample": out[kind]}
        if kind == "exact":
            figures["max_miss_of_offline_lam_on_exact_phi_rel_to_motion"] = max(hits) if hits else math.inf
        res.append(result(name, fig, tol, fig <= tol, figures=figures,
                          note="; ".join(notes) or
                          f"offline_init vs CasADi single shooting at T = Ts on the {what} PMP system, in range M(x0)",
                          plot={"residuals": resid, "differences": out["trunc"],
                                "differences_exact": out["exact"], "hits": hits} if kind == "trunc" else None))
    tol_r = ctx.tol("tpbvp_residual")
    figr = max(resid) if resid else math.inf
    res.append(result("tpbvp_residual", figr, tol_r, (not shooting_failed) and figr <= tol_r,
                      figures={"max_rel_residual": figr, "per_sample": resid},
                      note="; ".join(notes) or "|phi(lam_o*) - x_f| / max(1, |x_f|) of the CasADi shooting solutions"))
    return res


def check_descent(ctx: Context) -> dict:
    """(d) the generated descent step lowers J(lam) = e'Q_f e, e = phi(lam) - x_ref, on the
    exact CasADi phi; the paper's literal sign (lam - h d) raises it. Not applicable for
    algorithm newton (no descent step in its controller) and for Q_f = 0 (J vanishes
    identically); a sample where J or the step vanishes is skipped (noted)."""
    why = _algorithm_1_not_applicable(ctx)
    if why:
        return not_applicable("descent", why, ctx.tol("descent"))
    Qf = ctx.exact.Q_f
    skipped = 0
    ratios, paper, cosines = [], [], []
    for x0 in ctx.points:
        lam = ctx.costate(x0, in_range=True)
        # a reachable reference that differs from phi(lam) even when range M is 1-D
        x_ref = ctx.sh_exact.phi(x0, ctx.rng.uniform(0.2, 0.8) * ctx.costate(x0, in_range=True), ctx.Ts)
        x_f, Jphi = ctx.sh_exact.phi_jacobian(x0, lam, ctx.Ts)
        e = x_f - x_ref
        J0 = float(e @ Qf @ e)
        d = np.asarray(ctx.py.descent(x0, x_f, x_ref), dtype=float)
        grad = 2.0 * Jphi.T @ Qf @ e
        h = 0.1 * ctx.step_size(x0)
        if not (J0 > 0.0 and h > 0.0 and math.isfinite(h) and np.linalg.norm(grad) > 0.0):
            skipped += 1  # J or its gradient vanishes here (Q_f singular along e): nothing to descend
            continue
        cosines.append(float(-grad @ d / (np.linalg.norm(grad) * np.linalg.norm(d) + 1e-300)))
        for sign, store in ((1.0, ratios), (-1.0, paper)):
            e1 = ctx.sh_exact.phi(x0, lam + sign * h * d, ctx.Ts) - x_ref
            store.append(float(e1 @ Qf @ e1) / J0 if J0 > 0 else math.inf)
    tol = ctx.tol("descent")
    if not cosines:
        return not_applicable("descent", f"J = e'Q_f e or its gradient vanishes on all {skipped} samples", tol)
    fig = min(cosines)
    passed = fig > tol and max(ratios) < 1.0
    return result("descent", fig, tol, passed,
                  figures={"min_cos_to_minus_grad": fig, "max_J_ratio_corrected_sign": max(ratios),
                           "min_J_ratio_paper_sign": min(paper), "per_sample_J_ratio": ratios,
                           "skipped_samples": skipped},
                  note=("passes when cos > tol and J ratio < 1: figure = min over samples of "
                        "cos(d, -grad J) and J(lam + h d)/J(lam) < 1 on every sample with "
                        "h = 0.1/(Ts lmax(M Qf M)); "
                        f"the paper's literal sign gives ratio >= {min(paper):.3g}"
                        + (f"; {skipped} sample(s) where J vanishes skipped" if skipped else "")))


def _algorithm_1_not_applicable(ctx: Context) -> str:
    """Why the checks of Algorithms 1-3 (tpbvp, descent) do not apply, or ""."""
    if is_newton(ctx.py):
        return ("algorithm newton: its controller solves the tracking TPBVP by Newton (checked by "
                "newton_tpbvp and closed_loop), not Algorithm 1's gradient descent")
    if not np.any(ctx.exact.Q_f):
        return "cost.Q_f = 0: Algorithm 1's objective e'Q_f e vanishes identically, there is nothing to descend"
    return ""


def check_agreement(ctx: Context) -> dict:
    """(e) the generated C (ctypes) equals the generated Python, function by function."""
    tol = ctx.tol("agreement")
    if ctx.c is None:
        return result("agreement", math.inf, tol, False, note=f"C build failed: {ctx.c_error}")
    py, c = ctx.py, ctx.c
    worst: dict[str, float] = {}
    raw: dict[str, float] = {}
    newton = getattr(py, "ALGORITHM", None) == "newton"
    conds: list[float] = []
    unscaled = 0.0
    chain = newton_chain(py) if newton else 1.0

    def cmp(name, a, b):
        worst[name] = max(worst.get(name, 0.0), _rel(a, b))

    for x0 in ctx.points:
        lam0 = ctx.costate(x0)
        x1 = ctx.draw(1)[0]
        x2 = ctx.draw(1)[0]
        cmp("F", c.F(x0), py.F(x0))
        cmp("G", c.G(x0), py.G(x0))
        cmp("M", c.M(x0), py.M(x0))
        cmp("control", c.control(x0, lam0), py.control(x0, lam0))
        cmp("descent", c.descent(x0, x1, x2), py.descent(x0, x1, x2))
        # coefficient k weighted by Ts^k, its term in the series at t = Ts: raw high-order
        # coefficients carry cancellation (lam ~ 1e3 squared) and differ by more ulps than
        # they can ever contribute; the raw difference is reported as well
        ca_, cb_ = c.series_coefficients(x0, lam0)
        pa, pb = py.series_coefficients(x0, lam0)
        w = (ctx.Ts ** np.arange(np.shape(pa)[0]))[:, None]
        cmp("series_coefficients", np.concatenate([(w * ca_).ravel(), (w * cb_).ravel()]),
            np.concatenate([np.ravel(w * pa), np.ravel(w * pb)]))
        ci, pi_ = c.input_coefficients(x0, lam0), np.asarray(py.input_coefficients(x0, lam0))
        cmp("input_coefficients", w * ci, w * pi_)
        raw["series_coefficients"] = max(raw.get("series_coefficients", 0.0),
                                         _rel(np.concatenate([ca_.ravel(), cb_.ravel()]),
                                              np.concatenate([np.ravel(pa), np.ravel(pb)])))
        raw["input_coefficients"] = max(raw.get("input_coefficients", 0.0), _rel(ci, pi_))
        for t in (0.5 * ctx.Ts, ctx.Ts):
            cx, cl = c.series(x0, lam0, t)
            px, pl = py.series(x0, lam0, t)
            cmp("series", np.concatenate([cx, cl]), np.concatenate([px, pl]))
        # offline_init with the spec's own mu and tolerance on a reachable target, the same
        # bounded number of iterations in both (agreement of the iteration, not of its
        # convergence: the tpbvp check runs it to the end)
        ctx.tick("agreement")
        try:
            target = ctx.sh_exact.phi(x0, ctx.costate(x0, in_range=True), ctx.Ts)
        except (RuntimeError, CasadiReferenceError):
            # cvodes could not integrate this sample (stiff or escaping): any point of the
            # region serves, the comparison is of a bounded number of iterations
            target = ctx.draw(1)[0]
        iters = min(int(py.MAX_ITERATIONS), AGREEMENT_ITERATIONS)
        rc, lam_c, _ = c.offline_init_ex(x0, target, None, float(py.STEP_SIZE),
                                         float(py.TOLERANCE), iters)
        try:
            lam_p = py.offline_init(x0, target, max_iterations=iters)
            ok_p = True
        except RuntimeError as e:
            lam_p, ok_p = getattr(e, "lam", np.full(ctx.exact.n, np.nan)), False
        cmp("offline_init", lam_c, lam_p)
        if (rc == 0) != ok_p:
            worst["offline_init_status"] = math.inf
        if newton:
            continue  # the controller steps below, on their own points
        # a few controller steps
        ctrl_p = py.Controller(lam0)
        cc = c.controller()
        c.controller_init(cc, lam0)
        x = x0.copy()
        for _k in range(5):
            r = ctx.draw(1)[0]
            up = ctrl_p.step(x, r)
            rc, uc = c.controller_step(cc, x, r)
            cmp("controller_step", uc, up)
            if rc != 0:
                worst["controller_step_status"] = math.inf
            # the next measurement from the region, not an Euler step of the model: the
            # comparison needs finite states, and a badly scaled model (the CSTR in its
            # own units) leaves the finite numbers in a few explicit steps
            x = ctx.draw(1)[0]
    if newton:
        # algorithm newton: the C controller from its cold start at a sample point towards
        # x-bar (C only: the cold start's FIRST_ITERATIONS are the expensive part in Python),
        # then AGREEMENT_NEWTON_STEPS warm steps along the exact plant, each taken by C and by
        # Python from the same controller state (C's struct copied into Python's
        # Controller, field by field) and the same measurement: the step function compared,
        # input for input. A Newton solve amplifies the rounding of its residual by cond(J):
        # both solves are right to that, so the difference is compared to tol x cond(J)
        # (CasADi at Python's solution, rounded up to 10^k, as the C self-test) x sqrt(K (M+1))
        # (the residual is the end of K chained series of M+1 terms, whose rounding errors add
        # up like a random walk). Where CasADi cannot integrate the horizon (CV_TOO_MUCH_WORK
        # even with max_num_steps raised) the step is compared but not judged (counted).
        plant = plant_integrator(ctx.exact, ctx.Ts)
        not_judged, codes, skipped = 0, [], 0
        t_steps, n_steps = 0.0, 0
        def late(extra: float = 0.0) -> bool:
            return ctx.deadline is not None and time.perf_counter() + extra > ctx.deadline

        for x0 in ctx.points[:AGREEMENT_NEWTON_POINTS]:
            # the budget, softly: a point whose Python steps (and cond(J)) would not fit is
            # skipped and counted, never the check timed out (the functions above stand)
            if late(1.5 * AGREEMENT_NEWTON_STEPS * t_steps / n_steps if n_steps else 0.0):
                skipped += 1
                continue
            cc = c.controller()
            c.controller_init(cc, None)
            rc, uc = c.controller_step(cc, x0, ctx.x_bar)
            codes.append(int(rc))
            if rc < 0:
                worst["controller_step_status"] = math.inf
                continue
            x = np.asarray(x0, float)
            for _k in range(AGREEMENT_NEWTON_STEPS):
                if _k and late():
                    break
                try:
                    x = plant(x, uc)
                except RuntimeError:
                    break
                t_step = time.perf_counter()
                ctrl_p = py.Controller()
                copy_controller_state(cc, ctrl_p)
                import warnings
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")  # ConvergenceWarning: compared through the codes
                    try:
                        up, py_failed = ctrl_p.step(x, ctx.x_bar), False
                    except ValueError:
                        up, py_failed = None, True
                rc, uc = c.controller_step(cc, x, ctx.x_bar)
                codes.append(int(rc))
                if (rc < 0) != py_failed:
                    worst["controller_step_status"] = math.inf
                if rc < 0 or py_failed:
                    break
                d = _rel(uc, up)
                unscaled = max(unscaled, d)
                cond = newton_jacobian_cond(ctx, x, ctx.x_bar, ctrl_p.lam, ctrl_p.u_ref)
                t_steps, n_steps = t_steps + time.perf_counter() - t_step, n_steps + 1
                if math.isnan(cond):
                    not_judged += 1
                    continue
                conds.append(cond)
                worst["controller_step"] = max(worst.get("controller_step", 0.0), d / (cond_factor(cond) * chain))
    fig = max(worst.values())
    bad = sorted(k for k, v in worst.items() if not v <= tol)
    figs = {"max_rel_difference": worst, "raw_coefficient_rel_difference": raw}
    note = f"{len(worst)} functions on {len(ctx.points)} samples"
    if newton:
        figs.update({"newton_cond_max": float(max(conds, default=0.0)),
                     "newton_cond_min": float(min(conds, default=0.0)),
                     "newton_chain_factor": chain, "controller_step_unscaled": unscaled,
                     "controller_steps_compared": len(conds) + not_judged,
                     "controller_steps_not_judged": not_judged,
                     "controller_step_codes": codes})
        note += (f"; controller_step: {len(conds) + not_judged} warm steps from C's state, difference / "
                 f"(cond(J) sqrt(K (M+1))) (cond(J) {min(conds, default=0.0):.2g} "
                 f".. {max(conds, default=0.0):.2g}, rounded up to 10^k; sqrt(K (M+1)) = {chain:.3g}; "
                 f"unscaled {unscaled:.2g})")
        figs["controller_points_skipped_for_budget"] = skipped
        if not_judged:
            note += (f"; {not_judged} step(s) not judged: CasADi could not integrate the horizon for "
                     "cond(J) (cvodes gave up)")
        if skipped:
            note += f"; budget: {skipped} of {AGREEMENT_NEWTON_POINTS} points' warm steps skipped"
        if not conds and not not_judged:
            note += "; controller_step NOT compared (the budget ran out first)"
    return result("agreement", fig, tol, fig <= tol, figures=figs,
                  note=("C and Python differ in: " + ", ".join(bad)) if bad else note)


MISS = 1e6                   # newton_tpbvp: CasADi's |res| at the generated lam0 above MISS x its trust bound: not a solution
REFERENCE_SEGMENTS = 16      # newton_tpbvp: CasADi's multiple shooting uses at most this many segments
AGREEMENT_NEWTON_POINTS = 3  # algorithm newton: cold starts (C) at this many sample points,
AGREEMENT_NEWTON_STEPS = 2   # then this many warm steps compared between C and Python at each


def copy_controller_state(c_struct, py_ctrl) -> None:
    """Give the Python Controller the C controller's state: every field of the C struct
    the Python object also has, reshaped to Python's shape (the struct's fields are the
    documented controller state, docs/api.md)."""
    for name, _ in c_struct._fields_:
        if not hasattr(py_ctrl, name):
            continue
        v = getattr(c_struct, name)
        old = getattr(py_ctrl, name)
        if isinstance(old, (int, np.integer)) and not isinstance(old, bool):
            setattr(py_ctrl, name, int(v))
        elif isinstance(old, (float, np.floating)):
            setattr(py_ctrl, name, float(v))
        elif isinstance(old, np.ndarray):
            setattr(py_ctrl, name, np.array(list(v) if not isinstance(v, (int, float)) else [v],
                                            dtype=float).reshape(old.shape))


def newton_chain(py) -> float:
    """sqrt(K (M+1)) of the generated module's settings (conditioning.chain_factor, the
    self-test's own)."""
    return chain_factor(py.INTERVALS, py.SERIES_ORDER)


def newton_jacobian_cond(ctx: Context, x0, r, lam0, u_ref) -> float:
    """cond(J), J = d res / d lam0 of the tracking TPBVP from x0 to r at lam0 (CasADi,
    cvodes sensitivities on the truncated model, the spec's horizon, terminal and input box):
    the factor by which a Newton solve amplifies rounding. inf if singular. cvodes at 1e-10
    (a scale factor needs two digits; 4x faster than the 1e-13 of the solution checks); nan
    where cvodes gives up (CV_TOO_MUCH_WORK, a flow that leaves the finite numbers): the
    caller then does not judge the step. Without the box the flow of a boxed spec is not the
    generated one (u* unclipped: GRAMPC's crane, R = 0.05, escaped in finite time and cvodes
    spent minutes before giving up)."""
    py = ctx.py
    sh = TrackingShooter(ctx.trunc, r, u_ref, str(py.TERMINAL), abstol=1e-10, reltol=1e-10,
                         u_min=getattr(py, "U_MIN", None), u_max=getattr(py, "U_MAX", None),
                         max_num_steps=100000)
    try:
        zf, J = sh.flow(np.asarray(x0, float), np.asarray(lam0, float), float(py.HORIZON), True)
    except RuntimeError:
        return math.nan
    if not (np.all(np.isfinite(zf)) and np.all(np.isfinite(J))):
        return math.nan
    _, dres = sh.residual(zf)
    n = ctx.exact.n
    with np.errstate(all="ignore"):
        cond = float(np.linalg.cond(dres @ J[:, n:]))
    return cond if math.isfinite(cond) else math.inf


def _stats(ctx: Context, P, xs, us, refs, urefs) -> dict:
    """Error and cost figures of one closed-loop run (xs has len(us) + 1 rows)."""
    k = len(us)
    d = xs[:k + 1] - refs[:k + 1]
    # |e|_Q = sqrt(e'Qe): the user's weights say which errors matter and how they compare
    # across units (a pendulum trades angle for rate; an inf-norm would call that growth)
    e = np.sqrt(np.maximum(np.einsum("ki,ij,kj->k", d, ctx.exact.Q, d), 0.0))
    w = max(1, int(math.ceil(TAIL * k)))
    head, tail = (e[:w], e[-w:]) if k else (e, e)
    rms = lambda v: float(np.sqrt(np.mean(np.square(v))))  # noqa: E731
    J = (tracking_cost(ctx.exact.Q, ctx.exact.R, P, ctx.Ts, xs[:k + 1], refs[:k + 1], us, urefs[:k])
         if k else math.inf)
    d = xs[1:k + 1] - refs[1:k + 1]
    E = ctx.Ts * float(np.sum(np.einsum("ki,ij,kj->k", d, ctx.exact.Q, d))) if k else math.inf
    return {"start_error": float(e[0]), "error_cost": E if math.isfinite(E) else math.inf,
            "peak_error": float(np.max(e)) if k else math.inf,
            "tail_error": float(np.max(tail)) if k else math.inf,
            "head_rms": rms(head), "tail_rms": rms(tail),
            "final_error": float(e[-1]), "cost": float(J) if math.isfinite(J) else math.inf,
            "mae": np.mean(np.abs(xs[1:k + 1] - refs[1:k + 1]), axis=0) if k else None}


STEP_CODES = {1: "not converged (the residual after the sample's iterations is above "
                 "controller.residual_tolerance)",
              -1: "bad input", -2: "non-finite result", -3: "singular Newton system"}


class _Ours:
    """The generated controller in the closed loop. Algorithm newton: the generated C
    through ctypes when it built (a black box: cbuild.CModule on the compiled library),
    else the Python module; Algorithms 1-3: the Python module (fast enough, and `agreement`
    holds C to it). With a time-varying reference and `controller_step_preview` in the
    library, the preview form is driven with the reference at the INTERVALS + 1 nodes
    t + j HORIZON / INTERVALS; otherwise `step` with x_ref(t).

    step(k, x) -> (code, u): 0 converged, 1 not converged (u usable, the state advanced:
    the contract of issue 16), < 0 failure (no input)."""

    def __init__(self, ctx: Context, lam0, track, Ts: float):
        self.ctx, self.lam0, self.track, self.Ts = ctx, lam0, track, Ts
        py = ctx.py
        self.newton = is_newton(py)
        c = ctx.loop_c if ctx.loop_c is not None else ctx.c
        self.c = c if self.newton else None
        self.backend = "C (ctypes)" if self.c is not None else "Python"
        self.preview = False
        if self.newton and getattr(track, "varying", False):
            if self.c is not None:
                self.preview = hasattr(self.c.lib, f"{self.c.name}_controller_step_preview")
            else:
                self.preview = hasattr(py, "_controller_step_preview") and str(getattr(py, "SHOOTING", "single")) == "single"
        if self.preview:
            self.K = int(py.INTERVALS)
            self.offsets = float(py.HORIZON) * np.arange(self.K + 1) / self.K
        self.residuals: list[float] = []
        self.iterations: list[int] = []
        self.line_search: list[int] = []
        self.u_refs = None

    def drive_u_ref(self, steps: int, bounds) -> None:
        """The preview form's input reference: the controller's u_ref field (tunable, constant
        over the horizon) set before every step to the mean over [t, t + HORIZON] of the
        reference's feed-forward (clipped to the box), as the NMPC baseline tracks the
        feed-forward; with the spec's constant u_ref a moving reference is tracked with a bias
        (the pendulum's swing held towards its 0.3 rad torque: error ratio 0.45, not 0.07)."""
        if not self.preview:
            return
        w = max(1, int(round(float(self.ctx.py.HORIZON) / self.Ts)))
        _, uff = self.track.sample(self.Ts * np.arange(steps + w + 1))
        c = np.vstack([np.zeros((1, uff.shape[1])), np.cumsum(uff, axis=0)])
        mean = (c[w + 1:w + 1 + steps] - c[:steps]) / (w + 1)
        self.u_refs = mean if bounds is None else np.clip(mean, bounds[0], bounds[1])

    def form(self) -> str:
        if not self.newton:
            return "step(x, x_ref(t))"
        if self.preview:
            return (f"step_preview: x_ref at the {self.K + 1} nodes t + j HORIZON / {self.K}"
                    + ("; u_ref the feed-forward's mean over the horizon" if self.u_refs is not None else ""))
        if getattr(self.track, "varying", False):
            return "step(x, x_ref(t)) (no controller_step_preview in this build)"
        return "step(x, x_ref)"

    def start(self) -> None:
        self.residuals, self.iterations, self.line_search = [], [], []
        if self.c is not None:
            self.cc = self.c.controller()
            rc = self.c.controller_init(self.cc, self.lam0)
            if rc == 0 and self.ctx.loop_parameters is not None:
                rc = self.c.controller_set_parameters(self.cc, self.ctx.loop_parameters)
            if rc != 0:
                raise RuntimeError(f"controller_init / controller_set_parameters returned {rc}")
        else:
            self.ctrl = self.ctx.py.Controller(self.lam0)

    def _ref(self, k: int, refs):
        if self.preview:
            return self.track.positions(k * self.Ts + self.offsets)
        return refs[k]

    def step(self, k: int, x, refs):
        r = self._ref(k, refs)
        if self.u_refs is not None:
            target = self.cc if self.c is not None else self.ctrl
            if self.c is not None:
                for j, v in enumerate(self.u_refs[k]):
                    target.u_ref[j] = float(v)
            else:
                target.u_ref = np.array(self.u_refs[k], dtype=float)
        if self.c is not None:
            if self.preview:
                rc, u = self.c.controller_step_preview(self.cc, x, r)
            else:
                rc, u = self.c.controller_step(self.cc, x, r)
            res2 = getattr(self.cc, "residual", None)
            if rc >= 0 and res2 is not None:
                self.residuals.append(math.sqrt(max(float(res2), 0.0)))
            if rc >= 0 and hasattr(self.cc, "iterations"):  # the status fields of issue 16
                self.iterations.append(int(self.cc.iterations))
                self.line_search.append(int(getattr(self.cc, "line_search_steps", 0)))
            return int(rc), np.asarray(u, dtype=float)
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # ConvergenceWarning: the status says it
            try:
                u = self.ctrl.step_preview(x, r) if self.preview else self.ctrl.step(x, r)
            except (ValueError, RuntimeError, ArithmeticError) as e:
                return -1, str(e)
        res2 = getattr(self.ctrl, "residual", None) if self.newton else None
        if res2 is not None:
            self.residuals.append(math.sqrt(max(float(res2), 0.0)))
        return int(getattr(self.ctrl, "status", 0) or 0), np.asarray(u, dtype=float)


def _u_ref_offset(ctx: Context, urefs) -> dict:
    """Algorithm newton keeps its u_ref (cost.u_ref, the spec's) over the run: how far the
    reference's feed-forward is from it (a bias the tracking pays for; the NMPC baseline
    tracks the feed-forward itself)."""
    u_ref = np.asarray(ctx.py.Controller().u_ref, dtype=float).reshape(-1)
    return {"controller_u_ref": u_ref.tolist(),
            "max_feedforward_minus_u_ref": float(np.max(np.abs(np.asarray(urefs) - u_ref), initial=0.0))}


def check_closed_loop(ctx: Context) -> dict:
    """(f) the generated controller on the exact plant, started OFF the reference, next to
    a CasADi tracking NMPC and next to doing nothing, same reference, same Q, R, Q_f.

    Starts: `validation.initial_state` (when given) and `validation.starts` seeded states
    x_ref(0) + s r, r = the validation radius, each |s_i| in [0.5, 1] with a random sign
    (projected onto the sphere for norm-preserving systems). Per start the run passes when

    * every step returns code 0 and a finite input (algorithm newton: a step that did not
      converge, code 1, is a failed step: counted, its input applied, the run goes on; a
      negative code or an exception ends the run) and the state stays finite and within
      DIVERGED times max(start error, radius) of the reference;
    * the error comes down: the RMS of |x - x_ref|_Q = sqrt(e'Qe) over the last TAIL of the
      run is below `closed_loop` (default 1: it must come down at all; 0.5 asks that it
      halves) times its RMS over the first TAIL (equal windows, so an oscillation's phase
      does not decide);
    * it is not worse than doing nothing: its error cost Ts sum e'Qe is below
      `closed_loop_nothing` (default 1) times the better of u = 0 and the feed-forward
      u_ref alone (the error, not the NMPC objective: with the input in the cost, doing
      nothing is cheap whenever R >> Q, and the question is whether the loop helps);
    * when the spec sets `closed_loop_nmpc`, its tracking cost (the NMPC's own objective,
      nmpc.tracking_cost) is at most that many times the NMPC's.

    Ours and the two do-nothing runs of every start come first, within the check's share
    of the budget (past it: timed out); the NMPC baseline then gets what is left, split
    over the starts, and a baseline run that does not finish in it is cut short and its
    ratios reported as not measured (None): a comparison, never a verdict on ours, unless
    `closed_loop_nmpc` is set. The figure is the worst tail/start error ratio over the starts."""
    Ts = ctx.Ts
    steps = max(1, int(round(float(ctx.model.validation.duration) / Ts)))
    mpc = NMPC.for_model(ctx.model, ctx.exact)
    N = mpc.N
    track, ref_kind = ctx.reference()
    refs, urefs = track.sample(Ts * np.arange(steps + 1 + N))
    plant = plant_integrator(ctx.exact, Ts)
    radius = float(np.max(ctx.radius))
    notes: list[str] = []
    m = ctx.exact.m

    if is_newton(ctx.py):
        lam0 = None  # the controller's own cold start (controller_init with NULL), as a user starts it
    else:
        # lam0: Algorithm 1 on the reference, as the paper starts (x0 = x_ref(0)); the plant
        # then starts off the reference, so lam0 is a warm start, not a fit to the start
        lam0, info = ctx.offline_init(refs[0], refs[1])
        if info:
            notes.append(f"lam0: {info}; started from lam = 0")
    ours = _Ours(ctx, lam0, track, Ts)

    def run(policy, x0, label, soft_deadline=None):
        """(xs, us, dts, why, codes): codes = [(k, code)] of the non-zero step codes."""
        xs, us, dts, codes = [x0.copy()], [], [], []
        x, why = x0.copy(), ""
        bound = DIVERGED * max(float(np.max(np.abs(x0 - refs[0]))), radius)
        for k in range(steps):
            if soft_deadline is not None:
                if time.perf_counter() > soft_deadline:
                    why = (f"budget: cut short at step {k}/{steps} (the check's share of validation.budget "
                           "ran out)")
                    break
            else:
                ctx.tick(f"closed loop, {label}, step {k}/{steps}")
            t0 = time.perf_counter()
            try:
                code, u = policy(k, x)
            except (ValueError, RuntimeError, ArithmeticError) as e:
                code, u = -1, str(e)
            dts.append(time.perf_counter() - t0)
            if code < 0:
                codes.append((k, code))
                why = f"step {k} failed: " + (u if isinstance(u, str) else f"code {code} ({STEP_CODES.get(code, '?')})")
                break
            if code != 0:
                codes.append((k, code))
            u = np.asarray(u, dtype=float).reshape(m)
            if not np.all(np.isfinite(u)):
                why = f"step {k} returned a non-finite input"
                break
            try:
                x = plant(x, u)
            except RuntimeError:  # cvodes gave up: the state ran away within the sample
                why = f"diverged at t = {(k + 1) * Ts:.4g} s (the plant integration failed)"
                break
            us.append(u)
            xs.append(x)
            if not np.all(np.isfinite(x)) or float(np.max(np.abs(x - refs[k + 1]))) > bound:
                why = f"diverged at t = {(k + 1) * Ts:.4g} s (|x - x_ref| > {bound:.3g})"
                break
        return np.array(xs), np.array(us).reshape(len(us), m), np.array(dts), why, codes

    bounds = input_bounds(ctx.model)

    def clip(u):
        return u if bounds is None else np.clip(u, bounds[0], bounds[1])

    grid = None

    def open_loop(us_all, x0, label):
        """run() of a fixed input sequence, in one cvodes call (plant_grid_integrator); the
        divergence test on the result; stepwise where cvodes gives up (to find where)."""
        nonlocal grid
        us_all = np.asarray(us_all, dtype=float).reshape(steps, m)
        try:
            if grid is None:
                grid = plant_grid_integrator(ctx.exact, Ts, steps)
            X = grid(x0, us_all)
        except RuntimeError:
            return run(lambda k, x: (0, us_all[k]), x0, label)
        xs = np.vstack([x0[None, :], X])
        bound = DIVERGED * max(float(np.max(np.abs(x0 - refs[0]))), radius)
        bad = ~np.all(np.isfinite(xs), axis=1) | (np.max(np.abs(xs - refs[:steps + 1]), axis=1) > bound)
        why = ""
        if np.any(bad):
            k = int(np.argmax(bad))
            why = f"diverged at t = {k * Ts:.4g} s (|x - x_ref| > {bound:.3g})"
            xs, us_all = xs[:k + 1], us_all[:k]
        return xs, us_all, np.zeros(0), why, []

    u_ref_figs = bound_figures(urefs[:steps], bounds, Ts, prefix="u_ref_")
    if u_ref_figs.get("u_ref_max_bound_violation", 0.0) > 0.0:
        notes.append("the feed-forward u_ref of the reference leaves the box: the reference cannot be held")
    ours.drive_u_ref(steps, bounds)
    starts = ctx.closed_loop_starts(refs[0])
    tol, tol_nothing, tol_nmpc = ctx.tol("closed_loop"), ctx.tol("closed_loop_nothing"), ctx.tol("closed_loop_nmpc")
    runs = []
    dts_o, dts_n = [], []
    cut_ours = 0
    t_runs = time.perf_counter()
    for si, (label, x0) in enumerate(starts):
        if si and ctx.deadline is not None and \
                time.perf_counter() + 1.2 * (time.perf_counter() - t_runs) / si > ctx.deadline:
            # the budget: another start would not fit (measured on those run); the verdict
            # is on the starts run, and says so
            notes.append(f"budget: {si} of {len(starts)} starts run")
            starts = starts[:si]
            break
        ours.start()
        # at the deadline ours is cut short rather than the check timed out: the steps run
        # are judged (their failed steps are a verdict), the cut run fails "did not finish"
        o = run(lambda k, x: ours.step(k, x, refs), x0, f"start {si + 1}/{len(starts)} ours ({ours.backend})",
                soft_deadline=ctx.deadline)
        if o[3].startswith("budget:"):
            cut_ours += 1
        dts_o.extend(o[2])
        residuals = list(ours.residuals)
        status_fields = ({"iterations_max": max(ours.iterations), "line_search_steps_max": max(ours.line_search),
                          "line_search_steps_total": sum(ours.line_search)} if ours.iterations else {})
        # doing nothing inside the box: u = 0 and the feed-forward, each clipped to it
        z = open_loop(np.tile(clip(np.zeros(m)), (steps, 1)), x0, f"start {si + 1} u = 0")
        f = open_loop(np.array([clip(urefs[k]) for k in range(steps)]), x0, f"start {si + 1} feed-forward")
        runs.append((o, z, f, residuals, status_fields))
    # the NMPC baseline in what is left of the share, split over the starts
    nmpc_runs = []
    for si, (label, x0) in enumerate(starts):
        soft = None
        if ctx.deadline is not None:
            now = time.perf_counter()
            soft = now + max(0.0, 0.97 * (ctx.deadline - now)) / (len(starts) - si)
        mpc._w = mpc._lam_g = None  # every start from a cold NMPC
        n_ = run(lambda k, x: (0, mpc.step(x, refs[k:k + N + 1].T, urefs[k:k + N].T)), x0,
                 f"start {si + 1}/{len(starts)} NMPC", soft_deadline=soft)
        dts_n.extend(n_[2])
        nmpc_runs.append(n_)
    per_start, worst, plot, all_pass = [], 0.0, None, True
    nmpc_cut = 0
    for si, ((label, x0), (o, z, f, residuals, status_fields), n_) in enumerate(zip(starts, runs, nmpc_runs)):
        xs, us, _, why, codes = o
        xs_n, us_n, _, why_n, _ = n_
        xs_z, us_z = z[0], z[1]
        xs_f, us_f = f[0], f[1]
        nmpc_done = not why_n.startswith("budget:")
        nmpc_cut += not nmpc_done
        so, sn = _stats(ctx, mpc.P, xs, us, refs, urefs), _stats(ctx, mpc.P, xs_n, us_n, refs, urefs)
        sz, sf = _stats(ctx, mpc.P, xs_z, us_z, refs, urefs), _stats(ctx, mpc.P, xs_f, us_f, refs, urefs)
        # a do-nothing run cut short by divergence pays for the rest at its last error
        for st, x_ in ((sz, xs_z), (sf, xs_f)):
            if len(x_) < steps + 1:
                st["cost"] = st["error_cost"] = math.inf
        finished = not why and len(us) == steps
        e0 = so["start_error"]
        h = so["head_rms"]
        decay = (so["tail_rms"] / h if h > 0 else (0.0 if so["tail_rms"] == 0 else math.inf)) if finished else math.inf
        nothing = min(sz["error_cost"], sf["error_cost"])
        r_nothing = (so["error_cost"] / nothing if nothing > 0 else
                     (1.0 if so["error_cost"] == 0 else math.inf))
        r_nmpc = so["cost"] / sn["cost"] if sn["cost"] > 0 else (1.0 if so["cost"] == 0 else math.inf)
        if not finished:
            r_nothing = r_nmpc = math.inf
        if not nmpc_done:
            r_nmpc = None  # not measured: the baseline did not finish in the budget
        # input limits: ours must never leave the box (0 exactly); the NMPC has them as bounds
        bf = {**bound_figures(us, bounds, Ts), **bound_figures(us_n, bounds, Ts, at_bound=1e-6, prefix="nmpc_")}
        n_fail = len(codes)
        n_nc = sum(1 for _, c in codes if c == 1)
        fails = []
        if n_fail:
            k1 = codes[0][0]
            fails.append(f"{n_fail} failed step(s) of {len(us) + (1 if why.startswith('step') else 0)} "
                         f"({n_nc} not converged, code 1), the first at t = {k1 * Ts:.4g} s")
        if bf.get("max_bound_violation", 0.0) > 0.0:
            fails.append(f"an input left the box by {bf['max_bound_violation']:.3g}")
        if not finished:
            fails.append(why or "did not finish")
        if not decay < tol:
            fails.append(f"error did not come down: RMS last/first {TAIL:.0%} = {decay:.3g} > {tol:g}")
        if not r_nothing < tol_nothing:
            fails.append(f"worse than doing nothing: J/J_nothing = {r_nothing:.3g}")
        if math.isfinite(tol_nmpc):
            if r_nmpc is None:
                fails.append(f"J/J_NMPC not measured: the NMPC baseline {why_n}")
            elif not r_nmpc <= tol_nmpc:
                fails.append(f"J/J_NMPC = {r_nmpc:.3g} > {tol_nmpc:g}")
        ok = not fails
        all_pass &= ok
        worst = max(worst, decay)
        per_start.append({
            "start": label, "x0": x0.tolist(), "passed": ok, "why": "; ".join(fails),
            "steps_run": len(us), "failed_steps": n_fail, "not_converged_steps": n_nc,
            "failed_step_times_s": [k * Ts for k, _ in codes[:20]],
            "residual_median": float(np.median(residuals)) if residuals else None,
            "residual_max": float(np.max(residuals)) if residuals else None, **status_fields,
            "start_error": e0, "tail_error": so["tail_error"], "peak_error": so["peak_error"],
            "tail_over_head_rms": decay, "head_rms": so["head_rms"], "tail_rms": so["tail_rms"],
            "tail_error_nmpc": sn["tail_error"] if nmpc_done else None,
            "tail_error_zero_input": sz["tail_error"],
            "tail_error_feedforward": sf["tail_error"],
            "cost": so["cost"], "cost_nmpc": sn["cost"] if nmpc_done else None,
            "error_cost": so["error_cost"], "error_cost_nmpc": sn["error_cost"] if nmpc_done else None,
            "error_cost_zero_input": sz["error_cost"], "error_cost_feedforward": sf["error_cost"],
            "cost_ratio_nmpc": r_nmpc, "cost_ratio_nothing": r_nothing,
            "nmpc_failed": why_n, "nmpc_steps_run": len(us_n), **bf,
            "mae": None if so["mae"] is None else dict(zip(ctx.model.states, so["mae"].tolist())),
            "mae_nmpc": None if sn["mae"] is None else dict(zip(ctx.model.states, sn["mae"].tolist()))})
        if not ok:
            notes.append(f"{label}: " + "; ".join(fails))
        if plot is None or (not ok and plot.get("passed", True)):
            plot = {"t": (Ts * np.arange(len(xs))).tolist(), "x": xs.tolist(),
                    "t_nmpc": (Ts * np.arange(len(xs_n))).tolist(), "x_nmpc": xs_n.tolist(),
                    "t_zero": (Ts * np.arange(len(xs_z))).tolist(), "x_zero": xs_z.tolist(),
                    "ref": refs[:steps + 1].tolist(), "states": list(ctx.model.states),
                    "start": label, "passed": ok}
    if mpc.stats.failures:
        notes.append(f"IPOPT reported {mpc.stats.failures} unsuccessful solves")
    if nmpc_cut:
        notes.append(f"the NMPC baseline did not finish {nmpc_cut} of {len(starts)} start(s) in the budget "
                     "(J/J_NMPC not measured there)")
    first = per_start[0]

    def worst_of(key):
        v = [s[key] for s in per_start if s[key] is not None]
        return max(v) if v else None
    n_failed = sum(s["failed_steps"] for s in per_start)
    res_all = [s["residual_max"] for s in per_start if s["residual_max"] is not None]
    return result(
        "closed_loop", worst, tol, all_pass,
        figures={"criterion": (f"per start: no failed step (a non-zero step code, not converged included) "
                               f"and no divergence; "
                               f"RMS |e|_Q over the last {TAIL:.0%} < {tol:g} x over the first {TAIL:.0%}; error cost Ts sum e'Qe < {tol_nothing:g} x "
                               f"min(u = 0, feed-forward alone)"
                               + (f"; cost <= {tol_nmpc:g} x NMPC" if math.isfinite(tol_nmpc) else "")),
                 "reference": ref_kind, "controller": ours.backend, "controller_form": ours.form(),
                 **(_u_ref_offset(ctx, urefs[:steps]) if ours.newton else {}),
                 "starts": per_start,
                 "failed_steps": n_failed,
                 "not_converged_steps": sum(s["not_converged_steps"] for s in per_start),
                 "residual_max": max(res_all) if res_all else None,
                 "max_abs_error": max(s["peak_error"] for s in per_start),
                 "max_abs_error_nmpc": worst_of("tail_error_nmpc"),
                 "cost_ratio": worst_of("cost_ratio_nmpc"),
                 "cost_ratio_nothing": max(s["cost_ratio_nothing"] for s in per_start),
                 "mae": first["mae"], "mae_nmpc": first["mae_nmpc"],
                 "time_per_step_s": float(np.mean(dts_o)) if len(dts_o) else math.nan,
                 "time_per_step_nmpc_s": float(np.mean(dts_n)) if len(dts_n) else math.nan,
                 "steps": steps, "nmpc_horizon": N, "nmpc_horizon_s": N * Ts,
                 "nmpc_terminal_weight": "N Ts Q_f", "nmpc_cut_short": nmpc_cut,
                 "cut_short_by_budget": cut_ours, "starts_run": len(per_start),
                 "max_abs_u_ref": float(np.max(np.abs(urefs[:steps]), initial=0.0)),
                 **u_ref_figs,
                 **({"max_bound_violation": max(s["max_bound_violation"] for s in per_start),
                     "saturation_time_s": max(s["saturation_time_s"] for s in per_start),
                     "nmpc_max_bound_violation": max(s["nmpc_max_bound_violation"] for s in per_start),
                     "nmpc_saturation_time_s": max(s["nmpc_saturation_time_s"] for s in per_start)}
                    if bounds is not None else {})},
        note="; ".join(notes), plot=plot)


# --------------------------------------------------------------------------------------
# Runtime parameters

#: Each runtime parameter is multiplied by this for the perturbed set.
PARAMETER_PERTURBATION = 1.2


class _AtParameters:
    """The generated Python module seen at other runtime-parameter values: its model
    functions with `parameters=`, its Controller through `set_parameters`. offline_init
    (only the closed loop's initial costate) stays at the spec's values."""

    def __init__(self, py, values: dict):
        self._py, self._values = py, dict(values)

    def __getattr__(self, name):
        fn = getattr(self._py, name)
        if name in ("F", "G", "M", "control", "descent", "series_coefficients", "input_coefficients", "series",
                    "newton_solve"):
            return lambda *args: fn(*args, parameters=self._values)
        return fn

    def Controller(self, lam0=None):  # noqa: N802 - mirrors the module's class
        ctl = self._py.Controller(lam0)
        ctl.set_parameters(self._values)
        return ctl


def check_parameters(ctx: Context) -> list[dict]:
    """(g) with runtime parameters: the model and closed-loop checks again, at each runtime
    parameter times PARAMETER_PERTURBATION, set through set_parameters / parameters=, against
    the exact model at those values (algorithm newton: newton_tpbvp too, newton_solve with
    parameters= against CasADi on the truncated model there), and 20 steps of the C
    controller after controller_set_parameters against the Python one. Nothing (no row)
    for a spec without runtime parameters."""
    import dataclasses

    from ..spec import load_spec
    rt = load_spec(ctx.model.source)
    if not rt.runtime:
        return []
    values = {name: v * PARAMETER_PERTURBATION for name, _, v in rt.runtime}
    model = dataclasses.replace(rt.at(values), validation=ctx.model.validation)
    ctx.progress("parameters: checks at the perturbed set")
    pvec = [values[name] for name, _, _ in rt.runtime]
    # the closed loop of algorithm newton runs the C controller (controller_set_parameters)
    sub = Context(model=model, py=_AtParameters(ctx.py, values), progress=ctx.progress,
                  seed=ctx.seed, samples=ctx.samples,
                  loop_c=ctx.c if is_newton(ctx.py) else None, loop_parameters=pvec)
    sub.deadline = ctx.deadline  # the sub-checks share this check's budget
    parts = [check_model(sub), check_closed_loop(sub)]
    if getattr(ctx.py, "ALGORITHM", None) == "newton":  # the TPBVP solve at those values too
        parts += check_newton_tpbvp(sub)
    if ctx.c is not None:  # the C controller through controller_set_parameters, against Python's
        cc, pc = ctx.c.controller(), ctx.py.Controller()
        pc.set_parameters(values)
        worst = 0.0 if ctx.c.controller_init(cc) == 0 and ctx.c.controller_set_parameters(cc, pvec) == 0 \
            else math.inf
        newton = is_newton(ctx.py)
        if newton:  # the cold start in C, then warm steps from C's state (as check_agreement)
            x = sub.draw(1)[0]
            rc, _ = ctx.c.controller_step(cc, x, sub.x_bar)
            worst = worst if rc >= 0 else math.inf
        for x in sub.draw(AGREEMENT_NEWTON_STEPS + 1 if newton else 20):
            ctx.tick("parameters: C against Python after set_parameters")
            if newton:
                copy_controller_state(cc, pc)
            rc, u_c = ctx.c.controller_step(cc, x, sub.x_bar)
            import warnings
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                d = math.inf if rc < 0 or (rc and not newton) else _rel(u_c, pc.step(x, sub.x_bar))
            if newton and math.isfinite(d):  # as check_agreement: the solve's rounding x cond(J)
                d /= cond_factor(newton_jacobian_cond(sub, x, sub.x_bar, pc.lam, pc.u_ref)) * newton_chain(ctx.py)
            worst = max(worst, d)
        tol_a = ctx.tol("agreement")
        parts.append(result("agreement", worst, tol_a, worst <= tol_a))

    def ratio(r):
        if r["tolerance"] > 0:
            return r["figure"] / r["tolerance"]
        return 0.0 if r["passed"] else math.inf

    fig = max(ratio(r) for r in parts)
    tol = ctx.tol("parameters")
    return [result("parameters", fig, tol, all(r["passed"] for r in parts) and fig <= tol,
                   figures={"values": values, **{f"{r['name']}_figure": r["figure"] for r in parts},
                            **{f"{r['name']}_tolerance": r["tolerance"] for r in parts}},
                   note=f"{', '.join(r['name'] for r in parts)} at {values} (spec values x "
                        f"{PARAMETER_PERTURBATION}); figure: the largest figure / its tolerance")]


def check_newton_tpbvp(ctx: Context) -> list[dict]:
    """(h) algorithm newton: lam0 after iterating the generated Newton solve (C when built,
    else Python) to convergence, from sample points to x-bar, equals CasADi's solution of
    the same tracking TPBVP (same horizon, cost, u_ref, terminal condition) on the
    truncated model, compared in the reachable range (the right singular vectors of
    CasADi's d res / d lam0 above 1e-9 of the largest: the unit quaternion's map is
    singular). CasADi's reference is multiple shooting over the generated program's
    sub-intervals (at least 4) STARTED FROM THE GENERATED SOLUTION (its nodes a roll-out of
    it) and iterated to its own tolerance (|continuity defects, terminal residual|_inf <=
    1e-9 in the residual's scale); a point where it does not get there is "reference did
    not converge", not a failure of ours (the row's status says so when no point could be
    compared). Also reported: the closed-loop per-sample residual |res| after the
    configured newton_iterations, 20 steps from the first sample point towards x-bar on the
    exact plant (a non-zero step code, "not converged" included, is a failed step and fails
    the row). Multiple shooting (SHOOTING "multiple") is checked the same way: its lam0 is
    node 0's costate. Nothing (no row) for the other algorithms."""
    py = ctx.py
    if not is_newton(py):
        return []
    T, terminal, K = float(py.HORIZON), str(py.TERMINAL), int(py.INTERVALS)
    u_ref = np.array(py.Controller().u_ref, dtype=float)
    n = ctx.exact.n

    def solve(x0, r):
        """(lam0, |res|^2, code) of ours: code 0, 1 (did not converge), < 0 failure."""
        if ctx.c is not None:
            rc, lam, res2 = ctx.c.newton_solve(x0, r, u_ref, None, 60)
            return np.asarray(lam, float), float(res2), int(rc)
        try:
            lam, res2 = py.newton_solve(x0, r, u_ref, None, 60)
        except ValueError:
            return np.full(n, np.nan), math.inf, -1
        return np.asarray(lam, float), float(res2), 0

    worst, notes, figs = 0.0, [], {}
    # the closed loop first (cheap): |res| after the configured iterations, per sample
    plant = plant_integrator(ctx.exact, ctx.Ts)
    per_step, failed = [], 0
    x = np.array(ctx.points[0], float)
    if ctx.c is not None:
        cc = ctx.c.controller()
        ctx.c.controller_init(cc)
        for j in range(20):
            ctx.tick(f"newton_tpbvp: closed-loop residual, step {j}/20")
            rc, u = ctx.c.controller_step(cc, x, ctx.x_bar)
            failed += rc != 0
            if rc < 0:
                break
            per_step.append(math.sqrt(max(float(cc.residual), 0.0)))
            try:
                x = plant(x, u)
            except RuntimeError:
                break
    else:
        import warnings
        ctl = py.Controller()
        for j in range(20):
            ctx.tick(f"newton_tpbvp: closed-loop residual, step {j}/20")
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                try:
                    u = ctl.step(x, ctx.x_bar)
                except ValueError:
                    failed += 1
                    break
            failed += int(getattr(ctl, "status", 0) or 0) != 0
            per_step.append(math.sqrt(max(float(ctl.residual), 0.0)))
            try:
                x = plant(x, u)
            except RuntimeError:
                break
    k = max(2, min(ctx.samples, 4))
    qf = float(np.max(np.abs(ctx.trunc.Q_f))) if terminal == "weight" else 1.0
    compared, no_ref, ours_failed, ours_missed = 0, 0, 0, 0
    t_start = time.perf_counter()
    for i, x0 in enumerate(ctx.points[:k]):
        ctx.tick(f"newton_tpbvp: point {i + 1}/{k}, the generated solve")
        if i and ctx.deadline is not None:
            # the budget: stop before a point that would not fit (the mean so far), and
            # report how many were compared
            per = (time.perf_counter() - t_start) / i
            if time.perf_counter() + 1.5 * per > ctx.deadline:
                notes.append(f"budget: {i} of {k} points compared")
                break
        r = ctx.x_bar
        lam, res2, code = solve(x0, r)
        figs[f"residual_{i}"] = math.sqrt(max(res2, 0.0)) if math.isfinite(res2) else math.inf
        if code < 0 or not np.all(np.isfinite(lam)):
            ours_failed += 1
            notes.append(f"point {i}: the generated newton_solve failed (code {code})")
            continue
        # CasADi's residual is trusted at 1e-9 in the residual's own scale: the weight
        # terminal's lam(T) - Q_f (x(T) - r) carries cvodes' error in x(T) times |Q_f| (with a box
        # the flow has kinks, which cvodes resolves to ~1e-13: 4e-9 at Q_f = 1e4)
        scale = max(1.0, float(np.max(np.abs(x0))), float(np.max(np.abs(r))))
        trust = 1e-9 * max(1.0, qf) * scale
        # with a box: the same clipped minimiser inside CasADi's flow (docs/limits.md, newton)
        sh = TrackingShooter(ctx.trunc, r, u_ref, terminal, u_min=getattr(py, "U_MIN", None),
                             u_max=getattr(py, "U_MAX", None))
        # CasADi's residual AT the generated solution first (one flow): far above what any
        # solution leaves, the generated lam0 is not a solution of the TPBVP, whatever the
        # reference would converge to (GRAMPC's crane: |res| 3.2 where the generated solve
        # stalled); no need to wait for a reference
        try:
            zT, _ = sh.flow(x0, lam, T)
            at_ours = float(np.max(np.abs(sh.residual(zT)[0])))
        except RuntimeError:
            at_ours = math.nan
        figs[f"reference_residual_at_generated_{i}"] = at_ours
        if at_ours > MISS * trust:
            worst = math.inf
            ours_missed += 1
            notes.append(f"point {i}: the generated lam0 misses the TPBVP: CasADi's |res| at it = {at_ours:.3g} "
                         f"(the generated solve's own |res| = {figs[f'residual_{i}']:.3g}, code {code})")
            continue
        info: dict = {}
        # iterated to its own tolerance (a tenth of the trust bound: beyond it Gauss-Newton
        # only polishes rounding, each iteration one cvodes flow with sensitivities per
        # segment); REFERENCE_SEGMENTS at most: the reference discretises the same continuous
        # TPBVP, and 79 segments (GRAMPC's crane) cost 79 integrator calls per iteration
        try:
            want, _ = sh.solve(x0, T, segments=max(4, min(K, REFERENCE_SEGMENTS)), lam_guess=lam,
                               tick=ctx.tick, info=info, tol=0.1 * trust, max_iterations=20,
                               min_iterations=1)
        except CheckTimedOut:
            # the budget ran out inside CasADi's reference: what was compared stands; with
            # nothing compared the row says the reference did not finish (not a failure of ours)
            no_ref += 1
            notes.append(f"budget: CasADi's reference did not finish at point {i} ({i} of {k} points compared)")
            break
        cres = info["multiple_shooting_residual"]
        figs[f"reference_residual_{i}"] = cres
        figs[f"reference_iterations_{i}"] = info["iterations"]
        if not cres <= trust:
            no_ref += 1
            notes.append(f"point {i}: the reference (CasADi multiple shooting from the generated "
                         f"solution) did not converge: |res| {cres:.2e} > {trust:.1e}")
            continue
        try:
            zf, J = sh.flow(x0, want, T, True)
            _, dres = sh.residual(zf)
            _, sv, Vt = np.linalg.svd(dres @ J[:, n:])
            V = Vt[sv > 1e-9 * sv[0]].T
        except (RuntimeError, np.linalg.LinAlgError):
            V = np.eye(n)  # the whole space when cvodes cannot give the sensitivities in one go
            notes.append(f"point {i}: compared in the whole space (no single-shooting sensitivities)")
        d = _rel(V.T @ lam, V.T @ want)
        figs[f"lam_difference_{i}"] = d
        figs[f"lam0_generated_{i}"] = lam.tolist()
        figs[f"lam0_reference_{i}"] = want.tolist()
        if code == 1:
            notes.append(f"point {i}: the generated solve returned 'not converged' (|res| {math.sqrt(res2):.2e})")
        worst = max(worst, d)
        compared += 1
    figs.update({"closed_loop_residual_median": float(np.median(per_step)) if per_step else math.inf,
                 "closed_loop_residual_max": float(np.max(per_step)) if per_step else math.inf,
                 "closed_loop_failed_steps": failed,
                 "points_compared": compared, "points_reference_not_converged": no_ref,
                 "points_ours_failed": ours_failed, "points_ours_missed": ours_missed,
                 "horizon": T, "intervals": K, "terminal": terminal,
                 "shooting": str(getattr(py, "SHOOTING", "single")), "nodes": int(getattr(py, "NODES", 1))})
    tol = ctx.tol("newton_tpbvp")
    if failed:
        notes.append(f"{failed} of the 20 closed-loop steps failed (a non-zero step code)")
    ok = worst <= tol and failed == 0 and ours_failed == 0 and ours_missed == 0
    status = None
    if ok and compared == 0:
        worst, status = math.nan, NO_REFERENCE  # nothing of ours could be judged
    return [result("newton_tpbvp", worst, tol, ok, figures=figs, status=status,
                   note="; ".join(notes) or f"{k} TPBVPs from sample points to x-bar")]


CHECKS = (("model", check_model), ("series", check_series), ("tpbvp", check_tpbvp),
          ("descent", check_descent), ("agreement", check_agreement),
          ("closed_loop", check_closed_loop), ("parameters", check_parameters),
          ("newton_tpbvp", check_newton_tpbvp))


#: How `validation.budget` (the whole run's seconds) is shared: a check may use
#: remaining x weight / (sum of the weights of the checks not yet run), so what a check
#: leaves unused goes to the later ones. 0: the check is not applicable and costs nothing.
WEIGHTS = {"model": 1, "series": 2, "tpbvp": 3, "descent": 1, "agreement": 3, "closed_loop": 8,
           "parameters": 4, "newton_tpbvp": 3}
#: algorithm newton: the closed loop (thousands of C steps on cvodes) is what decides
NEWTON_WEIGHTS = {**WEIGHTS, "agreement": 2, "closed_loop": 12}


def _weights(ctx: Context) -> list[float]:
    newton = is_newton(ctx.py)
    w = []
    for name, _ in CHECKS:
        x = float((NEWTON_WEIGHTS if newton else WEIGHTS)[name])
        if name in ("tpbvp", "descent") and (newton or not np.any(ctx.exact.Q_f)):
            x = 0.0
        elif name == "newton_tpbvp" and not newton:
            x = 0.0
        elif name == "parameters" and not _has_runtime(ctx):
            x = 0.0
        w.append(x)
    return w


def _has_runtime(ctx: Context) -> bool:
    from ..spec import load_spec
    try:
        return bool(load_spec(ctx.model.source).runtime)
    except Exception:  # noqa: BLE001 - the check itself reports a broken spec
        return True


def check_deadlines(now: float, end: float, weights: list[float], i: int) -> float:
    """The deadline of check i when it starts at `now` and every check must be done by
    `end`: its weight's share of the time left (never past `end`)."""
    left = sum(weights[i:])
    if left <= 0.0:
        return end
    return now + max(0.0, end - now) * weights[i] / left


def run_all(ctx: Context, *, end: float | None = None) -> list[dict]:
    """Every check in order, all of them within `validation.budget` seconds in total
    (`end`, a perf_counter time, when the caller has already spent some of it compiling;
    else now + budget), each in its share (WEIGHTS). Whatever the generated code (a black
    box) raises is that check's failure, with the error as its note, so one bad check never
    hides the others; a check past its share reports `timed out` with what it was doing."""
    out: list[dict] = []
    budget = float(ctx.model.validation.budget)
    if end is None:
        end = time.perf_counter() + budget
    weights = _weights(ctx)
    for i, (name, fn) in enumerate(CHECKS):
        ctx.progress(f"[{i + 1}/{len(CHECKS)}] {name}")
        t0 = time.perf_counter()
        ctx.deadline, ctx.doing = check_deadlines(t0, end, weights, i), ""
        share = ctx.deadline - t0
        try:
            with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
                r = fn(ctx)  # broken code overflowing is a figure, not a warning
        except CheckTimedOut as e:
            r = result(name, math.inf, DEFAULT_TOLERANCES.get(name) or 0.0, False,
                       figures={"timed_out": True, "budget_s": budget, "share_s": share},
                       note=f"timed out after its {share:.3g} s share of validation.budget = {budget:g} s "
                            f"(the whole validate's); it was at: {e}")
        except Exception as e:  # noqa: BLE001 - reported as a failed check, not swallowed
            r = result(name, math.inf, DEFAULT_TOLERANCES.get(name) or 0.0, False,
                       note=f"{type(e).__name__}: {e}")
        finally:
            ctx.deadline = None
        for rr in (r if isinstance(r, list) else [r]):
            rr["seconds"] = round(time.perf_counter() - t0, 3)
            out.append(rr)
    return out


def step_size_guidance(ctx: Context) -> dict:
    """The largest mu for which a gradient step cannot overshoot anywhere in the region,
    1/(Ts max lambda_max(M Q_f M)) over the samples, next to the spec's. Beyond twice it
    Algorithm 1 diverges on the linearised map; Algorithm 3's loop rings beyond it."""
    lam_max = max(float(np.max(np.linalg.eigvalsh(ctx.exact.M(x) @ ctx.exact.Q_f @ ctx.exact.M(x))))
                  for x in np.vstack([ctx.x_bar[None, :], ctx.points]))
    safe = 1.0 / (ctx.Ts * lam_max) if lam_max > 0 else math.inf
    mu = float(ctx.model.controller.step_size)
    out = {"safe_step_size": safe, "divergent_step_size": 2 * safe, "step_size": mu,
           "warning": ""}
    if is_newton(ctx.py):  # mu only sets offline_init's descent, which the controller never runs
        out["note"] = (f"mu = {mu:g} is only offline_init's (Algorithm 1); algorithm newton's controller "
                       f"does not use it (largest safe mu over the region {safe:.4g})")
    elif mu > safe:
        out["warning"] = (f"controller.step_size = {mu:g} exceeds the largest safe step "
                          f"1/(Ts lambda_max(M Q_f M)) = {safe:.4g} over the validation region"
                          + (" (and 2x that, where Algorithm 1 diverges)" if mu > 2 * safe else ""))
    return out
