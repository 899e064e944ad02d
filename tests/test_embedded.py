"""The generated C on a Cortex-M4F (tools/embedded.py, `make embedded`) and the stack bound
<NAME>_STEP_STACK_BYTES it is checked against.

The call-graph and disassembly readers are first run on hand-written tool output, and the
stack measurement on a planted C file, so a pass on the generated code means something.
The host tests need only gcc (>= 10 for -fcallgraph-info); the target tests need
arm-none-eabi-gcc with newlib and qemu-system-arm and are skipped, with the install line as
the reason, without them.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from gdnmpc_gen import compiler, emit, ir
from gdnmpc_gen.emit import c as emit_c

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))
import embedded  # noqa: E402

SPEC_FILES = sorted((REPO / "specs").glob("*.yaml"))
IDS = [p.stem for p in SPEC_FILES]
MISSING = embedded.missing_tools()
needs_target = pytest.mark.skipif(
    bool(MISSING), reason=f"{', '.join(MISSING)} not on PATH (apt-get install -y gcc-arm-none-eabi "
                          "libnewlib-arm-none-eabi qemu-system-arm; .ci/run does)")
needs_gcc = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not installed")

CI_TEXT = r'''graph: { title: "x.c"
node: { title: "x.c:kern" label: "kern\nx.c:3:13\n200 bytes (static)" }
node: { title: "memset" label: "__builtin_memset\n<built-in>" shape : ellipse }
edge: { sourcename: "x.c:kern" targetname: "memset" }
edge: { sourcename: "x.c:kern" targetname: "memset" }
node: { title: "leafy" label: "leafy\nx.c:9:6\n16 bytes (static)" }
node: { title: "mid" label: "mid\nx.c:12:6\n40 bytes (static)" }
edge: { sourcename: "mid" targetname: "x.c:kern" label: "x.c:14:5" }
node: { title: "step" label: "step\nx.c:20:5\n8 bytes (static)" }
edge: { sourcename: "step" targetname: "leafy" label: "x.c:22:5" }
edge: { sourcename: "step" targetname: "mid" label: "x.c:23:5" }
}
'''

DISASSEMBLY = """
t.elf:     file format elf32-littlearm

Disassembly of section .text:

00001fd0 <memset>:
    1fd0:\t0783      \tlsls\tr3, r0, #30
    1fd2:\tb530      \tpush\t{r4, r5, lr}
    1fd4:\ted2d 8a04 \tvpush\t{s16-s19}
    1fd8:\tb082      \tsub\tsp, #8
    1fda:\tf84d 4d04 \tstr.w\tr4, [sp, #-4]!
    1fde:\tb002      \tadd\tsp, #8
    1fe0:\tbd30      \tpop\t{r4, r5, pc}
"""


def test_callgraph_reader_on_handwritten_vcg():
    g = embedded.parse_callgraph(CI_TEXT)
    assert g.frames == {"kern": (200, "static"), "leafy": (16, "static"), "mid": (40, "static"),
                        "step": (8, "static")}
    assert g.external == {"memset"}
    assert g.edges == {"kern": ["memset"], "mid": ["kern"], "step": ["leafy", "mid"]}
    # deepest path: 8 + 40 + 200 + memset's 12
    assert embedded.worst_stack(g, "step", {"memset": 12}) == (260, ["step", "mid", "kern", "memset"])
    with pytest.raises(ValueError, match="stack of memset .* is unknown"):
        embedded.worst_stack(g, "step")
    g.edges["kern"].append("mid")
    with pytest.raises(ValueError, match="recursion: step -> mid -> kern -> mid"):
        embedded.worst_stack(g, "step", {"memset": 12})
    g.edges["kern"].pop()
    g.frames["leafy"] = (16, "dynamic")
    with pytest.raises(ValueError, match="leafy has a dynamic frame"):
        embedded.worst_stack(g, "step", {"memset": 12})


def test_leaf_reader_on_handwritten_disassembly():
    # push 3 words, vpush 4 single registers, sub sp #8, pre-indexed str 4: 12 + 16 + 8 + 4
    assert embedded.leaf_stack_from_disassembly(DISASSEMBLY, "memset") == 40
    with pytest.raises(ValueError, match="not a leaf"):
        embedded.leaf_stack_from_disassembly(DISASSEMBLY + "    1fe2:\tf000 f801 \tbl\t1fe8 <x>\n", "memset")
    with pytest.raises(ValueError, match="cannot bound"):
        embedded.leaf_stack_from_disassembly(DISASSEMBLY + "    1fe2:\t4685      \tsubs\tsp, r0\n", "memset")
    with pytest.raises(ValueError, match="no instructions"):
        embedded.leaf_stack_from_disassembly("t.elf: file format elf32-littlearm\n", "memset")


def spec_program(stem: str) -> ir.Program:
    from ir_fixtures import program_for
    return program_for(f"spec:{stem}")


def live_temps(program: ir.Program, kernel: str) -> int:
    return sum(isinstance(s, (ir.Lin, ir.Mul)) for s in ir.live(program.kernel(kernel).body, (ir.Store,)))


def test_step_stack_terms_by_hand():
    """The bound's terms for a hand-countable program: the quadrotor (NX 4, NU 3,
    simplified) has 2*4 + 3 = 11 reals of arrays in the step; the pendulum (NX 2, NU 1,
    M 6, series) adds coef (7), a and b (2 * 7 * 2) and the kernel's s (its storage rows * 7:
    the temporaries share rows by liveness, fewer than one each) plus its accumulator (the
    ZOH mean is a Horner op into u_new: no accumulator of its own)."""
    quad, pend = spec_program("quadrotor_attitude"), spec_program("damped_pendulum")
    assert emit_c.step_stack(quad) == dict(
        reals=11 + live_temps(quad, "descent") + live_temps(quad, "control"), frames=2, words=32)
    assert emit_c.step_stack(quad)["reals"] == 71
    nt = pend.series.rows
    assert 0 < nt < pend.series.ntemps
    assert emit_c.step_stack(pend) == dict(
        reals=5 + live_temps(pend, "descent") + 7 + 28 + 7 * nt + 1, frames=4, words=32)


def test_step_stack_pairs_by_hand():
    """Per call site, not summed: a function's bound is its own arrays plus the largest of
    one callee's bound, or one callee inlined (its arrays staying in the frame) beside
    another's call. specs/pendulum_newton (single shooting, M 8): controller_step ->
    newton_step_core -> newton_iterate, whose worst pair is shoot_tangent inlined (its
    arrays and the tangent kernel's rows) while newton_merit runs (its arrays, then the
    residual kernel's live temporaries inlined beside shoot: its arrays and the series
    kernel's rows). Every other pair is smaller (the solver's 2 x 2 working copy, the
    merit twice)."""
    P = spec_program("pendulum_newton")
    m1 = P.series_order + 1

    def own(name):
        return sum(P.size(v) for v in P.procedure(name).locals if v.dtype == "real")

    def rows(kernel):
        return P.kernel(kernel).rows * m1 + 1
    merit = own("newton_merit") + live_temps(P, "newton_residual") + own("shoot") + rows("newton_series")
    want = own("controller_step") + own("newton_step_core") + own("newton_iterate") \
        + own("shoot_tangent") + rows("newton_tangent") + merit
    assert emit_c.step_stack(P) == dict(reals=want, frames=8, words=32)
    assert want == 441   # main summed every site: 592 (+1 since issue 19's cold start: hsub, the sub-interval)


def host_program(key: str) -> ir.Program:
    """`spec:<stem>`, a hand-built fixture of ir_fixtures, or `random:<seed>`."""
    from ir_fixtures import program_for, random_program
    if key.startswith("random:"):
        seed = int(key.split(":")[1])
        return random_program(seed, "series" if seed % 2 else "simplified")
    return program_for(key)


HOST_KEYS = [f"spec:{s}" for s in IDS] + ["damped", "damped_series", "linear3", "linear3_simple"] + \
    [f"random:{seed}" for seed in range(6)]


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """key -> (DIR/c, name, program), rendered on first use."""
    cache = {}

    def get(key):
        if key not in cache:
            program = host_program(key)
            d = tmp_path_factory.mktemp(key.replace(":", "_")).resolve() / "out"
            compiler.write_atomic(emit.render(program), d)
            cache[key] = (d / "c", program.name, program)
        return cache[key]
    return get


PLANTED = """
void sink(volatile char *p);
static void __attribute__((noinline)) inner(volatile char *p)
{
    volatile char buf[1000];
    buf[999] = p[0];
    sink(buf);
}
void __attribute__((noinline)) sink(volatile char *p)
{
    p[1] = p[0];
}
void outer(volatile char *p)
{
    volatile char big[3000];
    big[2999] = p[0];
    inner(big);
    sink(big);
}
"""


@needs_gcc
def test_stack_measurement_sees_planted_frames_through_calls(tmp_path):
    (tmp_path / "planted.c").write_text(PLANTED)
    subprocess.run(["gcc", "-O2", "-fstack-usage", "-fcallgraph-info=su", "-c", "planted.c"], cwd=tmp_path,
                   check=True, capture_output=True)
    g = embedded.parse_callgraph((tmp_path / "planted.ci").read_text())
    stack, path = embedded.worst_stack(g, "outer")
    assert path == ["outer", "inner", "sink"]
    assert 4000 <= stack < 4200


HOST_FLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic"]


@needs_gcc
@pytest.mark.parametrize("variant", ["-O0 double", "-O2 double", "-O0 float", "-O2 float"])
@pytest.mark.parametrize("key", HOST_KEYS)
def test_step_stack_within_bound_on_host(generated, key, variant, tmp_path):
    """x86-64, every spec, the hand-built IR fixtures and random programs: the same
    measurement (no memset/memmove calls: loop distribution off, so the call graph is
    closed) against the macro as the host compiler evaluates it."""
    c_dir, name, program = generated(key)
    opt, prec = variant.split()
    flags = [*HOST_FLAGS, opt] + ([f"-D{name.upper()}_USE_FLOAT"] if prec == "float" else [])
    subprocess.run(["gcc", *flags, "-fno-tree-loop-distribute-patterns", "-fstack-usage",
                    "-fcallgraph-info=su", "-c", str(c_dir / f"{name}.c")], cwd=tmp_path, check=True,
                   capture_output=True)
    stack, path = embedded.measure_step_stack(tmp_path / f"{name}.ci", name)
    bound = embedded.stack_bound(c_dir, name, tmp_path, cc="gcc", nm="nm", flags=flags)
    terms = emit_c.step_stack(program)
    real = 4 if prec == "float" else 8
    assert bound == terms["reals"] * real + terms["frames"] * terms["words"] * 8
    assert path[0] == f"{name}_controller_step"
    assert stack <= bound, (stack, bound, path)
    if opt == "-O0":     # nothing kept in registers: the step's own arrays at least
        assert stack >= (2 * program.nx + program.nu) * real


# ---------------------------------------------------------------------------------------
# On the Cortex-M4F under QEMU

@needs_target
def test_qemu_run_reports_failure_status(tmp_path):
    (tmp_path / "fail.c").write_text('#include <stdio.h>\nint main(void)\n{\n'
                                     '    printf("%d passed, %d failed\\n", 3, 1);\n    return 1;\n}\n')
    subprocess.run(["arm-none-eabi-gcc", *embedded.CFLAGS, "-c", "fail.c"], cwd=tmp_path, check=True)
    elf = embedded.link_firmware([tmp_path / "fail.o"], tmp_path / "fail.elf")
    rc, out = embedded.run_on_qemu(elf)
    assert rc == 1 and "3 passed, 1 failed" in out


@needs_target
def test_make_embedded_passes_every_spec(tmp_path, capsys):
    rc = embedded.main(["--out", str(tmp_path / "out"), "--json", str(tmp_path / "r.json")])
    printed = capsys.readouterr().out
    results = {r["spec"]: r for r in json.loads((tmp_path / "r.json").read_text())}
    assert rc == 0, printed
    assert sorted(results) == IDS
    assert f"{len(IDS)} of {len(IDS)} specs passed" in printed
    # the self-tests' own counts of golden-vector checks, as on the host
    assert {s: r["tests"] for s, r in results.items()} == {
        "coupled_tanks": 52, "damped_pendulum": 58, "quadrotor_attitude": 52,
        "pendulum_runtime": 59,   # + set_parameters at the spec values x 1.1
        "pendulum_newton": 58}
    for s, r in results.items():
        assert r["ok"] and r["error"] == "", s
        assert f"PASS {s}" in printed
        assert r["data"] == 0 and r["bss"] == 0, s              # no mutable globals
        program = spec_program(s)
        # a few KiB of Thumb-2; newton's step (series, tangent, solves, line search) ~10 KiB,
        # ~16 KiB with its preview form (controller_step_preview, newton_solve_preview)
        assert 1000 < r["text"] < (20000 if program.algorithm == "newton" else 8000), s
        assert set(r["undefined"]) <= {"memset", "memmove", "memcpy"}, s   # no libm
        assert r["stack"] <= r["stack_bound"], s
        assert r["stack_painted"] <= r["stack"], s               # what the run used, at most the static figure
        program = spec_program(s)
        coef = (program.series_order + 1) * program.nu if program.algorithm in ("series", "newton") else 0
        # lam, x_prev, u, [coef,] step_size in float, the int started, and with runtime
        # parameters p (NP) and theta (the coefficients that depend on them)
        runtime = len(program.parameters) + program.ntheta if program.parameters else 0
        # newton keeps the warm start lam_next (NX), u_ref (NU) and the residual, and the
        # ints iterations and line_search_steps (4 bytes each, as started)
        newton = program.nx + program.nu + 1 if program.algorithm == "newton" else 0
        ints = 3 if program.algorithm == "newton" else 1
        # jacobian_reuse (single shooting): the workspace's kept Jacobian (NX^2) and its int flag
        if program.algorithm == "newton" and program.setting("jacobian_reuse") == "on":
            newton, ints = newton + program.nx * program.nx, ints + 1
        assert r["state"] == (2 * program.nx + program.nu + coef + 1 + runtime + newton) * 4 + 4 * ints, s
        assert r["stack_path"][0] == f"{r['name']}_controller_step"
        terms = emit_c.step_stack(spec_program(s))
        assert r["stack_bound"] == terms["reals"] * 4 + terms["frames"] * terms["words"] * 4
    # Algorithm 2 carries the series arrays through the kernel: the deepest stack
    pend = results["damped_pendulum"]
    assert pend["stack_path"][-2:] == ["damped_pendulum_series_kernel", "memset"]
    assert pend["stack_painted"] > 0 and results["quadrotor_attitude"]["stack_painted"] > 0
    assert {s: r["state"] for s, r in results.items()} == {
        "coupled_tanks": 32, "damped_pendulum": 56, "quadrotor_attitude": 52,
        # lam 2, x_prev 2, u 1, step_size 1, p 3 (m, l, r), theta 9: 18 floats + started
        "pendulum_runtime": 18 * 4 + 4,
        # lam 2, x_prev 2, u 1, coef 9 (M = 8), lam_next 2, u_ref 1, residual, step_size; the
        # ints iterations, line_search_steps and started; the workspace's kept Jacobian (2 x 2)
        # and its flag
        "pendulum_newton": 19 * 4 + 3 * 4 + 4 * 4 + 4}
    assert pend["stack"] > max(results["quadrotor_attitude"]["stack"], results["coupled_tanks"]["stack"])
