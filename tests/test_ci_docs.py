"""The CI jobs in docs/ci.md run as written: the GitLab `script` lines and the GitHub
Actions `run` steps (minus installing the tool and the marketplace actions) pass on a
vendored copy of a shipped spec's C, gate on a stale vendored copy, and leave a JUnit
file with one testcase per check."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import yaml

import untimed
from gdnmpc_gen.compiler import compile_spec

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "ci.md"
CHECKS = ["model", "series", "series_total", "tpbvp", "tpbvp_exact", "tpbvp_residual",
          "descent", "agreement", "closed_loop"]

pytestmark = pytest.mark.skipif(shutil.which("make") is None or shutil.which("gcc") is None,
                                reason="needs make and gcc")


def _blocks() -> tuple[dict, dict]:
    text = DOC.read_text()
    github = re.search(r"`\.github/workflows/controller\.yml`:\n\n```yaml\n(.*?)```", text, re.S)
    gitlab = re.search(r"`\.gitlab-ci\.yml`.*?```yaml\n(.*?)```", text, re.S)
    return yaml.safe_load(github.group(1)), yaml.safe_load(gitlab.group(1))


@pytest.fixture
def repo(tmp_path) -> Path:
    """A user's repository: the spec under control/, its C vendored under firmware/."""
    (tmp_path / "control").mkdir()
    spec = tmp_path / "control" / "pendulum.yaml"
    # the user's spec, with the validate budget out of reach (tests/untimed.py: a verdict
    # that does not depend on how loaded the machine is)
    text = (ROOT / "specs" / "damped_pendulum.yaml").read_text()
    assert "\nvalidation:\n" in text and "budget:" not in text
    spec.write_text(text.replace("\nvalidation:\n", f"\nvalidation:\n  budget: {untimed.BUDGET:.1e}\n", 1))
    out = tmp_path / "vendoring"
    compile_spec(spec, out)
    shutil.copytree(out / "c", tmp_path / "firmware" / "vendor" / "damped_pendulum")
    shutil.rmtree(out)
    return tmp_path


def _run(lines: list[str], cwd: Path, env: dict) -> subprocess.CompletedProcess:
    script = "set -e\n" + "\n".join(lines) + "\n"
    full = dict(os.environ)
    full["PATH"] = str(Path(sys.executable).parent) + os.pathsep + full.get("PATH", "")
    full.update(env)
    return subprocess.run(["bash", "-c", script], cwd=cwd, env=full, capture_output=True,
                          text=True, timeout=600)


def _gitlab(repo: Path):
    _, gitlab = _blocks()
    job = gitlab["controller"]
    assert job["artifacts"]["reports"]["junit"] == "reports/validate.xml"
    return _run(job["script"], repo, job["variables"])


def _junit_cases(path: Path) -> list[tuple[str, int]]:
    root = ET.parse(path).getroot()
    return [(c.get("name"), len(c.findall("failure"))) for c in root.iter("testcase")]


def test_gitlab_job_passes_and_reports_every_check(repo):
    r = _gitlab(repo)
    assert r.returncode == 0, r.stdout + r.stderr
    assert _junit_cases(repo / "reports" / "validate.xml") == [(c, 0) for c in CHECKS]
    assert "damped_pendulum: all checks passed" in r.stdout


def test_gitlab_job_fails_on_a_hand_edited_vendored_file(repo):
    c = repo / "firmware" / "vendor" / "damped_pendulum" / "damped_pendulum.c"
    c.write_text(c.read_text().replace("#include", "/* tuned by hand */\n#include", 1))
    r = _gitlab(repo)
    assert r.returncode == 1                      # diff's exit status stops the job
    assert "tuned by hand" in r.stdout
    assert not (repo / "reports").exists()        # it never got to validate


def test_github_run_steps_pass(repo, tmp_path):
    github, _ = _blocks()
    job = github["jobs"]["nmpc"]
    steps = [s for s in job["steps"] if "run" in s and not s["run"].startswith("pip install")]
    names = [s["name"] for s in steps]
    assert names == ["spec is valid", "vendored C is what the spec compiles to",
                     "vendored C builds and its self-test passes (double and float)",
                     "validate against the CasADi reference"]
    runner_temp = tmp_path / "runner_temp"
    runner_temp.mkdir()
    env = dict(job["env"], RUNNER_TEMP=str(runner_temp))
    r = _run([s["run"] for s in steps], repo, env)
    assert r.returncode == 0, r.stdout + r.stderr
    assert _junit_cases(repo / "reports" / "validate.xml") == [(c, 0) for c in CHECKS]
    assert (repo / "reports" / "validate" / "summary.json").is_file()
    report_step = next(s for s in job["steps"] if s.get("uses", "").startswith(
        "mikepenz/action-junit-report"))
    assert report_step["with"]["report_paths"] == "reports/validate.xml"
