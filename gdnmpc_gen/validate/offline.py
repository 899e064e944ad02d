"""The checks of the model and the offline algorithms: model, series, tpbvp, descent,
and the C / Python agreement."""

from __future__ import annotations
import math
import time
import numpy as np
from ..conditioning import cond_factor
from .reference import CasadiReferenceError, ShootingNotConverged, plant_integrator
from .budget import cut_short
from .context import (AGREEMENT_ITERATIONS, Context, TPBVP_ITERATIONS, _rel, is_newton, not_applicable, result)
from .closed_loop import (AGREEMENT_NEWTON_POINTS, AGREEMENT_NEWTON_STEPS, copy_controller_state, newton_chain,
    newton_jacobian_cond)


def check_model(ctx: Context) -> dict:
    """(a) the Taylor truncation error of the generated F~, G~ against the exact F, G."""
    pts = np.vstack([ctx.points, ctx.draw(8 * ctx.samples)])  # cheap: more points
    eF = eG = 0.0
    scale = 1.0
    for i, x in enumerate(pts):
        ctx.tick(f"model, point {i + 1}/{len(pts)}")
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
        ctx.tick(f"series, sample {i + 1}/{len(ctx.points)}")
        lam0 = ctx.costate(x0)
        xg, lg = ctx.py.series(x0, lam0, ctx.Ts)
        xt, lt = ctx.sh_trunc.flow(x0, lam0, ctx.Ts)
        xe, le = ctx.sh_exact.flow(x0, lam0, ctx.Ts)
        pure.append(_zrel(xg, lg, xt, lt))
        total.append(_zrel(xg, lg, xe, le))
        if i == 0:
            for j, t in enumerate(t_grid):
                ctx.tick(f"series against t, t = {t:.3g}")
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
    for i, x0 in enumerate(ctx.points):
        ctx.tick(f"tpbvp, sample {i + 1}/{len(ctx.points)}")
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
                sol = sh.solve_tpbvp(x0, x_f, ctx.Ts, basis=V, tick=lambda what, kind=kind, i=i: ctx.tick(
                    f"tpbvp, {kind} model, sample {i + 1}: {what}"))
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
    for i, x0 in enumerate(ctx.points):
        ctx.tick(f"descent, sample {i + 1}/{len(ctx.points)}")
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

    for i, x0 in enumerate(ctx.points):
        ctx.tick(f"agreement, sample {i + 1}/{len(ctx.points)}")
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
        cut_at = ""  # where the budget cut the controller steps short

        for pi, x0 in enumerate(ctx.points[:AGREEMENT_NEWTON_POINTS]):
            # the budget: a point whose Python steps (and cond(J)) would not fit is skipped
            # and counted, and the check is cut short (the functions above are reported)
            if ctx.late(1.5 * AGREEMENT_NEWTON_STEPS * t_steps / n_steps if n_steps else 0.0):
                skipped += 1
                cut_at = cut_at or (f"agreement, the controller steps at point {pi + 1}/{AGREEMENT_NEWTON_POINTS} "
                                    "(they would not fit in what is left)")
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
                if _k and ctx.late():
                    cut_at = cut_at or (f"agreement, point {pi + 1}/{AGREEMENT_NEWTON_POINTS}, "
                                        f"warm step {_k + 1}/{AGREEMENT_NEWTON_STEPS}")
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
    row = result("agreement", fig, tol, fig <= tol, figures=figs,
                 note=("C and Python differ in: " + ", ".join(bad)) if bad else note)
    return cut_short(row, cut_at) if newton and cut_at else row
