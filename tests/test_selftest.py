"""The self-test stage (gdnmpc_gen/selftest.py, selftest_newton.py, conditioning.py): its
golden data against independent references (cvodes flows and sensitivities of the PMP
systems by CasADi, central differences, closed forms), and the stage's own claim: no LAPACK,
BLAS or numpy reduction behind anything it returns."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from gdnmpc_gen import compiler, conditioning, interp, ir, selftest, selftest_newton
from gdnmpc_gen.validate.reference import Shooter, System, TrackingShooter

from ir_fixtures import program_for
from test_newton import CARTPOLE, PEND, build, rel, u_ref_of


def _rotation(n: int, seed: int) -> np.ndarray:
    """An orthogonal matrix: the Householder reflections of a fixed Gaussian draw, as products
    of exact reflections (numpy here is the test's, not the stage's)."""
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(n, n)))
    return q


# ---------------------------------------------------------------------------------------
# conditioning.py's order-defined linear algebra, against closed forms


def test_jacobi_singular_values_are_the_constructed_ones():
    """A = U diag(s) V' with s = (3, 0.5, 2e-4, 1e-6) by construction: sigma to 1e-9
    relative (each entry of A carries rounding 1e-16 x 3, so 1e-6 keeps ~1e-10), the left
    vectors +-U's columns, cond = 3e6."""
    s = np.array([3.0, 0.5, 2e-4, 1e-6])
    U, V = _rotation(4, 1), _rotation(4, 2)
    A = U @ np.diag(s) @ V.T
    sigma, W = conditioning.singular_values(A)
    assert np.all(np.abs(sigma - s) <= 1e-9 * s + 1e-15)
    assert np.allclose(np.abs(np.sum(W * U, axis=0)), 1.0, atol=1e-8)
    assert conditioning.cond2(A) == pytest.approx(3e6, rel=1e-8)


def test_jacobi_cond_of_the_hilbert_matrix_and_singular_ones():
    """cond_2 of the 6 x 6 Hilbert matrix is 1.495105864e7 (the tabulated value); a singular
    or non-finite matrix is 1e300; an odd size (the padded column) and a 1 x 1 alike; huge
    entries neither overflow nor raise."""
    H = np.array([[1.0 / (i + j + 1) for j in range(6)] for i in range(6)])
    assert conditioning.cond2(H) == pytest.approx(1.495105864e7, rel=1e-6)
    assert conditioning.cond2(np.diag([1.0, 0.0, 2.0])) == 1e300
    assert conditioning.cond2(np.array([[1.0, np.inf], [0.0, 1.0]])) == 1e300
    assert conditioning.cond2(np.array([[-4.0]])) == 1.0
    assert conditioning.cond2(np.array([[2.0, 0, 0], [0, 0.5, 0], [0, 0, 1.0]])) == 4.0
    with np.errstate(all="raise"):   # as golden() runs: entries past sqrt(DBL_MAX) do not overflow
        assert conditioning.cond2(np.diag([1e160, 1.0])) == pytest.approx(1e160, rel=1e-15)
        assert conditioning.largest_eigenvalue(np.array([[1e200, 1e-100], [1e-100, -1.0]])) == 1e200


def test_jacobi_largest_eigenvalue_is_the_constructed_one():
    """Q diag(-5, 1, 2.5) Q': 2.5 (not the eigenvalue largest in magnitude); [[2, 1], [1, 2]]: 3."""
    Q = _rotation(3, 4)
    assert conditioning.largest_eigenvalue(Q @ np.diag([-5.0, 1.0, 2.5]) @ Q.T) == pytest.approx(2.5, rel=1e-13)
    assert conditioning.largest_eigenvalue(np.array([[2.0, 1.0], [1.0, 2.0]])) == pytest.approx(3.0, rel=1e-15)


# ---------------------------------------------------------------------------------------
# Golden data against CasADi (cvodes) on the truncated model


def test_golden_series_cases_are_the_cvodes_pmp_flow():
    """Algorithm 2's kernel cases: x(t), lam(t) of the power series at the sampled points
    are cvodes' flow of the PMP equations of the truncated model over t (up to Ts), to the
    series' truncation and cvodes' tolerance (measured 3e-11 relative)."""
    program = compiler.build_program(PEND.parent / "damped_pendulum.yaml")
    from gdnmpc_gen.spec import load_spec
    model = load_spec(PEND.parent / "damped_pendulum.yaml")
    sh = Shooter(System.from_model(model).truncated(list(program.x_bar), model.taylor_order))
    g = selftest.golden(program)
    for case in g["cases"]:
        x, lam = sh.flow(case["x"], case["lam"], case["t"])
        assert rel(case["sx"], x) < 1e-10 and rel(case["slam"], lam) < 1e-10


@pytest.mark.parametrize("keys,lo,hi", [({}, 0.0, 1e-8), ({"jacobian_order": 3}, 1e-4, 1e-2)],
                         ids=["full", "jacobian_order-3"])
def test_newton_jacobian_is_cvodes_forward_sensitivity(keys, lo, hi):
    """The Jacobian the golden steps' tolerance is read from (the newton_jacobian_at
    procedure on interp): d res / d lam0 of the tracking TPBVP over the horizon, by cvodes'
    forward sensitivities of the truncated model and the terminal residual's Jacobian, to
    1e-8 relative (measured 8e-10; K = 12 sub-intervals of an order-8 series). With
    jacobian_order 3 it is the inexact Jacobian the iteration uses (measured 3.9e-3 off;
    the residual stays the order-8 one)."""
    model, P = build(PEND, **keys)
    n = P.nx
    xb = np.array(P.x_bar)
    x0, r, lam = xb + np.array([0.03, -0.02]), xb + np.array([0.01, 0.0]), np.array([0.2, -0.1])
    ur = u_ref_of(model)
    J, res = selftest_newton.newton_jacobian_at(P, x0, r, lam, ur)
    sh = TrackingShooter(System.from_model(model).truncated(list(P.x_bar), model.taylor_order), r, ur,
                         P.setting("terminal"))
    zT, dz = sh.flow(x0, lam, P.setting("horizon"), True)
    want_res, dres = sh.residual(zT)
    assert rel(res, want_res) < 1e-9
    assert lo <= rel(J, dres @ dz[:, n:]) < hi
    if keys:
        return
    assert selftest_newton.newton_jacobian_cond(P, x0, r, lam, ur) == pytest.approx(
        np.linalg.cond(dres @ dz[:, n:]), rel=1e-6)


def test_multiple_shooting_matrix_is_cvodes_blocks():
    """The stacked Newton matrix whose cond(J) sets a multiple-shooting step's factor
    (node_blocks_procedure on interp, laid out): at nodes off a trajectory, each block row
    is cvodes' d z(t_k + T/N) / d z_k and -I, the last the terminal residual's Jacobian
    times the last segment's; lam_0 the only unknown of node 0 (x_0 is measured)."""
    model, P = build(PEND, shooting="multiple", intervals=12, nodes=4)
    proc = selftest_newton.node_blocks_procedure(P)
    ir.verify_procedure(dataclasses.replace(P, procedures=P.procedures + (proc,)), proc)
    n, N = P.nx, P.setting("nodes")
    rng = np.random.default_rng(8)
    xb = np.array(P.x_bar)
    nodes_x, nodes_l = xb + 0.05 * rng.uniform(-1, 1, (N, n)), 0.3 * rng.uniform(-1, 1, (N, n))
    r, ur = xb + 0.02, u_ref_of(model)
    J = selftest_newton._stacked_jacobian(P, r, ur, nodes_x.reshape(-1), nodes_l.reshape(-1))
    sh = TrackingShooter(System.from_model(model).truncated(list(P.x_bar), model.taylor_order), r, ur,
                         P.setting("terminal"))
    h = P.setting("horizon") / N
    size = n * (2 * N - 1)
    want = np.zeros((size, size))
    for k in range(N):
        zT, Phi = sh.flow(nodes_x[k], nodes_l[k], h, True)
        block = Phi[:, n:] if k == 0 else Phi
        c0 = 0 if k == 0 else n + 2 * n * (k - 1)
        if k < N - 1:
            want[2 * n * k:2 * n * (k + 1), c0:c0 + block.shape[1]] = block
            want[2 * n * k:2 * n * (k + 1), n + 2 * n * k:n + 2 * n * (k + 1)] = -np.eye(2 * n)
        else:
            want[size - n:, c0:c0 + block.shape[1]] = sh.residual(zT)[1] @ block
    assert np.max(np.abs(J - want)) <= 1e-8 * np.max(np.abs(want))


# ---------------------------------------------------------------------------------------
# The golden Newton steps' well-posedness


def test_newton_probe_predicts_the_plain_step_and_its_jacobian_is_the_maps():
    """The golden steps' well-posedness test (newton_probe) against interp's own Newton
    iteration and central differences: on the newton pendulum from lam = 0 at an offset,
    the probe's contraction |res(lam + dlam)| / |res(lam)| is what newton_solve's one
    iteration reaches (the plain step is taken: contraction < 1/2), and J is the central
    difference of the residual map to 1e-6."""
    program = program_for("spec:pendulum_newton")
    xbar = np.array(program.x_bar, float)
    x0, r, lam = xbar + np.array([0.03, -0.02]), xbar, np.zeros(program.nx)
    uref = np.asarray(interp.Controller(program, lam).u_ref, float)
    probe = selftest_newton.newton_probe(program, x0, r, lam, uref)
    assert probe["contraction"] < 0.1 and probe["length"] == pytest.approx(1.0, abs=1e-6)
    code, out = interp.run_procedure(program, "newton_solve", x0=x0, x_ref=r, u_ref=uref, lam_start=lam,
                                     iterations=1)
    assert code == 0
    assert math.sqrt(out["residual"]) == pytest.approx(probe["contraction"] * math.sqrt(probe["r2"]), rel=1e-9)
    J, res = selftest_newton.newton_jacobian_at(program, x0, r, lam, uref)
    h = 1e-6
    fd = np.column_stack([(selftest_newton.newton_jacobian_at(program, x0, r, lam + h * e, uref)[1]
                           - selftest_newton.newton_jacobian_at(program, x0, r, lam - h * e, uref)[1]) / (2 * h)
                          for e in np.eye(program.nx)])
    assert np.max(np.abs(fd - J)) <= 1e-6 * np.max(np.abs(J))
    assert probe["cond"] == pytest.approx(np.linalg.cond(fd), rel=1e-5)


def test_newton_steps_are_numpys_solves():
    """_steps' plain step J^-1 (-res) and damped (J'J + eps tr(J'J)/n I)^-1 (-J'res) (the
    newton_normal kernel and interp's elimination) against numpy's solves of the same
    systems, on a random J; length = |plain| / |damped|; a singular J refuses the plain step."""
    program = program_for("spec:pendulum_newton")
    rng = np.random.default_rng(2)
    J, res = rng.normal(size=(2, 2)), rng.normal(size=2)
    plain, damped, length, _ = selftest_newton._steps(program, J, res)
    eps = program.setting("newton_damping")
    A = J.T @ J + eps * np.trace(J.T @ J) / 2 * np.eye(2)
    assert rel(plain, np.linalg.solve(J, -res)) < 1e-13
    assert rel(damped, np.linalg.solve(A, -J.T @ res)) < 1e-13
    assert length == pytest.approx(np.linalg.norm(plain) / np.linalg.norm(damped), rel=1e-14)
    singular = np.array([[1.0, 2.0], [2.0, 4.0]])
    plain, damped, length, path = selftest_newton._steps(program, singular, res)
    assert length == math.inf and path == "damped" and np.all(np.isfinite(damped))


def test_golden_newton_steps_say_their_factor_and_are_not_compared_where_not_well_posed(monkeypatch):
    """The factor written into the self-test is cond(J) sqrt(K (M+1)) rounded up (the
    pendulum: cond 2.1, K = 12, M = 8: 2.1 x 10.4 -> 1e2, by hand); a spec whose golden
    steps contract at no scale ships them uncompared with a note naming controller.horizon
    (here forced by asking a contraction no Newton step reaches)."""
    program = program_for("spec:pendulum_newton")
    g = selftest.golden(program)
    assert [st["factor"] for st in g["steps"]] == ["1e2"] * 3 and all(st["scale"] == 1.0 for st in g["steps"])
    assert all(st["contraction"] <= selftest_newton.GOLDEN_CONTRACTION for st in g["steps"])
    monkeypatch.setattr(selftest_newton, "GOLDEN_CONTRACTION", 0.0)
    with pytest.warns(selftest.SelfTestNote) as notes:
        g = selftest.golden(program)
    # shipped, not compared: the note names the key and every scale tried; the steps say why
    assert "controller.horizon" in str(notes[0].message) and "offsets x 0.001" in str(notes[0].message)
    assert all(st["skip"] and st["skip"].startswith("single shooting, step") for st in g["steps"])


# ---------------------------------------------------------------------------------------
# The stage computes with the IR and order-defined sums only


def test_the_stage_calls_no_lapack_blas_or_numpy_reduction(monkeypatch):
    """The golden data of a series spec, the newton pendulum (single shooting, the probe) and
    its multiple-shooting form (the stacked matrix), computed with numpy's LAPACK, BLAS and
    reductions refused, are the same bits as without: nothing the self-test prints depends
    on the CPU's BLAS kernel."""
    programs = [compiler.build_program(PEND.parent / "damped_pendulum.yaml"), program_for("spec:pendulum_newton"),
                build(PEND, shooting="multiple", intervals=12, nodes=4)[1]]
    free = [selftest.golden(p) for p in programs]

    def refuse(*a, **k):
        raise AssertionError("LAPACK, BLAS or a numpy reduction was called")
    for name in ("dot", "matmul", "einsum", "inner", "vdot", "tensordot", "sum", "prod", "mean", "cumsum", "trace"):
        monkeypatch.setattr(np, name, refuse)
    for name in ("solve", "svd", "cond", "eigvalsh", "eigh", "eig", "norm", "lstsq", "inv", "qr", "det"):
        monkeypatch.setattr(np.linalg, name, refuse)
    for p, want in zip(programs, free):
        got = selftest.golden(p)
        pairs = list(zip(selftest._arrays(got), selftest._arrays(want)))
        assert len(pairs) > 20
        for (ka, a), (kb, b) in pairs:
            assert ka == kb and a.tobytes() == b.tobytes(), (p.name, ka)
        assert [st["factor"] for st in got["steps"]] == [st["factor"] for st in want["steps"]]
        assert [st["note"] for st in got["steps"]] == [st["note"] for st in want["steps"]]
