"""The newton plan: every automatic value of algorithm newton chosen in one place.

`newton_plan(model)` reads the model and its controller settings and decides the Jacobian
order, the sub-intervals, single or multiple shooting, the nodes and the residual
tolerance, each with the reason (one line each: `Plan.lines()`, recorded in the manifest),
plus the settings the procedures read (`Plan.settings`, header order): the spec's keys
with their automatic values replaced, the derived ones and the tuning constants.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any

import sympy as sp

from . import algorithms, pmp as pmp_mod, settings as settings_mod, taylor
from .errors import SpecError
from .model import Model

#: relative damping delta of the damped Newton system (J^T J + delta tr(J^T J)/NX I) dlam =
#: -J^T res (docs/newton.md: small enough to resolve J up to cond ~1e7, large enough to keep
#: the singular quaternion map's system regular)
NEWTON_DAMPING = 1e-14
#: per sub-interval bound on the first neglected series term, relative (the estimate that
#: chooses the number of sub-intervals when the spec does not): controller.series_tolerance's default
INTERVAL_TOLERANCE = settings_mod.SETTING["series_tolerance"].default
#: jacobian_order 0 keeps the exact Jacobian (series.order); the plan's line names the lowest
#: order J whose first neglected tangent terms over the horizon, by the estimate that
#: chooses the sub-intervals, K (rho h)^(J+1) / (J+1)!, are at most this: the contraction of
#: one inexact Newton step, the cheaper choice a spec may write (the converged solution is
#: the same). Not the default (docs/newton.md, cost model): it cut the quaternion's step
#: 5.8x and the cart-pole's 2.8x, but from the cart-pole's 0.25 rad start J = 3 left 7 steps
#: unconverged after the first 0.5 s where the exact one leaves none, and at 1e-2 (J = 2)
#: the first Newton step grew |res| 80x: the linearised estimate does not see cond(J).
JACOBIAN_CONTRACTION = 1e-4
#: Newton steps of the first sample (a cold start), and the line search's halvings
FIRST_ITERATIONS = 30
LINE_SEARCH_STEPS = 30
#: the cold start's horizon continuation (cold_start: horizon, docs/newton.md): the horizons
#: j T / COLD_STAGES, j = 1 .. COLD_STAGES - 1, COLD_ITERATIONS Newton steps each, then
#: FIRST_ITERATIONS at T
COLD_STAGES = 20
COLD_ITERATIONS = 5
#: shooting "auto" picks multiple shooting when rho T, the log of the linearised growth of
#: the tangent block over the horizon, exceeds this (docs/newton.md: every single-shooting
#: target has rho T <= 2.4; the hexacopter at T = 1 s, rho T = 36, stalls)
MULTIPLE_SHOOTING_RATE = 10.0
#: multiple shooting: the fewest nodes such that the linearised growth exp(rho h_node) per
#: node segment stays below this (each segment a whole number of sub-intervals)
NODE_GROWTH = 100.0
#: With input limits (docs/limits.md, newton): per sub-interval at most SWITCHES_PER_INPUT
#: NU restarts of the series at a switch of the active set, found by sampling the
#: unconstrained input series at SWITCH_SAMPLES points, then SWITCH_BISECTIONS halvings
#: (the switching time to h / SWITCH_SAMPLES / 2^40: its error enters x as its square)
SWITCHES_PER_INPUT = 2
SWITCH_SAMPLES = 8
SWITCH_BISECTIONS = 40
#: controller.residual_tolerance 0 (automatic): this fraction of the residual's unit scale
#: (residual_scale): a step whose |res| after its iterations is above it returns 1
RESIDUAL_TOLERANCE = 1e-2

#: the tuning constants of the procedures (algorithms/common.py), as the program's settings: the
#: header prints `<NAME>_<KEY>`, the Python module `<KEY>`
TUNING = (("step_ratio_limit", algorithms.STEP_RATIO_LIMIT), ("sufficient_decrease", algorithms.SUFFICIENT_DECREASE),
          ("backtrack", algorithms.BACKTRACK), ("converged_merit", algorithms.CONVERGED_MERIT),
          ("chord_ratio", algorithms.CHORD_RATIO), ("chord_floor", algorithms.CHORD_FLOOR))


class ShootingNote(UserWarning):
    """compile's note that `shooting: auto` picked single shooting where rho T asks for
    multiple, because multiple shooting does not take the spec's settings yet."""


@dataclass(frozen=True)
class Choice:
    """One decision of the plan: a setting's value and why it is that."""
    key: str
    value: Any
    why: str


@dataclass(frozen=True)
class Plan:
    """What newton_plan decided. `rate`: rho, the largest |eigenvalue| of the linearised
    tracking PMP system (1/s); `choices`: one per decision; `settings`: the program's."""
    rate: float
    choices: tuple[Choice, ...]
    settings: tuple[tuple[str, Any], ...]

    def value(self, key: str):
        return dict(self.settings)[key]

    def lines(self) -> list[str]:
        """What was chosen and why, one line each (compile prints them)."""
        return [f"{c.key} = {c.value}: {c.why}" for c in self.choices]

    def record(self) -> tuple[tuple[str, Any, str], ...]:
        """(key, value, why) per choice: what the manifest records."""
        return tuple((c.key, c.value, c.why) for c in self.choices)


def residual_scale(model: Model) -> float:
    """The size of the terminal residual that one unit of state error makes: hard, res =
    x(T) - r is a state error itself (1); weight, res = lam(T) - Q_f (x(T) - r) is a
    costate, of the size of the terminal weight or, where that is smaller (Q_f = 0 as in
    GRAMPC's crane), of the running weight integrated over the horizon, Q T. Largest
    eigenvalue magnitudes (infinity-norm bounds, exact for diagonal weights), at the spec's
    values of runtime parameters, never below 1."""
    if model.controller.terminal == "hard":
        return 1.0
    at = model.at() if model.runtime else model

    def norm(m) -> float:
        return max((sum(abs(float(m[i, j])) for j in range(m.shape[1])) for i in range(m.shape[0])), default=0.0)
    return max(1.0, norm(at.Q_f), norm(at.Q) * float(model.controller.horizon))


def hamiltonian_rate(tr: pmp_mod.Tracking, F, G, x_bar, u_ref) -> float:
    """Largest |eigenvalue| of the tracking PMP system linearised at (x-bar, lam = 0,
    u = u_ref): [[A, -B R^-1 B^T], [-Q, -A^T]], A = d(F~ + G~ u_ref)/dx, B = G~(x-bar)."""
    import numpy as np
    n = len(tr.x)
    at = dict(zip(tr.x, x_bar))
    f = sp.Matrix(F) + sp.Matrix(G) * sp.Matrix(u_ref)
    A = np.array(f.jacobian(sp.Matrix(tr.x)).xreplace(at).evalf(), dtype=float).reshape(n, n)
    B = np.array(sp.Matrix(G).xreplace(at).evalf(), dtype=float).reshape(n, -1)
    Rinv = np.array(tr.R_inv.evalf(), dtype=float)
    Q = np.array(tr.Q.evalf(), dtype=float)
    Hm = np.block([[A, -B @ Rinv @ B.T], [-Q, -A.T]])
    return float(np.max(np.abs(np.linalg.eigvals(Hm)))) if Hm.size else 0.0


def newton_intervals(rate: float, horizon: float, sample_time: float, order: int,
                     tolerance: float = INTERVAL_TOLERANCE) -> int:
    """K sub-intervals so that the linearised estimate (rate h)^(M+1) / (M+1)! of the first
    neglected term stays below `tolerance` (controller.series_tolerance), h = T / K; at
    most T / Ts (the held input is the mean over the first sub-interval, which must cover Ts)."""
    reach = (tolerance * math.factorial(order + 1)) ** (1.0 / (order + 1))
    k = max(1, math.ceil(horizon * rate / reach - 1e-9))
    return max(1, min(k, int(math.floor(horizon / sample_time * (1 + 1e-12)))))


def newton_nodes(rate: float, horizon: float, intervals: int) -> int:
    """Multiple-shooting nodes: the smallest divisor N of the sub-intervals K with
    rate T / N <= ln(NODE_GROWTH), so that every node segment is K / N whole sub-intervals
    and its tangent block grows at most ~NODE_GROWTH (K if none)."""
    need = rate * horizon / math.log(NODE_GROWTH)
    for n in range(1, intervals + 1):
        if intervals % n == 0 and n >= need - 1e-9:
            return n
    return intervals


def newton_jacobian_order(model: Model, rate_h: float, k: int) -> tuple[int, str]:
    """(J, why): the spec's jacobian_order, else M (the exact Jacobian), with the lowest J
    the contraction estimate K (rho h)^(J+1) / (J+1)! <= JACOBIAN_CONTRACTION would allow
    (not named with input limits: the estimate does not see the switches)."""
    M, given = model.series_order, int(model.controller.jacobian_order)
    if given:
        return given, "given in the spec" + (" (an inexact Jacobian)" if given < M else "")
    if model.limits is not None:
        return M, "series.order, the exact Jacobian (with input limits no cheaper order is estimated)"
    low = next((j for j in range(1, M) if k * rate_h ** (j + 1) / math.factorial(j + 1) <= JACOBIAN_CONTRACTION), M)
    if low == M:
        return M, f"series.order, the exact Jacobian (rho h = {rate_h:.3g}: no lower order contracts enough)"
    return M, (f"series.order, the exact Jacobian; jacobian_order: {low} would be cheaper (the lowest with "
               f"K (rho h)^(J+1)/(J+1)! <= {JACOBIAN_CONTRACTION:g}, rho h = {rate_h:.3g}: an inexact Newton "
               f"step, slower from far starts)")


def model_rate(model: Model, Ft=None, Gt=None, tr: pmp_mod.Tracking | None = None) -> float:
    """rho of `hamiltonian_rate` for the model, at the spec's values of runtime parameters."""
    if Ft is None:
        Ft, Gt = taylor.expand_model(model)
    at, F0, G0 = model, Ft, Gt
    if model.runtime:  # the rate at the spec's values of the runtime parameters
        sub = {sym: sp.Rational(repr(float(v))) for _, sym, v in model.runtime}
        at, F0, G0 = model.at(), Ft.xreplace(sub), Gt.xreplace(sub)
        tr = None
    if tr is None:
        tr = pmp_mod.derive_tracking(at, F0, G0)
    if model.state_constraints is not None and model.state_constraints.path:
        tr = penalised(tr, model.state_constraints, at.x_bar)
    return hamiltonian_rate(tr, F0, G0, at.x_bar, at.u_ref or (0,) * model.nu)


def penalised(tr: pmp_mod.Tracking, sc, x_bar) -> pmp_mod.Tracking:
    """tr with Q + the penalty's Hessian at h = 0, rho beta / 4 grad h grad h' per constraint
    at x-bar (docs/constraints.md): an active constraint is a stiffer state weight, and the
    automatic sub-intervals must follow it."""
    import dataclasses
    at = dict(zip(tr.x, x_bar))
    Q = sp.Matrix(tr.Q)
    for h in sc.path:
        g = sp.Matrix([sp.diff(h, xi) for xi in tr.x]).xreplace(at).evalf()
        Q += sp.Float(sc.penalty * sc.smoothing / 4) * g * g.T
    return dataclasses.replace(tr, Q=sp.ImmutableMatrix(Q))


def newton_plan(model: Model, Ft=None, Gt=None, tr: pmp_mod.Tracking | None = None) -> Plan:
    """Every automatic value of algorithm newton, with its reason (the rules of the settings
    are the loader's: what this chooses is never a combination the loader refuses). Ft, Gt,
    tr: the Taylor model and its tracking PMP when the caller has them (else derived)."""
    c = model.controller
    M = model.series_order
    facts = settings_mod.resolve(dict(c.items(), series_order=M, constraints=model.limits is not None
                                      or model.state_constraints is not None,
                                      runtime=bool(model.runtime),
                                      terminal_constraints=model.state_constraints is not None
                                      and bool(model.state_constraints.terminal),
                                      multipliers=model.state_constraints is not None
                                      and bool(model.state_constraints.multipliers)))
    # the loader's rules again, for a Model built without the loader (a value off its
    # default counts as written): never a combination the procedures do not build
    written = {k for k, v in c.items() if v != settings_mod.SETTING[k].default}
    for key, message in settings_mod.violations(facts, written)[:1]:
        raise SpecError(message, file=model.source, key=f"controller.{key}")
    rate = model_rate(model, Ft, Gt, tr)
    horizon, ts = float(c.horizon), float(c.sample_time)
    choices = []
    given = "given in the spec"

    if c.intervals:
        k = int(c.intervals)
        choices.append(Choice("intervals", k, given))
    else:
        k = newton_intervals(rate, horizon, ts, M, float(c.series_tolerance))
        cap = int(math.floor(horizon / ts * (1 + 1e-12)))
        why = (f"the fewest with (rho h)^(M+1)/(M+1)! <= {c.series_tolerance:g} (rho = {rate:.4g}/s, "
               f"M = {M}, h = T/K = {horizon / k:.4g} s)")
        if k == cap and k > 1:
            why += f", capped at T/Ts = {cap}"
        choices.append(Choice("intervals", k, why))

    shooting = c.shooting
    if shooting == "auto":
        shooting = "multiple" if rate * horizon > MULTIPLE_SHOOTING_RATE else "single"
        why = f"rho T = {rate * horizon:.3g} {'>' if shooting == 'multiple' else '<='} {MULTIPLE_SHOOTING_RATE:g}"
        refused = settings_mod.refused(facts, "shooting", "multiple")
        if model.state_constraints is not None and model.state_constraints.path and not refused:
            # multiple shooting takes path constraints when asked, but its automatic nodes are
            # not measured on a penalised TPBVP (GRAMPC's crane with its hfct: 20 nodes,
            # singular from the cold start; 80 converge): auto keeps single shooting here
            refused = [settings_mod.Fact("path constraints by its automatic nodes", "constraints.path",
                                         lambda f: True)]
        if shooting == "multiple" and refused:
            # never a combination compile would refuse: single shooting, and say so (no rule
            # refuses multiple shooting since issue 19; kept for the rows that may come)
            shooting = "single"
            what = " or ".join(f.text.format(**facts) for f in refused)
            why += f" asks for multiple shooting, which does not take {what} yet"
            warnings.warn(ShootingNote(
                f"{model.source}, key 'controller.shooting': auto picks single shooting: rho T = "
                f"{rate * horizon:.3g} > {MULTIPLE_SHOOTING_RATE:g} asks for multiple shooting, which does not "
                f"take {what} yet (single shooting may converge slowly over this horizon; docs/newton.md)"),
                stacklevel=3)
        choices.append(Choice("shooting", shooting, why))
    else:
        choices.append(Choice("shooting", shooting, given))

    jo, why = newton_jacobian_order(model, rate * horizon / k, k)
    choices.insert(0, Choice("jacobian_order", jo, why))  # (first in the manifest, as before)

    nodes = 1
    if shooting == "multiple":
        if c.nodes:
            nodes = int(c.nodes)
            choices.append(Choice("nodes", nodes, given))
        else:
            nodes = newton_nodes(rate, horizon, k)
            why = f"the fewest dividing K = {k} with rho T / nodes <= ln {NODE_GROWTH:g}"
            if rate * horizon / nodes > math.log(NODE_GROWTH) + 1e-9:
                why += " (none does: every sub-interval a node)"
            choices.append(Choice("nodes", nodes, why))
        if k % nodes:  # explicit nodes against automatic intervals (the loader checks explicit ones)
            raise SpecError(f"controller.nodes = {nodes} must divide the {k} sub-intervals (controller."
                            f"intervals{'' if c.intervals else ', automatic here'})",
                            file=model.source, key="controller.nodes")
    else:
        choices.append(Choice("nodes", 1, "single shooting"))

    if c.residual_tolerance:
        tol = float(c.residual_tolerance)
        choices.append(Choice("residual_tolerance", tol, given))
    else:
        scale = residual_scale(model)
        tol = RESIDUAL_TOLERANCE * scale
        choices.append(Choice("residual_tolerance", tol, f"{RESIDUAL_TOLERANCE:g} x the residual's unit scale "
                              f"{scale:.4g} ({c.terminal} terminal)"))

    cold = c.cold_start
    if cold == "auto":
        # not with the hard terminal: x(T) = r over T -> 0 asks for an unbounded lam0 (the
        # continuation overflowed on the cart-pole from 0.25 rad, where iterate returns 1)
        cold = "horizon" if shooting == "single" and c.terminal == "weight" else "iterate"
        choices.append(Choice("cold_start", cold, f"{shooting} shooting, {c.terminal} terminal" + (
            ": the horizon continuation where the first iterations do not converge" if cold == "horizon"
            else ": no horizon continuation (built for single shooting with the weight terminal)")))
    else:
        if cold in ("horizon", "grow") and c.terminal == "hard":
            raise SpecError(f"cold_start: {cold} needs terminal: weight (with the hard terminal x(T) = r over a "
                            "horizon near 0 asks for an unbounded lam0)", file=model.source, key="controller.cold_start")
        if cold == "grow" and shooting == "multiple" and model.limits is None:
            # (without the box its tangent kernel returns the blocks at the compile-time
            # sub-interval's end, ir.at_point; with the box the full series, at any length)
            raise SpecError("cold_start: grow by multiple shooting is built with input limits only (its tangent "
                            "kernel is evaluated at the fixed sub-interval otherwise): use shooting: single, or "
                            "give constraints", file=model.source, key="controller.cold_start")
        if cold == "horizon" and shooting == "multiple":
            raise SpecError(f"cold_start: {cold} is built for single shooting only (use cold_start: iterate, "
                            "or shooting: single)", file=model.source, key="controller.cold_start")
        choices.append(Choice("cold_start", cold, given))

    resolved = {"intervals": k, "shooting": shooting, "nodes": nodes, "jacobian_order": jo,
                "residual_tolerance": tol, "cold_start": cold}
    out = tuple((key, resolved.get(key, v)) for key, v in c.items() if key not in settings_mod.COMPILE_SETTINGS)
    out += (("sub_interval", horizon / k), ("first_iterations", FIRST_ITERATIONS),
            ("line_search_steps", LINE_SEARCH_STEPS), ("newton_damping", NEWTON_DAMPING))
    if shooting == "multiple":
        out += (("segment_intervals", k // nodes),)
    if cold == "horizon":
        out += (("cold_stages", COLD_STAGES - 1), ("cold_step", horizon / k / COLD_STAGES),
                ("cold_iterations", COLD_ITERATIONS))
    if cold == "grow":
        q = math.exp(-float(c.horizon_rate) * ts)
        out += (("grow_factor", q), ("grow_plus", (1.0 - q) * horizon / k))
    if model.limits is not None:
        p_ = SWITCHES_PER_INPUT * model.nu
        out += (("switches", p_), ("pieces", p_ + 1), ("switch_samples", SWITCH_SAMPLES),
                ("switch_bisections", SWITCH_BISECTIONS))
    out += TUNING
    if shooting == "multiple":
        out += (("watchdog", algorithms.WATCHDOG),)
    return Plan(rate=rate, choices=tuple(choices), settings=out)
