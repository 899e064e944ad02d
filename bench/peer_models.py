"""Peer models as a user would run them: GRAMPC's 2D crane and VTOL, AutoGenU's pendubot
(tests/specs/{crane_grampc,pendubot_autogenu,vtol_grampc}.yaml), compiled to /tmp/<name>,
the generated C (-O2, double) in closed loop on the EXACT model (CasADi cvodes, input
held over each sample) through ctypes.

    .venv/bin/python bench/peer_models.py [--only NAME] [--json] [--out DIR]

For each case: failed steps (controller_step returning non-zero: 1 NOT_CONVERGED under
the issue-16 contract, "of -" the negative codes alone), the final and the worst max_i |x_i - x_ref_i(t)| (the worst over
the whole run and over its last 20 %), the peak |u|, the median and largest per-sample
|res|^2 (the controller's `residual` field after the sample's Newton iterations), and the
wall time per step. A spec is compiled again only when /tmp/<name>/manifest.json does not
carry its SHA-256. The circle row uses the preview form (controller_step_preview, the
reference at the K + 1 sub-interval nodes t + j T / K).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import re
import sys
import time
from pathlib import Path

import casadi as ca
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gdnmpc_gen import compiler  # noqa: E402
from gdnmpc_gen.emit import cbuild  # noqa: E402
from gdnmpc_gen.spec import load_spec  # noqa: E402
from gdnmpc_gen.validate.reference import System, fold, plant_integrator  # noqa: E402

SPECS = ROOT / "tests" / "specs"


def nobox(text: str) -> str:
    """A variant without the input box and without the explicit shooting choice (shooting
    auto then picks multiple where rho T > 10), renamed <name>_nobox."""
    text = re.sub(r"^constraints:\n(?:  .*\n|\s*#.*\n)+", "", text, flags=re.M)
    text = re.sub(r"^  shooting: single .*\n(?:  +#.*\n)*", "", text, flags=re.M)
    return re.sub(r"^name: (\w+)$", r"name: \1_nobox", text, count=1, flags=re.M)


def spec_path(name: str, out_root: Path) -> Path:
    """tests/specs/<name>.yaml, or for <base>_nobox the variant written to DIR/<name>.yaml."""
    if not name.endswith("_nobox"):
        return SPECS / f"{name}.yaml"
    path = out_root / f"{name}.yaml"
    text = nobox((SPECS / f"{name[:-len('_nobox')]}.yaml").read_text())
    if not path.is_file() or path.read_text() != text:
        path.write_text(text)
    return path


def compiled(name: str, out_root: Path, force: bool = False) -> Path:
    """/tmp/<name> holding the spec's current generated code (compiled when stale, or
    always with `force`: the manifest names the spec, not the tool's templates)."""
    spec = spec_path(name, out_root)
    out = out_root / name
    sha = hashlib.sha256(spec.read_bytes()).hexdigest()
    try:
        fresh = json.loads((out / "manifest.json").read_text())["spec_sha256"] == sha and not force
    except (OSError, ValueError, KeyError):
        fresh = False
    if not fresh:
        print(f"compiling {spec.relative_to(ROOT) if spec.is_relative_to(ROOT) else spec} to {out} ...",
              file=sys.stderr, flush=True)
        compiler.compile_spec(spec, out)
    return out


def reference_function(model):
    """x_ref(t) of the spec's validation.reference (CasADi, from its ASTs), or None."""
    ref = model.validation.reference
    if ref is None:
        return None
    t = ca.SX.sym("t")
    env = {"t": t, **{k: float(v) for k, v in dict(model.parameters).items()}}
    f = ca.Function("x_ref", [t], [ca.vertcat(*[ca.SX(fold(e, env)) for e in ref])])
    return lambda tt: np.array(f(float(tt))).reshape(-1)


def run(label, name, x0, seconds, out_root, ref=None, preview=False, opt="-O2", force=False) -> dict:
    """One closed loop; ref: a constant x_ref (list) or None for the spec's
    validation.reference as a function of t (the preview form when `preview`)."""
    model = load_spec(spec_path(name, out_root))
    out = compiled(name, out_root, force)
    settings = json.loads((out / "manifest.json").read_text())["settings"]
    Ts, T, K = settings["sample_time"], settings["horizon"], settings["intervals"]
    lib = cbuild.build_shared(out / "c", name, workdir=out / "lib", opt=opt)
    c = cbuild.CModule(lib, out / "c", name)
    plant = plant_integrator(System.from_model(model), Ts)
    xref_t = reference_function(model) if ref is None else (lambda tt, r=np.array(ref, float): r)
    ctl = c.controller()
    rc0 = c.controller_init(ctl)
    x = np.array(x0, float)
    errs, us, res, its, codes, wall = [], [], [], [], {}, 0.0
    steps = int(round(seconds / Ts))
    for k in range(steps):
        t = k * Ts
        t0 = time.perf_counter()
        if preview:
            nodes = np.concatenate([xref_t(t + j * T / K) for j in range(K + 1)])
            rc, u = c.controller_step_preview(ctl, x, nodes)
        else:
            rc, u = c.controller_step(ctl, x, xref_t(t + T))   # simple form: the target at t + T
        wall += time.perf_counter() - t0
        codes[rc] = codes.get(rc, 0) + 1
        us.append(float(np.max(np.abs(u))))
        res.append(float(ctl.residual))
        if hasattr(ctl, "iterations"):
            its.append(int(ctl.iterations))
        x = plant(x, u)
        errs.append(float(np.max(np.abs(x - xref_t(t + Ts)))))
        if not np.all(np.isfinite(x)) or errs[-1] > 1e3:
            break
    n = len(errs)
    sp_ = spec_path(name, out_root)
    return {"case": label, "spec": str(sp_.relative_to(ROOT) if sp_.is_relative_to(ROOT) else sp_), "form": "preview" if preview else "simple",
            "horizon": T, "intervals": K, "shooting": settings.get("shooting"), "init": rc0,
            "steps": n, "of": steps, "failed": sum(v for k_, v in codes.items() if k_ != 0),
            "codes": {str(k_): v for k_, v in sorted(codes.items())},
            "final_err": errs[-1], "worst_err": max(errs), "worst_err_last20": max(errs[int(0.8 * n):]),
            "peak_u": max(us), "res2_median": float(np.median(res)), "res2_max": max(res),
            "iterations_mean": float(np.mean(its)) if its else None, "us_per_step": 1e6 * wall / n,
            "residual_tolerance": settings.get("residual_tolerance")}


CASES = [
    # GRAMPC's own scenario (config_CRANE_2D.cfg, main_CRANE_2D.c): the 4 m traverse, Tsim 10 s
    ("crane: GRAMPC's traverse -2 -> 2 m", "crane_grampc", [-2, 0, 2, 0, 0, 0], 10.0,
     dict(ref=[2, 0, 2, 0, 0, 0])),
    # the spec's validation scenario: 0.2 rad off upright
    ("pendubot: 0.2 rad off upright", "pendubot_autogenu", [math.pi - 0.2, 0, 0, 0], 5.0,
     dict(ref=[math.pi, 0, 0, 0])),
    ("pendubot: 0.1 rad off upright", "pendubot_autogenu", [math.pi - 0.1, 0, 0, 0], 5.0,
     dict(ref=[math.pi, 0, 0, 0])),
    ("pendubot: 0.05 rad off upright", "pendubot_autogenu", [math.pi - 0.05, 0, 0, 0], 5.0,
     dict(ref=[math.pi, 0, 0, 0])),
    # GRAMPC's own scenario (main_VTOL.c): x0 -> xdes, Tsim 8 s
    ("vtol: GRAMPC's set-point change", "vtol_grampc", [100 / 9.81, 0, 200 / 9.81, 0, 0, 0], 8.0,
     dict(ref=[0, 0, 100 / 9.81, 0, 0, 0])),
    # the spec's validation.reference, one lap, from its start x_ref(0), preview form
    ("vtol: circle, preview, one lap", "vtol_grampc", None, 4 * math.pi, dict(preview=True)),
    # not GRAMPC's problem: the same without the box, so that shooting auto picks multiple
    # shooting (rho T = 25), which has no preview form yet (the circle in the simple form)
    ("vtol, no box: set-point change", "vtol_grampc_nobox", [100 / 9.81, 0, 200 / 9.81, 0, 0, 0], 8.0,
     dict(ref=[0, 0, 100 / 9.81, 0, 0, 0])),
    ("vtol, no box: circle, simple form", "vtol_grampc_nobox", None, 4 * math.pi, dict()),
]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--only", default="", help="only the cases whose spec name or label contains this")
    ap.add_argument("--out", default="/tmp", help="where the specs are compiled (DIR/<name>)")
    ap.add_argument("--recompile", action="store_true", help="compile every spec again (once per run)")
    args = ap.parse_args(argv)
    rows, done = [], set()
    for label, name, x0, seconds, kw in CASES:
        if args.only not in name and args.only not in label:
            continue
        if x0 is None:
            x0 = reference_function(load_spec(spec_path(name, Path(args.out))))(0.0)
        rows.append(run(label, name, x0, seconds, Path(args.out), force=args.recompile and name not in done, **kw))
        done.add(name)
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    head = (f"{'case':<38} {'T':>4} {'K':>4} {'steps':>6} {'fail':>5} {'of -':>5} {'err final':>9} {'err worst':>9} "
            f"{'last 20%':>9} {'peak|u|':>7} {'res2 med':>9} {'res2 max':>9} {'us/step':>8}")
    print(head)
    print("-" * len(head))
    for r in rows:
        neg = sum(v for k_, v in r["codes"].items() if int(k_) < 0)
        print(f"{r['case']:<38} {r['horizon']:>4g} {r['intervals']:>4d} {r['steps']:>6d} {r['failed']:>5d} {neg:>5d} "
              f"{r['final_err']:>9.2e} {r['worst_err']:>9.2e} {r['worst_err_last20']:>9.2e} {r['peak_u']:>7.3g} "
              f"{r['res2_median']:>9.1e} {r['res2_max']:>9.1e} {r['us_per_step']:>8.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
