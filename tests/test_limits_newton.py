"""Input limits inside algorithm newton (issue 11, docs/limits.md "newton"): the loader,
the piecewise (switched) shooting map against cvodes' flow of the clipped PMP system, its
Jacobian against central differences, the C build, and the done-when closed loop (the
quaternion with |rates| <= 2 rad/s, 50 ms horizon, 0.8 rad step plus a 20 deg kick) in C
and Python."""

from __future__ import annotations

import dataclasses
import math
import shutil

import numpy as np
import pytest

import buildcache
from gdnmpc_gen import algorithms, compiler, interp, program
from gdnmpc_gen.errors import SpecError
from gdnmpc_gen.validate.reference import System, TrackingShooter

from limits_util import SPECS, compile_spec, flow, load_spec, load_spec_text, roll_angle, roll_quaternion

SPEC = SPECS / "quadrotor_newton_limited.yaml"


def rel(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b)))))


# --- the loader -------------------------------------------------------------------------

def test_newton_takes_constraints_with_a_diagonal_r_and_u_ref_inside():
    text = SPEC.read_text()
    assert load_spec_text(text).limits.u_max == (2.0, 2.0, 2.0)
    with pytest.raises(SpecError) as info:
        load_spec_text(text.replace("R: [10, 15, 20]", "R: [[10, 1, 0], [1, 15, 0], [0, 0, 20]]"))
    assert info.value.key == "constraints" and "diagonal cost.R" in str(info.value)
    with pytest.raises(SpecError) as info:
        load_spec_text(text.replace("  Q: [1, 1, 1, 1]", "  Q: [1, 1, 1, 1]\n  u_ref: [0, 2.5, 0]"))
    assert info.value.key == "constraints" and "u_ref" in str(info.value) and "2.5" in str(info.value)


# --- the switched shooting map ------------------------------------------------------------

@pytest.fixture(scope="module")
def quad():
    model = load_spec(SPEC)
    P = program.build(model)
    S = System.from_model(model).truncated(list(P.x_bar), model.taylor_order)
    return model, P, S


def _shoot(P, x0, lam0, r):
    code, out = interp.run_procedure(P, algorithms.newton_jacobian_procedure(P), x0=x0, lam0=lam0, r=r,
                                     uref=np.zeros(P.nu))
    assert code == 0
    return out


def _switches(S, sh, x0, lam0, T, lo, hi, n=400):
    """Switches of the active set along cvodes' trajectory (the reference's own u)."""
    free = sh.u_fun
    states, z = [], np.concatenate([x0, lam0])
    for _ in range(n):
        v = np.array(free(z[:S.n], z[S.n:])).reshape(-1)   # the clipped u (CasADi)
        states.append(tuple((v >= hi - 1e-12).astype(int) - (v <= lo + 1e-12).astype(int)))
        z, _ = sh.flow(z[:S.n], z[S.n:], T / n)
    return sum(a != b for a, b in zip(states, states[1:]))


# (x0, lam0, r): the largest demand starts at 2.03 rad/s (a seeded search over random
# lam0 scaled to it, kept where cvodes' trajectory switches: 1 and 2 switches within the
# 50 ms), and one with the roll demand at 25 rad/s, saturated throughout
CASES = [
    (np.array([0.99627315, 0.00216555, 0.05032187, -0.07002018]),
     np.array([25.48374773, 39.91723246, -42.8768952, 42.03994805]), np.array([0.96748614, 0.25292404, 0.0, 0.0])),
    (np.array([0.99858597, 0.03772472, 0.00419387, -0.03721989]),
     np.array([53.55638875, -36.29221318, 59.29964607, 31.37413598]), np.array([0.99651132, -0.08345768, 0.0, 0.0])),
    (np.array([1.0, 0.0, 0.0, 0.0]), np.array([0.0, -500.0, 0.0, 0.0]), roll_quaternion(0.8)),
]
SWITCHES = (1, 2, 0)


@pytest.mark.parametrize("case", range(len(CASES)))
def test_switched_shooting_map_matches_cvodes_with_the_clipped_minimiser(quad, case):
    """x(T), lam(T) of the generated shooting map (series split at each switch of the
    active set) against cvodes on the truncated tracking PMP system with u* = clip(u_ref -
    R^-1 G~' lam) (CasADi fmin/fmax, tolerances 1e-13), over the whole 50 ms horizon."""
    model, P, S = quad
    x0, lam0, r = CASES[case]
    lo, hi = np.full(3, -2.0), np.full(3, 2.0)
    sh = TrackingShooter(S, r, np.zeros(3), "weight", u_min=lo, u_max=hi)
    T = P.setting("horizon")
    zf, _ = sh.flow(x0, lam0, T)
    out = _shoot(P, x0, lam0, r)
    # measured: 4.5e-13 .. 1.0e-12 (the series of order 8 over 50 ms, restarted at switches)
    assert rel(out["xT"], zf[:4]) < 1e-9
    assert rel(out["lT"], zf[4:]) < 1e-9
    # the fallback (no split: the active set of the segment start over the whole segment)
    # is off by 2.5e-5 .. 3.6e-5 where the case switches
    P0 = dataclasses.replace(P, settings=tuple((k, 0 if k == "switches" else v) for k, v in P.settings))
    off = rel(_shoot(P0, x0, lam0, r)["lT"], zf[4:])
    assert (off > 1e-6) if SWITCHES[case] else (off < 1e-9)
    assert _switches(S, sh, x0, lam0, T, lo, hi) == SWITCHES[case]   # the case does switch


@pytest.mark.parametrize("case", range(len(CASES)))
def test_jacobian_through_the_switches_matches_central_differences(quad, case):
    """u* is continuous across a switch, so the chained tangent block (a saturated input's
    tangent 0, no jump term) is d res / d lam0: against central differences of the
    generated residual (step 1e-5 relative)."""
    model, P, S = quad
    x0, lam0, r = CASES[case]
    out = _shoot(P, x0, lam0, r)
    J = out["jac"].reshape(4, 4)
    fd = np.zeros((4, 4))
    for j in range(4):
        e = np.zeros(4)
        e[j] = 1e-5 * max(1.0, abs(lam0[j]))
        fd[:, j] = (_shoot(P, x0, lam0 + e, r)["res"] - _shoot(P, x0, lam0 - e, r)["res"]) / (2 * e[j])
    # measured 1.1e-9 .. 8.9e-9 relative to the largest entry (central differences: O(e^2)
    # plus rounding / e)
    assert np.max(np.abs(J - fd)) < 1e-6 * np.max(np.abs(fd))
    if case == 2:   # everything at a bound: x(T) does not depend on lam0, J = dlam(T)/dlam0 regular
        assert np.linalg.cond(J) < 10.0


def test_c_is_deterministic_allocation_free_and_its_selftest_passes_in_double_and_float(tmp_path):
    from gdnmpc_gen.emit import cbuild
    from test_sanitizers import ALLOC, mutable_file_scope_objects
    # b: the run's shared build (another process, under pytest-xdist, may have made it)
    a, b = tmp_path / "a", buildcache.compiled(SPEC)
    compiler.compile_spec(SPEC, a)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files and all((a / f).read_bytes() == (b / f).read_bytes() for f in files)
    stem = "quadrotor_newton_limited"
    src = (a / "c" / f"{stem}.c").read_text()
    assert not ALLOC.search(src) and mutable_file_scope_objects(src) == []
    for cc in ("gcc", "clang"):
        if shutil.which(cc) is None:
            continue
        out = cbuild.run_selftest(a / "c", stem, cc=cc, use_float=False, workdir=tmp_path / "w")
        assert out.strip().endswith(" 0 failed"), out
        # float: builds with -Werror and every newton check passes; the offline_init case
        # (Algorithm 1, not newton) does not: with Q_f = 1e4 its converged lam is set by
        # float rounding (lam moves by mu M Q_f (x_f - x_t), x_f - x_t carries 6e-8 of
        # rounding), 2e-3 relative off double (docs/limits.md, newton: left)
        with pytest.raises(cbuild.EmitError) as info:
            cbuild.run_selftest(a / "c", stem, cc=cc, use_float=True, workdir=tmp_path / "w")
        fails = [ln for ln in str(info.value).splitlines() if ln.startswith("FAIL")]
        assert fails and all(ln.startswith("FAIL offline_init_ex lam[") for ln in fails), fails


# --- the done-when closed loop -------------------------------------------------------------

STEP, KICK = 0.8, math.radians(20)
KICK_AT, STEPS = 1500, 3000      # Ts = 1 ms: kick at 1.5 s, 3 s in all


def quaternion_run(g, steps=STEPS, kick_at=KICK_AT, nan_at=(), x0=None, disturb=None):
    """Python and C side by side on the exact kinematics (quadrotor_demo.flow: the closed
    form, checked against cvodes in test_closed_loop), input held per sample: a 0.8 rad roll
    step from the identity, a 20 deg roll kick at kick_at (the flow of 20 deg / Ts over
    one Ts). Samples in nan_at measure NaN: both must refuse them (C -1, Python
    ValueError) and leave the controller unchanged; the last input is held. disturb(k):
    body rates the plant adds to the input at sample k (None: none)."""
    Ts = g.py.SAMPLE_TIME
    xr = roll_quaternion(STEP)
    ctl = g.py.Controller()
    cc = g.c.controller()
    assert g.c.controller_init(cc) == 0
    x = np.array([1.0, 0.0, 0.0, 0.0]) if x0 is None else np.array(x0, dtype=float)
    u = np.zeros(3)
    err, us, diff, failed, refused, unconverged = [], [], 0.0, 0, 0, []
    for k in range(steps):
        if k == kick_at:
            x = flow(x, (KICK / Ts, 0.0, 0.0), Ts)
        if k in nan_at:
            bad = np.array([math.nan, 0.0, 0.0, 0.0])
            with pytest.raises(ValueError):
                ctl.step(bad, xr)
            rc, _ = g.c.controller_step(cc, bad, xr)
            refused += rc == -1
        else:
            u = ctl.step(x, xr)
            rc, uc = g.c.controller_step(cc, x, xr)
            assert rc == ctl.status   # C and Python tell the same
            failed += rc < 0
            if rc == 1:   # NOT_CONVERGED: its own list, each test says where it may happen
                unconverged.append(k)
            diff = max(diff, float(np.max(np.abs(u - uc))))
            if k % 50 == 0:   # input_at: the first piece's series, clamped (inside the box)
                ua = ctl.input_at(0.5 * Ts)
                rc, uac = g.c.controller_input_at(cc, 0.5 * Ts)
                assert rc == 0 and np.max(np.abs(ua)) <= 2.0 and np.max(np.abs(uac)) <= 2.0
                diff = max(diff, float(np.max(np.abs(ua - uac))))
        us.append(u)
        x = flow(x, u if disturb is None else u + disturb(k), Ts)
        err.append(float(np.max(np.abs(x - xr))))
    return dict(err=np.array(err), u=np.array(us), diff=diff, failed=failed, refused=refused,
                roll=roll_angle(x), unconverged=unconverged)


@pytest.fixture(scope="module")
def gen(tmp_path_factory):
    return compile_spec(tmp_path_factory, "quadrotor_newton_limited")


def test_done_when_step_and_kick_inside_the_box_and_settles(gen):
    run = quaternion_run(gen)
    # max |u| <= 2 exactly (the bound itself is reached: the step saturates p)
    assert np.max(np.abs(run["u"])) <= 2.0
    assert np.max(np.abs(run["u"])) == 2.0
    # no failed step; C == Python (measured bit-equal here; the Cauchy products are np.dot
    # in Python, a loop in C, so 1e-12 of the 2 rad/s range is what is asserted)
    assert run["failed"] == 0 and run["diff"] <= 2e-12
    # the kick's own sample does not converge in one Newton step (|res| 1.1e3 against the
    # automatic 1e2, bench/newton_targets.py) and says so; every other sample converges
    assert run["unconverged"] == [KICK_AT]
    # a pure roll moves at p <= 2 rad/s: 0.8 rad needs >= 0.4 s, and p saturates before it
    assert np.sum(run["u"][:400, 0] == 2.0) > 300
    # settles: measured max |x - x_ref| 2.2e-9 at 1.25 s (before the kick), 3.1e-13 at 3 s
    assert run["err"][KICK_AT - 1] <= 1e-6
    assert run["err"][-1] <= 1e-6
    # the kick saturates p again (at -2), then the loop recovers
    assert np.min(run["u"][KICK_AT:KICK_AT + 50, 0]) == -2.0


def test_nan_burst_is_refused_and_the_loop_recovers(gen):
    """Fault (tests/test_faults.py style): a stuck sensor (NaN) for 0.1 s during the step's
    saturated phase: every NaN sample refused in C and Python, the controller unchanged,
    the last input held, and the loop still settles."""
    burst = range(100, 200)
    run = quaternion_run(gen, steps=1500, kick_at=-1, nan_at=burst)
    assert run["refused"] == len(burst) and run["failed"] == 0 and run["diff"] <= 2e-12
    assert run["unconverged"] == []
    assert np.max(np.abs(run["u"])) <= 2.0
    assert run["err"][-1] <= 1e-6


# --- GRAMPC's CSTR with GRAMPC's bounds, algorithm newton -----------------------------------

X0_GRAMPC = np.array([2020.0, 1070.0, 100.0, 97.1])      # GRAMPC's x0 and xdes
XDES = np.array([1370.0, 950.0, 110.0, 108.6])
CSTR_NEWTON = (
    ("  algorithm: simplified", "  algorithm: newton\n  horizon: 0.005555555555555556   # GRAMPC's 20 s\n"
                                "  terminal: weight"),
    # u_ref: GRAMPC's udes (14.19 1/h, -1113.5 kJ/h), inside the box as the loader asks; R
    # 1e-2 so that the box is active (with R = 1 the inputs stay near u_ref, inside)
    ("  R: [1, 1]", "  R: [1.0e-2, 1.0e-2]\n  u_ref: [14.19, -1.1135]"),
    ("name: cstr_grampc", "name: cstr_grampc_newton"),
)


def test_cstr_newton_stays_inside_grampcs_bounds(tmp_path_factory):
    """0.1 h on cvodes from GRAMPC's x0: every input inside 3 <= q <= 35, -9 <= Qk <= 0
    (C and Python), the lower flow bound active, no failed step."""
    from gdnmpc_gen.validate.reference import plant_integrator
    g = compile_spec(tmp_path_factory, "cstr_grampc", CSTR_NEWTON)
    plant = plant_integrator(System.from_model(g.model), g.py.SAMPLE_TIME)
    ctl = g.py.Controller()
    cc = g.c.controller()
    assert g.c.controller_init(cc) == 0
    x, us, diff, failed = X0_GRAMPC.copy(), [], 0.0, 0
    for _ in range(360):
        u = ctl.step(x, XDES)
        rc, uc = g.c.controller_step(cc, x, XDES)
        failed += rc != 0
        diff = max(diff, float(np.max(np.abs(u - uc))))
        us += [u, uc]
        x = plant(x, uc)
    us = np.array(us)
    assert failed == 0 and np.all(np.isfinite(x))
    assert np.all(us[:, 0] >= 3.0) and np.all(us[:, 0] <= 35.0)
    assert np.all(us[:, 1] >= -9.0) and np.all(us[:, 1] <= 0.0)
    assert np.sum(us[:, 0] == 3.0) > 100          # q at its lower bound for a while
    assert diff <= 1e-9 * 35.0
    # the error falls (measured: cA off by 650 -> 330 mol/m^3 in 0.1 h)
    assert abs(x[0] - XDES[0]) < 0.7 * abs(X0_GRAMPC[0] - XDES[0])


def test_newton_solve_matches_casadi_shooting_of_the_clipped_tpbvp(gen, quad):
    """lam0 of the generated Newton solve (C, iterated to convergence) against CasADi's
    multiple shooting (8 nodes) of the same TPBVP with the clipped minimiser on the
    truncated model, from starts where the solution saturates, to 1e-8 relative (the
    unconstrained case: tests/test_newton.py)."""
    model, P, S = quad
    T = P.setting("horizon")
    r = np.array([1.0, 0.0, 0.0, 0.0])
    lo, hi = np.full(3, -2.0), np.full(3, 2.0)
    starts = [roll_quaternion(0.3), np.array([0.97, 0.1, -0.15, 0.12]) / np.linalg.norm([0.97, 0.1, -0.15, 0.12])]
    saturated = 0
    for x0 in starts:
        rc, lam, res2 = gen.c.newton_solve(x0, r, np.zeros(3), None, 60)
        assert rc == 0 and res2 < 1e-20
        sh = TrackingShooter(S, r, np.zeros(3), "weight", u_min=lo, u_max=hi)
        want, cres = sh.solve(x0, T, segments=8)
        assert cres < 1e-8          # measured 4.5e-9, 2.4e-9: cvodes' error in x(T) times Q_f = 1e4
        # measured: 7.8e-12, 2.6e-12
        assert rel(lam, want) < 1e-8
        u0 = np.array(sh.u_fun(x0, want)).reshape(-1)
        saturated += bool(np.any(np.abs(u0) == 2.0))
    assert saturated == 2      # both solutions start at a bound (p at -2; all three inputs)


def test_saturation_for_half_a_second_then_recovery(gen):
    """Fault: holding at the target, a roll disturbance of -3 rad/s for 0.5 s (t = 0.2 ..
    0.7 s) that the 2 rad/s roll input cannot cancel: p sits at +2 throughout, the roll
    drifts 0.5 rad away; after it ends the loop comes back and settles to <= 1e-6 by 2 s."""
    dist = np.array([-3.0, 0.0, 0.0])
    run = quaternion_run(gen, steps=2000, kick_at=-1, x0=roll_quaternion(STEP),
                         disturb=lambda k: dist if 200 <= k < 700 else 0.0 * dist)
    assert run["failed"] == 0 and run["diff"] <= 2e-12    # measured 5.7e-15
    assert run["unconverged"] == []
    assert np.max(np.abs(run["u"])) <= 2.0
    assert np.all(run["u"][300:700, 0] == 2.0)          # saturated while the disturbance lasts
    assert run["err"][699] > 0.2                       # the drift it could not stop
    assert run["err"][-1] <= 1e-6


def test_selftest_clean_under_asan_ubsan_and_valgrind(tmp_path):
    """The newton-with-limits self-test (its golden steps run the switched shooting map)
    under ASan + UBSan and under valgrind, as tests/test_sanitizers.py does for specs/."""
    import test_sanitizers as ts
    if ts.GCC is None:
        pytest.skip("no gcc")
    out = buildcache.compiled(SPEC)
    name = "quadrotor_newton_limited"
    (tmp_path / "san").mkdir()
    (tmp_path / "vg").mkdir()
    # the 24k-flop tangent kernel exceeds gcc's -g variable-tracking limit (a note on stderr,
    # which the helper refuses): tracking off, nothing else changes
    exe = ts._build_selftest(out / "c", name, tmp_path / "san", ts.SAN_FLAGS + ["-fno-var-tracking-assignments"])
    proc = ts._run(exe, ts.SAN_ENV)
    assert proc.returncode == 0 and not ts.SAN_REPORT.search(proc.stdout + proc.stderr), proc.stderr
    assert ts._selftest_count(proc.stdout) > 10
    if ts.VALGRIND is None:
        return
    exe = ts._build_selftest(out / "c", name, tmp_path / "vg", ts.STRICT + ["-O0", "-g"])
    proc = ts._run(exe, prefix=[ts.VALGRIND, "--error-exitcode=3", "--leak-check=full"])
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "ERROR SUMMARY: 0 errors from 0 contexts (suppressed: 0 from 0)" in proc.stderr, proc.stderr


def test_runtime_parameters_with_a_box():
    """newton with runtime parameters (tests/specs/pendulum_newton_runtime.yaml) and a box
    |tau| <= 1.6: interp's steps stay inside it, and the same steps after set_parameters at
    the spec's own values are unchanged (theta is what the box logic reads)."""
    text = (SPECS / "pendulum_newton_runtime.yaml").read_text() + "\nconstraints:\n  u_min: [-1.6]\n  u_max: [1.6]\n"
    P = program.build(load_spec_text(text, "pnr.yaml"))
    assert {p.name for p in P.procedures} >= {"newton_solve_theta", "controller_set_parameters"}
    a, b = interp.Controller(P), interp.Controller(P)
    code, _ = interp.run_procedure(P, "controller_set_parameters", b.state, p=np.array([v for _, v in P.parameters]))
    assert code == 0
    x, at = np.zeros(2), 0     # the measurement held at rest: the box logic is what is tested
    for _ in range(40):
        ca, ua = a.step(x, np.array([0.3, 0.0]))
        cb, ub = b.step(x, np.array([0.3, 0.0]))
        assert ca == cb == 0 and np.array_equal(ua, ub) and abs(ua[0]) <= 1.6
        at += ua[0] == 1.6
    assert at == 40    # held at rest 0.3 rad below the target: the box is active throughout
