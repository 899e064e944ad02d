"""`validate` end to end: it passes the pristine generated code and fails, naming the
check, when the generated code is broken on purpose."""

from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

import untimed
from gdnmpc_gen.compiler import compile_spec
from gdnmpc_gen.spec import load_spec
from gdnmpc_gen.validate import checks, command, load_generated_python

ROOT = Path(__file__).resolve().parents[1]
NAME = "quadrotor_attitude"
ALL_CHECKS = {"model", "series", "series_total", "tpbvp", "tpbvp_exact", "tpbvp_residual",
              "descent", "agreement", "closed_loop"}


@pytest.fixture(scope="module")
def short_spec(tmp_path_factory) -> Path:
    """The paper's example with a 0.1 s closed loop, to keep the suite fast."""
    text = (ROOT / "specs" / f"{NAME}.yaml").read_text()
    assert "duration: 1.0" in text
    path = tmp_path_factory.mktemp("spec") / f"{NAME}.yaml"
    path.write_text(text.replace("duration: 1.0", "duration: 0.1"))
    return path


@pytest.fixture(scope="module")
def generated(short_spec, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("gen") / "pristine"
    compile_spec(short_spec, out)
    return out


def run(spec, capsys, **kw) -> tuple[int, dict]:
    kw.setdefault("budget", untimed.BUDGET)
    rc = command(spec, as_json=True, progress=False, **kw)
    doc = json.loads(capsys.readouterr().out)
    return rc, doc


def failed(doc) -> set[str]:
    return {c["name"] for c in doc["checks"] if not c["passed"]}


def test_pristine_code_passes_with_every_figure_and_writes_the_report(short_spec, generated, capsys, tmp_path):
    rc, doc = run(short_spec, capsys, generated_dir=generated, report_dir=tmp_path / "rep")
    assert rc == 0, failed(doc)
    by = {c["name"]: c for c in doc["checks"]}
    assert set(by) == ALL_CHECKS
    for c in doc["checks"]:
        assert isinstance(c["figure"], float) and math.isfinite(c["figure"]), c
        assert c["figure"] <= c["tolerance"] or c["name"] == "descent"
    # F~, G~ are exact for the (linear-in-q) quaternion kinematics with N = 3
    assert by["model"]["figures"]["max_abs_G_error"] < 1e-15
    # the paper's literal sign raises J where the corrected one lowers it
    d = by["descent"]["figures"]
    assert d["max_J_ratio_corrected_sign"] < 1.0 < d["min_J_ratio_paper_sign"]
    cl = by["closed_loop"]["figures"]
    assert cl["steps"] == 100 and cl["cost_ratio"] > 0 and cl["time_per_step_nmpc_s"] > 0
    for png in ("series_error.png", "closed_loop.png", "tpbvp.png"):
        assert (tmp_path / "rep" / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((tmp_path / "rep" / "summary.json").read_text())["passed"] is True


def _patch(path: Path, old: str, new: str, count: int = 1) -> None:
    text = path.read_text()
    assert text.count(old) >= 1, f"pattern {old!r} not in {path.name}"
    path.write_text(text.replace(old, new, count))


def _sub(path: Path, pattern: str, repl: str) -> None:
    text = path.read_text()
    new, k = re.subn(pattern, repl, text, count=1, flags=re.M)
    assert k == 1, f"pattern {pattern!r} not in {path.name}"
    path.write_text(new)


def flip_descent_sign(d: Path):
    # the paper's literal update lam - mu M e
    _patch(d / "python" / f"{NAME}.py", "    return _d\n", "    return [-v for v in _d]\n")


def drop_series_term(d: Path):
    # forget the t^2 coefficient of x(t)
    _patch(d / "python" / f"{NAME}.py", "    return a, b, c\n", "    a[2] = 0.0\n    return a, b, c\n")


def perturb_python_G(d: Path):
    _sub(d / "python" / f"{NAME}.py", r"^(    _g\[1\] = .*)$", r"\1 + 1e-3")


def perturb_c_G(d: Path):
    _sub(d / "c" / f"{NAME}.c", r"^(    g\[1\] = [^;]*);", r"\1 + 1e-3;")


@pytest.mark.parametrize("breaker, catcher", [
    (flip_descent_sign, "descent"),
    (drop_series_term, "series"),
    (perturb_python_G, "model"),
    (perturb_c_G, "agreement"),
])
def test_broken_generated_code_fails_naming_the_check(breaker, catcher, short_spec, generated, capsys, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(generated, broken)
    breaker(broken)
    rc, doc = run(short_spec, capsys, generated_dir=broken, samples=3)
    assert rc == 1
    assert catcher in failed(doc)
    if catcher == "agreement":
        note = next(c["note"] for c in doc["checks"] if c["name"] == "agreement")
        assert note == "C and Python differ in: G"
        assert failed(doc) == {"agreement"}  # the Python side is untouched


def test_terminal_table_names_the_failing_check(short_spec, generated, capsys, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(generated, broken)
    perturb_python_G(broken)
    rc = command(short_spec, generated_dir=broken, samples=2, progress=False, budget=untimed.BUDGET)
    out = capsys.readouterr().out
    assert rc == 1
    row = next(line for line in out.splitlines() if line.startswith("model "))
    assert row.split()[-1] == "FAIL"
    assert "check(s) FAILED" in out.splitlines()[-1]


def test_bad_spec_exits_2(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text((ROOT / "specs" / f"{NAME}.yaml").read_text().replace("[-q1/2, -q2/2, -q3/2]",
                                                                         "[-q1/2, __import__('os'), -q3/2]"))
    assert command(bad, progress=False) == 2
    assert "dynamics.G[0][1]" in capsys.readouterr().err


def test_samples_lie_on_the_unit_sphere_only_for_norm_preserving_dynamics(generated):
    m = load_spec(ROOT / "specs" / f"{NAME}.yaml")
    py = load_generated_python(generated / "python" / f"{NAME}.py", NAME)
    ctx = checks.Context(model=m, py=py, seed=3, samples=5)
    assert ctx.on_sphere
    assert np.allclose(np.linalg.norm(ctx.points, axis=1), 1.0, atol=1e-15)
    # the costate scale: the state moves by MOTION * radius over Ts (first order)
    lam = ctx.costate(ctx.points[0])
    assert abs(ctx.Ts * np.max(np.abs(ctx.exact.M(ctx.points[0]) @ lam)) - checks.MOTION * 0.2) < 1e-15
    pend = load_spec(ROOT / "specs" / "damped_pendulum.yaml")
    ctx2 = checks.Context(model=pend, py=py, seed=3, samples=5)  # py unused by the sampler
    assert not ctx2.on_sphere
    assert np.all(np.abs(ctx2.points) <= 0.2)


def test_generated_module_that_does_not_import_fails_with_exit_1(short_spec, generated, capsys, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(generated, broken)
    _patch(broken / "python" / f"{NAME}.py", "def _F(x):", "def _F(x)")  # a syntax error
    rc, doc = run(short_spec, capsys, generated_dir=broken)
    assert rc == 1
    assert failed(doc) == {"import"} and "SyntaxError" in doc["checks"][0]["note"]


def test_spec_tolerances_are_applied_and_unknown_keys_rejected(short_spec, generated, capsys, tmp_path):
    text = short_spec.read_text()
    assert "  seed: 0\n" in text
    tight = tmp_path / f"{NAME}.yaml"
    # a closed-loop bound below the measured tracking error must fail that check alone
    tight.write_text(text.replace("  seed: 0\n", "  seed: 0\n  tolerances: {closed_loop: 1.0e-6}\n"))
    rc, doc = run(tight, capsys, generated_dir=generated, samples=2)
    cl = next(c for c in doc["checks"] if c["name"] == "closed_loop")
    assert rc == 1 and failed(doc) == {"closed_loop"} and cl["tolerance"] == 1e-6
    typo = tmp_path / "typo.yaml"
    typo.write_text(text.replace("  seed: 0\n", "  seed: 0\n  tolerances: {seris: 1.0e-6}\n"))
    assert command(typo, generated_dir=generated, progress=False) == 2
    msg = capsys.readouterr().err
    assert "key 'validation.tolerances.seris'" in msg and "unknown key 'seris'" in msg
