"""`validate` keeps its budget (issue 20 item 5; gdnmpc_gen/validate/budget.py): every check
polls its deadline between shooting iterations, closed-loop steps and IPOPT calls, IPOPT is
given the time left, a watchdog stops a call that does not return, and a check cut short is
a failed row with no figure, `timed_out`, and a note "budget: cut short at ...".

The counts here are the independent reference: with the deadline already passed a check
does no IPOPT solve and no shooting flow at all (0), the clock given to the NMPC is a fake
one (IPOPT's max_wall_time is the hand difference of two of its readings), and a tick that
raises on its k-th call stops Gauss-Newton after exactly k - 1 iterations."""

from __future__ import annotations

import json
import math
import signal
import sys
import time
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import buildcache
from gdnmpc_gen.spec import load_spec
from gdnmpc_gen.emit.cbuild import CModule
from gdnmpc_gen.validate import budget, checks, command, load_generated_python, report
from gdnmpc_gen.validate import reference as ref_mod
from gdnmpc_gen.validate.nmpc import NMPC
from gdnmpc_gen.validate.reference import Shooter, System

ROOT = Path(__file__).resolve().parents[1]
TANKS = ROOT / "specs" / "coupled_tanks.yaml"
CRANE = ROOT / "tests" / "specs" / "crane_grampc.yaml"

#: the scalar unstable plant of tests/test_validate_newton.py, with a box (the NMPC takes it)
LIN = """\
name: lin_budget
states: [x]
inputs: [u]
parameters:
  a: 0.5
  b: 1.0
dynamics:
  f: [a*x + b*u]
cost:
  Q: [4]
  R: [1]
  Q_f: [0]
expansion:
  order: 1
  point: [0]
series:
  order: 8
controller:
  sample_time: 0.01
  step_size: 1
  algorithm: newton
  horizon: 0.5
  terminal: weight
constraints:
  u_min: [-3]
  u_max: [3]
validation:
  radius: [0.2]
  samples: 2
  starts: 1
  duration: 0.5
"""


def context(spec: Path, text: str | None = None) -> checks.Context:
    out = buildcache.compiled(spec, text)
    path = buildcache.spec_path(out, spec)
    model = load_spec(path).at()
    py = load_generated_python(out / "python" / f"{model.name}.py", model.name)
    c = CModule(buildcache.shared_lib(out / "c", model.name), out / "c", model.name)
    return checks.Context(model=model, py=py, c=c, seed=model.validation.seed, samples=model.validation.samples)


@pytest.fixture(scope="module")
def lin(tmp_path_factory):
    spec = tmp_path_factory.mktemp("lin_budget") / "lin_budget.yaml"
    spec.write_text(LIN)
    return context(spec)


@pytest.fixture
def counted(monkeypatch):
    """Counts of the expensive calls: IPOPT solves, and every CasADi flow of the shooting
    references (Algorithm 1's Shooter, newton's TrackingShooter)."""
    n = {"ipopt": 0, "flow": 0}
    real_nlpsol = ca.nlpsol

    class Counting:
        def __init__(self, solver):
            self._s = solver

        def __call__(self, *a, **kw):
            n["ipopt"] += 1
            return self._s(*a, **kw)

        def stats(self):
            return self._s.stats()

    monkeypatch.setattr(ca, "nlpsol", lambda *a, **kw: Counting(real_nlpsol(*a, **kw)))
    for cls, names in ((Shooter, ("flow", "phi_jacobian", "_segment")), (ref_mod.TrackingShooter, ("flow",))):
        for name in names:
            real = getattr(cls, name)

            def wrapped(self, *a, _real=real, **kw):
                n["flow"] += 1
                return _real(self, *a, **kw)
            monkeypatch.setattr(cls, name, wrapped)
    return n


def assert_cut_short(row: dict) -> None:
    assert row["passed"] is False and row["status"] == "fail", row
    assert math.isnan(row["figure"]) and row["figures"]["timed_out"] is True, row
    assert row["note"].startswith("budget: cut short at "), row["note"]


def checks_called_past_their_deadline(ctx) -> dict[str, list[dict]]:
    """Each check's rows when it starts with its deadline already passed (a tiny budget):
    what a check returns, or the row run_all makes of its CheckTimedOut."""
    out = {}
    for name, fn in checks.CHECKS:
        ctx.deadline = time.perf_counter() - 1.0
        try:
            r = fn(ctx)
        except budget.CheckTimedOut as e:
            r = budget.cut_short(checks.result(name, math.nan, 0.0, False), str(e))
        finally:
            ctx.deadline = None
        out[name] = r if isinstance(r, list) else [r]
    return out


def test_a_passed_deadline_cuts_every_newton_check_short_before_any_solve(lin, counted):
    rows = checks_called_past_their_deadline(lin)
    assert counted == {"ipopt": 0, "flow": 0}  # not one IPOPT solve, not one shooting flow
    for name in ("model", "series", "agreement", "closed_loop", "newton_tpbvp"):
        assert len(rows[name]) == 1
        assert_cut_short(rows[name][0])
    assert rows["parameters"] == []                     # no runtime parameters: no row
    for name in ("tpbvp", "descent"):                   # algorithm newton: not applicable, not cut
        assert all(r["status"] == checks.NOT_APPLICABLE for r in rows[name])


def test_a_passed_deadline_cuts_algorithm_1_checks_short_before_any_shooting(counted):
    ctx = context(TANKS)
    rows = checks_called_past_their_deadline(ctx)
    assert counted == {"ipopt": 0, "flow": 0}
    for name in ("model", "series", "tpbvp", "descent", "agreement", "closed_loop"):
        assert_cut_short(rows[name][0])


def test_run_all_past_the_end_reports_every_applicable_check_cut_short(lin, counted):
    out = checks.run_all(lin, end=time.perf_counter() - 1.0)
    assert counted == {"ipopt": 0, "flow": 0}
    by = {r["name"]: r for r in out}
    cut = {n for n, r in by.items() if budget.is_cut_short(r)}
    assert cut == {"model", "series", "agreement", "closed_loop", "newton_tpbvp"}
    for n in cut:
        assert_cut_short(by[n])
        assert by[n]["figures"]["share_s"] == 0.0 and by[n]["figures"]["budget_s"] == lin.model.validation.budget
        assert "past its 0 s share of validation.budget" in by[n]["note"]
    doc = report.summary(lin.model, out, seconds=1.0)
    text = report.table(doc)
    assert text.count("cut short  ") == 5           # the figure column, one per cut row
    assert "5 check(s) FAILED, 5 of them cut short by validation.budget" in text
    assert json.loads(report.to_json(doc))["checks"][0]["figure"] == "nan"


def test_the_closed_loop_cut_mid_run_keeps_the_steps_it_ran_and_gives_no_ratio(lin, counted, monkeypatch):
    """The deadline passes after 7 C steps of the closed loop's first start: the check is cut
    short there, the 7 steps reported, no ratio measured (None, never inf), no IPOPT solve."""
    steps = {"n": 0}
    real_step = lin.c.controller_step

    def step(*a):
        steps["n"] += 1
        if steps["n"] == 7:
            lin.deadline = time.perf_counter() - 1.0   # the share runs out during step 7
        return real_step(*a)
    monkeypatch.setattr(lin.c, "controller_step", step)
    lin.deadline = time.perf_counter() + 3600.0
    try:
        row = checks.check_closed_loop(lin)
    finally:
        lin.deadline = None
    assert_cut_short(row)
    assert row["figures"]["cut_short_at"] == "closed loop, start 1/1 of ours, step 7/50"
    s = row["figures"]["starts"][0]
    assert s["steps_run"] == 7 and s["tail_over_head_rms"] is None and s["cost_ratio_nothing"] is None
    assert s["tail_error_zero_input"] is None and s["tail_error_feedforward"] is None  # not run, not inf
    assert counted["ipopt"] == 0


def test_shooting_polls_its_deadline_before_every_gauss_newton_iteration():
    """Algorithm 1's CasADi shooting on the pendulum: the tick is called before every
    Gauss-Newton iteration (iterations + 1 times, the converged check included), and a tick
    that raises on its 2nd call stops the solve after exactly 1 iteration's flows."""
    x = ca.SX.sym("x", 2)
    sysm = System(x, ca.vertcat(x[1], -9.81 * ca.sin(x[0])), ca.vertcat(0, 1), np.eye(2), np.eye(1))
    sh = Shooter(sysm)
    x0, lam = np.array([0.3, 0.0]), np.array([0.0, 2.0])
    x_f = sh.phi(x0, lam, 0.5)
    seen = []
    sol = sh.solve_tpbvp(x0, x_f, 0.5, tick=seen.append)
    gn = [s for s in seen if "trial" not in s]
    assert len(gn) == sol.iterations + 1 and sol.iterations >= 2
    calls = []

    def tick(what):
        calls.append(what)
        if len(calls) == 2:
            raise budget.CheckTimedOut(what)
    with pytest.raises(budget.CheckTimedOut, match="Gauss-Newton iteration 1"):
        sh.solve_tpbvp(x0, x_f, 0.5, tick=tick)
    assert calls == ["CasADi shooting, Gauss-Newton iteration 0", "CasADi shooting, Gauss-Newton iteration 1"]


def test_ipopt_receives_the_time_left_and_is_stopped_at_the_deadline(monkeypatch):
    seen = []
    real_nlpsol = ca.nlpsol
    def nlpsol(name, plugin, nlp, opts):
        seen.append(opts)
        return real_nlpsol(name, plugin, nlp, opts)
    monkeypatch.setattr(ca, "nlpsol", nlpsol)
    x = ca.SX.sym("x", 1)
    sysm = System(x, 0.5 * x, ca.SX(1), np.eye(1) * 4, np.eye(1))
    now = {"t": 92.5}
    mpc = NMPC(sysm, 0.01, 20, deadline=100.0, clock=lambda: now["t"])
    assert seen[-1]["ipopt.max_wall_time"] == 7.5 == mpc.ipopt_wall_time       # 100 - 92.5
    refs, urefs = np.zeros((1, 21)), np.zeros((1, 20))
    u = mpc.step(np.array([0.2]), refs, urefs)           # in time: solved as without a deadline
    free = NMPC(sysm, 0.01, 20)
    assert "ipopt.max_wall_time" not in seen[-1] and "iteration_callback" not in seen[-1]
    assert u[0] == pytest.approx(free.step(np.array([0.2]), refs, urefs)[0], abs=1e-9)
    calls = mpc._stopper.calls
    now["t"] = 99.995                                    # 5 ms left < MIN_SOLVE_S: no solve at all
    with pytest.raises(budget.CheckTimedOut, match="no time left"):
        mpc.step(np.array([0.2]), refs, urefs)
    assert mpc._stopper.calls == calls and len(mpc.stats.solve_times) == 1
    mpc.deadline = 99.5                                  # moved (a later start's share) ...
    readings = iter([99.0])                              # ... in time when the solve starts,
    mpc.clock = lambda: next(readings, 100.0)            # past it at every later reading
    with pytest.raises(budget.CheckTimedOut, match="User_Requested_Stop"):
        mpc.step(np.array([0.1]), refs, urefs)
    assert mpc._stopper.calls == calls + 1               # stopped at its first iteration
    assert mpc.stats.failures == 0                       # a stop for the budget is not a failed solve


def test_the_watchdog_stops_a_cvodes_call_that_does_not_return():
    """Van der Pol at mu = 1e3 over 3e7 s: minutes of cvodes in one call. The watchdog fires
    0.2 s in; CasADi's interrupt check inside SUNDIALS stops the call."""
    import threading
    if not hasattr(signal, "setitimer") or threading.current_thread() is not threading.main_thread():
        pytest.skip("the watchdog needs setitimer and the main thread")
    x = ca.SX.sym("x", 2)
    I = ca.integrator("vdp", "cvodes", {"x": x, "ode": ca.vertcat(x[1], 1e3 * (1 - x[0] ** 2) * x[1] - x[0])},
                      0.0, 3e7, {"max_num_steps": 10 ** 9})
    before = signal.getsignal(signal.SIGALRM)
    dog = budget.Watchdog(time.perf_counter() + 0.2, lambda: "the long integration", grace_s=0.0)
    t0 = time.perf_counter()
    try:
        dog.arm()
        with pytest.raises((budget.CheckTimedOut, RuntimeError)) as e:
            I(x0=[2.0, 0.0])
    finally:
        dog.disarm()
    assert dog.fired >= 1 and e.value is not None   # stopped (CasADi: "rhs failed: KeyboardInterrupt")
    assert time.perf_counter() - t0 < 60.0     # generous: uninterrupted it runs for minutes
    assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0) and signal.getsignal(signal.SIGALRM) is before


@budget.protect
def _protected(dog):
    dog._fire(signal.SIGALRM, sys._getframe())


def _plain(dog):
    dog._fire(signal.SIGALRM, sys._getframe())


def test_the_watchdog_never_raises_in_a_protected_frame():
    dog = budget.Watchdog(0.0, lambda: "here")
    dog.armed = True
    _protected(dog)                                  # e.g. reference.quiet_stderr's restore of fd 2
    assert dog.fired == 0
    with pytest.raises(budget.CheckTimedOut, match="here"):
        _plain(dog)
    assert dog.fired == 1
    dog.armed = False
    _plain(dog)                                      # disarmed: a late signal is ignored
    assert dog.fired == 1


def test_cut_short_keeps_the_partial_figure_out_of_the_verdict():
    row = checks.result("agreement", 2.5e-14, 1e-12, True, note="10 functions on 6 samples")
    budget.cut_short(row, "agreement, point 2/3")
    assert math.isnan(row["figure"]) and row["figures"]["partial_figure"] == 2.5e-14
    assert row["note"] == "budget: cut short at agreement, point 2/3; 10 functions on 6 samples"
    assert row["passed"] is False and row["status"] == "fail"


def test_crane_with_a_20_s_budget_ends_in_time_with_its_cut_short_rows(capsys):
    """GRAMPC's crane (its 3 starts of 5000 C steps on cvodes and its CasADi references take
    minutes) with --budget 20 on the compiled spec: validate returns within a generous 3x
    the budget (compile not counted: generated_dir; the C build is), exit 1, the closed loop
    cut short, and every cut row failed with no figure; the totals line still prints."""
    gen = buildcache.compiled(CRANE)
    t0 = time.perf_counter()
    rc = command(CRANE, as_json=True, progress=False, generated_dir=gen, budget=20.0)
    wall = time.perf_counter() - t0
    doc = json.loads(capsys.readouterr().out)
    assert rc == 1 and wall < 3 * 20.0
    assert doc["seconds"] <= wall and doc["passed"] is False
    by = {c["name"]: c for c in doc["checks"]}
    assert by["closed_loop"]["figures"]["timed_out"] is True
    for c in doc["checks"]:
        if c["figures"].get("timed_out"):
            assert not c["passed"] and c["figure"] == "nan" and c["note"].startswith("budget: cut short at ")
    assert by["model"]["status"] == "pass"          # the cheap checks still ran and passed
    text = report.table(doc)
    assert "cut short by validation.budget" in text and text.splitlines()[-1].startswith("crane_grampc: ")


def test_a_c_build_past_the_budget_is_one_cut_short_row(tmp_path, capsys, monkeypatch):
    """gcc given what is left of the budget as its timeout: a build that runs past it is
    stopped and reported as the one failed row `build`, exit 1 (no check runs on Python
    alone in the time that is not there)."""
    import subprocess

    from gdnmpc_gen.emit import cbuild
    seen = {}

    def slow_build(*a, timeout, **kw):
        seen["timeout"] = timeout
        raise subprocess.TimeoutExpired("gcc", timeout)
    monkeypatch.setattr(cbuild, "build_shared", slow_build)
    spec = tmp_path / "lin_budget.yaml"
    spec.write_text(LIN)
    gen = buildcache.compiled(spec)
    rc = command(spec, as_json=True, progress=False, generated_dir=gen, budget=50.0)
    doc = json.loads(capsys.readouterr().out)
    assert rc == 1 and [c["name"] for c in doc["checks"]] == ["build"]
    assert 10.0 <= seen["timeout"] <= 50.0                 # the budget less what was spent before
    command(spec, as_json=True, progress=False, generated_dir=gen, budget=1e-6)
    assert seen["timeout"] == 10.0                         # nothing left: the 10 s floor
    capsys.readouterr()
    c = doc["checks"][0]
    assert c["figure"] == "nan" and c["figures"]["timed_out"] is True and not c["passed"]
    assert c["note"].startswith("budget: cut short at the C build: building the generated C did not finish")
