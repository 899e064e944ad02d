"""IR-to-IR passes on straight-line statement lists: scaling folding, liveness, temporary
compaction, common factors, and the allocation of series rows by liveness."""

from __future__ import annotations

import dataclasses
import heapq

from .kernel import (_lin_flops, _operands, DEFS, Elem, Func, Lin, Mul, Operand, Rate, SeriesKernel, Stmt, Store,
    Temp, defines)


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
        if isinstance(s, DEFS) and not need.intersection(defines(s)):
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
    alive = {t for s in live(stmts) for t in defines(s)}
    new: dict[int, int] = {}
    for s in stmts:
        if isinstance(s, DEFS) and s.dst in alive:
            for t in defines(s):
                new[t] = len(new)

    def rewrite(seq):
        res = []
        for s in seq:
            if isinstance(s, DEFS):
                if s.dst not in alive:
                    continue
                if isinstance(s, Lin):
                    s = Lin(new[s.dst], s.const, tuple((c, _rename(op, new)) for c, op in s.terms))
                elif isinstance(s, Func):
                    s = Func(s.kind, new[s.dst], tuple(_rename(op, new) for op in s.args),
                             None if s.aux is None else new[s.aux], s.c)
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
        if s in roots or need.intersection(defines(s)):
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
        if isinstance(s, Func):  # a recurrence reads its operands' history and its own
            hist.update(o.id for o in s.args if isinstance(o, Temp))
            hist.update(defines(s))
    slots = [0] * kernel.ntemps  # (an id never defined keeps row 0: it is never read)
    free: list[int] = []
    active: list[tuple[int, int]] = []
    rows = 0
    for pos, s in enumerate(seq):
        if not isinstance(s, DEFS):
            continue
        while active and active[0][0] < pos:
            heapq.heappush(free, heapq.heappop(active)[1])
        for t in defines(s):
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
