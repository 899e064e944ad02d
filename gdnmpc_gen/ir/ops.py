"""The statements of a procedure, each declaring once which of its fields name variables
(NAMES), which it writes (WRITES) and its shape rule (`shape`); the conditions; and the
name-use analysis (`names`) read off those declarations."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Union

from .kernel import Const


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
class _Op:
    """What every statement declares once, read by verify, interp, the printers and the
    name-use analysis: NAMES, its fields that name variables (the others name a kernel or
    a procedure, or hold numbers and flags); WRITES, those it writes (a Call's and an
    Invoke's outputs come from the callee's declaration); `shape(s)`, its shape rule: it
    fails through s (an ir.Shapes: the procedure's declarations) unless the operands fit,
    and returns the dimensions it derives (MatMul's rows, inner, cols; Solve's n, r)."""
    NAMES: ClassVar[tuple[str, ...]] = ()
    WRITES: ClassVar[tuple[str, ...]] = ()

    def shape(self, s) -> dict:
        return {}


def _row_block(s, op, block: str, row: str) -> dict:
    """GetRow's and PutRow's rule: block is (rows, size of row), the index an integer scalar."""
    shape = s.var(block).shape
    if len(shape) != 2 or s.dim(shape[1]) != s.size(row):
        s.fail(f"{type(op).__name__}: {block} is not (rows, size of {row})")
    if s.var(op.index).shape != () or s.var(op.index).dtype == "real":
        s.fail(f"{type(op).__name__} index {op.index} must be an integer scalar")
    return {"rows": s.dim(shape[0]), "n": s.size(row)}


@dataclass(frozen=True)
class Call(_Op):
    """Call a kernel: ``args`` name its declared inputs, then its outputs, in order."""
    kernel: str
    args: tuple[str, ...]
    NAMES: ClassVar[tuple[str, ...]] = ("args",)

    def shape(self, s) -> dict:
        k = s.program.kernel(self.kernel)
        sig = k.inputs + k.outputs
        if len(self.args) != len(sig):
            s.fail(f"{self.kernel} takes {len(sig)} arguments")
        for name, t in zip(self.args, sig):
            if s.size(name) != t.size:
                s.fail(f"{self.kernel} argument {t.name}: {name} has {s.size(name)} elements, {t.size} declared")
        return {"inputs": len(k.inputs)}


@dataclass(frozen=True)
class Axpy(_Op):
    """dst = a + alpha b (vectors of one size; dst may be a)."""
    dst: str
    a: str
    alpha: Scalar
    b: str
    NAMES: ClassVar[tuple[str, ...]] = ("dst", "a", "alpha", "b")
    WRITES: ClassVar[tuple[str, ...]] = ("dst",)

    def shape(self, s) -> dict:
        for n in (self.dst, self.a, self.b):
            s.vector(n)
            if s.size(n) != s.size(self.dst):
                s.fail(f"size mismatch {self.dst} / {n}")
        s.scalar(self.alpha)
        if self.b == self.dst:
            s.fail("Axpy dst must not be b")
        return {"n": s.size(self.dst)}


@dataclass(frozen=True)
class Copy(_Op):
    dst: str
    src: str
    NAMES: ClassVar[tuple[str, ...]] = ("dst", "src")
    WRITES: ClassVar[tuple[str, ...]] = ("dst",)

    def shape(self, s) -> dict:
        for n in (self.dst, self.src):
            s.vector(n)
            if s.size(n) != s.size(self.dst):
                s.fail(f"size mismatch {self.dst} / {n}")
        if self.src == self.dst:
            s.fail("Copy onto itself")
        return {"n": s.size(self.dst)}


@dataclass(frozen=True)
class Fill(_Op):
    """dst = value everywhere, or dst = values element by element."""
    dst: str
    value: float = 0.0
    values: tuple[float, ...] = ()
    NAMES: ClassVar[tuple[str, ...]] = ("dst",)
    WRITES: ClassVar[tuple[str, ...]] = ("dst",)

    def shape(self, s) -> dict:
        s.vector(self.dst)
        if self.values and len(self.values) != s.size(self.dst):
            s.fail(f"Fill {self.dst}: {len(self.values)} values")
        return {"n": s.size(self.dst)}


@dataclass(frozen=True)
class SPD(_Op):
    """status (int) = 0 if the (n, n) matrix A is symmetric positive definite (every pivot
    of its LDL^T factorisation > 0, no square root), else 1."""
    A: str
    status: str
    NAMES: ClassVar[tuple[str, ...]] = ("A", "status")
    WRITES: ClassVar[tuple[str, ...]] = ("status",)

    def shape(self, s) -> dict:
        n = int(round(s.size(self.A) ** 0.5))
        if n * n != s.size(self.A) or s.var(self.status).dtype != "int":
            s.fail("SPD needs a square matrix and an int status")
        return {"n": n}


@dataclass(frozen=True)
class Horner(_Op):
    """dst[i] = sum_k coef[k][i] t^k by Horner's rule; with ``mean``, sum_k coef[k][i]
    t^k / (k+1), the mean of the series over [0, t]. coef is (M1, n)."""
    dst: str
    coef: str
    t: Scalar
    mean: bool = False
    NAMES: ClassVar[tuple[str, ...]] = ("dst", "coef", "t")
    WRITES: ClassVar[tuple[str, ...]] = ("dst",)

    def shape(self, s) -> dict:
        s.vector(self.dst)
        shape = s.var(self.coef).shape
        if len(shape) != 2 or s.dim(shape[0]) < 1 or s.dim(shape[1]) != s.size(self.dst):
            s.fail(f"Horner: {self.coef} is not (rows, size of {self.dst})")
        s.scalar(self.t)
        return {"rows": s.dim(shape[0]), "n": s.size(self.dst)}


@dataclass(frozen=True)
class Row(_Op):
    """dst = row `index` of src, read as rows of size(dst) (index an int scalar: a loop
    counter, a setting); with ``mean``, (row index + row index+1) / 2, the midpoint mean of
    two nodes (a reference over the horizon given at its nodes)."""
    dst: str
    src: str
    index: Scalar
    mean: bool = False
    NAMES: ClassVar[tuple[str, ...]] = ("dst", "src", "index")
    WRITES: ClassVar[tuple[str, ...]] = ("dst",)

    def shape(self, s) -> dict:
        s.vector(self.dst)
        s.vector(self.src)
        if s.size(self.src) % s.size(self.dst) or s.size(self.src) < (2 if self.mean else 1) * s.size(self.dst):
            s.fail(f"Row: {self.src} is not rows of size({self.dst})")
        s.scalar(self.index)
        return {"n": s.size(self.dst), "rows": s.size(self.src) // s.size(self.dst)}


@dataclass(frozen=True)
class Dot(_Op):
    """Scalar dst = a . b; with ``add``, dst = dst + a . b (a sum of squares over blocks)."""
    dst: str
    a: str
    b: str
    add: bool = False
    NAMES: ClassVar[tuple[str, ...]] = ("dst", "a", "b")
    WRITES: ClassVar[tuple[str, ...]] = ("dst",)

    def shape(self, s) -> dict:
        s.scalar(self.dst)
        if s.size(self.a) != s.size(self.b):
            s.fail("Dot size mismatch")
        return {"n": s.size(self.a)}


@dataclass(frozen=True)
class Assign(_Op):
    """Scalar dst = value, or value * factor; plus `plus` when given (newton's switching
    times: a bisection needs a sum)."""
    dst: str
    value: Scalar
    factor: Scalar | None = None
    plus: Scalar | None = None
    NAMES: ClassVar[tuple[str, ...]] = ("dst", "value", "factor", "plus")
    WRITES: ClassVar[tuple[str, ...]] = ("dst",)

    def shape(self, s) -> dict:
        for x in (self.dst, self.value, self.factor, self.plus):
            if x is not None:
                s.scalar(x)
        return {}


@dataclass(frozen=True)
class Choose(_Op):
    """dst names `a` if cond else `b` (an alias: nothing is copied). dst is a local."""
    dst: str
    cond: Cond
    a: str
    b: str
    NAMES: ClassVar[tuple[str, ...]] = ("dst", "a", "b")

    def shape(self, s) -> dict:
        if s.size(self.a) != s.size(self.b):
            s.fail(f"Choose {self.dst}: new name, equal sizes")
        return {"n": s.size(self.a)}


@dataclass(frozen=True)
class Clamp(_Op):
    """dst = min(max(dst, lo), hi) element-wise (lo, hi vectors of dst's size)."""
    dst: str
    lo: str
    hi: str
    NAMES: ClassVar[tuple[str, ...]] = ("dst", "lo", "hi")
    WRITES: ClassVar[tuple[str, ...]] = ("dst",)

    def shape(self, s) -> dict:
        if not s.size(self.lo) == s.size(self.hi) == s.size(self.dst):
            s.fail("Clamp size mismatch")
        return {"n": s.size(self.dst)}


@dataclass(frozen=True)
class ProjectBox(_Op):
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
    NAMES: ClassVar[tuple[str, ...]] = ("dst", "src", "weight", "lo", "hi")
    WRITES: ClassVar[tuple[str, ...]] = ("dst",)

    def shape(self, s) -> dict:
        n = s.size(self.dst)
        if not s.size(self.src) == s.size(self.lo) == s.size(self.hi) == n or s.size(self.weight) != n * n:
            s.fail("ProjectBox shapes")
        if self.src == self.dst:
            s.fail("ProjectBox dst must not be src")
        return {"n": n}


@dataclass(frozen=True)
class Freeze(_Op):
    """Conditional integration (anti-windup): dst[i] = 0 wherever value[i] >= hi[i] and
    change[i] > 0, or value[i] <= lo[i] and change[i] < 0, i.e. where an update would push
    an input already at or beyond a bound further out. All five of one size."""
    dst: str
    value: str
    change: str
    lo: str
    hi: str
    NAMES: ClassVar[tuple[str, ...]] = ("dst", "value", "change", "lo", "hi")
    WRITES: ClassVar[tuple[str, ...]] = ("dst",)

    def shape(self, s) -> dict:
        n = s.size(self.dst)
        if not s.size(self.value) == s.size(self.change) == s.size(self.lo) == s.size(self.hi) == n:
            s.fail("Freeze size mismatch")
        return {"n": n}


@dataclass(frozen=True)
class BoxCheck(_Op):
    """status (int) = 0 if lo[i] < hi[i] for every i, else 1 (a box set at run time)."""
    lo: str
    hi: str
    status: str
    NAMES: ClassVar[tuple[str, ...]] = ("lo", "hi", "status")
    WRITES: ClassVar[tuple[str, ...]] = ("status",)

    def shape(self, s) -> dict:
        if s.size(self.lo) != s.size(self.hi) or s.var(self.status).dtype != "int":
            s.fail("BoxCheck shapes")
        return {"n": s.size(self.lo)}


@dataclass(frozen=True)
class Solve(_Op):
    """x = A^-1 b for a small dense (n, n) A (Gaussian elimination, partial pivoting, on
    copies: A and b are unchanged); ``status`` (int local) is set to 0, or 1 when a pivot
    is zero or the result non-finite. b (and x) may be an (n, r) row-major block: r
    right-hand sides on one factorisation (the multiple-shooting sweep's W^-1 [Y y])."""
    x: str
    A: str
    b: str
    status: str
    NAMES: ClassVar[tuple[str, ...]] = ("x", "A", "b", "status")
    WRITES: ClassVar[tuple[str, ...]] = ("x", "status")

    def shape(self, s) -> dict:
        n = int(round(s.size(self.A) ** 0.5))
        if n * n != s.size(self.A) or s.size(self.b) != s.size(self.x) or s.size(self.x) % n \
                or s.var(self.status).dtype != "int":
            s.fail("Solve shapes")
        if self.x in (self.A, self.b):
            s.fail("Solve x must not be A or b")
        return {"n": n, "r": s.size(self.x) // n}


@dataclass(frozen=True)
class MatMul(_Op):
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
    NAMES: ClassVar[tuple[str, ...]] = ("dst", "a", "b", "add")
    WRITES: ClassVar[tuple[str, ...]] = ("dst",)

    def shape(self, s) -> dict:
        rows = self.rows
        if rows < 1 or s.size(self.a) % rows or s.size(self.dst) % rows:
            s.fail(f"MatMul {self.dst}: {rows} rows do not divide a or dst")
        inner, cols = s.size(self.a) // rows, s.size(self.dst) // rows
        if s.size(self.b) != inner * cols:
            s.fail(f"MatMul {self.dst}: b has {s.size(self.b)} elements, {inner} x {cols} needed")
        if self.dst in (self.a, self.b):
            s.fail("MatMul dst must not be a or b")
        if self.add is not None and s.size(self.add) != s.size(self.dst):
            s.fail("MatMul add size mismatch")
        return {"rows": rows, "inner": inner, "cols": cols}


@dataclass(frozen=True)
class Damp(_Op):
    """dst = dst + (factor tr(dst)) I for a square row-major dst, the trace summed from the
    first diagonal entry on: the damping of newton's normal equations J^T J (scaled by
    the trace, so it follows the units of J)."""
    dst: str
    factor: float
    NAMES: ClassVar[tuple[str, ...]] = ("dst",)
    WRITES: ClassVar[tuple[str, ...]] = ("dst",)

    def shape(self, s) -> dict:
        n = int(round(s.size(self.dst) ** 0.5))
        if n * n != s.size(self.dst):
            s.fail(f"Damp {self.dst}: {s.size(self.dst)} elements, not a square matrix")
        return {"n": n}


@dataclass(frozen=True)
class Transpose(_Op):
    """dst (cols, rows) = src^T for a row-major src (rows, cols); dst must not be src."""
    dst: str
    src: str
    rows: int
    NAMES: ClassVar[tuple[str, ...]] = ("dst", "src")
    WRITES: ClassVar[tuple[str, ...]] = ("dst",)

    def shape(self, s) -> dict:
        if self.rows < 1 or s.size(self.src) % self.rows or s.size(self.src) != s.size(self.dst) \
                or self.dst == self.src:
            s.fail("Transpose shapes")
        return {"rows": self.rows, "cols": s.size(self.src) // self.rows}


@dataclass(frozen=True)
class _RowOp(_Op):
    """GetRow's and PutRow's fields: one row `index` (an integer scalar: a loop counter;
    ``reverse``: rows - 1 - index) of a (rows, n) block."""
    dst: str
    src: str
    index: str
    reverse: bool = False
    NAMES: ClassVar[tuple[str, ...]] = ("dst", "src", "index")
    WRITES: ClassVar[tuple[str, ...]] = ("dst",)


@dataclass(frozen=True)
class GetRow(_RowOp):
    """dst = row `index` of src, a (rows, size of dst) block; with ``reverse`` the row
    rows - 1 - index (a backward sweep over nodes with a forward loop counter)."""

    def shape(self, s) -> dict:
        return _row_block(s, self, self.src, self.dst)


@dataclass(frozen=True)
class PutRow(_RowOp):
    """Row `index` (``reverse``: rows - 1 - index) of dst, a (rows, size of src) block, =
    src; the rest of dst unchanged."""

    def shape(self, s) -> dict:
        return _row_block(s, self, self.dst, self.src)


@dataclass(frozen=True)
class If(_Op):
    cond: Cond
    then: tuple["Op", ...]
    orelse: tuple["Op", ...] = ()
    NAMES: ClassVar[tuple[str, ...]] = ()


@dataclass(frozen=True)
class Loop(_Op):
    """for (counter = 0; counter < count; ++counter) body; counter keeps its value after a
    Break (and equals count after a full run)."""
    counter: str
    count: Scalar
    body: tuple["Op", ...]
    NAMES: ClassVar[tuple[str, ...]] = ("counter", "count")
    WRITES: ClassVar[tuple[str, ...]] = ("counter",)

    def shape(self, s) -> dict:
        if s.var(self.counter).dtype == "real":
            s.fail(f"loop counter {self.counter} must be an integer")
        s.scalar(self.count)
        return {}


@dataclass(frozen=True)
class Break(_Op):
    NAMES: ClassVar[tuple[str, ...]] = ()


@dataclass(frozen=True)
class Return(_Op):
    """Return `code`: an int, or the name of an int scalar (a subroutine's status passed on)."""
    code: int | str
    NAMES: ClassVar[tuple[str, ...]] = ("code",)

    def shape(self, s) -> dict:
        if isinstance(self.code, str):
            if s.var(self.code).shape != () or s.var(self.code).dtype != "int":
                s.fail(f"return code {self.code!r} is not an int scalar")
        elif not isinstance(self.code, int):
            s.fail(f"return code {self.code!r}")
        return {}


@dataclass(frozen=True)
class Invoke(_Op):
    """Call the internal procedure `proc` (a subroutine: a static C function, a Python
    function) with `args`, its declared arguments in order; an out or inout argument's
    value is the callee's on return. ``status`` (an int local) receives its return code."""
    proc: str
    args: tuple[str, ...]
    status: str | None = None
    NAMES: ClassVar[tuple[str, ...]] = ("args", "status")
    WRITES: ClassVar[tuple[str, ...]] = ("status",)

    def shape(self, s) -> dict:
        callee = s.program.procedure(self.proc)
        if len(self.args) != len(callee.args):
            s.fail(f"{self.proc} takes {len(callee.args)} arguments, {len(self.args)} given")
        for name, a in zip(self.args, callee.args):
            v = s.var(name)
            if (v.shape == ()) != (a.var.shape == ()) or s.size(name) != s.program.size(a.var) \
                    or v.shape == () and v.dtype != a.var.dtype:
                s.fail(f"{self.proc} argument {a.var.name}: {name} does not match its declaration")
        if self.status is not None and (s.var(self.status).shape != () or s.var(self.status).dtype != "int"):
            s.fail(f"{self.proc} status {self.status} must be an int scalar")
        return {}


Op = Union[Call, Axpy, Copy, Fill, Horner, Row, Dot, Assign, Choose, Clamp, ProjectBox, Freeze, BoxCheck, Solve, SPD,
           MatMul, Damp, Transpose, GetRow, PutRow,
           If, Loop, Break, Return, Invoke]


#: Each statement's NAMES and WRITES (its declaration), by class.
NAME_FIELDS: dict[type, tuple[str, ...]] = {t: t.NAMES for t in Op.__args__}
WRITE_FIELDS: dict[type, tuple[str, ...]] = {t: t.WRITES for t in Op.__args__ if t.WRITES}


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
    for f in op.NAMES:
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
