"""Hand-built IR programs, so the emitters can be tested without the symbolic stage.

`damped_program` is a 2-state, 1-input polynomial system whose series kernel is its true
PMP system (derived by hand below); `linear_program` is a 3-state, 2-input linear system
built from matrices, with a constant G (so F and G ignore some inputs, which exercises
the unused-argument paths of the C printer).
"""

from __future__ import annotations

import dataclasses
import hashlib

import numpy as np

from gdnmpc_gen import __version__, algorithms, ir
from gdnmpc_gen.model import ControllerSettings
from gdnmpc_gen.ir import Const, Elem, Kernel, Lin, Mul, Rate, Store, Temp, Tensor, pmp_series

T = Temp


def _program(name, states, inputs, kernels, series, algorithm, **kw) -> ir.Program:
    src = f"{name}.yaml"
    controller = dict(sample_time=0.05, step_size=3.0, tolerance=1e-9, max_iterations=2000, algorithm=algorithm)
    controller.update({k: kw.pop(k) for k in list(kw) if k in controller})
    settings = dict(taylor_order=2, series_order=series.order, x_bar=tuple(0.0 for _ in states))
    settings.update(kw)
    prog = algorithms.attach(ir.Program(
        name=name, description=f"hand-built fixture {name}", tool_version=__version__,
        source=src, source_sha256=hashlib.sha256(src.encode()).hexdigest(),
        states=tuple(states), inputs=tuple(inputs), settings=ControllerSettings(**controller).items(),
        kernels=tuple(kernels), series=series, **settings))
    for k in prog.kernels:
        ir.verify(k)
    ir.verify(prog.series)
    return prog


def damped_program(algorithm: str = "simplified", order: int = 6, name: str = "damped") -> ir.Program:
    """xdot0 = x1, xdot1 = -x0 - 0.5 x1 + 0.1 x0^2 + (1 + 0.2 x0) u; Q = I, R = 2, Q_f = diag(1, 2).

    By hand: u = -0.5 g lam1 with g = 1 + 0.2 x0; M = [[0, 0], [0, 0.5 g^2]];
    lamdot0 = -x0 - (-1 + 0.2 x0) lam1 + 0.1 g lam1^2, lamdot1 = -x1 - lam0 + 0.5 lam1.
    """
    x = lambda i: Elem("x", i)  # noqa: E731
    F = Kernel("F", "drift", (Tensor("x", (2,)),), (Tensor("f", (2,)),), (
        Mul(0, x(0), x(0)),
        Lin(1, 0.0, ((-1.0, x(0)), (-0.5, x(1)), (0.1, T(0)))),
        Mul(2, x(1), x(1)),  # dead on purpose: the C printer must drop it without a warning
        Store("f", 0, x(1)),
        Store("f", 1, T(1)),
    ), 3)
    G = Kernel("G", "input matrix", (Tensor("x", (2,)),), (Tensor("g", (2, 1)),), (
        Store("g", 0, Const(0.0)),
        Lin(0, 1.0, ((0.2, x(0)),)),
        Store("g", 1, T(0)),
    ), 1)
    M = Kernel("M", "G R^-1 G^T", (Tensor("x", (2,)),), (Tensor("m", (2, 2)),), (
        Lin(0, 1.0, ((0.2, x(0)),)),
        Mul(1, T(0), T(0)),
        Lin(2, 0.0, ((0.5, T(1)),)),
        Store("m", 0, Const(0.0)), Store("m", 1, Const(0.0)), Store("m", 2, Const(0.0)),
        Store("m", 3, T(2)),
    ), 3)
    control = Kernel("control", "u = -R^-1 G^T lam", (Tensor("x", (2,)), Tensor("lam", (2,))),
                     (Tensor("u", (1,)),), (
        Lin(0, 1.0, ((0.2, x(0)),)),
        Mul(1, T(0), Elem("lam", 1)),
        Lin(2, 0.0, ((-0.5, T(1)),)),
        Store("u", 0, T(2)),
    ), 3)
    descent = Kernel("descent", "M(x_o) Q_f (x_f - x_ref)",
                     (Tensor("x_o", (2,)), Tensor("x_f", (2,)), Tensor("x_ref", (2,))),
                     (Tensor("d", (2,)),), (
        Lin(0, 0.0, ((1.0, Elem("x_f", 1)), (-1.0, Elem("x_ref", 1)))),
        Lin(1, 1.0, ((0.2, Elem("x_o", 0)),)),
        Mul(2, T(1), T(1)),           # 0.5 g^2 * 2 (Q_f[1][1]) = g^2
        Mul(3, T(2), T(0)),
        Store("d", 0, Const(0.0)),
        Store("d", 1, T(3)),
    ), 4)
    lam = lambda i: Elem("lam", i)  # noqa: E731
    body = (
        Lin(0, 1.0, ((0.2, x(0)),)),                      # g
        Mul(1, T(0), lam(1)),                             # g lam1
        Lin(2, 0.0, ((-0.5, T(1)),)),                     # u
        Store("c", 0, T(2)),
        Mul(3, x(0), x(0)),
        Mul(4, T(0), T(2)),                               # g u
        Rate("x", 0, x(1)),
        Lin(5, 0.0, ((-1.0, x(0)), (-0.5, x(1)), (0.1, T(3)), (1.0, T(4)))),
        Rate("x", 1, T(5)),
        Mul(6, x(0), lam(1)),
        Mul(7, T(1), lam(1)),                             # g lam1^2
        Lin(8, 0.0, ((-1.0, x(0)), (1.0, lam(1)), (-0.2, T(6)), (0.1, T(7)))),
        Rate("lam", 0, T(8)),
        Lin(9, 0.0, ((-1.0, x(1)), (-1.0, lam(0)), (0.5, lam(1)))),
        Rate("lam", 1, T(9)),
    )
    series = ir.allocate(pmp_series("series_kernel", "PMP power series", order, 2, 1, body, body[:4], 10))
    return _program(name, ("pos", "vel"), ("force",), (F, G, M, control, descent), series, algorithm)


def _lin_row(dst, coefs, ops, const=0.0):
    return Lin(dst, const, tuple((float(c), o) for c, o in zip(coefs, ops) if c != 0.0))


def linear_program(algorithm: str = "series", order: int = 5, name: str = "linear3") -> ir.Program:
    """xdot = A x + B u (B constant), Q = diag(q), R = diag(r), Q_f = diag(qf)."""
    A, B, q, r, qf = linear_matrices()
    n, m = B.shape
    Minv = B @ np.diag(1.0 / r) @ B.T
    xs = [Elem("x", i) for i in range(n)]
    body, t = [], 0
    for i in range(n):
        body.append(_lin_row(t, A[i], xs))
        body.append(Store("f", i, T(t)))
        t += 1
    F = Kernel("F", "drift", (Tensor("x", (n,)),), (Tensor("f", (n,)),), tuple(body), t)
    G = Kernel("G", "input matrix", (Tensor("x", (n,)),), (Tensor("g", (n, m)),),
               tuple(Store("g", i * m + j, Const(float(B[i, j]))) for i in range(n) for j in range(m)), 0)
    Mk = Kernel("M", "G R^-1 G^T", (Tensor("x", (n,)),), (Tensor("m", (n, n)),),
                tuple(Store("m", i * n + j, Const(float(Minv[i, j]))) for i in range(n) for j in range(n)), 0)
    K = -np.diag(1.0 / r) @ B.T
    lams = [Elem("lam", i) for i in range(n)]
    control = Kernel("control", "u", (Tensor("x", (n,)), Tensor("lam", (n,))), (Tensor("u", (m,)),),
                     tuple(s for j in range(m) for s in (_lin_row(j, K[j], lams), Store("u", j, T(j)))), m)
    body, t = [], 0
    for i in range(n):
        body.append(_lin_row(t, (1.0, -1.0), (Elem("x_f", i), Elem("x_ref", i))))
        t += 1
    W = Minv @ np.diag(qf)
    for i in range(n):
        body.append(_lin_row(t, W[i], [T(j) for j in range(n)]))
        body.append(Store("d", i, T(t)))
        t += 1
    descent = Kernel("descent", "M Q_f (x_f - x_ref)",
                     (Tensor("x_o", (n,)), Tensor("x_f", (n,)), Tensor("x_ref", (n,))),
                     (Tensor("d", (n,)),), tuple(body), t)
    # Series: u = K lam; xdot = A x + B u; lamdot = -Q x - A^T lam.
    sb, t = [], 0
    for j in range(m):
        sb += [_lin_row(t, K[j], lams), Store("c", j, T(t))]
        t += 1
    final = tuple(sb)
    for i in range(n):
        sb.append(_lin_row(t, list(A[i]) + list(B[i]), xs + [T(j) for j in range(m)]))
        sb.append(Rate("x", i, T(t)))
        t += 1
        qrow = np.zeros(n)
        qrow[i] = -q[i]
        sb.append(_lin_row(t, list(qrow) + list(-A[:, i]), xs + lams))
        sb.append(Rate("lam", i, T(t)))
        t += 1
    series = ir.allocate(pmp_series("series_kernel", "PMP power series", order, n, m, tuple(sb), final, t))
    return _program(name, ("a", "b", "c"), ("u", "v"), (F, G, Mk, control, descent), series, algorithm,
                    sample_time=0.02, step_size=5.0, tolerance=1e-8, max_iterations=5000)


def linear_matrices():
    A = np.array([[0.0, 1.0, 0.0], [-2.0, -0.7, 0.3], [0.0, 0.25, -1.5]])
    B = np.array([[0.0, 0.0], [1.0, 0.0], [0.3, 1.0]])
    return A, B, np.array([1.0, 0.5, 2.0]), np.array([0.5, 0.5]), np.array([1.0, 1.0, 3.0])


PROGRAMS = {
    "damped": lambda: damped_program("simplified"),
    "damped_series": lambda: damped_program("series", name="damped_series"),
    "linear3": lambda: linear_program("series"),
    "linear3_simple": lambda: linear_program("simplified", name="linear3_simple"),
}


# ---------------------------------------------------------------------------------------
# References shared by the emitter tests: interp, for kernels and whole procedures (the
# controller algorithms of algorithms/; interp itself is checked against closed forms
# in tests/test_interp.py)

import functools  # noqa: E402
import importlib.util  # noqa: E402
import itertools  # noqa: E402
from pathlib import Path  # noqa: E402

from gdnmpc_gen import interp  # noqa: E402

_counter = itertools.count()


def assert_close(got, want, rtol, what=""):
    """|got - want| <= rtol (|want| + max|want|): relative, with the array's own magnitude
    as the floor so that exact zeros do not demand exact bits."""
    got, want = np.asarray(got, dtype=float), np.asarray(want, dtype=float)
    assert got.shape == want.shape, (what, got.shape, want.shape)
    scale = float(np.max(np.abs(want))) if want.size else 0.0
    err = np.abs(got - want)
    bound = rtol * (np.abs(want) + scale)
    bad = np.argwhere(~(err <= bound))
    assert bad.size == 0, f"{what}: max rel err {np.max(err / (np.abs(want) + scale + 1e-300)):.3g} > {rtol}"


def kernel(program, name, **inputs):
    """A kernel's first output on interp (theta: the spec's parameter values by default)."""
    k = program.kernel(name)
    if any(t.role == ir.THETA for t in k.inputs) and "theta" not in inputs:
        inputs["theta"] = theta0(program)
    return interp.run_kernel(k, **inputs)[k.outputs[0].name]


def theta0(program):
    from gdnmpc_gen.emit.c import theta0 as t0
    return t0(program)


def series_at(program, x0, lam0, theta=None):
    """interp's PMP series (theta: the spec's parameter values by default)."""
    extra = {}
    if program.parameters:
        extra["theta"] = theta0(program) if theta is None else theta
    return interp.run_series(program.series, x0, lam0, **extra)


SPEC_DIR = Path(__file__).resolve().parent.parent / "specs"
SPEC_KEYS = [f"spec:{p.stem}" for p in sorted(SPEC_DIR.glob("*.yaml"))]


@functools.lru_cache(maxsize=None)
def program_for(key: str) -> ir.Program:
    """A fixture by name, or `spec:<stem>` built from specs/<stem>.yaml by the real pipeline;
    `spec:<stem>@<algorithm>` is that spec with the other algorithm."""
    if key in PROGRAMS:
        return PROGRAMS[key]()
    from gdnmpc_gen import compiler
    stem, _, algorithm = key.split(":", 1)[1].partition("@")
    program = compiler.build_program(SPEC_DIR / f"{stem}.yaml")
    if algorithm:
        settings = tuple((k, algorithm if k == "algorithm" else v) for k, v in program.settings)
        program = algorithms.attach(dataclasses.replace(program, settings=settings, name=f"{program.name}_alt"))
    return program


#: every spec with the other algorithm too (the default is simplified), for the controller
#: tests: each algorithm on each spec
SPEC_ALT_KEYS = [f"spec:{p.stem}@{'simplified' if 'algorithm: series' in p.read_text() else 'series'}"
                 for p in sorted(SPEC_DIR.glob("*.yaml"))]


@functools.lru_cache(maxsize=None)
def reference_values(fixture: str, n: int = 200, seed: int = 7):
    """n seeded random inputs (states within 1 of x-bar) and interp's outputs for every
    generated function."""
    program = program_for(fixture)
    rng = np.random.default_rng(seed)
    nx = program.nx
    xbar = np.array(program.x_bar, dtype=float) if program.x_bar else np.zeros(nx)
    rows = []
    for _ in range(n):
        x, lam, xf, xr = (rng.uniform(-1, 1, nx) for _ in range(4))
        x, xf, xr = x + xbar, xf + xbar, xr + xbar
        t = float(rng.uniform(0, program.sample_time))
        ser = series_at(program, x, lam)
        rows.append(dict(x=x, lam=lam, x_f=xf, x_ref=xr, t=t,
                         F=kernel(program, "F", x=x), G=kernel(program, "G", x=x),
                         M=kernel(program, "M", x=x), control=kernel(program, "control", x=x, lam=lam),
                         descent=kernel(program, "descent", x_o=x, x_f=xf, x_ref=xr),
                         a=ser["a"], b=ser["b"], c=ser["c"],
                         sx=interp.evaluate_series(ser["a"], t), slam=interp.evaluate_series(ser["b"], t)))
    return program, rows


def interp_steps(program, lam0, measurements, references, step_size=None, at_fraction=0.3):
    """The controller on the interpreter (the reference for C and Python): per step
    (u, lam, input_at(at_fraction Ts), code). interp's procedures are checked against closed
    forms in tests/test_interp.py."""
    ctl = interp.Controller(program, lam0)
    if step_size is not None:
        ctl.state["step_size"] = float(step_size)
    out = []
    for xm, xr in zip(measurements, references):
        code0, u = ctl.step(xm, xr)
        assert code0 in (0, 1), code0   # 1: newton not converged from a random start (a result too)
        code, at = ctl.input_at(at_fraction * program.sample_time)
        assert code == 0, code
        out.append((u, ctl.lam.copy(), at, code0))
    return out


def interp_offline(program, x0, x_target, lam_start, step_size, tolerance, max_iterations):
    """Algorithm 1 on the interpreter: (converged, lam, iterations)."""
    status, lam, it = interp.offline_init(program, x0, x_target, lam_start, step_size, tolerance,
                                          max_iterations)
    return status == 0, lam, it


def load_module(path):
    """Import a generated Python file under a unique name."""
    spec = importlib.util.spec_from_file_location(f"gen_{next(_counter)}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# ---------------------------------------------------------------------------------------
# Random programs: any well-formed IR, not just what the symbolic stage happens to emit

import random  # noqa: E402

_COEFS = (1.0, -1.0, 0.5, -2.25, 3.0, 1e-3, -0.0, 0.1, 1.0 / 3.0)


def _coef(r: random.Random) -> float:
    return r.choice(_COEFS) if r.random() < 0.7 else r.uniform(-2.0, 2.0)


def _random_body(r, pool, ntemp0, allow_const, size):
    stmts, t = [], ntemp0
    pool = list(pool)
    for _ in range(size):
        ops = pool + ([Const(_coef(r))] if allow_const else [])
        if r.random() < 0.45 and pool:
            stmts.append(Mul(t, r.choice(ops), r.choice(pool)))
        else:
            terms = tuple((_coef(r), r.choice(ops)) for _ in range(r.randint(0, 4)))
            stmts.append(Lin(t, _coef(r) if r.random() < 0.5 else 0.0, terms))
        pool.append(Temp(t))
        t += 1
    return stmts, pool, t


def random_program(seed: int, algorithm: str | None = None) -> ir.Program:
    r = random.Random(seed)
    nx, nu, order = r.randint(1, 4), r.randint(1, 3), r.randint(0, 5)
    name = f"rnd{seed % 1000}"

    def kernel(kname, inputs, outputs):
        pool = [Elem(a, i) for a, n in inputs for i in range(n)]
        body, pool, nt = _random_body(r, pool, 0, True, r.randint(0, 10))
        for out, n in outputs:
            body += [Store(out, i, r.choice(pool + [Const(_coef(r))])) for i in range(n)]
        return Kernel(kname, f"random {kname}", tuple(Tensor(a, (n,)) for a, n in inputs),
                      tuple(Tensor(o, (n,)) for o, n in outputs), tuple(body), nt)

    kernels = (kernel("F", [("x", nx)], [("f", nx)]), kernel("G", [("x", nx)], [("g", nx * nu)]),
               kernel("M", [("x", nx)], [("m", nx * nx)]),
               kernel("control", [("x", nx), ("lam", nx)], [("u", nu)]),
               kernel("descent", [("x_o", nx), ("x_f", nx), ("x_ref", nx)], [("d", nx)]))
    pool = [Elem(a, i) for a in ("x", "lam") for i in range(nx)]
    body, pool, nt = _random_body(r, pool, 0, False, r.randint(1, 12))
    body += [Store("c", j, r.choice(pool)) for j in range(nu)]
    final = tuple(body)
    rates = [Rate(a, i, r.choice(pool)) for a in ("x", "lam") for i in range(nx)]
    r.shuffle(rates)
    body += rates
    series = ir.allocate(pmp_series("series_kernel", "random series", order, nx, nu, tuple(body), final, nt))
    return _program(name, tuple(f"s{i}" for i in range(nx)), tuple(f"i{j}" for j in range(nu)), kernels,
                    series, algorithm or r.choice(("simplified", "series")), sample_time=0.1, step_size=0.5)
