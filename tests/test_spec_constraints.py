"""Hostile specs for the state constraints (constraints.x_min, x_max, path, terminal,
penalty, smoothing; docs/constraints.md): each names the file, the key and the problem."""

from __future__ import annotations

import math

import pytest
import sympy as sp

from gdnmpc_gen.errors import SpecError
from gdnmpc_gen.model import state_symbols
from gdnmpc_gen.spec import load_spec_text

FILE = "demo.yaml"
BASE = """\
name: demo
states: [x, v]
inputs: [u]
parameters:
  k: 2.0
  vmax: 0.5
dynamics:
  F: [v, -k*x]
  G:
    - [0]
    - [1]
cost:
  Q: [1, 1]
  R: [1]
expansion:
  order: 3
series:
  order: 6
controller:
  sample_time: 0.01
  step_size: 1
  algorithm: newton
  horizon: 0.5
constraints:
"""


def err(text: str) -> SpecError:
    with pytest.raises(SpecError) as info:
        load_spec_text(text, FILE)
    return info.value


def check(e: SpecError, key: str, line: int, *fragments: str) -> None:
    assert e.file == FILE and e.key == key and e.line == line, (e.file, e.key, e.line, e.reason)
    for frag in fragments:
        assert frag in e.reason, (frag, e.reason)


def test_bounds_and_path_become_h_le_0_in_order():
    m = load_spec_text(BASE + "  x_max: [.inf, vmax]\n  x_min: [-1, null]\n  path: [x**2 + v**2 - 4]\n"
                       "  penalty: 100\n  smoothing: 10\n", FILE)
    x, v = state_symbols(2)
    sc = m.state_constraints
    # per state x_max then x_min, then path: -1 - x, v - 1/2, x^2 + v^2 - 4
    assert [sp.simplify(a - b) for a, b in zip(sc.path, (-1 - x, v - sp.Rational(1, 2), x**2 + v**2 - 4))] == [0] * 3
    assert sc.labels == ("constraints.x_min[0]", "constraints.x_max[1]", "constraints.path[0]")
    assert (sc.penalty, sc.smoothing) == (100.0, 10.0)
    assert m.limits is None   # no u_min/u_max: no input box


@pytest.mark.parametrize("body, key, line, frags", [
    ("  path: [x - 1, v, k - 3]\n", "constraints.path[2]", 25, ("'k - 3'", "depends on no state")),
    ("  path: [x*u]\n", "constraints.path[0]", 25, ("input 'u'", "mixed input-state")),
    ("  terminal: [x + u]\n", "constraints.terminal[0]", 25, ("input 'u'", "terminal")),
    ("  path: [x + w]\n", "constraints.path[0]", 25, ("'w'",)),
    ("  x_min: [1, 0]\n  x_max: [0.5, 1]\n", "constraints.x_max[0]", 26, ("x_min = 1", "x_max = 0.5")),
    ("  x_min: [0]\n", "constraints.x_min", 25, ("2 bounds",)),
    ("  x_max: [1, 2, 3]\n", "constraints.x_max", 25, ("2 bounds",)),
    ("  path: x - 1\n", "constraints.path", 25, ()),
    ("  path: [x - 1]\n  penalty: -1\n", "constraints.penalty", 26, ()),
    ("  path: [x - 1]\n  smoothing: 0\n", "constraints.smoothing", 26, ()),
    ("  penalty: 10\n", "constraints.penalty", 25, ("x_min, x_max, path or terminal",)),
    ("  x_max: [.inf, null]\n", "constraints.x_max", 25, ("no finite bound",)),
    ("  path: [x - 1]\n  paths: [v]\n", "constraints.paths", 26, ("unknown key",)),
    ("  path: ['__import__(\"os\")']\n", "constraints.path[0]", 25, ()),
    ("  path: [x - 1]\n  multipliers: 1\n", "constraints.multipliers", 26, ("true or false", "1")),
    ("  path: [x - 1]\n  multiplier_floor: 3\n", "constraints.multiplier_floor", 26, ("needs multipliers: true",)),
    ("  path: [x - 1]\n  multipliers: true\n  multiplier_floor: -3\n", "constraints.multiplier_floor", 27, ()),
    ("  terminal: [x - 1]\n  multipliers: true\n", "constraints.multipliers", 26, ("path constraints",)),
    ("  path: [x - 1]\n  multiplier_gain: 3\n", "constraints.multiplier_gain", 26, ("needs multipliers: true",)),
    ("  path: [x - 1]\n  multipliers: true\n  multiplier_step: 0\n", "constraints.multiplier_step", 27, ()),
    ("  multipliers: true\n", "constraints.multipliers", 25, ("x_min, x_max, path or terminal",)),
])
def test_hostile_constraints(body, key, line, frags):
    check(err(BASE + body), key, line, *frags)


def test_multipliers_keys_reach_the_model():
    m = load_spec_text(BASE + "  path: [x - 1]\n  multipliers: true\n  multiplier_floor: 7\n"
                       "  multiplier_gain: 300\n  multiplier_step: 0.5\n", FILE)
    sc = m.state_constraints
    assert (sc.multipliers, sc.multiplier_floor, sc.multiplier_gain, sc.multiplier_step) == (True, -7.0, 300.0, 0.5)
    plain = load_spec_text(BASE + "  path: [x - 1]\n", FILE).state_constraints
    assert (plain.multipliers, plain.multiplier_floor, plain.multiplier_gain, plain.multiplier_step) == (False, -5.0, 0.0, 0.1)


@pytest.mark.parametrize("algorithm", ["simplified", "series"])
def test_algorithms_1_to_3_refuse_state_constraints(algorithm):
    text = BASE.replace("  algorithm: newton\n  horizon: 0.5\n", f"  algorithm: {algorithm}\n")
    check(err(text + "  x_max: [1, 1]\n"), "constraints.x_max", 24, f"algorithm {algorithm}", "need algorithm newton")


def test_multiple_shooting_refuses_terminal_constraints_and_takes_path_ones():
    """Its sweep's terminal relation has no term for a terminal penalty (newton_qf is Q_f);
    path constraints are in the Hamiltonian of every node's segment (tests/test_crane_multiple.py)."""
    text = BASE.replace("  horizon: 0.5\n", "  horizon: 0.5\n  shooting: multiple\n")
    e = err(text + "  terminal: [x - 1]\n")
    assert e.file == FILE and e.key == "controller.shooting", (e.key, e.reason)
    assert "terminal constraints" in e.reason
    model = load_spec_text(text + "  x_max: [1, 1]\n", FILE)
    assert model.controller.shooting == "multiple" and model.state_constraints.path


def test_terminal_constraints_need_the_weight_terminal():
    text = BASE.replace("  horizon: 0.5\n", "  horizon: 0.5\n  terminal: hard\n")
    check(err(text + "  terminal: [x - 1]\n"), "constraints.terminal", 26, "terminal: weight")


def test_runtime_parameter_in_a_path_constraint_is_refused():
    text = BASE.replace("  vmax: 0.5\n", "  vmax: {value: 0.5, runtime: true}\n")
    check(err(text + "  path: [v - vmax]\n"), "constraints.path[0]", 25, "runtime parameter 'vmax'")


def test_box_and_state_constraints_together():
    m = load_spec_text(BASE + "  u_min: [-1]\n  u_max: [1]\n  x_max: [.inf, 0.5]\n", FILE)
    assert m.limits.u_max == (1.0,) and math.isinf(m.limits.u_max[0]) is False
    assert len(m.state_constraints.path) == 1
