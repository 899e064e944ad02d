"""interp's procedures (the controller algorithms as IR) against closed forms.

interp is the reference the C and Python controllers are tested against
(tests/test_emit_c.py, test_emit_python.py), so here it is checked against references
that share nothing with the IR: matrix formulas for the linear fixture, the hand-derived
formulas of the damped fixture (tests/ir_fixtures.py docstring), numpy.linalg.solve.
"""

from __future__ import annotations

import ctypes
import dataclasses
import math

import numpy as np
import pytest

from gdnmpc_gen import compiler, emit, interp, ir
from gdnmpc_gen.emit import cbuild
from ir_fixtures import PROGRAMS, assert_close, linear_matrices, load_module


def _linear():
    A, B, q, r, qf = linear_matrices()
    Rinv = np.diag(1.0 / r)
    M = B @ Rinv @ B.T
    H = np.block([[A, -M], [-np.diag(q), -A.T]])
    return A, B, q, r, qf, Rinv, M, H


def _series_coefs(H, z0, order):
    """z_k = H^k z0 / k!: the Taylor coefficients of z' = H z."""
    out, zk = [], np.array(z0, dtype=float)
    for k in range(order + 1):
        out.append(zk / math.factorial(k))
        zk = H @ zk
    return np.array(out)


def _sequence(nx, n=40, seed=11):
    rng = np.random.default_rng(seed)
    return rng.uniform(-0.5, 0.5, (n, nx)), rng.uniform(-0.5, 0.5, (n, nx)), rng.uniform(-0.3, 0.3, nx)


def test_simplified_step_is_integral_action_in_closed_form():
    """Algorithm 3 on a linear plant: lam_k = lam_{k-1} + mu M Q_f (x_k - r_k), u_k = -R^-1 B^T lam_k."""
    P = PROGRAMS["linear3_simple"]()
    _, B, _, _, qf, Rinv, M, _ = _linear()
    xs, rs, lam0 = _sequence(3)
    ctl = interp.Controller(P, lam0)
    lam = lam0.copy()
    for x, r in zip(xs, rs):
        lam = lam + P.step_size * M @ np.diag(qf) @ (x - r)
        code, u = ctl.step(x, r)
        assert code == 0
        assert_close(ctl.lam, lam, 1e-13, "lam")
        assert_close(u, -Rinv @ B.T @ lam, 1e-13, "u")
        assert_close(ctl.input_at(0.7 * P.sample_time)[1], u, 0.0, "held input")


def test_series_step_holds_the_mean_of_the_closed_form_input():
    """Algorithm 2: u(t) = -R^-1 B^T lam(t) with (x, lam) from the matrix exponential series;
    the held input is sum_k c_k Ts^k / (k+1), input_at(t) = sum_k c_k t^k."""
    P = PROGRAMS["linear3"]()
    _, B, _, _, qf, Rinv, M, H = _linear()
    xs, rs, lam0 = _sequence(3)
    ctl = interp.Controller(P, lam0)
    lam, Ts = lam0.copy(), P.sample_time
    for x, r in zip(xs, rs):
        lam = lam + P.step_size * M @ np.diag(qf) @ (x - r)
        z = _series_coefs(H, np.r_[x, lam], P.series_order)
        c = (-Rinv @ B.T @ z[:, 3:].T).T
        code, u = ctl.step(x, r)
        assert code == 0
        assert_close(u, sum(c[k] * Ts ** k / (k + 1) for k in range(len(c))), 1e-13, "zoh mean")
        t = 0.4 * Ts
        assert_close(ctl.input_at(t)[1], sum(c[k] * t ** k for k in range(len(c))), 1e-13, "u(t)")


def test_step_evaluates_M_at_the_previous_measurement():
    """Damped fixture by hand: d = (0, g(x_o)^2 (x1 - r1)), g = 1 + 0.2 x_o0, u = -0.5 g(x) lam1;
    x_o is the previous measurement (the current one first)."""
    P = PROGRAMS["damped"]()
    xs, rs, lam0 = _sequence(2, n=10)
    ctl = interp.Controller(P, lam0)
    lam, prev = lam0.copy(), None
    for x, r in zip(xs, rs):
        xo = x if prev is None else prev
        g_o = 1.0 + 0.2 * xo[0]
        lam = lam + P.step_size * np.array([0.0, g_o ** 2 * (x[1] - r[1])])
        code, u = ctl.step(x, r)
        assert code == 0
        assert_close(ctl.lam, lam, 1e-13, "lam")
        assert_close(u, [-0.5 * (1.0 + 0.2 * x[0]) * lam[1]], 1e-13, "u")
        prev = x


def test_failed_steps_leave_the_state_unchanged():
    P = PROGRAMS["damped_series"]()
    ctl = interp.Controller(P)
    assert ctl.input_at(0.0)[0] == -1  # nothing to hold before the first step
    assert ctl.step([0.1, 0.2], [0.0, 0.0])[0] == 0
    saved = {k: np.array(v, copy=True) for k, v in ctl.state.items()}
    assert ctl.step([np.nan, 0.0], [0.0, 0.0])[0] == -1
    assert ctl.step([0.0, 0.0], [np.inf, 0.0])[0] == -1
    ctl.state["step_size"] = float("nan")
    saved["step_size"] = np.array(float("nan"))
    assert ctl.step([0.1, 0.2], [0.0, 0.0])[0] == -2
    for k, v in saved.items():
        np.testing.assert_array_equal(ctl.state[k], v)
    with pytest.raises(ValueError):
        interp.Controller(P, [np.nan, 0.0])


def test_offline_init_is_the_matrix_iteration():
    """Algorithm 1 on the linear fixture: phi(lam) = E_x x0 + E_l lam with E from the
    truncated exponential series, so lam_{j+1} = lam_j + mu W (phi(lam_j) - target),
    W = M Q_f, stopping at |W (phi - target)| < tol."""
    P = PROGRAMS["linear3"]()
    *_, qf, _, M, H = _linear()
    Ts, n = P.sample_time, 3
    E = sum(np.linalg.matrix_power(H * Ts, k) / math.factorial(k) for k in range(P.series_order + 1))
    Ex, El = E[:n, :n], E[:n, n:]
    W = M @ np.diag(qf)
    x0 = np.array([0.2, -0.1, 0.3])
    target = Ex @ x0 + El @ np.array([0.5, -0.8, 0.4])
    for tol, cap in ((1e-9, 5000), (1e-9, 2), (0.0, 3)):
        lam, it, ok = np.zeros(n), 0, False
        while it < cap:
            d = W @ (Ex @ x0 + El @ lam - target)
            if np.dot(d, d) < tol * tol:
                ok = True
                break
            lam = lam + P.step_size * d
            it += 1
        status, got, iters = interp.offline_init(P, x0, target, None, P.step_size, tol, cap)
        assert (status, iters) == (0 if ok else 1, it)
        assert_close(got, lam, 1e-10, "lam")
    assert interp.offline_init(P, x0, target, None, 1.0, -1.0, 3)[0] == -1
    assert interp.offline_init(P, x0, [np.nan] * 3, None, 1.0, 1e-9, 3)[0] == -1
    status, lam, it = interp.offline_init(P, x0, target, None, 1e200, 1e-12, 50)
    assert status == 1 and it < 50 and np.all(np.isfinite(lam))  # diverged: last finite iterate


# ---------------------------------------------------------------------------------------
# Solve and Clamp: not used by Algorithms 1-3 yet (Newton will), checked in all three


def _solve_program():
    """linear3 with one more procedure: x = clamp(A^-1 b, lo, hi), status 1 when singular."""
    P = PROGRAMS["linear3"]()
    proc = ir.Procedure(
        "solve_demo", "x = clamp(A^-1 b, lo, hi).",
        (ir.Arg(ir.Var("A", ("NX", "NX"))), ir.Arg(ir.Var("b", ("NX",))), ir.Arg(ir.Var("lo", ("NX",))),
         ir.Arg(ir.Var("hi", ("NX",))), ir.Arg(ir.Var("x", ("NX",)), "out")),
        (ir.Var("st", (), "int"),),
        (ir.Solve("x", "A", "b", "st"), ir.If(ir.Flag("st"), (ir.Return(1),)),
         ir.Clamp("x", "lo", "hi"), ir.Return(0)))
    out = dataclasses.replace(P, procedures=P.procedures + (proc,))
    ir.verify_procedure(out, proc)
    return out


CASES = [
    (np.array([[0.0, 2.0, 1.0], [1.0, -1.0, 0.5], [3.0, 0.2, -2.0]]), np.array([1.0, -2.0, 0.5])),  # needs pivoting
    (np.array([[4.0, 1.0, 0.0], [1.0, 3.0, 1.0], [0.0, 1.0, 2.0]]), np.array([0.3, 0.1, -0.7])),
]


def test_solve_and_clamp_in_interp_c_and_python(tmp_path):
    P = _solve_program()
    compiler.write_atomic(emit.render(P), tmp_path / "o")
    mod = load_module(tmp_path / "o" / "python" / f"{P.name}.py")
    lib = cbuild.build_shared(tmp_path / "o" / "c", P.name, workdir=tmp_path / "w")
    fn = lib[f"{P.name}_solve_demo"]
    fn.restype = ctypes.c_int
    dp = ctypes.POINTER(ctypes.c_double)

    def c_call(A, b, lo, hi):
        arrs = [np.ascontiguousarray(v, dtype=float).reshape(-1) for v in (A, b, lo, hi)]
        x = np.zeros(3)
        rc = fn(*[a.ctypes.data_as(dp) for a in arrs], x.ctypes.data_as(dp))
        return rc, x

    big = np.full(3, 1e9)
    for A, b in CASES:
        want = np.linalg.solve(A, b)
        code, out = interp.run_procedure(P, "solve_demo", A=A, b=b, lo=-big, hi=big)
        assert code == 0
        assert_close(out["x"], want, 1e-14, "interp solve")
        rc, x = c_call(A, b, -big, big)
        assert rc == 0
        assert_close(x, want, 1e-14, "C solve")
        rc, x = mod._solve_demo(A, b, -big, big)
        assert rc == 0
        assert_close(x, want, 1e-14, "Python solve")
        lo, hi = np.full(3, -0.1), np.full(3, 0.1)
        clipped = np.clip(want, lo, hi)
        assert_close(interp.run_procedure(P, "solve_demo", A=A, b=b, lo=lo, hi=hi)[1]["x"], clipped, 1e-14)
        assert_close(c_call(A, b, lo, hi)[1], clipped, 1e-14, "C clamp")
        assert_close(mod._solve_demo(A, b, lo, hi)[1], clipped, 1e-14, "Python clamp")
    singular = np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 1.0, 1.0]])
    assert interp.run_procedure(P, "solve_demo", A=singular, b=np.ones(3), lo=-big, hi=big)[0] == 1
    assert c_call(singular, np.ones(3), -big, big)[0] == 1
    assert mod._solve_demo(singular, np.ones(3), -big, big)[0] == 1


# ---------------------------------------------------------------------------------------
# A kernel of forward sensitivities is just another kernel (issue 10 builds on this)


def _damped_sensitivity_program():
    """damped + `sens`: the tangent of its PMP recurrences along (dx0, dl0), reading the
    primal series a, b as given series. Differentiated by hand from the fixture's
    equations (tests/ir_fixtures.py): g = 1 + 0.2 x0, u = -0.5 g lam1,
    du = -0.5 (0.2 dx0 lam1 + g dl1);
    d(xdot1) = -dx0 - 0.5 dx1 + 0.2 x0 dx0 + 0.2 dx0 u + g du;
    d(lamdot0) = -dx0 + dl1 - 0.2 (dx0 lam1 + x0 dl1) + 0.1 (0.2 dx0 lam1^2 + 2 g lam1 dl1);
    d(lamdot1) = -dx1 - dl0 + 0.5 dl1."""
    from gdnmpc_gen.ir import Elem, Lin, Mul, Rate, SeriesKernel, SeriesVar, Store, Temp as T, Tensor
    P = PROGRAMS["damped_series"]()
    m1 = P.series_order + 1
    x, lam = (lambda i: Elem("x", i)), (lambda i: Elem("lam", i))
    dx, dl = (lambda i: Elem("dx", i)), (lambda i: Elem("dl", i))
    body = (
        Lin(0, 1.0, ((0.2, x(0)),)), Mul(1, T(0), lam(1)), Lin(2, 0.0, ((-0.5, T(1)),)),
        Mul(3, dx(0), lam(1)), Mul(4, T(0), dl(1)), Lin(5, 0.0, ((-0.1, T(3)), (-0.5, T(4)))),
        Store("dc", 0, T(5)),
        Rate("dx", 0, dx(1)),
        Mul(6, x(0), dx(0)), Mul(7, dx(0), T(2)), Mul(8, T(0), T(5)),
        Lin(9, 0.0, ((-1.0, dx(0)), (-0.5, dx(1)), (0.2, T(6)), (0.2, T(7)), (1.0, T(8)))),
        Rate("dx", 1, T(9)),
        Mul(10, x(0), dl(1)), Mul(11, T(3), lam(1)), Mul(12, T(1), dl(1)),
        Lin(13, 0.0, ((-1.0, dx(0)), (1.0, dl(1)), (-0.2, T(3)), (-0.2, T(10)), (0.02, T(11)), (0.2, T(12)))),
        Rate("dl", 0, T(13)),
        Lin(14, 0.0, ((-1.0, dx(1)), (-1.0, dl(0)), (0.5, dl(1)))),
        Rate("dl", 1, T(14)),
    )
    final = tuple(body[i] for i in (0, 3, 4, 5, 6))
    sens = SeriesKernel(
        "sens", "Forward sensitivities of the damped fixture's series along (dx0, dl0).",
        P.series_order,
        inputs=(Tensor("a", (m1, 2)), Tensor("b", (m1, 2)), Tensor("dx0", (2,)), Tensor("dl0", (2,))),
        outputs=(Tensor("da", (m1, 2)), Tensor("db", (m1, 2)), Tensor("dc", (m1, 1))),
        series=(SeriesVar("dx", "dx0", "da", 2), SeriesVar("dl", "dl0", "db", 2)),
        given=(SeriesVar("x", "a", "a", 2), SeriesVar("lam", "b", "b", 2)),
        body=body, final=final, ntemps=15)
    ir.verify(sens)
    V = lambda n, shape=("NX",): ir.Var(n, shape)  # noqa: E731
    proc = ir.Procedure(
        "sensitivity", "Series of x, lam and their tangent along (v_x, v_l).",
        (ir.Arg(V("x0")), ir.Arg(V("lam0")), ir.Arg(V("v_x")), ir.Arg(V("v_l")),
         ir.Arg(V("da", ("M1", "NX")), "out"), ir.Arg(V("db", ("M1", "NX")), "out"),
         ir.Arg(V("dc", ("M1", "NU")), "out")),
        (V("a", ("M1", "NX")), V("b", ("M1", "NX")), V("c", ("M1", "NU"))),
        (ir.Call(P.series.name, ("x0", "lam0", "a", "b", "c")),
         ir.Call("sens", ("a", "b", "v_x", "v_l", "da", "db", "dc")), ir.Return(0)))
    out = dataclasses.replace(P, kernels=P.kernels + (sens,), procedures=P.procedures + (proc,))
    ir.verify_procedure(out, proc)
    return out


def test_sensitivity_kernel_matches_finite_differences_in_interp_c_and_python(tmp_path):
    P = _damped_sensitivity_program()
    compiler.write_atomic(emit.render(P), tmp_path / "o")
    mod = load_module(tmp_path / "o" / "python" / f"{P.name}.py")
    lib = cbuild.build_shared(tmp_path / "o" / "c", P.name, workdir=tmp_path / "w")
    fn = lib[f"{P.name}_sensitivity"]
    fn.restype = ctypes.c_int
    dp = ctypes.POINTER(ctypes.c_double)
    m1 = P.series_order + 1
    x0, lam0, h = np.array([0.3, -0.2]), np.array([0.5, -0.7]), 1e-6
    for vx, vl in (([1.0, 0.0], [0.0, 0.0]), ([0.0, 0.0], [0.0, 1.0]), ([0.3, -0.4], [0.7, 0.2])):
        vx, vl = np.array(vx), np.array(vl)
        plus = interp.run_series(P.series, x0 + h * vx, lam0 + h * vl)
        minus = interp.run_series(P.series, x0 - h * vx, lam0 - h * vl)
        fd = {k: (plus[k] - minus[k]) / (2 * h) for k in ("a", "b", "c")}
        code, out = interp.run_procedure(P, "sensitivity", x0=x0, lam0=lam0, v_x=vx, v_l=vl)
        assert code == 0
        for k, d in (("a", "da"), ("b", "db"), ("c", "dc")):
            assert_close(out[d].reshape(fd[k].shape), fd[k], 1e-7, f"interp {d}")
        ins = [np.ascontiguousarray(v, dtype=float) for v in (x0, lam0, vx, vl)]
        da, db, dc = np.zeros(m1 * 2), np.zeros(m1 * 2), np.zeros(m1)
        assert fn(*[a.ctypes.data_as(dp) for a in ins + [da, db, dc]]) == 0
        rc, pda, pdb, pdc = mod._sensitivity(x0, lam0, vx, vl)
        assert rc == 0
        for got_c, got_py, d in ((da, pda, "da"), (db, pdb, "db"), (dc, pdc, "dc")):
            assert_close(got_c, out[d], 1e-12, f"C {d}")
            assert_close(np.reshape(got_py, -1), out[d], 1e-12, f"Python {d}")


def test_cauchy_square_matches_the_riccati_closed_form(tmp_path):
    """y' = y^2, y(0) = y0 has y(t) = y0 / (1 - y0 t): coefficients y0^(k+1). The kernel is
    one Mul(t, y, y), a Cauchy square, in interp, C and Python."""
    from gdnmpc_gen.ir import Elem, Mul, Rate, SeriesKernel, SeriesVar, Temp, Tensor
    P = PROGRAMS["linear3"]()
    m1 = P.series_order + 1
    ric = SeriesKernel("riccati", "y' = y^2", P.series_order, inputs=(Tensor("y0", (1,)),),
                       outputs=(Tensor("yc", (m1, 1)),), series=(SeriesVar("y", "y0", "yc", 1),),
                       body=(Mul(0, Elem("y", 0), Elem("y", 0)), Rate("y", 0, Temp(0))), final=(), ntemps=1)
    ir.verify(ric)
    proc = ir.Procedure("riccati_demo", "y series.", (ir.Arg(ir.Var("y0", (1,))), ir.Arg(ir.Var("yc", ("M1", 1)), "out")),
                        (), (ir.Call("riccati", ("y0", "yc")), ir.Return(0)))
    P = dataclasses.replace(P, kernels=P.kernels + (ric,), procedures=P.procedures + (proc,))
    y0 = 0.7
    want = np.array([[y0 ** (k + 1)] for k in range(m1)])
    assert_close(interp.run_series(ric, [y0])["yc"], want, 1e-15, "interp")
    M = P.series_order  # flops of the square: sum_k 2 ((k+1)//2) + 2 [k even], vs 2k+1 for a product
    assert ir.flops(ric) == sum(2 * ((k + 1) // 2) + (2 if k % 2 == 0 else 0) + 1 for k in range(M)) \
        < sum(2 * k + 1 + 1 for k in range(M))
    compiler.write_atomic(emit.render(P), tmp_path / "o")
    mod = load_module(tmp_path / "o" / "python" / f"{P.name}.py")
    rc, yc = mod._riccati_demo([y0])
    assert rc == 0
    assert_close(yc, want, 1e-15, "Python")
    lib = cbuild.build_shared(tmp_path / "o" / "c", P.name, workdir=tmp_path / "w")
    fn = lib[f"{P.name}_riccati_demo"]
    fn.restype = ctypes.c_int
    dp = ctypes.POINTER(ctypes.c_double)
    a, out = np.array([y0]), np.zeros(m1)
    assert fn(a.ctypes.data_as(dp), out.ctypes.data_as(dp)) == 0
    assert_close(out, want.reshape(-1), 1e-15, "C")


@pytest.mark.parametrize("key", ["damped_series", "linear3", "spec:quadrotor_attitude", "spec:pendulum_runtime"])
def test_generated_tangent_kernel_is_the_jacobian_in_interp_c_and_python(key, tmp_path):
    """ir.tangent(series, NX directions): d(a_k, b_k, c_k)/d lam0, the columns of the
    shooting map's Jacobian, against central differences of interp's primal series; the
    kernel is called from a procedure and rendered in C and Python."""
    from gdnmpc_gen import algorithms
    from ir_fixtures import program_for, series_at
    P = program_for(key)
    n, m, m1 = P.nx, P.nu, P.series_order + 1
    T = ir.tangent(P.series, "jacobian", n)
    V = ir.Var
    locals_ = [V("a", ("M1", "NX")), V("b", ("M1", "NX")), V("c", ("M1", "NU")), V("dx0", (n * n,)),
               V("dl0", (n * n,)), V("dc", ("M1", n * m))]
    pre = []
    if P.parameters:
        locals_ += [V("pv", ("NP",)), V("theta", ("NTH",)), V("r", ("NU", "NU"))]
        P1 = dataclasses.replace(P, kernels=P.kernels + (T,))
        pre = [ir.Fill("pv", values=tuple(v for _, v in P.parameters)),
               algorithms.call(P1, "parameters", "pv", "theta", "r")]
    P = dataclasses.replace(P, kernels=P.kernels + (T,))
    body = pre + [
        algorithms.call(P, P.series.name, "x0", "lam0", "a", "b", "c", theta="theta"),
        ir.Fill("dx0"), ir.Fill("dl0", values=tuple(np.eye(n).reshape(-1))),
        algorithms.call(P, "jacobian", "a", "b", "dx0", "dl0", "da", "db", "dc", theta="theta"),
        ir.Return(0)]
    proc = ir.Procedure("jacobian_demo", "d(a, b)/d lam0.",
                        (ir.Arg(V("x0", ("NX",))), ir.Arg(V("lam0", ("NX",))),
                         ir.Arg(V("da", ("M1", n * n)), "out"), ir.Arg(V("db", ("M1", n * n)), "out")),
                        tuple(locals_), tuple(body))
    P = dataclasses.replace(P, procedures=P.procedures + (proc,))
    ir.verify_procedure(P, proc)
    rng = np.random.default_rng(4)
    xbar = np.array(P.x_bar) if P.x_bar else np.zeros(n)
    x0, lam0 = xbar + rng.uniform(-0.2, 0.2, n), rng.uniform(-0.5, 0.5, n)
    code, out = interp.run_procedure(P, "jacobian_demo", x0=x0, lam0=lam0)
    assert code == 0
    da, db = out["da"].reshape(m1, n * n), out["db"].reshape(m1, n * n)
    h = 1e-6
    for j in range(n):
        e = np.eye(n)[j] * h
        plus, minus = series_at(P, x0, lam0 + e), series_at(P, x0, lam0 - e)
        for k, got in (("a", da), ("b", db)):
            fd = (plus[k] - minus[k]) / (2 * h)
            assert_close(got[:, j * n:(j + 1) * n], fd, 1e-6, f"d{k}/dlam0_{j}")
    compiler.write_atomic(emit.render(P), tmp_path / "o")
    mod = load_module(tmp_path / "o" / "python" / f"{P.name}.py")
    rc, pda, pdb = mod._jacobian_demo(x0, lam0)
    assert rc == 0
    assert_close(np.reshape(pda, -1), out["da"], 1e-12, "Python da")
    assert_close(np.reshape(pdb, -1), out["db"], 1e-12, "Python db")
    lib = cbuild.build_shared(tmp_path / "o" / "c", P.name, workdir=tmp_path / "w")
    fn = lib[f"{P.name}_jacobian_demo"]
    fn.restype = ctypes.c_int
    dp = ctypes.POINTER(ctypes.c_double)
    cda, cdb = np.zeros(m1 * n * n), np.zeros(m1 * n * n)
    ins = [np.ascontiguousarray(v, dtype=float) for v in (x0, lam0)]
    assert fn(*[v.ctypes.data_as(dp) for v in ins + [cda, cdb]]) == 0
    assert_close(cda, out["da"], 1e-12, "C da")
    assert_close(cdb, out["db"], 1e-12, "C db")
