"""Multiple shooting on GRAMPC's crane and with path constraints (issues 19 and 20): the cold
nodes chosen by their merit (shooting.ms_cold_nodes) and the penalised Hamiltonian in every
node's segment, each against an independent solution of the same TPBVP or OCP (CasADi's
cvodes shooting, IPOPT)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gdnmpc_gen import compiler, emit, interp, program
from gdnmpc_gen.emit import cbuild
from gdnmpc_gen.spec import load_spec_text
from gdnmpc_gen.validate.reference import System, TrackingShooter

from test_constraints import ipopt_u0

SPECS = Path(__file__).parent / "specs"
CRANE = SPECS / "crane_grampc.yaml"
SPEED = SPECS / "speed_limited.yaml"
XBAR = np.array([2.0, 0.0, 2.0, 0.0, 0.0, 0.0])
# the compile self-test's first step (selftest._golden's draws, seed 20261212): measurement
# and reference within 0.05 of x-bar, lam_init within 0.1 of 0
# (rounded to 4 digits)
DM = np.array([-0.0489, 0.0078, 0.032, -0.0138, 0.0141, 0.0397])
DR = np.array([-0.0218, -0.0398, -0.0033, -0.0306, -0.0093, -0.0329])
LAM0 = np.array([0.0531, -0.0002, -0.0102, -0.0782, 0.0339, 0.0308])


def crane_multiple():
    text = CRANE.read_text().replace("  shooting: single ", "  shooting: multiple\n  intervals: 20\n  nodes: 10\n  #")
    model = load_spec_text(text, CRANE.name)
    return model, program.build(model)


def test_cold_nodes_from_a_guessed_costate_converge_on_grampcs_crane():
    """GRAMPC's crane (the box, Q_f = 0, T = 2 s; 10 nodes of 2 sub-intervals) from the
    compile self-test's guessed lam0: the cold step converges (code 0; before, from the
    forward nodes of (x, lam0): code 1 after 30 iterations, merit 5.9, u at the box corner
    [-2, -2]; with 79 nodes the self-test's -3), and its lam0 is CasADi's solution of the
    same TPBVP (cvodes shooting with the box, started from ours and corrected by one
    Gauss-Newton step) to 1e-8."""
    model, P = crane_multiple()
    assert (P.setting("shooting"), P.setting("nodes")) == ("multiple", 10)
    xm, xr = XBAR + DM, XBAR + DR
    S = System.from_model(model).truncated(list(P.x_bar), model.taylor_order)
    sh = TrackingShooter(S, xr, np.zeros(2), "weight", u_min=[-2, -2], u_max=[2, 2])
    ctl = interp.Controller(P, LAM0)
    with np.errstate(over="ignore", invalid="ignore"):
        code, u = ctl.step(xm, xr)
    assert code == 0 and ctl.residual < 1e-20, (code, ctl.residual)
    info = {}
    want, res = sh.solve(xm, 2.0, lam_guess=np.array(ctl.lam), segments=10, min_iterations=1, info=info)
    assert res < 1e-9
    assert np.max(np.abs(np.array(ctl.lam) - want)) < 1e-8 * max(1.0, np.max(np.abs(want)))
    assert np.all(np.abs(u) <= 2.0)


def test_multiple_shooting_prices_path_constraints_as_single_shooting_does(tmp_path):
    """tests/specs/speed_limited.yaml (v <= 0.5, rho 50, beta 20) by multiple shooting (4
    nodes of 5 sub-intervals): newton_solve's u(0) = -lam_v(0) is IPOPT's on the same
    penalised OCP (Richardson over N = 1000, 2000, as tests/test_constraints.py) to 2e-5
    and single shooting's to 1e-10; a step from v = 0.6 reports violation 0.1 = v - vmax, in
    interp and in the generated C (strict flags), whose step equals interp's to 1e-12."""
    text = SPEED.read_text().replace("  intervals: 20\n", "  intervals: 20\n  shooting: multiple\n  nodes: 4\n")
    P = program.build(load_spec_text(text, SPEED.name))
    assert (P.setting("shooting"), P.setting("nodes")) == ("multiple", 4)
    x0, r = np.array([0.0, 0.0]), np.array([1.0, 0.0])
    code, out = interp.run_procedure(P, "newton_solve", x0=x0, x_ref=r, u_ref=np.zeros(1), lam_start=None,
                                     iterations=60)
    assert code == 0 and out["residual"] < 1e-20
    Ps = program.build(load_spec_text(SPEED.read_text(), SPEED.name))
    assert Ps.setting("shooting") == "single"
    code, single = interp.run_procedure(Ps, "newton_solve", x0=x0, x_ref=r, u_ref=np.zeros(1), lam_start=None,
                                        iterations=60)
    assert code == 0 and abs(out["lam"][1] - single["lam"][1]) < 1e-10
    (a, _), (b, _) = ipopt_u0(True, 1000), ipopt_u0(True, 2000)
    assert abs(-out["lam"][1] - (2 * b - a)) < 2e-5
    ctl = interp.Controller(P)
    x = np.array([0.1, 0.6])
    code, u = ctl.step(x, r)
    assert code in (0, 1) and abs(ctl.violation - 0.1) < 1e-15
    out = tmp_path / P.name
    compiler.write_atomic(emit.render(P), out)
    cm = cbuild.CModule(cbuild.build_shared(out / "c", P.name, workdir=tmp_path / "lib"), out / "c", P.name)
    c = cm.controller()
    assert cm.controller_init(c) == 0
    rc, uc = cm.controller_step(c, x, r)
    assert rc == code and abs(uc[0] - u[0]) < 1e-12 * max(1.0, abs(u[0])) and abs(c.violation - 0.1) < 1e-15
