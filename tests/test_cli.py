"""CLI: exit codes and messages of check/init, lazy wiring of compile/validate."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from gdnmpc_gen import __version__, cli
from gdnmpc_gen.spec import load_spec
from test_spec import BASE

BAD = """\
name: bad
states: [x]
inputs: [u]
dynamics:
  F: [x]
  G:
    - [y]
cost: {Q: [1], R: [1]}
expansion: {order: 2}
series: {order: 3}
controller: {sample_time: 0.1, step_size: 1}
"""


def runner() -> CliRunner:
    try:
        return CliRunner(mix_stderr=False)
    except TypeError:  # click >= 8.2 always keeps stderr apart
        return CliRunner()


def test_version():
    r = runner().invoke(cli.main, ["--version"])
    assert r.exit_code == 0 and r.output.strip() == f"gdnmpc-gen, version {__version__}"


def test_check_ok_prints_summary(spec_path):
    r = runner().invoke(cli.main, ["check", str(spec_path)])
    assert r.exit_code == 0, r.stderr
    m = load_spec(spec_path)
    assert r.stdout.startswith(f"{spec_path}: ok: {m.name}: {m.nx} states, {m.nu} inputs")
    assert f"N={m.taylor_order}, M={m.series_order}" in r.stdout


def test_check_bad_spec_exits_2_with_message(write_spec):
    path = write_spec(BAD, "bad.yaml")
    r = runner().invoke(cli.main, ["check", str(path)])
    assert r.exit_code == 2
    assert r.stderr.strip().startswith(f"{path}:7, key 'dynamics.G[0][0]': unknown name 'y'")
    assert "allowed here: x" in r.stderr and r.stdout == ""


def test_check_missing_file_exits_2(tmp_path):
    r = runner().invoke(cli.main, ["check", str(tmp_path / "nope.yaml")])
    assert r.exit_code == 2 and "cannot read spec" in r.stderr


def test_check_subprocess_hostile_spec_creates_nothing(tmp_path):
    canary = tmp_path / "CANARY"
    spec = tmp_path / "hostile.yaml"
    spec.write_text(BAD.replace("[y]", f"[\"__import__('os').system('touch {canary}')\"]"))
    p = subprocess.run([sys.executable, "-m", "gdnmpc_gen.cli", "check", str(spec)],
                       capture_output=True, text=True, cwd=tmp_path, timeout=900)
    assert p.returncode == 2
    assert f"{spec}:7, key 'dynamics.G[0][0]'" in p.stderr
    assert "is not allowed in an expression" in p.stderr
    assert not canary.exists()


def test_init_writes_a_spec_that_passes_check(tmp_path):
    out = tmp_path / "plant.yaml"
    r = runner().invoke(cli.main, ["init", "plant", "-o", str(out)])
    assert r.exit_code == 0 and out.exists()
    m = load_spec(out)
    assert (m.name, m.states, m.inputs) == ("plant", ("pos", "vel"), ("force",))
    assert "#" in out.read_text()        # commented
    r = runner().invoke(cli.main, ["check", str(out)])
    assert r.exit_code == 0
    before = out.read_text()
    r = runner().invoke(cli.main, ["init", "plant", "-o", str(out)])
    assert r.exit_code == 2 and "already exists; not overwriting it" in r.stderr
    assert out.read_text() == before


def test_init_default_file_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    r = runner().invoke(cli.main, ["init", "rig"])
    assert r.exit_code == 0 and (tmp_path / "rig.yaml").exists()


def test_init_rejects_bad_name(tmp_path):
    r = runner().invoke(cli.main, ["init", "My-Plant", "-o", str(tmp_path / "x.yaml")])
    assert r.exit_code == 2 and "must match [a-z][a-z0-9_]*" in r.stderr
    assert not (tmp_path / "x.yaml").exists()


def test_every_command_is_implemented():
    """No "not implemented yet" scaffolding: compile and validate import their stage."""
    assert not hasattr(cli, "_lazy")
    for cmd in ("check", "init", "compile", "validate"):
        r = runner().invoke(cli.main, [cmd, "--help"])
        assert r.exit_code == 0 and "not implemented" not in r.output


def test_compile_and_validate_bad_spec_exit_2(write_spec):
    """Whatever stage compile/validate reach, a bad spec is exit 2 with the loader message."""
    path = write_spec(BAD, "bad.yaml")
    for args in (["compile", str(path)], ["validate", str(path)]):
        r = runner().invoke(cli.main, args)
        assert r.exit_code == 2, (args, r.output, r.exception)
        assert "unknown name 'y'" in r.stderr


def test_usage_error_exits_2():
    r = runner().invoke(cli.main, ["check"])
    assert r.exit_code == 2 and "Missing argument" in r.stderr


DATA = Path(__file__).resolve().parent / "data"
ROOT = Path(__file__).resolve().parents[1]


def _compile_subprocess(spec: Path, out: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gdnmpc_gen.cli", "compile", str(spec), "-o", str(out)],
                          capture_output=True, text=True, cwd=spec.parent, timeout=300)


def test_badly_scaled_cstr_compiles_without_numpy_warnings(tmp_path):
    """GRAMPC's CSTR in its own units once failed with numpy overflow warnings and 'non-finite
    constant nan' (the self-test's offline_init diverged at mu = 10); its golden step is
    min(mu, 1/(Ts lambda_max(M Q_f M))) with M from the exact G(x0) (G is affine in x, so
    G~ = G): cA0 - cA, -cB, theta0 - theta for u1 and gamma for u2."""
    from gdnmpc_gen.compiler import build_program
    from gdnmpc_gen import selftest
    p = _compile_subprocess(DATA / "cstr_grampc.yaml", tmp_path / "out")
    assert p.returncode == 0, p.stderr
    assert "Warning" not in p.stderr and p.stderr == ""
    off = selftest.golden(build_program(DATA / "cstr_grampc.yaml"))["offline"]
    cA, cB, th, _ = off["x0"]
    G = np.array([[5.1e3 - cA, 0.0], [-cB, 0.0], [104.9 - th, 0.0], [0.0, 0.1]])
    M = G @ G.T                                   # R = I, Q_f = I
    safe = 1.0 / (2.7777777777777777e-4 * np.linalg.eigvalsh(M @ M).max())
    assert 0.9 * safe < off["step_size"] <= safe   # safe, rounded down to two digits
    assert off["step_size"] < 1e-10                 # mu = 10 would overshoot by ~1e11
    # single precision too: the self-test's inputs are float-representable, so x ~ 1370 is
    # not rounded before x_f - x_ref (the first failure of `make float` here)
    from gdnmpc_gen.emit import cbuild
    for use_float in (False, True):
        text = cbuild.run_selftest(tmp_path / "out" / "c", "cstr_grampc", use_float=use_float, workdir=tmp_path)
        assert text.strip().endswith("52 passed, 0 failed")


def _variant(tmp_path: Path, order: int, R: str) -> Path:
    text = (DATA / "cstr_grampc.yaml").read_text()
    text = text.replace("  order: 6\n", f"  order: {order}\n").replace("R: [1, 1]", f"R: {R}")
    spec = tmp_path / "cstr_variant.yaml"
    spec.write_text(text)
    return spec


def test_compile_overflow_is_a_spec_error_naming_point_and_scaling(tmp_path):
    """The CSTR at series order 40 with R = 1e-6: its power series at a sampled point passes
    1.8e308. Exit 2, a SpecError naming key, point and cause; no numpy warning; no output."""
    spec = _variant(tmp_path, 40, "[1.0e-6, 1.0e-6]")
    p = _compile_subprocess(spec, tmp_path / "out")
    assert p.returncode == 2
    assert "RuntimeWarning" not in p.stderr and "Traceback" not in p.stderr
    msg = p.stderr.strip()
    assert msg.startswith(f"{spec}, key 'dynamics': numeric overflow"), msg
    assert "at the sampled point x = [" in msg and "badly scaled" in msg and "rescale the units" in msg
    assert "near expansion.point = [1370, 950, 110, 108.6]" in msg
    # the point printed is within the golden vectors' +-0.5 box around x-bar
    point = [float(v) for v in msg.split("sampled point x = [")[1].split("]")[0].split(", ")]
    assert np.all(np.abs(np.array(point) - [1370, 950, 110, 108.6]) <= 0.5 + 1e-9)
    assert not (tmp_path / "out").exists()


def test_series_diverging_over_one_sample_is_a_spec_error(tmp_path):
    """Order 20: no overflow, but |a_k| Ts^k grows with k, so no step size makes the offline
    case converge; the message names controller.sample_time and the series' growth."""
    spec = _variant(tmp_path, 20, "[1.0e-6, 1.0e-6]")
    r = runner().invoke(cli.main, ["compile", str(spec), "-o", str(tmp_path / "out")])
    assert r.exit_code == 2
    msg = r.stderr.strip()
    assert msg.startswith(f"{spec}, key 'controller.sample_time': the self-test's offline_init case diverges")
    assert "beyond its radius of convergence" in msg and "badly scaled" in msg
    grow = msg.split("|a_k| Ts^k = ")[1]
    first, last = float(grow.split(" at k = 0, ")[0]), float(grow.split(" at k = 0, ")[1].split(" at")[0])
    assert first == pytest.approx(1370, abs=0.6) and last > 1e10 * first
    assert not (tmp_path / "out").exists()


def test_coefficients_past_the_double_range_are_spec_errors(write_spec, tmp_path):
    """exp(800 x) at x-bar = 1, N = 2: the largest Taylor coefficient is 800^2/2 e^800
    = 8.724e352 (log10: 2 log10(800) - log10(2) + 800 / ln 10); G = 1e200 gives M = 1e400."""
    import math
    base = ("name: big\nstates: [x]\ninputs: [u]\n{dyn}\ncost: {{Q: [1], R: [1]}}\n"
            "expansion: {{order: {N}, point: [{xb}]}}\nseries: {{order: 3}}\n"
            "controller: {{sample_time: 0.01, step_size: 1}}\n")
    spec = write_spec(base.format(dyn="dynamics: {F: [exp(800*x)], G: [[1]]}", N=2, xb=1), "big2.yaml")
    r = runner().invoke(cli.main, ["compile", str(spec), "-o", str(tmp_path / "o1")])
    assert r.exit_code == 2
    log10 = 2 * math.log10(800) - math.log10(2) + 800 / math.log(10)
    want = f"{10 ** (log10 - math.floor(log10)):.3f}E+{math.floor(log10)}"
    assert r.stderr.strip() == (f"{spec}:4, key 'dynamics.F[0]': its Taylor coefficient {want} at x-bar "
                                "exceeds the double range (about 1.8e308): the model is badly scaled; "
                                "rescale the units so states and inputs are of order 1")
    spec = write_spec(base.format(dyn="dynamics: {F: [-x], G: [[1.0e200]]}", N=1, xb=0), "big.yaml")
    r = runner().invoke(cli.main, ["compile", str(spec), "-o", str(tmp_path / "o2")])
    assert r.exit_code == 2
    assert r.stderr.startswith(f"{spec}, key 'dynamics': a coefficient of M = G~ R^-1 G~^T exceeds the double range")
    assert not (tmp_path / "o1").exists() and not (tmp_path / "o2").exists()


# --- check refuses what compile would (issue 16 item 4) -------------------------------

# test_spec's spec with algorithm newton, a step size only offline_init reads, a 10 s horizon
DEMO = BASE.replace("  step_size: 1\n", "  step_size: 1000\n  algorithm: newton\n  horizon: 10\n")
assert DEMO != BASE
BOX = "constraints: {u_min: [-1], u_max: [1]}\n"


@pytest.mark.parametrize("extra,tail,key,line,msg", [
    ("  shooting: multiple\n  intervals: 20\n  nodes: 3\n", "", "controller.nodes", 25,
     "nodes = 3 must divide controller.intervals = 20"),
])
def test_check_refuses_newton_combinations_compile_would(write_spec, extra, tail, key, line, msg):
    path = write_spec(DEMO + extra + tail, "combo.yaml")
    r = runner().invoke(cli.main, ["check", str(path)])
    assert r.exit_code == 2 and r.stdout == ""
    assert r.stderr.startswith(f"{path}:{line}, key '{key}': "), r.stderr
    assert msg in r.stderr


def test_check_runtime_parameters_with_multiple_shooting(write_spec):
    text = DEMO.replace("  k: 2.0", "  k: {value: 2.0, runtime: true}") + "  shooting: multiple\n"
    path = write_spec(text, "runtime.yaml")
    r = runner().invoke(cli.main, ["check", str(path)])
    assert r.exit_code == 0 and r.stderr == "", r.stderr   # taken (tests/test_multiple_parity.py)


def test_check_step_size_warning_is_for_the_gradient_algorithms_only(write_spec):
    """mu = 1000 is 10x the safe step 1/(Ts lambda_max(M Q_f M)) = 1/(0.01 * 1) = 100 (M =
    G R^-1 G' = diag(0, 1), Q_f = I): algorithm simplified warns; newton, whose controller
    does not take gradient steps (mu is offline_init's only), does not."""
    newton = runner().invoke(cli.main, ["check", str(write_spec(DEMO, "newton.yaml"))])
    assert newton.exit_code == 0 and newton.stderr == ""
    assert "step size: mu = 1000 (algorithm newton: offline_init only" in newton.stdout
    simple = DEMO.replace("  algorithm: newton\n  horizon: 10\n", "")
    r = runner().invoke(cli.main, ["check", str(write_spec(simple, "simple.yaml"))])
    assert r.exit_code == 0
    assert "largest safe mu at x-bar 1/(Ts lambda_max(M Q_f M)) = 100\n" in r.stdout
    assert r.stderr.startswith("warning: controller.step_size = 1000 exceeds the largest safe step 100 "
                               "at x-bar and twice it")


def test_compile_prints_the_automatic_shooting_choice(write_spec, monkeypatch, tmp_path):
    """compile's note (program.ShootingNote) reaches stderr as one line; the choice itself
    is tests/test_spec.py::test_auto_shooting_never_picks_a_refused_combination."""
    import warnings

    from gdnmpc_gen import compiler, program

    def fake(spec, out_dir):
        warnings.warn(program.ShootingNote(f"{spec}, key 'controller.shooting': auto picks single shooting"))
        return [tmp_path / "x.c"]
    monkeypatch.setattr(compiler, "compile_spec", fake)
    path = write_spec(DEMO + BOX, "auto.yaml")
    r = runner().invoke(cli.main, ["compile", str(path), "-o", str(tmp_path / "out")])
    assert r.exit_code == 0 and r.stdout == f"{tmp_path / 'x.c'}\n"
    assert r.stderr == f"note: {path}, key 'controller.shooting': auto picks single shooting\n"


def test_compile_prints_newtons_automatic_choices_one_line_each(tmp_path):
    """Issue 18: the compiler says what it chose by itself and why, one line each, as the
    manifest records it; the intervals line's rule checked by hand from its own rho:
    the fewest K with (rho T / K)^(M+1) / (M+1)! <= 1e-12."""
    import json

    r = runner().invoke(cli.main, ["compile", str(ROOT / "specs" / "pendulum_newton.yaml"), "-o", str(tmp_path / "out")])
    assert r.exit_code == 0, r.stderr
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("plan: ")]
    plan = json.loads((tmp_path / "out" / "manifest.json").read_text())["plan"]
    prec = json.loads((tmp_path / "out" / "manifest.json").read_text())["precision"]
    assert lines == [f"plan: {c['key']} = {c['value']}: {c['why']}" for c in plan] + [
        f"plan: precision = {prec['value']}: {prec['why']}"]
    assert prec["value"] == "float"   # cond(J) 2.1 on the pendulum (tests/test_embedded_timing.py)
    assert [c["key"] for c in plan] == ["jacobian_order", "intervals", "shooting", "nodes", "residual_tolerance",
                                        "cold_start"]
    intervals = next(c for c in plan if c["key"] == "intervals")
    rho = float(intervals["why"].split("rho = ")[1].split("/s")[0])
    T, M = 0.5, 8   # the spec's horizon and series order
    K = next(k for k in range(1, 1000) if (rho * T / k) ** (M + 1) / math.factorial(M + 1) <= 1e-12)
    assert intervals["value"] == K == 12
    # the Jacobian: the exact one, its line naming the lowest J with K (rho h)^(J+1) / (J+1)! <= 1e-4
    J = next(j for j in range(1, M + 1) if K * (rho * T / K) ** (j + 1) / math.factorial(j + 1) <= 1e-4)
    jac = next(c for c in plan if c["key"] == "jacobian_order")
    assert jac["value"] == M and f"jacobian_order: {J} would be cheaper" in jac["why"] and J == 4
    assert "rho T = %.2f <= 10" % (rho * T) in next(c["why"] for c in plan if c["key"] == "shooting")
    quiet = runner().invoke(cli.main, ["compile", str(ROOT / "specs" / "damped_pendulum.yaml"), "-o", str(tmp_path / "d")])
    assert quiet.exit_code == 0 and quiet.stderr == ""   # Algorithm 2/3: nothing chosen by itself
    assert not [ln for ln in quiet.stdout.splitlines() if ln.startswith("plan: ")]
