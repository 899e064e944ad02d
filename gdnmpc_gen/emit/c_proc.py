"""C99 printer of a procedure (`CProc`): an int function, the argument checks, then its
statements as loops over `i` or calls of the file's helpers (solve, Horner, axpy, ...);
nothing is allocated and nothing needs libm."""

from __future__ import annotations

from .. import ir
from ..errors import EmitError
from .proc import ProcPrinter, walk


def c_dim(P: str, d) -> str:
    """A symbolic dimension of the IR as the header's macro."""
    if isinstance(d, int):
        return str(d)
    return {"NX": f"{P}_NX", "NU": f"{P}_NU", "M1": f"({P}_SERIES_ORDER + 1)", "NP": f"{P}_NP",
            "NTH": f"{P}_NTHETA"}[d]


# ---------------------------------------------------------------------------------------
# Procedures (the controller algorithms) -> C functions


class CProc(ProcPrinter):
    """One `ir.Procedure` as a C function returning int. Vector statements become loops
    over `i` (no allocation, no libm: isfinite is a macro)."""

    def __init__(self, pr: "CPrinter", proc: ir.Procedure):  # noqa: F821 - emit.c.CPrinter
        super().__init__(pr.program, proc)
        self.pr, self.P, self.real = pr, pr.P, pr.real

    # names, sizes, literals -------------------------------------------------------------
    def dim(self, d) -> str:
        if isinstance(d, int):
            return str(d)
        return c_dim(self.P, d)

    def n(self, name: str) -> str:
        return " * ".join(self.dim(d) for d in self.var(name).shape)

    def ref(self, name: str) -> str:
        if self.is_state(name):
            return f"c->{name[2:]}"
        if self.is_out_scalar(name):
            return f"*{name}"
        return name

    def ctype(self, dtype: str) -> str:
        return {"real": self.real, "int": "int", "long": "long"}[dtype]

    def scalar(self, op, dtype: str = "real") -> str:
        if isinstance(op, ir.Const):
            if dtype != "real":
                return str(int(op.value))
            text = self.pr.lit(op.value)
            return f"({text})" if text.startswith("-") else text
        if isinstance(op, ir.Setting):
            return f"{self.P}_{op.name.upper()}"
        return self.ref(op)

    # signature and prologue -------------------------------------------------------------
    def signature(self) -> str:
        return signature(self.pr, self.proc.name, self.proc.state, self.proc.args, self.proc.internal)

    def prologue(self) -> list[str]:
        """-1 on a NULL pointer or a non-finite input, before anything is written (a
        subroutine's caller has checked)."""
        p, checks = self.pr.p, []
        if self.proc.internal:
            return []
        if self.proc.state != "none":
            checks.append("!c")
        for a in self.proc.args:
            v = a.var
            pointer = v.shape != () or a.intent == "out"
            if pointer and not a.optional:
                checks.append(f"!{v.name}")
        for a in self.proc.args:
            v = a.var
            if a.intent != "in" or v.dtype != "real":
                continue
            if v.shape == ():
                checks.append(f"!isfinite({v.name})")
            elif a.optional:
                checks.append(f"({v.name} && !{p}_all_finite({v.name}, {self.n(v.name)}))")
            else:
                checks.append(f"!{p}_all_finite({v.name}, {self.n(v.name)})")
        if not checks:
            return []
        return [*_wrap("if (", checks, " || ", ") {", 8), "    return -1;", "}"]

    def function(self) -> str:
        proc, lines = self.proc, []
        for dtype in ("real", "int", "long"):   # one declaration per type
            decls = [f"{v.name}[{self.n(v.name)}]" if v.shape else v.name for v in proc.locals if v.dtype == dtype]
            if decls:
                lines += _wrap(f"{self.ctype(dtype)} ", decls, ", ", ";", 4)
        for name, v in self.aliases.items():
            lines.append(f"const {self.ctype(v.dtype)} *{name};")
        loops = [op for op in walk(proc.body) if isinstance(op, (ir.Row, ir.Clamp, ir.SPD, ir.ProjectBox,
                                                                   ir.Freeze, ir.BoxCheck, ir.MatMul, ir.Transpose,
                                                                   ir.GetRow, ir.PutRow, ir.Damp))]
        idx = ["i"] if loops else []
        if any(isinstance(op, (ir.SPD, ir.ProjectBox, ir.MatMul, ir.Transpose)) for op in loops):
            idx += ["j", "l"]
        if any(isinstance(op, ir.ProjectBox) for op in loops):
            idx += ["piv"]
        if idx:
            lines.append(f"int {', '.join(idx)};")
        unused = [a.var.name for a in proc.args if a.var.name not in self.used
                  and not (a.intent == "in" and a.var.dtype == "real") and a.optional]
        lines += [f"(void){n};" for n in unused]
        lines += self.prologue()
        body = ["    " + line for line in lines] + self.lines(proc.body)
        return "\n".join([self.signature(), "{", *body, "}"])

    # conditions -------------------------------------------------------------------------
    def cond(self, c) -> str:
        p = self.pr.p
        if isinstance(c, ir.Finite):
            parts = [f"isfinite({self.ref(n)})" if self.var(n).shape == ()
                     else f"{p}_all_finite({self.ref(n)}, {self.n(n)})" for n in c.names]
            return " && ".join(parts) if len(parts) == 1 else "(" + " && ".join(parts) + ")"
        if isinstance(c, ir.Less):
            t = "real" if self.dtype(c.a) == self.dtype(c.b) == "real" else "int"
            return f"{self.scalar(c.a, t)} < {self.scalar(c.b, t)}"
        if isinstance(c, ir.Flag):
            return self.ref(c.name)
        if isinstance(c, ir.Present):
            return c.name
        if isinstance(c, ir.Not):
            if isinstance(c.a, ir.Finite) and len(c.a.names) > 1:
                return " || ".join("!" + self.cond(ir.Finite((n,))) for n in c.a.names)
            inner = self.cond(c.a)
            return f"!{inner}" if isinstance(c.a, (ir.Flag, ir.Present, ir.Finite)) else f"!({inner})"
        if isinstance(c, ir.Or):
            return f"{self.cond(c.a)} || {self.cond(c.b)}"
        raise EmitError(f"unknown condition {c!r}")

    # statements -------------------------------------------------------------------------
    def _for(self, n: str, body: list[str]) -> list[str]:
        return [f"for (i = 0; i < {n}; ++i) {{", *("    " + b for b in body), "}"]

    def op_Call(self, op, depth):
        return [f"{self.pr.fname(op.kernel)}({', '.join(self.ref(a) for a in op.args)});"]

    def op_Axpy(self, op, depth):
        d, a, b = self.ref(op.dst), self.ref(op.a), self.ref(op.b)
        return [f"{self.pr.p}_axpy({d}, {a}, {self.scalar(op.alpha)}, {b}, {self.n(op.dst)});"]

    def op_Copy(self, op, depth):
        return [f"{self.pr.p}_copy({self.ref(op.dst)}, {self.ref(op.src)}, {self.n(op.dst)});"]

    def op_Fill(self, op, depth):
        if op.values:
            return [f"{self.ref(op.dst)}[{i}] = {self.pr.lit(v)};" for i, v in enumerate(op.values)]
        return [f"{self.pr.p}_fill({self.ref(op.dst)}, {self.pr.lit(op.value)}, {self.n(op.dst)});"]

    def op_SPD(self, op, depth):
        """LDL^T pivots, as interp._spd (no square root, so no libm)."""
        n = int(round(self.size(op.A) ** 0.5))
        A, st, R, zero = self.ref(op.A), self.ref(op.status), self.real, f"{self.P}_R(0.0)"
        return [
            "{",
            f"    {R} L[{n} * {n}], dd[{n}], acc;",
            f"    {st} = 0;",
            f"    for (j = 0; j < {n} && {st} == 0; ++j) {{",
            "        for (i = 0; i < j; ++i) {",
            f"            if ({A}[i * {n} + j] < {A}[j * {n} + i] || {A}[i * {n} + j] > {A}[j * {n} + i]) {{",
            f"                {st} = 1;", "            }", "        }",
            f"        acc = {A}[j * {n} + j];",
            "        for (l = 0; l < j; ++l) {",
            f"            acc -= L[j * {n} + l] * L[j * {n} + l] * dd[l];", "        }",
            f"        if (!(acc > {zero})) {{", f"            {st} = 1;", "            break;", "        }",
            "        dd[j] = acc;",
            f"        for (i = j + 1; i < {n}; ++i) {{",
            f"            acc = {A}[i * {n} + j];",
            "            for (l = 0; l < j; ++l) {",
            f"                acc -= L[i * {n} + l] * L[j * {n} + l] * dd[l];", "            }",
            f"            L[i * {n} + j] = acc / dd[j];", "        }",
            "    }",
            "}",
        ]

    def op_Horner(self, op, depth):
        n, coef = self.n(op.dst), self.ref(op.coef)
        rows = self.program.dim(self.var(op.coef).shape[0])
        m1 = f"{self.P}_SERIES_ORDER + 1" if rows == self.program.series_order + 1 else str(rows)
        return [f"{self.pr.p}_horner({coef}, {m1}, {n}, {self.scalar(op.t)}, {int(op.mean)}, {self.ref(op.dst)});"]

    def op_Row(self, op, depth):
        n, d, src = self.n(op.dst), self.ref(op.dst), self.ref(op.src)
        at = f"(long)({self.scalar(op.index, 'long')}) * {n}"
        if op.mean:
            body = f"{d}[i] = {self.P}_R(0.5) * ({src}[{at} + i] + {src}[{at} + {n} + i]);"
        else:
            body = f"{d}[i] = {src}[{at} + i];"
        return self._for(n, [body])

    def op_Dot(self, op, depth):
        d = self.ref(op.dst)
        start = d if op.add else f"{self.P}_R(0.0)"
        return [f"{d} = {self.pr.p}_dot({self.ref(op.a)}, {self.ref(op.b)}, {self.n(op.a)}, {start});"]

    def op_Assign(self, op, depth):
        t = self.var(op.dst).dtype
        v = self.scalar(op.value, t)
        if op.factor is not None:
            v += f" * {self.scalar(op.factor, t)}"
        if op.plus is not None:
            v += f" + {self.scalar(op.plus, t)}"
        return [f"{self.ref(op.dst)} = {v};"]

    def op_Choose(self, op, depth):
        return [f"{op.dst} = {self.cond(op.cond)} ? {self.ref(op.a)} : {self.ref(op.b)};"]

    def op_Clamp(self, op, depth):
        d, lo, hi = self.ref(op.dst), self.ref(op.lo), self.ref(op.hi)
        return self._for(self.n(op.dst), [f"if ({d}[i] < {lo}[i]) {{", f"    {d}[i] = {lo}[i];",
                                          f"}} else if ({d}[i] > {hi}[i]) {{", f"    {d}[i] = {hi}[i];", "}"])

    def op_Solve(self, op, depth):
        """Gaussian elimination with partial pivoting on copies (as interp._solve), by the
        one solver function of the file (CPrinter.solve_function)."""
        n = int(round(self.size(op.A) ** 0.5))
        r = self.size(op.x) // n
        st = self.ref(op.status)
        return [f"{self.pr.p}_solve({n}, {r}, {self.ref(op.x)}, {self.ref(op.A)}, {self.ref(op.b)}, "
                f"{st if self.is_out_scalar(op.status) else '&' + st});"]

    def op_MatMul(self, op, depth):
        """Inner products summed left to right (as interp.matmul)."""
        rows = op.rows
        inner, cols = self.size(op.a) // rows, self.size(op.dst) // rows
        a = f"{self.ref(op.a)}[l * {rows} + i]" if op.trans_a else f"{self.ref(op.a)}[i * {inner} + l]"
        b = f"{self.ref(op.b)}[j * {inner} + l]" if op.trans_b else f"{self.ref(op.b)}[l * {cols} + j]"
        out = f"{self.ref(op.dst)}[i * {cols} + j]"
        if op.add is None:
            value = "acc" if op.sign == 1.0 else f"{self.scalar(ir.Const(op.sign))} * acc"
        else:
            add = f"{self.ref(op.add)}[i * {cols} + j]"
            value = (f"{add} + acc" if op.sign == 1.0 else f"{add} - acc" if op.sign == -1.0
                     else f"{add} + {self.scalar(ir.Const(op.sign))} * acc")
        return [f"for (i = 0; i < {rows}; ++i) {{",
                f"    for (j = 0; j < {cols}; ++j) {{",
                f"        {self.real} acc = {self.P}_R(0.0);",
                f"        for (l = 0; l < {inner}; ++l) {{",
                f"            acc += {a} * {b};",
                "        }",
                f"        {out} = {value};",
                "    }",
                "}"]

    def op_Damp(self, op, depth):
        """The trace summed in index order, then added to the diagonal (as interp.damp)."""
        n = int(round(self.size(op.dst) ** 0.5))
        d = self.ref(op.dst)
        return ["{", f"    {self.real} eps = {self.P}_R(0.0);",
                *("    " + x for x in self._for(str(n), [f"eps += {d}[i * {n + 1}];"])),
                f"    eps = {self.scalar(ir.Const(op.factor))} * eps;",
                *("    " + x for x in self._for(str(n), [f"{d}[i * {n + 1}] += eps;"])), "}"]

    def op_Transpose(self, op, depth):
        rows = op.rows
        cols = self.size(op.src) // rows
        return [f"for (i = 0; i < {rows}; ++i) {{",
                f"    for (j = 0; j < {cols}; ++j) {{",
                f"        {self.ref(op.dst)}[j * {rows} + i] = {self.ref(op.src)}[i * {cols} + j];",
                "    }",
                "}"]

    def _row(self, block: str, op) -> tuple[str, str]:
        rows, cols = (self.dim(d) for d in self.var(block).shape)
        idx = self.ref(op.index)
        return (f"({rows} - 1 - {idx})" if op.reverse else idx), cols

    def op_GetRow(self, op, depth):
        row, cols = self._row(op.src, op)
        return self._for(cols, [f"{self.ref(op.dst)}[i] = {self.ref(op.src)}[{row} * {cols} + i];"])

    def op_PutRow(self, op, depth):
        row, cols = self._row(op.dst, op)
        return self._for(cols, [f"{self.ref(op.dst)}[{row} * {cols} + i] = {self.ref(op.src)}[i];"])

    def _solve_lines(self, n, x, A, b, st, r=1) -> list[str]:
        """x = A^-1 b by Gaussian elimination with partial pivoting on a copy w of A; st = 0,
        or 1 on a zero pivot or a non-finite result. Uses i, j, l, piv of the function. With
        r > 1 right-hand sides (x, b (n, r)) every row operation runs on all r columns and the
        back substitution column by column (piv is its column index)."""
        R = self.real
        zero = f"{self.P}_R(0.0)"
        if r == 1:
            swap = [f"        f = {x}[j];", f"        {x}[j] = {x}[piv];", f"        {x}[piv] = f;"]
            elim = [f"        {x}[i] -= f * {x}[j];"]
            back = [f"    acc = {x}[j];",
                    f"    for (l = j + 1; l < {n}; ++l) {{", f"        acc -= w[j * {n} + l] * {x}[l];", "    }",
                    f"    {x}[j] = acc / w[j * {n} + j];"]
        else:
            swap = [f"        for (l = 0; l < {r}; ++l) {{",
                    f"            f = {x}[j * {r} + l];", f"            {x}[j * {r} + l] = {x}[piv * {r} + l];",
                    f"            {x}[piv * {r} + l] = f;", "        }"]
            elim = [f"        for (l = 0; l < {r}; ++l) {{",
                    f"            {x}[i * {r} + l] -= f * {x}[j * {r} + l];", "        }"]
            back = [f"    for (piv = 0; piv < {r}; ++piv) {{",
                    f"        acc = {x}[j * {r} + piv];",
                    f"        for (l = j + 1; l < {n}; ++l) {{",
                    f"            acc -= w[j * {n} + l] * {x}[l * {r} + piv];", "        }",
                    f"        {x}[j * {r} + piv] = acc / w[j * {n} + j];",
                    "    }"]
        size = f"{n}" if r == 1 else f"{n} * {r}"
        return [
            f"{R} w[{n} * {n}], f, acc;",
            f"for (i = 0; i < {n} * {n}; ++i) {{", f"    w[i] = {A}[i];", "}",
            f"for (i = 0; i < {size}; ++i) {{", f"    {x}[i] = {b}[i];", "}",
            f"{st} = 0;",
            f"for (j = 0; j < {n} && {st} == 0; ++j) {{",
            "    piv = j;",
            f"    for (i = j + 1; i < {n}; ++i) {{",
            f"        if ((w[i * {n} + j] < {zero} ? -w[i * {n} + j] : w[i * {n} + j]) >"
            f" (w[piv * {n} + j] < {zero} ? -w[piv * {n} + j] : w[piv * {n} + j])) {{",
            "            piv = i;", "        }", "    }",
            f"    if (!(w[piv * {n} + j] < {zero} || w[piv * {n} + j] > {zero})"
            f" || !isfinite(w[piv * {n} + j])) {{",
            f"        {st} = 1;", "        break;", "    }",
            "    if (piv != j) {",
            f"        for (l = 0; l < {n}; ++l) {{",
            f"            f = w[j * {n} + l];", f"            w[j * {n} + l] = w[piv * {n} + l];",
            f"            w[piv * {n} + l] = f;", "        }",
            *swap,
            "    }",
            f"    for (i = j + 1; i < {n}; ++i) {{",
            f"        f = w[i * {n} + j] / w[j * {n} + j];",
            f"        for (l = j; l < {n}; ++l) {{",
            f"            w[i * {n} + l] -= f * w[j * {n} + l];", "        }",
            *elim,
            "    }",
            "}",
            f"for (j = {n} - 1; j >= 0 && {st} == 0; --j) {{",
            *back,
            "}",
            f"if ({st} == 0 && !{self.pr.p}_all_finite({x}, {size})) {{", f"    {st} = 1;", "}",
        ]

    def op_ProjectBox(self, op, depth):
        """The primal active-set method of ir.ProjectBox, statement for statement as
        interp.project_box (scalar loops, left to right)."""
        n = self.size(op.dst)
        u, c, W, lo, hi, R = (self.ref(op.dst), self.ref(op.src), self.ref(op.weight), self.ref(op.lo),
                              self.ref(op.hi), self.real)
        zero, one = f"{self.P}_R(0.0)", f"{self.P}_R(1.0)"
        grad = [f"acc_ = {zero};",
                f"for (j = 0; j < {n}; ++j) {{", f"    acc_ += {W}[i * {n} + j] * ({u}[j] - {c}[j]);", "}"]
        body = [
            f"{R} A_[{n} * {n}], rhs_[{n}], p_[{n}], acc_, alpha_, a_, worst_;",
            f"int s_[{n}], it_, bl_, side_, wi_, st_;",
            f"for (i = 0; i < {n}; ++i) {{",
            f"    s_[i] = 0;",
            f"    if ({c}[i] <= {lo}[i]) {{", f"        {u}[i] = {lo}[i];", "        s_[i] = -1;",
            f"    }} else if ({c}[i] >= {hi}[i]) {{", f"        {u}[i] = {hi}[i];", "        s_[i] = 1;",
            "    } else {", f"        {u}[i] = {c}[i];", "    }",
            "}",
            f"for (it_ = 0; it_ < 4 * {n} + 4; ++it_) {{",
            f"    for (i = 0; i < {n}; ++i) {{",
            f"        for (j = 0; j < {n}; ++j) {{", f"            A_[i * {n} + j] = {zero};", "        }",
            f"        rhs_[i] = {zero};",
            "        if (s_[i] == 0) {",
            *("            " + g for g in grad),
            "            rhs_[i] = -acc_;",
            f"            for (j = 0; j < {n}; ++j) {{",
            "                if (s_[j] == 0) {", f"                    A_[i * {n} + j] = {W}[i * {n} + j];",
            "                }", "            }",
            "        } else {", f"            A_[i * {n} + i] = {one};", "        }",
            "    }",
            "    {",
            *("        " + line for line in self._solve_lines(n, "p_", "A_", "rhs_", "st_")),
            "    }",
            "    if (st_) {", "        break;", "    }",
            f"    alpha_ = {one};", "    bl_ = -1;", "    side_ = 0;",
            f"    for (i = 0; i < {n}; ++i) {{",
            "        if (s_[i] == 0) {",
            f"            if (p_[i] < {zero} && {u}[i] + p_[i] < {lo}[i]) {{",
            f"                a_ = ({lo}[i] - {u}[i]) / p_[i];",
            "                if (a_ < alpha_) {", "                    alpha_ = a_;", "                    bl_ = i;",
            "                    side_ = -1;", "                }",
            f"            }} else if (p_[i] > {zero} && {u}[i] + p_[i] > {hi}[i]) {{",
            f"                a_ = ({hi}[i] - {u}[i]) / p_[i];",
            "                if (a_ < alpha_) {", "                    alpha_ = a_;", "                    bl_ = i;",
            "                    side_ = 1;", "                }",
            "            }",
            "        }",
            "    }",
            f"    for (i = 0; i < {n}; ++i) {{",
            "        if (s_[i] == 0) {", f"            {u}[i] = {u}[i] + alpha_ * p_[i];", "        }",
            "    }",
            "    if (bl_ >= 0) {",
            f"        {u}[bl_] = side_ < 0 ? {lo}[bl_] : {hi}[bl_];",
            "        s_[bl_] = side_;", "        continue;",
            "    }",
            f"    worst_ = {zero};", "    wi_ = -1;",
            f"    for (i = 0; i < {n}; ++i) {{",
            "        if (s_[i] != 0) {",
            *("            " + g for g in grad),
            "            if (s_[i] < 0) {", "                acc_ = -acc_;", "            }",
            "            if (acc_ > worst_) {", "                worst_ = acc_;", "                wi_ = i;",
            "            }",
            "        }",
            "    }",
            "    if (wi_ < 0) {", "        break;", "    }",
            "    s_[wi_] = 0;",
            "}",
            f"for (i = 0; i < {n}; ++i) {{",
            f"    if ({u}[i] < {lo}[i]) {{", f"        {u}[i] = {lo}[i];",
            f"    }} else if ({u}[i] > {hi}[i]) {{", f"        {u}[i] = {hi}[i];", "    }",
            "}",
        ]
        return ["{", *("    " + line for line in body), "}"]

    def op_BoxCheck(self, op, depth):
        st = self.ref(op.status)
        return [f"{st} = 0;", *self._for(self.n(op.lo), [
            f"if (!({self.ref(op.lo)}[i] < {self.ref(op.hi)}[i])) {{", f"    {st} = 1;", "}"])]

    def op_Freeze(self, op, depth):
        z, v, dv, lo, hi = (self.ref(op.dst), self.ref(op.value), self.ref(op.change), self.ref(op.lo),
                            self.ref(op.hi))
        zero = f"{self.P}_R(0.0)"
        return self._for(self.n(op.dst), [
            f"if (({v}[i] >= {hi}[i] && {dv}[i] > {zero}) || ({v}[i] <= {lo}[i] && {dv}[i] < {zero})) {{",
            f"    {z}[i] = {zero};", "}"])

    def op_If(self, op, depth):
        out = _wrap("if (", self.cond(op.cond).split(" || "), " || ", ") {", 8)
        out += self.lines(op.then, 1)
        if op.orelse:
            out += ["} else {", *self.lines(op.orelse, 1)]
        return out + ["}"]

    def op_Loop(self, op, depth):
        c = self.ref(op.counter)
        t = self.var(op.counter).dtype
        return [f"for ({c} = 0; {c} < {self.scalar(op.count, t)}; ++{c}) {{", *self.lines(op.body, 1), "}"]

    def op_Break(self, op, depth):
        return ["break;"]

    def op_Return(self, op, depth):
        return [f"return {self.ref(op.code) if isinstance(op.code, str) else op.code};"]

    def op_Invoke(self, op, depth):
        callee = self.program.procedure(op.proc)
        args = ["c"] if callee.state != "none" else []
        for name, a in zip(op.args, callee.args):
            if a.var.shape != ():
                args.append(self.ref(name))
            elif a.intent == "in":
                args.append(self.scalar(name, a.var.dtype))
            elif self.is_out_scalar(name):
                args.append(name)   # already a pointer
            else:
                args.append("&" + self.ref(name))
        call = _wrap(f"{self.pr.p}_{op.proc}(", args, ", ", ");", 8)
        if op.status is not None:
            call[0] = f"{self.ref(op.status)} = " + call[0]
        else:
            call[0] = "(void)" + call[0]
        return call


def signature(pr, name: str, state: str, args, internal: bool = False) -> str:
    """The C signature of an int function of the API (or a subroutine) from its arguments:
    the controller first where it has a state, arrays as [], output scalars as pointers."""
    p = pr.p
    parts = []
    if state != "none":
        parts.append(f"{'const ' if state == 'read' else ''}{p}_controller_t *c")
    for a in args:
        t = {"real": pr.real, "int": "int", "long": "long"}[a.var.dtype]
        if a.var.shape == ():
            parts.append(f"{t} {a.var.name}" if a.intent == "in" else f"{t} *{a.var.name}")
        else:
            parts.append(f"{'const ' if a.intent == 'in' else ''}{t} {a.var.name}[]")
    head = f"static int {p}_{name}(" if internal else f"int {p}_{name}("
    return "\n".join(_wrap(head, parts or ["void"], ", ", ")", 4))


def _wrap(head: str, parts: list[str], sep: str, tail: str, cont: int, width: int = 100) -> list[str]:
    """head + parts joined by sep + tail, broken past `width`: an operator separator
    (" || ") starts the continuation line, a comma ends the broken one."""
    lines, cur = [], head
    for i, part in enumerate(parts):
        if i and len(cur) + len(sep) + len(part) > width:
            if sep.strip() == ",":
                lines.append(cur + ",")
                cur = " " * cont + part
            else:
                lines.append(cur)
                cur = " " * cont + sep.strip() + " " + part
        else:
            cur += (sep if i else "") + part
    lines.append(cur + tail)
    return lines
