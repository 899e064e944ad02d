"""The language-neutral program every emitter renders.

Two kinds of kernel, both in three-address form over real numbers:

* ``Kernel``: straight-line code. ``Lin`` is an affine combination, ``Mul`` a product,
  ``Store`` writes an output element. This is all a polynomial needs, and after the
  Taylor step every function of the model is a polynomial.
* ``SeriesKernel``: a Taylor integrator (Jorba & Zou, heyoka). Every temporary is a
  power series truncated at order M, stored as M+1 coefficients. The body runs once per
  order k = 0..M-1: ``Lin`` acts coefficient-wise (its constant only at k = 0), ``Mul``
  is the Cauchy product c[k] = sum_j a[j] b[k-j], and ``Rate`` closes the recurrence
  x[k+1] = xdot[k] / (k+1). ``final`` (a sub-list of the body) runs once more at k = M to
  complete the input series u[M].

Operands are ``Const``, ``Temp`` (an earlier temporary) or ``Elem`` (an element of a
named input array, flat row-major index). Nothing here knows SymPy.
"""

from __future__ import annotations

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


Stmt = Union[Lin, Mul, Store, Rate]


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
class SeriesKernel:
    """Coefficients of x(t), lam(t) (outputs ``a``, ``b``: (M+1, NX)) and of the input
    u(t) (output ``c``: (M+1, NU)) from x(0) = x0, lam(0) = lam0 (inputs, ``Elem('x0', i)``
    only appears in the initial condition; the body refers to the series as
    ``Elem('x', i)`` and ``Elem('lam', i)``)."""
    name: str
    doc: str
    order: int
    nx: int
    nu: int
    body: tuple[Stmt, ...]
    final: tuple[Stmt, ...]
    ntemps: int

    @property
    def inputs(self) -> tuple[Tensor, ...]:
        return (Tensor("x0", (self.nx,)), Tensor("lam0", (self.nx,)))

    @property
    def outputs(self) -> tuple[Tensor, ...]:
        m1 = self.order + 1
        return (Tensor("a", (m1, self.nx)), Tensor("b", (m1, self.nx)), Tensor("c", (m1, self.nu)))


@dataclass(frozen=True)
class Program:
    """Everything an emitter needs: the kernels and plain-number settings."""
    name: str
    description: str
    tool_version: str
    source: str
    source_sha256: str
    states: tuple[str, ...]
    inputs: tuple[str, ...]
    taylor_order: int
    series_order: int
    sample_time: float
    step_size: float
    tolerance: float
    max_iterations: int
    algorithm: str
    kernels: tuple[Kernel, ...]
    series: SeriesKernel
    x_bar: tuple[float, ...] = field(default=())

    @property
    def nx(self) -> int:
        return len(self.states)

    @property
    def nu(self) -> int:
        return len(self.inputs)

    def kernel(self, name: str) -> Kernel:
        for k in self.kernels:
            if k.name == name:
                return k
        raise KeyError(name)


# ---------------------------------------------------------------------------------------
# Checks and counts read off the IR


def _operands(stmt: Stmt) -> tuple[Operand, ...]:
    if isinstance(stmt, Lin):
        return tuple(src for _, src in stmt.terms)
    if isinstance(stmt, Mul):
        return (stmt.a, stmt.b)
    return (stmt.src,)


def verify(kernel: Kernel | SeriesKernel) -> None:
    """Raise ValueError unless every temporary is defined once, before use, and every
    output element is written exactly once (a malformed IR is a compiler bug)."""
    defined: set[int] = set()
    if isinstance(kernel, Kernel):
        inputs = {t.name: t.size for t in kernel.inputs}
        outputs = {t.name: t.size for t in kernel.outputs}
    else:
        inputs = {"x": kernel.nx, "lam": kernel.nx}
        outputs = {"c": kernel.nu}
    written: dict[str, set[int]] = {name: set() for name in outputs}
    rates: set[tuple[str, int]] = set()
    for stmt in kernel.body:
        for op in _operands(stmt):
            if isinstance(op, Temp) and op.id not in defined:
                raise ValueError(f"{kernel.name}: temp {op.id} used before definition")
            if isinstance(op, Elem) and (op.arg not in inputs or not 0 <= op.index < inputs[op.arg]):
                raise ValueError(f"{kernel.name}: bad input element {op}")
        if isinstance(stmt, (Lin, Mul)):
            if stmt.dst in defined or not 0 <= stmt.dst < kernel.ntemps:
                raise ValueError(f"{kernel.name}: temp {stmt.dst} defined twice or out of range")
            defined.add(stmt.dst)
        elif isinstance(stmt, Store):
            if stmt.arg not in outputs or stmt.index in written[stmt.arg]:
                raise ValueError(f"{kernel.name}: bad or repeated store {stmt.arg}[{stmt.index}]")
            written[stmt.arg].add(stmt.index)
        elif isinstance(stmt, Rate):
            rates.add((stmt.arg, stmt.index))
    for name, size in outputs.items():
        if written[name] != set(range(size)):
            raise ValueError(f"{kernel.name}: output {name} not fully written")
    if isinstance(kernel, SeriesKernel):
        want = {(a, i) for a in ("x", "lam") for i in range(kernel.nx)}
        if rates != want:
            raise ValueError(f"{kernel.name}: every state and costate needs exactly one Rate")
        body = set(kernel.body)
        if not set(kernel.final) <= body:
            raise ValueError(f"{kernel.name}: final must be a sub-list of body")


def _lin_flops(stmt: Lin) -> int:
    mults = sum(1 for c, _ in stmt.terms if abs(c) != 1.0)
    adds = len(stmt.terms) - 1 + (1 if stmt.const != 0.0 else 0)
    return mults + max(adds, 0)


def flops(kernel: Kernel | SeriesKernel) -> int:
    """Floating-point operations of one call (multiplications and additions)."""
    if isinstance(kernel, Kernel):
        return sum(_lin_flops(s) if isinstance(s, Lin) else 1 if isinstance(s, Mul) else 0
                   for s in kernel.body)
    total = 0
    for k in range(kernel.order + 1):
        stmts = kernel.body if k < kernel.order else kernel.final
        for s in stmts:
            if isinstance(s, Lin):
                f = _lin_flops(s)
                if k > 0 and s.const != 0.0:
                    f -= 1
                total += f
            elif isinstance(s, Mul):
                total += 2 * k + 1
            elif isinstance(s, Rate) and k < kernel.order:
                total += 1
    return total


def size(kernel: Kernel | SeriesKernel) -> int:
    """Number of statements: the size of the generated code, independent of M."""
    return len(kernel.body)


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
        if isinstance(s, (Lin, Mul)):
            defs[s.dst] = s
        out.append(s)
    return tuple(s for s in out if not (isinstance(s, (Lin, Mul)) and s.dst in dropped))


def live(stmts, roots: tuple[type, ...] = (Store, Rate)) -> list[Stmt]:
    """The statements of type `roots` and every Lin/Mul they depend on, in program order
    (backward liveness). Everything else is dead code."""
    need: set[int] = set()
    keep: list[Stmt] = []
    for s in reversed(stmts):
        if isinstance(s, (Lin, Mul)) and s.dst not in need:
            continue
        if not isinstance(s, (Lin, Mul)) and not isinstance(s, roots):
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
    alive = {s.dst for s in live(stmts) if isinstance(s, (Lin, Mul))}
    new: dict[int, int] = {}
    for s in stmts:
        if isinstance(s, (Lin, Mul)) and s.dst in alive:
            new[s.dst] = len(new)

    def rewrite(seq):
        res = []
        for s in seq:
            if isinstance(s, (Lin, Mul)):
                if s.dst not in alive:
                    continue
                if isinstance(s, Lin):
                    s = Lin(new[s.dst], s.const, tuple((c, _rename(op, new)) for c, op in s.terms))
                else:
                    s = Mul(new[s.dst], _rename(s.a, new), _rename(s.b, new))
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
