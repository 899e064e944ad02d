"""The generated C (built with gcc and clang, strict flags) against the IR interpreter."""

from __future__ import annotations

import ctypes
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import buildcache
from gdnmpc_gen import compiler, emit, interp
from gdnmpc_gen.emit import cbuild
from gdnmpc_gen.errors import EmitError
from ir_fixtures import (PROGRAMS, SPEC_ALT_KEYS, SPEC_KEYS, assert_close, kernel, program_for, random_program, interp_offline,
                         interp_steps, reference_values)

FIXTURES = sorted(PROGRAMS)
ALL = FIXTURES + SPEC_KEYS  # hand-built programs, then every spec in specs/
COMPILERS = ["gcc", "clang"]


def need(cc):
    if shutil.which(cc) is None:
        pytest.skip(f"{cc} is not installed (apt-get install -y {cc})")


class _Generated(dict):
    def __init__(self, factory):
        super().__init__()
        self.factory = factory

    def __missing__(self, key):
        program = program_for(key)
        d = self.factory.mktemp(key.replace(":", "_")) / "out"
        compiler.write_atomic(emit.render(program), d)
        self[key] = (program, d / "c")
        return self[key]


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """key -> (program, DIR/c), rendered on first use."""
    return _Generated(tmp_path_factory)


@pytest.fixture(scope="module")
def libs(generated, tmp_path_factory):
    cache = {}

    def get(fixture, cc="gcc", use_float=False):
        key = (fixture, cc, use_float)
        if key not in cache:
            need(cc)
            program, c_dir = generated[fixture]
            lib = cbuild.build_shared(c_dir, program.name, cc=cc, use_float=use_float,
                                      workdir=tmp_path_factory.mktemp("lib"))
            cache[key] = cbuild.CModule(lib, c_dir, program.name, use_float=use_float)
        return cache[key]
    return get


@pytest.mark.parametrize("use_float", [False, True], ids=["double", "float"])
@pytest.mark.parametrize("cc", COMPILERS)
@pytest.mark.parametrize("fixture", ALL)
def test_selftest_builds_without_warning_and_passes(generated, tmp_path, fixture, cc, use_float):
    need(cc)
    program, c_dir = generated[fixture]
    out = cbuild.run_selftest(c_dir, program.name, cc=cc, use_float=use_float, workdir=tmp_path)
    last = out.strip().splitlines()[-1]
    passed = int(last.split()[0])
    assert last == f"{passed} passed, 0 failed" and passed >= 40


def test_vendored_makefile_and_cmake(generated, tmp_path):
    program, c_dir = generated["damped_series"]
    work = tmp_path / "vendor"
    shutil.copytree(c_dir, work)
    make = subprocess.run(["make", "-s", "CC=gcc"], cwd=work, capture_output=True, text=True)
    assert make.returncode == 0, make.stderr
    assert make.stdout.strip().endswith("passed, 0 failed") and (work / "libdamped_series.a").exists()
    make = subprocess.run(["make", "-s", "float", "CC=clang" if shutil.which("clang") else "CC=gcc"],
                          cwd=work, capture_output=True, text=True)
    assert make.returncode == 0 and make.stdout.strip().endswith("passed, 0 failed"), make.stdout + make.stderr
    if shutil.which("cmake") is None:
        pytest.skip("cmake is not installed")
    build = tmp_path / "build"
    for cmd in (["cmake", "-S", str(work), "-B", str(build)], ["cmake", "--build", str(build)],
                ["ctest", "--test-dir", str(build), "--output-on-failure"]):
        r = subprocess.run(cmd, capture_output=True, text=True)
        assert r.returncode == 0, r.stdout + r.stderr


def test_header_compiles_as_cplusplus(generated, tmp_path):
    if shutil.which("g++") is None:
        pytest.skip("g++ is not installed")
    program, c_dir = generated["linear3"]
    src = tmp_path / "use.cpp"
    src.write_text('#include "linear3.h"\nint main() { linear3_controller_t c;\n'
                   '  return linear3_controller_init(&c, 0) + (int)linear3_controller_size() * 0; }\n')
    r = subprocess.run(["g++", "-std=c++11", "-Wall", "-Wextra", "-Werror", "-pedantic", "-fsyntax-only",
                        "-I", str(c_dir), str(src)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_library_has_only_prefixed_symbols_and_no_mutable_globals(libs, generated):
    program, c_dir = generated["damped"]
    libs("damped")
    obj = c_dir.parent / "nm.o"
    subprocess.run(["gcc", "-std=c99", "-O2", "-c", str(c_dir / "damped.c"), "-o", str(obj)], check=True)
    nm = subprocess.run(["nm", str(obj)], capture_output=True, text=True, check=True).stdout
    syms = [line.split() for line in nm.splitlines() if line.strip()]
    defined = [s[-1] for s in syms if len(s) == 3 and s[1] in "TtDdBbRr" and not s[-1].startswith(".")]
    assert defined and all(s.startswith("damped_") for s in defined), defined
    assert not [s for s in syms if len(s) == 3 and s[1] in "DdBb"], "mutable global state"
    undefined = [s[-1] for s in syms if s[0] == "U"]
    assert undefined == [], f"needs {undefined} (libm or libc at link time)"


# float: the series recurrences amplify single-precision rounding at |x - x-bar| ~ 1 to a few
# hundred eps (coupled_tanks' b: 9.0e-6 with full Cauchy products, 1.4e-5 with the Cauchy
# square, which rounds in another order), so 3e-5 there; double stays at 1e-12.
@pytest.mark.parametrize("cc,use_float,rtol", [("gcc", False, 1e-12), ("clang", False, 1e-12),
                                              ("gcc", True, 3e-5)], ids=["gcc", "clang", "gcc-float"])
@pytest.mark.parametrize("fixture", ALL)
def test_functions_match_interp(libs, fixture, cc, use_float, rtol):
    lib = libs(fixture, cc, use_float)
    program, rows = reference_values(fixture)
    for r in rows:
        assert_close(lib.F(r["x"]), r["F"], rtol, "F")
        assert_close(lib.G(r["x"]), r["G"], rtol, "G")
        assert_close(lib.M(r["x"]), r["M"], rtol, "M")
        assert_close(lib.control(r["x"], r["lam"]), r["control"], rtol, "control")
        assert_close(lib.descent(r["x"], r["x_f"], r["x_ref"]), r["descent"], rtol, "descent")
        a, b = lib.series_coefficients(r["x"], r["lam"])
        assert_close(a, r["a"], rtol, "a")
        assert_close(b, r["b"], rtol, "b")
        assert_close(lib.input_coefficients(r["x"], r["lam"]), r["c"], rtol, "c")
        x, lam = lib.series(r["x"], r["lam"], r["t"])
        assert_close(x, r["sx"], rtol, "series x")
        assert_close(lam, r["slam"], rtol, "series lam")


@pytest.mark.parametrize("use_float,rtol", [(False, 1e-12), (True, 1e-5)], ids=["double", "float"])
@pytest.mark.parametrize("fixture", ALL + SPEC_ALT_KEYS)  # each algorithm on each spec
def test_controller_sequence_matches_interp(libs, fixture, use_float, rtol):
    lib, program = libs(fixture, "gcc", use_float), program_for(fixture)
    if use_float and program.algorithm == "newton":
        rtol *= 10.0  # a Newton solve amplifies rounding by cond(J) (~10 for pendulum_newton)
    rng = np.random.default_rng(5)
    xbar = np.array(program.x_bar) if program.x_bar else 0.0
    xs = xbar + rng.uniform(-0.5, 0.5, (200, program.nx))
    rs = xbar + rng.uniform(-0.5, 0.5, (200, program.nx))
    lam0 = rng.uniform(-0.5, 0.5, program.nx)
    want = interp_steps(program, lam0, xs, rs, step_size=0.7)
    c = lib.controller()
    assert lib.controller_init(c, lam0) == 0
    assert c.step_size == pytest.approx(program.step_size, rel=1e-7) and c.started == 0
    c.step_size = 0.7
    for x, r, (u, lam, at, code) in zip(xs, rs, want):
        rc, got = lib.controller_step(c, x, r)
        assert rc == code   # 1: newton from a random jump did not converge, on interp too
        assert_close(got, u, rtol, "u")
        assert_close(np.array(c.lam[:]), lam, rtol, "lam")
        rc, got = lib.controller_input_at(c, 0.3 * program.sample_time)
        assert rc == 0
        assert_close(got, at, rtol, "input_at")


def test_controller_rejects_null_and_nonfinite_and_keeps_state(libs):
    lib = libs("damped_series")
    assert lib.controller_init(None) != 0
    c = lib.controller()
    assert lib.controller_init(c, [np.nan, 0.0]) != 0
    assert lib.controller_init(c) == 0 and list(c.lam) == [0.0, 0.0]
    assert lib.controller_input_at(c, 0.0)[0] != 0  # nothing to hold before the first step
    assert lib.controller_step(c, [0.1, 0.2], [0.0, 0.0])[0] == 0
    saved = bytes(c)
    for x, r in (([np.nan, 0.0], [0.0, 0.0]), ([0.0, np.inf], [0.0, 0.0]), ([0.0, 0.0], [-np.inf, 0.0]),
                 (None, [0.0, 0.0]), ([0.0, 0.0], None)):
        assert lib.controller_step(c, x, r)[0] != 0
        assert bytes(c) == saved
    c.step_size = float("nan")
    saved = bytes(c)
    assert lib.controller_step(c, [0.1, 0.2], [0.0, 0.0])[0] != 0  # non-finite result
    assert bytes(c) == saved
    assert lib.controller_input_at(c, float("nan"))[0] != 0


@pytest.mark.parametrize("fixture", ["damped", "linear3"])
def test_offline_init_converged_and_not(libs, fixture):
    lib, program = libs(fixture), PROGRAMS[fixture]()
    x0 = np.array([0.2, -0.1, 0.3][: program.nx])
    target = lib.series(x0, np.array([0.5, -0.8, 0.4][: program.nx]), program.sample_time)[0]
    ok, lam_ref, it_ref = interp_offline(program, x0, target, None, program.step_size, 1e-9, 3000)
    assert ok
    rc, lam, it = lib.offline_init_ex(x0, target, None, program.step_size, 1e-9, 3000)
    assert rc == 0 and it == it_ref
    assert_close(lam, lam_ref, 1e-9, "converged lam")
    rc, lam = lib.offline_init(x0, target)  # the spec's settings: tolerance 1e-9 or 1e-8
    assert rc == 0
    start = np.full(program.nx, 0.1)
    ok, lam_ref, _ = interp_offline(program, x0, target, start, program.step_size, 1e-9, 2)
    rc, lam, it = lib.offline_init_ex(x0, target, start, program.step_size, 1e-9, 2)
    assert not ok and (rc, it) == (1, 2)
    assert_close(lam, lam_ref, 1e-12, "last lam")
    assert lib.offline_init_ex(x0, [np.nan] * program.nx, None, 1.0, 1e-9, 2)[0] == -1
    assert lib.offline_init_ex(x0, target, None, 1.0, -1.0, 2)[0] == -1
    # A step size far too large diverges: reported as not converged with a finite lam.
    rc, lam, it = lib.offline_init_ex(x0, target, None, 1e200, 1e-12, 50)
    assert rc == 1 and np.all(np.isfinite(lam)) and it < 50


def test_build_failure_is_an_emit_error(generated, tmp_path):
    program, c_dir = generated["damped"]
    broken = tmp_path / "c"
    shutil.copytree(c_dir, broken)
    (broken / "damped.c").write_text((broken / "damped.c").read_text() + "\nstatic int unused_thing;\n")
    with pytest.raises(EmitError, match="unused"):
        cbuild.build_shared(broken, "damped", workdir=tmp_path / "w")
    assert isinstance(ctypes.CDLL, type)


PARANOID = ["-Wconversion", "-Wdouble-promotion", "-Wshadow", "-Wstrict-prototypes", "-Wmissing-prototypes",
            "-Wcast-qual", "-Wfloat-equal"]


@pytest.mark.parametrize("cc", COMPILERS)
@pytest.mark.parametrize("fixture", ALL)
def test_library_is_clean_under_firmware_warnings(generated, fixture, cc, tmp_path):
    """Beyond the required flags: what embedded projects commonly add (float and double)."""
    need(cc)
    program, c_dir = generated[fixture]
    for define in ([], [f"-D{program.name.upper()}_USE_FLOAT"]):
        r = subprocess.run([cc, *cbuild.STRICT_FLAGS, *PARANOID, *define, "-c", str(c_dir / f"{program.name}.c"),
                            "-o", str(tmp_path / "x.o")], capture_output=True, text=True)
        assert r.returncode == 0 and not r.stderr.strip(), r.stderr


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 10**6))
def test_random_programs_compile_cleanly_and_match_interp(seed, tmp_path):
    """Any well-formed IR (M = 0 included, dead temps, unused arguments, -0.0 and constants
    in stores): no warning under the strict flags, and the library agrees with interp."""
    program = random_program(seed)
    out = tmp_path / f"r{seed}"
    compiler.write_atomic(emit.render(program), out)
    cbuild.run_selftest(out / "c", program.name, workdir=out)
    lib = cbuild.CModule(cbuild.build_shared(out / "c", program.name, workdir=out), out / "c", program.name)
    rng = np.random.default_rng(seed)
    for _ in range(20):
        x, lam, xf, xr = (rng.uniform(-1, 1, program.nx) for _ in range(4))
        assert_close(lib.F(x), kernel(program, "F", x=x), 1e-12, "F")
        assert_close(lib.G(x).reshape(-1), kernel(program, "G", x=x), 1e-12, "G")
        assert_close(lib.M(x).reshape(-1), kernel(program, "M", x=x), 1e-12, "M")
        assert_close(lib.control(x, lam), kernel(program, "control", x=x, lam=lam), 1e-12, "control")
        assert_close(lib.descent(x, xf, xr), kernel(program, "descent", x_o=x, x_f=xf, x_ref=xr), 1e-12, "d")
        ser = interp.run_series(program.series, x, lam)
        a, b = lib.series_coefficients(x, lam)
        assert_close(a, ser["a"], 1e-12, "a")
        assert_close(b, ser["b"], 1e-12, "b")
        assert_close(lib.input_coefficients(x, lam), ser["c"], 1e-12, "c")


# ---------------------------------------------------------------------------------------
# A 12-state spec whose own step size diverges offline (AutoGenU's hexacopter)

HEXACOPTER = Path(__file__).resolve().parent / "data" / "hexacopter.yaml"


@pytest.fixture(scope="module")
def hexacopter():
    out = buildcache.compiled(HEXACOPTER)   # shared with test_validate_closed_loop (read only)
    return compiler.build_program(HEXACOPTER), out


@pytest.mark.parametrize("use_float", [False, True], ids=["double", "float"])
@pytest.mark.parametrize("cc", COMPILERS)
def test_hexacopter_selftest_passes_in_float_and_double(hexacopter, tmp_path, cc, use_float):
    """`make float` once failed here: its golden offline_init came from 3 iterations at the
    spec's mu = 100, which multiply the residual by ~1e7 each."""
    need(cc)
    program, out = hexacopter
    text = cbuild.run_selftest(out / "c", program.name, cc=cc, use_float=use_float, workdir=tmp_path)
    assert text.strip().endswith("52 passed, 0 failed")


def test_hexacopter_golden_offline_case_contracts_where_the_specs_mu_diverges(hexacopter):
    """M by hand at hover (x-bar: all rotors push straight up): M[8][8] = 6/(m^2 r) and
    M[9][9] = 3 (l/Ixx)^2 / r (the roll row's thrust weights -1/2, -1, -1/2, 1/2, 1, 1/2).
    At x0 the golden step is 1/(Ts lambda_max(M Q_f M)) from the generated module's M, the
    residual falls at every iterate, while at mu = 100 it grows by orders of magnitude."""
    from ir_fixtures import load_module
    from gdnmpc_gen import selftest
    program, out = hexacopter
    mod = load_module(out / "python" / "hexacopter.py")
    m, l, Ixx, r, Ts = 1.44, 0.23, 0.0348, 0.01, 0.01
    Mbar = mod.M(mod.X_BAR)
    assert Mbar[8, 8] == pytest.approx(6 / (m * m * r), rel=1e-14)
    assert Mbar[9, 9] == pytest.approx(3 * (l / Ixx) ** 2 / r, rel=1e-14)
    off = selftest.golden(program)["offline"]
    Qf = np.diag([1, 1, 1, 0.01, 0.01, 0, 0.01, 0.01, 0.01, 0.1, 0.1, 0.001])
    M0 = mod.M(off["x0"])
    safe = 1.0 / (Ts * np.linalg.eigvalsh(M0 @ Qf @ M0).max())
    assert 0.9 * safe < off["step_size"] <= safe   # safe, rounded down to two digits
    assert safe < 1e-4 < 100

    def residuals(step):
        lam, out_ = off["lam_start"].copy(), []
        for _ in range(4):
            xf = mod.series(off["x0"], lam, Ts)[0]
            d = mod.descent(off["x0"], xf, off["x_target"])
            out_.append(float(np.linalg.norm(d)))
            lam = lam + step * d
        return out_, lam

    good, _ = residuals(off["step_size"])
    assert all(b < a for a, b in zip(good, good[1:]))
    bad, _ = residuals(100.0)
    assert all(b > 1e3 * a for a, b in zip(bad, bad[1:]))
    # the golden lam is the Python module's third iterate (another printer of the same IR)
    lam = off["lam_start"].copy()
    for _ in range(3):
        lam = lam + off["step_size"] * mod.descent(off["x0"], mod.series(off["x0"], lam, Ts)[0], off["x_target"])
    assert_close(off["lam"], lam, 1e-12, "golden offline lam")


def test_controller_layout_is_reported_by_the_library(libs):
    """cbuild builds the ctypes struct from `<name>_controller_field`; the offsets by hand
    for damped_series (double, NX 2, NU 1, M 6): lam 0, x_prev 16, u 32, coef 40 (7 reals),
    step_size 96, started 104, size 112 (int padded to the double alignment)."""
    lib = libs("damped_series")
    names = [n for n, _ in lib.Controller._fields_]
    assert names == [f.var.name for f in PROGRAMS["damped_series"]().state]
    assert [getattr(lib.Controller, n).offset for n in names] == [0, 16, 32, 40, 96, 104]
    assert ctypes.sizeof(lib.Controller) == 112
    f = lib.lib.damped_series_controller_field
    assert f(6, ctypes.byref(ctypes.c_size_t()), ctypes.byref(ctypes.c_size_t()),
             ctypes.byref(ctypes.c_char())) is None
    flt = libs("damped_series", "gcc", True)
    assert [getattr(flt.Controller, n).offset for n in names] == [0, 8, 16, 20, 48, 52]
