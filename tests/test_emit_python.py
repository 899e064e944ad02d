"""The generated Python module against the IR interpreter (and closed forms)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from gdnmpc_gen import compiler, emit, interp
from ir_fixtures import (PROGRAMS, SPEC_ALT_KEYS, SPEC_KEYS, assert_close, kernel, linear_matrices, load_module, program_for,
                         random_program, interp_offline, interp_steps, reference_values)

FIXTURES = sorted(PROGRAMS)
ALL = FIXTURES + SPEC_KEYS  # hand-built programs, then every spec in specs/


class _Modules(dict):
    def __init__(self, factory):
        super().__init__()
        self.factory = factory

    def __missing__(self, key):
        program = program_for(key)
        d = self.factory.mktemp(key.replace(":", "_"))
        compiler.write_atomic(emit.render(program), d / "out")
        self[key] = load_module(d / "out" / "python" / f"{program.name}.py")
        return self[key]


@pytest.fixture(scope="module")
def modules(tmp_path_factory):
    """key -> imported generated module, rendered on first use."""
    return _Modules(tmp_path_factory)


@pytest.mark.parametrize("fixture", ALL)
def test_functions_match_interp(modules, fixture):
    mod = modules[fixture]
    program, rows = reference_values(fixture)
    for r in rows:
        assert_close(mod.F(r["x"]), r["F"], 1e-12, "F")
        assert_close(mod.G(r["x"]), r["G"], 1e-12, "G")
        assert_close(mod.M(r["x"]), r["M"], 1e-12, "M")
        assert_close(mod.control(r["x"], r["lam"]), r["control"], 1e-12, "control")
        assert_close(mod.descent(r["x"], r["x_f"], r["x_ref"]), r["descent"], 1e-12, "descent")
        a, b = mod.series_coefficients(r["x"], r["lam"])
        assert_close(a, r["a"], 1e-12, "a")
        assert_close(b, r["b"], 1e-12, "b")
        assert_close(mod.input_coefficients(r["x"], r["lam"]), r["c"], 1e-12, "c")
        x, lam = mod.series(r["x"], r["lam"], r["t"])
        assert_close(x, r["sx"], 1e-12, "series x")
        assert_close(lam, r["slam"], 1e-12, "series lam")


def test_linear_series_is_the_matrix_exponential_series(modules):
    """Closed form for the linear fixture: z = (x, lam), zdot = H z, so z_k = H^k z0 / k!
    with H = [[A, -B R^-1 B^T], [-Q, -A^T]]."""
    mod = modules["linear3"]
    A, B, q, r, _ = linear_matrices()
    H = np.block([[A, -B @ np.diag(1 / r) @ B.T], [-np.diag(q), -A.T]])
    z0 = np.array([0.3, -0.2, 0.5, 0.1, 0.4, -0.6])
    a, b = mod.series_coefficients(z0[:3], z0[3:])
    zk = z0.copy()
    for k in range(mod.SERIES_ORDER + 1):
        assert_close(np.concatenate([a[k], b[k]]), zk / math.factorial(k), 1e-13, f"order {k}")
        zk = H @ zk
    c = mod.input_coefficients(z0[:3], z0[3:])
    assert_close(c, -(np.diag(1 / r) @ B.T @ b.T).T, 1e-13, "u series")


def test_constants_and_names(modules):
    mod, program = modules["damped"], PROGRAMS["damped"]()
    assert (mod.NX, mod.NU, mod.STATES, mod.INPUTS) == (2, 1, ("pos", "vel"), ("force",))
    assert (mod.SAMPLE_TIME, mod.STEP_SIZE, mod.TOLERANCE) == (0.05, 3.0, 1e-9)
    assert (mod.MAX_ITERATIONS, mod.ALGORITHM, mod.SERIES_ORDER) == (2000, "simplified", program.series_order)
    assert mod.X_BAR == (0.0, 0.0)


@pytest.mark.parametrize("fixture", ALL + SPEC_ALT_KEYS)  # each algorithm on each spec
def test_controller_sequence_matches_interp(modules, fixture):
    mod, program = modules[fixture], program_for(fixture)
    rng = np.random.default_rng(3)
    xbar = np.array(program.x_bar) if program.x_bar else 0.0
    xs = xbar + rng.uniform(-0.5, 0.5, (200, program.nx))
    rs = xbar + rng.uniform(-0.5, 0.5, (200, program.nx))
    lam0 = rng.uniform(-0.5, 0.5, program.nx)
    want = interp_steps(program, lam0, xs, rs, step_size=0.7)
    c = mod.Controller(lam0)
    assert c.step_size == program.step_size
    c.step_size = 0.7
    for x, r, (u, lam, at, code) in zip(xs, rs, want):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", mod.ConvergenceWarning)
            assert_close(c.step(x, r), u, 1e-12, "u")
        assert c.status == code   # newton from random jumps: some steps do not converge, and say so
        assert_close(c.lam, lam, 1e-12, "lam")
        assert_close(c.input_at(0.3 * program.sample_time), at, 1e-12, "input_at")


def test_series_step_holds_the_mean_of_u(modules):
    """The zero-order-hold value is the mean of input_at over [0, Ts] (Simpson on a degree-M
    polynomial with many panels is exact to rounding)."""
    mod = modules["linear3"]
    c = mod.Controller([0.2, -0.1, 0.3])
    u = c.step([0.5, 0.1, -0.2], [0.0, 0.0, 0.0])
    ts = np.linspace(0.0, mod.SAMPLE_TIME, 201)
    vals = np.array([c.input_at(t) for t in ts])
    w = np.ones(201)
    w[1:-1:2], w[2:-1:2] = 4, 2
    mean = (w @ vals) / (3 * 200)
    assert_close(u, mean, 1e-12, "zoh mean")


def test_controller_rejects_bad_input_and_keeps_state(modules):
    mod = modules["damped_series"]
    c = mod.Controller()
    assert np.all(c.lam == 0.0) and not c.started
    with pytest.raises(RuntimeError):
        c.input_at(0.0)
    c.step([0.1, 0.2], [0.0, 0.0])
    saved = (c.lam.copy(), c.x_prev.copy(), c.u.copy(), c.coef.copy())
    for bad in ([np.nan, 0.0], [0.0, np.inf], [1.0, 2.0, 3.0], "ab", [[1.0, 2.0]]):
        with pytest.raises(ValueError):
            c.step(bad, [0.0, 0.0])
    c.step_size = float("nan")
    with pytest.raises(ValueError, match="non-finite result"):
        c.step([0.1, 0.2], [0.0, 0.0])
    for now, before in zip((c.lam, c.x_prev, c.u, c.coef), saved):
        assert np.array_equal(now, before)
    with pytest.raises(ValueError):
        mod.F([1.0])
    with pytest.raises(ValueError):
        mod.Controller([np.nan, 0.0])


@pytest.mark.parametrize("fixture", ["damped", "linear3"])
def test_offline_init_converged_and_not(modules, fixture):
    mod, program = modules[fixture], PROGRAMS[fixture]()
    x0 = np.array([0.2, -0.1, 0.3][: program.nx])
    # A reachable target: where the plant goes in Ts from x0 with some costate.
    target = mod.series(x0, np.array([0.5, -0.8, 0.4][: program.nx]), mod.SAMPLE_TIME)[0]
    ok, lam_ref, it_ref = interp_offline(program, x0, target, None, program.step_size, 1e-9, 3000)
    assert ok and it_ref > 2
    lam = mod.offline_init(x0, target, tolerance=1e-9, max_iterations=3000)
    assert_close(lam, lam_ref, 1e-9, "converged lam")
    x_f = mod.series(x0, lam, mod.SAMPLE_TIME)[0]
    assert np.linalg.norm(mod.descent(x0, x_f, target)) < 1e-9
    with pytest.raises(mod.NotConverged) as info:
        mod.offline_init(x0, target, tolerance=1e-9, max_iterations=2)
    ok, lam_ref, it_ref = interp_offline(program, x0, target, None, program.step_size, 1e-9, 2)
    assert not ok and info.value.iterations == 2 == it_ref
    assert_close(info.value.lam, lam_ref, 1e-12, "last lam")
    assert isinstance(info.value, RuntimeError)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 10**6))
def test_random_programs_match_interp(seed, tmp_path):
    """Any well-formed IR (M = 0, negative constants as operands, dead temps) renders to a
    module that agrees with interp."""
    program = random_program(seed)
    compiler.write_atomic(emit.render(program), tmp_path / "o")
    mod = load_module(tmp_path / "o" / "python" / f"{program.name}.py")
    rng = np.random.default_rng(seed)
    for _ in range(10):
        x, lam, xf, xr = (rng.uniform(-1, 1, program.nx) for _ in range(4))
        for name in ("F", "G", "M"):
            assert_close(getattr(mod, name)(x).reshape(-1), kernel(program, name, x=x).reshape(-1), 1e-12, name)
        assert_close(mod.control(x, lam), kernel(program, "control", x=x, lam=lam), 1e-12, "control")
        assert_close(mod.descent(x, xf, xr), kernel(program, "descent", x_o=x, x_f=xf, x_ref=xr), 1e-12, "d")
        ser = interp.run_series(program.series, x, lam)
        a, b = mod.series_coefficients(x, lam)
        assert_close(a, ser["a"], 1e-12, "a")
        assert_close(b, ser["b"], 1e-12, "b")
        assert_close(mod.input_coefficients(x, lam), ser["c"], 1e-12, "c")
