"""Python printer: IR kernels -> numpy-only function bodies.

Straight-line kernels work on Python floats (a `tolist()` of the input), which is several
times faster than indexing numpy scalars; the series kernel keeps the coefficients in
numpy arrays and forms each Cauchy product with one `np.dot` on slices, exactly as the
interpreter does.
"""

from __future__ import annotations

from .. import ir
from ..errors import EmitError
from . import Target, float_literal, header_lines, lin_expr, live_body, series_parts, used_args


class PyPrinter:
    def __init__(self, program: ir.Program):
        self.program = program

    @staticmethod
    def lit(value: float) -> str:
        return float_literal(value)

    def floats(self, values) -> str:
        """A tuple literal of floats (a 1-tuple keeps its comma)."""
        items = [self.lit(v) for v in values]
        return "(" + ", ".join(items) + ("," if len(items) == 1 else "") + ")"

    @staticmethod
    def strings(values) -> str:
        items = [repr(str(v)) for v in values]
        return "(" + ", ".join(items) + ("," if len(items) == 1 else "") + ")"

    # straight-line kernels ----------------------------------------------------------------
    def _op(self, op: ir.Operand) -> str:
        if isinstance(op, ir.Const):
            text = self.lit(op.value)
            return f"({text})" if text.startswith("-") else text
        if isinstance(op, ir.Temp):
            return f"t{op.id}"
        return f"_{op.arg}[{op.index}]"

    def kernel_body(self, k: ir.Kernel, indent: str = "    ") -> str:
        stmts = live_body(k.body, (ir.Store,))
        used = used_args(stmts)
        lines = [f"_{t.name} = {t.name}.tolist()" for t in k.inputs if t.name in used]
        for t in k.outputs:
            lines.append(f"_{t.name} = [0.0] * {t.size}")
        for s in stmts:
            if isinstance(s, ir.Lin):
                lines.append(f"t{s.dst} = {lin_expr(s, self._op, self.lit)}")
            elif isinstance(s, ir.Mul):
                lines.append(f"t{s.dst} = {self._op(s.a)} * {self._op(s.b)}")
            elif isinstance(s, ir.Store):
                lines.append(f"_{s.arg}[{s.index}] = {self._op(s.src)}")
            else:
                raise EmitError(f"kernel {k.name}: {type(s).__name__} in a straight-line kernel")
        return "\n".join(indent + line for line in lines)

    # series kernel ----------------------------------------------------------------------
    def _sop(self, op: ir.Operand, idx: str) -> str:
        if isinstance(op, ir.Temp):
            return f"s[{op.id}, {idx}]"
        if isinstance(op, ir.Elem) and op.arg in ("x", "lam"):
            return f"{'a' if op.arg == 'x' else 'b'}[{idx}, {op.index}]"
        raise EmitError(f"series kernel: operand {op} (constants belong in Lin.const, "
                        "inputs are the series x and lam)")

    def _ser(self, op: ir.Operand, sl: str) -> str:
        if isinstance(op, ir.Temp):
            return f"s[{op.id}, {sl}]"
        return self._sop(op, sl)

    def series_stmts(self, part: str, indent: str) -> str:
        """`part` is "first" or "rest" (see emit.series_parts)."""
        stmts = series_parts(self.program.series)[part == "rest"]
        lines = []
        for s in stmts:
            if isinstance(s, ir.Lin):
                const = None
                if s.const != 0.0:
                    const = f"({self.lit(s.const)} if k == 0 else 0.0)"
                lines.append(f"s[{s.dst}, k] = {lin_expr(s, lambda o: self._sop(o, 'k'), self.lit, const)}")
            elif isinstance(s, ir.Mul):
                lines.append(f"s[{s.dst}, k] = np.dot({self._ser(s.a, ':k + 1')}, {self._ser(s.b, 'k::-1')})")
            elif isinstance(s, ir.Rate):
                arr = "a" if s.arg == "x" else "b"
                lines.append(f"{arr}[k + 1, {s.index}] = {self._sop(s.src, 'k')} / (k + 1)")
            elif isinstance(s, ir.Store):
                lines.append(f"c[k, {s.index}] = {self._sop(s.src, 'k')}")
        if not lines:
            lines.append("pass")
        return "\n".join(indent + line for line in lines)


def context(program: ir.Program) -> dict:
    pr = PyPrinter(program)
    return dict(program=program, pr=pr, header=header_lines(program),
                kernels=[program.kernel(n) for n in ("F", "G", "M", "control", "descent")],
                ntemps=max(1, program.series.ntemps),
                x_bar=tuple(program.x_bar) if program.x_bar else (0.0,) * program.nx)


TARGET = Target("python", context, (("python/module.py.j2", "python/{name}.py"),))
