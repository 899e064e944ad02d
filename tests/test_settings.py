"""The controller settings' declared rules (gdnmpc_gen/settings.py): every requires and
conflicts of every row is enforced by the loader, naming the file, the key and its line,
with the row's own message; a spec that keeps the rule loads. The table below holds one
breaking spec per declared rule, and the first test fails when a rule has none.

Line numbers refer to test_spec.BASE (line 1 is `name: demo`); its controller keys are lines 19-20.
"""

from __future__ import annotations

import math

import pytest

from gdnmpc_gen import settings
from gdnmpc_gen.errors import SpecError
from gdnmpc_gen.spec import load_spec_text

from test_spec import BASE, FILE  # noqa: E402 (the demo spec whose lines the errors count)

BOX = "constraints: {u_min: [-1], u_max: [1]}\n"
STATE = "constraints: {x_max: [1, .inf]}\n"
TERMINAL = "constraints: {terminal: [x - 1]}\n"
MULTIPLIERS = "constraints: {path: [x - 1], multipliers: true}\n"
RUNTIME = ("  k: 2.0\n", "  k: {value: 2.0, runtime: true}\n")


def spec(extra: str, tail: str = "", runtime: bool = False) -> str:
    """BASE with controller lines `extra` (from line 21 on) and sections `tail`."""
    text = BASE + "".join(f"  {line}\n" for line in extra.split(";") if line) + tail
    return text.replace(*RUNTIME) if runtime else text


NEWTON = "algorithm: newton;horizon: 10;"   # lines 21, 22

# (row key, kind, fact, when) -> (spec text, line of the key, the message's substance)
BROKEN = {
    ("horizon", "requires", "horizon_covers_sample", "given"):
        (spec("algorithm: newton;horizon: 0.001"), 22, "horizon must be >= sample_time (0.01), got 0.001"),
    ("intervals", "requires", "intervals_cover_sample", "given"):
        (spec("algorithm: newton;horizon: 0.01;intervals: 20"), 23,
         "intervals must leave sub-intervals >= sample_time (horizon / intervals >= sample_time"),
    ("jacobian_order", "requires", "jacobian_within_series", "given"):
        (spec("algorithm: newton;jacobian_order: 9"), 22, "jacobian_order must be <= series.order (6), got 9"),
    ("nodes", "requires", "nodes_divide_intervals", "may_pick_multiple"):
        (spec(NEWTON + "intervals: 20;nodes: 3"), 24, "nodes = 3 must divide controller.intervals = 20"),
    ("shooting", "conflicts", "terminal_constraints", "multiple"):
        (spec(NEWTON + "shooting: multiple", TERMINAL), 23,
         "multiple shooting does not take terminal constraints yet (key 'constraints.terminal')"),
    ("shooting", "conflicts", "multipliers", "multiple"):
        (spec(NEWTON + "shooting: multiple", MULTIPLIERS), 23,
         "multiple shooting does not take constraints.multipliers yet (key 'constraints.multipliers')"),
    ("series_tolerance", "conflicts", "intervals_given", "given"):
        (spec(NEWTON + "intervals: 20;series_tolerance: 1.0e-6"), 24,
         "series_tolerance chooses the sub-intervals, and controller.intervals (sub-intervals set by hand) sets "
         "them (key 'controller.intervals'): give one of the two"),
}
NEWTON_VALUES = {"horizon": "1.0", "newton_iterations": "2", "intervals": "10", "terminal": "hard",
                 "jacobian_order": "6", "jacobian_reuse": "off", "series_form": "unrolled", "shooting": "single",
                 "nodes": "2",
                 "residual_tolerance": "0.1", "series_tolerance": "1.0e-6", "cold_start": "grow",
                 "horizon_rate": "2.0"}
for _key, _value in NEWTON_VALUES.items():   # every newton-only row: requires algorithm newton
    BROKEN[(_key, "requires", "newton", "given")] = (
        spec(f"algorithm: series;{_key}: {_value}"), 22,
        f"{_key} is read by algorithm newton only (algorithm is series): set algorithm: newton")

# the same specs with the rule kept (or its `when` not holding): they load
KEPT = {
    ("shooting", "conflicts", "terminal_constraints", "multiple"): spec(NEWTON + "shooting: auto", TERMINAL),
    ("shooting", "conflicts", "multipliers", "multiple"): spec(NEWTON + "shooting: single", MULTIPLIERS),
    ("horizon", "requires", "horizon_covers_sample", "given"): spec("algorithm: newton;horizon: 0.01"),
    ("intervals", "requires", "intervals_cover_sample", "given"): spec("algorithm: newton;horizon: 0.2;intervals: 20"),
    ("jacobian_order", "requires", "jacobian_within_series", "given"): spec("algorithm: newton;jacobian_order: 6"),
    # single shooting reads no nodes
    ("nodes", "requires", "nodes_divide_intervals", "may_pick_multiple"):
        spec(NEWTON + "shooting: single;intervals: 20;nodes: 3", BOX),
    ("series_tolerance", "conflicts", "intervals_given", "given"): spec(NEWTON + "intervals: 0;series_tolerance: 1.0e-6"),
}
for _key, _value in NEWTON_VALUES.items():
    KEPT[(_key, "requires", "newton", "given")] = spec(f"algorithm: newton;{_key}: {_value}")

DECLARED = [(row.key, r.kind, r.fact, r.when) for row in settings.CONTROLLER_SETTINGS for r in row.rules]


def test_every_declared_rule_has_a_breaking_spec_here():
    assert sorted(BROKEN) == sorted(DECLARED) == sorted(KEPT)
    assert len([r for r in DECLARED if r[2] == "newton"]) == len(settings.NEWTON_SETTINGS) >= 9


@pytest.mark.parametrize("rule", DECLARED, ids=["-".join(r) for r in DECLARED])
def test_every_declared_rule_is_enforced_naming_file_key_and_line(rule):
    text, line, message = BROKEN[rule]
    with pytest.raises(SpecError) as info:
        load_spec_text(text, FILE)
    e = info.value
    assert (e.file, e.key, e.line) == (FILE, f"controller.{rule[0]}", line), str(e)
    assert message in e.reason, e.reason
    assert str(e).startswith(f"{FILE}:{line}, key 'controller.{rule[0]}': ")
    load_spec_text(KEPT[rule], FILE)   # the rule kept: the spec loads


def test_violations_is_the_pure_pass_the_loader_runs():
    """settings.violations on hand-made facts: each row's rules their own message, in table
    order; multiple shooting takes input limits and runtime parameters (nothing refuses it)."""
    facts = dict({s.key: s.default for s in settings.CONTROLLER_SETTINGS}, sample_time=0.01, step_size=1.0,
                 series_order=6, constraints=True, runtime=True)
    facts.update(algorithm="newton", jacobian_order=9, shooting="multiple", intervals=20, nodes=3)
    facts = settings.resolve(facts)
    assert facts["horizon"] == 0.1                    # 10 sample times: the loader's automatic value
    out = settings.violations(facts, given={"jacobian_order", "shooting", "intervals", "nodes"})
    assert [k for k, _ in out] == ["intervals", "jacobian_order", "nodes"]
    assert dict(out)["nodes"] == ("nodes = 3 must divide controller.intervals = 20 (every node segment is a "
                                  "whole number of sub-intervals)")
    # auto may pick multiple with the box and runtime parameters: the nodes rule holds for it
    facts.update(shooting="auto", horizon=1.0)
    assert [k for k, _ in settings.violations(facts, given={"jacobian_order", "nodes"})] == [
        "jacobian_order", "nodes"]
    facts.update(intervals=0)
    assert [k for k, _ in settings.violations(facts, given={"jacobian_order", "nodes"})] == ["jacobian_order"]
    assert settings.refused(facts, "shooting", "multiple") == []


def test_newton_settings_are_the_rows_that_require_newton():
    assert settings.NEWTON_SETTINGS[:10] == ("horizon", "newton_iterations", "intervals", "terminal",
                                             "jacobian_order", "jacobian_reuse", "series_form", "shooting", "nodes",
                                             "residual_tolerance")
    assert settings.SETTING["sample_time"].algorithms == settings.ALGORITHMS
    assert [s.key for s in settings.CONTROLLER_SETTINGS[:5]] == ["sample_time", "step_size", "tolerance",
                                                                "max_iterations", "algorithm"]


STATED = [r for r in DECLARED if settings.FACTS[r[2]].schema is not None
          and (r[3] == "given" or settings.FACTS[r[3]].schema is not None)]


@pytest.mark.parametrize("rule", STATED, ids=["-".join(r) for r in STATED])
def test_the_schema_refuses_the_broken_spec_of_every_rule_it_states(rule):
    """The JSON Schema's if/then clause of the rule (schema.rules) rejects its breaking spec
    and accepts the kept one, as the loader does."""
    jsonschema = pytest.importorskip("jsonschema")
    import yaml

    from gdnmpc_gen import schema
    v = jsonschema.Draft202012Validator(schema.schema())
    assert list(v.iter_errors(yaml.safe_load(BROKEN[rule][0])))
    assert not list(v.iter_errors(yaml.safe_load(KEPT[rule])))


def test_docs_table_is_the_generated_one():
    """docs/spec-format.md carries `python -m gdnmpc_gen.settings`'s table, one row a setting."""
    from pathlib import Path
    doc = (Path(__file__).resolve().parent.parent / "docs" / "spec-format.md").read_text()
    table = settings.markdown_table()
    assert table in doc, "regenerate: python -m gdnmpc_gen.settings"
    assert len(table.splitlines()) == len(settings.CONTROLLER_SETTINGS) + 2


def test_series_tolerance_sets_the_automatic_sub_intervals():
    """xdot = x + u, Q = 3, R = 1: rho = sqrt(1 + 3) = 2 (the linearised PMP system
    [[1, -1], [-3, -1]]); M = 6, T = 1 s. The automatic K is the fewest with
    (rho T / K)^7 / 7! <= series_tolerance: 1e-12 (the default) gives
    ceil(2 / (7! 1e-12)^(1/7)) = ceil(30.65) = 31, 1e-6 gives ceil(2 / 0.46965) = ceil(4.26) = 5."""
    from gdnmpc_gen import plan
    scalar = ("name: scalar\nstates: [x]\ninputs: [u]\ndynamics:\n  F: [x]\n  G: [[1]]\ncost:\n  Q: [3]\n"
              "  R: [1]\nexpansion:\n  order: 1\nseries:\n  order: 6\ncontroller:\n  sample_time: 0.01\n"
              "  step_size: 1\n  algorithm: newton\n  horizon: 1\n")
    for tol, reach, k in ((None, 0.0652579, 31), (1e-6, 0.469652, 5)):
        assert (math.factorial(7) * (tol or 1e-12)) ** (1 / 7) == pytest.approx(reach, abs=1e-6)
        assert math.ceil(2 / reach) == k
        m = load_spec_text(scalar + (f"  series_tolerance: {tol!r}\n" if tol else ""), "scalar.yaml")
        assert m.controller.series_tolerance == (tol or 1e-12)
        p = plan.newton_plan(m)
        assert (p.value("intervals"), p.value("sub_interval")) == (k, pytest.approx(1 / k, rel=1e-15))
        assert p.value("series_tolerance") == (tol or 1e-12)
        assert p.lines()[1].startswith(f"intervals = {k}: the fewest with (rho h)^(M+1)/(M+1)! <= {tol or 1e-12:g}")
