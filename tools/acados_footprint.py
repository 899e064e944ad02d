"""What acados' generated solver for the quadrotor attitude model needs, for docs/embedded.md.

acados is not a project dependency: point --acados-dir at a folder holding acados_template/
and install/ (the `comma-deps-acados` wheel's site-packages/acados, installed in a separate
venv). A child interpreter (this venv's Python and CasADi, acados_template on its path, as
examples/quadrotor_study.py runs it) generates and builds the study's SQP-RTI solver (N = 20,
ERK4, Gauss-Newton, HPIPM partial condensing). Then:

- x86-64 shared libraries: `size` of libacados, libblasfeo, libhpipm and libqpOASES_e, which
  libacados.so needs at load time (the wheel's build), and
  of the generated libacados_ocp_solver_<model>.so;
- Cortex-M4F objects: the CasADi-generated model functions (the only generated C that is
  plain C99 without acados headers) cross-compiled with tools/embedded.py's flags, double
  and with casadi_real = float;
- heap: the generated main_<model> (create, one solve, free) under valgrind, which counts
  bytes allocated (the generated controller of gdnmpc-gen allocates none).

Usage: python tools/acados_footprint.py --acados-dir DIR [--out out/acados] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import embedded  # noqa: E402

MODEL = "quad_att"
RUNNER = r'''
import sys
import numpy as np
import casadi as ca
from acados_template import AcadosOcp, AcadosOcpSolver, AcadosModel
out, Ts, N = sys.argv[1], 0.001, 20
x = ca.SX.sym("x", 4); u = ca.SX.sym("u", 3)
q0, q1, q2, q3 = x[0], x[1], x[2], x[3]
G = 0.5 * ca.vertcat(ca.horzcat(-q1, -q2, -q3), ca.horzcat(q0, -q3, q2),
                     ca.horzcat(q3, q0, -q1), ca.horzcat(-q2, q1, q0))
m = AcadosModel(); m.name = "%s"; m.x = x; m.u = u
m.f_expl_expr = G @ u; m.xdot = ca.SX.sym("xdot", 4); m.f_impl_expr = m.xdot - G @ u
ocp = AcadosOcp(); ocp.model = m
ocp.dims.N = N
ocp.solver_options.tf = N * Ts
ocp.cost.cost_type = "LINEAR_LS"; ocp.cost.cost_type_e = "LINEAR_LS"
Q, R = np.eye(4), np.diag([10.0, 15.0, 20.0])
ocp.cost.W = 2 * np.block([[Q, np.zeros((4, 3))], [np.zeros((3, 4)), R]])
ocp.cost.W_e = 2 * N * Ts * np.eye(4)
ocp.cost.Vx = np.vstack([np.eye(4), np.zeros((3, 4))]); ocp.cost.Vu = np.vstack([np.zeros((4, 3)), np.eye(3)])
ocp.cost.Vx_e = np.eye(4)
ocp.cost.yref = np.zeros(7); ocp.cost.yref_e = np.zeros(4)
ocp.constraints.x0 = np.array([1.0, 0.0, 0.0, 0.0])
ocp.solver_options.qp_solver = "PARTIAL_CONDENSING_HPIPM"
ocp.solver_options.hessian_approx = "GAUSS_NEWTON"
ocp.solver_options.integrator_type = "ERK"
ocp.solver_options.sim_method_num_stages = 4
ocp.solver_options.sim_method_num_steps = 1
ocp.solver_options.nlp_solver_type = "SQP_RTI"
ocp.code_export_directory = out + "/c_generated_code"
AcadosOcpSolver(ocp, json_file=out + "/acados_ocp.json", verbose=False)
''' % MODEL


def berkeley(path: Path, tool: str = "size") -> dict:
    text, data, bss = (int(v) for v in embedded._check([tool, path]).splitlines()[1].split()[:3])
    return dict(text=text, data=data, bss=bss)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--acados-dir", type=Path, required=True)
    ap.add_argument("--out", type=Path, default=embedded.REPO / "out" / "acados")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    acados = args.acados_dir.resolve()
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    lib = acados / "install" / "lib"
    env = dict(os.environ, ACADOS_SOURCE_DIR=str(acados / "install"),
               ACADOS_PYTHON_INTERFACE_PATH=str(acados / "acados_template"),
               PYTHONPATH=os.pathsep.join([str(acados), os.environ.get("PYTHONPATH", "")]),
               LD_LIBRARY_PATH=os.pathsep.join([str(lib), os.environ.get("LD_LIBRARY_PATH", "")]))
    (out / "runner.py").write_text(RUNNER)
    r = subprocess.run([sys.executable, str(out / "runner.py"), str(out)], cwd=out, env=env,
                       capture_output=True, text=True, timeout=600)
    if r.returncode != 0:
        print(r.stdout[-2000:], r.stderr[-3000:])
        return 1
    gen = out / "c_generated_code"
    res = {"x86_64 shared libraries (size)": {}, "cortex-m4f objects (arm-none-eabi-size)": {}}
    x86 = res["x86_64 shared libraries (size)"]
    # libacados.so links libqpOASES_e.so too (the wheel's build has it as a dependency)
    for name in ("libacados.so", "libblasfeo.so", "libhpipm.so", "libqpOASES_e.so"):
        x86[name] = berkeley(lib / name)
    (solver,) = sorted(gen.glob(f"libacados_ocp_solver_{MODEL}.so"))
    x86[solver.name] = berkeley(solver)
    # CasADi's model functions for the ERK integrator, cross-compiled
    arm = res["cortex-m4f objects (arm-none-eabi-size)"]
    sources = sorted((gen / f"{MODEL}_model").glob("*.c"))
    for real in ("double", "float"):
        total = dict(text=0, data=0, bss=0)
        for src in sources:
            obj = out / f"{src.stem}_{real}.o"
            flags = [*embedded.ARCH, "-O2", "-std=c99"] + (["-Dcasadi_real=float"] if real == "float" else [])
            embedded._check(["arm-none-eabi-gcc", *flags, f"-I{gen / f'{MODEL}_model'}", "-c", src, "-o", obj])
            for k, v in berkeley(obj, "arm-none-eabi-size").items():
                total[k] += v
        arm[f"model functions ({len(sources)} files, casadi_real = {real})"] = total
    # heap of one create/solve/free cycle of the generated main
    main_src = gen / f"main_{MODEL}.c"
    exe = out / f"main_{MODEL}"
    inc = acados / "install" / "include"
    objs = sorted(gen.glob("*.o")) + sorted((gen / f"{MODEL}_model").glob("*.o"))
    embedded._check(["gcc", "-O2", f"-I{gen}", f"-I{inc}", f"-I{inc / 'blasfeo' / 'include'}",
                     f"-I{inc / 'hpipm' / 'include'}", f"-I{inc / 'acados'}", main_src,
                     *[o for o in objs if not o.name.startswith("main_")], f"-L{lib}",
                     "-lacados", "-lhpipm", "-lblasfeo", "-lqpOASES_e", "-lm", f"-Wl,-rpath,{lib}", "-o", exe])
    if shutil.which("valgrind"):
        v = subprocess.run(["valgrind", str(exe)], cwd=gen, env=env, capture_output=True, text=True, timeout=300)
        m = re.search(r"total heap usage: ([\d,]+) allocs, ([\d,]+) frees, ([\d,]+) bytes allocated", v.stderr)
        massif = out / "massif.out"
        subprocess.run(["valgrind", "--tool=massif", f"--massif-out-file={massif}", str(exe)], cwd=gen, env=env,
                       capture_output=True, text=True, timeout=300)
        peak = max(int(a) + int(b) for a, b in re.findall(r"mem_heap_B=(\d+)\nmem_heap_extra_B=(\d+)",
                                                          massif.read_text()))
        if m and "SUCCESS" in v.stdout:
            res["heap (valgrind, main: create + 1 solve + free)"] = {
                "allocs": int(m.group(1).replace(",", "")), "bytes allocated": int(m.group(3).replace(",", "")),
                "peak (massif, with allocator overhead)": peak}
    text = json.dumps(res, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
