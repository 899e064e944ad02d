"""Hand-built models for the symbolic-core tests (no spec file involved)."""

from __future__ import annotations

import sympy as sp

from gdnmpc_gen.model import ControllerSettings, Model, ValidationSettings, state_symbols


def make_model(F, G, *, Q=None, R=None, Q_f=None, N=3, M=8, x_bar=None, name="test",
               Ts=0.001, mu=200.0, algorithm="simplified") -> Model:
    F = sp.ImmutableMatrix(F)
    G = sp.ImmutableMatrix(G)
    n, m = G.shape
    eye = lambda k: sp.ImmutableMatrix(sp.eye(k))
    return Model(
        name=name, description="", source=f"{name}.yaml", source_sha256="0" * 64,
        states=tuple(f"s{i}" for i in range(n)), inputs=tuple(f"i{j}" for j in range(m)),
        parameters=(), F=F.reshape(n, 1), G=G,
        Q=sp.ImmutableMatrix(Q) if Q is not None else eye(n),
        R=sp.ImmutableMatrix(R) if R is not None else eye(m),
        Q_f=sp.ImmutableMatrix(Q_f) if Q_f is not None else eye(n),
        taylor_order=N, x_bar=tuple(sp.sympify(v) for v in (x_bar or [0] * n)), series_order=M,
        controller=ControllerSettings(sample_time=Ts, step_size=mu, tolerance=1e-3,
                                      max_iterations=1000, algorithm=algorithm),
        validation=ValidationSettings(radius=(0.1,) * n, samples=4, seed=0, duration=1.0,
                                      reference=None))


def quaternion_model(**kw) -> Model:
    q0, q1, q2, q3 = state_symbols(4)
    h = sp.Rational(1, 2)
    G = [[-h * q1, -h * q2, -h * q3],
         [h * q0, -h * q3, h * q2],
         [h * q3, h * q0, -h * q1],
         [-h * q2, h * q1, h * q0]]
    kw.setdefault("R", sp.diag(10, 15, 20))
    kw.setdefault("x_bar", [1, 0, 0, 0])
    return make_model([0, 0, 0, 0], G, name="quadrotor_attitude", **kw)


def pendulum_model(**kw) -> Model:
    """theta' = omega, omega' = -(g/l) sin(theta) - b omega + u / (m l^2)."""
    th, om = state_symbols(2)
    g, l, b, mass = sp.Rational(981, 100), sp.Rational(1, 2), sp.Rational(1, 10), 1
    F = [om, -(g / l) * sp.sin(th) - b * om]
    G = [[0], [sp.Integer(1) / (mass * l ** 2)]]
    return make_model(F, G, name="pendulum", **kw)
