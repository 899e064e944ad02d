"""`make embedded`: the float build of every spec in specs/ on a Cortex-M4F under QEMU.

For each spec: `gdnmpc-gen compile`, then with arm-none-eabi-gcc (-mcpu=cortex-m4 -mthumb
-mfpu=fpv4-sp-d16 -mfloat-abi=hard -O2 -D<NAME>_USE_FLOAT, newlib with semihosting:
rdimon.specs, and this folder's embedded/startup.c and embedded/mps2_an386.ld) build the
generated self-test, run it on `qemu-system-arm -M mps2-an386` (a Cortex-M4 board) and print
one line: PASS/FAIL, .text/.data/.bss of the controller object (arm-none-eabi-size,
Berkeley format: .text includes .rodata) and the worst stack of <name>_controller_step
against the header's <NAME>_STEP_STACK_BYTES; beside the instructions per step, the header's
<NAME>_STEP_FLOPS_MAX (and _WARM), the worst-case floating-point operations of a step.

Stack method: the controller object is compiled with -fstack-usage -fcallgraph-info=su, so
GCC writes every function's frame size (static, i.e. fixed: no alloca or VLA) and the call
edges of the translation unit into <name>.ci. The worst stack of controller_step is the
largest sum of frame sizes along a call path from it (a cycle is an error). Callees outside
the object (memset and memmove, which GCC emits for zeroing and copying loops) are newlib
assembly without .su files: they are measured from the linked self-test's disassembly (the
bytes of every push/vpush/stmdb/sub sp in the function, summed over the whole function, so
branches count as if all taken) and must be leaves (no bl/blx). A callee that can be
measured neither way makes the spec FAIL. The bound is read from the header for the target
ABI by compiling `char probe[<NAME>_STEP_STACK_BYTES];` and reading its size with nm (the
controller state, sizeof(<name>_controller_t), the same way). As a cross-check of the static
figure, a second firmware paints 16 KiB below the stack pointer, calls controller_step three
times and reports the deepest word it changed; painted > static also makes the spec FAIL.

Instructions per step: a third firmware (embedded/timing.c.in) runs a short closed loop
(controller_step, then the Taylor model F + G u by RK4 as the plant, from x-bar +- 0.05 to
x-bar) under `-icount shift=0`, where QEMU's virtual clock advances 1 ns per instruction,
and reads the board's CMSDK APB timer (25 MHz SYSCLK: 40 instructions per tick) around each
step; a loop of known length (2 instructions per pass, checked in the disassembly) calibrates
it. The line gives the median and worst of the warm steps and the first (newton's cold
start), and whether the worst fits 10 ms on a 168 MHz Cortex-M4F at TARGET_CPI; for newton
also compile's precision verdict (manifest.json) and whether the float loop converged.

Usage: python tools/embedded.py [--out DIR] [--json FILE] [SPEC ...]   (exit 1 on any FAIL)
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent / "embedded"
ARCH = ["-mcpu=cortex-m4", "-mthumb", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard"]
STRICT = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic"]
CFLAGS = [*ARCH, "-O2", *STRICT]
QEMU = ["qemu-system-arm", "-M", "mps2-an386", "-nographic", "-monitor", "none", "-serial", "none",
        "-semihosting-config", "enable=on,target=native", "-kernel"]
TOOLS = ("arm-none-eabi-gcc", "arm-none-eabi-size", "arm-none-eabi-nm", "arm-none-eabi-objdump",
         "qemu-system-arm")
SELFTEST_OK = re.compile(r"^(\d+) passed, (\d+) failed$", re.M)
QEMU_TIMEOUT = 30.0


def missing_tools() -> list[str]:
    """Tools (and newlib's semihosting specs) not found; empty when everything is there."""
    missing = [t for t in TOOLS if shutil.which(t) is None]
    if "arm-none-eabi-gcc" not in missing:
        specs = subprocess.run(["arm-none-eabi-gcc", "-print-file-name=rdimon.specs"], capture_output=True,
                               text=True).stdout.strip()
        if not Path(specs).is_file():
            missing.append("newlib (rdimon.specs)")
    return missing


def _run(cmd: list, cwd: Path | None = None, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([str(c) for c in cmd], cwd=cwd, capture_output=True, text=True, timeout=timeout)


def _check(cmd: list, cwd: Path | None = None) -> str:
    proc = _run(cmd, cwd)
    if proc.returncode != 0 or proc.stderr.strip():
        raise RuntimeError(f"{' '.join(map(str, cmd))} failed:\n{proc.stdout}{proc.stderr}")
    return proc.stdout


# ---------------------------------------------------------------------------------------
# Call graph and stack (pure functions on tool output; tests feed them hand-written text)

@dataclass
class CallGraph:
    frames: dict = field(default_factory=dict)     # function -> (bytes, qualifier)
    edges: dict = field(default_factory=dict)      # function -> [callee, ...]
    external: set = field(default_factory=set)     # callees without a frame (not in the TU)


_NODE = re.compile(r'node: \{ title: "([^"]+)" label: "([^"]*)"')
_EDGE = re.compile(r'edge: \{ sourcename: "([^"]+)" targetname: "([^"]+)"')
_FRAME = re.compile(r"\\n(\d+) bytes \((static|dynamic|dynamic,bounded)\)")


def _short(title: str) -> str:
    """GCC titles static functions "file.c:name" and external ones "name"."""
    return title.rsplit(":", 1)[-1]


def parse_callgraph(text: str) -> CallGraph:
    """The VCG file of -fcallgraph-info=su."""
    g = CallGraph()
    for title, label in _NODE.findall(text):
        m = _FRAME.search(label)
        if m:
            g.frames[_short(title)] = (int(m.group(1)), m.group(2))
        else:
            g.external.add(_short(title))
    for src, dst in _EDGE.findall(text):
        callees = g.edges.setdefault(_short(src), [])
        if _short(dst) not in callees:
            callees.append(_short(dst))
    return g


def worst_stack(g: CallGraph, root: str, leaf_bytes: dict | None = None) -> tuple[int, list[str]]:
    """Largest sum of frames along a call path from root, and that path. leaf_bytes gives
    the stack of external callees (measured elsewhere); any other unknown callee, an
    unbounded dynamic frame or a cycle raises ValueError."""
    leaf_bytes = leaf_bytes or {}

    def visit(fn: str, stack: tuple) -> tuple[int, list[str]]:
        if fn in stack:
            raise ValueError(f"recursion: {' -> '.join(stack + (fn,))}")
        if fn in g.frames:
            size, qual = g.frames[fn]
            # "dynamic,bounded": the frame grows by a bounded amount that GCC has included
            # in `size` (x86-64 pushes the stack-passed arguments of a call with more than
            # six, as newton's tangent kernel takes); only an unbounded frame has no bound
            if qual not in ("static", "dynamic,bounded"):
                raise ValueError(f"{fn} has a {qual} frame: no static bound")
        elif fn in leaf_bytes:
            return leaf_bytes[fn], [fn]
        else:
            raise ValueError(f"stack of {fn} (called from {stack[-1] if stack else '?'}) is unknown")
        best, path = 0, []
        for callee in g.edges.get(fn, []):
            b, p = visit(callee, stack + (fn,))
            if b > best:
                best, path = b, p
        return size + best, [fn] + path

    return visit(root, ())


_INSN = re.compile(r"^\s*[0-9a-f]+:\s+(?:[0-9a-f]{4}\s?){1,2}\s+(\S+)\s*(.*)$")


def _reglist_words(text: str) -> int:
    """Registers in "{r4, r5, lr}" or "{s16-s31}" or "{d8-d15}", in 32-bit words."""
    inner = text[text.index("{") + 1:text.index("}")]
    words = 0
    for part in inner.split(","):
        part = part.strip()
        per = 2 if part.startswith("d") else 1
        if "-" in part:
            lo, hi = (int(re.sub(r"\D", "", p)) for p in part.split("-"))
            words += per * (hi - lo + 1)
        else:
            words += per
    return words


def leaf_stack_from_disassembly(text: str, fn: str) -> int:
    """Bytes a leaf function can push, from `objdump -d --disassemble=fn` (Thumb-2)."""
    total, seen = 0, False
    for line in text.splitlines():
        m = _INSN.match(line)
        if not m:
            continue
        seen = True
        op, args = m.group(1), m.group(2)
        base = op.split(".")[0]
        if base in ("bl", "blx"):
            raise ValueError(f"{fn} is not a leaf: {line.strip()}")
        if base in ("push", "vpush"):
            total += 4 * _reglist_words(args)
        elif base in ("stmdb", "stmfd", "vstmdb") and args.startswith("sp!"):
            total += 4 * _reglist_words(args)
        elif base in ("sub", "subw") and re.match(r"sp,\s*(sp,\s*)?#\d+", args):
            total += int(re.search(r"#(\d+)", args).group(1))
        elif re.search(r"\[sp, #-(\d+)\]!", args):
            total += int(re.search(r"\[sp, #-(\d+)\]!", args).group(1))
        elif re.match(r"sp,", args) and base not in ("cmp", "mov", "add", "ldr", "ldm", "pop", "vpop"):
            raise ValueError(f"{fn}: cannot bound '{line.strip()}'")
    if not seen:
        raise ValueError(f"{fn}: no instructions in the disassembly")
    return total


# ---------------------------------------------------------------------------------------
# One spec

@dataclass
class Result:
    spec: str
    name: str = ""
    ok: bool = False
    tests: int = 0
    text: int = 0
    data: int = 0
    bss: int = 0
    stack: int = 0
    stack_bound: int = 0
    stack_path: list = field(default_factory=list)
    stack_painted: int = 0
    state: int = 0
    undefined: list = field(default_factory=list)
    insn_cold: int = 0          # instructions of the first step (newton: the cold start)
    insn_median: float = 0      # median over the warm steps of the closed loop
    insn_worst: int = 0
    ms_worst: float = 0.0       # the worst warm step at TARGET_HZ and TARGET_CPI
    fits_100hz: bool = False
    loop_codes: list = field(default_factory=list)       # controller_step's status per step
    loop_residuals: list = field(default_factory=list)   # newton: |res|^2 after each step
    loop_error: float = 0.0     # max-norm state error after the closed loop
    loop_converged: bool = False  # every step returned 0 (newton: |res| <= residual_tolerance)
    precision: str = ""         # newton: compile's verdict on float (manifest.json "precision")
    flops_max: int = 0          # the header's <NAME>_STEP_FLOPS_MAX (manifest.json "step_flops")
    flops_warm: int = 0         # <NAME>_STEP_FLOPS_WARM: the bound of every step after the first
    seconds: float = 0.0
    error: str = ""

    def line(self) -> str:
        if not self.name:
            return f"FAIL {self.spec}: {self.error}"
        verdict = "PASS" if self.ok else "FAIL"
        s = (f"{verdict} {self.name:<20} text {self.text:5d}  data {self.data}  bss {self.bss}  "
             f"state {self.state:3d}  step stack {self.stack:4d} (painted {self.stack_painted:4d}) "
             f"<= {self.stack_bound:4d} B  self-test {self.tests} checks")
        if self.insn_cold:
            s += (f"  step {self.insn_median:.0f} insn (worst {self.insn_worst}, first {self.insn_cold}): "
                  f"{self.ms_worst:.3g} ms at {TARGET_HZ / 1e6:.0f} MHz CPI {TARGET_CPI}, "
                  f"{TARGET_RATE:.0f} Hz {'yes' if self.fits_100hz else 'no'}")
        if self.flops_max:
            s += f"  flops bound {self.flops_max}" + (f" (warm {self.flops_warm})" if self.flops_warm != self.flops_max
                                                      else "")
        if self.precision:
            s += (f"  precision {self.precision}, float loop "
                  f"{'converged' if self.loop_converged else 'not converged'} (codes {self.loop_codes})")
        return s + (f"  ({self.error})" if self.error else "")


def generate(spec: Path, out: Path) -> tuple[Path, str]:
    """gdnmpc-gen compile SPEC -o OUT; returns (OUT/c, name)."""
    exe = Path(sys.executable).with_name("gdnmpc-gen")
    cmd = [exe] if exe.exists() else [sys.executable, "-c", "from gdnmpc_gen.cli import main; main()"]
    _check([*cmd, "compile", spec, "-o", out])
    (header,) = sorted((out / "c").glob("*.h"))
    return out / "c", header.stem


def size_of(obj: Path, size_tool: str = "arm-none-eabi-size") -> tuple[int, int, int]:
    lines = _check([size_tool, obj]).splitlines()
    text, data, bss = (int(v) for v in lines[1].split()[:3])
    return text, data, bss


def probe_size(c_dir: Path, name: str, expr: str, work: Path, cc: str = "arm-none-eabi-gcc",
               nm: str = "arm-none-eabi-nm", flags: list | None = None) -> int:
    """The value of a constant expression of the generated header as the target's compiler
    evaluates it: the size of `char probe[expr]`, read with nm."""
    probe = work / "probe.c"
    probe.write_text(f'#include "{name}.h"\nchar {name}_probe[{expr}];\n')
    obj = work / "probe.o"
    _check([cc, *(CFLAGS if flags is None else flags), f"-I{c_dir}", "-c", probe, "-o", obj])
    for line in _check([nm, "-S", obj]).splitlines():
        parts = line.split()
        if parts[-1] == f"{name}_probe":
            return int(parts[1], 16)
    raise RuntimeError("probe symbol not found")


def stack_bound(c_dir: Path, name: str, work: Path, cc: str = "arm-none-eabi-gcc",
                nm: str = "arm-none-eabi-nm", flags: list | None = None) -> int:
    """<NAME>_STEP_STACK_BYTES for the target ABI."""
    return probe_size(c_dir, name, f"{name.upper()}_STEP_STACK_BYTES", work, cc, nm, flags)


# Stack painting on the target: fill 16 KiB below the stack pointer with a pattern, call
# controller_step through a volatile function pointer (so it is a real call), and find the
# lowest word it changed. Two steps: the first (x_o = x_meas) and a later one.
PAINT = r"""
#include "{p}.h"

#include <stdio.h>

#define WORDS 4096u
#define PATTERN 0xA5C3E187ul

static {p}_controller_t ctl;
static int (*volatile step)({p}_controller_t *, const {p}_real_t *, const {p}_real_t *, {p}_real_t *) =
    {p}_controller_step;

static unsigned long painted_call(const {p}_real_t *x, const {p}_real_t *r, {p}_real_t *u, int *rc)
{{
    volatile unsigned long *sp, *w;
    __asm__ volatile("mov %0, sp" : "=r"(sp));
    for (w = sp - WORDS; w < sp; ++w) {{
        *w = PATTERN;
    }}
    *rc = step(&ctl, x, r, u);
    for (w = sp - WORDS; w < sp && *w == PATTERN; ++w) {{
    }}
    return (unsigned long)(sp - w) * sizeof *w;
}}

int main(void)
{{
    static const {p}_real_t x_bar[{P}_NX] = {P}_X_BAR;
    {p}_real_t x[{P}_NX], r[{P}_NX], u[{P}_NU];
    unsigned long used, most = 0;
    int i, k, rc, bad = 0;
    bad |= {p}_controller_init(&ctl, NULL);
    for (k = 0; k < 3; ++k) {{
        for (i = 0; i < {P}_NX; ++i) {{
            x[i] = x_bar[i] + {P}_R(0.01) * ({p}_real_t)(i + k);
            r[i] = x_bar[i] + {P}_R(0.02);
        }}
        used = painted_call(x, r, u, &rc);
        bad |= rc < 0;   /* 1 (newton, not converged) used the stack as any step */
        if (used > most) {{
            most = used;
        }}
    }}
    printf("step stack painted %lu\n", most);
    return bad != 0;
}}
"""


def painted_stack(c_dir: Path, name: str, obj: Path, work: Path, float_flag: str) -> int:
    """controller_step's stack as the target really uses it (QEMU, stack painting)."""
    src = work / f"paint_{name}.c"
    src.write_text(PAINT.format(p=name, P=name.upper()))
    pobj = work / f"paint_{name}.o"
    _check(["arm-none-eabi-gcc", *CFLAGS, float_flag, f"-I{c_dir}", "-c", src, "-o", pobj])
    elf = link_firmware([pobj, obj], work / f"paint_{name}.elf")
    rc, out = run_on_qemu(elf)
    m = re.search(r"^step stack painted (\d+)$", out, re.M)
    if rc != 0 or not m:
        raise RuntimeError(f"stack painting run failed (exit {rc}): {out.strip()[-300:]}")
    return int(m.group(1))


# ---------------------------------------------------------------------------------------
# Instructions per controller_step (tools/embedded/timing.c.in): QEMU with -icount shift=0
# advances its virtual clock 1 ns per guest instruction, and the board's APB timer counts
# that clock (25 MHz SYSCLK: 40 instructions per tick), exact at the device read (icount
# ends the translation block there). QEMU 7.2 here has no instruction-count plugin.

ICOUNT = ("-icount", "shift=0")
TIMING_STEPS = 6          # one cold start (first_iterations for newton), then warm steps
TIMING_OFFSET = 0.05      # the closed loop starts at x-bar +- this on every state
TIMING_TIMEOUT = 600.0
TARGET_HZ = 168e6         # the Cortex-M4F the verdict is for (an STM32F407's clock)
TARGET_RATE = 100.0       # samples per second asked
#: cycles per instruction assumed for the verdict: the upper end of a Cortex-M4 on this code
#: (float arrays in RAM: LDR/VLDR 2 cycles unless pipelined, taken branches 2-4, VDIV 14),
#: so a "yes" holds without the best case of flash wait states hidden by a cache
TARGET_CPI = 1.5


def loop_length_from_disassembly(text: str) -> int:
    """Instructions in the loop of `objdump -d --disassemble=spin`: from the backward
    branch's target to the branch, inclusive."""
    insns = []
    for line in text.splitlines():
        m = re.match(r"^\s*([0-9a-f]+):\s+(?:[0-9a-f]{4}\s?){1,2}\s+(\S+)\s*(.*)$", line)
        if m:
            insns.append((int(m.group(1), 16), m.group(2), m.group(3)))
    for i, (addr, op, args) in enumerate(insns):
        if op.startswith("b") and op.split(".")[0] in ("bne", "bgt", "bhi", "b"):
            target = int(args.split()[0], 16)
            if target < addr:
                return sum(1 for a, _, _ in insns[:i + 1] if a >= target)
    raise ValueError("spin: no backward branch in the disassembly")


def parse_timing(text: str, loop_insns: int = 2) -> dict:
    """The timing firmware's output -> instructions per tick (from the calibration), the
    instructions of every step (ticks minus the empty interval, times that), status codes,
    the Newton residuals (|res|^2) and the final max-norm state error."""
    cal = re.search(r"^calibrate (\d+) (\d+) (\d+) (\d+)$", text, re.M)
    empty = re.search(r"^empty (\d+)$", text, re.M)
    if not cal or not empty:
        raise RuntimeError(f"timing run printed no calibration: {text.strip()[-300:]}")
    n1, t1, n2, t2 = (int(v) for v in cal.groups())
    per_tick = loop_insns * (n2 - n1) / (t2 - t1)
    steps = [(int(k), int(t), int(rc), float(r) if r else None)
             for k, t, rc, r in re.findall(r"^step (\d+) ticks (\d+) rc (-?\d+)(?: residual (\S+))?", text, re.M)]
    err = re.search(r"^error (\S+)(?: state (\d+))?$", text, re.M)
    return dict(per_tick=per_tick, insns=[round((t - int(empty.group(1))) * per_tick) for _, t, _, _ in steps],
                codes=[rc for _, _, rc, _ in steps], residuals=[r for _, _, _, r in steps],
                error=float(err.group(1)) if err else None,
                error_state=int(err.group(2)) if err and err.group(2) else None)


def step_timing(c_dir: Path, name: str, obj: Path, work: Path, float_flag: str,
                steps: int = TIMING_STEPS) -> dict:
    """parse_timing of the timing firmware on QEMU, its calibration loop checked against
    the disassembly (2 instructions per pass) and against the board's clock (40 per tick)."""
    src = work / f"timing_{name}.c"
    src.write_text((HERE / "timing.c.in").read_text().format(p=name, P=name.upper(), steps=steps,
                                                               offset=TIMING_OFFSET))
    tobj = work / f"timing_{name}.o"
    _check(["arm-none-eabi-gcc", *CFLAGS, float_flag, f"-I{c_dir}", "-c", src, "-o", tobj])
    elf = link_firmware([tobj, obj], work / f"timing_{name}.elf")
    loop = loop_length_from_disassembly(_check(["arm-none-eabi-objdump", "-d", "--disassemble=spin", elf]))
    if loop != 2:
        raise RuntimeError(f"timing: the calibration loop has {loop} instructions, not 2")
    rc, out = run_on_qemu(elf, TIMING_TIMEOUT, ICOUNT)
    (work / "timing.log").write_text(out)
    if rc != 0:
        raise RuntimeError(f"timing run failed (exit {rc}): {out.strip()[-300:]}")
    t = parse_timing(out, loop)
    if abs(t["per_tick"] - 40.0) > 0.01:
        raise RuntimeError(f"timing: {t['per_tick']:.4f} instructions per tick, not 40 (1 ns per "
                           "instruction at -icount shift=0, 25 MHz SYSCLK)")
    return t


def timing_verdict(insns: list[int], cpi: float = TARGET_CPI, hz: float = TARGET_HZ,
                   rate: float = TARGET_RATE) -> dict:
    """Median and worst of the warm steps (all but the first, the cold start), and whether
    the worst fits 1/rate seconds at hz with cpi cycles per instruction."""
    warm = sorted(insns[1:]) or sorted(insns)
    median = warm[len(warm) // 2] if len(warm) % 2 else (warm[len(warm) // 2 - 1] + warm[len(warm) // 2]) / 2
    worst = warm[-1]
    return dict(insn_cold=insns[0], insn_median=median, insn_worst=worst,
                ms_median=1e3 * median * cpi / hz, ms_worst=1e3 * worst * cpi / hz,
                fits=worst * cpi / hz <= 1.0 / rate)


def measure_step_stack(ci: Path, name: str, elf: Path | None = None,
                       objdump: str = "arm-none-eabi-objdump") -> tuple[int, list[str]]:
    g = parse_callgraph(ci.read_text())
    leaves = {}
    for ext in sorted(g.external):
        if elf is None:
            continue
        dis = _check([objdump, "-d", f"--disassemble={ext}", elf])
        leaves[ext] = leaf_stack_from_disassembly(dis, ext)
    return worst_stack(g, f"{name}_controller_step", leaves)


def link_firmware(objects: list[Path], elf: Path) -> Path:
    """objects + startup.c + newlib/librdimon -> an ELF QEMU's mps2-an386 boots from 0."""
    startup = elf.parent / "startup.o"
    _check(["arm-none-eabi-gcc", *CFLAGS, "-c", HERE / "startup.c", "-o", startup])
    _check(["arm-none-eabi-gcc", *ARCH, "--specs=rdimon.specs", "-nostartfiles",
            "-T", HERE / "mps2_an386.ld", "-Wl,--gc-sections", startup, *objects, "-o", elf])
    return elf


def run_on_qemu(elf: Path, timeout: float = QEMU_TIMEOUT, extra: tuple = ()) -> tuple[int, str]:
    """(exit status of main, semihosting output); newlib's exit reports the status through
    SYS_EXIT_EXTENDED, so QEMU exits with it. A timeout is status -1."""
    try:
        proc = _run([*QEMU[:-1], *extra, QEMU[-1], elf], timeout=timeout)
    except subprocess.TimeoutExpired as e:
        out = e.stdout.decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
        return -1, out + f"\n(timed out after {timeout} s)"
    return proc.returncode, proc.stdout + proc.stderr


def run_spec(spec: Path, out: Path) -> Result:
    res = Result(spec=spec.stem)
    t0 = time.monotonic()
    try:
        c_dir, name = generate(spec, out / spec.stem)
        res.name = name
        work = out / spec.stem / "arm"
        work.mkdir(parents=True, exist_ok=True)
        float_flag = f"-D{name.upper()}_USE_FLOAT"
        obj = work / f"{name}.o"
        _check(["arm-none-eabi-gcc", *CFLAGS, float_flag, "-fstack-usage", "-fcallgraph-info=su",
                "-c", c_dir / f"{name}.c", "-o", obj], cwd=work)
        _check(["arm-none-eabi-gcc", *CFLAGS, float_flag, f"-I{c_dir}", "-c", c_dir / f"test_{name}.c",
                "-o", work / f"test_{name}.o"], cwd=work)
        elf = link_firmware([work / f"test_{name}.o", obj], work / f"test_{name}.elf")
        res.text, res.data, res.bss = size_of(obj)
        res.undefined = sorted(l.split()[-1] for l in _check(["arm-none-eabi-nm", "-u", obj]).splitlines())
        res.stack, res.stack_path = measure_step_stack(work / f"{name}.ci", name, elf)
        res.stack_bound = stack_bound(c_dir, name, work, flags=[*CFLAGS, float_flag])
        res.state = probe_size(c_dir, name, f"sizeof({name}_controller_t)", work, flags=[*CFLAGS, float_flag])
        t = step_timing(c_dir, name, obj, work, float_flag)
        v = timing_verdict(t["insns"])
        res.insn_cold, res.insn_median, res.insn_worst = v["insn_cold"], v["insn_median"], v["insn_worst"]
        res.ms_worst, res.fits_100hz = round(v["ms_worst"], 4), v["fits"]
        res.loop_codes, res.loop_residuals, res.loop_error = t["codes"], t["residuals"], t["error"]
        res.loop_converged = all(code == 0 for code in t["codes"])
        manifest = json.loads((out / spec.stem / "manifest.json").read_text())
        res.precision = manifest.get("precision", {}).get("value", "")
        res.flops_max = manifest.get("step_flops", {}).get("max", 0)
        res.flops_warm = manifest.get("step_flops", {}).get("warm", 0)
        res.stack_painted = painted_stack(c_dir, name, obj, work, float_flag)
        rc, stdout = run_on_qemu(elf)
        (work / "qemu.log").write_text(stdout)
        m = SELFTEST_OK.search(stdout)
        problems = []
        if rc != 0 or not m or m.group(2) != "0":
            problems.append(f"self-test exit {rc}: {stdout.strip()[-300:]}")
        else:
            res.tests = int(m.group(1))
        if res.stack > res.stack_bound:
            problems.append(f"stack {res.stack} > {name.upper()}_STEP_STACK_BYTES = {res.stack_bound}")
        if res.stack_painted > res.stack:
            problems.append(f"painted stack {res.stack_painted} > static {res.stack}: the call graph missed a frame")
        libm = [u for u in res.undefined if u not in ("memset", "memmove", "memcpy")]
        if libm:
            problems.append(f"controller needs {', '.join(libm)}")
        if res.data or res.bss:
            problems.append("controller has writable data")
        res.error = "; ".join(problems)
        res.ok = not problems
    except (RuntimeError, ValueError, subprocess.TimeoutExpired) as e:
        lines = str(e).strip().splitlines()
        res.error = " | ".join(lines[:1] + lines[1:][-3:]) if lines else type(e).__name__
        res.ok = False
    res.seconds = round(time.monotonic() - t0, 2)
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("specs", nargs="*", type=Path, help="default: every specs/*.yaml")
    ap.add_argument("--out", type=Path, default=REPO / "out" / "embedded")
    ap.add_argument("--json", type=Path, help="also write the results as JSON")
    args = ap.parse_args(argv)
    missing = missing_tools()
    if missing:
        print("embedded: missing " + ", ".join(missing) +
              " (apt-get install -y gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm)")
        return 2
    specs = args.specs or sorted((REPO / "specs").glob("*.yaml"))
    gcc = _check(["arm-none-eabi-gcc", "-dumpversion"]).strip()
    qemu = _check(["qemu-system-arm", "--version"]).splitlines()[0]
    print(f"Cortex-M4F float build (arm-none-eabi-gcc {gcc}, {' '.join(CFLAGS)}), "
          f"self-tests on {qemu}, mps2-an386")
    results = []
    for spec in specs:
        res = run_spec(spec.resolve(), args.out.resolve())
        results.append(res)
        print(res.line(), flush=True)
    if args.json:
        args.json.write_text(json.dumps([asdict(r) for r in results], indent=2) + "\n")
    failed = [r for r in results if not r.ok]
    print(f"{len(results) - len(failed)} of {len(results)} specs passed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
