"""SymPy polynomial -> elementary operations of the IR (the Taylor-integrator way).

A polynomial is cut into affine combinations (`ir.Lin`) and binary products (`ir.Mul`);
powers become products by repeated squaring. Every sub-expression is lowered once and
reused (hash-consing on SymPy's structural equality: this is the common-subexpression
elimination), and products are built left to right over SymPy's canonical factor order
so monomials that share a prefix share its product. In a series kernel a product is a
Cauchy product, O(k) at order k, so the cost of the recurrences is O(M^2) times the
number of products, never the blow-up of expanding the coefficients symbolically.
"""

from __future__ import annotations

import sympy as sp

from . import ir
from .errors import DerivationError


def _real(c: sp.Expr) -> float:
    return float(c)


class Builder:
    """Accumulates statements; `operand(expr)` lowers an expression and returns where it lives.

    ``series=True`` builds the body of a SeriesKernel: numbers then have to become
    constant series (a Lin with no terms), because Cauchy products act on series.
    """

    def __init__(self, leaves: dict[sp.Symbol, ir.Operand], *, series: bool = False,
                 coefficients=None, functions: bool = True):
        self.leaves = dict(leaves)
        self.functions = functions  # False: + - * / and integer powers only (set_parameters, no libm)
        self.series = series
        self.coefficients = coefficients  # a Coefficients (program.py): runtime-parameter slots
        self.stmts: list[ir.Stmt] = []
        self.ntemps = 0
        self._memo: dict[sp.Expr, ir.Operand] = {}
        self._products: dict[tuple, ir.Operand] = {}

    # -- statements -------------------------------------------------------------------
    def _new(self) -> int:
        self.ntemps += 1
        return self.ntemps - 1

    def lin(self, const: float, terms: list[tuple[float, ir.Operand]]) -> ir.Operand:
        merged: dict[ir.Operand, float] = {}
        for coef, op in terms:
            if isinstance(op, ir.Const):  # only in scalar mode
                const += coef * op.value
                continue
            merged[op] = merged.get(op, 0.0) + coef
        kept = tuple((c, op) for op, c in merged.items() if c != 0.0)
        if not self.series and not kept:
            return ir.Const(const)
        if const == 0.0 and len(kept) == 1 and kept[0][0] == 1.0:
            return kept[0][1]
        key = ("lin", const, kept)
        if key not in self._products:
            dst = self._new()
            self.stmts.append(ir.Lin(dst, const, kept))
            self._products[key] = ir.Temp(dst)
        return self._products[key]

    def mul(self, a: ir.Operand, b: ir.Operand) -> ir.Operand:
        if isinstance(a, ir.Const):
            return self.lin(0.0, [(a.value, b)])
        if isinstance(b, ir.Const):
            return self.lin(0.0, [(b.value, a)])
        key = ("mul",) + tuple(sorted((a, b), key=repr))
        if key not in self._products:
            dst = self._new()
            self.stmts.append(ir.Mul(dst, a, b))
            self._products[key] = ir.Temp(dst)
        return self._products[key]

    # -- lowering ---------------------------------------------------------------------
    def define(self, symbol: sp.Symbol, expr: sp.Expr) -> ir.Operand:
        """Lower `expr` and let later expressions refer to it as `symbol` (staged lowering)."""
        op = self.operand(expr)
        self.leaves[symbol] = op
        return op

    def div(self, a: ir.Operand, b: ir.Operand) -> ir.Operand:
        key = ("div", a, b)
        if key not in self._products:
            dst = self._new()
            self.stmts.append(ir.Div(dst, a, b))
            self._products[key] = ir.Temp(dst)
        return self._products[key]

    def func(self, kind: str, args: tuple, c: float = 0.0, aux: bool = False) -> tuple[ir.Operand, ...]:
        """A function statement (hash-consed): its value, and its companion with ``aux``."""
        key = ("func", kind, c) + tuple(args)
        if not self.functions and kind != "div":
            raise DerivationError(f"{kind} is an elementary function (libm)")
        if key not in self._products:
            dst = self._new()
            second = self._new() if aux else None
            self.stmts.append(ir.Func(kind, dst, tuple(args), second, c))
            self._products[key] = (ir.Temp(dst),) + ((ir.Temp(second),) if aux else ())
        return self._products[key]

    def _quotient(self, num: ir.Operand, den: ir.Operand) -> ir.Operand:
        return self.func("div", (num, den))[0]

    def _function(self, expr: sp.Expr) -> ir.Operand:
        """An elementary function of the exact model (docs/exact.md): a libm call in a
        straight-line kernel, a Taylor-mode recurrence in a series kernel."""
        name = FUNCTIONS.get(expr.func)
        if name is None:
            raise DerivationError(f"the power-series recurrences cannot take the term {expr}")
        args = [self.operand(a) for a in expr.args]
        if not self.series:
            if any(isinstance(a, ir.Const) for a in args):  # (numbers are folded before)
                raise DerivationError(f"internal: constant argument in {expr}")
            return self.func(name, tuple(args))[0]
        if name in ("sin", "cos"):
            return self.func("sin", (args[0],), aux=True)[name == "cos"]
        if name in ("sinh", "cosh"):
            return self.func("sinh", (args[0],), aux=True)[name == "cosh"]
        if name in ("tan", "tanh"):
            return self.func(name, (args[0],), aux=True)[0]
        if name in ("asin", "acos"):
            w = self.operand(sp.Pow(1 - expr.args[0] ** 2, sp.Rational(-1, 2)))
            return self.func(name, (args[0], w))[0]
        if name == "atan":
            w = self.operand(1 / (1 + expr.args[0] ** 2))
            return self.func(name, (args[0], w))[0]
        if name == "atan2":
            y, x = expr.args
            r2 = x ** 2 + y ** 2
            P, N = self.operand(x / r2), self.operand(y / r2)
            return self.func(name, (args[0], args[1], P, N))[0]
        if name == "abs":
            return self.func(name, (args[0], args[0]))[0]
        return self.func(name, tuple(args))[0]

    def operand(self, expr: sp.Expr) -> ir.Operand:
        if self.coefficients is not None:
            expr = self.coefficients.split(expr)
        if expr in self._memo:
            return self._memo[expr]
        op = self._lower(expr)
        self._memo[expr] = op
        return op

    def _lower(self, expr: sp.Expr) -> ir.Operand:
        if expr.is_number and not expr.is_Number:  # pi, sqrt(3), ...: a constant (x-bar = pi)
            expr = sp.Float(sp.N(expr, 30), 17)
        if expr.is_Number:
            return self.lin(_real(expr), []) if self.series else ir.Const(_real(expr))
        if expr.is_Symbol:
            if self.coefficients is not None and expr in self.coefficients.index:
                return ir.Elem(ir.THETA, self.coefficients.index[expr])
            if expr not in self.leaves:
                raise DerivationError(f"internal: symbol {expr} has no value in this kernel")
            return self.leaves[expr]
        if expr.is_Add:
            const, terms = 0.0, []
            for arg in expr.args:
                coef, rest = arg.as_coeff_Mul()
                if rest == 1:
                    const += _real(coef)
                else:
                    terms.append((_real(coef), self.operand(rest)))
            return self.lin(const, terms)
        if expr.is_Mul:
            coef, rest = expr.as_coeff_Mul()
            if coef != 1:
                return self.lin(0.0, [(_real(coef), self.operand(rest))])
            factors = rest.args
            if self.series:  # the exact model: a/b as one quotient recurrence
                den = [f for f in factors if f.is_Pow and f.exp.is_Integer and f.exp < 0]
                if den:
                    num = [f for f in factors if f not in den]
                    top = self.operand(sp.Mul(*num)) if num else self.lin(1.0, [])
                    return self._quotient(top, self.operand(sp.Mul(*(f.base ** -f.exp for f in den))))
            acc = self.operand(factors[0])
            for i in range(1, len(factors)):
                prefix = sp.Mul(*factors[: i + 1], evaluate=False)
                if prefix in self._memo:
                    acc = self._memo[prefix]
                else:
                    acc = self.mul(acc, self.operand(factors[i]))
                    self._memo[prefix] = acc
            return acc
        if expr.is_Pow and expr.exp.is_Integer and expr.exp >= 2:
            e = int(expr.exp)
            half = self.operand(sp.Pow(expr.base, e // 2))
            sq = self.mul(half, half)
            return self.mul(sq, self.operand(expr.base)) if e % 2 else sq
        if expr.is_Pow and expr.exp.is_Integer and expr.exp < 0 and not self.series:
            # the parameter kernel (a rational function of the runtime parameters), a
            # quotient of the exact model at a point
            return self.div(ir.Const(1.0), self.operand(sp.Pow(expr.base, -expr.exp)))
        if expr.is_Pow and expr.exp.is_Integer and expr.exp < 0:
            return self._quotient(self.lin(1.0, []), self.operand(sp.Pow(expr.base, -expr.exp)))
        if expr.is_Pow and expr.exp.is_number and expr.exp.is_real:
            c = _real(expr.exp)
            if c == 0.5:
                return self.func("sqrt", (self.operand(expr.base),))[0]
            return self.func("pow", (self.operand(expr.base),), c=c)[0]
        if expr.is_Pow and expr.base.is_number and expr.base.is_positive:  # b**y = exp(y log b)
            return self.operand(sp.exp(expr.exp * sp.log(expr.base)))
        if isinstance(expr, sp.sign):
            # d|a|/dx (the exact model's costate): sign(a) = |a|/a, a of one sign
            return self.operand(sp.Abs(expr.args[0]) / expr.args[0])
        if isinstance(expr, sp.Function):
            return self._function(expr)
        raise DerivationError(f"not a polynomial after the Taylor step: {expr}")


FUNCTIONS = {sp.sin: "sin", sp.cos: "cos", sp.tan: "tan", sp.exp: "exp", sp.log: "log", sp.sinh: "sinh",
             sp.cosh: "cosh", sp.tanh: "tanh", sp.asin: "asin", sp.acos: "acos", sp.atan: "atan",
             sp.atan2: "atan2", sp.Abs: "abs"}
