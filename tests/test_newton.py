"""algorithm newton (docs/newton.md): the tangent kernel against finite differences and
cvodes forward sensitivities, the Newton solve against a CasADi multiple-shooting solution of
the same tracking TPBVP and against the closed form of a linear-quadratic problem, the
generated C and Python against the interpreter, failures that change nothing, and the closed
loops of issue 10 on the exact plants (cvodes)."""

from __future__ import annotations

import ctypes
import importlib.util
import re
from pathlib import Path

import numpy as np
import pytest

import untimed
from gdnmpc_gen import compiler, interp, program
from gdnmpc_gen.emit import cbuild
from gdnmpc_gen.spec import load_spec, load_spec_text
from gdnmpc_gen.validate.reference import System, TrackingShooter, plant_integrator

ROOT = Path(__file__).resolve().parents[1]
SPECS = sorted((ROOT / "specs").glob("*.yaml"))
CARTPOLE = ROOT / "tests" / "specs" / "cartpole_newton.yaml"
HEXA = ROOT / "tests" / "specs" / "hexacopter_newton.yaml"
QUAD = ROOT / "specs" / "quadrotor_attitude.yaml"
PEND = ROOT / "specs" / "pendulum_newton.yaml"


def newton_text(path: Path, **keys) -> str:
    """The spec's text with algorithm newton and the given controller keys."""
    text = re.sub(r"^  algorithm:.*\n", "", path.read_text(), flags=re.M)
    for k in keys:
        text = re.sub(rf"^  {k}:.*\n", "", text, flags=re.M)
    extra = "".join(f"  {k}: {v}\n" for k, v in {"algorithm": "newton", **keys}.items())
    return text.replace("controller:\n", "controller:\n" + extra, 1)


def build(path: Path, **keys):
    model = load_spec_text(newton_text(path, **keys), path.name)
    return model, program.build(model)


def rel(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / max(1e-300, np.max(np.abs(b))))


def u_ref_of(model) -> np.ndarray:
    return np.array([float(v) for v in (model.u_ref or [0] * model.nu)])


# ---------------------------------------------------------------------------------------
# Sensitivity kernels, generated for every spec


TANGENT_SPECS = [p for p in SPECS if p.stem != "pendulum_runtime"] + [CARTPOLE, HEXA]


@pytest.mark.parametrize("path", TANGENT_SPECS, ids=[p.stem for p in TANGENT_SPECS])
def test_tangent_kernel_matches_central_differences(path):
    model, P = build(path)
    n = model.nx
    prim, tang = P.kernel("newton_series"), P.kernel("newton_tangent")
    rng = np.random.default_rng(7)
    xb = np.array(P.x_bar)
    x0, l0, r = xb + 0.1 * rng.uniform(-1, 1, n), 0.3 * rng.uniform(-1, 1, n), xb + 0.1 * rng.uniform(-1, 1, n)
    ur = u_ref_of(model) + 0.1 * rng.uniform(-1, 1, model.nu)
    Sx, Sl = rng.uniform(-1, 1, (n, n)), rng.uniform(-1, 1, (n, n))  # any block of directions
    base = interp.run_series(prim, x0, l0, r, ur)
    # direction-major blocks (ir.tangent): direction j is S[:, j], at j n .. j n + n - 1
    out = interp.run_series(tang, x0=x0, lam0=l0, r=r, uref=ur, dx0=Sx.T.reshape(-1), dlam0=Sl.T.reshape(-1))
    # the fused kernel integrates the primal series itself: the same coefficients
    for key in ("a", "b", "c"):
        assert np.array_equal(out[key], base[key]), (path.stem, key)
    da = out["da"].reshape(-1, n, n).transpose(0, 2, 1)  # [k, i, j] = d a_k[i] along S[:, j]
    db = out["db"].reshape(-1, n, n).transpose(0, 2, 1)
    h = 1e-6
    for j in range(n):
        p = interp.run_series(prim, x0 + h * Sx[:, j], l0 + h * Sl[:, j], r, ur)
        m = interp.run_series(prim, x0 - h * Sx[:, j], l0 - h * Sl[:, j], r, ur)
        for got, key in ((da, "a"), (db, "b")):
            fd = (p[key] - m[key]) / (2 * h)
            if tang.at is not None:   # multiple shooting's kernel: the tangent of x(at), lam(at)
                fd = interp.evaluate_series(fd, tang.at)[None]
            assert np.max(np.abs(got[:, :, j] - fd)) <= 1e-7 * (1 + np.max(np.abs(fd))), (path.stem, key, j)


def test_newton_with_runtime_parameters_reads_theta_in_series_and_tangent():
    """pendulum_runtime with algorithm newton builds (no longer refused): newton_series and
    newton_tangent take theta, and the tangent at a controller's theta after new values
    equals central differences of the series at that theta (tests/test_parameters.py has
    the closed loops against the baked spec)."""
    from gdnmpc_gen.emit.c import theta0
    model, P = build(ROOT / "specs" / "pendulum_runtime.yaml")
    prim, tang = P.kernel("newton_series"), P.kernel("newton_tangent")
    assert [t.name for t in prim.inputs][-1] == "theta" and "theta" in [t.name for t in tang.inputs]
    theta = interp.run_kernel(P.kernel("parameters"), p=[1.7, 0.35, 2.5])["theta"]
    assert np.max(np.abs(theta - np.array(theta0(P)))) > 1e-3
    rng = np.random.default_rng(4)
    x0, l0, r, ur = rng.uniform(-0.2, 0.2, 2), rng.uniform(-0.5, 0.5, 2), rng.uniform(-0.2, 0.2, 2), np.zeros(1)
    base = interp.run_series(prim, x0, l0, r, ur, theta)
    S = np.eye(2)
    out = interp.run_series(tang, x0=x0, lam0=l0, r=r, uref=ur, theta=theta, dx0=np.zeros(4), dlam0=S.reshape(-1))
    da = out["da"].reshape(-1, 2, 2)  # [k, j, i] = d a_k[i] / d lam0_j
    h = 1e-6
    for j in range(2):
        p = interp.run_series(prim, x0, l0 + h * S[j], r, ur, theta)["a"]
        m = interp.run_series(prim, x0, l0 - h * S[j], r, ur, theta)["a"]
        fd = (p - m) / (2 * h)
        assert np.max(np.abs(da[:, j, :] - fd)) <= 1e-7 * (1 + np.max(np.abs(fd))), j


@pytest.mark.parametrize("path,keys", [(PEND, {}), (QUAD, {"horizon": 0.005, "terminal": "hard"}),
                                       (CARTPOLE, {})], ids=["pendulum", "quaternion", "cartpole"])
def test_tangent_block_matches_cvodes_forward_sensitivities(path, keys):
    """Over half a sub-interval the chained series tangent is cvodes' d z(h) / d lam0 of the
    truncated tracking PMP system (CasADi differentiates the flow itself)."""
    model, P = build(path, **keys)
    n = model.nx
    rng = np.random.default_rng(3)
    xb = np.array(P.x_bar)
    x0, l0, r = xb + 0.05 * rng.uniform(-1, 1, n), 0.5 * rng.uniform(-1, 1, n), xb + 0.05 * rng.uniform(-1, 1, n)
    ur = u_ref_of(model)
    S = System.from_model(model).truncated(list(P.x_bar), model.taylor_order)
    sh = TrackingShooter(S, r, ur, model.controller.terminal)
    h = 0.5 * P.setting("sub_interval")
    base = interp.run_series(P.kernel("newton_series"), x0, l0, r, ur)
    out = interp.run_series(P.kernel("newton_tangent"), x0=x0, lam0=l0, r=r, uref=ur, dx0=np.zeros(n * n),
                            dlam0=np.eye(n).reshape(-1))
    zf, J = sh.flow(x0, l0, h, True)
    assert rel(interp.evaluate_series(base["a"], h), zf[:n]) < 1e-10
    assert rel(interp.evaluate_series(out["da"], h).reshape(n, n).T, J[:n, n:]) < 1e-9
    assert rel(interp.evaluate_series(out["db"], h).reshape(n, n).T, J[n:, n:]) < 1e-9


# ---------------------------------------------------------------------------------------
# The Newton solve


def _cmodule(P, tmp_path):
    from gdnmpc_gen import emit
    out = tmp_path / P.name
    compiler.write_atomic(emit.render(P), out)
    lib = cbuild.build_shared(out / "c", P.name, workdir=tmp_path / "lib")
    spec = importlib.util.spec_from_file_location(P.name + "_newton_test", out / "python" / f"{P.name}.py")
    py = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(py)
    return cbuild.CModule(lib, out / "c", P.name), py


@pytest.mark.parametrize("path,keys,segments", [
    (PEND, {"terminal": "weight"}, 8), (PEND, {"terminal": "hard"}, 8),
    (QUAD, {"horizon": 0.005, "terminal": "hard"}, 1), (QUAD, {"horizon": 0.02, "terminal": "weight"}, 1),
    (CARTPOLE, {}, 12),
], ids=["pendulum-weight", "pendulum-hard", "quaternion-hard", "quaternion-weight-20ms", "cartpole-hard"])
def test_newton_solve_matches_casadi_shooting(path, keys, segments, tmp_path):
    """lam0 after iterating the generated Newton (C) to convergence is CasADi's shooting
    solution of the same TPBVP on the truncated model, to 1e-8 relative in the reachable
    range (the unit quaternion's map is singular: lam0 along the null space of d res/d lam0
    moves nothing, so it is compared after projecting that direction out). Multiple
    shooting where the flow is unstable, single shooting for the singular quaternion map
    (its continuity equations would be singular too)."""
    model, P = build(path, **keys)
    c, _ = _cmodule(P, tmp_path)
    n = model.nx
    rng = np.random.default_rng(11)
    xb = np.array(P.x_bar)
    x0, r = xb + 0.05 * rng.uniform(-1, 1, n), xb + 0.05 * rng.uniform(-1, 1, n)
    if path == QUAD:  # unit quaternions: the reachable set
        x0, r = x0 / np.linalg.norm(x0), r / np.linalg.norm(r)
    ur = u_ref_of(model)
    # a cold start from zeros: the damped, line-searched iteration converges linearly at
    # first on the cart-pole (lam0 ~ 5e3), quadratically at the end
    rc, lam, res2 = c.newton_solve(x0, r, ur, None, 200)
    assert rc == 0 and res2 < 1e-24
    S = System.from_model(model).truncated(list(P.x_bar), model.taylor_order)
    sh = TrackingShooter(S, r, ur, model.controller.terminal)
    T = P.setting("horizon")
    # CasADi's multiple shooting from zeros stalls on the cart-pole (|res| 0.03 after its
    # iterations); started 10 % off ours it converges on its own to its own solution
    guess = 0.9 * lam if path == CARTPOLE else None
    want, res = sh.solve(x0, T, segments=segments, lam_guess=guess)
    assert res < 1e-9
    # the reachable range: right singular vectors of cvodes' d res / d lam0 at the solution
    zf, J = sh.flow(x0, want, T, True)
    _, dres = sh.residual(zf)
    _, sv, Vt = np.linalg.svd(dres @ J[:, n:])
    V = Vt[sv > 1e-9 * sv[0]].T
    assert rel(V.T @ lam, V.T @ want) < 1e-8, (lam, want, sv)


def test_lower_jacobian_order_is_the_leading_coefficients_and_converges_to_the_same_solution(tmp_path):
    """controller.jacobian_order < series.order: the tangent kernel of the lower-order series
    gives exactly the leading rows of the full tangent series (Taylor coefficients do not
    depend on where the series is cut), and Newton with that inexact Jacobian converges to
    the full-Jacobian solution (the residual is the full-order map's)."""
    keys = {"horizon": 0.02, "terminal": "weight"}
    _, full = build(QUAD, jacobian_order=8, **keys)
    _, low = build(QUAD, jacobian_order=3, **keys)
    assert full.kernel("newton_tangent").order == 8
    assert low.kernel("newton_tangent").order == 3 and low.setting("jacobian_order") == 3
    n = 4
    rng = np.random.default_rng(5)
    x0 = np.array(full.x_bar) + 0.1 * rng.uniform(-1, 1, n)
    x0 /= np.linalg.norm(x0)
    r = np.array([np.cos(0.2), np.sin(0.2), 0.0, 0.0])
    l0 = rng.uniform(-1, 1, n)
    args = dict(x0=x0, lam0=l0, r=r, uref=np.zeros(3), dx0=np.zeros(n * n), dlam0=np.eye(n).reshape(-1))
    a, b = interp.run_series(full.kernel("newton_tangent"), **args), interp.run_series(low.kernel("newton_tangent"), **args)
    for key in ("da", "db", "dc", "a", "b"):
        assert np.array_equal(b[key], a[key][:4]), key
    want = interp.run_procedure(full, "newton_solve", x0=x0, x_ref=r, u_ref=np.zeros(3), iterations=30)[1]["lam"]
    code, out = interp.run_procedure(low, "newton_solve", x0=x0, x_ref=r, u_ref=np.zeros(3), iterations=30)
    assert code == 0 and out["residual"] < 1e-26 and rel(out["lam"], want) < 1e-12
    c, py = _cmodule(low, tmp_path)
    rc, lam, res2 = c.newton_solve(x0, r, np.zeros(3), None, 30)
    assert rc == 0 and res2 < 1e-26 and rel(lam, want) < 1e-12
    ctl, pc, ref = c.controller(), py.Controller(), interp.Controller(low)
    assert c.controller_init(ctl) == 0
    for k in range(5):
        code, u = ref.step(x0, r)
        rc, uc = c.controller_step(ctl, x0, r)
        assert code == 0 and rc == 0 and rel(uc, u) < 1e-10 and rel(pc.step(x0, r), u) < 1e-12


def test_unrolled_series_form_is_the_compact_form_to_the_bit(tmp_path):
    """controller.series_form: unrolled writes the series kernels out per order: the same
    sums in the same order as the compact loop, so the C controllers agree bit for bit."""
    keys = {"horizon": 0.02, "terminal": "weight", "jacobian_order": 3}
    _, Pc = build(QUAD, **keys)
    _, Pu = build(QUAD, series_form="unrolled", **keys)
    (tmp_path / "c").mkdir()
    (tmp_path / "u").mkdir()
    cc, _ = _cmodule(Pc, tmp_path / "c")
    cu, _ = _cmodule(Pu, tmp_path / "u")
    src = (tmp_path / "u" / Pu.name / "c" / f"{Pu.name}.c").read_text()
    assert "for (k = 0; ; ++k)" not in src  # every series kernel of this spec is unrolled
    a, b = cc.controller(), cu.controller()
    assert cc.controller_init(a) == 0 and cu.controller_init(b) == 0
    x, r = np.array([1.0, 0.0, 0.0, 0.0]), np.array([np.cos(0.2), np.sin(0.2), 0.0, 0.0])
    for _ in range(10):
        ra, ua = cc.controller_step(a, x, r)
        rb, ub = cu.controller_step(b, x, r)
        assert ra == rb == 0 and np.array_equal(ua, ub) and bytes(a) == bytes(b)
        x = x + 0.001 * 0.5 * np.array([-x[1:] @ ua, x[0] * ua[0], x[0] * ua[1], x[0] * ua[2]])
        x /= np.linalg.norm(x)


def test_auto_series_form_unrolls_the_primal_only_and_is_the_compact_form_to_the_bit(tmp_path):
    """controller.series_form: auto (the default) writes out the primal series kernels (what
    the chord step runs) and keeps the tangent's loop: the same sums in the same order, so
    the C controllers agree with the compact form bit for bit."""
    from gdnmpc_gen.emit import c as emit_c
    keys = {"horizon": 0.02, "terminal": "weight"}
    _, Pc = build(QUAD, series_form="compact", **keys)
    _, Pa = build(QUAD, **keys)
    assert Pa.setting("series_form") == "auto"
    printer = emit_c.CPrinter(Pa)
    forms = {k.name: printer.series_function_form(k) for k in (Pa.kernel("newton_series"), Pa.kernel("newton_tangent"))}
    assert forms == {"newton_series": "unrolled", "newton_tangent": "compact"}
    # the primal's terms by hand: 1 + 2 + ... + (M + 1) per product, within the auto bound
    k = Pa.kernel("newton_series")
    assert printer.series_terms(k) <= emit_c.AUTO_UNROLL_TERMS
    (tmp_path / "c").mkdir()
    (tmp_path / "a").mkdir()
    cc, _ = _cmodule(Pc, tmp_path / "c")
    ca, _ = _cmodule(Pa, tmp_path / "a")
    a, b = cc.controller(), ca.controller()
    assert cc.controller_init(a) == 0 and ca.controller_init(b) == 0
    x, r = np.array([1.0, 0.0, 0.0, 0.0]), np.array([np.cos(0.2), np.sin(0.2), 0.0, 0.0])
    for _ in range(10):
        ra, ua = cc.controller_step(a, x, r)
        rb, ub = ca.controller_step(b, x, r)
        assert ra == rb == 0 and np.array_equal(ua, ub) and bytes(a) == bytes(b)
        x = x + 0.001 * 0.5 * np.array([-x[1:] @ ua, x[0] * ua[0], x[0] * ua[1], x[0] * ua[2]])
        x /= np.linalg.norm(x)


def test_jacobian_order_above_the_series_order_is_refused():
    from gdnmpc_gen.errors import SpecError
    with pytest.raises(SpecError, match="jacobian_order must be <= series.order"):
        build(QUAD, jacobian_order=9)


def test_constant_preview_is_the_simple_form_exactly(tmp_path):
    """The preview form with every node equal to x_ref is the simple form bit for bit
    (the midpoint mean of two equal nodes is that node), in C, Python and interp."""
    model, P = build(PEND, intervals=4)
    c, py = _cmodule(P, tmp_path)
    K = P.setting("intervals")
    nodes = lambda r: np.tile(r, K + 1)  # noqa: E731
    ref, refp = interp.Controller(P), interp.Controller(P)
    cs, cp = c.controller(), c.controller()
    assert c.controller_init(cs) == 0 and c.controller_init(cp) == 0
    ps, pp = py.Controller(), py.Controller()
    x, r = np.array([0.05, -0.1]), np.array([0.3, 0.0])
    for k in range(12):
        r = np.array([0.3 + 0.01 * k, 0.02])
        rc1, u1 = c.controller_step(cs, x, r)
        rc2, u2 = c.controller_step_preview(cp, x, nodes(r))
        assert rc1 == 0 and rc2 == 0 and np.array_equal(u1, u2) and bytes(cs) == bytes(cp)
        assert np.array_equal(ps.step(x, r), pp.step_preview(x, nodes(r).reshape(K + 1, 2)))
        code, ui = ref.step(x, r)
        code2, ui2 = refp.step_preview(x, nodes(r))
        assert code == code2 == 0 and np.array_equal(ui, ui2) and rel(ui, u1) < 1e-10
        x = x + 0.01 * np.array([x[1], -19.62 * x[0] + 4 * u1[0]])
    rc, lam1, _ = c.newton_solve(x, r, np.zeros(1), None, 20)
    rc2, lam2, _ = c.newton_solve(x, nodes(r), np.zeros(1), None, 20)
    assert rc == rc2 == 0 and np.array_equal(lam1, lam2)
    saved = bytes(cp)
    assert c.controller_step_preview(cp, x, np.full((K + 1) * 2, np.nan))[0] == -1 and bytes(cp) == saved


def test_constant_preview_with_runtime_parameters_is_the_simple_form(tmp_path):
    """With runtime parameters the preview procedures read theta too (newton_solve_preview
    is newton_solve_preview_theta at the spec's values): constant nodes give the simple
    form's lam0 and step bit for bit, in C and Python."""
    P = compiler.build_program(ROOT / "tests" / "specs" / "pendulum_newton_runtime.yaml")
    assert "newton_solve_preview_theta" in [p.name for p in P.procedures]
    c, py = _cmodule(P, tmp_path)
    K = P.setting("intervals")
    x0, r, ur = np.array([0.05, -0.1]), np.array([0.3, 0.0]), np.array(py.Controller().u_ref)
    rc1, lam1, _ = c.newton_solve(x0, r, ur, None, 20)
    rc2, lam2, _ = c.newton_solve(x0, np.tile(r, K + 1), ur, None, 20)
    assert rc1 == rc2 == 0 and np.array_equal(lam1, lam2)
    la, _ = py.newton_solve(x0, r)
    lb, _ = py.newton_solve(x0, np.tile(r, (K + 1, 1)))
    assert np.array_equal(la, lb) and rel(la, lam1) < 1e-10
    a, b = c.controller(), c.controller()
    assert c.controller_init(a) == 0 and c.controller_init(b) == 0
    (ra, ua), (rb, ub) = c.controller_step(a, x0, r), c.controller_step_preview(b, x0, np.tile(r, K + 1))
    assert ra == rb == 0 and np.array_equal(ua, ub) and bytes(a) == bytes(b)


@pytest.mark.parametrize("terminal", ["hard", "weight"])
def test_preview_solve_matches_casadi_with_the_piecewise_reference(terminal, tmp_path):
    """newton_solve_preview's lam0 is the solution of the TPBVP whose running cost tracks,
    on sub-interval k, the mean of nodes k and k + 1, with the terminal condition at node K:
    solved here independently by Newton on cvodes' chained flows and sensitivities
    (TrackingShooter per sub-interval, truncated model), to 1e-8."""
    model, P = build(PEND, intervals=12, terminal=terminal)
    c, py = _cmodule(P, tmp_path)
    n, K, T = 2, P.setting("intervals"), P.setting("horizon")
    h = T / K
    t = np.linspace(0.0, T, K + 1)
    nodes = np.stack([0.3 * np.sin(3 * t), 0.9 * np.cos(3 * t)], axis=1)  # any reference
    x0, ur = np.array([0.05, -0.1]), np.zeros(1)
    rc, lam, res2 = c.newton_solve(x0, nodes, ur, None, 60)
    assert rc == 0 and res2 < 1e-24
    lam_py, _ = py.newton_solve(x0, nodes, ur, None, 60)
    assert rel(lam_py, lam) < 1e-10
    S = System.from_model(model).truncated(list(P.x_bar), model.taylor_order)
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
    want = 0.9 * lam  # started off ours, it converges to its own solution
    for _ in range(20):
        res, J = residual(want)
        want = want - np.linalg.solve(J, res)
    assert np.max(np.abs(residual(want)[0])) < 1e-11
    assert rel(lam, want) < 1e-8
    # the piecewise reference matters: the simple form (node K held) is another solution
    rc, lam_simple, _ = c.newton_solve(x0, nodes[K], ur, None, 60)
    assert rel(lam_simple, want) > 1e-3


def _expm(A: np.ndarray) -> np.ndarray:
    """exp(A) by scaling and squaring of a 30-term Taylor sum (independent of the IR)."""
    s = max(0, int(np.ceil(np.log2(max(1.0, np.abs(A).sum(axis=1).max())))) + 4)
    B, E, term = A / 2 ** s, np.eye(len(A)), np.eye(len(A))
    for k in range(1, 30):
        term = term @ B / k
        E = E + term
    for _ in range(s):
        E = E @ E
    return E


LQ = """
name: lq
states: [p, v]
inputs: [f]
dynamics:
  F: [v, -0.4*p - 0.3*v]
  G: [[0], [2]]
cost: {Q: [3, 0.5], R: [0.7], Q_f: [[2, 0.5], [0.5, 1]], u_ref: [0.25]}
expansion: {order: 1}
series: {order: 14}
controller: {sample_time: 0.05, step_size: 1, algorithm: newton, horizon: 1.5, terminal: TERMINAL}
"""


@pytest.mark.parametrize("terminal", ["weight", "hard"])
def test_linear_quadratic_problem_matches_the_hamiltonian_exponential(terminal, tmp_path):
    """xdot = A x + B u, quadratic cost: z = (x, lam, 1) obeys zdot = H z with the affine
    Hamiltonian matrix, so lam0 solves one linear equation with exp(H T); the shooting map
    is affine, so one Newton step from zeros already lands there (up to the damping)."""
    model = load_spec_text(LQ.replace("TERMINAL", terminal), "lq.yaml")
    P = program.build(model)
    A, B = np.array([[0, 1], [-0.4, -0.3]]), np.array([[0.0], [2.0]])
    Q, R, Qf = np.diag([3, 0.5]), np.array([[0.7]]), np.array([[2, 0.5], [0.5, 1]])
    ur, r, x0, T = np.array([0.25]), np.array([0.4, -0.1]), np.array([-0.3, 0.2]), 1.5
    Rinv = np.linalg.inv(R)
    H = np.zeros((5, 5))
    H[:2, :2], H[:2, 2:4], H[:2, 4] = A, -B @ Rinv @ B.T, B @ ur
    H[2:4, :2], H[2:4, 2:4], H[2:4, 4] = -Q, -A.T, Q @ r
    E = _expm(H * T)
    C = np.hstack([np.eye(2), np.zeros((2, 2))]) if terminal == "hard" else np.hstack([-Qf, np.eye(2)])
    off = (-r if terminal == "hard" else Qf @ r)
    # C (E[:4, :2] x0 + E[:4, 2:4] lam0 + E[:4, 4]) + off = 0
    want = np.linalg.solve(C @ E[:4, 2:4], -(C @ (E[:4, :2] @ x0 + E[:4, 4]) + off))
    code, out = interp.run_procedure(P, "newton_solve", x0=x0, x_ref=r, u_ref=ur, lam_start=None, iterations=1)
    assert code == 0 and rel(out["lam"], want) < 1e-8
    code, out = interp.run_procedure(P, "newton_solve", x0=x0, x_ref=r, u_ref=ur, lam_start=None, iterations=3)
    assert code == 0 and rel(out["lam"], want) < 1e-11
    c, py = _cmodule(P, tmp_path)
    rc, lam, _ = c.newton_solve(x0, r, ur, None, 3)
    assert rc == 0 and rel(lam, want) < 1e-11
    rc, lam, _ = py._newton_solve(x0, r, ur, None, 3)
    assert rc == 0 and rel(lam, want) < 1e-11


def test_c_and_python_steps_match_the_interpreter_and_failures_change_nothing(tmp_path):
    model, P = build(PEND)
    c, py = _cmodule(P, tmp_path)
    ref, ctl, pc = interp.Controller(P), c.controller(), py.Controller()
    assert c.controller_init(ctl) == 0
    x, r = np.array([0.05, -0.1]), np.array([0.3, 0.0])
    for k in range(20):
        code, u = ref.step(x, r)
        rc, uc = c.controller_step(ctl, x, r)
        up = pc.step(x, r)
        assert code == 0 and rc == 0
        assert rel(uc, u) < 1e-10 and rel(up, u) < 1e-12
        assert rel(np.array(ctl.lam), ref.lam) < 1e-10 and rel(pc.lam, ref.lam) < 1e-12
        assert abs(ctl.residual - ref.residual) <= 1e-20 + 1e-6 * ref.residual
        x = x + 0.01 * np.array([x[1], -19.62 * x[0] + 4 * u[0]])  # any trajectory will do
    # a failed step leaves every byte before the workspace (the kept Jacobian, last) as it was
    end = type(ctl).work_jac.offset
    assert end + 8 * (P.nx * P.nx + 1) == len(bytes(ctl))
    saved = bytes(ctl)[:end]
    assert c.controller_step(ctl, [np.nan, 0.0], r)[0] == -1
    assert c.controller_step(ctl, [1e300, 1e300], r)[0] == -2  # overflows inside the shooting
    assert bytes(ctl)[:end] == saved
    lam = pc.lam.copy()
    with pytest.raises(ValueError, match="non-finite result"):
        pc.step([1e300, 1e300], r)
    assert np.array_equal(pc.lam, lam)
    assert ref.step([1e300, 1e300], r)[0] == -2


# ---------------------------------------------------------------------------------------
# Closed loops of issue 10 on the exact plants


def closed_loop(path, x0, r, seconds, tmp_path, unconverged=None, **keys):
    """Run the generated C controller on the exact plant (cvodes, ZOH): errors, inputs,
    residuals per step and the number of failed steps: a negative code, or 1 (the solve did
    not converge) at a step index not in `unconverged`. Every code 1 must be a residual
    above the tolerance and every 0 one below (the code tells the truth about the field)."""
    model, P = build(path, **keys)
    c, _ = _cmodule(P, tmp_path)
    plant = plant_integrator(System.from_model(model), P.sample_time)
    ctl = c.controller()
    assert c.controller_init(ctl) == 0
    x, errs, us, res, failed = np.array(x0, float), [], [], [], 0
    tol = P.setting("residual_tolerance")
    for k in range(int(round(seconds / P.sample_time))):
        rc, u = c.controller_step(ctl, x, r)
        if rc >= 0:
            assert rc == (1 if ctl.residual > tol * tol else 0), (k, rc, ctl.residual, tol)
        failed += rc < 0 or (rc == 1 and k not in (unconverged or ()))
        us.append(np.abs(u).max())
        res.append(ctl.residual)
        x = plant(x, u)
        errs.append(np.abs(x - r).max())
    return np.array(errs), np.array(us), np.array(res), failed


def test_pendulum_reaches_the_set_point_algorithm_3_cannot(tmp_path):
    """0.3 rad against gravity (u_ref the holding torque), T = 0.5 s, Ts = 10 ms, hard terminal."""
    errs, us, res, failed = closed_loop(PEND, [0.0, 0.0], np.array([0.3, 0.0]), 3.0, tmp_path)
    assert failed == 0
    assert errs[int(0.8 * len(errs)):].max() <= 1e-3
    assert errs[-1] <= 5e-4
    assert us.max() < 2.5


def test_quaternion_reaches_a_constant_target_and_stays(tmp_path):
    """0.8 rad roll step, T = 5 ms, Ts = 1 ms, hard terminal: to 1e-6 and held there."""
    r = np.array([np.cos(0.4), np.sin(0.4), 0.0, 0.0])
    errs, us, res, failed = closed_loop(QUAD, [1.0, 0.0, 0.0, 0.0], r, 0.3, tmp_path,
                                        horizon=0.005, terminal="hard")
    assert failed == 0
    assert errs[100:].max() <= 1e-6 and errs[-1] <= 1e-9  # from 0.1 s on
    assert us.max() < 200


def test_cartpole_is_held_upright(tmp_path):
    """AutoGenU's cart-pole from 0.25 rad off: T = 0.5 s, Ts = 10 ms, Q = Q_f, hard terminal.
    The hard terminal from the cold start is not solved within the first samples (the cold
    start's 30 iterations end at |res| = 1.45, one iteration per sample after: 43 steps say
    NOT_CONVERGED, measured 2026-12-18, while the cart swings out 2.7 m); from 0.5 s on
    every step converges."""
    r = np.array([0.0, np.pi, 0.0, 0.0])
    errs, us, res, failed = closed_loop(CARTPOLE, [0.0, np.pi - 0.25, 0.0, 0.0], r, 5.0, tmp_path,
                                        unconverged=range(50))
    assert failed == 0
    assert errs[int(0.8 * len(errs)):].max() <= 1e-3


def test_validate_reports_newton_tpbvp_against_casadi(tmp_path, capsys):
    """`gdnmpc-gen validate` on specs/pendulum_newton.yaml: the newton_tpbvp row (the
    generated solve against CasADi's shooting, in the reachable range) and the closed-loop
    per-sample residual; every other check passes too."""
    import json

    from gdnmpc_gen.validate import command
    spec = tmp_path / "pendulum_newton.yaml"
    # the whole second: the closed loop judges the last fifth against the first
    spec.write_text(PEND.read_text())
    rc = command(spec, as_json=True, progress=False, budget=untimed.BUDGET)
    doc = json.loads(capsys.readouterr().out)
    by = {c["name"]: c for c in doc["checks"]}
    assert rc == 0, [c for c in doc["checks"] if not c["passed"]]
    row = by["newton_tpbvp"]
    assert row["passed"] and row["figure"] < 1e-8
    assert row["figures"]["closed_loop_failed_steps"] == 0
    assert row["figures"]["closed_loop_residual_max"] < 1e-3
    # a real NMPC: the error falls tenfold where Algorithm 2 on the same pendulum barely
    # moves it (docs/validate.md), at under twice the IPOPT NMPC's tracking cost
    for s in by["closed_loop"]["figures"]["starts"]:
        assert s["tail_over_head_rms"] < 0.2 and s["cost_ratio_nmpc"] < 2.5


def test_newton_takes_input_limits_and_refuses_u_ref_outside_the_box():
    """Limits inside the shooting map (docs/limits.md, newton; tests/test_limits_newton.py):
    the pendulum with |u| <= 2 compiles (u_ref, the holding torque at 0.3 rad, is 1.45), and
    a box that leaves u_ref outside is a spec error naming the constraints section."""
    from gdnmpc_gen.errors import SpecError
    from gdnmpc_gen.spec import load_spec_text
    text = PEND.read_text() + "\nconstraints:\n  u_min: [-2]\n  u_max: [2]\n"
    model = load_spec_text(text, "pn.yaml")
    assert model.limits.u_max == (2.0,) and program.build(model).kernel("newton_control")
    with pytest.raises(SpecError) as e:
        load_spec_text(text.replace("u_max: [2]", "u_max: [1]"), "pn.yaml")
    assert e.value.key == "constraints" and "u_ref" in str(e.value)
