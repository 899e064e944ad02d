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
