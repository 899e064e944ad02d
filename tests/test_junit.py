"""`validate --junit FILE`: JUnit XML with one <testcase> per check and a <failure> for
each failed one, parsed back with xml.etree and compared with the JSON summary of the
same run (pass case, a planted defect, a hand-made summary and the CLI flag)."""

from __future__ import annotations

import json
import math
import re
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from click.testing import CliRunner

import untimed
from gdnmpc_gen import cli
from gdnmpc_gen.compiler import compile_spec
from gdnmpc_gen.validate import command, report

ROOT = Path(__file__).resolve().parents[1]
NAME = "quadrotor_attitude"
ALL_CHECKS = ["model", "series", "series_total", "tpbvp", "tpbvp_exact", "tpbvp_residual",
              "descent", "agreement", "closed_loop"]


@pytest.fixture(scope="module")
def short_spec(tmp_path_factory) -> Path:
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


def run(spec, capsys, junit, **kw):
    kw.setdefault("budget", untimed.BUDGET)
    rc = command(spec, as_json=True, progress=False, junit=junit, **kw)
    return rc, json.loads(capsys.readouterr().out), ET.parse(junit).getroot()


def fmt(x) -> str:
    return f"{x:.3e}" if isinstance(x, float) else str(x)


def cases(root) -> dict:
    assert root.tag == "testsuites"
    suites = root.findall("testsuite")
    assert len(suites) == 1
    return {c.get("name"): c for c in suites[0].findall("testcase")}


def test_pristine_run_has_one_passing_testcase_per_check(short_spec, generated, capsys, tmp_path):
    rc, doc, root = run(short_spec, capsys, tmp_path / "out" / "junit.xml",
                        generated_dir=generated, samples=2)
    assert rc == 0
    by = cases(root)
    assert list(by) == ALL_CHECKS == [c["name"] for c in doc["checks"]]
    suite = root.find("testsuite")
    assert suite.get("name") == NAME
    assert (suite.get("tests"), suite.get("failures"), suite.get("errors")) == ("9", "0", "0")
    assert root.get("tests") == "9" and root.get("failures") == "0"
    assert root.findall(".//failure") == []
    props = {p.get("name"): p.get("value") for p in suite.iter("property")}
    assert props["spec"] == str(short_spec) and props["generated_dir"] == str(generated)
    for c in doc["checks"]:
        case = by[c["name"]]
        assert case.get("classname") == f"gdnmpc_validate.{NAME}"
        first = case.find("system-out").text.splitlines()[0]
        assert first.startswith(f"{c['name']}: figure {fmt(c['figure'])}, "
                                f"tolerance {fmt(c['tolerance'])}: PASS")


def perturb_python_G(d: Path):
    path = d / "python" / f"{NAME}.py"
    new, k = re.subn(r"^(    _g\[1\] = .*)$", r"\1 + 1e-3", path.read_text(), count=1, flags=re.M)
    assert k == 1
    path.write_text(new)


def test_planted_defect_gives_a_failure_element_per_failed_check(short_spec, generated, capsys,
                                                                 tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(generated, broken)
    perturb_python_G(broken)
    rc, doc, root = run(short_spec, capsys, tmp_path / "junit.xml", generated_dir=broken,
                        samples=2)
    assert rc == 1
    failed = [c for c in doc["checks"] if not c["passed"]]
    assert "model" in {c["name"] for c in failed}
    by = cases(root)
    assert set(by) == set(ALL_CHECKS)
    assert root.find("testsuite").get("failures") == str(len(failed))
    assert len(root.findall(".//failure")) == len(failed)
    for c in doc["checks"]:
        fails = by[c["name"]].findall("failure")
        assert len(fails) == (0 if c["passed"] else 1)
    model = next(c for c in failed if c["name"] == "model")
    assert model["figure"] > model["tolerance"] == 1e-4
    fail = by["model"].find("failure")
    assert fail.get("message") == (f"check model failed: figure {fmt(model['figure'])}, "
                                   f"tolerance 1.000e-04; {model['note']}")
    assert "model: figure" in fail.text and ": FAIL" in fail.text


def test_junit_of_a_hand_made_summary():
    doc = {"spec": "s.yaml", "name": "demo", "passed": False, "seconds": 1.25,
           "generated_dir": None,
           "checks": [{"name": "a", "figure": 1e-12, "tolerance": 1e-9, "passed": True,
                       "figures": {"n": 3}, "note": ""},
                      {"name": "b & c", "figure": "inf", "tolerance": 0.5, "passed": False,
                       "figures": {}, "note": "x < y"}]}
    root = ET.fromstring(report.junit(doc))
    assert (root.get("tests"), root.get("failures"), root.get("time")) == ("2", "1", "1.250")
    by = cases(root)
    assert by["a"].find("system-out").text == "a: figure 1.000e-12, tolerance 1.000e-09: PASS\nn = 3"
    assert by["a"].find("failure") is None
    f = by["b & c"].find("failure")
    assert f.get("message") == "check b & c failed: figure inf, tolerance 5.000e-01; x < y"
    assert f.get("type") == "ValidationCheckFailed"
    props = {p.get("name"): p.get("value") for p in root.iter("property")}
    assert props == {"spec": "s.yaml", "name": "demo"}
    assert report.junit(doc) == report.junit(json.loads(json.dumps(doc)))  # deterministic


def test_cli_junit_flag_writes_the_file(short_spec, tmp_path):
    out = tmp_path / "j.xml"
    try:
        r = CliRunner(mix_stderr=False)
    except TypeError:
        r = CliRunner()
    res = r.invoke(cli.main, ["validate", str(short_spec), "--samples", "2", "--junit", str(out)])
    assert res.exit_code == 0, res.output
    by = cases(ET.parse(out).getroot())
    assert list(by) == ALL_CHECKS
    table = {line.split()[0]: line.split() for line in res.stdout.splitlines()
             if line.split() and line.split()[0] in by}
    for name, case in by.items():
        fig, tol = table[name][1], table[name][2]
        assert case.find("system-out").text.startswith(f"{name}: figure {fig}, tolerance {tol}: PASS")
    assert math.isfinite(float(ET.parse(out).getroot().get("time")))
