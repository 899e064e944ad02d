"""Closed loop on the real plant: generated Python and C controllers give the same
trajectory, the undamped quaternion loop oscillates as the linearised loop predicts
(docs/api.md section 5), and a plant with damping of its own converges."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import sympy as sp

sys.path.insert(0, str(Path(__file__).parent))
from casadi_util import integrate, to_casadi  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
from quadrotor_demo import flow  # noqa: E402  (the plant of `make demo`, tested here)

import buildcache  # noqa: E402
from gdnmpc_gen.emit import cbuild  # noqa: E402
from gdnmpc_gen.spec import load_spec  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
QUAD = ROOT / "specs" / "quadrotor_attitude.yaml"
TANKS = ROOT / "specs" / "coupled_tanks.yaml"


def _load_python(path: Path):
    spec = importlib.util.spec_from_file_location(path.stem + "_closed_loop", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def quad():
    out = buildcache.compiled(QUAD)   # once per run, read only
    py = _load_python(out / "python" / "quadrotor_attitude.py")
    lib = buildcache.shared_lib(out / "c", "quadrotor_attitude")
    return py, cbuild.CModule(lib, out / "c", "quadrotor_attitude")


def test_quaternion_flow_matches_cvodes():
    model = load_spec(QUAD)
    u = sp.symbols("w0:3")
    rhs = [model.F[i] + sum(model.G[i, j] * u[j] for j in range(3)) for i in range(4)]
    w = np.array([1.3, -0.7, 2.1])
    q0 = np.array([0.9, 0.3, -0.2, 0.25]); q0 /= np.linalg.norm(q0)
    frozen = [e.subs(dict(zip(u, w))) for e in rhs]
    ref = integrate(model.x, frozen, q0, 0.4)
    np.testing.assert_allclose(flow(q0, w, 0.4), ref, rtol=1e-11, atol=1e-12)


def _run_quad(py, c, x_ref, steps, x0=(1.0, 0.0, 0.0, 0.0)):
    Ts = py.SAMPLE_TIME
    ctl = py.Controller()
    cc = c.controller()
    assert c.controller_init(cc, None) == 0
    x_py = np.array(x0, dtype=float)
    x_c = x_py.copy()
    traj_py, traj_c = [x_py.copy()], [x_c.copy()]
    for _ in range(steps):
        u_py = ctl.step(x_py, x_ref)
        rc, u_c = c.controller_step(cc, x_c, x_ref)
        assert rc == 0
        x_py = flow(x_py, u_py, Ts)
        x_c = flow(x_c, u_c, Ts)
        traj_py.append(x_py.copy())
        traj_c.append(x_c.copy())
    return np.array(traj_py), np.array(traj_c)


def test_python_and_c_give_the_same_trajectory_over_3000_steps(quad):
    py, c = quad
    a = 0.3
    x_ref = np.array([math.cos(a / 2), math.sin(a / 2), 0.0, 0.0])
    tp, tc = _run_quad(py, c, x_ref, 3000)
    assert np.max(np.abs(tp - tc)) <= 1e-9
    assert np.max(np.abs(np.linalg.norm(tp, axis=1) - 1)) < 1e-12  # the exact flow keeps |q| = 1


def _linear_prediction(m, Ts, mu, e0, steps):
    """Per mode of M (eigenvalue m): lam_k = lam_{k-1} + mu m e_k, e_{k+1} = e_k - Ts m lam_k
    (derived in docs/api.md section 5). Returns the error sequence and the period in samples
    from cos(w) = 1 - Ts mu m^2 / 2 (the loop matrix has determinant 1)."""
    e, lam, out = e0, 0.0, []
    for _ in range(steps):
        out.append(e)
        lam = lam + mu * m * e
        e = e - Ts * m * lam
    return np.array(out), 2 * math.pi / math.acos(1 - Ts * mu * m * m / 2)


def _zero_crossings(s):
    idx = np.nonzero(np.signbit(s[1:]) != np.signbit(s[:-1]))[0]
    return idx + (-s[idx] / (s[idx + 1] - s[idx]))  # linear interpolation


def test_undamped_loop_oscillates_with_the_predicted_period_and_envelope(quad):
    """F = 0: the linearised loop (docs/api.md section 5) has determinant 1, so it predicts
    an undamped oscillation; the period is measured against it. The measured amplitude
    decays slowly instead of staying constant, and the test pins down why: the descent
    step d = M(x_prev) e is orthogonal to the previous state, not to the current one, so
    lam collects a component lam_par along x (the null space of M, where it has no direct
    effect). Then G(x)^T lam_par x_ref = -lam_par G(x)^T e adds a proportional term
    -|lam_par| M e to the loop, an amplitude decay rate of m |lam_par| / 2. The envelope
    A0 exp(-m/2 int |lam_par| dt) from the controller's own lam matches every peak."""
    py, c = quad
    a = 0.3
    x_ref = np.array([math.cos(a / 2), math.sin(a / 2), 0.0, 0.0])
    steps = 3000
    tp, _ = _run_quad(py, c, x_ref, steps)
    ctl = py.Controller()  # replay to read lam along the trajectory (same inputs, same lam)
    lam_par = []
    for x in tp[:-1]:
        ctl.step(x, x_ref)
        lam_par.append(float(ctl.lam @ x))
    v = np.array([-math.sin(a / 2), math.cos(a / 2), 0.0, 0.0])  # roll direction of M at x_ref
    e = (tp[:-1] - x_ref) @ v
    Ts, mu = py.SAMPLE_TIME, py.STEP_SIZE
    m = float(np.linalg.eigvalsh(py.M(x_ref))[-1])          # largest eigenvalue: 1 / (4 * 10)
    assert m == pytest.approx(1 / 40, rel=1e-12)
    pred, period = _linear_prediction(m, Ts, mu, e[0], steps)
    crossings = _zero_crossings(e)
    measured = 2 * float(np.mean(np.diff(crossings)))
    assert measured == pytest.approx(period, rel=0.01), (measured, period)
    bounds = np.r_[0, crossings.astype(int) + 1]
    peaks = np.array([a_ + int(np.argmax(np.abs(e[a_:b_]))) for a_, b_ in zip(bounds[:-1], bounds[1:])])
    amp = np.abs(e[peaks])
    # first half period: the linear prediction
    linear_peak = np.max(np.abs(pred[bounds[1]:bounds[2]]))
    assert amp[1] == pytest.approx(linear_peak, rel=0.03)
    # every later peak: the envelope predicted from lam_par, within 1 %
    envelope = abs(e[0]) * np.exp(-0.5 * m * np.cumsum(np.abs(lam_par)) * Ts)
    np.testing.assert_allclose(amp, envelope[peaks], rtol=0.01)
    assert np.max(np.abs(e)) <= abs(e[0]) * 1.001          # bounded by the initial error
    assert amp[-1] < 0.5 * amp[0]                           # and slowly decaying
    print(f"quaternion roll mode: period {measured * Ts:.4f} s (linear prediction {period * Ts:.4f} s), "
          f"first peak {amp[1]:.4f} (linear {linear_peak:.4f}), "
          f"last peak {amp[-1]:.4f} (envelope {envelope[peaks[-1]]:.4f})")


def test_damped_plant_converges_to_a_reachable_constant_target(tmp_path):
    """coupled_tanks: outflows damp the plant, so the integral action settles. The target
    is an equilibrium (fully actuated), reached within 1e-4 m; the plant is the ORIGINAL
    spec model (sqrt outflows), integrated by CasADi cvodes with the input held over Ts."""
    import casadi as ca

    model = load_spec(TANKS)
    out = buildcache.compiled(TANKS)
    py = _load_python(out / "python" / "coupled_tanks.py")
    n, m = model.nx, model.nu
    x = ca.SX.sym("x", n)
    u = ca.SX.sym("u", m)
    env = {s: x[i] for i, s in enumerate(model.x)}
    F = ca.vertcat(*[to_casadi(model.F[i], env) for i in range(n)])
    G = ca.vertcat(*[ca.horzcat(*[to_casadi(model.G[i, j], env) for j in range(m)]) for i in range(n)])
    Ts = py.SAMPLE_TIME
    plant = ca.integrator("plant", "cvodes", {"x": x, "p": u, "ode": F + G @ u}, 0.0, Ts,
                          {"abstol": 1e-12, "reltol": 1e-12})
    target = np.array([0.55, 0.45])
    xk = np.array([0.5, 0.5])
    ctl = py.Controller()
    errs = []
    T_end = 20.0
    for _ in range(int(round(T_end / Ts))):
        uk = ctl.step(xk, target)
        xk = np.array(plant(x0=xk, p=uk)["xf"]).ravel()
        errs.append(np.max(np.abs(xk - target)))
    errs = np.array(errs)
    assert errs[-1] < 1e-4, errs[-1]
    # and it is a decay, not luck: the late error is far below the early one
    k = len(errs) // 4
    assert errs[-k:].max() < 1e-2 * errs[:k].max()
