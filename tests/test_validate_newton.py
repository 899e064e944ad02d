"""`validate` on algorithm newton (issue 16 item 3): Q_f = 0 is a legal spec, the checks of
Algorithms 1-3 are not applicable, the closed loop runs the generated C and counts a step
that did not converge as a failed step, the preview form is driven with the reference, the
CasADi reference of newton_tpbvp starts from the generated solution, and no check dies on
cvodes giving up.

The spec: the scalar linear plant xdot = a x + b u (a = 0.5, unstable), Q = 4, R = 1,
Q_f = 0 (no terminal cost: GRAMPC's crane has none), horizon T = 0.5 s. Its TPBVP has a
closed form: lam = p e with the Riccati solution p' = -q - 2 a p + (b^2/r) p^2, p(T) = 0,
so lam0 = p(0) e0 with, tau = T - t and beta = sqrt(a^2 + b^2 q / r),

    p(tau) = q sinh(beta tau) / (beta cosh(beta tau) - a sinh(beta tau)),

and the closed loop under the mean input of the solution over each sample is linear,
e_{k+1} = rho e_k, rho from the Hamiltonian's matrix exponential (below): independent of
CasADi, of the IR and of the generated code."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import untimed
from gdnmpc_gen.compiler import compile_spec
from gdnmpc_gen.emit.cbuild import CModule, build_shared
from gdnmpc_gen.spec import load_spec
from gdnmpc_gen.validate import checks, command, load_generated_python, report
from gdnmpc_gen.validate import reference as ref_mod

A, B, Q, R, T, TS = 0.5, 1.0, 4.0, 1.0, 0.5, 0.01

SPEC = f"""\
name: lin_qf0
states: [x]
inputs: [u]
parameters:
  a: {A}
  b: {B}
dynamics:
  f: [a*x + b*u]
cost:
  Q: [{Q}]
  R: [{R}]
  Q_f: [0]
expansion:
  order: 1
  point: [0]
series:
  order: 8
controller:
  sample_time: {TS}
  step_size: 1
  algorithm: newton
  horizon: {T}
  terminal: weight
validation:
  radius: [0.2]
  samples: 2
  starts: 1
  duration: 0.5
"""


def riccati_p0() -> float:
    beta = math.sqrt(A * A + B * B * Q / R)
    return Q * math.sinh(beta * T) / (beta * math.cosh(beta * T) - A * math.sinh(beta * T))


def expm2(M: np.ndarray, t: float) -> np.ndarray:
    """exp(M t) of a 2x2 matrix with real distinct eigenvalues (the Hamiltonian's +-beta)."""
    w, V = np.linalg.eig(M)
    return (V @ np.diag(np.exp(w * t)) @ np.linalg.inv(V)).real


def closed_loop_rho() -> float:
    """e_{k+1} / e_k: the plant's exact ZOH map under u_k = the mean over [0, Ts] of the
    TPBVP solution's input -b lam(t) / r, lam(0) = p(0) e_k (z = (e, lam), z' = H z)."""
    H = np.array([[A, -B * B / R], [-Q, -A]])
    z0 = np.array([1.0, riccati_p0()])
    integral = np.linalg.solve(H, expm2(H, TS) - np.eye(2)) @ z0  # int_0^Ts z dt
    u_per_e = -B / R * integral[1] / TS
    return math.exp(A * TS) + (math.exp(A * TS) - 1.0) / A * B * u_per_e


@pytest.fixture(scope="module")
def lin(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("lin_qf0")
    spec = tmp / "lin_qf0.yaml"
    spec.write_text(SPEC)
    compile_spec(spec, tmp / "gen")
    model = load_spec(spec).at()
    py = load_generated_python(tmp / "gen" / "python" / "lin_qf0.py", "lin_qf0")
    c = CModule(build_shared(tmp / "gen" / "c", "lin_qf0", workdir=tmp / "b"), tmp / "gen" / "c", "lin_qf0")
    return spec, tmp / "gen", model, py, c


def test_closed_form_helpers_agree_with_each_other():
    """The two closed forms are one problem: the rate log(rho) / Ts matches the continuous
    feedback's a - b^2 p(0) / r to O(Ts) (the held mean input lags it: 1 % at Ts = 10 ms)."""
    rate = A - B * B * riccati_p0() / R
    assert rate < -1.0
    assert math.log(closed_loop_rho()) / TS == pytest.approx(rate, rel=0.02)


def test_q_f_zero_newton_validates_with_numbers_against_the_closed_form(lin, capsys):
    spec, gen, _, _, _ = lin
    rc = command(spec, as_json=True, progress=False, generated_dir=gen, budget=untimed.BUDGET)
    doc = json.loads(capsys.readouterr().out)
    by = {c["name"]: c for c in doc["checks"]}
    assert rc == 0, [c for c in doc["checks"] if not c["passed"]]
    # Algorithms 1-3's checks: not applicable, no figure, never the verdict
    for name in ("tpbvp", "tpbvp_exact", "tpbvp_residual", "descent"):
        assert by[name]["status"] == "n/a" and by[name]["figure"] == "nan", by[name]
        assert "algorithm newton" in by[name]["note"]
    # newton_tpbvp: the generated lam0 and CasADi's (started from it) both equal p(0) e0
    f = by["newton_tpbvp"]["figures"]
    p0 = riccati_p0()
    # the same sample points as validate's (same seed, same draw order)
    ctx = checks.Context(model=lin[2], py=lin[3], c=lin[4], seed=0, samples=2)
    for i, x0 in enumerate(ctx.points[:2]):
        e0 = x0[0] - 0.0  # x-bar = 0
        assert f[f"reference_iterations_{i}"] >= 1  # CasADi took its own step from ours
        assert f[f"lam0_generated_{i}"][0] == pytest.approx(p0 * e0, rel=1e-8)
        assert f[f"lam0_reference_{i}"][0] == pytest.approx(p0 * e0, rel=1e-8)
    # the closed loop (generated C on the exact plant): |e_k| = rho^k |e_0|, so the check's
    # RMS ratio of the last 20 % to the first is a function of rho alone
    cl = by["closed_loop"]["figures"]
    assert cl["controller"] == "C (ctypes)" and cl["failed_steps"] == 0
    rho = closed_loop_rho()
    steps = cl["steps"]
    e = rho ** np.arange(steps + 1)
    w = math.ceil(0.2 * steps)
    want = math.sqrt(np.mean(e[-w:] ** 2) / np.mean(e[:w] ** 2))
    (s,) = cl["starts"]
    assert s["tail_over_head_rms"] == pytest.approx(want, rel=1e-6)
    assert by["closed_loop"]["figure"] == pytest.approx(want, rel=1e-6)


def test_q_f_zero_for_algorithm_1_is_not_applicable_not_a_division(lin):
    """The same model seen by the Algorithm-1 checks as if it were algorithm simplified:
    with Q_f = 0 its objective e'Q_f e vanishes, tpbvp and descent say so (no
    ZeroDivisionError, no figure), and step-size guidance is inf, not a crash."""
    _, _, model, py, c = lin

    class Simplified:
        ALGORITHM = "simplified"

        def __getattr__(self, name):
            return getattr(py, name)
    ctx = checks.Context(model=model, py=Simplified(), c=c, seed=0, samples=2)
    rows = checks.check_tpbvp(ctx)
    assert [r["status"] for r in rows] == ["n/a"] * 3 and all(math.isnan(r["figure"]) for r in rows)
    assert "Q_f = 0" in rows[0]["note"]
    d = checks.check_descent(ctx)
    assert d["status"] == "n/a" and d["passed"] and "Q_f = 0" in d["note"]
    g = checks.step_size_guidance(ctx)
    assert g["safe_step_size"] == math.inf and g["warning"] == ""


class _FailingC:
    """The generated C seen through a proxy whose controller_step returns 1 (not
    converged: the contract of issue 16; u and the state still advanced) on the calls in
    `bad`, and records the references passed to the preview form."""

    def __init__(self, c, bad=(), code=1):
        self._c, self.bad, self.code, self.calls, self.previews, self.u_refs = c, set(bad), code, 0, [], []

    def __getattr__(self, name):
        return getattr(self._c, name)

    def controller_step(self, cc, x, r):
        rc, u = self._c.controller_step(cc, x, r)
        self.calls += 1
        return (self.code if self.calls in self.bad else rc), u

    def controller_step_preview(self, cc, x, r):
        self.previews.append(np.array(r, dtype=float))
        self.u_refs.append([float(v) for v in cc.u_ref])
        rc, u = self._c.controller_step_preview(cc, x, r)
        self.calls += 1
        return (self.code if self.calls in self.bad else rc), u


def test_closed_loop_runs_the_c_and_counts_a_step_that_did_not_converge(lin):
    _, _, model, py, c = lin
    proxy = _FailingC(c, bad={4})
    ctx = checks.Context(model=model, py=py, c=proxy, seed=0, samples=2)
    r = checks.check_closed_loop(ctx)
    f = r["figures"]
    steps = f["steps"]
    assert proxy.calls == steps            # ours ran in the C (every step through the proxy)
    assert not r["passed"] and r["status"] == "fail"
    (s,) = f["starts"]
    assert s["failed_steps"] == 1 and s["not_converged_steps"] == 1
    assert s["failed_step_times_s"] == [pytest.approx(3 * TS)]
    assert s["steps_run"] == steps         # code 1: its input applied, the run goes on
    assert "1 failed step(s)" in s["why"] and f["failed_steps"] == 1
    # a negative code ends the run there: no input
    proxy = _FailingC(c, bad={4}, code=-2)
    r = checks.check_closed_loop(checks.Context(model=model, py=py, c=proxy, seed=0, samples=2))
    (s,) = r["figures"]["starts"]
    assert not r["passed"] and s["steps_run"] == 3 and s["not_converged_steps"] == 0
    assert "step 3 failed: code -2 (non-finite result)" in s["why"]


def test_moving_reference_drives_the_preview_form_with_the_nodes(lin, tmp_path):
    """validation.reference 0.1 sin(2 t): every step hands the C controller_step_preview
    the reference at t + j T / K, j = 0..K, and sets its u_ref field to the mean over
    t + j Ts, j = 0..T/Ts, of the feed-forward u = (x_ref' - a x_ref) / b (by hand from the
    expression)."""
    _, _, model, py, c = lin
    import dataclasses
    text = SPEC + "  reference: [0.1*sin(2*t)]\n"
    p = tmp_path / "lin_qf0.yaml"
    p.write_text(text)
    moving = load_spec(p).at()
    moving = dataclasses.replace(model, validation=moving.validation)
    proxy = _FailingC(c)
    r = checks.check_closed_loop(checks.Context(model=moving, py=py, c=proxy, seed=0, samples=2))
    K = int(py.INTERVALS)
    assert r["figures"]["controller_form"].startswith("step_preview")
    assert len(proxy.previews) == r["figures"]["steps"]
    for k in (0, 7):
        want = 0.1 * np.sin(2 * (k * TS + T * np.arange(K + 1) / K))
        assert np.allclose(proxy.previews[k].ravel(), want, rtol=0, atol=1e-15)
    w = round(T / TS)
    for k in (0, 7, 30):
        t = k * TS + TS * np.arange(w + 1)
        uff = (0.2 * np.cos(2 * t) - A * 0.1 * np.sin(2 * t)) / B
        assert proxy.u_refs[k] == [pytest.approx(float(np.mean(uff)), rel=1e-12)]
    assert "u_ref the feed-forward's mean" in r["figures"]["controller_form"]
    # the spec's u_ref (0) is this far from the feed-forward
    assert r["figures"]["max_feedforward_minus_u_ref"] == pytest.approx(0.2, rel=0.05)


def test_agreement_never_dies_when_cvodes_gives_up(lin, monkeypatch):
    """CasADi's cond(J) flow raising (CV_TOO_MUCH_WORK) leaves the steps compared but not
    judged, counted and named; the other functions still agree."""
    _, _, model, py, c = lin

    def give_up(self, *a, **k):
        raise RuntimeError("Error in Function::call for 'flow_jac' [IntegratorInternal]: CV_TOO_MUCH_WORK")
    ctx = checks.Context(model=model, py=py, c=c, seed=0, samples=2)
    monkeypatch.setattr(ref_mod.TrackingShooter, "flow", give_up)
    r = checks.check_agreement(ctx)
    f = r["figures"]
    assert r["passed"] and math.isfinite(r["figure"])
    assert f["controller_steps_not_judged"] == f["controller_steps_compared"] == \
        2 * checks.AGREEMENT_NEWTON_STEPS
    assert "not judged" in r["note"]


def test_newton_tpbvp_reference_that_does_not_converge_is_not_a_failure_of_ours(lin, monkeypatch):
    _, _, model, py, c = lin

    def stalls(self, x0, T, **kw):
        kw["info"].update({"multiple_shooting_residual": 3.0, "iterations": 20,
                           "single_shooting_residual": 3.0})
        return np.zeros(1), 3.0
    monkeypatch.setattr(ref_mod.TrackingShooter, "solve", stalls)
    (r,) = checks.check_newton_tpbvp(checks.Context(model=model, py=py, c=c, seed=0, samples=2))
    assert r["status"] == checks.NO_REFERENCE and r["passed"] and math.isnan(r["figure"])
    assert r["figures"]["points_reference_not_converged"] == 2 and "did not converge" in r["note"]
    doc = report.summary(model, [r], seconds=1.0)
    assert doc["passed"]
    assert "NO REFERENCE" in report.table(doc)
    assert '<skipped message="newton_tpbvp: NO REFERENCE' in report.junit(doc)


def test_budget_shares_follow_the_weights_and_pass_on_what_is_left():
    """Hand arithmetic: 100 s left, weights 1, 3, 0, 6: the first check may take 10 s;
    started at 4 s (it took 4) the second 96 x 3 / 9 = 32 s; a weight-0 check gets none."""
    w = [1.0, 3.0, 0.0, 6.0]
    assert checks.check_deadlines(0.0, 100.0, w, 0) == pytest.approx(10.0)
    assert checks.check_deadlines(4.0, 100.0, w, 1) == pytest.approx(4.0 + 32.0)
    assert checks.check_deadlines(36.0, 100.0, w, 2) == pytest.approx(36.0)
    assert checks.check_deadlines(36.0, 100.0, w, 3) == pytest.approx(100.0)
    assert checks.check_deadlines(120.0, 100.0, w, 3) == pytest.approx(120.0)  # past the end: no time


def test_real_not_converged_codes_of_the_generated_c_fail_the_closed_loop(tmp_path):
    """The same spec with controller.residual_tolerance 1e-300: the generated C returns 1
    (NOT_CONVERGED) on every step whose |res| is not exactly 0 (the contract of issue 16), and
    the closed loop counts exactly those steps as failed: the run goes on (the best
    iterate's input), the check fails, and the controller's own residual field is reported."""
    spec = tmp_path / "lin_qf0.yaml"
    spec.write_text(SPEC.replace("  terminal: weight\n", "  terminal: weight\n  residual_tolerance: 1.0e-300\n"))
    compile_spec(spec, tmp_path / "gen")
    model = load_spec(spec).at()
    py = load_generated_python(tmp_path / "gen" / "python" / "lin_qf0.py", "lin_qf0")
    c = CModule(build_shared(tmp_path / "gen" / "c", "lin_qf0", workdir=tmp_path / "b"), tmp_path / "gen" / "c",
                "lin_qf0")
    codes = []

    class Recording(_FailingC):
        def controller_step(self, cc, x, r):
            rc, u = self._c.controller_step(cc, x, r)
            codes.append((rc, float(cc.residual)))
            return rc, u
    r = checks.check_closed_loop(checks.Context(model=model, py=py, c=Recording(c), seed=0, samples=2))
    (s,) = r["figures"]["starts"]
    want = sum(1 for rc, res2 in codes if res2 > 0.0)
    assert want > 0 and all(rc == (1 if res2 > 0.0 else 0) for rc, res2 in codes)
    assert s["not_converged_steps"] == s["failed_steps"] == want
    assert s["steps_run"] == r["figures"]["steps"] and not r["passed"]
    assert s["residual_max"] == pytest.approx(max(math.sqrt(res2) for _, res2 in codes), rel=1e-12)
    # the controller's status fields (issue 16): Newton on this linear TPBVP takes one iteration
    assert s["iterations_max"] == 1 and s["line_search_steps_max"] >= 0
