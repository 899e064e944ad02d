"""The cold start of algorithm newton (docs/newton.md, "The cold start"): the horizon
continuation where controller_init's lam0 = 0 leaves the first Newton iterations short of
the solution, and AutoGenU's growing horizon (cold_start: grow), on AutoGenU's pendubot
0.2 rad off upright (tests/specs/pendubot_autogenu.yaml), each against cvodes' flow of the
same truncated, clipped PMP system."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gdnmpc_gen.validate.reference import System, TrackingShooter
from limits_util import compile_spec

X0 = np.array([math.pi - 0.2, 0.0, 0.0, 0.0])
R = np.array([math.pi, 0.0, 0.0, 0.0])
QF = np.diag([1.0, 1.0, 0.1, 0.1])


def _shooter(g):
    S = System.from_model(g.model).truncated(list(g.program.x_bar), g.model.taylor_order)
    return TrackingShooter(S, R, np.zeros(1), "weight", u_min=np.array([-5.0]), u_max=np.array([5.0]),
                           abstol=1e-13, reltol=1e-13)


def _residual(sh, lam, T):
    zT, _ = sh.flow(X0, lam, T)
    return float(np.max(np.abs(zT[4:] - QF @ (zT[:4] - R))))


def test_horizon_continuation_solves_the_first_sample(tmp_path_factory):
    """The spec as written (cold_start auto = horizon): the first controller_step from
    controller_init without lam0 returns 0, its lam0 a root of the TPBVP over T = 1 s by
    cvodes (measured 2.5e-5 in lam(T), |lam| ~ 30: the order-8 series over 26 ms); the first iterations alone (newton_solve from zeros, 30 steps:
    what the cold start was) stay at |res|^2 12.4."""
    g = compile_spec(tmp_path_factory, "pendubot_autogenu")
    assert g.py.COLD_START == "horizon"
    c = g.c.controller()
    assert g.c.controller_init(c, None) == 0
    code, u = g.c.controller_step(c, X0, R)
    assert code == 0 and c.residual < 1e-20
    lam = np.array(c.lam[:4])
    assert _residual(_shooter(g), lam, 1.0) < 1e-4
    rc, lam_old, r2_old = g.c.newton_solve(X0, R, np.zeros(1), None, 30)
    assert rc == 0 and r2_old > 1.0


def test_growing_horizon_follows_autogenu_law(tmp_path_factory):
    """cold_start: grow, horizon_rate 1: step k runs sub-intervals of h_f (1 - exp(-(k + 1)
    Ts)) (closed form against the controller's recursion, 1e-13), and the first step's lam0
    solves the TPBVP over T_f (1 - exp(-Ts)) = 1 ms by cvodes."""
    g = compile_spec(tmp_path_factory, "pendubot_autogenu",
                     (("  algorithm: newton\n", "  algorithm: newton\n  cold_start: grow\n"),))
    K, Ts, Tf = int(g.py.INTERVALS), float(g.py.SAMPLE_TIME), float(g.py.HORIZON)
    c = g.c.controller()
    assert g.c.controller_init(c, None) == 0 and c.hsub == 0.0
    code, _ = g.c.controller_step(c, X0, R)
    assert code == 0
    assert c.hsub == pytest.approx(Tf / K * (1 - math.exp(-Ts)), rel=1e-13)
    assert _residual(_shooter(g), np.array(c.lam[:4]), Tf * (1 - math.exp(-Ts))) < 1e-9
    x = X0.copy()
    for k in range(1, 40):
        code, _ = g.c.controller_step(c, x, R)
        assert code == 0
    assert c.hsub == pytest.approx(Tf / K * (1 - math.exp(-40 * Ts)), rel=1e-13)


BOX = "constraints:\n  u_min: [-2]\n  u_max: [2]\n"


def test_growing_horizon_by_multiple_shooting(tmp_path_factory):
    """cold_start: grow with multiple shooting (specs/pendulum_newton.yaml, weight terminal,
    2 nodes, |tau| <= 2: grow by multiple shooting takes the box's full-series tangent;
    without the box it is refused): the first step's node-0 lam0 solves the TPBVP over T (1 - exp(-Ts)) by cvodes,
    the tenth step's over T (1 - exp(-10 Ts)) (each from the state the loop reached; measured
    1e-10 and 3.9e-8, the tenth one warm Newton step on a new TPBVP), and
    c.hsub follows the closed form; `grow` or `horizon` with the hard terminal is refused."""
    from gdnmpc_gen.errors import SpecError
    from gdnmpc_gen.spec import load_spec_text
    from gdnmpc_gen import plan
    from limits_util import ROOT, Generated
    path = ROOT / "specs" / "pendulum_newton.yaml"
    text = path.read_text().replace("  terminal: hard ", "  terminal: weight\n  shooting: multiple\n  nodes: 2\n"
                                    "  cold_start: grow\n  #", 1).replace("validation:", BOX + "validation:", 1)
    g = Generated(path, None, text)
    K, Ts, Tf = int(g.py.INTERVALS), float(g.py.SAMPLE_TIME), float(g.py.HORIZON)
    S = System.from_model(g.model).truncated(list(g.program.x_bar), g.model.taylor_order)
    r = np.array([0.3, 0.0])
    u_ref = np.array(g.py.Controller().u_ref, dtype=float)
    sh = TrackingShooter(S, r, u_ref, "weight", abstol=1e-13, reltol=1e-13, u_min=np.array([-2.0]),
                         u_max=np.array([2.0]))
    qf = np.array(S.Q_f)
    c = g.c.controller()
    assert g.c.controller_init(c, None) == 0
    x = np.array([0.0, 0.0])
    for k in range(10):
        code, _ = g.c.controller_step(c, x, r)
        assert code == 0, (k, c.residual, c.iterations)
        T_k = Tf * (1 - math.exp(-(k + 1) * Ts))
        assert c.hsub == pytest.approx(T_k / K, rel=1e-13)
        if k in (0, 9):
            zT, _ = sh.flow(x, np.array(c.lam[:2]), T_k)
            assert float(np.max(np.abs(zT[2:] - qf @ (zT[:2] - r)))) < (1e-9 if k == 0 else 1e-6), k
        x = x + 0.01 * np.array([x[1], -0.5 * x[0]])   # any nearby state: each step a new TPBVP
    no_box = text.replace(BOX, "")
    with pytest.raises(SpecError, match="input limits only"):
        plan.newton_plan(load_spec_text(no_box, str(path)))
    for cold in ("grow", "horizon"):
        hard = path.read_text().replace("  algorithm: newton\n", f"  algorithm: newton\n  cold_start: {cold}\n", 1)
        with pytest.raises(SpecError, match="cold_start"):
            plan.newton_plan(load_spec_text(hard, str(path)))
