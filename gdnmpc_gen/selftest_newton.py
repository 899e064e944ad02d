"""The self-test stage's Newton cases (algorithm newton): golden controller steps that are
well posed, and the tolerance factor each one is compared to.

A step is compared only where C and the interpreter must agree to rounding: its first
Newton iteration, predicted on interp (newton_probe), is a Newton step far from every
threshold of algorithms.iterate_procedure, the cold start ends at its solution, and the
factor is cond(J) sqrt(K (M+1)) (conditioning.rounding_factor). J is the newton_jacobian_at
procedure's, or (multiple shooting) the stacked matrix of node_blocks_procedure's blocks;
the steps are the newton_normal subroutine's and interp's Gaussian elimination; cond(J) is
conditioning.py's order-defined Jacobi SVD: nothing here is numpy linear algebra."""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np

from . import algorithms, interp, ir
from .conditioning import chain_factor, cond2, cond_factor, norm, rounding_factor, singular_values
from .selftest import SELFTEST_TOL, GoldenError, SelfTestNote, _short, single, theta0


def newton_jacobian_at(program: ir.Program, x0, r, lam0, u_ref, theta=None) -> tuple[np.ndarray, np.ndarray]:
    """(J, res): the Newton Jacobian d res / d lam0 (NX, NX) and the terminal residual at
    (x0, r, lam0, u_ref): the newton_jacobian_at procedure (the shooting map's own ops, with
    the box's switches where there is one) on interp (theta: the runtime-parameter
    coefficients, the spec's by default)."""
    n = program.nx
    proc = algorithms.bind_theta(program, algorithms.newton_jacobian_procedure(program))
    extra = interp.theta_args(program, proc, theta0(program) if theta is None else theta) \
        if program.parameters else {}
    code, out = interp.run_procedure(program, proc, x0=np.asarray(x0, float), lam0=np.asarray(lam0, float),
                                     r=np.asarray(r, float), uref=np.asarray(u_ref, float), **extra)
    if code != 0:   # a non-finite input: a singular map
        return np.full((n, n), np.inf), np.full(n, np.inf)
    return out["jac"].reshape(n, n), out["res"]


def newton_jacobian_cond(program: ir.Program, x0, r, lam0, u_ref, theta=None) -> float:
    """cond(J) of the Newton Jacobian d res / d lam0 at (x0, r, lam0, u_ref) by interp (theta:
    the runtime-parameter coefficients, the spec's by default); 1e300 when singular."""
    return cond2(newton_jacobian_at(program, x0, r, lam0, u_ref, theta)[0])


def newton_residual2(program: ir.Program, x0, r, lam0, u_ref, theta=None) -> float:
    """|res|^2 of the shooting map at lam0 (interp's newton_solve with no iteration)."""
    name = "newton_solve_theta" if program.parameters else "newton_solve"
    extra = interp.theta_args(program, name, theta0(program) if theta is None else theta) \
        if program.parameters else {}
    code, out = interp.run_procedure(program, name, x0=x0, x_ref=r, u_ref=u_ref, lam_start=lam0,
                                     iterations=0, **extra)
    return float(out["residual"]) if code == 0 else float("inf")


def _steps(program: ir.Program, J: np.ndarray, res: np.ndarray):
    """(plain, damped, length, path) of a Newton iteration at (J, res), as
    algorithms.iterate_procedure computes them (the newton_normal subroutine, interp's Gaussian
    elimination of ir.Solve): the plain step J dlam = -res, the damped (J'J + eps I) dlam =
    -J'res, length = |plain| / |damped|, and the path the iteration takes far from its
    threshold (plain where length <= GOLDEN_LENGTH, damped where the plain step is refused
    by far, length >= GOLDEN_REFUSED; else None: the branch is near its threshold)."""
    n = program.nx
    with np.errstate(all="ignore"):
        _, normal = interp.run_procedure(program, "newton_normal", None, jac=J.reshape(-1), res=res,
                                         A=np.zeros(n * n), g=np.zeros(n))
        damped, st = interp._solve(normal["A"], normal["g"])
        if st:
            damped = np.full(n, np.inf)
        plain, st = interp._solve(J.reshape(-1), -np.asarray(res, float))
        if st:
            plain = np.full(n, np.inf)
        length = norm(plain) / max(norm(damped), 1e-300)
    if not math.isfinite(length):
        length = float("inf")
    path = "plain" if length <= GOLDEN_LENGTH else ("damped" if length >= GOLDEN_REFUSED else None)
    return plain, damped, length, path


def _damping_floor(program: ir.Program, sv: np.ndarray) -> float:
    """The smallest singular value the damped step still solves: sigma^2 >= eps tr(J'J) / n."""
    total = 0.0
    for s in sv.tolist():
        total += s * s
    return math.sqrt(program.setting("newton_damping") * total / program.nx)


def effective_cond(program: ir.Program, J: np.ndarray, path: str | None) -> float:
    """The amplification of rounding by the step the iteration takes: cond(J) for the plain
    step; for the damped step (a rank-deficient J, as the unit quaternion's, whose null
    direction moves nothing) sigma_max over the smallest singular value the damping leaves
    solved (sigma^2 above eps tr(J'J)/n; the directions below it are not moved at all)."""
    if path != "damped":
        return cond2(J)
    if not np.all(np.isfinite(J)):
        return 1e300
    sv = singular_values(J)[0]
    if sv[0] == 0.0:
        return 1e300
    kept = sv[sv >= _damping_floor(program, sv)]
    return float(sv[0] / kept[-1])


def newton_probe(program: ir.Program, x0, r, lam0, u_ref) -> dict:
    """The first Newton iteration a golden step takes from lam0, predicted on interp: the
    `path` it takes (see _steps), its effective cond(J), |res|^2 at lam0, `contraction`
    |res(lam0 + dlam)| / |res(lam0)| of that step (the iteration accepts the plain step at
    < 1/2, the damped one's full step at < 1), `length` |plain| / |damped| (the plain step is
    refused beyond 10) and `correction` |dlam| / |lam| (how far lam0 is from the solution)."""
    lam0 = np.asarray(lam0, float)
    J, res = newton_jacobian_at(program, x0, r, lam0, u_ref)
    r2 = interp.dot(res, res)
    plain, damped, length, path = _steps(program, J, res)
    step = damped if path == "damped" else plain
    cond = effective_cond(program, J, path)
    if not np.all(np.isfinite(step)):
        return dict(cond=cond, r2=r2, contraction=float("inf"), length=length, correction=float("inf"), path=path)
    correction = norm(step) / max(norm(lam0), norm(lam0 + step), 1e-300)
    r2t = newton_residual2(program, x0, r, lam0 + step, u_ref)
    # the damped path's J is rank-deficient: the part of res outside range(J) is out of
    # reach of any step (a least-squares floor); the contraction is that of the rest
    floor2 = 0.0
    if path == "damped":
        sv, U = singular_values(J)
        cut = _damping_floor(program, sv)
        reached = 0.0
        for j in range(program.nx):
            if sv[j] >= cut:
                reached += interp.dot(U[:, j], res) ** 2
        floor2 = max(0.0, r2 - reached)
    if r2 - floor2 > 0.0 and np.isfinite(r2t):
        contraction = math.sqrt(max(r2t - floor2, 0.0) / (r2 - floor2))
    else:
        contraction = 0.0 if np.isfinite(r2t) else float("inf")
    return dict(cond=cond, r2=r2, contraction=contraction, length=length, correction=correction, path=path)


def newton_conditioning(program: ir.Program, x0, r, lam0, u_ref, theta=None, nodes=None) -> float:
    """Condition number of the Newton Jacobian at a solution (interp). Multiple shooting: the
    stacked system's at the controller's `nodes` (node_x, node_lam)."""
    if program.setting("shooting") == "multiple":
        return cond2(_stacked_jacobian(program, r, u_ref, *nodes, theta=theta))
    return newton_jacobian_cond(program, x0, r, lam0, u_ref, theta)


def node_blocks_procedure(program: ir.Program) -> ir.Procedure:
    """The segment Jacobians of multiple shooting at given nodes, by the segment ops
    ms_sweep shoots with (algorithms.segment, 2 NX seeds): rows k of SXA, SLA (SXB, SLB)
    are d (x, lam) at the end of node k's segment by x_k (lam_k), direction-major; ja, jb
    the terminal residual's by x, lam at the last node's start (the newton_jacobian kernel)."""
    from .ir import Arg, Call, Const, Copy, GetRow, Loop, Procedure, PutRow, Return, Setting, Var
    n, N = program.nx, program.setting("nodes")
    n2, blocks = n * n, ("SXA", "SLA", "SXB", "SLB")
    body = (
        *algorithms.box_start(program),
        Call("newton_start", ("zero", "eye")),
        Loop("nd", Const(float(N)), (
            GetRow("xs", "node_x", "nd"), GetRow("ls", "node_lam", "nd"),
            Copy("sxa", "eye"), Copy("sla", "zero"), Copy("sxb", "zero"), Copy("slb", "eye"),
            Loop("seg", Setting("segment_intervals"), algorithms.sub_interval(program, "r", "uref", True,
                                                                              h=Setting("sub_interval"))),
            *(PutRow(B, b, "nd") for B, b in zip(blocks, ("sxa", "sla", "sxb", "slb"))))),
        Call("newton_jacobian", ("sxa", "sla", "ja")), Call("newton_jacobian", ("sxb", "slb", "jb")),
        Return(0))
    # the sub-interval's ops are ms_sweep's: its declarations, as many as the body mentions
    locals_ = algorithms.common._only_used(algorithms.ms_locals(program), body)
    args = (Arg(Var("node_x", (N, "NX"))), Arg(Var("node_lam", (N, "NX"))), Arg(Var("r", ("NX",))),
            Arg(Var("uref", ("NU",))), *(Arg(Var(B, (N, n2)), "out") for B in blocks),
            Arg(Var("ja", (n2,)), "out"), Arg(Var("jb", (n2,)), "out"))
    return Procedure("node_blocks", "The segment Jacobians at the nodes.", args, locals_, body)


def _stacked_jacobian(program: ir.Program, r, u_ref, node_x, node_lam, theta=None) -> np.ndarray:
    """Multiple shooting's stacked Newton matrix at the nodes (node_x, node_lam), (N, NX)
    each (a controller's, the solution shifted by Ts; a forward integration over the whole
    horizon would overflow where the flow is unstable), laid out from the blocks of
    node_blocks_procedure: unknowns lam_0, z_1..z_{N-1}; rows the continuity defects
    (Phi_k, -I), then the terminal residual's (ja, jb)."""
    n, N = program.nx, program.setting("nodes")
    proc = algorithms.bind_theta(program, node_blocks_procedure(program))
    extra = interp.theta_args(program, proc, theta0(program) if theta is None else theta) \
        if program.parameters else {}
    code, out = interp.run_procedure(program, proc, node_x=node_x, node_lam=node_lam, r=r, uref=u_ref, **extra)
    size = n * (2 * N - 1)
    J = np.zeros((size, size))
    if code != 0:
        return np.full((size, size), np.inf)
    col = lambda k: slice(0, n) if k == 0 else slice(n + 2 * n * (k - 1), n + 2 * n * k)  # noqa: E731
    tang = {B: out[B].reshape(N, n, n) for B in ("SXA", "SLA", "SXB", "SLB")}
    for k in range(N):
        # Phi[i, p] = d z_i / d seed p; the tangents are direction-major (sx[j n + i] = d x_i / d seed j)
        Phi = np.block([[tang["SXA"][k].T, tang["SXB"][k].T], [tang["SLA"][k].T, tang["SLB"][k].T]])
        if k < N - 1:
            J[2 * n * k:2 * n * (k + 1), col(k)] = Phi[:, n:] if k == 0 else Phi
            J[2 * n * k:2 * n * (k + 1), col(k + 1)] = -np.eye(2 * n)
        else:
            E = np.hstack([out["ja"].reshape(n, n), out["jb"].reshape(n, n)])
            J[size - n:, col(k)] = E[:, n:] if k == 0 else E
    return J


#: A golden Newton step is compared only where its iterations are Newton's own, far from
#: every threshold that could flip on rounding (algorithms.iterate_procedure): the plain step
#: is taken when it at least halves |res| (contraction < 1/2) and is at most 10 times
#: longer than the damped step; the golden step asks contraction <= 0.1 (a rounding of r2t
#: by 25x to flip) and length <= 5 at every step's start, or (a rank-deficient J) a plain
#: step refused by far (length >= 20) and a damped full step contracting by <= 0.1.
GOLDEN_CONTRACTION = 0.1
GOLDEN_LENGTH = 5.0
GOLDEN_REFUSED = 20.0

#: A golden step's status must be this far from controller.residual_tolerance (|res| at most
#: a tenth or at least ten times it) for the self-test to expect it.
GOLDEN_VERDICT = 10.0

#: The cold start (the first step, first_iterations Newton steps) must end within this
#: fraction of the double tolerance of the solution (its Newton correction |J^-1 res| /
#: |lam|): the compared lam is then the solution, not an iterate on its way there.
GOLDEN_CONVERGED = 1e-2

#: The largest rounding factor the self-test accepts: double's tolerance is then 1e-4
#: relative; beyond it the comparison would not tell a bug from rounding.
MAX_DOUBLE_FACTOR = 1e8

#: Float is checked on the controller where its tolerance (1e-5 x factor) stays <= 1e-2;
#: beyond, the single-precision self-test says so and compares only what does not solve.
MAX_FLOAT_FACTOR = 1e3

#: The golden steps' (measurement, reference) offsets from x-bar: the spec's sampled ones
#: first, then the same directions scaled down, with lam_init = 0, where the spec's are
#: beyond the Newton iteration's contraction region (a box active over most of the
#: horizon, a strongly nonlinear shooting map).
GOLDEN_SCALES = (1.0, 0.1, 0.01, 0.001)


def golden_newton_steps(program: ir.Program, xbar, lam0, pairs, where: list):
    """(lam_init, steps) of algorithm newton's golden controller steps, well posed: every
    step's first Newton iteration is predicted on interp (newton_probe) and must contract
    by <= GOLDEN_CONTRACTION with the plain step (no line search, no branch near its
    threshold), the cold start must end at its solution, and the tolerance factor is
    cond(J) sqrt(K (M+1)) at the step (conditioning.rounding_factor, the agreement check's).

    Why (measured on AutoGenU's pendubot, issue 16: `FAIL controller lam 0[0]: got -21.596
    want -21.559`, the same at -O0): the cause is not rounding amplified by a converged but
    ill-conditioned solve, nor a flipped threshold, but an unconverged iteration. The
    golden cold start (lam_init drawn in +-0.1, offsets 0.05) is outside Newton's
    contraction region: |res|^2 falls from 222 to 0.104 and stalls there (|res| = 0.32 after
    the 30 first iterations); from iteration 11 on the plain trial raises |res|^2 by 1e2..2e5,
    so every iteration is a damped step with a backtracking line search along a valley.
    One iteration of C from interp's iterate differs from interp's by 7e-13..1e-9 relative in
    iterations 0-4 (where their operation order differs) and not at all in most later ones;
    chained, C and interp stay 1e-9 apart up to iteration 11, then the valley amplifies it:
    1.6e-6 at iteration 12 (cond(J) 2.6e6 there), 8e-5 at 18, 6e-3 at 20, 1.7e-3 at 29, while
    the cond(J) factor allowed 1e-12 x 1e7. No tolerance follows from cond(J) there: the
    compared lam is an iterate, not a solution. GRAMPC's crane fails alike (intervals: 20:
    |res|^2 2049 -> 38 and stalls, C and interp 2e-9 apart after one iteration, 3.7e-5 after
    5, 0.31 after 13). From offsets 100 times smaller (lam_init = 0) the pendubot converges
    in a few plain Newton steps and C equals interp to the last bit.

    A spec for which no scale gives such steps is refused (SpecError naming the key).
    Multiple shooting: the spec's offsets only and no probe (a node system's candidate costs
    minutes on interp); a step beyond MAX_DOUBLE_FACTOR, or a cold start whose merit is above
    the convergence tolerance, is shipped but not compared, and the self-test says why
    (AutoGenU's hexacopter: cond 2.5e9, merit 2.7e5 after its cold start)."""
    nx, K, M = program.nx, program.setting("intervals"), program.series_order
    multiple = program.setting("shooting") == "multiple"
    tried = []
    for scale in GOLDEN_SCALES:
        lam_init = lam0 if scale == 1.0 else np.zeros(nx)
        try:
            steps, why = _newton_candidate(program, xbar, lam_init, scale, pairs, multiple, K, M, where)
        except FloatingPointError as exc:
            steps, why = None, f"overflow ({exc})"
        if steps is not None:
            return lam_init, steps
        tried.append(f"offsets x {scale:g}: {why}")
        if multiple:  # no probe for the node system: the spec's own offsets only
            break
    why = ("the self-test's controller steps are not well posed at any offset tried from "
           f"expansion.point (measurement and reference within 0.05 x scale of it, lam_init = 0 below "
           f"scale 1): {'; '.join(tried)}. A Newton solve whose first step does not contract (a box "
           "active from the start, a shooting map that is not linear even that close to x-bar) or "
           "whose cond(J) is that large differs between two implementations by more than rounding, "
           "so no golden vector can test it: single shooting amplifies a start error like exp(rho T); "
           "shorten controller.horizon (or use controller.shooting: multiple where the spec allows it, "
           "or more controller.intervals)")
    # shipped, as multiple shooting's: the steps run (their codes are checked, 0 or 1) but
    # their values are not compared, the self-test and compile say why and which key to change
    # (GRAMPC's crane and VTOL: their closed loops still run, and validate judges them)
    steps = _uncompared_steps(program, xbar, lam0, pairs, where, why)
    if steps is None:
        raise GoldenError(why, "controller.horizon")
    warnings.warn(f"{program.name}: controller.horizon: the C self-test does not compare the "
                  f"controller steps' values: {why}", SelfTestNote, stacklevel=2)
    return lam0, steps


def precision_verdict(steps: list) -> dict:
    """Whether the float build is expected to converge to controller.residual_tolerance, by
    the self-test's own float rule: the float solve differs from the exact one by about
    SELFTEST_TOL["float"] x cond(J) sqrt(K (M+1)) relative (the step's `factor`,
    conditioning.rounding_factor), and that must stay within the residual tolerance relative
    to the residual's scale, plan.RESIDUAL_TOLERANCE = 1e-2 = SELFTEST_TOL["float"] x
    MAX_FLOAT_FACTOR: so "float" exactly where every golden step is float_ok. A golden step
    not compared (a solve not converged in double, or not well posed) measured cond(J) at no
    solution: then the verdict is "unknown" rather than a guess."""
    tol = SELFTEST_TOL["float"]
    bound = tol * MAX_FLOAT_FACTOR
    compared = [st for st in steps if not st.get("skip")]
    if not compared or len(compared) < len(steps):
        return dict(precision="unknown", factor=None, why=(
            "the self-test's golden steps are not all compared (a solve not converged in double, or not "
            "well posed: test_<name>.c says why), so cond(J) at a solution is not known; tools/embedded.py "
            "runs the float closed loop and reports its status"))
    factor = max(float(st["factor"]) for st in compared)
    fits = all(st["float_ok"] for st in compared)
    return dict(precision="float" if fits else "double", factor=factor, why=(
        f"float's self-test tolerance {tol:g} x cond(J) sqrt(K (M+1)) (at most {factor:.0e} over the golden "
        f"steps) = {tol * factor:.0e} {'<=' if fits else '>'} {bound:.0e} (residual_tolerance relative to the "
        f"residual's scale): float {'is' if fits else 'is not'} expected to converge to residual_tolerance"))


def _uncompared_steps(program, xbar, lam0, pairs, where, why):
    """The golden steps at the spec's offsets, marked not compared, or None if interp
    fails one (a negative code)."""
    ctl = interp.Controller(program, lam0)
    steps = []
    for k, (dm, dr) in enumerate(pairs):
        xm, xr = xbar + dm, xbar + dr
        where[0] = f"controller_step at the sampled measurement x = {_short(xm)}"
        with np.errstate(over="ignore", invalid="ignore"):
            code, u = ctl.step(xm, xr)
        if code not in (0, 1):
            return None
        steps.append(_uncompared(xm, xr, u, ctl, ctl.input_at(0.5 * program.sample_time)[1], code, 1.0,
                                 f"single shooting, step {k}: {why}"))
    return steps


def _uncompared(xm, xr, u, ctl, at, code, scale, why) -> dict:
    """A golden step shipped but not compared (the self-test runs it and says why)."""
    return dict(x_meas=xm, x_ref=xr, u=u, lam=ctl.lam.copy(), input_at=at, factor="1e0", code=code,
                float_ok=False, scale=scale, contraction=None, note=None, skip=why)


def _cold_start_cut(program: ir.Program, xm, xr, lam_init) -> ir.Program:
    """The program with first_iterations cut to the cold start's iterations to convergence
    (the last one at the rounding floor): interp's golden cold start then skips the iterations at the rounding floor
    (the convergence test |res| < 1e-15 is absolute, so they run all first_iterations, each
    with a line search of line_search_steps shootings: most of a compile's time). Those
    only move lam inside the ball of rounding around the solution that the tolerance factor
    covers (the C runs them; the self-test's figure `largest difference` says how far).
    Counted on interp's newton_solve one iteration at a time, until |res| stops halving."""
    ref = np.asarray(xr, float)
    uref = np.asarray(interp.Controller(program, lam_init).u_ref, float)
    lam, r2 = np.asarray(lam_init, float), newton_residual2(program, xm, ref, lam_init, uref)
    name = "newton_solve_theta" if program.parameters else "newton_solve"
    extra = interp.theta_args(program, name, theta0(program)) if program.parameters else {}
    total = int(program.setting("first_iterations"))
    for n in range(1, total + 1):
        code, out = interp.run_procedure(program, name, x0=xm, x_ref=ref, u_ref=uref, lam_start=lam,
                                         iterations=1, **extra)
        if code != 0 or not float(out["residual"]) < program.setting("sufficient_decrease") * r2 \
                or float(out["residual"]) < program.setting("converged_merit"):
            break
        lam, r2 = out["lam"], float(out["residual"])
    cut = min(total, n)
    return dataclasses.replace(program, settings=tuple((k, cut if k == "first_iterations" else v)
                                                       for k, v in program.settings))


def _newton_candidate(program, xbar, lam_init, scale, pairs, multiple, K, M, where):
    """The golden steps at one offset scale, or (None, why not)."""
    ctl = interp.Controller(program, lam_init)
    steps = []
    tol = SELFTEST_TOL["double"]
    for k, (dm, dr) in enumerate(pairs):
        xm, xr = (xbar + dm, xbar + dr) if scale == 1.0 else (single(xbar + scale * dm), single(xbar + scale * dr))
        where[0] = f"controller_step at the sampled measurement x = {_short(xm)}"
        probe = None
        if not multiple:
            probe = newton_probe(program, xm, xr, ctl.lam_next, ctl.u_ref)
            start = rounding_factor(probe["cond"], K, M)
            at_floor = probe["correction"] <= GOLDEN_CONVERGED * tol * start
            if not at_floor and not (probe["contraction"] <= GOLDEN_CONTRACTION and probe["path"] is not None):
                return None, (f"step {k}'s first Newton iteration contracts |res| by "
                              f"{probe['contraction']:.3g} (plain step {probe['length']:.3g} x the damped one) "
                              f"from |res| = {math.sqrt(probe['r2']):.3g}")
        if k == 0 and not multiple and scale != 1.0:  # (the spec's own offsets: as before, all iterations)
            ctl = interp.Controller(_cold_start_cut(program, xm, xr, lam_init), lam_init)
        # the Newton step guards its own overflow (a line-search trial or a cold start's
        # forward integration that overflows is refused, a non-finite result is -2), as in
        # C; what it returns is checked finite by golden()
        with np.errstate(over="ignore", invalid="ignore"):
            code, u = ctl.step(xm, xr)
        if code not in (0, 1):
            return None, f"step {k} returns {code} on interp"
        if not multiple:
            # the code is a threshold test, sqrt(r2) > controller.residual_tolerance: compared
            # only where rounding cannot flip it (1, NOT_CONVERGED, then says a tolerance
            # below what a converged step reaches, as C will)
            ratio = math.sqrt(ctl.residual) / float(program.setting("residual_tolerance"))
            if 1.0 / GOLDEN_VERDICT < ratio < GOLDEN_VERDICT:
                return None, (f"step {k}'s |res| = {math.sqrt(ctl.residual):.3g} is within {GOLDEN_VERDICT:g}x of "
                              f"controller.residual_tolerance, so its status (0 or 1) may go either way")
        at = ctl.input_at(0.5 * program.sample_time)[1]
        if multiple:
            cond = newton_conditioning(program, xm, xr, ctl.lam, ctl.u_ref, nodes=(ctl.node_x, ctl.node_lam))
            correction = 0.0
        else:
            J, res = newton_jacobian_at(program, xm, xr, ctl.lam, ctl.u_ref)
            plain, damped, _, path = _steps(program, J, res)
            path = path or probe["path"]
            cond = max(effective_cond(program, J, path), probe["cond"])
            step = damped if path == "damped" else plain
            with np.errstate(all="ignore"):
                correction = norm(step) / max(norm(ctl.lam), 1e-300)
            if not math.isfinite(correction):
                correction = float("inf")
        factor = rounding_factor(cond, K, M)
        if k == 0 and not multiple:
            # the cold start iterates until its iterations run out: where |res| stops at a
            # least-squares floor above rounding (a rank-deficient J's unreachable part), the
            # line search's r2t < r2 compares numbers equal but for rounding and may go either
            # way in C: both iterates stay within `correction` of the solution, so the
            # tolerance covers it 1/GOLDEN_CONVERGED times over
            factor = max(factor, cond_factor(correction / (GOLDEN_CONVERGED * tol)))
        merit_tol = float(program.setting("residual_tolerance")) ** 2   # every newton program has it
        if multiple and not (factor <= MAX_DOUBLE_FACTOR and (k > 0 or ctl.residual <= merit_tol)):
            # no probe for the node system, and a candidate costs minutes (the hexacopter's
            # cold start): the steps are shipped but not compared, and the self-test says why
            steps.append(_uncompared(xm, xr, u, ctl, at, code, scale, (
                                    f"multiple shooting, step {k}: cond(J) of the node system = {cond:.2g} "
                                    f"(cond(J) sqrt(K (M+1)) = {cond * chain_factor(K, M):.2g}, at most "
                                    f"{MAX_DOUBLE_FACTOR:.0e} is compared), merit |res|^2 = {ctl.residual:.2g} "
                                    f"after the step (converged: <= {merit_tol:.2g}): an unconverged or that "
                                    "ill-conditioned solve differs between two implementations by more than "
                                    "rounding, so the step and those after it are not compared")))
            return steps, None
        if not factor <= MAX_DOUBLE_FACTOR:
            start = f", the cold start {correction:.3g} from its solution" if k == 0 else ""
            return None, (f"step {k}: cond(J) = {cond:.3g}, cond(J) sqrt(K (M+1)) = "
                          f"{cond * chain_factor(K, M):.3g}{start}: factor {factor:.0e} > {MAX_DOUBLE_FACTOR:.0e}")
        note = (f"cond(J) = {cond:.2g} at the step (interp), sqrt(K (M+1)) = sqrt({K} x {M + 1}) = "
                f"{chain_factor(K, M):.3g}: factor {factor:.0e}")
        if k == 0:
            note += (f"; the cold start ends {correction:.2g} from its solution (|J^-1 res| / |lam|; the "
                     f"factor is at least {1 / GOLDEN_CONVERGED:g} times that over TOL)") if not multiple else ""
        steps.append(dict(x_meas=xm, x_ref=xr, u=u, lam=ctl.lam.copy(), input_at=at, code=code,
                          factor=f"1e{int(round(math.log10(factor)))}", float_ok=factor <= MAX_FLOAT_FACTOR,
                          note=note, scale=scale, skip=None,
                          contraction=None if probe is None else probe["contraction"]))
    return steps, None
