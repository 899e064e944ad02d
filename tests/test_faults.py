"""Fault injection on the closed loop (issue 11, docs/limits.md has the table): measurement
noise, NaN bursts, a kick, seconds of saturation and a 20 % model mismatch, on the
quaternion attitude (|rates| <= 2 rad/s, exact flow) and the coupled tanks (pumps 0..3 V).
The controller keeps running, returns an error code exactly on the bad samples (and
changes nothing then), recovers, and C (ctypes) and Python give the same trajectory and
the same recovery time. A C fault replay runs clean under ASan + UBSan and valgrind."""

from __future__ import annotations

import math
import shutil
import subprocess

import numpy as np
import pytest

import fault_scenarios as fs
from limits_util import compile_spec, flow

GCC = shutil.which("gcc")
VALGRIND = shutil.which("valgrind")

# Measured recovery times (s) to the band (0.02 rad, 5 mm) after the fault ends, with
# anti-windup; the docs table is `python tests/fault_scenarios.py`. Kept to 0.05 s.
RECOVERY = {
    ("quaternion", 0): 0.0, ("quaternion", 1): 0.0, ("quaternion", 2): 4.89,
    ("quaternion", 3): 4.67, ("quaternion", 4): 0.0,
    ("tanks", 0): 0.48, ("tanks", 1): 1.18, ("tanks", 2): 0.94, ("tanks", 3): 0.99,
    ("tanks", 4): 1.18, ("tanks", 5): 1.05,
}
CASES = [(name, i) for name, plant in fs.PLANTS.items() for i in range(len(plant.cases))]


@pytest.fixture(scope="module")
def gens(tmp_path_factory):
    return {"quaternion": compile_spec(tmp_path_factory, "quadrotor_limited"),
            "tanks": compile_spec(tmp_path_factory, "tanks_limited")}


@pytest.fixture(scope="module")
def runs(gens):
    """Every case on Python and on C, computed once."""
    out = {}
    for name, i in CASES:
        plant = fs.PLANTS[name]
        case = plant.cases[i]
        out[(name, i)] = {b: fs.run(gens[name], plant, case, b) for b in ("python", "c")}
    return out


@pytest.mark.parametrize("name, i", CASES, ids=[f"{n}-{i}" for n, i in CASES])
def test_fault_case_keeps_running_reports_bad_input_and_recovers(runs, name, i):
    plant, case = fs.PLANTS[name], fs.PLANTS[name].cases[i]
    py, c = runs[(name, i)]["python"], runs[(name, i)]["c"]
    # C and Python: the same trajectory to the last bit, so the same recovery time
    assert np.array_equal(py["x"], c["x"]) and np.array_equal(py["u"], c["u"])
    assert np.array_equal(py["rc"], c["rc"])
    # an error code exactly on the bad samples (a NaN measurement), 0 everywhere else, and
    # a failed step changed nothing (C: the struct's bytes; Python: lam, x_prev, u)
    bad = np.any(~np.isfinite(py["meas"]), axis=1)
    assert np.array_equal(py["rc"] != 0, bad) and np.all(py["rc"][bad] == -1)
    assert py["unchanged"] and c["unchanged"]
    assert bad.sum() == (round(case.duration / py["t"][0]) if case.nan else 0)
    # inside the box, always
    lo, hi = (-2.0, 2.0) if name == "quaternion" else (0.0, 3.0)
    assert np.all(py["u"] >= lo) and np.all(py["u"] <= hi)
    # recovered, in the measured time
    assert py["recovery"] is not None and py["recovery"] == c["recovery"]
    assert py["recovery"] == pytest.approx(RECOVERY[(name, i)], abs=0.05)
    assert py["err"][-1] < plant.band / 4


def test_nan_burst_holds_the_input_and_the_plant_flows_open_loop(runs):
    """During the burst the application holds the last good input: the quaternion at the
    burst's end is the closed-form flow of the state at its start under that input."""
    r = runs[("quaternion", 1)]["python"]
    k0, k1 = r["k0"], r["k1"]
    u = r["u"][k0 - 1]
    assert np.all(r["u"][k0:k1] == u)
    Ts = r["t"][0]
    np.testing.assert_allclose(r["x"][k1 - 1], flow(r["x"][k0 - 1], u, (k1 - k0) * Ts), atol=1e-13)
    # the tanks' burst falls on a reference step: the input stays held, then the controller
    # takes over and settles as fast after the burst as the undisturbed step does after the step
    t = runs[("tanks", 1)]["python"]
    assert np.all(t["u"][t["k0"]:t["k1"]] == t["u"][t["k0"] - 1])
    assert t["recovery"] == pytest.approx(runs[("tanks", 4)]["python"]["recovery"], abs=0.02)


def test_kick_peaks_at_the_kick(runs):
    q = runs[("quaternion", 2)]["python"]
    assert q["peak"] == pytest.approx(math.radians(20), abs=2e-3)   # 20 deg plus one sample of the ramp
    t = runs[("tanks", 2)]["python"]
    assert 0.085 < t["peak"] < 0.1                                   # 10 cm, less the first sample's outflow


def test_saturation_for_seconds_recovers_only_with_anti_windup(gens, runs, tmp_path_factory):
    for name, i, lo_hi in (("quaternion", 3, 2.0), ("tanks", 3, 3.0)):
        plant, case = fs.PLANTS[name], fs.PLANTS[name].cases[i]
        r = runs[(name, i)]["python"]
        k0, k1 = r["k0"], r["k1"]
        # the actuator sits at its bound for most of the disturbance
        assert np.mean(np.any(r["u"][k0:k1] == lo_hi, axis=1)) > 0.9
        naw = compile_spec(tmp_path_factory, "quadrotor_limited" if name == "quaternion" else "tanks_limited",
                           fs.NAW[name])
        rn = fs.run(naw, plant, case, "python")
        assert r["recovery"] is not None
        assert rn["recovery"] is None or rn["recovery"] > 2 * r["recovery"]
        # 2.5 s after the disturbance the wound-up loop is still far off (bang-bang on the tanks)
        late = k1 + int(round(2.5 / r["t"][0]))
        assert float(np.max(rn["err"][late:])) > 4 * float(np.max(r["err"][late:]))


def test_mismatch_is_absorbed_by_the_integral_action(runs):
    """20 % slower body rates than the model: the roll ramp is tracked anyway (lam is an
    integrator); 20 % larger tanks: the step settles in about the nominal time."""
    q = runs[("quaternion", 4)]["python"]
    assert q["peak"] < 0.01 and q["err"][-1] < 1e-3
    assert float(np.mean(q["u"][-1000:, 0])) == pytest.approx(fs.ROLL_RATE / 0.8, rel=2e-2)
    t, base = runs[("tanks", 5)]["python"], runs[("tanks", 4)]["python"]
    assert abs(t["recovery"] - base["recovery"]) < 0.3


# --- the C fault replay under sanitizers ------------------------------------------------

HARNESS = r"""
#include <stdio.h>
#include <string.h>
#include "NAME.h"

/* Replays a recorded fault run: line 1 lam0, then per step x_meas and x_ref. Prints rc and,
 * on success, u (%.17g); checks that a failed step leaves the controller's bytes alone and
 * that NULL pointers and huge or infinite values are refused. */
int main(int argc, char **argv)
{
    NAME_controller_t c, saved;
    NAME_real_t lam0[UNAME_NX], x[UNAME_NX], r[UNAME_NX], u[UNAME_NU];
    int i, rc;
    FILE *f;
    if (argc != 2 || !(f = fopen(argv[1], "r"))) {
        return 2;
    }
    for (i = 0; i < UNAME_NX; ++i) {
        if (fscanf(f, "%lf", &lam0[i]) != 1) {
            return 3;
        }
    }
    memset(&c, 0, sizeof c); /* the struct's padding too, so memcmp compares defined bytes */
    if (NAME_controller_init(&c, lam0) != 0 || NAME_controller_init(NULL, lam0) != -1) {
        return 4;
    }
    for (;;) {
        for (i = 0; i < 2 * UNAME_NX; ++i) {
            double v;
            if (fscanf(f, "%lf", &v) != 1) {
                break;
            }
            if (i < UNAME_NX) {
                x[i] = v;
            } else {
                r[i - UNAME_NX] = v;
            }
        }
        if (i < 2 * UNAME_NX) {
            break;
        }
        memcpy(&saved, &c, sizeof c);
        rc = NAME_controller_step(&c, x, r, u);
        if (rc != 0 && memcmp(&saved, &c, sizeof c) != 0) {
            return 5;
        }
        printf("%d", rc);
        if (rc == 0) {
            for (i = 0; i < UNAME_NU; ++i) {
                printf(" %.17g", u[i]);
            }
        }
        printf("\n");
    }
    fclose(f);
    memcpy(&saved, &c, sizeof c);
    x[0] = 1e308; /* huge but finite: refused (state kept) or accepted with u inside the box */
    rc = NAME_controller_step(&c, x, r, u);
    if (rc != 0 && memcmp(&saved, &c, sizeof c) != 0) {
        return 6;
    }
    if (rc == 0) {
        NAME_real_t lo[UNAME_NU], hi[UNAME_NU];
        NAME_limits(lo, hi);
        for (i = 0; i < UNAME_NU; ++i) {
            if (!(u[i] >= lo[i] && u[i] <= hi[i])) {
                return 6;
            }
        }
    }
    fprintf(stderr, "huge measurement: rc %d\n", rc);
    memcpy(&saved, &c, sizeof c);
    x[0] = -x[0] * 10.0; /* -inf */
    if (NAME_controller_step(&c, x, r, u) != -1 || NAME_controller_step(&c, NULL, r, u) != -1
            || NAME_controller_step(&c, r, r, NULL) != -1 || memcmp(&saved, &c, sizeof c) != 0) {
        return 7;
    }
    return 0;
}
"""


def _replay_input(gen, plant, case, r) -> str:
    x0 = plant.ref(0.0, case)
    lines = [" ".join(repr(float(v)) for v in fs.lam0(gen, plant, x0))]
    for m, ref in zip(r["meas"], r["refs"]):
        lines.append(" ".join(repr(float(v)) for v in list(m) + list(ref)))
    return "\n".join(lines) + "\n"


def _expected(r) -> list[str]:
    out = []
    for rc, u in zip(r["rc"], r["u"]):
        out.append(str(rc) if rc else "0 " + " ".join(f"{float(v):.17g}" for v in u))
    return out


@pytest.fixture(scope="module")
def replay(gens, runs, tmp_path_factory):
    """The quaternion and tanks NaN-burst and noise runs as input files, and the harness
    source for each plant."""
    work = tmp_path_factory.mktemp("replay")
    cases = []
    for name, i in (("quaternion", 1), ("quaternion", 0), ("tanks", 1), ("tanks", 3)):
        g = gens[name]
        r = runs[(name, i)]["python"]
        steps = slice(0, 3000)   # enough to cover the fault (valgrind is slow)
        sub = {k: v[steps] for k, v in r.items() if isinstance(v, np.ndarray) and len(v) == len(r["t"])}
        inp = work / f"{name}_{i}.txt"
        inp.write_text(_replay_input(g, fs.PLANTS[name], fs.PLANTS[name].cases[i], sub))
        src = work / f"harness_{g.name}.c"
        src.write_text(HARNESS.replace("UNAME", g.name.upper()).replace("NAME", g.name))
        cases.append((g, src, inp, _expected(sub), 0.0))
    # full R, series input: the exact box projection (ProjectBox) in C, saturated for a while,
    # with a NaN burst; recorded from the Python controller on the exact flow
    g = compile_spec(tmp_path_factory, "quadrotor_full_r")
    ctl, Ts = g.py.Controller(), g.py.SAMPLE_TIME
    xr = np.array([math.cos(0.6), 0.0, math.sin(0.6) * 0.6, math.sin(0.6) * 0.8])
    x, u_hold = np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3)
    lines, want, at_bound = [" ".join(["0.0"] * 4)], [], 0
    for k in range(1500):
        meas = np.full(4, np.nan) if 500 <= k < 520 else x
        lines.append(" ".join(repr(float(v)) for v in list(meas) + list(xr)))
        try:
            u_hold = ctl.step(meas, xr)
            want.append("0 " + " ".join(f"{float(v):.17g}" for v in u_hold))
            at_bound += int(np.any(np.abs(u_hold[:1]) == 1.5) or u_hold[2] == 1.0)
        except ValueError:
            want.append("-1")
        x = flow(x, u_hold, Ts)
    assert at_bound > 50
    inp = work / "full_r.txt"
    inp.write_text("\n".join(lines) + "\n")
    src = work / f"harness_{g.name}.c"
    src.write_text(HARNESS.replace("UNAME", g.name.upper()).replace("NAME", g.name))
    # series input: the Cauchy products are np.dot in Python, a loop in C: last-bit differences
    cases.append((g, src, inp, want, 1e-14))
    return work, cases


def _same_output(stdout: str, want: list[str], atol: float) -> None:
    got = stdout.splitlines()
    assert len(got) == len(want)
    if atol == 0.0:
        assert got == want
        return
    for a, b in zip(got, want):
        fa, fb = a.split(), b.split()
        assert fa[0] == fb[0] and len(fa) == len(fb), (a, b)
        np.testing.assert_allclose([float(v) for v in fa[1:]], [float(v) for v in fb[1:]], rtol=0, atol=atol)


def _build(g, src, work, flags, tag):
    exe = work / f"harness_{g.name}_{tag}"
    c_dir = g.out / "c"
    cmd = [GCC, "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", *flags, f"-I{c_dir}",
           str(src), str(c_dir / f"{g.name}.c"), "-o", str(exe), "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and not proc.stderr.strip(), proc.stderr
    return exe


@pytest.mark.skipif(GCC is None, reason="gcc not installed")
def test_c_fault_replay_is_clean_under_asan_ubsan_and_matches_python(replay):
    work, cases = replay
    env = {"ASAN_OPTIONS": "detect_leaks=1:abort_on_error=1", "UBSAN_OPTIONS": "halt_on_error=1:print_stacktrace=1"}
    import os
    for g, src, inp, want, atol in cases:
        exe = _build(g, src, work, ["-O1", "-g", "-fsanitize=address,undefined", "-fno-omit-frame-pointer",
                                    "-fsanitize=float-cast-overflow"], "san")
        proc = subprocess.run([str(exe), str(inp)], capture_output=True, text=True, timeout=300,
                              env=dict(os.environ, **env))
        assert proc.returncode == 0, proc.stderr[-2000:]
        assert "runtime error" not in proc.stderr and "Sanitizer" not in proc.stderr
        _same_output(proc.stdout, want, atol)


@pytest.mark.skipif(VALGRIND is None or GCC is None, reason="valgrind (or gcc) not installed")
def test_c_fault_replay_is_clean_under_valgrind(replay):
    work, cases = replay
    for g, src, inp, want, atol in cases[::2]:     # the NaN bursts: quaternion, tanks, full R
        exe = _build(g, src, work, ["-O0", "-g"], "vg")
        proc = subprocess.run([VALGRIND, "--error-exitcode=3", "--leak-check=full", str(exe), str(inp)],
                              capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr[-2000:]
        assert "ERROR SUMMARY: 0 errors from 0 contexts" in proc.stderr
        _same_output(proc.stdout, want, atol)
