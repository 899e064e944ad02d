"""algorithm newton by multiple shooting (controller.shooting: multiple, docs/newton.md): the
IR's matrix statements against numpy in interp, C and Python; the structured (Riccati-type)
Newton step against a dense numpy Newton step on the same stacked system; the converged nodes
against CasADi's solution of the same TPBVP; the no-NaN paths; the automatic choice; and
AutoGenU's hexacopter climbing 0.5 m on the exact plant (cvodes)."""

from __future__ import annotations

import ctypes
import dataclasses
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

import untimed
from gdnmpc_gen import algorithms, compiler, emit, interp, ir, program
from gdnmpc_gen.emit import cbuild
from gdnmpc_gen.errors import SpecError
from gdnmpc_gen.ir import Arg, Copy, Damp, GetRow, MatMul, Procedure, PutRow, Return, Solve, Transpose, Var
from gdnmpc_gen.spec import load_spec_text
from gdnmpc_gen.validate.reference import System, TrackingShooter, plant_integrator

from test_newton import CARTPOLE, HEXA, PEND, QUAD, newton_text, rel, u_ref_of

ROOT = Path(__file__).resolve().parents[1]


def build(path: Path, **keys):
    model = load_spec_text(newton_text(path, **keys), path.name)
    return model, program.build(model)


def _modules(P, tmp_path):
    out = tmp_path / P.name
    compiler.write_atomic(emit.render(P), out)
    lib = cbuild.build_shared(out / "c", P.name, workdir=tmp_path / "lib")
    spec = importlib.util.spec_from_file_location(P.name + "_ms_test", out / "python" / f"{P.name}.py")
    py = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(py)
    return cbuild.CModule(lib, out / "c", P.name), py, lib


# ---------------------------------------------------------------------------------------
# The IR's matrix statements (MatMul, Transpose, GetRow/PutRow, Solve with r right-hand
# sides, Damp) against numpy, in interp, C and Python


def _matrix_procedure() -> Procedure:
    """Every new statement once (both transposes, add and sign, r right-hand sides, rows
    either way), each into its own output."""
    v = lambda name, shape: Var(name, shape)  # noqa: E731
    body = (
        MatMul("p1", "A", "B", 3, trans_b=True, add="C", sign=-1.0),      # C - A B^T (3 x 3)
        MatMul("p2", "A", "D", 3, trans_a=True),                         # A^T D (3 x 2)
        MatMul("p3", "A", "w", 3, add="w", sign=0.5),                    # w + 0.5 A w
        Transpose("p4", "D", 3),                                         # D^T (2 x 3)
        Solve("p5", "A", "D", "st"),                                     # A^-1 D (2 right-hand sides)
        GetRow("p6", "N", "k"),                                          # row k of N (4 x 3)
        GetRow("p7", "N", "k", reverse=True),                            # row 3 - k
        Copy("p8", "N"),
        PutRow("p8", "w", "k", reverse=True),                            # N with row 3 - k = w
        Copy("p9", "C"),
        Damp("p9", 0.25),                                                # C + 0.25 tr(C) I
        Return(0),
    )
    outs = (("p1", 9), ("p2", 6), ("p3", 3), ("p4", 6), ("p5", 6), ("p6", 3), ("p7", 3), ("p8", (4, 3)), ("p9", 9))
    return Procedure(
        "matrix_ops", "test", (Arg(v("A", (9,))), Arg(v("B", (9,))), Arg(v("C", (9,))), Arg(v("D", (6,))),
                               Arg(v("w", (3,))), Arg(v("N", (4, 3))), Arg(Var("k", (), "int")))
        + tuple(Arg(v(n, s if isinstance(s, tuple) else (s,)), "out") for n, s in outs),
        (Var("st", (), "int"),), body)


def test_matrix_statements_match_numpy_in_interp_c_and_python(tmp_path):
    model, P = build(PEND)
    proc = _matrix_procedure()
    P = dataclasses.replace(P, procedures=P.procedures + (proc,))
    ir.verify_procedure(P, proc)
    rng = np.random.default_rng(5)
    A = rng.uniform(-1, 1, (3, 3)) + 3 * np.eye(3)
    B, C, D = rng.uniform(-1, 1, (3, 3)), rng.uniform(-1, 1, (3, 3)), rng.uniform(-1, 1, (3, 2))
    w, N, k = rng.uniform(-1, 1, 3), rng.uniform(-1, 1, (4, 3)), 1
    N8 = N.copy()
    N8[3 - k] = w
    want = dict(p1=C - A @ B.T, p2=A.T @ D, p3=w + 0.5 * A @ w, p4=D.T, p5=np.linalg.solve(A, D), p6=N[k],
                p7=N[3 - k], p8=N8, p9=C + 0.25 * np.trace(C) * np.eye(3))
    ins = dict(A=A.reshape(-1), B=B.reshape(-1), C=C.reshape(-1), D=D.reshape(-1), w=w, N=N.reshape(-1), k=k)
    code, out = interp.run_procedure(P, proc, **ins)
    assert code == 0
    for name, ref in want.items():
        assert np.max(np.abs(out[name] - ref.reshape(-1))) < 1e-14, name
    c, py, lib = _modules(P, tmp_path)
    status, *got = getattr(py, "_matrix_ops")(*{**ins, "N": N}.values())  # Python: (rows, cols) blocks
    assert status == 0
    for (name, ref), g in zip(want.items(), got):
        assert np.max(np.abs(np.asarray(g).reshape(-1) - ref.reshape(-1))) < 1e-14, ("python", name)
    dbl = ctypes.POINTER(ctypes.c_double)
    arrs = [np.ascontiguousarray(ins[n], dtype=np.float64) for n in "ABCDwN"]
    outs = [np.zeros(ref.size) for ref in want.values()]
    fn = getattr(lib, f"{P.name}_matrix_ops")
    fn.restype = ctypes.c_int
    rc = fn(*[a.ctypes.data_as(dbl) for a in arrs], ctypes.c_int(k), *[o.ctypes.data_as(dbl) for o in outs])
    assert rc == 0
    for (name, ref), g in zip(want.items(), outs):
        assert np.max(np.abs(g - ref.reshape(-1))) < 1e-14, ("C", name)


# ---------------------------------------------------------------------------------------
# The structured step against the dense Newton step on the same stacked system


def _sweep_procedure(P) -> Procedure:
    """The sweep of algorithms.ms_sweep alone: nodes in (the reference at the sub-interval
    nodes), the Newton step and the merit out."""
    body = (ir.Assign("hsub", ir.Setting("sub_interval")),) + algorithms.ms_sweep(P, "X", "L", "x_ref", "u_ref") + (
        Copy("oX", "dX"), Copy("oL", "dL"), ir.Assign("merit", "r2"), Return(0))
    nodes = P.setting("nodes")
    args = (Arg(Var("X", (nodes, "NX"))), Arg(Var("L", (nodes, "NX"))),
            Arg(Var("x_ref", (P.setting("intervals") + 1, "NX"))),
            Arg(Var("u_ref", ("NU",))), Arg(Var("oX", (nodes, "NX")), "out"), Arg(Var("oL", (nodes, "NX")), "out"),
            Arg(Var("merit", ()), "out"))
    names = {a.var.name for a in args}
    local = algorithms._only_used(tuple(v for v in algorithms.ms_locals(P) if v.name not in names), body)
    return Procedure("ms_sweep_test", "test", args, local + (Var("hsub", ()),), body)


def _segment_map(P, z, r, ur):
    """phi_k(z) and Phi_k = d phi_k / d z (2n x 2n) over one node segment, from the series and
    tangent kernels (2n seed directions), restarted at every sub-interval."""
    n = P.nx
    h, S = P.setting("sub_interval"), P.setting("segment_intervals")
    xs, ls = z[:n].copy(), z[n:].copy()
    seeds = np.eye(2 * n)
    sx, sl = seeds[:, :n].reshape(-1).copy(), seeds[:, n:].reshape(-1).copy()  # direction-major
    prim, tang = P.kernel("newton_series"), P.kernel("newton_tangent")
    assert tang.at == h   # the blocks at the sub-interval's end (ir.at_point, tests/test_tangent_loop.py)
    half = n * n
    for _ in range(S):
        base = interp.run_series(prim, xs, ls, r, ur)
        ends = []
        for part in (slice(0, half), slice(half, 2 * half)):
            t = interp.run_series(tang, x0=xs, lam0=ls, dx0=sx[part], dlam0=sl[part], r=r, uref=ur)
            ends.append((np.asarray(t["da"]), np.asarray(t["db"])))
        sx = np.concatenate([ends[0][0], ends[1][0]])
        sl = np.concatenate([ends[0][1], ends[1][1]])
        xs, ls = interp.evaluate_series(base["a"], h), interp.evaluate_series(base["b"], h)
    Phi = np.hstack([sx.reshape(2 * n, n), sl.reshape(2 * n, n)]).T  # [d x; d lam] by direction
    return np.concatenate([xs, ls]), Phi


def dense_step(P, X, L, r, ur, Qf, hard):
    """-J^-1 F for the stacked unknowns (lam_0, x_1, lam_1, ..., x_{N-1}, lam_{N-1}) and
    residuals (d_0, ..., d_{N-2}, terminal), by numpy's dense solve."""
    n, N = P.nx, P.setting("nodes")
    size = n * (2 * N - 1)
    J, F = np.zeros((size, size)), np.zeros(size)
    col = lambda k: slice(0, n) if k == 0 else slice(n + 2 * n * (k - 1), n + 2 * n * k)  # noqa: E731
    for k in range(N):
        zend, Phi = _segment_map(P, np.concatenate([X[k], L[k]]), r, ur)
        rows = slice(2 * n * k, 2 * n * (k + 1)) if k < N - 1 else slice(size - n, size)
        block = Phi[:, n:] if k == 0 else Phi
        if k < N - 1:
            F[rows] = zend - np.concatenate([X[k + 1], L[k + 1]])
            J[rows, col(k)] = block
            J[rows, col(k + 1)] = -np.eye(2 * n)
        else:
            E = np.hstack([np.eye(n), np.zeros((n, n))]) if hard else np.hstack([-Qf, np.eye(n)])
            F[rows] = zend[:n] - r if hard else zend[n:] - Qf @ (zend[:n] - r)
            J[rows, col(k)] = E @ block
    w = np.linalg.solve(J, -F)
    dX, dL = np.zeros((N, n)), np.zeros((N, n))
    dL[0] = w[:n]
    for k in range(1, N):
        dX[k], dL[k] = w[col(k)][:n], w[col(k)][n:]
    return dX, dL, float(F @ F)


@pytest.mark.parametrize("path,keys", [
    (PEND, {"terminal": "weight"}), (PEND, {"terminal": "hard"}), (CARTPOLE, {"terminal": "hard"}),
], ids=["pendulum-weight", "pendulum-hard", "cartpole-hard"])
def test_structured_step_equals_the_dense_newton_step(path, keys):
    """From perturbed nodes (defects at every node), the sweep's step is numpy's dense
    solve of the same stacked Newton system, to 1e-10 relative."""
    extra = {"intervals": 12, "nodes": 4} if path == PEND else {"intervals": 36, "nodes": 6}
    model, P = build(path, shooting="multiple", **keys, **extra)
    n, N = P.nx, P.setting("nodes")
    rng = np.random.default_rng(2)
    xb = np.array(P.x_bar)
    x0, r = xb + 0.1 * rng.uniform(-1, 1, n), xb + 0.1 * rng.uniform(-1, 1, n)
    ur = u_ref_of(model)
    X = x0 + 0.05 * rng.uniform(-1, 1, (N, n))
    X[0] = x0
    L = 0.5 * rng.uniform(-1, 1, (N, n))
    proc = _sweep_procedure(P)
    P2 = dataclasses.replace(P, procedures=P.procedures + (proc,))
    ir.verify_procedure(P2, proc)
    code, out = interp.run_procedure(P2, proc, X=X.reshape(-1), L=L.reshape(-1),
                                     x_ref=np.tile(r, P.setting("intervals") + 1), u_ref=ur)
    assert code == 0
    Qf = np.array(System.from_model(model).Q_f, dtype=float)
    dX, dL, merit = dense_step(P, X, L, r, ur, Qf, P.setting("terminal") == "hard")
    assert rel(out["merit"], merit) < 1e-12
    got = np.concatenate([out["oX"].reshape(N, n)[1:].reshape(-1), out["oL"]])
    want = np.concatenate([dX[1:].reshape(-1), dL.reshape(-1)])
    assert rel(got, want) < 1e-10
    assert np.all(out["oX"][:n] == 0.0)  # x_0 is the measurement


# ---------------------------------------------------------------------------------------
# Converged nodes against CasADi, failures


@pytest.mark.parametrize("path,keys", [
    (PEND, {"terminal": "weight", "intervals": 12, "nodes": 4}),
    (PEND, {"terminal": "hard", "intervals": 12, "nodes": 3}),
    (PEND, {"terminal": "weight", "intervals": 12, "nodes": 4, "jacobian_order": 4}),
    (PEND, {"terminal": "weight", "intervals": 12, "nodes": 4, "jacobian_order": 2}),
    (CARTPOLE, {"terminal": "hard", "nodes": 6}),
], ids=["pendulum-weight", "pendulum-hard", "pendulum-weight-jacobian-4", "pendulum-weight-jacobian-2",
        "cartpole-hard"])
def test_converged_nodes_match_casadi_shooting(path, keys, tmp_path):
    """newton_solve (C) converges; its lam0 is CasADi's shooting solution of the same TPBVP
    on the truncated model to 1e-8 relative; after one controller step from x0 the nodes the
    controller keeps (the solution shifted by Ts) are cvodes' flow from (x0, lam0) at
    t_k + Ts. The Jacobian's order: the exact one (8), and the inexact 4 (what the plan's
    line names on the pendulum at K = 12) and 2: it changes the iterates, not the solution."""
    model, P = build(path, shooting="multiple", **keys)
    if "jacobian_order" in keys:
        assert P.kernel("newton_tangent").order == keys["jacobian_order"]
    c, py, _ = _modules(P, tmp_path)
    n, N = P.nx, P.setting("nodes")
    rng = np.random.default_rng(11)
    xb = np.array(P.x_bar)
    x0, r = xb + 0.05 * rng.uniform(-1, 1, n), xb + 0.05 * rng.uniform(-1, 1, n)
    ur = u_ref_of(model)
    # from zeros the cart-pole (lam0 ~ 5e3) converges linearly first, as single shooting does
    its = 300 if path == CARTPOLE else 60
    rc, lam, res2 = c.newton_solve(x0, r, ur, None, its)
    assert rc == 0 and res2 < 1e-22
    if path != CARTPOLE:
        rc, lam_py, _ = py._newton_solve(x0, r, ur, None, its)
        assert rc == 0 and rel(lam_py, lam) < 1e-9
    S = System.from_model(model).truncated(list(P.x_bar), model.taylor_order)
    sh = TrackingShooter(S, r, ur, P.setting("terminal"))
    T = P.setting("horizon")
    want, res = sh.solve(x0, T, segments=12, lam_guess=0.9 * lam if path == CARTPOLE else None)
    assert res < 1e-9
    assert rel(lam, want) < 1e-8
    ctl = c.controller()
    assert c.controller_init(ctl) == 0
    if path == CARTPOLE:
        assert c.controller_init(ctl, lam) == 0  # the cold start's 30 iterations from zeros are too few
    rc, _ = c.controller_step(ctl, x0, r)
    assert rc == 0 and ctl.residual < 1e-22
    got_x = np.array(ctl.node_x).reshape(N, n)
    got_l = np.array(ctl.node_lam).reshape(N, n)
    ts = P.sample_time
    for k in range(N):
        t = k * T / N + ts
        zt, _ = sh.flow(x0, want, t)
        assert rel(np.concatenate([got_x[k], got_l[k]]), zt) < 1e-8, k


def test_failures_change_nothing_and_match_the_interpreter(tmp_path):
    """C, Python and interp agree step by step; a bad input is -1, an overflowing start -2
    (or -3), and the controller is left byte for byte as it was."""
    model, P = build(PEND, shooting="multiple", intervals=12, nodes=4)
    c, py, _ = _modules(P, tmp_path)
    ref, ctl, pc = interp.Controller(P), c.controller(), py.Controller()
    assert c.controller_init(ctl) == 0
    x, r = np.array([0.05, -0.1]), np.array([0.3, 0.0])
    for _ in range(8):
        code, u = ref.step(x, r)
        rc, uc = c.controller_step(ctl, x, r)
        up = pc.step(x, r)
        assert code == 0 and rc == 0
        assert rel(uc, u) < 1e-10 and rel(up, u) < 1e-10
        assert rel(np.array(ctl.node_lam), ref.node_lam) < 1e-9
        x = x + 0.01 * np.array([x[1], -19.62 * x[0] + 4 * u[0]])
    # the state: every byte before the workspace (the last fields, scratch of one step)
    end = type(ctl).work_X.offset
    assert [f.var.name for f in P.state][-len(algorithms.WORK):] == ["work_" + n for n in algorithms.WORK]
    assert end + 8 * sum(P.size(f.var) for f in P.state if f.var.name.startswith("work_")) == len(bytes(ctl))
    saved = bytes(ctl)[:end]
    assert c.controller_step(ctl, [np.nan, 0.0], r)[0] == -1
    assert c.controller_step(ctl, [1e300, 1e300], r)[0] in (-2, -3)
    assert c.controller_step(ctl, [0.0, 0.0], [1e300, -1e300])[0] in (-2, -3)
    assert bytes(ctl)[:end] == saved
    lam = pc.node_lam.copy()
    with pytest.raises(ValueError):
        pc.step([1e300, 1e300], r)
    assert np.array_equal(pc.node_lam, lam)
    state = {k: np.copy(v) for k, v in ref.state.items() if not k.startswith("work_")}
    assert ref.step([1e300, 1e300], r)[0] in (-2, -3)
    assert all(np.array_equal(state[k], ref.state[k]) for k in state)


# ---------------------------------------------------------------------------------------
# The automatic choice, the nodes key


def test_auto_shooting_picks_multiple_only_for_the_hexacopter():
    """rho T = 36 for the hexacopter at 1 s (multiple, 10 nodes of 2 of its 20 sub-intervals:
    36 / ln(100) = 7.9 nodes at least, 10 the next divisor of 20); <= 2.4 for the pendulum,
    the cart-pole and the quaternion (single, unchanged)."""
    _, P = build(HEXA)
    assert P.setting("shooting") == "multiple"
    assert (P.setting("nodes"), P.setting("segment_intervals")) == (10, 2)
    for path, keys in ((PEND, {}), (CARTPOLE, {}), (QUAD, {"horizon": 0.005})):
        _, P = build(path, **keys)
        assert P.setting("shooting") == "single"
    with pytest.raises(SpecError, match="controller.nodes"):
        build(PEND, shooting="multiple", intervals=12, nodes=5)
    # multiple shooting takes the box and runtime parameters (tests/test_multiple_parity.py)
    _, P = build(ROOT / "tests" / "specs" / "quadrotor_newton_limited.yaml", shooting="multiple")
    assert P.setting("shooting") == "multiple" and P.limits


# ---------------------------------------------------------------------------------------
# AutoGenU's hexacopter: the climb


def _c_only(P, tmp_path, monkeypatch, opt="-O0"):
    """The C source and header alone (no self-test, so no golden vectors: the interpreter
    needs minutes for the hexacopter's), built at `opt` (gcc -O2 takes minutes on its
    1.4 MB source, -O0 seconds)."""
    from gdnmpc_gen import selftest
    from gdnmpc_gen.algorithms import DESCRIPTIONS
    from gdnmpc_gen.emit import c as c_emit
    monkeypatch.setattr(selftest, "golden", lambda program, samples=3: dict.fromkeys(
        ("tol", "contraction_max", "max_float_factor", "precision")))
    env = emit.environment()
    ctx = dict(c_emit.context(P), descriptions=DESCRIPTIONS["newton"])
    files = {path.format(name=P.name): emit.render_template(env, tpl, ctx).encode()
             for tpl, path in c_emit.TARGET.files[:2]}
    out = tmp_path / P.name
    compiler.write_atomic(files, out)
    lib = cbuild.build_shared(out / "c", P.name, workdir=tmp_path / "lib", opt=opt)
    return cbuild.CModule(lib, out / "c", P.name)


def test_hexacopter_climbs_half_a_metre_to_hover_in_c(tmp_path, monkeypatch):
    """AutoGenU's hexacopter, 4.5 m -> 5 m hover, T = 1 s, Ts = 10 ms, its weights, Q_f = Q,
    multiple shooting (10 nodes), generated C on the exact plant (cvodes): no failed step,
    max |x - r|_inf over all 12 states <= 1e-3 over the last 20 % of 3 s (measured 8.8e-4;
    position alone 4.2e-4), every per-sample merit after one step below 1e-26."""
    model, P = build(HEXA)
    c = _c_only(P, tmp_path, monkeypatch)
    plant = plant_integrator(System.from_model(model), P.sample_time)
    ctl = c.controller()
    assert c.controller_init(ctl) == 0
    x, r = np.array([0, 0, 4.5] + [0] * 9, float), np.array([0, 0, 5.0] + [0] * 9, float)
    errs, pos, res, failed = [], [], [], 0
    for _ in range(300):
        rc, u = c.controller_step(ctl, x, r)
        failed += rc != 0
        res.append(ctl.residual)
        x = plant(x, u)
        errs.append(np.abs(x - r).max())
        pos.append(np.abs(x[:3] - r[:3]).max())
    assert failed == 0
    assert max(errs[240:]) <= 1e-3 and max(pos[240:]) <= 5e-4
    assert max(res) < 1e-26


def test_hexacopter_multiple_shooting_converges_in_one_step():
    """The climb TPBVP (4.5 m -> 5 m hover, T = 1 s, weight terminal Q_f = Q) from zeros:
    multiple shooting reaches merit < 1e-27 in one structured step (interp), where single
    shooting stalled at |res|^2 2.4e-7 (docs/newton.md)."""
    model, P = build(HEXA)
    x0 = np.array([0, 0, 4.5] + [0] * 9, float)
    r = np.array([0, 0, 5.0] + [0] * 9, float)
    code, out = interp.run_procedure(P, "newton_solve", x0=x0, x_ref=r, u_ref=u_ref_of(model),
                                     lam_start=None, iterations=1)
    assert code == 0 and out["residual"] < 1e-27


def test_validate_checks_the_multiple_shooting_solve_against_casadi(tmp_path, capsys):
    """`gdnmpc-gen validate` on the pendulum with shooting: multiple (4 nodes): the
    newton_tpbvp row compares the generated solve's lam0 with CasADi's shooting solution of
    the same TPBVP (to 1e-8) and says which shooting it checked."""
    import json

    from gdnmpc_gen.validate import command
    spec = tmp_path / "pendulum_newton.yaml"
    spec.write_text(newton_text(PEND, shooting="multiple", nodes=4))
    rc = command(spec, as_json=True, progress=False, budget=untimed.BUDGET)
    doc = json.loads(capsys.readouterr().out)
    by = {c["name"]: c for c in doc["checks"]}
    row = by["newton_tpbvp"]
    assert row["passed"] and row["figure"] < 1e-8, row
    assert row["figures"]["shooting"] == "multiple" and row["figures"]["nodes"] == 4
    assert row["figures"]["closed_loop_failed_steps"] == 0
    assert rc == 0, [c for c in doc["checks"] if not c["passed"]]


def _measured_stack(P, flags, tmp_path):
    """(gcc's stack of controller_step along its call graph, the path, the header's bound as
    that compiler evaluates it, the C directory), as tests/test_embedded.py measures."""
    import subprocess

    from test_embedded import embedded
    out = tmp_path / P.name
    compiler.write_atomic(emit.render(P), out)
    c_dir, name = out / "c", P.name
    subprocess.run(["gcc", *flags, "-fno-tree-loop-distribute-patterns", "-fstack-usage",
                    "-fcallgraph-info=su", "-c", str(c_dir / f"{name}.c")], cwd=tmp_path, check=True,
                   capture_output=True)
    stack, path = embedded.measure_step_stack(tmp_path / f"{name}.ci", name)
    return stack, path, embedded.stack_bound(c_dir, name, tmp_path, cc="gcc", nm="nm", flags=flags), c_dir


@pytest.mark.parametrize("variant", ["-O0 double", "-O2 float"])
def test_step_stack_bound_holds_for_multiple_shooting(variant, tmp_path):
    """<NAME>_STEP_STACK_BYTES (the kernels' rows, the Solve working copies, the O(NX)
    vectors; the node blocks are the workspace) is above gcc's measured stack of
    controller_step along its call graph (as tests/test_embedded.py measures every spec)."""
    from test_embedded import HOST_FLAGS

    from gdnmpc_gen.emit import c as emit_c
    model, P = build(PEND, shooting="multiple", intervals=12, nodes=4)
    opt, prec = variant.split()
    flags = [*HOST_FLAGS, opt] + ([f"-D{P.name.upper()}_USE_FLOAT"] if prec == "float" else [])
    stack, path, bound, _ = _measured_stack(P, flags, tmp_path)
    terms = emit_c.step_stack(P)
    real = 4 if prec == "float" else 8
    assert bound == terms["reals"] * real + terms["frames"] * terms["words"] * 8
    assert stack <= bound, (stack, bound, path)
    if opt == "-O0":  # the tangent kernel's storage rows alone, on the deepest path
        assert stack >= P.kernel("newton_tangent").rows * (P.series_order + 1) * real


@pytest.mark.parametrize("opt", ["-O0", "-O2"])
def test_hexacopter_step_stack_is_bounded_by_32_kib(opt, tmp_path):
    """AutoGenU's hexacopter (tests/specs, 10 nodes of 2 sub-intervals, NX 12, M 6): gcc's
    stack of controller_step along its call graph (x86-64, double) is below
    <NAME>_STEP_STACK_BYTES, which is at most 32 KiB (issue 17); the per-node blocks and the
    sweep's (NX, NX) blocks are the controller's workspace, <NAME>_WORKSPACE_BYTES, counted by
    hand: X, L, BX, BL, TX, TL, dX, dL and rv, fw (N, NX), RM, FM (N, NX^2), ten (NX, NX),
    what the chord step keeps (jacobian_reuse): WM, BM (N, NX^2) and the flag jok, and XR,
    the simple form's reference at the K + 1 = 21 sub-interval nodes (K + 1, NX)."""
    from test_embedded import HOST_FLAGS, embedded

    from gdnmpc_gen.emit import c as emit_c
    P = compiler.build_program(ROOT / "tests" / "specs" / "hexacopter_newton.yaml")
    assert (P.nx, P.setting("nodes"), P.series_order) == (12, 10, 6)
    name, flags = P.name, [*HOST_FLAGS, opt]
    stack, path, bound, c_dir = _measured_stack(P, flags, tmp_path)
    terms = emit_c.step_stack(P)
    assert bound == terms["reals"] * 8 + terms["frames"] * terms["words"] * 8
    assert stack <= bound <= 32 * 1024, (stack, bound, path)
    # the tangent kernel's storage rows alone (127 of M+1) are on the deepest path
    # (gcc -O2 may clone a callee with a constant argument, hsub: ms_iterate.constprop.0)
    assert [p.split(".")[0] for p in path[:4]] == [f"{name}_{f}" for f in ("controller_step", "ms_iterate", "ms_sweep",
                                                                           "newton_tangent")]
    assert stack > P.kernel("newton_tangent").rows * 7 * 8
    work = embedded.probe_size(c_dir, name, f"{name.upper()}_WORKSPACE_BYTES", tmp_path, cc="gcc", nm="nm",
                               flags=flags)
    n, N = 12, 10
    assert work == (10 * N * n + 2 * N * n * n + 10 * n * n + 2 * N * n * n + 1 + 21 * n) * 8 == 8653 * 8
    assert embedded.probe_size(c_dir, name, f"sizeof({name}_controller_t)", tmp_path, cc="gcc", nm="nm",
                               flags=flags) > work


@pytest.mark.parametrize("cc", ["gcc", "clang"])
def test_self_test_passes_in_double_and_float(cc, tmp_path):
    """The generated self-test (golden vectors from interp, its tolerance scaled by the
    stacked system's condition number) under -Wall -Wextra -Werror -pedantic."""
    import shutil
    if shutil.which(cc) is None:
        pytest.skip(f"{cc} not installed")
    _, P = build(PEND, shooting="multiple", intervals=12, nodes=4)
    out = tmp_path / P.name
    compiler.write_atomic(emit.render(P), out)
    for use_float in (False, True):
        text = cbuild.run_selftest(out / "c", P.name, cc=cc, use_float=use_float, workdir=tmp_path)
        assert "FAIL" not in text and "passed" in text.lower(), text


def test_quaternion_hard_terminal_converges_in_the_reachable_range():
    """The unit quaternion's singular map (lam along q moves nothing), hard terminal, 2 nodes:
    the full structured steps raise the merit before they converge (0.158, 2.3e4, 13, ...);
    the watchdog accepts them, so multiple shooting converges where a monotone line search
    stalled at 0.154. lam0 equals single shooting's in the reachable range (the
    null direction at x0 = (1, 0, 0, 0) is e_0)."""
    x0, r = np.array([1.0, 0, 0, 0]), np.array([np.cos(0.4), np.sin(0.4), 0, 0])
    lams = []
    for shooting, extra in (("single", {}), ("multiple", {"nodes": 2})):
        model, P = build(QUAD, horizon=0.02, terminal="hard", intervals=4, shooting=shooting, **extra)
        code, out = interp.run_procedure(P, "newton_solve", x0=x0, x_ref=r, u_ref=u_ref_of(model),
                                         lam_start=None, iterations=20)
        assert code == 0 and out["residual"] < 1e-24, (shooting, out["residual"])
        lams.append(out["lam"])
    assert rel(lams[1][1:], lams[0][1:]) < 1e-8
