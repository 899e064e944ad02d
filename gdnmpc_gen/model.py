"""The validated, immutable model of a spec: what every later stage reads.

User names never reach generated code or SymPy: states, inputs and costates are the
internal symbols ``x0.., u0.., lam0..`` so that a state called ``M`` or an input called
``F`` cannot clash with anything.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import sympy as sp

ALGORITHMS = ("simplified", "series", "newton")

#: The checks of `gdnmpc-gen validate`, the keys `validation.tolerances` accepts.
VALIDATION_CHECKS = ("model", "series", "series_total", "tpbvp", "tpbvp_exact", "tpbvp_residual",
                     "descent", "agreement", "closed_loop", "parameters")


def state_symbols(n: int) -> tuple[sp.Symbol, ...]:
    return tuple(sp.Symbol(f"x{i}", real=True) for i in range(n))


def costate_symbols(n: int) -> tuple[sp.Symbol, ...]:
    return tuple(sp.Symbol(f"lam{i}", real=True) for i in range(n))


def input_symbols(m: int) -> tuple[sp.Symbol, ...]:
    return tuple(sp.Symbol(f"u{j}", real=True) for j in range(m))


TIME = sp.Symbol("t", real=True)


@dataclass(frozen=True)
class Origin:
    """Where an entry came from in the spec file, for error messages."""
    key: str
    line: int | None


@dataclass(frozen=True)
class ControllerSettings:
    sample_time: float
    step_size: float
    tolerance: float
    max_iterations: int
    algorithm: str  # one of ALGORITHMS
    # algorithm newton (docs/newton.md): horizon T in seconds (None: 10 Ts), Newton steps
    # per sample, sub-intervals K (None: automatic), terminal condition "weight" or "hard"
    horizon: float | None = None
    newton_iterations: int = 1
    intervals: int | None = None
    terminal: str = "weight"


@dataclass(frozen=True)
class ValidationSettings:
    """Where and how hard `gdnmpc-gen validate` checks (spec section `validation:`)."""
    radius: tuple[float, ...]          # half-width of the sample box around x-bar, per state
    samples: int
    seed: int
    duration: float                    # closed-loop horizon in seconds
    reference: tuple[Any, ...] | None  # x_ref(t): expression ASTs in `t` (see expr.py), or None
    tolerances: tuple[tuple[str, float], ...] = ()
    nmpc_horizon: int | None = None    # steps of the validation NMPC baseline; None: automatic

    def tolerance(self, check: str, default: float) -> float:
        return dict(self.tolerances).get(check, default)


@dataclass(frozen=True)
class Model:
    """A spec after validation. Matrices are SymPy ImmutableMatrix with exact numbers."""
    name: str
    description: str
    source: str              # spec file name as given (used in headers and messages)
    source_sha256: str       # of the spec file's bytes
    states: tuple[str, ...]  # user names, for docs and the generated STATES tuple
    inputs: tuple[str, ...]
    parameters: tuple[tuple[str, float], ...]
    F: sp.ImmutableMatrix    # (n, 1) in state_symbols(n), parameters substituted
    G: sp.ImmutableMatrix    # (n, m)
    Q: sp.ImmutableMatrix    # (n, n) symmetric PSD
    R: sp.ImmutableMatrix    # (m, m) symmetric PD
    Q_f: sp.ImmutableMatrix  # (n, n) symmetric PSD
    taylor_order: int        # N
    x_bar: tuple[sp.Expr, ...]
    series_order: int        # M
    controller: ControllerSettings
    validation: ValidationSettings
    # cost.u_ref: the input the tracking cost of algorithm newton penalises u about (exact
    # numbers, NU of them; zeros when the spec has none)
    u_ref: tuple[sp.Expr, ...] | None = None
    # The parsed spec expressions (expr.py ASTs), so that the validation reference can be
    # built from the original equations without going through SymPy. Either
    # {'F': [...], 'G': [[...]]} or {'f': [...]}, with parameters as {'name': value}.
    dynamics_ast: Any = field(default=None, compare=False, repr=False)
    origins: tuple[tuple[tuple, Origin], ...] = field(default=(), compare=False, repr=False)
    # Runtime parameters (spec order): (name, symbol p<i> standing for it in F, G, Q, R,
    # Q_f, spec value). Empty when every parameter is a compile-time constant.
    runtime: tuple[tuple[str, sp.Symbol, float], ...] = ()

    def at(self, values: dict[str, float] | None = None) -> "Model":
        """This model with its runtime parameters replaced by numbers (the spec's values,
        updated by `values`, by name): the model a spec with those values baked in gives.
        `parameters` and the dynamics AST's parameters are updated too."""
        import dataclasses
        vals = {name: v for name, _, v in self.runtime}
        vals.update(values or {})
        sub = {sym: sp.Rational(repr(float(vals[name]))) for name, sym, _ in self.runtime}
        mats = {k: sp.ImmutableMatrix(getattr(self, k).xreplace(sub)) for k in ("F", "G", "Q", "R", "Q_f")}
        params = tuple((n, float(vals.get(n, v))) for n, v in self.parameters)
        ast = self.dynamics_ast
        if isinstance(ast, dict) and "parameters" in ast:
            ast = dict(ast, parameters=dict(params))
        return dataclasses.replace(self, parameters=params, runtime=(), dynamics_ast=ast, **mats)

    @property
    def nx(self) -> int:
        return len(self.states)

    @property
    def nu(self) -> int:
        return len(self.inputs)

    @property
    def x(self) -> tuple[sp.Symbol, ...]:
        return state_symbols(self.nx)

    def origin(self, *entry) -> Origin | None:
        """Origin of ('F', i) or ('G', i, j); None when unknown."""
        return dict(self.origins).get(tuple(entry))
