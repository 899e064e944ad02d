"""Pontryagin's equations (6)-(7) of the Taylor model, derived from the Hamiltonian.

H(x, lam, u) = 1/2 (x^T Q x + u^T R u) + lam^T (F~(x) + G~(x) u).

* u* solves dH/du = R u + G~^T lam = 0. H is quadratic in u, so u* = -R^-1 (dH/du at u=0),
  read off the derivative rather than written down (eq. 5).
* xdot = dH/dlam = F~ + G~ u.
* lamdot = -dH/dx, differentiated with u held fixed and evaluated at u = u*. Since
  dH/du = 0 there, this equals the total derivative of H(x, u*(x, lam), lam) (envelope
  theorem), and it keeps the costate equation as a sum of products of small pieces
  (lam_k u_j dG_kj/dx_i) instead of the expanded form of eq. (4), which is what makes the
  power-series recurrences cheap.

The descent direction of Algorithms 1-3, with the paper's two slips corrected (see
docs/api.md section 5): eq. (3) gives d(xdot)/d(lam) = -M with M = G~ R^-1 G~^T
(not G^T R^-1 G as eq. (12) prints), so over a short interval dx_f/dlam_o ~ -Ts M and
grad J ~ -2 Ts M Q_f (x_f - x_ref). Descent is therefore lam <- lam + mu d with
d = M(x_o) Q_f (x_f - x_ref), the constant 2 Ts folded into mu.
"""

from __future__ import annotations

from dataclasses import dataclass

import sympy as sp

from .model import Model, costate_symbols, input_symbols, state_symbols
from .taylor import numeric


@dataclass(frozen=True)
class PMP:
    x: tuple[sp.Symbol, ...]
    lam: tuple[sp.Symbol, ...]
    u: tuple[sp.Symbol, ...]
    F: sp.ImmutableMatrix        # F~ (n, 1)
    G: sp.ImmutableMatrix        # G~ (n, m)
    Q: sp.ImmutableMatrix
    R_inv: sp.ImmutableMatrix
    Q_f: sp.ImmutableMatrix
    H: sp.Expr
    GT_lam: tuple[sp.Expr, ...]  # G~^T lam = dH/du at u = 0
    u_star: tuple[sp.Expr, ...]  # in x, lam
    xdot: tuple[sp.Expr, ...]    # in x, u
    lamdot: tuple[sp.Expr, ...]  # in x, lam, u

    def closed(self) -> tuple[tuple[sp.Expr, ...], tuple[sp.Expr, ...]]:
        """xdot, lamdot with u = u* substituted: eqs. (6)-(7) in x and lam only."""
        sub = dict(zip(self.u, self.u_star))
        return (tuple(e.xreplace(sub) for e in self.xdot), tuple(e.xreplace(sub) for e in self.lamdot))

    def M(self) -> sp.ImmutableMatrix:
        """M(x) = G~ R^-1 G~^T (n x n), the matrix eq. (11) describes."""
        return sp.ImmutableMatrix(self.G * self.R_inv * self.G.T)


def derive(model: Model, F: sp.ImmutableMatrix, G: sp.ImmutableMatrix) -> PMP:
    n, m = model.nx, model.nu
    x, lam, u = state_symbols(n), costate_symbols(n), input_symbols(m)
    X, L, U = sp.Matrix(x), sp.Matrix(lam), sp.Matrix(u)
    # weights as exact rationals or Floats (cost.Q: [pi, sqrt(2)] is allowed; see taylor.numeric)
    Q, R = sp.Matrix(model.Q).applyfunc(numeric), sp.Matrix(model.R).applyfunc(numeric)
    H = (sp.Rational(1, 2) * (X.T * Q * X + U.T * R * U) + L.T * (F + G * U))[0, 0]

    dH_du = [sp.diff(H, uj) for uj in u]
    at_zero = {uj: sp.Integer(0) for uj in u}  # a plain 0 would come back as a Python int
    GT_lam = tuple(d.xreplace(at_zero) for d in dH_du)
    hess = sp.Matrix(m, m, lambda i, j: sp.diff(dH_du[i], u[j]))
    if hess != R:  # H must be quadratic in u with Hessian R: a derivation bug otherwise
        raise AssertionError("d2H/du2 != R")
    R_inv = sp.ImmutableMatrix(R.inv().applyfunc(numeric))
    u_star = tuple(-sum((R_inv[j, l] * GT_lam[l] for l in range(m)), sp.Integer(0)) for j in range(m))
    xdot = tuple(sp.diff(H, li) for li in lam)
    lamdot = tuple(-sp.diff(H, xi) for xi in x)
    return PMP(x=x, lam=lam, u=u, F=sp.ImmutableMatrix(F), G=sp.ImmutableMatrix(G),
               Q=sp.ImmutableMatrix(Q), R_inv=R_inv, Q_f=sp.ImmutableMatrix(model.Q_f).applyfunc(numeric), H=H,
               GT_lam=GT_lam, u_star=u_star, xdot=xdot, lamdot=lamdot)


def safe_step_size(model: Model) -> float:
    """1/(Ts lambda_max(M Q_f M)) at x-bar: the largest mu whose descent step cannot
    overshoot on the linearised map x_f ~ x_o - Ts M lam (the iteration matrix is
    I - mu Ts M Q_f M; beyond twice this Algorithm 1 diverges). inf when no input acts."""
    import numpy as np

    if model.runtime:  # at the spec's values of the runtime parameters
        model = model.at()
    at = dict(zip(model.x, model.x_bar))
    num = lambda A: np.array(sp.N(A, 20).tolist(), dtype=float)  # noqa: E731
    G = num(model.G.subs(at))
    M = G @ np.linalg.inv(num(model.R)) @ G.T
    lam_max = float(np.max(np.linalg.eigvalsh(M @ num(model.Q_f) @ M)))
    return 1.0 / (float(model.controller.sample_time) * lam_max) if lam_max > 0 else float("inf")


# ---------------------------------------------------------------------------------------
# The tracking OCP of algorithm newton (docs/newton.md); Algorithms 1-3 keep the paper's cost.


@dataclass(frozen=True)
class Tracking:
    """H = 1/2 (x - r)^T Q (x - r) + 1/2 (u - u_ref)^T R (u - u_ref) + lam^T (F~ + G~ u),
    with the reference r and the input offset u_ref symbols (kernel inputs, so one kernel
    serves every reference). u* = u_ref - R^-1 G~^T lam; lamdot = -dH/dx at u fixed, then
    u = u* (envelope theorem, as `derive`)."""
    x: tuple[sp.Symbol, ...]
    lam: tuple[sp.Symbol, ...]
    u: tuple[sp.Symbol, ...]
    r: tuple[sp.Symbol, ...]
    u_ref: tuple[sp.Symbol, ...]
    G: sp.ImmutableMatrix
    Q: sp.ImmutableMatrix
    R_inv: sp.ImmutableMatrix
    Q_f: sp.ImmutableMatrix
    H: sp.Expr
    GT_lam: tuple[sp.Expr, ...]
    u_star: tuple[sp.Expr, ...]  # in x, lam, u_ref
    xdot: tuple[sp.Expr, ...]    # in x, u
    lamdot: tuple[sp.Expr, ...]  # in x, lam, u, r
    # the path constraints' multiplier shifts m_i (constraints.multipliers; kernel input mb)
    mult: tuple[sp.Symbol, ...] = ()


def derive_tracking(model: Model, F: sp.ImmutableMatrix, G: sp.ImmutableMatrix) -> Tracking:
    n, m = model.nx, model.nu
    x, lam, u = state_symbols(n), costate_symbols(n), input_symbols(m)
    r = tuple(sp.Symbol(f"r{i}", real=True) for i in range(n))
    ur = tuple(sp.Symbol(f"ur{j}", real=True) for j in range(m))
    X, L, U, Rv, Uv = sp.Matrix(x), sp.Matrix(lam), sp.Matrix(u), sp.Matrix(r), sp.Matrix(ur)
    Q, R = sp.Matrix(model.Q), sp.Matrix(model.R)
    E, D = X - Rv, U - Uv
    H = (sp.Rational(1, 2) * (E.T * Q * E + D.T * R * D) + L.T * (F + G * U))[0, 0]
    R_inv = sp.ImmutableMatrix(R.inv())
    GT_lam = tuple((G.T * L)[j] for j in range(m))
    u_star = tuple(ur[j] - sum((R_inv[j, l] * GT_lam[l] for l in range(m)), sp.Integer(0))
                   for j in range(m))
    dH_du = [sp.expand(sp.diff(H, uj)) for uj in u]
    # the exact model's costate: the derivative as SymPy writes it (products of shared
    # pieces the lowering hash-conses), never expanded (docs/exact.md)
    expand = (lambda e: e) if model.exact else sp.expand
    at_star = dict(zip(u, u_star))
    if any(sp.expand(d.xreplace(at_star)) != 0 for d in dH_du):  # a derivation bug otherwise
        raise AssertionError("dH/du != 0 at u*")
    xdot = tuple(sp.diff(H, li) for li in lam)
    # -dH/dx with the quadratic term written Q (x - r) unexpanded in r, so r enters the
    # recurrences only through sums (kernel parameters are constant series in a Lin)
    lamdot = tuple(sp.expand(-(Q * E)[i]) - expand(sp.diff((L.T * (F + G * U))[0, 0], x[i]))
                   for i in range(n))
    sc = model.state_constraints
    mult: tuple = ()
    if sc is not None and sc.path:
        if sc.multipliers:
            mult = tuple(sp.Symbol(f"m{i}", real=True) for i in range(len(sc.path)))
        P, grad = penalty(sc, sc.path, x, mult or None)
        H = H + P
        lamdot = tuple(l - g for l, g in zip(lamdot, grad))
    return Tracking(x=x, lam=lam, u=u, r=r, u_ref=ur, G=sp.ImmutableMatrix(G),
                    Q=sp.ImmutableMatrix(Q), R_inv=R_inv, Q_f=sp.ImmutableMatrix(model.Q_f), H=H,
                    GT_lam=GT_lam, u_star=u_star, xdot=xdot, lamdot=lamdot, mult=mult)


def penalty(sc, hs, x, shifts=None) -> tuple[sp.Expr, tuple[sp.Expr, ...]]:
    """The smoothed exact penalty sum rho softplus_beta(h), softplus_beta(h) = log(1 +
    exp(beta h)) / beta, of the constraints `hs`, and its gradient in x, rho sigma(beta h)
    dh/dx, the sigmoid written sigma(z) = (1 + tanh(z / 2)) / 2: one tanh recurrence per h,
    bounded along any trajectory (e^z / (1 + e^z) overflows to inf / inf once beta h > 709,
    which a far Newton trial reaches). docs/constraints.md: the force is bounded by rho, so
    a far trial cannot run away as a quadratic penalty's does. Never expanded. `shifts`
    (constraints.multipliers): symbols m_i, the penalty rho softplus_beta(h_i + m_i / beta),
    whose force at h = 0 is rho sigma(m_i), the multiplier estimate."""
    rho, b = sp.Float(sc.penalty, 17), sp.Float(sc.smoothing, 17)
    P, grad = sp.Integer(0), [sp.Integer(0)] * len(x)
    for k, h in enumerate(hs):
        z = b * h + (shifts[k] if shifts else 0)
        P += rho / b * sp.log(1 + sp.exp(z))
        sig = (1 + sp.tanh(z / 2)) / 2
        for i, xi in enumerate(x):
            d = sp.diff(h, xi)
            if d != 0:
                grad[i] += rho * d * sig
    return P, tuple(grad)
