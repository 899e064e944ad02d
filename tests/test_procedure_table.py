"""The C procedure table (`<name>_procedure`, `<name>_procedure_arg`) against the header,
the IR's signatures and a hand list, and cbuild's calls through it against interp."""

from __future__ import annotations

import ctypes
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from gdnmpc_gen import compiler, emit, interp, ir
from gdnmpc_gen.emit import cbuild
from gdnmpc_gen.errors import EmitError
from ir_fixtures import program_for

SPECS = ["spec:pendulum_newton", "spec:pendulum_runtime", "spec:damped_pendulum"]
KIND = {"real": "r", "int": "i", "long": "l"}
STATE = {"none": 0, "read": 1, "write": 2}
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    cache = {}

    def get(key):
        if key not in cache:
            program = program_for(key)
            d = tmp_path_factory.mktemp(key.replace(":", "_")) / "out"
            compiler.write_atomic(emit.render(program), d)
            lib = cbuild.build_shared(d / "c", program.name, workdir=d.parent / "lib")
            cache[key] = (program, d / "c", lib)
        return cache[key]
    return get


def raw_table(lib, name):
    """The table read with bare ctypes (not cbuild's reader): name -> (state, args)."""
    proc, arg = getattr(lib, f"{name}_procedure"), getattr(lib, f"{name}_procedure_arg")
    proc.restype = arg.restype = ctypes.c_char_p
    out, i = {}, 0
    while True:
        nargs, state = ctypes.c_int(-7), ctypes.c_int(-7)
        fname = proc(i, ctypes.byref(nargs), ctypes.byref(state))
        if fname is None:
            break
        args = []
        for j in range(nargs.value + 1):
            n, k, t, o = ctypes.c_size_t(), ctypes.c_char(), ctypes.c_char(), ctypes.c_int()
            a = arg(i, j, ctypes.byref(n), ctypes.byref(k), ctypes.byref(t), ctypes.byref(o))
            if j == nargs.value:
                assert a is None, f"{fname}: argument {j} beyond nargs"
                break
            args.append((a.decode(), n.value, k.value.decode(), t.value.decode(), o.value))
        out[fname.decode()] = (state.value, args)
        i += 1
    assert proc(-1, ctypes.byref(ctypes.c_int()), ctypes.byref(ctypes.c_int())) is None
    return out


def ir_rows(program, args):
    return [(a.var.name, program.size(a.var), KIND[a.var.dtype].upper() if a.var.shape else KIND[a.var.dtype],
             a.intent[0], int(a.optional)) for a in args]


@pytest.mark.parametrize("key", SPECS)
def test_table_is_the_headers_api_and_the_ir_signatures(built, key):
    """Exactly the header's int functions, in the header's count; each procedure's arguments
    are its IR signature (sizes from the program); each spec-value wrapper is its target's
    signature without theta (offline_init: without the settings and the iteration count)."""
    program, c_dir, lib = built(key)
    table = raw_table(lib, program.name)
    header = (c_dir / f"{program.name}.h").read_text()
    assert sorted(table) == sorted(re.findall(rf"^int {program.name}_(\w+)\(", header, re.M))
    n = int(re.search(rf"^#define {program.name.upper()}_NPROCEDURES (\d+)$", header, re.M).group(1))
    assert n == len(table)
    api = [p for p in program.procedures if not p.internal]
    for p in api:
        assert table[p.name] == (STATE[p.state], ir_rows(program, p.args)), p.name
    for p in api:
        if program.parameters and p.name.endswith("_theta"):
            at_spec = "offline_init_ex" if p.name == "offline_init_theta" else p.name[:-6]
            assert table[at_spec] == (STATE[p.state], ir_rows(program, [a for a in p.args if a.var.role != ir.THETA]))
    ex = table["offline_init_ex"][1]
    assert table["offline_init"] == (0, [r for r in ex if r[0] not in ("step_size", "tolerance", "max_iterations",
                                                                      "iterations")])
    internal = {p.name for p in program.procedures if p.internal}
    assert not internal & set(table) and (internal or program.algorithm != "newton")


def test_table_of_pendulum_newton_by_hand(built):
    """specs/pendulum_newton.yaml: NX 2, NU 1, 12 sub-intervals (13 preview nodes of 2)."""
    program, _, lib = built("spec:pendulum_newton")
    assert program.intervals == 12
    solve = [("x0", 2, "R", "i", 0), ("x_ref", 2, "R", "i", 0), ("u_ref", 1, "R", "i", 0),
             ("lam_start", 2, "R", "i", 1), ("iterations", 1, "l", "i", 0), ("lam", 2, "R", "o", 0),
             ("residual", 1, "r", "o", 0)]
    step = [("x_meas", 2, "R", "i", 0), ("x_ref", 2, "R", "i", 0), ("u", 1, "R", "o", 0)]
    expected = {
        "controller_init": (2, [("lam0", 2, "R", "i", 1)]),
        "controller_step": (2, step),
        "controller_step_preview": (2, [step[0], ("x_ref", 26, "R", "i", 0), step[2]]),
        "controller_input_at": (1, [("t", 1, "r", "i", 0), ("u", 1, "R", "o", 0)]),
        "offline_init_ex": (0, [("x0", 2, "R", "i", 0), ("x_target", 2, "R", "i", 0), ("lam_start", 2, "R", "i", 1),
                                ("step_size", 1, "r", "i", 0), ("tolerance", 1, "r", "i", 0),
                                ("max_iterations", 1, "l", "i", 0), ("lam", 2, "R", "o", 0),
                                ("iterations", 1, "l", "o", 1)]),
        "offline_init": (0, [("x0", 2, "R", "i", 0), ("x_target", 2, "R", "i", 0), ("lam_start", 2, "R", "i", 1),
                             ("lam", 2, "R", "o", 0)]),
        "newton_solve": (0, solve),
        "newton_solve_preview": (0, [*solve[:1], ("x_ref", 26, "R", "i", 0), *solve[2:]]),
    }
    assert raw_table(lib, program.name) == expected


def test_calls_through_the_table_equal_interp_bit_for_bit(built):
    """CModule.call (argtypes from the table) against interp.run_procedure on the same
    inputs: newton_solve, its preview form, offline_init_ex, and a controller's init, three
    steps and input_at; every output equal bit for bit."""
    program, _, lib = built("spec:pendulum_newton")
    c = cbuild.CModule(lib, built("spec:pendulum_newton")[1], program.name)
    xbar = np.array(program.x_bar, float)
    x0, r = xbar + np.array([0.03, -0.02]), xbar
    uref = np.asarray(interp.Controller(program).u_ref, float)
    nodes = np.array([r + 0.001 * j for j in range(program.intervals + 1)]).reshape(-1)
    for fname, ins in [("newton_solve", dict(x0=x0, x_ref=r, u_ref=uref, lam_start=None, iterations=3)),
                       ("newton_solve_preview", dict(x0=x0, x_ref=nodes, u_ref=uref, lam_start=np.array([0.1, -0.2]),
                                                     iterations=2)),
                       ("offline_init_ex", dict(x0=x0, x_target=r, lam_start=None, step_size=program.step_size,
                                                tolerance=0.0, max_iterations=4))]:
        code, outs = interp.run_procedure(program, fname, **ins)
        got = c.call(fname, None, *ins.values())
        want = (code, *[outs[a.var.name] for a in program.procedure(fname).args if a.intent == "out"])
        assert got[0] == want[0] and len(got) == len(want), fname
        assert np.any(np.asarray(got[1]) != 0.0), fname   # a real result, not an untouched zero
        for g, w in zip(got[1:], want[1:]):
            assert np.array_equal(np.asarray(g, float), np.asarray(w, float)), (fname, g, w)
    ref, ctl = interp.Controller(program, [0.05, 0.0]), c.controller()
    assert c.call("controller_init", ctl, [0.05, 0.0]) == (0,)
    for k in range(3):
        x = x0 * (1 - 0.1 * k)
        (rc, u), (code, ui) = c.call("controller_step", ctl, x, r), ref.step(x, r)
        assert rc == code and np.array_equal(u, ui), (k, u, ui)
        assert np.array_equal(np.array(ctl.lam), ref.lam)
    (rc, u), (code, ui) = c.call("controller_input_at", ctl, 0.3 * program.sample_time), ref.input_at(0.3 * program.sample_time)
    assert rc == code == 0 and np.array_equal(u, ui) and np.any(u != 0.0)


def test_calls_check_sizes_and_the_header(built, tmp_path):
    """A wrong-size input is a ValueError (not a read past the array); a table that
    disagrees with the header's prototype, or with its count, is an EmitError naming it."""
    program, c_dir, lib = built("spec:damped_pendulum")
    c = cbuild.CModule(lib, c_dir, program.name)
    with pytest.raises(ValueError, match="expected 2 values"):
        c.call("controller_step", c.controller(), [0.0, 0.0, 0.0], [0.0, 0.0])
    with pytest.raises(TypeError, match="2 inputs"):
        c.call("controller_step", c.controller(), [0.0, 0.0])
    assert c.controller_step(c.controller(), None, [0.0, 0.0])[0] == -1   # NULL: the C's bad input
    bad = tmp_path / "c"
    shutil.copytree(c_dir, bad)
    h = bad / f"{program.name}.h"
    text = h.read_text()
    h.write_text(text.replace(f"int {program.name}_controller_input_at(const {program.name}_controller_t *c,",
                              f"int {program.name}_controller_input_at({program.name}_controller_t *c,"))
    with pytest.raises(EmitError, match="controller_input_at"):
        cbuild.CModule(lib, bad, program.name)
    h.write_text(re.sub(r"_NPROCEDURES (\d+)", lambda m: f"_NPROCEDURES {int(m.group(1)) - 1}", text))
    with pytest.raises(EmitError, match="NPROCEDURES"):
        cbuild.CModule(lib, bad, program.name)


WRAPPER_SPECS = [ROOT / "specs" / "pendulum_runtime.yaml", ROOT / "tests" / "specs" / "pendulum_newton_runtime.yaml",
                 ROOT / "specs" / "pendulum_newton.yaml"]


@pytest.mark.parametrize("path", WRAPPER_SPECS, ids=lambda p: p.stem)
def test_spec_value_wrappers_are_generated_and_forward_bit_for_bit(path, tmp_path):
    """The C's wrappers at the spec's values (emit/api.py's functions with `calls`) come
    from their signatures, none is written in templates/c: each is defined once, as one
    return of the function it calls; called through the table, each equals that function
    at the spec's values (theta0, the settings' step size, tolerance and iteration cap)
    bit for bit."""
    from gdnmpc_gen.emit import c as emit_c
    from gdnmpc_gen.emit.api import api_functions
    for tpl in (ROOT / "templates" / "c").glob("*.j2"):
        text = tpl.read_text()
        assert "_theta0, lam" not in text and "return {{ p }}_offline_init_ex(" not in text, tpl.name
    program = compiler.build_program(path)
    out = tmp_path / "out"
    compiler.write_atomic(emit.render(program), out)
    lib = cbuild.build_shared(out / "c", program.name, workdir=tmp_path / "lib")
    c = cbuild.CModule(lib, out / "c", program.name)
    src = (out / "c" / f"{program.name}.c").read_text()
    p = program.name
    wrappers = [f for f in api_functions(program) if f.calls]
    assert {f.name for f in wrappers} == ({"offline_init"} | ({"offline_init_ex"} if program.parameters else set())
                                          | ({"newton_solve", "newton_solve_preview"}
                                             if program.parameters and program.algorithm == "newton" else set()))
    theta0 = np.array(emit_c.theta0(program), float) if program.parameters else None
    xbar = np.array(program.x_bar or [0.0] * program.nx, float)
    x0 = xbar + 0.02 * np.arange(1, program.nx + 1)
    uref = np.asarray(interp.Controller(program).u_ref, float) if program.algorithm == "newton" else None
    values = {"x0": x0, "x_target": xbar, "x_ref": xbar, "u_ref": uref, "lam_start": None, "iterations": 2,
              "step_size": program.step_size, "tolerance": program.setting("tolerance"),
              "max_iterations": program.setting("max_iterations"), "theta": theta0}
    api = {f.name: f for f in api_functions(program)}
    for f in wrappers:
        assert src.count(f"\nint {p}_{f.name}(") == 1, f.name
        body = src.split(f"\nint {p}_{f.name}(", 1)[1].split("\n}\n", 1)[0]
        assert body.count(";") == 1 and f"return {p}_{f.calls}(" in body, f.name
        sizes = {a.var.name: program.size(a.var) for a in api[f.calls].args}

        def arg(name):
            v = values[name]
            if name == "x_ref" and sizes[name] > program.nx:   # the preview form's nodes
                v = np.tile(xbar, sizes[name] // program.nx)
            return v
        got = c.call(f.name, None, *[arg(a.var.name) for a in f.inputs])
        want = c.call(f.calls, None, *[arg(a.var.name) for a in api[f.calls].inputs])
        outs = [a.var.name for a in api[f.calls].outputs]
        keep = [outs.index(a.var.name) for a in f.outputs]
        assert got[0] == want[0], f.name
        assert np.any(np.asarray(got[1]) != 0.0), f.name   # a real result
        for g, i in zip(got[1:], keep):
            assert np.array_equal(np.asarray(g, float), np.asarray(want[1 + i], float)), (f.name, g, want[1 + i])
