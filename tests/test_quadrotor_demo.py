"""`make demo` (examples/quadrotor_demo.py), shortened to 0.3 s with the kick at 0.15 s:
both controllers run, the JSON and PNG are written, and the newton row is the closed loop
of an independent cvodes integration of qdot = 1/2 G(q) w driven by the generated Python
newton module in the preview form (the reference quaternion written here from the paper's
Euler formula)."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import casadi as ca
import numpy as np

from gdnmpc_gen import compiler

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "examples"))
import quadrotor_demo as demo  # noqa: E402


def q_of(phi, theta, psi):
    c, s = math.cos, math.sin
    return np.array([c(phi / 2) * c(theta / 2) * c(psi / 2) + s(phi / 2) * s(theta / 2) * s(psi / 2),
                     s(phi / 2) * c(theta / 2) * c(psi / 2) - c(phi / 2) * s(theta / 2) * s(psi / 2),
                     c(phi / 2) * s(theta / 2) * c(psi / 2) + s(phi / 2) * c(theta / 2) * s(psi / 2),
                     c(phi / 2) * c(theta / 2) * s(psi / 2) - s(phi / 2) * s(theta / 2) * c(psi / 2)])


def q_ref(t):
    return q_of(math.radians(60) * math.sin(2 * math.pi * t / 1.5),
                math.radians(55) * math.sin(2 * math.pi * t / 3.0 + 0.3) - math.radians(10), 0.0)


def test_demo_runs_both_controllers_and_newton_matches_an_independent_loop(tmp_path, monkeypatch):
    monkeypatch.setattr(demo, "T_FINAL", 0.3)
    monkeypatch.setattr(demo, "KICK_T", 0.15)
    monkeypatch.setattr(demo, "REPLAY_NEWTON", 20)
    out = tmp_path / "quadrotor_attitude"
    compiler.compile_spec(ROOT / "specs" / "quadrotor_attitude.yaml", out)
    assert demo.main(str(out)) == 0
    doc = json.loads((out / "demo.json").read_text())
    res = doc["results"]
    assert set(res) == {"Algorithm 3", "newton"}
    assert all(set(r) == {"nominal", "perturbed"} for r in res.values())
    assert doc["c_python_gap"]["Algorithm 3"] <= 1e-12
    assert (out / "demo.png").read_bytes()[:4] == b"\x89PNG"

    # the independent loop: cvodes on the kinematics, the generated Python newton module
    py = demo.load_python(tmp_path / "quadrotor_attitude_newton" / "python" / "quadrotor_attitude.py")
    Ts, H, K = float(py.SAMPLE_TIME), float(py.HORIZON), int(py.INTERVALS)
    x, w = ca.SX.sym("x", 4), ca.SX.sym("w", 3)
    q0, q1, q2, q3 = x[0], x[1], x[2], x[3]
    G = 0.5 * ca.vertcat(ca.horzcat(-q1, -q2, -q3), ca.horzcat(q0, -q3, q2),
                         ca.horzcat(q3, q0, -q1), ca.horzcat(-q2, q1, q0))
    I = ca.integrator("q", "cvodes", {"x": x, "p": w, "ode": G @ w}, 0.0, Ts, {"abstol": 1e-13, "reltol": 1e-13})

    def rate_ref(t, h=1e-6):   # 2 vec(q_ref^-1 qdot_ref), the u_ref the demo feeds newton
        a, qd = q_ref(t), (q_ref(t + h) - q_ref(t - h)) / (2 * h)
        a0, a1, a2, a3 = a[0], -a[1], -a[2], -a[3]
        b0, b1, b2, b3 = qd
        return 2 * np.array([a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
                             a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1,
                             a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0])

    ctl = py.Controller()
    xq = q_ref(0.0)
    err_roll = []
    for k in range(300):
        t = k * Ts
        ctl.u_ref = rate_ref(t)
        u = ctl.step_preview(xq, np.array([q_ref(t + j * H / K) for j in range(K + 1)]))
        r = q_ref(t)
        roll = math.atan2(2 * (xq[0] * xq[1] + xq[2] * xq[3]), 1 - 2 * (xq[1] ** 2 + xq[2] ** 2))
        roll_r = math.atan2(2 * (r[0] * r[1] + r[2] * r[3]), 1 - 2 * (r[1] ** 2 + r[2] ** 2))
        err_roll.append(abs(roll - roll_r))
        xq = np.array(I(x0=xq, p=u)["xf"]).reshape(4)
    mae = float(np.mean(err_roll))
    got = res["newton"]["nominal"]["table"]["roll"]["mae_rad"]
    assert abs(got - mae) <= 1e-9 + 1e-6 * mae
    # and the point of the demo: newton tracks far closer than the paper's Algorithm 3
    assert got < 0.1 * res["Algorithm 3"]["nominal"]["table"]["roll"]["mae_rad"]
