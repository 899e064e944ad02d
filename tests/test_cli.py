"""CLI: exit codes and messages of check/init, lazy wiring of compile/validate."""

from __future__ import annotations

import subprocess
import sys

import pytest
from click.testing import CliRunner

from gdnmpc_gen import __version__, cli
from gdnmpc_gen.spec import load_spec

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
                       capture_output=True, text=True, cwd=tmp_path, timeout=120)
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
