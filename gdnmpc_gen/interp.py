"""Executable reference semantics of the IR, in numpy.

Every emitter is tested against this: if the C or Python output disagrees with
`run`, the emitter is wrong (the IR itself is tested against SymPy and CasADi).
"""

from __future__ import annotations

import numpy as np

from . import ir


def _value(op: ir.Operand, temps: list, arrays: dict):
    if isinstance(op, ir.Const):
        return op.value
    if isinstance(op, ir.Temp):
        return temps[op.id]
    return arrays[op.arg][op.index]


def run_kernel(kernel: ir.Kernel, **inputs) -> dict[str, np.ndarray]:
    arrays = {t.name: np.asarray(inputs[t.name], dtype=float).reshape(-1) for t in kernel.inputs}
    outputs = {t.name: np.full(t.size, np.nan) for t in kernel.outputs}
    temps: list = [None] * kernel.ntemps
    for s in kernel.body:
        if isinstance(s, ir.Lin):
            acc = s.const
            for coef, src in s.terms:
                acc = acc + coef * _value(src, temps, arrays)
            temps[s.dst] = acc
        elif isinstance(s, ir.Mul):
            temps[s.dst] = _value(s.a, temps, arrays) * _value(s.b, temps, arrays)
        elif isinstance(s, ir.Store):
            outputs[s.arg][s.index] = _value(s.src, temps, arrays)
        else:
            raise TypeError(f"{type(s).__name__} is not allowed in a straight-line kernel")
    return {t.name: outputs[t.name].reshape(t.shape) for t in kernel.outputs}


def run_series(kernel: ir.SeriesKernel, x0, lam0) -> dict[str, np.ndarray]:
    """Coefficients a (M+1, NX), b (M+1, NX), c (M+1, NU)."""
    M, nx, nu = kernel.order, kernel.nx, kernel.nu
    a = np.zeros((M + 1, nx))
    b = np.zeros((M + 1, nx))
    c = np.zeros((M + 1, nu))
    a[0] = np.asarray(x0, dtype=float)
    b[0] = np.asarray(lam0, dtype=float)
    states = {"x": a, "lam": b}
    temps = np.zeros((kernel.ntemps, M + 1))

    def coeffs(op: ir.Operand) -> np.ndarray:
        if isinstance(op, ir.Temp):
            return temps[op.id]
        if isinstance(op, ir.Elem):
            return states[op.arg][:, op.index]
        raise TypeError("constants in a series kernel live in Lin.const")

    for k in range(M + 1):
        for s in (kernel.body if k < M else kernel.final):
            if isinstance(s, ir.Lin):
                acc = s.const if k == 0 else 0.0
                for coef, src in s.terms:
                    acc += coef * coeffs(src)[k]
                temps[s.dst, k] = acc
            elif isinstance(s, ir.Mul):
                temps[s.dst, k] = float(np.dot(coeffs(s.a)[: k + 1], coeffs(s.b)[k::-1]))
            elif isinstance(s, ir.Rate):
                if k < M:
                    states[s.arg][k + 1, s.index] = coeffs(s.src)[k] / (k + 1)
            elif isinstance(s, ir.Store):
                c[k, s.index] = coeffs(s.src)[k]
    return {"a": a, "b": b, "c": c}


def evaluate_series(coef: np.ndarray, t: float) -> np.ndarray:
    """sum_k coef[k] t^k by Horner's rule, row-wise."""
    acc = np.zeros(coef.shape[1:])
    for row in coef[::-1]:
        acc = acc * t + row
    return acc
