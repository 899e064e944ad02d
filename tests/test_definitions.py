"""Spec `definitions:`: named intermediate expressions, inlined at AST level.

The reference for every equivalence test is a twin spec in tests/data with each
definition inlined by hand: both must compile to byte-identical C and Python (all files,
once the spec's SHA-256 in the header lines is masked), give the same SymPy model and the
same CasADi reference. Every error names the file, the key and the line."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import sympy as sp

from gdnmpc_gen.compiler import compile_spec
from gdnmpc_gen.errors import SpecError
from gdnmpc_gen.spec import MAX_INLINED_NODES, load_spec, load_spec_text
from gdnmpc_gen.validate.reference import System

DATA = Path(__file__).resolve().parent / "data"
PAIRS = [("cstr_definitions", "cstr_inlined"), ("hexa_definitions", "hexa_inlined")]


def _masked(path: Path, sha: str) -> bytes:
    return path.read_bytes().replace(sha.encode(), b"<spec sha256>")


@pytest.mark.parametrize("with_defs, inlined", PAIRS, ids=[p[0] for p in PAIRS])
def test_definitions_compile_to_the_same_code_as_the_inlined_spec(with_defs, inlined, tmp_path):
    outs, shas = [], []
    for stem in (with_defs, inlined):
        # the same file name in two folders: the header lines then differ only by the hash
        src = tmp_path / stem / "spec.yaml"
        src.parent.mkdir()
        src.write_bytes((DATA / f"{stem}.yaml").read_bytes())
        out = tmp_path / stem / "gen"
        compile_spec(src, out)
        outs.append(out)
        shas.append(load_spec(src).source_sha256)
    assert shas[0] != shas[1]
    files = sorted(p.relative_to(outs[0]) for p in outs[0].rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(outs[1]) for p in outs[1].rglob("*") if p.is_file())
    kernels = [f for f in files if f.suffix in (".c", ".h", ".py")]
    assert len(kernels) == 4          # <name>.c, <name>.h, test_<name>.c, <name>.py
    for rel in files:
        if rel.name == "manifest.json":
            continue
        a, b = _masked(outs[0] / rel, shas[0]), _masked(outs[1] / rel, shas[1])
        assert a == b, rel
        raw_a, raw_b = (outs[0] / rel).read_bytes(), (outs[1] / rel).read_bytes()
        # and the hash is the only difference: the lines that differ all carry it
        diff = [(x, y) for x, y in zip(raw_a.splitlines(), raw_b.splitlines()) if x != y]
        assert all(shas[0].encode() in x and shas[1].encode() in y for x, y in diff), rel
    man = [json.loads((o / "manifest.json").read_text()) for o in outs]
    for m, sha in zip(man, shas):
        assert m.pop("spec_sha256") == sha
        m.pop("files")
    assert man[0] == man[1]


@pytest.mark.parametrize("with_defs, inlined", PAIRS, ids=[p[0] for p in PAIRS])
def test_definitions_give_the_same_model_and_reference(with_defs, inlined):
    a, b = load_spec(DATA / f"{with_defs}.yaml"), load_spec(DATA / f"{inlined}.yaml")
    assert a.F == b.F and a.G == b.G
    assert sp.simplify(a.F - b.F) == sp.zeros(a.nx, 1)
    # the CasADi reference folds the stored ASTs: definitions are already inlined there
    ra, rb = System.from_model(a), System.from_model(b)
    rng = np.random.default_rng(1)
    x_bar = np.array([float(v) for v in a.x_bar])
    for _ in range(5):
        x = x_bar + 0.05 * rng.standard_normal(a.nx) * np.maximum(1.0, np.abs(x_bar))
        fa, fb = ra.f(x), rb.f(x)
        assert np.max(np.abs(fa - fb)) <= 1e-14 * max(1.0, np.max(np.abs(fb)))
        Ga, Gb = np.array(ra.G_fun(x)), np.array(rb.G_fun(x))
        assert np.max(np.abs(Ga - Gb)) <= 1e-14 * max(1.0, np.max(np.abs(Gb)))


def test_cstr_rate_is_the_arrhenius_law_at_the_operating_point():
    """A hand calculation: dcB/dt at x-bar with q = 0 is k1 cA - k2 cB."""
    m = load_spec(DATA / "cstr_definitions.yaml")
    cA, cB, theta = 2.14, 1.09, 114.2
    k1 = 1.287e12 * np.exp(-9758.3 / (theta + 273.15))
    k2 = 1.287e12 * np.exp(-9758.3 / (theta + 273.15))
    x = m.x
    got = float(m.F[1].subs({x[0]: sp.Rational("2.14"), x[1]: sp.Rational("1.09"),
                             x[2]: sp.Rational("114.2"), x[3]: 0}))
    assert got == pytest.approx(k1 * cA - k2 * cB, rel=1e-13)
    assert float(m.G[0, 0].subs({x[0]: sp.Rational("2.14")})) == pytest.approx(5.1 - 2.14)


BASE = """\
name: demo
states: [x, v]
inputs: [u]
parameters:
  k: 2.0
  period: 4
definitions:
  spring: -k*x
  omega: 2*pi/period
  push: u/2
dynamics:
  f:
    - v
    - spring + push
cost:
  Q: [1, omega]
  R: [1]
expansion:
  order: 3
series:
  order: 4
controller:
  sample_time: 0.01
  step_size: 1/omega
validation:
  reference: [0.1*sin(omega*t), 0.1*omega*cos(omega*t)]
"""
FILE = "demo.yaml"


def err(text: str) -> SpecError:
    with pytest.raises(SpecError) as info:
        load_spec_text(text, FILE)
    return info.value


def edit(old: str, new: str, text: str = BASE) -> str:
    assert text.count(old) == 1, old
    return text.replace(old, new)


def test_parameter_only_definitions_work_as_constants_and_in_the_reference():
    m = load_spec_text(BASE, FILE)
    x, u = m.x, sp.Symbol("u0", real=True)
    assert m.F[1] == -2 * x[0] and m.G[1, 0] == sp.Rational(1, 2)
    assert m.Q[1, 1] == sp.pi / 2
    assert m.controller.step_size == pytest.approx(2 / np.pi, rel=1e-15)
    t = sp.Symbol("t", real=True)
    from gdnmpc_gen import expr
    ref = [expr.to_sympy(a, {"t": t}) for a in m.validation.reference]
    assert sp.simplify(ref[0] - sp.Rational(1, 10) * sp.sin(sp.pi * t / 2)) == 0
    assert sp.simplify(ref[1] - sp.pi / 20 * sp.cos(sp.pi * t / 2)) == 0
    assert u not in m.F.free_symbols


@pytest.mark.parametrize("old, new, key, line, fragment", [
    ("  spring: -k*x\n", "  spring: -k*y\n", "definitions.spring", 8,
     "unknown name 'y' in '-k*y'; allowed here: k, period, u, v, x"),
    ("  spring: -k*x\n", "  spring: -k*omega\n", "definitions.spring", 8,
     "definition 'spring' uses 'omega', which is defined after it"),
    ("  spring: -k*x\n", "  spring: -k*spring\n", "definitions.spring", 8,
     "definition 'spring' refers to itself"),
    ("  spring: -k*x\n", "  x: -k\n", "definitions.x", 8,
     "duplicate name 'x': already used in states[0]"),
    ("  spring: -k*x\n", "  k: 3\n", "definitions.k", 8,
     "duplicate name 'k': already used in parameters"),
    ("  spring: -k*x\n", "  int: -k*x\n", "definitions.int", 8, "is a C keyword"),
    ("  spring: -k*x\n", "  lambda: -k*x\n", "definitions.lambda", 8, "is a Python keyword"),
    ("  spring: -k*x\n", "  t: -k*x\n", "definitions.t", 8, "reserved for the time variable"),
    ("  spring: -k*x\n", "  spring: x/0\n", "definitions.spring", 8, "is not finite"),
    ("  spring: -k*x\n", "  spring: __import__('os')\n", "definitions.spring", 8,
     "is not allowed in an expression"),
    ("  spring: -k*x\n", "  spring: [1, 2]\n", "definitions.spring", 8,
     "expected a single value, got a list"),
    ("  Q: [1, omega]\n", "  Q: [1, spring]\n", "cost.Q[1]", 16,
     "definition 'spring' depends on state 'x', which cannot appear here"),
    ("  step_size: 1/omega\n", "  step_size: push\n", "controller.step_size", 24,
     "definition 'push' depends on input 'u'"),
    ("[0.1*sin(omega*t), 0.1*omega*cos(omega*t)]", "[spring, 0]", "validation.reference[0]", 26,
     "definition 'spring' depends on state 'x'"),
])
def test_definition_errors_name_file_key_and_line(old, new, key, line, fragment):
    e = err(edit(old, new))
    assert (e.file, e.key, e.line) == (FILE, key, line), str(e)
    assert fragment in e.reason, e.reason


def test_input_definition_cannot_appear_in_F():
    text = edit("  f:\n    - v\n    - spring + push\n",
                "  F: [v, spring + push]\n  G:\n    - [0]\n    - [1]\n")
    e = err(text)
    assert (e.key, e.line) == ("dynamics.F[1]", 12)
    assert e.reason.startswith("definition 'push' uses input 'u', so it cannot appear in F")
    # a state-only definition is fine there, and the same model as the f: form
    ok = load_spec_text(edit("spring + push]", "spring]", text), FILE)
    assert ok.F[1] == -2 * ok.x[0]


def test_definitions_section_shape_and_empty():
    e = err(edit("definitions:\n  spring: -k*x\n  omega: 2*pi/period\n  push: u/2\n",
                 "definitions: [spring]\n"))
    assert (e.key, e.line, e.reason) == ("definitions", 7, "expected a mapping (key: value lines)")
    plain = BASE.split("definitions:")[0] + "definitions:\ndynamics:" + BASE.split("dynamics:")[1]
    plain = plain.replace("spring + push", "-k*x + u/2").replace("omega", "(2*pi/period)")
    assert load_spec_text(plain, FILE).F == load_spec_text(BASE, FILE).F


def test_chains_of_definitions_are_bounded_after_inlining():
    # d_i = d_{i-1} * d_{i-1}: 2^i nodes once inlined, shared in memory but not in C
    chain = "".join(f"  d{i}: d{i - 1}*d{i - 1}\n" for i in range(1, 16))
    text = edit("  push: u/2\n", "  push: u/2\n  d0: x\n" + chain)
    e = err(text)
    first = next(i for i in range(1, 16) if 2 ** (i + 1) - 1 > MAX_INLINED_NODES)
    assert e.key == f"definitions.d{first}" and e.line == 11 + first
    assert f"more than {MAX_INLINED_NODES} nodes once its definitions are inlined" in e.reason
    # a long but harmless chain of renames is fine
    ok = "".join(f"  e{i}: e{i - 1} + 1\n" for i in range(1, 50))
    m = load_spec_text(edit("  push: u/2\n", "  push: u/2\n  e0: x\n" + ok)
                       .replace("spring + push", "spring + push + e49 - x - 49"), FILE)
    assert m.F[1] == -2 * m.x[0]
    # depth: each e_i adds two call levels; the first over 200 is the error
    deep = "".join(f"  e{i}: sin(sin(e{i - 1}))\n" for i in range(1, 150))
    e = err(edit("  push: u/2\n", "  push: u/2\n  e0: x\n" + deep))
    assert e.key == "definitions.e100" and e.line == 111
    assert "nested deeper than 200 levels once its definitions are inlined" in e.reason
    many = "".join(f"  c{i}: {i}\n" for i in range(198))
    e = err(edit("  push: u/2\n", "  push: u/2\n" + many))
    assert (e.key, e.line) == ("definitions", 7)
    assert e.reason == "at most 200 definitions are supported, got 201"


def test_check_names_definitions_in_the_summary(tmp_path):
    from click.testing import CliRunner
    from gdnmpc_gen import cli
    path = tmp_path / "demo.yaml"
    path.write_text(BASE)
    r = CliRunner().invoke(cli.main, ["check", str(path)])
    assert r.exit_code == 0
    assert re.search(r"2 parameters, 3 definitions, dynamics f,", r.output), r.output
