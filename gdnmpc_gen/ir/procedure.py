"""The procedural layer: each controller algorithm once, as data.

A Procedure is a function of the generated API (controller_step, offline_init_ex, ...) or
an internal subroutine, written in a handful of statements over named vectors and
scalars: kernel calls, vector updates, Horner evaluation of a series, a small dense solve,
clamps, loops, branches, invocations and return codes. interp executes it; each printer
renders it; templates only frame it. Names: an argument, a local, or ``c.<field>`` for a
field of the controller state. Dimensions are symbolic ("NX", "NU", "M1" = M + 1) or
integers, resolved by `Program.dim`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Union

from .kernel import (THETA, Kernel, SeriesKernel)
from .ops import *  # noqa: F401,F403 - the statements, as before the split
from .ops import _cond_names  # noqa: F401


Dim = Union[int, str]


@dataclass(frozen=True)
class Var:
    """A vector (shape (n,) or a row-major (r, n) block) or a scalar (shape ()).
    dtype: "real", "int" (C int: flags, codes) or "long" (C long: counts). ``role``: THETA
    for the runtime-parameter coefficients (what bind_theta and the wrappers look for)."""
    name: str
    shape: tuple[Dim, ...] = ()
    dtype: str = "real"
    doc: str = ""
    role: str = ""


def theta_var(doc: str = "") -> Var:
    """The runtime-parameter coefficients as a procedure's variable or a field (NTH of them)."""
    return Var(THETA, ("NTH",), doc=doc, role=THETA)


@dataclass(frozen=True)
class Arg:
    """A procedure argument. ``intent`` "in" or "out"; an "in" vector or real scalar is
    checked finite on entry (-1 otherwise), a pointer checked non-NULL unless
    ``optional`` (then `Present(name)` tells whether it was given)."""
    var: Var
    intent: str = "in"
    optional: bool = False


@dataclass(frozen=True)
class Field:
    """A field of the controller state (the C struct, the Python Controller's attributes).
    ``tunable``: a user may write it between steps (documented in the struct)."""
    var: Var
    tunable: bool = False


@dataclass(frozen=True)
class Procedure:
    """A function of the generated API returning an int status. ``state`` is "none", "read"
    or "write": whether it takes the controller (`c`) and may change it. ``codes`` maps
    each non-zero status to its meaning (the Python wrappers raise with it).
    ``internal``: a subroutine of other procedures (`Invoke`), not part of the API: no
    checks on entry, "inout" arguments allowed, one copy in the generated code however
    often it is called; it takes the controller only if its callers do."""
    name: str
    doc: str
    args: tuple[Arg, ...]
    locals: tuple[Var, ...]
    body: tuple[Op, ...]
    state: str = "none"
    codes: tuple[tuple[int, str], ...] = ()
    internal: bool = False


class Ref(str):
    """A variable's handle from a `Scope`: its name (what the statements hold; a str, so
    every statement, printer and interp takes it as before) with its declaration ``var``
    (name, shape, dtype, role)."""
    var: Var

    def __new__(cls, var: Var) -> "Ref":
        r = super().__new__(cls, var.name)
        r.var = var
        return r

    def __reduce__(self):
        return (Ref, (self.var,))


class Scope:
    """Builds a procedure's declarations: `arg` and `local` declare a variable and return
    its handle (a `Ref`), in declaration order; `procedure` makes the Procedure from them
    and a body. ``pool``: variables shared by several procedures' helpers (newton's
    shooting), of which a procedure takes as locals those its body mentions; a declared
    local the body does not mention is an error (the C build refuses an unused variable)."""

    def __init__(self, pool: tuple[Var, ...] = ()):
        self.args: list[Arg] = []
        self.locals: list[Var] = []
        self.pool = tuple(pool)

    def _taken(self, name: str) -> None:
        if any(a.var.name == name for a in self.args) or any(v.name == name for v in self.locals):
            raise ValueError(f"{name} declared twice")

    def arg(self, name: str, shape: tuple[Dim, ...] = (), intent: str = "in", dtype: str = "real",
            optional: bool = False, role: str = "", doc: str = "") -> Ref:
        return self.arg_var(Var(name, shape, dtype, doc, role), intent, optional)

    def arg_var(self, var: Var, intent: str = "in", optional: bool = False) -> Ref:
        self._taken(var.name)
        self.args.append(Arg(var, intent, optional))
        return Ref(var)

    def local(self, name: str, shape: tuple[Dim, ...] = (), dtype: str = "real", role: str = "",
              doc: str = "") -> Ref:
        return self.local_var(Var(name, shape, dtype, doc, role))

    def local_var(self, var: Var) -> Ref:
        self._taken(var.name)
        self.locals.append(var)
        return Ref(var)

    def declare(self, vars_) -> tuple[Ref, ...]:
        """Locals declared elsewhere (limits.limit_locals: shared by several procedures)."""
        return tuple(self.local_var(v) for v in vars_)

    def procedure(self, name: str, doc: str, body, **kw) -> Procedure:
        """The Procedure (``kw``: state, codes, internal): the declared arguments, the
        declared locals, then the pool's variables the body mentions (not arguments)."""
        body = tuple(body)
        used = names(body)
        unused = [v.name for v in self.locals if v.name not in used]
        if unused:
            raise ValueError(f"procedure {name}: locals {unused} declared but not used")
        taken = {a.var.name for a in self.args} | {v.name for v in self.locals}
        pooled = tuple(v for v in self.pool if v.name in used and v.name not in taken)
        return Procedure(name, doc, tuple(self.args), tuple(self.locals) + pooled, body, **kw)


@dataclass(frozen=True)
class Program:
    """Everything an emitter needs: the kernels, the controller state and procedures, and
    plain-number settings."""
    name: str
    description: str
    tool_version: str
    source: str
    source_sha256: str
    states: tuple[str, ...]
    inputs: tuple[str, ...]
    taylor_order: int
    series_order: int
    # The controller settings (model.CONTROLLER_SETTINGS: sample_time, step_size, tolerance,
    # max_iterations, algorithm, ...), in header order, read as attributes
    # (`program.sample_time`). A float is a real setting, an int a count, a str a choice.
    settings: tuple[tuple[str, Union[float, int, str]], ...]
    kernels: tuple[Kernel, ...]
    series: SeriesKernel
    x_bar: tuple[float, ...] = field(default=())
    state: tuple[Field, ...] = field(default=())
    procedures: tuple[Procedure, ...] = field(default=())
    # runtime parameters (spec order, spec values) and the size of theta, the coefficients
    # that depend on them (computed by the kernel `parameters`); empty / 0 without any
    parameters: tuple[tuple[str, float], ...] = field(default=())
    ntheta: int = 0
    # the input box (u_min, u_max, anti_windup) of the spec's constraints (+-inf: no
    # bound), () without one; the procedures read it through the kernel `limits`
    limits: tuple = field(default=())
    # algorithm newton: what plan.newton_plan chose and why, (key, value, why) per choice
    # (the manifest records it), () for the other algorithms
    plan: tuple[tuple[str, Union[float, int, str], str], ...] = field(default=())

    @property
    def nx(self) -> int:
        return len(self.states)

    @property
    def nu(self) -> int:
        return len(self.inputs)

    def dim(self, d: Dim) -> int:
        if isinstance(d, int):
            return d
        return {"NX": self.nx, "NU": self.nu, "M1": self.series_order + 1,
                "NP": len(self.parameters), "NTH": self.ntheta}[d]

    def size(self, var: Var) -> int:
        n = 1
        for d in var.shape:
            n *= self.dim(d)
        return n

    def __getattr__(self, name):
        for k, v in self.__dict__.get("settings", ()):
            if k == name:
                return v
        raise AttributeError(name)

    def setting(self, name: str):
        return dict(self.settings)[name]

    def kernel(self, name: str) -> Kernel | SeriesKernel:
        for k in self.kernels + (self.series,):
            if k.name == name:
                return k
        raise KeyError(name)

    def procedure(self, name: str) -> Procedure:
        for p in self.procedures:
            if p.name == name:
                return p
        raise KeyError(name)
