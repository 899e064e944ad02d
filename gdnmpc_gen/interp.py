"""Executable reference semantics of the IR, in numpy.

Every emitter is tested against this: if the C or Python output disagrees with
`run_kernel`, `run_series` or `run_procedure` (a whole controller_step, offline_init_ex,
input_at, set_parameters), the emitter is wrong. The IR itself is tested against SymPy and
CasADi (kernels) and against closed forms (procedures: tests/test_interp.py).

Its numbers are written into generated files (the self-test's golden vectors), so its
arithmetic order is defined: every sum is a chain of double additions in the order the
C printer sums (Lin as emit.lin_expr, Dot and MatMul left to right over the index, Cauchy
products as CPrinter.series_compact, Horner from the top coefficient, Gaussian
elimination as _solve_lines), on scalars or element-wise numpy operations, never a numpy
or BLAS reduction (np.dot, @, np.sum, einsum, np.linalg), whose order depends on the CPU.
IEEE-754 rounds each operation correctly, so `compile` writes the same bytes on every
machine; tests/test_determinism.py checks it against an independent evaluator.
"""

from __future__ import annotations

from contextlib import contextmanager

import numpy as np

from . import ir
from .ir import cost as _cost

#: The operation count of `counting` (None: not counting); see ir/cost.py for the convention.
_TALLY: list | None = None


@contextmanager
def counting():
    """Count the floating-point operations the procedures execute, by ir.cost's convention
    (each kernel call its kernel_flops, each statement what it executes: the Newton
    iterations, line-search trials and active-set iterations actually taken). Yields a
    one-element list holding the running total; the arithmetic is unchanged."""
    global _TALLY
    prev, _TALLY = _TALLY, [0]
    try:
        yield _TALLY
    finally:
        _TALLY = prev


def _tally(n) -> None:
    """Add n (a number, or a function giving it: not evaluated unless counting)."""
    if _TALLY is not None:
        _TALLY[0] += n() if callable(n) else n


#: id(kernel) -> (kernel, its kernel_flops): counted once per kernel, not per call
_KERNEL_FLOPS: dict = {}


def _kernel_flops(k) -> int:
    hit = _KERNEL_FLOPS.get(id(k))
    if hit is None or hit[0] is not k:
        if len(_KERNEL_FLOPS) > 256:
            _KERNEL_FLOPS.clear()
        hit = _KERNEL_FLOPS[id(k)] = (k, _cost.kernel_flops(k))
    return hit[1]


def _value(op: ir.Operand, temps: list, arrays: dict):
    if isinstance(op, ir.Const):
        return op.value
    if isinstance(op, ir.Temp):
        return temps[op.id]
    return arrays[op.arg][op.index]


def dot(a, b, start: float = 0.0) -> float:
    """start + a[0] b[0] + a[1] b[1] + ..., summed left to right as the printers' loop
    (`acc += a[i] * b[i]`): never np.dot, whose BLAS kernel sums in an order that depends
    on the CPU (AVX-512 or not), which changed the last bits of golden vectors."""
    acc = float(start)
    for x, y in zip(np.asarray(a, dtype=float).reshape(-1).tolist(),
                    np.asarray(b, dtype=float).reshape(-1).tolist()):
        acc += x * y
    return acc


def run_kernel(kernel: ir.Kernel, **inputs) -> dict[str, np.ndarray]:
    arrays = {t.name: np.asarray(inputs[t.name], dtype=float).reshape(-1) for t in kernel.inputs}
    outputs = {t.name: np.full(t.size, np.nan) for t in kernel.outputs}
    temps: list = [None] * kernel.ntemps
    for s in kernel.body:
        if isinstance(s, ir.Lin):
            # emit.lin_expr's order: the constant (when non-zero) or the first term, then
            # the terms left to right (a coefficient +-1 is exact either way)
            terms = iter(s.terms)
            if s.const != 0.0:
                acc = s.const
            elif s.terms:
                coef, src = next(terms)
                acc = coef * _value(src, temps, arrays)
            else:
                acc = 0.0
            for coef, src in terms:
                acc = acc + coef * _value(src, temps, arrays)
            temps[s.dst] = acc
        elif isinstance(s, ir.Mul):
            temps[s.dst] = _value(s.a, temps, arrays) * _value(s.b, temps, arrays)
        elif isinstance(s, ir.Div):
            with np.errstate(divide="ignore", invalid="ignore"):  # IEEE, as C: inf or nan
                temps[s.dst] = float(np.float64(_value(s.a, temps, arrays)) / _value(s.b, temps, arrays))
        elif isinstance(s, ir.Store):
            outputs[s.arg][s.index] = _value(s.src, temps, arrays)
        else:
            raise TypeError(f"{type(s).__name__} is not allowed in a straight-line kernel")
    return {t.name: outputs[t.name].reshape(t.shape) for t in kernel.outputs}


def run_series(kernel: ir.SeriesKernel, *init, **named) -> dict[str, np.ndarray]:
    """Every declared output (for the PMP kernel a (M+1, NX), b (M+1, NX), c (M+1, NU)) from
    the declared inputs (positional in declaration order, or by name).

    The arithmetic is the C printer's compact form (emit/c.py CPrinter.series_compact),
    operation for operation: order k = 0..M in turn (at k = M only `final`); a Lin as
    emit.lin_expr sums it; a scaling by a constant input one product c * x_k; a Cauchy
    product acc = 0, acc += a_j b_(k-j) for j = 0..k; a Cauchy square acc = 0, acc +=
    a_j a_(k-j) for 2j < k, acc + acc, + a_(k/2)^2 when k is even; a Rate x_(k+1) = s_k /
    (k+1). Each sum is a chain of double additions in that order, so the result is the
    same on every IEEE-754 machine (no BLAS, whose summation order depends on the CPU).
    For speed the statements are compiled once per kernel into a Python function of
    scalar floats (`_series_source`); tests/test_determinism.py checks it bit for bit
    against a plain loop over the statements."""
    given = dict(zip((t.name for t in kernel.inputs), init))
    given.update(named)
    fn, names, sizes = _series_function(kernel)
    args = []
    for name, size in zip(names, sizes):
        v = np.asarray(given[name], dtype=float).reshape(-1)
        if v.size != size:
            raise ValueError(f"{kernel.name}: input {name} has {v.size} values, expected {size}")
        args.append(v.tolist())
    vals = fn(*args)
    out = {t.name: np.array(v, dtype=float).reshape(t.shape) for t, v in zip(kernel.outputs, vals)}
    _float_errors(kernel, args, out)
    return {t.name: out[t.name] for t in kernel.outputs}


def _float_errors(kernel, args, out) -> None:
    """Python floats overflow silently to inf; numpy scalars (this interpreter's arithmetic
    before) report it as np.errstate says, and callers rely on that (the golden vectors turn
    an overflow into a SpecError naming the point). Report a non-finite result from finite
    inputs the same way."""
    err = np.geterr()
    if err["over"] == "ignore" and err["invalid"] == "ignore":
        return
    if all(np.all(np.isfinite(v)) for v in out.values()) or \
            not all(np.all(np.isfinite(a)) for a in args if a):
        return
    what = f"overflow encountered in the power series of {kernel.name}"
    mode = err["over"] if err["over"] != "ignore" else err["invalid"]
    if mode in ("raise", "call"):
        raise FloatingPointError(what)
    if mode in ("warn", "print", "log"):
        import warnings
        warnings.warn(what, RuntimeWarning, stacklevel=3)


#: Compiled series kernels, newest last: id(kernel) -> (kernel, function, input names,
#: sizes). The kernel is held so its id cannot be reused while the entry lives.
_SERIES_CACHE: dict = {}
_SERIES_CACHE_SIZE = 16

#: Terms per Python expression: a longer left-deep sum is split into chained statements
#: (the same additions in the same order) to keep the parser's recursion shallow.
_CHUNK = 48


def _series_function(kernel: ir.SeriesKernel):
    hit = _SERIES_CACHE.get(id(kernel))
    if hit is not None and hit[0] is kernel:
        return hit[1:]
    src, names, sizes = _series_source(kernel)
    env = {"_inf": float("inf"), "_nan": float("nan")}
    exec(compile(src, f"<interp series {kernel.name}>", "exec"), env)
    entry = (kernel, env["_series"], names, sizes)
    while len(_SERIES_CACHE) >= _SERIES_CACHE_SIZE:
        _SERIES_CACHE.pop(next(iter(_SERIES_CACHE)))
    _SERIES_CACHE[id(kernel)] = entry
    return entry[1:]


def _lit(v: float) -> str:
    v = float(v)
    if v != v:
        return "_nan"
    if v in (float("inf"), float("-inf")):
        return "_inf" if v > 0 else "(-_inf)"
    return f"({v!r})" if v < 0 or repr(v).startswith("-") else repr(v)


def _series_source(kernel: ir.SeriesKernel) -> tuple[str, list, list]:
    """Python source of `_series(*inputs)` for a series kernel: one statement per IR
    statement and order, on local floats, in the order described in `run_series`. An
    operand never written reads as 0.0, as the zero-initialised arrays of the C code. A
    temporary lives in its storage row (``kernel.slots``), as in C, so a row reused too
    early gives other numbers. The direction phase is one loop over the directions (its
    statements written once), whose values a later direction reads as C leaves them. The
    source holds only float literals (repr, exact) and names made here, never text from
    the spec."""
    M = kernel.order
    scal = {t.name for t in kernel.scalars()}
    var = {v.name: v for v in kernel.series}
    given = {g.name: g for g in kernel.given}
    dnames = set(kernel.dnames)
    inputs = list(kernel.inputs)
    names = [t.name for t in inputs]
    sizes = []
    cur: dict = {}  # (array key, index, order) -> local name holding the value
    lines = [f"def _series({', '.join(f'i{n}' for n in range(len(inputs)))}):"]
    count = [0]
    ind = ["    "]
    outer: dict = {}  # inside the direction loop: key -> the name it had before the loop
    outer_reads: set = set()

    def new() -> str:
        count[0] += 1
        return f"v{count[0]}"

    def emit(text: str) -> None:
        lines.append(ind[0] + text)

    def unpack(src: str, size: int) -> list[str]:
        locs = [new() for _ in range(size)]
        if size:
            emit(f"{', '.join(locs)}, = {src}")
        return locs

    by_init = {v.init: v for v in kernel.series}
    by_given = {g.init: g for g in kernel.given}
    dinit = []
    for n, t in enumerate(inputs):
        if t.name in by_init:
            v = by_init[t.name]
            sizes.append(v.size)
            if v.name in dnames:
                dinit.append((n, v))
                continue
            for i, loc in enumerate(unpack(f"i{n}", v.size)):
                cur[("O", v.coef, i, 0)] = loc
        elif t.name in by_given:
            g = by_given[t.name]
            sizes.append((M + 1) * g.size)
            locs = unpack(f"i{n}", (M + 1) * g.size)
            for k in range(M + 1):
                for i in range(g.size):
                    cur[("G", g.name, i, k)] = locs[k * g.size + i]
        else:
            sizes.append(t.size)
            for i, loc in enumerate(unpack(f"i{n}", t.size)):
                cur[("S", t.name, i, 0)] = loc

    def key(op: ir.Operand, k: int):
        if isinstance(op, ir.Temp):
            return ("T", kernel.row(op.id), 0, k)
        if isinstance(op, ir.Elem):
            if op.arg in var:
                return ("O", var[op.arg].coef, op.index, k)
            if op.arg in given:
                return ("G", op.arg, op.index, k)
            if op.arg in scal:
                return ("S", op.arg, op.index, k)
        raise TypeError("constants in a series kernel live in Lin.const")

    def rd(op: ir.Operand, k: int) -> str:
        kk = key(op, k)
        name = cur.get(kk, "0.0")
        if kk in outer and outer[kk] == name:
            outer_reads.add(kk)
        return name

    def chain(dst: str, head: str, terms: list[str]) -> None:
        """dst = head + terms[0] + terms[1] + ..., left to right, in chunks."""
        for i in range(0, max(1, len(terms)), _CHUNK):
            emit(f"{dst} = {' + '.join([head] + terms[i:i + _CHUNK])}")
            head = dst

    def phase(body, final) -> None:
        for k in range(M + 1):
            for s in (body if k < M else final):
                statement(s, k)

    def statement(s, k: int) -> None:
        if isinstance(s, ir.Lin):
            terms = [rd(src, k) if coef == 1.0 else f"{_lit(coef)} * {rd(src, k)}"
                     for coef, src in s.terms]
            dst = new()
            if s.const != 0.0:
                chain(dst, _lit(s.const) if k == 0 else "0.0", terms)
            elif terms:
                chain(dst, terms[0], terms[1:])
            else:
                emit(f"{dst} = 0.0")
            cur[("T", kernel.row(s.dst), 0, k)] = dst
        elif isinstance(s, ir.Mul):
            dst = new()
            sc = next(((c, o) for c, o in ((s.a, s.b), (s.b, s.a))
                       if isinstance(c, ir.Elem) and c.arg in scal), None)
            if sc is not None:  # emit.series_scaling: one product per order
                emit(f"{dst} = {rd(sc[0], 0)} * {rd(sc[1], k)}")
            elif s.a == s.b:
                acc = new()
                chain(acc, "0.0", [f"{rd(s.a, j)} * {rd(s.a, k - j)}" for j in range(k + 1) if 2 * j < k])
                mid = f" + {rd(s.a, k // 2)} * {rd(s.a, k // 2)}" if k % 2 == 0 else ""
                emit(f"{dst} = {acc} + {acc}{mid}")
            else:
                chain(dst, "0.0", [f"{rd(s.a, j)} * {rd(s.b, k - j)}" for j in range(k + 1)])
            cur[("T", kernel.row(s.dst), 0, k)] = dst
        elif isinstance(s, ir.Rate):
            if k < M:
                dst = new()
                emit(f"{dst} = {rd(s.src, k)} / {float(k + 1)!r}")
                cur[("O", var[s.arg].coef, s.index, k + 1)] = dst
        elif isinstance(s, ir.Store):
            cur[("O", s.arg, s.index, k)] = rd(s.src, k)
        else:
            raise TypeError(f"{type(s).__name__} is not allowed in a series kernel")

    def collect(name: str, rows: int, width: int) -> str:
        return "[" + ", ".join(cur.get(("O", name, i, k), "0.0") for k in range(rows) for i in range(width)) + "]"

    phase(kernel.body, kernel.final)
    outs = {}
    for n, t in enumerate(kernel.outputs):  # before the direction loop rebinds any name
        if t.name not in dnames and t.name not in {v.coef for v in kernel.series if v.name in dnames}:
            outs[t.name] = f"o{n}"
            emit(f"o{n} = {collect(t.name, *t.shape)}")
    dout = [(n, t) for n, t in enumerate(kernel.outputs) if t.name not in outs]
    if kernel.dirs:
        for n, _ in dout:
            emit(f"d{n} = []")
        emit(f"for _d in range({kernel.dirs}):")
        ind[0] = "        "
        outer.update(cur)
        for n, v in dinit:
            w = v.size // kernel.dirs
            for i, loc in enumerate(unpack(f"i{n}[_d * {w}:(_d + 1) * {w}]", w)):
                cur[("O", v.coef, i, 0)] = loc
        phase(kernel.dbody, kernel.dfinal)
        for n, t in dout:
            if kernel.local(t.name):  # its value at t = at, Horner from the top coefficient
                vals = []
                for i in range(kernel.dwidth(t.name)):
                    acc = new()
                    emit(f"{acc} = 0.0")
                    for k in range(M, -1, -1):
                        emit(f"{acc} = {acc} * {kernel.at!r} + {cur.get(('O', t.name, i, k), '0.0')}")
                    vals.append(acc)
                emit(f"d{n}.append([{', '.join(vals)}])")
                continue
            emit(f"d{n}.append({collect(t.name, t.shape[0], kernel.dwidth(t.name))})")
        for kk in sorted(outer_reads, key=repr):  # what the next direction finds in storage
            if cur[kk] != outer[kk]:
                emit(f"{outer[kk]} = {cur[kk]}")
        ind[0] = "    "
        for n, t in dout:
            w = kernel.dwidth(t.name)
            outs[t.name] = f"o{n}"
            rows = 1 if kernel.local(t.name) else t.shape[0]
            emit(f"o{n} = [_x for _k in range({rows}) for _r in d{n} for _x in _r[_k * {w}:(_k + 1) * {w}]]")
    for n, t in dout:
        outs.setdefault(t.name, "[" + ", ".join(["0.0"] * t.size) + "]")
    emit(f"return ({', '.join(outs[t.name] for t in kernel.outputs)},)")
    return "\n".join(lines) + "\n", names, sizes


def evaluate_series(coef: np.ndarray, t: float, mean: bool = False) -> np.ndarray:
    """sum_k coef[k] t^k by Horner's rule, row-wise (``mean``: coef[k] / (k+1), the mean
    over [0, t]), in the order the printers use."""
    acc = np.zeros(coef.shape[1:])
    for k in range(coef.shape[0] - 1, -1, -1):
        acc = acc * t + (coef[k] / (k + 1) if mean else coef[k])
    return acc


# ---------------------------------------------------------------------------------------
# Procedures: a whole controller step, offline_init, input_at


class _Break(Exception):
    pass


class _Return(Exception):
    def __init__(self, code):
        self.code = code


def _solve(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, int]:
    """Gaussian elimination with partial pivoting, in the order the printers use."""
    n = int(round(A.size ** 0.5))
    A = A.reshape(n, n).astype(float).copy()
    x = b.astype(float).reshape(n, -1).copy()  # r right-hand sides
    for j in range(n):
        p = j + int(np.argmax(np.abs(A[j:, j])))
        if A[p, j] == 0.0 or not np.isfinite(A[p, j]):
            _tally(lambda: _cost.solve_flops(n, x.shape[1], j))
            return x.reshape(-1), 1
        if p != j:
            A[[j, p]] = A[[p, j]]
            x[[j, p]] = x[[p, j]]
        for i in range(j + 1, n):
            f = A[i, j] / A[j, j]
            for l in range(j, n):
                A[i, l] -= f * A[j, l]
            x[i] -= f * x[j]
    for j in range(n - 1, -1, -1):
        acc = x[j].copy()
        for l in range(j + 1, n):
            acc -= A[j, l] * x[l]
        x[j] = acc / A[j, j]
    _tally(lambda: _cost.solve_flops(n, x.shape[1]))
    return x.reshape(-1), 0 if np.all(np.isfinite(x)) else 1


def matmul(a: np.ndarray, b: np.ndarray, rows: int, cols: int, trans_a: bool, trans_b: bool) -> np.ndarray:
    """op(a) op(b) of ir.MatMul, summed left to right over the inner index (as the C loop)."""
    inner = a.size // rows
    A = a.reshape(inner, rows).T if trans_a else a.reshape(rows, inner)
    B = b.reshape(cols, inner).T if trans_b else b.reshape(inner, cols)
    out = np.zeros((rows, cols))
    for l in range(inner):
        out += np.outer(A[:, l], B[l, :])
    return out.reshape(-1)


def damp(A: np.ndarray, factor: float) -> np.ndarray:
    """ir.Damp: A + (factor tr(A)) I, the trace summed in index order (as the C loop)."""
    n = int(round(A.size ** 0.5))
    out = np.array(A, dtype=float)
    tr = 0.0
    for i in range(n):
        tr += float(out[i * n + i])
    eps = factor * tr
    for i in range(n):
        out[i * n + i] += eps
    return out


def _spd(A: np.ndarray) -> int:
    """0 if A (flat, n*n) is symmetric positive definite by its LDL^T pivots, else 1."""
    n = int(round(A.size ** 0.5))
    A = A.reshape(n, n)
    L = np.zeros((n, n))
    d = np.zeros(n)
    for j in range(n):
        for i in range(j):
            if A[i, j] != A[j, i]:
                _tally(lambda: _cost.spd_flops(n, j + 1))   # (the C finishes the column)
                return 1
        acc = A[j, j]
        for k in range(j):
            acc -= L[j, k] * L[j, k] * d[k]
        if not acc > 0.0:
            _tally(lambda: _cost.spd_flops(n, j + 1))
            return 1
        d[j] = acc
        for i in range(j + 1, n):
            acc = A[i, j]
            for k in range(j):
                acc -= L[i, k] * L[j, k] * d[k]
            L[i, j] = acc / d[j]
    _tally(lambda: _cost.spd_flops(n))
    return 0


def project_box(W: np.ndarray, c: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """argmin over lo <= v <= hi of (v - c)^T W (v - c) by the primal active-set method of
    `ir.ProjectBox`, in the order the printers use (scalar loops, left to right)."""
    n = c.size
    W = np.asarray(W, dtype=float).reshape(n, n)
    u = np.zeros(n)
    s = [0] * n  # 0 free, -1 at lo, +1 at hi (the working set)
    for i in range(n):
        if c[i] <= lo[i]:
            u[i], s[i] = lo[i], -1
        elif c[i] >= hi[i]:
            u[i], s[i] = hi[i], 1
        else:
            u[i] = c[i]
    for _ in range(4 * n + 4):
        A, rhs = np.zeros((n, n)), np.zeros(n)
        _tally(3 * n * s.count(0))   # the reduced gradient of the free entries
        for i in range(n):
            if s[i] == 0:
                acc = 0.0
                for j in range(n):
                    acc += W[i, j] * (u[j] - c[j])
                rhs[i] = -acc
                for j in range(n):
                    if s[j] == 0:
                        A[i, j] = W[i, j]
            else:
                A[i, i] = 1.0
        p, st = _solve(A, rhs)
        if st:
            break
        alpha, bl, side = 1.0, -1, 0
        for i in range(n):
            if s[i] == 0:
                if _TALLY is not None:   # u + p when p != 0, then (bound - u) / p where it blocks
                    _TALLY[0] += int(p[i] != 0.0) + 2 * int(p[i] < 0.0 and u[i] + p[i] < lo[i]
                                                            or p[i] > 0.0 and u[i] + p[i] > hi[i])
                if p[i] < 0.0 and u[i] + p[i] < lo[i]:
                    a = (lo[i] - u[i]) / p[i]
                    if a < alpha:
                        alpha, bl, side = a, i, -1
                elif p[i] > 0.0 and u[i] + p[i] > hi[i]:
                    a = (hi[i] - u[i]) / p[i]
                    if a < alpha:
                        alpha, bl, side = a, i, 1
        _tally(2 * s.count(0))
        for i in range(n):
            if s[i] == 0:
                u[i] = u[i] + alpha * p[i]
        if bl >= 0:
            u[bl] = lo[bl] if side < 0 else hi[bl]
            s[bl] = side
            continue
        worst, wi = 0.0, -1
        _tally(3 * n * (n - s.count(0)))   # the multipliers of the fixed entries
        for i in range(n):
            if s[i] != 0:
                acc = 0.0
                for j in range(n):
                    acc += W[i, j] * (u[j] - c[j])
                viol = -acc if s[i] < 0 else acc
                if viol > worst:
                    worst, wi = viol, i
        if wi < 0:
            break
        s[wi] = 0
    return np.minimum(np.maximum(u, lo), hi)


def freeze(z: np.ndarray, value: np.ndarray, change: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """`ir.Freeze`: z with the entries that would push a saturated input further out zeroed."""
    out = np.array(z, dtype=float)
    out[((value >= hi) & (change > 0.0)) | ((value <= lo) & (change < 0.0))] = 0.0
    return out


#: (id(program), id(proc)) -> (program, proc, Shapes, derived dims by id(op)): a procedure's
#: declarations and its statements' dimensions, worked out once, not on every call (an
#: Invoke-heavy solve runs its callees tens of thousands of times). The entry keeps both
#: objects alive, so their ids cannot be reused while it stands; cleared when it grows.
_DECLARATIONS: dict = {}


def _declarations(program: ir.Program, proc: ir.Procedure):
    key = (id(program), id(proc))
    hit = _DECLARATIONS.get(key)
    if hit is None:
        if len(_DECLARATIONS) > 512:
            _DECLARATIONS.clear()
        decl = ir.Shapes(program, proc)
        for op in ir.walk(proc.body):
            if isinstance(op, ir.Choose):
                decl.aliases[op.dst] = decl.var(op.a)
        hit = _DECLARATIONS[key] = (program, proc, decl, {})
    return hit[2], hit[3]


#: statements whose operations their helpers count as executed (_solve, _spd, project_box),
#: or control flow (its statements count themselves)
_COUNTED_INSIDE = (ir.Solve, ir.SPD, ir.ProjectBox, ir.If, ir.Loop, ir.Invoke)


def run_procedure(program: ir.Program, proc: ir.Procedure | str, state: dict | None = None,
                  **args) -> tuple[int, dict]:
    """Execute a procedure. `state` (a dict of the controller's fields, numpy arrays and
    floats) is changed in place only as the procedure says; `args` are its inputs (an
    optional one may be None or absent). Returns (status, outputs by name)."""
    if isinstance(proc, str):
        proc = program.procedure(proc)
    env: dict = {}
    present: dict = {}
    for a in proc.args:
        v = a.var
        if proc.internal:  # a subroutine: its caller's values, unchecked (as the C's)
            val = args[v.name]
            env[v.name] = np.array(val, dtype=float).reshape(-1) if v.shape else val
            present[v.name] = True
            continue
        if a.intent == "in":
            val = args.get(v.name)
            present[v.name] = val is not None
            if val is None:
                if not a.optional:
                    return -1, {}
                continue
            arr = np.array(val, dtype=float).reshape(-1) if v.shape else float(val)
            if v.shape and arr.size != program.size(v):
                raise ValueError(f"{v.name}: expected {program.size(v)} values")
            if not np.all(np.isfinite(arr)) and v.dtype == "real":
                return -1, {}
            env[v.name] = arr
        else:
            present[v.name] = args.get(v.name, True) is not None
            env[v.name] = np.zeros(program.size(v)) if v.shape else 0
    for v in proc.locals:
        env[v.name] = np.zeros(program.size(v)) if v.shape else 0.0
    state = state if state is not None else {}
    shapes = {a.var.name: a.var for a in proc.args}
    shapes.update({v.name: v for v in proc.locals})
    shapes.update({"c." + f.var.name: f.var for f in program.state})
    decl, derived = _declarations(program, proc)

    def dims(op) -> dict:
        """The statement's dimensions by its own shape rule, once per statement and call."""
        d = derived.get(id(op))
        if d is None:
            d = derived[id(op)] = op.shape(decl)
        return d

    def get(name):
        return state[name[2:]] if name.startswith("c.") else env[name]

    def put(name, value):
        if name.startswith("c."):
            state[name[2:]] = value
        else:
            env[name] = value

    def scal(op):
        if isinstance(op, ir.Const):
            return op.value
        if isinstance(op, ir.Setting):
            return float(program.setting(op.name))
        return get(op)

    def cond(c) -> bool:
        if isinstance(c, ir.Finite):
            return all(bool(np.all(np.isfinite(get(n)))) for n in c.names)
        if isinstance(c, ir.Less):
            return scal(c.a) < scal(c.b)
        if isinstance(c, ir.Flag):
            return get(c.name) != 0
        if isinstance(c, ir.Present):
            return present[c.name]
        if isinstance(c, ir.Not):
            return not cond(c.a)
        if isinstance(c, ir.Or):
            return cond(c.a) or cond(c.b)
        raise TypeError(c)

    def block(ops):
        for op in ops:
            if _TALLY is not None:
                if isinstance(op, ir.Call):
                    _TALLY[0] += _kernel_flops(program.kernel(op.kernel))
                elif not isinstance(op, _COUNTED_INSIDE):
                    _TALLY[0] += _cost.OP_FLOPS[type(op)](op, dims(op), decl)
            if isinstance(op, ir.Call):
                k = program.kernel(op.kernel)
                ins = {t.name: get(n) for t, n in zip(k.inputs, op.args)}
                res = run_kernel(k, **ins) if isinstance(k, ir.Kernel) else run_series(k, **ins)
                for t, n in zip(k.outputs, op.args[len(k.inputs):]):
                    put(n, np.array(res[t.name], dtype=float).reshape(-1))
            elif isinstance(op, ir.Axpy):
                put(op.dst, get(op.a) + scal(op.alpha) * get(op.b))
            elif isinstance(op, ir.Copy):
                put(op.dst, np.array(get(op.src), dtype=float))
            elif isinstance(op, ir.Fill):
                put(op.dst, np.array(op.values, dtype=float) if op.values
                    else np.full(dims(op)["n"], float(op.value)))
            elif isinstance(op, ir.SPD):
                put(op.status, _spd(get(op.A)))
            elif isinstance(op, ir.Horner):
                d = dims(op)
                coef = get(op.coef).reshape(d["rows"], d["n"])
                put(op.dst, evaluate_series(coef, scal(op.t), op.mean))
            elif isinstance(op, ir.Row):
                n, i = dims(op)["n"], int(scal(op.index))
                src = get(op.src)
                row = src[i * n:(i + 1) * n]
                put(op.dst, 0.5 * (row + src[(i + 1) * n:(i + 2) * n]) if op.mean else np.array(row, dtype=float))
            elif isinstance(op, ir.Dot):
                put(op.dst, dot(get(op.a), get(op.b), float(get(op.dst)) if op.add else 0.0))
            elif isinstance(op, ir.Assign):
                v = scal(op.value) if op.factor is None else scal(op.value) * scal(op.factor)
                if op.plus is not None:
                    v = v + scal(op.plus)
                put(op.dst, v if shapes[op.dst].dtype == "real" else int(v))
            elif isinstance(op, ir.Choose):
                env[op.dst] = get(op.a) if cond(op.cond) else get(op.b)
            elif isinstance(op, ir.Clamp):
                put(op.dst, np.minimum(np.maximum(get(op.dst), get(op.lo)), get(op.hi)))
            elif isinstance(op, ir.ProjectBox):
                put(op.dst, project_box(get(op.weight), get(op.src), get(op.lo), get(op.hi)))
            elif isinstance(op, ir.Freeze):
                put(op.dst, freeze(get(op.dst), get(op.value), get(op.change), get(op.lo), get(op.hi)))
            elif isinstance(op, ir.BoxCheck):
                put(op.status, 0 if bool(np.all(get(op.lo) < get(op.hi))) else 1)
            elif isinstance(op, ir.Solve):
                x, st = _solve(get(op.A), get(op.b))
                put(op.x, x)
                put(op.status, st)
            elif isinstance(op, ir.MatMul):
                d = dims(op)
                prod = op.sign * matmul(get(op.a), get(op.b), d["rows"], d["cols"], op.trans_a, op.trans_b)
                put(op.dst, prod if op.add is None else get(op.add) + prod)
            elif isinstance(op, ir.Damp):
                put(op.dst, damp(get(op.dst), op.factor))
            elif isinstance(op, ir.Transpose):
                src = get(op.src)
                put(op.dst, src.reshape(op.rows, -1).T.reshape(-1).copy())
            elif isinstance(op, ir.GetRow):
                blk = get(op.src)
                rows, cols = dims(op)["rows"], dims(op)["n"]
                i = rows - 1 - int(get(op.index)) if op.reverse else int(get(op.index))
                put(op.dst, blk.reshape(rows, cols)[i].copy())
            elif isinstance(op, ir.PutRow):
                rows, cols = dims(op)["rows"], dims(op)["n"]
                i = rows - 1 - int(get(op.index)) if op.reverse else int(get(op.index))
                new = np.array(get(op.dst), dtype=float).reshape(rows, cols).copy()
                new[i] = get(op.src)
                put(op.dst, new.reshape(-1))
            elif isinstance(op, ir.If):
                block(op.then if cond(op.cond) else op.orelse)
            elif isinstance(op, ir.Loop):
                n = int(scal(op.count))
                put(op.counter, 0)
                while get(op.counter) < n:
                    try:
                        block(op.body)
                    except _Break:
                        break
                    put(op.counter, get(op.counter) + 1)
            elif isinstance(op, ir.Break):
                raise _Break()
            elif isinstance(op, ir.Return):
                raise _Return(get(op.code) if isinstance(op.code, str) else op.code)
            elif isinstance(op, ir.Invoke):
                callee = program.procedure(op.proc)
                code, outs = run_procedure(program, callee, state if callee.state != "none" else None, **{
                    a.var.name: get(n) for a, n in zip(callee.args, op.args)})
                for a, n in zip(callee.args, op.args):
                    if a.intent != "in":
                        put(n, outs[a.var.name])
                if op.status is not None:
                    put(op.status, code)
            else:
                raise TypeError(f"unknown statement {op!r}")

    try:
        with np.errstate(over="ignore", invalid="ignore"):  # a diverging iteration is reported, not warned
            block(proc.body)
    except _Return as r:
        code = r.code
    else:  # pragma: no cover - verify_procedure requires a final Return
        raise RuntimeError(f"{proc.name}: no Return")
    outs = {a.var.name: env[a.var.name] for a in proc.args if a.intent != "in"}
    return code, outs


class Controller:
    """The controller on the interpreter: the reference the C and Python controllers are
    tested against. `state` holds the fields of the generated struct. Its methods are the
    API's procedures that take the controller, read from their signatures: `ctl.step(x_meas,
    x_ref)` runs controller_step, `ctl.input_at(t)` controller_input_at, and so on (inputs
    positional in signature order or by name); each returns (status, *outputs)."""

    def __init__(self, program: ir.Program, lam0=None):
        self.program = program
        self.state: dict = {}
        code, = self.call("controller_init", lam0)
        if code != 0:
            raise ValueError(f"controller_init: status {code}")

    def call(self, name: str, *inputs, **named) -> tuple:
        """(status, *outputs) of the procedure `name` on this controller. One that writes
        the controller works on a copy, kept unless the status is negative (a positive one,
        newton's NOT_CONVERGED, is a result: the procedure committed the best iterate)."""
        proc = self.program.procedure(name)
        ins = [a.var.name for a in proc.args if a.intent == "in"]
        if len(inputs) > len(ins):
            raise TypeError(f"{name}: {len(ins)} inputs ({', '.join(ins)}), got {len(inputs)}")
        named.update(zip(ins, inputs))
        write = proc.state == "write"
        work = {k: (v.copy() if isinstance(v, np.ndarray) and write else v) for k, v in self.state.items()}
        code, out = run_procedure(self.program, proc, work, **named)
        if write and code >= 0:
            self.state = work
        return (code, *[out.get(a.var.name) for a in proc.args if a.intent != "in"])

    def __getattr__(self, name):
        d = self.__dict__
        if name in d.get("state", {}):
            return d["state"][name]
        program = d.get("program")
        proc = f"controller_{name}"
        if program is not None and any(p.name == proc and p.state != "none" and not p.internal
                                       for p in program.procedures):
            return lambda *inputs, **named: self.call(proc, *inputs, **named)
        raise AttributeError(name)


def theta_at(program: ir.Program, p) -> np.ndarray:
    """The runtime-parameter coefficients at parameters p (the parameters kernel's output
    with role THETA)."""
    k = program.kernel("parameters")
    return run_kernel(k, p=p)[ir.with_role(k.outputs, ir.THETA).name]


def theta_args(program: ir.Program, proc, theta) -> dict:
    """{name: theta} for the argument of `proc` (a Procedure or its name) with role THETA,
    {} when it has none: the keyword run_procedure binds it by."""
    proc = program.procedure(proc) if isinstance(proc, str) else proc
    a = ir.with_role(proc.args, ir.THETA)
    return {} if a is None else {a.var.name: theta}


def offline_init(program: ir.Program, x0, x_target, lam_start=None, step_size=None, tolerance=None,
                 max_iterations=None, parameters=None) -> tuple[int, np.ndarray, int]:
    """Algorithm 1 on the interpreter: (status, lam, iterations); `parameters` (runtime
    ones, PARAMETERS order) default to the spec's values."""
    extra = {}
    name = "offline_init_theta" if program.parameters else "offline_init_ex"
    if program.parameters:
        p = [v for _, v in program.parameters] if parameters is None else parameters
        extra = theta_args(program, name, theta_at(program, p))
    code, out = run_procedure(
        program, name, **extra,
        x0=x0, x_target=x_target, lam_start=lam_start,
        step_size=program.step_size if step_size is None else step_size,
        tolerance=program.tolerance if tolerance is None else tolerance,
        max_iterations=program.max_iterations if max_iterations is None else max_iterations)
    return code, out.get("lam"), out.get("iterations")
