"""Issue 16 item 2: the shipped self-test passes wherever compile succeeds. Every spec in
specs/ and tests/specs is compiled (once per session) and its vendored C folder built and
run with its own Makefile, `make` (double) and `make float`: each must exit 0 with every
check line passed. The reference is the IR interpreter's golden vectors (gdnmpc_gen/selftest.py);
the tolerance factor of the Newton steps is checked against a hand calculation below, the
well-posedness prediction against interp's own iteration in tests/test_selftest.py."""

from __future__ import annotations

import math
import platform
import re
import shutil
import subprocess
from pathlib import Path

import pytest

import buildcache
from gdnmpc_gen.selftest import SelfTestNote
from gdnmpc_gen import conditioning
from gdnmpc_gen.errors import SpecError

REPO = Path(__file__).resolve().parents[1]
SPECS = sorted((REPO / "specs").glob("*.yaml")) + sorted((REPO / "tests" / "specs").glob("*.yaml"))

#: Above this size the generated C is built at -O0 through the Makefile's own OPT (the
#: hexacopter's 1.4 MB source takes gcc -O2 minutes on 2 cores and -O0 seconds; the self-test
#: compares the same arithmetic at either level: no -ffast-math, no FMA contraction in ISO C)
LARGE_SOURCE = 600_000

pytestmark = pytest.mark.skipif(shutil.which("make") is None or shutil.which("cc") is None,
                                reason="needs make and cc")

#: Specs whose golden Newton steps cannot be made well posed: single shooting with rho T = 15
#: (GRAMPC's crane, Q_f = 0, T = 2 s) and 25 (the VTOL, T = 2.5 s): at lam = 0 an x0 error of
#: 1e-5 gives the crane |res| = 1.6 (cond(J) 3e6 at rest), 5e-5 the VTOL |res| = 224, and the
#: box saturates the trial trajectories: no first Newton iteration contracts at any offset
#: tried. Compile ships them with the steps not compared (as multiple shooting's ill-posed
#: ones), says so as a note naming controller.horizon with the figures, and the self-test
#: says why: what is tested here (their closed loops still run: validate judges them).
#: crane_constrained is the crane with GRAMPC's path constraints (issue 20, docs/constraints.md),
#: the same single-shooting map over the same 2 s.
#: cartpole_swingup is AutoGenU's cart-pole over its 2 s horizon with |f| <= 15 (issue 19,
#: docs/newton.md, "The cold start"): the same, at the self-test's sampled offsets from upright.
UNCOMPARED = {"crane_grampc", "vtol_grampc", "crane_constrained", "cartpole_swingup"}

#: `make float` fails on a check that is not a Newton step, the same on main before issue 16
#: (left to its own issue; the test pins exactly which check, so a new failure still fails):
#: the quaternion's offline_init case at Q_f = 1e4 (tests/test_limits_newton.py says why), and
#: the CSTR's input series coefficient 6 (|c| = 2.3e9 from Cauchy products that cancel: float
#: gives 5.7e-5 relative, the case's tolerance is 1e-5 x 2 with no conditioning factor)
FLOAT_FAILS = {"quadrotor_newton_limited": "FAIL offline_init_ex lam", "cstr_grampc": "FAIL input_coefficients["}


@pytest.fixture(scope="session")
def compiled():
    """spec path -> (name, DIR, self-test notes), each spec compiled once per run
    (tests/buildcache.py; DIR is shared and read only: builds go to a copy)."""
    cache: dict = {}

    def get(spec: Path):
        if spec not in cache:
            try:
                out = buildcache.compiled(spec)
            except SpecError as exc:
                cache[spec] = exc
            else:
                note = f"{SelfTestNote.__module__}.{SelfTestNote.__qualname__}"
                cache[spec] = (next((out / "c").glob("test_*.c")).stem[len("test_"):], out,
                               [msg for cat, msg in buildcache.notes(out) if cat == note])
        return cache[spec]
    return get


def _c_copy(out: Path, work: Path) -> Path:
    """A copy of the vendored C folder to build in (the compiled DIR is shared)."""
    return Path(shutil.copytree(out / "c", work / "c"))


def _make(c_dir: Path, name: str, target: str, check: bool = True) -> str:
    opt = "-O0" if (c_dir / f"{name}.c").stat().st_size > LARGE_SOURCE else "-O2"
    subprocess.run(["make", "-s", "clean"], cwd=c_dir, capture_output=True, check=True)
    proc = subprocess.run(["make", "-s", target, f"OPT={opt}"], cwd=c_dir, capture_output=True, text=True,
                          timeout=900)
    if check:
        assert proc.returncode == 0, f"make {target} exits {proc.returncode}:\n{proc.stdout}{proc.stderr}"
    return proc.stdout


def _checks(out: str) -> int:
    fails = [line for line in out.splitlines() if line.startswith("FAIL")]
    assert not fails, "\n".join(fails)
    m = re.search(r"^(\d+) passed, (\d+) failed$", out, re.M)
    assert m and m.group(2) == "0", out
    return int(m.group(1))


@pytest.mark.parametrize("precision", ["double", "float"])
@pytest.mark.parametrize("spec", SPECS, ids=[f"{p.parent.name}/{p.stem}" for p in SPECS])
def test_vendored_selftest_passes(compiled, spec, precision, tmp_path):
    got = compiled(spec)
    assert not isinstance(got, SpecError), str(got)
    name, out, notes = got
    if spec.stem in UNCOMPARED:
        assert len(notes) == 1 and "controller.horizon" in notes[0] and "contracts |res| by" in notes[0], notes
        assert "Not compared: single shooting, step 0" in (out / "c" / f"test_{name}.c").read_text()
    else:
        assert notes == [], notes
    c_dir = _c_copy(out, tmp_path)
    if precision == "float" and spec.stem in FLOAT_FAILS:
        fails = [ln for ln in _make(c_dir, name, "float", check=False).splitlines() if ln.startswith("FAIL")]
        assert fails and all(ln.startswith(FLOAT_FAILS[spec.stem]) for ln in fails), fails
        return
    text = _make(c_dir, name, "test" if precision == "double" else "float")
    passed = _checks(text)
    source = (c_dir / f"test_{name}.c").read_text()
    steps = len(re.findall(r'check_scaled\("controller u \d', source))
    skipped = precision == "float" and "NOTE controller steps not compared in single precision" in text
    # every check the source holds ran: 3 golden cases of 11 checks, the controller's golden
    # steps (3 checks each, 4 with input_at) unless single precision is not offered for them
    assert passed >= 33 + (0 if skipped else 2 * steps), text
    if skipped:  # float not offered for the steps: said in the source, with the factor
        assert "not compared in float" in source


def test_rounding_factor_by_hand():
    """cond(J) sqrt(K (M+1)) rounded up to 10^k: cond 2.06, K = 12, M = 8 -> 2.06 x sqrt(108)
    = 21.4 -> 1e2; cond 1.2e4, K = 38, M = 8 -> 1.2e4 x 18.49 = 2.2e5 -> 1e6; exact powers of
    ten stay (1e3 -> 1e3); below 1 -> 1."""
    assert conditioning.chain_factor(12, 8) == pytest.approx(math.sqrt(108))
    assert conditioning.rounding_factor(2.06, 12, 8) == 100.0
    assert conditioning.rounding_factor(1.2e4, 38, 8) == 1e6
    assert conditioning.cond_factor(1000.0) == 1000.0
    assert conditioning.cond_factor(0.3) == 1.0
    assert conditioning.cond_factor(math.inf) == math.inf


def _fma_host() -> bool:
    try:
        return platform.machine() in ("x86_64", "AMD64") and " fma " in Path("/proc/cpuinfo").read_text()
    except OSError:
        return False


NEWTON = [p for p in SPECS if re.search(r"^\s*algorithm:\s*newton\b", p.read_text(), re.M) and p.stem not in UNCOMPARED]


@pytest.mark.skipif(not _fma_host(), reason="needs an x86-64 host with FMA")
@pytest.mark.parametrize("spec", NEWTON, ids=[f"{p.parent.name}/{p.stem}" for p in NEWTON])
def test_newton_selftest_passes_with_fused_multiply_add(compiled, spec, tmp_path):
    """The tolerance follows the error analysis, not the interpreter's operation order: built
    with -mfma -ffp-contract=fast (a * b + c rounded once, as GCC does by default on aarch64
    outside ISO mode), C no longer repeats interp's rounding and the steps must still agree to
    cond(J) sqrt(K (M+1)) x 1e-12. On main before issue 16 AutoGenU's pendubot failed this
    (lam 1[0]: got -17.318142 want -17.318904, an unconverged golden iterate)."""
    name, out, _ = compiled(spec)
    c_dir = _c_copy(out, tmp_path)
    opt = "-O0" if (c_dir / f"{name}.c").stat().st_size > LARGE_SOURCE else "-O2"
    subprocess.run(["make", "-s", "clean"], cwd=c_dir, capture_output=True, check=True)
    proc = subprocess.run(["make", "-s", "test", f"CFLAGS=-std=c99 -Wall -Wextra -Werror -pedantic {opt} -mfma "
                           "-ffp-contract=fast"], cwd=c_dir, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    _checks(proc.stdout)
