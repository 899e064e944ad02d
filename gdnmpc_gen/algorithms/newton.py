"""Algorithm newton (docs/newton.md), single shooting: the tracking TPBVP over the horizon T
per sample, by Newton on the series shooting map lam0 -> res(x(T), lam(T)), warm-started."""

from __future__ import annotations

from .. import ir
from ..ir import (THETA, Assign, Axpy, Break, Call, Clamp, Const, Copy, Damp, Dot, Field, Fill, Finite, Flag, Horner,
                   If, Less, Loop, MatMul, Not, Or, Invoke, Present, Procedure, PutRow, Return, Row, Scope, Setting,
                   Solve, Var)
from .common import (M1, NU, NX, _by_name, limited, subroutine, theta_field)
from .limits import (_free_and_bound, box_segment, limit_locals, load_limits, newton_box_start)
from .paper import DESCRIPTIONS

NEWTON_STATE = (
    Field(Var("coef", M1, doc="series of u(t) over the current sample")),
    Field(Var("lam_next", NX, doc="warm start of the next step: lam(Ts) of the last solution")),
    Field(Var("u_ref", NU, doc="input offset of the tracking cost (cost.u_ref)"), tunable=True),
    Field(Var("residual", (), doc="squared norm of the terminal residual after the last step")),
    Field(Var("iterations", (), "int", doc="Newton iterations the last step ran")),
    Field(Var("line_search_steps", (), "int", doc="trial points of the line search in the last step")),
)


#: the field of cold_start: grow (AutoGenU's growing horizon): the sub-interval length of the
#: last step, 0 from controller_init
GROW_STATE = (Field(Var("hsub", (), doc="sub-interval length of the last step: the horizon grows as "
                                       "T (1 - exp(-horizon_rate t)) (cold_start: grow)")),)


def grows(program: ir.Program) -> bool:
    """Whether the horizon grows from the first sample (controller.cold_start: grow)."""
    return program.setting("cold_start") == "grow"


def step_length(program: ir.Program) -> tuple:
    """A step's sub-interval length hsub: sub_interval, or with cold_start: grow h_k = q h_(k-1)
    + (1 - q) h_f from controller_init's 0 (h_k = h_f (1 - q^(k+1)), q = exp(-horizon_rate Ts));
    both shootings' steps, committed by commit_length."""
    if grows(program):
        return (Assign("hsub", "c.hsub", Setting("grow_factor"), Setting("grow_plus")),)
    return (Assign("hsub", Setting("sub_interval")),)


def commit_length(program: ir.Program) -> tuple:
    """c.hsub = the step's hsub, with the state the step commits (cold_start: grow only)."""
    return (Assign("c.hsub", "hsub"),) if grows(program) else ()


#: the field of a spec with state constraints (docs/constraints.md): max(0, h_i(x_meas)) of
#: the step's measured state, after every step that commits
VIOLATION_STATE = (Field(Var("violation", (), doc="max over the path constraints of max(0, h(x)) at the "
                                                  "last step's measured state")),)


def jacobian_args(program: ir.Program, sx: str, sl: str, jac: str) -> tuple:
    """newton_jacobian's arguments: x(T) (xs) first where terminal constraints make the
    Jacobian depend on it (docs/constraints.md)."""
    first = program.kernel("newton_jacobian").inputs[0].name
    return ("xs", sx, sl, jac) if first == "x" else (sx, sl, jac)


def constrained(program: ir.Program) -> bool:
    """Whether the program prices state constraints (it has the kernel newton_violation)."""
    return any(k.name == "newton_violation" for k in program.kernels)


def multiplied(program: ir.Program) -> bool:
    """Whether the path constraints' penalty is shifted by multipliers (constraints.multipliers:
    the kernel newton_mult, the field mult, the series kernels' input mb)."""
    return any(k.name == "newton_mult" for k in program.kernels)


def _nc(program: ir.Program) -> int:
    return program.kernel("newton_mult").inputs[2].shape[0]


def multiplier_state(program: ir.Program) -> tuple[Field, ...]:
    """c.mult (INTERVALS, path constraints): the shifts m of sub-interval k's penalty rho
    softplus_beta(h + m / beta), warm-started across samples, zeros (the plain penalty) from
    controller_init."""
    if not multiplied(program):
        return ()
    return (Field(Var("mult", (program.setting("intervals"), _nc(program)),
                      doc="multiplier shifts per sub-interval and path constraint (logits of the "
                          "multiplier estimates over rho)")),)


def _mb(program: ir.Program, name: str = "mb") -> tuple:
    """The multiplier argument of a shooting (nothing without constraints.multipliers)."""
    return (name,) if multiplied(program) else ()


def multiplier_update(program: ir.Program) -> tuple:
    """Once per sample after the Newton iterations, where they converged: the accepted
    solution shot from x_meas (a primal shooting), each sub-interval's shifts moved by beta h,
    h the larger of its values at the sub-interval's two nodes, m <- clamp(m + clamp(beta h, -step, step), floor, ceiling) (newton_mult):
    the exponential method of multipliers, one update per sample, warm-started in c.mult."""
    if not multiplied(program):
        return ()
    if limited(program):
        seg = (Assign("length", "hsub"),
               Invoke(BOX, ("xs", "ls", "rs", "c.u_ref", "ms", "length", *BOX_CONSTANTS, "usum")))
    else:   # the shootings' own sub-interval, over the step's length (cold_start: grow shortens it)
        seg = tuple(segment("rs", "c.u_ref", False, mult=("ms",), h="hsub"))
    # only after a converged step: an unconverged plan's nodes say nothing of the constraint
    # (from a start above the bound its h jumps, and the shifts with it)
    return (Assign("tol2", Setting("residual_tolerance"), Setting("residual_tolerance")),
            If(Not(Less("tol2", "r2")), (
                Copy("xs", "x_meas"), Copy("ls", "cur"), Copy("mnext", "c.mult"),
                Loop("seg", Setting("intervals"), (
                    Row("rs", "xr", "seg", mean=True), Row("ms", "c.mult", "seg"), Copy("xa", "xs"), *seg,
                    Call("newton_mult", ("xa", "xs", "ms", "mn")), PutRow("mnext", "mn", "seg"))),
                If(Finite(("mnext",)), (Copy("c.mult", "mnext"),)))),)


def violation_ops(program: ir.Program) -> tuple:
    """c.violation of the measured state (nothing without state constraints)."""
    if not constrained(program):
        return ()
    return (Call("newton_violation", ("x_meas", "viol", "vone")), Dot("c.violation", "viol", "vone"))


#: a positive code is a warning (the step's u and state are the best iterate's, state
#: advanced, as acados' MAXITER); a negative one a failure (state unchanged)
NOT_CONVERGED = 1


NEWTON_CODES = ((-1, "bad input (NULL or non-finite)"),
                (-2, "non-finite result"),
                (-3, "singular Newton system"),
                (NOT_CONVERGED, "not converged: |res| after the iterations is above RESIDUAL_TOLERANCE; "
                                "u and the state are the best iterate's"))


#: a step's counters (locals), committed to the fields iterations, line_search_steps
COUNTERS = (Var("nits", (), "int"), Var("nls", (), "int"))


def commit_step() -> tuple:
    """The end of a newton step once its result is finite: the rest of the state (after the
    costates, and multiple shooting's nodes), u, then the convergence verdict."""
    return (Copy("c.x_prev", "x_meas"), Copy("c.u", "u_new"), Copy("c.coef", "coef"),
            Assign("c.residual", "r2"), Assign("c.started", Const(1.0)), Copy("u", "u_new"),
            *convergence_verdict(), Return(0))


def convergence_verdict() -> tuple:
    """The end of a newton step, after its state is committed: the counters, then 1 where
    sqrt(r2) > residual_tolerance (r2 the squared residual, or multiple shooting's merit)."""
    return (Assign("c.iterations", "nits"), Assign("c.line_search_steps", "nls"),
            Assign("tol2", Setting("residual_tolerance"), Setting("residual_tolerance")),
            If(Less("tol2", "r2"), (Return(NOT_CONVERGED),)))


def jacobian_rows(program: ir.Program) -> int:
    """Coefficient rows of the tangent block's series: jacobian_order + 1."""
    return program.kernel("newton_tangent").order + 1


def low_jacobian(program: ir.Program) -> bool:
    """Whether the tangent kernel is at a lower order than the series (an inexact Jacobian)."""
    return jacobian_rows(program) != program.series_order + 1


def newton_locals(program: ir.Program) -> tuple[Var, ...]:
    n2 = program.nx * program.nx
    mj = jacobian_rows(program)
    jac_series = (Var("ja", (mj, "NX")), Var("jb", (mj, "NX")), Var("jc", (mj, "NU"))) if low_jacobian(program) else ()
    return (Var("xs", NX), Var("ls", NX), Var("sx", (n2,)), Var("sl", (n2,)),
            Var("a", ("M1", "NX")), Var("b", ("M1", "NX")), Var("cs", M1), *jac_series,
            Var("da", (mj, n2)), Var("db", (mj, n2)), Var("dcs", (mj, program.nx * program.nu)),
            Var("res", NX), Var("jac", (n2,)),
            Var("A", (n2,)), Var("g", NX), Var("dlam", NX), Var("trial", NX), Var("mres", NX), Var("dls", NX),
            Var("it", (), "long"),
            Var("seg", (), "int"), Var("ls_it", (), "int"), Var("st", (), "int"), Var("ok", (), "int"),
            Var("alpha", ()), Var("r2", ()), Var("r2t", ()), Var("r2q", ()), Var("d2", ()),
            Var("c2", ()), Var("lim", ())) + _limit_locals(program)


def _limit_locals(program: ir.Program) -> tuple[Var, ...]:
    if not limited(program):
        return ()
    mj = ("M1",) if not low_jacobian(program) else (jacobian_rows(program),)
    return limit_locals(program) + (
        Var("vs", M1), Var("dvs", (*mj, program.nx * program.nu)), Var("vt", NU),
        Var("free", NU), Var("ubnd", NU), Var("ih", NU), Var("il", NU), Var("ih0", NU), Var("il0", NU),
        Var("dih", NU), Var("pone", NU), Var("mone", NU),
        Var("rem", ()), Var("tp", ()), Var("ta", ()), Var("tb", ()), Var("tm", ()), Var("dt", ()),
        Var("chg", ()), Var("chg2", ()), Var("sw", (), "int"),
        Var("pc", (), "long"), Var("sq", (), "long"), Var("bi", (), "long"),
        *((Var("jv", (jacobian_rows(program), "NU")),) if low_jacobian(program) else ()))


def segment(r: str, uref: str, tangent: bool, keep: tuple | None = None, low: bool = False,
            seeds: tuple = (("sx", "sl"),), mult: tuple = (), h=Setting("sub_interval")) -> list:
    """The ops of one sub-interval from (xs, ls) (and the tangent block sx, sl), with the
    running cost's reference r over it: the series (with the tangent, one call of the
    fused kernel gives both; `low`: the Jacobian at a lower order, jacobian_order, so the
    primal series is a call of its own), then xs, ls (sx, sl) at its end. `keep` = (coef,
    next): the first sub-interval's u series and lam(Ts), what the step applies and
    warm-starts from, so the accepted point needs no shooting of its own. `seeds`: the
    tangent blocks carried (multiple shooting: (sxa, sla) and (sxb, slb), 2 NX directions;
    the fused kernel once per block, the primal series recomputed alike). `mult`: (the
    sub-interval's multiplier shifts,) with constraints.multipliers. `h`: the sub-interval's
    length (single shooting: the variable hsub, which the cold start's horizon continuation
    shortens)."""
    ins = ("xs", "ls", r, uref, *mult)
    series = Call("newton_series", (*ins, "a", "b", "cs"))
    if tangent and len(seeds) > 1:
        # one call site of the fused kernel, in a loop over the blocks (the seeds copied to
        # sx, sl): one copy of its frame in the step's stack bound (emit/c.step_stack); the
        # kernel returns the blocks at the sub-interval's end (ir.at_point). The primal rows
        # of a lower-order tangent are its own (la, lb, lc: jacobian_order + 1 rows); the
        # full-order primal is then one call of its own
        seg, rows = ([series], ("la", "lb", "lc")) if low else ([], ("a", "b", "cs"))

        def each(ops):
            out = ()
            for b in reversed(range(len(seeds))):
                out = ops(*seeds[b]) if not out else (If(Less("blk", Const(float(b + 1))), ops(*seeds[b]), out),)
            return out
        return seg + [Loop("blk", Const(float(len(seeds))), (
            *each(lambda sx, sl: (Copy("sx", sx), Copy("sl", sl))),
            Call("newton_tangent", (*ins, "sx", "sl", *rows, "da", "db")),
            *each(lambda sx, sl: (Copy(sx, "da"), Copy(sl, "db"))))),
            Horner("xs", "a", h), Horner("ls", "b", h)]
    if not tangent:
        seg = [series]
    elif low:
        seg = [series, Call("newton_tangent", (*ins, "sx", "sl", "ja", "jb", "jc",
                                               "da", "db", "dcs"))]
    else:
        seg = [Call("newton_tangent", (*ins, "sx", "sl", "a", "b", "cs", "da", "db", "dcs"))]
    if keep:
        seg.append(If(Less("seg", Const(1.0)), (Copy(keep[0], "cs"),
                                                 Horner(keep[1], "b", Setting("sample_time")))))
    seg += [Horner("xs", "a", h), Horner("ls", "b", h)]
    if tangent:
        seg += [Horner("sx", "da", h), Horner("sl", "db", h)]
    return seg


# The single-shooting subroutines (one copy each in the generated code). Every reference
# is the preview form's (the INTERVALS + 1 nodes, sub-interval k tracking the mean of
# nodes k and k + 1): the simple form passes its x_ref at every node, whose mean is x_ref
# exactly ((a + a) / 2 = a in binary floating point), so both forms share one body.
SHOOT, SHOOT_TANGENT, BOX, BOX_TANGENT = "shoot", "shoot_tangent", "box_segment", "box_segment_tangent"


ITERATE, STEP_CORE, SOLVE_CORE = "newton_iterate", "newton_step_core", "newton_solve_core"


MERIT = "newton_merit"
NORMAL = "newton_normal"
#: what newton_box_start loads once per procedure and every box_segment reads
BOX_CONSTANTS = ("u_lo", "u_hi", "pone", "mone")


def newton_pool(program: ir.Program) -> tuple[Var, ...]:
    """Every variable the single-shooting procedures use; each takes what it mentions."""
    k1 = program.setting("intervals") + 1
    return newton_locals(program) + (
        Var("cur", NX), Var("u_new", NU), Var("next", NX), Var("coef", M1), Var("next_t", NX),
        Var("coef_t", M1), Var("nit", (), "long"), Var("tol2", ()), *COUNTERS, Var("r_end", NX),
        Var("rs", NX), Var("um", NU), Var("usum", NU), Var("xr", (k1, "NX")), Var("code", (), "int"),
        Var("length", ()), Var("reuse", (), "int"), Var("jst", (program.nx * program.nx,)), Var("jok", (), "int"),
        Var("viol", (1,)), Var("vone", (1,)), Var("hsub", ()), Var("stage", (), "int"),
        Var("bad", (), "int")) + _mult_locals(program)


def _mult_locals(program: ir.Program) -> tuple[Var, ...]:
    if not multiplied(program):
        return ()
    k, nc = program.setting("intervals"), _nc(program)
    return (Var("mb", (k, nc)), Var("mnext", (k, nc)), Var("ms", (nc,)), Var("mn", (nc,)), Var("xa", NX))


def _keeps(program: ir.Program) -> bool:
    """Whether a shooting keeps the first sub-interval's u series and lam(Ts) (not with the
    box: its held input comes from a shooting of its own over Ts)."""
    return not limited(program)


def shoot_procedure(program: ir.Program, tangent: bool) -> Procedure:
    """xs, ls (and the tangent block sx, sl) at T from (x0, lam) over the sub-intervals:
    the series restarted at each sub-interval's end, the tangent block chained through."""
    n2 = program.nx * program.nx
    pool = newton_pool(program)
    ops = [Copy("xs", "x0"), Copy("ls", "lam")]
    if tangent:
        ops.append(Call("newton_start", ("sx", "sl")))
    pick = (Row("rs", "xr", "seg", mean=True),) + ((Row("ms", "mb", "seg"),) if multiplied(program) else ())
    ms = _mb(program, "ms")
    if limited(program):   # the box: switched pieces
        if tangent:
            body = (Assign("length", "hsub"),
                    Invoke(BOX_TANGENT, ("xs", "ls", "sx", "sl", "rs", "uref", *ms, "length", *BOX_CONSTANTS)))
        else:
            ops.append(Fill("usum"))
            body = (Assign("length", "hsub"),
                    Invoke(BOX, ("xs", "ls", "rs", "uref", *ms, "length", *BOX_CONSTANTS, "usum")))
        ops = [*newton_box_start(program), *ops]
    else:
        body = tuple(segment("rs", "uref", tangent, ("coef", "next"), low_jacobian(program), mult=ms, h="hsub"))
    ops.append(Loop("seg", Setting("intervals"), (*pick, *body)))
    args = [(Var("lam", NX), "in"), (Var("x0", NX), "in"), (Var("xr", (program.setting("intervals") + 1, "NX")), "in"),
            (Var("uref", NU), "in"), *_mult_args(program), (Var("hsub", ()), "in"), (Var("xs", NX), "out"),
            (Var("ls", NX), "out")]
    if tangent:
        args += [(Var("sx", (n2,)), "out"), (Var("sl", (n2,)), "out")]
    if _keeps(program):
        args += [(Var("coef", M1), "out"), (Var("next", NX), "out")]
    what = "and the tangent block " if tangent else ""
    return subroutine(SHOOT_TANGENT if tangent else SHOOT,
                      f"x(T), lam(T) {what}from (x0, lam) over the sub-intervals of length hsub (reference xr at the nodes).",
                      args, (*ops, Return(0)), pool)


def _mult_args(program: ir.Program, rows: bool = True) -> list:
    """The (Var, intent) of a procedure's multiplier argument mb ((INTERVALS, path
    constraints); a box_segment's, `rows` False, one sub-interval's row ms)."""
    if not multiplied(program):
        return []
    nc = _nc(program)
    return [(Var("mb", (program.setting("intervals"), nc)), "in")] if rows else [(Var("ms", (nc,)), "in")]


def box_procedure(program: ir.Program, tangent: bool) -> Procedure:
    n2 = program.nx * program.nx
    args = [(Var("xs", NX), "inout"), (Var("ls", NX), "inout")]
    if tangent:
        args += [(Var("sx", (n2,)), "inout"), (Var("sl", (n2,)), "inout")]
    args += [(Var("r", NX), "in"), (Var("uref", NU), "in"), *_mult_args(program, rows=False),
             (Var("length", ()), "in")]
    args += [(Var(n, NU), "in") for n in BOX_CONSTANTS]
    if not tangent:
        args.append((Var("usum", NU), "inout"))
    return subroutine(BOX_TANGENT if tangent else BOX, "One sub-interval over `length` with the input box, "
                      "split at the switching times" + (" (with the tangent block)." if tangent else
                                                        "; usum += the integral of u over it."),
                      args, box_segment(program, tangent, low_jacobian(program)), newton_pool(program))


def _shoot_args(program: ir.Program, lam: str, x0: str, xr: str, uref: str, tangent: bool, keep=()) -> tuple:
    out = (lam, x0, xr, uref, *_mb(program), "hsub", "xs", "ls") + (("sx", "sl") if tangent else ())
    return out + (tuple(keep) if _keeps(program) else ())


def iterate_procedure(program: ir.Program) -> Procedure:
    """One Newton step on cur. First the plain step J dlam = -res (Gaussian elimination on J
    itself: no squaring of its condition number), taken if it is at most 10 times longer
    than the damped step below and at least halves |res|; otherwise
    (J singular, as the unit quaternion's, or the step does not help) the damped step
    (J^T J + eps I) dlam = -J^T res with a backtracking line search on |res|^2 (halving
    alpha from 1, at most line_search_steps times). cur moves only to a point with a
    smaller (finite) residual; r2 is |res|^2 at cur afterwards, coef and next the first
    sub-interval's u series and lam(Ts) at cur (without the box). nits, nls count the
    iterations and line-search trials. Returns 1 when converged (|res| < 1e-15: the rest
    is rounding), -2 or -3 on a non-finite or singular system."""
    keep = _keeps(program)
    trial = (Invoke(MERIT, ("trial", "x0", "xr", "r_end", "uref", *_mb(program), "hsub", "r2t")
                    + (("coef_t", "next_t") if keep else ())),)
    accept = (Copy("cur", "trial"), Assign("r2", "r2t"))
    if keep:
        accept += (Copy("coef", "coef_t"), Copy("next", "next_t"))
    # the chord step (jacobian_reuse): the residual at cur by the primal shooting, the step
    # by the Jacobian kept from the last full iteration (jst, valid where jok), taken only
    # where |res|^2 drops below chord_ratio of it (or chord_floor); otherwise the full iteration
    # below at cur. The exact residual keeps the converged solution that of the full one.
    chord = (If(Flag("reuse"), (If(Flag("jok"), (
        Invoke(SHOOT, _shoot_args(program, "cur", "x0", "xr", "uref", False, ("coef", "next"))),
        Call("newton_residual", ("xs", "ls", "r_end", "res")),
        Dot("r2", "res", "res"),
        If(Less("r2", Setting("converged_merit")), (Assign("ok", Const(1.0)),), (
            Copy("jac", "jst"),
            Invoke(NORMAL, ("jac", "res", "A", "g")),
            Fill("mres"), Axpy("mres", "mres", Const(-1.0), "res"),
            Solve("dls", "A", "g", "st"),
            If(Not(Flag("st")), (
                # the full iteration's choice of the plain or the damped step, on the kept J
                Solve("dlam", "jac", "mres", "st"),
                Dot("d2", "dlam", "dlam"), Dot("c2", "dls", "dls"),
                Assign("lim", "c2", Setting("step_ratio_limit")),
                If(Or(Flag("st"), Less("lim", "d2")), (Copy("dlam", "dls"),)),
                Axpy("trial", "cur", Const(1.0), "dlam"),
                *trial,
                Assign("r2q", "r2", Setting("chord_ratio")),
                If(Or(Less("r2t", "r2q"), Less("r2t", Setting("chord_floor"))), (
                    If(Less("r2t", "r2"), (Assign("ok", Const(1.0)), *accept)),)),
            )),
        )),
    )),)),)
    full = (
        Invoke(SHOOT_TANGENT, _shoot_args(program, "cur", "x0", "xr", "uref", True, ("coef", "next"))),
        Call("newton_residual", ("xs", "ls", "r_end", "res")),
        Dot("r2", "res", "res"),
        Call("newton_jacobian", jacobian_args(program, "sx", "sl", "jac")),
        Assign("jok", Const(0.0)),
        If(Finite(("jac",)), (Copy("jst", "jac"), Assign("jok", Const(1.0)))),
        Invoke(NORMAL, ("jac", "res", "A", "g")),
        If(Not(Finite(("A", "g"))), (Return(-2),)),
        Fill("mres"),
        Axpy("mres", "mres", Const(-1.0), "res"),
        Assign("ok", Const(0.0)),
        Solve("dls", "A", "g", "st"),
        If(Flag("st"), (Return(-3),)),
        Solve("dlam", "jac", "mres", "st"),
        # a plain step more than 10 times longer than the damped one is a (near-)singular
        # J's (a component along its null space): refused
        Dot("d2", "dlam", "dlam"),
        Dot("c2", "dls", "dls"),
        Assign("lim", "c2", Setting("step_ratio_limit")),
        If(Or(Flag("st"), Less("lim", "d2")), (Assign("st", Const(1.0)),)),
        If(Not(Flag("st")), (
            Axpy("trial", "cur", Const(1.0), "dlam"),
            *trial,
            # a sufficient decrease (|res| halved): a near-singular J's huge step along its
            # null space lowers |res| by rounding only, and is refused
            Assign("r2q", "r2", Setting("sufficient_decrease")),
            If(Less("r2t", "r2q"), (Assign("ok", Const(1.0)),)),
        )),
        If(Not(Flag("ok")), (
            Copy("dlam", "dls"),
            Assign("alpha", Const(1.0)),
            Loop("ls_it", Setting("line_search_steps"), (
                Assign("nls", "nls", None, Const(1.0)),
                Axpy("trial", "cur", "alpha", "dlam"),
                *trial,
                If(Less("r2t", "r2"), (Assign("ok", Const(1.0)), Break())),
                Assign("alpha", "alpha", Setting("backtrack")),
            )),
        )),
        If(Flag("ok"), accept),
    )
    body = (
        *((Fill("coef_t"), Fill("next_t")) if keep else ()),  # (written by the trial shooting)
        Assign("nits", "nits", None, Const(1.0)),
        Assign("ok", Const(0.0)),
        *chord,
        If(Not(Flag("ok")), full),
        If(Less("r2", Setting("converged_merit")), (Return(1),)),
        Return(0),
    )
    k1 = program.setting("intervals") + 1
    args = [(Var("cur", NX), "inout"), (Var("x0", NX), "in"), (Var("xr", (k1, "NX")), "in"),
            (Var("r_end", NX), "in"), (Var("uref", NU), "in"), *_mult_args(program), (Var("hsub", ()), "in"),
            (Var("r2", ()), "out"),
            (Var("nits", (), "int"), "inout"), (Var("nls", (), "int"), "inout"),
            (Var("reuse", (), "int"), "in"), (Var("jst", (program.nx * program.nx,)), "inout"),
            (Var("jok", (), "int"), "inout")]
    if keep:
        args += [(Var("coef", M1), "out"), (Var("next", NX), "out")]
    return subroutine(ITERATE, iterate_procedure.__doc__.split(". First")[0] + ".", args, body,
                      newton_pool(program))


def normal_procedure(program: ir.Program) -> Procedure:
    """The damped normal equations A = J^T J + (newton_damping tr(J^T J) / NX) I and
    g = -J^T res (row-major A), as loops: the sums run over J's rows in index order."""
    n = program.nx
    n2 = (n * n,)
    body = (MatMul("A", "jac", "jac", n, trans_a=True), Damp("A", program.setting("newton_damping") / n),
            MatMul("g", "jac", "res", n, trans_a=True, sign=-1.0), Return(0))
    return subroutine(NORMAL, normal_procedure.__doc__.split(" (row-major")[0] + ".",
                      [(Var("jac", n2), "in"), (Var("res", NX), "in"), (Var("A", n2), "out"), (Var("g", NX), "out")],
                      body, ())


def merit_procedure(program: ir.Program) -> Procedure:
    """r2 = |res|^2 at lam, the line search's merit (and coef, next there, without the box)."""
    keep = ("coef", "next") if _keeps(program) else ()
    k1 = program.setting("intervals") + 1
    args = [(Var("lam", NX), "in"), (Var("x0", NX), "in"), (Var("xr", (k1, "NX")), "in"), (Var("r_end", NX), "in"),
            (Var("uref", NU), "in"), *_mult_args(program), (Var("hsub", ()), "in"), (Var("r2", ()), "out")]
    args += [(Var("coef", M1), "out"), (Var("next", NX), "out")] if keep else []
    return subroutine(MERIT, merit_procedure.__doc__, args, (
        Invoke(SHOOT, _shoot_args(program, "lam", "x0", "xr", "uref", False, keep)),
        Call("newton_residual", ("xs", "ls", "r_end", "res")), Dot("r2", "res", "res"), Return(0)),
        newton_pool(program))


def reuses(program: ir.Program) -> bool:
    """Whether the step keeps the Newton Jacobian between iterations and samples (the chord
    step of iterate_procedure; controller.jacobian_reuse)."""
    return program.setting("jacobian_reuse") == "on"


def reuse_flag(program: ir.Program) -> tuple:
    """The step's `reuse`: the chord step from the second sample on. A cold start takes
    Newton's own steps (quadratic convergence; its kept Jacobian then does not depend on how
    many of its iterations ran at the rounding floor, which the self-test's golden run cuts)."""
    return (Assign("reuse", Const(0.0)),
            *((If(Flag("c.started"), (Assign("reuse", Const(1.0)),)),) if reuses(program) else ()))


#: the single-shooting step's kept Jacobian: the controller's workspace (last in the struct,
#: so a failed step leaves the state before it as it was), cleared by controller_init
def reuse_workspace(program: ir.Program) -> tuple[Field, ...]:
    if not reuses(program) or program.setting("shooting") == "multiple":
        return ()
    return (Field(Var("work_jac", (program.nx * program.nx,),
                      doc="the Newton Jacobian of the last full iteration (kept between steps)")),
            Field(Var("work_jok", (), "int", doc="1 where work_jac holds a Jacobian (0 from controller_init)")))


def _iterations(program: ir.Program, x0: str, uref: str, count, jst: str = "jst", jok: str = "jok",
                mb: str = "mb", on_fail: tuple = (Return("code"),)) -> tuple:
    """`count` Newton iterations on cur (iterate_procedure), stopping when converged; the
    chord step where `reuse` is set, on the Jacobian kept in (jst, jok). `on_fail`: what a
    negative code does (return it; the cold start's first attempt instead falls back to
    the horizon continuation)."""
    keep = ("coef", "next") if _keeps(program) else ()
    return (Loop("it", count, (
        Invoke(ITERATE, ("cur", x0, "xr", "r_end", uref, *_mb(program, mb), "hsub", "r2", "nits", "nls", "reuse",
                         jst, jok, *keep), "code"),
        If(Less("code", Const(0.0)), on_fail),
        If(Flag("code"), (Break(),)))),)


def continues(program: ir.Program) -> bool:
    """Whether the cold start falls back to the horizon continuation (controller.cold_start)."""
    return program.setting("cold_start") == "horizon"


def cold_start(program: ir.Program) -> tuple:
    """The first sample (docs/newton.md, "The cold start"): first_iterations Newton steps from
    controller_init's lam0 at the full horizon, as every spec before; where they end above
    residual_tolerance or fail (a non-finite or singular system), the horizon continuation:
    from the same lam0, the TPBVP over the horizons j T / (cold_stages + 1), j = 1 ..
    cold_stages, cold_iterations Newton steps each (the series over sub-intervals of
    hsub = j T / ((cold_stages + 1) K)), each warm-started from the last, then
    first_iterations at the full horizon (hsub = sub_interval exactly). From T -> 0 the
    map is nearly the identity (weight terminal: lam0 -> Q_f (x0 - r)), so each stage starts
    inside the contraction of the next."""
    kept = _kept(program)
    plain = _iterations(program, "x_meas", "c.u_ref", Setting("first_iterations"), *kept, mb="c.mult")
    if not continues(program):   # iterate, grow (its first horizon is Ts-short: plain Newton)
        return plain
    return (Assign("bad", Const(0.0)),
            *_iterations(program, "x_meas", "c.u_ref", Setting("first_iterations"), *kept, mb="c.mult",
                         on_fail=(Assign("bad", Const(1.0)), Break())),
            Assign("tol2", Setting("residual_tolerance"), Setting("residual_tolerance")),
            # converged to rounding is converged, whatever residual_tolerance asks
            If(Less("tol2", Setting("converged_merit")), (Assign("tol2", Setting("converged_merit")),)),
            If(Or(Flag("bad"), Not(Less("r2", "tol2"))), (
                Copy("cur", "c.lam_next"),
                Loop("stage", Setting("cold_stages"), (
                    Assign("hsub", "stage", Setting("cold_step"), Setting("cold_step")),
                    *_iterations(program, "x_meas", "c.u_ref", Setting("cold_iterations"), *kept, mb="c.mult"))),
                Assign("hsub", Setting("sub_interval")),
                *plain)))


def newton_jacobian_procedure(program: ir.Program) -> Procedure:
    """J = d res / d lam0 at (x0, lam0) by the shooting map's own ops (not emitted: the
    self-test's conditioning estimate and the tests run it on interp)."""
    s = Scope(newton_pool(program))
    x0, lam0, r, uref = s.arg("x0", NX), s.arg("lam0", NX), s.arg("r", NX), s.arg("uref", NU)
    jac, res = s.arg("jac", (program.nx * program.nx,), "out"), s.arg("res", NX, "out")
    xT, lT = s.arg("xT", NX, "out"), s.arg("lT", NX, "out")
    body = (*_fill_nodes(program, r), *((Fill("mb"),) if multiplied(program) else ()),
            Assign("hsub", Setting("sub_interval")),
            Invoke(SHOOT_TANGENT, _shoot_args(program, lam0, x0, "xr", uref, True, ("coef", "next"))),
            Call("newton_residual", ("xs", "ls", r, res)), Call("newton_jacobian", jacobian_args(program, "sx", "sl", jac)),
            Copy(xT, "xs"), Copy(lT, "ls"), Return(0))
    return s.procedure("newton_jacobian_at", "The Newton Jacobian and residual at lam0.", body)


def _fill_nodes(program: ir.Program, ref: str, xr: str = "xr") -> tuple:
    """xr = the simple form's reference, at every node."""
    return (Fill(xr), Loop("seg", Const(float(program.setting("intervals") + 1)), (PutRow(xr, ref, "seg"),)))


def newton_init(fields, program: ir.Program | None = None) -> Procedure:
    s = Scope()
    lam0 = s.arg("lam0", NX, optional=True)
    body: list = [If(Present(lam0), (Copy("c.lam", lam0),), (Fill("c.lam"),)),
                  Copy("c.lam_next", "c.lam")]
    if program is not None and program.parameters:  # theta first: u_ref may read it
        body += [Fill("c.p", values=tuple(val for _, val in program.parameters)),
                 Call("parameters", ("c.p", theta_field(), s.local("r", ("NU", "NU"))))]
    for f in fields:
        v = f.var
        if v.name in ("lam", "lam_next", "p") or v.role == THETA:
            continue
        if v.name == "u_ref":
            body.append(Call("newton_uref", ("c.u_ref",)))
        elif v.name == "step_size":
            body.append(Assign("c.step_size", Setting("step_size")))
        elif v.shape == ():
            body.append(Assign("c." + v.name, Const(0.0)))
        else:
            body.append(Fill("c." + v.name))
    body.append(Return(0))
    return s.procedure("controller_init", "Start the controller from lam0 (zeros if NULL), u_ref "
                       "from the spec.", body, state="write", codes=((-1, "bad input (NULL or non-finite)"),))


def newton_input(program: ir.Program) -> tuple:
    """u_new, the held input: the mean over [0, Ts] of the solution's u(t); next = lam(Ts)
    (the warm start); coef = u's series from t = 0 (the first sub-interval's reference).
    With input limits the mean is taken piece by piece over the switches (box_segment),
    clamped against rounding (so it is in the box exactly), and coef is the first piece's
    series."""
    ms = _mb(program, "ms")
    return (Copy("xs", "x_meas"), Copy("ls", "cur"), Fill("usum"),
            Assign("seg", Const(0.0)), Row("rs", "xr", "seg", mean=True),
            *((Row("ms", "c.mult", "seg"),) if ms else ()),
            Assign("length", Setting("sample_time")),
            Invoke(BOX, ("xs", "ls", "rs", "c.u_ref", *ms, "length", *BOX_CONSTANTS, "usum")),
            Fill("u_new"), Axpy("u_new", "u_new", Const(1.0 / program.setting("sample_time")), "usum"),
            Clamp("u_new", "u_lo", "u_hi"),
            Copy("next", "ls"),
            Call("newton_control", ("x_meas", "cur", "c.u_ref", "vt")), *_free_and_bound("vt"),
            _by_name(program, "newton_series", {"x0": "x_meas", "lam0": "cur", "r": "rs", "uref": "c.u_ref", "free": "free",
                                                 "ubnd": "ubnd", "a": "a", "b": "b", "c": "coef", "v": "vs",
                                                 "mb": "ms"}))


def _kept(program: ir.Program) -> tuple:
    """Where the step keeps the Jacobian: the controller's workspace, else step locals."""
    return ("c.work_jac", "c.work_jok") if reuses(program) else ("jst", "jok")


def step_core(program: ir.Program) -> Procedure:
    """One sample of algorithm newton with the reference at the nodes (both forms)."""
    # warm start: lam(Ts) of the last solution, newton_iterations steps; the first call
    # from controller_init's lam0 (a cold start needs more than one step: cold_start)
    if continues(program):
        iterations = (If(Flag("c.started"), _iterations(program, "x_meas", "c.u_ref", Setting("newton_iterations"),
                                                        *_kept(program), mb="c.mult"), cold_start(program)),)
    else:   # one call site: nit Newton steps, first_iterations on the first call
        iterations = (If(Flag("c.started"), (Assign("nit", Setting("newton_iterations")),),
                         (Assign("nit", Setting("first_iterations")),)),
                      *_iterations(program, "x_meas", "c.u_ref", "nit", *_kept(program), mb="c.mult"))
    if limited(program):   # the box (docs/limits.md, newton): the held input from its own shooting over Ts
        run = (*newton_box_start(program), *iterations, *newton_input(program))
    else:
        run = (Fill("coef"), Fill("next"),  # (written by the first shooting)
               # every iteration leaves coef, next those of cur: no shooting of the accepted point
               *iterations,
               Horner("u_new", "coef", Setting("sample_time"), mean=True))
    body = (
        Copy("cur", "c.lam_next"), *step_length(program),
        Assign("r2", Const(0.0)), Assign("nits", Const(0.0)), Assign("nls", Const(0.0)),
        *reuse_flag(program),
        Row("r_end", "xr", Setting("intervals")),
        *run,
        If(Not(Finite(("cur", "u_new", "next", "r2", "coef"))), (Return(-2),)),
        Copy("c.lam", "cur"),
        Copy("c.lam_next", "next"),
        *commit_length(program),
        *violation_ops(program),
        *multiplier_update(program),
        *commit_step(),
    )
    k1 = program.setting("intervals") + 1
    return subroutine(STEP_CORE, step_core.__doc__, [(Var("x_meas", NX), "in"), (Var("xr", (k1, "NX")), "in"),
                                                     (Var("u", NU), "out")],
                      body, newton_pool(program), state="write")


def newton_step(program: ir.Program, preview: bool = False) -> Procedure:
    k1 = program.setting("intervals") + 1
    s = Scope(newton_pool(program))
    x_meas, x_ref, u = s.arg("x_meas", NX), s.arg("x_ref", (k1, "NX") if preview else NX), s.arg("u", NU, "out")
    if preview:
        name, doc = "controller_step_preview", (
            "One sample of algorithm newton, the preview form: as controller_step, with x_ref the "
            "reference at the INTERVALS + 1 sub-interval nodes t + j HORIZON / INTERVALS (row j); "
            "sub-interval k's running cost tracks the mean of nodes k and k + 1, the terminal "
            "condition node INTERVALS.")
        body = (Invoke(STEP_CORE, (x_meas, x_ref, u), "code"), Return("code"))
    else:
        name, doc = "controller_step", (
            "One sample of algorithm newton: newton_iterations Newton steps on the "
            "tracking TPBVP over the horizon from x_meas to the target x_ref (held over the horizon), "
            "warm-started; returns the mean over the next Ts of the solution's input.")
        body = (*_fill_nodes(program, x_ref), Invoke(STEP_CORE, (x_meas, "xr", u), "code"), Return("code"))
    return s.procedure(name, doc, body, state="write", codes=NEWTON_CODES)


def newton_input_at(program: ir.Program) -> Procedure:
    s = Scope()
    t, u = s.arg("t", ()), s.arg("u", NU, "out")
    at: tuple = (Horner(u, "c.coef", t),)
    if limited(program):  # the first piece's series, clamped (exact up to the first switch)
        s.declare(limit_locals(program))
        u_free = s.local("u_free", NU)
        at = (*load_limits(program), Horner(u_free, "c.coef", t), Copy(u, u_free), Clamp(u, "u_lo", "u_hi"))
    return s.procedure(
        "controller_input_at", f"u(t) for t in [0, Ts] after the last step ({DESCRIPTIONS['newton'][1]}).",
        (If(Not(Flag("c.started")), (Return(-1),)), *at, Return(0)), state="read",
        codes=((-1, "no step has been taken yet"),))


SOLVE_CODES = ((-1, "bad input"), (-2, "non-finite result"), (-3, "singular Newton system"))


def solve_core(program: ir.Program) -> Procedure:
    """The tracking TPBVP with the reference at the nodes (both forms of newton_solve)."""
    keep = ("coef", "next") if _keeps(program) else ()
    body = (
        Assign("r2", Const(0.0)), Assign("nits", Const(0.0)), Assign("nls", Const(0.0)),
        Assign("reuse", Const(0.0)), Assign("jok", Const(0.0)), Fill("jst"),  # newton_solve: Newton's own steps
        Assign("hsub", Setting("sub_interval")),
        Row("r_end", "xr", Setting("intervals")),
        *((Fill("mb"),) if multiplied(program) else ()),  # newton_solve: the plain penalty (shifts 0)
        *_iterations(program, "x0", "u_ref", "iterations"),
        Invoke(MERIT, ("cur", "x0", "xr", "r_end", "u_ref", *_mb(program), "hsub", "r2") + keep),
        If(Not(Finite(("cur", "r2"))), (Return(-2),)),
        Copy("lam", "cur"),
        Assign("residual", "r2"),
        Return(0),
    )
    k1 = program.setting("intervals") + 1
    return subroutine(SOLVE_CORE, solve_core.__doc__, [
        (Var("x0", NX), "in"), (Var("xr", (k1, "NX")), "in"), (Var("u_ref", NU), "in"), (Var("cur", NX), "inout"),
        (Var("iterations", (), "long"), "in"), (Var("lam", NX), "out"), (Var("residual", ()), "out")],
        body, newton_pool(program), codes=SOLVE_CODES)


def newton_solve(program: ir.Program, preview: bool = False) -> Procedure:
    k1 = program.setting("intervals") + 1
    s = Scope(newton_pool(program))
    x0, x_ref, u_ref = s.arg("x0", NX), s.arg("x_ref", (k1, "NX") if preview else NX), s.arg("u_ref", NU)
    lam_start, iterations = s.arg("lam_start", NX, optional=True), s.arg("iterations", (), dtype="long")
    lam, residual = s.arg("lam", NX, "out"), s.arg("residual", (), "out")
    ref = x_ref if preview else "xr"
    body = (
        If(Less(iterations, Const(0.0)), (Return(-1),)),
        If(Present(lam_start), (Copy("cur", lam_start),), (Fill("cur"),)),
        *(() if preview else _fill_nodes(program, x_ref)),
        Invoke(SOLVE_CORE, (x0, ref, u_ref, "cur", iterations, lam, residual), "code"),
        Return("code"),
    )
    doc = ("The tracking TPBVP from x0 to x_ref over the horizon: `iterations` Newton "
           "steps from lam_start (zeros if NULL); lam its lam0, *residual the squared norm of the "
           "terminal residual at lam.")
    if preview:
        doc += (" Preview form: x_ref the reference at the INTERVALS + 1 sub-interval nodes "
                "(as controller_step_preview).")
    return s.procedure("newton_solve_preview" if preview else "newton_solve", doc, body, codes=SOLVE_CODES)


def newton_subroutines(program: ir.Program) -> tuple[Procedure, ...]:
    """Single shooting's subroutines, callees first."""
    box = (box_procedure(program, False), box_procedure(program, True)) if limited(program) else ()
    return (*box, shoot_procedure(program, False), shoot_procedure(program, True), merit_procedure(program),
            normal_procedure(program), iterate_procedure(program),
            step_core(program), solve_core(program))
