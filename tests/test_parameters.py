"""Runtime parameters: set_parameters gives what recompiling with the values baked in gives.

specs/pendulum_runtime.yaml has its mass m, length l and input weight r as runtime
parameters. The reference is the same spec with other values written in as plain numbers
(folded at compile time by SymPy, exactly): after set_parameters with those values the
generated C and Python must give the same F, G, M, control, descent, series and the same
inputs over 1000 closed-loop steps, to 1e-12 relative; bad values are rejected with the
controller unchanged.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

import buildcache
from gdnmpc_gen import compiler
from gdnmpc_gen.emit import cbuild
from ir_fixtures import assert_close, load_module

SPEC = Path(__file__).resolve().parent.parent / "specs" / "pendulum_runtime.yaml"
NEW = {"m": 1.7, "l": 0.35, "r": 2.5}


def _text(algorithm: str, baked: dict | None) -> str:
    text = SPEC.read_text().replace("algorithm: simplified", f"algorithm: {algorithm}")
    if baked:
        for name, v in baked.items():
            text, n = re.subn(rf"^  {name}: \{{value: [^}}]*\}}", f"  {name}: {v!r}", text, flags=re.M)
            assert n == 1
    return text


def _build(tmp, algorithm, baked=None):
    path = tmp / f"{algorithm}_{'baked' if baked else 'rt'}.yaml"
    path.write_text(_text(algorithm, baked).replace("name: pendulum_runtime",
                                                     f"name: pend_{'b' if baked else 'r'}"))
    out = buildcache.compiled(path)
    name = f"pend_{'b' if baked else 'r'}"
    py = load_module(out / "python" / f"{name}.py")
    lib = cbuild.CModule(buildcache.shared_lib(out / "c", name), out / "c", name)
    return py, lib


def _plant(x, u, Ts, p):
    """The exact pendulum at parameters p (RK4, 10 substeps): m l^2 th'' = -m g l sin th - b th' + tau."""
    m, l, g, b = p["m"], p["l"], 9.81, 0.1

    def f(z):
        return np.array([z[1], -g / l * math.sin(z[0]) - b / (m * l * l) * z[1] + u[0] / (m * l * l)])
    h = Ts / 10
    for _ in range(10):
        k1 = f(x)
        k2 = f(x + h / 2 * k1)
        k3 = f(x + h / 2 * k2)
        k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


@pytest.fixture(scope="module", params=["simplified", "series"])
def pair(request, tmp_path_factory):
    tmp = tmp_path_factory.mktemp(request.param)
    return request.param, _build(tmp, request.param), _build(tmp, request.param, NEW)


def test_model_functions_with_parameters_match_the_baked_spec(pair):
    _, (py, lib), (pyb, libb) = pair
    assert py.PARAMETERS == ("m", "l", "r") and py.PARAMETER_VALUES == (1.0, 0.5, 1.0)
    rng = np.random.default_rng(2)
    c = lib.controller()
    assert lib.controller_init(c) == 0 and lib.controller_set_parameters(c, [NEW[k] for k in py.PARAMETERS]) == 0
    theta = np.array(c.theta[:])
    seq = [NEW[k] for k in py.PARAMETERS]
    for _ in range(50):
        x, lam, xf, xr = (rng.uniform(-0.3, 0.3, 2) for _ in range(4))
        for name, args in (("F", (x,)), ("G", (x,)), ("M", (x,)), ("control", (x, lam)),
                           ("descent", (x, xf, xr))):
            want = getattr(pyb, name)(*args)
            assert_close(getattr(py, name)(*args, parameters=NEW), want, 1e-12, f"py {name}")
            assert_close(getattr(py, name)(*args, parameters=seq), want, 1e-12, f"py {name} (sequence)")
            assert_close(lib.with_theta(name, theta, *args), np.reshape(getattr(libb, name)(*args), -1),
                         1e-12, f"C {name}")
        a, b = py.series_coefficients(x, lam, parameters=NEW)
        ab, bb = pyb.series_coefficients(x, lam)
        assert_close(a, ab, 1e-12, "a")
        assert_close(b, bb, 1e-12, "b")
        assert_close(py.input_coefficients(x, lam, parameters=NEW), pyb.input_coefficients(x, lam), 1e-12, "c")
        # without parameters= the module functions are the spec's values: damped_pendulum's model
        assert_close(py.series(x, lam, 0.004)[0], py.series(x, lam, 0.004, parameters={"m": 1.0})[0], 0.0)


def test_offline_init_with_parameters_matches_the_baked_spec(pair):
    """Algorithm 1 at the new values: Python `parameters=`, C offline_init_theta with a
    controller's theta, against the baked spec's offline_init (same iterations, same lam)."""
    _, (py, lib), (pyb, libb) = pair
    x0 = np.array([0.1, -0.2])
    target = pyb.series(x0, np.array([0.3, -0.5]), pyb.SAMPLE_TIME)[0]
    for cap in (3, 40):
        with pytest.raises(pyb.NotConverged) as wb:
            pyb.offline_init(x0, target, tolerance=0.0, max_iterations=cap)
        with pytest.raises(py.NotConverged) as wr:
            py.offline_init(x0, target, tolerance=0.0, max_iterations=cap, parameters=NEW)
        assert wr.value.iterations == wb.value.iterations == cap
        assert_close(wr.value.lam, wb.value.lam, 1e-12, "py lam")
        c = lib.controller()
        assert lib.controller_init(c) == 0 and lib.controller_set_parameters(c, [NEW[k] for k in py.PARAMETERS]) == 0
        rc, lam, it = lib.call("offline_init_theta", None, x0, target, None, pyb.STEP_SIZE, 0.0, cap,
                               c.theta[:])
        rcb, lamb, itb = libb.offline_init_ex(x0, target, None, pyb.STEP_SIZE, 0.0, cap)
        assert (rc, it) == (rcb, itb) == (1, cap)
        assert_close(lam, lamb, 1e-12, "C lam")
    # without parameters: the spec's values, as offline_init_ex in C
    rc, lam0, _ = lib.offline_init_ex(x0, target, None, py.STEP_SIZE, 0.0, 3)
    with pytest.raises(py.NotConverged) as w0:
        py.offline_init(x0, target, tolerance=0.0, max_iterations=3)
    assert_close(lam0, w0.value.lam, 1e-12, "spec values")


def test_closed_loop_after_set_parameters_matches_the_baked_spec(pair):
    """1000 steps on the exact plant at the new values, each controller in its own loop."""
    algorithm, (py, lib), (pyb, libb) = pair
    Ts = py.SAMPLE_TIME
    ref = np.array([0.0, 0.0])
    runs = {}
    ctl_set = py.Controller()
    ctl_set.set_parameters(NEW)
    c = lib.controller()
    assert lib.controller_init(c) == 0
    assert lib.controller_set_parameters(c, [NEW[k] for k in py.PARAMETERS]) == 0
    cb = libb.controller()
    assert libb.controller_init(cb) == 0
    policies = {"py": ctl_set.step, "py_ctor": py.Controller(parameters=NEW).step, "py_baked": pyb.Controller().step,
                "c": lambda x, r: lib.controller_step(c, x, r)[1],
                "c_baked": lambda x, r: libb.controller_step(cb, x, r)[1]}
    for label, step in policies.items():
        x, us = np.array([0.2, 0.0]), []
        for _ in range(1000):
            u = np.asarray(step(x, ref), dtype=float)
            us.append(u)
            x = _plant(x, u, Ts, NEW)
        runs[label] = np.array(us)
        assert np.all(np.isfinite(runs[label]))
    assert np.max(np.abs(runs["py_baked"])) > 1e-3  # the loop does something
    for label in ("py", "py_ctor"):
        assert_close(runs[label], runs["py_baked"], 1e-12, label)
    assert_close(runs["c"], runs["c_baked"], 1e-12, "C")
    assert_close(runs["c"], runs["py_baked"], 1e-12, "C vs Python")
    # the parameters matter: the same loop at the spec's values gives other inputs
    fresh, x, us = py.Controller(), np.array([0.2, 0.0]), []
    for _ in range(50):
        us.append(fresh.step(x, ref))
        x = _plant(x, us[-1], Ts, NEW)
    assert np.max(np.abs(np.array(us) - runs["py_baked"][:50])) > 1e-3 * np.max(np.abs(runs["py_baked"][:50]))


@pytest.mark.parametrize("values,code", [({"m": float("nan")}, -1), ({"r": float("inf")}, -1),
                                         ({"r": -1.0}, -2), ({"r": 0.0}, -2), ({"m": 0.0}, -3)])
def test_bad_parameters_are_rejected_and_change_nothing(pair, values, code):
    _, (py, lib), _ = pair
    p = dict(zip(py.PARAMETERS, py.PARAMETER_VALUES))
    p.update(values)
    vec = [p[k] for k in py.PARAMETERS]
    c = lib.controller()
    assert lib.controller_init(c) == 0 and lib.controller_step(c, [0.1, 0.2], [0.0, 0.0])[0] == 0
    saved = bytes(c)
    assert lib.controller_set_parameters(c, vec) == code
    assert bytes(c) == saved
    assert lib.controller_set_parameters(c, None) != 0 and lib.controller_set_parameters(None, vec) != 0
    ctl = py.Controller()
    ctl.step([0.1, 0.2], [0.0, 0.0])
    before = {k: np.array(v, copy=True) for k, v in vars(ctl).items()}
    with pytest.raises(ValueError):
        ctl.set_parameters(values)
    with pytest.raises(ValueError):
        ctl.set_parameters(vec)
    for k, v in before.items():
        np.testing.assert_array_equal(getattr(ctl, k), v)
    with pytest.raises(ValueError):
        py.F([0.1, 0.2], parameters=values)
    with pytest.raises(ValueError, match="unknown parameter"):
        ctl.set_parameters({"g": 9.0})  # a compile-time constant is not settable


def test_set_parameters_costs_nothing_per_step(pair):
    """The step reads theta, it never recomputes it: in the generated C and Python only
    controller_init and set_parameters call the kernel `parameters`."""
    _, (py, _), _ = pair
    out = Path(py.__file__).resolve().parent.parent
    c_src = (out / "c" / f"{py.__name__ and Path(py.__file__).stem}.c").read_text()
    callers = re.findall(r"^int (\w+)\(.*?^}", c_src, flags=re.M | re.S)
    bodies = dict(re.findall(r"^int (\w+)\((.*?)^}", c_src, flags=re.M | re.S))
    calling = sorted(n for n, body in bodies.items() if "_parameters(p" in body or "_parameters(c->p" in body
                     or "_parameters(pv" in body)
    assert callers and calling == sorted(f"{Path(py.__file__).stem}_{n}" for n in
                                         ("controller_init", "controller_set_parameters"))
    import inspect
    src = inspect.getsource(py._controller_step) + inspect.getsource(py._controller_input_at)
    assert "_parameters(" not in src


def test_validate_checks_the_perturbed_parameters_and_catches_ignored_ones(tmp_path):
    """`validate`'s parameters check reruns model and closed_loop at the spec's runtime
    values x 1.2 against the exact model there; a module whose `parameters=` is ignored
    (F, G at the spec's values) fails it, and specs without runtime parameters get no row."""
    from gdnmpc_gen.spec import load_spec
    from gdnmpc_gen.validate import checks
    compiler.compile_spec(SPEC, tmp_path / "o")
    py = load_module(tmp_path / "o" / "python" / "pendulum_runtime.py")
    model = load_spec(SPEC).at()
    ctx = checks.Context(model=model, py=py, seed=0, samples=2)
    (good,) = checks.check_parameters(ctx)
    assert good["passed"] and good["figures"]["values"] == {"m": 1.2, "l": 0.6, "r": 1.2}
    assert good["figures"]["model_figure"] < 1e-4

    class Ignoring:
        def __getattr__(self, name):
            fn = getattr(py, name)
            return (lambda *a, parameters=None: fn(*a)) if name in ("F", "G") else fn
    (bad,) = checks.check_parameters(checks.Context(model=model, py=Ignoring(), seed=0, samples=2))
    assert not bad["passed"] and bad["figures"]["model_figure"] > 1e-2
    pend = load_spec(SPEC.parent / "damped_pendulum.yaml")
    assert checks.check_parameters(checks.Context(model=pend, py=py, seed=0, samples=2)) == []


def test_a_function_of_a_runtime_parameter_is_refused(tmp_path):
    """sin(theta + l) has Taylor coefficients sin(l), cos(l): set_parameters would need libm."""
    from gdnmpc_gen.errors import SpecError
    bad = tmp_path / "bad.yaml"
    bad.write_text(SPEC.read_text().replace("-g/l*sin(theta)", "-g/l*sin(theta + l)"))
    with pytest.raises(SpecError, match="only through \\+ - \\* / and integer powers"):
        compiler.build_program(bad)


def test_set_parameters_needs_no_libm(tmp_path):
    """The parameter kernel uses + - * / only: the object file has no undefined symbol."""
    import shutil
    import subprocess
    if shutil.which("nm") is None:
        pytest.skip("nm is not installed")
    compiler.compile_spec(SPEC, tmp_path / "o")
    obj = tmp_path / "x.o"
    subprocess.run(["gcc", *cbuild.STRICT_FLAGS, "-c", str(tmp_path / "o" / "c" / "pendulum_runtime.c"), "-o", str(obj)],
                   check=True)
    nm = subprocess.run(["nm", str(obj)], capture_output=True, text=True, check=True).stdout
    assert [line for line in nm.splitlines() if line.split()[0] == "U"] == []


# ---------------------------------------------------------------------------------------
# Algorithm newton with runtime parameters (docs/newton.md, "Runtime parameters")

NEWTON_SPEC = Path(__file__).resolve().parent / "specs" / "pendulum_newton_runtime.yaml"
NEWTON_VALUES = {"m": 1.0, "l": 0.5, "r": 1.0, "q": 1.0}   # the spec's
NEWTON_NEW = {"m": 1.4, "l": 0.45, "r": 2.0, "q": 3.0}
NEWTON_STEPS = 220


def _newton_build(tmp, terminal: str, baked: dict | None, tag: str):
    text = NEWTON_SPEC.read_text().replace("terminal: hard", f"terminal: {terminal}")
    for name, v in (baked or {}).items():
        text, n = re.subn(rf"^  {name}: \{{value: [^}}]*\}}", f"  {name}: {v!r}", text, flags=re.M)
        assert n == 1
    name = f"pnr_{tag}"
    path = tmp / f"{name}.yaml"
    path.write_text(text.replace("name: pendulum_newton_runtime", f"name: {name}"))
    out = buildcache.compiled(path)
    py = load_module(out / "python" / f"{name}.py")
    lib = cbuild.CModule(buildcache.shared_lib(out / "c", name), out / "c", name)
    return py, lib


@pytest.fixture(scope="module", params=["hard", "weight"])
def newton_set(request, tmp_path_factory):
    """The runtime spec and the same spec baked at its own values and at NEWTON_NEW."""
    tmp = tmp_path_factory.mktemp(f"newton_{request.param}")
    t = request.param[0]
    return (request.param, _newton_build(tmp, request.param, None, f"{t}r"),
            _newton_build(tmp, request.param, NEWTON_VALUES, f"{t}s"),
            _newton_build(tmp, request.param, NEWTON_NEW, f"{t}n"))


def _newton_loop(step, p, steps=NEWTON_STEPS, x=(0.0, 0.0)):
    """Closed loop on the exact pendulum at parameters p, x_ref = (0.3, 0)."""
    x, us = np.array(x, dtype=float), []
    for _ in range(steps):
        u = np.asarray(step(x, np.array([0.3, 0.0])), dtype=float)
        us.append(u)
        x = _plant(x, u, 0.01, p)
    return np.array(us), x


def test_newton_with_runtime_parameters_equals_the_baked_spec(newton_set):
    """220 closed-loop steps: the runtime spec at its own values equals the spec with them
    baked in, and after set_parameters(NEW) equals the spec baked at NEW, in C and Python,
    to 1e-12; the loop reaches the target (so the comparison is of a working controller)."""
    terminal, (py, lib), (pys, libs), (pyn, libn) = newton_set
    assert py.PARAMETERS == ("m", "l", "r", "q") and py.HORIZON == pyn.HORIZON == 0.5
    new = [NEWTON_NEW[k] for k in py.PARAMETERS]
    for values, pyb, libb, label in ((NEWTON_VALUES, pys, libs, "spec values"), (NEWTON_NEW, pyn, libn, "new values")):
        c, cb = lib.controller(), libb.controller()
        assert lib.controller_init(c) == 0 and libb.controller_init(cb) == 0
        ctl = py.Controller()
        if values is NEWTON_NEW:
            assert lib.controller_set_parameters(c, new) == 0
            ctl.set_parameters(NEWTON_NEW)
        # u_ref = m g l sin(0.3), the holding torque at the values in force
        want_uref = values["m"] * 9.81 * values["l"] * math.sin(0.3)
        assert_close(np.array(c.u_ref[:]), [want_uref], 1e-14, f"C u_ref at {label}")
        assert_close(ctl.u_ref, [want_uref], 1e-14, f"py u_ref at {label}")
        runs = {}
        for tag, step in (("py", ctl.step), ("py_baked", pyb.Controller().step),
                          ("c", lambda x, r: lib.controller_step(c, x, r)[1]),
                          ("c_baked", lambda x, r: libb.controller_step(cb, x, r)[1])):
            runs[tag], x_end = _newton_loop(step, values)
            assert np.all(np.isfinite(runs[tag]))
            if terminal == "hard":
                assert abs(x_end[0] - 0.3) < 1e-3, (tag, label, x_end)
        assert_close(runs["py"], runs["py_baked"], 1e-12, f"python, {terminal}, {label}")
        assert_close(runs["c"], runs["c_baked"], 1e-12, f"C, {terminal}, {label}")
        assert_close(runs["c"], runs["py"], 1e-12, f"C vs Python, {terminal}, {label}")
        assert np.max(np.abs(runs["py_baked"])) > 0.5
    # the parameters matter: at the spec's values the inputs differ from those at NEW
    a = _newton_loop(pys.Controller().step, NEWTON_NEW, 50)[0]
    b = _newton_loop(pyn.Controller().step, NEWTON_NEW, 50)[0]
    assert np.max(np.abs(a - b)) > 1e-2


NEWTON_FIELDS = ("lam", "lam_next", "x_prev", "u", "coef", "residual", "started", "step_size", "u_ref")


def test_newton_set_parameters_mid_run_keeps_the_warm_start(newton_set):
    """Run 60 steps at the spec's values, then set_parameters(NEW): the warm start (lam,
    lam_next) and the rest of the state are kept, u_ref becomes m g l sin(0.3) at NEW, and
    the next 160 steps equal those of the spec baked at NEW started from that same state
    (C and Python, 1e-12)."""
    terminal, (py, lib), _, (pyn, libn) = newton_set
    ctl = py.Controller()
    c = lib.controller()
    assert lib.controller_init(c) == 0
    _, x_py = _newton_loop(ctl.step, NEWTON_VALUES, 60)
    _, x_c = _newton_loop(lambda x, r: lib.controller_step(c, x, r)[1], NEWTON_VALUES, 60)
    kept = {k: np.array(getattr(ctl, k), copy=True) for k in NEWTON_FIELDS if k != "u_ref"}
    kept_c = {k: np.array(getattr(c, k)[:] if hasattr(getattr(c, k), "__len__") else getattr(c, k))
              for k in NEWTON_FIELDS if k != "u_ref"}
    ctl.set_parameters(NEWTON_NEW)
    assert lib.controller_set_parameters(c, [NEWTON_NEW[k] for k in py.PARAMETERS]) == 0
    for k, v in kept.items():
        np.testing.assert_array_equal(getattr(ctl, k), v, err_msg=k)
    for k, v in kept_c.items():
        got = getattr(c, k)
        np.testing.assert_array_equal(np.array(got[:] if hasattr(got, "__len__") else got), v, err_msg=k)
    want_uref = NEWTON_NEW["m"] * 9.81 * NEWTON_NEW["l"] * math.sin(0.3)
    assert_close(ctl.u_ref, [want_uref], 1e-14, "u_ref")
    # the baked spec from the same state
    twin = pyn.Controller()
    for k in NEWTON_FIELDS:
        setattr(twin, k, np.array(getattr(ctl, k), copy=True) if np.ndim(getattr(ctl, k)) else getattr(ctl, k))
    cb = libn.controller()
    assert libn.controller_init(cb) == 0
    for k in NEWTON_FIELDS:
        src = getattr(c, k)
        if hasattr(src, "__len__"):
            getattr(cb, k)[:] = src[:]
        else:
            setattr(cb, k, src)
    got, _ = _newton_loop(ctl.step, NEWTON_NEW, 160, x_py)
    want, _ = _newton_loop(twin.step, NEWTON_NEW, 160, x_py)
    assert_close(got, want, 1e-12, f"python after set_parameters, {terminal}")
    got_c, _ = _newton_loop(lambda x, r: lib.controller_step(c, x, r)[1], NEWTON_NEW, 160, x_c)
    want_c, _ = _newton_loop(lambda x, r: libn.controller_step(cb, x, r)[1], NEWTON_NEW, 160, x_c)
    assert_close(got_c, want_c, 1e-12, f"C after set_parameters, {terminal}")
    assert_close(got_c, got, 1e-12, "C vs Python after set_parameters")


def test_newton_solve_and_bad_parameters(newton_set):
    """newton_solve(parameters=NEW) (Python) and newton_solve_theta with a controller's theta
    (C) equal the baked spec's newton_solve; bad values are refused with the state unchanged."""
    terminal, (py, lib), _, (pyn, libn) = newton_set
    x0, xr = np.array([0.1, -0.1]), np.array([0.3, 0.0])
    lam_b, res_b = pyn.newton_solve(x0, xr, iterations=30)
    lam_p, res_p = py.newton_solve(x0, xr, iterations=30, parameters=NEWTON_NEW)
    assert res_b < 1e-20
    assert_close(lam_p, lam_b, 1e-12, "py newton_solve")
    c = lib.controller()
    assert lib.controller_init(c) == 0
    assert lib.controller_set_parameters(c, [NEWTON_NEW[k] for k in py.PARAMETERS]) == 0
    rc, lam, _ = lib.call("newton_solve_theta", None, x0, xr, c.u_ref[:], None, 30, c.theta[:])
    assert rc == 0
    assert_close(lam, lam_b, 1e-12, "C newton_solve_theta")
    rc, lam_s, _ = lib.newton_solve(x0, xr, [NEWTON_VALUES["m"] * 9.81 * 0.5 * math.sin(0.3)], None, 30)
    assert rc == 0 and np.max(np.abs(lam_s - lam_b)) > 1e-3  # the frame is at the spec's values
    # bad values: refused, nothing changed
    assert lib.controller_step(c, x0, xr)[0] == 0
    ctl = py.Controller(parameters=NEWTON_NEW)
    ctl.step(x0, xr)
    for values, code in (({"m": float("nan")}, -1), ({"r": -1.0}, -2), ({"m": 0.0}, -3)):
        p = dict(NEWTON_NEW, **values)
        saved = bytes(c)
        assert lib.controller_set_parameters(c, [p[k] for k in py.PARAMETERS]) == code
        assert bytes(c) == saved
        before = {k: np.array(v, copy=True) for k, v in vars(ctl).items()}
        with pytest.raises(ValueError):
            ctl.set_parameters(values)
        for k, v in before.items():
            np.testing.assert_array_equal(getattr(ctl, k), v)


def test_validate_passes_on_the_newton_runtime_spec_and_catches_ignored_parameters(tmp_path):
    """`gdnmpc-gen validate` on tests/specs/pendulum_newton_runtime.yaml passes, its parameters
    check reruns newton_tpbvp at the perturbed values (lam0 against CasADi there, 1e-8), and a
    module whose newton_solve ignores `parameters=` fails that sub-check."""
    import json

    from click.testing import CliRunner

    from gdnmpc_gen.cli import main
    from gdnmpc_gen.spec import load_spec
    from gdnmpc_gen.validate import checks
    res = CliRunner().invoke(main, ["validate", str(NEWTON_SPEC), "--json"])
    assert res.exit_code == 0, res.output
    report = json.loads(res.output[res.output.index("{"):])
    rows = {c["name"]: c for c in report["checks"]}
    assert rows["newton_tpbvp"]["passed"] and rows["newton_tpbvp"]["figure"] < 1e-8
    figs = rows["parameters"]["figures"]
    assert rows["parameters"]["passed"] and figs["newton_tpbvp_figure"] < 1e-8
    assert figs["values"] == {"m": 1.2, "l": 0.6, "r": 1.2, "q": 1.2}

    compiler.compile_spec(NEWTON_SPEC, tmp_path / "o")
    py = load_module(tmp_path / "o" / "python" / "pendulum_newton_runtime.py")

    class Ignoring:
        def __getattr__(self, name):
            fn = getattr(py, name)
            return (lambda *a, parameters=None: fn(*a)) if name == "newton_solve" else fn
    model = load_spec(NEWTON_SPEC).at()
    (bad,) = checks.check_parameters(checks.Context(model=model, py=Ignoring(), seed=0, samples=2))
    assert not bad["passed"] and bad["figures"]["newton_tpbvp_figure"] > 1e-3


def test_c_series_api_theta_variants_match_python_parameters(pair):
    """series_coefficients_theta, input_coefficients_theta and series_theta (C, at a
    controller's theta after set_parameters) equal Python's series functions with
    parameters= and the baked spec's plain ones, to 1e-12; the plain C ones stay at the
    spec's values."""
    import ctypes
    _, (py, lib), (pyb, _) = pair
    c = lib.controller()
    assert lib.controller_init(c) == 0 and lib.controller_set_parameters(c, [NEW[k] for k in py.PARAMETERS]) == 0
    theta = np.array(c.theta[:])
    m1, nx = py.SERIES_ORDER + 1, py.NX
    rng = np.random.default_rng(5)
    dp = ctypes.POINTER(ctypes.c_double)
    for _ in range(10):
        x, lam = rng.uniform(-0.3, 0.3, 2), rng.uniform(-0.5, 0.5, 2)
        a, b = lib._call("series_coefficients_theta", [x, lam, theta], [m1 * nx, m1 * nx])
        pa, pb = py.series_coefficients(x, lam, parameters=NEW)
        ba, bb = pyb.series_coefficients(x, lam)
        assert_close(a.reshape(m1, nx), pa, 1e-12, "a")
        assert_close(b.reshape(m1, nx), pb, 1e-12, "b")
        assert_close(pa, ba, 1e-12, "a baked")
        (ci,) = lib._call("input_coefficients_theta", [x, lam, theta], [m1 * py.NU])
        assert_close(ci.reshape(m1, py.NU), py.input_coefficients(x, lam, parameters=NEW), 1e-12, "c")
        xs, ls = np.zeros(nx), np.zeros(nx)
        f = getattr(lib.lib, f"{lib.name}_series_theta")
        ins = [np.ascontiguousarray(v, dtype=float) for v in (x, lam, theta)]
        f(ins[0].ctypes.data_as(dp), ins[1].ctypes.data_as(dp), ctypes.c_double(0.007), ins[2].ctypes.data_as(dp),
          xs.ctypes.data_as(dp), ls.ctypes.data_as(dp))
        px, pl = py.series(x, lam, 0.007, parameters=NEW)
        assert_close(np.concatenate([xs, ls]), np.concatenate([px, pl]), 1e-12, "series")
        # the plain C functions: the spec's values
        sa, _ = lib.series_coefficients(x, lam)
        assert_close(sa, py.series_coefficients(x, lam)[0], 1e-12, "plain a")
        assert np.max(np.abs(sa - pa)) > 1e-6
