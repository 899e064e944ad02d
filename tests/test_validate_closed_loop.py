"""`validate`'s closed loop tells the truth (issue 8): starts off the reference, next to
the NMPC and to doing nothing, a reference the plant can follow, bounded time, step-size
guidance. Each test plants a case whose right verdict is known independently."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import buildcache
import untimed
from gdnmpc_gen.cli import main
from gdnmpc_gen.compiler import compile_spec
from gdnmpc_gen.spec import load_spec, load_spec_text
from gdnmpc_gen.validate import checks, command
from gdnmpc_gen.validate.reference import System

ROOT = Path(__file__).resolve().parents[1]
PENDULUM = (ROOT / "specs" / "damped_pendulum.yaml").read_text()
TANKS = ROOT / "specs" / "coupled_tanks.yaml"
CARTPOLE = ROOT / "tests" / "specs" / "cartpole_simplified.yaml"


def run(spec, capsys, **kw) -> tuple[int, dict]:
    kw.setdefault("budget", untimed.BUDGET)
    rc = command(spec, as_json=True, progress=False, **kw)
    return rc, json.loads(capsys.readouterr().out)


def by_name(doc) -> dict:
    return {c["name"]: c for c in doc["checks"]}


def failed(doc) -> set[str]:
    return {c["name"] for c in doc["checks"] if not c["passed"]}


def pendulum_without_validation(tmp_path, name="pend_default", point="[0, 0]", extra="") -> Path:
    """The shipped damped pendulum with every validation setting at its default."""
    text = PENDULUM.split("validation:")[0].replace("name: damped_pendulum", f"name: {name}")
    text = text.replace("  point: [0, 0]", f"  point: {point}") + extra
    p = tmp_path / f"{name}.yaml"
    p.write_text(text)
    return p


def test_cartpole_that_algorithm_3_cannot_hold_fails_closed_loop_only(capsys):
    # AutoGenU's cart-pole upright with Algorithm 3: M is zero on the angle row, so the
    # angle error is never seen; started 0.005..0.01 rad off, the pole falls
    rc, doc = run(CARTPOLE, capsys)
    assert rc == 1 and failed(doc) == {"closed_loop"}
    cl = by_name(doc)["closed_loop"]["figures"]
    assert cl["reference"].startswith("equilibrium nearest x-bar")
    for s in cl["starts"]:
        assert not s["passed"]
        # the error grows: the last fifth is worse than the first (or the run diverged)
        assert float(s["tail_over_head_rms"]) > 1.0  # "inf" (JSON) when it diverged
        # the start lies in the validation region: |s_i| in [0.5, 1] x radius 0.01
        off = np.abs(np.array(s["x0"]) - np.array([0, math.pi, 0, 0]))
        assert np.all((off >= 0.005 - 1e-12) & (off <= 0.01 + 1e-12))
        # |e0|_Q by hand from the start and Q = diag(2.5, 10, 0.01, 0.01)
        e0 = np.array(s["x0"]) - np.array([0, math.pi, 0, 0])
        assert s["start_error"] == pytest.approx(math.sqrt(e0 @ np.diag([2.5, 10, 0.01, 0.01]) @ e0), rel=1e-9)


def test_coupled_tanks_that_do_stabilise_still_pass(capsys):
    rc, doc = run(TANKS, capsys)
    assert rc == 0, failed(doc)
    cl = by_name(doc)["closed_loop"]["figures"]
    assert cl["reference"] == "validation.reference (spec)"
    assert len(cl["starts"]) == 2
    for s in cl["starts"]:
        assert s["passed"] and s["tail_over_head_rms"] < 1.0
        assert s["cost_ratio_nothing"] < 1.0
        # the feed-forward alone also settles (the outflows damp the levels), but slower
        assert s["error_cost"] < s["error_cost_feedforward"]


def test_pendulum_with_every_validation_default_passes_on_the_equilibrium(tmp_path, capsys):
    rc, doc = run(pendulum_without_validation(tmp_path), capsys)
    assert rc == 0, [c["note"] for c in doc["checks"] if not c["passed"]]
    cl = by_name(doc)["closed_loop"]["figures"]
    assert cl["reference"].startswith("equilibrium nearest x-bar, x_e = [0, 0]")
    assert all(s["cost_ratio_nothing"] < 1.0 for s in cl["starts"])


def test_default_reference_is_an_equilibrium_with_its_feed_forward(tmp_path):
    # pendulum about 0.3 rad: held by tau = m g l sin(0.3) (hand value), x_e = x-bar
    spec = pendulum_without_validation(tmp_path, "pend_tilted", "[0.3, 0]")
    m = load_spec(spec)
    x_e, u_e, miss = checks.equilibrium(System.from_model(m), [0.3, 0.0])
    assert np.allclose(x_e, [0.3, 0.0], atol=1e-15)
    assert u_e[0] == pytest.approx(1.0 * 9.81 * 0.5 * math.sin(0.3), rel=1e-12)
    assert miss < 1e-14
    # cart-pole expanded about a moving state (dy = 0.1): no input holds it, the nearest
    # equilibrium has the cart at rest and the pole upright with zero force
    text = CARTPOLE.read_text().replace("point: [0, pi, 0, 0]",
                                        "point: [0, pi, 0.1, 0]")
    cp = load_spec_text(text, "cp.yaml")
    x_e, u_e, miss = checks.equilibrium(System.from_model(cp), [0, math.pi, 0.1, 0])
    assert miss < 1e-12
    assert abs(x_e[2]) < 1e-12 and abs(x_e[3]) < 1e-12
    assert abs(math.sin(x_e[1])) < 1e-9 and abs(u_e[0]) < 1e-9


def test_reference_the_plant_cannot_follow_is_named(tmp_path, monkeypatch):
    # theta = 0.05 sin(2 pi t) with omega_ref = 0: theta' = omega cannot hold, the miss is
    # max |0.1 pi cos(2 pi t)| = 0.1 pi (relative to max(1, |xdot_ref|) = 1)
    spec = pendulum_without_validation(
        tmp_path, "pend_bad_ref", extra="validation:\n  reference: [0.05*sin(2*pi*t), 0]\n")
    m = load_spec(spec)
    ctx = checks.Context(model=m, py=None, samples=1)
    _, kind = ctx.reference()
    assert "NOT a trajectory of the plant" in kind
    miss = float(kind.split("= ")[1].split(" ")[0])
    assert miss == pytest.approx(0.1 * math.pi, rel=1e-2)


def test_initial_state_is_the_first_start_and_starts_are_seeded(tmp_path):
    spec = pendulum_without_validation(
        tmp_path, "pend_x0", extra="validation:\n  initial_state: [0.1, -0.2]\n  starts: 3\n  radius: 0.2\n")
    m = load_spec(spec)
    assert m.validation.initial_state == (0.1, -0.2) and m.validation.starts == 3
    ctx = checks.Context(model=m, py=None, samples=1)
    s1 = ctx.closed_loop_starts(np.zeros(2))
    s2 = checks.Context(model=m, py=None, samples=1).closed_loop_starts(np.zeros(2))
    assert [lbl for lbl, _ in s1] == ["validation.initial_state", "seeded start 1",
                                      "seeded start 2", "seeded start 3"]
    assert np.array_equal(s1[0][1], [0.1, -0.2])
    for (_, a), (_, b) in zip(s1, s2):
        assert np.array_equal(a, b)  # seeded: the same starts every run
    for _, x0 in s1[1:]:
        assert np.all((np.abs(x0) >= 0.1) & (np.abs(x0) <= 0.2))


def test_a_controller_worse_than_doing_nothing_fails(tmp_path, capsys):
    # plant a defect: the generated Python step pushes the opposite way
    gen = tmp_path / "gen"
    compile_spec(TANKS, gen)
    py = gen / "python" / "coupled_tanks.py"
    text = py.read_text()
    marker = "    def step(self, x_meas, x_ref):"
    assert marker in text
    text = text.replace(marker, marker.replace("def step", "def _step_ok") , 1)
    text += ("\n\ndef _reversed(self, x_meas, x_ref):\n"
             "    u = self._step_ok(x_meas, x_ref)\n"
             "    return 2 * np.asarray(_step_u_ref) - u\n\n"
             "Controller.step = _reversed\n")
    # u_ref of the tanks' reference (0.55, 0.45): u = a sqrt(2 g h) / k per pump (hand)
    g = 9.81
    u1 = 4.0e-4 * math.sqrt(2 * g * 0.55) / 5.0e-4
    u2 = (5.0e-4 * math.sqrt(2 * g * 0.45) - 4.0e-4 * math.sqrt(2 * g * 0.55)) / 5.0e-4
    text += f"\n_step_u_ref = [{u1!r}, {u2!r}]\n"
    py.write_text(text)
    rc, doc = run(TANKS, capsys, generated_dir=gen)
    assert rc == 1 and "closed_loop" in failed(doc)
    note = by_name(doc)["closed_loop"]["note"]
    assert "did not come down" in note or "diverged" in note or "worse than doing nothing" in note


def test_every_check_stops_at_its_budget(capsys, tmp_path):
    """validation.budget is the whole run's: compiling counts (a compile that does not fit is
    stopped and is the one failed row), and every check that polls the deadline stops at
    its share of what is left, saying so."""
    rc, doc = run(TANKS, capsys, budget=1e-6)
    assert rc == 1 and [c["name"] for c in doc["checks"]] == ["compile"]
    assert doc["checks"][0]["figures"]["timed_out"] and "compiling the spec did not finish" in doc["checks"][0]["note"]
    compile_spec(TANKS, tmp_path / "gen")
    rc, doc = run(TANKS, capsys, budget=1e-6, generated_dir=tmp_path / "gen")
    assert rc == 1
    timed = [c for c in doc["checks"] if c["figures"].get("timed_out")]
    assert {c["name"] for c in timed} >= {"tpbvp", "closed_loop"}, doc["checks"]
    for c in timed:
        assert not c["passed"] and "share of validation.budget = 1e-06 s (the whole validate's)" in c["note"]


def test_step_size_guidance_matches_the_hand_value(tmp_path, capsys):
    # tanks: M = G R^-1 G' = (k/A)^2 / R I = I, Q_f = I, so 1/(Ts lambda_max) = 1/0.01 = 100
    r = CliRunner().invoke(main, ["check", str(TANKS)])
    assert r.exit_code == 0
    assert "largest safe mu at x-bar 1/(Ts lambda_max(M Q_f M)) = 100" in r.stdout
    assert "warning" not in r.stderr
    hot = tmp_path / "hot.yaml"
    hot.write_text(TANKS.read_text().replace("step_size: 10 ", "step_size: 250 "))
    r = CliRunner().invoke(main, ["check", str(hot)])
    assert r.exit_code == 0
    assert "warning: controller.step_size = 250 exceeds the largest safe step 100" in r.stderr
    assert "twice it" in r.stderr
    rc, doc = run(TANKS, capsys)
    assert doc["step_size"]["safe_step_size"] == pytest.approx(100.0, rel=1e-12)
    assert doc["step_size"]["warning"] == ""


def test_validation_keys_are_checked_by_the_loader(tmp_path):
    from gdnmpc_gen.errors import SpecError
    base = PENDULUM.split("validation:")[0]
    for extra, key in (("validation:\n  initial_state: [0.1]\n", "validation.initial_state"),
                       ("validation:\n  starts: 0\n", "validation.starts"),
                       ("validation:\n  starts: 101\n", "validation.starts"),
                       ("validation:\n  budget: 0\n", "validation.budget"),
                       ("validation:\n  tolerances: {closed_loop_nmpc: -1}\n",
                        "validation.tolerances.closed_loop_nmpc")):
        with pytest.raises(SpecError) as e:
            load_spec_text(base + extra, "p.yaml")
        assert f"key '{key}'" in str(e.value)
    m = load_spec_text(base + "validation:\n  tolerances: {closed_loop_nmpc: 100}\n", "p.yaml")
    assert m.validation.tolerance("closed_loop_nmpc", math.inf) == 100


def test_a_plant_that_runs_away_is_a_diverged_start_not_a_crash(capsys):
    # tests/data/hexacopter.yaml keeps AutoGenU's mu = 100, 1.7e7 x the safe step: lam0
    # does not converge and the first input throws the plant out of cvodes' reach. That
    # is a diverged start with its time, reported per start, and every other check still
    # gives its figure (agreement used to crash on an explicit Euler step of the model)
    # compiled once per run (tests/buildcache.py, shared with test_emit_c): the checks are the test
    hexa = ROOT / "tests" / "data" / "hexacopter.yaml"
    rc, doc = run(hexa, capsys, generated_dir=buildcache.compiled(hexa))
    by = by_name(doc)
    assert rc == 1 and "closed_loop" in failed(doc)
    assert by["agreement"]["passed"] and by["agreement"]["figure"] < 1e-12
    for s in by["closed_loop"]["figures"]["starts"]:
        assert "the plant integration failed" in s["why"]
        assert math.isfinite(s["start_error"]) and s["start_error"] > 0
    assert doc["step_size"]["warning"].startswith("controller.step_size = 100 exceeds")
