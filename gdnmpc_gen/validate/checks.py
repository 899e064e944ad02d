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

import numpy as np

from .context import *  # noqa: F401,F403 - the checks' names, as before the split
from .offline import *  # noqa: F401,F403 - the checks' names, as before the split
from .closed_loop import *  # noqa: F401,F403 - the checks' names, as before the split
from .parameter_checks import *  # noqa: F401,F403 - the checks' names, as before the split
from .budget import CheckTimedOut, Watchdog, cut_short, grace, is_cut_short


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
    hides the others. A check stops at its deadline (it polls it; budget.Watchdog stops a
    call that does not return): its row is cut short (budget.cut_short), FAIL, exit 1."""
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
        dog = Watchdog(ctx.deadline, lambda: ctx.doing, protected=(run_all.__code__,), grace_s=grace(share))
        try:
            if weights[i] > 0.0 and share <= 0.0:
                raise CheckTimedOut("its start (no time left)")
            try:
                if weights[i] > 0.0:  # a check that does not apply returns its N/A row at once
                    dog.arm()
                with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
                    r = fn(ctx)  # broken code overflowing is a figure, not a warning
            finally:
                dog.disarm()
        except CheckTimedOut as e:
            r = cut_short(result(name, math.nan, DEFAULT_TOLERANCES.get(name) or 0.0, False), str(e))
        except Exception as e:  # noqa: BLE001 - reported as a failed check, not swallowed
            r = result(name, math.inf, DEFAULT_TOLERANCES.get(name) or 0.0, False,
                       note=f"{type(e).__name__}: {e}")
            if dog.fired:  # the watchdog's interrupt, surfaced (by CasADi, SWIG) as another error
                r = cut_short(result(name, math.nan, r["tolerance"], False),
                              ctx.doing or "a call stopped by the watchdog")
        finally:
            ctx.deadline = None
        rows = r if isinstance(r, list) else [r]
        for rr in rows:
            if dog.fired and not is_cut_short(rr):
                # the watchdog stopped a call the check then took for a failure of its own
                # (CasADi reports the interrupt as a RuntimeError): its rows are cut short
                cut_short(rr, ctx.doing or "a call stopped by the watchdog")
            if is_cut_short(rr):
                _share_note(rr, share, budget)
            rr["seconds"] = round(time.perf_counter() - t0, 3)
            out.append(rr)
    return out


def _share_note(row: dict, share: float, budget: float) -> None:
    """The share and the budget in a cut-short row's figures and note (once)."""
    row["figures"].setdefault("budget_s", budget)
    row["figures"].setdefault("share_s", max(0.0, share))
    text = (f"past its {max(0.0, share):.3g} s share of validation.budget = {budget:g} s "
            "(the whole validate's)")
    if text not in row["note"]:
        head, sep, rest = row["note"].partition("; ")
        row["note"] = f"{head}, {text}" + (sep + rest if sep else "")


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
