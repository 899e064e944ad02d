"""Issue 19: AutoGenU's hexacopter flying its own helix, ours beside acados on the same OCP.

    .venv/bin/python bench/hexacopter_helix.py [--spec PATH] [--acados-dir DIR] [--duration S]
        [--out DIR] [--json FILE]

The OCP (bench/specs/hexacopter_helix.yaml): AutoGenU's hexacopter.ipynb model (exact), its
weights q = q_terminal, r, u_ref = m g / 6, T = 1 s, 0.144 <= u_i <= 6, and its time-variant
reference xyz_ref = [sin 2t, 1 - cos 2t, 5 + 2 sin t] with the velocities its derivative,
from rest at the origin; Ts = 10 ms, 10 s.

  ours    the generated C (gcc -O2) through `gdnmpc_gen.simulate` (the preview form: x_ref at
          the INTERVALS + 1 nodes t + j T / K), exact plant (cvodes, input held).
  acados  SQP-RTI, N = 50, ERK4 one step per interval, Gauss-Newton, PARTIAL_CONDENSING_HPIPM,
          LINEAR_LS cost W = diag(Q, R) about (x_ref(t + j T / N), u_ref) set per stage every
          sample (acados' per-stage yref), W_e = Q_f about x_ref(t + T), the box on u, the same
          plant; time_tot per step. Runs in a child interpreter with --acados-dir on its path
          (bench/compare_peers.py's environment).

Printed per solver: max-norm error |x - x_ref|_inf over the run after the climb (t >= 3 s)
and over the last 20 %, the position error |(X, Y, Z) - xyz_ref|_inf after 3 s, the largest
|u| outside the box, failed steps and the step time (median, worst).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import compare_peers as peers  # noqa: E402

SPEC = ROOT / "bench" / "specs" / "hexacopter_helix.yaml"
SETTLED = 3.0  # s: the climb from the ground is over (both solvers)


def reference(t) -> np.ndarray:
    """AutoGenU's xyz_ref and its derivative (hexacopter.ipynb), the rest 0."""
    t = np.asarray(t, dtype=float)
    z = np.zeros(t.shape + (12,))
    z[..., 0], z[..., 1], z[..., 2] = np.sin(2 * t), 1 - np.cos(2 * t), 5 + 2 * np.sin(t)
    z[..., 6], z[..., 7], z[..., 8] = 2 * np.cos(2 * t), 2 * np.sin(2 * t), 2 * np.cos(t)
    return z


def figures(ts, xs, us, lo, hi) -> dict:
    refs = reference(ts)
    err = np.max(np.abs(xs - refs), axis=1)
    pos = np.max(np.abs(xs[:, :3] - refs[:, :3]), axis=1)
    after = ts >= SETTLED
    out = float(np.max(np.maximum(us - hi, lo - us))) if len(us) else float("nan")
    return {"err_after_settle": float(np.max(err[after])), "err_last20": float(np.max(err[int(0.8 * (len(err) - 1)):])),
            "pos_after_settle": float(np.max(pos[after])), "pos_rms_after_settle": float(np.sqrt(np.mean(pos[after] ** 2))),
            "box_excess": max(out, 0.0), "final_err": float(err[-1])}


def ours(spec: Path, duration: float, work: Path) -> dict:
    from gdnmpc_gen import simulate as sim
    from gdnmpc_gen.spec import load_spec
    model = load_spec(spec).at()
    sc, system = sim.scenario(model, duration=duration)
    model, py, cm = sim.prepare(spec, work / "gen", workdir=work)
    r = sim.run(sc, system, py, cm)
    s = sim.summary(r, model, sc, py)
    Ts = float(model.controller.sample_time)
    ts = np.arange(len(r.xs)) * Ts
    lo = np.array(getattr(py, "U_MIN", [-np.inf] * model.nu), float)
    hi = np.array(getattr(py, "U_MAX", [np.inf] * model.nu), float)
    us = np.asarray(r.us, float).reshape(-1, model.nu)
    settings = json.loads((work / "gen" / "manifest.json").read_text())["settings"]
    return {"solver": "ours", **figures(ts, np.asarray(r.xs, float), us, lo, hi),
            "median_us": s["step_median_us"], "max_us": s["step_worst_us"],
            "failed": int(np.sum(np.asarray(r.codes) < 0)), "not_converged": s["not_converged"],
            "steps": s["steps"], "planned_steps": s["planned_steps"],
            "settings": {k: settings.get(k) for k in ("intervals", "shooting", "nodes", "jacobian_order", "series_form")}}


ACADOS_RUNNER = r'''
import json, sys
import numpy as np
from acados_ocp import rti_solver, rti_step
from gdnmpc_gen.validate.reference import plant_integrator
from hexacopter_helix import reference
d = json.load(open(sys.argv[1]))
N, T, Ts = d["N"], d["T"], d["Ts"]
ur, x0 = np.array(d["u_ref"]), np.array(d["x0"], float)
solver, s = rti_solver(d["spec"], "hexacopter_helix_rti", N, T, d["dir"], x0, reference(0.0), ur,
                       u_min=d["u_min"], u_max=d["u_max"])
plant = plant_integrator(s, Ts)
x = x0.copy(); xs, us, tot, status = [x.tolist()], [], [], []
for k in range(d["steps"]):
    t = k * Ts
    for j in range(N):
        solver.set(j, "yref", np.concatenate([reference(t + j * T / N), ur]))
    solver.set(N, "yref", reference(t + T))
    st, uk, t, x = rti_step(solver, plant, x)
    status.append(st); tot.append(t)
    xs.append(x.tolist()); us.append(uk.tolist())
    if not np.all(np.isfinite(x)):
        break
json.dump({"time_tot": tot, "status": status, "xs": xs, "us": us}, open(d["dir"] + "/result.json", "w"))
'''


def acados(acados_dir: Path, spec: Path, duration: float, work: Path, N: int = 50) -> dict:
    from gdnmpc_gen.spec import load_spec
    model = load_spec(spec).at()
    Ts, T = float(model.controller.sample_time), float(model.controller.horizon)
    lo = [float(v) for v in model.limits.u_min] if model.limits is not None else None
    hi = [float(v) for v in model.limits.u_max] if model.limits is not None else None
    d = work.resolve()
    d.mkdir(parents=True, exist_ok=True)
    steps = int(round(duration / Ts))
    cfg = {"spec": str(Path(spec).resolve()), "N": N, "T": T, "Ts": Ts, "steps": steps, "dir": str(d),
           "u_ref": [float(v) for v in model.u_ref], "u_min": lo, "u_max": hi,
           "x0": [float(v) for v in model.validation.initial_state]}
    (d / "config.json").write_text(json.dumps(cfg))
    (d / "runner.py").write_text(ACADOS_RUNNER)
    peers.run([sys.executable, d / "runner.py", d / "config.json"], cwd=d,
              env=peers.acados_env(acados_dir))
    res = json.loads((d / "result.json").read_text())
    xs, us = np.array(res["xs"]), np.array(res["us"])
    ts = np.arange(len(xs)) * Ts
    t = np.array(res["time_tot"]) * 1e6
    st = np.array(res["status"])
    box = (np.full(model.nu, -np.inf), np.full(model.nu, np.inf)) if lo is None else (np.array(lo), np.array(hi))
    return {"solver": f"acados SQP-RTI (N={N})", **figures(ts, xs, us, *box),
            "median_us": float(np.median(t)), "max_us": float(np.max(t)), "failed": int(np.sum(st != 0)),
            "not_converged": None, "steps": len(t), "planned_steps": steps,
            "status_counts": {str(k): int(v) for k, v in zip(*np.unique(st, return_counts=True))}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spec", default=str(SPEC))
    ap.add_argument("--acados-dir", default=peers.ACADOS_DEFAULT)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--out", default="/tmp/hexacopter_helix")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    out = Path(a.out)
    rows = [ours(Path(a.spec), a.duration, out / "ours")]
    if Path(a.acados_dir).is_dir():
        rows.append(acados(Path(a.acados_dir), Path(a.spec), a.duration, out / "acados"))
    else:
        print(f"acados: {a.acados_dir} missing, skipped")
    cols = [("err_after_settle", "|x - x_ref|inf, t >= 3 s"), ("err_last20", "last 20 %"),
            ("pos_after_settle", "|xyz - ref|inf, t >= 3 s"), ("pos_rms_after_settle", "xyz RMS, t >= 3 s"),
            ("box_excess", "outside box"), ("failed", "failed"), ("not_converged", "code 1"),
            ("median_us", "median us"), ("max_us", "worst us")]
    print("| solver | " + " | ".join(c[1] for c in cols) + " |")
    print("|---" * (len(cols) + 1) + "|")
    for r in rows:
        cells = [("-" if r.get(k) is None else f"{r[k]:.4g}" if isinstance(r[k], float) else str(r[k])) for k, _ in cols]
        print(f"| {r['solver']} | " + " | ".join(cells) + " |")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
