"""The main job: the paper's quadrotor attitude study (section IV-C), both controllers side by side.

    .venv/bin/python examples/quadrotor_demo.py out/quadrotor_attitude     (or: make demo)

DIR holds specs/quadrotor_attitude.yaml compiled (the paper's Algorithm 3, as shipped). The
script also writes and compiles DIR_newton.yaml into DIR_newton/: the same model with
algorithm newton on the problem acados RTI solves in examples/quadrotor_study.py ("ours-newton",
docs/quadrotor-study.md: Q x 1e4, terminal weight N Ts Q_f x 1e4, a 20 ms horizon, one Newton
step per sample, the preview form with the reference at the sub-interval nodes and u_ref the
reference body rate). Both generated C controllers (through ctypes) run on the exact
quaternion kinematics (closed-form flow of qdot = 1/2 Omega(w) q with the rates held over
each Ts), tracking an aggressive roll/pitch manoeuvre like the paper's, with and without a
20 degree roll kick at t = 1.5 s (figure 5). The generated Python controllers replay the C
loops' measurements (Algorithm 3: the whole run; newton, 10 ms a step in numpy: the first
REPLAY_NEWTON samples). Prints a Table I analogue with both rows beside the paper's own
Table I, the step time of each, and writes DIR/demo.png (figures 2-3, 5) and DIR/demo.json.
Exits 1 if a step fails (a negative code) or a state leaves the finite numbers.
"""

from __future__ import annotations

import importlib.util
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from gdnmpc_gen.emit import cbuild  # noqa: E402

T_FINAL = 3.0
KICK_T = 1.5
REPLAY_NEWTON = 200      # samples of the newton run the Python module replays (10 ms each)

#: the paper's Table I (min rad, max rad, MAE rad; their reference comes from an xy path we
#: do not have, so only the order of magnitude compares)
PAPER_TABLE_I = {"roll": (-0.78, 1.04, 0.13), "pitch": (-0.93, 1.18, 0.32), "yaw": (-0.34, 0.25, 0.09)}
PAPER_TABLE_I_DEG = {"roll": (-45.03, 59.6, 7.8), "pitch": (-53.2, 67.7, 18.6), "yaw": (-19.5, 14.6, 5.6)}


def euler_to_quaternion(phi, theta, psi):
    """The paper's transformation (section IV-C, ZYX convention)."""
    c, s = np.cos, np.sin
    return np.array([
        c(phi / 2) * c(theta / 2) * c(psi / 2) + s(phi / 2) * s(theta / 2) * s(psi / 2),
        s(phi / 2) * c(theta / 2) * c(psi / 2) - c(phi / 2) * s(theta / 2) * s(psi / 2),
        c(phi / 2) * s(theta / 2) * c(psi / 2) + s(phi / 2) * c(theta / 2) * s(psi / 2),
        c(phi / 2) * c(theta / 2) * s(psi / 2) - s(phi / 2) * s(theta / 2) * c(psi / 2)])


def quaternion_to_euler(q):
    q0, q1, q2, q3 = q
    return np.array([math.atan2(2 * (q0 * q1 + q2 * q3), 1 - 2 * (q1 * q1 + q2 * q2)),
                     math.asin(max(-1.0, min(1.0, 2 * (q0 * q2 - q3 * q1)))),
                     math.atan2(2 * (q0 * q3 + q1 * q2), 1 - 2 * (q2 * q2 + q3 * q3))])


def flow(q, w, T):
    """Exact solution of the kinematics qdot = 1/2 Omega(w) q for constant body rates w
    over T: Omega is skew with Omega^2 = -|w|^2 I, so exp(Omega T / 2) = cos(s) I +
    sin(s)/|w| Omega with s = |w| T / 2. The matrix is orthogonal, so |q| is kept without
    renormalising (tests/test_closed_loop.py checks this and the flow against cvodes)."""
    p, qq, r = w
    Om = np.array([[0, -p, -qq, -r], [p, 0, r, -qq], [qq, -r, 0, p], [r, qq, -p, 0]], dtype=float)
    nw = math.sqrt(p * p + qq * qq + r * r)
    if nw == 0.0:
        return np.array(q, dtype=float)
    s = nw * T / 2
    return (math.cos(s) * np.eye(4) + math.sin(s) / nw * Om) @ q


def reference(t):
    """Roll and pitch sweeps of +-60 degrees over 3 s, yaw held at zero (cf. Table I)."""
    phi = math.radians(60) * math.sin(2 * math.pi * t / 1.5)
    theta = math.radians(55) * math.sin(2 * math.pi * t / 3.0 + 0.3) - math.radians(10)
    return np.array([phi, theta, 0.0])


def simulate(step, Ts, perturb=False):
    """step(x, r) -> u or step(x, r, t) -> u (with_time). Returns states, references,
    inputs (one row per sample; the state is the one measured at t, after a kick)."""
    n = int(round(T_FINAL / Ts))
    x = euler_to_quaternion(*reference(0.0))          # x_o = x_ref[0], as in the paper
    xs, refs, us = [], [], []
    timed = getattr(step, "with_time", False)
    for k in range(n):
        t = k * Ts
        if perturb and k == int(round(KICK_T / Ts)):
            x = flow(x, (math.radians(20) / Ts, 0.0, 0.0), Ts)   # a 20 degree roll kick
        r = euler_to_quaternion(*reference(t))
        u = step(x, r, t) if timed else step(x, r)
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(x))):
            raise DemoFailure(f"non-finite input or state at t = {t:.3f} s")
        xs.append(x.copy()); refs.append(r); us.append(u.copy())
        x = flow(x, u, Ts)
    return np.array(xs), np.array(refs), np.array(us)


class DemoFailure(RuntimeError):
    """A step failed or the loop left the finite numbers: the demo's numbers are void."""


def table(xs, refs):
    ang = np.array([quaternion_to_euler(q) for q in xs])
    ref = np.array([quaternion_to_euler(q) for q in refs])
    rows = {}
    for i, name in enumerate(("roll", "pitch", "yaw")):
        rows[name] = {"min_rad": float(ang[:, i].min()), "max_rad": float(ang[:, i].max()),
                      "mae_rad": float(np.mean(np.abs(ang[:, i] - ref[:, i])))}
    return rows, ang, ref


def load_python(path: Path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def c_controller(cm, newton=None):
    """The generated C controller as step(x, r, t) -> u, timing each call; `newton` =
    (horizon, intervals): the preview form with u_ref the reference body rate (the study's
    ours-newton). Counts code 1 (newton did not converge: the best iterate's input, applied)
    and raises on a negative code."""
    from quadrotor_study import preview
    c = cm.controller()
    if cm.controller_init(c, None) != 0:
        raise DemoFailure("controller_init failed")
    stats = {"times": [], "not_converged": 0, "not_converged_at": []}

    def step(x, r, t):
        if newton:
            nodes, ur = preview(t, *newton)
            for i, v in enumerate(ur):
                c.u_ref[i] = v
            t0 = time.perf_counter()
            rc, u = cm.controller_step_preview(c, x, nodes)
        else:
            t0 = time.perf_counter()
            rc, u = cm.controller_step(c, x, r)
        stats["times"].append(time.perf_counter() - t0)
        if rc < 0:
            raise DemoFailure(f"controller_step returned {rc} at t = {t:.3f} s")
        if rc == 1:
            stats["not_converged"] += 1
            stats["not_converged_at"].append(round(t, 6))
        return u
    step.with_time = True
    step.stats = stats
    return step


def replay_python(py, xs, Ts, newton=None, samples=None):
    """The generated Python controller on the C loop's measurements: the largest input
    difference, relative to the largest input."""
    import warnings
    from quadrotor_study import preview
    ctl = py.Controller()
    us = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", getattr(py, "ConvergenceWarning", UserWarning))
        for k, x in enumerate(xs[:samples]):
            if newton:
                nodes, ctl.u_ref = preview(k * Ts, *newton)
                us.append(ctl.step_preview(x, nodes))
            else:
                us.append(ctl.step(x, euler_to_quaternion(*reference(k * Ts))))
    return np.array(us)


def compile_newton(out: Path):
    """The study's ours-newton spec next to DIR, compiled into DIR_newton/."""
    from quadrotor_study import write_newton_spec

    from gdnmpc_gen.compiler import compile_spec
    spec = write_newton_spec(out.parent / f"{out.name}_newton.yaml")
    gen = out.parent / f"{out.name}_newton"
    compile_spec(spec, gen)
    return spec, gen


def deg_cells(rows):
    return {k: (math.degrees(r["min_rad"]), math.degrees(r["max_rad"]), math.degrees(r["mae_rad"]))
            for k, r in rows.items()}


def print_table(title, columns):
    """columns: [(label, {angle: (min, max, MAE) deg})]."""
    w = 24
    print(title)
    print(f"  {'angle':<6}" + "".join(f" | {lab:^{w}}" for lab, _ in columns))
    print(f"  {'':<6}" + "".join(f" | {'min / max / MAE deg':^{w}}" for _ in columns))
    for a in ("roll", "pitch", "yaw"):
        cells = []
        for _, col in columns:
            lo, hi, mae = col[a]
            cells.append(f"{lo:7.2f} / {hi:6.2f} / {mae:6.2f}".center(w))
        print(f"  {a:<6}" + "".join(f" | {c}" for c in cells))


def main(out_dir: str) -> int:
    sys.path.insert(0, str(ROOT / "examples"))
    out = Path(out_dir)
    name = "quadrotor_attitude"
    t_start = time.perf_counter()
    py = load_python(out / "python" / f"{name}.py")
    lib = cbuild.build_shared(out / "c", name, workdir=(out / "build").resolve())
    cm = cbuild.CModule(lib, out / "c", name)
    Ts = py.SAMPLE_TIME

    _, gen_n = compile_newton(out)
    py_n = load_python(gen_n / "python" / f"{name}.py")
    lib_n = cbuild.build_shared(gen_n / "c", name, workdir=(gen_n / "build").resolve())
    cm_n = cbuild.CModule(lib_n, gen_n / "c", name)
    if abs(py_n.SAMPLE_TIME - Ts) > 0:
        raise DemoFailure("the newton spec's sample time differs from the shipped spec's")
    newton = (float(py_n.HORIZON), int(py_n.INTERVALS))

    runs = {}
    try:
        for label, mod, nw in (("Algorithm 3", cm, None), ("newton", cm_n, newton)):
            for perturb in (False, True):
                step = c_controller(mod, nw)
                xs, refs, us = simulate(step, Ts, perturb=perturb)
                runs[(label, perturb)] = (xs, refs, us, step.stats)
    except DemoFailure as e:
        print(f"demo FAILED: {e}", file=sys.stderr)
        return 1

    # the generated Python modules replay the C loops' measurements
    gaps = {}
    xs, _, us, _ = runs[("Algorithm 3", False)]
    gaps["Algorithm 3"] = float(np.max(np.abs(replay_python(py, xs, Ts) - us)))
    xs, _, us, _ = runs[("newton", False)]
    us_py = replay_python(py_n, xs, Ts, newton, REPLAY_NEWTON)
    gaps["newton"] = float(np.max(np.abs(us_py - us[:REPLAY_NEWTON])) / max(1.0, float(np.max(np.abs(us)))))

    results = {}
    for (label, perturb), (xs, refs, us, st) in runs.items():
        rows, ang, ref = table(xs, refs)
        dts = np.array(st["times"])
        results.setdefault(label, {})["perturbed" if perturb else "nominal"] = {
            "table": rows, "not_converged": int(st["not_converged"]), "not_converged_at_s": st["not_converged_at"],
            "step_median_us": float(np.median(dts) * 1e6), "step_mean_us": float(np.mean(dts) * 1e6),
            "step_worst_us": float(np.max(dts) * 1e6),
            "step_p99_us": float(np.percentile(dts, 99) * 1e6), "max_abs_input": float(np.max(np.abs(us)))}

    print(f"{name}: the paper's quadrotor attitude manoeuvre, Ts = {Ts * 1e3:g} ms, {int(round(T_FINAL / Ts))} "
          f"steps on the exact quaternion kinematics; both controllers are the generated C (through ctypes)")
    print(f"  Algorithm 3: specs/quadrotor_attitude.yaml as shipped (the paper's method, mu = {py.STEP_SIZE:g})")
    print(f"  newton: the study's ours-newton, acados RTI's problem (Q x 1e4, horizon {newton[0] * 1e3:g} ms, "
          f"{py_n.NEWTON_ITERATIONS} Newton step per sample, preview form), {out.name}_newton.yaml")
    cols = [("paper's Table I", PAPER_TABLE_I_DEG),
            ("Algorithm 3", deg_cells(results["Algorithm 3"]["nominal"]["table"])),
            ("newton", deg_cells(results["newton"]["nominal"]["table"]))]
    print_table("\nTable I analogue, nominal run (reference: roll -60 / 60, pitch -65 / 45, yaw 0 deg; the "
                "paper's\nreference comes from an xy path we do not have: its column compares in magnitude only)", cols)
    cols_p = [("Algorithm 3", deg_cells(results["Algorithm 3"]["perturbed"]["table"])),
              ("newton", deg_cells(results["newton"]["perturbed"]["table"]))]
    print_table(f"\nwith a 20 deg roll kick at t = {KICK_T:g} s", cols_p)
    print("\nMAE in rad (the paper's Table I unit):")
    for a in ("roll", "pitch", "yaw"):
        print(f"  {a:<6} paper {PAPER_TABLE_I[a][2]:.3f}, Algorithm 3 "
              f"{results['Algorithm 3']['nominal']['table'][a]['mae_rad']:.3f}, newton "
              f"{results['newton']['nominal']['table'][a]['mae_rad']:.5f}")
    print("\nstep time of the generated C (one call through ctypes, nominal run; median / 99th percentile, us):")
    for label in ("Algorithm 3", "newton"):
        r = results[label]["nominal"]
        nc = ", ".join(f"{c} {results[label][c]['not_converged']}"
                       + (f" (t = {', '.join(f'{v:g}' for v in results[label][c]['not_converged_at_s'][:5])} s)"
                          if results[label][c]["not_converged"] else "") for c in ("nominal", "perturbed"))
        print(f"  {label:<12} {r['step_median_us']:8.1f} / {r['step_p99_us']:8.1f}"
              + (f"   not converged (code 1, the best iterate's input applied): {nc}" if label == "newton" else ""))
    print(f"generated Python replaying the C loop: Algorithm 3 max |du| = {gaps['Algorithm 3']:.2e} (3 s), "
          f"newton {gaps['newton']:.2e} relative (first {REPLAY_NEWTON} samples)")

    (out / "demo.json").write_text(json.dumps({"results": results, "paper_table_i_rad": PAPER_TABLE_I,
                                               "c_python_gap": gaps}, indent=2, sort_keys=True) + "\n")
    plot(out, runs, Ts)
    print(f"wrote {out / 'demo.png'} and {out / 'demo.json'} ({time.perf_counter() - t_start:.1f} s)")
    return 0


def plot(out: Path, runs, Ts) -> None:
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    colors = {"Algorithm 3": "tab:purple", "newton": "tab:green"}
    xs0, refs, _, _ = runs[("Algorithm 3", False)]
    t = np.arange(len(xs0)) * Ts
    fig, axes = plt.subplots(3, 4, figsize=(16, 9), sharex=True)
    for i in range(4):   # row 0: the quaternion, nominal
        ax = axes[0, i]
        ax.plot(t, refs[:, i], ":", color="tab:orange", lw=1.6, label="reference")
        for label in colors:
            ax.plot(t, runs[(label, False)][0][:, i], color=colors[label], lw=1.0, label=label)
        ax.set_title(f"q{i} (nominal)")
        ax.set_ylabel("unit quaternion [-]" if i == 0 else "")
    _, _, ref_deg = table(xs0, refs)
    for row, perturb in ((1, False), (2, True)):   # rows 1-2: Euler angles, nominal and kicked
        for i, nm in enumerate(("roll", "pitch", "yaw")):
            ax = axes[row, i]
            ax.plot(t, np.degrees(ref_deg[:, i]), ":", color="tab:orange", lw=1.6, label="reference")
            for label in colors:
                xs, rf, _, _ = runs[(label, perturb)]
                ax.plot(t, np.degrees(table(xs, rf)[1][:, i]), color=colors[label], lw=1.0, label=label)
            if perturb:
                ax.axvline(KICK_T, color="0.5", ls="--", lw=0.8)
            ax.set_title(f"{nm}, " + (f"20 deg roll kick at {KICK_T:g} s" if perturb else "nominal"))
            ax.set_ylabel("deg")
    for row, label in ((1, "Algorithm 3"), (2, "newton")):   # column 3: the inputs
        ax = axes[row, 3]
        us = runs[(label, False)][2]
        for k, nm in enumerate(("p", "q", "r")):
            ax.plot(t, us[:, k], lw=0.9, label=nm)
        ax.set_title(f"{label}: body rates, nominal")
        ax.set_ylabel("rad/s")
        ax.legend(fontsize=7)
    for ax in axes[2]:
        ax.set_xlabel("t [s]")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("quadrotor attitude: the paper's Algorithm 3 and newton (acados' problem), generated C, exact plant",
                 fontsize=11)
    fig.tight_layout()
    fig.savefig(out / "demo.png", dpi=80)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else "out/quadrotor_attitude"))
