"""program.py: every straight-line kernel against direct SymPy evaluation of the
Taylor model's matrices, and the IR checks themselves."""

import sys
from pathlib import Path

import numpy as np
import pytest
import sympy as sp

sys.path.insert(0, str(Path(__file__).parent))
from models import make_model, pendulum_model, quaternion_model  # noqa: E402

from gdnmpc_gen import interp, ir, program, taylor  # noqa: E402
from gdnmpc_gen.model import state_symbols  # noqa: E402


def _system():
    a, b, c = state_symbols(3)
    return make_model([b * sp.sin(a), sp.exp(c) - 1, a * b], [[1 + a, b], [sp.cos(b), 2], [a * c, 1]],
                      R=sp.Matrix([[2, 1], [1, 3]]), Q_f=sp.Matrix([[1, 0.5, 0], [0.5, 2, 0], [0, 0, 1]]),
                      x_bar=[0.1, -0.2, 0.05], N=4)


@pytest.mark.parametrize("make", [_system, quaternion_model, pendulum_model])
def test_kernels_equal_sympy_evaluation(make):
    model = make()
    P = program.build(model)
    F, G = taylor.expand_model(model)
    n, m = model.nx, model.nu
    Rinv = np.array(sp.Matrix(model.R).inv(), dtype=float)
    Qf = np.array(model.Q_f, dtype=float)
    fF = sp.lambdify([model.x], F, "numpy")
    fG = sp.lambdify([model.x], G, "numpy")
    rng = np.random.default_rng(0)
    for _ in range(20):
        x = np.array(model.x_bar, dtype=float) + rng.uniform(-0.3, 0.3, n)
        lam, xf, xr = rng.normal(size=(3, n))
        Fv = np.asarray(fF(x), dtype=float).ravel()
        Gv = np.asarray(fG(x), dtype=float).reshape(n, m)
        Mv = Gv @ Rinv @ Gv.T
        got = {k.name: interp.run_kernel(k, **dict(zip([t.name for t in k.inputs], args)))
               for k, args in [(P.kernel("F"), [x]), (P.kernel("G"), [x]), (P.kernel("M"), [x]),
                               (P.kernel("control"), [x, lam]), (P.kernel("descent"), [x, xf, xr])]}
        np.testing.assert_allclose(got["F"]["f"], Fv, rtol=1e-13, atol=1e-14)
        np.testing.assert_allclose(got["G"]["g"], Gv, rtol=1e-13, atol=1e-14)
        np.testing.assert_allclose(got["M"]["m"], Mv, rtol=1e-13, atol=1e-14)
        np.testing.assert_allclose(got["control"]["u"], -Rinv @ Gv.T @ lam, rtol=1e-13, atol=1e-14)
        np.testing.assert_allclose(got["descent"]["d"], Mv @ Qf @ (xf - xr), rtol=1e-12, atol=1e-14)


def test_verify_rejects_malformed_kernels():
    X = ir.Tensor("x", (1,))
    Y = ir.Tensor("y", (1,))
    bad_use = ir.Kernel("k", "", (X,), (Y,), (ir.Mul(0, ir.Temp(1), ir.Elem("x", 0)),
                                              ir.Store("y", 0, ir.Temp(0))), 2)
    with pytest.raises(ValueError, match="used before definition"):
        ir.verify(bad_use)
    missing = ir.Kernel("k", "", (X,), (Y,), (ir.Mul(0, ir.Elem("x", 0), ir.Elem("x", 0)),), 1)
    with pytest.raises(ValueError, match="not fully written"):
        ir.verify(missing)


def test_flops_hand_count():
    # t = 2 x0 + x1 + 3: one multiplication, two additions; y = t x0: one multiplication
    X = ir.Tensor("x", (2,))
    k = ir.Kernel("k", "", (X,), (ir.Tensor("y", (1,)),),
                  (ir.Lin(0, 3.0, ((2.0, ir.Elem("x", 0)), (1.0, ir.Elem("x", 1)))),
                   ir.Mul(1, ir.Temp(0), ir.Elem("x", 0)), ir.Store("y", 0, ir.Temp(1))), 2)
    assert ir.flops(k) == 1 + 2 + 1


def test_quadrotor_kernels_exploit_linear_g():
    P = program.build(quaternion_model())
    assert all(isinstance(s, ir.Store) for s in P.kernel("F").body)   # F = 0: nothing to compute
    # G~ linear: control needs exactly the 12 products x_k lam_i of G^T lam
    assert sum(isinstance(s, ir.Mul) for s in P.kernel("control").body) == 12


def test_fold_and_compact_preserve_semantics_and_save_flops():
    X = ir.Tensor("x", (2,))
    Y = ir.Tensor("y", (2,))
    x0, x1 = ir.Elem("x", 0), ir.Elem("x", 1)
    body = (ir.Mul(0, x0, x1),                                  # t0 = x0 x1
            ir.Lin(1, 0.0, ((0.5, ir.Temp(0)), (-0.5, x0))),    # t1 = (t0 - x0) / 2
            ir.Lin(2, 1.0, ((-0.1, ir.Temp(1)),)),              # t2 = 1 - t1 / 10: foldable
            ir.Mul(3, x1, x1),                                  # dead
            ir.Store("y", 0, ir.Temp(2)), ir.Store("y", 1, ir.Temp(0)))
    before = ir.Kernel("k", "", (X,), (Y,), body, 4)
    ntemps, folded = ir.compact(ir.fold_scalings(body))
    after = ir.Kernel("k", "", (X,), (Y,), folded, ntemps)
    ir.verify(after)
    assert ntemps == 2 and ir.flops(after) < ir.flops(before)
    for x in ([0.3, -1.2], [2.0, 0.5]):
        hand = [1 - (x[0] * x[1] - x[0]) / 20, x[0] * x[1]]
        np.testing.assert_allclose(interp.run_kernel(after, x=x)["y"], hand, rtol=1e-15)
        np.testing.assert_allclose(interp.run_kernel(before, x=x)["y"], hand, rtol=1e-15)


def test_factor_common_keeps_values_and_saves_multiplications():
    X = ir.Tensor("x", (3,))
    Y = ir.Tensor("y", (1,))
    x = [ir.Elem("x", i) for i in range(3)]
    body = (ir.Lin(0, 0.25, ((0.05, x[0]), (-0.05, x[1]), (0.05, x[2]))), ir.Store("y", 0, ir.Temp(0)))
    before = ir.Kernel("k", "", (X,), (Y,), body, 1)
    factored, top = ir.factor_common(body, 1)
    after = ir.Kernel("k", "", (X,), (Y,), factored, top)
    ir.verify(after)
    assert ir.flops(after) == 1 + 3 < ir.flops(before) == 3 + 3
    for xv in ([0.3, -1.2, 2.0], [1e3, 1e-3, -7.0]):
        hand = 0.25 + 0.05 * (xv[0] - xv[1] + xv[2])
        assert interp.run_kernel(after, x=xv)["y"][0] == pytest.approx(hand, rel=1e-15)
        assert interp.run_kernel(before, x=xv)["y"][0] == pytest.approx(hand, rel=1e-15)
