"""Build generated C with the system compiler and call it from Python (tests, validate).

`build_shared` compiles `<name>.c` into a shared library with the strict warning flags
and loads it with ctypes; `CController`-style access goes through `CModule`, which reads
the dimensions from the generated header and the controller struct's layout from the
library itself (`<name>_controller_field`).
"""

from __future__ import annotations

import ctypes
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from ..errors import EmitError

STRICT_FLAGS = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2")


def _run(cmd: list[str], cwd: Path) -> subprocess.CompletedProcess:
    try:
        proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=300)
    except FileNotFoundError as e:
        raise EmitError(f"compiler not found: {cmd[0]}") from e
    if proc.returncode != 0 or proc.stderr.strip():
        raise EmitError(f"{' '.join(cmd)} failed (exit {proc.returncode}):\n{proc.stderr}{proc.stdout}")
    return proc


def build_shared(c_dir, name: str, cc: str = "gcc", use_float: bool = False,
                 workdir=None, opt: str = "-O2") -> ctypes.CDLL:
    """Compile DIR/c/<name>.c to a shared library in workdir (a fresh temp dir if None)
    and load it. Any compiler output at all (a warning) is an EmitError. `opt` replaces
    -O2 (the hexacopter's 1.4 MB source takes gcc -O2 minutes, -O0 seconds)."""
    c_dir = Path(c_dir)
    workdir = Path(workdir).resolve() if workdir is not None else Path(tempfile.mkdtemp(prefix="gdnmpc-c-"))
    workdir.mkdir(parents=True, exist_ok=True)
    tag = f"{name}_{Path(cc).name}_{'f' if use_float else 'd'}"
    out = workdir / f"lib{tag}.so"
    cmd = [cc, *(opt if f == "-O2" else f for f in STRICT_FLAGS), "-fPIC", "-shared"]
    if use_float:
        cmd.append(f"-D{name.upper()}_USE_FLOAT")
    cmd += [str((c_dir / f"{name}.c").resolve()), "-o", str(out)]
    _run(cmd, workdir)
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
    for key in ("NX", "NU", "SERIES_ORDER", "CONTROLLER_NFIELDS"):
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

    def offline_init_ex(self, x0, x_target, lam_start, step_size, tolerance, max_iterations):
        """(status, lam, iterations)."""
        lam = np.zeros(self.nx, self.dtype)
        it = ctypes.c_long(-1)
        a, b = self._in(x0), self._in(x_target)
        s = None if lam_start is None else self._in(lam_start)
        f = self._fn("offline_init_ex", ctypes.c_int)
        rc = f(self._ptr(a), self._ptr(b), self._ptr(s), self.real(step_size), self.real(tolerance),
               ctypes.c_long(max_iterations), self._ptr(lam), ctypes.byref(it))
        return rc, lam, it.value

    def offline_init(self, x0, x_target, lam_start=None):
        lam = np.zeros(self.nx, self.dtype)
        a, b = self._in(x0), self._in(x_target)
        s = None if lam_start is None else self._in(lam_start)
        rc = self._fn("offline_init", ctypes.c_int)(self._ptr(a), self._ptr(b), self._ptr(s), self._ptr(lam))
        return rc, lam

    def newton_solve(self, x0, x_ref, u_ref, lam_start, iterations):
        """Algorithm newton's TPBVP solve: (status, lam0, squared residual norm); x_ref of
        more than NX values is the preview form (newton_solve_preview: the reference at the
        sub-interval nodes)."""
        lam, res = np.zeros(self.nx, self.dtype), self.real(0.0)
        preview = np.size(x_ref) != self.nx
        ins = [self._in(x0), self._in(x_ref, np.size(x_ref)), self._in(u_ref)]
        s = None if lam_start is None else self._in(lam_start)
        rc = self._fn("newton_solve_preview" if preview else "newton_solve", ctypes.c_int)(*[self._ptr(v) for v in ins], self._ptr(s),
                                                     ctypes.c_long(iterations), self._ptr(lam),
                                                     ctypes.byref(res))
        return rc, lam, res.value

    # controller -------------------------------------------------------------------------
    def controller(self):
        return self.Controller()

    def controller_init(self, c, lam0=None):
        s = None if lam0 is None else self._in(lam0)
        return self._fn("controller_init", ctypes.c_int)(ctypes.byref(c) if c is not None else None,
                                                          self._ptr(s))

    def controller_step(self, c, x_meas, x_ref):
        """(rc, u)."""
        u = np.zeros(self.nu, self.dtype)
        xm = None if x_meas is None else self._in(x_meas)
        xr = None if x_ref is None else self._in(x_ref)
        rc = self._fn("controller_step", ctypes.c_int)(ctypes.byref(c), self._ptr(xm), self._ptr(xr),
                                                        self._ptr(u))
        return rc, u

    def controller_step_preview(self, c, x_meas, x_ref):
        """(rc, u); x_ref the reference at the sub-interval nodes ((INTERVALS + 1) NX values)."""
        u = np.zeros(self.nu, self.dtype)
        xm = None if x_meas is None else self._in(x_meas)
        xr = None if x_ref is None else self._in(x_ref, np.size(x_ref))
        rc = self._fn("controller_step_preview", ctypes.c_int)(ctypes.byref(c), self._ptr(xm), self._ptr(xr),
                                                                self._ptr(u))
        return rc, u

    def controller_set_parameters(self, c, p):
        """rc (0, or non-zero with the controller unchanged)."""
        a = None if p is None else self._in(p)
        return self._fn("controller_set_parameters", ctypes.c_int)(
            ctypes.byref(c) if c is not None else None, self._ptr(a))

    def with_theta(self, name: str, theta, *inputs):
        """`<name>_<kernel>_theta(inputs..., theta, outputs)` at given coefficients (e.g. a
        controller's c.theta); returns the single output, flat."""
        sizes = {"F": self.nx, "G": self.nx * self.nu, "M": self.nx * self.nx, "control": self.nu,
                 "descent": self.nx}
        return self._call(f"{name}_theta", [*inputs, theta], [sizes[name]])[0]

    def controller_input_at(self, c, t):
        u = np.zeros(self.nu, self.dtype)
        rc = self._fn("controller_input_at", ctypes.c_int)(ctypes.byref(c), self.real(t), self._ptr(u))
        return rc, u
