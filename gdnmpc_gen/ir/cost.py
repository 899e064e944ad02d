"""The worst-case floating-point operations of a procedure, read off the IR.

The convention (`<NAME>_STEP_FLOPS_MAX`, the manifest's `step_flops`): one per real
addition, subtraction, multiplication or division; a comparison, a copy, a unary minus, an
isfinite test and integer arithmetic (loop counters, iteration counts) count nothing. A
kernel call counts `kernel_flops` (`ir.flops`, the multiplications and additions of its
statements, plus the Horner evaluation of an ``at`` kernel's direction outputs); every
other statement counts what its C code executes (`OP_FLOPS`, one function per statement
kind: a new kind adds a row, an unknown one is an error, never a silent zero).

The bound (`bound`) is an abstract interpretation of the body: a loop multiplies its body
by its largest trip count, a branch takes the larger side (both, unless the condition is
decided by the integer values known statically), an `Invoke` adds the callee's bound for
the bounds of its integer arguments, `Break` and `Return` end their paths. Integer scalars
carry an interval (settings and constants exact, `Assign` by interval arithmetic, what a
loop body writes unknown); a loop whose trip count has no finite bound raises ValueError:
every loop of a step must have a static cap (the Newton iterations, the line search, the
switch search, the active-set method all do). `interp.counting` executes the same
convention on the interpreter, so a test can check counted <= bound step by step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from . import ops as O
from .kernel import Kernel, SeriesKernel, flops
from .procedure import Procedure, Program
from .verify import Shapes

INF = math.inf
#: the C comment and the manifest's words for the convention
CONVENTION = ("floating-point operations: each real +, -, *, / one (comparisons, copies, "
              "isfinite and integer arithmetic none); kernels as ir.flops")


def kernel_flops(k: Kernel | SeriesKernel) -> int:
    """Operations of one call of kernel k (data-independent: straight-line code, or a series
    loop over a fixed order)."""
    n = flops(k)
    if isinstance(k, SeriesKernel) and k.at is not None:   # Horner at t = at, from the top coefficient
        n += sum(2 * (k.order + 1) * k.dwidth(t.name) * k.dirs for t in k.outputs if k.local(t.name))
    return n


def solve_flops(n: int, r: int = 1, columns: int | None = None) -> int:
    """Gaussian elimination with partial pivoting of an (n, n) system with r right-hand sides
    (`ir.Solve`, the C `_solve_lines`): `columns` eliminated columns (all n: then the back
    substitution too). Per eliminated row: the factor (1), the row update 2 (n - j), the
    right-hand sides 2 r; back substitution 2 (n - 1 - j) + 1 per column and row."""
    done = n if columns is None else columns
    out = sum((n - 1 - j) * (1 + 2 * (n - j) + 2 * r) for j in range(done))
    if done == n:
        out += r * sum(2 * (n - 1 - j) + 1 for j in range(n))
    return out


def spd_flops(n: int, columns: int | None = None) -> int:
    """`ir.SPD`'s LDL^T pivots over `columns` columns (all n by default): per column j the
    pivot (3 j) and per row below it 3 j + 1."""
    return sum(3 * j + (n - 1 - j) * (3 * j + 1) for j in range(n if columns is None else columns))


def project_iteration_flops(n: int) -> int:
    """One iteration of `ir.ProjectBox`'s active-set method at most: the reduced gradient of
    the free entries and the multipliers of the fixed ones (3 n each entry), the solve, the
    step to the first bound (3 per free entry) and the update (2 per free entry)."""
    return 3 * n * n + solve_flops(n) + 5 * n


def project_box_iterations(n: int) -> int:
    """`ir.ProjectBox`'s iteration cap (its docstring)."""
    return 4 * n + 4


def _matmul(op, d) -> int:
    each = 2 * d["inner"]
    if op.add is None:
        each += op.sign != 1.0
    else:
        each += 1 if op.sign in (1.0, -1.0) else 2
    return d["rows"] * d["cols"] * each


def _assign(op, s: Shapes) -> int:
    if s.var(op.dst).dtype != "real":
        return 0
    return (op.factor is not None) + (op.plus is not None)


ZERO = lambda op, d, s: 0  # noqa: E731 - copies, fills, comparisons, control flow

#: Statement kind -> its operations (op, its dimensions by its shape rule, the Shapes).
#: Control flow (If, Loop, Invoke) and the kernel Call are handled by the analysis.
OP_FLOPS = {
    O.Axpy: lambda op, d, s: 2 * d["n"],
    O.Copy: ZERO, O.Fill: ZERO, O.Choose: ZERO, O.Clamp: ZERO, O.Freeze: ZERO, O.BoxCheck: ZERO,
    O.Transpose: ZERO, O.GetRow: ZERO, O.PutRow: ZERO, O.Break: ZERO, O.Return: ZERO,
    O.Horner: lambda op, d, s: d["rows"] * d["n"] * (3 if op.mean else 2),
    O.Row: lambda op, d, s: 2 * d["n"] if op.mean else 0,
    O.Dot: lambda op, d, s: 2 * d["n"],
    O.Assign: lambda op, d, s: _assign(op, s),
    O.SPD: lambda op, d, s: spd_flops(d["n"]),
    O.Solve: lambda op, d, s: solve_flops(d["n"], d["r"]),
    O.ProjectBox: lambda op, d, s: project_box_iterations(d["n"]) * project_iteration_flops(d["n"]),
    O.MatMul: lambda op, d, s: _matmul(op, d),
    O.Damp: lambda op, d, s: 2 * d["n"] + 1,
}


def op_flops(program: Program, op, shapes: Shapes) -> int:
    """Operations of one straight statement (its worst case for SPD, Solve, ProjectBox)."""
    if isinstance(op, O.Call):
        return kernel_flops(program.kernel(op.kernel))
    rule = OP_FLOPS.get(type(op))
    if rule is None:
        raise ValueError(f"ir.cost: no flop rule for statement {type(op).__name__} (add one to OP_FLOPS)")
    return rule(op, op.shape(shapes), shapes)


# ---------------------------------------------------------------------------------------
# The bound


@dataclass(frozen=True)
class StepFlops:
    """controller_step's bound: ``warm`` a step after the first (c.started set), ``cold``
    the first (newton's FIRST_ITERATIONS), ``max`` any call (what the header states)."""
    warm: int
    cold: int
    max: int


Interval = tuple  # (lo, hi), floats, +-inf unbounded
UNKNOWN = (-INF, INF)


def _mul(a: Interval, b: Interval) -> Interval:
    ps = [x * y if not (x == 0 or y == 0) else 0.0 for x in a for y in b]
    return (min(ps), max(ps))


class _Bound:
    def __init__(self, program: Program):
        self.program = program
        self.shapes: dict[str, Shapes] = {}
        self.memo: dict = {}

    def shape_of(self, proc: Procedure) -> Shapes:
        s = self.shapes.get(proc.name)
        if s is None:
            s = self.shapes[proc.name] = Shapes(self.program, proc)
            for op in O.walk(proc.body):
                if isinstance(op, O.Choose):
                    s.aliases[op.dst] = s.var(op.a)
        return s

    # integer values -----------------------------------------------------------------------
    def value(self, x, env: dict) -> Interval:
        if isinstance(x, O.Const):
            return (x.value, x.value)
        if isinstance(x, O.Setting):
            v = self.program.setting(x.name)
            return (float(v), float(v)) if isinstance(v, (int, float)) else UNKNOWN
        return env.get(x, UNKNOWN)

    def decide(self, c, env: dict):
        """True, False, or None (either way) for a condition on what is known."""
        if isinstance(c, O.Flag):
            lo, hi = env.get(c.name, UNKNOWN)
            return False if lo == hi == 0 else True if lo > 0 or hi < 0 else None
        if isinstance(c, O.Less):
            a, b = self.value(c.a, env), self.value(c.b, env)
            return True if a[1] < b[0] else False if a[0] >= b[1] else None
        if isinstance(c, O.Not):
            v = self.decide(c.a, env)
            return None if v is None else not v
        if isinstance(c, O.Or):
            a, b = self.decide(c.a, env), self.decide(c.b, env)
            return True if True in (a, b) else False if a is b is False else None
        return None   # Finite, Present: data

    def tracked(self, name: str, s: Shapes) -> bool:
        try:
            v = s.var(name)
        except ValueError:
            return False
        return v.shape == () and v.dtype != "real"

    # the walk -------------------------------------------------------------------------------
    def procedure(self, proc: Procedure, env: dict) -> dict:
        """{kind: largest cost} over the paths of `proc` ("ret": every path ends in a Return)."""
        key = (proc.name, tuple(sorted(env.items())))
        if key not in self.memo:
            out = self.block(proc, proc.body, dict(env))
            if "fall" in out:
                raise ValueError(f"ir.cost: {proc.name}: a path without a Return")
            self.memo[key] = out["ret"]
        return self.memo[key]

    def block(self, proc: Procedure, ops, env: dict) -> dict:
        """Paths through `ops`: {"fall": cost, "break": cost, "ret": cost} (absent: none);
        `env` (integer intervals) is updated along the falling paths."""
        acc: dict = {"fall": 0}
        for op in ops:
            if "fall" not in acc:
                break
            base = acc.pop("fall")
            for kind, c in self.op(proc, op, env).items():
                acc[kind] = max(acc.get(kind, -1), base + c)
        return acc

    def op(self, proc: Procedure, op, env: dict) -> dict:
        s = self.shape_of(proc)
        if isinstance(op, O.Break):
            return {"break": 0}
        if isinstance(op, O.Return):
            return {"ret": 0}
        if isinstance(op, O.If):
            return self.branch(proc, op, env)
        if isinstance(op, O.Loop):
            return self.loop(proc, op, env, s)
        if isinstance(op, O.Invoke):
            callee = self.program.procedure(op.proc)
            cs = self.shape_of(callee)
            inner = {a.var.name: env.get(n, UNKNOWN) for a, n in zip(callee.args, op.args)
                     if a.intent == "in" and self.tracked(a.var.name, cs) and isinstance(n, str)}
            inner.update({k: v for k, v in env.items() if k.startswith("c.")} if callee.state != "none" else {})
            cost = self.procedure(callee, inner)
            for a, n in zip(callee.args, op.args):   # what it writes back is unknown
                if a.intent != "in" and self.tracked(n, s):
                    env[n] = UNKNOWN
            if op.status is not None:
                env[op.status] = UNKNOWN
            if callee.state == "write":
                for k in [k for k in env if k.startswith("c.")]:
                    env[k] = UNKNOWN
            return {"fall": cost}
        if isinstance(op, O.Assign) and self.tracked(op.dst, s):
            v = self.value(op.value, env)
            if op.factor is not None:
                v = _mul(v, self.value(op.factor, env))
            if op.plus is not None:
                p = self.value(op.plus, env)
                v = (v[0] + p[0], v[1] + p[1])
            env[op.dst] = v
        else:
            for f in O.WRITE_FIELDS.get(type(op), ()):
                name = getattr(op, f)
                if isinstance(name, str) and self.tracked(name, s):
                    env[name] = UNKNOWN
        return {"fall": op_flops(self.program, op, s)}

    def branch(self, proc, op: O.If, env: dict) -> dict:
        taken = self.decide(op.cond, env)
        sides = [op.then] if taken is True else [op.orelse] if taken is False else [op.then, op.orelse]
        out: dict = {}
        envs = []
        for side in sides:
            e = dict(env)
            r = self.block(proc, side, e)
            for kind, c in r.items():
                out[kind] = max(out.get(kind, -1), c)
            if "fall" in r:
                envs.append(e)
        if envs:   # the join of the falling sides
            env.clear()
            for k in set().union(*envs):
                vs = [e.get(k, UNKNOWN) for e in envs]
                env[k] = (min(v[0] for v in vs), max(v[1] for v in vs))
        return out

    def loop(self, proc, op: O.Loop, env: dict, s: Shapes) -> dict:
        n = self.value(op.count, env)[1]
        if not math.isfinite(n):
            raise ValueError(f"ir.cost: {proc.name}: loop over {op.counter} (count {op.count!r}) "
                             "has no static bound")
        n = max(0, math.ceil(n))
        written = {getattr(x, f) for x in O.walk(op.body) for f in O.WRITE_FIELDS.get(type(x), ())}
        written |= {a for x in O.walk(op.body) if isinstance(x, O.Invoke) for a in x.args}
        if any(isinstance(x, O.Invoke) and self.program.procedure(x.proc).state == "write"
               for x in O.walk(op.body)):
            written |= {k for k in env if k.startswith("c.")}
        if isinstance(op.count, str) and op.count in written:   # C re-reads the count each trip
            raise ValueError(f"ir.cost: {proc.name}: loop over {op.counter} writes its count {op.count}")
        for name in written:
            if isinstance(name, str) and (name in env or self.tracked(name, s)):
                env[name] = UNKNOWN
        inner = dict(env)
        inner[op.counter] = (0.0, float(max(n - 1, 0)))
        body = self.block(proc, op.body, inner)
        f = body.get("fall")
        out: dict = {}
        if n == 0:
            out["fall"] = 0
        elif f is None:   # the body always leaves: one trip
            if "break" in body:
                out["fall"] = body["break"]
        else:
            out["fall"] = max(n * f, (n - 1) * f + body.get("break", -INF))
        if n and "ret" in body:
            out["ret"] = (n - 1) * (f or 0) + body["ret"]
        env[op.counter] = (0.0, float(n))
        return {k: int(v) for k, v in out.items()}


def bound(program: Program, proc: str | Procedure, state: dict | None = None, **args) -> int:
    """The largest operation count of any call of `proc`: `state` and `args` give known
    intervals (lo, hi) of integer fields (``c.started``) and arguments."""
    proc = program.procedure(proc) if isinstance(proc, str) else proc
    env = {("c." + k): tuple(map(float, v)) for k, v in (state or {}).items()}
    env.update({k: tuple(map(float, v)) for k, v in args.items()})
    return int(_Bound(program).procedure(proc, env))


#: the procedures that make a controller step (the preview form takes x_ref at the nodes)
STEPS = ("controller_step", "controller_step_preview")


def step_flops(program: Program) -> StepFlops:
    """The bound of a controller step (controller_step, and controller_step_preview where
    the program has it: the larger), warm (``c.started`` 1), cold (0) and any call. Only
    newton has ``started``: the other algorithms' steps are alike."""
    names = [p.name for p in program.procedures if p.name in STEPS]
    has = any(f.var.name == "started" for f in program.state)

    def most(**state) -> int:
        return max(bound(program, n, state) for n in names)
    anyc = most()
    if not has:
        return StepFlops(anyc, anyc, anyc)
    return StepFlops(most(started=(1, 1)), most(started=(0, 0)), anyc)
