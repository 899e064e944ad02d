"""Python printer: IR kernels -> numpy-only function bodies.

Straight-line kernels work on Python floats (a `tolist()` of the input), which is several
times faster than indexing numpy scalars; the series kernel keeps the coefficients in
numpy arrays and forms each Cauchy product with one `np.dot` on slices, exactly as the
interpreter does.
"""

from __future__ import annotations

import inspect

from .. import interp, ir
from ..errors import EmitError
from . import (SeriesStatements, Target, called_series, float_literal, funcs_used, header_lines, lin_expr, live_body,
               series_parts, used_args)
from ..selftest import theta0
from .proc import ProcPrinter, walk


class PyPrinter(SeriesStatements):
    line_formats = {"Lin": "t{dst} = {expr}", "Mul": "t{dst} = {a} * {b}", "Div": "t{dst} = _div({a}, {b})",
                    "Store": "_{arg}[{index}] = {src}", "Func": "t{dst} = {call}"}

    def __init__(self, program: ir.Program):
        self.program = program

    @staticmethod
    def lit(value: float) -> str:
        return float_literal(value)

    def floats(self, values) -> str:
        """A tuple literal of floats (a 1-tuple keeps its comma)."""
        items = [self.lit(v) for v in values]
        return "(" + ", ".join(items) + ("," if len(items) == 1 else "") + ")"

    def bounds(self, values) -> str:
        """A tuple of bounds, +-inf as float("inf")."""
        items = [self.lit(v) if abs(v) != float("inf") else ('-float("inf")' if v < 0 else 'float("inf")')
                 for v in values]
        return "(" + ", ".join(items) + ("," if len(items) == 1 else "") + ")"

    def value(self, v) -> str:
        """A setting as a Python literal."""
        if isinstance(v, str):
            return repr(v).replace("'", '"')
        if isinstance(v, int) and not isinstance(v, bool):
            return str(v)
        return self.lit(v)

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
        lines += self.straight_lines(k, stmts)
        return "\n".join(indent + line for line in lines)

    # series kernels ---------------------------------------------------------------------
    def _sop(self, k: ir.SeriesKernel, op: ir.Operand, idx: str) -> str:
        if isinstance(op, ir.Temp):
            return f"s[{k.row(op.id)}, {idx}]"
        arrays = k.operands()
        if isinstance(op, ir.Elem) and op.arg in arrays:
            return f"{arrays[op.arg][0]}[{idx}, {self._dir(k, op.arg)}{op.index}]"
        if isinstance(op, ir.Elem) and op.arg in {t.name for t in k.scalars()}:
            return f"({op.arg}[{op.index}] if {idx} == 0 else 0.0)"
        raise EmitError(f"series kernel: operand {op} (constants belong in Lin.const, "
                        "operands are the declared series)")

    # the forms of emit.SeriesStatements
    empty = ["pass"]

    def s_lin(self, k, s):
        const = None
        if s.const != 0.0:
            const = f"({self.lit(s.const)} if k == 0 else 0.0)"
        return [f"s[{k.row(s.dst)}, k] = {lin_expr(s, lambda o: self._sop(k, o, 'k'), self.lit, const)}"]

    def s_scale(self, k, s, c, other):
        return [f"s[{k.row(s.dst)}, k] = {c.arg}[{c.index}] * {self._sop(k, other, 'k')}"]

    def s_square(self, k, s):
        """As interp: the pairs by one np.dot, doubled, plus the middle term."""
        a = lambda sl: self._sop(k, s.a, sl)  # noqa: E731
        return ["h = (k + 1) // 2",
                f"acc = 2.0 * float(np.dot({a(':h')}, {a('k:k - h:-1')})) if h else 0.0",
                f"s[{k.row(s.dst)}, k] = acc + {a('k // 2')} * {a('k // 2')} if k % 2 == 0 else acc"]

    def s_mul(self, k, s):
        return [f"s[{k.row(s.dst)}, k] = np.dot({self._sop(k, s.a, ':k + 1')}, {self._sop(k, s.b, 'k::-1')})"]

    def func_call(self, s: ir.Func) -> str:
        """A function of a straight-line kernel (expansion: exact): recurrences.scalar_func."""
        return f"_scalar_func({s.kind!r}, {self.lit(s.c)}, {', '.join(self._op(a) for a in s.args)})"

    def _view(self, k, op) -> str:
        """A series operand's coefficients as a 1-D view (the helpers index it by order)."""
        if isinstance(op, ir.Temp):
            return f"s[{k.row(op.id)}]"
        arr = k.operands()[op.arg][0]
        return f"{arr}[:, {self._dir(k, op.arg)}{op.index}]"

    def s_func(self, k, s, idx):
        """recurrences.series_func (interp's arithmetic) on the histories."""
        aux = f"s[{k.row(s.aux)}]" if s.aux is not None else "None"
        call = (f"_sf({s.kind!r}, {self.lit(s.c)}, {idx}, s[{k.row(s.dst)}], {aux}, "
                f"[{', '.join(self._view(k, a) for a in s.args)}])")
        if s.aux is None:
            return [f"s[{k.row(s.dst)}, {idx}] = {call}[0]"]
        return [f"s[{k.row(s.dst)}, {idx}], s[{k.row(s.aux)}, {idx}] = {call}"]

    def s_rate(self, k, s, v):
        arr = k.operands()[v.name][0]
        return [f"{arr}[k + 1, {self._dir(k, v.name)}{s.index}] = {self._sop(k, s.src, 'k')} / (k + 1)"]

    def s_store(self, k, s, width):
        return [f"{s.arg}[k, {self._dir(k, s.arg)}{s.index}] = {self._sop(k, s.src, 'k')}"]

    def series_function(self, k: ir.SeriesKernel) -> str:
        """The body runs once per order k on the k-th coefficients (Cauchy products by
        np.dot on slices, as interp); at k = M only `final` runs."""
        first, rest = series_parts(k)
        ins = ", ".join(t.name for t in k.inputs)
        lines = [f"def _{k.name}({ins}):", f'    """{k.doc}"""']
        lines += [f"    {t.name} = np.zeros({t.shape!r})" for t in k.outputs]
        lines.append(f"    s = np.zeros(({max(1, k.rows)}, {k.order + 1}))")
        lines += [f"    {v.coef}[0] = {v.init}" for v in k.series if not k.local(v.name)]
        lines += [f"    {g.init} = np.reshape({g.init}, ({k.order + 1}, {g.size}))" for g in k.given]
        lines += [f"    for k in range({k.order + 1}):", self.series_stmts(k, first, "        "),
                  f"        if k == {k.order}:", "            break", self.series_stmts(k, rest, "        ")]
        if k.dirs:  # the direction phase, written once, in a loop over the directions jd
            first, rest = series_parts(k, True)
            # ``at``: each direction's series in its own (M+1, w) array, returned at t = at
            own = [(v, k.local(v.name), v.size // k.dirs) for v in k.series if k.local(v.name)]
            lines += [f"    for jd in range({k.dirs}):",
                      *(f"        {a} = np.zeros(({k.order + 1}, {w}))" for _, a, w in own),
                      *(f"        {a}[0] = {v.init}[jd * {w}:(jd + 1) * {w}]" for v, a, w in own),
                      f"        for k in range({k.order + 1}):",
                      self.series_stmts(k, first, "            "), f"            if k == {k.order}:",
                      "                break", self.series_stmts(k, rest, "            "),
                      *(f"        {v.coef}[jd * {w}:(jd + 1) * {w}] = _horner({a}, {k.at!r})" for v, a, w in own)]
        lines.append(f"    return {', '.join(t.name for t in k.outputs)}")
        return "\n".join(lines)

    def codes(self, proc: str) -> str:
        return repr(dict(self.program.procedure(proc).codes))

    def procedures(self) -> list["PyProc"]:
        return [PyProc(self, proc) for proc in self.program.procedures]


class PyProc(ProcPrinter):
    """One `ir.Procedure` as a Python function `_name([c,] args...)` returning
    (status, *outputs). Vectors are numpy arrays, rebound (never changed in place), so an
    early return leaves the state as it was. Inputs are checked by `_vector`/`_scalar`
    (ValueError with the argument's name)."""

    def __init__(self, pr: PyPrinter, proc: ir.Procedure):
        super().__init__(pr.program, proc)
        self.pr = pr
        self.outs = [a.var.name for a in proc.args if a.intent != "in"]

    def dim(self, d) -> str:
        return str(d) if isinstance(d, int) else {"NX": "NX", "NU": "NU", "M1": "_M1", "NP": "NP",
                                                  "NTH": "_NTHETA"}[d]

    def shape(self, name: str) -> str:
        dims = [self.dim(d) for d in self.var(name).shape]
        return dims[0] if len(dims) == 1 else "(" + ", ".join(dims) + ")"

    def ref(self, name: str) -> str:
        return name

    def scalar(self, op, dtype: str = "real") -> str:
        if isinstance(op, ir.Const):
            return str(int(op.value)) if dtype != "real" else self.pr.lit(op.value)
        if isinstance(op, ir.Setting):
            return op.name.upper()
        if self.is_state(op) and self.var(op).dtype == "real":
            return f"float({op})"
        return op

    def signature(self) -> str:
        args = (["c"] if self.proc.state != "none" else []) + [a.var.name for a in self.proc.args
                                                                if a.intent != "out"]
        return f"def _{self.proc.name}({', '.join(args)}):"

    def prologue(self) -> list[str]:
        out = []
        for a in self.proc.args:
            v = a.var
            if a.intent == "out":
                out.append(f"{v.name} = None")
                continue
            if self.proc.internal:  # a subroutine: its caller's values, checked there
                continue
            if v.shape:
                check = f'{v.name} = _vector({v.name}, {self.shape(v.name)}, "{v.name}")'
            elif v.dtype == "real":
                check = f'{v.name} = _scalar({v.name}, "{v.name}")'
            else:
                check = f"{v.name} = int({v.name})"
            out += [f"if {v.name} is not None:", "    " + check] if a.optional else [check]
        return out

    def function(self) -> str:
        lines = ["    " + line for line in self.prologue()] + self.lines(self.proc.body)
        return "\n".join([self.signature(), f'    """{self.proc.doc}"""', *lines])

    # conditions -------------------------------------------------------------------------
    def cond(self, c) -> str:
        if isinstance(c, ir.Finite):
            parts = [f"np.all(np.isfinite({n}))" for n in c.names]
            return " and ".join(parts) if len(parts) == 1 else "(" + " and ".join(parts) + ")"
        if isinstance(c, ir.Less):
            t = "real" if self.dtype(c.a) == self.dtype(c.b) == "real" else "int"
            return f"{self.scalar(c.a, t)} < {self.scalar(c.b, t)}"
        if isinstance(c, ir.Flag):
            return c.name
        if isinstance(c, ir.Present):
            return "True" if self.args[c.name].intent == "out" else f"{c.name} is not None"
        if isinstance(c, ir.Not):
            inner = self.cond(c.a)
            return f"not {inner}" if isinstance(c.a, (ir.Flag, ir.Finite)) else f"not ({inner})"
        if isinstance(c, ir.Or):
            return f"{self.cond(c.a)} or {self.cond(c.b)}"
        raise EmitError(f"unknown condition {c!r}")

    # statements -------------------------------------------------------------------------
    def op_Call(self, op, depth):
        k = self.program.kernel(op.kernel)
        ins = ", ".join(op.args[: len(k.inputs)])
        outs = op.args[len(k.inputs):]
        if isinstance(k, ir.SeriesKernel):
            return [f"{', '.join(outs)} = _{k.name}({ins})"]
        if len(outs) == 1:
            shape = "" if len(k.outputs[0].shape) == 1 else f".reshape({k.outputs[0].shape!r})"
            return [f"{outs[0]} = np.array(_{k.name}({ins})){shape}"]
        lines = [f"{', '.join(outs)} = _{k.name}({ins})"]
        for name, t in zip(outs, k.outputs):
            shape = "" if len(t.shape) == 1 else f".reshape({t.shape!r})"
            lines.append(f"{name} = np.array({name}){shape}")
        return lines

    def op_Axpy(self, op, depth):
        return [f"{op.dst} = {op.a} + {self.scalar(op.alpha)} * {op.b}"]

    def op_Copy(self, op, depth):
        """Arrays are only ever rebound, never changed in place (every statement makes a new
        one, inputs are fresh copies by _vector), so a copy is only needed for what is handed
        to the caller."""
        if op.dst in self.outs:
            return [f"{op.dst} = np.array({op.src}, dtype=np.float64)"]
        return [f"{op.dst} = {op.src}"]

    def op_Fill(self, op, depth):
        if op.values:
            return [f"{op.dst} = np.array({self.pr.floats(op.values)})"]
        return [f"{op.dst} = np.full({self.shape(op.dst)}, {self.pr.lit(op.value)})"]

    def op_SPD(self, op, depth):
        return [f"{op.status} = _spd({op.A})"]

    def op_Horner(self, op, depth):
        coef = op.coef + (" / _K1" if op.mean else "")
        return [f"{op.dst} = _horner({coef}, {self.scalar(op.t)})"]

    def op_Row(self, op, depth):
        n = self.dims(op)["n"]
        i = f"int({self.scalar(op.index, 'long')})"
        src = f"np.ravel({op.src})"
        row = f"{src}[{i} * {n}:({i} + 1) * {n}]"
        if op.mean:
            return [f"{op.dst} = 0.5 * ({row} + {src}[({i} + 1) * {n}:({i} + 2) * {n}])"]
        return [f"{op.dst} = np.array({row}, dtype=np.float64)"]

    def op_Dot(self, op, depth):
        if op.add:
            return [f"{op.dst} = {op.dst} + float(np.dot({op.a}, {op.b}))"]
        return [f"{op.dst} = float(np.dot({op.a}, {op.b}))"]

    def op_Assign(self, op, depth):
        t = self.var(op.dst).dtype
        v = self.scalar(op.value, t)
        if op.factor is not None:
            v += f" * {self.scalar(op.factor, t)}"
        if op.plus is not None:
            v += f" + {self.scalar(op.plus, t)}"
        return [f"{op.dst} = {v}"]

    def op_Choose(self, op, depth):
        return [f"{op.dst} = {op.a} if {self.cond(op.cond)} else {op.b}"]

    def op_Clamp(self, op, depth):
        return [f"{op.dst} = np.minimum(np.maximum({op.dst}, {op.lo}), {op.hi})"]

    def op_ProjectBox(self, op, depth):
        return [f"{op.dst} = _project_box({op.weight}, {op.src}, {op.lo}, {op.hi})"]

    def op_BoxCheck(self, op, depth):
        return [f"{op.status} = 0 if bool(np.all({op.lo} < {op.hi})) else 1"]

    def op_Freeze(self, op, depth):
        return [f"{op.dst} = np.where((({op.value} >= {op.hi}) & ({op.change} > 0.0)) | "
                f"(({op.value} <= {op.lo}) & ({op.change} < 0.0)), 0.0, {op.dst})"]

    def op_Solve(self, op, depth):
        return [f"{op.x}, {op.status} = _solve({op.A}, {op.b})"]

    def op_MatMul(self, op, depth):
        d = self.dims(op)
        rows, inner, cols = d["rows"], d["inner"], d["cols"]
        a = f"{op.a}.reshape({inner}, {rows}).T" if op.trans_a else f"{op.a}.reshape({rows}, {inner})"
        b = f"{op.b}.reshape({cols}, {inner}).T" if op.trans_b else f"{op.b}.reshape({inner}, {cols})"
        prod = f"({a} @ {b}).reshape(-1)"
        if op.sign != 1.0:
            prod = f"{self.pr.lit(op.sign)} * {prod}"
        return [f"{op.dst} = {prod}" if op.add is None else f"{op.dst} = {op.add} + {prod}"]

    def op_Damp(self, op, depth):
        """The trace summed in index order (as interp.damp); off the diagonal eps * 0 adds 0."""
        n = int(round(self.size(op.dst) ** 0.5))
        d = op.dst
        return [f"{d} = {d} + ({self.pr.lit(op.factor)} * sum(float({d}[i * {n + 1}]) for i in range({n}))) "
                f"* np.eye({n}).reshape(-1)"]

    def op_Transpose(self, op, depth):
        return [f"{op.dst} = {op.src}.reshape({op.rows}, -1).T.reshape(-1)"]

    def _row(self, op) -> tuple[str, int]:
        d = self.dims(op)
        return (f"({d['rows'] - 1} - {op.index})" if op.reverse else op.index), d["n"]

    def op_GetRow(self, op, depth):
        row, cols = self._row(op)
        return [f"{op.dst} = {op.src}.reshape(-1)[{row} * {cols}:({row} + 1) * {cols}]"]

    def op_PutRow(self, op, depth):
        """A new array of dst's (rows, cols) shape (arrays are only ever rebound)."""
        row, cols = self._row(op)
        d = f"{op.dst}.reshape(-1)"
        return [f"{op.dst} = np.concatenate(({d}[:{row} * {cols}], {op.src}, {d}[({row} + 1) * {cols}:]))"
                f".reshape({self.shape(op.dst)})"]

    def op_If(self, op, depth):
        text = self.cond(op.cond)
        if text == "True":
            return self.lines(op.then, 0)
        out = [f"if {text}:", *self.lines(op.then, 1)]
        if op.orelse:
            out += ["else:", *self.lines(op.orelse, 1)]
        return out

    def op_Loop(self, op, depth):
        c = op.counter
        return [f"{c} = 0", f"while {c} < {self.scalar(op.count, 'int')}:", *self.lines(op.body, 1),
                f"    {c} += 1"]

    def op_Break(self, op, depth):
        return ["break"]

    def op_Return(self, op, depth):
        return [f"return {', '.join([str(op.code)] + self.outs)}"]

    def op_Invoke(self, op, depth):
        callee = self.program.procedure(op.proc)
        ins = (["c"] if callee.state != "none" else []) + [
            self.scalar(n, a.var.dtype) if a.var.shape == () else n
            for n, a in zip(op.args, callee.args) if a.intent != "out"]
        outs = [n for n, a in zip(op.args, callee.args) if a.intent != "in"]
        head = ", ".join([op.status or "_"] + outs)
        return [f"{head} = _{op.proc}({', '.join(ins)})"]


def _helper_source(fn, name: str) -> str:
    """A helper of the generated module as the interpreter's own source (renamed): the box
    projection is written once, in interp.py, the reference the printers are tested on."""
    src = inspect.getsource(fn)
    # interp's operation counting (interp.counting, ir/cost.py) is not the module's: its
    # _tally lines go (each a whole statement on its own line)
    kept, skip = [], None
    for line in src.split("\n"):
        ind = len(line) - len(line.lstrip())
        if skip is not None and (ind > skip or not line.strip()):
            continue   # the body of an `if _TALLY is not None:` block
        skip = None
        if line.strip().startswith("_tally("):
            continue
        if line.strip().startswith("if _TALLY is not None:"):
            skip = ind
            continue
        kept.append(line)
    src = "\n".join(kept)
    return src.replace(f"def {fn.__name__}(", f"def {name}(", 1)


PROJECT_BOX = _helper_source(interp.project_box, "_project_box")


def _func_helpers(program) -> str:
    """recurrences.py's functions for a module with function statements (expansion: exact)."""
    from .. import recurrences
    src = "\n\n".join(inspect.getsource(f) for f in (recurrences.scalar_func, recurrences.series_func, recurrences._q))
    src = src.replace("def series_func(", "def _sf(").replace("scalar_func(", "_scalar_func(")
    div = "" if program.parameters else "\n\n\n" + inspect.getsource(interp._ieee_div).replace("def _ieee_div(", "def _div(", 1)
    return "import math\n\n_INF, _NAN = float(\"inf\"), float(\"nan\")\n\n\n" + src + div


def context(program: ir.Program) -> dict:
    pr = PyPrinter(program)
    ops = [op for p in program.procedures for op in walk(p.body)]
    box = any(isinstance(op, ir.ProjectBox) for op in ops)
    preview = any(p.name == "controller_step_preview" for p in program.procedures)
    return dict(program=program, pr=pr, header=header_lines(program), preview=preview,
                kernels=[k for k in program.kernels if isinstance(k, ir.Kernel)],
                series_kernels=called_series(program),
                procedures=pr.procedures(), needs_solve=box or any(isinstance(op, ir.Solve) for op in ops),
                helpers="\n\n".join(h for h in (PROJECT_BOX if box else "",
                                                  _func_helpers(program) if funcs_used([program.series, *program.kernels]) else "") if h),
                limits=program.limits,
                # a quotient in a straight-line kernel without runtime parameters (the terminal
                # constraints' penalty, docs/constraints.md) needs _div too
                div=any(isinstance(st, ir.Div) for k in program.kernels if isinstance(k, ir.Kernel) for st in k.body),
                x_bar=tuple(program.x_bar) if program.x_bar else (0.0,) * program.nx,
                pk=", parameters=None" if program.parameters else "",
                th=", _theta(parameters)" if program.parameters else "", theta0=theta0(program))


TARGET = Target("python", context, (("python/module.py.j2", "python/{name}.py"),))
