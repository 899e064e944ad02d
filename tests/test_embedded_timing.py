"""Instructions per controller_step on the Cortex-M4F under QEMU (tools/embedded.py:
step_timing) and compile's single-precision verdict (selftest_newton.precision_verdict).

The readers and the verdict arithmetic run on hand-written text; on the target, the timer
method (-icount shift=0, the board's APB timer) is checked against QEMU's own trace of every
instruction (-singlestep -d exec), and the precision verdict against cond(J) by numpy's SVD
and against the float closed loop on QEMU (pendulum_newton converges, cartpole_newton does not).
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gdnmpc_gen import compiler, interp, selftest
from gdnmpc_gen.selftest_newton import newton_jacobian_at

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))
import embedded  # noqa: E402

MISSING = embedded.missing_tools()
needs_target = pytest.mark.skipif(
    bool(MISSING), reason=f"{', '.join(MISSING)} not on PATH (apt-get install -y gcc-arm-none-eabi "
                          "libnewlib-arm-none-eabi qemu-system-arm; .ci/run does)")

SPIN = """
Disassembly of section .text:

000001f0 <spin>:
 1f0:\t3801      \tsubs\tr0, #1
 1f2:\td1fd      \tbne.n\t1f0 <spin>
 1f4:\t4770      \tbx\tlr
"""

SPIN3 = """
00000300 <spin>:
 300:\tbf00      \tnop
 302:\t3801      \tsubs\tr0, #1
 304:\tbf00      \tnop
 306:\td1fc      \tbne.n\t302 <spin+0x2>
 308:\t4770      \tbx\tlr
"""

TIMING_OUT = """calibrate 1000 50 201000 10050
empty 1
step 0 ticks 764006 rc 0 residual 2.8449465e-15 iterations 30
step 1 ticks 4141 rc 1 residual 1.9829173e-12 iterations 1
step 2 ticks 4140 rc 0 residual 2.59231894e-12 iterations 1
error 0.04960398 state 1
"""


def test_loop_length_from_handwritten_disassembly():
    assert embedded.loop_length_from_disassembly(SPIN) == 2
    assert embedded.loop_length_from_disassembly(SPIN3) == 3     # from the branch target, 0x302
    with pytest.raises(ValueError):
        embedded.loop_length_from_disassembly(SPIN.replace("bne.n\t1f0", "bne.n\t1f4"))


def test_parse_timing_by_hand():
    t = embedded.parse_timing(TIMING_OUT)
    # 2 x (201000 - 1000) instructions in 10050 - 50 ticks
    assert t["per_tick"] == 40.0
    assert t["insns"] == [(764006 - 1) * 40, 4140 * 40, 4139 * 40]
    assert t["codes"] == [0, 1, 0]
    assert t["residuals"] == [2.8449465e-15, 1.9829173e-12, 2.59231894e-12]
    assert t["error"] == 0.04960398 and t["error_state"] == 1


def test_timing_verdict_by_hand():
    # warm steps 1.1e6, 1.2e6, 1.0e6: median 1.1e6, worst 1.2e6 -> 1.2e6 x 1.5 / 168e6 = 10.71 ms
    v = embedded.timing_verdict([9_000_000, 1_100_000, 1_200_000, 1_000_000])
    assert v["insn_cold"] == 9_000_000 and v["insn_median"] == 1_100_000 and v["insn_worst"] == 1_200_000
    assert v["ms_worst"] == pytest.approx(1.2e6 * 1.5 / 168e6 * 1e3) and not v["fits"]
    # 1.12e6 x 1.5 = 1.68e6 cycles = 10 ms exactly at 168 MHz: fits; at CPI 1.0 1.2e6 fits
    assert embedded.timing_verdict([0, 1_120_000])["fits"]
    assert embedded.timing_verdict([0, 1_200_000], cpi=1.0)["fits"]
    assert embedded.timing_verdict([0, 2, 4])["insn_median"] == 3      # even count: the mean of the two


def _compiled(spec: Path, out: Path) -> tuple[Path, str, Path, Path]:
    c_dir, name = embedded.generate(spec, out)
    work = out / "arm"
    work.mkdir()
    obj = work / f"{name}.o"
    subprocess.run(["arm-none-eabi-gcc", *embedded.CFLAGS, f"-D{name.upper()}_USE_FLOAT", "-c",
                    str(c_dir / f"{name}.c"), "-o", str(obj)], check=True)
    return c_dir, name, obj, work


@needs_target
def test_timer_counts_what_qemu_traces(tmp_path):
    """The coupled tanks' steps (about 80 instructions, 2 ticks): the timer's figure against
    the instructions QEMU executes between controller_step's entry and its return, one
    translation block per instruction (-singlestep -d nochain,exec). The timer reads the
    two loads and the call around the step too, and rounds to 40 instructions."""
    c_dir, name, obj, work = _compiled(REPO / "specs" / "coupled_tanks.yaml", tmp_path / "t")
    t = embedded.step_timing(c_dir, name, obj, work, f"-D{name.upper()}_USE_FLOAT")
    assert t["per_tick"] == 40.0 and len(t["insns"]) == embedded.TIMING_STEPS
    elf = work / f"timing_{name}.elf"
    entry = next(int(l.split()[0], 16) for l in subprocess.run(["arm-none-eabi-nm", str(elf)], capture_output=True,
                 text=True, check=True).stdout.splitlines() if l.endswith(f" {name}_controller_step"))
    dis = subprocess.run(["arm-none-eabi-objdump", "-d", "--disassemble=main", str(elf)], capture_output=True,
                         text=True, check=True).stdout
    lines = [l for l in dis.splitlines() if re.match(r"^\s*[0-9a-f]+:", l)]
    ret = next(int(lines[i + 1].split(":")[0], 16) for i, l in enumerate(lines) if "\tblx\t" in l)
    log = tmp_path / "exec.log"
    proc = subprocess.run([*embedded.QEMU[:-1], "-icount", "shift=0", "-singlestep", "-d", "nochain,exec", "-D",
                           str(log), "-kernel", str(elf)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    exact, n, inside = [], 0, False
    for line in log.read_text().splitlines():
        m = re.match(r"^Trace \d+: \S+ \[[0-9a-f]+/([0-9a-f]+)/", line)
        if not m:
            continue
        pc = int(m.group(1), 16)
        if pc == entry:
            inside, n = True, 0
        if inside and pc == ret:
            exact.append(n)
            inside = False
        n += inside
    assert len(exact) == embedded.TIMING_STEPS and min(exact) > 20
    for timed, traced in zip(t["insns"], exact):
        assert traced - 40 <= timed <= traced + 40 + 4, (t["insns"], exact)


def _verdict_by_numpy(program) -> str:
    """float where cond(J) sqrt(K (M+1)) (numpy's SVD of interp's Jacobian at every golden
    step's solution), rounded up to a power of ten, is <= 1e3: the self-test's float rule."""
    gold = selftest.golden(program)
    u_ref = interp.Controller(program, gold["lam0"]).u_ref
    K, M = program.setting("intervals"), program.series_order
    worst = 0.0
    for st in gold["steps"]:
        J, _ = newton_jacobian_at(program, st["x_meas"], st["x_ref"], st["lam"], u_ref)
        s = np.linalg.svd(J, compute_uv=False)
        worst = max(worst, s[0] / s[-1] * math.sqrt(K * (M + 1)))
    return "float" if 10 ** math.ceil(math.log10(worst)) <= 1e3 else "double"


@pytest.mark.parametrize("spec, want", [("specs/pendulum_newton.yaml", "float"),
                                        ("tests/specs/cartpole_newton.yaml", "double")])
def test_precision_verdict_against_numpy_svd(spec, want):
    program = compiler.build_program(REPO / spec)
    gold = selftest.golden(program)
    assert gold["precision"]["precision"] == want
    assert _verdict_by_numpy(program) == want


@needs_target
@pytest.mark.parametrize("spec, want, converged", [("specs/pendulum_newton.yaml", "float", True),
                                                   ("tests/specs/cartpole_newton.yaml", "double", False)])
def test_precision_verdict_matches_the_float_closed_loop(spec, want, converged, tmp_path):
    """compile's verdict (header and manifest) against the float closed loop on QEMU: every
    step's status 0 (|res| <= residual_tolerance) where "float", none where "double"."""
    c_dir, name, obj, work = _compiled(REPO / spec, tmp_path / "p")
    manifest = json.loads((tmp_path / "p" / "manifest.json").read_text())
    assert manifest["precision"]["value"] == want
    assert f"precision = {want}:" in (c_dir / f"{name}.h").read_text()
    t = embedded.step_timing(c_dir, name, obj, work, f"-D{name.upper()}_USE_FLOAT")
    tol2 = float(manifest["settings"]["residual_tolerance"]) ** 2
    if converged:
        assert t["codes"] == [0] * embedded.TIMING_STEPS and max(t["residuals"]) <= tol2
    else:   # cartpole: |res|^2 ~ 7e-3 > 1e-4 at every step, in float
        assert t["codes"] == [1] * embedded.TIMING_STEPS and min(t["residuals"]) > tol2
