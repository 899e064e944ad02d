"""The paper's algorithms, each written once as IR procedures (ir.Procedure).

interp executes these, the C and Python printers render them, the templates only frame
them (header, struct, wrappers, docs). An algorithm is a pair (state fields, step
statements); `attach` adds the controller state and every procedure to a Program.

* Algorithm 3 (``simplified``): lam <- lam + mu M(x_o) Q_f (x - x_ref), u = -R^-1 G~^T(x) lam,
  held for Ts.
* Algorithm 2 (``series``): the same update, then the power series of u(t) over the
  sample from (x, lam); the held input is its mean over [0, Ts], `input_at(t)` the series.
* Algorithm 1 (``offline_init``): gradient descent on the series map phi(lam) = x(Ts).

With input limits (spec section ``constraints``, docs/limits.md) every input a step or
`input_at` returns is the minimiser of the Hamiltonian over the box (`project`): the clamp
of the unconstrained u* for a diagonal R, the exact R-metric projection (`ir.ProjectBox`)
for a full one. Anti-windup is conditional integration (`anti_windup_descent`): the part
of the descent step that would push an input already at or beyond its bound further out
is dropped before lam integrates it.

The sign of the update is corrected (docs/api.md section 5): since dx_f/dlam ~ -Ts M,
grad J ~ -2 Ts M Q_f (x_f - x_ref), so lam moves by +mu d; the paper's "lam - mu grad J"
pushes the state away from the reference.
"""

from __future__ import annotations

import dataclasses

from . import ir
from .ir import (SPD, Arg, Assign, Axpy, BoxCheck, Break, Call, Choose, Clamp, Const, Copy, Dot,
                 Field, Fill, Finite, Flag, Freeze, GetRow, Horner, If, Less, Loop, MatMul, Not, Or,
                 Invoke, Present, Procedure, ProjectBox, PutRow, Return, Row, Setting, Solve, Transpose, Var)

NX, NU, M1 = ("NX",), ("NU",), ("M1", "NU")

# Fields every controller has, in struct order; an algorithm appends its own after `u`.
BASE_STATE = (
    Field(Var("lam", NX, doc="costate, updated by every step")),
    Field(Var("x_prev", NX, doc="previous measurement x_o")),
    Field(Var("u", NU, doc="input returned by the last step")),
)
TAIL_STATE = (
    Field(Var("step_size", (), doc="mu, initialised to the spec's step_size"), tunable=True),
    Field(Var("started", (), "int", doc="0 until the first successful step")),
)

STEP_CODES = ((-1, "bad input (NULL or non-finite)"),
              (-2, "non-finite result (step_size too large?)"))


def call(program: ir.Program, kernel: str, *args: str, theta: str = "c.theta") -> Call:
    """Call `kernel` with `args` (its declared inputs, then outputs, in order), passing
    `theta` where the kernel declares the runtime-parameter coefficients."""
    k = program.kernel(kernel)
    slots = [t.name == "theta" for t in k.inputs] + [False] * len(k.outputs)
    given = iter(args)
    full = tuple(theta if is_theta else next(given) for is_theta in slots)
    if next(given, None) is not None:
        raise ValueError(f"{kernel}: too many arguments")
    return Call(kernel, full)


# --- input limits -------------------------------------------------------------------

def limited(program: ir.Program) -> bool:
    return bool(program.limits)


def _has(program: ir.Program, kernel: str) -> bool:
    try:
        program.kernel(kernel)
        return True
    except KeyError:
        return False


def limit_locals(program: ir.Program) -> tuple[Var, ...]:
    """The locals `project` and `anti_windup_descent` use (u_lo, u_hi, and R for a full R)."""
    if not limited(program):
        return ()
    out = (Var("u_lo", NU), Var("u_hi", NU))
    return out + ((Var("r", ("NU", "NU")),) if _has(program, "input_weight") else ())


def load_limits(program: ir.Program) -> tuple:
    """u_lo, u_hi (and r) from the program's constants; once per procedure, first."""
    if not limited(program):
        return ()
    ops = (call(program, "limits", "u_lo", "u_hi"),)
    return ops + ((call(program, "input_weight", "r"),) if _has(program, "input_weight") else ())


def project(program: ir.Program, dst: str, src: str) -> tuple:
    """dst = the minimiser of H over the box given src, the unconstrained u* (dst may be
    src for a diagonal R). H(u) = H(u*) + 1/2 (u - u*)^T R (u - u*), so this is the
    R-metric projection of u* on the box: the clamp when R is diagonal, `ProjectBox`
    otherwise. Needs `load_limits` before it. Newton's shooting map can call this per
    sub-interval the same way."""
    if not limited(program):
        return () if dst == src else (Copy(dst, src),)
    if _has(program, "input_weight"):
        if dst == src:
            raise ValueError("project: a full R needs dst != src")
        return (ProjectBox(dst, src, "r", "u_lo", "u_hi"),)
    return ((Copy(dst, src),) if dst != src else ()) + (Clamp(dst, "u_lo", "u_hi"),)


def anti_windup_descent(program: ir.Program, x_o: str, x_meas: str, x_ref: str, d: str) -> tuple:
    """d = the descent step with conditional integration. In input coordinates the step is
    z = R^-1 G~^T(x_o) Q_f (x_meas - x_ref) (d = G~(x_o) z); lam += mu d moves the
    unconstrained input v = -R^-1 G~^T(x) lam by mu dv, dv = -R^-1 G~^T(x) d. Entries of z
    whose input is at or beyond a bound (v at x_meas from the current lam) with dv
    pushing it further out are zeroed (`Freeze`) and d rebuilt from the rest; lam then
    integrates nothing along the saturated directions (docs/limits.md has the linearised
    argument). Locals: z, v, dv (NU)."""
    return (call(program, "input_descent", x_o, x_meas, x_ref, "z"),
            call(program, "lift", x_o, "z", d),
            call(program, "control", x_meas, "c.lam", "v"),
            call(program, "control", x_meas, d, "dv"),
            Freeze("z", "v", "dv", "u_lo", "u_hi"),
            call(program, "lift", x_o, "z", d))


def _simplified_input(program: ir.Program):
    """Algorithm 3: u = -R^-1 G~^T(x) lam, held for Ts (over the box: its projection)."""
    if limited(program):
        locals_ = (Var("u_free", NU),)
        ops = (call(program, "control", "x_meas", "lam_new", "u_free"), *project(program, "u_new", "u_free"))
    else:
        locals_ = ()
        ops = (call(program, "control", "x_meas", "lam_new", "u_new"),)
    return (), locals_, ops, (), (Copy("u", "c.u"),)


def _series_input(program: ir.Program):
    """Algorithm 2: u(t) = sum_k coef[k] t^k over [0, Ts]; hold its mean
    sum_k coef[k] Ts^k / (k + 1). Over a box: the projection of the mean is held, and
    input_at projects u(t) (both inside the box; the mean of the projected series would
    need quadrature)."""
    fields = (Field(Var("coef", M1, doc="series of u(t) over the current sample")),)
    locals_ = (Var("a", ("M1", "NX")), Var("b", ("M1", "NX")), Var("coef", M1))
    name = program.series.name
    if limited(program):
        locals_ += (Var("u_free", NU),)
        ops = (call(program, name, "x_meas", "lam_new", "a", "b", "coef"),
               Horner("u_free", "coef", Setting("sample_time"), mean=True), *project(program, "u_new", "u_free"))
        at = (*load_limits(program), Horner("u_free", "c.coef", "t"), *project(program, "u", "u_free"))
    else:
        ops = (call(program, name, "x_meas", "lam_new", "a", "b", "coef"),
               Horner("u_new", "coef", Setting("sample_time"), mean=True))
        at = (Horner("u", "c.coef", "t"),)
    return fields, locals_, ops, (Copy("c.coef", "coef"),), at


#: algorithm -> its input rule, returning (extra state fields, extra locals of the step,
#: statements from lam_new to u_new, extra commits, input_at statements). Adding an
#: algorithm: a rule here, its name in model.ALGORITHMS, a line in docs/spec-format.md.
INPUT_RULES = {"simplified": _simplified_input, "series": _series_input}

#: How the generated docs describe each algorithm: (the controller, input_at).
DESCRIPTIONS = {"simplified": ("Algorithm 3: input held constant", "constant: the held input"),
                "series": ("Algorithm 2: series input", "the series"),
                "newton": ("the tracking TPBVP over the horizon by Newton, docs/newton.md",
                           "the series of the solution's input")}


PARAMETER_STATE = (
    Field(Var("p", ("NP",), doc="runtime parameters (PARAMETER_NAMES order); set_parameters")),
    Field(Var("theta", ("NTH",), doc="coefficients that depend on them, computed when they are set")),
)


def state(program: ir.Program) -> tuple[Field, ...]:
    extra = INPUT_RULES[program.algorithm](program)[0]
    return BASE_STATE + extra + TAIL_STATE + (PARAMETER_STATE if program.parameters else ())


def controller_init(program: ir.Program, fields: tuple[Field, ...]) -> Procedure:
    """lam from lam0 (zeros when NULL/None), every other field zero, step_size the spec's,
    runtime parameters the spec's values and theta computed from them."""
    body: list = [If(Present("lam0"), (Copy("c.lam", "lam0"),), (Fill("c.lam"),))]
    locals_: tuple = ()
    for f in fields:
        v = f.var
        if v.name in ("lam", "theta"):
            continue
        if v.name == "p":
            body += [Fill("c.p", values=tuple(val for _, val in program.parameters)),
                     call(program, "parameters", "c.p", "c.theta", "r")]
            locals_ = (Var("r", ("NU", "NU")),)
            continue
        if v.shape == () and v.name in dict(program.settings):  # a tunable setting
            body.append(Assign("c." + v.name, Setting(v.name)))
        elif v.shape == ():
            body.append(Assign("c." + v.name, Const(0.0)))
        else:
            body.append(Fill("c." + v.name))
    body.append(Return(0))
    return Procedure("controller_init", "Start the controller from lam0 (zeros if NULL).",
                     (Arg(Var("lam0", NX), optional=True),), locals_, tuple(body), state="write",
                     codes=((-1, "bad input (NULL or non-finite)"),))


def controller_step(program: ir.Program) -> Procedure:
    _, locals_, input_ops, commit, _ = INPUT_RULES[program.algorithm](program)
    descent: tuple = (call(program, "descent", "x_o", "x_meas", "x_ref", "d"),)
    if limited(program) and program.limits[2]:
        descent = anti_windup_descent(program, "x_o", "x_meas", "x_ref", "d")
        locals_ += (Var("z", NU), Var("v", NU), Var("dv", NU))
    locals_ += limit_locals(program)
    body = (
        *load_limits(program),
        # M is evaluated at the previous measurement x_o (the current one on the first call).
        Choose("x_o", Flag("c.started"), "c.x_prev", "x_meas"),
        *descent,
        # lam <- lam + mu M(x_o) Q_f (x_f - x_ref), the sign corrected.
        Axpy("lam_new", "c.lam", "c.step_size", "d"),
        *input_ops,
        # an overflow anywhere (u_free too: the box would clamp an infinite input back to
        # a finite one) fails the step, the controller unchanged
        If(Not(Finite(("lam_new", "u_new") + (("u_free",) if limited(program) else ()))), (Return(-2),)),
        Copy("c.lam", "lam_new"),
        Copy("c.x_prev", "x_meas"),
        Copy("c.u", "u_new"),
        *commit,
        Assign("c.started", Const(1.0)),
        Copy("u", "u_new"),
        Return(0),
    )
    return Procedure(
        "controller_step", f"One sample ({DESCRIPTIONS[program.algorithm][0]}): update lam from "
        "the measurement and this instant's reference, and return the input to hold for the next Ts.",
        (Arg(Var("x_meas", NX)), Arg(Var("x_ref", NX)), Arg(Var("u", NU), "out")),
        (Var("d", NX), Var("lam_new", NX), Var("u_new", NU)) + locals_, body, state="write",
        codes=STEP_CODES)


def controller_input_at(program: ir.Program) -> Procedure:
    ops = INPUT_RULES[program.algorithm](program)[4]
    locals_ = ()
    if limited(program) and program.algorithm == "series":
        locals_ = limit_locals(program) + (Var("u_free", NU),)
    return Procedure(
        "controller_input_at", f"u(t) for t in [0, Ts] after the last step "
        f"({DESCRIPTIONS[program.algorithm][1]}).",
        (Arg(Var("t", ())), Arg(Var("u", NU), "out")), locals_,
        (If(Not(Flag("c.started")), (Return(-1),)), *ops, Return(0)), state="read",
        codes=((-1, "no step has been taken yet"),))


def offline_init(program: ir.Program) -> Procedure:
    """Algorithm 1 from lam_start (zeros if absent). 0 converged; 1 not converged (or
    diverged: the last finite iterate is returned); -1 bad input."""
    body = (
        If(Or(Less("tolerance", Const(0.0)), Less("max_iterations", Const(0.0))), (Return(-1),)),
        If(Present("lam_start"), (Copy("cur", "lam_start"),), (Fill("cur"),)),
        Assign("status", Const(1.0)),
        Assign("tol2", "tolerance", "tolerance"),
        Loop("it", "max_iterations", (
            call(program, program.series.name, "x0", "cur", "a", "b", "cs", theta="theta"),
            Horner("x_f", "a", Setting("sample_time")),
            call(program, "descent", "x0", "x_f", "x_target", "d", theta="theta"),
            Dot("norm2", "d", "d"),
            If(Not(Finite(("norm2",))), (Break(),)),  # diverged: keep the last finite iterate
            If(Less("norm2", "tol2"), (Assign("status", Const(0.0)), Break())),
            Axpy("cur", "cur", "step_size", "d"),
        )),
        Copy("lam", "cur"),
        If(Present("iterations"), (Assign("iterations", "it"),)),
        If(Flag("status"), (Return(1),)),
        Return(0),
    )
    # With runtime parameters it takes their coefficients theta (c->theta of a controller;
    # the frame's offline_init_ex passes the spec's), without it is offline_init_ex itself.
    theta_arg = (Arg(Var("theta", ("NTH",))),) if program.parameters else ()
    return Procedure(
        "offline_init_theta" if program.parameters else "offline_init_ex",
        "Algorithm 1: gradient descent on the series map phi from lam_start (zeros "
        "if NULL), at most max_iterations updates; *iterations (if not NULL) the updates done. "
        "Where M(x0) is rank-deficient the part of lam in its null space keeps its start value.",
        (Arg(Var("x0", NX)), Arg(Var("x_target", NX)), Arg(Var("lam_start", NX), optional=True),
         Arg(Var("step_size", ())), Arg(Var("tolerance", ())), Arg(Var("max_iterations", (), "long")),
         *theta_arg, Arg(Var("lam", NX), "out"), Arg(Var("iterations", (), "long"), "out", optional=True)),
        (Var("cur", NX), Var("a", ("M1", "NX")), Var("b", ("M1", "NX")), Var("cs", M1),
         Var("x_f", NX), Var("d", NX), Var("norm2", ()), Var("tol2", ()), Var("it", (), "long"),
         Var("status", (), "int")),
        body, codes=((-1, "bad input"), (1, "not converged (or diverged): lam is the last finite iterate")))


# ---------------------------------------------------------------------------------------
# Algorithm newton (docs/newton.md): the tracking TPBVP over the horizon T per sample, by
# Newton on the series shooting map lam0 -> res(x(T), lam(T)), warm-started.

NEWTON_STATE = (
    Field(Var("coef", M1, doc="series of u(t) over the current sample")),
    Field(Var("lam_next", NX, doc="warm start of the next step: lam(Ts) of the last solution")),
    Field(Var("u_ref", NU, doc="input offset of the tracking cost (cost.u_ref)"), tunable=True),
    Field(Var("residual", (), doc="squared norm of the terminal residual after the last step")),
    Field(Var("iterations", (), "int", doc="Newton iterations the last step ran")),
    Field(Var("line_search_steps", (), "int", doc="trial points of the line search in the last step")),
)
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


def convergence_verdict() -> tuple:
    """The end of a newton step, after its state is committed: the counters, then 1 where
    sqrt(r2) > residual_tolerance (r2 the squared residual, or multiple shooting's merit)."""
    return (Assign("c.iterations", "nits"), Assign("c.line_search_steps", "nls"),
            Assign("tol2", Setting("residual_tolerance"), Setting("residual_tolerance")),
            If(Less("tol2", "r2"), (Return(NOT_CONVERGED),)))


def jacobian_rows(program: ir.Program) -> int:
    """Coefficient rows of the tangent block's series: jacobian_order + 1."""
    return program.kernel("newton_tangent").order + 1


def newton_locals(program: ir.Program) -> tuple[Var, ...]:
    n2 = program.nx * program.nx
    mj = jacobian_rows(program)
    low = mj != program.series_order + 1
    jac_series = (Var("ja", (mj, "NX")), Var("jb", (mj, "NX")), Var("jc", (mj, "NU"))) if low else ()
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
    return limit_locals(program) + (
        Var("vs", M1), Var("dvs", ("M1", program.nx * program.nu)), Var("vt", NU),
        Var("free", NU), Var("ubnd", NU), Var("ih", NU), Var("il", NU), Var("ih0", NU), Var("il0", NU),
        Var("dih", NU), Var("pone", NU), Var("mone", NU),
        Var("rem", ()), Var("tp", ()), Var("ta", ()), Var("tb", ()), Var("tm", ()), Var("dt", ()),
        Var("chg", ()), Var("chg2", ()), Var("sw", (), "int"),
        Var("pc", (), "long"), Var("sq", (), "long"), Var("bi", (), "long"))


def newton_box_start(program: ir.Program) -> tuple:
    """Once per procedure, before any shooting: the box and the +-1 vectors `_side` uses."""
    if not limited(program):
        return ()
    # the kernel called without theta: bind_theta passes c.theta or newton_solve_theta's theta
    return (Call("limits", ("u_lo", "u_hi")), Fill("pone", 1.0), Fill("mone", -1.0))


def _side(v: str, ih: str, il: str) -> tuple:
    """Where v lies against the box, as two indicators: ih = 1 where v < hi, il = 1 where
    v > lo (`Freeze` of a vector of ones: it zeroes where v is at or beyond hi and the
    change is +1, or at or below lo and the change is -1). The pair changes exactly when
    an input enters or leaves its bound."""
    return (Fill(ih, 1.0), Freeze(ih, v, "pone", "u_lo", "u_hi"),
            Fill(il, 1.0), Freeze(il, v, "mone", "u_lo", "u_hi"))


def _active_set(v: str) -> tuple:
    """The active set where the unconstrained minimiser is v: ih0, il0 (`_side`), free = 1
    inside the box (ih0 and il0), ubnd = the clamp of v (a saturated input's bound, exact)."""
    return _side(v, "ih0", "il0")[2:] + _free_and_bound(v)


def _free_and_bound(v: str) -> tuple:
    """free, ubnd of `_active_set` (ih0 with them; il0 is only the switch search's)."""
    return _side(v, "ih0", "il0")[:2] + (Copy("free", "ih0"), Freeze("free", v, "mone", "u_lo", "u_hi"),
                                          Copy("ubnd", v), Clamp("ubnd", "u_lo", "u_hi"))


def _changed(t) -> tuple:
    """chg > 0 iff the active set of v(t) (the unconstrained series vs at t) differs from
    the piece's (ih0, il0)."""
    return (Horner("vt", "vs", t), *_side("vt", "ih", "il"),
            Axpy("dih", "ih", Const(-1.0), "ih0"), Dot("chg", "dih", "dih"),
            Axpy("dih", "il", Const(-1.0), "il0"), Dot("chg2", "dih", "dih"),
            Assign("chg", "chg", None, "chg2"))


def _by_name(program: ir.Program, kernel: str, names: dict) -> Call:
    """A call of `kernel` with its declared tensors named through `names` (theta left out:
    bind_theta passes it)."""
    k = program.kernel(kernel)
    return Call(kernel, tuple(names[t.name] for t in k.inputs + k.outputs if t.name != "theta"))


def subroutine(name: str, doc: str, args, body, pool, state: str = "none", codes=()) -> Procedure:
    """An internal procedure: `args` (Var, intent) pairs, its locals the variables of
    `pool` the body mentions and the arguments do not name."""
    body = tuple(body)
    names = {v.name for v, _ in args}
    return Procedure(name, doc, tuple(Arg(v, intent) for v, intent in args),
                     tuple(v for v in _only_used(pool, body) if v.name not in names), body,
                     state=state, codes=codes, internal=True)


def box_segment(program: ir.Program, tangent: bool) -> tuple:
    """One sub-interval with input limits (docs/limits.md, newton), from (xs, ls) (and the
    tangent block sx, sl) over `length`: the series is only piecewise analytic, so it is
    split at the switching times. The active set is decided at the start (the clamp of the
    unconstrained v = u_ref - R^-1 G~^T lam: an input beyond its bound is saturated there,
    a constant, the rest free), the series runs with it (kernel inputs free, ubnd), and
    its unconstrained input series vs is sampled at switch_samples points for the first
    change of the active set, located by switch_bisections halvings; the series restarts
    there (from the Horner values, with the active set of v at that point), at most
    `switches` times per segment, then the last active set holds to the end. u*(t) is
    continuous across a switch, so the chained tangent block needs no jump term; a
    saturated input's tangent is 0. Without the tangent, usum accumulates the integral of
    u over the segment (the held input of newton_step)."""
    names = {"x0": "xs", "lam0": "ls", "r": "r", "uref": "uref", "free": "free", "ubnd": "ubnd",
             "dx0": "sx", "dlam0": "sl", "a": "a", "b": "b", "c": "cs", "v": "vs",
             "da": "da", "db": "db", "dc": "dcs", "dv": "dvs"}
    piece = [_by_name(program, "newton_tangent" if tangent else "newton_series", names)]
    piece += [
        Assign("tp", "rem"),
        Assign("sw", Const(0.0)),
        # tb before the branch: read after it only when sw is set, but gcc -O2 cannot always
        # see that (-Werror=maybe-uninitialized, depending on what it inlines)
        Assign("tb", Const(0.0)),
        If(Less("pc", Setting("switches")), (
            # first sample at which the active set differs, then bisection on [ta, tb]
            Assign("dt", "rem", Const(1.0 / program.setting("switch_samples"))),
            Loop("sq", Setting("switch_samples"), (
                Assign("ta", "tb"),
                Assign("tb", "dt", None, "tb"),
                *_changed("tb"),
                If(Less(Const(0.0), "chg"), (Assign("sw", Const(1.0)), Break())),
            )),
            If(Flag("sw"), (
                Loop("bi", Setting("switch_bisections"), (
                    Assign("tm", "ta", Const(0.5)),
                    Assign("tm", "tb", Const(0.5), "tm"),
                    *_changed("tm"),
                    If(Less(Const(0.0), "chg"), (Assign("tb", "tm"),), (Assign("ta", "tm"),)),
                )),
                Assign("tp", "tb"),
            )),
        )),
        Horner("xs", "a", "tp"), Horner("ls", "b", "tp"),
    ]
    if tangent:
        piece += [Horner("sx", "da", "tp"), Horner("sl", "db", "tp")]
    else:
        piece += [Horner("um", "cs", "tp", mean=True), Axpy("usum", "usum", "tp", "um")]
    piece += [
        If(Not(Flag("sw")), (Break(),)),
        # restart at tb with the active set of v there (on the far side of the switch)
        Horner("vt", "vs", "tb"), *_active_set("vt"),
        Assign("rem", "tb", Const(-1.0), "rem"),
    ]
    return (*newton_box_start(program), Assign("rem", "length"),
            Call("newton_control", ("xs", "ls", "uref", "vt")), *_active_set("vt"),
            Loop("pc", Setting("pieces"), tuple(piece)), Return(0))


def segment(r: str, uref: str, tangent: bool, keep: tuple | None = None, low: bool = False,
            seeds: tuple = (("sx", "sl"),)) -> list:
    """The ops of one sub-interval from (xs, ls) (and the tangent block sx, sl), with the
    running cost's reference r over it: the series (with the tangent, one call of the
    fused kernel gives both; `low`: the Jacobian at a lower order, jacobian_order, so the
    primal series is a call of its own), then xs, ls (sx, sl) at its end. `keep` = (coef,
    next): the first sub-interval's u series and lam(Ts), what the step applies and
    warm-starts from, so the accepted point needs no shooting of its own. `seeds`: the
    tangent blocks carried (multiple shooting: (sxa, sla) and (sxb, slb), 2 NX directions;
    the fused kernel once per block, the primal series recomputed alike)."""
    series = Call("newton_series", ("xs", "ls", r, uref, "a", "b", "cs"))
    if tangent and len(seeds) > 1:
        h = Setting("sub_interval")
        seg = []
        for sx, sl in seeds:
            seg += [Call("newton_tangent", ("xs", "ls", r, uref, sx, sl, "a", "b", "cs", "da", "db", "dcs")),
                    Horner(sx, "da", h), Horner(sl, "db", h)]
        return seg + [Horner("xs", "a", h), Horner("ls", "b", h)]
    if not tangent:
        seg = [series]
    elif low:
        seg = [series, Call("newton_tangent", ("xs", "ls", r, uref, "sx", "sl", "ja", "jb", "jc",
                                               "da", "db", "dcs"))]
    else:
        seg = [Call("newton_tangent", ("xs", "ls", r, uref, "sx", "sl", "a", "b", "cs", "da", "db", "dcs"))]
    if keep:
        seg.append(If(Less("seg", Const(1.0)), (Copy(keep[0], "cs"),
                                                 Horner(keep[1], "b", Setting("sample_time")))))
    h = Setting("sub_interval")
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


def newton_pool(program: ir.Program) -> tuple[Var, ...]:
    """Every variable the single-shooting procedures use; each takes what it mentions."""
    k1 = program.setting("intervals") + 1
    return newton_locals(program) + (
        Var("cur", NX), Var("u_new", NU), Var("next", NX), Var("coef", M1), Var("next_t", NX),
        Var("coef_t", M1), Var("nit", (), "long"), Var("tol2", ()), *COUNTERS, Var("r_end", NX),
        Var("rs", NX), Var("um", NU), Var("usum", NU), Var("xr", (k1, "NX")), Var("code", (), "int"),
        Var("length", ()))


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
    pick = Row("rs", "xr", "seg", mean=True)
    if limited(program):   # the box: switched pieces
        if tangent:
            body = (Assign("length", Setting("sub_interval")),
                    Invoke(BOX_TANGENT, ("xs", "ls", "sx", "sl", "rs", "uref", "length")))
        else:
            ops.append(Fill("usum"))
            body = (Assign("length", Setting("sub_interval")),
                    Invoke(BOX, ("xs", "ls", "rs", "uref", "length", "usum")))
    else:
        low = jacobian_rows(program) != program.series_order + 1
        body = tuple(segment("rs", "uref", tangent, ("coef", "next"), low))
    ops.append(Loop("seg", Setting("intervals"), (pick, *body)))
    args = [(Var("lam", NX), "in"), (Var("x0", NX), "in"), (Var("xr", (program.setting("intervals") + 1, "NX")), "in"),
            (Var("uref", NU), "in"), (Var("xs", NX), "out"), (Var("ls", NX), "out")]
    if tangent:
        args += [(Var("sx", (n2,)), "out"), (Var("sl", (n2,)), "out")]
    if _keeps(program):
        args += [(Var("coef", M1), "out"), (Var("next", NX), "out")]
    what = "and the tangent block " if tangent else ""
    return subroutine(SHOOT_TANGENT if tangent else SHOOT,
                      f"x(T), lam(T) {what}from (x0, lam) over the sub-intervals (reference xr at the nodes).",
                      args, (*ops, Return(0)), pool)


def box_procedure(program: ir.Program, tangent: bool) -> Procedure:
    n2 = program.nx * program.nx
    args = [(Var("xs", NX), "inout"), (Var("ls", NX), "inout")]
    if tangent:
        args += [(Var("sx", (n2,)), "inout"), (Var("sl", (n2,)), "inout")]
    args += [(Var("r", NX), "in"), (Var("uref", NU), "in"), (Var("length", ()), "in")]
    if not tangent:
        args.append((Var("usum", NU), "inout"))
    return subroutine(BOX_TANGENT if tangent else BOX, "One sub-interval over `length` with the input box, "
                      "split at the switching times" + (" (with the tangent block)." if tangent else
                                                        "; usum += the integral of u over it."),
                      args, box_segment(program, tangent), newton_pool(program))


def _shoot_args(program: ir.Program, lam: str, x0: str, xr: str, uref: str, tangent: bool, keep=()) -> tuple:
    out = (lam, x0, xr, uref, "xs", "ls") + (("sx", "sl") if tangent else ())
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
    trial = (Invoke(MERIT, ("trial", "x0", "xr", "r_end", "uref", "r2t") + (("coef_t", "next_t") if keep else ())),)
    accept = (Copy("cur", "trial"), Assign("r2", "r2t"))
    if keep:
        accept += (Copy("coef", "coef_t"), Copy("next", "next_t"))
    body = (
        *((Fill("coef_t"), Fill("next_t")) if keep else ()),  # (written by the trial shooting)
        Assign("nits", "nits", None, Const(1.0)),
        Invoke(SHOOT_TANGENT, _shoot_args(program, "cur", "x0", "xr", "uref", True, ("coef", "next"))),
        Call("newton_residual", ("xs", "ls", "r_end", "res")),
        Dot("r2", "res", "res"),
        Call("newton_jacobian", ("sx", "sl", "jac")),
        Call("newton_normal", ("jac", "res", "A", "g")),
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
        Assign("lim", "c2", Const(100.0)),
        If(Or(Flag("st"), Less("lim", "d2")), (Assign("st", Const(1.0)),)),
        If(Not(Flag("st")), (
            Axpy("trial", "cur", Const(1.0), "dlam"),
            *trial,
            # a sufficient decrease (|res| halved): a near-singular J's huge step along its
            # null space lowers |res| by rounding only, and is refused
            Assign("r2q", "r2", Const(0.25)),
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
                Assign("alpha", "alpha", Const(0.5)),
            )),
        )),
        If(Flag("ok"), accept),
        If(Less("r2", Const(1e-30)), (Return(1),)),
        Return(0),
    )
    k1 = program.setting("intervals") + 1
    args = [(Var("cur", NX), "inout"), (Var("x0", NX), "in"), (Var("xr", (k1, "NX")), "in"),
            (Var("r_end", NX), "in"), (Var("uref", NU), "in"), (Var("r2", ()), "out"),
            (Var("nits", (), "int"), "inout"), (Var("nls", (), "int"), "inout")]
    if keep:
        args += [(Var("coef", M1), "out"), (Var("next", NX), "out")]
    return subroutine(ITERATE, iterate_procedure.__doc__.split(". First")[0] + ".", args, body,
                      newton_pool(program))


def merit_procedure(program: ir.Program) -> Procedure:
    """r2 = |res|^2 at lam, the line search's merit (and coef, next there, without the box)."""
    keep = ("coef", "next") if _keeps(program) else ()
    k1 = program.setting("intervals") + 1
    args = [(Var("lam", NX), "in"), (Var("x0", NX), "in"), (Var("xr", (k1, "NX")), "in"), (Var("r_end", NX), "in"),
            (Var("uref", NU), "in"), (Var("r2", ()), "out")]
    args += [(Var("coef", M1), "out"), (Var("next", NX), "out")] if keep else []
    return subroutine(MERIT, merit_procedure.__doc__, args, (
        Invoke(SHOOT, _shoot_args(program, "lam", "x0", "xr", "uref", False, keep)),
        Call("newton_residual", ("xs", "ls", "r_end", "res")), Dot("r2", "res", "res"), Return(0)),
        newton_pool(program))


def _iterations(program: ir.Program, x0: str, uref: str, count: str) -> tuple:
    """`count` Newton iterations on cur (iterate_procedure), stopping when converged."""
    keep = ("coef", "next") if _keeps(program) else ()
    return (Loop("it", count, (
        Invoke(ITERATE, ("cur", x0, "xr", "r_end", uref, "r2", "nits", "nls", *keep), "code"),
        If(Less("code", Const(0.0)), (Return("code"),)),
        If(Flag("code"), (Break(),)))),)


def newton_jacobian_procedure(program: ir.Program) -> Procedure:
    """J = d res / d lam0 at (x0, lam0) by the shooting map's own ops (not emitted: the
    self-test's conditioning estimate and the tests run it on interp)."""
    args = (Arg(Var("x0", NX)), Arg(Var("lam0", NX)), Arg(Var("r", NX)), Arg(Var("uref", NU)),
            Arg(Var("jac", (program.nx * program.nx,)), "out"), Arg(Var("res", NX), "out"),
            Arg(Var("xT", NX), "out"), Arg(Var("lT", NX), "out"))
    body = (*_fill_nodes(program, "r"),
            Invoke(SHOOT_TANGENT, _shoot_args(program, "lam0", "x0", "xr", "uref", True, ("coef", "next"))),
            Call("newton_residual", ("xs", "ls", "r", "res")), Call("newton_jacobian", ("sx", "sl", "jac")),
            Copy("xT", "xs"), Copy("lT", "ls"), Return(0))
    names = {a.var.name for a in args}
    return Procedure("newton_jacobian_at", "The Newton Jacobian and residual at lam0.", args,
                     _only_used(tuple(v for v in newton_pool(program) if v.name not in names), body), body)


def _fill_nodes(program: ir.Program, ref: str) -> tuple:
    """xr = the simple form's reference, at every node."""
    return (Fill("xr"), Loop("seg", Const(float(program.setting("intervals") + 1)), (PutRow("xr", ref, "seg"),)))


def newton_init(fields, program: ir.Program | None = None) -> Procedure:
    body: list = [If(Present("lam0"), (Copy("c.lam", "lam0"),), (Fill("c.lam"),)),
                  Copy("c.lam_next", "c.lam")]
    locals_: tuple = ()
    if program is not None and program.parameters:  # theta first: u_ref may read it
        body += [Fill("c.p", values=tuple(val for _, val in program.parameters)),
                 Call("parameters", ("c.p", "c.theta", "r"))]
        locals_ = (Var("r", ("NU", "NU")),)
    for f in fields:
        v = f.var
        if v.name in ("lam", "lam_next", "p", "theta"):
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
    return Procedure("controller_init", "Start the controller from lam0 (zeros if NULL), u_ref "
                     "from the spec.", (Arg(Var("lam0", NX), optional=True),), locals_, tuple(body),
                     state="write", codes=((-1, "bad input (NULL or non-finite)"),))


def newton_input(program: ir.Program) -> tuple:
    """u_new, the held input: the mean over [0, Ts] of the solution's u(t); next = lam(Ts)
    (the warm start); coef = u's series from t = 0 (the first sub-interval's reference).
    With input limits the mean is taken piece by piece over the switches (box_segment),
    clamped against rounding (so it is in the box exactly), and coef is the first piece's
    series."""
    return (Copy("xs", "x_meas"), Copy("ls", "cur"), Fill("usum"),
            Assign("seg", Const(0.0)), Row("rs", "xr", "seg", mean=True),
            Assign("length", Setting("sample_time")),
            Invoke(BOX, ("xs", "ls", "rs", "c.u_ref", "length", "usum")),
            Fill("u_new"), Axpy("u_new", "u_new", Const(1.0 / program.setting("sample_time")), "usum"),
            Clamp("u_new", "u_lo", "u_hi"),
            Copy("next", "ls"),
            Call("newton_control", ("x_meas", "cur", "c.u_ref", "vt")), *_free_and_bound("vt"),
            _by_name(program, "newton_series", {"x0": "x_meas", "lam0": "cur", "r": "rs", "uref": "c.u_ref", "free": "free",
                                                 "ubnd": "ubnd", "a": "a", "b": "b", "c": "coef", "v": "vs"}))


def step_core(program: ir.Program) -> Procedure:
    """One sample of algorithm newton with the reference at the nodes (both forms)."""
    if limited(program):   # the box (docs/limits.md, newton): the held input from its own shooting over Ts
        run = (*newton_box_start(program), *_iterations(program, "x_meas", "c.u_ref", "nit"),
               *newton_input(program))
    else:
        run = (Fill("coef"), Fill("next"),  # (written by the first shooting)
               # every iteration leaves coef, next those of cur: no shooting of the accepted point
               *_iterations(program, "x_meas", "c.u_ref", "nit"),
               Horner("u_new", "coef", Setting("sample_time"), mean=True))
    body = (
        # warm start: lam(Ts) of the last solution (lam0 from init on the first call, which
        # iterates first_iterations times: a cold start needs more than one step)
        Copy("cur", "c.lam_next"),
        If(Flag("c.started"), (Assign("nit", Setting("newton_iterations")),),
           (Assign("nit", Setting("first_iterations")),)),
        Assign("r2", Const(0.0)), Assign("nits", Const(0.0)), Assign("nls", Const(0.0)),
        Row("r_end", "xr", Setting("intervals")),
        *run,
        If(Not(Finite(("cur", "u_new", "next", "r2", "coef"))), (Return(-2),)),
        Copy("c.lam", "cur"),
        Copy("c.lam_next", "next"),
        Copy("c.x_prev", "x_meas"),
        Copy("c.u", "u_new"),
        Copy("c.coef", "coef"),
        Assign("c.residual", "r2"),
        Assign("c.started", Const(1.0)),
        Copy("u", "u_new"),
        *convergence_verdict(),
        Return(0),
    )
    k1 = program.setting("intervals") + 1
    return subroutine(STEP_CORE, step_core.__doc__, [(Var("x_meas", NX), "in"), (Var("xr", (k1, "NX")), "in"),
                                                     (Var("u", NU), "out")],
                      body, newton_pool(program), state="write")


def newton_step(program: ir.Program, preview: bool = False) -> Procedure:
    k1 = program.setting("intervals") + 1
    if preview:
        name, doc = "controller_step_preview", (
            "One sample of algorithm newton, the preview form: as controller_step, with x_ref the "
            "reference at the INTERVALS + 1 sub-interval nodes t + j HORIZON / INTERVALS (row j); "
            "sub-interval k's running cost tracks the mean of nodes k and k + 1, the terminal "
            "condition node INTERVALS.")
        body = (Invoke(STEP_CORE, ("x_meas", "x_ref", "u"), "code"), Return("code"))
    else:
        name, doc = "controller_step", (
            "One sample of algorithm newton: newton_iterations Newton steps on the "
            "tracking TPBVP over the horizon from x_meas to the target x_ref (held over the horizon), "
            "warm-started; returns the mean over the next Ts of the solution's input.")
        body = (*_fill_nodes(program, "x_ref"), Invoke(STEP_CORE, ("x_meas", "xr", "u"), "code"), Return("code"))
    return Procedure(
        name, doc, (Arg(Var("x_meas", NX)), Arg(Var("x_ref", (k1, "NX") if preview else NX)), Arg(Var("u", NU), "out")),
        _only_used(newton_pool(program), body), body, state="write", codes=NEWTON_CODES)


def newton_input_at(program: ir.Program) -> Procedure:
    at: tuple = (Horner("u", "c.coef", "t"),)
    if limited(program):  # the first piece's series, clamped (exact up to the first switch)
        at = (*load_limits(program), Horner("u_free", "c.coef", "t"), Copy("u", "u_free"), Clamp("u", "u_lo", "u_hi"))
    return Procedure(
        "controller_input_at", f"u(t) for t in [0, Ts] after the last step ({DESCRIPTIONS['newton'][1]}).",
        (Arg(Var("t", ())), Arg(Var("u", NU), "out")),
        limit_locals(program) + ((Var("u_free", NU),) if limited(program) else ()),
        (If(Not(Flag("c.started")), (Return(-1),)), *at, Return(0)), state="read",
        codes=((-1, "no step has been taken yet"),))


SOLVE_CODES = ((-1, "bad input"), (-2, "non-finite result"), (-3, "singular Newton system"))


def solve_core(program: ir.Program) -> Procedure:
    """The tracking TPBVP with the reference at the nodes (both forms of newton_solve)."""
    keep = ("coef", "next") if _keeps(program) else ()
    body = (
        Assign("r2", Const(0.0)), Assign("nits", Const(0.0)), Assign("nls", Const(0.0)),
        Row("r_end", "xr", Setting("intervals")),
        *_iterations(program, "x0", "u_ref", "iterations"),
        Invoke(MERIT, ("cur", "x0", "xr", "r_end", "u_ref", "r2") + keep),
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
    ref = "x_ref" if preview else "xr"
    body = (
        If(Less("iterations", Const(0.0)), (Return(-1),)),
        If(Present("lam_start"), (Copy("cur", "lam_start"),), (Fill("cur"),)),
        *(() if preview else _fill_nodes(program, "x_ref")),
        Invoke(SOLVE_CORE, ("x0", ref, "u_ref", "cur", "iterations", "lam", "residual"), "code"),
        Return("code"),
    )
    doc = ("The tracking TPBVP from x0 to x_ref over the horizon: `iterations` Newton "
           "steps from lam_start (zeros if NULL); lam its lam0, *residual the squared norm of the "
           "terminal residual at lam.")
    if preview:
        doc += (" Preview form: x_ref the reference at the INTERVALS + 1 sub-interval nodes "
                "(as controller_step_preview).")
    return Procedure(
        "newton_solve_preview" if preview else "newton_solve", doc,
        (Arg(Var("x0", NX)), Arg(Var("x_ref", (k1, "NX") if preview else NX)), Arg(Var("u_ref", NU)),
         Arg(Var("lam_start", NX), optional=True), Arg(Var("iterations", (), "long")),
         Arg(Var("lam", NX), "out"), Arg(Var("residual", ()), "out")),
        _only_used(newton_pool(program), body), body, codes=SOLVE_CODES)


def newton_subroutines(program: ir.Program) -> tuple[Procedure, ...]:
    """Single shooting's subroutines, callees first."""
    box = (box_procedure(program, False), box_procedure(program, True)) if limited(program) else ()
    return (*box, shoot_procedure(program, False), shoot_procedure(program, True), merit_procedure(program),
            iterate_procedure(program),
            step_core(program), solve_core(program))


# ---------------------------------------------------------------------------------------
# Multiple shooting (controller.shooting: multiple, docs/newton.md): the unknowns are the
# nodes z_k = (x_k, lam_k), k = 0..N-1 (x_0 = x_meas), each node's segment is
# segment_intervals sub-intervals of `segment`; the residuals are the continuity defects
# d_k = phi_k(z_k) - z_{k+1} and the terminal residual at phi_{N-1}(z_{N-1}). The Newton
# step is a backward sweep of an affine relation between the two halves of dz (weight:
# dlam = P dx + p from P_N = Q_f; hard: dx = S dlam + s from S_N = 0), one (NX, NX) solve per
# node, then a forward pass from dx_0 = 0: O(N NX^3), not a dense (2 NX N)^3 solve.

def ms_state(program: ir.Program) -> tuple[Field, ...]:
    nodes = program.setting("nodes")
    return (Field(Var("node_x", (nodes, "NX"), doc="warm start: the node states shifted by Ts")),
            Field(Var("node_lam", (nodes, "NX"), doc="warm start: the node costates shifted by Ts")))


def ms_locals(program: ir.Program) -> tuple[Var, ...]:
    n, nodes = program.nx, program.setting("nodes")
    n2 = n * n
    blocks = tuple(Var(name, (nodes, "NX")) for name in ("X", "L", "dX", "dL", "TX", "TL", "BX", "BL"))
    rel = (Var("RM", (nodes, n2)), Var("rv", (nodes, "NX")), Var("FM", (nodes, n2)), Var("fw", (nodes, "NX")))
    mats = tuple(Var(name, (n2,)) for name in ("eye", "zero", "sxa", "sla", "sxb", "slb", "Am", "Bm", "Cm",
                                                "Dm", "Pm", "Wm", "Ym", "Pk", "Fm", "jac", "A"))
    vecs = tuple(Var(name, NX) for name in ("xs", "ls", "zx", "zl", "zx1", "zl1", "ex", "el", "dxv", "dlv",
                                           "pv", "yv", "pk", "fv", "res", "g", "dlam", "dls", "mres",
                                           "free", "dep", "nfree"))
    return blocks + rel + mats + vecs + (
        Var("a", ("M1", "NX")), Var("b", ("M1", "NX")), Var("cs", M1),
        Var("da", ("M1", n2)), Var("db", ("M1", n2)), Var("dcs", ("M1", n * program.nu)),
        Var("it", (), "long"), Var("nd", (), "int"), Var("seg", (), "int"), Var("ls_it", (), "int"),
        Var("st", (), "int"), Var("ok", (), "int"),
        Var("alpha", ()), Var("r2", ()), Var("r2t", ()), Var("d2", ()), Var("c2", ()), Var("lim", ()),
        Var("rbest", ()), Var("wd", ()))


def _only_used(local_vars, body) -> tuple[Var, ...]:
    """The locals the body mentions (the C build refuses an unused variable)."""
    used = ir.names(body)
    return tuple(v for v in local_vars if v.name in used)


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
            Invoke(MS_SHOOT, ("xs", "ls", r, uref)),
            Copy("ex", "xs"), Copy("el", "ls"))),
        Call("newton_residual", ("ex", "el", r, "res")),
        Dot(out, "res", "res", add=True),
    )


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
    blocks = (("Am", "slb"), ("Bm", "sla"), ("Cm", "sxb"), ("Dm", "sxa")) if hard else \
        (("Am", "sxa"), ("Bm", "sxb"), ("Cm", "sla"), ("Dm", "slb"))
    dfree, ddep = ("dlv", "dxv") if hard else ("dxv", "dlv")
    terminal = (Fill("Pm"),) if hard else (Call("newton_qf", ("Pm",)),)
    back = (
        GetRow("zx", X, "nd", reverse=True), GetRow("zl", L, "nd", reverse=True),
        Copy("xs", "zx"), Copy("ls", "zl"),
        Copy("sxa", "eye"), Copy("sla", "zero"), Copy("sxb", "zero"), Copy("slb", "eye"),
        Loop("seg", Setting("segment_intervals"),
             tuple(segment(r, uref, True, seeds=(("sxa", "sla"), ("sxb", "slb"))))),
        *(Transpose(dst, src, n) for dst, src in blocks),
        If(Less("nd", Const(1.0)), (
            # the last node: the terminal relation at T, d = 0 (z_N is phi_{N-1}(z_{N-1}))
            Call("newton_residual", ("xs", "ls", r, "res")),
            Dot("r2", "res", "res", add=True),
            *terminal,
            Fill("pv"), Axpy("pv", "pv", Const(-1.0), "res"),
            Fill("dxv"), Fill("dlv"),
        ), (
            # d_k = phi_k(z_k) - z_{k+1}
            Axpy("dxv", "xs", Const(-1.0), "zx1"),
            Axpy("dlv", "ls", Const(-1.0), "zl1"),
            Dot("r2", "dxv", "dxv", add=True), Dot("r2", "dlv", "dlv", add=True),
        )),
        # dlam_k = P_k dx_k + p_k from dlam_{k+1} = P dx_{k+1} + p and dz_{k+1} = Phi dz_k + d:
        # (D - P B) [P_k p_k] = [P A - C, P d_x + p - d_lam]
        MatMul("Wm", "Pm", "Bm", n, add="Dm", sign=-1.0),
        MatMul("Ym", "Pm", "Am", n), Axpy("Ym", "Ym", Const(-1.0), "Cm"),
        MatMul("yv", "Pm", dfree, n, add="pv"), Axpy("yv", "yv", Const(-1.0), ddep),
        Solve("Pk", "Wm", "Ym", "st"),
        If(Flag("st"), (Return(-3),)),
        Solve("pk", "Wm", "yv", "st"),
        If(Flag("st"), (Return(-3),)),
        # the forward pass's dx_{k+1} = (A + B P_k) dx_k + (B p_k + d_x)
        MatMul("Fm", "Bm", "Pk", n, add="Am"),
        MatMul("fv", "Bm", "pk", n, add=dfree),
        PutRow("RM", "Pk", "nd", reverse=True), PutRow("rv", "pk", "nd", reverse=True),
        PutRow("FM", "Fm", "nd", reverse=True), PutRow("fw", "fv", "nd", reverse=True),
        Copy("Pm", "Pk"), Copy("pv", "pk"),
        Copy("zx1", "zx"), Copy("zl1", "zl"),
    )
    if hard:
        # node 0: dx_0 = 0 = S_0 dlam_0 + s_0. S_0 is singular where a direction is
        # unreachable (the quaternion's norm, a yaw torque of 1e-9): the plain step when it is
        # at most 10 times longer than the damped least-squares one (as single shooting)
        first = (
            Assign("nd", Const(0.0)),
            GetRow("jac", "RM", "nd"), GetRow("res", "rv", "nd"),
            Call("newton_normal", ("jac", "res", "A", "g")),
            If(Not(Finite(("A", "g"))), (Return(-2),)),
            Solve("dls", "A", "g", "st"),
            If(Flag("st"), (Return(-3),)),
            Fill("mres"), Axpy("mres", "mres", Const(-1.0), "res"),
            Solve("dlam", "jac", "mres", "st"),
            Dot("d2", "dlam", "dlam"), Dot("c2", "dls", "dls"),
            Assign("lim", "c2", Const(100.0)),
            If(Or(Flag("st"), Less("lim", "d2")), (Copy("free", "dls"),), (Copy("free", "dlam"),)),
        )
    else:
        first = (Fill("free"),)  # dx_0 = 0
    forward = Loop("nd", Const(float(nodes)), (
        GetRow("Pk", "RM", "nd"), GetRow("pk", "rv", "nd"),
        MatMul("dep", "Pk", "free", n, add="pk"),
        *((If(Less("nd", Const(1.0)), (Fill("dep"),)),) if hard else ()),
        PutRow("dX", "dep" if hard else "free", "nd"), PutRow("dL", "free" if hard else "dep", "nd"),
        GetRow("Fm", "FM", "nd"), GetRow("fv", "fw", "nd"),
        MatMul("nfree", "Fm", "free", n, add="fv"),
        Copy("free", "nfree"),
    ))
    return (
        Call("newton_start", ("zero", "eye")),
        Assign("r2", Const(0.0)),
        # set by the first (last-node) pass before any use; zeroed so no compiler has to see it
        Fill("Pm"), Fill("pv"), Fill("zx1"), Fill("zl1"),
        Fill("RM"), Fill("rv"), Fill("FM"), Fill("fw"), Fill("dX"), Fill("dL"),  # written row by row
        Loop("nd", Const(float(nodes)), back),
        If(Not(Finite(("RM", "rv", "FM", "fw"))), (Return(-2),)),
        *first,
        forward,
    )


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
    sweep = (Invoke(MS_SWEEP, ("X", "L", r, uref, "dX", "dL", "r2"), "st"),
             If(Less("st", Const(0.0)), (Return("st"),)))
    merit = Invoke(MS_MERIT, ("TX", "TL", r, uref, "r2t"))
    return (Assign("nits", "nits", None, Const(1.0)), *sweep,
        If(Or(Less("it", Const(1.0)), Less("r2", "rbest")), (
            Copy("BX", "X"), Copy("BL", "L"), Assign("rbest", "r2"), Assign("wd", Const(1.0)))),
        Assign("ok", Const(0.0)),
        Axpy("TX", "X", Const(1.0), "dX"), Axpy("TL", "L", Const(1.0), "dL"),
        merit,
        If(Less("r2t", "r2"), (Assign("ok", Const(1.0)),)),
        If(Not(Flag("ok")), (
            If(Less("wd", Const(WATCHDOG)), (
                If(Finite(("r2t",)), (Assign("ok", Const(1.0)), Assign("wd", "wd", Const(2.0)))),)),)),
        If(Not(Flag("ok")), (
            # back to the best nodes (their step recomputed), then the monotone line search
            If(Less("rbest", "r2"), (
                Copy("X", "BX"), Copy("L", "BL"),
                *sweep,
                Assign("wd", Const(WATCHDOG)))),
            Assign("alpha", Const(1.0)),
            Loop("ls_it", Setting("line_search_steps"), (
                Assign("nls", "nls", None, Const(1.0)),
                Axpy("TX", "X", "alpha", "dX"), Axpy("TL", "L", "alpha", "dL"),
                merit,
                If(Less("r2t", "r2"), (Assign("ok", Const(1.0)), Break())),
                Assign("alpha", "alpha", Const(0.5)),
            )))),
        # no decrease at all: the next iteration would repeat this one exactly (the
        # rounding floor of the merit, ~1e-29 for the hexacopter's 240 residuals)
        If(Not(Flag("ok")), (Return(1),)),
        Copy("X", "TX"), Copy("L", "TL"), Assign("r2", "r2t"),
        If(Less("r2", Const(1e-30)), (Return(1),)),
        Return(0),
    )


def ms_best() -> tuple:
    """After the iterations: the best nodes seen, where the watchdog left worse ones."""
    return (If(Less("rbest", "r2"), (Copy("X", "BX"), Copy("L", "BL"), Assign("r2", "rbest"))),)


def ms_cold_nodes(program: ir.Program, x0: str, lam: str, r: str, uref: str) -> tuple:
    """Nodes from one forward integration from (x0, lam); constant nodes (x0, lam) where
    that overflows."""
    nodes = program.setting("nodes")
    return (
        Copy("xs", x0), Copy("ls", lam), Fill("X"), Fill("L"),
        Loop("nd", Const(float(nodes)), (
            PutRow("X", "xs", "nd"), PutRow("L", "ls", "nd"),
            Invoke(MS_SHOOT, ("xs", "ls", r, uref)))),
        If(Not(Finite(("X", "L"))), (
            Loop("nd", Const(float(nodes)), (PutRow("X", x0, "nd"), PutRow("L", lam, "nd"))),)),
    )


def ms_step(program: ir.Program) -> Procedure:
    nodes = program.setting("nodes")
    body = (
        If(Flag("c.started"), (
            # warm start: every node shifted by Ts along its own segment; x_0 measured
            Copy("X", "c.node_x"), Copy("L", "c.node_lam"),
            Assign("nd", Const(0.0)), PutRow("X", "x_meas", "nd"),
            Assign("nit", Setting("newton_iterations")),
        ), (
            Invoke(MS_COLD, ("x_meas", "c.lam_next", "x_ref", "c.u_ref", "X", "L")),
            Assign("nit", Setting("first_iterations")),
        )),
        Assign("r2", Const(0.0)), Assign("rbest", Const(0.0)), Assign("wd", Const(1.0)),
        Assign("nits", Const(0.0)), Assign("nls", Const(0.0)),
        Copy("BX", "X"), Copy("BL", "L"),
        *_ms_iterations("nit", "x_ref", "c.u_ref"),
        *ms_best(),
        Assign("nd", Const(0.0)),
        GetRow("cur", "L", "nd"),
        Call("newton_series", ("x_meas", "cur", "x_ref", "c.u_ref", "a", "b", "coef")),
        Horner("u_new", "coef", Setting("sample_time"), mean=True),
        Fill("TX"), Fill("TL"),
        Loop("nd", Const(float(nodes)), (
            GetRow("zx", "X", "nd"), GetRow("zl", "L", "nd"),
            Call("newton_series", ("zx", "zl", "x_ref", "c.u_ref", "a", "b", "cs")),
            Horner("xs", "a", Setting("sample_time")), Horner("ls", "b", Setting("sample_time")),
            PutRow("TX", "xs", "nd"), PutRow("TL", "ls", "nd"))),
        Assign("nd", Const(0.0)),
        GetRow("next", "TL", "nd"),
        If(Not(Finite(("cur", "u_new", "TX", "TL", "r2", "coef"))), (Return(-2),)),
        Copy("c.lam", "cur"),
        Copy("c.lam_next", "next"),
        Copy("c.node_x", "TX"),
        Copy("c.node_lam", "TL"),
        Copy("c.x_prev", "x_meas"),
        Copy("c.u", "u_new"),
        Copy("c.coef", "coef"),
        Assign("c.residual", "r2"),
        Assign("c.started", Const(1.0)),
        Copy("u", "u_new"),
        *convergence_verdict(),
        Return(0),
    )
    return Procedure(
        "controller_step", "One sample of algorithm newton by multiple shooting: newton_iterations "
        "structured Newton steps on the node values of the tracking TPBVP from x_meas to the target "
        "x_ref, warm-started from the nodes shifted by Ts; returns the mean over the next Ts of the "
        "solution's input.",
        (Arg(Var("x_meas", NX)), Arg(Var("x_ref", NX)), Arg(Var("u", NU), "out")),
        _only_used(ms_pool(program), body),
        body, state="write", codes=NEWTON_CODES)


def ms_solve(program: ir.Program) -> Procedure:
    nodes = program.setting("nodes")
    body = (
        If(Less("iterations", Const(0.0)), (Return(-1),)),
        If(Present("lam_start"), (Copy("cur", "lam_start"),), (Fill("cur"),)),
        Invoke(MS_COLD, ("x0", "cur", "x_ref", "u_ref", "X", "L")),
        Assign("r2", Const(0.0)), Assign("rbest", Const(0.0)), Assign("wd", Const(1.0)),
        Assign("nits", Const(0.0)), Assign("nls", Const(0.0)),
        Copy("BX", "X"), Copy("BL", "L"),
        *_ms_iterations("iterations", "x_ref", "u_ref"),
        *ms_best(),
        Invoke(MS_MERIT, ("X", "L", "x_ref", "u_ref", "r2")),
        Assign("nd", Const(0.0)),
        GetRow("cur", "L", "nd"),
        If(Not(Finite(("cur", "r2"))), (Return(-2),)),
        Copy("lam", "cur"),
        Assign("residual", "r2"),
        Return(0),
    )
    return Procedure(
        "newton_solve", "The tracking TPBVP from x0 to x_ref over the horizon by multiple shooting: "
        "nodes from a forward integration from lam_start (zeros if NULL), then `iterations` structured "
        "Newton steps; lam the solution's lam0, *residual the merit (every continuity defect and the "
        "terminal residual, squared) at the nodes.",
        (Arg(Var("x0", NX)), Arg(Var("x_ref", NX)), Arg(Var("u_ref", NU)),
         Arg(Var("lam_start", NX), optional=True), Arg(Var("iterations", (), "long")),
         Arg(Var("lam", NX), "out"), Arg(Var("residual", ()), "out")),
        _only_used(ms_pool(program), body), body,
        codes=((-1, "bad input"), (-2, "non-finite result"), (-3, "singular Newton system")))


MS_SHOOT, MS_MERIT, MS_SWEEP, MS_ITERATE, MS_COLD = "ms_shoot", "ms_merit", "ms_sweep", "ms_iterate", "ms_cold"


def ms_pool(program: ir.Program) -> tuple[Var, ...]:
    """Every variable the multiple-shooting procedures use; each takes what it mentions."""
    return ms_locals(program) + (Var("cur", NX), Var("u_new", NU), Var("next", NX), Var("coef", M1),
                                 Var("nit", (), "long"), Var("tol2", ()), *COUNTERS, Var("code", (), "int"))


def _ms_iterations(count: str, r: str, uref: str) -> tuple:
    return (Loop("it", count, (
        Invoke(MS_ITERATE, ("X", "L", "BX", "BL", "rbest", "wd", "r2", "it", r, uref, "nits", "nls"), "code"),
        If(Less("code", Const(0.0)), (Return("code"),)),
        If(Flag("code"), (Break(),)))),)


def ms_subroutines(program: ir.Program) -> tuple[Procedure, ...]:
    """Multiple shooting's subroutines, callees first."""
    nodes = program.setting("nodes")
    pool = ms_pool(program)
    blk = (nodes, "NX")
    ref = [(Var("r", NX), "in"), (Var("uref", NU), "in")]
    shoot = subroutine(MS_SHOOT, "(xs, ls) carried over one node segment (segment_intervals sub-intervals).",
                       [(Var("xs", NX), "inout"), (Var("ls", NX), "inout"), *ref],
                       (Loop("seg", Setting("segment_intervals"), tuple(segment("r", "uref", False))), Return(0)), pool)
    merit = subroutine(MS_MERIT, ms_merit.__doc__, [(Var("X", blk), "in"), (Var("L", blk), "in"), *ref,
                                                    (Var("r2", ()), "out")],
                       (*ms_merit("X", "L", "r", "uref", "r2", nodes), Return(0)), pool)
    sweep = subroutine(MS_SWEEP, ms_sweep.__doc__, [(Var("X", blk), "in"), (Var("L", blk), "in"), *ref,
                                                    (Var("dX", blk), "out"), (Var("dL", blk), "out"),
                                                    (Var("r2", ()), "out")],
                       (*ms_sweep(program, "X", "L", "r", "uref"), Return(0)), pool)
    iterate = subroutine(MS_ITERATE, ms_iteration.__doc__, [
        (Var("X", blk), "inout"), (Var("L", blk), "inout"), (Var("BX", blk), "inout"), (Var("BL", blk), "inout"),
        (Var("rbest", ()), "inout"), (Var("wd", ()), "inout"), (Var("r2", ()), "out"), (Var("it", (), "long"), "in"),
        *ref, (Var("nits", (), "int"), "inout"), (Var("nls", (), "int"), "inout")],
        ms_iteration(program, "r", "uref"), pool)
    cold = subroutine(MS_COLD, ms_cold_nodes.__doc__, [(Var("x0", NX), "in"), (Var("lam", NX), "in"), *ref,
                                                      (Var("X", blk), "out"), (Var("L", blk), "out")],
                      (*ms_cold_nodes(program, "x0", "lam", "r", "uref"), Return(0)), pool)
    return (shoot, merit, sweep, iterate, cold)


def set_parameters(program: ir.Program) -> Procedure:
    """New runtime parameters: theta recomputed from them, nothing else; the controller is
    unchanged unless R stays positive definite and every coefficient finite."""
    box: tuple = ()
    box_locals: tuple = ()
    codes = ((-1, "bad input (NULL or non-finite)"), (-2, "R is not symmetric positive definite"),
             (-3, "a coefficient is not finite"))
    if limited(program) and any(t.name == "theta" for t in program.kernel("limits").inputs):
        # bounds that are runtime parameters: the new box must stay ordered
        box = (call(program, "limits", "u_lo", "u_hi", theta="theta"), BoxCheck("u_lo", "u_hi", "st"),
               If(Flag("st"), (Return(-4),)))
        box_locals = (Var("u_lo", NU), Var("u_hi", NU))
        codes += ((-4, "u_min < u_max does not hold at these parameters"),)
    uref: tuple = ()
    uref_commit: tuple = ()
    doc = ""
    if program.algorithm == "newton" and any(t.name == "theta" for t in program.kernel("newton_uref").inputs):
        # a cost.u_ref of the parameters (a hover thrust m g / 6) follows them; the warm
        # start (lam, lam_next) is kept: the next step's Newton iterations correct it
        uref = (call(program, "newton_uref", "u_ref", theta="theta"), If(Not(Finite(("u_ref",))), (Return(-3),)))
        uref_commit = (Copy("c.u_ref", "u_ref"),)
        box_locals += (Var("u_ref", NU),)
        doc = " c.u_ref is reset to cost.u_ref at the new values."
    return Procedure(
        "controller_set_parameters", "Set the runtime parameters p (PARAMETER_NAMES order) and "
        "recompute the coefficients that depend on them." + doc,
        (Arg(Var("p", ("NP",))),), (Var("theta", ("NTH",)), Var("r", ("NU", "NU")), Var("st", (), "int"))
        + box_locals,
        (call(program, "parameters", "p", "theta", "r"),
         SPD("r", "st"),
         If(Flag("st"), (Return(-2),)),
         If(Not(Finite(("theta",))), (Return(-3),)),
         *box,
         *uref,
         Copy("c.p", "p"), Copy("c.theta", "theta"), *uref_commit, Return(0)),
        state="write", codes=codes)


def bind_theta(program: ir.Program, proc: Procedure) -> Procedure:
    """`proc` with theta passed to every kernel that declares it and was called without it
    (newton's procedures are written without runtime parameters): a procedure on the
    controller passes c.theta; one without a controller (newton_solve) takes theta as an
    argument before its outputs and is renamed <name>_theta, as offline_init_theta (the
    frame's <name> passes the spec's values). Nothing changes without runtime parameters."""
    if not program.parameters:
        return proc
    used = [False]
    name = "c.theta" if proc.state != "none" else "theta"

    def fix(ops):
        out = []
        for op in ops:
            if isinstance(op, Call):
                k = program.kernel(op.kernel)
                slots = [t.name == "theta" for t in k.inputs] + [False] * len(k.outputs)
                if any(slots) and len(op.args) == len(slots) - sum(slots):
                    given = iter(op.args)
                    op = Call(op.kernel, tuple(name if t else next(given) for t in slots))
                    used[0] = True
            elif isinstance(op, Invoke):
                callee = program.procedure(op.proc)
                slots = [a.var.name == "theta" and callee.state == "none" for a in callee.args]
                if any(slots) and len(op.args) == len(slots) - sum(slots):
                    given = iter(op.args)
                    op = Invoke(op.proc, tuple(name if t else next(given) for t in slots), op.status)
                    used[0] = True
            elif isinstance(op, If):
                op = If(op.cond, fix(op.then), fix(op.orelse))
            elif isinstance(op, Loop):
                op = Loop(op.counter, op.count, fix(op.body))
            out.append(op)
        return tuple(out)

    body = fix(proc.body)
    if not used[0]:
        return proc
    if proc.state != "none":
        return dataclasses.replace(proc, body=body)
    if any(a.var.name == "theta" for a in proc.args):
        return dataclasses.replace(proc, body=body)
    first_out = next((i for i, a in enumerate(proc.args) if a.intent == "out"), len(proc.args))
    args = proc.args[:first_out] + (Arg(Var("theta", ("NTH",))),) + proc.args[first_out:]
    if proc.internal:  # a subroutine keeps its name: its callers pass theta (above)
        return dataclasses.replace(proc, args=args, body=body)
    return dataclasses.replace(proc, name=proc.name + "_theta", args=args, body=body,
                               doc=proc.doc + " theta: the runtime-parameter coefficients (c->theta of a controller).")


def attach(program: ir.Program) -> ir.Program:
    """The program with its controller state and procedures, each verified."""
    if program.algorithm == "newton":
        multiple = program.setting("shooting") == "multiple"
        fields = BASE_STATE + NEWTON_STATE + (ms_state(program) if multiple else ()) + TAIL_STATE \
            + (PARAMETER_STATE if program.parameters else ())
        with_state = dataclasses.replace(program, state=fields)
        step, solve = (ms_step, ms_solve) if multiple else (newton_step, newton_solve)
        subs: tuple = ()
        for sub in (ms_subroutines if multiple else newton_subroutines)(with_state):
            # callees first: each bound to theta against those before it
            subs += (bind_theta(dataclasses.replace(with_state, procedures=subs), sub),)
        with_subs = dataclasses.replace(with_state, procedures=subs)
        procs = (newton_init(fields, with_state), step(with_state),
                 newton_input_at(with_state),
                 offline_init(with_state), solve(with_state),
                 *(() if multiple else (newton_step(with_state, preview=True), newton_solve(with_state, preview=True))))
        if program.parameters:
            procs += (set_parameters(with_state),)
        procs = subs + tuple(bind_theta(with_subs, p) for p in procs)
        clash = {p.name for p in procs} & {k.name for k in program.kernels + (program.series,)}
        if clash:
            raise ValueError(f"procedure and kernel names clash: {sorted(clash)}")
        out = dataclasses.replace(with_state, procedures=procs)
        for p in procs:
            ir.verify_procedure(out, p)
        return out
    if program.algorithm not in INPUT_RULES:
        raise ValueError(f"unknown algorithm {program.algorithm!r} (algorithms.INPUT_RULES)")
    fields = state(program)
    with_state = dataclasses.replace(program, state=fields)
    procs = (controller_init(with_state, fields), controller_step(with_state),
             controller_input_at(with_state), offline_init(with_state))
    if program.parameters:
        procs += (set_parameters(with_state),)
    out = dataclasses.replace(with_state, procedures=procs)
    for p in procs:
        ir.verify_procedure(out, p)
    return out
