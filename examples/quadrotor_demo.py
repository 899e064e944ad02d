"""The main job: the paper's quadrotor attitude study (section IV-C) with the compiled controller.

    .venv/bin/python examples/quadrotor_demo.py out/quadrotor_attitude     (or: make demo)

Runs the generated C controller (through ctypes) and the generated Python controller side by
side on the exact quaternion kinematics (closed-form flow of qdot = 1/2 Omega(w) q with the
rates held over each Ts), tracking an aggressive roll/pitch manoeuvre like the paper's, with
and without a 20 degree roll perturbation at t = 1.5 s (figure 5). Prints a Table I analogue
and writes DIR/demo.png (figures 2-3, 5) and DIR/demo.json.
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
    n = int(round(T_FINAL / Ts))
    x = euler_to_quaternion(*reference(0.0))          # x_o = x_ref[0], as in the paper
    xs, refs, us = [], [], []
    for k in range(n):
        t = k * Ts
        if perturb and k == int(round(1.5 / Ts)):
            x = flow(x, (math.radians(20) / Ts, 0.0, 0.0), Ts)   # a 20 degree roll kick
        r = euler_to_quaternion(*reference(t))
        u = step(x, r)
        xs.append(x.copy()); refs.append(r); us.append(u.copy())
        x = flow(x, u, Ts)
    return np.array(xs), np.array(refs), np.array(us)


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


def main(out_dir: str) -> None:
    out = Path(out_dir)
    name = "quadrotor_attitude"
    py = load_python(out / "python" / f"{name}.py")
    lib = cbuild.build_shared(out / "c", name, workdir=(out / "build").resolve())
    cm = cbuild.CModule(lib, out / "c", name)
    Ts = py.SAMPLE_TIME

    ctl_py = py.Controller()
    c_state = cm.controller()
    assert cm.controller_init(c_state, None) == 0

    def step_c(x, r):
        rc, u = cm.controller_step(c_state, x, r)
        if rc != 0:
            raise RuntimeError(f"controller_step returned {rc}")
        return u

    t0 = time.perf_counter()
    xs_c, refs, us_c = simulate(step_c, Ts)
    t_c = time.perf_counter() - t0
    t0 = time.perf_counter()
    xs_py, _, _ = simulate(ctl_py.step, Ts)
    t_py = time.perf_counter() - t0
    gap = float(np.max(np.abs(xs_c - xs_py)))

    ctl_p = py.Controller()
    xs_p, refs_p, _ = simulate(ctl_p.step, Ts, perturb=True)

    rows, ang, ref = table(xs_c, refs)
    rows_p, ang_p, ref_p = table(xs_p, refs_p)
    print(f"{name}: Algorithm {'3' if py.ALGORITHM == 'simplified' else '2'}, Ts = {Ts * 1e3:g} ms, "
          f"mu = {py.STEP_SIZE:g}, {len(xs_c)} steps on the exact quaternion kinematics")
    print(f"{'angle':<6} {'min rad':>8} {'min deg':>8} {'max rad':>8} {'max deg':>8} {'MAE rad':>8} {'MAE deg':>8}")
    for k, r in rows.items():
        print(f"{k:<6} {r['min_rad']:8.2f} {math.degrees(r['min_rad']):8.2f} {r['max_rad']:8.2f} "
              f"{math.degrees(r['max_rad']):8.2f} {r['mae_rad']:8.3f} {math.degrees(r['mae_rad']):8.2f}")
    print(f"C and Python trajectories differ by at most {gap:.2e}")
    print(f"with a 20 deg roll kick at 1.5 s: MAE roll {math.degrees(rows_p['roll']['mae_rad']):.2f} deg, "
          f"pitch {math.degrees(rows_p['pitch']['mae_rad']):.2f} deg, yaw {math.degrees(rows_p['yaw']['mae_rad']):.2f} deg")
    print(f"simulation wall time: C loop {t_c:.2f} s, Python loop {t_py:.2f} s (both include the plant)")

    (out / "demo.json").write_text(json.dumps({"table": rows, "perturbed": rows_p, "c_python_gap": gap},
                                              indent=2, sort_keys=True) + "\n")
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    t = np.arange(len(xs_c)) * Ts
    fig, axes = plt.subplots(3, 3, figsize=(13, 8), sharex=True)
    for i in range(4):
        ax = axes.flat[i]
        ax.plot(t, refs[:, i], ":", color="tab:orange", label="reference")
        ax.plot(t, xs_c[:, i], color="tab:purple", label="state")
        ax.set_title(f"q{i}")
    for i, nm in enumerate(("roll", "pitch", "yaw")):
        ax = axes.flat[4 + i]
        ax.plot(t, np.degrees(ref[:, i]), ":", color="tab:orange")
        ax.plot(t, np.degrees(ang[:, i]), color="tab:purple")
        ax.plot(t, np.degrees(ang_p[:, i]), color="tab:green", lw=0.8, label="20 deg kick at 1.5 s")
        ax.set_title(f"{nm} (deg)")
    ax = axes.flat[7]
    for j, nm in enumerate(("p", "q", "r")):
        ax.plot(t, us_c[:, j], label=nm)
    ax.set_title("inputs (rad/s)")
    ax.legend(fontsize=7)
    axes.flat[8].axis("off")
    for i in (5, 6, 7):  # the lowest visible plot of each column (time is shared)
        axes.flat[i].set_xlabel("t [s]")
        axes.flat[i].tick_params(labelbottom=True)
    axes.flat[0].legend(fontsize=7)
    axes.flat[4].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "demo.png", dpi=90)
    print(f"wrote {out / 'demo.png'} and {out / 'demo.json'}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "out/quadrotor_attitude")
