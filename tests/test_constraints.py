"""State constraints with algorithm newton (docs/constraints.md): the converged penalised
TPBVP against IPOPT's solution of the same OCP, the closed loop's violation computed here
from the states, the reported `violation` field, generated C under gcc and clang."""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import buildcache
from gdnmpc_gen import program as program_mod, spec as spec_mod
from gdnmpc_gen.emit import cbuild
from gdnmpc_gen.validate.closed_loop import copy_controller_state
from ir_fixtures import load_module

SPEC = Path(__file__).parent / "specs" / "speed_limited.yaml"
FREE = SPEC.read_text().replace("  x_max: [.inf, vmax]\n  penalty: 50\n  smoothing: 20\n", "  u_min: [-100]\n  u_max: [100]\n")
X0, R = np.array([0.0, 0.0]), np.array([1.0, 0.0])
RHO, BETA, VMAX = 50.0, 20.0, 0.5


def module(text=None):
    out = buildcache.compiled(SPEC, text)
    return out, load_module(out / "python" / f"{spec_mod.load_spec(buildcache.spec_path(out, SPEC)).name}.py")


def ipopt_u0(penalised: bool, N: int = 1000, terminal: float | None = None) -> tuple[float, float]:
    """u(0) and max v of the tracking OCP over T = 1 s: the spec's cost with the penalty
    rho softplus_beta(v - vmax) (or none), trapezoidal collocation with u at the nodes."""
    T = 1.0
    h = T / N
    X, U = ca.SX.sym("X", 2, N + 1), ca.SX.sym("U", N + 1)
    f = lambda x, u: ca.vertcat(x[1], u)  # noqa: E731

    def L(x, u):
        e = x - R
        run = 0.5 * (10 * e[0] ** 2 + e[1] ** 2 + u ** 2)
        return run + (RHO / BETA * ca.log(1 + ca.exp(BETA * (x[1] - VMAX))) if penalised else 0)
    J, g = 0, [X[:, 0] - X0]
    for k in range(N):
        g.append(X[:, k + 1] - X[:, k] - h / 2 * (f(X[:, k], U[k]) + f(X[:, k + 1], U[k + 1])))
        J += h / 2 * (L(X[:, k], U[k]) + L(X[:, k + 1], U[k + 1]))
    eN = X[:, N] - R
    J += 0.5 * ca.dot(eN, eN)
    if terminal is not None:   # rho softplus_beta(p(T) - terminal)
        J += RHO / BETA * ca.log(1 + ca.exp(BETA * (X[0, N] - terminal)))
    S = ca.nlpsol("s", "ipopt", {"x": ca.vertcat(ca.vec(X), U), "f": J, "g": ca.vertcat(*g)},
                  {"ipopt.print_level": 0, "print_time": False, "ipopt.tol": 1e-12, "ipopt.sb": "yes"})
    w = np.array(S(x0=0, lbg=0, ubg=0)["x"]).ravel()
    Xs = w[:2 * (N + 1)].reshape(N + 1, 2)
    return float(w[2 * (N + 1)]), float(Xs[:, 1].max())


def test_penalised_tpbvp_matches_ipopt_on_the_same_ocp():
    _, mod = module()
    lam, r2 = mod.newton_solve(X0, R, iterations=30)   # the cold start's budget (rho = 100: 3.7 after 30)
    assert r2 < 1e-20
    u0 = -lam[1]                       # u* = -R^-1 G' lam at t = 0
    # trapezoidal collocation's u(0) is first order in 1/N: Richardson over N = 1000, 2000
    (a, vmax_pen), (b, _) = ipopt_u0(True, 1000), ipopt_u0(True, 2000)
    (fa, vmax_free), (fb, _) = ipopt_u0(False, 1000), ipopt_u0(False, 2000)
    want, free = 2 * b - a, 2 * fb - fa
    print(f"u(0): ours {u0:.8f}, IPOPT penalised {want:.8f}, unconstrained {free:.6f}; max v {vmax_pen:.4f} "
          f"(unconstrained {vmax_free:.4f})")
    assert abs(u0 - want) < 2e-5       # (0.0044 before the extrapolation)
    assert abs(free - want) > 0.1      # the constraint changes the solution
    assert vmax_free > VMAX + 0.1 and vmax_pen <= VMAX + 1e-3


def test_terminal_constraint_matches_ipopt():
    """terminal: [p - 0.4]: the weight residual gains the penalty's
    gradient, its Jacobian the Hessian; u(0) against IPOPT's with the same terminal penalty."""
    text = SPEC.read_text().replace("  penalty: 50\n", "  terminal: [p - 0.4]\n  penalty: 50\n")
    assert "terminal:" in text
    _, mod = module(text)
    _, plain = module()
    lam_p, _ = plain.newton_solve(X0, R, iterations=40)
    lam, r2 = mod.newton_solve(X0, R, lam_start=lam_p, iterations=60)   # from the path-only solution
    assert r2 < 1e-20
    (a, _), (b, _) = ipopt_u0(True, 1000, 0.4), ipopt_u0(True, 2000, 0.4)
    want = 2 * b - a
    print(f"u(0) with the terminal constraint: ours {-lam[1]:.8f}, IPOPT {want:.8f}; without {-lam_p[1]:.6f}")
    assert abs(-lam[1] - want) < 2e-5
    assert abs(lam[1] - lam_p[1]) > 0.05


def plant(x, u, Ts):
    """The double integrator's exact flow under a held input."""
    return np.array([x[0] + Ts * x[1] + 0.5 * Ts * Ts * u, x[1] + Ts * u])


def closed_loop(ctrl, steps=600, Ts=0.01):
    x, xs, viol = X0.copy(), [X0.copy()], []
    for _ in range(steps):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")   # a ConvergenceWarning (code 1) is counted, not raised
            u = float(np.asarray(ctrl.step(x, R)).ravel()[0])
        viol.append((getattr(ctrl, "violation", None), max(0.0, x[1] - VMAX)))
        x = plant(x, u, Ts)
        xs.append(x)
    return np.array(xs), viol


def test_closed_loop_holds_the_speed_limit_and_reports_its_violation():
    _, mod = module()
    xs, viol = closed_loop(mod.Controller())
    _, free = module(FREE)
    xf, _ = closed_loop(free.Controller())
    over, over_free = float(np.max(xs[:, 1]) - VMAX), float(np.max(xf[:, 1]) - VMAX)
    print(f"max v - vmax: constrained {over:.3g}, unconstrained {over_free:.3g}; final p {xs[-1, 0]:.6f}")
    assert over <= 1e-3 and over_free > 0.1
    # both settle within 5e-3 in 6 s (2e-4, 1.3e-3 off); the limited loop holds v 0.102 below vmax
    assert abs(xs[-1, 0] - 1.0) < 5e-3 and abs(xf[-1, 0] - 1.0) < 5e-3
    # the field: max(0, v - vmax) of each step's measured state, as computed here
    assert all(abs(a - b) <= 1e-15 for a, b in viol)


#: the speed limit with constraints.multipliers (docs/constraints.md)
MULT = SPEC.read_text().replace("  penalty: 50\n", "  penalty: 50\n  multipliers: true\n")


@pytest.mark.parametrize("multipliers", [False, True])
@pytest.mark.parametrize("cc", ["gcc", "clang"])
def test_c_step_matches_python_and_reports_the_violation(tmp_path, cc, multipliers):
    if shutil.which(cc) is None:
        pytest.skip(f"needs {cc}")
    out, mod = module(MULT if multipliers else None)
    m = spec_mod.load_spec(buildcache.spec_path(out, SPEC))
    lib = cbuild.CModule(cbuild.build_shared(out / "c", m.name, cc=cc, workdir=tmp_path), out / "c", m.name)
    ctl = lib.controller()
    assert lib.controller_init(ctl) == 0
    py = mod.Controller()
    x = np.array([0.0, 0.55])          # above the limit: a violation of 0.05 to report
    for k in range(30):
        copy_controller_state(ctl, py)   # the same state: the same step, to rounding
        rc, u = lib.controller_step(ctl, x, R)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            up = float(np.asarray(py.step(x, R)).ravel()[0])
        # one Newton iteration per sample: a step may end above residual_tolerance (code 1, both
        # say so); 1e-10: the series' sums (C loops, Python np.dot) round apart by ulps and a
        # Newton step amplifies them (1.4e-12 measured)
        # (the multipliers' variant: 1e-8, an unconverged step's shifts move by beta h of its nodes,
        # 8.3e-10 measured)
        tol = 1e-8 if multipliers else 1e-10
        assert rc in (0, 1) and rc == py.status and abs(float(u[0]) - up) <= tol * max(1.0, abs(up))
        assert abs(ctl.violation - max(0.0, x[1] - VMAX)) <= 1e-15 and abs(ctl.violation - py.violation) <= 1e-15
        if multipliers:   # the shifts, C and Python alike
            assert np.max(np.abs(np.array(ctl.mult).ravel() - np.asarray(py.mult).ravel())) <= 1e-7   # beta x ulps of h
        x = plant(x, float(u[0]), 0.01)
    text = cbuild.run_selftest(out / "c", m.name, cc=cc, workdir=tmp_path)
    assert text.strip().splitlines()[-1].endswith(" 0 failed")


def test_multipliers_with_the_input_box_c_matches_python(tmp_path):
    """constraints.multipliers beside the input box (the box_segment shootings take each
    sub-interval's shifts): C (gcc, strict flags) and Python steps from the same state agree
    (2.3e-14 measured), the shifts alike, the C self-test passes, and the closed loop holds
    v <= vmax to 2e-3 (1.1e-3 measured; the plain penalty's 0.398, docs/constraints.md)."""
    if shutil.which("gcc") is None:
        pytest.skip("needs gcc")
    text = MULT.replace("  x_max: [.inf, vmax]\n", "  u_min: [-2]\n  u_max: [2]\n  x_max: [.inf, vmax]\n")
    out, mod = module(text)
    xs, _ = closed_loop(mod.Controller(), steps=400)
    assert float(np.max(xs[:, 1])) - VMAX <= 2e-3 and float(np.max(xs[:, 1])) > VMAX - 0.01
    m = spec_mod.load_spec(buildcache.spec_path(out, SPEC))
    lib = cbuild.CModule(cbuild.build_shared(out / "c", m.name, cc="gcc", workdir=tmp_path), out / "c", m.name)
    ctl, py = lib.controller(), mod.Controller()
    assert lib.controller_init(ctl) == 0
    x = np.array([0.0, 0.55])
    for _ in range(30):
        copy_controller_state(ctl, py)
        rc, u = lib.controller_step(ctl, x, R)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            up = float(np.asarray(py.step(x, R)).ravel()[0])
        assert rc == py.status and abs(float(u[0]) - up) <= 1e-8 * max(1.0, abs(up)) and -2 <= up <= 2
        assert np.max(np.abs(np.array(ctl.mult).ravel() - np.asarray(py.mult).ravel())) <= 1e-7
        x = plant(x, float(u[0]), 0.01)
    assert cbuild.run_selftest(out / "c", m.name, cc="gcc", workdir=tmp_path).strip().splitlines()[-1].endswith(" 0 failed")


def test_multipliers_fall_to_the_floor_where_inactive():
    """constraints.multipliers' update by hand: from rest toward p = 0.05 the speed stays far
    below vmax (h = v - 0.5 < -0.4 at every node, beta h < -8), so each converged step moves
    every shift by the step's bound -0.1 (multiplier_step): 0, -0.1, -0.2, -0.3; with
    multiplier_step 2, to the floor -5: 0, -2, -4, -5."""
    for text, want in ((MULT, [-0.1, -0.2, -0.3]),
                       (MULT.replace("  multipliers: true\n", "  multipliers: true\n  multiplier_step: 2\n"),
                        [-2.0, -4.0, -5.0])):
        _, mod = module(text)
        c = mod.Controller()
        seen = []
        for _ in range(3):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                c.step(X0, np.array([0.05, 0.0]))
            assert c.status == 0
            m = np.asarray(c.mult).ravel()
            seen.append((float(m.min()), float(m.max())))
        assert all(abs(lo - w) < 1e-14 and abs(hi - w) < 1e-14 for (lo, hi), w in zip(seen, want)), seen


def test_program_has_the_penalty_as_function_statements():
    m = spec_mod.load_spec(SPEC)
    p = program_mod.build(m)
    kinds = {s.kind for s in p.kernel("newton_series").body if hasattr(s, "kind")}
    assert "tanh" in kinds
    assert [f.var.name for f in p.state].count("violation") == 1


def test_quaternion_holds_q1_limit_over_the_papers_manoeuvre(tmp_path):
    """bench/constraints_quaternion.py's case, the first 0.6 s (q1_ref rises to 0.47): the
    study's ours-newton with |q1| <= 0.3 (K = 4) holds it to 1e-3, computed here from the
    closed loop's states, with the plain penalty (rho 1e4, beta 200) and with
    constraints.multipliers (rho 1e5, beta 200, floor 5); the same loop without the bounds
    reaches 0.47. "Elsewhere" (docs/constraints.md), the approach before the bound is reached
    ([0, 0.122 s): |q1_ref| <= 0.3 until 0.152 s, less the 30 ms look-ahead), against the
    unconstrained loop over the same samples from the same start: the multipliers' error
    exceeds it by < 5 % of its size at every sample (3.4e-6 of 1.9e-4 measured), the plain
    penalty's by 26 % (its bias rho sigma(beta h) where inactive)."""
    import sys
    import yaml
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
    import quadrotor_study as S
    from gdnmpc_gen.compiler import compile_spec
    peaks, errs = {}, {}
    box = {"x_min": [None, -0.3, None, None], "x_max": [None, 0.3, None, None], "smoothing": 200}
    for label, con in (("free", None), ("limited", dict(box, penalty=1e4)),
                       ("mult", dict(box, penalty=1e5, multipliers=True, multiplier_floor=5))):
        p = S.write_newton_spec(tmp_path / f"{label}.yaml", intervals=4)
        doc = yaml.safe_load(p.read_text())
        doc["name"] = f"quat_{label}"
        doc["controller"].pop("jacobian_order", None)
        if con:
            doc["constraints"] = con
        p.write_text(yaml.safe_dump(doc, sort_keys=False))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")   # the ShootingNote of rho T = 10 at rho 1e5
            compile_spec(p, tmp_path / label)
        cm = cbuild.CModule(cbuild.build_shared(tmp_path / label / "c", doc["name"], workdir=tmp_path / f"b{label}"),
                            tmp_path / label / "c", doc["name"])
        step = S.generated_c(cm, (S.NEWTON_HORIZON, 4))()
        x, peak, err = S.q_ref(0.0), 0.0, []
        for k in range(600):
            if k < 122:
                err.append(float(np.abs(x - S.q_ref(k * 0.001)).max()))
            u = np.asarray(step(k, k * 0.001, x), dtype=float)
            x = S.flow(x, u, 0.001)
            peak = max(peak, abs(float(x[1])))
        peaks[label], errs[label] = peak, np.array(err)
    excess = {k: float((errs[k] - errs["free"]).max() / errs["free"].max()) for k in ("limited", "mult")}
    print(f"max |q1| over 0.6 s: {peaks}; approach error's excess over the free loop's, relative: {excess}")
    assert peaks["limited"] <= 0.3 + 1e-3 and peaks["mult"] <= 0.3 + 1e-3 and peaks["free"] > 0.45
    assert excess["mult"] < 0.05 < 0.2 < excess["limited"]
