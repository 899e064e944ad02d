"""`expansion: exact` (issue 19, docs/exact.md): the Taylor-mode recurrences of ir.Func
against SymPy's own series, their tangents against SymPy's derivative, the generated C
against interp bit for bit (gcc and clang, strict flags, compact and unrolled), the exact
model's series against cvodes over one sub-interval, the loader's refusals through the
CLI, and a newton closed loop against a CasADi reference loop."""

from __future__ import annotations

import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import sympy as sp

import buildcache
from gdnmpc_gen import interp, ir, program as program_mod, spec as spec_mod
from gdnmpc_gen.decompose import Builder
from gdnmpc_gen.emit import cbuild
from gdnmpc_gen.errors import DerivationError, SpecError
from gdnmpc_gen.validate.reference import Shooter, System, TrackingShooter, plant_integrator

REPO = Path(__file__).resolve().parents[1]
X = sp.Symbol("x0", real=True)
T = sp.Symbol("t", real=True)
M = 8


def exact_text(path: Path) -> str:
    """The spec's text with its expansion mapping replaced by `expansion: exact`."""
    text = path.read_text()
    out = re.sub(r"^expansion:\n((?:[ \t]+.*|[ \t]*#.*)\n)+", "expansion: exact\n", text, flags=re.M)
    assert "expansion: exact" in out
    return out


def one_state_kernel(expr: sp.Expr) -> ir.SeriesKernel:
    """x' = 1 (x(t) = x0 + t) and the series of expr(x(t)) stored in c: the lowering, the
    recurrences and interp at once (a composed case puts non-linear series into the
    functions' operands)."""
    b = Builder({X: ir.Elem("x", 0)}, series=True)
    one = b.lin(1.0, [])
    val = b.operand(expr)
    body = tuple(b.stmts) + (ir.Rate("x", 0, one), ir.Store("c", 0, val))
    final = tuple(ir.live(body, (ir.Store,)))
    nt, body, final = ir.compact(body, final)
    k = ir.SeriesKernel(name="f", doc="test", order=M, inputs=(ir.Tensor("x0", (1,)),),
                        outputs=(ir.Tensor("a", (M + 1, 1)), ir.Tensor("c", (M + 1, 1))),
                        series=(ir.SeriesVar("x", "x0", "a", 1),), body=body, final=final, ntemps=nt)
    k = ir.allocate(k)
    ir.verify(k)
    return k


# (expression, x0): each function alone and composed, at a point inside its domain
CASES = [
    (sp.sin(X), 0.37), (sp.cos(X), -0.81), (sp.tan(X), 0.21), (sp.exp(X), 0.43), (sp.log(X), 0.62),
    (sp.sqrt(X), 0.55), (X ** sp.Rational(3, 2), 0.7), (X ** sp.Float(-0.7), 0.9), (X ** -3, 0.8),
    (1 / (2 + X), 0.3), (sp.sinh(X), 0.27), (sp.cosh(X), -0.33), (sp.tanh(X), 0.45),
    (sp.asin(X), 0.12), (sp.acos(X), -0.18), (sp.atan(X), 0.66), (sp.atan2(X, 2 + X ** 2), 0.41),
    (sp.atan2(1 + X, -1 - X ** 2), 0.2), (sp.Abs(X), -0.35), (sp.Abs(X - 1), 0.25),
    (sp.sin(X) / (sp.Rational(3, 2) + sp.cos(X) ** 2), 0.3),
    (sp.exp(-X) * sp.log(2 + X) + sp.sqrt(1 + X ** 2), -0.4),
    (X * sp.cos(X) ** 2 * sp.sin(X) / (1 + sp.Rational(1, 10) * sp.sin(X) ** 2), 0.9),
    (sp.tanh(sp.sin(X)) * sp.asin(X / 3), 0.5),
]


def sympy_derivatives(expr, x0: float, n: int) -> list[float]:
    """f^(k)(x0) / k! for k < n: SymPy's Taylor coefficients of f(x0 + t) (40 digits)."""
    out, d = [], expr
    for k in range(n):
        out.append(float(sp.N(d.subs(X, sp.Float(repr(x0), 40)), 30) / sp.factorial(k)))
        d = sp.diff(d, X)
    return out


@pytest.mark.parametrize("expr,x0", CASES, ids=[str(c[0]) for c in CASES])
def test_recurrence_matches_sympy_series(expr, x0):
    k = one_state_kernel(expr)
    got = interp.run_series(k, [x0])["c"][:, 0]
    want = np.array(sympy_derivatives(expr, x0, M + 1))
    assert np.max(np.abs(got - want)) <= 1e-12 * max(1.0, float(np.max(np.abs(want))))
    # the tangent kernel (ir.ad): d c_k / d x0 = f^(k+1)(x0) / k!
    tk = ir.tangent(k, "ft", 1, fused=True)
    dgot = interp.run_series(tk, x0=[x0], dx0=[1.0])["dc"][:, 0]
    d = sympy_derivatives(expr, x0, M + 2)
    dwant = np.array([d[j + 1] * (j + 1) for j in range(M + 1)])
    assert np.max(np.abs(dgot - dwant)) <= 1e-11 * max(1.0, float(np.max(np.abs(dwant))))


def test_builder_refuses_a_term_without_recurrence():
    for bad in (sp.floor(X), sp.Max(X, 0), sp.Function("mystery")(X)):
        with pytest.raises(DerivationError, match="cannot take the term|not a polynomial"):
            Builder({X: ir.Elem("x", 0)}, series=True).operand(bad)


def test_flops_of_a_quotient_by_hand():
    """One div at order M: k = 0 one division, then 2k + 2 per order (k products and sums,
    the division, the subtraction count): sum over k = 1..M of 2k + 2, plus 1."""
    k = one_state_kernel(1 / (2 + X))
    div = [s for s in k.body if isinstance(s, ir.Func)]
    assert len(div) == 1 and div[0].kind == "div"
    assert sum(ir.func_flops(div[0], j) for j in range(M + 1)) == 1 + sum(2 * j + 2 for j in range(1, M + 1))


# --- the loader ------------------------------------------------------------------------

def test_exact_key_loads_and_taylor_default_is_unchanged():
    path = REPO / "specs" / "pendulum_newton.yaml"
    m = spec_mod.load_spec_text(exact_text(path), str(path))
    assert m.exact and m.taylor_order == 0
    # x-bar: validation.reference at t = 0 ([0.2 sin 0, 0.2 cos 0])
    assert [float(v) for v in m.x_bar] == [0.0, 0.2]
    assert not spec_mod.load_spec(path).exact


def test_exact_refuses_other_words_and_runtime_parameters():
    path = REPO / "specs" / "pendulum_newton.yaml"
    with pytest.raises(SpecError, match="mapping .* or the word exact"):
        spec_mod.load_spec_text(exact_text(path).replace("expansion: exact", "expansion: exactly"), str(path))
    rt = REPO / "specs" / "pendulum_runtime.yaml"
    with pytest.raises(SpecError, match="runtime") as e:
        spec_mod.load_spec_text(exact_text(rt), str(rt))
    assert e.value.key == "expansion"


def test_cli_compile_exit_2_names_key_and_term(tmp_path):
    """A power with a state in its exponent has no recurrence here: exit 2, the key, the term."""
    text = exact_text(REPO / "specs" / "pendulum_newton.yaml").replace(
        "- -g/l*sin(theta)", "- theta**omega - g/l*sin(theta)")
    spec = tmp_path / "bad.yaml"
    spec.write_text(text)
    proc = subprocess.run([sys.executable, "-m", "gdnmpc_gen.cli", "compile", str(spec), "-o", str(tmp_path / "o")],
                          cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    assert "dynamics.f[1]" in proc.stderr and "x0**x1" in proc.stderr and "bad.yaml" in proc.stderr


# --- generated code --------------------------------------------------------------------

ACADOS = REPO / "tests" / "specs" / "pendulum_cart_acados.yaml"


def compiled_exact(path: Path, extra: str = "") -> Path:
    text = path.read_text() if "expansion: exact" in path.read_text() else exact_text(path)
    if extra:
        text = text.replace("controller:\n", "controller:\n" + extra, 1)
    return buildcache.compiled(path, text)


@pytest.mark.parametrize("form", ["compact", "unrolled"])
@pytest.mark.parametrize("cc", ["gcc", "clang"])
def test_c_matches_interp_bit_for_bit(tmp_path, cc, form):
    if shutil.which(cc) is None:
        pytest.skip(f"needs {cc}")
    out = compiled_exact(ACADOS, f"  series_form: {form}\n")
    m = spec_mod.load_spec(buildcache.spec_path(out, ACADOS))
    prog = program_mod.build(m)
    assert any(isinstance(s, ir.Func) for s in prog.series.body)
    text = cbuild.run_selftest(out / "c", m.name, cc=cc, workdir=tmp_path)
    last = text.strip().splitlines()[-1]
    assert re.fullmatch(r"\d+ passed, 0 failed", last) and int(last.split()[0]) >= 40
    lib = cbuild.CModule(cbuild.build_shared(out / "c", m.name, cc=cc, workdir=tmp_path), out / "c", m.name)
    rng = np.random.default_rng(3)
    for _ in range(4):
        x = np.array([0.0, math.pi, 0.0, 0.0]) + rng.uniform(-1.5, 1.5, 4)
        lam = rng.uniform(-5, 5, 4)
        a, b = lib.series_coefficients(x, lam)
        want = interp.run_series(prog.series, x, lam)
        assert np.max(np.abs(np.asarray(a) - want["a"])) <= 1e-14 * max(1.0, np.max(np.abs(want["a"])))
        assert np.max(np.abs(np.asarray(b) - want["b"])) <= 1e-14 * max(1.0, np.max(np.abs(want["b"])))
        assert np.allclose(lib.F(x), [float(v) for v in np.asarray(interp.run_kernel(prog.kernel("F"), x=x)["f"]).ravel()],
                           rtol=1e-15, atol=0)


# --- the exact model's series against cvodes -------------------------------------------

SERIES_SPECS = [REPO / "specs" / f for f in ("damped_pendulum.yaml", "coupled_tanks.yaml", "pendulum_newton.yaml",
                                             "quadrotor_attitude.yaml")] + \
    [REPO / "tests" / "specs" / f for f in ("cartpole_newton.yaml", "hexacopter_newton.yaml",
                                            "pendulum_cart_acados.yaml")]


#: The hexacopter's 50 ms sub-interval at its M = 6 is a truncation error of 3e-4 here (its
#: Q on the positions and R = 0.01 make the costate fast; 9e-9 at M = 12): compared at M = 16
SERIES_ORDER = {"hexacopter_newton": 16}


def horner(coef: np.ndarray, t: float) -> np.ndarray:
    acc = np.zeros(coef.shape[1])
    for k in range(coef.shape[0] - 1, -1, -1):
        acc = acc * t + coef[k]
    return acc


@pytest.mark.parametrize("path", SERIES_SPECS, ids=[p.stem for p in SERIES_SPECS])
def test_exact_series_matches_cvodes(path):
    """The exact PMP system's series over one sub-interval against cvodes (abstol = reltol
    = 1e-14) on CasADi's own PMP of the exact F, G (validate/reference.py): <= 1e-10.
    Algorithms 1-3: the PMP kernel over Ts from costates of 0.1; newton: its tracking
    kernel over T/K about the reference x-bar and the spec's u_ref, from costates of
    0.01 R (inputs 0.01 off u_ref: where its Newton steps run)."""
    text = path.read_text() if path == ACADOS else exact_text(path)
    if path.stem in SERIES_ORDER:
        text = re.sub(r"^series:\n  order: \d+", f"series:\n  order: {SERIES_ORDER[path.stem]}", text, flags=re.M)
    m = spec_mod.load_spec_text(text, str(path))
    prog = program_mod.build(m)
    newton = m.controller.algorithm == "newton"
    h = float(dict(prog.settings)["sub_interval"]) if newton else float(m.controller.sample_time)
    system = System.from_model(m)
    xb = np.array([float(v) for v in m.x_bar])
    u_ref = np.array([float(v) for v in (m.u_ref or (0,) * m.nu)])
    if newton:
        sh = TrackingShooter(system, xb, u_ref, m.controller.terminal, abstol=1e-14, reltol=1e-14)
        kern = prog.kernel("newton_series")
    else:
        sh = Shooter(system, abstol=1e-14, reltol=1e-14)
    rng = np.random.default_rng(7)
    worst = 0.0
    for _ in range(3):
        x0 = xb + np.asarray(m.validation.radius) * rng.uniform(-1, 1, m.nx)
        if newton:
            lam0 = rng.uniform(-1, 1, m.nx) * 0.01 * float(np.max(np.abs(np.asarray(m.R, dtype=float))))
            out = interp.run_series(kern, x0=x0, lam0=lam0, r=xb, uref=u_ref)
            zr, _ = sh.flow(x0, lam0, h)
            ref = np.asarray(zr)
        else:
            lam0 = rng.uniform(-1, 1, m.nx) * 0.1
            out = interp.run_series(prog.series, x0, lam0)
            ref = np.concatenate(sh.flow(x0, lam0, h))
        got = np.concatenate([horner(out["a"], h), horner(out["b"], h)])
        worst = max(worst, float(np.max(np.abs(got - ref)) / max(1.0, np.max(np.abs(ref)))))
    print(f"{path.stem}: h = {h:g} s, M = {m.series_order}: {worst:.3g}")
    assert worst <= 1e-10, worst


# --- a newton closed loop on the exact model -------------------------------------------

def test_newton_closed_loop_through_a_large_angle_matches_casadi():
    """pendulum_newton with the exact model, from theta = 1.6 rad to its 0.3 rad set-point:
    the generated controller (20 warm-started Newton steps per sample: converged) against a loop that
    solves the same exact TPBVP with CasADi each sample, on the same cvodes plant. The
    order-5 Taylor model about 0 gets sin(1.6) wrong by 1e-2: its loop leaves the exact one."""
    from ir_fixtures import load_module
    path = REPO / "specs" / "pendulum_newton.yaml"
    extra = "  newton_iterations: 20\n"
    mod_e = load_module(compiled_exact(path, extra) / "python" / "pendulum_newton.py")
    mod_t = load_module(buildcache.compiled(path, path.read_text().replace("controller:\n", "controller:\n" + extra, 1))
                        / "python" / "pendulum_newton.py")
    m = spec_mod.load_spec(path)
    sysm = System.from_model(m)
    r = np.array([0.3, 0.0])
    u_ref = np.array(mod_e.Controller().u_ref, dtype=float)
    T_h = float(mod_e.HORIZON)
    ref = TrackingShooter(sysm, r, u_ref, str(mod_e.TERMINAL))
    plant = plant_integrator(sysm, float(m.controller.sample_time))
    x_ref, x_e, x_t = (np.array([1.6, 0.0]) for _ in range(3))
    ce, ct = mod_e.Controller(), mod_t.Controller()
    ts = np.linspace(0.0, float(m.controller.sample_time), 21)
    simpson = np.array([1.0] + [4.0 if i % 2 else 2.0 for i in range(1, 20)] + [1.0]) / 60.0
    lam = None
    dev_e = dev_t = 0.0
    for _ in range(60):
        lam, _ = ref.solve(x_ref, T_h, lam_guess=lam, segments=8, tol=1e-12)
        # the applied input: u(t)'s mean over the sample (docs/newton.md), by Simpson's rule
        us = [np.asarray(ref.u_fun(z[:2], z[2:])).reshape(-1)
              for z in (ref.flow(x_ref, lam, t)[0] if t > 0 else np.concatenate([x_ref, lam]) for t in ts)]
        u_ref_loop = sum(w * u for w, u in zip(simpson, us))
        x_ref = plant(x_ref, u_ref_loop)
        x_e = plant(x_e, np.asarray(ce.step(x_e, r), dtype=float))
        x_t = plant(x_t, np.asarray(ct.step(x_t, r), dtype=float))
        dev_e = max(dev_e, float(np.max(np.abs(x_e - x_ref))))
        dev_t = max(dev_t, float(np.max(np.abs(x_t - x_ref))))
    print(f"closed loop: max deviation exact {dev_e:.3g}, Taylor {dev_t:.3g}, final theta {x_ref[0]:.4f}")
    assert abs(x_ref[0] - 0.3) < 0.1       # the reference loop got near its set-point
    assert dev_e <= 1e-6, dev_e
    assert dev_t >= 1e-3, dev_t


def test_verify_refuses_malformed_function_statements():
    """Arity, the companion of a coupled kind, and a constant input as a series operand."""
    good = one_state_kernel(sp.sin(X) + 1 / (2 + X))
    f = next(s for s in good.body if isinstance(s, ir.Func) and s.kind == "sin")
    import dataclasses
    for bad in (dataclasses.replace(f, aux=None), dataclasses.replace(f, args=f.args * 2),
                dataclasses.replace(f, kind="cos")):
        k = dataclasses.replace(good, body=tuple(bad if s is f else s for s in good.body), final=(), slots=())
        with pytest.raises(ValueError, match="bad function statement"):
            ir.verify(k)
    k = dataclasses.replace(good, inputs=good.inputs + (ir.Tensor("theta", (1,)),), final=(), slots=(),
                            body=tuple(dataclasses.replace(f, args=(ir.Elem("theta", 0),)) if s is f else s
                                       for s in good.body))
    with pytest.raises(ValueError, match="constant input"):
        ir.verify(k)
