"""ir/cost.py: the worst-case floating-point operations of a controller step, against a
hand count from the kernels' sizes and the trip counts, and against the operations the
interpreter counts (`interp.counting`) at every step of a closed loop (issue 20, item 4)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from gdnmpc_gen import compiler, interp, ir
from gdnmpc_gen.errors import SpecError
from gdnmpc_gen.ir import cost

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))

import step_flops  # noqa: E402

SPECS = sorted((REPO / "specs").glob("*.yaml"))
_PROGRAMS: dict = {}


def program(spec) -> ir.Program:
    key = str(spec)
    if key not in _PROGRAMS:
        _PROGRAMS[key] = compiler.build_program(spec)
    return _PROGRAMS[key]


def test_damped_pendulum_bound_by_hand():
    """Algorithm 2's step: descent, lam + mu d (2 NX), the series kernel, the mean input by
    Horner over M + 1 coefficients (acc t + c / (k + 1): 3 per coefficient and input)."""
    P = program(REPO / "specs" / "damped_pendulum.yaml")
    assert P.algorithm == "series"
    f = lambda name: ir.flops(P.kernel(name))  # noqa: E731
    # the descent kernel by hand: d = (x_f - x_ref) M-weighted, read off its statements
    assert f("descent") == 2 and f("series_kernel") == 290
    want = f("descent") + 2 * P.nx + f("series_kernel") + 3 * (P.series_order + 1) * P.nu
    assert want == 2 + 4 + 290 + 21
    assert cost.step_flops(P) == cost.StepFlops(want, want, want)


def test_simplified_bound_by_hand():
    """Algorithm 3's step: descent, lam + mu d, the control kernel; no loop, no series."""
    P = program(REPO / "specs" / "coupled_tanks.yaml")
    assert P.algorithm == "simplified"
    want = ir.flops(P.kernel("descent")) + 2 * P.nx + ir.flops(P.kernel("control"))
    assert cost.step_flops(P).max == want


def test_pendulum_newton_bound_by_hand():
    """Single shooting, K sub-intervals, one warm Newton step, FIRST_ITERATIONS cold: per
    iteration the tangent shooting, the normal equations and two 2x2 eliminations, the full
    step's trial and LINE_SEARCH_STEPS backtracking trials, each a primal shooting; every
    sub-interval's Horner evaluations counted with the first one's lam(Ts) (the branch's
    larger side), 2 per coefficient."""
    P = program(REPO / "specs" / "pendulum_newton.yaml")
    n, m, M1 = P.nx, P.nu, P.series_order + 1
    K, J1 = P.setting("intervals"), P.kernel("newton_tangent").order + 1
    f = lambda name: ir.flops(P.kernel(name))  # noqa: E731
    horner = lambda rows, cols: 2 * rows * cols  # noqa: E731
    row_mean = 2 * n
    tangent = f("newton_start") + K * (row_mean + f("newton_tangent") + horner(M1, n)  # lam(Ts)
                                       + 2 * horner(M1, n) + 2 * horner(J1, n * n))
    shoot = K * (row_mean + f("newton_series") + horner(M1, n) + 2 * horner(M1, n))
    merit = shoot + f("newton_residual") + 2 * n
    normal = n * n * 2 * n + (2 * n + 1) + n * (2 * n + 1)   # J'J, its damping, -J'res
    solve2 = (1 + 2 * 2 + 2) + (3 + 1)     # a 2x2 elimination by hand: factor, row, rhs; back
    assert n == 2 and cost.solve_flops(2) == solve2 == 11
    trial = 2 * n + merit + 1              # lam + dlam, its merit, r2 * sufficient_decrease
    iteration = (tangent + f("newton_residual") + 2 * n + f("newton_jacobian") + normal + 2 * n
                 + 2 * solve2 + 2 * (2 * n) + 1 + trial + P.setting("line_search_steps") * trial)
    # the chord step first (jacobian_reuse; its worst case is a refused one, then the full
    # iteration): the primal shooting and its residual, the normal equations and both
    # eliminations on the kept J, the plain step's length test, and the trial (r2 x chord_ratio)
    chord = shoot + f("newton_residual") + 2 * n + normal + 2 * n + 2 * solve2 + 2 * (2 * n) + 1 + trial
    iteration += chord
    rest = 3 * M1 * m + 1                  # the mean input; residual_tolerance squared
    sf = cost.step_flops(P)
    assert sf.warm == P.setting("newton_iterations") * iteration + rest == 298388
    assert sf.cold == P.setting("first_iterations") * iteration + rest
    assert sf.max == sf.cold


def test_solve_and_project_box_counts_by_hand():
    """The elimination's closed form against a loop over its operations; the active-set
    projection of a point inside the box: one iteration (gradient 3 n^2, the solve, the
    update 2 n: the step is zero, no bound in the way), then no multiplier to release."""
    for n in range(1, 6):
        for r in (1, 3):
            ops = 0
            for j in range(n):
                for i in range(j + 1, n):
                    ops += 1 + 2 * (n - j) + 2 * r
            for j in range(n):
                ops += r * (2 * (n - 1 - j) + 1)
            assert cost.solve_flops(n, r) == ops
    n = 3
    W = np.array([[2.0, 0.5, 0.0], [0.5, 3.0, 0.2], [0.0, 0.2, 1.5]])
    with interp.counting() as c:
        u = interp.project_box(W, np.array([0.1, -0.2, 0.3]), -np.ones(n), np.ones(n))
    assert np.allclose(u, [0.1, -0.2, 0.3])
    assert c[0] == 3 * n * n + cost.solve_flops(n) + 2 * n
    with interp.counting() as c:   # far outside: bounds join the working set, then settle
        interp.project_box(W, np.array([5.0, -4.0, 0.3]), -np.ones(n), np.ones(n))
    assert 0 < c[0] <= cost.project_box_iterations(n) * cost.project_iteration_flops(n)


def test_paths_loops_break_and_return_by_hand():
    """A loop of 3 trips, each an axpy (2 NX = 4) and, on a data-dependent branch, a dot (4)
    then Return: the dearest path is two full trips and the returning third, 2 x 4 + 8 = 16,
    not 3 x 8 (both sides every trip); a Break leaves after the trip that takes it, the
    count of the trips before; a count the body writes is refused."""
    P = program(REPO / "specs" / "damped_pendulum.yaml")
    x, y, k, r, n = "x", "y", "k", "r", "n"
    args = (ir.Arg(ir.Var(x, ("NX",))),)
    local = (ir.Var(y, ("NX",)), ir.Var(k, (), "int"), ir.Var(r, ()), ir.Var(n, (), "int"))

    def bound(*body):
        return cost.bound(P, ir.Procedure("p", "", args, local, body))
    axpy, dot = ir.Axpy(y, x, ir.Const(2.0), x), ir.Dot(r, x, x)
    small = ir.Less(r, ir.Const(1.0))
    assert bound(ir.Loop(k, ir.Const(3.0), (axpy, ir.If(small, (dot, ir.Return(1))))), ir.Return(0)) == 2 * 4 + 8
    assert bound(ir.Loop(k, ir.Const(3.0), (axpy, ir.If(small, (ir.Break(),)))), dot, ir.Return(0)) == 3 * 4 + 4
    with pytest.raises(ValueError, match="writes its count n"):
        bound(ir.Assign(n, ir.Const(2.0)), ir.Loop(k, n, (ir.Assign(n, n, None, ir.Const(1.0)), dot)), ir.Return(0))
    # the larger of the two counts the branch leaves
    assert bound(ir.Assign(n, ir.Const(2.0)), ir.If(small, (ir.Assign(n, ir.Const(5.0)),)),
                 ir.Loop(k, n, (dot,)), ir.Return(0)) == 5 * 4


def test_a_loop_without_a_static_bound_is_refused():
    """newton_solve's `iterations` is the caller's: no static cap, so no bound (the step's
    loops all have one)."""
    P = program(REPO / "specs" / "pendulum_newton.yaml")
    with pytest.raises(ValueError, match="loop over it .* no static bound"):
        cost.bound(P, "newton_solve")
    assert cost.bound(P, "newton_solve", iterations=(0, 2)) < cost.bound(P, "newton_solve", iterations=(0, 3))


def test_an_unknown_statement_kind_has_no_silent_zero():
    class Novel(ir.Copy):
        pass
    P = program(REPO / "specs" / "damped_pendulum.yaml")
    with pytest.raises(ValueError, match="no flop rule for statement Novel"):
        cost.op_flops(P, Novel("u", "u_new"), ir.Shapes(P, P.procedure("controller_step")))


def test_counting_changes_no_number():
    P = program(REPO / "specs" / "pendulum_newton.yaml")
    x, r = np.array([0.05, -0.1]), np.array([0.3, 0.0])
    a, b = interp.Controller(P), interp.Controller(P)
    with interp.counting() as c:
        got = a.step(x, r)
    want = b.step(x, r)
    assert c[0] > 0 and got[0] == want[0] and np.array_equal(got[1], want[1])
    assert all(np.array_equal(np.asarray(a.state[k]), np.asarray(b.state[k])) for k in b.state)


@pytest.mark.parametrize("spec", SPECS, ids=[s.stem for s in SPECS])
def test_counted_never_exceeds_the_bound(spec):
    """The closed loop of simulate (validation.initial_state or validate's first start, the
    exact plant), shortened to 0.05 s here (tools/step_flops.py runs the whole duration):
    every step's counted operations within its bound (the first newton step the cold one).
    Without a loop in the step (algorithms 2 and 3) the count is the bound exactly."""
    r = step_flops.count_closed_loop(spec, duration=0.05)
    print(r.line())
    assert r.ok and len(r.counts) == round(0.05 / float(program(spec).sample_time))
    if r.algorithm == "newton":
        assert r.warm < r.cold == r.bound
        assert 0.01 < r.ratio < 1   # the line search's 30 trials rarely run: a warm step takes 1 or 2
    else:
        assert r.counts == [r.bound] * len(r.counts) and r.ratio == 1.0


@pytest.mark.parametrize("spec", ["quadrotor_full_r", "quadrotor_newton_limited"])
def test_counted_never_exceeds_the_bound_with_limits(spec):
    """The input box: the active-set projection (series, full R: its iterations as taken)
    and newton's switch search (sampling, bisections, restarts at the switches), two steps:
    the cold one and a warm one."""
    path = REPO / "tests" / "specs" / f"{spec}.yaml"
    r = step_flops.count_closed_loop(path, duration=2 * float(program(path).sample_time))
    print(r.line())
    assert r.ok and len(r.counts) == 2 and 0.01 < r.ratio <= 1


def test_header_manifest_and_compile_line(tmp_path):
    from click.testing import CliRunner

    from gdnmpc_gen import cli
    spec = REPO / "specs" / "pendulum_newton.yaml"
    sf = cost.step_flops(program(spec))
    r = CliRunner().invoke(cli.main, ["compile", str(spec), "-o", str(tmp_path / "out")])
    assert r.exit_code == 0, r.output
    header = (tmp_path / "out" / "c" / "pendulum_newton.h").read_text()
    assert f"#define PENDULUM_NEWTON_STEP_FLOPS_MAX {sf.max}L\n" in header
    assert f"#define PENDULUM_NEWTON_STEP_FLOPS_WARM {sf.warm}L\n" in header
    doc = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert doc["step_flops"] == {"max": sf.max, "warm": sf.warm, "cold": sf.cold, "counts": cost.CONVENTION}
    assert f"bound: step_flops_max = {sf.max} (warm {sf.warm}, cold {sf.cold}): " in r.stdout
    assert "max_step_flops" not in doc["settings"] and "MAX_STEP_FLOPS" not in header


@pytest.mark.parametrize("slack", [-1, 0])
def test_max_step_flops_refuses_a_larger_bound(tmp_path, slack):
    from click.testing import CliRunner

    from gdnmpc_gen import cli
    src = (REPO / "specs" / "damped_pendulum.yaml").read_text()
    bound = cost.step_flops(program(REPO / "specs" / "damped_pendulum.yaml")).max
    spec = tmp_path / "limited.yaml"
    spec.write_text(src.replace("controller:\n", f"controller:\n  max_step_flops: {bound + slack}\n", 1))
    r = CliRunner().invoke(cli.main, ["compile", str(spec), "-o", str(tmp_path / "out")])
    if slack < 0:
        assert r.exit_code == 2 and not (tmp_path / "out").exists()
        line = src[:src.index("controller:\n")].count("\n") + 2
        assert f"{spec}:{line}, key 'controller.max_step_flops': the worst-case controller step takes {bound} " \
            in r.output
        assert f"more than max_step_flops = {bound - 1}" in r.output
        with pytest.raises(SpecError, match="max_step_flops"):
            compiler.build_program(spec)
    else:
        assert r.exit_code == 0, r.output


def test_max_step_flops_must_be_a_non_negative_integer(tmp_path):
    src = (REPO / "specs" / "damped_pendulum.yaml").read_text()
    spec = tmp_path / "bad.yaml"
    spec.write_text(src.replace("controller:\n", "controller:\n  max_step_flops: 1.5\n", 1))
    with pytest.raises(SpecError, match="controller.max_step_flops"):
        compiler.build_program(spec)

