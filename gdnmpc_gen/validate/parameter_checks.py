"""The runtime-parameter check and algorithm newton's TPBVP check."""

from __future__ import annotations
import math
import time
import numpy as np
from ..conditioning import cond_factor
from .constraints import penalty as con_penalty
from .reference import TrackingShooter, plant_integrator
from .budget import CheckTimedOut, cut_short, is_cut_short
from .context import (Context, NO_REFERENCE, _rel, is_newton, result)
from .offline import (check_model)
from .closed_loop import (AGREEMENT_NEWTON_STEPS, MISS, REFERENCE_SEGMENTS, check_closed_loop,
    copy_controller_state, newton_chain, newton_jacobian_cond)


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
    ctx.tick("parameters, setting up the perturbed set")
    pvec = [values[name] for name, _, _ in rt.runtime]
    # the closed loop of algorithm newton runs the C controller (controller_set_parameters)
    sub = Context(model=model, py=_AtParameters(ctx.py, values), progress=ctx.progress,
                  seed=ctx.seed, samples=ctx.samples,
                  loop_c=ctx.c if is_newton(ctx.py) else None, loop_parameters=pvec)
    sub.deadline, sub.parent = ctx.deadline, ctx  # the sub-checks share this check's budget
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

    cut = [r for r in parts if is_cut_short(r)]
    fig = max(ratio(r) for r in parts)
    tol = ctx.tol("parameters")
    row = result("parameters", fig, tol, all(r["passed"] for r in parts) and fig <= tol,
                   figures={"values": values, **{f"{r['name']}_figure": r["figure"] for r in parts},
                            **{f"{r['name']}_tolerance": r["tolerance"] for r in parts}},
                   note=f"{', '.join(r['name'] for r in parts)} at {values} (spec values x "
                        f"{PARAMETER_PERTURBATION}); figure: the largest figure / its tolerance")
    if cut:  # a sub-check ran out of this check's share
        row = cut_short(row, f"parameters, {cut[0]['name']}: {cut[0]['figures']['cut_short_at']}")
    return [row]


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
    cut_at = ""  # where the budget cut the check short
    t_start = time.perf_counter()
    for i, x0 in enumerate(ctx.points[:k]):
        try:
            ctx.tick(f"newton_tpbvp: point {i + 1}/{k}, the generated solve")
            if i and ctx.deadline is not None:
                # the budget: stop before a point that would not fit (the mean so far), and
                # report how many were compared
                per = (time.perf_counter() - t_start) / i
                if time.perf_counter() + 1.5 * per > ctx.deadline:
                    cut_at = f"newton_tpbvp, point {i + 1}/{k} (it would not fit in what is left: {i} of {k} compared)"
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
                                 u_max=getattr(py, "U_MAX", None), penalty=con_penalty(ctx.model))
            # CasADi's residual AT the generated solution first (one flow): far above what any
            # solution leaves, the generated lam0 is not a solution of the TPBVP, whatever the
            # reference would converge to (GRAMPC's crane: |res| 3.2 where the generated solve
            # stalled); no need to wait for a reference
            ctx.tick(f"newton_tpbvp: point {i + 1}/{k}, CasADi's residual at the generated lam0")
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
            want, _ = sh.solve(x0, T, segments=max(4, min(K, REFERENCE_SEGMENTS)), lam_guess=lam,
                               tick=ctx.tick, info=info, tol=0.1 * trust, max_iterations=20,
                               min_iterations=1)
            cres = info["multiple_shooting_residual"]
            figs[f"reference_residual_{i}"] = cres
            figs[f"reference_iterations_{i}"] = info["iterations"]
            if not cres <= trust:
                no_ref += 1
                notes.append(f"point {i}: the reference (CasADi multiple shooting from the generated "
                             f"solution) did not converge: |res| {cres:.2e} > {trust:.1e}")
                continue
            ctx.tick(f"newton_tpbvp: point {i + 1}/{k}, the sensitivities at CasADi's lam0")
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
        except CheckTimedOut as e:
            # the budget ran out at this point (inside CasADi's reference, say): the check is
            # cut short, what was compared is reported
            cut_at = f"newton_tpbvp, point {i + 1}/{k}: {e} ({compared} of {k} compared)"
            break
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
    row = result("newton_tpbvp", worst, tol, ok, figures=figs, status=status,
                 note="; ".join(notes) or f"{k} TPBVPs from sample points to x-bar")
    return [cut_short(row, cut_at) if cut_at else row]
