"""The same bytes on every machine: the numbers `compile` writes are order-defined.

The golden vectors of c/test_<name>.c are computed at compile time by the IR interpreter.
They once went through np.dot, whose BLAS kernel sums in an order that depends on the CPU
(AVX-512 or not), so another machine wrote other last digits. Now every sum in interp is a
chain of IEEE-754 double operations in a stated order (the C printer's), and IEEE-754
rounds each +, -, *, / correctly, so the result is a function of the inputs alone.

Here an independent evaluator written with Python floats and plain loops (`Ref`: straight
-line kernels, series kernels in the C compact form's order, Horner, Dot, MatMul) recomputes
the golden vectors of every spec in specs/, and they must agree with what `compile` writes
BIT FOR BIT (float.hex, so -0.0 and 0.0 differ):

- every kernel case (F, G, M, control, descent, the power series a, b, c, and their
  Horner values at t): the whole of `cases`;
- the controller steps (u, lam, input_at) and the offline_init iterates: interp's
  procedure layer runs with the reference evaluator swapped in for every arithmetic
  building block that sums (run_kernel, run_series, evaluate_series, dot, matmul). What
  stays interp's own are statements without a reduction (Axpy, Copy, Clamp, Row, ...) and
  Gaussian elimination / the box projection, which are scalar loops on numpy scalars
  (one IEEE operation each, no BLAS). So a step that agrees shows that the compiled
  series function and the sums of interp are the reference's arithmetic through a whole
  Newton iteration, not only per kernel.

The step-size choice and the conditioning factor 1e<k> of the self-test stage
(selftest.py) come from interp runs and conditioning.py's Jacobi methods, elementwise
operations and fixed summation trees, not LAPACK (tests/test_selftest.py runs the stage
with LAPACK, BLAS and numpy's reductions refused), and are rounded before they are written
(two significant digits down, a power of ten up), so they are not recomputed here. One
spec costs about a second.

And the claim itself, on one machine: `compile` of every spec renders the same bytes when
OpenBLAS is forced onto another CPU's kernels (test_compile_bytes_do_not_depend_on_the_
blas_kernel), which changed all five specs' golden vectors before.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gdnmpc_gen import compiler, interp, ir
from gdnmpc_gen import selftest
from conftest import SPEC_FILES

ROOT = Path(__file__).resolve().parent.parent


# ---------------------------------------------------------------------------------------
# The reference: Python floats, plain loops, the order of the C printer


def _floats(v) -> list[float]:
    return [float(x) for x in np.asarray(v, dtype=float).reshape(-1)]


def _lin(s: ir.Lin, value) -> float:
    """emit.lin_expr: the constant when non-zero, else the first term; then left to right."""
    terms = [coef * value(src) for coef, src in s.terms]
    if s.const != 0.0:
        acc = s.const
    elif terms:
        acc, terms = terms[0], terms[1:]
    else:
        return 0.0
    for t in terms:
        acc = acc + t
    return acc


def ref_kernel(kernel: ir.Kernel, **inputs) -> dict:
    arrays = {t.name: _floats(inputs[t.name]) for t in kernel.inputs}
    out = {t.name: [float("nan")] * t.size for t in kernel.outputs}
    temps: dict = {}

    def value(op):
        if isinstance(op, ir.Const):
            return float(op.value)
        if isinstance(op, ir.Temp):
            return temps[op.id]
        return arrays[op.arg][op.index]

    for s in kernel.body:
        if isinstance(s, ir.Lin):
            temps[s.dst] = _lin(s, value)
        elif isinstance(s, ir.Mul):
            temps[s.dst] = value(s.a) * value(s.b)
        elif isinstance(s, ir.Div):
            a, b = value(s.a), value(s.b)
            with np.errstate(divide="ignore", invalid="ignore"):  # IEEE: inf or nan, as C
                temps[s.dst] = a / b if b != 0.0 else float(np.float64(a) / np.float64(b))
        elif isinstance(s, ir.Store):
            out[s.arg][s.index] = value(s.src)
    return {t.name: np.array(out[t.name]).reshape(t.shape) for t in kernel.outputs}


def ref_series(kernel: ir.SeriesKernel, *init, **named) -> dict:
    """CPrinter.series_compact in Python floats: for k = 0..M (at k = M `final`), a Lin per
    coefficient, a scaling by a constant input c * x_k, a Cauchy product acc = 0; acc +=
    a_j b_(k-j), a Cauchy square over the pairs doubled plus the middle term, a Rate
    x_(k+1) = s_k / (k + 1); arrays start at zero."""
    M = kernel.order
    given = dict(zip((t.name for t in kernel.inputs), init))
    given.update(named)
    scal = {t.name for t in kernel.scalars()}
    outs = {t.name: [[0.0] * t.shape[1] for _ in range(M + 1)] for t in kernel.outputs}
    rows = {}
    for v in kernel.series:
        outs[v.coef][0] = _floats(given[v.init])
        rows[v.name] = outs[v.coef]
    for g in kernel.given:
        flat = _floats(given[g.init])
        rows[g.name] = [flat[k * g.size:(k + 1) * g.size] for k in range(M + 1)]
    for t in kernel.scalars():
        rows[t.name] = [_floats(given[t.name])] + [[0.0] * t.size for _ in range(M)]
    temps = [[0.0] * (M + 1) for _ in range(kernel.ntemps)]  # one row per temporary (no slots)
    off = {}  # name of a direction-blocked series or output -> offset of the current direction

    def c(op, k):
        if isinstance(op, ir.Temp):
            return temps[op.id][k]
        return rows[op.arg][k][off.get(op.arg, 0) + op.index]

    def run(body, final):
        for k in range(M + 1):
            for s in (body if k < M else final):
                if isinstance(s, ir.Lin):
                    head = _lin_zero_head if k > 0 and s.const != 0.0 else _lin
                    temps[s.dst][k] = head(s, lambda o: c(o, k))
                elif isinstance(s, ir.Mul):
                    sc = [(a, b) for a, b in ((s.a, s.b), (s.b, s.a)) if isinstance(a, ir.Elem) and a.arg in scal]
                    if sc:
                        temps[s.dst][k] = c(sc[0][0], 0) * c(sc[0][1], k)
                    elif s.a == s.b:
                        acc = 0.0
                        j = 0
                        while 2 * j < k:
                            acc += c(s.a, j) * c(s.a, k - j)
                            j += 1
                        acc = acc + acc
                        if k % 2 == 0:
                            acc += c(s.a, k // 2) * c(s.a, k // 2)
                        temps[s.dst][k] = acc
                    else:
                        acc = 0.0
                        for j in range(k + 1):
                            acc += c(s.a, j) * c(s.b, k - j)
                        temps[s.dst][k] = acc
                elif isinstance(s, ir.Rate):
                    if k < M:
                        rows[s.arg][k + 1][off.get(s.arg, 0) + s.index] = c(s.src, k) / float(k + 1)
                elif isinstance(s, ir.Store):
                    outs[s.arg][k][off.get(s.arg, 0) + s.index] = c(s.src, k)

    run(kernel.body, kernel.final)
    for d in range(kernel.dirs):  # the direction phase: direction d at d w .. d w + w - 1
        off = {name: d * kernel.dwidth(name) for name in kernel.dnames}
        run(kernel.dbody, kernel.dfinal)
    return {t.name: np.array(outs[t.name]) for t in kernel.outputs}


def _lin_zero_head(s: ir.Lin, value) -> float:
    """A Lin with a constant at order k > 0: (k == 0 ? const : 0.0) + terms."""
    acc = 0.0
    for coef, src in s.terms:
        acc = acc + coef * value(src)
    return acc


def ref_horner(coef, t, mean=False) -> np.ndarray:
    coef = np.asarray(coef, dtype=float)
    rows = [_floats(r) for r in coef.reshape(coef.shape[0], -1)]
    t = float(t)
    out = []
    for i in range(len(rows[0])):
        acc = 0.0
        for k in range(len(rows) - 1, -1, -1):
            acc = acc * t + (rows[k][i] / float(k + 1) if mean else rows[k][i])
        out.append(acc)
    return np.array(out).reshape(coef.shape[1:])


def ref_dot(a, b, start=0.0) -> float:
    acc = float(start)
    for x, y in zip(_floats(a), _floats(b)):
        acc += x * y
    return acc


def ref_matmul(a, b, rows, cols, trans_a, trans_b) -> np.ndarray:
    a, b = _floats(a), _floats(b)
    inner = len(a) // rows
    out = []
    for i in range(rows):
        for j in range(cols):
            acc = 0.0
            for l in range(inner):
                x = a[l * rows + i] if trans_a else a[i * inner + l]
                y = b[j * inner + l] if trans_b else b[l * cols + j]
                acc += x * y
            out.append(acc)
    return np.array(out)


def bits(v) -> list[str]:
    return [float(x).hex() for x in np.asarray(v, dtype=float).reshape(-1)]


def assert_bits(got, want, what: str) -> None:
    g, w = bits(got), bits(want)
    assert len(g) == len(w), what
    bad = [i for i, (a, b) in enumerate(zip(g, w)) if a != b]
    assert not bad, (f"{what}: {len(bad)} of {len(g)} values differ in their bits, first at [{bad[0]}]: "
                     f"interp {float.fromhex(g[bad[0]])!r}, reference {float.fromhex(w[bad[0]])!r}")


# ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module", params=SPEC_FILES, ids=lambda p: p.stem)
def compiled(request):
    program = compiler.build_program(request.param)
    return program, selftest.golden(program)


def test_golden_kernel_cases_are_the_reference_to_the_bit(compiled):
    program, gold = compiled
    theta = {"theta": selftest.theta0(program)} if program.parameters else {}

    def kern(name, **ins):
        k = program.kernel(name)
        ins.update({n: v for n, v in theta.items() if any(t.name == n for t in k.inputs)})
        return ref_kernel(k, **ins)[k.outputs[0].name]

    assert len(gold["cases"]) == 3
    for i, case in enumerate(gold["cases"]):
        x, lam = case["x"], case["lam"]
        assert_bits(case["f"], kern("F", x=x), f"case {i} F")
        assert_bits(case["g"], kern("G", x=x), f"case {i} G")
        assert_bits(case["m"], kern("M", x=x), f"case {i} M")
        assert_bits(case["u"], kern("control", x=x, lam=lam), f"case {i} control")
        assert_bits(case["d"], kern("descent", x_o=x, x_f=case["x_f"], x_ref=case["x_ref"]), f"case {i} descent")
        ser = ref_series(program.series, x, lam, *([selftest.theta0(program)] if program.parameters else []))
        for name in ("a", "b", "c"):
            assert_bits(case[name], ser[name], f"case {i} series {name}")
        assert_bits(case["sx"], ref_horner(ser["a"], case["t"]), f"case {i} x(t)")
        assert_bits(case["slam"], ref_horner(ser["b"], case["t"]), f"case {i} lam(t)")
    if gold["parameters"]:
        p = gold["parameters"]
        assert_bits(p["theta"], ref_kernel(program.kernel("parameters"), p=p["p"])["theta"], "set_parameters")


def test_golden_steps_and_offline_iterates_are_the_reference_to_the_bit(compiled, monkeypatch):
    """The golden controller steps and offline_init, replayed with the reference arithmetic
    in every summing building block, from the same inputs."""
    program, gold = compiled
    for name, fn in (("run_kernel", ref_kernel), ("run_series", ref_series), ("evaluate_series", ref_horner),
                     ("dot", ref_dot), ("matmul", ref_matmul)):
        monkeypatch.setattr(interp, name, fn)
    ctl = interp.Controller(program, gold["lam0"])
    for i, st in enumerate(gold["steps"]):
        with np.errstate(over="ignore", invalid="ignore"):
            code, u = ctl.step(st["x_meas"], st["x_ref"])
        assert code == 0, f"step {i}: {code}"
        assert_bits(st["u"], u, f"step {i} u")
        assert_bits(st["lam"], ctl.lam, f"step {i} lam")
        if st["input_at"] is not None:
            assert_bits(st["input_at"], ctl.input_at(0.5 * program.sample_time)[1], f"step {i} input_at")
    off = gold["offline"]
    status, lam, it = interp.offline_init(program, off["x0"], off["x_target"], off["lam_start"],
                                          off["step_size"], 0.0, off["max_iterations"])
    assert (status, it) == (off["status"], off["iterations"])
    assert_bits(off["lam"], lam, "offline_init lam")


def test_compiled_series_function_is_the_plain_loop_to_the_bit():
    """Every series kernel of every spec, the compiled form (interp.run_series) against
    ref_series at random inputs of mixed scales (including exact zeros, so the sign of a
    zero sum is checked too): bit for bit."""
    rng = np.random.default_rng(7)
    for spec in SPEC_FILES:
        program = compiler.build_program(spec)
        kernels = [program.series] + [k for k in program.kernels if isinstance(k, ir.SeriesKernel)]
        for k in kernels:
            sizes = {g.init: (k.order + 1) * g.size for g in k.given}
            for trial in range(3):
                ins = {}
                for t in k.inputs:
                    v = rng.uniform(-1.0, 1.0, sizes.get(t.name, t.size)) * 10.0 ** rng.integers(-3, 3)
                    v[rng.random(v.size) < 0.2] = 0.0
                    ins[t.name] = v
                got, want = interp.run_series(k, **ins), ref_series(k, **ins)
                for t in k.outputs:
                    assert_bits(got[t.name], want[t.name], f"{spec.stem} {k.name} {t.name} trial {trial}")


def test_no_blas_reduction_in_the_interpreter(monkeypatch):
    """A controller step and offline_init of every algorithm on the interpreter with numpy's
    BLAS-dispatched and pairwise reductions disabled: none is called (np.dot and friends
    sum in an order that depends on the CPU)."""
    programs = [compiler.build_program(s) for s in SPEC_FILES]

    def refuse(*a, **k):
        raise AssertionError("a BLAS/pairwise reduction was called")
    for name in ("dot", "matmul", "einsum", "inner", "vdot", "tensordot", "sum", "prod", "mean", "cumsum"):
        monkeypatch.setattr(np, name, refuse)
    monkeypatch.setattr(np.linalg, "solve", refuse)
    seen = set()
    for program in programs:
        nx = program.nx
        xbar = np.array(program.x_bar, dtype=float) if program.x_bar else np.zeros(nx)
        ctl = interp.Controller(program, np.full(nx, 0.01))
        with np.errstate(over="ignore", invalid="ignore"):
            code, u = ctl.step(xbar + 0.01, xbar)
        assert code == 0 and np.all(np.isfinite(u)), program.name
        status, lam, _ = interp.offline_init(program, xbar, xbar + 0.01, max_iterations=2)
        assert np.all(np.isfinite(lam)), program.name
        seen.add(program.algorithm)
    assert seen == {"simplified", "series", "newton"}


_RENDER_SCRIPT = """
import hashlib, json, sys
import numpy as np
from gdnmpc_gen import compiler, emit
r = np.random.default_rng(1)
a, b = r.uniform(-1, 1, 1000), r.uniform(-1, 1, 1000)
out = {"dot": float(np.dot(a, b)).hex()}
for spec in sys.argv[1:]:
    h = hashlib.sha256()
    for path, data in sorted(emit.render(compiler.build_program(spec)).items()):
        h.update(path.encode()); h.update(data)
    out[spec] = h.hexdigest()
print(json.dumps(out))
"""


def _render_hashes(env_extra: dict) -> dict:
    env = dict(os.environ, **env_extra)
    p = subprocess.run([sys.executable, "-c", _RENDER_SCRIPT, *map(str, SPEC_FILES)], capture_output=True,
                       text=True, env=env, cwd=ROOT, timeout=600)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


def test_compile_bytes_do_not_depend_on_the_blas_kernel():
    """Another machine, simulated: numpy's OpenBLAS (DYNAMIC_ARCH) picks its kernels by CPU,
    and OPENBLAS_CORETYPE forces another one (Prescott: SSE3, on every x86-64; ARMV8 on
    arm64). Under it np.dot of a fixed pair of vectors gives other last bits (checked: the
    switch is in effect), and before interp summed in its own order every spec in specs/
    rendered other golden vectors (measured: all five). Every spec's rendered files must be
    the same bytes under the default and the forced kernel."""
    machine = platform.machine().lower()
    forced = "Prescott" if machine in ("x86_64", "amd64") else "ARMV8" if machine in ("aarch64", "arm64") else None
    if forced is None:
        pytest.skip(f"no known OpenBLAS core type for {machine}")
    default, other = _render_hashes({}), _render_hashes({"OPENBLAS_CORETYPE": forced})
    if default.pop("dot") == other.pop("dot"):
        pytest.skip(f"OPENBLAS_CORETYPE={forced} does not change np.dot here (numpy not on a DYNAMIC_ARCH OpenBLAS?)")
    assert default == other
