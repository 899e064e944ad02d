"""`gdnmpc-gen simulate`: the closed loop against one written here, C against Python, options.

The independent loop is a CasADi cvodes integrator on the pendulum of the spec, written
out by hand below (not reference.System), driving the generated Python module's
Controller directly; simulate's CSV must reproduce it to the integrators' agreement."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from click.testing import CliRunner

from gdnmpc_gen import compiler
from gdnmpc_gen.cli import main
from gdnmpc_gen.validate import load_generated_python

ROOT = Path(__file__).resolve().parents[1]
PEND_NEWTON = ROOT / "specs" / "pendulum_newton.yaml"
PEND_SERIES = ROOT / "specs" / "damped_pendulum.yaml"
M_, L_, G_, B_ = 1.0, 0.5, 9.81, 0.1   # the parameters of both pendulum specs
TS = 0.01


def pendulum_plant(Ts=TS):
    """theta' = omega, omega' = -g/l sin(theta) - b/(m l^2) omega + tau/(m l^2), tau held."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    ode = ca.vertcat(x[1], -G_ / L_ * ca.sin(x[0]) - B_ / (M_ * L_ ** 2) * x[1] + u[0] / (M_ * L_ ** 2))
    I = ca.integrator("p", "cvodes", {"x": x, "p": u, "ode": ode}, 0.0, Ts, {"abstol": 1e-12, "reltol": 1e-12})
    return lambda xv, uv: np.array(I(x0=xv, p=uv)["xf"]).reshape(2)


def read_csv(path):
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    head, body = rows[0], rows[1:]
    num = np.array([[float(v) if v != "" else np.nan for v in r] for r in body])
    return head, num


def simulate(args, tmp_path):
    r = CliRunner().invoke(main, ["simulate", *map(str, args)], catch_exceptions=False)
    return r.exit_code, r.output


@pytest.fixture(scope="module")
def newton_py(tmp_path_factory):
    out = tmp_path_factory.mktemp("pn")
    compiler.compile_spec(PEND_NEWTON, out)
    return load_generated_python(out / "python" / "pendulum_newton.py", "pendulum_newton")


def test_newton_preview_closed_loop_matches_an_independent_cvodes_loop(tmp_path, newton_py):
    """The spec's time-varying reference (0.2 sin t, 0.2 cos t) in the preview form, a start
    given by --x0 and a kick at 0.1 s, 0.3 s: simulate --python against the loop written here,
    and --c against --python to 1e-12."""
    py = newton_py
    code, out = simulate([PEND_NEWTON, "--python", "--x0", "0.1,-0.2", "--duration", "0.3",
                          "--disturbance", "0.1:0.05,0", "--csv", tmp_path / "py.csv"], tmp_path)
    assert code == 0, out
    head, got = read_csv(tmp_path / "py.csv")
    assert head == ["t", "theta", "omega", "theta_ref", "omega_ref", "tau", "code"]
    assert got.shape == (31, 7)
    assert "preview form" in out

    plant = pendulum_plant()
    ref = lambda t: np.array([0.2 * math.sin(t), 0.2 * math.cos(t)])  # noqa: E731
    K, H = int(py.INTERVALS), float(py.HORIZON)
    ctl = py.Controller()
    x = np.array([0.1, -0.2])
    xs, us = [x.copy()], []
    for k in range(30):
        if k == 10:
            x = x + np.array([0.05, 0.0])
        nodes = np.array([ref(k * TS + j * H / K) for j in range(K + 1)])
        u = ctl.step_preview(x, nodes)
        us.append(u[0])
        x = plant(x, u)
        xs.append(x.copy())
    xs = np.array(xs)
    assert np.max(np.abs(got[:, 1:3] - xs)) < 1e-9
    assert np.max(np.abs(got[:-1, 5] - np.array(us))) < 1e-9
    assert np.max(np.abs(got[:, 3:5] - np.array([ref(k * TS) for k in range(31)]))) < 1e-15
    assert np.all(got[:-1, 6] == 0)
    # the summary's final error is the CSV's last row's
    final = float(np.max(np.abs(xs[-1] - ref(0.3))))
    assert f"final {final:.4g}" in out

    code, out_c = simulate([PEND_NEWTON, "--c", "--x0", "0.1,-0.2", "--duration", "0.3",
                            "--disturbance", "0.1:0.05,0", "--csv", tmp_path / "c.csv",
                            "--plot", tmp_path / "c.png"], tmp_path)
    assert code == 0, out_c
    _, got_c = read_csv(tmp_path / "c.csv")
    assert np.nanmax(np.abs(got_c - got)) <= 1e-12
    png = (tmp_path / "c.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10000
    assert "step time of the C controller" in out_c and "median" in out_c


def test_series_default_scenario_is_validates_and_matches_an_independent_loop(tmp_path):
    """damped_pendulum (Algorithm 2) with the spec's own scenario: the start is validate's
    first closed-loop start, lam0 Algorithm 1 from x_ref(0) to x_ref(Ts); the loop written
    here with the generated module's Controller on cvodes agrees."""
    from gdnmpc_gen.spec import load_spec
    from gdnmpc_gen.validate import checks

    gen = tmp_path / "gen"
    code, out = simulate([PEND_SERIES, "--python", "-o", gen, "--duration", "0.2",
                          "--csv", tmp_path / "s.csv"], tmp_path)
    assert code == 0, out
    assert (gen / "c" / "damped_pendulum.c").is_file()
    _, got = read_csv(tmp_path / "s.csv")
    py = load_generated_python(gen / "python" / "damped_pendulum.py", "damped_pendulum")
    model = load_spec(PEND_SERIES).at()
    ref = lambda t: np.array([0.2 * math.sin(t), 0.2 * math.cos(t)])  # noqa: E731
    x0 = checks.Context(model=model, py=py, samples=1).closed_loop_starts(ref(0.0))[0][1]
    assert np.array_equal(got[0, 1:3], x0)
    ctl = py.Controller(py.offline_init(ref(0.0), ref(TS)))
    plant = pendulum_plant()
    x = x0.copy()
    xs = [x.copy()]
    for k in range(20):
        x = plant(x, ctl.step(x, ref(k * TS)))
        xs.append(x.copy())
    assert np.max(np.abs(got[:, 1:3] - np.array(xs))) < 1e-9


@pytest.mark.parametrize("args, option", [
    (["--x0", "1,2,3"], "--x0"),
    (["--x0", "1,abc"], "--x0"),
    (["--reference", "sin(t), q"], "--reference"),
    (["--reference", "0.3"], "--reference"),
    (["--reference", "0.3, (t"], "--reference"),
    (["--duration", "-1"], "--duration"),
    (["--disturbance", "5:0,0"], "--disturbance"),
    (["--disturbance", "0.1"], "--disturbance"),
    (["--plot", "p.jpg"], "--plot"),
    (["--frobnicate"], "--frobnicate"),
])
def test_a_bad_option_exits_2_naming_it(tmp_path, args, option):
    code, out = simulate([PEND_NEWTON, *args], tmp_path)
    assert code == 2
    assert option in out


def test_a_bad_spec_exits_2(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(PEND_NEWTON.read_text().replace("sample_time: 0.01", "sample_time: -1"))
    code, out = simulate([bad, "--duration", "0.1"], tmp_path)
    assert code == 2 and "sample_time" in out


@pytest.mark.parametrize("backend", ["--python", "--c"])
def test_a_failed_step_exits_1_with_its_code(tmp_path, backend):
    """From 1e8 rad/s the pendulum's Newton step overflows: every step returns -2 (non-finite
    result), the zero input is held, the run is reported failed."""
    code, out = simulate([PEND_NEWTON, backend, "--x0", "1e8,1e8", "--duration", "0.05",
                          "--csv", tmp_path / "f.csv"], tmp_path)
    assert code == 1, out
    assert "FAILED steps, code -2 (non-finite result): 5" in out
    _, got = read_csv(tmp_path / "f.csv")
    assert np.all(got[:-1, 6] == -2) and np.all(got[:-1, 5] == 0.0)


def test_multiple_shooting_with_a_moving_reference_takes_the_preview_form(tmp_path):
    """Multiple shooting has the preview form: with the spec's moving reference simulate runs
    controller_step_preview with x_ref at the sub-interval nodes t + j T / K and says so;
    the loop written here with the same module and plant, and C against Python."""
    spec = tmp_path / "pendulum_ms.yaml"
    text = PEND_NEWTON.read_text().replace("name: pendulum_newton", "name: pendulum_ms")
    spec.write_text(text.replace("controller:\n", "controller:\n  shooting: multiple\n  intervals: 12\n  nodes: 4\n", 1))
    code, out = simulate([spec, "--python", "--x0", "0.1,-0.2", "--duration", "0.05", "--csv", tmp_path / "py.csv"],
                         tmp_path)
    assert code == 0, out
    assert "preview form: x_ref at the sub-interval nodes" in out
    _, got = read_csv(tmp_path / "py.csv")
    compiler.compile_spec(spec, tmp_path / "gen")
    py = load_generated_python(tmp_path / "gen" / "python" / "pendulum_ms.py", "pendulum_ms")
    assert py.SHOOTING == "multiple" and hasattr(py.Controller, "step_preview")
    plant, ctl = pendulum_plant(), py.Controller()
    ref = lambda t: np.array([0.2 * math.sin(t), 0.2 * math.cos(t)])  # noqa: E731
    K, T = int(py.INTERVALS), float(py.HORIZON)
    x, xs = np.array([0.1, -0.2]), [np.array([0.1, -0.2])]
    for k in range(5):
        x = plant(x, ctl.step_preview(x, np.array([ref(k * TS + j * T / K) for j in range(K + 1)])))
        xs.append(x.copy())
    assert np.max(np.abs(got[:, 1:3] - np.array(xs))) < 1e-9
    # the held reference is another loop (the preview matters)
    held, x = py.Controller(), np.array([0.1, -0.2])
    for k in range(5):
        x = plant(x, held.step(x, ref(k * TS)))
    assert np.max(np.abs(x - xs[-1])) > 1e-6
    code, out_c = simulate([spec, "--c", "--x0", "0.1,-0.2", "--duration", "0.05", "--csv", tmp_path / "c.csv"],
                           tmp_path)
    assert code == 0, out_c
    assert np.nanmax(np.abs(read_csv(tmp_path / "c.csv")[1] - got)) <= 1e-12
