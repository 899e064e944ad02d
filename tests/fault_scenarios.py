"""Fault-injection closed loops (issue 11, docs/limits.md): the generated controller on the
exact plant while the measurement, the plant or the actuator misbehaves, then recovers.

A scenario starts in steady tracking (lam0 chosen so that u = -R^-1 G~^T lam0 is the
feed-forward input of the reference), runs `T_END` seconds and injects one fault in
[t_fault, t_fault + duration). The controller is driven like firmware would: a step that
returns an error code (a NaN measurement) leaves the controller unchanged and the
application holds the last good input. Recovery time: from the end of the fault until the
tracking error stays below the band for the rest of the run (None: never).

`run(gen, plant, case, backend)` runs one case on the Python module or the C library
(ctypes) and returns every sample; `table(...)` the recovery times.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from limits_util import flow, roll_quaternion


@dataclass(frozen=True)
class Case:
    name: str
    t_fault: float = 2.0
    duration: float = 0.0
    noise: float = 0.0            # std of additive measurement noise during the fault
    nan: bool = False             # measurement is NaN during the fault (a stuck sensor)
    kick: tuple = ()              # state jump at t_fault (plant-specific)
    disturbance: tuple = ()       # input-side disturbance during the fault (saturates the actuator)
    mismatch: float = 1.0         # plant gain (inertia / mass error) for the whole run
    ref_step: tuple = ()          # reference after t_fault (mismatch shows under a manoeuvre)


@dataclass
class Plant:
    """Exact plant, reference, error measure and band of one spec."""
    name: str
    ref: callable                 # ref(t, case) -> x_ref
    u_ff: np.ndarray              # the input that holds the reference (lam0 is chosen for it)
    step: callable                # step(x, u, Ts, case, active) -> x
    error: callable               # error(x, ref) -> float
    band: float
    kick: callable                # kick(x, case) -> x
    cases: tuple = field(default=())


# --- quaternion attitude (tests/specs/quadrotor_limited.yaml, |rates| <= 2 rad/s) --------

def _quat_step(x, u, Ts, case, active):
    w = np.asarray(u, float) * case.mismatch          # rate loop gain off by the mismatch
    if active and case.disturbance:
        w = w + np.asarray(case.disturbance, float)
    return flow(x, w, Ts)


def _quat_error(x, ref):
    """Rotation angle between the attitude and the reference, rad."""
    return 2.0 * math.acos(min(1.0, abs(float(np.dot(x, ref))) / float(np.linalg.norm(x))))


def _quat_kick(x, case):
    angle = case.kick[0]
    Ts = 1e-3
    return flow(x, (angle / Ts, 0.0, 0.0), Ts)         # the demo's roll kick


ROLL_RATE = 0.4     # rad/s: the reference rolls at a constant rate (feed-forward p = 0.4)

QUAT = Plant(
    name="quaternion", ref=lambda t, case: roll_quaternion(0.3 + ROLL_RATE * t),
    u_ff=np.array([ROLL_RATE, 0.0, 0.0]),
    step=_quat_step, error=_quat_error, band=0.02, kick=_quat_kick,
    cases=(
        Case("measurement noise (std 0.01 per component, 1 s)", duration=1.0, noise=0.01),
        Case("NaN burst (stuck sensor, 0.2 s)", duration=0.2, nan=True),
        Case("20 deg roll kick", kick=(math.radians(20),)),
        Case("saturation 1.5 s (roll disturbance -3 rad/s)", duration=1.5, disturbance=(-3.0, 0.0, 0.0)),
        Case("20 % mismatch (rates x 0.8, from t = 0)", t_fault=0.0, mismatch=0.8),
    ))


# --- coupled tanks (tests/specs/tanks_limited.yaml, pumps 0..3 V) -------------------------

TANK = dict(A=0.001, a1=4.0e-4, a2=5.0e-4, k1=5.0e-4, k2=5.0e-4, g=9.81)


def _tank_rhs(h, u, A, w):
    h1, h2 = max(h[0], 0.0), max(h[1], 0.0)
    q1 = TANK["a1"] * math.sqrt(2 * TANK["g"] * h1)
    q2 = TANK["a2"] * math.sqrt(2 * TANK["g"] * h2)
    return np.array([(TANK["k1"] * u[0] - q1) / A, (TANK["k2"] * u[1] + q1 - q2 - w) / A])


def _tank_step(x, u, Ts, case, active):
    """RK4 with 10 sub-steps (the outflow time constants are about 0.7 s, Ts = 10 ms)."""
    A = TANK["A"] * case.mismatch                       # cross-section (the mass of water) off
    w = case.disturbance[0] if (active and case.disturbance) else 0.0   # extra outflow, m^3/s
    h, dt = np.array(x, float), Ts / 10
    for _ in range(10):
        k1 = _tank_rhs(h, u, A, w)
        k2 = _tank_rhs(h + dt / 2 * k1, u, A, w)
        k3 = _tank_rhs(h + dt / 2 * k2, u, A, w)
        k4 = _tank_rhs(h + dt * k3, u, A, w)
        h = h + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return h


def _tank_error(x, ref):
    return float(np.max(np.abs(np.asarray(x) - ref)))


def _tank_kick(x, case):
    return np.asarray(x, float) + np.asarray(case.kick, float)


def _tank_ref(t, case):
    return np.asarray(case.ref_step if case.ref_step and t >= case.t_fault else (0.55, 0.45), float)


def _tank_u_ff(h1, h2):
    q1 = TANK["a1"] * math.sqrt(2 * TANK["g"] * h1)
    q2 = TANK["a2"] * math.sqrt(2 * TANK["g"] * h2)
    return np.array([q1 / TANK["k1"], (q2 - q1) / TANK["k2"]])


TANKS = Plant(
    name="tanks", ref=_tank_ref, u_ff=_tank_u_ff(0.55, 0.45),
    step=_tank_step, error=_tank_error, band=0.005, kick=_tank_kick,
    cases=(
        Case("measurement noise (std 5 mm, 2 s)", duration=2.0, noise=0.005),
        Case("NaN burst (stuck sensor, 0.5 s) during a 5 cm step", duration=0.5, nan=True, ref_step=(0.60, 0.50)),
        Case("level kick (+10 cm in tank 1)", kick=(0.10, 0.0)),
        Case("saturation 3 s (leak 1.5e-3 m^3/s from tank 2)", duration=3.0, disturbance=(1.5e-3,)),
        Case("5 cm step, exact plant (baseline)", ref_step=(0.60, 0.50)),
        Case("20 % mismatch (A x 1.2) + 5 cm step", mismatch=1.2, ref_step=(0.60, 0.50)),
    ))

PLANTS = {"quaternion": QUAT, "tanks": TANKS}
# spec edits that switch anti-windup off (and rename, so both load side by side)
NAW = {"quaternion": (("  u_max: [2, 2, 2]\n", "  u_max: [2, 2, 2]\n  anti_windup: false\n"),
                      ("name: quadrotor_limited", "name: quadrotor_limited_naw")),
       "tanks": (("  u_max: [3, 3]\n", "  u_max: [3, 3]\n  anti_windup: false\n"),
                 ("name: tanks_limited", "name: tanks_limited_naw"))}
T_END = 10.0


def lam0(gen, plant: Plant, x0) -> np.ndarray:
    """lam with -R^-1 G~^T(x0) lam = u_ff: lam = -G~ (G~^T G~)^-1 R u_ff (the minimum-norm
    one, so nothing in the null space of G~^T)."""
    G = gen.py.G(x0)
    R = np.array(gen.model.R, dtype=float)
    return -G @ np.linalg.solve(G.T @ G, R @ plant.u_ff)


class _PyBackend:
    def __init__(self, mod, lam0):
        self.ctl = mod.Controller(lam0)
        self.mod = mod

    def step(self, x, ref):
        try:
            return 0, self.ctl.step(x, ref)
        except ValueError as e:
            return (-1 if "x_meas" in str(e) else -2), None

    def state(self):
        return {f: np.array(getattr(self.ctl, f), copy=True) for f in ("lam", "x_prev", "u")}


class _CBackend:
    def __init__(self, cmod, lam0):
        self.c = cmod
        self.s = cmod.controller()
        assert cmod.controller_init(self.s, lam0) == 0

    def step(self, x, ref):
        rc, u = self.c.controller_step(self.s, x, ref)
        return rc, (u if rc == 0 else None)

    def state(self):
        return bytes(memoryview(self.s))


def backend(gen, which: str, lam):
    return _PyBackend(gen.py, lam) if which == "python" else _CBackend(gen.c, lam)


def run(gen, plant: Plant, case: Case, which: str, seed: int = 7):
    """One case -> dict(t, x, u, rc, err, recovery, unchanged): unchanged is True when
    every failed step left the controller's state exactly as it was."""
    Ts = gen.py.SAMPLE_TIME
    n = int(round(T_END / Ts))
    k0, k1 = int(round(case.t_fault / Ts)), int(round((case.t_fault + case.duration) / Ts))
    rng = np.random.default_rng(seed)
    x = plant.ref(0.0, case)
    b = backend(gen, which, lam0(gen, plant, x))
    u_hold = plant.u_ff.copy()
    xs, us, rcs, errs, meas_log, ref_log = [], [], [], [], [], []
    unchanged = True
    for k in range(n):
        if k == k0 and case.kick:
            x = plant.kick(x, case)
        ref = plant.ref(k * Ts, case)
        active = k0 <= k < k1
        meas = x.copy()
        if active and case.noise:
            meas = meas + rng.normal(scale=case.noise, size=meas.size)
        if active and case.nan:
            meas[:] = np.nan
        meas_log.append(meas)
        ref_log.append(ref)
        before = b.state()
        rc, u = b.step(meas, ref)
        if rc == 0:
            u_hold = np.array(u, dtype=float)
        else:
            after = b.state()
            same = before == after if isinstance(before, bytes) else all(
                np.array_equal(before[f], after[f]) for f in before)
            unchanged = unchanged and same
        x = plant.step(x, u_hold, Ts, case, active)
        xs.append(x.copy())
        us.append(u_hold.copy())
        rcs.append(rc)
        errs.append(plant.error(x, ref))
    errs = np.array(errs)
    t = Ts * np.arange(1, n + 1)
    end = max(k0, k1)
    above = np.nonzero(errs[end:] > plant.band)[0]
    if len(above) == 0:
        rec = 0.0
    elif above[-1] == len(errs) - end - 1:
        rec = None                                       # still outside the band at the end
    else:
        rec = float(t[end + above[-1] + 1] - t[end - 1] if end else t[above[-1] + 1])
    return dict(t=t, x=np.array(xs), u=np.array(us), rc=np.array(rcs), err=errs, recovery=rec,
                meas=np.array(meas_log), refs=np.array(ref_log), k0=k0, k1=k1,
                unchanged=unchanged, peak=float(np.max(errs[k0:])) if k0 < n else 0.0)


def saturated(plant: Plant, u) -> np.ndarray:
    """Samples with some input at a bound."""
    u = np.asarray(u)
    if plant is QUAT:
        return np.any(np.abs(u) >= 2.0, axis=1)
    return np.any((u <= 0.0) | (u >= 3.0), axis=1)


def table(gens: dict, gens_naw: dict) -> list[dict]:
    """Every case of both plants, Python and C; gens/gens_naw: plant name -> Generated."""
    rows = []
    for name, plant in PLANTS.items():
        for case in plant.cases:
            py, c = run(gens[name], plant, case, "python"), run(gens[name], plant, case, "c")
            row = dict(plant=name, case=case.name, peak=py["peak"], recovery=py["recovery"],
                       recovery_c=c["recovery"], errors=int(np.sum(py["rc"] != 0)),
                       errors_c=int(np.sum(c["rc"] != 0)),
                       same=bool(np.array_equal(py["x"], c["x"]) and np.array_equal(py["u"], c["u"])),
                       unchanged=py["unchanged"] and c["unchanged"],
                       saturated=float(np.mean(saturated(plant, py["u"]))) * T_END, naw=None)
            if case.disturbance:
                row["naw"] = run(gens_naw[name], plant, case, "python")["recovery"]
            rows.append(row)
    return rows


def markdown(rows) -> str:
    def s(v):
        return "never" if v is None else f"{v:.2f}"
    out = ["| plant | fault | peak error | recovery (s) | without anti-windup | failed steps | in saturation (s) | C = Python |",
           "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        unit = "rad" if r["plant"] == "quaternion" else "m"
        out.append(f"| {r['plant']} | {r['case']} | {r['peak']:.4f} {unit} | {s(r['recovery'])} | "
                   f"{s(r['naw']) if r['naw'] is not None or 'saturation' in r['case'] else '-'} | "
                   f"{r['errors']} | {r['saturated']:.2f} | {'yes' if r['same'] and r['recovery'] == r['recovery_c'] else 'NO'} |")
    return "\n".join(out)


if __name__ == "__main__":   # prints the table of docs/limits.md
    import tempfile
    from pathlib import Path

    from limits_util import compile_spec

    class _Tmp:
        base = Path(tempfile.mkdtemp())

        def mktemp(self, name):
            return Path(tempfile.mkdtemp(prefix=name, dir=self.base))

    t = _Tmp()
    gens = {"quaternion": compile_spec(t, "quadrotor_limited"), "tanks": compile_spec(t, "tanks_limited")}
    naw = {"quaternion": compile_spec(t, "quadrotor_limited", NAW["quaternion"]),
           "tanks": compile_spec(t, "tanks_limited", NAW["tanks"])}
    print(markdown(table(gens, naw)))
