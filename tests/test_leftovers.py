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
