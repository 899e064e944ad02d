"""The header-only C++17 wrapper <name>.hpp: a C++ program built with g++ -std=c++17 -Wall
-Wextra -Werror -pedantic calls it beside the C API on the self-test's golden inputs; the
two must agree bit for bit (checked in the program, which exits 1 otherwise), and the
wrapper's outputs, printed as hex floats, must match the IR interpreter's golden values.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

import buildcache
from gdnmpc_gen import compiler
from gdnmpc_gen import selftest

REPO = Path(__file__).resolve().parents[1]
SPEC_FILES = sorted((REPO / "specs").glob("*.yaml"))
IDS = [p.stem for p in SPEC_FILES]
CXX = [c for c in ("g++", "clang++") if shutil.which(c)]
CXXFLAGS = ["-std=c++17", "-Wall", "-Wextra", "-Werror", "-pedantic"]
CFLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2"]


def _hex(values) -> str:
    return ", ".join(float(v).hex() for v in np.asarray(values, dtype=float).reshape(-1))


PROGRAM = """\
#include "{p}.hpp"

#include <cmath>
#include <cstdio>
#include <cstring>
#include <limits>

namespace w = {p};

static int mismatches = 0;

template <class A>
static void same(const char *what, const A &got, const w::real_t *want, std::size_t n)
{{
    if (got.size() != n || std::memcmp(got.data(), want, n * sizeof(w::real_t)) != 0) {{
        std::printf("MISMATCH %s\\n", what);
        ++mismatches;
    }}
}}

template <class A>
static void show(const char *what, const A &v)
{{
    std::printf("%s", what);
    for (auto x : v) {{
        std::printf(" %a", static_cast<double>(x));
    }}
    std::printf("\\n");
}}

int main()
{{
    static_assert(w::Controller::NX == {P}_NX && w::Controller::NU == {P}_NU, "sizes");
    static_assert(w::NX == {nx} && w::NU == {nu}, "sizes");
    const w::State x{{{{ {x} }}}}, lam{{{{ {lam} }}}}, x_f{{{{ {x_f} }}}}, x_ref{{{{ {x_ref} }}}};
    w::real_t c_out[{P}_NX * {P}_NX];

    const w::State f = w::F(x);
    {p}_F(x.data(), c_out);
    same("F", f, c_out, {P}_NX);
    show("F", f);
    const w::GMatrix g = w::G(x);
    {p}_G(x.data(), c_out);
    same("G", g, c_out, {P}_NX * {P}_NU);
    show("G", g);
    const w::MMatrix m = w::M(x);
    {p}_M(x.data(), c_out);
    same("M", m, c_out, {P}_NX * {P}_NX);
    show("M", m);
    const w::Input u = w::control(x, lam);
    {p}_control(x.data(), lam.data(), c_out);
    same("control", u, c_out, {P}_NU);
    show("control", u);
    const w::State d = w::descent(x, x_f, x_ref);
    {p}_descent(x.data(), x_f.data(), x_ref.data(), c_out);
    same("descent", d, c_out, {P}_NX);
    show("descent", d);

    const w::State lam0{{{{ {lam0} }}}};
    w::Controller ctl;
    {p}_controller_t c;
    std::memset(&c, 0, sizeof c);
    if (ctl.init(lam0) != 0 || {p}_controller_init(&c, lam0.data()) != 0 || ctl.started()) {{
        std::printf("MISMATCH init\\n");
        ++mismatches;
    }}
    same("init lam", ctl.lam(), c.lam, {P}_NX);
    if (ctl.step_size() != {P}_STEP_SIZE) {{
        ++mismatches;
    }}
{steps}
    if (!ctl.started()) {{
        ++mismatches;
    }}
    w::Input u_at{{}};
    w::real_t c_at[{P}_NU];
    if (ctl.input_at({P}_R(0.5) * w::Controller::SAMPLE_TIME, u_at) != 0
        || {p}_controller_input_at(&c, {P}_R(0.5) * {P}_SAMPLE_TIME, c_at) != 0) {{
        ++mismatches;
    }}
    same("input_at", u_at, c_at, {P}_NU);
    show("input_at", u_at);

    /* a rejected step leaves the wrapped state as it was */
    const {p}_controller_t saved = ctl.c_state();
    w::State bad = x;
    bad[0] = std::numeric_limits<w::real_t>::quiet_NaN();
    w::Input u_bad{{}};
    if (ctl.step(bad, x_ref, u_bad) == 0 || std::memcmp(&saved, &ctl.c_state(), sizeof saved) != 0) {{
        std::printf("MISMATCH NaN step\\n");
        ++mismatches;
    }}
    ctl.set_step_size({P}_R(0.5) * {P}_STEP_SIZE);
    if (ctl.c_state().step_size != {P}_R(0.5) * {P}_STEP_SIZE) {{
        ++mismatches;
    }}

    w::State lam_w{{}};
    w::real_t lam_c[{P}_NX];
    const int rc_w = w::offline_init(x, x_ref, lam_w, &lam0);
    const int rc_c = {p}_offline_init(x.data(), x_ref.data(), lam0.data(), lam_c);
    if (rc_w != rc_c) {{
        ++mismatches;
    }}
    same("offline_init", lam_w, lam_c, {P}_NX);
    std::printf("offline_init %d\\n", rc_w);
{params}{preview}
    std::printf("%d mismatches\\n", mismatches);
    return mismatches != 0;
}}
"""

PREVIEW = """\
    {{
        /* newton's preview form with every node x_ref: the simple form's step, to the bit */
        w::Controller a, b;
        w::Controller::Preview nodes{{}};
        for (std::size_t j = 0; j < nodes.size(); ++j) {{
            nodes[j] = x_ref[j % {P}_NX];
        }}
        w::Input ua{{}}, ub{{}};
        if (a.step(x, x_ref, ua) != 0 || b.step_preview(x, nodes, ub) != 0) {{
            std::printf("MISMATCH preview status\\n");
            ++mismatches;
        }}
        same("preview u", ub, ua.data(), {P}_NU);
        same("preview lam", b.lam(), a.c_state().lam, {P}_NX);
    }}
"""

PARAMS = """\
    {{
        /* set_parameters through the wrapper and the C API: the same state, byte for byte */
        const w::Parameters pw{{{{ {p_new} }}}};
        w::Controller cw;
        {p}_controller_t cc;
        std::memset(&cc, 0, sizeof cc);
        if (cw.init(lam0) != 0 || {p}_controller_init(&cc, lam0.data()) != 0
            || cw.set_parameters(pw) != 0 || {p}_controller_set_parameters(&cc, pw.data()) != 0
            || std::memcmp(&cc, &cw.c_state(), sizeof cc) != 0) {{
            std::printf("MISMATCH set_parameters\\n");
            ++mismatches;
        }}
        std::array<w::real_t, {P}_NTHETA> theta{{}};
        std::memcpy(theta.data(), cw.c_state().theta, sizeof theta);
        show("theta", theta);
        w::Parameters bad = pw;
        bad[0] = std::numeric_limits<w::real_t>::infinity();
        const {p}_controller_t saved = cw.c_state();
        if (cw.set_parameters(bad) == 0 || std::memcmp(&saved, &cw.c_state(), sizeof saved) != 0) {{
            std::printf("MISMATCH set_parameters inf\\n");
            ++mismatches;
        }}
    }}
"""

STEP = """\
    {{
        const w::State xm{{{{ {x_meas} }}}}, xr{{{{ {x_ref} }}}};
        w::Input uw{{}};
        w::real_t uc[{P}_NU];
        const int rw = ctl.step(xm, xr, uw), rc = {p}_controller_step(&c, xm.data(), xr.data(), uc);
        if (rw != 0 || rc != 0) {{
            std::printf("MISMATCH step {i} status\\n");
            ++mismatches;
        }}
        same("step {i} u", uw, uc, {P}_NU);
        same("step {i} lam", ctl.lam(), c.lam, {P}_NX);
        same("step {i} stored u", ctl.u(), c.u, {P}_NU);
        show("step{i}_u", uw);
        show("step{i}_lam", ctl.lam());
    }}
"""


@pytest.fixture(scope="module")
def generated():
    out = {}
    for spec in SPEC_FILES:
        d = buildcache.compiled(spec).resolve()   # once per run, read only
        (header,) = sorted((d / "c").glob("*.h"))
        out[spec.stem] = (d / "c", header.stem, compiler.build_program(spec))
    return out


def _source(name: str, program, gold: dict) -> str:
    cs = gold["cases"][0]
    steps = "".join(STEP.format(p=name, P=name.upper(), i=i, x_meas=_hex(st["x_meas"]), x_ref=_hex(st["x_ref"]))
                    for i, st in enumerate(gold["steps"]))
    params = (PARAMS.format(p=name, P=name.upper(), p_new=_hex(gold["parameters"]["p"]))
              if program.parameters else "")
    preview = PREVIEW.format(P=name.upper()) if program.algorithm == "newton" else ""
    return PROGRAM.format(p=name, P=name.upper(), nx=program.nx, nu=program.nu, x=_hex(cs["x"]),
                          lam=_hex(cs["lam"]), x_f=_hex(cs["x_f"]), x_ref=_hex(cs["x_ref"]),
                          lam0=_hex(gold["lam0"]), steps=steps, params=params, preview=preview)


def _parse(stdout: str) -> dict[str, np.ndarray]:
    out = {}
    for line in stdout.splitlines():
        key, *vals = line.split()
        if vals and all(v.startswith(("0x", "-0x")) for v in vals):
            out[key] = np.array([float.fromhex(v) for v in vals])
    return out


@pytest.mark.skipif(not CXX, reason="no C++ compiler (apt-get install -y g++)")
@pytest.mark.parametrize("precision", ["double", "float"])
@pytest.mark.parametrize("cxx", CXX)
@pytest.mark.parametrize("spec", IDS)
def test_wrapper_agrees_with_the_c_api_bit_for_bit(generated, spec, cxx, precision, tmp_path):
    c_dir, name, program = generated[spec]
    if cxx == "g++" and shutil.which("gcc") is None:
        pytest.skip("gcc not installed")
    cc = "gcc" if cxx == "g++" else "clang"
    flt = [f"-D{name.upper()}_USE_FLOAT"] if precision == "float" else []
    gold = selftest.golden(program)
    (tmp_path / "use_wrapper.cpp").write_text(_source(name, program, gold))
    for cmd in ([cc, *CFLAGS, *flt, "-c", str(c_dir / f"{name}.c"), "-o", f"{name}.o"],
                [cxx, *CXXFLAGS, "-O2", *flt, f"-I{c_dir}", "use_wrapper.cpp", f"{name}.o", "-o", "use_wrapper"]):
        proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=900)
        assert proc.returncode == 0 and not proc.stderr.strip(), f"{' '.join(cmd)}:\n{proc.stderr}"
    proc = subprocess.run([str(tmp_path / "use_wrapper")], capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0 and "0 mismatches" in proc.stdout, proc.stdout
    assert "MISMATCH" not in proc.stdout
    got = _parse(proc.stdout)
    cs = gold["cases"][0]
    want = {"F": cs["f"], "G": cs["g"], "M": cs["m"], "control": cs["u"], "descent": cs["d"]}
    for i, st in enumerate(gold["steps"]):
        want[f"step{i}_u"], want[f"step{i}_lam"] = st["u"], st["lam"]
    if gold["steps"][-1]["input_at"] is not None:
        want["input_at"] = gold["steps"][-1]["input_at"]
    else:                                   # Algorithm 3 holds the last step's input
        want["input_at"] = gold["steps"][-1]["u"]
    if program.parameters:  # the interpreter's theta at the new parameters
        want["theta"] = gold["parameters"]["theta"]
    tol = 1e-5 if precision == "float" else 1e-12
    assert sorted(got) == sorted(want)
    for key, w in want.items():
        w = np.asarray(w, dtype=float).reshape(-1)
        scale = max(1.0, float(np.max(np.abs(w))))
        assert got[key].shape == w.shape, key
        assert np.max(np.abs(got[key] - w)) <= tol * scale, (key, got[key], w)
    # offline_init from lam0 towards x_ref: status 0 or 1 (the C API's own contract)
    assert any(line in proc.stdout.splitlines() for line in ("offline_init 0", "offline_init 1"))
