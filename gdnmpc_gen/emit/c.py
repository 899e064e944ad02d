"""C99 printer: IR kernels and procedures -> functions, plus the self-test's golden vectors.

Straight-line kernels become `const` locals (dead ones dropped, unused arguments voided,
so `-Wall -Wextra -Werror` holds for any program); a series kernel becomes one compact
loop over the order k (heyoka's compact mode) with the temporaries' coefficients in a
local array, so code size does not grow with M, or, with `series_form: unrolled` and at
most UNROLL_TERMS Cauchy-product terms, the same statements written out per order with literal indices
(the same sums in the same order, about 2.5x fewer instructions). A procedure (`CProc`, the controller
algorithms of algorithms.py) becomes an int function: the argument checks, then its
statements as loops over `i`; nothing is allocated and nothing needs libm. The golden
vectors are interp's, for kernels and whole procedures alike.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np

from .. import interp, ir
from ..errors import EmitError, SpecError
from ..conditioning import chain_factor, cond_factor, rounding_factor
from . import SeriesStatements, Target, called_series, series_live, series_scaling, c_comment, float_literal, header_lines, lin_expr, live_body, series_parts, used_args
from .proc import ProcPrinter, walk

#: With `controller.series_form: unrolled`, a series kernel with at most this many
#: Cauchy-product terms per call is written out per order (CPrinter.series_unrolled); a
#: larger one keeps the compact loop, whose code stays a few KB (an unrolled 14k-term
#: tangent would be ~100 KB of straight-line code, past the instruction cache). Opt-in:
#: the unrolled pendulum_newton tangent (1170 terms) is 34 KB of Thumb-2 against ~4 KB.
UNROLL_TERMS = 4000


def c_dim(P: str, d) -> str:
    """A symbolic dimension of the IR as the header's macro."""
    if isinstance(d, int):
        return str(d)
    return {"NX": f"{P}_NX", "NU": f"{P}_NU", "M1": f"({P}_SERIES_ORDER + 1)", "NP": f"{P}_NP",
            "NTH": f"{P}_NTHETA"}[d]


class CPrinter(SeriesStatements):
    def __init__(self, program: ir.Program):
        self.program = program
        self.p = program.name
        self.P = program.name.upper()
        self.real = f"{self.p}_real_t"

    # literals ---------------------------------------------------------------------------
    def lit(self, value: float) -> str:
        """Exact double text inside a cast macro, so a float build converts without a
        warning and a double build is untouched."""
        text = float_literal(value)
        if text.startswith("-"):
            return f"-{self.P}_R({text[1:]})"
        return f"{self.P}_R({text})"

    def lits(self, values) -> str:
        return ", ".join(self.lit(v) for v in np.asarray(values, dtype=float).reshape(-1))

    @staticmethod
    def dlits(values) -> str:
        return ", ".join(float_literal(v) for v in np.asarray(values, dtype=float).reshape(-1))

    # straight-line kernels ----------------------------------------------------------------
    def _op(self, op: ir.Operand) -> str:
        if isinstance(op, ir.Const):
            text = self.lit(op.value)
            return f"({text})" if text.startswith("-") else text
        if isinstance(op, ir.Temp):
            return f"t{op.id}"
        return f"{op.arg}[{op.index}]"

    def fname(self, name: str) -> str:
        """C name of a kernel: `<name>_<kernel>`, with `_theta` when it reads the runtime
        coefficients (the plain name is then the API wrapper at the spec's values)."""
        k = self.program.kernel(name)
        theta = isinstance(k, ir.Kernel) and any(t.name == "theta" for t in k.inputs)
        return f"{self.p}_{name}" + ("_theta" if theta else "")

    def signature(self, k: ir.Kernel, api: bool = False) -> str:
        """The kernel's signature (api: the wrapper's, without theta)."""
        r = f"{self.P}_RESTRICT"
        ins = [t for t in k.inputs if not (api and t.name == "theta")]
        args = [f"const {self.real} *{r} {t.name}" for t in ins]
        args += [f"{self.real} *{r} {t.name}" for t in k.outputs]
        name = f"{self.p}_{k.name}" if api else self.fname(k.name)
        return f"void {name}({', '.join(args)})"

    def has_theta(self, k) -> bool:
        return any(t.name == "theta" for t in k.inputs)

    def api_wrapper(self, k: ir.Kernel) -> str:
        """`<name>_<kernel>` at the spec's parameter values."""
        args = ", ".join(f"{self.p}_theta0" if t.name == "theta" else t.name for t in k.inputs + k.outputs)
        return f"{self.signature(k, api=True)}\n{{\n    {self.fname(k.name)}({args});\n}}"

    def series_call(self, *args: str) -> str:
        """A call of the PMP series kernel at the spec's parameter values."""
        k = self.program.series
        given = iter(args)
        full = [f"{self.p}_theta0" if t.name == "theta" else next(given) for t in k.inputs]
        full += list(given)
        return f"{self.p}_{k.name}({', '.join(full)});"

    def theta0(self) -> list[float]:
        """theta at the spec's parameter values, computed by interp at compile time."""
        return theta0(self.program)

    def kernel_body(self, k: ir.Kernel, indent: str = "    ") -> str:
        stmts = live_body(k.body, (ir.Store,))
        used = used_args(stmts)
        lines = [f"(void){t.name};" for t in k.inputs if t.name not in used]
        for s in stmts:
            if isinstance(s, ir.Lin):
                lines.append(f"const {self.real} t{s.dst} = {lin_expr(s, self._op, self.lit)};")
            elif isinstance(s, ir.Mul):
                lines.append(f"const {self.real} t{s.dst} = {self._op(s.a)} * {self._op(s.b)};")
            elif isinstance(s, ir.Div):
                lines.append(f"const {self.real} t{s.dst} = {self._op(s.a)} / {self._op(s.b)};")
            elif isinstance(s, ir.Store):
                lines.append(f"{s.arg}[{s.index}] = {self._op(s.src)};")
            else:
                raise EmitError(f"kernel {k.name}: {type(s).__name__} in a straight-line kernel")
        return "\n".join(indent + line for line in lines)

    # series kernels ---------------------------------------------------------------------
    def _sop(self, k: ir.SeriesKernel, op: ir.Operand, idx: str) -> str:
        if isinstance(op, ir.Temp):
            return f"s[{k.row(op.id)}][{idx}]"
        arrays = k.operands()
        if isinstance(op, ir.Elem) and op.arg in arrays:
            arr, width = arrays[op.arg]
            return f"{arr}[({idx}) * {self.width(k, arr, width)} + {self._dir(k, op.arg)}{op.index}]"
        if isinstance(op, ir.Elem) and op.arg in {t.name for t in k.scalars()}:
            return f"({idx} == 0 ? {op.arg}[{op.index}] : {self.P}_R(0.0))"
        raise EmitError(f"series kernel: operand {op} (constants belong in Lin.const, "
                        "operands are the declared series)")

    def width(self, k: ir.SeriesKernel, array: str, size: int) -> str:
        """Row width of a coefficient array: the header's macro for the PMP kernel's
        a, b (NX) and c (NU), the number otherwise."""
        if k is self.program.series and array in ("a", "b", "c"):
            return f"{self.P}_NU" if array == "c" else f"{self.P}_NX"
        return str(size)

    def series_signature(self, k: ir.SeriesKernel, rows: str = "") -> str:
        """``rows``: the function of a shared primal phase, taking the storage rows s."""
        r = f"{self.P}_RESTRICT"
        args = [f"const {self.real} *{r} {t.name}" for t in k.inputs]
        args += [f"{self.real} *{r} {t.name}" for t in k.outputs]
        if rows:
            args.append(f"{self.real} s[][{rows} + 1]")
        name = f"{self.p}_{k.name}" + ("_rows" if rows else "")
        return "\n".join(_wrap(f"static void {name}(", args, ", ", ")", 4, 120))

    def shared_primal(self, k: ir.SeriesKernel) -> ir.SeriesKernel | None:
        """The printed series kernel whose body is k's body (the same statements,
        temporaries and rows: a fused tangent's primal phase), or None. k then calls that
        kernel's rows function instead of a second copy of the statements."""
        if not k.dirs or not k.slots:
            return None
        for p in called_series(self.program):
            if p is k or p.dirs or p.given or k.given or p.order != k.order or not p.slots:
                continue
            if p.body == k.body and p.final == k.final and p.inputs == k.inputs[:len(p.inputs)] \
                    and p.outputs == k.outputs[:len(p.outputs)] and p.series == k.series[:len(p.series)] \
                    and k.slots[:p.ntemps] == p.slots \
                    and any(isinstance(st, (ir.Lin, ir.Mul)) for st in series_live(p)[0]):
                return p
        return None

    def shares_rows(self, k: ir.SeriesKernel) -> bool:
        """k's statements are printed as a rows function some tangent calls."""
        return any(self.shared_primal(t) is k for t in called_series(self.program))

    # the forms of emit.SeriesStatements
    def s_lin(self, k, s):
        const = None
        if s.const != 0.0:
            const = f"(k == 0 ? {self.lit(s.const)} : {self.P}_R(0.0))"
        return [f"s[{k.row(s.dst)}][k] = {lin_expr(s, lambda o: self._sop(k, o, 'k'), self.lit, const)};"]

    def s_scale(self, k, s, c, other):
        return [f"s[{k.row(s.dst)}][k] = {c.arg}[{c.index}] * {self._sop(k, other, 'k')};"]

    def _ptr(self, k: ir.SeriesKernel, op: ir.Operand) -> str:
        """A Cauchy operand as (first coefficient, stride) for the helpers."""
        if isinstance(op, ir.Temp):
            return f"s[{k.row(op.id)}], 1"
        arr, width = k.operands()[op.arg]
        return f"{arr} + {self._dir(k, op.arg)}{op.index}, {self.width(k, arr, width)}"

    def s_square(self, k, s):
        """2 sum_{j < k - j} a_j a_{k-j} (+ a_{k/2}^2): half the products (series_helpers)."""
        return [f"s[{k.row(s.dst)}][k] = {self.p}_cauchy_square({self._ptr(k, s.a)}, k);"]

    def s_mul(self, k, s):
        return [f"s[{k.row(s.dst)}][k] = {self.p}_cauchy({self._ptr(k, s.a)}, {self._ptr(k, s.b)}, k);"]

    def series_helpers(self, kernels) -> str:
        """The Cauchy product and square of the compact form, each once (a statement is then
        one line, not a loop block): sum_j a_j b_(k-j) with acc = 0, acc += ..., j upward,
        the sums the inline loop made. Only what some compact kernel calls (an unused static
        function is a warning)."""
        R, P, p = self.real, self.P, self.p
        forms = set()
        for k in kernels:
            if self.series_function_form(k) != "compact":
                continue
            for st in sum(series_live(k), []):
                if isinstance(st, ir.Mul) and not series_scaling(k, st):
                    forms.add("square" if st.a == st.b else "mul")
        out = []
        if "mul" in forms:
            out += [f"/* sum_(j = 0..k) a[j sa] b[(k - j) sb]: coefficient k of a Cauchy product */",
                    f"static {R} {p}_cauchy(const {R} *a, int sa, const {R} *b, int sb, int k)", "{",
                    f"    {R} acc = {P}_R(0.0);", "    int j;", "    for (j = 0; j <= k; ++j) {",
                    "        acc += a[j * sa] * b[(k - j) * sb];", "    }", "    return acc;", "}", ""]
        if "square" in forms:
            out += [f"/* coefficient k of a Cauchy square: 2 sum_(j < k - j) a_j a_(k-j) (+ a_(k/2)^2) */",
                    f"static {R} {p}_cauchy_square(const {R} *a, int sa, int k)", "{",
                    f"    {R} acc = {P}_R(0.0);", "    int j;", "    for (j = 0; 2 * j < k; ++j) {",
                    "        acc += a[j * sa] * a[(k - j) * sa];", "    }", "    acc = acc + acc;",
                    "    if (k % 2 == 0) {", "        acc += a[(k / 2) * sa] * a[(k / 2) * sa];", "    }",
                    "    return acc;", "}", ""]
        return "\n".join(out)

    def s_rate(self, k, s, v):
        return [f"{v.coef}[(k + 1) * {self.width(k, v.coef, v.size)} + {self._dir(k, v.name)}{s.index}] = "
                f"{self._sop(k, s.src, 'k')} / ({self.real})(k + 1);"]

    def s_store(self, k, s, width):
        return [f"{s.arg}[k * {self.width(k, s.arg, width)} + {self._dir(k, s.arg)}{s.index}] = "
                f"{self._sop(k, s.src, 'k')};"]

    def series_terms(self, k: ir.SeriesKernel) -> int:
        """Products the Cauchy products of the code hold over k = 0..M (the direction phase
        written once): the size of the unrolled form."""
        m1 = k.order + 1
        live = sum(series_live(k), [])
        return sum(m1 if series_scaling(k, s) else m1 * (m1 + 1) // 2
                   for s in live if isinstance(s, ir.Mul))

    def _series_head(self, k: ir.SeriesKernel, order: str, loops: str, rows: bool = False) -> list[str]:
        """Signature, the temporaries' storage (``rows``: a parameter), the counters, the
        unread inputs voided, the outputs zeroed and the series started at their initial
        values (of a shared primal: by its rows function, called after)."""
        P = self.P
        m1 = f"({order} + 1)"
        live = sum(series_live(k), [])
        primal = self.shared_primal(k)
        lines = [self.series_signature(k, order if rows else ""), "{"]
        if any(isinstance(s, (ir.Lin, ir.Mul)) for s in live) and not rows:
            nt = f"{P}_SERIES_NTEMPS" if k is self.program.series else str(max(1, k.rows))
            lines.append(f"    {self.real} s[{nt}][{order} + 1];")
            if loops == "i":
                lines.append("    (void)s;  /* (at M = 0 a final temporary may go unread) */")
        counters = ["i"] if k.outputs or loops == "i" else []
        counters += [c for c in loops.split() if c != "i"]
        if k.dirs:
            counters.append("jd")
        lines.append(f"    int {', '.join(counters)};")
        used = used_args(live) | ({t.name for t in primal.inputs} if primal else set())
        lines += [f"    (void){t.name};" for t in k.scalars() if t.name not in used]
        lines += [f"    (void){g.init};" for g in k.given if g.name not in used]
        skip = {t.name for t in primal.outputs} if primal else set()
        for t in k.outputs:
            if t.name not in skip:
                lines += [f"    for (i = 0; i < {m1} * {self.width(k, t.name, t.shape[1])}; ++i) {{",
                          f"        {t.name}[i] = {P}_R(0.0);", "    }"]
        for v in k.series:
            if v.coef not in skip:
                lines += [f"    for (i = 0; i < {self.width(k, v.coef, v.size)}; ++i) {{",
                          f"        {v.coef}[i] = {v.init}[i];", "    }"]
        if primal:
            args = [t.name for t in primal.inputs + primal.outputs] + ["s"]
            lines.append(f"    {self.p}_{primal.name}_rows({', '.join(args)});")
        return lines

    def _rows_wrapper(self, k: ir.SeriesKernel, order: str) -> str:
        """The kernel itself around its rows function: the storage on its own stack."""
        args = [t.name for t in k.inputs + k.outputs] + ["s"]
        return "\n".join(["", "", self.series_signature(k), "{",
                           f"    {self.real} s[{max(1, k.rows)}][{order} + 1];",
                           f"    {self.p}_{k.name}_rows({', '.join(args)});", "}"])

    def series_unrolled(self, k: ir.SeriesKernel) -> str:
        """Unrolled form, for small kernels (series_terms <= UNROLL_TERMS): the compact
        form's statements written out per order with literal indices (each Cauchy product
        one expression summed in the loop's order, so the results are the compact form's to
        the bit): no loop or index arithmetic, which is most of the compact form's
        instructions at low orders (the quaternion newton step: 4 instructions per flop).
        The direction phase stays a loop over the directions around its unrolled orders."""
        rows = self.shares_rows(k)
        lines = self._series_head(k, str(k.order), "i", rows)
        if not self.shared_primal(k):
            lines += self._unrolled_phase(k, *series_parts(k), "    ")
        if k.dirs:
            lines += [f"    for (jd = 0; jd < {k.dirs}; ++jd) {{",
                      *self._unrolled_phase(k, *series_parts(k, True), "        "), "    }"]
        lines.append("}")
        return "\n".join(lines) + (self._rows_wrapper(k, str(k.order)) if rows else "")

    def _unrolled_phase(self, k: ir.SeriesKernel, first: list, rest: list, ind: str) -> list[str]:
        R = self.real
        rate = {v.name: v for v in k.series}
        lines = []
        for order in range(k.order + 1):
            op = lambda o, j: self._sop(k, o, str(j))  # noqa: E731
            for st in (first if order == k.order else first + rest):
                if isinstance(st, ir.Lin):
                    lin = st if order == 0 else dataclasses.replace(st, const=0.0)
                    expr = lin_expr(lin, lambda o: op(o, order), self.lit)
                    lines.append(f"{ind}s[{k.row(st.dst)}][{order}] = {expr};")
                elif isinstance(st, ir.Mul) and series_scaling(k, st):
                    c, other = series_scaling(k, st)
                    lines.append(f"{ind}s[{k.row(st.dst)}][{order}] = {c.arg}[{c.index}] * {op(other, order)};")
                elif isinstance(st, ir.Mul) and st.a == st.b:
                    half = [f"{op(st.a, j)} * {op(st.a, order - j)}" for j in range(order + 1) if 2 * j < order]
                    mid = f" + {op(st.a, order // 2)} * {op(st.a, order // 2)}" if order % 2 == 0 else ""
                    if half:
                        lines += [f"{ind}{{", f"{ind}    {R} acc = {' + '.join(half)};",
                                  f"{ind}    s[{k.row(st.dst)}][{order}] = (acc + acc){mid};", f"{ind}}}"]
                    else:
                        lines.append(f"{ind}s[{k.row(st.dst)}][{order}] = {mid[3:]};")
                elif isinstance(st, ir.Mul):
                    terms = [f"{op(st.a, j)} * {op(st.b, order - j)}" for j in range(order + 1)]
                    lines.append(f"{ind}s[{k.row(st.dst)}][{order}] = {' + '.join(terms)};")
                elif isinstance(st, ir.Rate):
                    v = rate[st.arg]
                    lines.append(f"{ind}{v.coef}[{(order + 1)} * {self.width(k, v.coef, v.size)} + "
                                 f"{self._dir(k, v.name)}{st.index}] = {op(st.src, order)} / ({R}){order + 1};")
                elif isinstance(st, ir.Store):
                    width = next(t.shape[1] for t in k.outputs if t.name == st.arg)
                    lines.append(f"{ind}{st.arg}[{order} * {self.width(k, st.arg, width)} + "
                                 f"{self._dir(k, st.arg)}{st.index}] = {op(st.src, order)};")
        return lines

    def series_function_form(self, k: ir.SeriesKernel) -> str:
        """`controller.series_form: unrolled` (newton): the unrolled form up to UNROLL_TERMS."""
        form = dict(self.program.settings).get("series_form", "compact")
        return "unrolled" if form == "unrolled" and self.series_terms(k) <= UNROLL_TERMS else "compact"

    def series_function(self, k: ir.SeriesKernel) -> str:
        if self.series_function_form(k) == "unrolled":
            return self.series_unrolled(k)
        return self.series_compact(k)

    def series_compact(self, k: ir.SeriesKernel) -> str:
        """Compact form: the body runs once per order k on the k-th coefficients (Lin
        coefficient-wise, Mul as a Cauchy product, Rate closing coef[k+1] = src[k] / (k+1));
        at k = M only `final` runs (see emit.series_parts), to complete the stored series.
        The direction phase is the same loop inside one over the directions jd."""
        P = self.P
        # a kernel at another order than the spec's series (a lower-order Jacobian) spells it out
        order = f"{P}_SERIES_ORDER" if k.order == self.program.series_order else str(k.order)
        rows = self.shares_rows(k)
        lines = self._series_head(k, order, "k", rows)

        def orders(direction: bool, ind: str) -> list[str]:
            first, rest = series_parts(k, direction)
            return [f"{ind}for (k = 0; ; ++k) {{", self.series_stmts(k, first, ind + "    "),
                    f"{ind}    if (k == {order}) {{", f"{ind}        break;", f"{ind}    }}",
                    self.series_stmts(k, rest, ind + "    "), f"{ind}}}"]
        if not self.shared_primal(k):
            lines += orders(False, "    ")
        if k.dirs:
            lines += [f"    for (jd = 0; jd < {k.dirs}; ++jd) {{", *orders(True, "        "), "    }"]
        lines.append("}")
        return "\n".join(line for line in lines if line != "") + (self._rows_wrapper(k, order) if rows else "")

    def setting_defines(self) -> list[str]:
        """`<NAME>_<KEY>` for every controller setting: a real in the cast macro, a count
        as a long, a choice as a string plus `<NAME>_<KEY>_<VALUE> 1` for #if."""
        out = []
        for key, v in self.program.settings:
            K = f"{self.P}_{key.upper()}"
            if isinstance(v, str):
                out += [f"#define {K}_{v.upper()} 1", f'#define {K} "{v}"']
            elif isinstance(v, int) and not isinstance(v, bool):
                out.append(f"#define {K} {v}L")
            else:
                out.append(f"#define {K} {self.lit(v)}")
        return out

    @staticmethod
    def comment(text: str, width: int = 96) -> str:
        """A C block comment, wrapped."""
        import textwrap
        lines = textwrap.wrap(c_comment(text), width - 3) or [""]
        if len(lines) == 1:
            return f"/* {lines[0]} */"
        return "\n".join([f"/* {lines[0]}"] + [f" * {line}" for line in lines[1:]]) + " */"

    def proc_doc(self, proc: ir.Procedure) -> str:
        codes = "; ".join(f"{code}: {text}" for code, text in proc.codes)
        return self.comment(f"{proc.doc} Returns 0 on success" + (f"; {codes}." if codes else "."))

    # controller state -------------------------------------------------------------------
    def field_count(self, f: ir.Field) -> str:
        return " * ".join(c_dim(self.P, d) for d in f.var.shape) or "1"

    def field_kind(self, f: ir.Field) -> str:
        kind = {"real": "r", "int": "i", "long": "l"}[f.var.dtype]
        return kind.upper() if f.var.shape else kind

    def field_decl(self, f: ir.Field) -> str:
        t = {"real": self.real, "int": "int", "long": "long"}[f.var.dtype]
        decl = f"{t} {f.var.name}" + (f"[{self.field_count(f)}]" if f.var.shape else "") + ";"
        doc = f.var.doc + ("; tunable" if f.tunable else "")
        return f"{decl:<40} /* {c_comment(doc)} */" if doc else decl

    def uses(self, kind: str) -> bool:
        """Whether a procedure has a statement of `kind` (its helper function is printed)."""
        cls = getattr(ir, kind)
        return any(isinstance(op, cls) and not (kind == "Fill" and op.values)
                   for p in self.program.procedures for op in walk(p.body))

    def solve_size(self) -> int:
        """The largest n of a Solve in the procedures (0: no solver function)."""
        sizes = [int(round(self.program.size(CProc(self, p).var(op.A)) ** 0.5))
                 for p in self.program.procedures for op in walk(p.body) if isinstance(op, ir.Solve)]
        return max(sizes, default=0)

    def solve_function(self) -> str:
        """x = A^-1 b, (n, n) A and r right-hand sides, n <= solve_size(): one copy of the
        Gaussian elimination for every Solve of the procedures (the row operations on all r
        columns in the order of the r = 1 case, so the figures are those of interp._solve)."""
        n_max = self.solve_size()
        body = CProc(self, self.program.procedures[0])._solve_lines("n", "x", "A", "b", "*st", "r")
        body[0] = f"{self.real} w[{n_max} * {n_max}], f, acc;"
        body = ["int i, j, l, piv;", *body]
        return "\n".join([f"static void {self.p}_solve(int n, int r, {self.real} x[], const {self.real} A[], "
                          f"const {self.real} b[], int *st)", "{", *("    " + line for line in body), "}"])

    def procedures(self, internal: bool = False) -> list["CProc"]:
        """The API's procedures, or (internal) the subroutines they invoke, callees first."""
        return [CProc(self, proc) for proc in self.program.procedures if proc.internal == internal]


# ---------------------------------------------------------------------------------------
# Procedures (the controller algorithms) -> C functions


class CProc(ProcPrinter):
    """One `ir.Procedure` as a C function returning int. Vector statements become loops
    over `i` (no allocation, no libm: isfinite is a macro)."""

    def __init__(self, pr: CPrinter, proc: ir.Procedure):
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
        p = self.pr.p
        args = []
        if self.proc.state != "none":
            const = "const " if self.proc.state == "read" else ""
            args.append(f"{const}{p}_controller_t *c")
        for a in self.proc.args:
            t = self.ctype(a.var.dtype)
            if a.var.shape == ():
                args.append(f"{t} {a.var.name}" if a.intent == "in" else f"{t} *{a.var.name}")
            else:
                args.append(f"{'const ' if a.intent == 'in' else ''}{t} {a.var.name}[]")
        head = f"static int {p}_{self.proc.name}(" if self.proc.internal else f"int {p}_{self.proc.name}("
        return "\n".join(_wrap(head, args or ["void"], ", ", ")", 4))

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
                                                                   ir.GetRow, ir.PutRow))]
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


# ---------------------------------------------------------------------------------------
# Golden vectors for the self-test, computed by the IR interpreter at compile time


def theta0(program: ir.Program) -> list[float]:
    if not program.parameters:
        return []
    k = program.kernel("parameters")
    return list(interp.run_kernel(k, p=[v for _, v in program.parameters])["theta"])


def _kernel(program: ir.Program, name: str, **inputs) -> np.ndarray:
    k = program.kernel(name)
    if any(t.name == "theta" for t in k.inputs):
        inputs["theta"] = theta0(program)
    return interp.run_kernel(k, **inputs)[k.outputs[0].name].reshape(-1)


def _series(program: ir.Program, x0, lam) -> dict:
    return interp.run_series(program.series, x0, lam, *([theta0(program)] if program.parameters else []))


def _offline_iterates(program, x0, x_target, lam_start, step_size, tolerance, max_iterations):
    """|d| of every iterate of Algorithm 1 (the growth test of the golden step; the golden
    result itself is interp.offline_init, the procedure every printer renders)."""
    lam = np.array(lam_start, dtype=float)
    norms = []
    for it in range(max_iterations):
        xf = interp.evaluate_series(_series(program, x0, lam)["a"], program.sample_time)
        d = _kernel(program, "descent", x_o=x0, x_f=xf, x_ref=x_target)
        norms.append(float(np.sqrt(np.dot(d, d))))
        if float(np.dot(d, d)) < tolerance * tolerance:
            return 0, lam, it, norms
        lam = lam + step_size * d
    return 1, lam, max_iterations, norms


def safe_step_size(program: ir.Program, x0) -> float:
    """1 / (Ts lambda_max(M Q_f M)) at x0, read off the IR (column j of M Q_f is
    descent(x0, e_j, 0)). Near x0 the offline map is lam <- lam - mu Ts M Q_f M (lam -
    lam*), so this step contracts every mode instead of overshooting; inf when M = 0."""
    nx = program.nx
    M = _kernel(program, "M", x=x0).reshape(nx, nx)
    MQf = np.column_stack([_kernel(program, "descent", x_o=x0, x_f=e, x_ref=np.zeros(nx))
                           for e in np.eye(nx)])
    S = MQf @ M
    lmax = float(np.max(np.linalg.eigvalsh(0.5 * (S + S.T))))
    return 1.0 / (program.sample_time * lmax) if lmax > 0.0 else float("inf")


#: Iterations of the self-test's offline_init case: the same iterates are compared, not a
#: converged result, so a slowly converging mode does not make the case long.
OFFLINE_ITERATIONS = 3

#: Largest growth of the residual |d| from one iterate to the next that the offline case
#: accepts: round-off then grows at most 1.5^3 times, so a float build follows the same
#: iterates. The safe step of a PMP program contracts (growth < 1); a diverging one grows
#: by orders of magnitude per iterate.
MAX_RESIDUAL_GROWTH = 1.5


def golden_offline(program: ir.Program, rng, where: list | None = None) -> dict:
    """The offline_init case: a reachable target x_t = phi(x0, lam*) and a step that
    contracts (the spec's mu when it is safe, else 1/(Ts lambda_max) rounded down to two
    digits, halved while the residual grows), so single precision follows the same iterates as the interpreter.
    A spec's own mu may diverge (offline_init then reports it); golden vectors taken from a
    diverging iteration would test round-off, not the code."""
    nx = program.nx
    xbar = np.array(program.x_bar, dtype=float) if program.x_bar else np.zeros(nx)
    x0 = single(xbar + rng.uniform(-0.5, 0.5, nx))
    lam_star, lam_start = rng.uniform(-0.1, 0.1, nx), single(rng.uniform(-0.1, 0.1, nx))
    if where is not None:
        where[0] = f"the offline_init case's power series at the sampled point x0 = {_short(x0)}"
    x_target = single(interp.evaluate_series(_series(program, x0, lam_star)["a"], program.sample_time))
    _series(program, x0, lam_start)  # an overflow here is the model's, not the step's
    safe = safe_step_size(program, x0)
    step = float(single(program.step_size if program.step_size <= safe else _two_digits_down(safe)))
    norms: list = []
    for _ in range(8):
        try:
            norms = _offline_iterates(program, x0, x_target, lam_start, step, 0.0,
                                      OFFLINE_ITERATIONS + 1)[3]
        except FloatingPointError:  # diverged past the double range: a smaller step
            norms = [float("inf")]
        if all(np.isfinite(norms)) and all(b <= a * MAX_RESIDUAL_GROWTH
                                           for a, b in zip(norms, norms[1:])):
            break
        step *= 0.5
    else:
        a = _series(program, x0, lam_start)["a"]
        terms = np.abs(a).max(axis=1) * program.sample_time ** np.arange(a.shape[0])
        why = (f"the power series grows with its order over one sample time there (|a_k| Ts^k = "
               f"{terms[0]:.3g} at k = 0, {terms[-1]:.3g} at k = {a.shape[0] - 1}), so "
               f"controller.sample_time is beyond its radius of convergence"
               if terms[-1] > terms[0] else "the model is strongly nonlinear over one sample time")
        raise GoldenError(f"the self-test's offline_init case diverges at every step size tried, "
                          f"from min(mu, 1/(Ts lambda_max(M Q_f M))) = {min(program.step_size, safe):.6g} "
                          f"down to {step * 2:.3g}, at the sampled point x0 = {_short(x0)}: {why}; "
                          f"the model is probably badly scaled: lower controller.sample_time or "
                          f"rescale states and inputs to order 1", "controller.sample_time")
    status, lam, it = interp.offline_init(program, x0, x_target, lam_start, step, 0.0,
                                          OFFLINE_ITERATIONS)
    return dict(x0=x0, x_target=x_target, lam_start=lam_start, iterations=it, status=status,
                lam=lam, max_iterations=OFFLINE_ITERATIONS, step_size=step, lam_star=lam_star,
                safe_text=f"{_two_digits_down(safe):.2g}" if np.isfinite(safe) else "inf (M = 0)")


def _two_digits_down(v: float) -> float:
    """v rounded down to two significant decimal digits (5.82e-6 -> 5.8e-6): a last-bit
    difference in LAPACK's lambda_max on another machine then cannot change the step, so
    the generated bytes stay the same."""
    e = math.floor(math.log10(v))
    m = math.floor(v / 10.0 ** e * 10.0 + 1e-9) / 10.0
    return float(f"{m:.1f}e{e}")


def single(v):
    """Values exactly representable in single precision: the self-test's inputs are
    `real_t` literals, so a float build then sees the same inputs as the interpreter and
    is tested on its arithmetic, not on the rounding of x = 1370.4 to 1370.40002."""
    with np.errstate(over="ignore"):
        return np.asarray(v, dtype=float).astype(np.float32).astype(float)


def _short(v) -> str:
    return "[" + ", ".join(f"{float(x):.4g}" for x in np.asarray(v).reshape(-1)) + "]"


class GoldenError(EmitError):
    """A self-test case that cannot be computed; `key` is the spec key to look at."""

    def __init__(self, message: str, key: str):
        super().__init__(message)
        self.key = key


def newton_jacobian_at(program: ir.Program, x0, r, lam0, u_ref, theta=None) -> tuple[np.ndarray, np.ndarray]:
    """(J, res): the Newton Jacobian d res / d lam0 (NX, NX) and the terminal residual at
    (x0, r, lam0, u_ref) by interp, single shooting (theta: the runtime-parameter
    coefficients, the spec's by default)."""
    n = program.nx
    if program.parameters and theta is None:
        theta = theta0(program)
    extra = {"theta": theta} if program.parameters else {}
    xs, ls = np.array(x0, float), np.array(lam0, float)
    sx, sl = np.zeros(n * n), np.eye(n).reshape(-1)
    h = program.setting("sub_interval")
    if program.limits:  # the shooting map with its switches: algorithms' own ops, run by interp
        from .. import algorithms
        proc = algorithms.bind_theta(program, algorithms.newton_jacobian_procedure(program))
        code, out = interp.run_procedure(program, proc, x0=xs, lam0=ls, r=np.asarray(r, float),
                                         uref=np.asarray(u_ref, float), **extra)
        return out["jac"].reshape(n, n), out["res"]

    def kw(name):
        return {k: v for k, v in extra.items() if any(t.name == k for t in program.kernel(name).inputs)}
    for _ in range(program.setting("intervals")):
        pr = interp.run_series(program.kernel("newton_series"), x0=xs, lam0=ls, r=r, uref=u_ref, **kw("newton_series"))
        tg = interp.run_series(program.kernel("newton_tangent"), x0=xs, lam0=ls, r=r, uref=u_ref,
                               dx0=sx, dlam0=sl, **kw("newton_tangent"))
        xs, ls = interp.evaluate_series(pr["a"], h), interp.evaluate_series(pr["b"], h)
        sx, sl = interp.evaluate_series(tg["da"], h), interp.evaluate_series(tg["db"], h)
    jac = interp.run_kernel(program.kernel("newton_jacobian"), sx=sx, sl=sl, **kw("newton_jacobian"))["jac"]
    res = interp.run_kernel(program.kernel("newton_residual"), x=xs, lam=ls, r=np.asarray(r, float),
                            **kw("newton_residual"))["res"]
    return jac.reshape(n, n), res


def _cond(J: np.ndarray) -> float:
    with np.errstate(all="ignore"):
        cond = float(np.linalg.cond(J))
    return cond if np.isfinite(cond) and cond <= 1e300 else 1e300


def newton_jacobian_cond(program: ir.Program, x0, r, lam0, u_ref, theta=None) -> float:
    """cond(J) of the Newton Jacobian d res / d lam0 at (x0, r, lam0, u_ref) by interp (theta:
    the runtime-parameter coefficients, the spec's by default); 1e300 when singular."""
    return _cond(newton_jacobian_at(program, x0, r, lam0, u_ref, theta)[0])


def newton_residual2(program: ir.Program, x0, r, lam0, u_ref, theta=None) -> float:
    """|res|^2 of the shooting map at lam0 (interp's newton_solve with no iteration)."""
    extra = {}
    if program.parameters:
        extra["theta"] = theta0(program) if theta is None else theta
    name = "newton_solve_theta" if program.parameters else "newton_solve"
    code, out = interp.run_procedure(program, name, x0=x0, x_ref=r, u_ref=u_ref, lam_start=lam0,
                                     iterations=0, **extra)
    return float(out["residual"]) if code == 0 else float("inf")


def _steps(program: ir.Program, J: np.ndarray, res: np.ndarray):
    """(plain, damped, length, path) of a Newton iteration at (J, res), as
    algorithms.newton_iteration computes them: the plain step J dlam = -res, the damped
    (J'J + eps I) dlam = -J'res, length = |plain| / |damped|, and the path the iteration takes
    far from its threshold (plain where length <= GOLDEN_LENGTH, damped where the plain step
    is refused by far, length >= GOLDEN_REFUSED; else None: the branch is near its threshold)."""
    n = program.nx
    with np.errstate(all="ignore"):
        A = J.T @ J
        A = A + program.setting("newton_damping") * np.trace(A) / n * np.eye(n)
        try:
            damped = np.linalg.solve(A, -J.T @ res)
        except np.linalg.LinAlgError:
            damped = np.full(n, np.inf)
        try:
            plain = np.linalg.solve(J, -res)
        except np.linalg.LinAlgError:
            plain = np.full(n, np.inf)
        length = float(np.linalg.norm(plain) / max(np.linalg.norm(damped), 1e-300))
    if not np.isfinite(length):
        length = float("inf")
    path = "plain" if length <= GOLDEN_LENGTH else ("damped" if length >= GOLDEN_REFUSED else None)
    return plain, damped, length, path


def effective_cond(program: ir.Program, J: np.ndarray, path: str | None) -> float:
    """The amplification of rounding by the step the iteration takes: cond(J) for the plain
    step; for the damped step (a rank-deficient J, as the unit quaternion's, whose null
    direction moves nothing) sigma_max over the smallest singular value the damping leaves
    solved (sigma^2 above eps tr(J'J)/n; the directions below it are not moved at all)."""
    if path != "damped":
        return _cond(J)
    with np.errstate(all="ignore"):
        sv = np.linalg.svd(J, compute_uv=False)
    if not np.all(np.isfinite(sv)) or sv[0] == 0.0:
        return 1e300
    floor = math.sqrt(program.setting("newton_damping") * float(np.sum(sv ** 2)) / program.nx)
    kept = sv[sv >= floor]
    return float(sv[0] / kept[-1])


def newton_probe(program: ir.Program, x0, r, lam0, u_ref) -> dict:
    """The first Newton iteration a golden step takes from lam0, predicted on interp: the
    `path` it takes (see _steps), its effective cond(J), |res|^2 at lam0, `contraction`
    |res(lam0 + dlam)| / |res(lam0)| of that step (the iteration accepts the plain step at
    < 1/2, the damped one's full step at < 1), `length` |plain| / |damped| (the plain step is
    refused beyond 10) and `correction` |dlam| / |lam| (how far lam0 is from the solution)."""
    lam0 = np.asarray(lam0, float)
    J, res = newton_jacobian_at(program, x0, r, lam0, u_ref)
    r2 = float(res @ res)
    plain, damped, length, path = _steps(program, J, res)
    step = damped if path == "damped" else plain
    cond = effective_cond(program, J, path)
    if not np.all(np.isfinite(step)):
        return dict(cond=cond, r2=r2, contraction=float("inf"), length=length, correction=float("inf"), path=path)
    correction = float(np.linalg.norm(step) / max(np.linalg.norm(lam0), np.linalg.norm(lam0 + step), 1e-300))
    r2t = newton_residual2(program, x0, r, lam0 + step, u_ref)
    # the damped path's J is rank-deficient: the part of res outside range(J) is out of
    # reach of any step (a least-squares floor); the contraction is that of the rest
    floor2 = 0.0
    if path == "damped":
        U, sv, _ = np.linalg.svd(J)
        cut = math.sqrt(program.setting("newton_damping") * float(np.sum(sv ** 2)) / program.nx)
        reach = U[:, sv >= cut]
        floor2 = max(0.0, r2 - float(np.sum((reach.T @ res) ** 2)))
    if r2 - floor2 > 0.0 and np.isfinite(r2t):
        contraction = math.sqrt(max(r2t - floor2, 0.0) / (r2 - floor2))
    else:
        contraction = 0.0 if np.isfinite(r2t) else float("inf")
    return dict(cond=cond, r2=r2, contraction=contraction, length=length, correction=correction, path=path)


def newton_conditioning(program: ir.Program, x0, r, lam0, u_ref, theta=None, nodes=None) -> float:
    """Condition number of the Newton Jacobian at a solution (interp). Multiple shooting: the
    stacked system's at the controller's `nodes` (node_x, node_lam)."""
    if program.setting("shooting") == "multiple":
        return _cond(_stacked_jacobian(program, r, u_ref, *nodes))
    return newton_jacobian_cond(program, x0, r, lam0, u_ref, theta)


def _stacked_jacobian(program: ir.Program, r, u_ref, node_x, node_lam) -> np.ndarray:
    """Multiple shooting's stacked Newton matrix at the nodes (node_x, node_lam), (N, NX)
    each (a controller's, the solution shifted by Ts; a forward integration over the whole
    horizon would overflow where the flow is unstable): unknowns lam_0, z_1..z_{N-1}; rows
    the continuity defects, then the terminal residual (its Jacobian from newton_jacobian)."""
    n, N = program.nx, program.setting("nodes")
    node_x, node_lam = np.reshape(node_x, (N, n)), np.reshape(node_lam, (N, n))
    h, S = program.setting("sub_interval"), program.setting("segment_intervals")
    size = n * (2 * N - 1)
    J = np.zeros((size, size))
    col = lambda k: slice(0, n) if k == 0 else slice(n + 2 * n * (k - 1), n + 2 * n * k)  # noqa: E731
    half = n * n
    for k in range(N):
        xs, ls = np.array(node_x[k], float), np.array(node_lam[k], float)
        sx = np.concatenate([np.eye(n).reshape(-1), np.zeros(half)])
        sl = np.concatenate([np.zeros(half), np.eye(n).reshape(-1)])
        for _ in range(S):
            pr = interp.run_series(program.kernel("newton_series"), xs, ls, r, u_ref)
            ends = [interp.run_series(program.kernel("newton_tangent"), x0=xs, lam0=ls, dx0=sx[p],
                                      dlam0=sl[p], r=r, uref=u_ref) for p in (slice(0, half), slice(half, None))]
            sx = np.concatenate([interp.evaluate_series(e["da"], h) for e in ends])
            sl = np.concatenate([interp.evaluate_series(e["db"], h) for e in ends])
            xs, ls = interp.evaluate_series(pr["a"], h), interp.evaluate_series(pr["b"], h)
        Phi = np.hstack([sx.reshape(2 * n, n), sl.reshape(2 * n, n)]).T
        block = Phi[:, n:] if k == 0 else Phi
        if k < N - 1:
            J[2 * n * k:2 * n * (k + 1), col(k)] = block
            J[2 * n * k:2 * n * (k + 1), col(k + 1)] = -np.eye(2 * n)
        else:
            E = np.hstack([interp.run_kernel(program.kernel("newton_jacobian"), sx=np.eye(n).reshape(-1),
                                             sl=np.zeros(half))["jac"].reshape(n, n),
                           interp.run_kernel(program.kernel("newton_jacobian"), sx=np.zeros(half),
                                             sl=np.eye(n).reshape(-1))["jac"].reshape(n, n)])
            J[size - n:, col(k)] = E @ block
    return J


#: The self-test's relative tolerance per precision (templates/c/test.c.j2's TOL): about
#: 9000 and 170 units of the last place of double and float.
SELFTEST_TOL = {"double": 1e-12, "float": 1e-5}
SELFTEST_TOL_TEXT = {"double": "1e-12", "float": "1e-5"}

#: A golden Newton step is compared only where its iterations are Newton's own, far from
#: every threshold that could flip on rounding (algorithms.newton_iteration): the plain step
#: is taken when it at least halves |res| (contraction < 1/2) and is at most 10 times
#: longer than the damped step; the golden step asks contraction <= 0.1 (a rounding of r2t
#: by 25x to flip) and length <= 5 at every step's start, or (a rank-deficient J) a plain
#: step refused by far (length >= 20) and a damped full step contracting by <= 0.1.
GOLDEN_CONTRACTION = 0.1
GOLDEN_LENGTH = 5.0
GOLDEN_REFUSED = 20.0

#: A golden step's status must be this far from controller.residual_tolerance (|res| at most
#: a tenth or at least ten times it) for the self-test to expect it.
GOLDEN_VERDICT = 10.0

#: The cold start (the first step, first_iterations Newton steps) must end within this
#: fraction of the double tolerance of the solution (its Newton correction |J^-1 res| /
#: |lam|): the compared lam is then the solution, not an iterate on its way there.
GOLDEN_CONVERGED = 1e-2

#: The largest rounding factor the self-test accepts: double's tolerance is then 1e-4
#: relative; beyond it the comparison would not tell a bug from rounding.
MAX_DOUBLE_FACTOR = 1e8

#: Float is checked on the controller where its tolerance (1e-5 x factor) stays <= 1e-2;
#: beyond, the single-precision self-test says so and compares only what does not solve.
MAX_FLOAT_FACTOR = 1e3

#: The golden steps' (measurement, reference) offsets from x-bar: the spec's sampled ones
#: first, then the same directions scaled down, with lam_init = 0, where the spec's are
#: beyond the Newton iteration's contraction region (a box active over most of the
#: horizon, a strongly nonlinear shooting map).
GOLDEN_SCALES = (1.0, 0.1, 0.01, 0.001)


def golden_newton_steps(program: ir.Program, xbar, lam0, pairs, where: list):
    """(lam_init, steps) of algorithm newton's golden controller steps, well posed: every
    step's first Newton iteration is predicted on interp (newton_probe) and must contract
    by <= GOLDEN_CONTRACTION with the plain step (no line search, no branch near its
    threshold), the cold start must end at its solution, and the tolerance factor is
    cond(J) sqrt(K (M+1)) at the step (conditioning.rounding_factor, the agreement check's).

    Why (measured on AutoGenU's pendubot, issue 16: `FAIL controller lam 0[0]: got -21.596
    want -21.559`, the same at -O0): the cause is not rounding amplified by a converged but
    ill-conditioned solve, nor a flipped threshold, but an unconverged iteration. The
    golden cold start (lam_init drawn in +-0.1, offsets 0.05) is outside Newton's
    contraction region: |res|^2 falls from 222 to 0.104 and stalls there (|res| = 0.32 after
    the 30 first iterations); from iteration 11 on the plain trial raises |res|^2 by 1e2..2e5,
    so every iteration is a damped step with a backtracking line search along a valley.
    One iteration of C from interp's iterate differs from interp's by 7e-13..1e-9 relative in
    iterations 0-4 (where their operation order differs) and not at all in most later ones;
    chained, C and interp stay 1e-9 apart up to iteration 11, then the valley amplifies it:
    1.6e-6 at iteration 12 (cond(J) 2.6e6 there), 8e-5 at 18, 6e-3 at 20, 1.7e-3 at 29, while
    the cond(J) factor allowed 1e-12 x 1e7. No tolerance follows from cond(J) there: the
    compared lam is an iterate, not a solution. GRAMPC's crane fails alike (intervals: 20:
    |res|^2 2049 -> 38 and stalls, C and interp 2e-9 apart after one iteration, 3.7e-5 after
    5, 0.31 after 13). From offsets 100 times smaller (lam_init = 0) the pendubot converges
    in a few plain Newton steps and C equals interp to the last bit.

    A spec for which no scale gives such steps is refused (SpecError naming the key).
    Multiple shooting: the spec's offsets only and no probe (a node system's candidate costs
    minutes on interp); a step beyond MAX_DOUBLE_FACTOR, or a cold start whose merit is above
    the convergence tolerance, is shipped but not compared, and the self-test says why
    (AutoGenU's hexacopter: cond 2.5e9, merit 2.7e5 after its cold start)."""
    nx, K, M = program.nx, program.setting("intervals"), program.series_order
    multiple = program.setting("shooting") == "multiple"
    tried = []
    for scale in GOLDEN_SCALES:
        lam_init = lam0 if scale == 1.0 else np.zeros(nx)
        try:
            steps, why = _newton_candidate(program, xbar, lam_init, scale, pairs, multiple, K, M, where)
        except FloatingPointError as exc:
            steps, why = None, f"overflow ({exc})"
        if steps is not None:
            return lam_init, steps
        tried.append(f"offsets x {scale:g}: {why}")
        if multiple:  # no probe for the node system: the spec's own offsets only
            break
    why = ("the self-test's controller steps are not well posed at any offset tried from "
           f"expansion.point (measurement and reference within 0.05 x scale of it, lam_init = 0 below "
           f"scale 1): {'; '.join(tried)}. A Newton solve whose first step does not contract (a box "
           "active from the start, a shooting map that is not linear even that close to x-bar) or "
           "whose cond(J) is that large differs between two implementations by more than rounding, "
           "so no golden vector can test it: single shooting amplifies a start error like exp(rho T); "
           "shorten controller.horizon (or use controller.shooting: multiple where the spec allows it, "
           "or more controller.intervals)")
    # shipped, as multiple shooting's: the steps run (their codes are checked, 0 or 1) but
    # their values are not compared, the self-test and compile say why and which key to change
    # (GRAMPC's crane and VTOL: their closed loops still run, and validate judges them)
    steps = _uncompared_steps(program, xbar, lam0, pairs, where, why)
    if steps is None:
        raise GoldenError(why, "controller.horizon")
    warnings.warn(f"{program.name}: controller.horizon: the C self-test does not compare the "
                  f"controller steps' values: {why}", SelfTestNote, stacklevel=2)
    return lam0, steps


class SelfTestNote(UserWarning):
    """Compile shipped a self-test with uncompared controller steps, and says why (the CLI
    prints it as a note)."""


def _uncompared_steps(program, xbar, lam0, pairs, where, why):
    """The golden steps at the spec's offsets, marked not compared, or None if interp
    fails one (a negative code)."""
    ctl = interp.Controller(program, lam0)
    steps = []
    for k, (dm, dr) in enumerate(pairs):
        xm, xr = xbar + dm, xbar + dr
        where[0] = f"controller_step at the sampled measurement x = {_short(xm)}"
        with np.errstate(over="ignore", invalid="ignore"):
            code, u = ctl.step(xm, xr)
        if code not in (0, 1):
            return None
        steps.append(_uncompared(xm, xr, u, ctl, ctl.input_at(0.5 * program.sample_time)[1], code, 1.0,
                                 f"single shooting, step {k}: {why}"))
    return steps


def _uncompared(xm, xr, u, ctl, at, code, scale, why) -> dict:
    """A golden step shipped but not compared (the self-test runs it and says why)."""
    return dict(x_meas=xm, x_ref=xr, u=u, lam=ctl.lam.copy(), input_at=at, factor="1e0", code=code,
                float_ok=False, scale=scale, contraction=None, note=None, skip=why)


def _cold_start_cut(program: ir.Program, xm, xr, lam_init) -> ir.Program:
    """The program with first_iterations cut to the cold start's iterations to convergence
    (the last one at the rounding floor): interp's golden cold start then skips the iterations at the rounding floor
    (the convergence test |res| < 1e-15 is absolute, so they run all first_iterations, each
    with a line search of line_search_steps shootings: most of a compile's time). Those
    only move lam inside the ball of rounding around the solution that the tolerance factor
    covers (the C runs them; the self-test's figure `largest difference` says how far).
    Counted on interp's newton_solve one iteration at a time, until |res| stops halving."""
    ref = np.asarray(xr, float)
    uref = np.asarray(interp.Controller(program, lam_init).u_ref, float)
    lam, r2 = np.asarray(lam_init, float), newton_residual2(program, xm, ref, lam_init, uref)
    extra = {"theta": theta0(program)} if program.parameters else {}
    name = "newton_solve_theta" if program.parameters else "newton_solve"
    total = int(program.setting("first_iterations"))
    for n in range(1, total + 1):
        code, out = interp.run_procedure(program, name, x0=xm, x_ref=ref, u_ref=uref, lam_start=lam,
                                         iterations=1, **extra)
        if code != 0 or not float(out["residual"]) < 0.25 * r2 or float(out["residual"]) < 1e-30:
            break
        lam, r2 = out["lam"], float(out["residual"])
    cut = min(total, n)
    return dataclasses.replace(program, settings=tuple((k, cut if k == "first_iterations" else v)
                                                       for k, v in program.settings))


def _newton_candidate(program, xbar, lam_init, scale, pairs, multiple, K, M, where):
    """The golden steps at one offset scale, or (None, why not)."""
    ctl = interp.Controller(program, lam_init)
    steps = []
    tol = SELFTEST_TOL["double"]
    for k, (dm, dr) in enumerate(pairs):
        xm, xr = (xbar + dm, xbar + dr) if scale == 1.0 else (single(xbar + scale * dm), single(xbar + scale * dr))
        where[0] = f"controller_step at the sampled measurement x = {_short(xm)}"
        probe = None
        if not multiple:
            probe = newton_probe(program, xm, xr, ctl.lam_next, ctl.u_ref)
            start = rounding_factor(probe["cond"], K, M)
            at_floor = probe["correction"] <= GOLDEN_CONVERGED * tol * start
            if not at_floor and not (probe["contraction"] <= GOLDEN_CONTRACTION and probe["path"] is not None):
                return None, (f"step {k}'s first Newton iteration contracts |res| by "
                              f"{probe['contraction']:.3g} (plain step {probe['length']:.3g} x the damped one) "
                              f"from |res| = {math.sqrt(probe['r2']):.3g}")
        if k == 0 and not multiple and scale != 1.0:  # (the spec's own offsets: as before, all iterations)
            ctl = interp.Controller(_cold_start_cut(program, xm, xr, lam_init), lam_init)
        # the Newton step guards its own overflow (a line-search trial or a cold start's
        # forward integration that overflows is refused, a non-finite result is -2), as in
        # C; what it returns is checked finite by golden()
        with np.errstate(over="ignore", invalid="ignore"):
            code, u = ctl.step(xm, xr)
        if code not in (0, 1):
            return None, f"step {k} returns {code} on interp"
        if not multiple:
            # the code is a threshold test, sqrt(r2) > controller.residual_tolerance: compared
            # only where rounding cannot flip it (1, NOT_CONVERGED, then says a tolerance
            # below what a converged step reaches, as C will)
            ratio = math.sqrt(ctl.residual) / float(program.setting("residual_tolerance"))
            if 1.0 / GOLDEN_VERDICT < ratio < GOLDEN_VERDICT:
                return None, (f"step {k}'s |res| = {math.sqrt(ctl.residual):.3g} is within {GOLDEN_VERDICT:g}x of "
                              f"controller.residual_tolerance, so its status (0 or 1) may go either way")
        at = ctl.input_at(0.5 * program.sample_time)[1]
        if multiple:
            cond = newton_conditioning(program, xm, xr, ctl.lam, ctl.u_ref, nodes=(ctl.node_x, ctl.node_lam))
            correction = 0.0
        else:
            J, res = newton_jacobian_at(program, xm, xr, ctl.lam, ctl.u_ref)
            plain, damped, _, path = _steps(program, J, res)
            path = path or probe["path"]
            cond = max(effective_cond(program, J, path), probe["cond"])
            step = damped if path == "damped" else plain
            with np.errstate(all="ignore"):
                correction = float(np.linalg.norm(step) / max(np.linalg.norm(ctl.lam), 1e-300))
            if not np.isfinite(correction):
                correction = float("inf")
        factor = rounding_factor(cond, K, M)
        if k == 0 and not multiple:
            # the cold start iterates until its iterations run out: where |res| stops at a
            # least-squares floor above rounding (a rank-deficient J's unreachable part), the
            # line search's r2t < r2 compares numbers equal but for rounding and may go either
            # way in C: both iterates stay within `correction` of the solution, so the
            # tolerance covers it 1/GOLDEN_CONVERGED times over
            factor = max(factor, cond_factor(correction / (GOLDEN_CONVERGED * tol)))
        merit_tol = float(program.setting("residual_tolerance")) ** 2   # every newton program has it
        if multiple and not (factor <= MAX_DOUBLE_FACTOR and (k > 0 or ctl.residual <= merit_tol)):
            # no probe for the node system, and a candidate costs minutes (the hexacopter's
            # cold start): the steps are shipped but not compared, and the self-test says why
            steps.append(_uncompared(xm, xr, u, ctl, at, code, scale, (
                                    f"multiple shooting, step {k}: cond(J) of the node system = {cond:.2g} "
                                    f"(cond(J) sqrt(K (M+1)) = {cond * chain_factor(K, M):.2g}, at most "
                                    f"{MAX_DOUBLE_FACTOR:.0e} is compared), merit |res|^2 = {ctl.residual:.2g} "
                                    f"after the step (converged: <= {merit_tol:.2g}): an unconverged or that "
                                    "ill-conditioned solve differs between two implementations by more than "
                                    "rounding, so the step and those after it are not compared")))
            return steps, None
        if not factor <= MAX_DOUBLE_FACTOR:
            start = f", the cold start {correction:.3g} from its solution" if k == 0 else ""
            return None, (f"step {k}: cond(J) = {cond:.3g}, cond(J) sqrt(K (M+1)) = "
                          f"{cond * chain_factor(K, M):.3g}{start}: factor {factor:.0e} > {MAX_DOUBLE_FACTOR:.0e}")
        note = (f"cond(J) = {cond:.2g} at the step (interp), sqrt(K (M+1)) = sqrt({K} x {M + 1}) = "
                f"{chain_factor(K, M):.3g}: factor {factor:.0e}")
        if k == 0:
            note += (f"; the cold start ends {correction:.2g} from its solution (|J^-1 res| / |lam|; the "
                     f"factor is at least {1 / GOLDEN_CONVERGED:g} times that over TOL)") if not multiple else ""
        steps.append(dict(x_meas=xm, x_ref=xr, u=u, lam=ctl.lam.copy(), input_at=at, code=code,
                          factor=f"1e{int(round(math.log10(factor)))}", float_ok=factor <= MAX_FLOAT_FACTOR,
                          note=note, scale=scale, skip=None,
                          contraction=None if probe is None else probe["contraction"]))
    return steps, None


def golden(program: ir.Program, samples: int = 3) -> dict:
    """Deterministic inputs near x-bar (a fixed-seed PCG64 stream) and interp's outputs.

    Floating-point overflow raises here (np.errstate, for this computation only) instead
    of printing numpy warnings and leaving NaN in the self-test; it becomes a SpecError
    that names the sampled point and the likely cause."""
    where = ["the self-test vectors"]
    try:
        with np.errstate(over="raise", invalid="raise", divide="raise"):
            out = _golden(program, samples, where)
        bad = [k for k, v in _arrays(out) if not np.all(np.isfinite(v))]
        if bad:
            where[0] = f"the self-test value {bad[0]}"
            raise FloatingPointError("a non-finite result")
        return out
    except FloatingPointError as exc:
        xbar = np.array(program.x_bar, dtype=float) if program.x_bar else np.zeros(program.nx)
        raise SpecError(
            f"numeric overflow ({exc}) while computing the C self-test vectors, in {where[0]} "
            f"near expansion.point = {_short(xbar)}: the model is probably badly scaled (states, "
            f"inputs or parameters of very different magnitudes, here |x-bar| up to "
            f"{float(np.max(np.abs(xbar), initial=0.0)):.3g}, make the power series of order "
            f"{program.series_order} grow past the double range); rescale the units so states "
            f"and inputs are of order 1, or lower series.order or controller.sample_time",
            file=program.source, key="dynamics") from None
    except GoldenError as exc:
        raise SpecError(str(exc), file=program.source, key=exc.key) from None


def _arrays(obj, prefix=""):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _arrays(v, f"{prefix}{k}.")
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            yield from _arrays(v, f"{prefix}{i}.")
    elif isinstance(obj, (np.ndarray, float)):
        yield prefix.rstrip("."), np.asarray(obj, dtype=float)


def _golden(program: ir.Program, samples: int, where: list) -> dict:
    rng = np.random.default_rng(20261212)
    nx = program.nx
    xbar = np.array(program.x_bar, dtype=float) if program.x_bar else np.zeros(nx)
    vec = lambda: single(xbar + rng.uniform(-0.5, 0.5, nx))  # noqa: E731
    cases = []
    for i in range(samples):
        x, lam, xf, xr = vec(), single(rng.uniform(-1, 1, nx)), vec(), vec()
        t = float(single(program.sample_time * (i + 1) / samples))
        where[0] = f"F, G, M and the power series at the sampled point x = {_short(x)}, lam = {_short(lam)}"
        ser = _series(program, x, lam)
        cases.append(dict(
            x=x, lam=lam, x_f=xf, x_ref=xr, t=t,
            f=_kernel(program, "F", x=x), g=_kernel(program, "G", x=x), m=_kernel(program, "M", x=x),
            u=_kernel(program, "control", x=x, lam=lam),
            d=_kernel(program, "descent", x_o=x, x_f=xf, x_ref=xr),
            a=ser["a"], b=ser["b"], c=ser["c"],
            sx=interp.evaluate_series(ser["a"], t), slam=interp.evaluate_series(ser["b"], t)))
    lam0 = single(rng.uniform(-0.1, 0.1, nx))
    # newton solves a TPBVP over its whole horizon per step: a start 0.5 away is a target
    # no horizon need reach (and an unstable plant's flow may overflow); 0.05 is the test
    spread = 0.05 if program.algorithm == "newton" else 0.5
    pairs = [(rng.uniform(-spread, spread, nx), rng.uniform(-spread, spread, nx)) for _ in range(3)]
    if program.algorithm == "newton":
        lam0, steps = golden_newton_steps(program, xbar, lam0, pairs, where)
    else:
        ctl = interp.Controller(program, lam0)
        steps = []
        for dm, dr in pairs:
            xm, xr = single(xbar + dm), single(xbar + dr)
            where[0] = f"controller_step at the sampled measurement x = {_short(xm)}"
            code, u = ctl.step(xm, xr)
            if code != 0:
                raise GoldenError(f"the self-test's controller step at {_short(xm)} (0.05 from "
                                  f"expansion.point) fails on the interpreter ({code}: a non-finite "
                                  f"result): lower controller.step_size", "controller.step_size")
            at = ctl.input_at(0.5 * program.sample_time)[1] if program.algorithm == "series" else None
            steps.append(dict(x_meas=xm, x_ref=xr, u=u, lam=ctl.lam.copy(), input_at=at, factor=1,
                              note=None, float_ok=True, skip=None))
    offline = golden_offline(program, rng, where)
    params = None
    if program.parameters:  # set_parameters at the spec's values x 1.1
        p_new = [1.1 * v for _, v in program.parameters]
        params = dict(p=p_new, theta0=theta0(program),
                      theta=interp.run_kernel(program.kernel("parameters"), p=p_new)["theta"])
    return dict(cases=cases, lam0=lam0, steps=steps, parameters=params, offline=offline)


# ---------------------------------------------------------------------------------------
# A conservative stack bound for controller_step, from the IR

# Per call frame on the deepest path: saved registers, return address, alignment and the
# frame's int/pointer scalars and spilled sub-expressions, in pointer-sized words.
# Cortex-M4F saves at most r4-r11, lr and s16-s31 (25 words); x86-64 at most six
# registers and the return address (7 words). 32 words cover either with room to spare.
STEP_FRAME_WORDS = 32


def _var(proc: ir.Procedure, program: ir.Program, name: str) -> ir.Var:
    for v in proc.locals + tuple(a.var for a in proc.args):
        if v.name == name:
            return v
    return next(f.var for f in program.state if "c." + f.var.name == name)


def step_stack(program: ir.Program) -> dict:
    """Terms of `<NAME>_STEP_STACK_BYTES` = reals * sizeof(real_t) + frames * words *
    sizeof(void *), a bound on the stack of `controller_step` and everything it calls.

    Read off the IR from controller_step down (algorithms.py): `reals` sums a procedure's
    real locals, the solver's working copy where it solves, and, over every kernel it calls
    (so it holds even when the compiler inlines them all into one frame without sharing
    slots), one slot per live temporary of a straight-line kernel (every `const real_t tN`
    spilled, as at -O0) or a series kernel's temporaries' coefficients and accumulator;
    plus, for every subroutine it invokes, that subroutine's own bound once per call site
    (inlined copies need not share slots). `frames`: the deepest call chain.
    tools/embedded.py and tests/test_embedded.py measure the real figure (-fstack-usage
    along the call graph) and fail if it exceeds the bound."""
    m1 = program.series_order + 1
    solver = CPrinter(program).solve_size()

    def size(v) -> int:
        n = 1
        for d in v.shape:
            n *= program.dim(d)
        return n

    pr = CPrinter(program)

    def bound(proc: ir.Procedure) -> tuple[int, int, bool]:
        reals = sum(size(v) for v in proc.locals if v.dtype == "real")
        depth, series = 1, False
        for op in walk(proc.body):
            if isinstance(op, ir.Solve):   # the solver function's w, f, acc, per call site
                reals += solver * solver + 2
                depth = 2
        called = {op.kernel for op in walk(proc.body) if isinstance(op, ir.Call)}
        for name in sorted(called):
            k = program.kernel(name)
            if isinstance(k, ir.SeriesKernel):
                reals += max(1, k.rows) * m1 + 1
                # -> series kernel -> memset or a Cauchy helper; a tangent calling its
                # primal's rows function is one deeper
                depth, series = max(depth, 4 if pr.shared_primal(k) else 3), True
            else:
                reals += sum(isinstance(s, ir.DEFS) for s in live_body(k.body, (ir.Store,)))
                depth = max(depth, 2)
        for op in walk(proc.body):
            if isinstance(op, ir.Invoke):
                r, d, sr = bound(program.procedure(op.proc))
                reals += r
                depth, series = max(depth, 1 + d), series or sr
        return reals, depth, series

    reals, depth, series = bound(program.procedure("controller_step"))
    # a series kernel's chain ends in memset: one frame to spare there
    return dict(reals=reals, frames=depth + 1 if series else depth, words=STEP_FRAME_WORDS)


def context(program: ir.Program) -> dict:
    pr = CPrinter(program)
    return dict(program=program, pr=pr, p=pr.p, P=pr.P, real=pr.real, header=header_lines(program),
                kernels=[k for k in program.kernels if isinstance(k, ir.Kernel)],
                api_kernels=[program.kernel(n) for n in ("F", "G", "M", "control", "descent")],
                series_kernels=called_series(program),
                procedures=pr.procedures(), subroutines=pr.procedures(internal=True), golden=golden(program), tol=SELFTEST_TOL_TEXT,
                contraction_max=GOLDEN_CONTRACTION, max_float_factor=f"{MAX_FLOAT_FACTOR:.0e}",
                ntemps=max(1, program.series.rows), step_stack=step_stack(program),
                preview=any(p.name == "controller_step_preview" for p in program.procedures))


TARGET = Target("c", context, (
    ("c/header.h.j2", "c/{name}.h"),
    ("c/source.c.j2", "c/{name}.c"),
    ("c/wrapper.hpp.j2", "c/{name}.hpp"),
    ("c/test.c.j2", "c/test_{name}.c"),
    ("c/Makefile.j2", "c/Makefile"),
    ("c/CMakeLists.txt.j2", "c/CMakeLists.txt"),
    ("c/README.md.j2", "c/README.md"),
))
