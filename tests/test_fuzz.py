"""A seeded fuzz campaign over the spec loader and the whole compile path (issue 11,
deliverable 5): YAML mutations of every spec in specs/ and random expressions in the
dynamics. Every input must end in success or the tool's own error (SpecError /
GdnmpcError in process, exit 2 on the command line), never a traceback, and `compile`
writes nothing outside its output directory. Bounded: derandomised hypothesis with fixed
example counts (about a minute in all on 2 cores)."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gdnmpc_gen.cli import main
from gdnmpc_gen.compiler import compile_spec
from gdnmpc_gen.errors import GdnmpcError, SpecError
from gdnmpc_gen.spec import load_spec_text

ROOT = Path(__file__).resolve().parents[1]
SPECS = {p.name: p.read_text() for p in sorted((ROOT / "specs").glob("*.yaml"))}

# values a user (or a typo) puts where a scalar was
TOKENS = ["0", "-1", "1", "1e309", "-1e309", ".nan", ".inf", "-.inf", "nan", "inf", "pi",
          "sqrt(-1)", "x/0", "1/0", "log(0)", "''", "'a b'", "[]", "{}", "[1, 2]", "null",
          "~", "yes", "no", "0x10", "1_000", "1e-320", "99999999999999999999", "-0",
          "2**2**2**2**2", "sin(", ")", "q0**-1", "abs(q0)", "__import__('os')", "!!str 1",
          "&a 1", "*a", "'\u00e9'", "\"\\x00\"", "3 +", "tau", "omega", "theta", "h1",
          "1e-3", "-1e-12", "100000000", "1.5", "[[1, 0], [0, 1]]", "[[1, 2], [3, 4]]",
          "[1, 0, 0, 0, 0, 0, 0, 0, 0]", "simplified", "series", "newton"]

EXPR_ATOMS = ["q0", "q1", "q2", "q3", "theta", "omega", "h1", "h2", "tau", "u1", "p",
              "0", "1", "2.5", "1e-3", "pi", "g", "l", "m", "k1", "A"]
FUNCS = ["sin", "cos", "tan", "asin", "acos", "atan", "sinh", "cosh", "tanh", "exp", "log",
         "sqrt", "abs"]


def _expr(depth: int):
    leaf = st.sampled_from(EXPR_ATOMS)
    if depth == 0:
        return leaf
    sub = _expr(depth - 1)
    return st.one_of(
        leaf,
        st.tuples(sub, st.sampled_from(["+", "-", "*", "/", "**"]), sub).map(lambda t: f"({t[0]} {t[1]} {t[2]})"),
        st.tuples(st.sampled_from(FUNCS), sub).map(lambda t: f"{t[0]}({t[1]})"),
        st.tuples(sub, sub).map(lambda t: f"atan2({t[0]}, {t[1]})"),
        sub.map(lambda e: f"-{e}"))


def _mutate(text: str, ops) -> str:
    lines = text.splitlines()
    for kind, i, tok in ops:
        if not lines:
            break
        i %= len(lines)
        line = lines[i]
        if kind == "delete":
            del lines[i]
        elif kind == "duplicate":
            lines.insert(i, line)
        elif kind == "value":
            # replace the value after the first ': ' (or a list item's '- ')
            m = re.match(r"^(\s*(?:- )?[A-Za-z_][A-Za-z0-9_]*:\s+|\s*- )(.*)$", line)
            if m:
                lines[i] = m.group(1) + tok
        elif kind == "indent":
            lines[i] = "  " + line
        elif kind == "dedent":
            lines[i] = line.lstrip()
        elif kind == "truncate":
            lines[i] = line[: max(0, len(line) // 2)]
        elif kind == "expr":
            m = re.match(r"^(\s*- )(.*)$", line)
            if m:
                lines[i] = m.group(1) + f'"{tok}"'
    return "\n".join(lines) + "\n"


_ops = st.lists(st.tuples(st.sampled_from(["delete", "duplicate", "value", "value", "value",
                                           "indent", "dedent", "truncate"]),
                          st.integers(0, 200), st.sampled_from(TOKENS)), min_size=1, max_size=4)


def _load(text: str, name: str):
    """A Model, or None after the tool's own error; anything else fails the test."""
    try:
        return load_spec_text(text, name)
    except SpecError as e:
        assert e.file == name and str(e).startswith(name), str(e)
        return None


@settings(max_examples=400, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(spec=st.sampled_from(sorted(SPECS)), ops=_ops)
def test_yaml_mutations_load_or_fail_cleanly(spec, ops):
    _load(_mutate(SPECS[spec], ops), spec)


@settings(max_examples=300, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(spec=st.sampled_from(sorted(SPECS)), line=st.integers(0, 200), e=_expr(3))
def test_random_dynamics_expressions_load_or_fail_cleanly(spec, line, e):
    _load(_mutate(SPECS[spec], [("expr", line, e)]), spec)


def _snapshot(d: Path) -> set[str]:
    return {str(p.relative_to(d)) for p in d.rglob("*")}


@settings(max_examples=40, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(spec=st.sampled_from(sorted(SPECS)), ops=st.one_of(st.just([]), _ops), e=_expr(2),
       line=st.integers(0, 200))
def test_mutated_specs_compile_or_fail_cleanly_writing_only_their_dir(spec, ops, e, line, tmp_path_factory):
    work = tmp_path_factory.mktemp("fuzz")
    text = _mutate(_mutate(SPECS[spec], ops), [("expr", line, e)])
    src = work / spec
    src.write_text(text)
    before = _snapshot(work)
    out = work / "out"
    try:
        compile_spec(src, out)
        ok = True
    except GdnmpcError as err:
        assert str(err).strip(), "an error without a message"
        ok = False
    after = _snapshot(work)
    extra = {p for p in after - before if not (p == "out" or p.startswith("out" + os.sep))}
    assert not extra, f"compile wrote outside DIR: {sorted(extra)}"
    if ok:
        assert (out / "manifest.json").is_file()
    else:
        assert not out.exists(), "a failed compile left output behind"


@pytest.mark.parametrize("spec", sorted(SPECS))
def test_command_line_never_prints_a_traceback(spec, tmp_path):
    # a handful of hostile mutations through the real CLI: exit 0 or 2, no traceback
    runner = CliRunner()
    for ops in ([("value", 3, "1e309")], [("value", 7, "sqrt(-1)")], [("truncate", 9, "")],
                [("delete", 1, ""), ("dedent", 5, "")], [("value", 12, "[[1, 2], [3, 4]]")],
                [("expr", 10, "log(0)")], [("expr", 11, "(q0 / (h1 - h1))")]):
        src = tmp_path / spec
        src.write_text(_mutate(SPECS[spec], ops))
        for args in (["check", str(src)], ["compile", str(src), "-o", str(tmp_path / "o")]):
            r = runner.invoke(main, args)
            assert r.exit_code in (0, 2), (args, ops, r.output)
            assert "Traceback" not in r.output and r.exception is None or isinstance(r.exception, SystemExit), \
                (args, ops, r.output)
