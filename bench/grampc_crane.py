"""GRAMPC's own closed loop on its 2D crane example, built from its repository, one run.

    PYTHONPATH=. .venv/bin/python bench/grampc_crane.py [--grampc DIR] [--work DIR] [--no-hfct]
        [--tsim S] [--repeats R] [--ours SPEC ...] [--json]

Extracts GRAMPC (a bare git dir or a work tree; default the mirror) into --work, builds
libgrampc with its Makefile, and builds examples/Crane_2D with its own probfct and config and a
copy of its main whose only changes are: the printing precision (%.5f -> %.17g, so the error
at 10 s is read to 1e-15, not 1e-5), Tsim from --tsim, and (with --no-hfct) Nh = 0 in
ocp_dim and its config's ConstraintsAbsTol (one per constraint) and the call of
grampc_estim_penmin (it evaluates hfct whatever Nh) left out, which is
issue 19's OCP (the box only). Its main is GRAMPC's loop: grampc_run timed
by its timer_now, the plant one Heun step of dt per sample. Reports the state at Tsim, its
max-norm error to xdes, the first time after which the error stays <= 1e-3 (or never), the
max violation of each hfct over the samples (positive part of out[0..2]), the max |u|, the
status counts, and the time per step (GRAMPC's own average; median and max of its per-step
times, best run of --repeats). GRAMPC is never a dependency of the product: bench/ only.

--ours SPEC (repeatable) then runs our generated C on the same problem in the same run:
compiled by the product's own compile (self-test included; its wall time printed; SPEC=GEN
takes GEN, an earlier `gdnmpc-gen compile SPEC -o GEN`, instead), closed
loop by gdnmpc_gen.simulate (the exact model under cvodes, the input held over each sample,
the step timed through ctypes), from the spec's validation.initial_state for --tsim seconds;
the same figures (error at the end, the settle time, each hfct's violation, status counts:
our step codes, and the step's median and max). Last, the OCP's own tail rate near the
target (lq_tail_rate), which bounds how fast any exact solver's closed loop settles.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

GRAMPC_DEFAULT = "/work/.mirror/grampc+grampc/repo"
XDES = np.array([2.0, 0.0, 2.0, 0.0, 0.0, 0.0])


def extract(src: Path, work: Path) -> Path:
    """GRAMPC's tree under work/grampc (git archive of a bare dir, or a copy of a work tree)."""
    dst = work / "grampc"
    if (dst / "libs" / "libgrampc.a").exists():
        return dst
    shutil.rmtree(dst, ignore_errors=True)
    dst.mkdir(parents=True)
    if (src / "HEAD").exists() and (src / "objects").exists():
        arch = subprocess.run(["git", f"--git-dir={src}", "archive", "HEAD"], check=True,
                              capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(dst)], input=arch, check=True)
    else:
        shutil.copytree(src, dst, dirs_exist_ok=True)
    subprocess.run(["make"], cwd=dst, check=True, capture_output=True)
    return dst


def build_example(root: Path, *, hfct: bool, tsim: float) -> Path:
    ex = root / "examples" / "Crane_2D"
    out = root / f"crane_{'hfct' if hfct else 'box'}"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir()
    for f in ("probfct_CRANE_2D.c", "config_CRANE_2D.cfg", "main_CRANE_2D.c"):
        shutil.copy(ex / f, out / f)
    main = (out / "main_CRANE_2D.c").read_text()
    main = main.replace('"%.5f, "', '"%.17g, "').replace('"%.5f\\n"', '"%.17g\\n"')
    main, n = re.subn(r"ctypeRNum Tsim = [0-9.]+;", f"ctypeRNum Tsim = {tsim!r};", main)
    assert n == 1, "main_CRANE_2D.c: Tsim not found"
    main = main.replace('Average computation time: %.3f ms.', 'Average computation time: %.6f ms.')
    # the per-step times: GRAMPC's main frees them before printing; write them first
    main = main.replace("\tgrampc_free(&grampc);\n\tfree(CPUtimeVec);",
                        '\t{ FILE *fs = fopen("cputimes.txt", "w"); for (i = 0; i <= MaxSimIter; i++) '
                        'fprintf(fs, "%.9g\\n", CPUtimeVec[i]); fclose(fs); }\n'
                        "\tgrampc_free(&grampc);\n\tfree(CPUtimeVec);")
    (out / "main_CRANE_2D.c").write_text(main)
    if not hfct:
        p = (out / "probfct_CRANE_2D.c").read_text()
        p, n = re.subn(r"\*Nh = 3;", "*Nh = 0;", p)
        assert n == 1, "probfct_CRANE_2D.c: Nh not found"
        (out / "probfct_CRANE_2D.c").write_text(p)
        c = (out / "config_CRANE_2D.cfg").read_text()   # its tolerances are per constraint
        c, n = re.subn(r"\nConstraintsAbsTol = \[[^\]]*\]", "", c)
        assert n == 1, "config_CRANE_2D.cfg: ConstraintsAbsTol not found"
        (out / "config_CRANE_2D.cfg").write_text(c)
        # grampc_estim_penmin calls hfct whatever Nh (out = NULL with Nh = 0): no constraint, no penalty
        m, n = re.subn(r"\n\tgrampc_estim_penmin\(grampc, 1\);", "", (out / "main_CRANE_2D.c").read_text())
        assert n == 1, "main_CRANE_2D.c: grampc_estim_penmin not found"
        (out / "main_CRANE_2D.c").write_text(m)
    inc, lib = root / "include", root / "libs"
    subprocess.run(["gcc", "-O3", "-Wall", "-o", "startMPC", "main_CRANE_2D.c", "probfct_CRANE_2D.c",
                    f"-I{inc}", f"-L{lib}", "-lgrampc", "-lm"], cwd=out, check=True, capture_output=True)
    return out


def hfct(x: np.ndarray) -> np.ndarray:
    """GRAMPC's hfct (probfct_CRANE_2D.c, pSys[8..10] = 0.2, 1.25, 0.3), rows of x."""
    xpos = x[:, 0] + np.sin(x[:, 4]) * x[:, 2]
    return np.stack([np.cos(x[:, 4]) * x[:, 2] - 0.2 * xpos ** 2 - 1.25, x[:, 5] - 0.3, -x[:, 5] - 0.3], axis=1)


def run(out: Path, repeats: int) -> dict:
    best = None
    for _ in range(repeats):
        r = subprocess.run(["./startMPC"], cwd=out, check=True, capture_output=True, text=True)
        avg = float(re.search(r"Average computation time: ([0-9.eE+-]+) ms", r.stdout).group(1))
        times = np.loadtxt(out / "cputimes.txt")
        if best is None or avg < best[0]:
            best = (avg, times)
    avg, times = best
    x = np.loadtxt(out / "xvec.txt", delimiter=",")
    t = np.loadtxt(out / "tvec.txt")
    u = np.loadtxt(out / "uvec.txt", delimiter=",")
    status = np.loadtxt(out / "status.txt").astype(int)
    err = np.max(np.abs(x - XDES), axis=1)
    bad = np.nonzero(err > 1e-3)[0]
    settle = (None if len(bad) and bad[-1] == len(err) - 1 else float(t[bad[-1] + 1] if len(bad) else t[0]))
    viol = np.maximum(hfct(x), 0.0).max(axis=0)
    codes, counts = np.unique(status, return_counts=True)
    return {"t_end": float(t[-1]), "x_end": x[-1].tolist(), "err_end": float(err[-1]),
            "err_end_per_state": np.abs(x[-1] - XDES).tolist(),
            "settled_1e-3_at": settle, "max_violation_hfct": viol.tolist(),
            "max_abs_u": np.max(np.abs(u), axis=0).tolist(),
            "status_counts": {int(c): int(n) for c, n in zip(codes, counts)},
            "step_ms_avg": avg, "step_ms_median": float(np.median(times)), "step_ms_max": float(np.max(times)),
            "steps": int(len(times))}


def lq_tail_rate(T: float, qf: float = 0.0, steps: int = 20000) -> float:
    """The OCP's own speed near the target: the slowest closed-loop pole (largest real part)
    of the receding-horizon LQ law u = -R^-1 B' P(0) x of the crane linearised at xdes
    (l = 2, phi = 0), P from the Riccati equation over [0, T] with P(T) = qf Q (RK4 backward).
    Every controller that solves GRAMPC's OCP exactly at each sample (Thor = 2 s, Q_f = 0)
    ends its approach at this rate; no solver setting changes it."""
    g, l = 9.81, 2.0
    A = np.zeros((6, 6))
    A[0, 1] = A[2, 3] = A[4, 5] = 1.0
    A[5, 4] = -g / l
    B = np.zeros((6, 2))
    B[1, 0] = B[3, 1] = 1.0
    B[5, 0] = -1.0 / l
    Q, Ri = np.diag([1.0, 2, 2, 1, 1, 4]), np.diag([1 / 0.05, 1 / 0.05])
    rhs = lambda P: A.T @ P + P @ A - P @ B @ Ri @ B.T @ P + Q  # noqa: E731  (dP/d(T - t))
    P, h = qf * Q, T / steps
    for _ in range(steps):
        k1 = rhs(P); k2 = rhs(P + h / 2 * k1); k3 = rhs(P + h / 2 * k2); k4 = rhs(P + h * k3)  # noqa: E702
        P = P + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return float(np.max(np.linalg.eigvals(A - B @ Ri @ B.T @ P).real))


def ours(spec: Path, tsim: float, work: Path, gen: Path | None = None) -> dict:
    """Our generated C in closed loop (simulate's loop, not a copy), GRAMPC's figures."""
    import time
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from gdnmpc_gen import simulate as sim
    from gdnmpc_gen.spec import load_spec
    model = load_spec(spec).at()
    sc, system = sim.scenario(model, duration=tsim)
    t0 = time.perf_counter()
    if gen is not None:   # an existing `gdnmpc-gen compile SPEC -o GEN` of this spec
        from gdnmpc_gen.validate import load_generated_python
        py = load_generated_python(gen / "python" / f"{model.name}.py", model.name)
        cm, compile_s = sim._build_c(gen, model.name, work), None
    else:
        model, py, cm = sim.prepare(spec, work / "gen", workdir=work)
        compile_s = time.perf_counter() - t0
    r = sim.run(sc, system, py, cm)
    x, t = r.xs, r.t
    err = np.max(np.abs(x - XDES), axis=1)
    bad = np.nonzero(err > 1e-3)[0]
    settle = (None if len(bad) and bad[-1] == len(err) - 1 else float(t[bad[-1] + 1] if len(bad) else 0.0))
    codes, counts = np.unique(r.codes, return_counts=True)
    return {"ocp": f"ours ({spec})", "t_end": float(t[-1]), "x_end": x[-1].tolist(), "err_end": float(err[-1]),
            "err_end_per_state": np.abs(x[-1] - XDES).tolist(), "settled_1e-3_at": settle,
            "max_violation_hfct": np.maximum(hfct(x), 0.0).max(axis=0).tolist(),
            "max_abs_u": np.max(np.abs(r.us), axis=0).tolist(),
            "status_counts": {int(c): int(n) for c, n in zip(codes, counts)},
            "step_ms_median": float(np.median(r.step_s) * 1e3), "step_ms_max": float(np.max(r.step_s) * 1e3),
            "steps": int(len(r.step_s)), "compile_s": compile_s, "why": r.why}


def report(res: dict, tsim: float, repeats: int) -> None:
    s = res["settled_1e-3_at"]
    print(f"{res['ocp']}, Tsim = {tsim:g} s, {res['steps']} steps")
    print("  x(t_end) = [" + ", ".join(f"{v:.6g}" for v in res["x_end"]) + f"], t_end = {res['t_end']:.6g}")
    print(f"  max-norm error to xdes at t_end: {res['err_end']:.4g}; stays <= 1e-3 from: "
          + ("never" if s is None else f"{s:g} s"))
    print("  max violation of hfct[0..2]: " + ", ".join(f"{v:.3g}" for v in res["max_violation_hfct"])
          + "; max |u|: " + ", ".join(f"{v:.4g}" for v in res["max_abs_u"]))
    print(f"  status counts: {res['status_counts']}")
    if "compile_s" in res:
        print(f"  step (controller_step through ctypes): median {res['step_ms_median'] * 1e3:.1f} us, "
              f"max {res['step_ms_max'] * 1e3:.1f} us; compile "
              + ("given (SPEC=GEN)" if res["compile_s"] is None else f"{res['compile_s']:.0f} s")
              + (f"; STOPPED: {res['why']}" if res["why"] else ""))
    else:
        print(f"  step (grampc_run, best of {repeats}): average {res['step_ms_avg'] * 1e3:.1f} us, "
              f"median {res['step_ms_median'] * 1e3:.1f} us, max {res['step_ms_max'] * 1e3:.1f} us")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grampc", default=GRAMPC_DEFAULT)
    ap.add_argument("--work", default="/tmp/grampc_bench")
    ap.add_argument("--no-hfct", action="store_true", help="Nh = 0: the box only (issue 19's OCP)")
    ap.add_argument("--tsim", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--ours", action="append", default=[], metavar="SPEC[=GEN]",
                    help="also run this spec's generated C on the same problem (repeatable); =GEN: "
                    "an existing `gdnmpc-gen compile SPEC -o GEN` instead of compiling")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    root = extract(Path(a.grampc), work)
    res = run(build_example(root, hfct=not a.no_hfct, tsim=a.tsim), a.repeats)
    res["ocp"] = "GRAMPC Crane_2D, " + ("box only (Nh = 0)" if a.no_hfct else "its example (hfct, Nh = 3)")
    rows = [res]
    for i, arg in enumerate(a.ours):
        spec, _, gen = arg.partition("=")
        rows.append(ours(Path(spec), a.tsim, work / f"ours{i}", Path(gen) if gen else None))
    if a.json:
        print(json.dumps(rows, indent=1))
        return 0
    for row in rows:
        report(row, a.tsim, a.repeats)
    print(f"the OCP's own tail (receding-horizon LQ at xdes, slowest pole): T = 2 s, Q_f = 0: "
          f"{lq_tail_rate(2.0):.4g}/s; Q_f = Q: {lq_tail_rate(2.0, 1.0):.4g}/s; T = 4 s: {lq_tail_rate(4.0):.4g}/s; "
          f"T = 30 s (~ infinite horizon): {lq_tail_rate(30.0, 0.0, 60000):.4g}/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
