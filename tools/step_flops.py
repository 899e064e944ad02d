"""The worst-case step against the steps actually taken: for each spec, compile's bound
(`<NAME>_STEP_FLOPS_MAX`, ir/cost.py) and the operations the interpreter counts
(`interp.counting`, the same convention) at every step of the closed loop of `gdnmpc-gen
simulate` (validation.initial_state or validate's first seeded start, validation.duration,
the exact plant), checked step by step: the first step (and any while the controller has
not started) against the cold bound, the others against the warm one.

Usage: python tools/step_flops.py [--duration S] [SPEC ...]   (default: specs/*.yaml; exit 1
if any step exceeds its bound). tests/test_cost.py runs it on a shortened loop.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


@dataclass
class Counted:
    name: str
    algorithm: str
    warm: int                # the bounds
    cold: int
    bound: int
    counts: list             # operations counted per step
    limits: list             # the bound each step is held to (cold or warm)

    @property
    def ratio(self) -> float:
        """Largest counted / bound over the steps (the bound each step is held to)."""
        return max(c / b for c, b in zip(self.counts, self.limits))

    @property
    def ratio_max(self) -> float:
        """Largest counted / STEP_FLOPS_MAX."""
        return max(self.counts) / self.bound

    @property
    def ok(self) -> bool:
        return all(c <= b for c, b in zip(self.counts, self.limits)) and max(self.counts) <= self.bound

    def line(self) -> str:
        warm = [c for c, b in zip(self.counts, self.limits) if b == self.warm and self.warm != self.cold]
        extra = f", warm steps <= {max(warm):,}" if warm else ""
        return (f"{'ok  ' if self.ok else 'FAIL'} {self.name:<22} {self.algorithm:<10} STEP_FLOPS_MAX "
                f"{self.bound:>13,} (warm {self.warm:,}); counted over {len(self.counts)} steps: "
                f"largest {max(self.counts):,}{extra}; largest counted/bound {self.ratio:.3g} "
                f"(of STEP_FLOPS_MAX {self.ratio_max:.3g})")


def count_closed_loop(spec, duration: float | None = None) -> Counted:
    """The closed loop on the interpreter's controller, counting every step."""
    from gdnmpc_gen import interp, program as program_mod, simulate
    from gdnmpc_gen.ir import cost
    from gdnmpc_gen.spec import load_spec
    from gdnmpc_gen.validate.reference import plant_integrator, quiet_stderr

    model = load_spec(spec)
    P = program_mod.build(model)
    sf = cost.step_flops(P)
    sc, system = simulate.scenario(model.at(), duration=duration)
    plant = plant_integrator(system, sc.Ts)
    newton = P.algorithm == "newton"
    preview = newton and sc.varies and any(p.name == "controller_step_preview" for p in P.procedures)
    lam0 = None
    if not newton:   # Algorithm 1 on the reference, as simulate's closed loop starts
        code, lam, _ = interp.offline_init(P, sc.reference(0.0), sc.reference(sc.Ts))
        lam0 = lam if code >= 0 and lam is not None and np.all(np.isfinite(lam)) else None
    ctl = interp.Controller(P, lam0)
    offsets = [j * float(P.horizon) / int(P.intervals) for j in range(int(P.intervals) + 1)] if preview else []
    x, counts, limits = sc.x0.copy(), [], []
    u_hold = np.zeros(system.m)
    for k in range(sc.steps):
        t = k * sc.Ts
        cold = newton and not ctl.state.get("started")
        with interp.counting() as n:
            if preview:
                code, u = ctl.step_preview(x, np.array([sc.reference(t + o) for o in offsets]).reshape(-1))
            else:
                code, u = ctl.step(x, sc.reference(t))
        counts.append(n[0])
        limits.append(sf.cold if cold else sf.warm)
        if code >= 0 and u is not None and np.all(np.isfinite(u)):
            u_hold = np.asarray(u, dtype=float)
        try:
            with quiet_stderr():
                x = plant(x, u_hold)
        except RuntimeError:
            break
        if not np.all(np.isfinite(x)):
            break
    return Counted(P.name, P.algorithm, sf.warm, sf.cold, sf.max, counts, limits)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("specs", nargs="*", type=Path)
    ap.add_argument("--duration", type=float, default=None, help="seconds (default validation.duration)")
    args = ap.parse_args(argv)
    specs = args.specs or sorted((REPO / "specs").glob("*.yaml"))
    bad = 0
    for spec in specs:
        t0 = time.perf_counter()
        r = count_closed_loop(spec, args.duration)
        bad += not r.ok
        print(f"{r.line()}  [{time.perf_counter() - t0:.0f} s]", flush=True)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    sys.exit(main())
