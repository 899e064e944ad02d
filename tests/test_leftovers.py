"""Small fixes, one test each: validate --junit on a spec that does not load, the renamed
reference error, the loader's message for an unquoted atan2(y, x) in a flow list, huge
finite measurements, and the C `_theta` variants of the series API."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

from click.testing import CliRunner

from gdnmpc_gen import cli

ROOT = Path(__file__).resolve().parents[1]


def test_validate_junit_on_a_spec_that_does_not_load(tmp_path):
    """Exit code 2 as before, and the JUnit file holds one failing testcase naming the error."""
    bad = tmp_path / "broken.yaml"
    bad.write_text((ROOT / "specs" / "damped_pendulum.yaml").read_text().replace("sample_time: 0.01",
                                                                                 "sample_time: -1"))
    out = tmp_path / "rep" / "junit.xml"
    res = CliRunner().invoke(cli.main, ["validate", str(bad), "--junit", str(out)])
    assert res.exit_code == 2, res.output
    root = ET.parse(out).getroot()
    assert root.tag == "testsuites" and root.get("tests") == "1" and root.get("failures") == "1"
    (suite,) = root.findall("testsuite")
    assert suite.get("name") == "broken"
    (case,) = suite.findall("testcase")
    assert case.get("name") == "spec"
    fail = case.find("failure")
    assert fail is not None and "SpecError" in fail.get("message") and "controller.sample_time" in fail.get("message")
    # the same error the command prints
    assert "controller.sample_time" in res.output


def test_the_reference_error_does_not_shadow_the_builtin():
    """validate/reference.py's error is CasadiReferenceError (a GdnmpcError, raised on a
    malformed AST as before); no name of the module shadows a Python builtin."""
    import builtins

    import pytest

    from gdnmpc_gen.errors import GdnmpcError
    from gdnmpc_gen.validate import checks, nmpc, reference
    for mod in (reference, nmpc, checks):
        assert not [n for n in vars(mod) if n in vars(builtins) and not n.startswith("__")
                    and vars(mod)[n] is not vars(builtins)[n]], mod.__name__
    assert issubclass(reference.CasadiReferenceError, GdnmpcError)
    assert issubclass(reference.ShootingNotConverged, reference.CasadiReferenceError)
    with pytest.raises(reference.CasadiReferenceError, match="malformed expression AST"):
        reference.fold(("bogus",), {})


def test_an_unquoted_atan2_in_a_flow_list_is_explained(tmp_path):
    """Before: 'expected a list of 2 expressions (one per state), got 3'. Now the message
    names the key and the line, shows the two halves and says to quote; quoted, it loads
    and equals the block-list spelling."""
    import re

    import pytest

    from gdnmpc_gen.errors import SpecError
    from gdnmpc_gen.spec import load_spec
    src = (ROOT / "specs" / "damped_pendulum.yaml").read_text()
    block = "  f:\n    - omega\n    - -g/l*sin(theta) - b/(m*l**2)*omega + tau/(m*l**2)"
    assert block in src
    bad = tmp_path / "flow.yaml"
    bad.write_text(src.replace(block, "  f: [atan2(omega, 1), -g/l*sin(theta) + tau]"))
    with pytest.raises(SpecError) as e:
        load_spec(bad)
    msg = str(e.value)
    assert "dynamics.f" in msg and "flow.yaml:13" in msg and "'atan2(omega', '1)'" in msg
    assert re.search(r'quote it: "atan2\(omega, 1\)"', msg)
    r = tmp_path / "r.yaml"
    r.write_text(src.replace("R: [1]", "R: [atan2(1, 2)]"))
    with pytest.raises(SpecError, match=r"cost.R.*'atan2\(1', '2\)'.*quote it"):
        load_spec(r)
    good = tmp_path / "quoted.yaml"
    good.write_text(src.replace(block, '  f: ["atan2(omega, 1)", -g/l*sin(theta) + tau]'))
    ref = tmp_path / "block.yaml"
    ref.write_text(src.replace(block, "  f:\n    - atan2(omega, 1)\n    - -g/l*sin(theta) + tau"))
    assert load_spec(good).F == load_spec(ref).F and load_spec(good).G == load_spec(ref).G
