"""`gdnmpc-gen simulate`: the generated controller in closed loop on the exact model.

The spec is compiled (into a temporary directory, or into `-o DIR`), the generated C is
built and loaded through ctypes (`--c`, the default) or the generated Python module is
imported (`--python`), and the controller is run against the exact plant of `validate`
(validate/reference.py: the spec's own expression ASTs folded into CasADi, cvodes at
1e-12, the input held over each sample). The scenario defaults to the spec's
`validation` section, as `validate`'s closed loop takes it:

* reference: `validation.reference` (x_ref(t), expressions of t and parameters), else
  the equilibrium nearest x-bar, held;
* start: `validation.initial_state`, else validate's first seeded start
  x_ref(0) + s radius (|s_i| in [0.5, 1], random signs from `validation.seed`; projected
  onto the sphere |x| = |x_ref(0)| for a norm-preserving model, the unit quaternion);
* duration: `validation.duration`;
* lam0 (algorithms simplified and series): Algorithm 1 (`offline_init`) from x_ref(0)
  to x_ref(Ts), as validate starts; newton starts from its own cold start.

Algorithm newton takes the preview form (`controller_step_preview`, the reference at the
INTERVALS + 1 sub-interval nodes t + j HORIZON / INTERVALS; single and multiple
shooting alike) when the reference depends on t, else `controller_step` with x_ref(t). A step that returns a negative code (failure: the
controller's state is unchanged) holds the previous input (zero before the first), as an
embedded loop would; code 1 (newton did not converge: its best iterate's input) is
applied and counted separately. A non-finite state or a failed plant integration stops
the run. Exit codes as validate's: 0 ok, 1 the run failed (a negative code, a non-finite
state), 2 a bad spec or option (raised as GdnmpcError, turned into 2 by the CLI).
"""

from __future__ import annotations

import csv
import math
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .errors import GdnmpcError

__all__ = ["SimulateError", "Scenario", "Run", "scenario", "run", "summary", "write_csv",
           "write_plot", "command", "parse_vector", "parse_reference", "parse_disturbance"]

#: runs expected to take longer than this (seconds) show a progress bar on stderr
PROGRESS_AFTER = 1.0


class SimulateError(GdnmpcError):
    """A bad option or scenario; the message names the option."""


# --------------------------------------------------------------------------------------
# option parsing (never evaluates Python: expressions go through the spec's parser)

def _split_top(text: str) -> list[str]:
    """Split on the commas outside parentheses (atan2(a, b) stays one item)."""
    out, depth, cur = [], 0, []
    for ch in text:
        if ch == "(":
            depth += 1
        elif ch == ")":
            depth -= 1
        if ch == "," and depth == 0:
            out.append("".join(cur))
            cur = []
        else:
            cur.append(ch)
    out.append("".join(cur))
    return [s.strip() for s in out]


def parse_vector(text: str, n: int, option: str, what: str = "numbers") -> np.ndarray:
    """n comma-separated finite numbers."""
    items = _split_top(text)
    if len(items) != n:
        raise SimulateError(f"{option}: expected {n} comma-separated {what}, got {len(items)} ({text!r})")
    vals = []
    for i, s in enumerate(items):
        try:
            v = float(s)
        except ValueError:
            raise SimulateError(f"{option}: item {i + 1} ({s!r}) is not a number") from None
        if not math.isfinite(v):
            raise SimulateError(f"{option}: item {i + 1} ({s!r}) is not finite")
        vals.append(v)
    return np.array(vals, dtype=float)


def parse_reference(text: str, model) -> tuple:
    """n expressions of t and the spec's parameters, as expression ASTs."""
    from . import expr
    items = _split_top(text)
    if len(items) != model.nx:
        raise SimulateError(f"--reference: expected {model.nx} comma-separated expressions (one per state "
                            f"{', '.join(model.states)}), got {len(items)}")
    allowed = set(dict(model.parameters)) | {"t"}
    asts = []
    for i, s in enumerate(items):
        try:
            ast = expr.parse(s)
        except expr.ExprError as e:
            raise SimulateError(f"--reference: item {i + 1} ({s!r}): {e}") from None
        bad = sorted(expr.names(ast) - allowed)
        if bad:
            raise SimulateError(f"--reference: item {i + 1} ({s!r}) uses {', '.join(bad)}: only t and the "
                                f"parameters ({', '.join(sorted(allowed - {'t'})) or 'none'}) are allowed")
        asts.append(ast)
    return tuple(asts)


def parse_disturbance(text: str, n: int, duration: float) -> tuple[float, np.ndarray]:
    """'T:D1,...,Dn': at time T the state jumps by D."""
    if ":" not in text:
        raise SimulateError(f"--disturbance: {text!r} is not T:D1,...,D{n} (a time in seconds, a colon, "
                            f"{n} state increments)")
    t_s, d_s = text.split(":", 1)
    try:
        t = float(t_s)
    except ValueError:
        raise SimulateError(f"--disturbance: the time {t_s.strip()!r} is not a number") from None
    if not (math.isfinite(t) and 0.0 <= t < duration):
        raise SimulateError(f"--disturbance: the time {t:g} s is outside the run [0, {duration:g}) s")
    return t, parse_vector(d_s, n, "--disturbance", "state increments")


# --------------------------------------------------------------------------------------
# the scenario

@dataclass
class Scenario:
    x0: np.ndarray
    reference: Callable[[float], np.ndarray]
    varies: bool                        # the reference depends on t
    duration: float
    steps: int
    Ts: float
    disturbances: list[tuple[int, np.ndarray]] = field(default_factory=list)  # (sample, dx)
    on_sphere: bool = False
    kind: str = ""                      # where the reference came from
    start: str = ""                     # where x0 came from


def scenario(model, *, x0=None, reference=None, duration=None, disturbances=()) -> tuple[Scenario, object]:
    """The closed-loop scenario of a loaded model and the option strings (None: the
    spec's `validation` section); returns it with the exact reference.System."""
    import casadi as ca

    from .validate.checks import equilibrium
    from .validate.reference import System, fold

    system = System.from_model(model)
    v = model.validation
    Ts = float(model.controller.sample_time)
    D = float(v.duration) if duration is None else float(duration)
    if not (math.isfinite(D) and D > 0):
        raise SimulateError(f"--duration: must be a positive number of seconds, got {duration}")
    steps = max(1, int(round(D / Ts)))
    t = ca.SX.sym("t")
    env = {"t": t}
    env.update({k: float(val) for k, val in dict(model.parameters).items()})
    if reference is not None:
        asts, kind = parse_reference(reference, model), "--reference"
    elif v.reference is not None:
        asts, kind = v.reference, "validation.reference"
    else:
        asts, kind = None, ""
    if asts is not None:
        ref_expr = ca.vertcat(*[ca.SX(fold(a, env)) for a in asts])
    else:
        x_bar = np.array([float(val) for val in model.x_bar], dtype=float)
        x_e, _, miss = equilibrium(system, x_bar)
        if miss > 1e-8:
            raise SimulateError(f"no validation.reference and no equilibrium near x-bar (residual {miss:.3g}): "
                                "give --reference")
        ref_expr = ca.SX(ca.DM(x_e)) + 0 * t
        kind = "the equilibrium nearest x-bar (no validation.reference)"
    fun = ca.Function("x_ref", [t], [ref_expr])
    varies = bool(ca.depends_on(ref_expr, t))

    def ref(tt: float) -> np.ndarray:
        return np.array(fun(float(tt))).reshape(system.n)

    # a norm-preserving model (the unit quaternion): starts and kicks stay on the sphere,
    # detected as validate detects it (the same probe points)
    radius = np.array(v.radius, dtype=float)
    x_bar = np.array([float(val) for val in model.x_bar], dtype=float)
    probe = x_bar + radius * np.random.default_rng(v.seed).uniform(-1, 1, (8, system.n))
    on_sphere = bool(np.linalg.norm(x_bar) > 0 and system.preserves_norm(probe))
    r0 = ref(0.0)
    if x0 is not None:
        start, where = parse_vector(x0, system.n, "--x0"), "--x0"
    elif v.initial_state is not None:
        start, where = np.array(v.initial_state, dtype=float), "validation.initial_state"
    else:  # validate's first seeded start (checks.Context.closed_loop_starts)
        rng = np.random.default_rng([v.seed, 7])
        s = rng.uniform(0.5, 1.0, system.n) * rng.choice([-1.0, 1.0], system.n)
        start = r0 + radius * s
        if on_sphere:
            start = start * (np.linalg.norm(r0) / np.linalg.norm(start))
        where = "validate's first seeded start x_ref(0) + s radius"
    dist = []
    for d in disturbances:
        td, dx = parse_disturbance(d, system.n, D)
        dist.append((int(round(td / Ts)), dx))
    return Scenario(x0=np.asarray(start, dtype=float), reference=ref, varies=varies, duration=D,
                    steps=steps, Ts=Ts, disturbances=dist, on_sphere=on_sphere, kind=kind,
                    start=where), system


# --------------------------------------------------------------------------------------
# the controllers, one interface: step(x, t) -> (code, u, seconds)

class _Controller:
    def __init__(self, backend: str, py, cm, sc: Scenario):
        self.backend, self.py, self.cm, self.sc = backend, py, cm, sc
        self.newton = py.ALGORITHM == "newton"
        self.preview = self.newton and sc.varies
        if self.preview:
            K = int(py.INTERVALS)
            self.offsets = [j * float(py.HORIZON) / K for j in range(K + 1)]
        lam0 = None
        if not self.newton:  # Algorithm 1 on the reference, as validate's closed loop starts
            lam0 = self._offline_init(sc.reference(0.0), sc.reference(sc.Ts))
        if backend == "c":
            self.c = cm.controller()
            if cm.controller_init(self.c, lam0) != 0:
                raise SimulateError("the generated C controller_init rejected lam0")
        else:
            self.ctl = py.Controller(lam0)

    def _offline_init(self, x0, target):
        if self.backend == "c":
            rc, lam = self.cm.offline_init(x0, target)
            lam = np.asarray(lam, dtype=float)
            return lam if rc >= 0 and np.all(np.isfinite(lam)) else None
        try:
            lam = np.asarray(self.py.offline_init(x0, target), dtype=float)
        except RuntimeError as e:   # NotConverged: its last finite iterate
            lam = np.asarray(getattr(e, "lam", np.full(self.py.NX, np.nan)), dtype=float)
        return lam if np.all(np.isfinite(lam)) else None

    def step(self, x, t):
        r = (np.array([self.sc.reference(t + o) for o in self.offsets]) if self.preview
             else self.sc.reference(t))
        if self.backend == "c":
            fn = self.cm.controller_step_preview if self.preview else self.cm.controller_step
            t0 = time.perf_counter()
            code, u = fn(self.c, x, r)
            dt = time.perf_counter() - t0
            return int(code), np.asarray(u, dtype=float), dt
        fn = self.ctl.step_preview if self.preview else self.ctl.step
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", self.py.ConvergenceWarning)
            t0 = time.perf_counter()
            failed = 0
            try:
                u = fn(x, r)
            except ValueError as exc:   # the module's StepError carries the code
                u, failed = None, int(getattr(exc, "code", -1))
            dt = time.perf_counter() - t0
        code = failed if u is None else int(self.ctl.status)
        return code, (np.full(self.py.NU, np.nan) if u is None else np.asarray(u, dtype=float)), dt


# --------------------------------------------------------------------------------------
# the closed loop

@dataclass
class Run:
    backend: str
    t: np.ndarray          # (K + 1,) sample times
    xs: np.ndarray         # (K + 1, n) state at each sample (before its disturbance)
    refs: np.ndarray       # (K + 1, n) x_ref at each sample
    us: np.ndarray         # (K, m) input held over [t_k, t_k + Ts)
    codes: np.ndarray      # (K,) the step's return code
    step_s: np.ndarray     # (K,) seconds per controller step
    why: str = ""          # why the run stopped early ("" if it did not)
    preview: bool = False


def run(sc: Scenario, system, py, cm=None, *, backend: str = "c",
        progress: Callable[[int, int], None] | None = None) -> Run:
    """The closed loop; `progress(done, total)` after each step."""
    from .validate.reference import plant_integrator, quiet_stderr
    plant = plant_integrator(system, sc.Ts)
    ctl = _Controller(backend, py, cm, sc)
    kicks = {}
    for k, dx in sc.disturbances:
        kicks[k] = kicks.get(k, 0.0) + dx
    x = sc.x0.copy()
    xs, refs, us, codes, dts = [x.copy()], [sc.reference(0.0)], [], [], []
    u_hold = np.zeros(system.m)
    why = ""
    for k in range(sc.steps):
        t = k * sc.Ts
        if k in kicks:
            norm = np.linalg.norm(x)
            x = x + kicks[k]
            if sc.on_sphere:
                x = x * (norm / np.linalg.norm(x))
        code, u, dt = ctl.step(x, t)
        if code >= 0 and np.all(np.isfinite(u)):
            u_hold = u
        elif code >= 0:
            code = -2   # a non-finite input the controller did not report
        us.append(u_hold.copy())
        codes.append(code)
        dts.append(dt)
        try:
            with quiet_stderr():
                x = plant(x, u_hold)
        except RuntimeError:
            why = f"the plant integration failed at t = {t:.6g} s (the state ran away)"
            break
        xs.append(x.copy())
        refs.append(sc.reference((k + 1) * sc.Ts))
        if progress is not None:
            progress(k + 1, sc.steps)
        if not np.all(np.isfinite(x)):
            why = f"the state is not finite at t = {(k + 1) * sc.Ts:.6g} s"
            break
    K = len(us)
    return Run(backend=backend, t=sc.Ts * np.arange(len(xs)), xs=np.array(xs), refs=np.array(refs),
               us=np.array(us).reshape(K, system.m), codes=np.array(codes, dtype=int),
               step_s=np.array(dts), why=why, preview=ctl.preview)


def failed(r: Run) -> bool:
    return bool(r.why) or bool(np.any(r.codes < 0))


# --------------------------------------------------------------------------------------
# the report

def summary(r: Run, model, sc: Scenario, py=None) -> dict:
    """The run's figures (all floats / ints / lists: JSON-ready)."""
    from .validate.limits import bound_figures, input_bounds
    err = np.max(np.abs(r.xs - r.refs), axis=1)
    after = err[1:] if len(err) > 1 else err
    kw = int(np.argmax(after)) + (1 if len(err) > 1 else 0)
    bounds = input_bounds(model)
    out = {
        "backend": r.backend, "steps": int(len(r.us)), "planned_steps": sc.steps, "Ts": sc.Ts,
        "start_error": float(err[0]), "final_error": float(err[-1]), "final_time": float(r.t[-1]),
        "worst_error": float(err[kw]), "worst_error_time": float(r.t[kw]),
        "final_error_per_state": dict(zip(model.states, np.abs(r.xs[-1] - r.refs[-1]).tolist())),
        "max_abs_u": dict(zip(model.inputs, (np.max(np.abs(r.us), axis=0) if len(r.us)
                                             else np.zeros(len(model.inputs))).tolist())),
        "failed_steps": {}, "not_converged": int(np.sum(r.codes == 1)),
        "first_not_converged_time": (float(r.t[int(np.argmax(r.codes == 1))]) if np.any(r.codes == 1) else None),
        "step_median_us": float(np.median(r.step_s) * 1e6) if len(r.step_s) else math.nan,
        "step_worst_us": float(np.max(r.step_s) * 1e6) if len(r.step_s) else math.nan,
        "why": r.why, "failed": failed(r), "preview": r.preview,
    }
    for c in sorted(set(r.codes[r.codes < 0].tolist())):
        at = r.t[:len(r.codes)][r.codes == c]
        meaning = getattr(py, "_STEP_CODES", {}).get(c, "") if py is not None else ""
        out["failed_steps"][int(c)] = {"count": int(len(at)), "first_time": float(at[0]), "meaning": meaning}
    if bounds is not None:
        f = bound_figures(r.us, bounds, sc.Ts)
        out["saturation_time_s"] = f["saturation_time_s"]
        out["max_bound_violation"] = f["max_bound_violation"]
        out["u_min"], out["u_max"] = bounds[0].tolist(), bounds[1].tolist()
    return out


def _fmt_vec(d: dict) -> str:
    return ", ".join(f"{k} {v:.4g}" for k, v in d.items())


def print_summary(s: dict, model, sc: Scenario, out=None) -> None:
    out = out or sys.stdout
    p = lambda *a: print(*a, file=out)  # noqa: E731
    who = "C controller (gcc -O2, through ctypes)" if s["backend"] == "c" else "Python controller"
    p(f"{model.name}: algorithm {model.controller.algorithm}, {who}, Ts = {sc.Ts:g} s, "
      f"{s['steps']} of {s['planned_steps']} steps ({sc.duration:g} s) on the exact model (cvodes, input held)")
    form = " (preview form: x_ref at the sub-interval nodes)" if s["preview"] else ""
    p(f"  reference: {sc.kind}{form}")
    p(f"  start: {sc.start} = [" + ", ".join(f"{v:.6g}" for v in sc.x0) + "]")
    for k, dx in sc.disturbances:
        p(f"  disturbance at t = {k * sc.Ts:g} s: x += [" + ", ".join(f"{v:.6g}" for v in dx) + "]")
    p(f"  error |x - x_ref|_inf: start {s['start_error']:.4g}, final {s['final_error']:.4g} "
      f"(t = {s['final_time']:g} s), worst after the start {s['worst_error']:.4g} (t = {s['worst_error_time']:g} s)")
    p(f"  final error per state: {_fmt_vec(s['final_error_per_state'])}")
    p(f"  max |u|: {_fmt_vec(s['max_abs_u'])}")
    if "saturation_time_s" in s:
        p(f"  time in saturation (some input at a bound): {s['saturation_time_s']:.4g} s of {s['steps'] * sc.Ts:g} s; "
          f"largest bound violation {s['max_bound_violation']:.3g}")
    if s["failed_steps"]:
        for c, f in s["failed_steps"].items():
            p(f"  FAILED steps, code {c}{' (' + f['meaning'] + ')' if f['meaning'] else ''}: {f['count']}, "
              f"first at t = {f['first_time']:g} s (the previous input held)")
    else:
        p("  failed steps (negative code): 0")
    if model.controller.algorithm == "newton":
        first = s["first_not_converged_time"]
        p(f"  not converged (code 1, |res| above residual_tolerance; the best iterate's input applied): "
          f"{s['not_converged']}" + (f", first at t = {first:g} s" if first is not None else ""))
    p(f"  step time of the {who}: median {s['step_median_us']:.1f} us, worst {s['step_worst_us']:.1f} us")
    if s["why"]:
        p(f"  STOPPED: {s['why']}")
    p("  result: " + ("FAILED" if s["failed"] else "ok"))


def write_csv(path, r: Run, model) -> Path:
    """One row per sample: t, the states, their references, the inputs held from t, the
    step's code (the last row, the final state, has no input and no code)."""
    path = Path(path)
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["t", *model.states, *[f"{s}_ref" for s in model.states], *model.inputs, "code"])
        for k in range(len(r.xs)):
            row = [repr(float(r.t[k])), *map(repr, r.xs[k].tolist()), *map(repr, r.refs[k].tolist())]
            if k < len(r.us):
                row += [*map(repr, r.us[k].tolist()), str(int(r.codes[k]))]
            else:
                row += [""] * (len(model.inputs) + 1)
            w.writerow(row)
    return path


def write_plot(path, r: Run, model, sc: Scenario) -> Path:
    """States against the reference, inputs (held: steps) against their bounds."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .validate.limits import input_bounds
    n, m = len(model.states), len(model.inputs)
    rows = n + m
    fig, axes = plt.subplots(rows, 1, figsize=(8, 1.9 * rows + 0.6), sharex=True, squeeze=False)
    axes = axes[:, 0]
    for i, s in enumerate(model.states):
        ax = axes[i]
        ax.plot(r.t, r.refs[:, i], ":", color="tab:orange", label="reference")
        ax.plot(r.t, r.xs[:, i], color="tab:blue", label="state")
        ax.set_ylabel(s)
        for k, _ in sc.disturbances:
            ax.axvline(k * sc.Ts, color="0.6", lw=0.8, ls="--")
    axes[0].legend(fontsize=8, loc="best")
    bounds = input_bounds(model)
    for j, name in enumerate(model.inputs):
        ax = axes[n + j]
        if len(r.us):
            ax.step(r.t[:len(r.us)], r.us[:, j], where="post", color="tab:green", label="input (held over Ts)")
        if bounds is not None:
            for b, lab in ((bounds[0][j], "u_min"), (bounds[1][j], "u_max")):
                if math.isfinite(b):
                    ax.axhline(b, color="tab:red", lw=0.9, ls="--", label=lab)
        ax.set_ylabel(name)
        ax.legend(fontsize=8, loc="best")
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(f"{model.name}: {model.controller.algorithm}, {r.backend}, Ts = {sc.Ts:g} s"
                 + ("" if not r.why else " (stopped early)"), fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------------------
# the command

def prepare(spec_path, out_dir=None, *, backend: str = "c", workdir=None):
    """Load, compile and load the generated code: (model, py, cm or None). A compile
    error is a GdnmpcError; a failed C build an EmitError from cbuild."""
    from .compiler import compile_spec
    from .spec import load_spec
    from .validate import load_generated_python
    model = load_spec(spec_path).at()
    tmp = Path(workdir) if workdir is not None else Path(tempfile.mkdtemp(prefix="gdnmpc-simulate-"))
    gen = Path(out_dir) if out_dir is not None else tmp / "gen"
    compile_spec(spec_path, gen)
    py = load_generated_python(gen / "python" / f"{model.name}.py", model.name)
    return model, py, (_build_c(gen, model.name, tmp) if backend == "c" else None)


def _build_c(gen: Path, name: str, tmp: Path):
    from .emit.cbuild import CModule, build_shared
    lib = build_shared(gen / "c", name, workdir=tmp / "build")
    return CModule(lib, gen / "c", name)


def command(spec_path, *, out_dir=None, x0=None, reference=None, duration=None, disturbances=(),
            backend: str = "c", plot=None, csv_file=None, progress: bool = True) -> int:
    """Run the closed loop, print the summary; 0 ok, 1 the run failed. A bad spec or
    option raises GdnmpcError (the CLI exits 2)."""
    from .errors import EmitError
    from .spec import load_spec
    if backend not in ("c", "python"):
        raise SimulateError(f"--c / --python: unknown backend {backend!r}")
    for opt, p, suffix in (("--plot", plot, ".png"), ("--csv", csv_file, None)):
        if p is not None:
            parent = Path(p).resolve().parent
            if not parent.is_dir():
                raise SimulateError(f"{opt}: the directory {parent} does not exist")
            if suffix and Path(p).suffix.lower() != suffix:
                raise SimulateError(f"{opt}: {p} must end in {suffix}")
    # the scenario first: a bad option is reported before minutes of compiling
    model = load_spec(spec_path).at()
    sc, system = scenario(model, x0=x0, reference=reference, duration=duration, disturbances=disturbances)
    with tempfile.TemporaryDirectory(prefix="gdnmpc-simulate-") as tmp:
        model, py, _ = prepare(spec_path, out_dir, backend="python", workdir=tmp)
        gen = Path(out_dir) if out_dir is not None else Path(tmp) / "gen"
        cm = None
        if backend == "c":
            try:
                cm = _build_c(gen, model.name, Path(tmp))
            except (EmitError, OSError) as e:
                first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
                print(f"error: cannot build the generated C: {first} "
                      "(--python runs the generated Python module instead)", file=sys.stderr)
                return 1
        bar = _Progress(sc.steps) if progress else None
        try:
            r = run(sc, system, py, cm, backend=backend, progress=bar)
        finally:
            if bar is not None:
                bar.close()
    s = summary(r, model, sc, py)
    print_summary(s, model, sc)
    if csv_file is not None:
        print(f"wrote {write_csv(csv_file, r, model)}")
    if plot is not None:
        print(f"wrote {write_plot(plot, r, model, sc)}")
    return 1 if s["failed"] else 0


class _Progress:
    """click.progressbar on stderr, shown once a run has taken PROGRESS_AFTER seconds."""

    def __init__(self, total: int):
        self.total, self.start, self.bar, self.done = total, time.perf_counter(), None, 0

    def __call__(self, done: int, total: int) -> None:
        if self.bar is None:
            if time.perf_counter() - self.start < PROGRESS_AFTER or done >= total:
                self.done = done
                return
            import click
            self.bar = click.progressbar(length=total, label="simulating", file=sys.stderr,
                                         show_eta=True, show_percent=True)
            self.bar.__enter__()
        self.bar.update(done - self.done)
        self.done = done

    def close(self) -> None:
        if self.bar is not None:
            self.bar.__exit__(None, None, None)
            self.bar = None
