"""Issue 16: a newton step that did not converge says so. The code (C, Python, interp) is 1
exactly when the terminal residual after the sample's iterations, recomputed independently
by cvodes on the truncated model from the lam0 the step accepted, is above the spec's
residual_tolerance; the input is still returned and the state advanced (acados' MAXITER);
the automatic tolerance is the hand-computed scaling of docs/newton.md."""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from gdnmpc_gen import interp, program
from gdnmpc_gen.errors import SpecError
from gdnmpc_gen.spec import load_spec_text
from gdnmpc_gen.validate.reference import System, TrackingShooter

from test_newton import CARTPOLE, PEND, _cmodule, build, newton_text, u_ref_of


def independent_residual(model, P, x0, r, lam0) -> float:
    """|res| of the tracking TPBVP at lam0 by cvodes on the truncated model (not the series)."""
    S = System.from_model(model).truncated(list(P.x_bar), model.taylor_order)
    sh = TrackingShooter(S, r, u_ref_of(model), model.controller.terminal, abstol=1e-12, reltol=1e-12)
    zT, _ = sh.flow(x0, lam0, P.setting("horizon"))
    res, _ = sh.residual(zT)
    return float(np.linalg.norm(res))


def test_cartpole_cold_start_reports_not_converged(tmp_path):
    """AutoGenU's cart-pole from 0.25 rad off, hard terminal: the cold start's 30 iterations
    end at |res| ~ 1.45 (cvodes says the same of the accepted lam0), so the step returns 1
    with a finite input (C; Python and interp below on a cheaper case)."""
    model, P = build(CARTPOLE)
    c, _ = _cmodule(P, tmp_path)
    x0, r = np.array([0.0, math.pi - 0.25, 0.0, 0.0]), np.array([0.0, math.pi, 0.0, 0.0])
    tol = P.setting("residual_tolerance")
    assert tol == 1e-2  # hard terminal: 1e-2 in the units of the state (RESIDUAL_TOLERANCE x 1)

    ctl = c.controller()
    assert c.controller_init(ctl) == 0
    rc, u = c.controller_step(ctl, x0, r)
    lam = np.array(ctl.lam[:])
    res = independent_residual(model, P, x0, r, lam)
    assert res > 10 * tol                               # far from converged, by cvodes
    assert math.isclose(math.sqrt(ctl.residual), res, rel_tol=1e-4)  # the field says the same
    assert rc == 1 and np.all(np.isfinite(u)) and ctl.started == 1
    assert ctl.iterations == 30 and ctl.line_search_steps > 0   # the cold start's budget, used up



def test_converged_step_returns_zero_and_its_residual_is_below_the_tolerance(tmp_path):
    """The pendulum to 0.3 rad (specs/pendulum_newton.yaml): the cold start converges; code
    0 and cvodes' residual at the accepted lam0 is below the tolerance."""
    model, P = build(PEND)
    c, py = _cmodule(P, tmp_path)
    x0, r = np.array([0.0, 0.0]), np.array([0.3, 0.0])
    ctl = c.controller()
    assert c.controller_init(ctl) == 0
    rc, u = c.controller_step(ctl, x0, r)
    res = independent_residual(model, P, x0, r, np.array(ctl.lam[:]))
    assert rc == 0 and res < 1e-6 < P.setting("residual_tolerance")
    assert 1 <= ctl.iterations <= 30
    pc = py.Controller()
    with warnings.catch_warnings():
        warnings.simplefilter("error")   # no ConvergenceWarning
        pc.step(x0, r)
    assert pc.status == 0


def test_a_tolerance_below_the_reached_residual_makes_the_same_step_say_so(tmp_path):
    """The same converged pendulum step with residual_tolerance set below the residual it
    reaches (its residual field / 10) returns 1; the input is bit for bit the same (the
    tolerance decides the code only, never the iterate)."""
    x0, r = np.array([0.0, 0.0]), np.array([0.3, 0.0])
    model, P = build(PEND)
    ctl0 = interp.Controller(P)
    code0, u0 = ctl0.step(x0, r)
    reached = math.sqrt(ctl0.residual)   # the series map's own |res| (cvodes': the series error)
    assert code0 == 0 and 0 < reached < 1e-8
    tight = f"{reached / 10:.3e}"
    model_t, P_t = build(PEND, residual_tolerance=tight)
    assert P_t.setting("residual_tolerance") == float(tight)
    ctl = interp.Controller(P_t)
    code, u = ctl.step(x0, r)
    assert code == 1 and np.array_equal(u, u0) and np.array_equal(ctl.lam, ctl0.lam)
    c, py = _cmodule(P_t, tmp_path)
    cc = c.controller()
    assert c.controller_init(cc) == 0
    rc, uc = c.controller_step(cc, x0, r)
    assert rc == 1 and np.max(np.abs(uc - u)) <= 1e-12 * np.max(np.abs(u)) and cc.started == 1
    assert cc.iterations == ctl.iterations and cc.line_search_steps == ctl.line_search_steps
    pc = py.Controller()
    with pytest.warns(py.ConvergenceWarning, match="not converged"):
        up = pc.step(x0, r)
    assert pc.status == 1 and np.max(np.abs(up - u)) <= 1e-12 * np.max(np.abs(u))
    # the state advanced: the next step warm-starts from this one (not from zeros)
    assert np.array_equal(np.asarray(pc.lam), np.asarray(ctl.lam))


def test_automatic_tolerance_follows_the_terminal_scaling():
    """weight: 1e-2 max(1, ||Q_f||_inf, ||Q||_inf T), by hand for the pendulum spec with
    Q_f = diag(50, 2) (50), with Q_f = 0 (the running weight over T decides), hard: 1e-2."""
    text = newton_text(PEND, terminal="weight")
    model = load_spec_text(text, "p.yaml")
    Q = np.array(model.Q, dtype=float)
    Qf = np.array(model.Q_f, dtype=float)
    T = float(model.controller.horizon)
    want = 1e-2 * max(1.0, np.abs(Qf).sum(axis=1).max(), np.abs(Q).sum(axis=1).max() * T)
    assert program.build(model).setting("residual_tolerance") == pytest.approx(want, rel=1e-15)
    zero = text.replace("cost:", "cost:\n  Q_f: [0, 0]", 1) if "Q_f" not in text else \
        __import__("re").sub(r"Q_f: \[[^\]]*\]", "Q_f: [0, 0]", text)
    mz = load_spec_text(zero, "p.yaml")
    assert np.all(np.array(mz.Q_f, dtype=float) == 0)
    want0 = 1e-2 * max(1.0, np.abs(Q).sum(axis=1).max() * T)
    assert program.build(mz).setting("residual_tolerance") == pytest.approx(want0, rel=1e-15)
    hard = load_spec_text(newton_text(PEND, terminal="hard"), "p.yaml")
    assert program.build(hard).setting("residual_tolerance") == 1e-2


@pytest.mark.parametrize("value", ["0", "-1e-3", "abc", "[1]"])
def test_bad_residual_tolerance_is_a_spec_error_naming_the_key(value):
    with pytest.raises(SpecError) as e:
        load_spec_text(newton_text(PEND, residual_tolerance=value), "p.yaml")
    assert "controller.residual_tolerance" in str(e.value) and "p.yaml" in str(e.value)
