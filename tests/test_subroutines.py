"""Subroutines in the IR (ir.Invoke of an internal procedure): the same semantics in interp,
the generated Python and the generated C, checked against a hand calculation; verify's
refusals; and the generated newton C holding each algorithm once (issue 17)."""

from __future__ import annotations

import ctypes
import dataclasses
import importlib.util
import re
from pathlib import Path

import numpy as np
import pytest

from gdnmpc_gen import compiler, interp, ir
from gdnmpc_gen.emit import c_names, cbuild, render
from gdnmpc_gen.ir import Arg, Assign, Axpy, Break, Const, Copy, Dot, Flag, If, Invoke, Less, Loop, Procedure, Return, Var

from ir_fixtures import damped_program

ROOT = Path(__file__).resolve().parents[1]

# accumulate(v inout, w, s inout, n inout): v += 2 w; s += |v|^2; n += 1; 1 once s > 10
ACCUMULATE = Procedure(
    "accumulate", "v += 2 w; s += |v|^2; n += 1; 1 once s > 10.",
    (Arg(Var("v", ("NX",)), "inout"), Arg(Var("w", ("NX",))), Arg(Var("s", ()), "inout"),
     Arg(Var("n", (), "int"), "inout")),
    (Var("t", ("NX",)),),
    (Axpy("t", "v", Const(2.0), "w"), Copy("v", "t"), Dot("s", "v", "v", add=True),
     Assign("n", "n", None, Const(1.0)), If(Less(Const(10.0), "s"), (Return(1),)), Return(0)),
    internal=True)
# repeat(x) -> y, total, count: accumulate from y = x, total = 0 until it says 1 (at most 9 times)
REPEAT = Procedure(
    "repeat", "accumulate until it says stop.",
    (Arg(Var("x", ("NX",))), Arg(Var("y", ("NX",)), "out"), Arg(Var("total", ()), "out"),
     Arg(Var("count", (), "int"), "out")),
    (Var("k", (), "int"), Var("st", (), "int")),
    (Copy("y", "x"), Assign("total", Const(0.0)), Assign("count", Const(0.0)), Assign("st", Const(0.0)),
     Loop("k", Const(9.0), (Invoke("accumulate", ("y", "x", "total", "count"), "st"), If(Flag("st"), (Break(),)))),
     Return("st")))


def by_hand(x):
    """The same loop in plain floats, written out."""
    y, total, count = list(x), 0.0, 0
    for _ in range(9):
        y = [yi + 2.0 * xi for yi, xi in zip(y, x)]
        total = total + (y[0] * y[0] + y[1] * y[1])
        count += 1
        if total > 10.0:
            return 1, y, total, count
    return 0, y, total, count


@pytest.fixture(scope="module")
def with_subroutine():
    p = damped_program("simplified")
    return dataclasses.replace(p, procedures=p.procedures + (ACCUMULATE, REPEAT))


def test_hand_calculation_itself():
    # x = (0.3, -0.1), |x|^2 = 0.1: after k calls y = (2k + 1) x, total = 0.1 (9 + 25 + ...)
    st, y, total, count = by_hand([0.3, -0.1])
    assert (st, count) == (1, 4) and y == pytest.approx([2.7, -0.9]) and total == pytest.approx(16.4)


@pytest.mark.parametrize("x", [[0.3, -0.1], [0.01, 0.02], [-1.0, 2.0]])
def test_interp_runs_invoke_as_the_hand_loop(with_subroutine, x):
    for proc in (ACCUMULATE, REPEAT):
        ir.verify_procedure(with_subroutine, proc)
    code, out = interp.run_procedure(with_subroutine, "repeat", x=x)
    st, y, total, count = by_hand(x)
    assert code == st and out["count"] == count
    assert list(out["y"]) == y and out["total"] == total   # the same operations, bit for bit


def test_generated_python_and_c_run_invoke_as_the_hand_loop(with_subroutine, tmp_path):
    files = render(with_subroutine)
    for rel, data in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes(data)
    c_src = c_names.expand(files["c/damped.c"].decode())
    assert c_src.count("static int damped_accumulate(") == 1       # defined once, static
    assert "damped_accumulate" not in files["c/damped.h"].decode()  # not part of the API
    spec = importlib.util.spec_from_file_location("damped_sub", tmp_path / "python" / "damped.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    lib = cbuild.build_shared(tmp_path / "c", "damped", workdir=tmp_path / "lib")
    fn = lib.damped_repeat
    arr = ctypes.c_double * 2
    for x in ([0.3, -0.1], [0.01, 0.02], [-1.0, 2.0]):
        st, y, total, count = by_hand(x)
        code, py_y, py_total, py_count = mod._repeat(np.array(x))
        assert (code, list(py_y), py_total, py_count) == (st, y, total, count)
        cy, ct, cn = arr(), ctypes.c_double(), ctypes.c_int()
        code = fn(arr(*x), cy, ctypes.byref(ct), ctypes.byref(cn))
        assert (code, list(cy), ct.value, cn.value) == (st, y, total, count)


@pytest.mark.parametrize("bad, message", [
    (Invoke("accumulate", ("y", "x", "total")), "takes 4 arguments"),
    (Invoke("accumulate", ("x", "y", "total", "count")), "writes input x"),
    (Invoke("accumulate", ("y", "x", "count", "total")), "does not match"),
    (Invoke("repeat", ("x", "y", "total", "count")), "not an internal procedure"),
    (Invoke("nowhere", ()), "unknown procedure"),
    (Invoke("accumulate", ("y", "x", "total", "count"), "total"), "must be an int scalar"),
])
def test_verify_refuses_a_bad_invoke(with_subroutine, bad, message):
    proc = dataclasses.replace(REPEAT, name="bad", body=(Copy("y", "x"), bad, Return(0)))
    with pytest.raises(ValueError, match=message):
        ir.verify_procedure(dataclasses.replace(with_subroutine, procedures=with_subroutine.procedures + (proc,)),
                            proc)


def _c_source(spec: Path) -> tuple[str, str]:
    """The .c text with its short names (emit/c_names.py) written in full."""
    p = compiler.build_program(spec)
    return p.name, c_names.expand(render(p)[f"c/{p.name}.c"].decode())


def _definitions(src: str, p: str, fn: str) -> int:
    return len(re.findall(rf"^(?:static )?(?:int|void) {p}_{fn}\(", src, re.M))


def _calls(src: str, p: str, fn: str) -> int:
    return len(re.findall(rf"(?<![\w]){p}_{fn}\(", src)) - _definitions(src, p, fn)


ELIMINATION = "for (j = 0; j < n && *st == 0; ++j)"   # the solver's forward elimination


@pytest.mark.parametrize("spec", ["specs/pendulum_newton.yaml", "tests/specs/pendulum_newton_runtime.yaml",
                                  "tests/specs/quadrotor_newton_limited.yaml"])
def test_single_shooting_c_has_each_algorithm_once(spec):
    p, src = _c_source(ROOT / spec)
    for fn in ("newton_iterate", "shoot", "shoot_tangent", "newton_merit", "solve", "newton_step_core",
               "newton_solve_core"):
        assert _definitions(src, p, fn) == 1, fn
    assert src.count(ELIMINATION) == 1
    # the call sites: the iteration from the step and the solve, the tangent shooting from
    # the iteration, the merit from the chord step's check (jacobian_reuse), the plain step's
    # check, the line search and the solve's end; the eliminations: two in the chord step
    # (the damped and the plain step on the kept J), two in the full iteration
    # (cold_start: horizon, the weight terminal's default: three more, the first attempt, the
    # continuation's stages and its last stage at the full horizon; docs/newton.md)
    horizon = compiler.build_program(ROOT / spec).setting("cold_start") == "horizon"
    assert _calls(src, p, "newton_iterate") == (5 if horizon else 2)
    assert _calls(src, p, "shoot_tangent") == 1
    assert _calls(src, p, "newton_merit") == 4
    assert _calls(src, p, "solve") == 4
    assert _calls(src, p, "newton_step_core") == 2      # controller_step and its preview form
    assert _calls(src, p, "newton_tangent") == 1   # in the sub-interval (the box: its switched piece)
    if "limited" in spec:
        assert _definitions(src, p, "box_segment") == _definitions(src, p, "box_segment_tangent") == 1


def test_multiple_shooting_c_has_each_algorithm_once(tmp_path):
    text = (ROOT / "specs" / "pendulum_newton.yaml").read_text()
    assert "shooting:" not in text and "  algorithm: newton\n" in text
    spec = tmp_path / "pendulum_ms.yaml"
    spec.write_text(text.replace("  algorithm: newton\n", "  algorithm: newton\n  shooting: multiple\n  nodes: 3\n", 1)
                    .replace("name: pendulum_newton", "name: pendulum_ms", 1))
    p, src = _c_source(spec)
    for fn in ("ms_iterate", "ms_sweep", "ms_merit", "ms_shoot", "ms_cold", "solve"):
        assert _definitions(src, p, fn) == 1, fn
    assert src.count(ELIMINATION) == 1
    # controller_step and newton_solve, each in its simple and its preview form
    assert _calls(src, p, "ms_iterate") == 4
    assert _calls(src, p, "ms_sweep") == 1        # one site: its second pass is the step from the best nodes
    assert _calls(src, p, "ms_chord") == 1        # jacobian_reuse's chord step, before the sweep
    assert _calls(src, p, "ms_shoot") == 4        # the merit, the cold nodes (their flow and the constant
                                                  # nodes' merit, ms_cold) and the chord step
    assert _calls(src, p, "newton_tangent") == 1  # one site, in a loop over the node segment's seed blocks
