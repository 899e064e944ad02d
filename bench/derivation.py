"""Derivation time and IR size against N, M and the number of states.

    .venv/bin/python bench/derivation.py            (or: make bench)

Prints one table row per case: wall time of spec -> IR (taylor, pmp, series, program),
IR statements (code size, independent of M) and flops of one series evaluation (O(M^2)).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gdnmpc_gen import ir, program  # noqa: E402
from gdnmpc_gen.spec import load_spec_text  # noqa: E402


def _with(text: str, N: int | None = None, M: int | None = None) -> str:
    out = []
    section = None
    for line in text.splitlines():
        if line and not line.startswith(" "):
            section = line.split(":")[0]
        if N is not None and section == "expansion" and line.strip().startswith("order:"):
            line = f"  order: {N}"
        if M is not None and section == "series" and line.strip().startswith("order:"):
            line = f"  order: {M}"
        out.append(line)
    return "\n".join(out) + "\n"


def chain(n_links: int, N: int, M: int) -> str:
    """n coupled damped pendulums, one torque each: 2 n states."""
    states = [f"th{i}" for i in range(n_links)] + [f"om{i}" for i in range(n_links)]
    f = [f"om{i}" for i in range(n_links)]
    for i in range(n_links):
        left = f"th{i - 1}" if i > 0 else "0"
        right = f"th{i + 1}" if i < n_links - 1 else "0"
        f.append(f"-g*sin(th{i}) - b*om{i} + k*({left} - 2*th{i} + {right}) + tau{i}")
    return (f"name: chain{n_links}\nstates: [{', '.join(states)}]\n"
            f"inputs: [{', '.join(f'tau{i}' for i in range(n_links))}]\n"
            "parameters: {g: 9.81, b: 0.2, k: 2.0}\n"
            "dynamics:\n  f: [" + ", ".join(f'"{e}"' for e in f) + "]\n"
            f"cost:\n  Q: [{', '.join(['1'] * 2 * n_links)}]\n  R: [{', '.join(['1'] * n_links)}]\n"
            f"expansion:\n  order: {N}\nseries:\n  order: {M}\n"
            "controller:\n  sample_time: 0.01\n  step_size: 10\n")


def measure(label: str, text: str) -> None:
    t0 = time.perf_counter()
    model = load_spec_text(text, f"{label}.yaml")
    P = program.build(model)
    dt = time.perf_counter() - t0
    scalar = sum(ir.size(k) for k in P.kernels)
    step = ir.flops(P.kernel("descent")) + ir.flops(P.kernel("control"))
    print(f"{label:<22} n={P.nx:<3} m={P.nu:<3} N={P.taylor_order:<2} M={P.series_order:<3} "
          f"{dt:7.2f} s  series stmts {ir.size(P.series):5d}  series flops {ir.flops(P.series):8d}  "
          f"scalar stmts {scalar:5d}  step flops {step:5d}")


def main() -> None:
    quad = (ROOT / "specs" / "quadrotor_attitude.yaml").read_text()
    q12 = (ROOT / "bench" / "specs" / "quadrotor12.yaml").read_text()
    print("# quadrotor attitude (paper section IV) against M")
    for M in (2, 4, 8, 16, 32):
        measure("quadrotor_attitude", _with(quad, M=M))
    print("# 12-state quadrotor against N and M")
    for N in (1, 2, 3, 4):
        measure("quadrotor12", _with(q12, N=N, M=10))
    for M in (5, 10, 20, 40):
        measure("quadrotor12", _with(q12, N=3, M=M))
    print("# coupled pendulum chains against the number of states (N = 3, M = 8)")
    for links in (1, 2, 4, 8, 16):
        measure(f"chain{links}", chain(links, 3, 8))


if __name__ == "__main__":
    main()
