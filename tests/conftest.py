"""Shared fixtures: where the reference data lives, and small scripted missions."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")

ROOT = Path(__file__).resolve().parent.parent
SHARED = Path(os.environ.get("MSET_SHARED", ROOT.parent / "shared"))
MSET_REF = SHARED / "reference" / "mset"


@pytest.fixture
def mset_ref() -> Path:
    """The folder of real M-SET inputs; tests using it skip when it is absent."""
    if not MSET_REF.is_dir():
        pytest.skip(f"reference data not found at {MSET_REF}")
    return MSET_REF


def open_mission(bases, cells=((3.0, 3.0),), size=0.5, arena=(-2.0, -2.0, 4.0, 4.0), req=None):
    """A mission for scripted scenarios: drone i starts at ``bases[i]``."""
    from mset_env import Mission

    cells = np.asarray(cells, dtype=float)
    return Mission(name="scripted", cell_centres=cells, cell_sizes=np.array([size, size]),
                   requirements=np.ones(len(cells)) if req is None else np.asarray(req, float),
                   bases=np.asarray(bases, float), arena=arena)


# Cases of the fast tier's heaviest tests that a lighter case of the same test covers there: they
# run in the slow tier (CI runs both), so that the fast tier stays under three minutes.
SLOW_CASES = {
    "test_docs.py::test_the_site_builds_with_warnings_as_errors",
    "test_plan_files.py::test_a_plan_flown_from_its_file_gives_the_native_report[2-epos-pf]",
    "test_plan_files.py::test_a_plan_flown_from_its_file_gives_the_native_report[2-epos-ca]",
    "test_local_observation.py::test_pettingzoo_api_and_seed_tests_in_the_local_observation[velocity]",
    "test_policies.py::test_methods_are_deterministic_for_a_seed[epos-pf]",
    "test_policies.py::test_methods_are_deterministic_for_a_seed[epos-ca]",
    "test_policies.py::test_the_methods_plan_from_the_mission_start_alone[epos-pf]",
    "test_plans.py::test_exact_tour_is_the_shortest_of_all_orders[uniform]",
    "test_plans.py::test_long_routes_are_closed_tours_from_the_start_and_seeded",
    "test_conformance.py::test_parallel_api[mset/Testbed-v2-velocity-8]",
    "test_conformance.py::test_parallel_api[mset/Testbed-v2-waypoint-8]",
    "test_epos.py::test_mset_epos_is_a_drop_in_replacement[repo_default_gaussian]",
    "test_vector.py::test_each_env_of_a_batch_equals_a_single_env_seeded_s_plus_i[velocity]",
    "test_validate.py::test_a_flight_longer_than_the_battery_is_refused_whatever_the_trace_says[waypoints]",
    "test_bench.py::test_workers_end_with_a_killed_sweep[15]",
}


COLLECTED = pytest.StashKey[set]()


def _short(nodeid: str) -> str:
    """``tests/test_x.py::test_y[case]`` as ``test_x.py::test_y[case]``."""
    path, _, rest = nodeid.partition("::")
    return f"{Path(path).name}::{rest}"


@pytest.hookimpl(tryfirst=True)  # before -m deselects: every collected test is still there
def pytest_collection_modifyitems(config, items):
    config.stash[COLLECTED] = {_short(item.nodeid) for item in items}
    for item in items:
        if _short(item.nodeid) in SLOW_CASES:
            item.add_marker(pytest.mark.slow)

