"""The paper's Algorithms 1-3 as IR procedures.

* Algorithm 3 (``simplified``): lam <- lam + mu M(x_o) Q_f (x - x_ref), u = -R^-1 G~^T(x) lam,
  held for Ts.
* Algorithm 2 (``series``): the same update, then the power series of u(t) over the
  sample from (x, lam); the held input is its mean over [0, Ts], `input_at(t)` the series.
* Algorithm 1 (``offline_init``): gradient descent on the series map phi(lam) = x(Ts).

The sign of the update is corrected (docs/api.md section 5): since dx_f/dlam ~ -Ts M,
grad J ~ -2 Ts M Q_f (x_f - x_ref), so lam moves by +mu d; the paper's "lam - mu grad J"
pushes the state away from the reference."""

from __future__ import annotations

from .. import ir
from ..ir import (SPD, THETA, Assign, Axpy, BoxCheck, Break, Choose, Const, Copy, Dot, Field, Fill, Finite, Flag,
                   Horner, If, Less, Loop, Not, Or, Present, Procedure, Return, Scope, Setting, Var, theta_var,
                   with_role)
from .common import (BASE_STATE, M1, NU, NX, PARAMETER_STATE, STEP_CODES, TAIL_STATE, call, limited, theta_field)
from .limits import (anti_windup_descent, limit_locals, load_limits, project)

def _simplified_input(program: ir.Program, s: Scope):
    """Algorithm 3: u = -R^-1 G~^T(x) lam, held for Ts (over the box: its projection)."""
    if limited(program):
        u_free = s.local("u_free", NU)
        ops = (call(program, "control", "x_meas", "lam_new", u_free), *project(program, "u_new", u_free))
    else:
        ops = (call(program, "control", "x_meas", "lam_new", "u_new"),)
    return (), ops, (), (Copy("u", "c.u"),)


def _series_input(program: ir.Program, s: Scope):
    """Algorithm 2: u(t) = sum_k coef[k] t^k over [0, Ts]; hold its mean
    sum_k coef[k] Ts^k / (k + 1). Over a box: the projection of the mean is held, and
    input_at projects u(t) (both inside the box; the mean of the projected series would
    need quadrature)."""
    fields = (Field(Var("coef", M1, doc="series of u(t) over the current sample")),)
    a, b, coef = s.local("a", ("M1", "NX")), s.local("b", ("M1", "NX")), s.local("coef", M1)
    name = program.series.name
    if limited(program):
        u_free = s.local("u_free", NU)
        ops = (call(program, name, "x_meas", "lam_new", a, b, coef),
               Horner(u_free, coef, Setting("sample_time"), mean=True), *project(program, "u_new", u_free))
        at = (*load_limits(program), Horner("u_free", "c.coef", "t"), *project(program, "u", "u_free"))
    else:
        ops = (call(program, name, "x_meas", "lam_new", a, b, coef),
               Horner("u_new", coef, Setting("sample_time"), mean=True))
        at = (Horner("u", "c.coef", "t"),)
    return fields, ops, (Copy("c.coef", coef),), at


#: algorithm -> its input rule (program, the step's Scope: it declares its locals there),
#: returning (extra state fields, statements from lam_new to u_new, extra commits,
#: input_at statements; those name the step's and input_at's variables). Adding an
#: algorithm: a rule here, its name in model.ALGORITHMS, a line in docs/spec-format.md.
INPUT_RULES = {"simplified": _simplified_input, "series": _series_input}


#: How the generated docs describe each algorithm: (the controller, input_at).
DESCRIPTIONS = {"simplified": ("Algorithm 3: input held constant", "constant: the held input"),
                "series": ("Algorithm 2: series input", "the series"),
                "newton": ("the tracking TPBVP over the horizon by Newton, docs/newton.md",
                           "the series of the solution's input")}


def state(program: ir.Program) -> tuple[Field, ...]:
    extra = INPUT_RULES[program.algorithm](program, Scope())[0]
    return BASE_STATE + extra + TAIL_STATE + (PARAMETER_STATE if program.parameters else ())


def controller_init(program: ir.Program, fields: tuple[Field, ...]) -> Procedure:
    """lam from lam0 (zeros when NULL/None), every other field zero, step_size the spec's,
    runtime parameters the spec's values and theta computed from them."""
    s = Scope()
    lam0 = s.arg("lam0", NX, optional=True)
    body: list = [If(Present(lam0), (Copy("c.lam", lam0),), (Fill("c.lam"),))]
    for f in fields:
        v = f.var
        if v.name == "lam" or v.role == THETA:
            continue
        if v.name == "p":
            body += [Fill("c.p", values=tuple(val for _, val in program.parameters)),
                     call(program, "parameters", "c.p", theta_field(), s.local("r", ("NU", "NU")))]
            continue
        if v.shape == () and v.name in dict(program.settings):  # a tunable setting
            body.append(Assign("c." + v.name, Setting(v.name)))
        elif v.shape == ():
            body.append(Assign("c." + v.name, Const(0.0)))
        else:
            body.append(Fill("c." + v.name))
    body.append(Return(0))
    return s.procedure("controller_init", "Start the controller from lam0 (zeros if NULL).", body, state="write",
                       codes=((-1, "bad input (NULL or non-finite)"),))


def controller_step(program: ir.Program) -> Procedure:
    s = Scope()
    x_meas, x_ref, u = s.arg("x_meas", NX), s.arg("x_ref", NX), s.arg("u", NU, "out")
    d, lam_new, u_new = s.local("d", NX), s.local("lam_new", NX), s.local("u_new", NU)
    _, input_ops, commit, _ = INPUT_RULES[program.algorithm](program, s)
    descent: tuple = (call(program, "descent", "x_o", x_meas, x_ref, d),)
    if limited(program) and program.limits[2]:
        descent = anti_windup_descent(program, "x_o", x_meas, x_ref, d)
        s.declare((Var("z", NU), Var("v", NU), Var("dv", NU)))
    s.declare(limit_locals(program))
    body = (
        *load_limits(program),
        # M is evaluated at the previous measurement x_o (the current one on the first call).
        Choose("x_o", Flag("c.started"), "c.x_prev", x_meas),
        *descent,
        # lam <- lam + mu M(x_o) Q_f (x_f - x_ref), the sign corrected.
        Axpy(lam_new, "c.lam", "c.step_size", d),
        *input_ops,
        # an overflow anywhere (u_free too: the box would clamp an infinite input back to
        # a finite one) fails the step, the controller unchanged
        If(Not(Finite((lam_new, u_new) + (("u_free",) if limited(program) else ()))), (Return(-2),)),
        Copy("c.lam", lam_new),
        Copy("c.x_prev", x_meas),
        Copy("c.u", u_new),
        *commit,
        Assign("c.started", Const(1.0)),
        Copy(u, u_new),
        Return(0),
    )
    return s.procedure(
        "controller_step", f"One sample ({DESCRIPTIONS[program.algorithm][0]}): update lam from "
        "the measurement and this instant's reference, and return the input to hold for the next Ts.",
        body, state="write", codes=STEP_CODES)


def controller_input_at(program: ir.Program) -> Procedure:
    s = Scope()
    s.arg("t", ()), s.arg("u", NU, "out")
    ops = INPUT_RULES[program.algorithm](program, Scope())[3]
    if limited(program) and program.algorithm == "series":
        s.declare(limit_locals(program) + (Var("u_free", NU),))
    return s.procedure(
        "controller_input_at", f"u(t) for t in [0, Ts] after the last step "
        f"({DESCRIPTIONS[program.algorithm][1]}).",
        (If(Not(Flag("c.started")), (Return(-1),)), *ops, Return(0)), state="read",
        codes=((-1, "no step has been taken yet"),))


def offline_init(program: ir.Program) -> Procedure:
    """Algorithm 1 from lam_start (zeros if absent). 0 converged; 1 not converged (or
    diverged: the last finite iterate is returned); -1 bad input."""
    s = Scope()
    x0, x_target = s.arg("x0", NX), s.arg("x_target", NX)
    lam_start = s.arg("lam_start", NX, optional=True)
    step_size, tolerance = s.arg("step_size", ()), s.arg("tolerance", ())
    max_iterations = s.arg("max_iterations", (), dtype="long")
    # With runtime parameters it takes their coefficients theta (c->theta of a controller;
    # the frame's offline_init_ex passes the spec's), without it is offline_init_ex itself.
    theta = s.arg_var(theta_var()) if program.parameters else None
    lam = s.arg("lam", NX, "out")
    iterations = s.arg("iterations", (), "out", dtype="long", optional=True)
    cur, a, b, cs = s.local("cur", NX), s.local("a", ("M1", "NX")), s.local("b", ("M1", "NX")), s.local("cs", M1)
    x_f, d, norm2, tol2 = s.local("x_f", NX), s.local("d", NX), s.local("norm2", ()), s.local("tol2", ())
    it, status = s.local("it", (), dtype="long"), s.local("status", (), dtype="int")
    body = (
        If(Or(Less(tolerance, Const(0.0)), Less(max_iterations, Const(0.0))), (Return(-1),)),
        If(Present(lam_start), (Copy(cur, lam_start),), (Fill(cur),)),
        Assign(status, Const(1.0)),
        Assign(tol2, tolerance, tolerance),
        Loop(it, max_iterations, (
            call(program, program.series.name, x0, cur, a, b, cs, theta=theta),
            Horner(x_f, a, Setting("sample_time")),
            call(program, "descent", x0, x_f, x_target, d, theta=theta),
            Dot(norm2, d, d),
            If(Not(Finite((norm2,))), (Break(),)),  # diverged: keep the last finite iterate
            If(Less(norm2, tol2), (Assign(status, Const(0.0)), Break())),
            Axpy(cur, cur, step_size, d),
        )),
        Copy(lam, cur),
        If(Present(iterations), (Assign(iterations, it),)),
        If(Flag(status), (Return(1),)),
        Return(0),
    )
    return s.procedure(
        "offline_init_theta" if program.parameters else "offline_init_ex",
        "Algorithm 1: gradient descent on the series map phi from lam_start (zeros "
        "if NULL), at most max_iterations updates; *iterations (if not NULL) the updates done. "
        "Where M(x0) is rank-deficient the part of lam in its null space keeps its start value.",
        body, codes=((-1, "bad input"), (1, "not converged (or diverged): lam is the last finite iterate")))


def set_parameters(program: ir.Program) -> Procedure:
    """New runtime parameters: theta recomputed from them, nothing else; the controller is
    unchanged unless R stays positive definite and every coefficient finite."""
    s = Scope()
    p = s.arg("p", ("NP",))
    theta, r, st = s.local_var(theta_var()), s.local("r", ("NU", "NU")), s.local("st", (), dtype="int")
    box: tuple = ()
    codes = ((-1, "bad input (NULL or non-finite)"), (-2, "R is not symmetric positive definite"),
             (-3, "a coefficient is not finite"))
    if limited(program) and with_role(program.kernel("limits").inputs, THETA) is not None:
        # bounds that are runtime parameters: the new box must stay ordered
        u_lo, u_hi = s.local("u_lo", NU), s.local("u_hi", NU)
        box = (call(program, "limits", u_lo, u_hi, theta=theta), BoxCheck(u_lo, u_hi, st),
               If(Flag(st), (Return(-4),)))
        codes += ((-4, "u_min < u_max does not hold at these parameters"),)
    uref: tuple = ()
    uref_commit: tuple = ()
    doc = ""
    if program.algorithm == "newton" and with_role(program.kernel("newton_uref").inputs, THETA) is not None:
        # a cost.u_ref of the parameters (a hover thrust m g / 6) follows them; the warm
        # start (lam, lam_next) is kept: the next step's Newton iterations correct it
        u_ref = s.local("u_ref", NU)
        uref = (call(program, "newton_uref", u_ref, theta=theta), If(Not(Finite((u_ref,))), (Return(-3),)))
        uref_commit = (Copy("c.u_ref", u_ref),)
        doc = " c.u_ref is reset to cost.u_ref at the new values."
    return s.procedure(
        "controller_set_parameters", "Set the runtime parameters p (PARAMETER_NAMES order) and "
        "recompute the coefficients that depend on them." + doc,
        (call(program, "parameters", p, theta, r),
         SPD(r, st),
         If(Flag(st), (Return(-2),)),
         If(Not(Finite((theta,))), (Return(-3),)),
         *box,
         *uref,
         Copy("c.p", p), Copy(theta_field(), theta), *uref_commit, Return(0)),
        state="write", codes=codes)
