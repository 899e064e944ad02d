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

from .nmpc import NMPC, TrackingReference, tracking_cost
from .reference import (Shooter, ShootingNotConverged, System, TrackingShooter, fold,
                        plant_integrator)

from ..model import VALIDATION_CHECKS  # noqa: E402

MOTION = 0.05

DEFAULT_TOLERANCES = {
    "model": 1e-4,          # max |F~ - F|, |G~ - G| over the region / max(1, |F|, |G|)
    "series": 1e-9,         # generated series vs CasADi on the truncated PMP system, at Ts
    "series_total": 1e-4,   # generated series vs CasADi on the exact PMP system, at Ts
    "tpbvp": 1e-6,          # |P (lam_offline - lam_casadi)| / |P lam_casadi| on the truncated model
    "tpbvp_exact": 1e-3,    # the same against the exact model (Taylor error / motion enters)
    "tpbvp_residual": 1e-9, # |phi(lam_casadi) - x_f| / max(1, |x_f|)
    "descent": 0.0,         # min cos(angle(descent step, -grad J)) must exceed this
    "agreement": 1e-12,     # C vs Python, relative, every function
    "closed_loop": None,    # absolute max |x - x_ref|_inf over the run; default: max radius
    "parameters": 1.0,      # model and closed_loop at perturbed runtime parameters: max figure / its tolerance
    "newton_tpbvp": 1e-8,   # algorithm newton: |P (lam0_generated - lam0_casadi)| / |P lam0_casadi|, truncated model
}

assert tuple(DEFAULT_TOLERANCES) == VALIDATION_CHECKS  # the spec loader accepts exactly these keys


def result(name: str, figure: float, tolerance: float, passed: bool, *, figures=None,
           note: str = "", plot=None) -> dict[str, Any]:
    return {"name": name, "figure": float(figure), "tolerance": float(tolerance),
            "passed": bool(passed), "figures": figures or {}, "note": note, "plot": plot}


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

    def reference_expr(self) -> tuple[ca.SX, ca.SX]:
        """(t, x_ref(t)) in CasADi: the spec's expressions of t, or a default sine about
        x-bar (projected onto the sphere |x| = |x-bar| for norm-preserving systems, in the
        expression itself so that its t-derivative stays exact)."""
        t = ca.SX.sym("t")
        ref = self.model.validation.reference
        if ref is not None:
            env = {"t": t}
            env.update({k: float(v) for k, v in dict(self.model.parameters).items()})
            expr = ca.vertcat(*[ca.SX(fold(e, env)) for e in ref])
        else:
            D = float(self.model.validation.duration)
            e0 = np.zeros(self.exact.n)
            e0[np.argmax(self.radius)] = 0.5 * float(np.max(self.radius))
            expr = ca.SX(ca.DM(self.x_bar)) + ca.DM(e0) * ca.sin(2 * math.pi * t / D)
            if self.on_sphere:
                expr = expr * (float(np.linalg.norm(self.x_bar)) / ca.norm_2(expr))
        return t, expr

    def reference(self) -> TrackingReference:
        """x_ref(t), xdot_ref(t) and the feed-forward u_ref(t) on the exact model."""
        t, expr = self.reference_expr()
        return TrackingReference(self.exact, t, expr)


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
    `tpbvp_exact` the exact model (adds the Taylor error, relative to the motion)."""
    out = {"trunc": [], "exact": []}
    resid, hits, notes = [], [], []
    failed = False           # any failure, offline_init included
    shooting_failed = False  # the CasADi reference itself did not converge
    for x0 in ctx.points:
        lam_true = ctx.costate(x0, in_range=True)
        V = range_basis(ctx.exact.M(x0))
        mu = ctx.step_size(x0)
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
            try:
                lam_off = np.asarray(ctx.py.offline_init(x0, x_f, step_size=mu, tolerance=eps,
                                                         max_iterations=200000))
            except RuntimeError as e:  # the generated NotConverged is a RuntimeError
                notes.append(f"offline_init ({kind}): {e}")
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
    exact CasADi phi; the paper's literal sign (lam - h d) raises it."""
    Qf = ctx.exact.Q_f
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
        cosines.append(float(-grad @ d / (np.linalg.norm(grad) * np.linalg.norm(d) + 1e-300)))
        h = 0.1 * ctx.step_size(x0)
        for sign, store in ((1.0, ratios), (-1.0, paper)):
            e1 = ctx.sh_exact.phi(x0, lam + sign * h * d, ctx.Ts) - x_ref
            store.append(float(e1 @ Qf @ e1) / J0 if J0 > 0 else math.inf)
    tol = ctx.tol("descent")
    fig = min(cosines)
    passed = fig > tol and max(ratios) < 1.0
    return result("descent", fig, tol, passed,
                  figures={"min_cos_to_minus_grad": fig, "max_J_ratio_corrected_sign": max(ratios),
                           "min_J_ratio_paper_sign": min(paper), "per_sample_J_ratio": ratios},
                  note=("J(lam + h d)/J(lam) < 1 on every sample with h = 0.1/(Ts lmax(M Qf M)); "
                        f"the paper's literal sign gives ratio >= {min(paper):.3g}"))


def check_agreement(ctx: Context) -> dict:
    """(e) the generated C (ctypes) equals the generated Python, function by function."""
    tol = ctx.tol("agreement")
    if ctx.c is None:
        return result("agreement", math.inf, tol, False, note=f"C build failed: {ctx.c_error}")
    py, c = ctx.py, ctx.c
    worst: dict[str, float] = {}
    raw: dict[str, float] = {}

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
        # offline_init with the spec's own settings on a reachable target
        target = ctx.sh_exact.phi(x0, ctx.costate(x0, in_range=True), ctx.Ts)
        rc, lam_c, _ = c.offline_init_ex(x0, target, None, float(py.STEP_SIZE),
                                         float(py.TOLERANCE), int(py.MAX_ITERATIONS))
        try:
            lam_p = py.offline_init(x0, target)
            ok_p = True
        except RuntimeError as e:
            lam_p, ok_p = getattr(e, "lam", np.full(ctx.exact.n, np.nan)), False
        cmp("offline_init", lam_c, lam_p)
        if (rc == 0) != ok_p:
            worst["offline_init_status"] = math.inf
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
            x = x + ctx.Ts * (np.asarray(py.F(x)) + np.asarray(py.G(x)) @ up)
    fig = max(worst.values())
    bad = sorted(k for k, v in worst.items() if not v <= tol)
    return result("agreement", fig, tol, fig <= tol,
                  figures={"max_rel_difference": worst, "raw_coefficient_rel_difference": raw},
                  note=("C and Python differ in: " + ", ".join(bad)) if bad else
                  f"{len(worst)} functions on {len(ctx.points)} samples")


def check_closed_loop(ctx: Context) -> dict:
    """(f) the generated controller on the exact plant vs a CasADi tracking NMPC, same
    reference, same Q, R, Q_f.

    Passes when the tracking error stays bounded by the tolerance (default: the
    validation radius) over the whole run: Algorithm 3 is integral action on lam and, on
    an undamped plant, oscillates with constant amplitude (interface.md section 5), so
    matching the NMPC is not the criterion. Reported for both runs: MAE per state, max
    error, the NMPC's own tracking cost (input measured from the feed-forward u_ref, see
    nmpc.py) and its ratio, the paper's cost (absolute input) and its ratio, time/step."""
    Ts = ctx.Ts
    steps = max(1, int(round(float(ctx.model.validation.duration) / Ts)))
    mpc = NMPC.for_model(ctx.model, ctx.exact)
    N = mpc.N
    track = ctx.reference()
    times = Ts * np.arange(steps + 1 + N)
    refs, urefs = track.sample(times)
    plant = plant_integrator(ctx.exact, Ts)
    Q, R = ctx.exact.Q, ctx.exact.R
    x0 = refs[0].copy()
    note = []

    def run(policy):
        xs, us, dts = [x0.copy()], [], []
        x = x0.copy()
        for k in range(steps):
            t0 = time.perf_counter()
            u = np.asarray(policy(k, x), dtype=float)
            dts.append(time.perf_counter() - t0)
            x = plant(x, u)
            us.append(u)
            xs.append(x)
            if not np.all(np.isfinite(x)):
                break
            if k % max(1, steps // 10) == 0:
                ctx.progress(f"closed loop {k}/{steps}")
        return np.array(xs), np.array(us).reshape(len(us), ctx.exact.m), np.array(dts)

    # ours: Algorithm 1 for lam0 with the spec's own settings (x0 = x_ref(0), as in the paper)
    try:
        lam0 = ctx.py.offline_init(x0, refs[1])
    except RuntimeError as e:
        lam0 = None
        note.append(f"offline_init did not converge for lam0 ({e}); started from lam = 0")
    ctrl = ctx.py.Controller(lam0)

    def ours(k, x):
        return ctrl.step(x, refs[k])

    diverged = False
    try:
        xs, us, dts = run(ours)
    except (ValueError, RuntimeError) as e:
        diverged = True
        note.append(f"generated controller failed: {e}")
        xs, us, dts = np.array([x0]), np.zeros((0, ctx.exact.m)), np.zeros(0)

    def nmpc(k, x):
        return mpc.step(x, refs[k:k + N + 1].T, urefs[k:k + N].T)

    ctx.progress(f"closed loop: NMPC baseline ({N} steps)")
    xs_n, us_n, dts_n = run(nmpc)

    def stats(xs_, us_):
        k = len(us_)
        if not k:
            return math.inf, math.inf, np.full(ctx.exact.n, np.inf), math.inf, np.zeros((0, ctx.exact.n))
        e = xs_[:k] - refs[:k]
        J_paper = Ts * float(np.sum(np.einsum("ki,ij,kj->k", e, Q, e) + np.einsum("ki,ij,kj->k", us_, R, us_)))
        J_track = tracking_cost(Q, R, mpc.P, Ts, xs_[:k + 1], refs[:k + 1], us_, urefs[:k])
        mae = np.mean(np.abs(xs_[1:k + 1] - refs[1:k + 1]), axis=0)
        emax = float(np.max(np.abs(xs_[1:k + 1] - refs[1:k + 1])))
        return J_track, J_paper, mae, emax, e

    def ratio(a, b):
        return a / b if b > 0 else (1.0 if a == b == 0 else math.inf)

    J_o, P_o, mae_o, emax_o, e_o = stats(xs, us)
    J_n, P_n, mae_n, emax_n, _ = stats(xs_n, us_n)
    half = len(e_o) // 2
    if len(e_o) >= 4:
        late = float(np.max(np.abs(e_o[half:])))
        early = float(np.max(np.abs(e_o[1:half]))) if half > 1 else late
        note.append(f"max error second half / first half = {late / max(early, 1e-300):.3g}")
    tol = ctx.tol("closed_loop")
    finished = len(us) == steps and np.all(np.isfinite(xs))
    passed = (not diverged) and bool(finished) and emax_o <= tol
    if mpc.stats.failures:
        note.append(f"IPOPT reported {mpc.stats.failures} unsuccessful solves")
    if J_n == 0.0:
        note.append("the NMPC holds the reference exactly (tracking cost 0), so the cost ratio is inf")
    names = list(ctx.model.states)
    return result(
        "closed_loop", emax_o, tol, passed,
        figures={"max_abs_error": emax_o, "max_abs_error_nmpc": emax_n,
                 "mae": dict(zip(names, mae_o.tolist())), "mae_nmpc": dict(zip(names, mae_n.tolist())),
                 "tracking_cost": J_o, "tracking_cost_nmpc": J_n, "cost_ratio": ratio(J_o, J_n),
                 "paper_cost": P_o, "paper_cost_nmpc": P_n, "paper_cost_ratio": ratio(P_o, P_n),
                 "time_per_step_s": float(np.mean(dts)) if len(dts) else math.nan,
                 "time_per_step_nmpc_s": float(np.mean(dts_n)) if len(dts_n) else math.nan,
                 "steps": steps, "nmpc_horizon": N, "nmpc_horizon_s": N * Ts,
                 "nmpc_terminal_weight": "N Ts Q_f",
                 "max_abs_u_ref": float(np.max(np.abs(urefs[:steps]), initial=0.0)),
                 "reference": "spec" if ctx.model.validation.reference is not None else "default sine"},
        note="; ".join(note),
        plot={"t": (Ts * np.arange(len(xs))).tolist(), "x": xs.tolist(),
              "t_nmpc": (Ts * np.arange(len(xs_n))).tolist(), "x_nmpc": xs_n.tolist(),
              "ref": refs[:steps + 1].tolist(), "states": names})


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
        if name in ("F", "G", "M", "control", "descent", "series_coefficients", "input_coefficients", "series"):
            return lambda *args: fn(*args, parameters=self._values)
        return fn

    def Controller(self, lam0=None):  # noqa: N802 - mirrors the module's class
        ctl = self._py.Controller(lam0)
        ctl.set_parameters(self._values)
        return ctl


def check_parameters(ctx: Context) -> list[dict]:
    """(g) with runtime parameters: the model and closed-loop checks again, at each runtime
    parameter times PARAMETER_PERTURBATION, set through set_parameters / parameters=, against
    the exact model at those values, and 20 steps of the C controller after
    controller_set_parameters against the Python one. Nothing (no row) for a spec without
    runtime parameters."""
    import dataclasses

    from ..spec import load_spec
    rt = load_spec(ctx.model.source)
    if not rt.runtime:
        return []
    values = {name: v * PARAMETER_PERTURBATION for name, _, v in rt.runtime}
    model = dataclasses.replace(rt.at(values), validation=ctx.model.validation)
    ctx.progress("parameters: checks at the perturbed set")
    sub = Context(model=model, py=_AtParameters(ctx.py, values), progress=ctx.progress,
                  seed=ctx.seed, samples=ctx.samples)
    parts = [check_model(sub), check_closed_loop(sub)]
    if ctx.c is not None:  # the C controller through controller_set_parameters, against Python's
        pvec = [values[name] for name, _, _ in rt.runtime]
        cc, pc = ctx.c.controller(), ctx.py.Controller()
        pc.set_parameters(values)
        worst = 0.0 if ctx.c.controller_init(cc) == 0 and ctx.c.controller_set_parameters(cc, pvec) == 0 \
            else math.inf
        for x in sub.draw(20):
            rc, u_c = ctx.c.controller_step(cc, x, sub.x_bar)
            worst = max(worst, math.inf if rc else _rel(u_c, pc.step(x, sub.x_bar)))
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
                   note=f"model, closed_loop and C/Python agreement at {values} (spec values x "
                        f"{PARAMETER_PERTURBATION}); figure: the largest figure / its tolerance")]


def check_newton_tpbvp(ctx: Context) -> list[dict]:
    """(h) algorithm newton: lam0 after iterating the generated Newton solve (C when built,
    else Python) to convergence, from sample points to x-bar, equals CasADi's shooting
    solution of the same tracking TPBVP (same horizon, cost, u_ref, terminal condition) on
    the truncated model, compared in the reachable range (the right singular vectors of
    CasADi's d res / d lam0 above 1e-9 of the largest: the unit quaternion's map is
    singular). CasADi starts from zeros (multiple shooting over the generated program's
    sub-intervals, at least 4); where it does not converge from there it starts 10 % off
    the generated solution (noted). Also reported: the closed-loop per-sample residual
    |res| after the configured newton_iterations, 20 steps from the first sample point
    towards x-bar on the exact plant. Nothing (no row) for the other algorithms."""
    py = ctx.py
    if getattr(py, "ALGORITHM", None) != "newton":
        return []
    T, terminal, K = float(py.HORIZON), str(py.TERMINAL), int(py.INTERVALS)
    u_ref = np.array(py.Controller().u_ref, dtype=float)
    n = ctx.exact.n

    def solve(x0, r):
        if ctx.c is not None:
            rc, lam, res2 = ctx.c.newton_solve(x0, r, u_ref, None, 60)
            if rc != 0:
                raise RuntimeError(f"newton_solve returned {rc}")
            return np.asarray(lam, float), float(res2)
        return py.newton_solve(x0, r, u_ref, None, 60)

    worst, notes, figs = 0.0, [], {}
    k = max(2, min(ctx.samples, 4))
    for i, x0 in enumerate(ctx.points[:k]):
        r = ctx.x_bar
        lam, res2 = solve(x0, r)
        sh = TrackingShooter(ctx.trunc, r, u_ref, terminal)
        want, cres = sh.solve(x0, T, segments=max(4, K))
        if not cres <= 1e-9:
            want, cres = sh.solve(x0, T, segments=max(4, K), lam_guess=0.9 * lam)
            notes.append(f"point {i}: CasADi from 0.9 lam0")
        if not cres <= 1e-9:
            worst = math.inf
            notes.append(f"point {i}: CasADi shooting did not converge (|res| {cres:.2e})")
            continue
        zf, J = sh.flow(x0, want, T, True)
        _, dres = sh.residual(zf)
        _, sv, Vt = np.linalg.svd(dres @ J[:, n:])
        V = Vt[sv > 1e-9 * sv[0]].T
        worst = max(worst, _rel(V.T @ lam, V.T @ want))
        figs[f"residual_{i}"] = math.sqrt(max(res2, 0.0))
    # the closed loop: |res| after the configured iterations, per sample
    plant = plant_integrator(ctx.exact, ctx.Ts)
    per_step, failed = [], 0
    x = np.array(ctx.points[0], float)
    if ctx.c is not None:
        cc = ctx.c.controller()
        ctx.c.controller_init(cc)
        for _ in range(20):
            rc, u = ctx.c.controller_step(cc, x, ctx.x_bar)
            failed += rc != 0
            per_step.append(math.sqrt(max(float(cc.residual), 0.0)))
            x = plant(x, u)
    else:
        ctl = py.Controller()
        for _ in range(20):
            u = ctl.step(x, ctx.x_bar)
            per_step.append(math.sqrt(max(float(ctl.residual), 0.0)))
            x = plant(x, u)
    figs.update({"closed_loop_residual_median": float(np.median(per_step)),
                 "closed_loop_residual_max": float(np.max(per_step)), "closed_loop_failed_steps": failed,
                 "horizon": T, "intervals": K, "terminal": terminal})
    tol = ctx.tol("newton_tpbvp")
    return [result("newton_tpbvp", worst, tol, worst <= tol and failed == 0, figures=figs,
                   note="; ".join(notes) or f"{k} TPBVPs from sample points to x-bar")]


CHECKS = (("model", check_model), ("series", check_series), ("tpbvp", check_tpbvp),
          ("descent", check_descent), ("agreement", check_agreement),
          ("closed_loop", check_closed_loop), ("parameters", check_parameters),
          ("newton_tpbvp", check_newton_tpbvp))


def run_all(ctx: Context) -> list[dict]:
    """Every check in order. Whatever the generated code (a black box) raises is that
    check's failure, with the error as its note, so one bad check never hides the others."""
    out: list[dict] = []
    for i, (name, fn) in enumerate(CHECKS):
        ctx.progress(f"[{i + 1}/{len(CHECKS)}] {name}")
        try:
            with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
                r = fn(ctx)  # broken code overflowing is a figure, not a warning
        except Exception as e:  # noqa: BLE001 - reported as a failed check, not swallowed
            r = result(name, math.inf, DEFAULT_TOLERANCES.get(name) or 0.0, False,
                       note=f"{type(e).__name__}: {e}")
        out.extend(r if isinstance(r, list) else [r])
    return out
