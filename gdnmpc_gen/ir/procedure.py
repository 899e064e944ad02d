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

from .kernel import (THETA, Const, Kernel, SeriesKernel)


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
class Setting:
    """A compile-time setting of the Program (``sample_time``, ``step_size``, ...)."""
    name: str


Scalar = Union[str, Const, Setting]


# conditions
@dataclass(frozen=True)
class Finite:
    names: tuple[str, ...]


@dataclass(frozen=True)
class Less:
    a: Scalar
    b: Scalar


@dataclass(frozen=True)
class Flag:
    """A non-zero int scalar."""
    name: str


@dataclass(frozen=True)
class Present:
    name: str


@dataclass(frozen=True)
class Not:
    a: "Cond"


@dataclass(frozen=True)
class Or:
    a: "Cond"
    b: "Cond"


Cond = Union[Finite, Less, Flag, Present, Not, Or]


# statements
@dataclass(frozen=True)
class Call:
    """Call a kernel: ``args`` name its declared inputs, then its outputs, in order."""
    kernel: str
    args: tuple[str, ...]


@dataclass(frozen=True)
class Axpy:
    """dst = a + alpha b (vectors of one size; dst may be a)."""
    dst: str
    a: str
    alpha: Scalar
    b: str


@dataclass(frozen=True)
class Copy:
    dst: str
    src: str


@dataclass(frozen=True)
class Fill:
    """dst = value everywhere, or dst = values element by element."""
    dst: str
    value: float = 0.0
    values: tuple[float, ...] = ()


@dataclass(frozen=True)
class SPD:
    """status (int) = 0 if the (n, n) matrix A is symmetric positive definite (every pivot
    of its LDL^T factorisation > 0, no square root), else 1."""
    A: str
    status: str


@dataclass(frozen=True)
class Horner:
    """dst[i] = sum_k coef[k][i] t^k by Horner's rule; with ``mean``, sum_k coef[k][i]
    t^k / (k+1), the mean of the series over [0, t]. coef is (M1, n)."""
    dst: str
    coef: str
    t: Scalar
    mean: bool = False


@dataclass(frozen=True)
class Row:
    """dst = row `index` of src, read as rows of size(dst) (index an int scalar: a loop
    counter, a setting); with ``mean``, (row index + row index+1) / 2, the midpoint mean of
    two nodes (a reference over the horizon given at its nodes)."""
    dst: str
    src: str
    index: Scalar
    mean: bool = False


@dataclass(frozen=True)
class Dot:
    """Scalar dst = a . b; with ``add``, dst = dst + a . b (a sum of squares over blocks)."""
    dst: str
    a: str
    b: str
    add: bool = False


@dataclass(frozen=True)
class Assign:
    """Scalar dst = value, or value * factor; plus `plus` when given (newton's switching
    times: a bisection needs a sum)."""
    dst: str
    value: Scalar
    factor: Scalar | None = None
    plus: Scalar | None = None


@dataclass(frozen=True)
class Choose:
    """dst names `a` if cond else `b` (an alias: nothing is copied). dst is a local."""
    dst: str
    cond: Cond
    a: str
    b: str


@dataclass(frozen=True)
class Clamp:
    """dst = min(max(dst, lo), hi) element-wise (lo, hi vectors of dst's size)."""
    dst: str
    lo: str
    hi: str


@dataclass(frozen=True)
class ProjectBox:
    """dst = argmin over lo <= v <= hi of (v - src)^T W (v - src), W (n, n) symmetric
    positive definite (``weight``, row-major): the minimiser of the Hamiltonian over the
    input box when src is the unconstrained u* and W = R (H is quadratic in u with Hessian
    R, so H(u) - H(u*) = 1/2 (u - u*)^T R (u - u*)). Exact, by a primal active-set method:
    start from the clamp of src with the clamped entries in the working set; each
    iteration solves the equality-constrained problem on the free entries (Gaussian
    elimination, as `Solve`), steps to it or to the first bound in the way (which joins the
    working set), and at a subspace minimiser releases the bound whose multiplier has the
    wrong sign (the largest violation), stopping when none has. The iterate is feasible
    throughout; at most 4 n + 4 iterations (then the last feasible iterate); a final clamp
    keeps rounding inside the box. dst must not be src."""
    dst: str
    src: str
    weight: str
    lo: str
    hi: str


@dataclass(frozen=True)
class Freeze:
    """Conditional integration (anti-windup): dst[i] = 0 wherever value[i] >= hi[i] and
    change[i] > 0, or value[i] <= lo[i] and change[i] < 0, i.e. where an update would push
    an input already at or beyond a bound further out. All five of one size."""
    dst: str
    value: str
    change: str
    lo: str
    hi: str


@dataclass(frozen=True)
class BoxCheck:
    """status (int) = 0 if lo[i] < hi[i] for every i, else 1 (a box set at run time)."""
    lo: str
    hi: str
    status: str


@dataclass(frozen=True)
class Solve:
    """x = A^-1 b for a small dense (n, n) A (Gaussian elimination, partial pivoting, on
    copies: A and b are unchanged); ``status`` (int local) is set to 0, or 1 when a pivot
    is zero or the result non-finite. b (and x) may be an (n, r) row-major block: r
    right-hand sides on one factorisation (the multiple-shooting sweep's W^-1 [Y y])."""
    x: str
    A: str
    b: str
    status: str


@dataclass(frozen=True)
class MatMul:
    """dst = [add] + sign op(a) op(b), row-major: op(a) is (rows, inner), a^T when trans_a
    (a stored (inner, rows)); op(b) is (inner, cols), b^T when trans_b; inner = size(a) /
    rows, cols = size(dst) / rows (a vector is one column). dst must not be a or b; add,
    of dst's size, may be dst. The small dense blocks of the multiple-shooting sweep."""
    dst: str
    a: str
    b: str
    rows: int
    trans_a: bool = False
    trans_b: bool = False
    add: str | None = None
    sign: float = 1.0


@dataclass(frozen=True)
class Transpose:
    """dst (cols, rows) = src^T for a row-major src (rows, cols); dst must not be src."""
    dst: str
    src: str
    rows: int


@dataclass(frozen=True)
class GetRow:
    """dst = row `index` of src, a (rows, size of dst) block; with ``reverse`` the row
    rows - 1 - index (a backward sweep over nodes with a forward loop counter). index is
    an integer scalar (a loop counter)."""
    dst: str
    src: str
    index: str
    reverse: bool = False


@dataclass(frozen=True)
class PutRow:
    """Row `index` (``reverse``: rows - 1 - index) of dst, a (rows, size of src) block, =
    src; the rest of dst unchanged."""
    dst: str
    src: str
    index: str
    reverse: bool = False


@dataclass(frozen=True)
class If:
    cond: Cond
    then: tuple["Op", ...]
    orelse: tuple["Op", ...] = ()


@dataclass(frozen=True)
class Loop:
    """for (counter = 0; counter < count; ++counter) body; counter keeps its value after a
    Break (and equals count after a full run)."""
    counter: str
    count: Scalar
    body: tuple["Op", ...]


@dataclass(frozen=True)
class Break:
    pass


@dataclass(frozen=True)
class Return:
    """Return `code`: an int, or the name of an int scalar (a subroutine's status passed on)."""
    code: int | str


@dataclass(frozen=True)
class Invoke:
    """Call the internal procedure `proc` (a subroutine: a static C function, a Python
    function) with `args`, its declared arguments in order; an out or inout argument's
    value is the callee's on return. ``status`` (an int local) receives its return code."""
    proc: str
    args: tuple[str, ...]
    status: str | None = None


Op = Union[Call, Axpy, Copy, Fill, Horner, Row, Dot, Assign, Choose, Clamp, ProjectBox, Freeze, BoxCheck, Solve, SPD,
           MatMul, Transpose, GetRow, PutRow,
           If, Loop, Break, Return, Invoke]


#: The fields of each statement that name variables (the others name a kernel or a
#: procedure, or hold numbers and flags): the one definition of "which names an op uses".
NAME_FIELDS: dict[type, tuple[str, ...]] = {
    Call: ("args",), Invoke: ("args", "status"), Axpy: ("dst", "a", "alpha", "b"), Copy: ("dst", "src"),
    Fill: ("dst",), SPD: ("A", "status"), Horner: ("dst", "coef", "t"), Row: ("dst", "src", "index"),
    Dot: ("dst", "a", "b"), Assign: ("dst", "value", "factor", "plus"), Choose: ("dst", "a", "b"),
    Clamp: ("dst", "lo", "hi"), ProjectBox: ("dst", "src", "weight", "lo", "hi"),
    Freeze: ("dst", "value", "change", "lo", "hi"), BoxCheck: ("lo", "hi", "status"),
    Solve: ("x", "A", "b", "status"), MatMul: ("dst", "a", "b", "add"), Transpose: ("dst", "src"),
    GetRow: ("dst", "src", "index"), PutRow: ("dst", "src", "index"), If: (), Loop: ("counter", "count"),
    Break: (), Return: ("code",)}


#: The fields each statement writes (a Call's and an Invoke's outputs come from the
#: callee's declaration): verify_procedure checks every one of them the same way.
WRITE_FIELDS: dict[type, tuple[str, ...]] = {
    Axpy: ("dst",), Copy: ("dst",), Fill: ("dst",), SPD: ("status",), Horner: ("dst",), Row: ("dst",),
    Dot: ("dst",), Assign: ("dst",), Clamp: ("dst",), ProjectBox: ("dst",), Freeze: ("dst",),
    BoxCheck: ("status",), Solve: ("x", "status"), MatMul: ("dst",), Transpose: ("dst",), GetRow: ("dst",),
    PutRow: ("dst",), Loop: ("counter",), Invoke: ("status",)}


def walk(ops):
    """Every statement, nested ones included, in program order."""
    for op in ops:
        yield op
        if isinstance(op, If):
            yield from walk(op.then)
            yield from walk(op.orelse)
        elif isinstance(op, Loop):
            yield from walk(op.body)


def op_names(op) -> set[str]:
    """The variable names one statement mentions (its condition's too, not a nested body's)."""
    out: set[str] = set()
    for f in NAME_FIELDS[type(op)]:
        v = getattr(op, f)
        if isinstance(v, str):
            out.add(v)
        elif isinstance(v, tuple):
            out.update(x for x in v if isinstance(x, str))
    if isinstance(op, (If, Choose)):
        out.update(n for n, _ in _cond_names(op.cond))
    return out


def names(ops) -> set[str]:
    """Every variable name the statements, nested ones included, mention."""
    out: set[str] = set()
    for op in walk(ops):
        out |= op_names(op)
    return out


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


def _cond_names(c) -> list[tuple[str, str]]:
    """(name, role) pairs a condition reads; role "vector", "scalar", "flag" or "present"."""
    if isinstance(c, Finite):
        return [(n, "any") for n in c.names]
    if isinstance(c, Less):
        return [(n, "scalar") for n in (c.a, c.b) if isinstance(n, str)]
    if isinstance(c, Flag):
        return [(c.name, "scalar")]
    if isinstance(c, Present):
        return [(c.name, "present")]
    if isinstance(c, Not):
        return _cond_names(c.a)
    if isinstance(c, Or):
        return _cond_names(c.a) + _cond_names(c.b)
    raise ValueError(f"unknown condition {c!r}")
