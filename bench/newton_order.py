"""Truncation error of newton's series against its order M, on the paper study's problem.

    .venv/bin/python bench/newton_order.py [--orders 4,5,6,8] [--reference 14] [--intervals 1]

The study's ours-newton problem (examples/quadrotor_study.write_newton_spec: horizon
20 ms, Q x 1e4, terminal weight, preview form): its closed loop with the 20 deg kick is
run once at the reference order (default M = 14, exact Jacobian) to get the states,
preview nodes and u_ref of 3000 samples. At every 25th of them, and at each of the 10
samples after the kick, the TPBVP is solved to convergence (`newton_solve_preview`, 30
iterations from the reference solution) with the series at each order M, and lam0 and the
input u(0) = u_ref - R^-1 G(x)^T lam0 are compared with the reference order's. The error of
the series over one 20 ms interval is what the Newton solution inherits: this is the
figure that says which M is exact enough (issue 10: a lower order where it still is).
"""

from __future__ import annotations

import argparse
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


def build(out: Path, order: int, intervals: int):
    spec = study.write_newton_spec(out / f"m{order}.yaml", intervals, order, jacobian_order=0)
    d = out / f"gen_m{order}"
    compile_spec(spec, d)
    lib = cbuild.build_shared(d / "c", study.NAME, workdir=(d / "build").resolve())
    return cbuild.CModule(lib, d / "c", study.NAME), study.load_python(d / "python" / f"{study.NAME}.py")


def G(q):
    q0, q1, q2, q3 = q
    return 0.5 * np.array([[-q1, -q2, -q3], [q0, -q3, q2], [q3, q0, -q1], [-q2, q1, q0]])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--orders", default="3,4,5,6,8,10")
    ap.add_argument("--reference", type=int, default=14)
    ap.add_argument("--intervals", type=int, default=1)
    args = ap.parse_args(argv)
    out = Path(tempfile.mkdtemp(prefix="gdnmpc-order-")).resolve()
    ref_cm, py = build(out, args.reference, args.intervals)
    T, K, Ts = float(py.HORIZON), int(py.INTERVALS), float(py.SAMPLE_TIME)
    Rinv = np.linalg.inv(np.diag(np.array(study.load_spec(study.SPEC).R.tolist(), float).diagonal()))
    xs, _, _, _ = study.simulate(study.generated_c(ref_cm, (T, K))(), Ts, perturb=True)
    kick = int(round(study.KICK_T / Ts))
    idx = sorted(set(range(0, len(xs), 25)) | set(range(kick, kick + 10)))
    ref = {}
    for k in idx:
        nodes, ur = study.preview(k * Ts, T, K)
        rc, lam, _ = ref_cm.newton_solve(xs[k], nodes, ur, None, 60)
        if rc != 0:
            raise SystemExit(f"reference solve failed at sample {k}: {rc}")
        ref[k] = (nodes, ur, lam)
    print(f"horizon {T * 1e3:g} ms, K = {K}, reference M = {args.reference}; {len(idx)} samples "
          f"(every 25th and the 10 after the kick)")
    print(f"{'M':>3} {'max rel err lam0':>17} {'max |du(0)| rad/s':>18} {'at the kick':>12} {'max |res|^2':>12}")
    for M in [int(v) for v in args.orders.split(",")]:
        cm, _ = build(out, M, K)
        el, eu, ek, rr = 0.0, 0.0, 0.0, 0.0
        for k in idx:
            nodes, ur, lam_ref = ref[k]
            rc, lam, r2 = cm.newton_solve(xs[k], nodes, ur, lam_ref, 30)
            if rc != 0:
                raise SystemExit(f"M = {M}: solve failed at sample {k}: {rc}")
            du = float(np.max(np.abs(Rinv @ G(xs[k]).T @ (lam - lam_ref))))
            el = max(el, float(np.max(np.abs(lam - lam_ref)) / np.max(np.abs(lam_ref))))
            eu = max(eu, du)
            if k >= kick:
                ek = max(ek, du)
            rr = max(rr, r2)
        print(f"{M:>3} {el:17.2e} {eu:18.2e} {ek:12.2e} {rr:12.1e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
