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
from dataclasses import dataclass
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


@dataclass(frozen=True)
class Func:
    """dst = kind(args): an elementary function of the exact model (``expansion: exact``,
    docs/exact.md). In a straight-line kernel a libm call (c: the exponent of "pow"). In a
    series kernel a Taylor-mode recurrence: coefficient k from coefficients 0..k of the
    operands and 0..k-1 of its own, and for the coupled kinds (SERIES_AUX) of ``aux``, a
    second temporary the statement writes alongside (cos for sin, cosh for sinh, 1 + t^2
    for tan, 1 - t^2 for tanh). Series arities: SERIES_FUNCS; straight-line: SCALAR_FUNCS."""
    kind: str
    dst: int
    args: tuple
    aux: int | None = None
    c: float = 0.0


#: Series kinds and their operands: asin/acos/atan integrate w a' (w = their derivative,
#: lowered before them), atan2(y, x) integrates y' P - x' N with P = x/(x^2+y^2), N = y/(..),
#: abs(a, b) is sign(a_0) b (|a| = abs(a, a); its tangent abs(a, da)).
SERIES_FUNCS = {"div": 2, "pow": 1, "sqrt": 1, "exp": 1, "log": 1, "sin": 1, "sinh": 1, "tan": 1,
                "tanh": 1, "asin": 2, "acos": 2, "atan": 2, "atan2": 4, "abs": 2}
SERIES_AUX = ("sin", "sinh", "tan", "tanh")
SCALAR_FUNCS = {"pow": 1, "sqrt": 1, "exp": 1, "log": 1, "sin": 1, "cos": 1, "tan": 1, "sinh": 1,
                "cosh": 1, "tanh": 1, "asin": 1, "acos": 1, "atan": 1, "atan2": 2, "abs": 1}


Stmt = Union[Lin, Mul, Div, Func, Store, Rate]


DEFS = (Lin, Mul, Div, Func)  # statements that define a temporary


def defines(stmt: Stmt) -> tuple[int, ...]:
    """The temporaries a statement writes (a coupled Func writes two)."""
    if isinstance(stmt, Func):
        return (stmt.dst,) if stmt.aux is None else (stmt.dst, stmt.aux)
    return (stmt.dst,) if isinstance(stmt, DEFS) else ()


def numbers(stmt: Stmt) -> list[float]:
    """Every numeric literal of a statement: a Lin's constant and coefficients, and the
    values of Const operands (what must be finite before a printer writes it)."""
    if isinstance(stmt, Lin):
        return [stmt.const] + [c for c, _ in stmt.terms] + \
            [o.value for _, o in stmt.terms if isinstance(o, Const)]
    ops = (stmt.a, stmt.b) if isinstance(stmt, (Mul, Div)) else stmt.args if isinstance(stmt, Func) \
        else (stmt.src,)
    return [o.value for o in ops if isinstance(o, Const)] + ([stmt.c] if isinstance(stmt, Func) else [])


#: The role of the runtime-parameter coefficients, wherever they appear (a kernel's input,
#: the parameters kernel's output, a procedure's argument or local, a controller field):
#: code asks for the role, never for a name. The generated code names them after it.
THETA = "theta"


@dataclass(frozen=True)
class Tensor:
    """A kernel's input or output. ``shape`` holds ints, or a symbolic dimension ("NTH":
    theta's size, known once every kernel is lowered) until `resolve` fixes it; ``role``
    is THETA for the runtime-parameter coefficients, "" otherwise."""
    name: str
    shape: tuple[int | str, ...]
    doc: str = ""
    role: str = ""

    @property
    def size(self) -> int:
        n = 1
        for s in self.shape:
            if not isinstance(s, int):
                raise ValueError(f"tensor {self.name}: shape {self.shape} is symbolic (ir.resolve it first)")
            n *= s
        return n


def theta_input() -> Tensor:
    """The runtime-parameter coefficients as a kernel input, sized symbolically."""
    return Tensor(THETA, ("NTH",), "coefficients that depend on runtime parameters", THETA)


def with_role(items, role: str):
    """The first of `items` (tensors, or vars/args/fields with a ``var``) with `role`, or None."""
    for t in items:
        if getattr(getattr(t, "var", t), "role", "") == role:
            return t
    return None


def _bound(t: Tensor) -> float:
    """Elements of t for verify's index checks (a symbolic shape bounds nothing yet)."""
    return t.size if all(isinstance(s, int) for s in t.shape) else float("inf")


def resolve(kernel, dims: dict):
    """`kernel` with every symbolic dimension of its tensors replaced from `dims`
    ({"NTH": n} once theta's size is known), verified again."""
    import dataclasses

    def fix(ts):
        return tuple(dataclasses.replace(t, shape=tuple(dims[d] if isinstance(d, str) else d for d in t.shape))
                     if any(isinstance(d, str) for d in t.shape) else t for t in ts)
    inputs, outputs = fix(kernel.inputs), fix(kernel.outputs)
    if inputs == kernel.inputs and outputs == kernel.outputs:
        return kernel
    kernel = dataclasses.replace(kernel, inputs=inputs, outputs=outputs)
    verify(kernel)
    return kernel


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
    # ``at`` (``ad.at_point``): the direction phase's series are held for one direction at
    # a time (the kernel's own (M+1, w) storage, `local`), and their outputs (dirs * w,)
    # are their values at t = at, by Horner's rule from the top coefficient as the
    # procedures' Horner: what a shooting reads of them, without the (M+1, dirs * w) blocks
    at: float | None = None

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

    def local(self, name: str) -> str | None:
        """The kernel's own storage of a direction series held per direction (by its
        name or coef), or None."""
        if self.at is None:
            return None
        return next((v.coef + "_k" for v in self.series if v.name in self.dnames and name in (v.name, v.coef)),
                    None)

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
        out = {v.name: (self.local(v.name), v.size // self.dirs) if self.local(v.name) else (v.coef, v.size)
               for v in self.series}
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


def _operands(stmt: Stmt) -> tuple[Operand, ...]:
    if isinstance(stmt, Lin):
        return tuple(src for _, src in stmt.terms)
    if isinstance(stmt, (Mul, Div)):
        return (stmt.a, stmt.b)
    if isinstance(stmt, Func):
        return tuple(stmt.args)
    return (stmt.src,)


def verify(kernel: Kernel | SeriesKernel) -> None:
    """Raise ValueError unless every temporary is defined once, before use, every operand
    names a declared input (in a SeriesKernel: a declared series) and every output element
    is written exactly once (a malformed IR is a compiler bug). Read off the declaration.
    A SeriesKernel's direction phase is checked per direction, and its storage rows
    (``slots``) by `check_slots`."""
    defined: set[int] = set()
    if isinstance(kernel, Kernel):
        inputs = {t.name: _bound(t) for t in kernel.inputs}
        outputs = {t.name: t.size for t in kernel.outputs}
        phases = [(kernel.body, inputs, outputs)]
    else:
        declared_in = {t.name: t for t in kernel.inputs}
        declared_out = {t.name: t for t in kernel.outputs}
        m1 = kernel.order + 1
        for v in kernel.series:
            if declared_in.get(v.init) is None or declared_in[v.init].shape != (v.size,):
                raise ValueError(f"{kernel.name}: series {v.name}: input {v.init} must be ({v.size},)")
            want = (v.size,) if kernel.local(v.name) else (m1, v.size)
            if declared_out.get(v.coef) is None or declared_out[v.coef].shape != want:
                raise ValueError(f"{kernel.name}: series {v.name}: output {v.coef} must be {want}")
        for g in kernel.given:
            if declared_in.get(g.init) is None or declared_in[g.init].shape != (m1, g.size):
                raise ValueError(f"{kernel.name}: given series {g.name}: input {g.init} must be ({m1}, {g.size})")
        inputs = {v.name: v.size for v in kernel.series + kernel.given if v.name not in kernel.dnames}
        for t in kernel.scalars():
            if len(t.shape) != 1 or t.name in inputs:
                raise ValueError(f"{kernel.name}: constant input {t.name} must be a vector with its own name")
            inputs[t.name] = _bound(t)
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
            if isinstance(stmt, Func):
                table = SERIES_FUNCS if isinstance(kernel, SeriesKernel) else SCALAR_FUNCS
                coupled = isinstance(kernel, SeriesKernel) and stmt.kind in SERIES_AUX
                if table.get(stmt.kind) != len(stmt.args) or (stmt.aux is not None) != coupled:
                    raise ValueError(f"{kernel.name}: bad function statement {stmt}")
                if isinstance(kernel, SeriesKernel) and any(
                        isinstance(o, Elem) and o.arg in {t.name for t in kernel.scalars()} for o in stmt.args):
                    raise ValueError(f"{kernel.name}: function of a constant input {stmt} (its helpers "
                                     "read series)")
            if isinstance(stmt, DEFS):
                for t in defines(stmt):
                    if t in defined or not 0 <= t < kernel.ntemps:
                        raise ValueError(f"{kernel.name}: temp {t} defined twice or out of range")
                    defined.add(t)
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
        fin = {t for s in kernel.final for t in defines(s)}
        own = {t for s in kernel.dbody for t in defines(s)}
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
    if isinstance(s, Func):  # the operands' history and its own (coefficients below k)
        return [(o.id, i) for o in s.args if isinstance(o, Temp) for i in range(k + 1)] + \
            [(t, i) for t in defines(s) for i in range(k)]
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
            for t in defines(s):
                cell[(slot[t], k)] = t

    M = kernel.order
    for k in range(M + 1):
        run(kernel.body if k < M else kernel.final, k)
    for _ in range(min(kernel.dirs, 2)):
        for k in range(M + 1):
            run(kernel.dbody if k < M else kernel.dfinal, k)


def _lin_flops(stmt: Lin) -> int:
    mults = sum(1 for c, _ in stmt.terms if abs(c) != 1.0)
    adds = len(stmt.terms) - 1 + (1 if stmt.const != 0.0 else 0)
    return mults + max(adds, 0)


def func_flops(s: Func, k: int) -> int:
    """Operations of a series Func at order k (a libm call at k = 0 counts as one): its
    recurrence's products and sums (docs/exact.md)."""
    if k == 0:
        return 2 if s.aux is not None else 1
    if s.kind == "abs":
        return 1
    per = {"div": 2, "pow": 6, "sqrt": 6, "exp": 3, "log": 3, "sin": 6, "sinh": 6, "tan": 5, "tanh": 5,
           "asin": 3, "acos": 3, "atan": 3, "atan2": 6}[s.kind]
    return per * k + 2


def flops(kernel: Kernel | SeriesKernel) -> int:
    """Floating-point operations of one call (multiplications and additions; a libm call
    counts as one)."""
    if isinstance(kernel, Kernel):
        return sum(_lin_flops(s) if isinstance(s, Lin) else 1 if isinstance(s, (Mul, Div, Func)) else 0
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
                elif isinstance(s, Func):
                    total += func_flops(s, k)
                elif isinstance(s, Rate) and k < kernel.order:
                    total += 1
        return total
    return phase(kernel.body, kernel.final) + kernel.dirs * phase(kernel.dbody, kernel.dfinal)


def size(kernel: Kernel | SeriesKernel) -> int:
    """Number of statements: the size of the generated code, independent of M (and of the
    number of directions: the direction phase is written once)."""
    return len(kernel.body) + len(getattr(kernel, "dbody", ()))
