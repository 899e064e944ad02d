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
#: none is left to the end on one core while the other one idles. A spec whose compile is
#: slow (golden steps on interp: the VTOL, the constrained crane, GRAMPC's crane) is compiled
#: by the first of its tests here; its other tests stay in their place further on, so that
#: they do not wait on tests/buildcache.py's lock while the compile runs on the other core.
SLOW_FIRST = [
    "test_selftest_specs.py::test_vendored_selftest_passes[specs/vtol_grampc-double]",
    "test_multiple_parity.py::test_crane_with_the_box_converges_to_casadis_clipped_solution",
    "test_constraints.py::test_closed_loop_holds_the_speed_limit_and_reports_its_violation",
    "test_selftest_specs.py::test_vendored_selftest_passes[specs/crane_constrained-double]",
    "test_constraints.py::test_multipliers_with_the_input_box_c_matches_python",
    "test_cold_start.py::test_horizon_continuation_solves_the_first_sample",
    "test_cold_start.py::test_growing_horizon_follows_autogenu_law",
    "test_selftest_specs.py::test_vendored_selftest_passes[specs/cartpole_swingup-double]",
    "test_validate_budget.py::test_crane_with_a_20_s_budget_ends_in_time_with_its_cut_short_rows",
    "test_validate_closed_loop.py::test_cartpole_that_algorithm_3_cannot_hold_fails_closed_loop_only",
    "test_faults.py::test_fault_case_keeps_running_reports_bad_input_and_recovers[quaternion-0]",
    "test_selftest_specs.py::test_newton_selftest_passes_with_fused_multiply_add[specs/hexacopter_newton]",
    "test_parameters.py::test_validate_passes_on_the_newton_runtime_spec_and_catches_ignored_parameters",
    "test_constraints.py::test_terminal_constraint_matches_ipopt",
    "test_limits_newton.py::test_nan_burst_is_refused_and_the_loop_recovers",
    "test_ci_docs.py::test_gitlab_job_passes_and_reports_every_check",
    "test_ci_docs.py::test_github_run_steps_pass",
    "test_validate.py::test_pristine_code_passes_with_every_figure_and_writes_the_report",
    "test_quadrotor_demo.py::test_demo_runs_both_controllers_and_newton_matches_an_independent_loop",
    "test_limits.py::test_full_r_series_projects_exactly_and_c_python_interp_agree",
    "test_simulate.py::test_multiple_shooting_with_a_moving_reference_takes_the_preview_form",
    "test_constraints.py::test_penalised_tpbvp_matches_ipopt_on_the_same_ocp",
    "test_newton_multiple.py::test_converged_nodes_match_casadi_shooting[cartpole-hard]",
    "test_parameters.py::test_newton_with_runtime_parameters_equals_the_baked_spec[weight]",
    "test_limits_newton.py::test_done_when_step_and_kick_inside_the_box_and_settles",
    "test_spec.py::test_random_yaml_documents",
    "test_sanitizers.py::test_selftest_clean_under_asan_ubsan[pendulum_newton]",
    "test_selftest_specs.py::test_newton_selftest_passes_with_fused_multiply_add[specs/pendubot_autogenu]",
    "test_limits.py::test_validate_closed_loop_and_nmpc_take_the_box",
    "test_spec.py::test_random_expressions_in_spec",
    "test_newton.py::test_unrolled_series_form_is_the_compact_form_to_the_bit",
    "test_limits_newton.py::test_c_is_deterministic_allocation_free_and_its_selftest_passes_in_double_and_float",
    "test_multiple_parity.py::test_lower_jacobian_order_with_the_box_converges_to_the_same_solution[single]",
    "test_limits_newton.py::test_runtime_parameters_with_a_box",
    "test_parameters.py::test_newton_with_runtime_parameters_equals_the_baked_spec[hard]",
    "test_limits_newton.py::test_cstr_newton_stays_inside_grampcs_bounds",
    "test_exact.py::test_c_matches_interp_bit_for_bit[gcc-compact]",
    "test_newton_multiple.py::test_hexacopter_step_stack_is_bounded_by_32_kib[-O2]",
    "test_compiler.py::test_output_is_independent_of_hash_seed",
    "test_constraints.py::test_quaternion_holds_q1_limit_over_the_papers_manoeuvre",
    "test_limits_newton.py::test_saturation_for_half_a_second_then_recovery",
    "test_embedded.py::test_make_embedded_passes_every_spec",
]


#: Module-scoped fixtures that compute what tests/buildcache.py does not share (closed loops,
#: golden vectors, CasADi set-ups): every test using one goes to the same pytest-xdist worker,
#: one after the other (`make test` runs --dist loadgroup), so that the fixture runs once per
#: run. Without it, each worker that draws one of its tests ran it, and again each time the
#: worker came back to the module from another one (pytest ends a module's fixtures when the
#: next test is in another module): the crane's twice (2 x 216 s of a loaded run),
#: test_faults' runs three times. A parametrised fixture: one group per parameter.
ONE_WORKER = {
    "test_faults.py": ("runs",),             # 11 fault cases x (Python, C), and the replays from them
    "test_limits.py": ("quad_runs",),        # two 3 s quaternion loops (anti-windup on and off)
    "test_determinism.py": ("compiled",),    # every spec's golden vectors, recomputed by interp
    "test_multiple_parity.py": ("crane",),   # the crane by multiple shooting, rendered and built
    "test_c_names.py": ("controllers",),
    "test_emit_c.py": ("hexacopter",),
    "test_validate.py": ("generated",),
    "test_validate_agreement.py": ("pendulum",),
    "test_validate_newton.py": ("lin",),
    "test_validate_budget.py": ("lin",),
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
        used = [f for f in ONE_WORKER.get(item.path.name, ()) if f in getattr(item, "fixturenames", ())]
        if not used:
            continue
        group = f"{item.path.name}::{used[0]}"
        params = getattr(getattr(item, "callspec", None), "params", {})
        if used[0] in params:
            group += ":" + str(getattr(params[used[0]], "stem", params[used[0]]))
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
