"""plan.newton_plan: the automatic values of algorithm newton, from the model and its
settings, against a hand calculation.

The plant is scalar, xdot = x + u with Q = 3, R = 1: the tracking PMP system linearised
at x = 0 is [[1, -1], [-3, -1]], whose eigenvalues are +-sqrt(1 + 3) = +-2, so rho = 2/s
exactly. The series order is M = 6, so the sub-interval rule (rho h)^7 / 7! <= 1e-12
gives h <= (7! 1e-12)^(1/7) = 0.0652579... s.
"""

from __future__ import annotations

import json
import math
import warnings

import pytest

from gdnmpc_gen import algorithms, emit, plan, program
from gdnmpc_gen.emit import c as emit_c
from gdnmpc_gen.spec import load_spec_text

SCALAR = """\
name: scalar
states: [x]
inputs: [u]
dynamics:
  F: [x]
  G: [[1]]
cost:
  Q: [3]
  R: [1]
expansion:
  order: 1
series:
  order: 6
controller:
  sample_time: 0.01
  step_size: 1
  algorithm: newton
"""
REACH = (math.factorial(7) * 1e-12) ** (1 / 7)   # the rule's bound on rho h


def model(extra: str = "", tail: str = ""):
    return load_spec_text(SCALAR + "".join(f"  {line}\n" for line in extra.split(";") if line) + tail, "scalar.yaml")


def test_the_hand_calculation():
    assert REACH == pytest.approx(0.0652579, abs=1e-7)
    assert plan.model_rate(model("horizon: 1")) == pytest.approx(2.0, rel=1e-12)


def test_single_shooting_over_one_second():
    """T = 1: K = ceil(2 / 0.06526) = ceil(30.65) = 31; rho T = 2 <= 10: single shooting;
    Jacobian order: the exact one (6); its line names the cheaper one, rho h = 2/31,
    K (rho h)^(J+1)/(J+1)! = 0.0645 (J = 1), 1.39e-3 (J = 2), 2.24e-5 (J = 3) <= 1e-4: 3;
    weight terminal with Q_f = I: residual scale max(1, 1, 3 x 1) = 3, tolerance 0.03."""
    p = plan.newton_plan(model("horizon: 1"))
    assert math.ceil(2.0 / REACH) == 31
    rh = 2.0 / 31
    assert [31 * rh ** (j + 1) / math.factorial(j + 1) for j in (1, 2, 3)] == pytest.approx(
        [0.0645, 1.39e-3, 2.24e-5], rel=3e-3)
    assert [(c.key, c.value) for c in p.choices] == [
        ("jacobian_order", 6), ("intervals", 31), ("shooting", "single"), ("nodes", 1),
        ("residual_tolerance", pytest.approx(0.03, rel=1e-15)), ("cold_start", "horizon")]
    assert p.value("sub_interval") == pytest.approx(1 / 31, rel=1e-15)
    # the cold start's continuation: 19 shorter horizons j T / 20, h = T / (20 K) apart
    assert (p.value("cold_stages"), p.value("cold_iterations")) == (19, 5)
    assert p.value("cold_step") == pytest.approx(1 / 31 / 20, rel=1e-15)
    assert "segment_intervals" not in dict(p.settings) and "watchdog" not in dict(p.settings)
    assert len(p.lines()) == 6 and p.lines()[2] == "shooting = single: rho T = 2 <= 10"


def test_jacobian_order_is_exact_and_its_line_names_the_cheaper_one():
    """jacobian_order 0 is the exact Jacobian (series.order 6); the plan's line names the lowest
    J of the contraction estimate: 3 above (single shooting, T = 1), 4 for multiple shooting
    at T = 6 (K = 184, rho h = 12/184: K (rho h)^(J+1)/(J+1)! = 1.39e-4 at J = 3, 1.81e-6 at
    J = 4); with input limits no other; the spec's own value as given."""
    rh = 12.0 / 184
    assert [184 * rh ** (j + 1) / math.factorial(j + 1) for j in (3, 4)] == pytest.approx([1.39e-4, 1.81e-6],
                                                                                        rel=3e-3)
    why = lambda p: dict((c.key, c.why) for c in p.choices)["jacobian_order"]  # noqa: E731
    one, six = plan.newton_plan(model("horizon: 1")), plan.newton_plan(model("horizon: 6"))
    assert one.value("jacobian_order") == six.value("jacobian_order") == 6 and six.value("shooting") == "multiple"
    assert why(one).startswith("series.order, the exact Jacobian; jacobian_order: 3 would be cheaper")
    assert why(six).startswith("series.order, the exact Jacobian; jacobian_order: 4 would be cheaper")
    assert plan.newton_plan(model("horizon: 1;jacobian_order: 2")).value("jacobian_order") == 2
    box = plan.newton_plan(model("horizon: 1", "constraints: {u_min: [-1], u_max: [1]}\n"))
    assert box.value("jacobian_order") == 6
    assert why(box) == "series.order, the exact Jacobian (with input limits no cheaper order is estimated)"
    box = plan.newton_plan(model("horizon: 1;jacobian_order: 3", "constraints: {u_min: [-1], u_max: [1]}\n"))
    assert box.value("jacobian_order") == 3      # taken (tests/test_multiple_parity.py)


def test_multiple_shooting_over_six_seconds():
    """T = 6: K = ceil(12 / 0.06526) = ceil(183.9) = 184 (below T / Ts = 600); rho T = 12 > 10:
    multiple shooting; nodes: the smallest divisor of 184 = 8 x 23 that is >= 12 / ln 100 =
    2.61, i.e. 4, so 46 sub-intervals per node segment; tolerance 0.01 x max(1, 1, 3 x 6) = 0.18."""
    p = plan.newton_plan(model("horizon: 6"))
    assert math.ceil(12.0 / REACH) == 184 and 12 / math.log(100) == pytest.approx(2.6058, abs=1e-4)
    d = dict(p.settings)
    assert (d["intervals"], d["shooting"], d["nodes"], d["segment_intervals"]) == (184, "multiple", 4, 46)
    assert d["residual_tolerance"] == pytest.approx(0.18, rel=1e-15)
    assert d["watchdog"] == algorithms.WATCHDOG == 8.0


def test_the_cap_at_one_sub_interval_per_sample_and_explicit_values():
    """Ts = 0.1 over T = 1: 31 sub-intervals would be shorter than a sample; capped at 10.
    Explicit values are kept and said to be given; hard terminal: tolerance 0.01."""
    p = plan.newton_plan(load_spec_text(SCALAR.replace("sample_time: 0.01", "sample_time: 0.1")
                                        + "  horizon: 1\n", "scalar.yaml"))
    assert p.value("intervals") == 10 and "capped at T/Ts = 10" in p.lines()[1]
    p = plan.newton_plan(model("horizon: 6;intervals: 12;nodes: 3;jacobian_order: 6;terminal: hard"))
    d = dict(p.settings)
    assert (d["intervals"], d["shooting"], d["nodes"], d["segment_intervals"]) == (12, "multiple", 3, 4)
    assert d["residual_tolerance"] == 0.01
    assert [c.why for c in p.choices if c.key in ("intervals", "nodes")] == ["given in the spec"] * 2


def test_auto_picks_multiple_with_a_box_too_and_says_nothing():
    """The box does not change rho (the unconstrained linearisation): T = 6 picks multiple
    shooting with the same 4 nodes of 46 sub-intervals as without it, and no note."""
    import warnings
    box = "constraints: {u_min: [-10], u_max: [10]}\n"
    with warnings.catch_warnings():
        warnings.simplefilter("error", plan.ShootingNote)
        p = plan.newton_plan(model("horizon: 6", box))
    assert (p.value("shooting"), p.value("nodes"), p.value("segment_intervals")) == ("multiple", 4, 46)
    assert (p.value("switches"), p.value("pieces")) == (2, 3)   # SWITCHES_PER_INPUT x NU, + 1
    assert p.lines()[2].startswith("shooting = multiple: rho T = 12 > 10")


def test_explicit_nodes_must_divide_automatic_intervals():
    from gdnmpc_gen.errors import SpecError
    with pytest.raises(SpecError) as info:
        plan.newton_plan(model("horizon: 6;nodes: 5;shooting: multiple"))
    assert info.value.key == "controller.nodes" and "must divide the 184 sub-intervals" in info.value.reason


def test_the_plan_reaches_the_program_the_manifest_and_the_header():
    """The program's settings are the plan's; the manifest records every choice with its
    reason; the header prints the tuning constants as named macros with algorithms/common.py's values."""
    m = model("horizon: 6")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        prog = program.build(m)
    p = plan.newton_plan(m)
    assert prog.settings == p.settings and prog.plan == p.record()
    data = json.loads(emit.manifest(prog, {}))
    assert [(e["key"], e["value"]) for e in data["plan"]] == [(c.key, c.value) for c in p.choices]
    assert data["plan"][1]["why"].startswith("the fewest with (rho h)^(M+1)/(M+1)! <= 1e-12 (rho = 2/s")
    defines = emit_c.CPrinter(prog).setting_defines()
    for name, value in (("STEP_RATIO_LIMIT", 100.0), ("SUFFICIENT_DECREASE", 0.25), ("BACKTRACK", 0.5),
                        ("CONVERGED_MERIT", 1e-30), ("WATCHDOG", 8.0)):
        assert f"#define SCALAR_{name} SCALAR_R({value!r})" in defines
    assert dict(prog.settings)["converged_merit"] == algorithms.CONVERGED_MERIT == 1e-30


def test_a_model_built_without_the_loader_meets_the_same_rules():
    """A Model whose settings were replaced in code (as bench scripts do) is checked by the
    plan against the same rows: nodes that do not divide the sub-intervals are the loader's error."""
    import dataclasses

    from gdnmpc_gen.errors import SpecError
    from gdnmpc_gen.model import ControllerSettings
    m = model("horizon: 6", "constraints: {u_min: [-10], u_max: [10]}\n")
    c = ControllerSettings(**dict(m.controller.items(), shooting="multiple", intervals=20, nodes=3))
    with pytest.raises(SpecError) as info:
        plan.newton_plan(dataclasses.replace(m, controller=c))
    assert (info.value.file, info.value.key) == ("scalar.yaml", "controller.nodes")
    assert "nodes = 3 must divide controller.intervals = 20" in info.value.reason
