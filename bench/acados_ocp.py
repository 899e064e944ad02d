"""The acados side of the bench's side-by-side runs: a spec's tracking OCP as SQP-RTI.

Imported only inside the child interpreters of bench/compare_peers.py and
bench/hexacopter_helix.py, which have acados on their path (compare_peers.acados_env); the
product never imports acados. The OCP: N shooting intervals over T, ERK4 one step per
interval, Gauss-Newton, PARTIAL_CONDENSING_HPIPM, LINEAR_LS cost W = diag(Q, R) about
(yref, u_ref) and W_e = terminal_scale Q_f (acados: sum_k dt 1/2 |y - yref|_W^2 +
1/2 |x_N - yref_e|_We^2 ~ ours 1/2 int (e'Qe + d'Rd) + 1/2 e(T)'Q_f e(T)), the box on u
where given, started at x0 with u = u_ref on every stage.
"""

import casadi as ca
import numpy as np
from acados_template import AcadosModel, AcadosOcp, AcadosOcpSolver

from gdnmpc_gen.spec import load_spec
from gdnmpc_gen.validate.reference import System


def rti_solver(spec: str, name: str, N: int, T: float, out_dir: str, x0, x_ref, u_ref,
               terminal_scale: float = 1.0, u_min=None, u_max=None):
    """(AcadosOcpSolver, reference.System) of the spec's exact model."""
    model = load_spec(spec).at()
    s = System.from_model(model)
    n, m = s.n, s.m
    u = ca.SX.sym("u", m)
    f = s.F + s.G @ u
    am = AcadosModel()
    am.name, am.x, am.u = name, s.x, u
    am.f_expl_expr, am.xdot = f, ca.SX.sym("xdot", n)
    am.f_impl_expr = am.xdot - f
    ocp = AcadosOcp()
    ocp.model = am
    ocp.dims.N = N   # this acados version; newer ones: solver_options.N_horizon
    ocp.solver_options.tf = T
    ocp.cost.cost_type = ocp.cost.cost_type_e = "LINEAR_LS"
    ocp.cost.W = np.block([[s.Q, np.zeros((n, m))], [np.zeros((m, n)), s.R]])
    ocp.cost.W_e = terminal_scale * s.Q_f
    ocp.cost.Vx = np.vstack([np.eye(n), np.zeros((m, n))])
    ocp.cost.Vu = np.vstack([np.zeros((n, m)), np.eye(m)])
    ocp.cost.Vx_e = np.eye(n)
    x0, x_ref, u_ref = (np.asarray(v, dtype=float) for v in (x0, x_ref, u_ref))
    ocp.cost.yref, ocp.cost.yref_e = np.concatenate([x_ref, u_ref]), x_ref
    ocp.constraints.x0 = x0
    if u_min is not None:
        ocp.constraints.idxbu = np.arange(m)
        ocp.constraints.lbu, ocp.constraints.ubu = np.asarray(u_min, float), np.asarray(u_max, float)
    so = ocp.solver_options
    so.qp_solver, so.hessian_approx, so.integrator_type = "PARTIAL_CONDENSING_HPIPM", "GAUSS_NEWTON", "ERK"
    so.sim_method_num_stages, so.sim_method_num_steps, so.nlp_solver_type = 4, 1, "SQP_RTI"
    ocp.code_export_directory = out_dir + "/c_generated_code"
    solver = AcadosOcpSolver(ocp, json_file=out_dir + "/acados_ocp.json", verbose=False)
    for j in range(N + 1):
        solver.set(j, "x", x0)
    for j in range(N):
        solver.set(j, "u", u_ref)
    return solver, s


def rti_step(solver, plant, x):
    """One closed-loop sample: x fixed as stage 0, one SQP-RTI solve, its first input held
    over Ts on the plant: (status, u, time_tot in s, the next state)."""
    from gdnmpc_gen.validate.reference import quiet_stderr
    solver.set(0, "lbx", x)
    solver.set(0, "ubx", x)
    status = int(solver.solve())
    u = np.asarray(solver.get(0, "u"), float)
    tot = float(np.asarray(solver.get_stats("time_tot")).ravel()[0])
    with quiet_stderr():
        return status, u, tot, plant(x, u)
