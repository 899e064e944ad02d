"""Command line: click wiring only; every command is one call into the package.

Exit codes (docs/api.md section 2): 0 success, 1 validation failed, 2 bad spec or usage.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import click

from . import __version__
from .errors import GdnmpcError

STARTER = """\
{modeline}
# gdnmpc-gen spec: xdot = F(x) + G(x) u, written here in the f: form.
# Check it with `gdnmpc-gen check {file}`, compile with `gdnmpc-gen compile {file}`.
name: {name}                  # [a-z][a-z0-9_]*: prefixes every generated symbol
description: A damped mass on a spring, pushed by a force
states: [pos, vel]            # n = 2
inputs: [force]               # m = 1
parameters:                   # numbers usable in expressions
  mass: 1.0
  stiffness: 2.0
  damping: 0.5
dynamics:
  # Either f: (n expressions of states, inputs, parameters; must be affine in the
  # inputs) or F: (n expressions) and G: (n rows of m expressions) of states only.
  f:
    - vel
    - (-stiffness*pos - damping*vel + force) / mass
cost:
  Q: [1, 1]                   # list = diagonal, list of lists = full; symmetric PSD
  R: [1]                      # symmetric positive definite
  # Q_f: [1, 1]               # weight of the final-state objective; default identity
expansion:
  order: 3                    # N: Taylor order of F and G (1..12)
  point: [0, 0]               # x-bar: expansion point; default zeros
series:
  order: 6                    # M: power-series terms (1..40)
controller:
  sample_time: 0.01           # Ts in seconds (required)
  step_size: 1                # mu, gradient-descent step (required)
  tolerance: 1.0e-3           # epsilon of the offline descent; default 1e-3
  max_iterations: 100000      # default 100000
  algorithm: simplified       # simplified | series
validation:                   # all optional: how `gdnmpc-gen validate` checks the result
  radius: 0.1                 # half-width of the sample box around x-bar
  samples: 6
  seed: 0
  duration: 1.0               # closed-loop horizon, seconds
  reference: [0.1*sin(t), 0.1*cos(t)]   # x_ref(t), expressions of t and parameters
"""


def _fail(message: str) -> None:
    click.echo(message, err=True)
    sys.exit(2)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="gdnmpc-gen")
def main() -> None:
    """Compile input-affine system specs into gradient-descent NMPC controllers."""


@main.command()
@click.argument("spec", type=click.Path(dir_okay=False, path_type=Path))
def check(spec: Path) -> None:
    """Validate SPEC only; exit 0, or 2 with a message naming file, key and line."""
    from .spec import load_spec
    try:
        m = load_spec(spec)
    except GdnmpcError as exc:
        _fail(str(exc))
    form = "f" if "f" in (m.dynamics_ast or {}) else "F, G"
    ndefs = len((m.dynamics_ast or {}).get("definitions") or {})
    defs = f"{ndefs} definition{'s' if ndefs != 1 else ''}, " if ndefs else ""
    click.echo(f"{spec}: ok: {m.name}: {m.nx} states, {m.nu} inputs, "
               f"{len(m.parameters)} parameters, {defs}dynamics {form}, N={m.taylor_order}, "
               f"M={m.series_order}, Ts={m.controller.sample_time:g} s, "
               f"algorithm {m.controller.algorithm}")
    mu = float(m.controller.step_size)
    if m.controller.algorithm == "newton":  # mu is offline_init's only (docs/newton.md): no warning
        click.echo(f"step size: mu = {mu:g} (algorithm newton: offline_init only; the controller steps by Newton)")
        return
    from .pmp import safe_step_size
    safe = safe_step_size(m)
    click.echo(f"step size: mu = {mu:g}; largest safe mu at x-bar 1/(Ts lambda_max(M Q_f M)) = {safe:.4g}")
    if mu > safe:
        click.echo(f"warning: controller.step_size = {mu:g} exceeds the largest safe step {safe:.4g} "
                   f"at x-bar" + (" and twice it, where Algorithm 1 diverges" if mu > 2 * safe else "")
                   + "; `validate` checks the whole region", err=True)


@main.command()
@click.argument("name")
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path),
              help="file to write (default NAME.yaml)")
@click.option("--schema", "schema_at", default=None, metavar="PATH_OR_URL",
              help="where the spec's `# yaml-language-server: $schema=` line points (default "
                   "gdnmpc-spec.schema.json next to the spec, written there if absent)")
def init(name: str, output: Path | None, schema_at: str | None) -> None:
    """Write a commented starter spec called NAME (never overwrites)."""
    from . import schema as schema_mod
    if not re.fullmatch(r"[a-z][a-z0-9_]{0,39}", name):
        _fail(f"init: NAME {name!r} must match [a-z][a-z0-9_]* (at most 40 characters)")
    if schema_at is not None and (not schema_at.strip() or any(c in schema_at for c in "\r\n")):
        _fail("init: --schema must be a path or URL on one line")
    out = output or Path(f"{name}.yaml")
    text = STARTER.format(name=name, file=out,
                          modeline=schema_mod.modeline(schema_at or schema_mod.DEFAULT_FILE))
    from .spec import load_spec_text
    try:
        load_spec_text(text, str(out))
    except GdnmpcError as exc:
        _fail(f"init: {exc}")
    try:
        with open(out, "x", encoding="utf-8") as fh:
            fh.write(text)
    except FileExistsError:
        _fail(f"init: {out} already exists; not overwriting it")
    except OSError as exc:
        _fail(f"init: cannot write {out}: {exc.strerror}")
    click.echo(f"wrote {out}")
    if schema_at is None:
        sfile = out.parent / schema_mod.DEFAULT_FILE
        try:
            with open(sfile, "x", encoding="utf-8") as fh:
                fh.write(schema_mod.text())
            click.echo(f"wrote {sfile}")
        except FileExistsError:
            pass   # an existing schema (maybe from another version) is the user's to refresh
        except OSError as exc:
            _fail(f"init: cannot write {sfile}: {exc.strerror}")


@main.command()
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path),
              help="file to write (default: standard output)")
def schema(output: Path | None) -> None:
    """Print (or write) the JSON Schema (draft 2020-12) of a spec, for editors and CI."""
    from . import schema as schema_mod
    text = schema_mod.text()
    if output is None:
        click.echo(text, nl=False)
        return
    try:
        output.write_text(text, encoding="utf-8")
    except OSError as exc:
        _fail(f"schema: cannot write {output}: {exc.strerror}")
    click.echo(f"wrote {output}")


@main.command()
@click.argument("spec", type=click.Path(dir_okay=False, path_type=Path))
@click.option("-o", "--output", "out_dir", type=click.Path(file_okay=False, path_type=Path),
              help="output directory (default generated/<name>)")
def compile(spec: Path, out_dir: Path | None) -> None:  # noqa: A001 - the command's name
    """Generate C and Python for SPEC."""
    import warnings

    from . import compiler  # imported by the command: SymPy only when compiling
    from .selftest import SelfTestNote
    from .program import ShootingNote
    try:
        with warnings.catch_warnings(record=True) as notes:
            warnings.simplefilter("always", ShootingNote)
            warnings.simplefilter("always", SelfTestNote)
            files = compiler.compile_spec(spec, out_dir)
    except GdnmpcError as exc:
        _fail(str(exc))
    for w in notes:  # the automatic choices compile made, and why (program.ShootingNote)
        if issubclass(w.category, (ShootingNote, SelfTestNote)):
            click.echo(f"note: {w.message}", err=True)
        else:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    for line in _plan_lines(files):   # algorithm newton: what it chose by itself, and why
        click.echo(line)
    for f in files:
        click.echo(str(f))


def _plan_lines(files) -> list[str]:
    """`plan: key = value: why`, one line per automatic choice of plan.newton_plan, from the
    manifest compile just wrote (its `plan`, empty for the other algorithms)."""
    import json

    manifest = next((Path(f) for f in files if Path(f).name == "manifest.json"), None)
    if manifest is None or not manifest.is_file():
        return []
    doc = json.loads(manifest.read_text())
    lines = [f"plan: {c['key']} = {c['value']}: {c['why']}" for c in doc.get("plan", ())]
    if "precision" in doc:   # the self-test's verdict on the float build (selftest_newton.precision_verdict)
        lines.append(f"plan: precision = {doc['precision']['value']}: {doc['precision']['why']}")
    if "step_flops" in doc:   # the worst-case step (ir/cost.py), as the header's <NAME>_STEP_FLOPS_MAX
        f = doc["step_flops"]
        lines.append(f"bound: step_flops_max = {f['max']} (warm {f['warm']}, cold {f['cold']}): {f['counts']}")
    return lines


@main.command()
@click.argument("spec", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="print the report as JSON")
@click.option("--report", "report_dir", type=click.Path(file_okay=False, path_type=Path),
              help="write a report (plots, JSON) into this directory")
@click.option("--junit", "junit_file", type=click.Path(dir_okay=False, path_type=Path),
              help="also write the checks as JUnit XML to this file (for CI test reports)")
@click.option("--seed", type=int, default=None, help="override validation.seed")
@click.option("--samples", type=click.IntRange(min=1), default=None,
              help="override validation.samples")
@click.option("--budget", type=click.FloatRange(min=0, min_open=True), default=None,
              help="override validation.budget: seconds the whole validate run may take (compile included)")
def validate(spec: Path, as_json: bool, report_dir: Path | None, junit_file: Path | None,
             seed: int | None, samples: int | None, budget: float | None) -> None:
    """Check generated code against a CasADi reference; exit 1 on a miss."""
    from .validate import command  # imported by the command: CasADi only when validating
    try:
        code = command(spec, as_json=as_json, report_dir=report_dir, seed=seed,
                       samples=samples, budget=budget, junit=junit_file)
    except GdnmpcError as exc:
        _fail(str(exc))
    sys.exit(int(code))


@main.command()
@click.argument("spec", type=click.Path(dir_okay=False, path_type=Path))
@click.option("-o", "--output", "out_dir", type=click.Path(file_okay=False, path_type=Path),
              help="compile into this directory (default: a temporary one)")
@click.option("--x0", default=None, metavar="X1,...,XN",
              help="initial state (default validation.initial_state, else validate's first seeded start)")
@click.option("--reference", default=None, metavar="EXPR,...",
              help="x_ref(t): one expression of t and the parameters per state (default validation.reference)")
@click.option("--duration", type=click.FloatRange(min=0, min_open=True), default=None, metavar="S",
              help="seconds to simulate (default validation.duration)")
@click.option("--disturbance", "disturbances", multiple=True, metavar="T:D1,...,DN",
              help="at time T the state jumps by D (repeatable)")
@click.option("--c", "backend", flag_value="c", default=True,
              help="run the generated C through ctypes (default)")
@click.option("--python", "backend", flag_value="python", help="run the generated Python module")
@click.option("--plot", type=click.Path(dir_okay=False, path_type=Path), default=None, metavar="FILE.png",
              help="write states against the reference and inputs against their bounds")
@click.option("--csv", "csv_file", type=click.Path(dir_okay=False, path_type=Path), default=None,
              metavar="FILE", help="write one row per sample: t, x, x_ref, u, code")
def simulate(spec: Path, out_dir: Path | None, x0: str | None, reference: str | None,
             duration: float | None, disturbances: tuple[str, ...], backend: str,
             plot: Path | None, csv_file: Path | None) -> None:
    """Run the generated controller in closed loop on the exact model; exit 1 on a failed run."""
    from . import simulate as sim  # imported by the command: CasADi only when simulating
    try:
        code = sim.command(spec, out_dir=out_dir, x0=x0, reference=reference, duration=duration,
                           disturbances=disturbances, backend=backend, plot=plot, csv_file=csv_file)
    except GdnmpcError as exc:
        _fail(str(exc))
    sys.exit(int(code))


if __name__ == "__main__":  # pragma: no cover
    main()
