"""What every algorithm module shares: the base controller state, kernel calls (with
runtime parameters: `bind_theta`), subroutine building."""

from __future__ import annotations

import dataclasses

from .. import ir
from ..ir import (THETA, Arg, Call, Field, If, Loop, Invoke, Procedure, Scope, Var, theta_var, with_role)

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


#: Tuning constants of the Newton steps, named once: plan.newton_plan puts each into the
#: program's settings (header `<NAME>_<KEY>`, Python module `<KEY>`, manifest) under its
#: lower-case name. STEP_RATIO_LIMIT: the plain step J dlam = -res is refused when
#: |dlam|^2 > STEP_RATIO_LIMIT |damped step|^2 (10 times longer: a near-singular J's);
#: SUFFICIENT_DECREASE: it must lower |res|^2 to this fraction (|res| halved);
#: BACKTRACK: the line search's factor on alpha; CONVERGED_MERIT: |res|^2 below which the
#: iterations stop (|res| < 1e-15: the rest is rounding). CHORD_RATIO, CHORD_FLOOR: a
#: chord step (jacobian_reuse) is taken only where it lowers |res|^2 and ends below
#: CHORD_RATIO of it (|res| / 100: nearly what a Newton step from a warm start does; the
#: test |res| halved left the self-test's golden steps near the tolerance) or below
#: CHORD_FLOOR (|res| < 1e-12, rounding's neighbourhood, where no ratio can be kept); scale-
#: free, so runtime parameters and the tolerance never change the iterate; otherwise the
#: Jacobian is evaluated anew.
STEP_RATIO_LIMIT = 100.0
CHORD_RATIO = 1e-6
CHORD_FLOOR = 1e-24
SUFFICIENT_DECREASE = 0.25
BACKTRACK = 0.5
CONVERGED_MERIT = 1e-30

STEP_CODES = ((-1, "bad input (NULL or non-finite)"),
              (-2, "non-finite result (step_size too large?)"))


def theta_field() -> str:
    """`c.<field>` of the controller's field with role THETA (PARAMETER_STATE's)."""
    return "c." + with_role(PARAMETER_STATE, THETA).var.name


def call(program: ir.Program, kernel: str, *args: str, theta: str | None = None) -> Call:
    """Call `kernel` with `args` (its declared inputs, then outputs, in order), passing
    `theta` where the kernel declares the runtime-parameter coefficients."""
    k = program.kernel(kernel)
    slots = [t.role == THETA for t in k.inputs] + [False] * len(k.outputs)
    theta = theta_field() if theta is None and any(slots) else theta
    given = iter(args)
    full = tuple(theta if is_theta else next(given) for is_theta in slots)
    if next(given, None) is not None:
        raise ValueError(f"{kernel}: too many arguments")
    return Call(kernel, full)


def limited(program: ir.Program) -> bool:
    return bool(program.limits)


def _has(program: ir.Program, kernel: str) -> bool:
    try:
        program.kernel(kernel)
        return True
    except KeyError:
        return False


PARAMETER_STATE = (
    Field(Var("p", ("NP",), doc="runtime parameters (PARAMETER_NAMES order); set_parameters")),
    Field(theta_var("coefficients that depend on them, computed when they are set")),
)


def _by_name(program: ir.Program, kernel: str, names: dict) -> Call:
    """A call of `kernel` with its declared tensors named through `names` (theta left out:
    bind_theta passes it)."""
    k = program.kernel(kernel)
    return Call(kernel, tuple(names[t.name] for t in k.inputs + k.outputs if t.role != THETA))


def subroutine(name: str, doc: str, args, body, pool, state: str = "none", codes=()) -> Procedure:
    """An internal procedure: `args` (Var, intent) pairs, its locals the variables of
    `pool` the body mentions and the arguments do not name."""
    s = Scope(pool)
    for v, intent in args:
        s.arg_var(v, intent)
    return s.procedure(name, doc, body, state=state, codes=codes, internal=True)


def _only_used(local_vars, body) -> tuple[Var, ...]:
    """The locals the body mentions (the C build refuses an unused variable)."""
    used = ir.names(body)
    return tuple(v for v in local_vars if v.name in used)


def bind_theta(program: ir.Program, proc: Procedure) -> Procedure:
    """`proc` with theta passed to every kernel that declares it and was called without it
    (newton's procedures are written without runtime parameters): a procedure on the
    controller passes c.theta; one without a controller (newton_solve) takes theta as an
    argument before its outputs and is renamed <name>_theta, as offline_init_theta (the
    frame's <name> passes the spec's values). Nothing changes without runtime parameters."""
    if not program.parameters:
        return proc
    used = [False]
    name = theta_field() if proc.state != "none" else theta_var().name

    def fix(ops):
        out = []
        for op in ops:
            if isinstance(op, Call):
                k = program.kernel(op.kernel)
                slots = [t.role == THETA for t in k.inputs] + [False] * len(k.outputs)
                if any(slots) and len(op.args) == len(slots) - sum(slots):
                    given = iter(op.args)
                    op = Call(op.kernel, tuple(name if t else next(given) for t in slots))
                    used[0] = True
            elif isinstance(op, Invoke):
                callee = program.procedure(op.proc)
                slots = [a.var.role == THETA and callee.state == "none" for a in callee.args]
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
    if with_role(proc.args, THETA) is not None:
        return dataclasses.replace(proc, body=body)
    first_out = next((i for i, a in enumerate(proc.args) if a.intent == "out"), len(proc.args))
    args = proc.args[:first_out] + (Arg(theta_var()),) + proc.args[first_out:]
    if proc.internal:  # a subroutine keeps its name: its callers pass theta (above)
        return dataclasses.replace(proc, args=args, body=body)
    return dataclasses.replace(proc, name=proc.name + "_theta", args=args, body=body,
                               doc=proc.doc + " theta: the runtime-parameter coefficients (c->theta of a controller).")
