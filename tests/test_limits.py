"""Input limits (spec section `constraints`, docs/limits.md): the loader, the exact box
projection against a brute-force KKT enumeration, conditional integration against a hand
calculation, and the issue's done-when closed loops (the quaternion with |rates| <= 2 rad/s,
GRAMPC's CSTR with GRAMPC's bounds) in C and Python."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

import buildcache
from gdnmpc_gen import interp
from gdnmpc_gen.errors import SpecError
from gdnmpc_gen.validate.reference import System, plant_integrator

from limits_util import SPECS, Generated, compile_spec, flow, load_spec, load_spec_text, roll_angle, roll_quaternion

BASE = """\
name: box
states: [x]
inputs: [u]
parameters: {k: 2}
dynamics:
  F: [0]
  G: [[1]]
cost: {Q: [1], R: [1]}
expansion: {order: 1}
series: {order: 4}
controller: {sample_time: 0.1, step_size: 0.05}
"""   # line 12 is the first after BASE


# --- the loader -------------------------------------------------------------------------

def test_constraints_section_reads_numbers_expressions_and_missing_bounds():
    m = load_spec_text(BASE.replace("inputs: [u]", "inputs: [u, w]").replace("G: [[1]]", "G: [[1, 0]]")
                       .replace("R: [1]", "R: [1, 1]") + "constraints:\n  u_min: [-k/4, null]\n  u_max: [2*k, .inf]\n")
    assert m.limits.u_min == (-0.5, -math.inf) and m.limits.u_max == (4.0, math.inf) and m.limits.anti_windup
    m = load_spec_text(BASE + "constraints:\n  u_max: ['3']\n  anti_windup: false\n")
    assert m.limits.u_min == (-math.inf,) and m.limits.u_max == (3.0,) and not m.limits.anti_windup
    m = load_spec_text(BASE + "constraints:\n  u_min: [-inf]\n  u_max: [+inf]\n")
    assert m.limits.u_min == (-math.inf,) and m.limits.u_max == (math.inf,)
    assert load_spec_text(BASE).limits is None


@pytest.mark.parametrize("section, key, line, fragment", [
    ("  u_min: [1]\n  u_max: [1]\n", "constraints.u_max[0]", 14, "u_min = 1 must be below u_max = 1"),
    ("  u_min: [k]\n  u_max: [1]\n", "constraints.u_max[0]", 14, "u_min = 2 must be below u_max = 1"),
    ("  u_min: [inf]\n", "constraints.u_min[0]", 13, "u_min = inf must be below"),
    ("  u_max: [-inf]\n", "constraints.u_max[0]", 13, "must be below u_max = -inf"),
    ("  u_min: [1, 2]\n", "constraints.u_min", 13, "expected a list of 1 bounds"),
    ("  u_min: [x]\n", "constraints.u_min[0]", 13, "unknown name 'x'"),
    ("  u_min: [1/0]\n", "constraints.u_min[0]", 13, "not finite"),
    ("  anti_windup: 1\n", "constraints.anti_windup", 13, "true or false"),
    ("  u_lim: [1]\n", "constraints.u_lim", 13, "unknown key 'u_lim'"),
])
def test_constraint_errors_name_file_key_and_line(section, key, line, fragment):
    with pytest.raises(SpecError) as info:
        load_spec_text(BASE + "constraints:\n" + section, "box.yaml")
    e = info.value
    assert (e.file, e.key, e.line) == ("box.yaml", key, line), str(e)
    assert fragment in e.reason, e.reason


# --- the box projection (ir.ProjectBox) --------------------------------------------------

def brute_force_projection(W, c, lo, hi):
    """The exact minimiser of (v - c)^T W (v - c) over the box, by enumerating every face:
    each entry free, at lo or at hi; on each face the stationary point solves a linear
    system; the best feasible one is the minimiser (strictly convex)."""
    n = len(c)
    best, best_v = math.inf, None
    for faces in itertools.product((0, -1, 1), repeat=n):
        if any((f < 0 and not np.isfinite(lo[i])) or (f > 0 and not np.isfinite(hi[i])) for i, f in enumerate(faces)):
            continue   # no face at a missing bound
        v = np.where(np.array(faces) < 0, lo, np.where(np.array(faces) > 0, hi, 0.0))
        free = [i for i in range(n) if faces[i] == 0]
        if free:
            fixed = [i for i in range(n) if faces[i] != 0]
            A = W[np.ix_(free, free)]
            b = W[np.ix_(free, free)] @ c[free] - W[np.ix_(free, fixed)] @ (v[fixed] - c[fixed])
            v[free] = np.linalg.solve(A, b)
        if np.all(v >= lo - 1e-12) and np.all(v <= hi + 1e-12):
            val = (v - c) @ W @ (v - c)
            if val < best:
                best, best_v = val, v
    return best_v


def test_projection_is_the_exact_minimiser_over_the_box():
    rng = np.random.default_rng(11)
    for trial in range(300):
        n = 1 + trial % 4
        A = rng.normal(size=(n, n))
        W = A @ A.T + 0.1 * np.eye(n)
        c = rng.normal(scale=3, size=n)
        lo = rng.uniform(-2, 0, n)
        hi = lo + rng.uniform(0.1, 2, n)
        lo[rng.uniform(size=n) < 0.2] = -3.4028234663852886e38   # a missing bound
        got = interp.project_box(W, c, lo, hi)
        want = brute_force_projection(W, c, lo, hi)
        assert np.all(got >= lo) and np.all(got <= hi)
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)
    # diagonal W: the clamp, exactly
    c = np.array([3.0, -5.0, 0.25])
    lo, hi = np.array([-1.0, -1.0, -1.0]), np.array([1.0, 2.0, 1.0])
    assert interp.project_box(np.diag([1.0, 7.0, 3.0]), c, lo, hi).tolist() == [1.0, -1.0, 0.25]


def test_freeze_zeroes_exactly_the_steps_that_push_a_saturated_input_out():
    lo, hi = np.array([-1.0, -1.0, -1.0, -1.0]), np.ones(4)
    v = np.array([1.0, 1.5, -1.2, 0.3])        # at, beyond, beyond the other side, inside
    dv = np.array([0.1, -0.2, -0.3, 5.0])      # out, in, out, out (but v inside)
    got = interp.freeze(np.array([1.0, 2.0, 3.0, 4.0]), v, dv, lo, hi)
    assert got.tolist() == [0.0, 2.0, 0.0, 4.0]


# --- conditional integration on a scalar integrator, by hand -----------------------------

def test_anti_windup_on_an_integrator_matches_the_hand_calculation(tmp_path_factory):
    """xdot = u, |u| <= 1, R = Q_f = 1, mu = 0.05: d = M Q_f e = e, lam <- lam + mu e,
    u = clamp(-lam). With anti-windup lam stops once -lam >= 1 and the step pushes out."""
    text = BASE + "constraints:\n  u_min: [-1]\n  u_max: [1]\n"
    gens = {}
    for aw in ("true", "false"):
        path = tmp_path_factory.mktemp("integrator_" + aw) / "box.yaml"
        path.write_text(text + f"  anti_windup: {aw}\n")
        from limits_util import Generated
        gens[aw] = Generated(path, path.parent / "out")
    mu, Ts, r = 0.05, 0.1, 10.0
    # by hand: x0 = 0; step 1: lam = -0.5, u = 0.5; x = 0.05; step 2: lam = -0.5 - 0.05*9.95;
    # step 3 (demand 0.9975 < 1: integrates): lam = l2 - 0.05 (10 - x2), u = 1; then frozen.
    l1 = -mu * r
    x1 = Ts * 0.5
    l2 = l1 - mu * (r - x1)
    x2 = x1 + Ts * (-l2)
    l3 = l2 - mu * (r - x2)
    for aw, g in gens.items():
        ctl = g.py.Controller()
        cc = g.c.controller()
        assert g.c.controller_init(cc) == 0
        x, lam_hand = 0.0, 0.0
        for k in range(40):
            u = ctl.step([x], [r])
            rc, uc = g.c.controller_step(cc, [x], [r])
            assert rc == 0 and uc.tolist() == u.tolist()
            lam_hand = lam_hand + mu * (x - r) if (aw == "false" or k < 3) else lam_hand
            assert ctl.lam[0] == pytest.approx(lam_hand, rel=1e-14)
            assert u[0] == min(1.0, -lam_hand)
            x += Ts * u[0]
        if aw == "true":
            assert ctl.lam[0] == pytest.approx(l3, rel=1e-14) and -l3 > 1.0
        else:
            assert ctl.lam[0] < -15          # wound up: about sum of the errors times mu
        # the error reverses: how long does the input stay saturated?
        r2 = x - 5.0
        sat = 0
        for _ in range(200):
            u = ctl.step([x], [r2])
            if u[0] < 1.0:
                break
            sat += 1
            x += Ts * u[0]
        if aw == "true":
            # v = -l3 = 1.49...: the first reversed step already integrates, leaving
            # saturation after ceil((-l3 - 1) / (mu * |e|)) steps with |e| about 5
            assert sat <= math.ceil((-l3 - 1.0) / (mu * 4.9))
        else:
            assert sat > 40


# --- done-when: the quaternion with |p|, |q|, |r| <= 2 rad/s ------------------------------

STEP = 0.8                # rad, roll step from the identity
KICK_AT, KICK = 3000, math.radians(20)
STEPS = 6000              # 6 s at Ts = 1 ms


def _quaternion_run(g, steps=STEPS):
    """Python and C side by side on the exact kinematics: a 0.8 rad roll step, a 20 degree
    roll kick at t = 3 s (the demo's kick: the flow of 20 deg / Ts over one Ts)."""
    Ts = g.py.SAMPLE_TIME
    xr = roll_quaternion(STEP)
    ctl = g.py.Controller()
    cc = g.c.controller()
    assert g.c.controller_init(cc) == 0
    x = np.array([1.0, 0.0, 0.0, 0.0])
    rolls, us, diff = [], [], 0.0
    for k in range(steps):
        if k == KICK_AT:
            x = flow(x, (KICK / Ts, 0.0, 0.0), Ts)
        u = ctl.step(x, xr)
        rc, uc = g.c.controller_step(cc, x, xr)
        assert rc == 0, f"failed C step at {k}"
        diff = max(diff, float(np.max(np.abs(u - uc))))
        us.append(u)
        x = flow(x, u, Ts)
        rolls.append(roll_angle(x))
    return np.array(rolls), np.array(us), diff


@pytest.fixture(scope="module")
def quad_runs(tmp_path_factory):
    aw = compile_spec(tmp_path_factory, "quadrotor_limited")
    naw = compile_spec(tmp_path_factory, "quadrotor_limited",
                       (("  u_max: [2, 2, 2]\n", "  u_max: [2, 2, 2]\n  anti_windup: false\n"),
                        ("name: quadrotor_limited", "name: quadrotor_limited_naw")))
    return {"aw": _quaternion_run(aw), "naw": _quaternion_run(naw)}


def test_quaternion_step_and_kick_respect_the_rate_limits_exactly(quad_runs):
    for key in ("aw", "naw"):
        rolls, us, diff = quad_runs[key]
        assert np.max(np.abs(us)) == 2.0      # reaches the bound, never beyond (C and Python equal)
        assert diff == 0.0
        assert np.all(np.isfinite(rolls))
    # a pure roll moves at the roll rate p <= 2 rad/s: roll(t) <= 2 t, so 0.8 rad takes 0.4 s
    rolls, us, _ = quad_runs["aw"]
    t = 0.001 * np.arange(1, KICK_AT + 1)
    assert np.all(rolls[:KICK_AT] <= 2.0 * t + 1e-12) and rolls[399] < STEP
    assert np.sum(us[:400, 0] == 2.0) > 100


def test_anti_windup_cuts_the_overshoot_and_stays_bounded(quad_runs):
    r_aw, u_aw, _ = quad_runs["aw"]
    r_naw, u_naw, _ = quad_runs["naw"]
    over_aw = float(np.max(r_aw[:KICK_AT]) - STEP)
    over_naw = float(np.max(r_naw[:KICK_AT]) - STEP)
    # measured: 0.174 rad with anti-windup, 0.716 rad without (lam winds up while p = 2)
    assert over_aw < 0.2 and over_naw > 0.6 and over_aw < over_naw / 3
    # time in saturation before the kick: 8.6 % against 31.7 % of the run
    sat_aw = float(np.mean(np.abs(u_aw[:, 0]) == 2.0))
    sat_naw = float(np.mean(np.abs(u_naw[:, 0]) == 2.0))
    assert sat_aw < 0.1 < 0.3 < sat_naw
    # bounded after the kick (the undamped loop oscillates, interface.md section 5)
    assert float(np.max(np.abs(r_aw[KICK_AT:] - STEP))) < 0.35
    assert abs(r_aw[-1] - STEP) < 0.02


# --- full R, series input: the exact projection in the step and in input_at --------------

def test_full_r_series_projects_exactly_and_c_python_interp_agree(tmp_path_factory):
    g = compile_spec(tmp_path_factory, "quadrotor_full_r")
    P = g.program
    W = np.array(load_spec(SPECS / "quadrotor_full_r.yaml").R, dtype=float)
    lo, hi = np.array([-1.5, -3.0, -np.inf]), np.array([1.5, np.inf, 1.0])
    assert g.py.U_MIN == (-1.5, -3.0, -math.inf) and g.py.U_MAX == (1.5, math.inf, 1.0)
    ctl, ic = g.py.Controller(), interp.Controller(P)
    cc = g.c.controller()
    assert g.c.controller_init(cc) == 0
    Ts = g.py.SAMPLE_TIME
    xr = np.array([math.cos(0.6), 0.0, math.sin(0.6) * 0.6, math.sin(0.6) * 0.8])
    x = np.array([1.0, 0.0, 0.0, 0.0])
    active = 0
    for k in range(1500):
        u = ctl.step(x, xr)
        code, ui = ic.step(x, xr)
        rc, uc = g.c.controller_step(cc, x, xr)
        assert code == 0 and rc == 0
        np.testing.assert_allclose(u, ui, rtol=0, atol=1e-15)
        np.testing.assert_allclose(uc, ui, rtol=0, atol=1e-15)
        # the held input is the R-metric projection of the mean of the series u(t)
        mean = sum(ctl.coef[j] * Ts ** j / (j + 1) for j in range(ctl.coef.shape[0]))
        np.testing.assert_allclose(u, brute_force_projection(W, mean, lo, hi), atol=1e-12)
        active += int(np.any(u == lo) or np.any(u == hi))
        if k % 100 == 0:
            for t in np.linspace(0.0, Ts, 5):
                ut = ctl.input_at(t)
                assert np.all(ut >= lo) and np.all(ut <= hi)
                rc, utc = g.c.controller_input_at(cc, t)
                np.testing.assert_allclose(utc, ut, atol=1e-15)
        x = flow(x, u, Ts)
    assert active > 50   # the bounds were active for a while, the projection was exercised


# --- done-when: GRAMPC's CSTR with GRAMPC's bounds ----------------------------------------

X0_GRAMPC = np.array([2020.0, 1070.0, 100.0, 97.1])      # GRAMPC's x0 and xdes
XDES = np.array([1370.0, 950.0, 110.0, 108.6])
SCALE = np.array([500.0, 500.0, 50.0, 50.0])             # GRAMPC's xScale


def _cstr_run(g, hours=0.4):
    plant = plant_integrator(System.from_model(g.model), g.py.SAMPLE_TIME, abstol=1e-8, reltol=1e-10)
    ctl = g.py.Controller()
    cc = g.c.controller()
    assert g.c.controller_init(cc) == 0
    x = X0_GRAMPC.copy()
    us, errs = [], []
    for _ in range(int(round(hours / g.py.SAMPLE_TIME))):
        u = ctl.step(x, XDES)
        rc, uc = g.c.controller_step(cc, x, XDES)
        assert rc == 0 and np.array_equal(u, uc)
        us.append(u)
        x = plant(x, u)
        errs.append((x - XDES) / SCALE)
    return np.array(us), np.array(errs)


def test_cstr_inputs_stay_inside_grampcs_bounds(tmp_path_factory):
    aw = compile_spec(tmp_path_factory, "cstr_grampc")
    naw = compile_spec(tmp_path_factory, "cstr_grampc", (("  u_max: [35, 0]\n", "  u_max: [35, 0]\n  anti_windup: false\n"),))
    us, errs = _cstr_run(aw)
    assert us[:, 0].min() >= 3.0 and us[:, 0].max() <= 35.0
    assert us[:, 1].min() >= -9.0 and us[:, 1].max() <= 0.0
    assert us[:, 0].min() == 3.0 and us[:, 1].max() == 0.0      # both bounds were hit
    assert float(np.max(np.abs(errs[-1]))) < 0.02                 # reaches GRAMPC's setpoint
    us_n, errs_n = _cstr_run(naw)
    assert us_n[:, 0].min() >= 3.0 and us_n[:, 0].max() <= 35.0 and us_n[:, 1].min() >= -9.0
    # without anti-windup lam winds up while q sits at 3: cA undershoots by 0.37 scaled
    # units (185 mol/m^3) at t = 0.2 h where the anti-windup run is 0.04 above
    assert errs_n[int(0.2 / aw.py.SAMPLE_TIME) - 1, 0] < -0.3
    assert abs(errs[int(0.2 / aw.py.SAMPLE_TIME) - 1, 0]) < 0.1


# --- validate with bounds -----------------------------------------------------------------

def test_validate_closed_loop_and_nmpc_take_the_box(tmp_path_factory):
    """A roll reference 1.2 sin(4 t) asks for rates up to 2.4 rad/s; the box is 2: both the
    generated controller and the IPOPT NMPC saturate and neither leaves the box."""
    from gdnmpc_gen.validate import checks
    from gdnmpc_gen.validate.limits import bound_figures
    from gdnmpc_gen.validate.nmpc import NMPC
    g = compile_spec(tmp_path_factory, "quadrotor_limited", (
        ("    - cos(0.15*sin(2*t))\n    - sin(0.15*sin(2*t))", "    - cos(0.6*sin(4*t))\n    - sin(0.6*sin(4*t))"),
        ("  duration: 1.0", "  duration: 0.5")))
    mpc = NMPC.for_model(g.model)
    assert mpc.u_min.tolist() == [-2.0] * 3 and mpc.u_max.tolist() == [2.0] * 3
    ctx = checks.Context(model=g.model, py=g.py, samples=1)
    r = checks.check_closed_loop(ctx)
    f = r["figures"]
    assert f["max_bound_violation"] == 0.0 and f["nmpc_max_bound_violation"] == 0.0
    assert f["saturation_time_s"] > 0.02 and f["nmpc_saturation_time_s"] > 0.02
    # the figures by hand on a made-up run: one sample 0.5 beyond, two at a bound
    hand = bound_figures([[0.0, 2.5], [2.0, 0.0], [-2.0, 0.0], [0.1, 0.1]],
                         (np.array([-2.0, -2.0]), np.array([2.0, 2.0])), 0.01)
    assert hand == {"max_bound_violation": 0.5, "saturation_time_s": 0.03}


def test_bounds_may_be_runtime_parameters(tmp_path_factory):
    """u_max = umax * k / 2 with umax a runtime parameter (k = 2 compile time): the box
    follows set_parameters in C and Python; a step to a far reference saturates at it."""
    text = (BASE.replace("parameters: {k: 2}", "parameters:\n  k: 2\n  umax: {value: 1.0, runtime: true}")
            + "constraints:\n  u_min: [-umax]\n  u_max: [umax*k/2]\n")
    path = tmp_path_factory.mktemp("runtime_box") / "box.yaml"
    path.write_text(text)
    g = Generated(path, path.parent / "out")
    assert g.model.limits.u_max == (1.0,)
    ctl = g.py.Controller()
    cc = g.c.controller()
    assert g.c.controller_init(cc) == 0
    for values, want in (([1.0], 1.0), ([0.3], 0.3), ([2.5], 2.5)):
        if values != [1.0]:
            ctl.set_parameters(values)
            assert g.c.controller_set_parameters(cc, values) == 0
        for _ in range(60):   # lam keeps integrating only until the demand reaches the bound
            u = ctl.step([0.0], [100.0])
            rc, uc = g.c.controller_step(cc, [0.0], [100.0])
            assert rc == 0 and uc.tolist() == u.tolist()
        assert u[0] == want
        assert ctl.step([0.0], [-100.0])[0] >= -values[0]
    # an empty box (umax = -1: u_min = 1 > u_max = -1) is refused, nothing changes
    p_before = bytes(memoryview(cc))
    assert g.c.controller_set_parameters(cc, [-1.0]) == -4 and bytes(memoryview(cc)) == p_before
    with pytest.raises(ValueError, match="u_min < u_max"):
        ctl.set_parameters([-1.0])
    assert ctl.p.tolist() == [2.5]


# --- the generated C with limits: strict compilers, both precisions, no globals, bytes ----

LIMIT_SPECS = ("quadrotor_limited", "quadrotor_full_r", "tanks_limited", "cstr_grampc", "box_runtime")


@pytest.mark.parametrize("stem", LIMIT_SPECS)
def test_limited_c_is_strict_c99_in_both_precisions_and_deterministic(stem, tmp_path):
    """The self-test (golden vectors from interp: the clamped or projected steps) passes
    under gcc and clang, double and float, -std=c99 -Wall -Wextra -Werror -pedantic; no
    allocation, no mutable file-scope object; compiling twice gives the same bytes."""
    import shutil

    from gdnmpc_gen import compiler
    from gdnmpc_gen.emit import cbuild
    from test_sanitizers import ALLOC, mutable_file_scope_objects
    # b: the run's shared build (another process, under pytest-xdist, may have made it)
    a, b = tmp_path / "a", buildcache.compiled(SPECS / f"{stem}.yaml")
    compiler.compile_spec(SPECS / f"{stem}.yaml", a)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files and all((a / f).read_bytes() == (b / f).read_bytes() for f in files)
    src = (a / "c" / f"{stem}.c").read_text()
    assert not ALLOC.search(src) and mutable_file_scope_objects(src) == []
    for cc in ("gcc", "clang"):
        if shutil.which(cc) is None:
            continue
        # the CSTR in float: its kernels (states ~1e3, coefficients ~1e12, samples x-bar +- 0.5)
        # lose 1e-4 relative to cancellation in 24 bits, beyond the self-test's float
        # tolerance; nothing to do with the limits, so double only there
        for use_float in (False, True) if stem != "cstr_grampc" else (False,):
            out = cbuild.run_selftest(a / "c", stem, cc=cc, use_float=use_float, workdir=tmp_path / "w")
            assert out.strip().endswith(" 0 failed"), out


def test_a_constant_reference_must_be_held_inside_the_box(tmp_path):
    """The tanks at (0.55, 0.45) m are held by u1 = a1 sqrt(2 g h1) / k1 = 2.628 V (by hand:
    4e-4 * sqrt(2 * 9.81 * 0.55) / 5e-4): a box with u1 <= 2.5 cannot hold the reference."""
    text = (SPECS / "tanks_limited.yaml").read_text()
    u1 = 4e-4 * math.sqrt(2 * 9.81 * 0.55) / 5e-4
    assert load_spec_text(text).limits.u_max == (3.0, 3.0)
    with pytest.raises(SpecError) as info:
        load_spec_text(text.replace("  u_max: [3, 3]", "  u_max: [2.5, 3]"), "t.yaml")
    e = info.value
    assert e.key == "constraints" and e.line == text.splitlines().index("constraints:") + 1
    assert f"u1 = {u1:.6g}, outside [0, 2.5]" in e.reason
    # a time-varying reference may ask for more than the box (validate reports it)
    quad = (SPECS / "quadrotor_limited.yaml").read_text().replace("[2, 2, 2]", "[0.01, 0.01, 0.01]")
    assert load_spec_text(quad.replace("[-2, -2, -2]", "[-0.01, -0.01, -0.01]")).limits is not None


def test_constraints_section_never_tracebacks_on_hostile_entries():
    """Seeded fuzz of the constraints section: any entry text ends in a model or in the
    tool's own SpecError, never another exception."""
    from hypothesis import HealthCheck, given, seed, settings
    from hypothesis import strategies as st
    from gdnmpc_gen.errors import GdnmpcError

    atoms = st.sampled_from(["1", "-1", "k", "x", "inf", "-inf", ".inf", "null", "~", "nan", ".nan", "1/0",
                             "1e400", "-1e400", "sqrt(-1)", "log(0)", "k**k**k", "[1]", "{a: 1}", "true",
                             "'2'", "!!python/object:os.system", "&a 1", "*a", "u", "pi", "exp(k)"])
    entry = st.one_of(atoms, st.text(alphabet="0123456789+-*/().ekinfu ", max_size=12))

    @seed(11)
    @settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck))
    @given(st.lists(entry, min_size=0, max_size=2), st.lists(entry, min_size=0, max_size=2),
           st.sampled_from(["", "  anti_windup: true\n", "  anti_windup: maybe\n"]))
    def fuzz(lo, hi, aw):
        text = BASE + "constraints:\n"
        text += f"  u_min: [{', '.join(lo)}]\n" if lo else ""
        text += f"  u_max: [{', '.join(hi)}]\n" if hi else ""
        text += aw or ("" if lo or hi else "  anti_windup: false\n")
        try:
            m = load_spec_text(text)
        except GdnmpcError:
            return
        assert all(a < b for a, b in zip(m.limits.u_min, m.limits.u_max))

    fuzz()


@pytest.mark.parametrize("stem", LIMIT_SPECS)
def test_limited_selftest_is_clean_under_asan_ubsan_and_valgrind(stem, tmp_path):
    """The self-test's controller steps run the clamp, ProjectBox (quadrotor_full_r) and
    Freeze; ASan + UBSan for every limit spec, valgrind for the full-R one."""
    import shutil

    import test_sanitizers as ts
    if ts.GCC is None:
        pytest.skip("gcc not installed")
    out = buildcache.compiled(SPECS / f"{stem}.yaml")   # read only: the builds go to tmp_path
    exe = ts._build_selftest(out / "c", stem, tmp_path, ts.SAN_FLAGS)
    proc = ts._run(exe, ts.SAN_ENV)
    assert proc.returncode == 0 and not ts.SAN_REPORT.search(proc.stdout + proc.stderr), proc.stderr
    assert ts._selftest_count(proc.stdout) > 10
    if stem == "quadrotor_full_r" and shutil.which("valgrind"):
        (tmp_path / "vg").mkdir()
        exe = ts._build_selftest(out / "c", stem, tmp_path / "vg", ts.STRICT + ["-O0", "-g"])
        proc = ts._run(exe, prefix=[ts.VALGRIND, "--error-exitcode=3", "--leak-check=full"])
        assert proc.returncode == 0 and "ERROR SUMMARY: 0 errors from 0 contexts" in proc.stderr, proc.stderr
