"""Build generated C with the system compiler and call it from Python (tests, validate).

`build_shared` compiles `<name>.c` into a shared library with the strict warning flags
and loads it with ctypes; `CController`-style access goes through `CModule`, which reads
the dimensions from the generated header and the controller struct's layout from the
library itself (`<name>_controller_field`), and builds every API call from the library's
procedure table (`<name>_procedure`, `<name>_procedure_arg`): no argument list by hand.
"""

from __future__ import annotations

import ctypes
import re
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import EmitError

STRICT_FLAGS = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2")


def _run(cmd: list[str], cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    try:
        proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout)
    except FileNotFoundError as e:
        raise EmitError(f"compiler not found: {cmd[0]}") from e
    if proc.returncode != 0 or proc.stderr.strip():
        raise EmitError(f"{' '.join(cmd)} failed (exit {proc.returncode}):\n{proc.stderr}{proc.stdout}")
    return proc


def build_shared(c_dir, name: str, cc: str = "gcc", use_float: bool = False,
                 workdir=None, opt: str = "-O2", timeout: float = 300) -> ctypes.CDLL:
    """Compile DIR/c/<name>.c to a shared library in workdir (a fresh temp dir if None)
    and load it. Any compiler output at all (a warning) is an EmitError. `opt` replaces
    -O2 (the hexacopter's 1.4 MB source takes gcc -O2 minutes, -O0 seconds). A compiler
    still running after `timeout` seconds is stopped: subprocess.TimeoutExpired."""
    c_dir = Path(c_dir)
    workdir = Path(workdir).resolve() if workdir is not None else Path(tempfile.mkdtemp(prefix="gdnmpc-c-"))
    workdir.mkdir(parents=True, exist_ok=True)
    tag = f"{name}_{Path(cc).name}_{'f' if use_float else 'd'}"
    out = workdir / f"lib{tag}.so"
    cmd = [cc, *(opt if f == "-O2" else f for f in STRICT_FLAGS), "-fPIC", "-shared"]
    if use_float:
        cmd.append(f"-D{name.upper()}_USE_FLOAT")
    cmd += [str((c_dir / f"{name}.c").resolve()), "-o", str(out)]
    _run(cmd, workdir, timeout)
    return ctypes.CDLL(str(out))


def run_selftest(c_dir, name: str, cc: str = "gcc", use_float: bool = False,
                 workdir=None) -> str:
    """Build and run DIR/c/test_<name>.c the way the vendored Makefile does (in a copy, so
    DIR stays clean); returns its output, raises EmitError on a warning or a failure."""
    c_dir = Path(c_dir)
    work = Path(workdir) if workdir is not None else Path(tempfile.mkdtemp(prefix="gdnmpc-t-"))
    work = work / f"selftest_{Path(cc).name}_{'f' if use_float else 'd'}"
    if work.exists():
        shutil.rmtree(work)
    shutil.copytree(c_dir, work)
    flags = list(STRICT_FLAGS) + ([f"-D{name.upper()}_USE_FLOAT"] if use_float else [])
    _run([cc, *flags, f"{name}.c", f"test_{name}.c", "-o", f"test_{name}"], work)
    proc = subprocess.run([str(work / f"test_{name}")], cwd=work, capture_output=True, text=True,
                          timeout=300)
    if proc.returncode != 0:
        raise EmitError(f"self-test of {name} failed:\n{proc.stdout}{proc.stderr}")
    return proc.stdout


def header_constants(c_dir, name: str) -> dict[str, int]:
    text = (Path(c_dir) / f"{name}.h").read_text()
    P = name.upper()
    found = {}
    for key in ("NX", "NU", "SERIES_ORDER", "CONTROLLER_NFIELDS", "NPROCEDURES"):
        m = re.search(rf"^#define {P}_{key} (\d+)$", text, re.M)
        if not m:
            raise EmitError(f"{name}.h: no {P}_{key}")
        found[key] = int(m.group(1))
    for key in ("NP", "NTHETA"):  # only with runtime parameters
        m = re.search(rf"^#define {P}_{key} (\d+)$", text, re.M)
        found[key] = int(m.group(1)) if m else 0
    return found


def controller_struct(lib: ctypes.CDLL, name: str, nfields: int, real) -> type:
    """A ctypes Structure built from the library's own report of its layout
    (`<name>_controller_field`), so no struct is mirrored by hand; offsets and size are
    checked against what C says."""
    fn = getattr(lib, f"{name}_controller_field")
    fn.restype = ctypes.c_char_p
    fn.argtypes = [ctypes.c_int, ctypes.POINTER(ctypes.c_size_t), ctypes.POINTER(ctypes.c_size_t),
                   ctypes.POINTER(ctypes.c_char)]
    kinds = {b"r": real, b"i": ctypes.c_int, b"l": ctypes.c_long}  # upper case: an array
    fields, offsets = [], []
    for i in range(nfields):
        off, count, kind = ctypes.c_size_t(), ctypes.c_size_t(), ctypes.c_char()
        fname = fn(i, ctypes.byref(off), ctypes.byref(count), ctypes.byref(kind))
        if fname is None:
            raise EmitError(f"{name}_controller_field({i}) is NULL, the header says {nfields} fields")
        base = kinds[kind.value.lower()]
        fields.append((fname.decode(), base * count.value if kind.value.isupper() else base))
        offsets.append(off.value)
    if fn(nfields, ctypes.byref(ctypes.c_size_t()), ctypes.byref(ctypes.c_size_t()),
          ctypes.byref(ctypes.c_char())) is not None:
        raise EmitError(f"{name}_controller_field reports more than {nfields} fields")
    struct = type(f"{name}_controller_t", (ctypes.Structure,), {"_fields_": fields})
    size = getattr(lib, f"{name}_controller_size")
    size.restype = ctypes.c_size_t
    for (fname, _), off in zip(fields, offsets):
        if getattr(struct, fname).offset != off:
            raise EmitError(f"controller field {fname}: ctypes offset {getattr(struct, fname).offset}, C says {off}")
    if ctypes.sizeof(struct) != size():
        raise EmitError(f"controller struct is {ctypes.sizeof(struct)} bytes in ctypes, C says {size()}")
    return struct


@dataclass(frozen=True)
class CArg:
    """An argument as the procedure table reports it."""
    name: str
    count: int
    kind: str      # r, i, l; upper case: an array (a pointer)
    intent: str    # i or o
    optional: bool

    @property
    def array(self) -> bool:
        return self.kind.isupper()


@dataclass(frozen=True)
class CFunction:
    """An API function of the library: its table entry and its ctypes function."""
    name: str
    state: str
    args: tuple[CArg, ...]
    fn: object

    @property
    def inputs(self) -> tuple[CArg, ...]:
        return tuple(a for a in self.args if a.intent == "i")


STATES = ("none", "read", "write")  # the table's state code is the index


def _prototype(header: str, p: str, fname: str) -> list[tuple[str, bool]]:
    """(argument name, whether it is an input) of `int <p>_<fname>(...)` in the header."""
    m = re.search(rf"^int {p}_{fname}\(([^)]*)\);", header, re.M)
    if not m:
        raise EmitError(f"{p}.h: no prototype of {p}_{fname}, the procedure table lists it")
    out = []
    for decl in (d.strip() for d in m.group(1).split(",")):
        name = re.sub(r"\[\]$", "", decl.split()[-1]).lstrip("*")
        out.append((name, decl.startswith("const ") or ("*" not in decl and "[]" not in decl)))
    return out


def procedure_table(lib: ctypes.CDLL, name: str, nprocs: int, real, struct, header: str) -> dict:
    """Every API function as a CFunction, its argtypes from the library's own table; the
    table is checked against the header (the count, each prototype's names and intents)."""
    proc, arg = getattr(lib, f"{name}_procedure"), getattr(lib, f"{name}_procedure_arg")
    proc.restype = arg.restype = ctypes.c_char_p
    proc.argtypes = [ctypes.c_int, ctypes.POINTER(ctypes.c_int), ctypes.POINTER(ctypes.c_int)]
    arg.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(ctypes.c_size_t), ctypes.POINTER(ctypes.c_char),
                    ctypes.POINTER(ctypes.c_char), ctypes.POINTER(ctypes.c_int)]
    bases = {"r": real, "i": ctypes.c_int, "l": ctypes.c_long}
    out = {}
    for i in range(nprocs + 1):
        nargs, state = ctypes.c_int(), ctypes.c_int()
        fname = proc(i, ctypes.byref(nargs), ctypes.byref(state))
        if i == nprocs:
            if fname is not None:
                raise EmitError(f"{name}_procedure reports more than {name.upper()}_NPROCEDURES = {nprocs}")
            break
        if fname is None:
            raise EmitError(f"{name}_procedure({i}) is NULL, the header says {nprocs} procedures")
        fname = fname.decode()
        args = []
        for j in range(nargs.value):
            count, kind, intent, opt = ctypes.c_size_t(), ctypes.c_char(), ctypes.c_char(), ctypes.c_int()
            aname = arg(i, j, ctypes.byref(count), ctypes.byref(kind), ctypes.byref(intent), ctypes.byref(opt))
            if aname is None:
                raise EmitError(f"{name}_procedure_arg({i}, {j}) is NULL, {fname} has {nargs.value} arguments")
            args.append(CArg(aname.decode(), count.value, kind.value.decode(), intent.value.decode(),
                             bool(opt.value)))
        if _prototype(header, name, fname) != [("c", state.value == 1)] * (state.value > 0) + [
                (a.name, a.intent == "i") for a in args]:
            raise EmitError(f"{name}_{fname}: the procedure table's arguments "
                            f"{[(a.name, a.intent) for a in args]} disagree with {name}.h")
        argtypes = [ctypes.POINTER(struct)] if state.value else []
        for a in args:
            base = bases[a.kind.lower()]
            argtypes.append(ctypes.POINTER(base) if a.array or a.intent == "o" else base)
        fn = getattr(lib, f"{name}_{fname}")
        fn.restype, fn.argtypes = ctypes.c_int, argtypes
        out[fname] = CFunction(fname, STATES[state.value], tuple(args), fn)
    return out


class CModule:
    """numpy-in, numpy-out access to a generated C library (same call shapes as the
    generated Python module). Return codes are returned, not raised."""

    def __init__(self, lib: ctypes.CDLL, c_dir, name: str, use_float: bool = False):
        self.lib, self.name = lib, name
        k = header_constants(c_dir, name)
        self.nx, self.nu, self.order = k["NX"], k["NU"], k["SERIES_ORDER"]
        self.real = ctypes.c_float if use_float else ctypes.c_double
        self.dtype = np.float32 if use_float else np.float64
        self.Controller = controller_struct(lib, name, k["CONTROLLER_NFIELDS"], self.real)
        self.np, self.ntheta = k["NP"], k["NTHETA"]
        self.functions = procedure_table(lib, name, k["NPROCEDURES"], self.real, self.Controller,
                                         (Path(c_dir) / f"{name}.h").read_text())

    def _fn(self, fname: str, restype=None):
        f = getattr(self.lib, f"{self.name}_{fname}")
        f.restype = restype
        return f

    def _in(self, v, n=None):
        a = np.ascontiguousarray(v, dtype=self.dtype).reshape(-1)
        if n is not None and a.size != n:
            raise ValueError(f"expected {n} values, got {a.size}")
        return a

    def _ptr(self, a):
        return None if a is None else a.ctypes.data_as(ctypes.POINTER(self.real))

    def _call(self, fname, inputs, sizes):
        ins = [self._in(v) for v in inputs]
        outs = [np.zeros(n, dtype=self.dtype) for n in sizes]
        self._fn(fname)(*[self._ptr(a) for a in ins + outs])
        return outs

    def F(self, x):
        return self._call("F", [x], [self.nx])[0]

    def G(self, x):
        return self._call("G", [x], [self.nx * self.nu])[0].reshape(self.nx, self.nu)

    def M(self, x):
        return self._call("M", [x], [self.nx * self.nx])[0].reshape(self.nx, self.nx)

    def control(self, x, lam):
        return self._call("control", [x, lam], [self.nu])[0]

    def descent(self, x_o, x_f, x_ref):
        return self._call("descent", [x_o, x_f, x_ref], [self.nx])[0]

    def series_coefficients(self, x0, lam0):
        m1 = self.order + 1
        a, b = self._call("series_coefficients", [x0, lam0], [m1 * self.nx, m1 * self.nx])
        return a.reshape(m1, self.nx), b.reshape(m1, self.nx)

    def input_coefficients(self, x0, lam0):
        m1 = self.order + 1
        return self._call("input_coefficients", [x0, lam0], [m1 * self.nu])[0].reshape(m1, self.nu)

    def series(self, x0, lam0, t):
        x, lam = np.zeros(self.nx, self.dtype), np.zeros(self.nx, self.dtype)
        a0, b0 = self._in(x0), self._in(lam0)
        f = self._fn("series")
        f(self._ptr(a0), self._ptr(b0), self.real(t), self._ptr(x), self._ptr(lam))
        return x, lam

    def call(self, fname: str, c, *inputs):
        """`<name>_<fname>` through the procedure table: c the controller (ignored by a
        function without one), inputs in the order of its "in" arguments (None: NULL, an
        optional one's default or a bad input the C reports). Returns (rc, *outputs): an
        array flat, a scalar as a Python number. An array of the wrong size is a ValueError."""
        f = self.functions[fname]
        if len(inputs) != len(f.inputs):
            raise TypeError(f"{fname}: {len(f.inputs)} inputs ({', '.join(a.name for a in f.inputs)}), "
                            f"got {len(inputs)}")
        args = [None if c is None else ctypes.byref(c)] if f.state != "none" else []
        outs, keep, values = [], [], iter(inputs)
        for a in f.args:
            base = {"r": self.real, "i": ctypes.c_int, "l": ctypes.c_long}[a.kind.lower()]
            if a.intent == "i":
                v = next(values)
                if not a.array:
                    args.append(base(v))
                elif v is None:
                    args.append(None)
                else:
                    keep.append(self._in(v, a.count) if a.kind == "R" else (base * a.count)(*np.reshape(v, -1)))
                    args.append(self._ptr(keep[-1]) if a.kind == "R" else keep[-1])
            elif a.array:
                outs.append(np.zeros(a.count, self.dtype) if a.kind == "R" else (base * a.count)())
                args.append(self._ptr(outs[-1]) if a.kind == "R" else outs[-1])
            else:
                outs.append(base(0.0 if a.kind == "r" else -1))  # -1: a count the C did not write
                args.append(ctypes.byref(outs[-1]))
        rc = f.fn(*args)
        return (rc, *[o if isinstance(o, np.ndarray) else np.array(o[:]) if isinstance(o, ctypes.Array)
                      else o.value for o in outs])

    def offline_init_ex(self, x0, x_target, lam_start, step_size, tolerance, max_iterations):
        """(status, lam, iterations)."""
        return self.call("offline_init_ex", None, x0, x_target, lam_start, step_size, tolerance,
                         max_iterations)

    def offline_init(self, x0, x_target, lam_start=None):
        return self.call("offline_init", None, x0, x_target, lam_start)

    def newton_solve(self, x0, x_ref, u_ref, lam_start, iterations):
        """Algorithm newton's TPBVP solve: (status, lam0, squared residual norm); x_ref of
        more than NX values is the preview form (newton_solve_preview: the reference at the
        sub-interval nodes)."""
        fname = "newton_solve_preview" if np.size(x_ref) != self.nx else "newton_solve"
        return self.call(fname, None, x0, x_ref, u_ref, lam_start, iterations)

    # controller -------------------------------------------------------------------------
    def controller(self):
        return self.Controller()

    def controller_init(self, c, lam0=None):
        return self.call("controller_init", c, lam0)[0]

    def controller_step(self, c, x_meas, x_ref):
        """(rc, u)."""
        return self.call("controller_step", c, x_meas, x_ref)

    def controller_step_preview(self, c, x_meas, x_ref):
        """(rc, u); x_ref the reference at the sub-interval nodes ((INTERVALS + 1) NX values)."""
        return self.call("controller_step_preview", c, x_meas, x_ref)

    def controller_set_parameters(self, c, p):
        """rc (0, or non-zero with the controller unchanged)."""
        return self.call("controller_set_parameters", c, p)[0]

    def with_theta(self, name: str, theta, *inputs):
        """`<name>_<kernel>_theta(inputs..., theta, outputs)` at given coefficients (e.g. a
        controller's c.theta); returns the single output, flat."""
        sizes = {"F": self.nx, "G": self.nx * self.nu, "M": self.nx * self.nx, "control": self.nu,
                 "descent": self.nx}
        return self._call(f"{name}_theta", [*inputs, theta], [sizes[name]])[0]

    def controller_input_at(self, c, t):
        return self.call("controller_input_at", c, t)
