"""The paper's quadrotor study (section IV-C, Table I, figures 2-5) next to baselines.

    .venv/bin/python examples/quadrotor_study.py out/study [--inner-loop] [--img-dir docs/img]
                                                           [--acados-dir DIR]

Compiles specs/quadrotor_attitude.yaml into OUT_DIR/gen (and an `algorithm: series` copy
into OUT_DIR/gen_series) and runs, on the demo's reference manoeuvre (3 s, Ts = 1 ms) and
the same exact plant (examples/quadrotor_demo.py: closed-form quaternion flow with the
rates held over Ts):

  ours       the generated C controller, Algorithm 3 (the shipped spec)
  ours-ser   the generated C controller, Algorithm 2 (`algorithm: series`, ZOH mean of u)
  ours-newton the generated C controller, `algorithm: newton` (docs/newton.md): the tracking
             TPBVP over a 20 ms horizon of acados RTI's problem (Q x 1e4, terminal weight
             N Ts Q_f x 1e4), one Newton step per sample, the preview form (q_ref at the
             sub-interval nodes) with u_ref = the reference body rate
  P          the classic quaternion P loop w = 2 K sign(qe0) vec(qe), qe = q^-1 (x) q_ref
  P+ff       the same plus the reference's body rate rotated into the body frame
  NMPC       validate/nmpc.py's CasADi/IPOPT tracking NMPC, feed-forward u_ref
  acados     acados SQP-RTI, only with --acados-dir (acados_template plus the compiled
             acados libraries; see docs/quadrotor-study.md for where they came from)

With --inner-loop the plant also has the paper's rate loop (section IV-B): after feedback
linearisation the body rates obey dw/dt = k_r (w_cmd - w); ours and P are run both ways.
Writes OUT_DIR/study.json and OUT_DIR/quadrotor_study_*.png (also into --img-dir), prints
the tables. Exits 1 when a controller fails (exception, non-zero return code, non-finite
input or state, an unsuccessful NMPC solve) or generated C and Python disagree by > 1e-9
(relative to the largest input; 1e-5 for ours-newton, whose step branches, see the code).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "examples"))
from quadrotor_demo import (T_FINAL, euler_to_quaternion, flow, load_python,  # noqa: E402
                            quaternion_to_euler, reference, table)

from gdnmpc_gen.compiler import compile_spec  # noqa: E402
from gdnmpc_gen.emit import cbuild  # noqa: E402
from gdnmpc_gen.spec import load_spec  # noqa: E402
from gdnmpc_gen.validate.nmpc import NMPC, feedforward  # noqa: E402
from gdnmpc_gen.validate.reference import System  # noqa: E402

SPEC = ROOT / "specs" / "quadrotor_attitude.yaml"
NAME = "quadrotor_attitude"
NEWTON_HORIZON = 0.02  # s: ours-newton's horizon (issue 10's 20 ms)
NEWTON_INTERVALS = 1   # its sub-intervals: the preview reference at t + j T/K, j = 0..K
NEWTON_ORDER = 8       # its series.order and controller.jacobian_order: over 20 ms at Q x 1e4 the
NEWTON_JACOBIAN_ORDER = 1  # order-8 solution's u is within 1.6e-8 rad/s of order 14's (bench/newton_order.py);
                           # a Jacobian at order 1 gives the same closed loop as order 2 to the
                           # printed digits (docs/newton.md) at 16.5k instead of 19.6k instructions
NEWTON_Q_SCALE = 1e4   # the problem acados RTI (Q x 1e4) solves: Q x 1e4, terminal N Ts Q_f x 1e4
K_P = 10.0           # P-loop gain, 1/s (ours' linearised loop rings at 5.6-11.2 rad/s)
K_R = 50.0           # inner rate loop, 1/s
NMPC_STEPS = 20      # 20 ms horizon
Q_SCALES = (1.0, 1e4)   # NMPC state weight: the spec's Q, and Q x 1e4 (feedback rate ~ P/(4R + P N Ts) ~ 5-10 1/s)
SUBSTEPS = 10        # attitude sub-intervals per Ts under the inner loop
KICK_T = 1.5
TOL_C_PY = 1e-9
TOL_C_PY_NEWTON = 1e-5


class StudyFailure(RuntimeError):
    """A controller failed or two implementations disagree: the study's numbers are void."""


# ---------------------------------------------------------------------------------------
# quaternions and the reference

def qmul(a, b):
    a0, a1, a2, a3 = a
    b0, b1, b2, b3 = b
    return np.array([a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3,
                     a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
                     a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1,
                     a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0])


def qconj(a):
    return np.array([a[0], -a[1], -a[2], -a[3]])


def q_ref(t):
    return euler_to_quaternion(*reference(t))


def body_rate_ref(t, h=1e-6):
    """u_ref = 2 vec(q_ref^-1 (x) qdot_ref), qdot_ref by central differences of the analytic
    reference (the rate that holds the reference on the exact kinematics)."""
    qd = (q_ref(t + h) - q_ref(t - h)) / (2 * h)
    return 2 * qmul(qconj(q_ref(t)), qd)[1:]


# ---------------------------------------------------------------------------------------
# plant and closed loop

def plant_step(x, w, u, Ts, inner):
    """One sample with the input u held. Ideal rates: w = u, exact flow. Inner loop: the
    rates follow dw/dt = k_r (u - w) exactly (exponential); the attitude is advanced by
    SUBSTEPS exact constant-rate flows of the mean rate of each sub-interval (the error is
    the Magnus commutator term, O(h^3 |w| |dw/dt|) per sub-interval, ~1e-12 here)."""
    if not inner:
        return flow(x, u, Ts), np.array(u, dtype=float)
    h = Ts / SUBSTEPS
    d = w - u
    for i in range(SUBSTEPS):
        ea, eb = math.exp(-K_R * i * h), math.exp(-K_R * (i + 1) * h)
        x = flow(x, u + d * (ea - eb) / (K_R * h), h)
    return x, u + d * math.exp(-K_R * Ts)


def simulate(step, Ts, *, perturb=False, inner=False):
    """step(k, t, x) -> u; returns states, references, inputs, per-call seconds."""
    n = int(round(T_FINAL / Ts))
    x = q_ref(0.0)
    w = body_rate_ref(0.0) if inner else np.zeros(3)   # rate loop starts settled on the reference
    xs, refs, us, dts = [], [], [], []
    for k in range(n):
        t = k * Ts
        if perturb and k == int(round(KICK_T / Ts)):
            x = flow(x, (math.radians(20) / Ts, 0.0, 0.0), Ts)   # the demo's 20 degree roll kick
        t0 = time.perf_counter()
        u = np.asarray(step(k, t, x), dtype=float)
        dts.append(time.perf_counter() - t0)
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(x))):
            raise StudyFailure(f"non-finite input or state at t = {t:.3f} s")
        xs.append(x.copy()); refs.append(q_ref(t)); us.append(u.copy())
        x, w = plant_step(x, w, u, Ts, inner)
    return np.array(xs), np.array(refs), np.array(us), np.array(dts)


# ---------------------------------------------------------------------------------------
# controllers: factories returning a fresh step(k, t, x)

def preview(t, horizon, intervals):
    """ours-newton's reference: q_ref at the sub-interval nodes t + j T/K (the preview
    form), and the feed-forward u_ref = the reference body rate now, held over the horizon
    (acados' first stage's yref; the rate at mid-horizon instead gave 14x the roll MAE:
    the first input is pulled toward a rate 10 ms ahead)."""
    nodes = np.array([q_ref(t + j * horizon / intervals) for j in range(intervals + 1)])
    return nodes, body_rate_ref(t)


def generated_c(cm, newton=None):
    """`newton` = (horizon, intervals): the preview form with the feed-forward u_ref. A step
    that did not converge (code 1: u the best iterate's, as acados' MAXITER) is counted in
    `make.not_converged` (its times), not a failure; a negative code is."""
    def make():
        c = cm.controller()
        if cm.controller_init(c, None) != 0:
            raise StudyFailure("controller_init failed")
        make.not_converged = []

        def step(k, t, x):
            if newton:
                nodes, ur = preview(t, *newton)
                for i, v in enumerate(ur):
                    c.u_ref[i] = v
                rc, u = cm.controller_step_preview(c, x, nodes)
            else:
                rc, u = cm.controller_step(c, x, q_ref(t))
            if rc == 1:
                make.not_converged.append(t)
            elif rc != 0:
                raise StudyFailure(f"controller_step returned {rc} at t = {t:.3f} s")
            return u
        return step
    return make


def generated_py(py):
    def make():
        ctl = py.Controller()
        return lambda k, t, x: ctl.step(x, q_ref(t))
    return make


def p_loop(K, feedforward_rate=False):
    def make():
        def step(k, t, x):
            qe = qmul(qconj(x), q_ref(t))
            u = 2 * K * math.copysign(1.0, qe[0]) * qe[1:]
            if feedforward_rate:   # reference body rate, rotated from the reference frame into the body
                u = u + qmul(qmul(qe, np.r_[0.0, body_rate_ref(t)]), qconj(qe))[1:]
            return u
        return step
    return make


def nmpc_controller(system, Ts, N, n_steps):
    times = np.arange(n_steps + N + 1) * Ts
    R = np.array([q_ref(t) for t in times])
    U = np.array([body_rate_ref(t) for t in times])
    # the feed-forward of the brief and nmpc.feedforward (R-weighted pseudo-inverse of the
    # exact G) must agree: the reference is tangent to the sphere, so both hold it exactly
    qd = (np.array([q_ref(t + 1e-6) for t in times[:50]]) - np.array([q_ref(t - 1e-6) for t in times[:50]])) / 2e-6
    gap = max(float(np.max(np.abs(feedforward(system, R[i], qd[i]) - U[i]))) for i in range(50))
    if gap > 1e-6:
        raise StudyFailure(f"feed-forward u_ref disagrees with nmpc.feedforward by {gap:.2e}")
    holder = {}

    def make():
        mpc = NMPC(system, Ts, N)
        holder["mpc"] = mpc

        def step(k, t, x):
            return mpc.step(x, R[k:k + N + 1].T, U[k:k + N].T)
        return step
    return make, holder


# ---------------------------------------------------------------------------------------
# metrics

def metrics(xs, refs, us, dts):
    rows, ang, ref = table(xs, refs)
    rms = np.sqrt(np.mean(us ** 2, axis=0))
    return {"table": rows, "rms_input": [float(v) for v in rms],
            "rms_input_total": float(np.sqrt(np.mean(np.sum(us ** 2, axis=1)))),
            "max_abs_input": float(np.max(np.abs(us))),
            "mean_call_us": float(np.mean(dts) * 1e6), "median_call_us": float(np.median(dts) * 1e6),
            "quat_err_rms": float(np.sqrt(np.mean(np.sum((xs - refs) ** 2, axis=1))))}


def recovery(xs, xs_nominal, Ts, deg=2.0):
    """Seconds after the kick until roll stays within `deg` of the same controller's
    unperturbed run (None: never): the kick's own effect, apart from the tracking error."""
    ang = np.array([quaternion_to_euler(q) for q in xs])
    ref = np.array([quaternion_to_euler(q) for q in xs_nominal])
    err = np.degrees(np.abs(ang[:, 0] - ref[:, 0]))
    k0 = int(round(KICK_T / Ts))
    above = np.nonzero(err[k0:] >= deg)[0]
    if len(above) == 0:
        return 0.0
    last = k0 + above[-1] + 1
    return None if last >= len(err) else (last - k0) * Ts


# ---------------------------------------------------------------------------------------
# acados (separate interpreter)

ACADOS_RUNNER = r'''
import json, sys, time, math
import numpy as np
import casadi as ca
from acados_template import AcadosOcp, AcadosOcpSolver, AcadosModel
d = json.load(open(sys.argv[1]))
Ts, N = d["Ts"], d["N"]
R_ = np.array(d["refs"]); U_ = np.array(d["urefs"])
from quadrotor_demo import flow   # the same exact plant (examples/ is on PYTHONPATH)
def build(scale):
    Q, R = scale * np.diag(d["Q"]), np.diag(d["R"])
    x = ca.SX.sym("x", 4); u = ca.SX.sym("u", 3)
    q0, q1, q2, q3 = x[0], x[1], x[2], x[3]
    G = 0.5 * ca.vertcat(ca.horzcat(-q1, -q2, -q3), ca.horzcat(q0, -q3, q2),
                         ca.horzcat(q3, q0, -q1), ca.horzcat(-q2, q1, q0))
    m = AcadosModel(); m.name = "quad_att_q%d" % int(scale); m.x = x; m.u = u
    m.f_expl_expr = G @ u; m.xdot = ca.SX.sym("xdot", 4); m.f_impl_expr = m.xdot - G @ u
    ocp = AcadosOcp(); ocp.model = m
    ocp.dims.N = N   # this acados version; newer ones: solver_options.N_horizon
    ocp.solver_options.tf = N * Ts
    ocp.cost.cost_type = "LINEAR_LS"; ocp.cost.cost_type_e = "LINEAR_LS"
    # acados: stage cost 1/2 |y - yref|_W^2 scaled by the step Ts, terminal unscaled, so
    # W = 2 diag(Q, R), W_e = 2 P with P = N Ts Q_f reproduce validate/nmpc.py's objective
    ocp.cost.W = 2 * np.block([[Q, np.zeros((4, 3))], [np.zeros((3, 4)), R]])
    ocp.cost.W_e = 2 * N * Ts * scale * np.diag(d["Q_f"])
    ocp.cost.Vx = np.vstack([np.eye(4), np.zeros((3, 4))]); ocp.cost.Vu = np.vstack([np.zeros((4, 3)), np.eye(3)])
    ocp.cost.Vx_e = np.eye(4)
    ocp.cost.yref = np.zeros(7); ocp.cost.yref_e = np.zeros(4)
    ocp.constraints.x0 = np.array(d["x0"])
    ocp.solver_options.qp_solver = "PARTIAL_CONDENSING_HPIPM"
    ocp.solver_options.hessian_approx = "GAUSS_NEWTON"
    ocp.solver_options.integrator_type = "ERK"
    ocp.solver_options.sim_method_num_stages = 4
    ocp.solver_options.sim_method_num_steps = 1
    ocp.solver_options.nlp_solver_type = "SQP_RTI"
    ocp.code_export_directory = d["dir"] + "/c_generated_code_q%d" % int(scale)
    return AcadosOcpSolver(ocp, json_file=d["dir"] + "/acados_ocp_q%d.json" % int(scale), verbose=False)
def guess(solver):
    for j in range(N + 1):
        solver.set(j, "x", R_[j])
    for j in range(N):
        solver.set(j, "u", U_[j])
out = {}
for scale in d["scales"]:
    solver = build(scale)
    for case in d["cases"]:
        guess(solver)
        xq = R_[0].copy(); xs, us, dts, fails, tot = [], [], [], 0, []
        for k in range(d["n"]):
            if case == "perturbed" and k == d["kick_k"]:
                xq = flow(xq, (math.radians(20) / Ts, 0.0, 0.0), Ts)
            t0 = time.perf_counter()
            for j in range(N):
                solver.set(j, "yref", np.concatenate([R_[k + j], U_[k + j]]))
            solver.set(N, "yref", R_[k + N])
            solver.set(0, "lbx", xq); solver.set(0, "ubx", xq)
            status = solver.solve()
            uk = solver.get(0, "u")
            dts.append(time.perf_counter() - t0)
            tot.append(float(np.asarray(solver.get_stats("time_tot")).ravel()[0]))
            if status not in (0, 2):
                fails += 1
            xs.append(xq.tolist()); us.append(np.asarray(uk).tolist())
            xq = flow(xq, np.asarray(uk), Ts)
        out["%g/%s" % (scale, case)] = {"xs": xs, "us": us, "dts": dts, "failures": fails, "time_tot": tot}
json.dump(out, open(d["dir"] + "/result.json", "w"))
'''


def run_acados(acados_dir, out, Ts, N, n, spec_model, scales=Q_SCALES, cases=("nominal", "perturbed")):
    """Run ACADOS_RUNNER in a child of this interpreter with acados_template (and the
    compiled acados libraries, DIR/install) from `acados_dir` on its path; this venv's
    casadi generates the model functions."""
    acados_dir = Path(acados_dir).resolve()
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(acados_dir), str(Path(__file__).resolve().parent),
                                         env.get("PYTHONPATH", "")])
    env["ACADOS_SOURCE_DIR"] = str(acados_dir / "install")
    env["ACADOS_PYTHON_INTERFACE_PATH"] = str(acados_dir / "acados_template")
    env["LD_LIBRARY_PATH"] = str(acados_dir / "install" / "lib") + os.pathsep + env.get("LD_LIBRARY_PATH", "")
    d = (out / "acados").resolve()
    d.mkdir(parents=True, exist_ok=True)
    times = np.arange(n + N + 1) * Ts
    cfg = {"Ts": Ts, "N": N, "n": n, "kick_k": int(round(KICK_T / Ts)), "dir": str(d.resolve()),
           "Q": np.diag(np.array(spec_model.Q.tolist(), float)).tolist(),
           "Q_f": np.diag(np.array(spec_model.Q_f.tolist(), float)).tolist(), "scales": list(scales), "cases": list(cases),
           "R": np.diag(np.array(spec_model.R.tolist(), float)).tolist(),
           "x0": q_ref(0.0).tolist(),
           "refs": [q_ref(t).tolist() for t in times], "urefs": [body_rate_ref(t).tolist() for t in times]}
    (d / "config.json").write_text(json.dumps(cfg))
    (d / "runner.py").write_text(ACADOS_RUNNER)
    r = subprocess.run([sys.executable, str(d / "runner.py"), str(d / "config.json")], cwd=d, env=env,
                       capture_output=True, text=True, timeout=600)
    if r.returncode != 0:
        raise StudyFailure(f"acados runner failed:\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}")
    return json.loads((d / "result.json").read_text())


# ---------------------------------------------------------------------------------------

def write_newton_spec(path, intervals=NEWTON_INTERVALS, order=NEWTON_ORDER, jacobian_order=NEWTON_JACOBIAN_ORDER):
    """The shipped spec with algorithm newton on the problem acados RTI (N = 20, Q x 1e4)
    solves, in this method's cost 1/2 int (e'Qe + d'Rd) + 1/2 e(T)'Q_f e(T): acados'
    objective sum_k Ts (e'Q'e + d'Rd) + e_N' (N Ts Q_f') e_N is twice that with
    Q = Q' = 1e4 Q and Q_f = N Ts 1e4 Q_f (a weight terminal, as its W_e)."""
    doc = yaml.safe_load(SPEC.read_text())
    doc["name"] = NAME
    doc["cost"]["Q"] = [NEWTON_Q_SCALE * v for v in doc["cost"]["Q"]]
    doc["cost"]["Q_f"] = [NEWTON_HORIZON * NEWTON_Q_SCALE * v for v in doc["cost"]["Q_f"]]
    doc["controller"].update(algorithm="newton", horizon=NEWTON_HORIZON, terminal="weight",
                             intervals=intervals, series_form="unrolled")
    if order:
        doc["series"]["order"] = order
    if jacobian_order:
        doc["controller"]["jacobian_order"] = jacobian_order
    Path(path).write_text("# generated by examples/quadrotor_study.py: the shipped spec with "
                          "algorithm: newton\n" + yaml.safe_dump(doc, sort_keys=False))
    return Path(path)


def fmt_table(label, m):
    lines = [f"{label}", f"  {'angle':<6} {'min rad':>8} {'min deg':>8} {'max rad':>8} {'max deg':>8} "
             f"{'MAE rad':>8} {'MAE deg':>8}"]
    for k, r in m["table"].items():
        lines.append(f"  {k:<6} {r['min_rad']:8.2f} {math.degrees(r['min_rad']):8.2f} {r['max_rad']:8.2f} "
                     f"{math.degrees(r['max_rad']):8.2f} {r['mae_rad']:8.3f} {math.degrees(r['mae_rad']):8.2f}")
    return "\n".join(lines)


def md_row(label, m, extra=""):
    t = m["table"]
    cells = []
    for a in ("roll", "pitch", "yaw"):
        cells.append(f"{math.degrees(t[a]['min_rad']):.1f} / {math.degrees(t[a]['max_rad']):.1f} / "
                     f"**{math.degrees(t[a]['mae_rad']):.2f}**")
    rms = ", ".join(f"{v:.2f}" for v in m["rms_input"])
    return (f"| {label} | " + " | ".join(cells)
            + f" | {rms} | {m['mean_call_us']:.1f} ({m['median_call_us']:.1f}) |{extra}")


def main(argv=None) -> int:
    global K_R
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out_dir")
    ap.add_argument("--inner-loop", action="store_true", help="also run ours and P with the rate loop")
    ap.add_argument("--img-dir", default=None, help="also copy the PNGs here")
    ap.add_argument("--acados-dir", default=None,
                    help="a directory holding acados_template/ and the built acados in install/")
    ap.add_argument("--no-series", action="store_true")
    ap.add_argument("--no-newton", action="store_true")
    ap.add_argument("--newton-intervals", type=int, default=NEWTON_INTERVALS,
                    help=f"ours-newton's sub-intervals K (preview nodes; {NEWTON_INTERVALS})")
    ap.add_argument("--newton-order", type=int, default=NEWTON_ORDER, help=f"its series order M ({NEWTON_ORDER})")
    ap.add_argument("--newton-jacobian-order", type=int, default=NEWTON_JACOBIAN_ORDER,
                    help=f"its controller.jacobian_order ({NEWTON_JACOBIAN_ORDER}; 0: M, the exact Jacobian)")
    ap.add_argument("--k-r", type=float, default=K_R, help=f"inner rate-loop bandwidth, 1/s ({K_R:g})")
    args = ap.parse_args(argv)
    K_R = args.k_r
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()

    # -- compile --------------------------------------------------------------------------
    variants = {"ours": (SPEC, out / "gen")}
    if not args.no_series:
        doc = yaml.safe_load(SPEC.read_text())
        doc["controller"]["algorithm"] = "series"
        series_spec = out / "quadrotor_attitude_series.yaml"
        series_spec.write_text("# generated by examples/quadrotor_study.py: the shipped spec with "
                               "algorithm: series\n" + yaml.safe_dump(doc, sort_keys=False))
        variants["ours-series"] = (series_spec, out / "gen_series")
    if not args.no_newton:
        newton_spec = write_newton_spec(out / "quadrotor_attitude_newton.yaml", args.newton_intervals,
                                        args.newton_order, args.newton_jacobian_order)
        variants["ours-newton"] = (newton_spec, out / "gen_newton")
    gen = {}
    for label, (spec, d) in variants.items():
        compile_spec(spec, d)
        py = load_python(d / "python" / f"{NAME}.py")
        lib = cbuild.build_shared(d / "c", NAME, workdir=(d / "build").resolve())
        gen[label] = (py, cbuild.CModule(lib, d / "c", NAME))
    py0 = gen["ours"][0]
    Ts = float(py0.SAMPLE_TIME)
    n_steps = int(round(T_FINAL / Ts))
    model = load_spec(SPEC)
    system = System.from_model(model)

    controllers = {}
    newton = {label: ((float(py.HORIZON), int(py.INTERVALS)) if py.ALGORITHM == "newton" else None)
              for label, (py, _) in gen.items()}
    for label, (py, cm) in gen.items():
        controllers[label] = generated_c(cm, newton[label])
    controllers[f"P (K={K_P:g})"] = p_loop(K_P)
    controllers[f"P+ff (K={K_P:g})"] = p_loop(K_P, feedforward_rate=True)
    nmpc_holders = {}
    for scale in Q_SCALES:
        sys_s = system if scale == 1.0 else System(system.x, system.F, system.G, scale * system.Q,
                                                     system.R, scale * system.Q_f)
        label = f"NMPC (N={NMPC_STEPS}{'' if scale == 1.0 else f', Q x {scale:g}'})"
        controllers[label], nmpc_holders[label] = nmpc_controller(sys_s, Ts, NMPC_STEPS, n_steps)

    results, runs, failures = {}, {}, []
    cases = [("nominal", False, False), ("perturbed", True, False)]
    if args.inner_loop:
        cases += [("inner", False, True), ("inner-perturbed", True, True)]
    for label, make in controllers.items():
        for case, perturb, inner in cases:
            if inner and not (label.startswith("ours") or label.startswith("P")):
                continue
            try:
                xs, refs, us, dts = simulate(make(), Ts, perturb=perturb, inner=inner)
            except Exception as e:  # noqa: BLE001 - any failure voids the study, reported below
                failures.append(f"{label} [{case}]: {type(e).__name__}: {e}")
                continue
            m = metrics(xs, refs, us, dts)
            if hasattr(make, "not_converged"):
                m["not_converged"] = len(make.not_converged)
                m["first_not_converged_s"] = make.not_converged[0] if make.not_converged else None
            base = {"perturbed": "nominal", "inner-perturbed": "inner"}.get(case)
            if base and (label, base) in runs:
                m["roll_recovery_s"] = recovery(xs, runs[(label, base)][0], Ts)
            if label.startswith("NMPC"):
                st = nmpc_holders[label]["mpc"].stats
                m["ipopt_mean_us"] = st.mean_time * 1e6
                m["solver_failures"] = st.failures
                if st.failures:
                    failures.append(f"{label} [{case}]: {st.failures} unsuccessful IPOPT solves")
            results.setdefault(label, {})[case] = m
            runs[(label, case)] = (xs, refs, us)
        print(f"  ran {label} ({time.perf_counter() - t_start:.1f} s)", flush=True)

    # -- generated C vs Python: replay the C closed loop's measurements ---------------------
    gaps = {}
    for label, (py, cm) in gen.items():
        for case in [c for c, _, _ in cases]:
            if (label, case) not in runs:
                continue
            xs, refs, us_c = runs[(label, case)]
            ctl = py.Controller()

            def py_step(k, x, nw=newton[label]):
                if not nw:
                    return ctl.step(x, q_ref(k * Ts))
                nodes, ctl.u_ref = preview(k * Ts, *nw)
                return ctl.step_preview(x, nodes)
            t0 = time.perf_counter()
            us_py = np.array([py_step(k, x) for k, x in enumerate(xs)])
            if case == "nominal":
                results[label][case]["python_mean_call_us"] = (time.perf_counter() - t0) / len(xs) * 1e6
            # relative to the largest input (newton's kick response peaks at ~100 rad/s)
            gaps[f"{label} [{case}]"] = float(np.max(np.abs(us_py - us_c)) / max(1.0, np.max(np.abs(us_c))))
    # newton's step chooses between the plain and the damped Newton step by comparing two
    # lengths and two residuals: at a near-tie (the kick) C and Python may take different
    # branches at one sample; the runs then agree again (measured 2.6e-6 relative)
    bad = {k: v for k, v in gaps.items() if k.startswith("ours")
           and not v <= (TOL_C_PY_NEWTON if k.startswith("ours-newton") else TOL_C_PY)}
    if bad:
        failures.append(f"generated C and Python disagree by more than {TOL_C_PY:g}: {bad}")

    # -- acados --------------------------------------------------------------------------
    acados_note = "not run (no --acados-dir)"
    if args.acados_dir:
        try:
            t0 = time.perf_counter()
            res = run_acados(args.acados_dir, out, Ts, NMPC_STEPS, n_steps, model)
            for key, r in res.items():
                scale, case = key.split("/")
                label = f"acados RTI (N={NMPC_STEPS}{'' if float(scale) == 1.0 else f', Q x {scale}'})"
                xs, us, dts = np.array(r["xs"]), np.array(r["us"]), np.array(r["dts"])
                refs = np.array([q_ref(k * Ts) for k in range(n_steps)])
                if not (np.all(np.isfinite(xs)) and np.all(np.isfinite(us))):
                    raise StudyFailure(f"acados [{case}]: non-finite trajectory")
                m = metrics(xs, refs, us, dts)
            if hasattr(make, "not_converged"):
                m["not_converged"] = len(make.not_converged)
                m["first_not_converged_s"] = make.not_converged[0] if make.not_converged else None
                m["solver_failures"] = r["failures"]
                m["acados_time_tot_us"] = float(np.mean(r["time_tot"]) * 1e6)
                if r["failures"]:
                    failures.append(f"{label} [{case}]: {r['failures']} solves with a bad status")
                if case == "perturbed":
                    m["roll_recovery_s"] = recovery(xs, np.array(res[f"{scale}/nominal"]["xs"]), Ts)
                results.setdefault(label, {})[case] = m
                runs[(label, case)] = (xs, refs, us)
            for case in ("nominal", "perturbed"):
                a, b = runs.get((f"acados RTI (N={NMPC_STEPS})", case)), runs.get((f"NMPC (N={NMPC_STEPS})", case))
                if a is not None and b is not None:
                    gaps[f"acados vs IPOPT NMPC, state [{case}]"] = float(np.max(np.abs(a[0] - b[0])))
            acados_note = f"ran in {time.perf_counter() - t0:.1f} s (incl. code generation and build)"
        except Exception as e:  # noqa: BLE001
            failures.append(f"acados: {type(e).__name__}: {e}")
            acados_note = "failed"

    # -- report ----------------------------------------------------------------------------
    print(f"\n{NAME}: Ts = {Ts * 1e3:g} ms, {n_steps} steps, mu = {py0.STEP_SIZE:g}, K_P = {K_P:g} 1/s, "
          f"k_r = {K_R:g} 1/s, NMPC horizon {NMPC_STEPS} steps; acados: {acados_note}")
    for case, _, _ in cases:
        print(f"\n=== {case} ===")
        print("| controller | roll min / max / MAE (deg) | pitch min / max / MAE (deg) | "
              "yaw min / max / MAE (deg) | RMS p, q, r (rad/s) | us/call mean (median) |"
              + (" roll back within 2 deg of its unperturbed run after (s) |" if "perturbed" in case else ""))
        print("|---|---|---|---|---|---|" + ("---|" if "perturbed" in case else ""))
        for label, per in results.items():
            if case in per:
                m = per[case]
                extra = ""
                if "roll_recovery_s" in m:
                    rr = m["roll_recovery_s"]
                    extra = (f" {rr:.3f} |" if rr is not None else " never |")
                print(md_row(label, m, extra))
    print("\nTable I analogue (nominal, ideal rates):")
    for label, per in results.items():
        if "nominal" in per:
            print(fmt_table(label, per["nominal"]))
    for label, per in results.items():
        nm = per.get("nominal", {})
        if "python_mean_call_us" in nm:
            print(f"{label}: generated Python step {nm['python_mean_call_us']:.1f} us/call, "
                  f"C via ctypes {nm['mean_call_us']:.1f} us/call")
        if "ipopt_mean_us" in nm:
            print(f"{label}: IPOPT solve alone {nm['ipopt_mean_us']:.0f} us/call")
        if "acados_time_tot_us" in nm:
            print(f"{label}: acados time_tot {nm['acados_time_tot_us']:.0f} us/call")
    print(f"generated C vs Python max |du| (and acados vs IPOPT max |dx|): " + ", ".join(f"{k} {v:.1e}" for k, v in gaps.items()))

    (out / "study.json").write_text(json.dumps(
        {"Ts": Ts, "K_P": K_P, "k_r": K_R, "nmpc_horizon": NMPC_STEPS, "results": results,
         "c_python_gap": gaps, "acados": acados_note, "failures": failures},
        indent=2, sort_keys=True, default=float) + "\n")
    plot(out, runs, Ts, cases, args.img_dir)
    print(f"\ntotal {time.perf_counter() - t_start:.1f} s; wrote {out / 'study.json'}")
    if failures:
        print("FAILURES:\n  " + "\n  ".join(failures), file=sys.stderr)
        return 1
    return 0


def plot(out, runs, Ts, cases, img_dir):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    labels = list(dict.fromkeys(l for l, _ in runs))

    def style(l):
        """Pairs that should coincide share a colour, the second one dashed (on top)."""
        col = ("tab:blue" if l.startswith("ours") else "tab:red" if l.startswith("P+ff") else
               "tab:green" if l.startswith("P") else "tab:brown" if "Q x" in l else "tab:purple")
        dashed = l.startswith("ours-series") or l.startswith("acados")
        return {"color": col, "ls": "--" if dashed else "-", "lw": 1.0 if dashed else 1.6}
    written = []

    def save(fig, name):
        fig.tight_layout()
        p = out / f"quadrotor_study_{name}.png"
        fig.savefig(p, dpi=80)
        plt.close(fig)
        written.append(p)

    def euler(xs):
        return np.degrees(np.array([quaternion_to_euler(q) for q in xs]))

    def overlay(case, title, name, kind):
        sel = [l for l in labels if (l, case) in runs]
        if not sel:
            return
        base = {"perturbed": "nominal", "inner-perturbed": "inner"}.get(case)
        nplots = {"quat": 4, "euler": 3, "input": 3}[kind] + (1 if base else 0)
        fig, axes = plt.subplots(nplots, 1, figsize=(9, 1.9 * nplots + 0.6), sharex=not base)
        _, refs, _ = runs[(sel[0], case)]
        t = np.arange(len(refs)) * Ts
        ref_e = euler(refs)
        for l in sel:
            xs, _, us = runs[(l, case)]
            y = {"quat": xs, "euler": euler(xs), "input": us}[kind]
            for i, ax in enumerate(axes[:y.shape[1]]):
                ax.plot(t, y[:, i], label=l, **style(l))
        if base:
            for l in sel:
                if (l, base) in runs:
                    d = euler(runs[(l, case)][0])[:, 0] - euler(runs[(l, base)][0])[:, 0]
                    axes[-1].plot(t, d, label=l, **style(l))
            axes[-1].set_ylabel("roll: kicked -\nunkicked (deg)")
            axes[-1].set_xlim(1.4, 2.4)
        for i, ax in enumerate(axes[:nplots - (1 if base else 0)]):
            if kind == "quat":
                ax.plot(t, refs[:, i], "k:", lw=1.2, label="reference")
                ax.set_ylabel(f"q{i}")
            elif kind == "euler":
                ax.plot(t, ref_e[:, i], "k:", lw=1.2, label="reference")
                ax.set_ylabel(("roll", "pitch", "yaw")[i] + " (deg)")
            else:
                ax.set_ylabel(("p", "q", "r")[i] + " (rad/s)")
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=7, ncol=4, loc="upper right")
        axes[0].set_title(title)
        for ax in axes[-1:]:
            ax.grid(alpha=0.3)
        for ax in (axes if base else axes[-1:]):  # without a shared x axis, label every one
            ax.set_xlabel("t [s]")
        save(fig, name)

    overlay("nominal", "quaternion vs reference (cf. paper fig. 2)", "fig2_quaternion", "quat")
    overlay("nominal", "Euler angles (cf. paper fig. 3)", "fig3_euler", "euler")
    overlay("nominal", "inputs: commanded body rates (cf. paper fig. 4)", "fig4_inputs", "input")
    overlay("perturbed", "20 deg roll kick at t = 1.5 s (cf. paper fig. 5)", "fig5_perturbation", "euler")
    if any(c == "inner" for c, _, _ in cases):
        overlay("inner", f"with the inner rate loop (k_r = {K_R:g} 1/s)", "inner_euler", "euler")
        overlay("inner-perturbed", f"inner rate loop, 20 deg roll kick at 1.5 s", "inner_perturbation", "euler")
    if img_dir:
        Path(img_dir).mkdir(parents=True, exist_ok=True)
        for p in written:
            shutil.copy(p, Path(img_dir) / p.name)


if __name__ == "__main__":
    sys.exit(main())
