"""C99 printer: IR kernels -> function bodies, plus the self-test's golden vectors.

Straight-line kernels become `const` locals (dead ones dropped, unused arguments voided,
so `-Wall -Wextra -Werror` holds for any program); the series kernel becomes one compact
loop over the order k (heyoka's compact mode) with the temporaries' coefficients in a
local array, so code size does not grow with M.
"""

from __future__ import annotations

import math

import numpy as np

from .. import interp, ir
from ..errors import EmitError, SpecError
from . import Target, float_literal, header_lines, lin_expr, live_body, series_parts, used_args


class CPrinter:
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

    def signature(self, k: ir.Kernel) -> str:
        r = f"{self.P}_RESTRICT"
        args = [f"const {self.real} *{r} {t.name}" for t in k.inputs]
        args += [f"{self.real} *{r} {t.name}" for t in k.outputs]
        return f"void {self.p}_{k.name}({', '.join(args)})"

    def kernel_body(self, k: ir.Kernel, indent: str = "    ") -> str:
        stmts = live_body(k.body, (ir.Store,))
        used = used_args(stmts)
        lines = [f"(void){t.name};" for t in k.inputs if t.name not in used]
        for s in stmts:
            if isinstance(s, ir.Lin):
                lines.append(f"const {self.real} t{s.dst} = {lin_expr(s, self._op, self.lit)};")
            elif isinstance(s, ir.Mul):
                lines.append(f"const {self.real} t{s.dst} = {self._op(s.a)} * {self._op(s.b)};")
            elif isinstance(s, ir.Store):
                lines.append(f"{s.arg}[{s.index}] = {self._op(s.src)};")
            else:
                raise EmitError(f"kernel {k.name}: {type(s).__name__} in a straight-line kernel")
        return "\n".join(indent + line for line in lines)

    # series kernel ----------------------------------------------------------------------
    def _sop(self, op: ir.Operand, idx: str) -> str:
        if isinstance(op, ir.Temp):
            return f"s[{op.id}][{idx}]"
        if isinstance(op, ir.Elem) and op.arg in ("x", "lam"):
            arr = "a" if op.arg == "x" else "b"
            return f"{arr}[({idx}) * {self.P}_NX + {op.index}]"
        raise EmitError(f"series kernel: operand {op} (constants belong in Lin.const, "
                        "inputs are the series x and lam)")

    def series_live(self) -> list:
        return live_body(self.program.series.body, (ir.Store, ir.Rate))

    def series_uses(self) -> dict:
        stmts = self.series_live()
        return {"temps": any(isinstance(s, (ir.Lin, ir.Mul)) for s in stmts),
                "mul": any(isinstance(s, ir.Mul) for s in stmts)}

    def series_stmts(self, part: str, indent: str) -> str:
        """`part` is "first" or "rest" (see emit.series_parts)."""
        stmts = series_parts(self.program.series)[part == "rest"]
        P, lines = self.P, []
        for s in stmts:
            if isinstance(s, ir.Lin):
                const = None
                if s.const != 0.0:
                    const = f"(k == 0 ? {self.lit(s.const)} : {P}_R(0.0))"
                expr = lin_expr(s, lambda o: self._sop(o, "k"), self.lit, const)
                lines.append(f"s[{s.dst}][k] = {expr};")
            elif isinstance(s, ir.Mul):
                lines += ["{",
                          f"    {self.real} acc = {P}_R(0.0);",
                          "    for (j = 0; j <= k; ++j) {",
                          f"        acc += {self._sop(s.a, 'j')} * {self._sop(s.b, 'k - j')};",
                          "    }",
                          f"    s[{s.dst}][k] = acc;",
                          "}"]
            elif isinstance(s, ir.Rate):
                arr = "a" if s.arg == "x" else "b"
                lines.append(f"{arr}[(k + 1) * {P}_NX + {s.index}] = "
                             f"{self._sop(s.src, 'k')} / ({self.real})(k + 1);")
            elif isinstance(s, ir.Store):
                lines.append(f"c[k * {P}_NU + {s.index}] = {self._sop(s.src, 'k')};")
        return "\n".join(indent + line for line in lines)


# ---------------------------------------------------------------------------------------
# Golden vectors for the self-test, computed by the IR interpreter at compile time


def _kernel(program: ir.Program, name: str, **inputs) -> np.ndarray:
    k = program.kernel(name)
    return interp.run_kernel(k, **inputs)[k.outputs[0].name].reshape(-1)


def reference_step(program: ir.Program, state: dict, x_meas, x_ref) -> np.ndarray:
    """Controller.step semantics on the interpreter (mutates `state`)."""
    x_o = state["x_prev"] if state["started"] else x_meas
    lam = state["lam"] + state["step_size"] * _kernel(program, "descent", x_o=x_o, x_f=x_meas,
                                                      x_ref=x_ref)
    if program.algorithm == "series":
        c = interp.run_series(program.series, x_meas, lam)["c"]
        w = c / np.arange(1, c.shape[0] + 1)[:, None]
        u = interp.evaluate_series(w, program.sample_time)
        state["coef"] = c
    else:
        u = _kernel(program, "control", x=x_meas, lam=lam)
    state.update(lam=lam, x_prev=np.array(x_meas, dtype=float), started=True, u=u)
    return u


def reference_offline(program: ir.Program, x0, x_target, lam_start, step_size, tolerance,
                      max_iterations) -> tuple[int, np.ndarray, int]:
    status, lam, it, _ = _offline_iterates(program, x0, x_target, lam_start, step_size, tolerance,
                                           max_iterations)
    return status, lam, it


def _offline_iterates(program, x0, x_target, lam_start, step_size, tolerance, max_iterations):
    """Algorithm 1 on the interpreter: (status, last lam, iterations, |d| of every iterate)."""
    lam = np.array(lam_start, dtype=float)
    norms = []
    for it in range(max_iterations):
        a = interp.run_series(program.series, x0, lam)
        xf = interp.evaluate_series(a["a"], program.sample_time)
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
    x_target = single(interp.evaluate_series(interp.run_series(program.series, x0, lam_star)["a"],
                                             program.sample_time))
    interp.run_series(program.series, x0, lam_start)  # an overflow here is the model's, not the step's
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
        a = interp.run_series(program.series, x0, lam_start)["a"]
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
    status, lam, it = reference_offline(program, x0, x_target, lam_start, step, 0.0,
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
        ser = interp.run_series(program.series, x, lam)
        cases.append(dict(
            x=x, lam=lam, x_f=xf, x_ref=xr, t=t,
            f=_kernel(program, "F", x=x), g=_kernel(program, "G", x=x), m=_kernel(program, "M", x=x),
            u=_kernel(program, "control", x=x, lam=lam),
            d=_kernel(program, "descent", x_o=x, x_f=xf, x_ref=xr),
            a=ser["a"], b=ser["b"], c=ser["c"],
            sx=interp.evaluate_series(ser["a"], t), slam=interp.evaluate_series(ser["b"], t)))
    lam0 = single(rng.uniform(-0.1, 0.1, nx))
    state = dict(lam=lam0.copy(), started=False, step_size=program.step_size)
    steps = []
    for _ in range(3):
        xm, xr = vec(), vec()
        where[0] = f"controller_step at the sampled measurement x = {_short(xm)}"
        u = reference_step(program, state, xm, xr)
        at = None
        if program.algorithm == "series":
            at = interp.evaluate_series(state["coef"], 0.5 * program.sample_time)
        steps.append(dict(x_meas=xm, x_ref=xr, u=u, lam=state["lam"].copy(), input_at=at))
    offline = golden_offline(program, rng, where)
    return dict(cases=cases, lam0=lam0, steps=steps, offline=offline)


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

    It mirrors the call tree of source.c.j2's controller_step. `reals` sums, over every
    function in that tree (so it holds even when the compiler inlines them all into one
    frame without sharing slots), its arrays and one slot per live temporary of a
    straight-line kernel (every `const real_t tN` spilled, as at -O0). `frames` is the
    depth of the deepest call chain, each frame allowed STEP_FRAME_WORDS words.
    tools/embedded.py and tests/test_embedded.py measure the real figure (-fstack-usage
    along the call graph) and fail if it exceeds the bound."""
    nx, nu, m1 = program.nx, program.nu, program.series_order + 1

    def temps(name: str) -> int:
        return sum(isinstance(s, (ir.Lin, ir.Mul))
                   for s in live_body(program.kernel(name).body, (ir.Store,)))

    reals = 2 * nx + nu + temps("descent")          # d, lam_new, u_new; descent's temporaries
    if program.algorithm == "series":
        reals += m1 * nu + 1                         # coef and the mean's accumulator
        reals += 2 * m1 * nx                         # input_coefficients: a, b
        reals += max(1, program.series.ntemps) * m1 + 1  # series kernel: s, Cauchy accumulator
        frames = 4                                   # step -> input_coefficients -> kernel -> memset
    else:
        reals += temps("control")
        frames = 2                                   # step -> descent or control
    return dict(reals=reals, frames=frames, words=STEP_FRAME_WORDS)


def context(program: ir.Program) -> dict:
    pr = CPrinter(program)
    return dict(program=program, pr=pr, p=pr.p, P=pr.P, real=pr.real, header=header_lines(program),
                kernels=[program.kernel(n) for n in ("F", "G", "M", "control", "descent")],
                golden=golden(program), series_uses=pr.series_uses(),
                ntemps=max(1, program.series.ntemps), step_stack=step_stack(program))


TARGET = Target("c", context, (
    ("c/header.h.j2", "c/{name}.h"),
    ("c/source.c.j2", "c/{name}.c"),
    ("c/wrapper.hpp.j2", "c/{name}.hpp"),
    ("c/test.c.j2", "c/test_{name}.c"),
    ("c/Makefile.j2", "c/Makefile"),
    ("c/CMakeLists.txt.j2", "c/CMakeLists.txt"),
    ("c/README.md.j2", "c/README.md"),
))
