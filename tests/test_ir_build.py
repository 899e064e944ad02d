"""Typed procedure building (issue 17 item 3): theta is a role sized symbolically until the
program knows its size; each statement's shape rule is its own (ir/ops.py) and verify runs
it; a Scope declares a procedure's variables and returns handles."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from gdnmpc_gen import compiler, ir, pmp, series, taylor
from gdnmpc_gen.ir import (Arg, Copy, Horner, MatMul, Procedure, Return, Scope, Solve, Transpose, Var)
from gdnmpc_gen.program import Coefficients
from gdnmpc_gen.spec import load_spec

from ir_fixtures import damped_program

ROOT = Path(__file__).resolve().parents[1]
RUNTIME = ROOT / "specs" / "pendulum_runtime.yaml"


def test_theta_is_a_role_sized_symbolically_until_the_program_resolves_it():
    m = load_spec(RUNTIME)
    Ft, Gt = taylor.expand_model(m)
    p = pmp.derive(m, Ft, Gt)
    coefs = Coefficients(sym for _, sym, _ in m.runtime)
    k = series.series_kernel(p, m.series_order, coefs)
    theta = ir.with_role(k.inputs, ir.THETA)
    assert theta is not None and theta.shape == ("NTH",)   # no placeholder size
    with pytest.raises(ValueError, match="symbolic"):
        theta.size
    # the built program: every theta input at the program's size, found by its role; the
    # series alone has 8 slots of pendulum_runtime's 9 (the descent kernel adds one), so its
    # size could not have been fixed when it was lowered
    program = compiler.build_program(RUNTIME)
    n = program.ntheta
    assert (len(coefs.slots), n) == (8, 9)
    assert ir.with_role(ir.resolve(k, {"NTH": n}).inputs, ir.THETA).shape == (n,)
    sizes = {ir.with_role(q.inputs, ir.THETA).size for q in program.kernels + (program.series,)
             if ir.with_role(q.inputs, ir.THETA) is not None}
    assert sizes == {n}
    assert ir.with_role(program.kernel("parameters").outputs, ir.THETA).size == n
    field = ir.with_role(program.state, ir.THETA)
    assert field is not None and program.size(field.var) == n


def test_series_does_not_import_program():
    code = "import sys, gdnmpc_gen.series; print('gdnmpc_gen.program' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def _shapes(locals_):
    p = damped_program("simplified")   # NX = 2, NU = 1
    return ir.Shapes(p, Procedure("t", "", (), tuple(locals_), (Return(0),)))


def test_each_statement_derives_its_dimensions_by_its_own_rule():
    s = _shapes([Var("d", (2, 3)), Var("a", (2, 4)), Var("b", (4, 3)), Var("A", (3, 3)), Var("x", (3, 2)),
                 Var("y", (3, 2)), Var("st", (), "int"), Var("c", ("M1", "NX")), Var("v", ("NX",)),
                 Var("t", ())])
    # by hand: (2 x 4)(4 x 3) = (2 x 3); a 3 x 3 system with 2 right-hand sides; M1 = order + 1 = 7
    assert MatMul("d", "a", "b", 2).shape(s) == {"rows": 2, "inner": 4, "cols": 3}
    assert Solve("x", "A", "y", "st").shape(s) == {"n": 3, "r": 2}
    assert Transpose("y", "x", 3).shape(s) == {"rows": 3, "cols": 2}
    assert Horner("v", "c", "t").shape(s) == {"rows": 7, "n": 2}
    with pytest.raises(ValueError, match="b has 9 elements, 4 x 3 needed"):  # A as b: 3 x 3
        MatMul("d", "a", "A", 2).shape(s)
    # every statement class declares its names and writes (what verify and ir.names read)
    for cls in ir.Op.__args__:
        assert set(cls.WRITES) <= set(cls.NAMES) and ir.NAME_FIELDS[cls] == cls.NAMES


def test_verify_reads_the_statement_rule():
    p = damped_program("simplified")
    step = p.procedure("controller_step")
    bad = Procedure(step.name, step.doc, step.args, step.locals + (Var("w", (3,)),),
                    (Copy("w", "d"), Return(0)), state="write")
    with pytest.raises(ValueError, match="size mismatch w / d"):
        ir.verify_procedure(p, bad)


def test_scope_returns_handles_and_takes_what_the_body_uses_from_a_pool():
    s = Scope(pool=(Var("z", ("NX",)), Var("unused", ()), Var("y", ("NX",))))
    x = s.arg("x", ("NX",))
    y = s.arg("y", ("NX",), "out")
    w = s.local("w", ("NX",), role="scratch")
    assert (x, x.var.shape, w.var.role) == ("x", ("NX",), "scratch")
    proc = s.procedure("f", "", (Copy(w, x), Copy("z", w), Copy(y, "z"), Return(0)), internal=True)
    assert [a.var.name for a in proc.args] == ["x", "y"] and [a.intent for a in proc.args] == ["in", "out"]
    assert [v.name for v in proc.locals] == ["w", "z"]   # declared, then the pool's used ones
    ir.verify_procedure(damped_program("simplified"), proc)
    with pytest.raises(ValueError, match="declared twice"):
        s.local("x", ())
    t = Scope()
    t.local("never", ())
    with pytest.raises(ValueError, match=r"locals \['never'\] declared but not used"):
        t.procedure("g", "", (Return(0),))
    assert Arg(x.var) == Arg(Var("x", ("NX",)))
