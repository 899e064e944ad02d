"""The closed loops of issue 10's Done-when list, with the generated C controller of
algorithm newton on the exact plant (CasADi cvodes, input held over each sample).

    .venv/bin/python bench/newton_targets.py [--json] [--only hexacopter]

For each case: failed steps (a negative code), steps that did not converge (nc: code 1,
|res| above tol, the spec's residual_tolerance), the largest |x - x_ref|_inf over the last 20 % of the run and
at its end (all states; the hexacopter's position alone too), the peak |u|, the median and
largest per-sample residual |res| after the configured Newton iterations (multiple
shooting: the root of the merit over every node's defect and the terminal residual), and
the wall time per step (C, -O2, the hexacopter -O1, through ctypes). N: multiple-shooting
nodes (- for single shooting). The soft-terminal rows are the terminal-condition choice of
docs/newton.md.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gdnmpc_gen import compiler, emit, program  # noqa: E402
from gdnmpc_gen.emit import cbuild  # noqa: E402
from gdnmpc_gen.spec import load_spec_text  # noqa: E402
from gdnmpc_gen.validate.reference import System, plant_integrator  # noqa: E402

PEND = ROOT / "specs" / "pendulum_newton.yaml"
QUAD = ROOT / "specs" / "quadrotor_attitude.yaml"
CART = ROOT / "tests" / "specs" / "cartpole_newton.yaml"
HEXA = ROOT / "tests" / "specs" / "hexacopter_newton.yaml"
QLIM = ROOT / "tests" / "specs" / "quadrotor_newton_limited.yaml"


def text(path: Path, **keys) -> str:
    t = re.sub(r"^  algorithm:.*\n", "", path.read_text(), flags=re.M)
    for k in keys:
        t = re.sub(rf"^  {k}:.*\n", "", t, flags=re.M)
    extra = "".join(f"  {k}: {v}\n" for k, v in {"algorithm": "newton", **keys}.items())
    return t.replace("controller:\n", "controller:\n" + extra, 1)


def roll_kick(x, Ts, angle=math.radians(20)):
    """The 20 deg roll kick of tests/test_limits.py: the flow of angle / Ts over one Ts."""
    s, c = math.sin(angle / 2), math.cos(angle / 2)
    q0, q1, q2, q3 = x
    return np.array([c * q0 - s * q1, c * q1 + s * q0, c * q2 + s * q3, c * q3 - s * q2])


def run(label, path, x0, r, seconds, work, kick_at=None, position=None, opt="-O2", **keys) -> dict:
    model = load_spec_text(text(path, **keys), path.name)
    P = program.build(model)
    out = work / f"{P.name}_{len(list(work.iterdir()))}"
    try:
        files = emit.render(P)
    except Exception as e:  # noqa: BLE001 - reported as the row (the hexacopter: see docs/newton.md)
        return {"case": label, "error": f"{type(e).__name__}: {e}"}
    compiler.write_atomic(files, out)
    c = cbuild.CModule(cbuild.build_shared(out / "c", P.name, workdir=out / "lib", opt=opt), out / "c", P.name)
    plant = plant_integrator(System.from_model(model), P.sample_time)
    ctl = c.controller()
    c.controller_init(ctl)
    x, r = np.array(x0, float), np.array(r, float)
    errs, pos, us, res, failed, unconverged, wall = [], [], [], [], 0, 0, 0.0
    for k in range(int(round(seconds / P.sample_time))):
        if kick_at is not None and k == int(round(kick_at / P.sample_time)):
            x = roll_kick(x, P.sample_time)
        t0 = time.perf_counter()
        rc, u = c.controller_step(ctl, x, r)
        wall += time.perf_counter() - t0
        failed += rc < 0
        unconverged += rc == 1   # NOT_CONVERGED: |res| above RESIDUAL_TOLERANCE, u the best iterate's
        us.append(float(np.max(np.abs(u))))
        res.append(math.sqrt(max(float(ctl.residual), 0.0)))
        x = plant(x, u)
        errs.append(float(np.max(np.abs(x - r))))
        if position is not None:
            pos.append(float(np.max(np.abs(x[position] - r[position]))))
        if not np.all(np.isfinite(x)) or errs[-1] > 1e3:
            break
    n = len(errs)
    s = dict(P.settings)
    return {"case": label, "opt": opt, "horizon": s["horizon"], "terminal": s["terminal"], "intervals": s["intervals"],
            "shooting": s.get("shooting", "single"), "nodes": s.get("nodes", 1),
            "steps": n, "failed": failed, "not_converged": unconverged,
            "residual_tolerance": s["residual_tolerance"], "max_err_last20": max(errs[int(0.8 * n):]), "final_err": errs[-1],
            "max_pos_err_last20": max(pos[int(0.8 * n):]) if pos else None,
            "peak_u": max(us), "peak_u_repr": repr(max(us)), "res_median": float(np.median(res)), "res_max": max(res),
            "us_per_step": 1e6 * wall / n}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--only", default="", help="only the cases whose label contains this")
    args = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="gdnmpc-newton-"))
    q_r = [math.cos(0.4), math.sin(0.4), 0, 0]
    up = [0, math.pi, 0, 0]
    hover = [0, 0, 5, 0, 0, 0, 0, 0, 0, 0, 0, 0]
    climb = [0, 0, 4.5] + [0] * 9
    cases = [
        ("pendulum 0.3 rad, hard", PEND, [0, 0], [0.3, 0], 3.0, dict()),
        ("pendulum 0.3 rad, weight Q_f = I", PEND, [0, 0], [0.3, 0], 3.0, dict(terminal="weight")),
        ("quaternion 0.8 rad roll, hard, 5 ms", QUAD, [1, 0, 0, 0], q_r, 0.4, dict(horizon=0.005,
            terminal="hard")),
        ("quaternion 0.8 rad roll, weight, 5 ms", QUAD, [1, 0, 0, 0], q_r, 0.4, dict(horizon=0.005,
            terminal="weight")),
        ("quaternion 0.8 rad roll, hard, 20 ms", QUAD, [1, 0, 0, 0], q_r, 0.4, dict(horizon=0.02,
            terminal="hard")),
        ("cart-pole 0.25 rad off, hard", CART, [0, math.pi - 0.25, 0, 0], up, 5.0, dict()),
        ("cart-pole 0.25 rad off, weight Q_f = Q", CART, [0, math.pi - 0.25, 0, 0], up, 5.0,
         dict(terminal="weight")),
        # multiple shooting (rho T = 36): the spec's weight terminal, and the hard one (its
        # yaw is unreachable: feasible here only because the start has no yaw offset); -O1
        # (kept from when gcc -O2 took minutes on its 1.4 MB source; 267 KB and 15 s now)
        ("hexacopter climb 0.5 m, weight, 1 s", HEXA, climb, hover, 5.0, dict(position=slice(0, 3), opt="-O1")),
        ("hexacopter climb 0.5 m, hard, 1 s", HEXA, climb, hover, 5.0, dict(position=slice(0, 3), opt="-O1",
                                                                            terminal="hard")),
        ("hexacopter climb, single shooting", HEXA, climb, hover, 5.0, dict(position=slice(0, 3), opt="-O1",
                                                                            shooting="single")),
        # issue 11's done-when: |p|, |q|, |r| <= 2 rad/s, 50 ms, kick at 1.5 s (docs/limits.md)
        ("quaternion |w|<=2, 0.8 rad + kick, 50 ms", QLIM, [1, 0, 0, 0], [math.cos(0.4), math.sin(0.4), 0, 0],
         3.0, dict(kick_at=1.5)),
    ]
    rows = [run(*c[:5], work, **c[5]) for c in cases if args.only in c[0]]
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    head = (f"{'case':<40} {'T':>6} {'K':>3} {'N':>3} {'fail':>4} {'nc':>4} {'tol':>7} {'err last20%':>11} {'err final':>9} "
            f"{'peak|u|':>8} {'|res| med':>9} {'|res| max':>9} {'us/step':>8}")
    print(head)
    print("-" * len(head))
    for r in rows:
        if "error" in r:
            print(f"{r['case']:<40} {r['error']}")
            continue
        nodes = r["nodes"] if r["shooting"] == "multiple" else "-"
        print(f"{r['case']:<40} {r['horizon']:>6g} {r['intervals']:>3d} {nodes:>3} {r['failed']:>4d} "
              f"{r['not_converged']:>4d} {r['residual_tolerance']:>7.1e} {r['max_err_last20']:>11.2e} {r['final_err']:>9.2e} {r['peak_u']:>8.3g} "
              f"{r['res_median']:>9.1e} {r['res_max']:>9.1e} {r['us_per_step']:>8.1f}")
        if r["max_pos_err_last20"] is not None:
            print(f"{'':<40} position only: err last20% {r['max_pos_err_last20']:.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
