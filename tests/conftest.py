"""Shared fixtures: the example specs and a helper that writes spec text to a file."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

import buildcache

REPO = Path(__file__).resolve().parents[1]
SPECS_DIR = REPO / "specs"
SPEC_FILES = sorted(SPECS_DIR.glob("*.yaml"))


#: The slowest tests, slowest first (`pytest --durations`, 2 cores, 2026-12-18; the figures
#: are the order, not a budget): run first, so that pytest-xdist hands them out in turn and
#: none is left to the end on one core while the other one idles.
SLOW_FIRST = [
    "test_selftest_specs.py::test_vendored_selftest_passes[specs/vtol_grampc-double]",
    "test_newton_multiple.py::test_hexacopter_climbs_half_a_metre_to_hover_in_c",
    "test_newton_multiple.py::test_converged_nodes_match_casadi_shooting[cartpole-hard]",
    "test_embedded.py::test_make_embedded_passes_every_spec",
    "test_newton.py::test_newton_solve_matches_casadi_shooting[cartpole-hard]",
    "test_limits_newton.py::test_done_when_step_and_kick_inside_the_box_and_settles",
    "test_limits.py::test_validate_closed_loop_and_nmpc_take_the_box",
    "test_limits_newton.py::test_saturation_for_half_a_second_then_recovery",
    "test_validate_closed_loop.py::test_a_plant_that_runs_away_is_a_diverged_start_not_a_crash",
    "test_validate_budget.py::test_crane_with_a_20_s_budget_ends_in_time_with_its_cut_short_rows",
    "test_parameters.py::test_newton_with_runtime_parameters_equals_the_baked_spec[hard]",
    "test_limits_newton.py::test_c_is_deterministic_allocation_free_and_its_selftest_passes_in_double_and_float",
    "test_selftest_specs.py::test_vendored_selftest_passes[specs/crane_grampc-double]",
    "test_limits_newton.py::test_cstr_newton_stays_inside_grampcs_bounds",
    "test_faults.py::test_fault_case_keeps_running_reports_bad_input_and_recovers[quaternion-0]",
    "test_selftest_specs.py::test_vendored_selftest_passes[specs/vtol_grampc-float]",
    "test_limits_newton.py::test_selftest_clean_under_asan_ubsan_and_valgrind",
    "test_newton_multiple.py::test_self_test_passes_in_double_and_float",
    "test_newton_multiple.py::test_validate_checks_the_multiple_shooting_solve_against_casadi",
    "test_selftest_specs.py::test_newton_selftest_passes_with_fused_multiply_add[specs/pendubot_autogenu]",
    "test_newton.py::test_unrolled_series_form_is_the_compact_form_to_the_bit",
    "test_limits_newton.py::test_nan_burst_is_refused_and_the_loop_recovers",
    "test_ci_docs.py::test_gitlab_job_passes_and_reports_every_check",
    "test_ci_docs.py::test_github_run_steps_pass",
    "test_sanitizers.py::test_selftest_clean_under_asan_ubsan[pendulum_newton]",
    "test_limits.py::test_full_r_series_projects_exactly_and_c_python_interp_agree",
    "test_parameters.py::test_validate_passes_on_the_newton_runtime_spec_and_catches_ignored_parameters",
    "test_newton_status.py::test_cartpole_cold_start_reports_not_converged",
    "test_selftest_specs.py::test_newton_selftest_passes_with_fused_multiply_add[specs/hexacopter_newton]",
    "test_validate_closed_loop.py::test_cartpole_that_algorithm_3_cannot_hold_fails_closed_loop_only",
    "test_quadrotor_demo.py::test_demo_runs_both_controllers_and_newton_matches_an_independent_loop",
]


#: Module-scoped fixtures that compute what tests/buildcache.py does not share (closed loops,
#: golden vectors): every test using one goes to the same pytest-xdist worker (`make test`
#: runs --dist loadgroup), so that the fixture runs once per run, not once on each worker
#: that draws one of its tests. A parametrised one: one group per parameter.
ONE_WORKER = {
    "test_faults.py": "runs",          # 11 fault cases x (Python, C), and the replays from them
    "test_limits.py": "quad_runs",     # two 3 s quaternion loops (anti-windup on and off)
    "test_determinism.py": "compiled",  # every spec's golden vectors, recomputed by interp
}


def pytest_collection_modifyitems(config, items):
    """SLOW_FIRST to the front, in its order; every other test keeps its place. Tests of an
    ONE_WORKER fixture marked with its xdist_group (which starts where its first test is)."""
    rank = {name: i for i, name in enumerate(SLOW_FIRST)}

    def key(item):
        nodeid = item.nodeid.removeprefix("tests/")
        return min((i for name, i in rank.items() if nodeid.startswith(name)), default=len(rank))
    items.sort(key=key)
    for item in items:
        fixture = ONE_WORKER.get(item.path.name)
        if fixture is None or fixture not in getattr(item, "fixturenames", ()):
            continue
        group = f"{item.path.name}::{fixture}"
        params = getattr(getattr(item, "callspec", None), "params", {})
        if fixture in params:
            group += ":" + str(getattr(params[fixture], "stem", params[fixture]))
        item.add_marker(pytest.mark.xdist_group(group))


@pytest.hookimpl(tryfirst=True)
def pytest_warning_recorded(warning_message, when, nodeid, location):
    """Under pytest-xdist a warning whose class lives in a generated module (loaded from its
    file, not importable by name: ConvergenceWarning) goes to the controller as a
    UserWarning naming that class: the controller imports the class by module name and
    would stop the run (INTERNALERROR) on it."""
    cat = warning_message.category
    if os.environ.get("PYTEST_XDIST_WORKER") and cat is not None and cat.__module__ not in sys.modules:
        text = f"{cat.__module__}.{cat.__qualname__}: {warning_message.message}"
        warning_message.message, warning_message.category = UserWarning(text), UserWarning


@pytest.fixture(scope="session", autouse=True)
def _build_cache(tmp_path_factory):
    """tests/buildcache.py builds in this run's temporary folder; under pytest-xdist in the
    parent of the workers' own (one per run), so that the workers share it."""
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER") and buildcache.fcntl is not None:
        base = base.parent
    buildcache.configure(base / "buildcache")


@pytest.fixture(params=SPEC_FILES, ids=[p.stem for p in SPEC_FILES])
def spec_path(request) -> Path:
    """Each spec in specs/, in turn."""
    return request.param


@pytest.fixture
def write_spec(tmp_path):
    """write_spec(text, name='spec.yaml') -> Path of a file holding `text`."""
    def write(text: str, name: str = "spec.yaml") -> Path:
        path = tmp_path / name
        path.write_text(text, encoding="utf-8")
        return path
    return write
