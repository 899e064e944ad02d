"""`gdnmpc-gen validate`: the generated code against an independent CasADi reference.

The spec is compiled into a temporary directory (or an already generated directory is
taken as given, `generated_dir=`), the Python module is imported from its file and the C
is built with the system compiler; both are then treated as black boxes (checks.py).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ..errors import GdnmpcError

__all__ = ["command", "load_generated_python"]

#: gcc gets what is left of validation.budget, but at least this (a small fixed overhead:
#: a spec whose compile ends just inside the budget still gets its C built and reported)
BUILD_FLOOR_S = 10.0


def load_generated_python(path, name: str):
    """Import a generated module from its file, under a private name so that two
    validations in one process never share module state."""
    path = Path(path)
    if not path.is_file():
        raise GdnmpcError(f"generated Python module not found: {path}")
    modname = f"_gdnmpc_validate_{name}_{abs(hash(str(path.resolve())))}_{time.monotonic_ns()}"
    spec = importlib.util.spec_from_file_location(modname, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _compile(spec_path, out: Path, *, timeout: float) -> bool:
    """Compile the spec in a child process (`gdnmpc-gen compile`), so that a compile longer
    than what is left of validation.budget is stopped at it: False then. A spec error is
    raised as a GdnmpcError with compile's own message (file, key, line)."""
    import os
    import subprocess

    pkg_root = str(Path(__file__).resolve().parents[2])
    env = dict(os.environ)
    env["PYTHONPATH"] = pkg_root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    try:
        proc = subprocess.run([sys.executable, "-m", "gdnmpc_gen.cli", "compile", str(spec_path), "-o", str(out)],
                              capture_output=True, text=True, env=env, timeout=max(1.0, timeout))
    except subprocess.TimeoutExpired:
        return False
    if proc.returncode != 0:
        msg = proc.stderr.strip() or proc.stdout.strip() or f"compile exited {proc.returncode}"
        raise GdnmpcError(msg.removeprefix("error: "))
    return True


def _out_of_budget(model, budget: float, t0: float, *, as_json, junit, report_dir, stage: str = "compile") -> int:
    """Compiling (or building the C) took the whole budget (stopped, or finished past it):
    one failed row, cut short, that says so, exit 1. The table's totals still print."""
    from . import checks, report
    at, what = {"compile": ("the compile", "compiling the spec"),
                "build": ("the C build", "building the generated C")}[stage]
    results = [checks.result(stage, float("nan"), budget, False, figures={"timed_out": True, "budget_s": budget,
                                                                           "cut_short_at": at},
                             note=f"budget: cut short at {at}: {what} did not finish within validation.budget = "
                                  f"{budget:g} s (the whole validate's); no check was run")]
    doc = report.summary(model, results, seconds=time.perf_counter() - t0)
    if junit is not None:
        report.write_junit(junit, doc)
    if report_dir is not None:
        report.write_report(report_dir, doc, results)
    print(report.to_json(doc) if as_json else report.table(doc))
    return 1


def _progress(enabled: bool):
    """On a terminal one line that updates in place; in a CI log one line per step."""
    start = time.perf_counter()
    tty = sys.stderr.isatty()

    def say(msg: str) -> None:
        if enabled:
            line = f"validate [{time.perf_counter() - start:5.1f}s] {msg}"
            if tty:
                print(f"\r\033[K{line}", end="", file=sys.stderr, flush=True)
            else:
                print(line, file=sys.stderr, flush=True)

    def done() -> None:
        if enabled and tty:
            print("\r\033[K", end="", file=sys.stderr, flush=True)

    say.done = done
    return say


def command(spec_path, *, as_json: bool = False, report_dir=None, seed=None, samples=None,
            budget=None, generated_dir=None, progress: bool = True, junit=None) -> int:
    """Run every check; exit code 0 all pass, 1 any check fails, 2 bad spec.

    `generated_dir` validates an existing output directory (DIR/python/<name>.py and
    DIR/c/<name>.c) instead of compiling the spec afresh: the hook the tests use to
    show that a deliberately broken controller is caught. `junit` is a file to write the
    checks to as JUnit XML (report.junit)."""
    from . import checks, report
    from ..spec import load_spec

    t0 = time.perf_counter()
    say = _progress(progress)
    def spec_error(e: GdnmpcError) -> int:
        """Exit 2; with --junit a report of one failed case naming the error, so a CI test
        view shows why nothing was checked instead of missing the file."""
        print(f"error: {e}", file=sys.stderr)
        if junit is not None:
            report.write_junit(junit, {
                "spec": str(spec_path), "name": Path(spec_path).stem, "passed": False,
                "seconds": round(time.perf_counter() - t0, 3), "generated_dir": None,
                "checks": [checks.result("spec", float("inf"), 0.0, False, note=f"{type(e).__name__}: {e}")]})
        return 2

    try:
        model = load_spec(spec_path).at()  # runtime parameters at their spec values
    except GdnmpcError as e:
        return spec_error(e)
    if seed is not None or samples is not None or budget is not None:
        v = model.validation
        model = dataclasses.replace(model, validation=dataclasses.replace(
            v, seed=v.seed if seed is None else int(seed),
            samples=v.samples if samples is None else int(samples),
            budget=v.budget if budget is None else float(budget)))
    budget = float(model.validation.budget)
    with tempfile.TemporaryDirectory(prefix="gdnmpc-validate-") as tmp:
        if generated_dir is None:
            say("compiling the spec")
            try:
                finished = _compile(spec_path, Path(tmp) / "gen", timeout=t0 + budget - time.perf_counter())
            except GdnmpcError as e:
                return spec_error(e)
            # a compile that finished but past the budget is out of it too: the verdict must
            # not depend on whether the child process was quicker than its 1 s floor
            if not finished or time.perf_counter() - t0 > budget:
                say.done()
                return _out_of_budget(model, budget, t0, as_json=as_json, junit=junit,
                                      report_dir=report_dir)
            gen = Path(tmp) / "gen"
        else:
            gen = Path(generated_dir)
        try:
            py = load_generated_python(gen / "python" / f"{model.name}.py", model.name)
        except Exception as e:  # noqa: BLE001 - broken generated code is a failed check
            py, import_error = None, f"{type(e).__name__}: {e}"
        c_mod, c_err = None, ""
        say("building the generated C")
        try:
            from ..emit.cbuild import CModule, build_shared
            lib = build_shared(gen / "c", model.name, cc="gcc", use_float=False,
                               workdir=Path(tmp) / "build",
                               timeout=max(BUILD_FLOOR_S, t0 + budget - time.perf_counter()))
            c_mod = CModule(lib, gen / "c", model.name)
        except subprocess.TimeoutExpired:  # the compiler ran past the whole budget
            say.done()
            return _out_of_budget(model, budget, t0, as_json=as_json, junit=junit, report_dir=report_dir,
                                  stage="build")
        except (GdnmpcError, OSError, AttributeError, KeyError) as e:
            c_err = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        if py is None:
            results = [checks.result("import", float("inf"), 0.0, False,
                                     note=f"generated Python module does not import: {import_error}")]
        else:
            ctx = checks.Context(model=model, py=py, c=c_mod, c_error=c_err, progress=say,
                                 seed=model.validation.seed, samples=model.validation.samples)
            # validation.budget is the whole run's: compiling and building count, and the
            # report needs a moment at the end
            results = checks.run_all(ctx, end=t0 + budget - min(3.0, 0.02 * budget))
            guidance = checks.step_size_guidance(ctx)
    doc = report.summary(model, results, seconds=time.perf_counter() - t0,
                         generated_dir=None if generated_dir is None else str(generated_dir))
    if py is not None:
        doc["step_size"] = report._clean(guidance)
    if junit is not None:
        report.write_junit(junit, doc)
    if report_dir is not None:
        written = report.write_report(report_dir, doc, results)
        say.done()
        print(f"report written: {', '.join(str(p) for p in written)}", file=sys.stderr)
    say.done()
    if as_json:
        print(report.to_json(doc))
    else:
        print(report.table(doc))
    return 0 if doc["passed"] else 1
