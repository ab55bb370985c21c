"""M-SET plan files: writing and reading them back, the cells of their waypoints, and flying a plan
from a file exactly as it is flown when planned."""

from __future__ import annotations

import ast

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import mset_env
from conftest import MSET_REF, open_mission
from mset_env.baselines.execution import Waypoint, cell_at, with_cells
from mset_env.baselines.planned import MsetPlanError, load_mset_plan_file, write_mset_plan_file
from mset_env.policies.policy import make_policy, run_episode

PLANNED = ["epos", "epos-ca", "epos-pf"]


def _testbed(seed: int):
    return mset_env.parallel_env("testbed", n_drones=4, mission_seed=seed)


def _native_plan(seed: int) -> list[list[Waypoint]]:
    """EPOS's plan for testbed map ``seed``, as the policy flies it."""
    policy = make_policy("epos")
    env = _testbed(seed)
    env.reset(seed=seed)
    policy.reset(env, seed=seed)
    return policy.plan_waypoints


def _given(env, plans, seed=0):
    """The waypoints a policy makes of ``plans`` at reset."""
    policy = make_policy("epos", plans=plans)
    env.reset(seed=seed)
    policy.reset(env, seed=seed)
    return policy.plan_waypoints


# ----------------------------------------------------------------------------- the round trip

def test_a_written_plan_reads_back_as_the_same_waypoints(tmp_path):
    waypoints = _native_plan(2)
    path = tmp_path / "plan.txt"
    write_mset_plan_file(path, waypoints)
    loaded = load_mset_plan_file(path)
    assert [[(w.xy, w.hover_s) for w in d] for d in loaded] == [[(w.xy, w.hover_s) for w in d] for d in waypoints]
    assert all(w.cell is None for d in loaded for w in d)  # the file holds no cells
    data = ast.literal_eval(path.read_text())  # M-SET's layout: per drone [[x, y], wait_s]
    assert data[0][0] == [list(waypoints[0][0].xy), waypoints[0][0].hover_s]
    # An M-SET file written back is the same literal.
    msets = [[[[-0.8299, -0.47], 1], [[0.0, -0.235], 2], [[-0.8299, -0.47], 1]], [[[0.5, 0.1], 0], [[0.1, 0.5], 3.5]]]
    path.write_text(repr(msets))
    write_mset_plan_file(tmp_path / "again.txt", load_mset_plan_file(path))
    assert ast.literal_eval((tmp_path / "again.txt").read_text()) == msets


@settings(max_examples=50, deadline=None)
@given(st.lists(st.lists(st.tuples(st.floats(-1e6, 1e6), st.floats(-1e6, 1e6), st.floats(0, 1e4)),
                         min_size=2, max_size=6), min_size=1, max_size=4))
def test_round_trip_is_exact_for_any_finite_plan(tmp_path_factory, drones):
    path = tmp_path_factory.mktemp("plans") / "plan.txt"
    waypoints = [[Waypoint((x, y), h) for x, y, h in d] for d in drones]
    write_mset_plan_file(path, waypoints)
    assert load_mset_plan_file(path) == waypoints


def test_the_writer_refuses_what_no_plan_file_can_hold(tmp_path):
    path = tmp_path / "plan.txt"
    home = Waypoint((0.0, 0.0))
    for plans, pattern in [([], "got none"), ([[home, home], [home]], "drone 1: .* at least two waypoints, got 1"),
                           ([[home, Waypoint((np.nan, 0.0))]], "drone 0, waypoint 1: .* finite"),
                           ([[Waypoint((0.0, 0.0), -1.0), home]], "drone 0, waypoint 0: .* wait >= 0")]:
        with pytest.raises(ValueError, match=pattern):
            write_mset_plan_file(path, plans)
    assert not path.exists()


# ----------------------------------------------------------------------------- cells

def test_a_files_timed_hovers_inside_cells_become_those_cells_waypoints(tmp_path):
    # Cells 0.4 m wide at x = 0 (cell 0) and x = 0.4 (cell 1): they share the edge x = 0.2.
    m = open_mission([(-0.8, 0.0)], cells=[(0.0, 0.0), (0.4, 0.0)], size=0.4, arena=(-1.0, -0.6, 1.0, 0.6))
    path = tmp_path / "plan.txt"
    path.write_text("[[[[-0.8, 0.0], 1], [[0.05, -0.1], 2], [[0.45, 0.0], 0], [[0.2, 0.0], 3],"
                    " [[0.0, 0.5], 1], [[0.3, 0.1], 4], [[0.0, 0.0], 1]]]")
    got = _given(mset_env.parallel_env(m, n_drones=1), str(path))[0]
    assert [w.cell for w in got] == [
        None,   # the start, at the base
        0,      # a hover inside cell 0, off its centre: the point is kept, the cell set
        None,   # a pass-through point inside cell 1 stays a point (detours keep their shape)
        None,   # on the edge of two cells: inside neither (sensing counts strictly inside)
        None,   # outside every cell
        1,
        None,   # the last waypoint is the pad
    ]
    assert got[1] == Waypoint((0.05, -0.1), 2.0, 0)
    # A list of waypoints is flown as given.
    given = [[Waypoint((0.05, -0.1), 2.0), Waypoint((-0.8, 0.0))]]
    assert _given(mset_env.parallel_env(m, n_drones=1), given) == given


def test_cell_at_uses_the_sensing_rule():
    bounds = np.array([[0.0, 0.0, 1.0, 1.0], [1.0, 0.0, 2.0, 1.0]])
    assert [cell_at(p, bounds) for p in [(0.5, 0.5), (1.5, 0.99), (1.0, 0.5), (0.5, 0.0), (3.0, 0.5)]] == \
        [0, 1, None, None, None]
    assert with_cells([Waypoint((1.5, 0.5), 1.0, 0), Waypoint((0.5, 0.5), 1.0)], bounds)[0].cell == 0


def _two_drones_one_point(cells: bool):
    """Two drones from opposite sides hover 3 s at the same point, the centre of the only cell."""
    m = open_mission([(-0.6, 0.0), (0.6, 0.0)], cells=[(0.0, 0.0)], size=0.4, arena=(-1.0, -0.6, 1.0, 0.6))
    cell = 0 if cells else None
    plans = [[Waypoint((0.0, 0.0), 3.0, cell), Waypoint((-0.6, 0.0))],
             [Waypoint((0.0, 0.0), 3.0, cell), Waypoint((0.6, 0.0))]]
    return mset_env.parallel_env(m, n_drones=2, max_cycles=1200), plans


def test_drones_sharing_a_cells_point_each_sense_the_cell_and_go_home(tmp_path):
    env, plans = _two_drones_one_point(cells=True)
    path = tmp_path / "plan.txt"
    write_mset_plan_file(path, plans)
    policy = make_policy("epos", plans=str(path))
    report = run_episode(env, policy, seed=0)
    assert policy.plan_waypoints == plans
    # They meet at the point, and each hovers its 3 s wherever it is in the cell, then goes home.
    assert report.completed and report.contacts > 0 and report.duration_s < 20.0
    assert np.allclose(env.world.sensing_by_drone_s[:, 0], 3.0, atol=0.11)
    # As points, each must come within 3 cm of the point the other occupies: they shove each other
    # about it, sensing all the while, far longer.
    env, points = _two_drones_one_point(cells=False)
    report = run_episode(env, make_policy("epos", plans=points), seed=0)
    assert report.duration_s > 30.0 and np.all(env.world.sensing_by_drone_s[:, 0] > 10.0)


# ----------------------------------------------------------------------------- the arena

def test_waypoints_outside_the_arena_are_refused_at_reset(tmp_path):
    path = tmp_path / "far.txt"
    path.write_text("[[[[-0.8299, -0.47], 1], [[0.0, -0.235], 2], [[-0.8299, -0.47], 1]],"
                    " [[[0.8299, -0.47], 1], [[0.5533, 0.235], 1], [[2.5, -0.1], 1], [[0.8299, -0.47], 1]]]")
    policy = make_policy("epos-pf", plans=str(path))
    env = mset_env.parallel_env("testbed", n_drones=2)
    env.reset(seed=0)
    with pytest.raises(MsetPlanError, match=r"far\.txt: drone 1, waypoint 2: \(2\.5, -0\.1\) lies outside the arena"):
        policy.reset(env, seed=0)
    path.write_text("[[[[-3.0, 0.0], 1], [[0.0, -0.235], 2], [[-0.8299, -0.47], 1]]]")
    env = mset_env.parallel_env("testbed", n_drones=1)
    env.reset(seed=0)
    with pytest.raises(MsetPlanError, match=r"drone 0, waypoint 0: \(-3\.0, 0\.0\)"):
        make_policy("epos", plans=str(path)).reset(env, seed=0)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"the given plans: drone 0, waypoint 1: \(0\.0, 0\.9\)"):
        make_policy("epos", plans=[[Waypoint((0.0, 0.0), 1.0), Waypoint((0.0, 0.9))]]).reset(env, seed=0)


def test_a_file_for_another_number_of_drones_is_refused(tmp_path):
    path = tmp_path / "two.txt"
    write_mset_plan_file(path, [[Waypoint((0.0, -0.235), 1.0), Waypoint((-0.8299, -0.47))]] * 2)
    env = _testbed(0)
    env.reset(seed=0)
    with pytest.raises(MsetPlanError, match=r"two\.txt: the plans are for 2 drones, the environment has 4"):
        make_policy("epos", plans=str(path)).reset(env, seed=0)


# ----------------------------------------------------------------------------- native vs file

def _native_and_file(tmp_path, seed: int, method: str):
    path = tmp_path / f"plan{seed}.txt"
    write_mset_plan_file(path, _native_plan(seed))
    native = make_policy(method)
    a = run_episode(_testbed(seed), native, seed=seed)
    from_file = make_policy(method, plans=str(path))
    b = run_episode(_testbed(seed), from_file, seed=seed)
    assert from_file.plan_waypoints == native.plan_waypoints  # cells and all
    assert from_file.waypoints == native.waypoints  # EPOS-CA schedules them alike
    return a, b


@pytest.mark.parametrize("method", PLANNED)
@pytest.mark.parametrize("seed", [2, pytest.param(4, marks=pytest.mark.slow)])
def test_a_plan_flown_from_its_file_gives_the_native_report(tmp_path, seed, method):
    a, b = _native_and_file(tmp_path, seed, method)
    assert b == a


@pytest.mark.slow
@pytest.mark.parametrize("method", PLANNED)
def test_eight_testbed_maps_fly_alike_from_files(tmp_path, method):
    for seed in range(8):
        a, b = _native_and_file(tmp_path, seed, method)
        assert b.completed == a.completed and abs(b.mismatch_pct - a.mismatch_pct) <= 2.0, seed


# ----------------------------------------------------------------------------- M-SET's own file

@pytest.mark.skipif(not (MSET_REF / "plans").is_dir(), reason="../shared/reference/mset is absent")
@pytest.mark.parametrize("method", PLANNED)
def test_msets_four_drone_plan_completes(method):
    """All four drones hover at the same point of one cell, (0, -0.235): with the cell known,
    each senses it wherever the others leave it room, then goes home."""
    policy = make_policy(method, plans=str(MSET_REF / "plans" / "4drones_no_CA.txt"))
    report = run_episode(mset_env.parallel_env("testbed", n_drones=4), policy, seed=0)
    assert [w.cell for w in policy.plan_waypoints[1]] == [None, 5, 1, None]  # base, cells, base
    assert report.completed and report.mismatch_pct < 60.0
    if method != "epos":
        assert report.contacts == 0
