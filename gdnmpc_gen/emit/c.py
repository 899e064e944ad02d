"""C99 printer: IR kernels and procedures -> functions; the self-test formatted from selftest.py.

Straight-line kernels become `const` locals (dead ones dropped, unused arguments voided,
so `-Wall -Wextra -Werror` holds for any program); a series kernel becomes one compact
loop over the order k (heyoka's compact mode) with the temporaries' coefficients in a
local array, so code size does not grow with M, or, with `series_form: unrolled` and at
most UNROLL_TERMS Cauchy-product terms, the same statements written out per order with literal indices
(the same sums in the same order, about 2.5x fewer instructions). A procedure (`CProc`, the controller
algorithms of algorithms/) becomes an int function: the argument checks, then its
statements as loops over `i`; nothing is allocated and nothing needs libm. The
self-test's golden vectors are the self-test stage's (selftest.py, interp runs of the IR),
only formatted here.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .. import ir, selftest
from ..ir import cost
from ..errors import EmitError
from ..selftest import theta0
from . import (SeriesStatements, Target, called_series, series_live, series_scaling, c_comment, float_literal,
               header_lines, lin_expr, live_body, series_parts, used_args)
from . import c_names
from .api import STATES as API_STATES, api_functions
from .c_proc import CProc, _wrap, c_dim  # noqa: F401 - c_dim, _wrap: the printers' shared helpers
from .proc import walk

#: With `controller.series_form: unrolled`, a series kernel with at most this many
#: Cauchy-product terms per call is written out per order (CPrinter.series_unrolled); a
#: larger one keeps the compact loop, whose code stays a few KB (an unrolled 14k-term
#: tangent would be ~100 KB of straight-line code, past the instruction cache). Opt-in:
#: the unrolled pendulum_newton tangent (1170 terms) is 34 KB of Thumb-2 against ~4 KB.
UNROLL_TERMS = 4000
#: `series_form: auto` (the default): a series kernel without tangent directions (the
#: primal series, what the chord step of jacobian_reuse runs twice per horizon) with at most
#: this many terms is unrolled, every other kernel stays compact. Measured (issue 18,
#: docs/newton.md): the quaternion's chord step 4.96 -> ~2.5 us; the C grows by about
#: 25 bytes a term, so a few dozen KB at most.
AUTO_UNROLL_TERMS = 2000
#: `series_form: unrolled`: a primal kernel with at most this many terms is unrolled (the
#: hexacopter's, 4312 terms: 924 -> 504 us per step at K = 100; ~240 KB more C)
PRIMAL_UNROLL_TERMS = 6000

#: A straight-line kernel's output with at least this many stored zeros (and zeros for
#: at least half its entries) is zeroed by a loop before its other entries are stored.
FILL_ZEROS = 8


#: The C helper of each series function kind (CPrinter.func_helpers).
FUNC_HELPER = {"div": "div", "pow": "pow", "sqrt": "pow", "exp": "exp", "log": "log", "sin": "sin",
               "sinh": "sin", "tan": "tan", "tanh": "tan", "asin": "int", "acos": "int", "atan": "int",
               "atan2": "atan2", "abs": "abs"}


class CPrinter(SeriesStatements):
    line_formats = {"Lin": "const {real} t{dst} = {expr};", "Mul": "const {real} t{dst} = {a} * {b};",
                    "Div": "const {real} t{dst} = {a} / {b};", "Store": "{arg}[{index}] = {src};",
                    "Func": "const {real} t{dst} = {call};"}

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
        theta = isinstance(k, ir.Kernel) and any(t.role == ir.THETA for t in k.inputs)
        return f"{self.p}_{name}" + ("_theta" if theta else "")

    def signature(self, k: ir.Kernel, api: bool = False) -> str:
        """The kernel's signature (api: the wrapper's, without theta)."""
        r = f"{self.P}_RESTRICT"
        ins = [t for t in k.inputs if not (api and t.role == ir.THETA)]
        args = [f"const {self.real} *{r} {t.name}" for t in ins]
        args += [f"{self.real} *{r} {t.name}" for t in k.outputs]
        name = f"{self.p}_{k.name}" if api else self.fname(k.name)
        return f"void {name}({', '.join(args)})"

    def has_theta(self, k) -> bool:
        return any(t.role == ir.THETA for t in k.inputs)

    def api_wrapper(self, k: ir.Kernel) -> str:
        """`<name>_<kernel>` at the spec's parameter values."""
        args = ", ".join(f"{self.p}_theta0" if t.role == ir.THETA else t.name for t in k.inputs + k.outputs)
        return f"{self.signature(k, api=True)}\n{{\n    {self.fname(k.name)}({args});\n}}"

    def series_call(self, *args: str) -> str:
        """A call of the PMP series kernel at the spec's parameter values."""
        k = self.program.series
        given = iter(args)
        full = [f"{self.p}_theta0" if t.role == ir.THETA else next(given) for t in k.inputs]
        full += list(given)
        return f"{self.p}_{k.name}({', '.join(full)});"

    def theta0(self) -> list[float]:
        """theta at the spec's parameter values, computed by interp at compile time."""
        return theta0(self.program)

    def kernel_body(self, k: ir.Kernel, indent: str = "    ") -> str:
        stmts = live_body(k.body, (ir.Store,))
        used = used_args(stmts)
        lines = [f"(void){t.name};" for t in k.inputs if t.name not in used]
        # an output mostly of stored zeros (the tangent's start, Q_f, G, M) is filled by
        # one loop, then its other entries stored: the same values, a few lines
        zero = lambda s: (isinstance(s, ir.Store) and isinstance(s.src, ir.Const)  # noqa: E731
                          and s.src.value == 0.0 and math.copysign(1.0, s.src.value) > 0)
        filled = set()
        for t in k.outputs:
            n, size = sum(1 for s in stmts if zero(s) and s.arg == t.name), t.size
            if n >= FILL_ZEROS and 2 * n >= size:
                lines += [f"for (int i = 0; i < {size}; ++i) {{", f"    {t.name}[i] = {self.lit(0.0)};", "}"]
                filled.add(t.name)
        lines += self.straight_lines(k, [s for s in stmts if not (zero(s) and s.arg in filled)])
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
                    and any(isinstance(st, (ir.Lin, ir.Mul, ir.Func)) for st in series_live(p)[0]):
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

    def func_call(self, s: ir.Func) -> str:
        """A libm call of a straight-line kernel (expansion: exact), cast to the real type."""
        args = [self._op(a) for a in s.args]
        name = {"abs": "fabs"}.get(s.kind, s.kind)
        if s.kind == "pow":
            args.append(self.lit(s.c))
        return f"({self.real}){name}({', '.join(args)})"

    def s_func(self, k, s, idx):
        """A series function: its helper (func_helpers) writes coefficient idx of its row
        (and of its companion's)."""
        rows = [f"s[{k.row(s.dst)}]"] + ([f"s[{k.row(s.aux)}]"] if s.aux is not None else [])
        args = rows + [self._ptr(k, a) for a in s.args]
        if s.kind in ("pow", "sqrt"):
            args.append(self.lit(0.5 if s.kind == "sqrt" else s.c))
        flag = {"sqrt": "1", "pow": "0", "sinh": "1", "sin": "0", "tanh": "1", "tan": "0",
                "asin": "0", "acos": "1", "atan": "2"}.get(s.kind)
        if flag is not None:
            args.append(flag)
        return [f"{self.p}_sf_{FUNC_HELPER[s.kind]}({', '.join(args)}, {idx});"]

    def func_helpers(self, kernels) -> str:
        """The Taylor-mode recurrences of the series functions some kernel calls (docs/exact.md),
        summed in recurrences.series_func's order (interp's arithmetic, bit for bit)."""
        from . import funcs_used
        used = {FUNC_HELPER[kind] for kind, series in funcs_used(kernels) if series}
        R, P, p = self.real, self.P, self.p
        z = f"{P}_R(0.0)"
        src = {
            "div": [f"static void {p}_sf_div({R} *q, const {R} *a, int sa, const {R} *b, int sb, int k)", "{",
                    f"    {R} acc;", "    int j;", "    if (k == 0) {", "        q[0] = a[0] / b[0];",
                    "        return;", "    }", "    acc = a[k * sa];", "    for (j = 1; j <= k; ++j) {",
                    "        acc = acc - b[j * sb] * q[k - j];", "    }", "    q[k] = acc / b[0];", "}"],
            "pow": [f"static void {p}_sf_pow({R} *q, const {R} *a, int sa, {R} c, int root, int k)", "{",
                    f"    {R} acc = {z};", "    int j;", "    if (k == 0) {",
                    f"        q[0] = root ? ({R})sqrt(a[0]) : ({R})pow(a[0], c);", "        return;", "    }",
                    "    for (j = 0; j < k; ++j) {",
                    f"        acc = acc + (c * ({R})(k - j) - ({R})j) * a[(k - j) * sa] * q[j];", "    }",
                    f"    q[k] = acc / (({R})k * a[0]);", "}"],
            "exp": [f"static void {p}_sf_exp({R} *q, const {R} *a, int sa, int k)", "{",
                    f"    {R} acc = {z};", "    int j;", "    if (k == 0) {", f"        q[0] = ({R})exp(a[0]);",
                    "        return;", "    }", "    for (j = 1; j <= k; ++j) {",
                    f"        acc = acc + ({R})j * a[j * sa] * q[k - j];", "    }", f"    q[k] = acc / ({R})k;", "}"],
            "log": [f"static void {p}_sf_log({R} *q, const {R} *a, int sa, int k)", "{",
                    f"    {R} acc = {z};", "    int j;", "    if (k == 0) {", f"        q[0] = ({R})log(a[0]);",
                    "        return;", "    }", "    for (j = 1; j < k; ++j) {",
                    f"        acc = acc + ({R})j * q[j] * a[(k - j) * sa];", "    }",
                    f"    q[k] = (a[k * sa] - acc / ({R})k) / a[0];", "}"],
            "sin": [f"static void {p}_sf_sin({R} *q, {R} *r, const {R} *a, int sa, int hyp, int k)", "{",
                    f"    {R} acs = {z}, acc = {z};", "    int j;", "    if (k == 0) {",
                    f"        q[0] = hyp ? ({R})sinh(a[0]) : ({R})sin(a[0]);",
                    f"        r[0] = hyp ? ({R})cosh(a[0]) : ({R})cos(a[0]);", "        return;", "    }",
                    "    for (j = 1; j <= k; ++j) {", f"        acs = acs + ({R})j * a[j * sa] * r[k - j];",
                    f"        acc = acc + ({R})j * a[j * sa] * q[k - j];", "    }", f"    q[k] = acs / ({R})k;",
                    f"    r[k] = hyp ? acc / ({R})k : -acc / ({R})k;", "}"],
            "tan": [f"static void {p}_sf_tan({R} *q, {R} *r, const {R} *a, int sa, int hyp, int k)", "{",
                    f"    {R} acc = {z};", "    int j;", "    if (k == 0) {",
                    f"        q[0] = hyp ? ({R})tanh(a[0]) : ({R})tan(a[0]);",
                    f"        r[0] = hyp ? {P}_R(1.0) - q[0] * q[0] : {P}_R(1.0) + q[0] * q[0];", "        return;",
                    "    }", "    for (j = 1; j <= k; ++j) {", f"        acc = acc + ({R})j * a[j * sa] * r[k - j];",
                    "    }", f"    q[k] = acc / ({R})k;", f"    acc = {z};", "    for (j = 0; j <= k; ++j) {",
                    "        acc = acc + q[j] * q[k - j];", "    }", "    r[k] = hyp ? -acc : acc;", "}"],
            "int": [f"static void {p}_sf_int({R} *q, const {R} *a, int sa, const {R} *w, int sw, int kind, int k)",
                    "{", f"    {R} acc = {z};", "    int j;", "    if (k == 0) {",
                    f"        q[0] = kind == 0 ? ({R})asin(a[0]) : kind == 1 ? ({R})acos(a[0]) : ({R})atan(a[0]);",
                    "        return;", "    }", "    for (j = 1; j <= k; ++j) {",
                    f"        acc = acc + ({R})j * a[j * sa] * w[(k - j) * sw];", "    }",
                    f"    q[k] = kind == 1 ? -acc / ({R})k : acc / ({R})k;", "}"],
            "atan2": [f"static void {p}_sf_atan2({R} *q, const {R} *y, int sy, const {R} *x, int sx, "
                      f"const {R} *pp, int sp, const {R} *nn, int sn, int k)", "{", f"    {R} acc = {z};",
                      "    int j;", "    if (k == 0) {", f"        q[0] = ({R})atan2(y[0], x[0]);", "        return;",
                      "    }", "    for (j = 1; j <= k; ++j) {",
                      f"        acc = acc + ({R})j * (y[j * sy] * pp[(k - j) * sp] - x[j * sx] * nn[(k - j) * sn]);",
                      "    }", f"    q[k] = acc / ({R})k;", "}"],
            "abs": [f"static void {p}_sf_abs({R} *q, const {R} *a, int sa, const {R} *b, int sb, int k)", "{",
                    f"    q[k] = a[0] < {z} ? -b[k * sb] : b[k * sb];", "    (void)sa;", "}"],
        }
        out = []
        for name in ("div", "pow", "exp", "log", "sin", "tan", "int", "atan2", "abs"):
            if name in used:
                out += [f"/* coefficient k of a series {name} (docs/exact.md) */"] + src[name] + [""]
        return "\n".join(out)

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
            # a shared primal phase is its rows function's (which may be unrolled)
            phases = series_live(k)[1:] if self.shared_primal(k) is not None else series_live(k)
            for st in sum(phases, []):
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
        arr, width = k.operands()[v.name]
        return [f"{arr}[(k + 1) * {self.width(k, arr, width)} + {self._dir(k, v.name)}{s.index}] = "
                f"{self._sop(k, s.src, 'k')} / ({self.real})(k + 1);"]

    def _local_phase(self, k: ir.SeriesKernel, order: str, ind: str) -> tuple[list[str], list[str]]:
        """A kernel with ``at``: each direction's series started in the kernel's own storage
        (zeroed, its initial values), and after its orders their values at t = at into the
        outputs, by Horner's rule as the procedures' horner (acc = acc t + coef[k], from M)."""
        P, head, tail = self.P, [], []
        for v in k.series:
            arr = k.local(v.name)
            if not arr:
                continue
            w = v.size // k.dirs
            head += [f"{ind}for (i = 0; i < ({order} + 1) * {w}; ++i) {{", f"{ind}    {arr}[i] = {P}_R(0.0);",
                     f"{ind}}}", f"{ind}for (i = 0; i < {w}; ++i) {{", f"{ind}    {arr}[i] = {v.init}[jd * {w} + i];",
                     f"{ind}}}"]
            tail += [f"{ind}for (i = 0; i < {w}; ++i) {{", f"{ind}    {self.real} acc = {P}_R(0.0);",
                     *(f"{ind}    acc = acc * {self.lit(k.at)} + {arr}[{j * w} + i];" for j in range(k.order, -1, -1)),
                     f"{ind}    {v.coef}[jd * {w} + i] = acc;", f"{ind}}}"]
        return head, tail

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
        if any(isinstance(s, (ir.Lin, ir.Mul, ir.Func)) for s in live) and not rows:
            nt = f"{P}_SERIES_NTEMPS" if k is self.program.series else str(max(1, k.rows))
            lines.append(f"    {self.real} s[{nt}][{order} + 1];")
            lines += [f"    {self.real} {k.local(v.name)}[({order} + 1) * {v.size // k.dirs}];"
                      for v in k.series if k.local(v.name)]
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
            if t.name not in skip and not k.local(t.name):
                lines += [f"    for (i = 0; i < {m1} * {self.width(k, t.name, t.shape[1])}; ++i) {{",
                          f"        {t.name}[i] = {P}_R(0.0);", "    }"]
        for v in k.series:
            if v.coef not in skip and not k.local(v.name):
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
            head, tail = self._local_phase(k, str(k.order), "        ")
            lines += [f"    for (jd = 0; jd < {k.dirs}; ++jd) {{", *head,
                      *self._unrolled_phase(k, *series_parts(k, True), "        "), *tail, "    }"]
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
                elif isinstance(st, ir.Func):
                    lines += [ind + line for line in self.s_func(k, st, str(order))]
                elif isinstance(st, ir.Rate):
                    v = rate[st.arg]
                    arr, width = k.operands()[v.name]
                    lines.append(f"{ind}{arr}[{(order + 1)} * {self.width(k, arr, width)} + "
                                 f"{self._dir(k, v.name)}{st.index}] = {op(st.src, order)} / ({R}){order + 1};")
                elif isinstance(st, ir.Store):
                    width = next(t.shape[1] for t in k.outputs if t.name == st.arg)
                    lines.append(f"{ind}{st.arg}[{order} * {self.width(k, st.arg, width)} + "
                                 f"{self._dir(k, st.arg)}{st.index}] = {op(st.src, order)};")
        return lines

    def series_function_form(self, k: ir.SeriesKernel) -> str:
        """`controller.series_form` (newton): unrolled, every kernel up to UNROLL_TERMS and a
        primal one up to PRIMAL_UNROLL_TERMS; auto, a primal kernel up to AUTO_UNROLL_TERMS;
        compact (and every other algorithm), none."""
        form = dict(self.program.settings).get("series_form", "compact")
        terms = self.series_terms(k)
        if form == "unrolled":
            return "unrolled" if terms <= (UNROLL_TERMS if k.dirs else PRIMAL_UNROLL_TERMS) else "compact"
        if form == "auto":
            return "unrolled" if not k.dirs and terms <= AUTO_UNROLL_TERMS else "compact"
        return "compact"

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
            head, tail = self._local_phase(k, order, "        ")
            lines += [f"    for (jd = 0; jd < {k.dirs}; ++jd) {{", *head, *orders(True, "        "), *tail, "    }"]
        lines.append("}")
        return "\n".join(line for line in lines if line != "") + (self._rows_wrapper(k, order) if rows else "")

    def setting_defines(self) -> list[str]:
        """`<NAME>_<KEY>` for every controller setting: a real in the cast macro, a count
        as a long, a choice as a string plus `<NAME>_<KEY>_<VALUE> 1` for #if."""
        from ..plan import TUNING
        out = []
        for key, v in self.program.settings:
            K = f"{self.P}_{key.upper()}"
            if key == TUNING[0][0]:
                out.append("/* Tuning constants of the Newton steps (named in algorithms/common.py). */")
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

    # procedure table ---------------------------------------------------------------
    def api(self) -> list:
        """The API's int functions (emit/api.py), for the header and the C++ wrapper."""
        return api_functions(self.program)

    def api_wrappers(self, declare: bool = False) -> str:
        """The C's thin wrappers at the spec's values (emit/api.py: the functions with
        `calls`), from their signatures: each forwards its arguments to the function it
        calls, with theta0 where that takes theta, the setting's macro where it takes a
        setting the wrapper fixes, NULL for an optional output it drops. ``declare``: the
        header's prototypes with their docs."""
        from .c_proc import _wrap, signature
        p, P = self.p, self.P
        api = {f.name: f for f in api_functions(self.program)}
        settings = dict(self.program.settings)
        out = []
        for f in api.values():
            if not f.calls:
                continue
            sig = signature(self, f.name, f.state, f.args)
            if declare:
                out += [self.comment(f.doc), sig + ";"]
                continue
            target = api[f.calls].args
            own = {a.var.name for a in f.args}
            args = ["c"] if f.state != "none" else []
            for a in target:
                name = a.var.name
                if name in own:
                    args.append(name)
                elif name == "theta":
                    args.append(f"{p}_theta0")
                elif a.intent == "in" and a.var.shape == () and name in settings:
                    args.append(f"{P}_{name.upper()}")
                elif a.intent != "in" and a.optional:
                    args.append("NULL")
                else:
                    raise EmitError(f"{p}: wrapper {f.name}: no value for {f.calls}'s argument {name}")
            out += [sig, "{", *_wrap(f"    return {p}_{f.calls}(", args, ", ", ");", 8), "}", ""]
        return "\n".join(out)

    def procedure_table(self) -> str:
        """`<name>_procedure`, `<name>_procedure_arg` and `<name>_controller_field`: the
        API's int functions, their arguments (emit/api.py) and the controller's fields as
        three const tables of numbers (no pointer, so they sit in .rodata) and one string of
        their names, read by three bounds-checked lookups; an FFI user builds every call and
        the struct from the library itself (cbuild.CModule does)."""
        p, P = self.p, self.P
        names, procs, args = [], [], []

        def name(text: str) -> int:   # its offset in the names string, each name once
            if text not in names:
                names.append(text)
            return sum(len(n) + 1 for n in names[:names.index(text)])

        for f in api_functions(self.program):
            procs.append(f"    {{{name(f.name)}, {len(args)}, {len(f.args)}, {API_STATES.index(f.state)}}},")
            for a in f.args:
                count = " * ".join(c_dim(P, d) for d in a.var.shape) or "1"
                kind = {"real": "r", "int": "i", "long": "l"}[a.var.dtype]
                args.append(f"    {{{name(a.var.name)}, {count}, '{kind.upper() if a.var.shape else kind}', "
                            f"'{a.intent[0]}', {int(a.optional)}}},")
        fields = [f"    {{{name(f.var.name)}, offsetof({p}_controller_t, {f.var.name}), {self.field_count(f)}, "
                  f"'{self.field_kind(f)}'}}," for f in self.program.state]
        if sum(len(n) + 1 for n in names) > 4095:   # C99's minimum string length
            raise EmitError(f"{p}: the procedure table's names exceed 4095 characters")
        text = [" ".join(f'"{n}\\0"' for n in names[i:i + 6]) for i in range(0, len(names), 6)]
        return "\n".join([
            "/* The procedure table (offsets into the names): name, first argument, count, state;",
            " * each argument's name, element count, kind, intent, optional; each field's name,",
            " * offset, element count, kind. */",
            f"static const char {p}_api_names[] =", *("    " + t for t in text[:-1]), f"    {text[-1]};",
            f"static const struct {{ int name, first, nargs, state; }} {p}_api_procs[{P}_NPROCEDURES] = {{",
            *procs, "};",
            f"static const struct {{ int name; size_t count; char kind, intent; int optional; }} {p}_api_args[] = {{",
            *(args or ["    {0, 0, 0, 0, 0},"]), "};",
            f"static const struct {{ int name; size_t offset, count; char kind; }} "
            f"{p}_api_fields[{P}_CONTROLLER_NFIELDS] = {{", *fields, "};", "",
            f"const char *{p}_controller_field(int i, size_t *offset, size_t *count, char *kind)", "{",
            f"    if (i < 0 || i >= {P}_CONTROLLER_NFIELDS) {{", "        return NULL;", "    }",
            f"    *offset = {p}_api_fields[i].offset;", f"    *count = {p}_api_fields[i].count;",
            f"    *kind = {p}_api_fields[i].kind;", f"    return {p}_api_names + {p}_api_fields[i].name;", "}", "",
            f"const char *{p}_procedure(int i, int *nargs, int *state)", "{",
            f"    if (i < 0 || i >= {P}_NPROCEDURES) {{", "        return NULL;", "    }",
            f"    *nargs = {p}_api_procs[i].nargs;", f"    *state = {p}_api_procs[i].state;",
            f"    return {p}_api_names + {p}_api_procs[i].name;", "}", "",
            f"const char *{p}_procedure_arg(int i, int j, size_t *count, char *kind, char *intent, int *optional)",
            "{", f"    int a;",
            f"    if (i < 0 || i >= {P}_NPROCEDURES || j < 0 || j >= {p}_api_procs[i].nargs) {{",
            "        return NULL;", "    }", f"    a = {p}_api_procs[i].first + j;",
            f"    *count = {p}_api_args[a].count;", f"    *kind = {p}_api_args[a].kind;",
            f"    *intent = {p}_api_args[a].intent;", f"    *optional = {p}_api_args[a].optional;",
            f"    return {p}_api_names + {p}_api_args[a].name;", "}"])

    def procedures(self, internal: bool = False) -> list["CProc"]:
        """The API's procedures, or (internal) the subroutines they invoke, callees first."""
        return [CProc(self, proc) for proc in self.program.procedures if proc.internal == internal]


# ---------------------------------------------------------------------------------------
# A conservative stack bound for controller_step, from the IR

# Per call frame on the deepest path: saved registers, return address, alignment and the
# frame's int/pointer scalars and spilled sub-expressions, in pointer-sized words.
# Cortex-M4F saves at most r4-r11, lr and s16-s31 (25 words); x86-64 at most six
# registers and the return address (7 words). 32 words cover either with room to spare.
STEP_FRAME_WORDS = 32


def step_stack(program: ir.Program) -> dict:
    """Terms of `<NAME>_STEP_STACK_BYTES` = reals * sizeof(real_t) + frames * words *
    sizeof(void *), a bound on the stack of `controller_step` and everything it calls.

    Read off the IR from controller_step down (algorithms/), per call site. A callee is
    the solver function (its working copy), a straight-line kernel (one slot per live
    temporary: every `const real_t tN` spilled, as at -O0), a series kernel (its
    temporaries' rows of coefficients and accumulator) or a subroutine. Calls are
    sequential, so a callee's frame is gone before the next call; but a compiler may inline
    any site (gcc inlines the 4 KB newton_series), whose arrays then stay in the caller's
    frame while the other sites run. Disjoint inlined scopes share slots (gcc's
    -fstack-reuse, clang's lifetime markers). So with `own` a function's real locals,
    `inl` = own + the largest `inl` of its sites (everything inlined) and
    `reals` = own + the largest of: one site's `reals`, or one site's `inl` plus another
    site's `reals`. `frames`: the deepest call chain. tools/embedded.py and
    tests/test_embedded.py measure the real figure (-fstack-usage along the call graph)
    and fail if it exceeds the bound."""
    m1 = program.series_order + 1
    pr = CPrinter(program)
    solver = pr.solve_size()

    def size(v) -> int:
        n = 1
        for d in v.shape:
            n *= program.dim(d)
        return n

    def site(op) -> tuple[int, int, int, bool] | None:
        """(inl, reals, depth: the callee's chain, series) of one op's callee, or None."""
        if isinstance(op, ir.Solve):   # the solver function's w, f, acc
            return solver * solver + 2, solver * solver + 2, 1, False
        if isinstance(op, ir.Invoke):
            return bound(program.procedure(op.proc))
        if not isinstance(op, ir.Call):
            return None
        k = program.kernel(op.kernel)
        if isinstance(k, ir.SeriesKernel):
            # (``at``: each direction series' own (M+1, w) storage and Horner's accumulator)
            n = max(1, k.rows) * m1 + 1 + sum(m1 * (v.size // k.dirs) + 1 for v in k.series if k.local(v.name))
            # -> series kernel -> memset or a Cauchy helper; a tangent calling its primal's
            # rows function is one deeper
            return n, n, 3 if pr.shared_primal(k) else 2, True
        n = sum(isinstance(s, ir.DEFS) for s in live_body(k.body, (ir.Store,)))
        return n, n, 1, False

    memo: dict = {}

    def bound(proc: ir.Procedure) -> tuple[int, int, int, bool]:
        if proc.name not in memo:
            own = sum(size(v) for v in proc.locals if v.dtype == "real")
            sites = [t for t in map(site, walk(proc.body)) if t is not None]
            inl = max((t[0] for t in sites), default=0)
            reals = max((t[1] for t in sites), default=0)
            for i, ti in enumerate(sites):
                for j, tj in enumerate(sites):
                    if i != j:
                        reals = max(reals, ti[0] + tj[1])
            memo[proc.name] = (own + inl, own + reals, max((1 + t[2] for t in sites), default=1),
                               any(t[3] for t in sites))
        return memo[proc.name]

    _, reals, depth, series = bound(program.procedure("controller_step"))
    # a series kernel's chain ends in memset: one frame to spare there
    return dict(reals=reals, frames=depth + 1 if series else depth, words=STEP_FRAME_WORDS)


def context(program: ir.Program) -> dict:
    pr = CPrinter(program)
    gold = selftest.golden(program)
    return dict(program=program, pr=pr, p=pr.p, P=pr.P, real=pr.real, header=header_lines(program),
                kernels=[k for k in program.kernels if isinstance(k, ir.Kernel)],
                api_kernels=[program.kernel(n) for n in ("F", "G", "M", "control", "descent")],
                series_kernels=called_series(program),
                procedures=pr.procedures(), subroutines=pr.procedures(internal=True), golden=gold, tol=gold["tol"],
                contraction_max=gold["contraction_max"], max_float_factor=gold["max_float_factor"],
                precision=gold["precision"],
                ntemps=max(1, program.series.rows), step_stack=step_stack(program),
                step_flops=cost.step_flops(program),
                workspace=sum(program.size(f.var) for f in program.state if f.var.name.startswith("work_")),
                preview=any(p.name == "controller_step_preview" for p in program.procedures),
                libm=uses_libm(program), exact=program.taylor_order == 0)


def uses_libm(program: ir.Program) -> bool:
    """The exact model, or a function statement anywhere (the state constraints' smooth
    penalty on the Taylor path, docs/constraints.md): the build links -lm."""
    if program.taylor_order == 0:
        return True
    for k in program.kernels + (program.series,):
        for st in tuple(getattr(k, "body", ())) + tuple(getattr(k, "final", ())) + tuple(getattr(k, "dbody", ())):
            if isinstance(st, ir.Func):
                return True
    return False


TARGET = Target("c", context, (
    ("c/header.h.j2", "c/{name}.h"),
    ("c/source.c.j2", "c/{name}.c"),
    ("c/wrapper.hpp.j2", "c/{name}.hpp"),
    ("c/test.c.j2", "c/test_{name}.c"),
    ("c/Makefile.j2", "c/Makefile"),
    ("c/CMakeLists.txt.j2", "c/CMakeLists.txt"),
    ("c/README.md.j2", "c/README.md"),
), finish=(("c/source.c.j2", lambda text, program: c_names.shorten(text, program.name, program.name.upper())),))
