"""Multiple shooting (controller.shooting: multiple, docs/newton.md): the unknowns are the
nodes z_k = (x_k, lam_k), k = 0..N-1 (x_0 = x_meas), each node's segment is
segment_intervals sub-intervals of `segment`; the residuals are the continuity defects
d_k = phi_k(z_k) - z_{k+1} and the terminal residual at phi_{N-1}(z_{N-1}). The Newton
step is a backward sweep of an affine relation between the two halves of dz (weight:
dlam = P dx + p from P_N = Q_f; hard: dx = S dlam + s from S_N = 0), one (NX, NX) solve per
node, then a forward pass from dx_0 = 0: O(N NX^3), not a dense (2 NX N)^3 solve."""

from __future__ import annotations

from .. import ir
from ..ir import (Assign, Axpy, Break, Call, Clamp, Const, Copy, Dot, Field, Fill, Finite, Flag, GetRow, Horner,
                   If, Less, Loop, MatMul, Not, Or, Invoke, Present, Procedure, PutRow, Return, Row, Setting, Solve,
                   Transpose, Var)
from .common import (M1, NU, NX, limited, subroutine)
from .limits import _free_and_bound, newton_box_start
from .newton import (BOX, BOX_CONSTANTS, BOX_TANGENT, COUNTERS, NEWTON_CODES, NORMAL, _by_name, _fill_nodes,
                     _limit_locals, box_procedure, commit_step, jacobian_rows, low_jacobian, normal_procedure,
                     commit_length, reuse_flag, segment, step_length, violation_ops)

#: The sweep's scratch passed down from the step: its relations RM, rv, FM, fw ((N, NX^2)
#: and (N, NX)) and its (NX, NX) blocks (the seeds of both halves, the kernel's copies and
#: results, and by liveness every block of the backward sweep: see ms_sweep).
SCRATCH = ("RM", "rv", "FM", "fw", "sxa", "sla", "sxb", "slb", "sx", "sl", "da", "db", "Am", "Pm")
#: What the chord step (jacobian_reuse) reads from the last full sweep, besides its relations
#: RM, FM: each node's (NX, NX) system W and block B, and whether they are valid (jok).
#: Workspace too: kept between steps, cleared by controller_init.
KEPT = ("WM", "BM", "jok")
#: what ms_chord reads and writes of them, and the scratch blocks it works in (as ms_sweep
#: does: none of its (NX, NX) blocks on the stack)
CHORD_ARGS = ("RM", "rv", "FM", "fw", "WM", "BM", "Am", "Pm", "sxa")


def chord_args(program: ir.Program) -> tuple:
    """CHORD_ARGS, and the hard terminal's two blocks of its node-0 normal equations."""
    return CHORD_ARGS + (("sla", "sxb") if program.setting("terminal") == "hard" else ())
#: The step's per-node blocks and the sweep's scratch, in the controller as its workspace
#: (`work_<name>`, as acados' solver memory): the nodes X, L, the best BX, BL, the trial
#: TX, TL, the step dX, dL and SCRATCH. Scratch of one step, fully written before any
#: read: on the stack they were most of it (docs/embedded.md). newton_solve, without a
#: controller, keeps them as locals.
WORK = ("X", "L", "BX", "BL", "TX", "TL", "dX", "dL") + SCRATCH + KEPT + ("XR",)


def scratch(program: ir.Program) -> tuple[str, ...]:
    """SCRATCH of this program: with input limits the sweep carries the blocks through
    box_segment_tangent, whose own frame holds the tangent series (no da, db here)."""
    return tuple(n for n in SCRATCH if not (limited(program) and n in ("da", "db")))


def work(program: ir.Program) -> tuple[str, ...]:
    """WORK of this program (its scratch)."""
    return tuple(n for n in WORK if n not in SCRATCH or n in scratch(program))


def ms_state(program: ir.Program) -> tuple[Field, ...]:
    nodes = program.setting("nodes")
    return (Field(Var("node_x", (nodes, "NX"), doc="warm start: the node states shifted by Ts")),
            Field(Var("node_lam", (nodes, "NX"), doc="warm start: the node costates shifted by Ts")))


def ms_workspace(program: ir.Program) -> tuple[Field, ...]:
    """The workspace fields, last in the struct: a failed step leaves everything before
    them as it was (docs/api.md)."""
    var = {v.name: v for v in ms_locals(program)}
    return tuple(Field(Var("work_" + n, var[n].shape, var[n].dtype, doc="workspace of one step (scratch, any value between steps)"))
                 for n in work(program))


def _work(name: str) -> str:
    """A per-node block of controller_step: the controller's workspace field."""
    return "c.work_" + name if name in WORK else name


def ms_locals(program: ir.Program) -> tuple[Var, ...]:
    n, nodes = program.nx, program.setting("nodes")
    n2 = n * n
    blocks = tuple(Var(name, (nodes, "NX")) for name in ("X", "L", "dX", "dL", "TX", "TL", "BX", "BL"))
    blocks += (Var("XR", (program.setting("intervals") + 1, "NX")),)
    rel = (Var("RM", (nodes, n2)), Var("rv", (nodes, "NX")), Var("FM", (nodes, n2)), Var("fw", (nodes, "NX")),
           Var("WM", (nodes, n2)), Var("BM", (nodes, n2)), Var("jok", (), "int"))
    mats = tuple(Var(name, (n2,)) for name in ("eye", "zero", "sxa", "sla", "sxb", "slb", "Am", "Bm", "Cm",
                                                "Dm", "Pm", "Wm", "Ym", "Pk", "Fm", "jac", "A", "sx", "sl"))
    vecs = tuple(Var(name, NX) for name in ("xs", "ls", "zx", "zl", "zx1", "zl1", "ex", "el", "dxv", "dlv",
                                           "pv", "yv", "pk", "fv", "res", "g", "dlam", "dls", "mres",
                                           "ind", "dep", "nind", "rs", "r_end"))
    mj = jacobian_rows(program)
    low = (Var("la", (mj, "NX")), Var("lb", (mj, "NX")), Var("lc", (mj, "NU"))) if low_jacobian(program) else ()
    # the box (docs/limits.md): box_segment's constants and the held input's locals
    box = (Var("xs0", NX), Var("ls0", NX), Var("usum", NU), Var("length", ()),
           *(v for v in _limit_locals(program) if v.name in ("u_lo", "u_hi", "pone", "mone", "vs", "vt", "free",
                                                              "ubnd", "ih0", "il0"))) if limited(program) else ()
    return blocks + rel + mats + vecs + low + box + (
        Var("a", ("M1", "NX")), Var("b", ("M1", "NX")), Var("cs", M1),
        Var("da", (n2,)), Var("db", (n2,)),   # the blocks at the sub-interval's end (ir.at_point)
        Var("it", (), "long"), Var("nd", (), "int"), Var("kn", (), "int"), Var("gi", (), "int"), Var("ps", (), "int"), Var("blk", (), "int"),
        Var("seg", (), "int"), Var("ls_it", (), "int"), Var("st", (), "int"), Var("ok", (), "int"),
        Var("alpha", ()), Var("r2", ()), Var("r2t", ()), Var("d2", ()), Var("c2", ()), Var("lim", ()),
        Var("rbest", ()), Var("wd", ()))


def sub_interval(program: ir.Program, r: str, uref: str, tangent: bool, h="hsub") -> tuple:
    """One sub-interval from (xs, ls) with reference r: the series (algorithms.segment; with
    the tangent, both seed blocks (sxa, sla), (sxb, slb)), or with input limits the switched
    map of single shooting (box_segment: the series restarted at each switch of the active
    set), once per seed block from the same start, one call site. `h`: the sub-interval's
    length (the procedures' hsub: cold_start grow shortens it)."""
    if not limited(program):
        if not tangent:
            return tuple(segment(r, uref, False, h=h))
        return tuple(segment(r, uref, True, low=low_jacobian(program), seeds=(("sxa", "sla"), ("sxb", "slb")), h=h))
    length = Assign("length", h)
    if not tangent:
        return (length, Invoke(BOX, ("xs", "ls", r, uref, "length", *BOX_CONSTANTS, "usum")))
    seeds = (("sxa", "sla"), ("sxb", "slb"))

    def each(ops):
        return (If(Less("blk", Const(1.0)), ops(*seeds[0]), ops(*seeds[1])),)
    return (length, Copy("xs0", "xs"), Copy("ls0", "ls"), Loop("blk", Const(2.0), (
        Copy("xs", "xs0"), Copy("ls", "ls0"),
        *each(lambda sx, sl: (Copy("sx", sx), Copy("sl", sl))),
        Invoke(BOX_TANGENT, ("xs", "ls", "sx", "sl", r, uref, "length", *BOX_CONSTANTS)),
        *each(lambda sx, sl: (Copy(sx, "sx"), Copy(sl, "sl"))))))


def box_start(program: ir.Program) -> tuple:
    """The box's constants, once per procedure that shoots (nothing without limits)."""
    return (*newton_box_start(program), Fill("usum")) if limited(program) else ()


def pick(xr: str, node: str) -> tuple:
    """rs = the reference of sub-interval seg of node `node`'s segment: the midpoint mean of
    the sub-interval nodes node S + seg and node S + seg + 1 (S = segment_intervals), as
    single shooting's preview form; the simple form passes x_ref at every node, whose mean
    is x_ref exactly."""
    return (Assign("gi", node, Setting("segment_intervals"), "seg"), Row("rs", xr, "gi", mean=True))


def _end(xr: str) -> Row:
    """r_end = the terminal condition's reference, the last sub-interval node."""
    return Row("r_end", xr, Setting("intervals"))


def ms_merit(X: str, L: str, r: str, uref: str, out: str, nodes: int) -> tuple:
    """out = sum over nodes of |d_k|^2 plus |res|^2 at the end (no tangents)."""
    return (
        Assign(out, Const(0.0)),
        Fill("ex"), Fill("el"),  # set by node 0's pass before any use
        Loop("nd", Const(float(nodes)), (
            GetRow("zx", X, "nd"), GetRow("zl", L, "nd"),
            If(Not(Less("nd", Const(1.0))), (
                Axpy("dxv", "ex", Const(-1.0), "zx"), Axpy("dlv", "el", Const(-1.0), "zl"),
                Dot(out, "dxv", "dxv", add=True), Dot(out, "dlv", "dlv", add=True))),
            Copy("xs", "zx"), Copy("ls", "zl"),
            Invoke(MS_SHOOT, ("xs", "ls", r, uref, "hsub", "nd")),
            Copy("ex", "xs"), Copy("el", "ls"))),
        _end(r),
        Call("newton_residual", ("ex", "el", "r_end", "res")),
        Dot(out, "res", "res", add=True),
    )


def _node_residual(program: ir.Program) -> If:
    """A node's residual in the backward sweep (ms_sweep's and ms_chord's), r2 += its square:
    at the last node the terminal relation at T (z_N is phi_{N-1}(z_{N-1}), d = 0, P the
    terminal's), elsewhere the defect d_k = phi_k(z_k) - z_{k+1}."""
    terminal = (Fill("Pm"),) if program.setting("terminal") == "hard" else (Call("newton_qf", ("Pm",)),)
    return If(Less("nd", Const(1.0)), (
        Call("newton_residual", ("xs", "ls", "r_end", "res")),
        Dot("r2", "res", "res", add=True),
        *terminal,
        Fill("pv"), Axpy("pv", "pv", Const(-1.0), "res"),
        Fill("dxv"), Fill("dlv"),
    ), (
        Axpy("dxv", "xs", Const(-1.0), "zx1"),
        Axpy("dlv", "ls", Const(-1.0), "zl1"),
        Dot("r2", "dxv", "dxv", add=True), Dot("r2", "dlv", "dlv", add=True),
    ))


def ms_sweep(program: ir.Program, X: str, L: str, r: str, uref: str) -> tuple:
    """r2 = the merit at the nodes (X, L), and the Newton step (dX, dL) of the stacked
    system by the backward sweep and the forward pass; -3 when a node's (NX, NX) system is
    singular, -2 when the relations are not finite."""
    n, nodes = program.nx, program.setting("nodes")
    hard = program.setting("terminal") == "hard"
    # Phi_k = [[A, B], [C, D]] (dx, dlam at the segment's end by dx, dlam at its start); the
    # tangent blocks are direction-major (sxa[j NX + i] = d x_i / d x_j), so transposed. The
    # hard terminal's relation dx = S dlam + s is the weight's dlam = P dx + p with the roles
    # of x and lam swapped: A <-> D, B <-> C, d_x <-> d_lam.
    src = ("slb", "sla", "sxb", "sxa") if hard else ("sxa", "sxb", "sla", "slb")
    # Storage by liveness (the (NX, NX) blocks are most of the sweep's stack): each block
    # goes where the seed transposed before it was (A into Am), then W where the last seed
    # was, Y over D (read by W only), P_k over C (read by Y only), F over W (dead after the
    # solves); the hard terminal's jac and A after the sweep over Am and D.
    Am, Bm, Cm, Dm = "Am", src[0], src[1], src[2]
    Wm, Ym, Pk, Fm, jac, A = src[3], Dm, Cm, src[3], "Am", Dm
    blocks = tuple(zip((Am, Bm, Cm, Dm), src))
    dfree, ddep = ("dlv", "dxv") if hard else ("dxv", "dlv")
    back = (
        Assign("kn", "nd", Const(-1.0), Const(float(nodes - 1))),  # the node, from the last
        GetRow("zx", X, "nd", reverse=True), GetRow("zl", L, "nd", reverse=True),
        Copy("xs", "zx"), Copy("ls", "zl"),
        # the seeds (I, 0) and (0, I) written by the kernel of the constant blocks (no
        # copies of I and 0 kept over the sweep)
        Call("newton_start", ("sla", "sxa")), Call("newton_start", ("sxb", "slb")),
        Loop("seg", Setting("segment_intervals"), (*pick(r, "kn"), *sub_interval(program, "rs", uref, True))),
        *(Transpose(dst, src, n) for dst, src in blocks),
        _node_residual(program),
        # dlam_k = P_k dx_k + p_k from dlam_{k+1} = P dx_{k+1} + p and dz_{k+1} = Phi dz_k + d:
        # (D - P B) [P_k p_k] = [P A - C, P d_x + p - d_lam]
        MatMul(Wm, "Pm", Bm, n, add=Dm, sign=-1.0),
        PutRow("WM", Wm, "nd", reverse=True), PutRow("BM", Bm, "nd", reverse=True),
        MatMul(Ym, "Pm", Am, n), Axpy(Ym, Ym, Const(-1.0), Cm),
        MatMul("yv", "Pm", dfree, n, add="pv"), Axpy("yv", "yv", Const(-1.0), ddep),
        Solve(Pk, Wm, Ym, "st"),
        If(Flag("st"), (Return(-3),)),
        Solve("pk", Wm, "yv", "st"),
        If(Flag("st"), (Return(-3),)),
        # the forward pass's dx_{k+1} = (A + B P_k) dx_k + (B p_k + d_x)
        MatMul(Fm, Bm, Pk, n, add=Am),
        MatMul("fv", Bm, "pk", n, add=dfree),
        PutRow("RM", Pk, "nd", reverse=True), PutRow("rv", "pk", "nd", reverse=True),
        PutRow("FM", Fm, "nd", reverse=True), PutRow("fw", "fv", "nd", reverse=True),
        Copy("Pm", Pk), Copy("pv", "pk"),
        Copy("zx1", "zx"), Copy("zl1", "zl"),
    )
    first, forward = _ms_first_forward(program, Pk, Fm, jac, A)
    return (
        *box_start(program),
        Assign("r2", Const(0.0)), Assign("jok", Const(0.0)),
        # set by the first (last-node) pass before any use; zeroed so no compiler has to see it
        Fill("Pm"), Fill("pv"), Fill("zx1"), Fill("zl1"),
        Fill("RM"), Fill("rv"), Fill("FM"), Fill("fw"), Fill("dX"), Fill("dL"),  # written row by row
        Fill("WM"), Fill("BM"),
        _end(r),
        Loop("nd", Const(float(nodes)), back),
        If(Not(Finite(("RM", "rv", "FM", "fw"))), (Return(-2),)),
        Assign("jok", Const(1.0)),
        *first,
        forward,
    )


def ms_chord(program: ir.Program, X: str, L: str, r: str, uref: str) -> tuple:
    """r2 = the merit at the nodes (X, L), and the chord step (dX, dL): ms_sweep's backward
    sweep and forward pass on the relations P_k, F_k and the blocks W_k, B_k kept from the
    last full sweep (jacobian_reuse), with the defects at (X, L): no tangents, each node's
    segment integrated once. -3 where a kept W_k is singular."""
    n, nodes = program.nx, program.setting("nodes")
    hard = program.setting("terminal") == "hard"
    dfree, ddep = ("dlv", "dxv") if hard else ("dxv", "dlv")
    back = (
        Assign("kn", "nd", Const(-1.0), Const(float(nodes - 1))),  # the node, from the last
        GetRow("zx", X, "nd", reverse=True), GetRow("zl", L, "nd", reverse=True),
        Copy("xs", "zx"), Copy("ls", "zl"),
        Invoke(MS_SHOOT, ("xs", "ls", r, uref, "hsub", "kn")),
        _node_residual(program),
        MatMul("yv", "Pm", dfree, n, add="pv"), Axpy("yv", "yv", Const(-1.0), ddep),
        GetRow("Am", "WM", "nd", reverse=True), GetRow("sxa", "BM", "nd", reverse=True),
        Solve("pk", "Am", "yv", "st"),
        If(Flag("st"), (Return(-3),)),
        MatMul("fv", "sxa", "pk", n, add=dfree),
        PutRow("rv", "pk", "nd", reverse=True), PutRow("fw", "fv", "nd", reverse=True),
        GetRow("Pm", "RM", "nd", reverse=True), Copy("pv", "pk"),
        Copy("zx1", "zx"), Copy("zl1", "zl"),
    )
    first, forward = _ms_first_forward(program, "Am", "sxa", "sla", "sxb")
    return (
        Assign("r2", Const(0.0)),
        Fill("Pm"), Fill("pv"), Fill("zx1"), Fill("zl1"), Fill("dX"), Fill("dL"),
        _end(r),
        Loop("nd", Const(float(nodes)), back),
        If(Not(Finite(("rv", "fw"))), (Return(-2),)),
        *first,
        forward,
    )


def _ms_first_forward(program: ir.Program, Pk: str, Fm: str, jac: str, A: str) -> tuple:
    """The sweep's end: dz_0 from the relation at node 0, then the forward pass."""
    n, nodes = program.nx, program.setting("nodes")
    hard = program.setting("terminal") == "hard"
    if hard:
        # node 0: dx_0 = 0 = S_0 dlam_0 + s_0. S_0 is singular where a direction is
        # unreachable (the quaternion's norm, a yaw torque of 1e-9): the plain step when it is
        # at most 10 times longer than the damped least-squares one (as single shooting)
        first = (
            Assign("nd", Const(0.0)),
            GetRow(jac, "RM", "nd"), GetRow("res", "rv", "nd"),
            Invoke(NORMAL, (jac, "res", A, "g")),
            If(Not(Finite((A, "g"))), (Return(-2),)),
            Solve("dls", A, "g", "st"),
            If(Flag("st"), (Return(-3),)),
            Fill("mres"), Axpy("mres", "mres", Const(-1.0), "res"),
            Solve("dlam", jac, "mres", "st"),
            Dot("d2", "dlam", "dlam"), Dot("c2", "dls", "dls"),
            Assign("lim", "c2", Setting("step_ratio_limit")),
            If(Or(Flag("st"), Less("lim", "d2")), (Copy("ind", "dls"),), (Copy("ind", "dlam"),)),
        )
    else:
        first = (Fill("ind"),)  # dx_0 = 0
    forward = Loop("nd", Const(float(nodes)), (
        GetRow(Pk, "RM", "nd"), GetRow("pk", "rv", "nd"),
        MatMul("dep", Pk, "ind", n, add="pk"),
        *((If(Less("nd", Const(1.0)), (Fill("dep"),)),) if hard else ()),
        PutRow("dX", "dep" if hard else "ind", "nd"), PutRow("dL", "ind" if hard else "dep", "nd"),
        GetRow(Fm, "FM", "nd"), GetRow("fv", "fw", "nd"),
        MatMul("nind", Fm, "ind", n, add="fv"),
        Copy("ind", "nind"),
    ))
    return first, forward


#: multiple shooting's watchdog: full Newton steps that raise the merit accepted at most
#: this many times in a row (a doubling counter up to 2^3) before a return to the best nodes
WATCHDOG = 8.0


def ms_iteration(program: ir.Program, r: str, uref: str) -> tuple:
    """One Newton step on the nodes (X, L): the structured step, taken in full where it
    lowers the merit (every residual squared) or, non-monotone (a watchdog), up to three
    times in a row where it does not; otherwise a backtracking line search from the best
    nodes seen (BX, BL: merit rbest), halving alpha from 1. r2 is the merit at (X, L)
    afterwards; ms_best restores the best nodes at the end. Why: a large first step on the
    quaternion's singular map raises the costate defects before it converges (docs/newton.md).
    Returns 1 when the iterations should stop (no decrease at all, or converged)."""
    # one call site of ms_sweep (and so one copy of its frame in the step's stack bound,
    # emit/c.step_stack): the second pass sweeps again from the best nodes, only where the
    # full step was refused and the best nodes are not these
    sweep = (Invoke(MS_SWEEP, ("X", "L", r, uref, "hsub", "dX", "dL", "r2", *scratch(program), *KEPT), "st"),
             If(Less("st", Const(0.0)), (Return("st"),)))
    merit = Invoke(MS_MERIT, ("TX", "TL", r, uref, "hsub", "r2t"))
    # the chord step (jacobian_reuse): the step on the relations kept from the last full
    # sweep, taken only where the merit drops below chord_ratio of it (or chord_floor);
    # otherwise the full step below
    chord = (If(Flag("reuse"), (If(Flag("jok"), (
        Invoke(MS_CHORD, ("X", "L", r, uref, "hsub", "dX", "dL", "r2", *chord_args(program)), "st"),
        If(Not(Less("st", Const(0.0))), (
            Axpy("TX", "X", Const(1.0), "dX"), Axpy("TL", "L", Const(1.0), "dL"),
            merit,
            Assign("c2", "r2", Setting("chord_ratio")),
            If(Or(Less("r2t", "c2"), Less("r2t", Setting("chord_floor"))), (If(Less("r2t", "r2"), (
                Copy("X", "TX"), Copy("L", "TL"), Assign("r2", "r2t"),
                Copy("BX", "X"), Copy("BL", "L"), Assign("rbest", "r2"),
                If(Less("r2", Setting("converged_merit")), (Return(1),)),
                Return(0))),)),
        )),
    )),)),)
    return (Assign("nits", "nits", None, Const(1.0)),
        *chord,
        Loop("ps", Const(2.0), (
            *sweep,
            If(Less("ps", Const(1.0)), (
                If(Or(Less("it", Const(1.0)), Less("r2", "rbest")), (
                    Copy("BX", "X"), Copy("BL", "L"), Assign("rbest", "r2"), Assign("wd", Const(1.0)))),
                Assign("ok", Const(0.0)),
                Axpy("TX", "X", Const(1.0), "dX"), Axpy("TL", "L", Const(1.0), "dL"),
                merit,
                If(Less("r2t", "r2"), (Assign("ok", Const(1.0)),)),
                If(Not(Flag("ok")), (
                    If(Less("wd", Setting("watchdog")), (
                        If(Finite(("r2t",)), (Assign("ok", Const(1.0)), Assign("wd", "wd", Const(2.0)))),)),)),
                If(Flag("ok"), (Break(),)),
                # back to the best nodes (their step recomputed by the second pass), then the
                # monotone line search
                If(Not(Less("rbest", "r2")), (Break(),)),
                Copy("X", "BX"), Copy("L", "BL"),
            ), (Assign("wd", Setting("watchdog")),)))),
        If(Not(Flag("ok")), (
            Assign("alpha", Const(1.0)),
            Loop("ls_it", Setting("line_search_steps"), (
                Assign("nls", "nls", None, Const(1.0)),
                Axpy("TX", "X", "alpha", "dX"), Axpy("TL", "L", "alpha", "dL"),
                merit,
                If(Less("r2t", "r2"), (Assign("ok", Const(1.0)), Break())),
                Assign("alpha", "alpha", Setting("backtrack")),
            )))),
        # no decrease at all: the next iteration would repeat this one exactly (the
        # rounding floor of the merit, ~1e-29 for the hexacopter's 240 residuals)
        If(Not(Flag("ok")), (Return(1),)),
        Copy("X", "TX"), Copy("L", "TL"), Assign("r2", "r2t"),
        If(Less("r2", Setting("converged_merit")), (Return(1),)),
        Return(0),
    )


def ms_best(w=str) -> tuple:
    """After the iterations: the best nodes seen, where the watchdog left worse ones."""
    return (If(Less("rbest", "r2"), (Copy(w("X"), w("BX")), Copy(w("L"), w("BL")), Assign("r2", "rbest"))),)


def ms_cold_nodes(program: ir.Program, x0: str, lam: str, r: str, uref: str) -> tuple:
    """Nodes from one forward integration from (x0, lam), or constant nodes (x0, lam) where
    their merit is lower (or the forward nodes' is not finite). Why: the PMP flow is unstable
    forward (exp(rho T)), so from a guessed lam the forward nodes of a long horizon are far
    from the solution (GRAMPC's crane, T = 2 s, lam0 within 0.1 of 0: without the box the
    flow reaches 95 at 1.5 s; with it 30 Newton steps from them end at merit 5.9, u at the
    box's corners, or the Riccati sweep reaches 1e34 and is singular, the compile self-test's
    -3), while constant nodes cost only their defects and converge there; from a good lam (a
    warm start, a solution) the forward nodes' merit is the terminal residual alone and they
    are kept."""
    nodes = program.setting("nodes")
    return (
        Copy("xs", x0), Copy("ls", lam), Fill("X"), Fill("L"),
        Loop("nd", Const(float(nodes)), (
            PutRow("X", "xs", "nd"), PutRow("L", "ls", "nd"),
            Invoke(MS_SHOOT, ("xs", "ls", r, uref, "hsub", "nd")))),
        # their merit: the terminal residual at the flow's end (every defect is 0, each node
        # being its predecessor's segment end as ms_merit computes it)
        _end(r), Call("newton_residual", ("xs", "ls", "r_end", "res")),
        Dot("r2", "res", "res"),
        # the constant nodes' merit, without storing them: each segment from (x0, lam), its
        # defect to (x0, lam), the last one's terminal residual
        Assign("r2t", Const(0.0)),
        Loop("nd", Const(float(nodes)), (
            Copy("xs", x0), Copy("ls", lam),
            Invoke(MS_SHOOT, ("xs", "ls", r, uref, "hsub", "nd")),
            Assign("kn", "nd", None, Const(1.0)),
            If(Less("kn", Const(float(nodes))), (
                Axpy("dxv", "xs", Const(-1.0), x0), Axpy("dlv", "ls", Const(-1.0), lam),
                Dot("r2t", "dxv", "dxv", add=True), Dot("r2t", "dlv", "dlv", add=True)),
               (_end(r), Call("newton_residual", ("xs", "ls", "r_end", "res")),
                Dot("r2t", "res", "res", add=True))))),
        If(Or(Not(Finite(("r2",))), Less("r2t", "r2")), (
            Loop("nd", Const(float(nodes)), (PutRow("X", x0, "nd"), PutRow("L", lam, "nd"))),)),
    )


def _held_input(program: ir.Program) -> tuple:
    """u_new, the mean over [0, Ts] of the solution's u from (x_meas, cur) with node 0's
    first reference rs, and coef, u's series from t = 0. With the box as single shooting's
    newton_input: the mean piece by piece over the switches (box_segment over Ts), clamped
    against rounding; coef the first piece's series."""
    if not limited(program):
        return (Call("newton_series", ("x_meas", "cur", "rs", "c.u_ref", "a", "b", "coef")),
                Horner("u_new", "coef", Setting("sample_time"), mean=True))
    return (*box_start(program),
            Copy("xs", "x_meas"), Copy("ls", "cur"), Assign("length", Setting("sample_time")),
            Invoke(BOX, ("xs", "ls", "rs", "c.u_ref", "length", *BOX_CONSTANTS, "usum")),
            Fill("u_new"), Axpy("u_new", "u_new", Const(1.0 / program.setting("sample_time")), "usum"),
            Clamp("u_new", "u_lo", "u_hi"),
            Call("newton_control", ("x_meas", "cur", "c.u_ref", "vt")), *_free_and_bound("vt"),
            _by_name(program, "newton_series", {"x0": "x_meas", "lam0": "cur", "r": "rs", "uref": "c.u_ref",
                                                 "free": "free", "ubnd": "ubnd", "a": "a", "b": "b", "c": "coef",
                                                 "v": "vs"}))


def _shifted(program: ir.Program) -> tuple:
    """(xs, ls) = the node (zx, zl) carried over Ts (the warm start), with the reference rs;
    with the box over its switches."""
    if not limited(program):
        return (Call("newton_series", ("zx", "zl", "rs", "c.u_ref", "a", "b", "cs")),
                Horner("xs", "a", Setting("sample_time")), Horner("ls", "b", Setting("sample_time")))
    return (Copy("xs", "zx"), Copy("ls", "zl"), Assign("length", Setting("sample_time")),
            Invoke(BOX, ("xs", "ls", "rs", "c.u_ref", "length", *BOX_CONSTANTS, "usum")))


def ms_step(program: ir.Program, preview: bool = False) -> Procedure:
    """controller_step (the simple form: x_ref at every sub-interval node, in the workspace's
    XR) or controller_step_preview (x_ref the (INTERVALS + 1, NX) nodes), one body."""
    nodes = program.setting("nodes")
    w = _work
    xr = "x_ref" if preview else w("XR")
    body = (
        *(() if preview else _fill_nodes(program, "x_ref", w("XR"))),
        *step_length(program),
        If(Flag("c.started"), (
            # warm start: every node shifted by Ts along its own segment; x_0 measured
            Copy(w("X"), "c.node_x"), Copy(w("L"), "c.node_lam"),
            Assign("nd", Const(0.0)), PutRow(w("X"), "x_meas", "nd"),
            Assign("nit", Setting("newton_iterations")),
        ), (
            Invoke(MS_COLD, ("x_meas", "c.lam_next", xr, "c.u_ref", "hsub", w("X"), w("L"))),
            Assign("nit", Setting("first_iterations")),
        )),
        Assign("r2", Const(0.0)), Assign("rbest", Const(0.0)), Assign("wd", Const(1.0)),
        Assign("nits", Const(0.0)), Assign("nls", Const(0.0)),
        *reuse_flag(program),
        Copy(w("BX"), w("X")), Copy(w("BL"), w("L")),
        *_ms_iterations(program, "nit", xr, "c.u_ref", w),
        *ms_best(w),
        Assign("nd", Const(0.0)),
        GetRow("cur", w("L"), "nd"),
        Assign("seg", Const(0.0)), *pick(xr, "nd"),
        *_held_input(program),
        Fill(w("TX")), Fill(w("TL")),
        Loop("nd", Const(float(nodes)), (
            GetRow("zx", w("X"), "nd"), GetRow("zl", w("L"), "nd"),
            *pick(xr, "nd"),   # (seg = 0: the segment's first sub-interval)
            *_shifted(program),
            PutRow(w("TX"), "xs", "nd"), PutRow(w("TL"), "ls", "nd"))),
        Assign("nd", Const(0.0)),
        GetRow("next", w("TL"), "nd"),
        If(Not(Finite(("cur", "u_new", w("TX"), w("TL"), "r2", "coef"))), (Return(-2),)),
        Copy("c.lam", "cur"),
        Copy("c.lam_next", "next"),
        Copy("c.node_x", w("TX")),
        Copy("c.node_lam", w("TL")),
        *violation_ops(program),
        *commit_length(program),
        *commit_step(),
    )
    s = ir.Scope(ms_pool(program))
    s.arg("x_meas", NX), s.arg("x_ref", (program.setting("intervals") + 1, "NX") if preview else NX)
    s.arg("u", NU, "out")
    if preview:
        name, doc = "controller_step_preview", (
            "One sample of algorithm newton by multiple shooting, the preview form: as controller_step, "
            "with x_ref the reference at the INTERVALS + 1 sub-interval nodes t + j HORIZON / INTERVALS "
            "(row j); sub-interval k's running cost tracks the mean of nodes k and k + 1, the terminal "
            "condition node INTERVALS.")
    else:
        name, doc = "controller_step", (
            "One sample of algorithm newton by multiple shooting: newton_iterations structured Newton "
            "steps on the node values of the tracking TPBVP from x_meas to the target x_ref, "
            "warm-started from the nodes shifted by Ts; returns the mean over the next Ts of the "
            "solution's input.")
    return s.procedure(name, doc, body, state="write", codes=NEWTON_CODES)


def ms_solve(program: ir.Program, preview: bool = False) -> Procedure:
    xr = "x_ref" if preview else "XR"
    body = (
        If(Less("iterations", Const(0.0)), (Return(-1),)),
        If(Present("lam_start"), (Copy("cur", "lam_start"),), (Fill("cur"),)),
        *(() if preview else _fill_nodes(program, "x_ref", "XR")),
        Assign("hsub", Setting("sub_interval")),
        Invoke(MS_COLD, ("x0", "cur", xr, "u_ref", "hsub", "X", "L")),
        Assign("r2", Const(0.0)), Assign("rbest", Const(0.0)), Assign("wd", Const(1.0)),
        Assign("nits", Const(0.0)), Assign("nls", Const(0.0)),
        Copy("BX", "X"), Copy("BL", "L"),
        # ms_iterate's scratch (the controller's workspace in the step), written before read
        *(Fill(n) for n in ("TX", "TL", "dX", "dL", *scratch(program), "WM", "BM")),
        Assign("jok", Const(0.0)), Assign("reuse", Const(0.0)),  # newton_solve: Newton's own steps
        *_ms_iterations(program, "iterations", xr, "u_ref"),
        *ms_best(),
        Invoke(MS_MERIT, ("X", "L", xr, "u_ref", "hsub", "r2")),
        Assign("nd", Const(0.0)),
        GetRow("cur", "L", "nd"),
        If(Not(Finite(("cur", "r2"))), (Return(-2),)),
        Copy("lam", "cur"),
        Assign("residual", "r2"),
        Return(0),
    )
    s = ir.Scope(ms_pool(program))
    s.arg("x0", NX), s.arg("x_ref", (program.setting("intervals") + 1, "NX") if preview else NX), s.arg("u_ref", NU)
    s.arg("lam_start", NX, optional=True), s.arg("iterations", (), dtype="long")
    s.arg("lam", NX, "out"), s.arg("residual", (), "out")
    doc = ("The tracking TPBVP from x0 to x_ref over the horizon by multiple shooting: "
           "nodes from a forward integration from lam_start (zeros if NULL), then `iterations` structured "
           "Newton steps; lam the solution's lam0, *residual the merit (every continuity defect and the "
           "terminal residual, squared) at the nodes.")
    if preview:
        doc += (" Preview form: x_ref the reference at the INTERVALS + 1 sub-interval nodes "
                "(as controller_step_preview).")
    return s.procedure("newton_solve_preview" if preview else "newton_solve", doc, body,
                       codes=((-1, "bad input"), (-2, "non-finite result"), (-3, "singular Newton system")))


MS_SHOOT, MS_MERIT, MS_SWEEP, MS_ITERATE, MS_COLD = "ms_shoot", "ms_merit", "ms_sweep", "ms_iterate", "ms_cold"
MS_CHORD = "ms_chord"


def ms_pool(program: ir.Program) -> tuple[Var, ...]:
    """Every variable the multiple-shooting procedures use; each takes what it mentions."""
    return ms_locals(program) + (Var("reuse", (), "int"), Var("cur", NX), Var("u_new", NU), Var("next", NX), Var("coef", M1),
                                 Var("nit", (), "long"), Var("tol2", ()), *COUNTERS, Var("code", (), "int"),
                                 Var("viol", (1,)), Var("vone", (1,)), Var("hsub", ()))   # (violation_ops)


def _ms_iterations(program: ir.Program, count: str, r: str, uref: str, w=str) -> tuple:
    return (Loop("it", count, (
        Invoke(MS_ITERATE, (w("X"), w("L"), w("BX"), w("BL"), "rbest", "wd", "r2", "it", r, uref, "hsub", "nits", "nls",
                            *map(w, ("TX", "TL", "dX", "dL", *scratch(program), *KEPT)), "reuse"), "code"),
        If(Less("code", Const(0.0)), (Return("code"),)),
        If(Flag("code"), (Break(),)))),)


def ms_subroutines(program: ir.Program) -> tuple[Procedure, ...]:
    """Multiple shooting's subroutines, callees first."""
    nodes = program.setting("nodes")
    pool = ms_pool(program)
    blk = (nodes, "NX")
    ref = [(Var("xr", (program.setting("intervals") + 1, "NX")), "in"), (Var("uref", NU), "in"), (Var("hsub", ()), "in")]
    shoot = subroutine(MS_SHOOT, "(xs, ls) carried over the segment of node kn (segment_intervals "
                       "sub-intervals; the reference xr at the sub-interval nodes).",
                       [(Var("xs", NX), "inout"), (Var("ls", NX), "inout"), *ref, (Var("kn", (), "int"), "in")],
                       (*box_start(program),
                        Loop("seg", Setting("segment_intervals"), (*pick("xr", "kn"),
                                                                   *sub_interval(program, "rs", "uref", False))),
                        Return(0)), pool)
    merit = subroutine(MS_MERIT, ms_merit.__doc__, [(Var("X", blk), "in"), (Var("L", blk), "in"), *ref,
                                                    (Var("r2", ()), "out")],
                       (*ms_merit("X", "L", "xr", "uref", "r2", nodes), Return(0)), pool)
    shape = {v.name: v.shape for v in pool}
    scratch_args = [(Var(n, shape[n]), "inout") for n in scratch(program)]
    var = {v.name: v for v in pool}
    kept = [(Var(n, shape[n], var[n].dtype), "inout") for n in KEPT]
    sweep = subroutine(MS_SWEEP, ms_sweep.__doc__, [(Var("X", blk), "in"), (Var("L", blk), "in"), *ref,
                                                    (Var("dX", blk), "out"), (Var("dL", blk), "out"),
                                                    (Var("r2", ()), "out"), *scratch_args, *kept],
                       (*ms_sweep(program, "X", "L", "xr", "uref"), Return(0)), pool)
    chord = subroutine(MS_CHORD, ms_chord.__doc__, [(Var("X", blk), "in"), (Var("L", blk), "in"), *ref,
                                                    (Var("dX", blk), "out"), (Var("dL", blk), "out"),
                                                    (Var("r2", ()), "out"),
                                                    *((Var(n, shape[n]), "inout") for n in chord_args(program))],
                       (*ms_chord(program, "X", "L", "xr", "uref"), Return(0)), pool)
    iterate = subroutine(MS_ITERATE, ms_iteration.__doc__, [
        (Var("X", blk), "inout"), (Var("L", blk), "inout"), (Var("BX", blk), "inout"), (Var("BL", blk), "inout"),
        (Var("rbest", ()), "inout"), (Var("wd", ()), "inout"), (Var("r2", ()), "out"), (Var("it", (), "long"), "in"),
        *ref, (Var("nits", (), "int"), "inout"), (Var("nls", (), "int"), "inout"),
        *((Var(n, blk), "inout") for n in ("TX", "TL", "dX", "dL")), *scratch_args, *kept,
        (Var("reuse", (), "int"), "in")],
        ms_iteration(program, "xr", "uref"), pool)
    cold = subroutine(MS_COLD, ms_cold_nodes.__doc__, [(Var("x0", NX), "in"), (Var("lam", NX), "in"), *ref,
                                                      (Var("X", blk), "out"), (Var("L", blk), "out")],
                      (*ms_cold_nodes(program, "x0", "lam", "xr", "uref"), Return(0)), pool)
    hard = program.setting("terminal") == "hard"  # (the weight terminal's sweep needs no normal equations)
    box = (box_procedure(program, False), box_procedure(program, True)) if limited(program) else ()
    return box + (shoot, merit) + ((normal_procedure(program),) if hard else ()) + (sweep, chord, iterate, cold)
