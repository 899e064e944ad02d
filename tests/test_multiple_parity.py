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


# ---------------------------------------------------------------------------------------
# (b) the preview form

PEND = ROOT / "specs" / "pendulum_newton.yaml"


def _piecewise_solution(S, x0, nodes, ur, terminal, h, lam_guess):
    """lam0 of the TPBVP whose running cost tracks, on sub-interval k, the mean of nodes k
    and k + 1 and whose terminal condition is at the last node: Newton on cvodes' chained
    flows and forward sensitivities (one TrackingShooter per sub-interval), independent of
    the IR; and the shooters."""
    n, K = S.n, len(nodes) - 1
    shooters = [TrackingShooter(S, 0.5 * (nodes[k] + nodes[k + 1]), ur, terminal) for k in range(K)]
    Qf = np.array(S.Q_f, float)

    def residual(l0):
        z, J = np.concatenate([x0, l0]), np.eye(2 * n)
        for sh in shooters:
            z, Jk = sh.flow(z[:n], z[n:], h, True)
            J = Jk @ J
        if terminal == "hard":
            return z[:n] - nodes[K], J[:n, n:]
        return z[n:] - Qf @ (z[:n] - nodes[K]), J[n:, n:] - Qf @ J[:n, n:]
    want = np.asarray(lam_guess, float)
    for _ in range(20):
        res, J = residual(want)
        want = want - np.linalg.solve(J, res)
    assert np.max(np.abs(residual(want)[0])) < 1e-11
    return want, shooters


def _chained(shooters, x0, lam0, t, h):
    """z(t) along the piecewise flow (t a multiple of nothing in particular)."""
    n = len(x0)
    z = np.concatenate([x0, lam0])
    k = 0
    while t > h * (1 + 1e-12):
        z, _ = shooters[k].flow(z[:n], z[n:], h)
        t -= h
        k += 1
    return shooters[k].flow(z[:n], z[n:], t)[0]


@pytest.mark.parametrize("terminal", ["weight", "hard"])
def test_preview_form_matches_casadi_with_a_moving_reference(terminal, tmp_path):
    """Multiple shooting's newton_solve_preview and controller_step_preview (4 nodes of 3
    sub-intervals) with a reference moving over the horizon: lam0 is the solution of the
    piecewise-reference TPBVP (cvodes, above) to 1e-8 in C, Python and interp; one preview
    step keeps the nodes of that solution shifted by Ts; single shooting's preview solve is
    the same solution; every node equal to x_ref is the simple form bit for bit."""
    model, P = None, None
    model = load_spec_text(newton_text(PEND, intervals=12, terminal=terminal, shooting="multiple", nodes=4),
                           PEND.name)
    P = program.build(model)
    assert {"controller_step_preview", "newton_solve_preview"} <= {p.name for p in P.procedures}
    c, py, _ = _modules(P, tmp_path)
    n, K, N, T, ts = 2, P.setting("intervals"), P.setting("nodes"), P.setting("horizon"), P.sample_time
    h = T / K
    t = np.linspace(0.0, T, K + 1)
    nodes = np.stack([0.3 * np.sin(3 * t), 0.9 * np.cos(3 * t)], axis=1)
    x0, ur = np.array([0.05, -0.1]), np.array(py.Controller().u_ref)   # the spec's u_ref (holding torque)
    assert ur[0] > 1.0
    rc, lam, res2 = c.newton_solve(x0, nodes, ur, None, 60)
    assert rc == 0 and res2 < 1e-24
    lam_py, _ = py.newton_solve(x0, nodes, ur, None, 60)
    assert rel(lam_py, lam) < 1e-10
    from gdnmpc_gen import interp
    code, out = interp.run_procedure(P, "newton_solve_preview", x0=x0, x_ref=nodes.reshape(-1), u_ref=ur,
                                     lam_start=None, iterations=60)
    assert code == 0 and rel(out["lam"], lam) < 1e-10
    S = System.from_model(model).truncated(list(P.x_bar), model.taylor_order)
    want, shooters = _piecewise_solution(S, x0, nodes, ur, terminal, h, 0.9 * lam)
    assert rel(lam, want) < 1e-8
    # single shooting's preview form solves the same TPBVP
    Ps = program.build(load_spec_text(newton_text(PEND, intervals=12, terminal=terminal, shooting="single"),
                                      PEND.name))
    code, out = interp.run_procedure(Ps, "newton_solve_preview", x0=x0, x_ref=nodes.reshape(-1), u_ref=ur,
                                     lam_start=None, iterations=60)
    assert code == 0 and rel(out["lam"], want) < 1e-8
    # the simple form's solution is another one (the reference matters)
    rc, lam_simple, _ = c.newton_solve(x0, nodes[K], ur, None, 60)
    assert rel(lam_simple, want) > 1e-3
    # one preview step from the solution: the nodes kept are the solution shifted by Ts
    ctl = c.controller()
    assert c.controller_init(ctl, lam) == 0
    rc, u = c.controller_step_preview(ctl, x0, nodes.reshape(-1))
    assert rc == 0 and ctl.residual < 1e-22
    got = np.hstack([np.array(ctl.node_x).reshape(N, n), np.array(ctl.node_lam).reshape(N, n)])
    for k in range(N):
        assert rel(got[k], _chained(shooters, x0, want, k * T / N + ts, h)) < 1e-8, k
    pc = py.Controller()
    pc.lam[:] = lam
    pc.lam_next[:] = lam
    assert rel(pc.step_preview(x0, nodes), u) < 1e-10
    # constant nodes: the simple form bit for bit (C, Python, interp)
    a, b = c.controller(), c.controller()
    assert c.controller_init(a) == 0 and c.controller_init(b) == 0
    pa, pb = py.Controller(), py.Controller()
    ia, ib = interp.Controller(P), interp.Controller(P)
    x, r = np.array([0.1, 0.2]), np.array([0.3, 0.0])
    for _ in range(5):
        (ra, ua), (rb, ub) = c.controller_step(a, x, r), c.controller_step_preview(b, x, np.tile(r, K + 1))
        assert ra == rb == 0 and np.array_equal(ua, ub)
        assert np.array_equal(pa.step(x, r), pb.step_preview(x, np.tile(r, (K + 1, 1))))
        (ca, va), (cb, vb) = ia.step(x, r), ib.step_preview(x, np.tile(r, K + 1))
        assert ca == cb == 0 and np.array_equal(va, vb) and rel(va, ua) < 1e-10
        x = x + 0.01 * np.array([x[1], -19.62 * x[0] + 4 * ua[0]])
    end = type(a).work_X.offset
    assert bytes(a)[:end] == bytes(b)[:end]


# ---------------------------------------------------------------------------------------
# (c) input limits

CRANE = ROOT / "tests" / "specs" / "crane_grampc.yaml"
CRANE_X0, CRANE_XDES = np.array([-2.0, 0, 2, 0, 0, 0]), np.array([2.0, 0, 2, 0, 0, 0])


def crane_text() -> str:
    """GRAMPC's crane (|u| <= 2, Thor = 2 s) by multiple shooting: 80 sub-intervals, 4 nodes
    of 20 (rho T = 15: growth exp(3.8) per node segment)."""
    text = CRANE.read_text()
    text, n = re.subn(r"^  shooting: single.*\n", "  shooting: multiple\n  intervals: 80\n  nodes: 4\n", text,
                      flags=re.M)
    assert n == 1
    return text


@pytest.fixture(scope="module")
def crane(tmp_path_factory):
    model = load_spec_text(crane_text(), CRANE.name)
    P = program.build(model)
    c, py, _ = _modules(P, tmp_path_factory.mktemp("crane_ms"))
    return model, P, c, py


def test_crane_with_the_box_converges_to_casadis_clipped_solution(crane):
    """The 4 m traverse's TPBVP (x0 = [-2, 0, 2, 0, 0, 0] -> xdes = [2, 0, 2, 0, 0, 0]) by
    multiple shooting with |u| <= 2: newton_solve (C) converges (merit < 1e-24) to CasADi's
    multiple shooting (16 nodes, cvodes) of the same TPBVP with u* = the clip of the
    unconstrained minimiser, on the truncated model, to 1e-8; the cart input is at its bound
    on part of the horizon (measured 23.5 %) and inside on the rest; Python's map has the
    same root."""
    model, P, c, py = crane
    assert P.setting("shooting") == "multiple" and P.limits
    rc, lam, res2 = c.newton_solve(CRANE_X0, CRANE_XDES, np.zeros(2), None, 100)
    assert rc == 0 and res2 < 1e-24
    S = System.from_model(model).truncated(list(P.x_bar), model.taylor_order)
    sh = TrackingShooter(S, CRANE_XDES, np.zeros(2), "weight", u_min=[-2, -2], u_max=[2, 2])
    want, res = sh.solve(CRANE_X0, P.setting("horizon"), segments=16, lam_guess=lam)
    assert res < 1e-6   # single shooting of cvodes over 2 s through the kinks (measured 1.2e-7)
    assert rel(lam, want) < 1e-8    # measured 3.1e-12
    n, z, at = 6, np.concatenate([CRANE_X0, want]), []
    for _ in range(200):
        u = np.array(sh.u_fun(z[:n], z[n:])).reshape(-1)
        at.append(abs(u[0]) >= 2.0 - 1e-12)
        z, _ = sh.flow(z[:n], z[n:], 0.01)
    assert 0.1 < np.mean(at) < 0.5
    # Python (slow: numpy per statement) from C's solution: one step stays there
    lam_py, res_py = py.newton_solve(CRANE_X0, CRANE_XDES, np.zeros(2), lam, 1)
    assert res_py < 1e-24 and rel(lam_py, lam) < 1e-12


def test_crane_step_with_the_box_holds_the_solution_and_the_box(crane):
    """One controller step from the traverse's start, warm from the solution: the nodes
    kept are CasADi's clipped flow shifted by Ts (cvodes, to 1e-8), the input is at the
    bound -2 <= u <= 2 (the cart accelerates at 2 m/s^2), and controller_input_at(t) is the
    clip of the unconstrained minimiser along the first piece."""
    model, P, c, py = crane
    rc, lam, _ = c.newton_solve(CRANE_X0, CRANE_XDES, np.zeros(2), None, 100)
    S = System.from_model(model).truncated(list(P.x_bar), model.taylor_order)
    sh = TrackingShooter(S, CRANE_XDES, np.zeros(2), "weight", u_min=[-2, -2], u_max=[2, 2])
    ctl = c.controller()
    assert c.controller_init(ctl, lam) == 0
    rc, u = c.controller_step(ctl, CRANE_X0, CRANE_XDES)
    assert rc == 0 and ctl.residual < 1e-24
    assert u[0] == 2.0 and abs(u[1]) < 2.0
    N, T, ts = P.setting("nodes"), P.setting("horizon"), P.sample_time
    got = np.hstack([np.array(ctl.node_x).reshape(N, 6), np.array(ctl.node_lam).reshape(N, 6)])
    for k, z in enumerate(_flow_nodes(sh, CRANE_X0, np.array(ctl.lam[:]), T, N, ts)):
        assert rel(got[k], z) < 1e-8, k
    # the held input is the mean over Ts of the clipped flow's u (Simpson on 16 pieces, the
    # flow chained piece by piece; a_cart at its bound throughout, a_rope smooth)
    z, us = np.concatenate([CRANE_X0, np.array(ctl.lam[:])]), []
    for j in range(17):
        us.append(np.array(sh.u_fun(z[:6], z[6:])).reshape(-1))
        if j < 16:
            z, _ = sh.flow(z[:6], z[6:], ts / 16)
    us = np.array(us)
    w = np.array([1.0] + [4.0 if j % 2 else 2.0 for j in range(1, 16)] + [1.0]) / 48.0
    mean = w @ us
    assert np.all(us[:, 0] == 2.0)
    assert np.max(np.abs(u - mean)) < 1e-7


BOX = "\nconstraints:\n  u_min: [-1.6]\n  u_max: [1.6]\n"


def test_runtime_parameters_with_the_box_converge_to_casadis_clipped_solution(tmp_path):
    """Every piece at once: runtime parameters, the box and multiple shooting (weight
    terminal, 4 nodes, |tau| <= 2.2 around u_ref = 1.83 at NEW): after set_parameters(NEW),
    newton_solve_theta (C) is CasADi's
    solution of the clipped TPBVP of the spec baked at NEW to 1e-8, from a start where the
    solution saturates at first."""
    text = newton_text(RUNTIME, shooting="multiple", nodes=4, terminal="weight") + BOX.replace("1.6", "2.2")
    P = program.build(load_spec_text(text, RUNTIME.name))
    c, py, _ = _modules(P, tmp_path)
    x0, r = np.array([-0.8, -0.5]), np.array([0.3, 0.0])
    ctl = c.controller()
    assert c.controller_init(ctl) == 0
    assert c.controller_set_parameters(ctl, [NEW[k] for k in py.PARAMETERS]) == 0
    rc, lam, res2 = c.call("newton_solve_theta", None, x0, r, ctl.u_ref[:], None, 60, ctl.theta[:])
    assert rc == 0 and res2 < 1e-22
    model = load_spec_text(_baked(text, NEW), RUNTIME.name)
    S = System.from_model(model).truncated(list(P.x_bar), model.taylor_order)
    sh = TrackingShooter(S, r, np.array(ctl.u_ref[:]), "weight", u_min=[-2.2], u_max=[2.2])
    want, res = sh.solve(x0, P.setting("horizon"), segments=12, lam_guess=lam)
    assert res < 1e-8
    assert rel(lam, want) < 1e-8
    assert np.array(sh.u_fun(x0, want)).reshape(-1)[0] == 2.2    # at the bound at t = 0
    z, _ = sh.flow(x0, want, P.setting("horizon"))
    assert abs(np.array(sh.u_fun(z[:2], z[2:])).reshape(-1)[0]) < 2.2   # and inside at T


@pytest.mark.parametrize("cc", ["gcc", "clang"])
@pytest.mark.parametrize("case", ["runtime", "box", "runtime-box"])
def test_self_test_passes_with_each_new_combination(case, cc, tmp_path):
    """The generated self-test (interp's golden vectors, C bit for bit up to its tolerance)
    of multiple shooting with runtime parameters, the box, and both, under -Wall -Wextra
    -Werror -pedantic, double and float; in double the controller steps are compared."""
    import shutil

    from gdnmpc_gen import compiler, emit
    from gdnmpc_gen.emit import cbuild
    if shutil.which(cc) is None:
        pytest.skip(f"{cc} not installed")
    path = PEND if case == "box" else RUNTIME
    keys = dict(shooting="multiple", nodes=4, **({"intervals": 12} if case == "box" else {"terminal": "weight"}))
    P = program.build(load_spec_text(newton_text(path, **keys) + (BOX if "box" in case else ""), path.name))
    assert P.setting("shooting") == "multiple" and bool(P.limits) == ("box" in case)
    out = tmp_path / P.name
    compiler.write_atomic(emit.render(P), out)
    assert "Not compared: multiple shooting" not in (out / "c" / f"test_{P.name}.c").read_text()
    for use_float in (False, True):
        text = cbuild.run_selftest(out / "c", P.name, cc=cc, use_float=use_float, workdir=tmp_path)
        assert "FAIL" not in text and "passed" in text.lower(), text
        if not use_float:
            assert "controller step 0 and after not compared" not in text


# ---------------------------------------------------------------------------------------
# (d) a lower jacobian_order with the box


@pytest.mark.parametrize("shooting", ["single", "multiple"])
def test_lower_jacobian_order_with_the_box_converges_to_the_same_solution(shooting, tmp_path):
    """jacobian_order 4 and 2 below series.order 8 with |tau| <= 1.6 (the pendulum, weight
    terminal): the inexact Jacobian's Newton iterates (the full-order series restarted at
    the switches, the lower-order tangent beside it) converge to the exact Jacobian's lam0
    to 1e-12 and to CasADi's clipped TPBVP to 1e-8, from a start where u starts at the
    bound; the lower tangent kernels are at their order."""
    x0, r = np.array([-0.5, 0.0]), np.array([0.3, 0.0])
    lams = {}
    for jo in (0, 4, 2):
        keys = dict(shooting=shooting, intervals=12, terminal="weight", jacobian_order=jo,
                    **({"nodes": 4} if shooting == "multiple" else {}))
        model = load_spec_text(newton_text(PEND, **keys) + BOX, PEND.name)
        P = program.build(model)
        assert P.kernel("newton_tangent").order == (jo or 8)
        c, py, _ = _modules(P, tmp_path / str(jo))
        ur = np.array(py.Controller().u_ref)
        rc, lams[jo], res2 = c.newton_solve(x0, r, ur, None, 80)
        assert rc == 0 and res2 < 1e-24, (jo, res2)
    S = System.from_model(model).truncated(list(P.x_bar), model.taylor_order)
    sh = TrackingShooter(S, r, ur, "weight", u_min=[-1.6], u_max=[1.6])
    want, res = sh.solve(x0, P.setting("horizon"), segments=12, lam_guess=lams[0])
    assert res < 1e-9
    assert np.array(sh.u_fun(x0, want)).reshape(-1)[0] == 1.6
    for jo in (0, 4, 2):
        assert rel(lams[jo], want) < 1e-8, jo
        assert rel(lams[jo], lams[0]) < 1e-12, jo


@pytest.mark.parametrize("variant", ["-O0 double", "-O2 float"])
def test_step_stack_bound_holds_with_the_box(variant, tmp_path):
    """<NAME>_STEP_STACK_BYTES holds for multiple shooting with the box (the switched map's
    full tangent series in box_segment_tangent's frame): above gcc's measured stack of
    controller_step along its call graph, as tests/test_newton_multiple.py measures
    without the box."""
    from test_embedded import HOST_FLAGS
    from test_newton_multiple import _measured_stack

    from gdnmpc_gen.emit import c as emit_c
    P = program.build(load_spec_text(newton_text(PEND, shooting="multiple", intervals=12, nodes=4) + BOX,
                                     PEND.name))
    opt, prec = variant.split()
    flags = [*HOST_FLAGS, opt] + ([f"-D{P.name.upper()}_USE_FLOAT"] if prec == "float" else [])
    stack, path, bound, _ = _measured_stack(P, flags, tmp_path)
    terms = emit_c.step_stack(P)
    real = 4 if prec == "float" else 8
    assert bound == terms["reals"] * real + terms["frames"] * terms["words"] * 8
    assert stack <= bound, (stack, bound, path)
    assert f"{P.name}_box_segment_tangent" in path or opt == "-O2"
