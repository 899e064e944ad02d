"""The worst-case step against the steps actually taken: for each spec, compile's bound
(`<NAME>_STEP_FLOPS_MAX`, ir/cost.py) and the operations the interpreter counts
(`interp.counting`, the same convention) at every step of the closed loop of `gdnmpc-gen
simulate` (validation.initial_state or validate's first seeded start, validation.duration,
the exact plant; with --validate-starts from every start of validate's closed loop in
turn), checked step by step: the first step (and any while the controller has
not started) against the cold bound, the others against the warm one.

Usage: python tools/step_flops.py [--duration S] [--validate-starts] [SPEC ...]   (default: specs/*.yaml; exit 1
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
    starts: int = 1          # closed loops run (their steps in one list)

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
                f"{self.bound:>13,} (warm {self.warm:,}); counted over {len(self.counts)} steps "
                f"({self.starts} start{'s' if self.starts > 1 else ''}): "
                f"largest {max(self.counts):,}{extra}; largest counted/bound {self.ratio:.3g} "
                f"(of STEP_FLOPS_MAX {self.ratio_max:.3g})")


def validate_starts(model, sc) -> list:
    """validate's closed-loop starts (validate/context.py closed_loop_starts): validation.
    initial_state, then validation.starts seeded states off x_ref(0)."""
    v = model.validation
    rng = np.random.default_rng([v.seed, 7])
    radius = np.array(v.radius, dtype=float)
    r0 = sc.reference(0.0)
    out = [np.array(v.initial_state, dtype=float)] if v.initial_state is not None else []
    for _ in range(int(v.starts)):
        s = rng.uniform(0.5, 1.0, r0.size) * rng.choice([-1.0, 1.0], r0.size)
        x0 = r0 + radius * s
        out.append(x0 * (np.linalg.norm(r0) / np.linalg.norm(x0)) if sc.on_sphere else x0)
    return out


def count_closed_loop(spec, duration: float | None = None, all_starts: bool = False) -> Counted:
    """The closed loop on the interpreter's controller, counting every step: from
    simulate's start, or (`all_starts`) from each of validate's in turn, one list."""
    from gdnmpc_gen import interp, program as program_mod, simulate
    from gdnmpc_gen.ir import cost
    from gdnmpc_gen.spec import load_spec
    from gdnmpc_gen.validate.reference import plant_integrator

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
    offsets = [j * float(P.horizon) / int(P.intervals) for j in range(int(P.intervals) + 1)] if preview else []
    counts, limits = [], []
    starts = validate_starts(model, sc) if all_starts else [sc.x0]
    for x0 in starts:
        _loop(P, sf, sc, plant, system, lam0, preview, offsets, np.array(x0, dtype=float), counts, limits)
    return Counted(P.name, P.algorithm, sf.warm, sf.cold, sf.max, counts, limits, len(starts))


def _loop(P, sf, sc, plant, system, lam0, preview, offsets, x, counts, limits) -> None:
    from gdnmpc_gen import interp
    from gdnmpc_gen.validate.reference import quiet_stderr

    newton = P.algorithm == "newton"
    ctl = interp.Controller(P, lam0)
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("specs", nargs="*", type=Path)
    ap.add_argument("--duration", type=float, default=None, help="seconds (default validation.duration)")
    ap.add_argument("--validate-starts", action="store_true",
                    help="every start of validate's closed loop (validation.initial_state and seeded starts)")
    args = ap.parse_args(argv)
    specs = args.specs or sorted((REPO / "specs").glob("*.yaml"))
    bad = 0
    for spec in specs:
        t0 = time.perf_counter()
        r = count_closed_loop(spec, args.duration, args.validate_starts)
        bad += not r.ok
        print(f"{r.line()}  [{time.perf_counter() - t0:.0f} s]", flush=True)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    sys.exit(main())
