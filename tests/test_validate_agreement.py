"""validate's `agreement` on algorithm newton: the C and Python Newton solves are each right
to the rounding of their residual times cond(J), so controller_step's difference is
compared to the tolerance times cond(J) (CasADi's d res / d lam0 at Python's solution,
rounded up to a power of ten, as the C self-test scales its own) times sqrt(K (M+1)) (the
residual's chain of K series of M+1 terms). It must still catch a real disagreement."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gdnmpc_gen import compiler
from gdnmpc_gen.emit import cbuild
from gdnmpc_gen.selftest_newton import newton_jacobian_cond
from gdnmpc_gen.spec import load_spec
from gdnmpc_gen.validate import checks
from ir_fixtures import load_module

ROOT = Path(__file__).resolve().parents[1]


def _built(spec: Path, tmp: Path):
    model = load_spec(spec)
    compiler.compile_spec(spec, tmp / "o")
    py = load_module(tmp / "o" / "python" / f"{model.name}.py")
    lib = cbuild.CModule(cbuild.build_shared(tmp / "o" / "c", model.name, workdir=tmp / "w"), tmp / "o" / "c",
                         model.name)
    return model, py, lib


@pytest.fixture(scope="module")
def pendulum(tmp_path_factory):
    return _built(ROOT / "specs" / "pendulum_newton.yaml", tmp_path_factory.mktemp("pend"))


def test_agreement_reports_cond_j_equal_to_the_ir_tangents(pendulum):
    """The cond(J) the check reports (CasADi, cvodes sensitivities) equals cond(J) of the
    IR's own tangent kernel (interp) at the same solution, to 1e-4; the pristine code passes."""
    model, py, lib = pendulum
    ctx = checks.Context(model=model, py=py, c=lib, seed=0, samples=2)
    r = checks.check_agreement(ctx)
    assert r["passed"], r
    f = r["figures"]
    assert 1.0 <= f["newton_cond_min"] <= f["newton_cond_max"] < 1e3
    program = compiler.build_program(ROOT / "specs" / "pendulum_newton.yaml")
    x0, xr = np.array([0.1, -0.1]), np.array([0.3, 0.0])
    ctl = py.Controller()
    ctl.step(x0, xr)
    want = newton_jacobian_cond(program, x0, xr, ctl.lam, ctl.u_ref)
    got = checks.newton_jacobian_cond(ctx, x0, xr, ctl.lam, ctl.u_ref)
    assert abs(got - want) <= 1e-4 * want, (got, want)


def test_agreement_fails_on_a_planted_disagreement(pendulum):
    """A Python controller whose input is off by 1e-7 relative fails agreement, naming
    controller_step: the scaled tolerance is at most 1e-12 x 100 (cond(J) 4..12 rounded
    up) x sqrt(12 x 9) ~ 1e-9 here."""
    model, py, lib = pendulum

    class Off:
        def __getattr__(self, name):
            return getattr(py, name)

        def Controller(self, lam0=None):  # noqa: N802 - mirrors the module's class
            ctl = py.Controller(lam0)
            step = ctl.step
            ctl.step = lambda x, r: step(x, r) * (1.0 + 1e-7)
            return ctl
    r = checks.check_agreement(checks.Context(model=model, py=Off(), c=lib, seed=0, samples=2))
    assert not r["passed"] and "controller_step" in r["note"]
    assert r["figures"]["controller_step_unscaled"] > 5e-8
    assert r["figures"]["newton_chain_factor"] == pytest.approx((12 * 9) ** 0.5)


def test_agreement_on_the_ill_conditioned_cartpole_passes_scaled(tmp_path):
    """The newton cart-pole (hard terminal): cond(J) ~ 1e5..1e6. Compared from cold starts
    on both sides, C and Python differed by up to 2.9e-6 unscaled (30 iterations of rounding,
    amplified by cond(J)); compared as the check now does, a warm step each from the same
    controller state (C's struct copied into Python's Controller), they agree to the
    scaled bound 1e-12 x cond(J) x sqrt(36 x 13), and the check passes and says so."""
    model, py, lib = _built(ROOT / "tests" / "specs" / "cartpole_newton.yaml", tmp_path)
    r = checks.check_agreement(checks.Context(model=model, py=py, c=lib, seed=0, samples=1))
    f = r["figures"]
    assert f["newton_cond_max"] > 1e4
    assert f["controller_steps_compared"] == checks.AGREEMENT_NEWTON_STEPS  # one sample point
    bound = 1e-12 * checks.cond_factor(f["newton_cond_max"]) * (36 * 13) ** 0.5
    assert f["controller_step_unscaled"] <= bound
    assert r["passed"], r
