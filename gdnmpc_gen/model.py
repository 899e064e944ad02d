"""The validated, immutable model of a spec: what every later stage reads.

User names never reach generated code or SymPy: states, inputs and costates are the
internal symbols ``x0.., u0.., lam0..`` so that a state called ``M`` or an input called
``F`` cannot clash with anything.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import sympy as sp

from .settings import ALGORITHMS, CONTROLLER_SETTINGS, NEWTON_SETTINGS, SettingSpec  # noqa: F401 (re-exported)

#: The checks of `gdnmpc-gen validate`, the keys `validation.tolerances` accepts.
VALIDATION_CHECKS = ("model", "series", "series_total", "tpbvp", "tpbvp_exact", "tpbvp_residual",
                     "descent", "agreement", "closed_loop", "closed_loop_nmpc", "closed_loop_nothing",
                     "closed_loop_constraints",
                     "parameters", "newton_tpbvp")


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


class ControllerSettings:
    """The values of CONTROLLER_SETTINGS by key (`.sample_time`, ...), immutable."""

    def __init__(self, *args, **values):
        keys = [s.key for s in CONTROLLER_SETTINGS]
        values.update(zip(keys, args))
        unknown = set(values) - set(keys)
        if unknown:
            raise TypeError(f"unknown controller settings {sorted(unknown)}")
        full = []
        for s in CONTROLLER_SETTINGS:
            if s.key not in values and s.default is None:
                raise TypeError(f"controller setting {s.key} is required")
            full.append((s.key, values.get(s.key, s.default)))
        object.__setattr__(self, "_items", tuple(full))

    def __getattr__(self, name):
        for k, v in self.__dict__.get("_items", ()):
            if k == name:
                return v
        raise AttributeError(name)

    def __setattr__(self, name, value):
        raise AttributeError("ControllerSettings is immutable")

    def items(self) -> tuple[tuple[str, Any], ...]:
        return self._items

    def __eq__(self, other):
        return isinstance(other, ControllerSettings) and self._items == other._items

    def __hash__(self):
        return hash(self._items)

    def __repr__(self):
        return "ControllerSettings(" + ", ".join(f"{k}={v!r}" for k, v in self._items) + ")"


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
    initial_state: tuple[float, ...] | None = None  # an extra closed-loop start, given by the user
    starts: int = 2                    # seeded closed-loop starts drawn off the reference
    budget: float = 120.0              # seconds the whole run may take (compile included; checks share it)

    def tolerance(self, check: str, default: float) -> float:
        return dict(self.tolerances).get(check, default)


@dataclass(frozen=True)
class InputLimits:
    """The box u_min <= u <= u_max of spec section `constraints:` (+-inf: no bound), and
    whether lam stops integrating along a saturated input (conditional integration)."""
    u_min: tuple[float, ...]
    u_max: tuple[float, ...]
    anti_windup: bool = True
    # the finite bounds as SymPy expressions (runtime parameters as symbols; None where
    # the bound is missing): what the kernel `limits` computes
    u_min_expr: tuple = field(default=(), compare=False)
    u_max_expr: tuple = field(default=(), compare=False)


@dataclass(frozen=True)
class StateConstraints:
    """h_i(x) <= 0 over the horizon (`path`, with x_min/x_max as x_i - x_max_i and
    x_min_i - x_i first) and at its end (`terminal`), SymPy in state_symbols, parameters
    substituted; `labels` name each for reports (constraints.x_max[1], constraints.path[0]).
    Algorithm newton prices them with the smoothed exact penalty rho softplus_beta(h)
    (docs/constraints.md): rho = `penalty`, beta = `smoothing`."""
    path: tuple = ()
    terminal: tuple = ()
    labels: tuple[str, ...] = ()
    terminal_labels: tuple[str, ...] = ()
    penalty: float = 1.0e4
    smoothing: float = 50.0
    # `multipliers` (docs/constraints.md): the penalty shifted per path constraint and
    # sub-interval, rho softplus_beta(h + m / beta), the shifts m (logits of the multiplier
    # estimates, in the controller state) updated once per sample after a converged step,
    # m <- clamp(m + clamp(beta h, -step, step), floor, ceiling)
    multipliers: bool = False
    multiplier_floor: float = -5.0
    multiplier_ceiling: float = 10.0
    multiplier_step: float = 0.1
    multiplier_gain: float = 0.0    # the update's gain on h; 0: beta (mu <- mu e^(beta h))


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
    # numbers, NU of them, or expressions of the runtime-parameter symbols; None when the
    # spec has none)
    u_ref: tuple[sp.Expr, ...] | None = None
    # The parsed spec expressions (expr.py ASTs), so that the validation reference can be
    # built from the original equations without going through SymPy. Either
    # {'F': [...], 'G': [[...]]} or {'f': [...]}, with parameters as {'name': value}.
    dynamics_ast: Any = field(default=None, compare=False, repr=False)
    origins: tuple[tuple[tuple, Origin], ...] = field(default=(), compare=False, repr=False)
    limits: InputLimits | None = None  # spec section constraints:, None without one
    # Runtime parameters (spec order): (name, symbol p<i> standing for it in F, G, Q, R,
    # Q_f, spec value). Empty when every parameter is a compile-time constant.
    runtime: tuple[tuple[str, sp.Symbol, float], ...] = ()
    # expansion: exact (docs/exact.md): F, G as they are, no Taylor step (taylor_order 0)
    exact: bool = False
    # constraints.x_min/x_max/path/terminal (docs/constraints.md); None without any
    state_constraints: StateConstraints | None = None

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
        limits = self.limits
        if limits is not None and sub:
            def at(exprs, vals):
                if not exprs:
                    return vals
                return tuple(v if e is None else float(sp.sympify(e).xreplace(sub)) for e, v in zip(exprs, vals))
            limits = dataclasses.replace(limits, u_min=at(limits.u_min_expr, limits.u_min),
                                         u_max=at(limits.u_max_expr, limits.u_max))
        u_ref = self.u_ref
        if u_ref is not None and sub:
            u_ref = tuple(sp.sympify(v).xreplace(sub) for v in u_ref)
        return dataclasses.replace(self, parameters=params, runtime=(), dynamics_ast=ast, limits=limits,
                                   u_ref=u_ref, **mats)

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
