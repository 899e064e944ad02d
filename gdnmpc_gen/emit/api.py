"""The API's int functions and their signatures, read once by every host wrapper.

The C procedure table (`<name>_procedure`), cbuild's ctypes layer, the Python module's
Controller and the C++ wrapper all loop over this list instead of listing arguments by
hand. It holds the program's non-internal procedures and, after them, the C's thin
wrappers at the spec's values: with runtime parameters each `*_theta` procedure without
its `theta` (`offline_init_ex`, `newton_solve`, ...), and `offline_init` (offline_init_ex at
the spec's step size, tolerance and iteration cap, without the iteration count).
"""

from __future__ import annotations

from dataclasses import dataclass

from .. import ir

# offline_init_ex's arguments that offline_init fixes (the settings) or drops
_OFFLINE_FIXED = ("step_size", "tolerance", "max_iterations", "iterations")
_AT_SPEC = {"offline_init_theta": "offline_init_ex"}  # the rest drop the suffix
STATES = ("none", "read", "write")  # the table's state code is the index


@dataclass(frozen=True)
class ApiFunction:
    """One int function of the C API. ``calls``: the function a wrapper forwards to ("" for
    a procedure of the IR)."""
    name: str
    state: str
    args: tuple[ir.Arg, ...]
    doc: str
    codes: tuple[tuple[int, str], ...] = ()
    calls: str = ""

    @property
    def inputs(self) -> tuple[ir.Arg, ...]:
        return tuple(a for a in self.args if a.intent == "in")

    @property
    def outputs(self) -> tuple[ir.Arg, ...]:
        return tuple(a for a in self.args if a.intent != "in")


def api_functions(program: ir.Program) -> list[ApiFunction]:
    """The procedures of the API, then the spec-value wrappers the C source defines."""
    out = [ApiFunction(p.name, p.state, p.args, p.doc, p.codes)
           for p in program.procedures if not p.internal]
    if program.parameters:
        out += [ApiFunction(_AT_SPEC.get(f.name, f.name[:-len("_theta")]), f.state,
                            tuple(a for a in f.args if a.var.role != ir.THETA),
                            f"{f.name} at the spec's parameter values.", f.codes, f.name)
                for f in list(out) if f.name.endswith("_theta")]
    ex = next((f for f in out if f.name == "offline_init_ex"), None)
    if ex is not None:
        out.append(ApiFunction("offline_init", "none",
                               tuple(a for a in ex.args if a.var.name not in _OFFLINE_FIXED),
                               "Algorithm 1 with the spec's step size, tolerance and iteration cap. 0: "
                               "converged; 1: not converged (or diverged), lam = last finite iterate; -1: bad "
                               "input. Where M(x0) is rank-deficient the part of lam in its null space keeps "
                               "its start value.", ex.codes, ex.name))
    return out
