"""newton's C step against acados SQP-RTI and the IPOPT NMPC, side by side in one run.

    .venv/bin/python bench/compare_nmpc.py [--acados-dir DIR] [--out DIR] [--intervals K]
                                           [--order M] [--jacobian-order J] [--repeats R]

The problem is the paper study's (examples/quadrotor_study.py): the quaternion attitude
kinematics, Ts = 1 ms, 3 s of the study's manoeuvre with the 20 deg roll kick at 1.5 s,
horizon 20 ms, Q x 1e4, the terminal weight N Ts Q_f x 1e4, the reference over the
horizon and the body-rate feed-forward. Three solvers of it:

  newton   the generated C `controller_step_preview` (the study's ours-newton spec, or
           with --intervals/--order/--jacobian-order another one), -O2, timed in a C
           harness on the measurements, preview nodes and u_ref of its own closed loop
           (run first through ctypes; the harness checks it returns the same inputs):
           best-of-R mean and median ns per step, the slowest step, callgrind instructions
  IPOPT    validate/nmpc.NMPC (CasADi/IPOPT, multiple shooting, RK4), N = 20, Q x 1e4:
           IPOPT's own solve time per sample over the same run
  acados   SQP-RTI (N = 20, the study's runner, Q x 1e4), its own `time_tot` per sample;
           only with --acados-dir (docs/quadrotor-study.md "## acados"), absent otherwise

and prints the ratios; the goals (issue 10: newton <= acados / 20 and <= IPOPT / 1000)
are judged on the medians. Machine: 2 shared cores, so the ns move by ~30 % between runs; the
instruction count does not.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "examples"))
import quadrotor_study as study  # noqa: E402

from gdnmpc_gen.compiler import compile_spec  # noqa: E402
from gdnmpc_gen.emit import cbuild  # noqa: E402
from gdnmpc_gen.spec import load_spec  # noqa: E402
from gdnmpc_gen.validate.reference import System  # noqa: E402

FLAGS = ["-std=c99", "-D_POSIX_C_SOURCE=199309L", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2"]

HARNESS = r"""/* Written by bench/compare_nmpc.py: the newton step on a recorded closed loop. */
#include "{name}.h"
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#define NSTEP {steps}
#define NX {P}_NX
#define NU {P}_NU
#define NN (({P}_INTERVALS + 1) * NX)

{arrays}

static double now_ns(void)
{{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec * 1e9 + (double)ts.tv_nsec;
}}

static int not_converged;

/* One pass from a fresh controller; per-step ns into dt (if not NULL); max |u - us|. A
 * failed step (negative code) makes it NAN; code 1 (not converged: the best iterate's u,
 * as the closed loop applied) is counted in not_converged. */
static double pass(double *dt)
{{
    {name}_controller_t c;
    double u[NU], worst = 0.0;
    int k, j, code;
    {name}_controller_init(&c, NULL);
    not_converged = 0;
    for (k = 0; k < NSTEP; ++k) {{
        double t0 = dt ? now_ns() : 0.0;
        for (j = 0; j < NU; ++j) c.u_ref[j] = ur[k][j];
        code = {name}_controller_step_preview(&c, xs[k], nodes[k], u);
        if (code < 0) return NAN;
        not_converged += code == 1;
        if (dt) dt[k] = now_ns() - t0;
        for (j = 0; j < NU; ++j) {{
            double d = fabs(u[j] - us[k][j]);
            if (d > worst) worst = d;
        }}
    }}
    return worst;
}}

static int by_value(const void *a, const void *b)
{{
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}}

int main(int argc, char **argv)
{{
    static double dt[NSTEP];
    int repeats = argc > 2 ? atoi(argv[2]) : 7, r, k;
    double best = 1e300, slowest = 1e300, worst = 0.0, median = 1e300;
    if (argc > 1 && strcmp(argv[1], "once") == 0) {{  /* for callgrind */
        printf("maxdiff %.17g\n", pass(NULL));
        printf("not_converged %d\n", not_converged);
        return 0;
    }}
    for (r = 0; r < repeats; ++r) {{
        double t0 = now_ns(), t, mx = 0.0;
        worst = pass(NULL);
        t = (now_ns() - t0) / NSTEP;
        if (t < best) best = t;
        pass(dt);
        for (k = 0; k < NSTEP; ++k) if (dt[k] > mx) mx = dt[k];
        if (mx < slowest) slowest = mx;
        qsort(dt, NSTEP, sizeof dt[0], by_value);
        if (dt[NSTEP / 2] < median) median = dt[NSTEP / 2];
    }}
    printf("mean_ns %.3f\nmedian_ns %.3f\nmax_ns %.3f\nmaxdiff %.17g\nnot_converged %d\n", best, median, slowest,
           worst, not_converged);
    return isnan(worst) ? 2 : 0;
}}
"""


def c_array(name, a) -> str:
    a = np.asarray(a, float).reshape(len(a), -1)
    rows = ",\n".join("    {" + ", ".join(f"{v:.17g}" for v in row) + "}" for row in a)
    return f"static const double {name}[NSTEP][{a.shape[1]}] = {{\n{rows}\n}};\n"


def run(cmd, cwd) -> str:
    p = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=900)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))} failed:\n{p.stdout}{p.stderr}")
    return p.stdout + p.stderr


def field(text, key) -> float:
    return float(re.search(rf"^{key} (\S+)$", text, re.M).group(1))


def newton_row(out: Path, args) -> dict:
    spec = study.write_newton_spec(out / "newton.yaml", args.intervals, args.order, args.jacobian_order)
    form = getattr(args, "series_form", "study")   # (compare_peers passes a Namespace without it)
    if form != "study":  # the study writes `unrolled`; "default": the spec's default
        text = spec.read_text().replace("  series_form: unrolled\n", "")
        spec.write_text(text if form == "default" else
                        text.replace("  algorithm: newton\n", f"  algorithm: newton\n  series_form: {form}\n"))
    d = out / "gen_newton"
    compile_spec(spec, d)
    lib = cbuild.build_shared(d / "c", study.NAME, workdir=(d / "build").resolve())
    cm = cbuild.CModule(lib, d / "c", study.NAME)
    py = study.load_python(d / "python" / f"{study.NAME}.py")
    T, K = float(py.HORIZON), int(py.INTERVALS)
    Ts = float(py.SAMPLE_TIME)
    # the closed loop through ctypes: its measurements, preview nodes, u_ref and inputs
    xs, _, us, _ = study.simulate(study.generated_c(cm, (T, K))(), Ts, perturb=True)
    prev = [study.preview(k * Ts, T, K) for k in range(len(xs))]
    nodes = np.array([p[0].reshape(-1) for p in prev])
    ur = np.array([p[1] for p in prev])
    c_dir = d / "c"
    (c_dir / "compare.c").write_text(HARNESS.format(
        name=study.NAME, P=study.NAME.upper(), steps=len(xs),
        arrays="\n".join(c_array(n, a) for n, a in (("xs", xs), ("nodes", nodes), ("ur", ur), ("us", us)))))
    run(["gcc", *FLAGS, *args.opt.split(), f"{study.NAME}.c", "compare.c", "-o", "compare", "-lm"], c_dir)
    res = run(["./compare", "time", str(args.repeats)], c_dir)
    row = {"mean_us": field(res, "mean_ns") / 1e3, "median_us": field(res, "median_ns") / 1e3,
           "max_us": field(res, "max_ns") / 1e3,
           "maxdiff_vs_ctypes": field(res, "maxdiff"), "steps": len(xs),
           "not_converged": int(field(res, "not_converged")),
           "horizon": T, "intervals": K, "series_order": int(py.SERIES_ORDER),
           "jacobian_order": int(py.JACOBIAN_ORDER), "max_abs_u": float(np.max(np.abs(us)))}
    if row["maxdiff_vs_ctypes"] > 1e-9 * max(1.0, row["max_abs_u"]):
        raise RuntimeError(f"the C harness's inputs differ from the closed loop's by {row['maxdiff_vs_ctypes']:.2e}")
    if shutil.which("valgrind"):
        cg = run(["valgrind", "--tool=callgrind", "--callgrind-out-file=/dev/null",
                  f"--toggle-collect={study.NAME}_controller_step_preview", "./compare", "once"], c_dir)
        row["instructions"] = int(re.search(r"Collected\s*:\s*(\d+)", cg).group(1)) / len(xs)
    return row


def ipopt_row(Ts, n_steps) -> dict:
    model = load_spec(study.SPEC)
    s = System.from_model(model)
    s = System(s.x, s.F, s.G, study.NEWTON_Q_SCALE * s.Q, s.R, study.NEWTON_Q_SCALE * s.Q_f)
    make, holder = study.nmpc_controller(s, Ts, study.NMPC_STEPS, n_steps)
    study.simulate(make(), Ts, perturb=True)
    st = holder["mpc"].stats
    t = np.array(st.solve_times) * 1e6
    return {"mean_us": float(np.mean(t)), "median_us": float(np.median(t)), "max_us": float(np.max(t)),
            "failures": st.failures}


def acados_row(acados_dir, out, Ts, n_steps) -> dict:
    model = load_spec(study.SPEC)
    res = study.run_acados(acados_dir, out, Ts, study.NMPC_STEPS, n_steps, model,
                           scales=(study.NEWTON_Q_SCALE,), cases=("perturbed",))
    r = next(iter(res.values()))
    t = np.array(r["time_tot"]) * 1e6
    return {"mean_us": float(np.mean(t)), "median_us": float(np.median(t)), "max_us": float(np.max(t)),
            "failures": r["failures"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--acados-dir", default=None)
    ap.add_argument("--out", default=None, help="work directory (default: a temp dir, removed)")
    ap.add_argument("--intervals", type=int, default=study.NEWTON_INTERVALS)
    ap.add_argument("--order", type=int, default=study.NEWTON_ORDER, help="series order M (the study's)")
    ap.add_argument("--jacobian-order", type=int, default=study.NEWTON_JACOBIAN_ORDER,
                    help="controller.jacobian_order (the study's; 0: M, the exact Jacobian)")
    ap.add_argument("--series-form", default="study", choices=("study", "default", "compact", "unrolled"),
                    help="controller.series_form (study: the study's, unrolled; default: the spec's default)")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--opt", default="-O2", help="optimisation flags of the newton C step's build "
                    "(appended after -O2; e.g. \"-O3 -march=native\")")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="gdnmpc-compare-"))
    out.mkdir(parents=True, exist_ok=True)
    out = out.resolve()
    try:
        rows = {"newton C step": newton_row(out, args)}
        Ts = 1e-3
        n_steps = rows["newton C step"]["steps"]
        rows["IPOPT NMPC (N=20)"] = ipopt_row(Ts, n_steps)
        if args.acados_dir:
            rows["acados SQP-RTI (N=20)"] = acados_row(args.acados_dir, out, Ts, n_steps)
    finally:
        if not args.out:
            shutil.rmtree(out, ignore_errors=True)
    nw = rows["newton C step"]
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"quaternion attitude, Ts 1 ms, horizon 20 ms, Q x 1e4, {n_steps} samples with the kick; newton: "
          f"K = {nw['intervals']}, M = {nw['series_order']}, jacobian_order = {nw['jacobian_order']}")
    print(f"{'solver':<24} {'mean us':>9} {'median us':>10} {'max us':>9} {'mean / newton':>14} {'median / newton':>16}")
    for label, r in rows.items():
        print(f"{label:<24} {r['mean_us']:9.2f} {r['median_us']:10.2f} {r['max_us']:9.2f} "
              f"{r['mean_us'] / nw['mean_us']:14.1f} {r['median_us'] / nw['median_us']:16.1f}")
    print(f"newton: {nw['not_converged']} of {nw['steps']} steps not converged (code 1)")
    if "instructions" in nw:
        print(f"newton: {nw['instructions']:.0f} callgrind instructions per step; C harness vs the ctypes "
              f"closed loop max |du| {nw['maxdiff_vs_ctypes']:.1e}")
    # the goals on medians: the three run on a shared machine, and a mean takes in whatever
    # the scheduler did (the newton harness's mean is the best of R passes, the others' not)
    for label, factor in (("acados SQP-RTI (N=20)", 20), ("IPOPT NMPC (N=20)", 1000)):
        if label in rows:
            a = rows[label]["median_us"]
            print(f"goal newton median <= {label.split(' (')[0]} median / {factor} = {a / factor:.2f} us: "
                  f"{'met' if nw['median_us'] <= a / factor else 'NOT met'} ({a / nw['median_us']:.1f}x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
