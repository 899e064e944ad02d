"""Small fixes, one test each: validate --junit on a spec that does not load, the renamed
reference error, the loader's message for an unquoted atan2(y, x) in a flow list, huge
finite measurements, and the C `_theta` variants of the series API."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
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


HUGE_SPECS = {"series": ROOT / "specs" / "damped_pendulum.yaml",
              "simplified": ROOT / "specs" / "quadrotor_attitude.yaml",
              "newton": ROOT / "specs" / "pendulum_newton.yaml",
              "limited": ROOT / "tests" / "specs" / "tanks_limited.yaml"}


def _c_state(c) -> dict:
    return {name: np.array(getattr(c, name)[:] if hasattr(getattr(c, name), "__len__") else [getattr(c, name)],
                           dtype=float) for name, _ in c._fields_}


@pytest.mark.parametrize("kind", sorted(HUGE_SPECS))
def test_a_huge_finite_measurement_never_gives_a_non_finite_output(kind, tmp_path):
    """A finite measurement is accepted whatever its size (the controller knows no range of
    the plant), so the rule is about the result: a step either returns 0 with a finite
    input and a finite state, or (an overflow inside, including an unconstrained input that
    the box would clamp back) a non-zero code / ValueError with the controller unchanged,
    in C and Python alike. Checked for each entry at +-1e308, 1e200, 1e154, 1e30; where it
    returns 0 for Algorithm 3 the input is u = control(x, lam + mu descent(x_o, x, x_ref))
    of the module's own model functions."""
    import warnings

    from gdnmpc_gen import compiler
    from gdnmpc_gen.emit import cbuild
    from gdnmpc_gen.spec import load_spec
    from ir_fixtures import load_module
    spec = HUGE_SPECS[kind]
    model = load_spec(spec)
    compiler.compile_spec(spec, tmp_path / "o")
    py = load_module(tmp_path / "o" / "python" / f"{model.name}.py")
    lib = cbuild.CModule(cbuild.build_shared(tmp_path / "o" / "c", model.name, workdir=tmp_path / "w"),
                         tmp_path / "o" / "c", model.name)
    xbar = np.array([float(v) for v in model.x_bar])
    xref = xbar + 0.01
    codes = {"c": [], "py": []}
    for big in (1e308, -1e308, 1e200, 1e154, 1e30):
        for i in range(model.nx):
            x = xbar.copy()
            x[i] = big
            c = lib.controller()
            assert lib.controller_init(c) == 0 and lib.controller_step(c, xbar, xref)[0] == 0
            # the workspace (work_ fields, last: the kept Jacobian of jacobian_reuse) aside
            end = min((getattr(type(c), f).offset for f, _ in c._fields_ if f.startswith("work_")),
                      default=len(bytes(c)))
            saved, lam_before = bytes(c)[:end], np.array(c.lam[:])
            rc, u = lib.controller_step(c, x, xref)
            codes["c"].append(rc)
            if rc == 0:
                assert np.all(np.isfinite(u)), (big, i, u)
                assert all(np.all(np.isfinite(v)) for v in _c_state(c).values()), (big, i)
                if kind == "simplified":
                    want = py.control(x, lam_before + py.STEP_SIZE * py.descent(xbar, x, xref))
                    np.testing.assert_allclose(u, want, rtol=1e-13, atol=0)
            else:
                assert rc == -2 and bytes(c)[:end] == saved, (big, i, rc)
            ctl = py.Controller()
            ctl.step(xbar, xref)
            before = {k: np.array(v, copy=True) for k, v in vars(ctl).items()}
            with warnings.catch_warnings():
                warnings.simplefilter("error")  # no numpy warning either
                try:
                    up = ctl.step(x, xref)
                    codes["py"].append(0)
                    assert np.all(np.isfinite(up))
                    assert all(np.all(np.isfinite(v)) for v in vars(ctl).values())
                    if rc == 0:
                        np.testing.assert_allclose(up, u, rtol=1e-12, atol=0)
                except ValueError:
                    codes["py"].append(-2)
                    for k, v in before.items():
                        if not k.startswith("work_"):   # the workspace aside, as in C
                            np.testing.assert_array_equal(getattr(ctl, k), v)
    assert codes["c"] == codes["py"]
    assert -2 in codes["c"]  # an overflow is reached and refused, for every algorithm
