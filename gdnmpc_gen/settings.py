"""The controller settings as declarative rows: kind, range, default and how an automatic
value is chosen, what each requires and conflicts with, and its doc.

One table serves everyone: spec.py reads each key by its kind and checks every row's rules
in one generic pass (`violations`), schema.py exports the rows and the rules a JSON Schema
can state, `markdown_table` writes the table of docs/spec-format.md, and the values reach
`ir.Program.settings`, the header (`<NAME>_<KEY>`), the Python module (`<KEY>`) and the
manifest without further code. The automatic values the loader cannot choose (they need
the model) are chosen by plan.newton_plan, in one place. No model here: spec.py, model.py
and plan.py import this module, never the other way round.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

ALGORITHMS = ("simplified", "series", "newton")


@dataclass(frozen=True)
class Fact:
    """A named condition on a spec that the rules refer to. `holds` reads the facts (the
    controller values by key, after the loader's automatic values, plus `series_order`,
    `constraints` and `runtime`: whether the spec has input limits and runtime parameters);
    `text` is how messages and docs say it (formatted with the facts); `key` the spec key it
    is about; `schema`, where a JSON Schema of the whole spec can say it, holds exactly when
    the fact does (None: the rule is stated in the description only); `doc`, where `text`
    needs the facts, how the docs say it."""
    text: str
    key: str
    holds: Callable[[dict], bool]
    schema: dict | None = None
    doc: str = ""

    @property
    def words(self) -> str:
        return self.doc or self.text


@dataclass(frozen=True)
class Rule:
    """Where fact `when` holds ("given": the key is written in the spec), fact `fact` must
    hold (kind "requires") or must not (kind "conflicts"). `message` is the error, formatted
    with the facts and `name` (the key), `value`, `what` (the failing facts' texts joined by
    "or") and `first` (the first one's key); a row's conflicts with the same `when` and
    message are reported in one message."""
    kind: str
    fact: str
    when: str = "given"
    message: str = ""


@dataclass(frozen=True)
class SettingSpec:
    """One key of the spec's `controller:` section. kind: "positive" (a number > 0, may use
    parameters), "int" (lo..hi) or "choice". `default` None: required. `auto`: the value
    that asks for an automatic choice, `resolve` how it is chosen (docs); `resolver` chooses
    it in the loader from the facts, None: plan.newton_plan chooses it from the model."""
    key: str
    kind: str
    default: Any
    doc: str
    lo: int = 0
    hi: int = 0
    choices: tuple[str, ...] = ()
    rules: tuple[Rule, ...] = ()
    auto: Any = None
    resolve: str = ""
    resolver: Callable[[dict], Any] | None = None

    @property
    def algorithms(self) -> tuple[str, ...]:
        """The algorithms that read it: the choices a `requires` on the algorithm leaves."""
        need = [r.fact for r in self.rules if r.kind == "requires" and r.fact in ALGORITHMS]
        return tuple(need) or ALGORITHMS


def _controller_is(key: str, value: str) -> dict:
    return {"required": ["controller"],
            "properties": {"controller": {"required": [key], "properties": {key: {"const": value}}}}}


def _refused(f: dict, key: str, when: str) -> list[Fact]:
    """The facts holding in `f` that conflict with setting `key` where `when` holds: what
    refuses `shooting: multiple` for this spec, say."""
    row = SETTING[key]
    return [FACTS[r.fact] for r in row.rules if r.kind == "conflicts" and r.when == when
            and FACTS[r.fact].holds(f)]


def _slack(f: dict) -> float:
    return f["sample_time"] * (1 - 1e-12)


#: The conditions the rules name. "given" is not here: it is the row's own key being
#: written in the spec.
FACTS: dict[str, Fact] = {
    "newton": Fact("algorithm newton", "controller.algorithm", lambda f: f["algorithm"] == "newton",
                   _controller_is("algorithm", "newton")),
    "constraints": Fact("input limits", "constraints", lambda f: f["constraints"], {"required": ["constraints"]}),
    "runtime": Fact("runtime parameters", "parameters", lambda f: f["runtime"]),
    "terminal_constraints": Fact("terminal constraints", "constraints.terminal",
                                 lambda f: f.get("terminal_constraints", False)),
    "multipliers": Fact("constraints.multipliers", "constraints.multipliers",
                        lambda f: f.get("multipliers", False)),
    "multiple": Fact("shooting: multiple", "controller.shooting", lambda f: f["shooting"] == "multiple",
                     _controller_is("shooting", "multiple")),
    "may_pick_multiple": Fact("multiple shooting may be picked (shooting: multiple, or auto where nothing "
                              "refuses it)", "controller.shooting",
                              lambda f: f["shooting"] == "multiple"
                              or (f["shooting"] == "auto" and not _refused(f, "shooting", "multiple"))),
    "horizon_covers_sample": Fact("horizon >= sample_time", "controller.horizon",
                                  lambda f: f["horizon"] >= _slack(f)),
    "jacobian_within_series": Fact("jacobian_order <= series.order", "controller.jacobian_order",
                                   lambda f: f["jacobian_order"] <= f["series_order"]),
    "intervals_cover_sample": Fact("horizon / intervals >= sample_time", "controller.intervals",
                                   lambda f: not f["intervals"] or f["horizon"] / f["intervals"] >= _slack(f)),
    "intervals_given": Fact("controller.intervals (sub-intervals set by hand)", "controller.intervals",
                            lambda f: f["intervals"] != 0,
                            {"required": ["controller"], "properties": {"controller": {
                                "required": ["intervals"], "properties": {"intervals": {"not": {"const": 0}}}}}}),
    "nodes_divide_intervals": Fact("nodes divides intervals (when both are given)", "controller.nodes",
                                   lambda f: not (f["intervals"] and f["nodes"]) or f["intervals"] % f["nodes"] == 0),
}

#: every newton-only key requires the algorithm (a horizon under algorithm series is a
#: spec that forgot `algorithm: newton`, not one to run Algorithm 2 silently)
_NEWTON = Rule("requires", "newton", message="{name} is read by algorithm newton only (algorithm is "
               "{algorithm}): set algorithm: newton, or leave it out")

#: The controller settings, in header order. Adding one is a row here (and its use, in
#: algorithms/ or plan.py): see docs/architecture.md.
CONTROLLER_SETTINGS = (
    SettingSpec("sample_time", "positive", None, "Ts, seconds"),
    SettingSpec("step_size", "positive", None, "mu, the gradient step of Algorithms 1-3"),
    SettingSpec("tolerance", "positive", 1e-3, "epsilon, stop criterion of Algorithm 1"),
    SettingSpec("max_iterations", "int", 100000, "cap on Algorithm 1", lo=1, hi=10 ** 9),
    SettingSpec("algorithm", "choice", "simplified", "simplified (Algorithm 3) | series (Algorithm 2) "
                "| newton (the tracking TPBVP over a horizon, docs/newton.md)", choices=ALGORITHMS),
    # algorithm newton only: the loader checks their rules, plan.newton_plan chooses their
    # automatic values, and program.py leaves them out of the other algorithms' programs
    SettingSpec("horizon", "positive", 0.0, "T, seconds, >= sample_time",
                rules=(_NEWTON, Rule("requires", "horizon_covers_sample",
                                     message="horizon must be >= sample_time ({sample_time}), got {horizon}")),
                auto=0.0, resolve="10 sample times", resolver=lambda f: 10.0 * f["sample_time"]),
    SettingSpec("newton_iterations", "int", 1, "Newton steps per sample, warm-started", lo=1, hi=100,
                rules=(_NEWTON,)),
    SettingSpec("intervals", "int", 0, "sub-intervals of the horizon (the series restarts at each)",
                lo=0, hi=1000, auto=0,
                resolve="the fewest with (rho h)^(M+1) / (M+1)! <= series_tolerance per sub-interval, at most T / Ts",
                rules=(_NEWTON, Rule("requires", "intervals_cover_sample",
                                     message="intervals must leave sub-intervals >= sample_time (horizon / "
                                     "intervals >= sample_time: the held input is the mean over the first one)"))),
    SettingSpec("terminal", "choice", "weight", "weight: lam(T) = Q_f (x(T) - r) | hard: x(T) = r",
                choices=("weight", "hard"), rules=(_NEWTON,)),
    SettingSpec("jacobian_order", "int", 0, "series order of the Newton Jacobian's sensitivities "
                "(lower: an inexact Jacobian, same converged solution)", lo=0, hi=40, auto=0,
                resolve="series.order (the exact Jacobian)",
                rules=(_NEWTON,
                       Rule("requires", "jacobian_within_series",
                            message="jacobian_order must be <= series.order ({series_order}), got {jacobian_order}"))),
    SettingSpec("jacobian_reuse", "choice", "on", "on: a Newton iteration first tries the chord step on the "
                "Jacobian kept from the last full iteration (of this or an earlier sample), taken only where it "
                "ends as converged as a Newton step would; off: every iteration evaluates the Jacobian", choices=("on", "off"),
                rules=(_NEWTON,)),
    SettingSpec("series_form", "choice", "auto", "auto: the primal series kernels written out per order up "
                "to 2000 Cauchy terms, the tangents looped | compact: the C series kernels loop over the order | "
                "unrolled: written out per order (fewer instructions, code O(M^2) terms)",
                choices=("auto", "compact", "unrolled"), rules=(_NEWTON,)),
    SettingSpec("shooting", "choice", "auto", "single: Newton on lam0 | multiple: nodes (x_k, lam_k) with "
                "a Riccati-type sweep", choices=("auto", "single", "multiple"), auto="auto",
                resolve="multiple when the linearised growth exp(rho T) of the tangent block exceeds exp(10), "
                "unless the spec has state constraints (then single, with a note; shooting: multiple takes "
                "path constraints, not terminal ones)",
                rules=(_NEWTON, Rule("conflicts", "terminal_constraints", when="multiple",
                                     message="multiple shooting does not take {what} yet (key '{first}'): use "
                                     "shooting: single, or auto (picks single here)"),
                       Rule("conflicts", "multipliers", when="multiple",
                            message="multiple shooting does not take {what} yet (key '{first}'): use "
                            "shooting: single, or auto (picks single here)"))),
    SettingSpec("nodes", "int", 0, "multiple-shooting nodes, a divisor of intervals", lo=0, hi=1000, auto=0,
                resolve="the fewest dividing the sub-intervals with growth exp(rho h) <= 100 per node segment",
                rules=(_NEWTON,
                       Rule("requires", "nodes_divide_intervals", when="may_pick_multiple",
                            message="nodes = {nodes} must divide controller.intervals = {intervals} (every node "
                            "segment is a whole number of sub-intervals)"))),
    SettingSpec("residual_tolerance", "positive", 0.0, "|res| above which a step returns NOT_CONVERGED "
                "(1) with the best iterate's input", auto=0.0,
                resolve="1e-2 of the residual's unit scale: 1 (hard), max(1, |Q_f|, |Q| T) (weight)",
                rules=(_NEWTON,)),
    SettingSpec("series_tolerance", "positive", 1e-12, "bound on the first neglected series term per "
                "sub-interval, relative, (rho h)^(M+1) / (M+1)!: what the automatic sub-intervals keep to",
                rules=(_NEWTON, Rule("conflicts", "intervals_given", message="series_tolerance chooses the "
                                     "sub-intervals, and {what} sets them (key '{first}'): give one of the two"))),
    SettingSpec("cold_start", "choice", "auto", "the first step from controller_init's lam0 | iterate: "
                "first_iterations Newton steps at the full horizon | horizon: those, and where they end above "
                "residual_tolerance or fail, a continuation in the horizon from T -> 0 | grow: AutoGenU's growing "
                "horizon T (1 - exp(-horizon_rate t)) over the closed loop (docs/newton.md, \"The cold start\")",
                choices=("auto", "iterate", "horizon", "grow"), auto="auto",
                resolve="horizon with single shooting and the weight terminal, else iterate (no continuation built for "
                "multiple shooting or the hard terminal; grow takes both shootings)",
                rules=(_NEWTON,)),
    SettingSpec("horizon_rate", "positive", 1.0, "alpha of cold_start: grow, 1/s: the horizon at time t of "
                "the closed loop is T (1 - exp(-alpha (t + Ts)))", rules=(_NEWTON,)),
    SettingSpec("max_step_flops", "int", 0, "compile refuses a controller whose worst-case step (the header's "
                "<NAME>_STEP_FLOPS_MAX: floating-point operations read off the IR, any call) exceeds this; "
                "0: no limit", lo=0, hi=10 ** 15),
)
SETTING: dict[str, SettingSpec] = {s.key: s for s in CONTROLLER_SETTINGS}
#: the settings only algorithm newton reads
NEWTON_SETTINGS = tuple(s.key for s in CONTROLLER_SETTINGS if s.algorithms == ("newton",))
#: the settings compile checks and no controller reads: not in the program's settings (the
#: header, the Python module)
COMPILE_SETTINGS = ("max_step_flops",)


def resolve(values: dict) -> dict:
    """`values` (controller values by key, plus the other facts) with the automatic values
    the loader can choose chosen (horizon 0: 10 sample times); the others are the plan's."""
    out = dict(values)
    for s in CONTROLLER_SETTINGS:
        if s.resolver is not None and out[s.key] == s.auto:
            out[s.key] = s.resolver(out)
    return out


def holds(name: str, row: SettingSpec, facts: dict, given) -> bool:
    return row.key in given if name == "given" else FACTS[name].holds(facts)


def violations(facts: dict, given) -> list[tuple[str, str]]:
    """(setting key, message) for every broken rule, in table order (rows, then rules):
    `facts` as `Fact.holds` reads them (after `resolve`), `given` the keys the spec writes."""
    out = []
    for row in CONTROLLER_SETTINGS:
        groups: dict[tuple, list[Fact]] = {}
        for rule in row.rules:
            if not holds(rule.when, row, facts, given):
                continue
            broken = holds(rule.fact, row, facts, given) != (rule.kind == "requires")
            if broken:
                groups.setdefault((rule.kind, rule.when, rule.message), []).append(FACTS[rule.fact])
        for (kind, _, message), failed in groups.items():
            what = " or ".join(f.text.format(**facts) for f in failed)
            if not message:
                message = ("{name} requires {what}" if kind == "requires"
                           else "{name} = {value} does not take {what} (key '{first}')")
            out.append((row.key, message.format(**facts, name=row.key, value=facts[row.key], what=what,
                                                first=failed[0].key)))
    return out


def refused(facts: dict, key: str, value: str) -> list[Fact]:
    """What refuses setting `key` = `value` for this spec (the automatic choice avoids it)."""
    return _refused(facts, key, value)


def describe(row: SettingSpec) -> str:
    """The row's doc with its automatic value and rules, in words (schema, docs)."""
    parts = [row.doc]
    if row.auto is not None:
        parts.append(f"{row.auto!r} (automatic): {row.resolve}")
    parts += [describe_rule(rule) for rule in row.rules]
    return "; ".join(parts)


def describe_rule(rule: Rule) -> str:
    """A rule in words: "requires algorithm newton", "where ..., conflicts with input limits"."""
    when = "" if rule.when == "given" else f"where {FACTS[rule.when].words}, "
    fact = FACTS[rule.fact].words
    return f"{when}{rule.kind if rule.kind == 'requires' else 'conflicts with'} {fact}"


def _kind_text(row: SettingSpec) -> str:
    if row.kind == "int":
        return f"integer {row.lo}..{row.hi}"
    if row.kind == "choice":
        return " | ".join(row.choices)
    return "number > 0"


def markdown_table() -> str:
    """The table of docs/spec-format.md's "Controller settings", from the rows."""
    lines = ["| key | value | default | automatic value | requires | conflicts with | meaning |",
             "| --- | --- | --- | --- | --- | --- | --- |"]

    def rules(row, kind):
        out = []
        for rule in row.rules:
            if rule.kind == kind:
                fact = FACTS[rule.fact].words
                out.append(fact if rule.when == "given" else f"{fact}, where {FACTS[rule.when].words}")
        return "; ".join(out) or "-"

    def cell(text: str) -> str:
        return text.replace("|", "\\|")

    for row in CONTROLLER_SETTINGS:
        default = "required" if row.default is None else f"`{row.default}`"
        auto = f"`{row.auto}`: {row.resolve}" if row.auto is not None else "-"
        lines.append(f"| `{row.key}` | {cell(_kind_text(row))} | {default} | {cell(auto)} | {cell(rules(row, 'requires'))} "
                     f"| {cell(rules(row, 'conflicts'))} | {cell(row.doc)} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":  # pragma: no cover - `python -m gdnmpc_gen.settings` prints the docs table
    print(markdown_table(), end="")
