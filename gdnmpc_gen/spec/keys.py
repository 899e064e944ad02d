"""The spec's key table (every key, kind, default, range: what the loader accepts and
`gdnmpc-gen schema` emits) and the name rules, in one place."""

from __future__ import annotations

import keyword
import re
from dataclasses import dataclass
from typing import Any

from .. import expr, settings
from ..model import CONTROLLER_SETTINGS, VALIDATION_CHECKS

MAX_FILE_BYTES = 1_000_000
MAX_STATES = 64
MAX_INPUTS = 64
MAX_TAYLOR_ORDER = 12
MAX_SERIES_ORDER = 40
MAX_ITERATIONS_CAP = 10 ** 9
MAX_NAME_CHARS = 64
MAX_SPEC_NAME_CHARS = 40
MAX_SAMPLES = 100_000
MAX_NMPC_HORIZON = 1000
MAX_STARTS = 100
MAX_DEFINITIONS = 200
MAX_INLINED_NODES = 4 * expr.MAX_NODES   # an expression after definitions are inlined
MAX_INLINED_DEPTH = 2 * expr.MAX_DEPTH

# --- the key table: what the loader accepts, and what `gdnmpc-gen schema` emits ------
#
# Every key of a spec, its kind, whether it is required, its default and its range live
# here once. The loader reads the known/required keys, integer ranges, defaults and
# choices from this table (`KEY[...]`), and `schema.py` generates the JSON Schema from the
# same rows, so the two cannot drift. Kinds (their JSON Schema is in schema.py):
#   spec_name    [a-z][a-z0-9_]*, at most MAX_SPEC_NAME_CHARS, not a keyword
#   text         free text
#   names        list of lo..hi unique names (the name rules of _check_name)
#   constants    mapping name -> number or constant expression (parameters)
#   expressions  mapping name -> expression, in order (definitions)
#   section      mapping of the keys below it
#   expr_list    list of expressions
#   expr_rows    list of rows (lists) of expressions
#   weight       list of constants (diagonal) or list of rows of constants
#   const_list   list of constants
#   integer      YAML integer lo..hi
#   positive     constant > 0
#   nonnegative_or_list  constant >= 0, or a list of them
#   choice       one of `choices`
#   tolerances   mapping check name (one of `choices`) -> positive constant
#   bound_list   list of constants, null or +-inf (an input box side)
#   boolean      YAML true or false

@dataclass(frozen=True)
class Key:
    path: str                 # dotted key path, e.g. "controller.sample_time"
    kind: str
    doc: str
    required: bool = False
    default: Any = None       # the value the loader uses when the key is absent
    lo: Any = None            # integer range, or item count of `names`
    hi: Any = None
    choices: tuple = ()
    label: str = ""           # how messages name the value, e.g. "expansion.order (N)"
    hint: str = ""            # appended to the missing-required-key message

    @property
    def section(self) -> str:
        return self.path.rpartition(".")[0]

    @property
    def name(self) -> str:
        return self.path.rpartition(".")[2]


#: the kinds of model.CONTROLLER_SETTINGS (one table for the controller section, read by
#: the loader, the IR and the schema alike) in this table's words
_SETTING_KIND = {"positive": "positive", "int": "integer", "choice": "choice"}

KEYS: tuple[Key, ...] = (
    Key("name", "spec_name", "prefixes every generated C symbol and names the Python module",
        required=True),
    Key("description", "text", "free text, copied into the generated headers", default=""),
    Key("states", "names", "state names; n = len(states)", required=True, lo=1, hi=MAX_STATES),
    Key("inputs", "names", "input names; m = len(inputs)", required=True, lo=1, hi=MAX_INPUTS),
    Key("parameters", "constants", "name: number (or constant expression), substituted "
        "exactly into every expression", default={}),
    Key("definitions", "expressions", "name: expression of states, inputs, parameters and "
        "earlier definitions, evaluated in order and inlined wherever the name is used "
        "(dynamics, and constants and validation.reference when it uses parameters only)",
        default={}, hi=MAX_DEFINITIONS),
    Key("dynamics", "section", "xdot = F(x) + G(x) u: either f, or F and G", required=True),
    Key("dynamics.F", "expr_list", "n expressions of states and parameters"),
    Key("dynamics.G", "expr_rows", "n rows of m expressions of states and parameters"),
    Key("dynamics.f", "expr_list", "n expressions of states, inputs and parameters, affine "
        "in the inputs; split by the tool into F + G u"),
    Key("cost", "section", "weights of the quadratic cost", required=True),
    Key("cost.Q", "weight", "n numbers (diagonal) or n rows of n; symmetric PSD",
        required=True),
    Key("cost.R", "weight", "m numbers (diagonal) or m rows of m; symmetric positive "
        "definite", required=True),
    Key("cost.Q_f", "weight", "final-state weight, n numbers or n rows of n; symmetric PSD; "
        "default identity"),
    Key("cost.u_ref", "const_list", "algorithm newton: the input R penalises u about, m "
        "numbers or expressions of parameters (e.g. a hover thrust); default zeros"),
    Key("expansion", "section", "the Taylor expansion of F and G, or the word exact (no Taylor "
        "step: the series of F and G themselves, docs/exact.md)", required=True),
    Key("expansion.order", "integer", "N, total Taylor degree of F and G", required=True,
        lo=1, hi=MAX_TAYLOR_ORDER, label="expansion.order (N)", hint=" (N, the Taylor order)"),
    Key("expansion.point", "const_list", "x-bar, n numbers; default zeros"),
    Key("series", "section", "the power series of the PMP flow", required=True),
    Key("series.order", "integer", "M, power-series terms", required=True, lo=1,
        hi=MAX_SERIES_ORDER, label="series.order (M)", hint=" (M, the power-series terms)"),
    Key("controller", "section", "settings of the generated controller", required=True),
    *(Key(f"controller.{st.key}", _SETTING_KIND[st.kind], settings.describe(st), required=st.default is None,
          default=st.default, lo=st.lo if st.kind == "int" else None,
          hi=st.hi if st.kind == "int" else None, choices=st.choices, label=st.key)
      for st in CONTROLLER_SETTINGS),
    Key("validation", "section", "how `gdnmpc-gen validate` checks the generated code",
        default={}),
    Key("validation.radius", "nonnegative_or_list", "half-width of the box of initial "
        "states around x-bar: one number for all states or n numbers", default=0.1),
    Key("validation.samples", "integer", "number of sample points", default=6, lo=1,
        hi=MAX_SAMPLES, label="validation.samples"),
    Key("validation.seed", "integer", "seed of the sampler", default=0, lo=0, hi=2 ** 32 - 1,
        label="validation.seed"),
    Key("validation.duration", "positive", "closed-loop horizon in seconds", default=1.0),
    Key("validation.reference", "expr_list", "x_ref(t): n expressions of t and parameters"),
    Key("validation.tolerances", "tolerances", "check name -> positive bound",
        default={}, choices=VALIDATION_CHECKS),
    Key("validation.nmpc_horizon", "integer", "steps of the NMPC baseline; default "
        "max(20, 0.1 duration / Ts) capped at 60", lo=1, hi=MAX_NMPC_HORIZON,
        label="validation.nmpc_horizon (NMPC baseline steps)"),
    Key("validation.initial_state", "const_list", "an extra closed-loop start, n numbers"),
    Key("validation.starts", "integer", "seeded closed-loop starts off the reference, "
        "x_ref(0) + s radius with |s_i| in [0.5, 1], after initial_state when given", default=2,
        lo=1, hi=MAX_STARTS, label="validation.starts (closed-loop runs from off-reference states)"),
    Key("validation.budget", "positive", "seconds the whole validate run may take, compile "
        "included; the checks share what is left and one that runs short reports it", default=120.0),
    Key("constraints", "section", "input limits: a box u_min <= u <= u_max (docs/limits.md)",
        default={}),
    Key("constraints.u_min", "bound_list", "lower bounds, one per input: a number or an "
        "expression of parameters (runtime ones included); null or -inf for none"),
    Key("constraints.u_max", "bound_list", "upper bounds, one per input: a number or an "
        "expression of parameters (runtime ones included); null or inf for none"),
    Key("constraints.anti_windup", "boolean", "conditional integration of lam along saturated "
        "inputs", default=True),
    Key("constraints.x_min", "bound_list", "lower bounds, one per state (algorithm newton; "
        "docs/constraints.md): a number or an expression of parameters; null or -inf for none"),
    Key("constraints.x_max", "bound_list", "upper bounds, one per state (algorithm newton): a number "
        "or an expression of parameters; null or inf for none"),
    Key("constraints.path", "expr_list", "path constraints h(x) <= 0 over the horizon (algorithm "
        "newton): expressions of states and parameters"),
    Key("constraints.terminal", "expr_list", "terminal constraints h(x(T)) <= 0 (algorithm newton): "
        "expressions of states and parameters"),
    Key("constraints.penalty", "positive", "rho of the smoothed exact penalty rho softplus_beta(h) of "
        "every state constraint (docs/constraints.md): above twice its multiplier", default=1.0e4),
    Key("constraints.smoothing", "positive", "beta of softplus_beta(h) = log(1 + exp(beta h)) / beta",
        default=50.0),
    Key("constraints.multipliers", "boolean", "the penalty shifted by multiplier estimates per path "
        "constraint and sub-interval, updated once per sample (docs/constraints.md): no push where "
        "inactive", default=False),
    Key("constraints.multiplier_floor", "positive", "the shifts' lower bound is minus this (the force at "
        "h = 0 at least rho sigma(-floor))", default=5.0),
    Key("constraints.multiplier_gain", "positive", "the multiplier update's gain g: m <- m + g h per "
        "sample (at most multiplier_step), the multiplier times e^(g h); default: smoothing (beta)"),
    Key("constraints.multiplier_step", "positive", "the largest change of a shift per sample (the "
        "multiplier by at most e^step)", default=0.1),
)
KEY: dict[str, Key] = {k.path: k for k in KEYS}

TOP_KEYS = tuple(k.path for k in KEYS if not k.section)
SECTION_KEYS = {s: tuple(k.name for k in KEYS if k.section == s)
                for s in TOP_KEYS if KEY[s].kind == "section"}
REQUIRED_TOP = tuple(k.path for k in KEYS if not k.section and k.required)

C_KEYWORDS = frozenset("""
auto break case char const continue default do double else enum extern float for goto if
inline int long register restrict return short signed sizeof static struct switch typedef
union unsigned void volatile while _Bool _Complex _Imaginary _Alignas _Alignof _Atomic
_Generic _Noreturn _Static_assert _Thread_local
""".split())
C_MACROS = frozenset("""
NULL EOF errno assert bool true false offsetof INFINITY NAN HUGE_VAL stdin stdout stderr
M_PI FLT_MAX DBL_MAX DBL_EPSILON EXIT_SUCCESS EXIT_FAILURE
""".split())
PY_KEYWORDS = frozenset(keyword.kwlist) | frozenset(getattr(keyword, "softkwlist", ()))
TIME_NAME = "t"   # the time variable of validation.reference (reserved for parameters only)

_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
_SPEC_NAME = re.compile(r"[a-z][a-z0-9_]*\Z")
