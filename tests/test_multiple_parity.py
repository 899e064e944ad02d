"""Multiple shooting at parity with single shooting (issue 19, item 3): runtime parameters,
the preview form and input limits, each against CasADi's (cvodes') solution of the same
TPBVP, in C, Python and interp."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from gdnmpc_gen import program
from gdnmpc_gen.spec import load_spec_text
from gdnmpc_gen.validate.reference import System, TrackingShooter

from test_newton import newton_text, rel
from test_newton_multiple import _modules

ROOT = Path(__file__).resolve().parents[1]
RUNTIME = ROOT / "tests" / "specs" / "pendulum_newton_runtime.yaml"
SPEC_VALUES = {"m": 1.0, "l": 0.5, "r": 1.0, "q": 1.0}
NEW = {"m": 1.4, "l": 0.45, "r": 2.0, "q": 3.0}


def _baked(text: str, values: dict) -> str:
    """The spec's text with the runtime parameters replaced by constants."""
    for name, v in values.items():
        text, n = re.subn(rf"^  {name}: \{{value: [^}}]*\}}", f"  {name}: {v!r}", text, flags=re.M)
        assert n == 1
    return text


def _flow_nodes(sh, x0, lam0, T, N, ts):
    """z(t_k + Ts), k = 0..N-1: the solution shifted by Ts at the nodes (cvodes)."""
    return [sh.flow(x0, lam0, k * T / N + ts)[0] for k in range(N)]


# ---------------------------------------------------------------------------------------
# (a) runtime parameters


@pytest.mark.parametrize("terminal", ["weight", "hard"])
def test_runtime_parameters_converge_to_casadis_solution_at_two_values(terminal, tmp_path):
    """The pendulum with runtime m, l, r, q (u_ref = m g l sin 0.3 follows them) by multiple
    shooting (4 nodes of 3 sub-intervals): after set_parameters, newton_solve_theta (C, with
    the controller's theta) and Python's newton_solve(parameters=) converge to CasADi's
    shooting solution of the TPBVP of the spec baked at those values (cvodes on the
    truncated model) to 1e-8, at the spec's values and at NEW; one controller step keeps
    the solution shifted by Ts at the nodes."""
    keys = dict(shooting="multiple", nodes=4, terminal=terminal)
    text = newton_text(RUNTIME, **keys)
    P = program.build(load_spec_text(text, RUNTIME.name))
    assert P.setting("shooting") == "multiple" and P.parameters
    c, py, _ = _modules(P, tmp_path)
    n, N, T, ts = P.nx, P.setting("nodes"), P.setting("horizon"), P.sample_time
    x0, r = np.array([0.1, -0.2]), np.array([0.3, 0.0])
    lams = []
    for values in (SPEC_VALUES, NEW):
        model = load_spec_text(_baked(text, values), RUNTIME.name)
        S = System.from_model(model).truncated(list(P.x_bar), model.taylor_order)
        ur = np.array([values["m"] * 9.81 * values["l"] * math.sin(0.3)])
        sh = TrackingShooter(S, r, ur, terminal)
        want, res = sh.solve(x0, T, segments=12)
        assert res < 1e-10
        ctl = c.controller()
        assert c.controller_init(ctl) == 0
        assert c.controller_set_parameters(ctl, [values[k] for k in py.PARAMETERS]) == 0
        assert rel(np.array(ctl.u_ref[:]), ur) < 1e-15
        rc, lam, res2 = c.call("newton_solve_theta", None, x0, r, ctl.u_ref[:], None, 60, ctl.theta[:])
        assert rc == 0 and res2 < 1e-22
        assert rel(lam, want) < 1e-8
        lam_py, _ = py.newton_solve(x0, r, iterations=60, parameters=values)
        assert rel(lam_py, lam) < 1e-10
        # the controller (warm from the solution): its nodes are the solution shifted by Ts
        assert c.controller_init(ctl, lam) == 0
        assert c.controller_set_parameters(ctl, [values[k] for k in py.PARAMETERS]) == 0
        rc, _ = c.controller_step(ctl, x0, r)
        assert rc == 0 and ctl.residual < 1e-22
        got = np.hstack([np.array(ctl.node_x).reshape(N, n), np.array(ctl.node_lam).reshape(N, n)])
        for k, z in enumerate(_flow_nodes(sh, x0, want, T, N, ts)):
            assert rel(got[k], z) < 1e-8, k
        lams.append(lam)
    assert rel(lams[0], lams[1]) > 1e-2   # the parameters matter
