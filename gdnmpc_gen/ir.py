"""The language-neutral program every emitter renders.

Two kinds of kernel, both in three-address form over real numbers:

* ``Kernel``: straight-line code. ``Lin`` is an affine combination, ``Mul`` a product,
  ``Store`` writes an output element. This is all a polynomial needs, and after the
  Taylor step every function of the model is a polynomial.
* ``SeriesKernel``: a Taylor integrator (Jorba & Zou, heyoka). Every temporary is a
  power series truncated at order M, stored as M+1 coefficients. The body runs once per
  order k = 0..M-1: ``Lin`` acts coefficient-wise (its constant only at k = 0), ``Mul``
  is the Cauchy product c[k] = sum_j a[j] b[k-j] (``Mul(d, a, a)`` a Cauchy square,
  2 sum_{j < k-j} a[j] a[k-j] + a[k/2]^2: about half the products), and ``Rate`` closes the recurrence
  x[k+1] = xdot[k] / (k+1). ``final`` (a sub-list of the body) runs once more at k = M to
  complete the input series u[M].

Operands are ``Const``, ``Temp`` (an earlier temporary) or ``Elem`` (an element of a
named input array, flat row-major index). Nothing here knows SymPy.
"""

from __future__ import annotations

import dataclasses
import heapq
from dataclasses import dataclass, field
from typing import Union


@dataclass(frozen=True)
class Const:
    value: float


@dataclass(frozen=True)
class Temp:
    id: int


@dataclass(frozen=True)
class Elem:
    arg: str
    index: int


Operand = Union[Const, Temp, Elem]


@dataclass(frozen=True)
class Lin:
    """dst = const + sum(coef * src)."""
    dst: int
    const: float
    terms: tuple[tuple[float, Operand], ...]


@dataclass(frozen=True)
class Mul:
    """dst = a * b (a Cauchy product inside a SeriesKernel)."""
    dst: int
    a: Operand
    b: Operand


@dataclass(frozen=True)
class Div:
    """dst = a / b (straight-line kernels only: the parameter kernel, run when runtime
    parameters are set, never in a step)."""
    dst: int
    a: Operand
    b: Operand


@dataclass(frozen=True)
class Store:
    """arg[index] = src (inside a SeriesKernel: the k-th coefficient of output `arg`)."""
    arg: str
    index: int
    src: Operand


@dataclass(frozen=True)
class Rate:
    """Series of state `arg` (`x` or `lam`), element `index`: coef[k+1] = src[k] / (k+1)."""
    arg: str
    index: int
    src: Operand


Stmt = Union[Lin, Mul, Div, Store, Rate]
DEFS = (Lin, Mul, Div)  # statements that define a temporary


def numbers(stmt: Stmt) -> list[float]:
    """Every numeric literal of a statement: a Lin's constant and coefficients, and the
    values of Const operands (what must be finite before a printer writes it)."""
    if isinstance(stmt, Lin):
        return [stmt.const] + [c for c, _ in stmt.terms] + \
            [o.value for _, o in stmt.terms if isinstance(o, Const)]
    ops = (stmt.a, stmt.b) if isinstance(stmt, (Mul, Div)) else (stmt.src,)
    return [o.value for o in ops if isinstance(o, Const)]


@dataclass(frozen=True)
class Tensor:
    name: str
    shape: tuple[int, ...]
    doc: str = ""

    @property
    def size(self) -> int:
        n = 1
        for s in self.shape:
            n *= s
        return n


@dataclass(frozen=True)
class Kernel:
    name: str
    doc: str
    inputs: tuple[Tensor, ...]
    outputs: tuple[Tensor, ...]
    body: tuple[Stmt, ...]
    ntemps: int


@dataclass(frozen=True)
class SeriesVar:
    """A series the kernel integrates: ``Elem(name, i)`` in the body is its coefficient
    series, ``init`` (an input, (n,)) its value at t = 0, ``coef`` (an output, (M+1, n))
    its coefficients, ``Rate(name, i, src)`` closes coef[k+1] = src[k] / (k+1)."""
    name: str
    init: str
    coef: str
    size: int


@dataclass(frozen=True)
class SeriesKernel:
    """A Taylor integrator over declared series (``series``: x from x0 into a, lam from
    lam0 into b for the PMP system). ``inputs`` are the initial values, ``outputs`` the
    coefficient arrays (M+1, n): the series' own and those written by ``Store`` (u's
    series c). A kernel of forward sensitivities is another SeriesKernel with its own
    declaration; nothing downstream fixes the names or the count."""
    name: str
    doc: str
    order: int
    inputs: tuple[Tensor, ...]
    outputs: tuple[Tensor, ...]
    series: tuple[SeriesVar, ...]
    body: tuple[Stmt, ...]
    final: tuple[Stmt, ...]
    ntemps: int
    given: tuple[SeriesVar, ...] = ()
    # The direction phase (a tangent kernel, ``tangent``): after the body has run for every
    # order, ``dbody`` (``dfinal`` at k = M) runs for k = 0..M once per direction j <
    # ``dirs``, reading the body's temporaries. ``dnames`` are its direction-blocked series
    # and stored outputs (width dirs * w, direction j at j w .. j w + w - 1): there an
    # element or a Rate/Store index i < w is direction j's element j w + i, so the phase's
    # code is one direction's and the directions' temporaries share storage.
    dirs: int = 0
    dbody: tuple[Stmt, ...] = ()
    dfinal: tuple[Stmt, ...] = ()
    dnames: tuple[str, ...] = ()
    # temporary id -> storage row of M+1 coefficients (``allocate``); () is one row each
    slots: tuple[int, ...] = ()

    @property
    def rows(self) -> int:
        """Storage rows of M+1 coefficients the temporaries need (the printers' s array)."""
        return max(self.slots) + 1 if self.slots else self.ntemps

    def row(self, temp: int) -> int:
        return self.slots[temp] if self.slots else temp

    def dwidth(self, name: str) -> int:
        """Per-direction width of a direction-blocked series (by its name, init or coef)
        or stored output."""
        for v in self.series:
            if name in (v.name, v.init, v.coef):
                return v.size // self.dirs
        return next(t.shape[1] for t in self.outputs if t.name == name) // self.dirs

    def stored(self) -> tuple[Tensor, ...]:
        """Outputs written by Store (not the coefficient arrays of a series)."""
        own = {v.coef for v in self.series}
        return tuple(t for t in self.outputs if t.name not in own)

    def scalars(self) -> tuple[Tensor, ...]:
        """Inputs that are neither an initial value nor a given series: constants over t
        (the runtime-parameter coefficients theta). ``Elem(name, i)`` of one is the constant
        series (value, 0, 0, ...)."""
        used = {v.init for v in self.series + self.given}
        return tuple(t for t in self.inputs if t.name not in used)

    def operands(self) -> dict[str, tuple[str, int]]:
        """Series name -> (array holding its coefficients, width): integrated and given."""
        out = {v.name: (v.coef, v.size) for v in self.series}
        out.update({g.name: (g.init, g.size) for g in self.given})
        return out


def pmp_series(name: str, doc: str, order: int, nx: int, nu: int, body, final, ntemps) -> SeriesKernel:
    """The PMP system's kernel: x(0) = x0, lam(0) = lam0 in; a, b (M+1, NX), c (M+1, NU) out."""
    m1 = order + 1
    return SeriesKernel(
        name=name, doc=doc, order=order,
        inputs=(Tensor("x0", (nx,)), Tensor("lam0", (nx,))),
        outputs=(Tensor("a", (m1, nx)), Tensor("b", (m1, nx)), Tensor("c", (m1, nu))),
        series=(SeriesVar("x", "x0", "a", nx), SeriesVar("lam", "lam0", "b", nx)),
        body=tuple(body), final=tuple(final), ntemps=ntemps)


# ---------------------------------------------------------------------------------------
# The procedural layer: each controller algorithm once, as data
#
# A Procedure is a function of the generated API (controller_step, offline_init_ex, ...)
# written in a handful of statements over named vectors and scalars: kernel calls, vector
# updates, Horner evaluation of a series, a small dense solve, clamps, loops, branches and
# return codes. interp executes it; each printer renders it; templates only frame it.
#
# Names: an argument, a local, or ``c.<field>`` for a field of the controller state.
# Dimensions are symbolic ("NX", "NU", "M1" = M + 1) or integers, resolved by
# `Program.dim`, so printers write `<NAME>_NX` rather than a number.

Dim = Union[int, str]


@dataclass(frozen=True)
class Var:
    """A vector (shape (n,) or a row-major (r, n) block) or a scalar (shape ()).
    dtype: "real", "int" (C int: flags, codes) or "long" (C long: counts)."""
    name: str
    shape: tuple[Dim, ...] = ()
    dtype: str = "real"
    doc: str = ""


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


# ---------------------------------------------------------------------------------------
# Checks and counts read off the IR


def _operands(stmt: Stmt) -> tuple[Operand, ...]:
    if isinstance(stmt, Lin):
        return tuple(src for _, src in stmt.terms)
    if isinstance(stmt, (Mul, Div)):
        return (stmt.a, stmt.b)
    return (stmt.src,)


def verify(kernel: Kernel | SeriesKernel) -> None:
    """Raise ValueError unless every temporary is defined once, before use, every operand
    names a declared input (in a SeriesKernel: a declared series) and every output element
    is written exactly once (a malformed IR is a compiler bug). Read off the declaration.
    A SeriesKernel's direction phase is checked per direction, and its storage rows
    (``slots``) by `check_slots`."""
    defined: set[int] = set()
    if isinstance(kernel, Kernel):
        inputs = {t.name: t.size for t in kernel.inputs}
        outputs = {t.name: t.size for t in kernel.outputs}
        phases = [(kernel.body, inputs, outputs)]
    else:
        declared_in = {t.name: t for t in kernel.inputs}
        declared_out = {t.name: t for t in kernel.outputs}
        m1 = kernel.order + 1
        for v in kernel.series:
            if declared_in.get(v.init) is None or declared_in[v.init].shape != (v.size,):
                raise ValueError(f"{kernel.name}: series {v.name}: input {v.init} must be ({v.size},)")
            if declared_out.get(v.coef) is None or declared_out[v.coef].shape != (m1, v.size):
                raise ValueError(f"{kernel.name}: series {v.name}: output {v.coef} must be ({m1}, {v.size})")
        for g in kernel.given:
            if declared_in.get(g.init) is None or declared_in[g.init].shape != (m1, g.size):
                raise ValueError(f"{kernel.name}: given series {g.name}: input {g.init} must be ({m1}, {g.size})")
        inputs = {v.name: v.size for v in kernel.series + kernel.given if v.name not in kernel.dnames}
        for t in kernel.scalars():
            if len(t.shape) != 1 or t.name in inputs:
                raise ValueError(f"{kernel.name}: constant input {t.name} must be a vector with its own name")
            inputs[t.name] = t.size
        outputs = {}
        for t in kernel.stored():
            if len(t.shape) != 2 or t.shape[0] != m1:
                raise ValueError(f"{kernel.name}: stored output {t.name} must be ({m1}, n)")
            outputs[t.name] = t.shape[1]
        if (kernel.dirs > 0) != bool(kernel.dbody) or (kernel.dnames and not kernel.dirs):
            raise ValueError(f"{kernel.name}: a direction phase needs dirs > 0 and a dbody")
        dins, douts = dict(inputs), {}
        for name in kernel.dnames:
            full = next((v.size for v in kernel.series if v.name == name), outputs.get(name))
            if full is None or full % kernel.dirs:
                raise ValueError(f"{kernel.name}: direction name {name} is not a series or stored "
                                 f"output of {kernel.dirs} blocks")
            if name in outputs:
                douts[name] = outputs.pop(name) // kernel.dirs
            else:
                dins[name] = full // kernel.dirs
        phases = [(kernel.body, inputs, outputs)]
        if kernel.dirs:
            phases.append((kernel.dbody, dins, douts))
    rates: set[tuple[str, int]] = set()
    for stmts, inputs, outputs in phases:
        written: dict[str, set[int]] = {name: set() for name in outputs}
        for stmt in stmts:
            for op in _operands(stmt):
                if isinstance(op, Temp) and op.id not in defined:
                    raise ValueError(f"{kernel.name}: temp {op.id} used before definition")
                if isinstance(op, Elem) and (op.arg not in inputs or not 0 <= op.index < inputs[op.arg]):
                    raise ValueError(f"{kernel.name}: bad input element {op}")
                if isinstance(op, Const) and isinstance(kernel, SeriesKernel):
                    raise ValueError(f"{kernel.name}: series kernel: operand {op} (constants "
                                     "belong in Lin.const)")
            if isinstance(stmt, Div) and isinstance(kernel, SeriesKernel):
                raise ValueError(f"{kernel.name}: Div in a series kernel")
            if isinstance(stmt, DEFS):
                if stmt.dst in defined or not 0 <= stmt.dst < kernel.ntemps:
                    raise ValueError(f"{kernel.name}: temp {stmt.dst} defined twice or out of range")
                defined.add(stmt.dst)
            elif isinstance(stmt, Store):
                if stmt.arg not in outputs or stmt.index in written[stmt.arg]:
                    raise ValueError(f"{kernel.name}: bad or repeated store {stmt.arg}[{stmt.index}]")
                written[stmt.arg].add(stmt.index)
            elif isinstance(stmt, Rate):
                if isinstance(kernel, Kernel):
                    raise ValueError(f"{kernel.name}: Rate in a straight-line kernel")
                if (stmt.arg in kernel.dnames) != (stmts is kernel.dbody):
                    raise ValueError(f"{kernel.name}: Rate of {stmt.arg} outside its phase")
                rates.add((stmt.arg, stmt.index))
        for name, size in outputs.items():
            if written[name] != set(range(size)):
                raise ValueError(f"{kernel.name}: output {name} not fully written")
    if isinstance(kernel, SeriesKernel):
        want = {(v.name, i) for v in kernel.series
                for i in range(v.size // kernel.dirs if v.name in kernel.dnames else v.size)}
        if rates != want:
            raise ValueError(f"{kernel.name}: every element of every series needs exactly one Rate")
        if not set(kernel.final) <= set(kernel.body) or not set(kernel.dfinal) <= set(kernel.dbody):
            raise ValueError(f"{kernel.name}: final must be a sub-list of body (dfinal of dbody)")
        # at k = M only final runs: what dfinal reads of the body must be in it
        fin = {s.dst for s in kernel.final if isinstance(s, DEFS)}
        own = {s.dst for s in kernel.dbody if isinstance(s, DEFS)}
        for s in kernel.dfinal:
            for op in _operands(s):
                if isinstance(op, Temp) and op.id not in own and op.id not in fin:
                    raise ValueError(f"{kernel.name}: dfinal reads temp {op.id}, not in final")
        if kernel.slots:
            if len(kernel.slots) != kernel.ntemps or min(kernel.slots) < 0:
                raise ValueError(f"{kernel.name}: slots must map each of {kernel.ntemps} temps to a row")
            check_slots(kernel)


def _reads(kernel: SeriesKernel, s: Stmt, k: int):
    """(temp id, coefficient index) pairs a series statement reads at order k."""
    if isinstance(s, Mul):
        scal = {t.name for t in kernel.scalars()}
        if any(isinstance(o, Elem) and o.arg in scal for o in (s.a, s.b)):
            return [(o.id, k) for o in (s.a, s.b) if isinstance(o, Temp)]
        return [(o.id, i) for o in (s.a, s.b) if isinstance(o, Temp) for i in range(k + 1)]
    return [(o.id, k) for o in _operands(s) if isinstance(o, Temp)]


def check_slots(kernel: SeriesKernel) -> None:
    """Raise ValueError unless every read of a temporary's coefficient finds it in its row:
    the passes run on abstract storage ((row, index) -> the temporary last written there),
    the body at k = 0..M (final at M), then the direction phase twice (every later
    direction starts from the state the second one starts from)."""
    cell: dict[tuple[int, int], int] = {}
    slot = kernel.slots

    def run(stmts, k):
        for s in stmts:
            for t, i in _reads(kernel, s, k):
                if cell.get((slot[t], i)) != t:
                    raise ValueError(f"{kernel.name}: slots: temp {t} coefficient {i} (row {slot[t]}) "
                                     f"overwritten before its read at order {k}")
            if isinstance(s, DEFS):
                cell[(slot[s.dst], k)] = s.dst

    M = kernel.order
    for k in range(M + 1):
        run(kernel.body if k < M else kernel.final, k)
    for _ in range(min(kernel.dirs, 2)):
        for k in range(M + 1):
            run(kernel.dbody if k < M else kernel.dfinal, k)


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


def verify_procedure(program: "Program", proc: Procedure) -> None:
    """Raise ValueError unless every name is declared (argument, local or `c.<field>` of a
    procedure that takes the state), shapes agree with the kernels' declarations and the
    statements' rules, only "write" procedures write the state, nothing writes an input,
    Break sits inside a Loop, and the body ends in a Return."""
    where = f"procedure {proc.name}"
    vars_: dict[str, Var] = {}
    intents: dict[str, Arg] = {}
    for a in proc.args:
        vars_[a.var.name] = a.var
        intents[a.var.name] = a
        if a.intent not in (("in", "out", "inout") if proc.internal else ("in", "out")):
            raise ValueError(f"{where}: bad intent {a.intent!r}")
    for v in proc.locals:
        if v.name in vars_:
            raise ValueError(f"{where}: {v.name} declared twice")
        vars_[v.name] = v
    if proc.state not in ("none", "read", "write"):
        raise ValueError(f"{where}: bad state {proc.state!r}")
    if proc.state != "none":
        for f in program.state:
            vars_["c." + f.var.name] = f.var
    aliases = {}

    def var(name) -> Var:
        if name in aliases:
            return aliases[name]
        if name not in vars_:
            raise ValueError(f"{where}: undeclared {name!r}")
        return vars_[name]

    def size(name) -> int:
        return program.size(var(name))

    def vector(name):
        if var(name).shape == ():
            raise ValueError(f"{where}: {name} is a scalar, a vector is needed")

    def scalar(op):
        if isinstance(op, Setting):
            program.setting(op.name)
        elif isinstance(op, str) and var(op).shape != ():
            raise ValueError(f"{where}: {op} is not a scalar")

    def written(name):
        v = var(name)
        if name in aliases:
            raise ValueError(f"{where}: {name} is an alias, read-only")
        if name.startswith("c.") and proc.state != "write":
            raise ValueError(f"{where}: writes {name} without state='write'")
        a = intents.get(name)
        if a is not None and a.intent == "in":
            raise ValueError(f"{where}: writes input {name}")
        return v

    def cond(c):
        for n, role in _cond_names(c):
            if role == "present":
                if n not in intents or not intents[n].optional:
                    raise ValueError(f"{where}: Present({n}) of a non-optional argument")
            else:
                var(n)

    def block(ops, in_loop):
        for op in ops:
            for f in WRITE_FIELDS.get(type(op), ()):
                if getattr(op, f) is not None:
                    written(getattr(op, f))
            if isinstance(op, Call):
                k = program.kernel(op.kernel)
                sig = k.inputs + k.outputs
                if len(op.args) != len(sig):
                    raise ValueError(f"{where}: {op.kernel} takes {len(sig)} arguments")
                for i, (name, t) in enumerate(zip(op.args, sig)):
                    if size(name) != t.size:
                        raise ValueError(f"{where}: {op.kernel} argument {t.name}: {name} has "
                                         f"{size(name)} elements, {t.size} declared")
                    if i >= len(k.inputs):
                        written(name)
                outs = op.args[len(k.inputs):]
                if len(set(outs)) != len(outs) or set(outs) & set(op.args[:len(k.inputs)]):
                    raise ValueError(f"{where}: {op.kernel}: outputs must not alias")
            elif isinstance(op, (Axpy, Copy)):
                srcs = (op.a, op.b) if isinstance(op, Axpy) else (op.src,)
                for n in (op.dst,) + srcs:
                    vector(n)
                    if size(n) != size(op.dst):
                        raise ValueError(f"{where}: size mismatch {op.dst} / {n}")
                if isinstance(op, Axpy):
                    scalar(op.alpha)
                    if op.b == op.dst:
                        raise ValueError(f"{where}: Axpy dst must not be b")
                elif op.src == op.dst:
                    raise ValueError(f"{where}: Copy onto itself")
            elif isinstance(op, Fill):
                vector(op.dst)
                if op.values and len(op.values) != size(op.dst):
                    raise ValueError(f"{where}: Fill {op.dst}: {len(op.values)} values")
            elif isinstance(op, SPD):
                n = int(round(size(op.A) ** 0.5))
                if n * n != size(op.A) or var(op.status).dtype != "int":
                    raise ValueError(f"{where}: SPD needs a square matrix and an int status")
            elif isinstance(op, Row):
                vector(op.dst)
                vector(op.src)
                if size(op.src) % size(op.dst) or size(op.src) < (2 if op.mean else 1) * size(op.dst):
                    raise ValueError(f"{where}: Row: {op.src} is not rows of size({op.dst})")
                scalar(op.index)
            elif isinstance(op, Horner):
                vector(op.dst)
                shape = var(op.coef).shape
                if len(shape) != 2 or program.dim(shape[0]) < 1 \
                        or program.dim(shape[1]) != size(op.dst):
                    raise ValueError(f"{where}: Horner: {op.coef} is not (rows, size of {op.dst})")
                scalar(op.t)
            elif isinstance(op, Dot):
                scalar(op.dst)
                if size(op.a) != size(op.b):
                    raise ValueError(f"{where}: Dot size mismatch")
            elif isinstance(op, Assign):
                scalar(op.dst)
                scalar(op.value)
                if op.factor is not None:
                    scalar(op.factor)
                if op.plus is not None:
                    scalar(op.plus)
            elif isinstance(op, Choose):
                cond(op.cond)
                if op.dst in vars_ or op.dst in aliases or size(op.a) != size(op.b):
                    raise ValueError(f"{where}: Choose {op.dst}: new name, equal sizes")
                aliases[op.dst] = var(op.a)
            elif isinstance(op, Clamp):
                if not size(op.lo) == size(op.hi) == size(op.dst):
                    raise ValueError(f"{where}: Clamp size mismatch")
            elif isinstance(op, ProjectBox):
                n = size(op.dst)
                if not size(op.src) == size(op.lo) == size(op.hi) == n or size(op.weight) != n * n:
                    raise ValueError(f"{where}: ProjectBox shapes")
                if op.src == op.dst:
                    raise ValueError(f"{where}: ProjectBox dst must not be src")
            elif isinstance(op, Freeze):
                if not size(op.value) == size(op.change) == size(op.lo) == size(op.hi) == size(op.dst):
                    raise ValueError(f"{where}: Freeze size mismatch")
            elif isinstance(op, BoxCheck):
                if size(op.lo) != size(op.hi) or var(op.status).dtype != "int":
                    raise ValueError(f"{where}: BoxCheck shapes")
            elif isinstance(op, Solve):
                n = int(round(size(op.A) ** 0.5))
                if n * n != size(op.A) or size(op.b) != size(op.x) or size(op.x) % n \
                        or var(op.status).dtype != "int":
                    raise ValueError(f"{where}: Solve shapes")
                if op.x in (op.A, op.b):
                    raise ValueError(f"{where}: Solve x must not be A or b")
            elif isinstance(op, MatMul):
                rows = op.rows
                if rows < 1 or size(op.a) % rows or size(op.dst) % rows:
                    raise ValueError(f"{where}: MatMul {op.dst}: {rows} rows do not divide a or dst")
                inner, cols = size(op.a) // rows, size(op.dst) // rows
                if size(op.b) != inner * cols:
                    raise ValueError(f"{where}: MatMul {op.dst}: b has {size(op.b)} elements, "
                                     f"{inner} x {cols} needed")
                if op.dst in (op.a, op.b):
                    raise ValueError(f"{where}: MatMul dst must not be a or b")
                if op.add is not None and size(op.add) != size(op.dst):
                    raise ValueError(f"{where}: MatMul add size mismatch")
            elif isinstance(op, Transpose):
                if op.rows < 1 or size(op.src) % op.rows or size(op.src) != size(op.dst) or op.dst == op.src:
                    raise ValueError(f"{where}: Transpose shapes")
            elif isinstance(op, (GetRow, PutRow)):
                block2 = op.src if isinstance(op, GetRow) else op.dst
                row = op.dst if isinstance(op, GetRow) else op.src
                shape = var(block2).shape
                if len(shape) != 2 or program.dim(shape[1]) != size(row):
                    raise ValueError(f"{where}: {type(op).__name__}: {block2} is not (rows, size of {row})")
                if var(op.index).shape != () or var(op.index).dtype == "real":
                    raise ValueError(f"{where}: {type(op).__name__} index {op.index} must be an integer scalar")
            elif isinstance(op, If):
                cond(op.cond)
                block(op.then, in_loop)
                block(op.orelse, in_loop)
            elif isinstance(op, Loop):
                if var(op.counter).dtype == "real":
                    raise ValueError(f"{where}: loop counter {op.counter} must be an integer")
                scalar(op.count)
                block(op.body, True)
            elif isinstance(op, Break):
                if not in_loop:
                    raise ValueError(f"{where}: Break outside a Loop")
            elif isinstance(op, Return):
                if isinstance(op.code, str):
                    if var(op.code).shape != () or var(op.code).dtype != "int":
                        raise ValueError(f"{where}: return code {op.code!r} is not an int scalar")
                elif not isinstance(op.code, int):
                    raise ValueError(f"{where}: return code {op.code!r}")
            elif isinstance(op, Invoke):
                try:
                    callee = program.procedure(op.proc)
                except KeyError:
                    raise ValueError(f"{where}: invokes unknown procedure {op.proc!r}") from None
                if not callee.internal:
                    raise ValueError(f"{where}: invokes {op.proc}, not an internal procedure")
                rank = {"none": 0, "read": 1, "write": 2}
                if rank[callee.state] > rank[proc.state]:
                    raise ValueError(f"{where}: invokes {op.proc} (state={callee.state!r}) with state={proc.state!r}")
                if len(op.args) != len(callee.args):
                    raise ValueError(f"{where}: {op.proc} takes {len(callee.args)} arguments, "
                                     f"{len(op.args)} given")
                outs = []
                for name, a in zip(op.args, callee.args):
                    v = var(name)
                    if (v.shape == ()) != (a.var.shape == ()) or size(name) != program.size(a.var) \
                            or v.shape == () and v.dtype != a.var.dtype:
                        raise ValueError(f"{where}: {op.proc} argument {a.var.name}: {name} does not match "
                                         f"its declaration")
                    if a.intent != "in":
                        written(name)
                        outs.append(name)
                if len(set(outs)) != len(outs):
                    raise ValueError(f"{where}: {op.proc}: out arguments must not alias")
                if op.status is not None:
                    if var(op.status).shape != () or var(op.status).dtype != "int":
                        raise ValueError(f"{where}: {op.proc} status {op.status} must be an int scalar")
            else:
                raise ValueError(f"{where}: unknown statement {op!r}")

    block(proc.body, False)
    if not proc.body or not isinstance(proc.body[-1], Return):
        raise ValueError(f"{where}: must end with a Return")


def _lin_flops(stmt: Lin) -> int:
    mults = sum(1 for c, _ in stmt.terms if abs(c) != 1.0)
    adds = len(stmt.terms) - 1 + (1 if stmt.const != 0.0 else 0)
    return mults + max(adds, 0)


def flops(kernel: Kernel | SeriesKernel) -> int:
    """Floating-point operations of one call (multiplications and additions)."""
    if isinstance(kernel, Kernel):
        return sum(_lin_flops(s) if isinstance(s, Lin) else 1 if isinstance(s, (Mul, Div)) else 0
                   for s in kernel.body)
    scal = {t.name for t in kernel.scalars()}

    def phase(body, final) -> int:
        total = 0
        for k in range(kernel.order + 1):
            for s in (body if k < kernel.order else final):
                if isinstance(s, Lin):
                    f = _lin_flops(s)
                    if k > 0 and s.const != 0.0:
                        f -= 1
                    total += f
                elif isinstance(s, Mul):
                    if any(isinstance(o, Elem) and o.arg in scal for o in (s.a, s.b)):
                        total += 1
                    elif s.a == s.b:  # Cauchy square: (k+1)//2 products and sums, doubled, + the middle term
                        h = (k + 1) // 2
                        total += 2 * h + (2 if k % 2 == 0 else 0)
                    else:
                        total += 2 * k + 1
                elif isinstance(s, Rate) and k < kernel.order:
                    total += 1
        return total
    return phase(kernel.body, kernel.final) + kernel.dirs * phase(kernel.dbody, kernel.dfinal)


def size(kernel: Kernel | SeriesKernel) -> int:
    """Number of statements: the size of the generated code, independent of M (and of the
    number of directions: the direction phase is written once)."""
    return len(kernel.body) + len(getattr(kernel, "dbody", ()))


# ---------------------------------------------------------------------------------------
# IR-to-IR passes (language-neutral, so every emitter gets them)


def _uses(stmts) -> dict[int, int]:
    count: dict[int, int] = {}
    for s in stmts:
        for op in _operands(s):
            if isinstance(op, Temp):
                count[op.id] = count.get(op.id, 0) + 1
    return count


def fold_scalings(stmts: tuple[Stmt, ...]) -> tuple[Stmt, ...]:
    """`t = sum c_i s_i; y = a t + b` with t used once becomes `y = b + sum (a c_i) s_i`.

    Staged lowering (u = -R^-1 w, w = G^T lam) leaves such chains; folding saves a
    multiplication where it does not turn unit coefficients into products. Valid in
    series kernels too: both statements act coefficient-wise."""
    uses = _uses(stmts)
    defs: dict[int, Stmt] = {}
    out: list[Stmt] = []
    dropped: set[int] = set()
    for s in stmts:
        if isinstance(s, Lin) and len(s.terms) == 1 and isinstance(s.terms[0][1], Temp):
            a, t = s.terms[0]
            d = defs.get(t.id)
            if isinstance(d, Lin) and uses.get(t.id) == 1:
                folded = Lin(s.dst, s.const + a * d.const, tuple((a * c, op) for c, op in d.terms))
                if _lin_flops(folded) < _lin_flops(d) + _lin_flops(s):
                    s = folded
                    dropped.add(t.id)
        if isinstance(s, DEFS):
            defs[s.dst] = s
        out.append(s)
    return tuple(s for s in out if not (isinstance(s, DEFS) and s.dst in dropped))


def live(stmts, roots: tuple[type, ...] = (Store, Rate)) -> list[Stmt]:
    """The statements of type `roots` and every Lin/Mul they depend on, in program order
    (backward liveness). Everything else is dead code."""
    need: set[int] = set()
    keep: list[Stmt] = []
    for s in reversed(stmts):
        if isinstance(s, DEFS) and s.dst not in need:
            continue
        if not isinstance(s, DEFS) and not isinstance(s, roots):
            continue
        keep.append(s)
        need.update(op.id for op in _operands(s) if isinstance(op, Temp))
    keep.reverse()
    return keep


def _rename(op: Operand, new: dict[int, int]) -> Operand:
    return Temp(new[op.id]) if isinstance(op, Temp) else op


def compact(stmts: tuple[Stmt, ...], *extra: tuple[Stmt, ...]) -> tuple[int, tuple[Stmt, ...], ...]:
    """Drop dead temporaries and renumber the rest 0..n-1 in definition order.

    `extra` are sub-lists of `stmts` (a SeriesKernel's `final`) renamed the same way.
    Returns (ntemps, stmts, *extra)."""
    alive = {s.dst for s in live(stmts) if isinstance(s, DEFS)}
    new: dict[int, int] = {}
    for s in stmts:
        if isinstance(s, DEFS) and s.dst in alive:
            new[s.dst] = len(new)

    def rewrite(seq):
        res = []
        for s in seq:
            if isinstance(s, DEFS):
                if s.dst not in alive:
                    continue
                if isinstance(s, Lin):
                    s = Lin(new[s.dst], s.const, tuple((c, _rename(op, new)) for c, op in s.terms))
                else:
                    s = type(s)(new[s.dst], _rename(s.a, new), _rename(s.b, new))
            elif isinstance(s, Store):
                s = Store(s.arg, s.index, _rename(s.src, new))
            else:
                s = Rate(s.arg, s.index, _rename(s.src, new))
            res.append(s)
        return tuple(res)

    return (len(new), rewrite(stmts)) + tuple(rewrite(e) for e in extra)


def factor_common(stmts: tuple[Stmt, ...], first_temp: int) -> tuple[tuple[Stmt, ...], int]:
    """`y = c a + c b - c d` becomes `t = a + b - d; y = c t`: one multiplication instead of
    one per term. A C compiler may not do this itself (it re-associates floating point
    only under -ffast-math). New temporaries are numbered from `first_temp`; returns the
    statements and the next free temporary number."""
    out: list[Stmt] = []
    nxt = first_temp
    for s in stmts:
        if isinstance(s, Lin) and len(s.terms) >= 2:
            mags = {abs(c) for c, _ in s.terms}
            if len(mags) == 1 and (scale := mags.pop()) != 1.0:
                unit = Lin(nxt, s.const / scale, tuple((c / scale, op) for c, op in s.terms))
                if _lin_flops(unit) + 1 < _lin_flops(s):
                    out += [unit, Lin(s.dst, 0.0, ((scale, Temp(nxt)),))]
                    nxt += 1
                    continue
        out.append(s)
    return tuple(out), nxt


def _closure(stmts, need: set[int], roots) -> list[Stmt]:
    """The statements of `roots` and those defining `need`, with their dependencies, in
    program order."""
    keep: list[Stmt] = []
    for s in reversed(stmts):
        if s in roots or (isinstance(s, DEFS) and s.dst in need):
            keep.append(s)
            need |= {op.id for op in _operands(s) if isinstance(op, Temp)}
    keep.reverse()
    return keep


def allocate(kernel: SeriesKernel) -> SeriesKernel:
    """Storage rows for the temporaries by liveness (linear scan over body then dbody, the
    lowest free row first), so a kernel's stack is what is live, not every intermediate.

    A temporary read by a Cauchy product (its history: coefficients 0..k at order k) keeps
    its row to the end of its phase, and to the end of the kernel when the direction phase
    reads it (every direction does, at every order); one read only at the current order
    (a Lin term, a scaling, a Rate, a Store) frees its row after its last read. The rule
    is checked by `check_slots` (abstract storage), not trusted."""
    scal = {t.name for t in kernel.scalars()}
    seq = list(kernel.body) + list(kernel.dbody)
    nb, end = len(kernel.body), len(kernel.body) + len(kernel.dbody)
    last: dict[int, int] = {}
    hist: set[int] = set()
    in_d: set[int] = set()
    for pos, s in enumerate(seq):
        for op in _operands(s):
            if isinstance(op, Temp):
                last[op.id] = pos
                if pos >= nb:
                    in_d.add(op.id)
        if isinstance(s, Mul) and not any(isinstance(o, Elem) and o.arg in scal for o in (s.a, s.b)):
            hist.update(o.id for o in (s.a, s.b) if isinstance(o, Temp))
    slots = [0] * kernel.ntemps  # (an id never defined keeps row 0: it is never read)
    free: list[int] = []
    active: list[tuple[int, int]] = []
    rows = 0
    for pos, s in enumerate(seq):
        if not isinstance(s, DEFS):
            continue
        while active and active[0][0] < pos:
            heapq.heappush(free, heapq.heappop(active)[1])
        t = s.dst
        if pos < nb and t in in_d:
            stop = end
        elif t in hist:
            stop = nb - 1 if pos < nb else end
        else:
            stop = last.get(t, pos)
        if free:
            row = heapq.heappop(free)
        else:
            row, rows = rows, rows + 1
        slots[t] = row
        heapq.heappush(active, (stop, row))
    return dataclasses.replace(kernel, slots=tuple(slots))


def tangent(kernel: SeriesKernel, name: str, directions: int = 1, fused: bool = False) -> SeriesKernel:
    """Forward sensitivities of a series kernel, as another series kernel (the Jacobian
    columns of issue 10's Newton step): for `directions` tangent directions at once, the
    coefficients of d(series)/d(initial values) along each, exact for the truncated model.

    The primal series become given series (inputs named as the primal outputs: a, b), the
    tangent ones are integrated from inputs d<init> ((directions * n,), direction j at
    j n .. j n + n - 1) into outputs d<coef> ((M+1, directions * n)), and every stored
    output s gets d<s>. Constant inputs (theta) keep their name and have no tangent. The
    body is the primal's Lin/Mul (recomputing the primal temporaries from the given
    series); the direction phase (``dbody``, run once per direction) its tangent, statement
    by statement: d(Lin) is the Lin of the tangents, d(a b) = da b + a db, d(a a) = 2 a da,
    Rate and Store carry over. Each direction's arithmetic is that of a kernel unrolled
    over the directions, operation for operation.

    ``fused``: the primal series are integrated in the same kernel instead of given (its
    inputs and outputs first, as the primal's, then the tangent ones): one call gives both,
    and a tangent of a lower-order copy of the primal is a kernel of its own."""
    m1 = kernel.order + 1
    sizes = {v.name: v.size for v in kernel.series}
    scalars = {t.name for t in kernel.scalars()}
    ntemps = kernel.ntemps
    dbody: list[Stmt] = []
    tan: dict[int, Operand | None] = {}

    def new() -> int:
        nonlocal ntemps
        ntemps += 1
        return ntemps - 1

    def d(op: Operand):
        if isinstance(op, Temp):
            return tan.get(op.id)
        if isinstance(op, Elem) and op.arg in sizes:
            return Elem("d" + op.arg, op.index)
        return None  # a constant (Const, theta): no tangent

    def zero() -> Operand:
        t = new()
        dbody.append(Lin(t, 0.0, ()))
        return Temp(t)

    for s in kernel.body:
        if isinstance(s, Lin):
            terms = tuple((c, d(op)) for c, op in s.terms if d(op) is not None)
            if terms:
                t = new()
                dbody.append(Lin(t, 0.0, terms))
                tan[s.dst] = Temp(t)
            else:
                tan[s.dst] = None
        elif isinstance(s, Mul):
            da, db = d(s.a), d(s.b)
            parts = []
            if s.a == s.b:
                if da is not None:
                    t = new()
                    dbody.append(Mul(t, s.a, da))
                    parts.append((2.0, Temp(t)))
            else:
                for x, dy in ((s.a, db), (s.b, da)):
                    if dy is not None:
                        t = new()
                        dbody.append(Mul(t, x, dy))
                        parts.append((1.0, Temp(t)))
            if len(parts) == 1 and parts[0][0] == 1.0:
                tan[s.dst] = parts[0][1]
            elif parts:
                t = new()
                dbody.append(Lin(t, 0.0, tuple(parts)))
                tan[s.dst] = Temp(t)
            else:
                tan[s.dst] = None
        elif isinstance(s, Rate):
            src = d(s.src)
            dbody.append(Rate("d" + s.arg, s.index, src if src is not None else zero()))
        elif isinstance(s, Store):
            src = d(s.src)
            dbody.append(Store("d" + s.arg, s.index, src if src is not None else zero()))
    body = tuple(kernel.body) if fused else tuple(s for s in kernel.body if isinstance(s, (Lin, Mul)))
    dfinal = tuple(live(dbody, (Store,)))
    read = {op.id for s in dfinal for op in _operands(s) if isinstance(op, Temp)}
    final = tuple(_closure(body, read, set(kernel.final) if fused else set()))
    nt, _, body_c, dbody_c, final_c, dfinal_c = compact(body + tuple(dbody), body, tuple(dbody), final, dfinal)
    d_inputs = tuple(Tensor("d" + v.init, (directions * v.size,)) for v in kernel.series)
    outputs = tuple(Tensor("d" + v.coef, (m1, directions * v.size)) for v in kernel.series)
    outputs += tuple(Tensor("d" + t.name, (m1, directions * t.shape[1])) for t in kernel.stored())
    d_series = tuple(SeriesVar("d" + v.name, "d" + v.init, "d" + v.coef, directions * v.size)
                     for v in kernel.series)
    dnames = tuple(v.name for v in d_series) + tuple("d" + t.name for t in kernel.stored())
    if fused:
        inputs, outputs = kernel.inputs + d_inputs, kernel.outputs + outputs
        series, given = kernel.series + d_series, ()
    else:
        inputs = tuple(Tensor(v.coef, (m1, v.size)) for v in kernel.series) + d_inputs
        inputs += tuple(t for t in kernel.inputs if t.name in scalars)
        series, given = d_series, tuple(SeriesVar(v.name, v.coef, v.coef, v.size) for v in kernel.series)
    k = SeriesKernel(
        name=name, doc=f"Forward sensitivities of {kernel.name} along {directions} direction(s)"
        + (f", with its own series (order {kernel.order})." if fused else "."),
        order=kernel.order, inputs=inputs, outputs=outputs, series=series,
        body=body_c, final=final_c, ntemps=max(nt, 1), given=given,
        dirs=directions, dbody=dbody_c, dfinal=dfinal_c, dnames=dnames)
    k = allocate(k)
    verify(k)
    return k
