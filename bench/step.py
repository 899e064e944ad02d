"""Cost of one online controller step of the generated C, against a hand-written step.

    .venv/bin/python bench/step.py [--json] [--steps N] [--repeats R] [--no-callgrind] [--only NAME]

For each spec in specs/ and bench/specs/quadrotor12.yaml: compile it into a temp dir,
write a C harness there that runs `<name>_controller_step` over N precomputed
measurements (x-bar plus small smooth perturbations and a little noise, unit quaternions
for the attitude model, so lam stays finite), and report the best-of-R ns per step at
-O2 and at -O3 -march=native, callgrind instructions per step (when valgrind is
installed; repeatable, independent of machine load), flops of one step read off the IR
and the generated line counts. For quadrotor_attitude the harness also runs the
hand-written Algorithm 3 step of bench/hand/quadrotor_step.c on the same sequence,
checks that it returns the same u to 1e-12, and the ratio generated/hand is printed
(project goal: <= 1.3).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gdnmpc_gen import compiler, emit, ir  # noqa: E402
from gdnmpc_gen.errors import GdnmpcError  # noqa: E402

SPECS = sorted((ROOT / "specs").glob("*.yaml")) + [ROOT / "bench" / "specs" / "quadrotor12.yaml",
                                                   ROOT / "bench" / "specs" / "quadrotor_newton.yaml"]
UNIT_QUATERNION = (HAND_SPEC := "quadrotor_attitude", "quadrotor_newton")
HAND = ROOT / "bench" / "hand" / "quadrotor_step.c"
# Flops of bench/hand/quadrotor_step.c, counted by hand from its source:
# e 4, v = W.*H^T e 3*8, lam += mu H v 4*7, u = -V.*H^T lam 3*8.
HAND_FLOPS = 4 + 3 * 8 + 4 * 7 + 3 * 8
BUILDS = {"O2": ["-O2"], "O3n": ["-O3", "-march=native"]}
# valgrind 3.19 cannot decode AVX-512 (EVEX), which -march=native emits on this machine,
# so instruction counts are taken of the -O2 build only.
CALLGRIND_BUILDS = ("O2",)
BASE = ["-std=c99", "-D_POSIX_C_SOURCE=199309L", "-Wall", "-Wextra", "-Werror", "-pedantic"]


class BenchError(GdnmpcError):
    """A harness that does not build, fails its own checks, or prints nonsense."""


def sequence(P, steps: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Closed-loop-like measurements and references: x-bar plus slow sinusoids (a few
    percent of the state scale) and small noise. Quaternions are normalised so that the
    attitude model sees unit quaternions near its reference, as in flight."""
    rng = np.random.default_rng(seed)
    nx = P.nx
    xbar = np.array(P.x_bar if P.x_bar else [0.0] * nx, dtype=float)
    scale = np.maximum(np.abs(xbar), 1.0)
    k = np.arange(steps)[:, None]
    freq = 2 * math.pi * (1 + np.arange(nx)) / 997.0
    phase = rng.uniform(0, 2 * math.pi, nx)
    amp = 0.05 * scale
    xs = xbar + amp * np.sin(freq * k + phase) + 0.002 * scale * rng.standard_normal((steps, nx))
    xr = xbar + 0.5 * amp * np.sin(0.5 * freq * k) + np.zeros((steps, nx))
    if P.name in UNIT_QUATERNION:
        xs /= np.linalg.norm(xs, axis=1, keepdims=True)
        xr /= np.linalg.norm(xr, axis=1, keepdims=True)
    return xs, xr


def _c_array(name: str, a: np.ndarray) -> str:
    rows = ",\n".join("    {" + ", ".join(f"{v:.17g}" for v in row) + "}" for row in a)
    return f"static const double {name}[NSTEP][NX] = {{\n{rows}\n}};\n"


HARNESS = r"""/* Timing harness written by bench/step.py. */
#include "{name}.h"
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#define NSTEP {steps}
#define NX {P}_NX
#define NU {P}_NU

{xs}
{xr}

{hand_decl}

static double now_ns(void)
{{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec * 1e9 + (double)ts.tv_nsec;
}}

/* One pass over the sequence from a fresh controller; returns the sum of u (kept so the
 * compiler cannot drop the calls) or NAN on a failed step. */
static double pass_gen(double *u_out)
{{
    {name}_controller_t c;
    double u[NU], acc = 0.0;
    int k, j;
    {name}_controller_init(&c, NULL);
    for (k = 0; k < NSTEP; ++k) {{
        if ({name}_controller_step(&c, xs[k], xr[k], u) != 0) {{
            return NAN;
        }}
        acc += u[0];
        if (u_out) {{
            for (j = 0; j < NU; ++j) u_out[k * NU + j] = u[j];
        }}
    }}
    for (j = 0; j < NX; ++j) {{
        if (!isfinite(c.lam[j])) return NAN;
    }}
    return acc;
}}

{hand_pass}

int main(int argc, char **argv)
{{
    const char *mode = argc > 1 ? argv[1] : "time";
    int repeats = argc > 2 ? atoi(argv[2]) : 7;
    int passes = argc > 3 ? atoi(argv[3]) : 10;
    int r, p;
    double best_gen = 1e300, best_hand = 1e300, sink = 0.0;
    if (strcmp(mode, "gen") == 0) {{            /* one pass, for callgrind */
        printf("sink %.17g\n", pass_gen(NULL));
        return 0;
    }}
#if HAVE_HAND
    if (strcmp(mode, "hand") == 0) {{
        printf("sink %.17g\n", pass_hand(NULL));
        return 0;
    }}
    if (strcmp(mode, "check") == 0) {{
        static double ug[NSTEP * NU], uh[NSTEP * NU];
        double worst = 0.0, umax = 0.0;
        int i;
        if (isnan(pass_gen(ug)) || isnan(pass_hand(uh))) {{
            printf("error failed step\n");
            return 2;
        }}
        for (i = 0; i < NSTEP * NU; ++i) {{
            double d = fabs(ug[i] - uh[i]);
            if (d > worst) worst = d;
            if (fabs(ug[i]) > umax) umax = fabs(ug[i]);
        }}
        printf("maxdiff %.17g\numax %.17g\n", worst, umax);
        return worst <= 1e-12 * (umax > 1.0 ? umax : 1.0) ? 0 : 1;
    }}
#endif
    for (r = 0; r < repeats; ++r) {{
        double t0 = now_ns(), t;
        for (p = 0; p < passes; ++p) sink += pass_gen(NULL);
        t = (now_ns() - t0) / ((double)passes * NSTEP);
        if (t < best_gen) best_gen = t;
#if HAVE_HAND
        t0 = now_ns();
        for (p = 0; p < passes; ++p) sink += pass_hand(NULL);
        t = (now_ns() - t0) / ((double)passes * NSTEP);
        if (t < best_hand) best_hand = t;
#endif
    }}
    if (isnan(sink)) {{
        printf("error failed step\n");
        return 2;
    }}
    printf("gen_ns %.6f\n", best_gen);
#if HAVE_HAND
    printf("hand_ns %.6f\n", best_hand);
#else
    (void)best_hand;
#endif
    printf("sink %.17g\n", sink);
    return 0;
}}
"""

HAND_DECL = '#define HAVE_HAND 1\n#include "quadrotor_step.h"\n'

HAND_PASS = r"""static double pass_hand(double *u_out)
{
    quadrotor_hand_t c;
    double u[3], acc = 0.0;
    int k, j;
    quadrotor_hand_init(&c);
    for (k = 0; k < NSTEP; ++k) {
        if (quadrotor_hand_step(&c, xs[k], xr[k], u) != 0) {
            return NAN;
        }
        acc += u[0];
        if (u_out) {
            for (j = 0; j < 3; ++j) u_out[k * 3 + j] = u[j];
        }
    }
    for (j = 0; j < 4; ++j) {
        if (!isfinite(c.lam[j])) return NAN;
    }
    return acc;
}
"""


def _run(cmd, cwd, timeout=600) -> str:
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        raise BenchError(f"{' '.join(map(str, cmd))} failed (exit {proc.returncode}):\n"
                         f"{proc.stdout}{proc.stderr}")
    return proc.stdout + proc.stderr


def _field(text: str, key: str) -> float:
    m = re.search(rf"^{key} (\S+)$", text, re.M)
    if not m:
        raise BenchError(f"harness printed no {key}:\n{text}")
    return float(m.group(1))


def _callgrind(exe: Path, mode: str, fn: str, steps: int, cwd: Path) -> float:
    """Instructions executed inside fn (inclusive) per call, over one pass."""
    out = _run(["valgrind", "--tool=callgrind", "--callgrind-out-file=/dev/null",
                f"--toggle-collect={fn}", str(exe), mode], cwd)
    m = re.search(r"Collected\s*:\s*(\d+)", out)
    if not m:
        raise BenchError(f"no callgrind summary:\n{out}")
    return int(m.group(1)) / steps


def bench_spec(spec: Path, work: Path, steps: int, repeats: int, passes: int,
               callgrind: bool) -> dict:
    P = compiler.build_program(spec)
    out = work / P.name
    compiler.write_atomic(emit.render(P), out)
    c_dir = out / "c"
    name = P.name
    flops = ir.flops(P.kernel("descent")) + ir.flops(P.kernel("control"))
    if P.algorithm == "series":
        flops += ir.flops(P.series)
    if P.algorithm == "newton":
        flops = newton_flops(P)
    lines = {ext: len((c_dir / f"{name}.{ext}").read_text().splitlines()) for ext in ("c", "h")}
    xs, xr = sequence(P, steps)
    hand = name == HAND_SPEC
    if hand:
        shutil.copy(HAND, c_dir / HAND.name)
        shutil.copy(HAND.with_suffix(".h"), c_dir / HAND.with_suffix(".h").name)
    (c_dir / "bench_step.c").write_text(HARNESS.format(
        name=name, P=name.upper(), steps=steps, xs=_c_array("xs", xs), xr=_c_array("xr", xr),
        hand_decl=HAND_DECL if hand else "#define HAVE_HAND 0",
        hand_pass=HAND_PASS if hand else ""))
    row: dict = {"spec": str(spec.relative_to(ROOT)), "name": name, "nx": P.nx, "nu": P.nu,
                 "algorithm": P.algorithm, "taylor_order": P.taylor_order,
                 "flops_per_step": flops, "lines_c": lines["c"], "lines_h": lines["h"],
                 "steps": steps, "repeats": repeats, "passes": passes}
    sources = [f"{name}.c", "bench_step.c"] + ([HAND.name] if hand else [])
    for tag, opt in BUILDS.items():
        exe = c_dir / f"bench_{tag}"
        _run(["gcc", *BASE, *opt, *sources, "-o", exe.name, "-lm"], c_dir)
        if hand:
            chk = subprocess.run([str(exe), "check"], cwd=c_dir, capture_output=True, text=True)
            if chk.returncode != 0:
                raise BenchError(f"{name} {tag}: hand and generated u differ or a step "
                                 f"failed:\n{chk.stdout}{chk.stderr}")
            row[f"hand_maxdiff_{tag}"] = _field(chk.stdout, "maxdiff")
        res = _run([str(exe), "time", str(repeats), str(passes)], c_dir)
        row[f"ns_{tag}"] = _field(res, "gen_ns")
        if hand:
            row[f"hand_ns_{tag}"] = _field(res, "hand_ns")
            row[f"ratio_ns_{tag}"] = row[f"ns_{tag}"] / row[f"hand_ns_{tag}"]
        if callgrind and tag in CALLGRIND_BUILDS:
            row[f"instr_{tag}"] = _callgrind(exe, "gen", f"{name}_controller_step", steps, c_dir)
            if hand:
                row[f"hand_instr_{tag}"] = _callgrind(exe, "hand", "quadrotor_hand_step", steps, c_dir)
                row[f"ratio_instr_{tag}"] = row[f"instr_{tag}"] / row[f"hand_instr_{tag}"]
    if hand:
        row["hand_flops_per_step"] = HAND_FLOPS
    return row


def newton_flops(P) -> int:
    """Flops of one warm-started newton step on its usual path (the plain Newton step taken
    after one trial), read off the IR: per iteration K sub-intervals of the tangent kernel
    (fused with the primal series; with a lower jacobian_order plus the primal series
    kernel) and their Horner evaluations (2 M flops per coefficient column), the residual
    and Jacobian kernels, the normal equations (J'J: n^3 multiply-adds), two Gaussian
    eliminations (damped and plain, each 2/3 n^3 + 2 n^2), the step-length norms and one
    trial shooting (K series + Horner); the first sub-interval's lam(Ts) kept by both
    shootings, then the mean input."""
    n, m, M = P.nx, P.nu, P.series_order
    K, iters = P.setting("intervals"), P.setting("newton_iterations")
    f = lambda name: ir.flops(P.kernel(name))  # noqa: E731
    horner = lambda cols, order=M: 2 * order * cols  # noqa: E731
    tk = P.kernel("newton_tangent")
    shoot = K * (f("newton_series") + horner(2 * n))
    tangent = K * (f("newton_tangent") + horner(2 * n * n, tk.order) + horner(2 * n))
    if tk.order != M:
        tangent += K * f("newton_series")
    solve = (2 * n ** 3) // 3 + 2 * n * n
    normal = 2 * n ** 3 + 2 * n * n + 2 * n + 1   # the newton_normal subroutine: J'J, its damping, -J'res
    per_it = tangent + 2 * f("newton_residual") + f("newton_jacobian") + normal \
        + 2 * solve + shoot + 6 * n + 2 * horner(n)
    return iters * per_it + horner(m)


def _fmt(v, spec=".1f") -> str:
    return "-" if v is None else format(v, spec)


def table(rows: list[dict], callgrind: bool) -> str:
    head = (f"{'controller':<26} {'n':>3} {'m':>2} {'alg':>10} {'flops':>6} {'lines .c':>8} "
            f"{'ns -O2':>8} {'ns -O3n':>8}" + (f" {'instr -O2':>10}" if callgrind else ""))
    out = [head, "-" * len(head)]
    for r in rows:
        entries = [(r["name"], "", r["flops_per_step"], r["lines_c"], "ns_O2", "ns_O3n", "instr_O2", None)]
        if "hand_ns_O2" in r:
            entries.append((f"{r['name']} (hand)", "", r["hand_flops_per_step"], None,
                            "hand_ns_O2", "hand_ns_O3n", "hand_instr_O2", None))
            entries.append(("  ratio generated/hand", "ratio", None, None, "ratio_ns_O2",
                            "ratio_ns_O3n", "ratio_instr_O2", None))
        for label, kind, fl, lc, a, b, c, d in entries:
            sp = ".2f" if kind == "ratio" else ".1f"
            n = "" if kind else str(r["nx"])
            m = "" if kind else str(r["nu"])
            alg = "" if kind else ("hand" if label.endswith("(hand)") else r["algorithm"])
            line = (f"{label:<26} {n:>3} {m:>2} {alg:>10} {_fmt(fl, 'd'):>6} {_fmt(lc, 'd'):>8} "
                    f"{_fmt(r.get(a), sp):>8} {_fmt(r.get(b), sp):>8}")
            if callgrind:
                line += f" {_fmt(r.get(c), sp):>10}"
            out.append(line)
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="machine-readable output")
    ap.add_argument("--steps", type=int, default=2000, help="measurements in the sequence")
    ap.add_argument("--repeats", type=int, default=31, help="timed repeats; the best is kept")
    ap.add_argument("--passes", type=int, default=5, help="passes over the sequence per repeat")
    ap.add_argument("--no-callgrind", action="store_true", help="skip valgrind even if present")
    ap.add_argument("--keep", action="store_true", help="keep the temp dir and print its path")
    ap.add_argument("--only", action="append", default=None, metavar="NAME",
                    help="only the spec(s) whose file stem is NAME (repeatable)")
    args = ap.parse_args(argv)
    specs = [s for s in SPECS if args.only is None or s.stem in args.only]
    callgrind = not args.no_callgrind and shutil.which("valgrind") is not None
    work = Path(tempfile.mkdtemp(prefix="gdnmpc-bench-")).resolve()
    try:
        rows = [bench_spec(s, work, args.steps, args.repeats, args.passes, callgrind) for s in specs]
    finally:
        if args.keep:
            print(f"kept {work}", file=sys.stderr)
        else:
            shutil.rmtree(work, ignore_errors=True)
    gcc = subprocess.run(["gcc", "--version"], capture_output=True, text=True).stdout.splitlines()[0]
    meta = {"gcc": gcc, "machine": platform.machine(), "callgrind": callgrind,
            "O2": " ".join(BASE + BUILDS["O2"]), "O3n": " ".join(BASE + BUILDS["O3n"])}
    if args.json:
        print(json.dumps({"meta": meta, "results": rows}, indent=2))
    else:
        print(f"{gcc}; {args.steps} steps x {args.passes} passes, best of {args.repeats}; "
              f"O3n = -O3 -march=native; instr = callgrind Ir per step"
              + ("" if callgrind else " (valgrind absent: skipped)"))
        print(table(rows, callgrind))
        for r in rows:
            if "ratio_ns_O2" in r:
                print(f"\n{r['name']}: hand and generated u agree to "
                      f"{max(r['hand_maxdiff_O2'], r['hand_maxdiff_O3n']):.1e} over {r['steps']} steps; "
                      f"goal generated/hand <= 1.3: -O2 {r['ratio_ns_O2']:.2f}x, "
                      f"-O3n {r['ratio_ns_O3n']:.2f}x (time)"
                      + (f", -O2 {r['ratio_instr_O2']:.2f}x (instructions)"
                         if callgrind else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
