"""|q1| <= 0.3 on the quaternion attitude (docs/constraints.md): the paper study's
ours-newton (examples/quadrotor_study.py: Q x 1e4, 20 ms horizon, preview form, u_ref the
reference body rate) with and without x_min/x_max on q1, over the study's 3 s manoeuvre on
its exact plant, the generated C through ctypes.

    PYTHONPATH=. .venv/bin/python bench/constraints_quaternion.py OUT [RHO BETA [K]]

Prints per run: max |q1|, its violation of 0.3, the tracking error (max and mean of
|q - q_ref|_inf) where the reference has kept |q1| <= 0.3 for the last 0.1 s, the steps not
converged and the median step time; writes OUT/<label>.npz (xs, refs, us). With `--nmpc`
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


def nmpc_runs(out):
    import casadi as ca
    from gdnmpc_gen.spec import load_spec
    from gdnmpc_gen.validate.reference import System
    system = System.from_model(load_spec(S.SPEC))
    sys_s = System(system.x, system.F, system.G, 1e4 * system.Q, system.R, 1e4 * system.Q_f)
    n_steps = int(round(S.T_FINAL / 0.001))
    x = ca.SX.sym("x", 4)
    for label, path in (("NMPC", None), ("NMPC |q1| <= 0.3 hard", ca.Function("h", [x], [ca.vertcat(x[1] - 0.3, -x[1] - 0.3)]))):
        make, holder = S.nmpc_controller(sys_s, 0.001, S.NMPC_STEPS, n_steps)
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


def main(argv) -> int:
    nmpc = "--nmpc" in argv
    argv = [a for a in argv if a != "--nmpc"]
    out = Path(argv[0])
    out.mkdir(parents=True, exist_ok=True)
    rho, beta = (float(argv[1]), float(argv[2])) if len(argv) > 2 else (1e5, 100.0)
    K = int(argv[3]) if len(argv) > 3 else 1
    for label, con in (("free", False), ("q1_limited", True)):
        p = S.write_newton_spec(out / f"{label}.yaml", intervals=K)
        doc = yaml.safe_load(p.read_text())
        doc["name"] = "quat_con" if con else "quat_free"
        doc["controller"].pop("jacobian_order", None)   # constraints take the exact Jacobian only
        if con:
            doc["constraints"] = {"x_min": [None, -0.3, None, None], "x_max": [None, 0.3, None, None],
                                  "penalty": rho, "smoothing": beta}
        p.write_text(yaml.safe_dump(doc, sort_keys=False))
        compile_spec(p, out / label)
        cm = cbuild.CModule(cbuild.build_shared(out / label / "c", doc["name"], workdir=out / f"b_{label}"),
                            out / label / "c", doc["name"])
        make = S.generated_c(cm, (S.NEWTON_HORIZON, K))
        xs, refs, us, dts = S.simulate(make(), 0.001)
        np.savez(out / f"{label}.npz", xs=xs, refs=refs, us=us)
        report(label, xs, refs, dts, len(make.not_converged))
    if nmpc:
        nmpc_runs(out)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
