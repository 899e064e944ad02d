"""Tangent kernels with the direction as a loop, and series temporaries in rows by liveness.

`ir.tangent` writes one direction's statements once (`dbody`, run per direction) and
`ir.allocate` lets temporaries share storage rows. Both must leave every number as it was:

- the direction loop against the same kernel unrolled by hand over the directions (each
  direction's statements copied with fresh temporaries and literal element indices, the
  form ir.tangent produced before), bit for bit, on the newton specs and random kernels;
- slot reuse against the same kernel with one row per temporary, bit for bit, on random
  straight-line series bodies (hypothesis), with `ir.check_slots` accepting the map;
- a wrong map is caught: check_slots rejects it and interp, which keeps temporaries in
  their rows as the C code does, computes other numbers;
- the size of a tangent kernel and its storage do not grow with the directions.
CasADi's forward sensitivities of the tangent kernels are in tests/test_newton.py
(cvodes, central differences); this file checks the refactoring is exact.
"""

from __future__ import annotations

import dataclasses
import random
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from gdnmpc_gen import compiler, interp, ir
from gdnmpc_gen.emit import c as emit_c
from gdnmpc_gen.ir import Elem, Lin, Mul, Rate, SeriesKernel, SeriesVar, Store, Temp, Tensor
from ir_fixtures import _random_body

ROOT = Path(__file__).resolve().parent.parent
PEND = ROOT / "specs" / "pendulum_newton.yaml"
HEXA = ROOT / "tests" / "specs" / "hexacopter_newton.yaml"


def unrolled(k: SeriesKernel) -> SeriesKernel:
    """The direction phase written out per direction: direction j's copy of dbody with its
    own temporaries and elements j w + i, appended to the body; one row per temporary."""
    assert k.dirs
    own = sorted({s.dst for s in k.dbody if isinstance(s, ir.DEFS)})
    nt = k.ntemps
    body, final = list(k.body), list(k.final)

    def ren(op, new, j):
        if isinstance(op, Temp):
            return Temp(new.get(op.id, op.id))
        if isinstance(op, Elem) and op.arg in k.dnames:
            return Elem(op.arg, j * k.dwidth(op.arg) + op.index)
        return op

    for j in range(k.dirs):
        new = {t: nt + n for n, t in enumerate(own)}
        nt += len(own)
        fin = set(k.dfinal)
        for s in k.dbody:
            if isinstance(s, Lin):
                c = Lin(new[s.dst], s.const, tuple((a, ren(o, new, j)) for a, o in s.terms))
            elif isinstance(s, Mul):
                c = Mul(new[s.dst], ren(s.a, new, j), ren(s.b, new, j))
            else:
                c = type(s)(s.arg, j * k.dwidth(s.arg) + s.index, ren(s.src, new, j))
            body.append(c)
            if s in fin:
                final.append(c)
    out = dataclasses.replace(k, body=tuple(body), final=tuple(final), ntemps=nt, dirs=0, dbody=(),
                              dfinal=(), dnames=(), slots=())
    ir.verify(out)
    return out


def bits(a) -> list[str]:
    return [float(v).hex() for v in np.asarray(a, dtype=float).reshape(-1)]


def assert_same(k1, k2, ins, what):
    o1, o2 = interp.run_series(k1, **ins), interp.run_series(k2, **ins)
    for t in k1.outputs:
        assert bits(o1[t.name]) == bits(o2[t.name]), f"{what}: {t.name}"


def random_inputs(k: SeriesKernel, rng) -> dict:
    sizes = {g.init: (k.order + 1) * g.size for g in k.given}
    return {t.name: rng.uniform(-1.0, 1.0, sizes.get(t.name, t.size)) for t in k.inputs}


@pytest.mark.parametrize("path", [PEND, HEXA], ids=["pendulum_newton", "hexacopter_newton"])
def test_direction_loop_is_the_unrolled_tangent_to_the_bit(path):
    P = compiler.build_program(path)
    tang = P.kernel("newton_tangent")
    n = P.nx
    if tang.at is not None:   # multiple shooting: the blocks at the sub-interval's end (ir.at_point)
        full = ir.tangent(P.kernel("newton_series"), "newton_tangent", n, fused=True)
        assert tang == ir.at_point(full, tang.at)
        tang = full
    assert tang.dirs == n and tang.slots
    # the phase is written once: as many statements as one direction's tangent
    one = ir.tangent(P.kernel("newton_series"), "t1", 1, fused=True)
    assert ir.size(tang) == ir.size(one) and tang.rows == one.rows
    assert ir.flops(tang) - ir.flops(P.kernel("newton_series")) == \
        n * (ir.flops(one) - ir.flops(P.kernel("newton_series")))
    flat = unrolled(tang)
    assert ir.flops(flat) == ir.flops(tang)
    rng = np.random.default_rng(5)
    for _ in range(2):
        ins = random_inputs(tang, rng)
        ins["x0"] = np.array(P.x_bar) + 0.1 * ins["x0"]
        assert_same(tang, flat, ins, path.stem)


@pytest.mark.parametrize("path", [PEND, HEXA], ids=["pendulum_newton", "hexacopter_newton"])
def test_at_point_is_the_tangent_evaluated_at_the_point(path):
    """ir.at_point's kernel (multiple shooting's: the direction series held one direction
    at a time, returned at t) gives the full tangent's primal series to the bit and, for
    every direction, the full tangent's (M+1, dirs NX) blocks evaluated by the procedures'
    Horner (interp.evaluate_series) at t, to the bit; its u tangent is gone."""
    P = compiler.build_program(path)
    full = ir.tangent(P.kernel("newton_series"), "newton_tangent", P.nx, fused=True)
    t = 0.05
    at = ir.at_point(full, t)
    assert at.at == t and {o.name for o in full.outputs} - {o.name for o in at.outputs} == {"dc"}
    assert at.rows == full.rows and at.body == full.body
    assert {o.name: o.shape for o in at.outputs}["da"] == (P.nx * P.nx,)
    rng = np.random.default_rng(11)
    ins = random_inputs(full, rng)
    ins["x0"] = np.array(P.x_bar) + 0.1 * ins["x0"]
    o1, o2 = interp.run_series(full, **ins), interp.run_series(at, **ins)
    for name in ("a", "b", "c"):
        assert bits(o1[name]) == bits(o2[name]), name
    for name in ("da", "db"):
        want = interp.evaluate_series(np.asarray(o1[name]).reshape(P.series_order + 1, -1), t)
        assert bits(o2[name]) == bits(want), name
        assert np.max(np.abs(want)) > 0.1   # the directions are not all zero


def series_kernel(seed: int, slots: bool = True) -> SeriesKernel:
    """A random well-formed series kernel: x, lam series, a stored output c, a constant
    input p (so scalings occur), reused temporaries of every kind."""
    r = random.Random(seed)
    nx, nu, order = r.randint(1, 3), r.randint(1, 2), r.randint(0, 5)
    pool = [Elem(a, i) for a in ("x", "lam") for i in range(nx)] + [Elem("p", 0)]
    body, pool, nt = _random_body(r, pool, 0, False, r.randint(1, 25))
    series_ops = [o for o in pool if not (isinstance(o, Elem) and o.arg == "p")]
    stores = [Store("c", j, r.choice(series_ops)) for j in range(nu)]
    rates = [Rate(a, i, r.choice(series_ops)) for a in ("x", "lam") for i in range(nx)]
    r.shuffle(rates)
    full = tuple(body) + tuple(stores) + tuple(rates)
    final = tuple(ir.live(full, (Store,)))
    nt, full, final = ir.compact(full, final)
    m1 = order + 1
    k = SeriesKernel("rnd", "random", order, (Tensor("x0", (nx,)), Tensor("lam0", (nx,)), Tensor("p", (1,))),
                     (Tensor("a", (m1, nx)), Tensor("b", (m1, nx)), Tensor("c", (m1, nu))),
                     (SeriesVar("x", "x0", "a", nx), SeriesVar("lam", "lam0", "b", nx)),
                     full, final, max(nt, 1))
    ir.verify(k)
    return ir.allocate(k) if slots else k


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 10 ** 6), st.integers(1, 3), st.booleans())
def test_slot_reuse_never_aliases_a_live_value(seed, dirs, fused):
    """Random bodies: with rows shared by liveness == one row per temporary, bit for bit,
    for the kernel and for its tangent (fused or given primal) over 1..3 directions; the
    tangent's direction loop == its unrolled form."""
    k = series_kernel(seed)
    ir.verify(k)  # check_slots accepts the map
    assert k.rows <= k.ntemps
    rng = np.random.default_rng(seed)
    plain = dataclasses.replace(k, slots=())
    assert_same(k, plain, random_inputs(k, rng), f"seed {seed}")
    t = ir.tangent(k, "tan", dirs, fused=fused)
    ins = random_inputs(t, rng)
    assert_same(t, dataclasses.replace(t, slots=()), ins, f"seed {seed} tangent")
    assert_same(t, unrolled(t), ins, f"seed {seed} unrolled")


def test_wrong_slots_are_rejected_and_change_the_numbers():
    """Two temporaries that a Cauchy product reads (their history) in one row: check_slots
    names the overwritten coefficient, and interp, which keeps a temporary in its row as
    C does, gives other numbers (so the bit-for-bit checks above can fail)."""
    # y' = y^2 z, z' = y z; t0 = y y, t1 = t0 z, t2 = y z: t0 and y, z are read by products
    k = SeriesKernel("two", "", 4, (Tensor("y0", (1,)), Tensor("z0", (1,))),
                     (Tensor("yc", (5, 1)), Tensor("zc", (5, 1))),
                     (SeriesVar("y", "y0", "yc", 1), SeriesVar("z", "z0", "zc", 1)),
                     (Mul(0, Elem("y", 0), Elem("y", 0)), Lin(1, 0.0, ((2.0, Temp(0)),)),
                      Mul(2, Temp(1), Elem("z", 0)), Mul(3, Temp(1), Temp(2)),
                      Rate("y", 0, Temp(2)), Rate("z", 0, Temp(3))), (), 4)
    good = ir.allocate(k)
    ir.verify(good)
    # t1, t2 are Cauchy operands: kept to the end; t0 (read at the current order only) frees
    # its row after the Lin, and t2 takes it
    assert good.slots == (0, 1, 0, 2)
    ins = {"y0": [0.3], "z0": [-0.7]}
    assert_same(good, k, ins, "allocated")
    # closed form at order 1: y1 = 2 y0^2 z0, z1 = 2 y0^2 z0 * 2 y0^2 ... (the recurrence by hand)
    y0, z0 = 0.3, -0.7
    t1 = 2 * y0 * y0
    assert interp.run_series(good, **ins)["yc"][1, 0] == pytest.approx(t1 * z0, rel=1e-15)
    assert interp.run_series(good, **ins)["zc"][1, 0] == pytest.approx(t1 * t1 * z0, rel=1e-15)
    bad = dataclasses.replace(good, slots=(0, 1, 1, 0))  # t2 over t1's history
    with pytest.raises(ValueError, match="overwritten before its read"):
        ir.check_slots(bad)
    o1, o2 = interp.run_series(good, **ins), interp.run_series(bad, **ins)
    assert bits(o1["zc"]) != bits(o2["zc"])


def test_step_stack_counts_the_rows():
    """The step's bound counts each series kernel's rows, not its temporaries: against the
    same program with one row per temporary, the bound is larger by (temporaries - rows)
    (M+1) reals for each series kernel on the bound's worst path. For the pendulum (single
    shooting) that path is newton_iterate with shoot_tangent inlined (the tangent kernel
    inside) while newton_merit runs (shoot, the series kernel): each kernel once."""
    P = compiler.build_program(PEND)
    m1 = P.series_order + 1
    plain = dataclasses.replace(P, kernels=tuple(dataclasses.replace(k, slots=()) if isinstance(k, SeriesKernel)
                                                 else k for k in P.kernels))
    tang, prim = P.kernel("newton_tangent"), P.kernel("newton_series")
    assert 0 < tang.rows < tang.ntemps and 0 < prim.rows < prim.ntemps
    saved = (tang.ntemps - tang.rows) * m1 + (prim.ntemps - prim.rows) * m1
    assert emit_c.step_stack(plain)["reals"] - emit_c.step_stack(P)["reals"] == saved == 261


def test_c_of_the_tangent_does_not_grow_with_the_directions():
    """The printed tangent of NX directions has as many lines as that of one direction (the
    direction count is a loop bound), and its primal phase is a call of the primal
    kernel's rows function, not a second copy of its statements."""
    P = compiler.build_program(PEND)
    tang, prim = P.kernel("newton_tangent"), P.kernel("newton_series")
    one = ir.tangent(prim, "newton_tangent", 1, fused=True)
    P1 = dataclasses.replace(P, kernels=tuple(one if k.name == "newton_tangent" else k for k in P.kernels))
    text, text1 = emit_c.CPrinter(P).series_function(tang), emit_c.CPrinter(P1).series_function(one)
    assert text.count("\n") == text1.count("\n")
    assert f"for (jd = 0; jd < {P.nx}; ++jd)" in text and "for (jd = 0; jd < 1; ++jd)" in text1
    call = "pendulum_newton_newton_series_rows(x0, lam0, r, uref, a, b, c, s);"
    assert call in text and emit_c.CPrinter(P).shared_primal(tang) is prim
    assert "pendulum_newton_cauchy(" in text
    # the primal's statements are in its rows function only
    rows = emit_c.CPrinter(P).series_function(prim)
    assert rows.startswith("static void pendulum_newton_newton_series_rows(") and call in rows
