"""|q1| <= 0.3 on the quaternion attitude (docs/constraints.md): the paper study's
ours-newton (examples/quadrotor_study.py: Q x 1e4, 20 ms horizon, preview form, u_ref the
reference body rate) with and without x_min/x_max on q1, over the study's 3 s manoeuvre on
its exact plant, the generated C through ctypes.

    PYTHONPATH=. .venv/bin/python bench/constraints_quaternion.py OUT [RHO BETA [K]] [--multipliers FLOOR [--step S]] [--nmpc]

Prints per run: max |q1|, its violation of 0.3, the tracking error (max and mean of
|q - q_ref|_inf) where the reference has kept |q1| <= 0.3 for the last 0.1 s, the steps not
converged and the median step time; writes OUT/<label>.npz (xs, refs, us). For the
constrained run, the "elsewhere" lines (docs/constraints.md): in each window where the
constraint has stopped being active, its error against the unconstrained controller's
started from the same state. `--multipliers FLOOR` sets constraints.multipliers (and
multiplier_floor; `--step S` multiplier_step). With `--nmpc`
last, the study's NMPC (N = 20, Q x 1e4, IPOPT) with and without |q1| <= 0.3 as a hard
constraint runs the same manoeuvre: the reference for what a constrained optimum costs."""
import sys
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "examples"))
import quadrotor_study as S  # noqa: E402

from gdnmpc_gen.compiler import compile_spec  # noqa: E402
from gdnmpc_gen.emit import cbuild  # noqa: E402


def report(label, xs, refs, dts, nc):
    err = np.abs(xs - refs).max(1)
    ok = np.abs(refs[:, 1]) <= 0.3
    inside = np.array([ok[max(0, k - 100):k + 1].all() for k in range(len(ok))])
    q1 = float(np.abs(xs[:, 1]).max())
    print(f"{label}: max |q1| {q1:.4f}, violation {max(0.0, q1 - 0.3):.3g}; error where the reference is "
          f"inside: max {err[inside].max():.3g}, mean {err[inside].mean():.3g}; not converged "
          f"{nc}; median step {np.median(dts) * 1e6:.1f} us", flush=True)


#: "elsewhere" (docs/constraints.md): a window starts where the constrained loop's |q1| has come
#: OFF_BAND below the bound after the reference re-entered, and ends LOOKAHEAD before the
#: reference leaves again (the horizon, 20 ms, plus 10 ms: the constraint not yet in view)
OFF_BAND, LOOKAHEAD = 0.01, 0.03


def windows(xs, refs, Ts=0.001):
    """[(k0, k1)]: the samples where the constraint has stopped being active (above)."""
    ok = np.abs(refs[:, 1]) <= 0.3
    out, k, n = [], 0, len(ok)
    while k < n:
        if not ok[k]:
            k += 1
            continue
        j = k
        while j < n and ok[j]:
            j += 1
        end = j - int(round(LOOKAHEAD / Ts)) if j < n else n   # (the run's end: no exit to look ahead to)
        off = next((i for i in range(k, end) if abs(xs[i, 1]) <= 0.3 - OFF_BAND), None)
        if off is not None and end - off > 10:
            out.append((off, end))
        k = j
    return out


def run_from(step, x0, k0, k1, Ts=0.001):
    """The closed loop from state x0 at sample k0 to k1 (exclusive) on the study's plant."""
    x, xs, refs = np.array(x0, dtype=float), [], []
    for k in range(k0, k1):
        t = k * Ts
        u = np.asarray(step(k, t, x), dtype=float)
        xs.append(x.copy()); refs.append(S.q_ref(t))
        x = S.flow(x, u, Ts)
    return np.array(xs), np.array(refs)


def elsewhere(label, xs, refs, fork):
    """Per window: the constrained loop's max tracking error against the unconstrained
    controller's (`fork()`, a fresh step, started cold from the constrained loop's state at the
    window's start) over the same samples. Prints both and the worst ratio."""
    worst, rows = 0.0, []
    for k0, k1 in windows(xs, refs):
        fx, fr = run_from(fork(), xs[k0], k0, k1)
        ours = np.abs(xs[k0:k1] - refs[k0:k1]).max(1)
        free = np.abs(fx - fr).max(1)
        ratio = float(ours.mean() / free.mean())
        worst = max(worst, ratio)
        rows.append(f"[{k0 / 1000:.3f}, {k1 / 1000:.3f}) mean {ours.mean():.3g} vs {free.mean():.3g}, end "
                    f"{ours[-1]:.3g} vs {free[-1]:.3g}, max excess {float((ours - free).max()):.2g}")
    print(f"{label} elsewhere (constrained vs unconstrained from the same state):\n  " + "\n  ".join(rows)
          + f"\n  worst ratio of the means {worst:.4f}", flush=True)
    return worst


def nmpc_runs(out):
    import casadi as ca
    from gdnmpc_gen.spec import load_spec
    from gdnmpc_gen.validate.reference import System
    system = System.from_model(load_spec(S.SPEC))
    sys_s = System(system.x, system.F, system.G, 1e4 * system.Q, system.R, 1e4 * system.Q_f)
    n_steps = int(round(S.T_FINAL / 0.001))
    x = ca.SX.sym("x", 4)
    free_make = None
    for label, path in (("NMPC", None), ("NMPC |q1| <= 0.3 hard", ca.Function("h", [x], [ca.vertcat(x[1] - 0.3, -x[1] - 0.3)]))):
        make, holder = S.nmpc_controller(sys_s, 0.001, S.NMPC_STEPS, n_steps)
        free_make = free_make or make
        if path is not None:   # the same NMPC with the hard constraint (validate/nmpc.py's path argument)
            orig = S.NMPC

            class Hard(orig):
                def __init__(self, *a, **kw):
                    super().__init__(*a, path=path, **kw)
            S.NMPC = Hard
            try:
                step = make()
            finally:
                S.NMPC = orig
        else:
            step = make()
        xs, refs, us, dts = S.simulate(step, 0.001)
        np.savez(out / f"{label.split()[0]}_{'hard' if path is not None else 'free'}.npz", xs=xs, refs=refs, us=us)
        report(label, xs, refs, dts, holder["mpc"].stats.failures)
        if path is not None:
            elsewhere(label, xs, refs, free_make)


def main(argv) -> int:
    nmpc = "--nmpc" in argv
    mult = None
    if "--multipliers" in argv:   # constraints.multipliers with multiplier_floor the next argument
        i = argv.index("--multipliers")
        mult = float(argv[i + 1])
        argv = argv[:i] + argv[i + 2:]
    step = None
    if "--step" in argv:          # constraints.multiplier_step
        i = argv.index("--step")
        step = float(argv[i + 1])
        argv = argv[:i] + argv[i + 2:]
    argv = [a for a in argv if a != "--nmpc"]
    out = Path(argv[0])
    out.mkdir(parents=True, exist_ok=True)
    rho, beta = (float(argv[1]), float(argv[2])) if len(argv) > 2 else (1e5, 100.0)
    K = int(argv[3]) if len(argv) > 3 else 1
    makes = {}
    for label, con in (("free", False), ("q1_limited", True)):
        p = S.write_newton_spec(out / f"{label}.yaml", intervals=K)
        doc = yaml.safe_load(p.read_text())
        doc["name"] = "quat_con" if con else "quat_free"
        doc["controller"].pop("jacobian_order", None)   # constraints take the exact Jacobian only
        if con:
            doc["constraints"] = {"x_min": [None, -0.3, None, None], "x_max": [None, 0.3, None, None],
                                  "penalty": rho, "smoothing": beta}
            if mult is not None:
                doc["constraints"].update(multipliers=True, multiplier_floor=mult)
                if step is not None:
                    doc["constraints"]["multiplier_step"] = step
        p.write_text(yaml.safe_dump(doc, sort_keys=False))
        compile_spec(p, out / label)
        cm = cbuild.CModule(cbuild.build_shared(out / label / "c", doc["name"], workdir=out / f"b_{label}"),
                            out / label / "c", doc["name"])
        make = S.generated_c(cm, (S.NEWTON_HORIZON, K))
        xs, refs, us, dts = S.simulate(make(), 0.001)
        np.savez(out / f"{label}.npz", xs=xs, refs=refs, us=us)
        report(label, xs, refs, dts, len(make.not_converged))
        makes[label] = make
        if con:
            elsewhere(label, xs, refs, makes["free"])
    if nmpc:
        nmpc_runs(out)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
