"""The controller algorithms, each written once as IR procedures (ir.Procedure).

interp executes these, the C and Python printers render them, the templates only frame
them (header, struct, wrappers, docs). An algorithm is a pair (state fields, step
statements); `attach` adds the controller state and every procedure to a Program.

The rooms: `paper` (the paper's Algorithms 1-3 and set_parameters), `newton` (algorithm
newton by single shooting), `shooting` (its multiple shooting), `limits` (the input box),
`common` (the base state, kernel calls, runtime parameters, subroutine building).
"""

from __future__ import annotations

import dataclasses

from .. import ir
from .common import *  # noqa: F401,F403 - the package's names, as before the split
from .common import BASE_STATE, PARAMETER_STATE, TAIL_STATE, bind_theta
from .limits import *  # noqa: F401,F403
from .newton import *  # noqa: F401,F403
from .newton import (GROW_STATE, NEWTON_STATE, VIOLATION_STATE, constrained, grows, multiplier_state, reuse_workspace,
                     newton_init, newton_input_at,
                     newton_solve, newton_step,
                     newton_subroutines)
from .paper import *  # noqa: F401,F403
from .paper import (INPUT_RULES, controller_init, controller_input_at, controller_step, offline_init,
                    set_parameters, state)
from .shooting import *  # noqa: F401,F403
from .shooting import ms_solve, ms_state, ms_step, ms_subroutines, ms_workspace
from .common import _by_name, _has, _only_used  # noqa: F401 - used by the tests
from .limits import _active_set, _changed, _free_and_bound, _side  # noqa: F401


def attach(program: ir.Program) -> ir.Program:
    """The program with its controller state and procedures, each verified."""
    if program.algorithm == "newton":
        multiple = program.setting("shooting") == "multiple"
        fields = BASE_STATE + NEWTON_STATE + (GROW_STATE if grows(program) else ()) \
            + (VIOLATION_STATE if constrained(program) else ()) + multiplier_state(program) \
            + (ms_state(program) if multiple else ()) + TAIL_STATE \
            + (PARAMETER_STATE if program.parameters else ()) + (ms_workspace(program) if multiple else reuse_workspace(program))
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
                 step(with_state, preview=True), solve(with_state, preview=True))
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
