"""Forward-mode differentiation of a series kernel (the Newton Jacobian's tangent kernel)."""

from __future__ import annotations


import dataclasses

from .kernel import (_operands, Elem, Func, Lin, Mul, Operand, Rate, SeriesKernel, SeriesVar, Stmt, Store, Temp,
    Tensor, verify)
from .passes import (_closure, allocate, compact, live)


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
        elif isinstance(s, Func):
            _func_tangent(s, d, tan, dbody, new)
        elif isinstance(s, Rate):
            src = d(s.src)
            dbody.append(Rate("d" + s.arg, s.index, src if src is not None else zero()))
        elif isinstance(s, Store):
            src = d(s.src)
            dbody.append(Store("d" + s.arg, s.index, src if src is not None else zero()))
    body = tuple(kernel.body) if fused else tuple(s for s in kernel.body if isinstance(s, (Lin, Mul, Func)))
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


def _func_tangent(s: Func, d, tan: dict, dbody: list, new) -> None:
    """The tangent of a function statement over the primal series (docs/exact.md): Mul,
    Lin and quotients only, e.g. d sin a = cos a da, d(a/b) = (da - q db)/b."""
    def emit(stmt_of):
        t = new()
        dbody.append(stmt_of(t))
        return Temp(t)

    def mul(x, dy):
        return None if dy is None else emit(lambda t: Mul(t, x, dy))

    def lin(*terms):
        kept = tuple((c, o) for c, o in terms if o is not None)
        if not kept:
            return None
        if len(kept) == 1 and kept[0][0] == 1.0:
            return kept[0][1]
        return emit(lambda t: Lin(t, 0.0, kept))

    def quot(num, den):
        return None if num is None else emit(lambda t: Func("div", t, (num, den)))

    a = s.args[0]
    da = d(a)
    me, aux = Temp(s.dst), (Temp(s.aux) if s.aux is not None else None)
    k = s.kind
    if k == "div":
        dq = quot(lin((1.0, da), (-1.0, mul(me, d(s.args[1])))), s.args[1])
    elif k == "pow":
        dq = lin((s.c, quot(mul(me, da), a)))
    elif k == "sqrt":
        dq = lin((0.5, quot(da, me)))
    elif k == "exp":
        dq = mul(me, da)
    elif k == "log":
        dq = quot(da, a)
    elif k == "sin":
        dq = mul(aux, da)
        tan[s.aux] = lin((-1.0, mul(me, da)))
    elif k == "sinh":
        dq = mul(aux, da)
        tan[s.aux] = mul(me, da)
    elif k in ("tan", "tanh"):
        dq = mul(aux, da)
        tan[s.aux] = lin((2.0 if k == "tan" else -2.0, mul(me, dq)))
    elif k in ("asin", "atan"):
        dq = mul(s.args[1], da)
    elif k == "acos":
        dq = lin((-1.0, mul(s.args[1], da)))
    elif k == "atan2":
        dq = lin((1.0, mul(s.args[2], da)), (-1.0, mul(s.args[3], d(s.args[1]))))
    elif k == "abs":
        db = d(s.args[1])
        dq = None if db is None else emit(lambda t: Func("abs", t, (a, db)))
    else:  # pragma: no cover - verify refuses an unknown kind
        raise ValueError(f"no tangent rule for {k}")
    tan[s.dst] = dq


def at_point(kernel: SeriesKernel, t: float) -> SeriesKernel:
    """A tangent kernel whose direction series are returned at t only (``at``): each
    direction's (M+1, w) coefficients live in the kernel, its outputs d<coef> are
    (dirs * w,); the stored tangents (u's, dc) are dropped with what only they read. Why:
    multiple shooting evaluates the blocks at the sub-interval's end and reads nothing
    else, and the (M+1, NX^2) blocks were most of the step's stack. Every remaining
    statement, and so every value, is the tangent kernel's (slots kept: the primal phase
    stays its primal's rows function)."""
    own = {v.coef for v in kernel.series if v.name in kernel.dnames}
    drop = {o.name for o in kernel.stored() if o.name in kernel.dnames}
    dbody = tuple(s for s in kernel.dbody if not (isinstance(s, Store) and s.arg in drop))
    outputs = tuple(Tensor(o.name, (o.shape[1],)) if o.name in own else o
                    for o in kernel.outputs if o.name not in drop)
    k = dataclasses.replace(kernel, outputs=outputs, dbody=dbody, dfinal=tuple(live(dbody, (Store,))),
                            dnames=tuple(n for n in kernel.dnames if n not in drop), at=float(t),
                            doc=kernel.doc + f" The directions' series at t = {t!r} only.")
    verify(k)
    return k
