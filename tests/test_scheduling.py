"""EPOS-CA's scheduler: which encounters are conflicts, and how waits and detours remove them."""

from __future__ import annotations

import numpy as np
import pytest

import mset_env
from conftest import open_mission
from mset_env.baselines.execution import Waypoint
from mset_env.policies.policy import make_policy, run_episode
from mset_env.baselines.scheduling import Conflict, find_conflicts, preview, schedule
from mset_env.sim.metrics import classify_encounter

CF = mset_env.CRAZYFLIE_2_1
D_MIN = 0.25
ARENA = (-1.5, -1.0, 1.5, 1.0)
BOUNDS = open_mission([(0.0, 0.0)], cells=[(0.0, 0.0), (1.0, -0.15)], size=0.3, arena=ARENA).cell_bounds()


def _fly(plan, start, bounds=BOUNDS):
    return preview(plan, start, bounds, speed=CF.cruise_speed_mps, accel=CF.accel_limit_mps2, dt=0.1, hover_speed=0.02)


def _energy_j(plan, start, bounds=BOUNDS) -> float:
    """The power model's energy of the previewed flight."""
    return float(CF.power.power_w(np.linalg.norm(_fly(plan, start, bounds).vel, axis=1)).sum()) * 0.1


def _closest_m(plans, starts) -> float:
    a, b = (_fly(p, s).pos for p, s in zip(plans, starts))
    n = min(len(a), len(b))
    return float(np.linalg.norm(a[:n] - b[:n], axis=1).min())


def _schedule(plans, starts, priorities=(1, 2), **kw):
    return schedule(plans, starts, priorities, BOUNDS, ARENA, preset=CF, d_min_m=D_MIN, **kw)


# ----------------------------------------------------------------------------- what is a conflict

def test_a_drone_flying_past_a_hovering_one_is_no_conflict():
    # Drone 0 senses cell 0 for a minute; drone 1 flies to cell 1 and back, passing 0.15 m from it.
    starts = [(-0.2, 0.5), (-1.0, -0.15)]
    plans = [[Waypoint((0.0, 0.0), 60.0, 0), Waypoint(starts[0])],
             [Waypoint((1.0, -0.15), 1.0, 1), Waypoint(starts[1])]]
    assert _closest_m(plans, starts) < 0.2
    assert find_conflicts(plans, starts, BOUNDS, d_min_m=D_MIN) == []


def test_drones_moving_at_the_same_time_conflict():
    starts = [(-0.5, 0.0), (0.0, -0.5)]
    plans = [[Waypoint((0.5, 0.0))], [Waypoint((0.0, 0.5))]]  # they cross at the origin
    assert [(c.a, c.b, c.kind) for c in find_conflicts(plans, starts, BOUNDS, d_min_m=D_MIN)] == [(0, 1, "cross")]


def _occupied(hover_s: float):
    """Drone 0 senses cell 0 for ``hover_s``; drone 1 arrives to sense it 2 s while drone 0 is there."""
    starts = [(-0.4, 0.0), (0.9, 0.0)]
    plans = [[Waypoint((0.0, 0.0), hover_s, 0), Waypoint(starts[0])],
             [Waypoint((0.0, 0.0), 2.0, 0), Waypoint(starts[1])]]
    return plans, starts


def test_arriving_where_a_drone_hovers_is_destination_occupied():
    plans, starts = _occupied(20.0)
    (conflict,) = find_conflicts(plans, starts, BOUNDS, d_min_m=D_MIN)
    assert (conflict.a, conflict.b, conflict.kind) == (1, 0, "destination_occupied")
    # drone 1 is on its way in, within D_min of the cell, when the conflict starts
    assert 5.0 < conflict.time_s < 9.0


def test_the_arriving_drone_waits_until_the_cell_is_free_whatever_its_priority():
    plans, starts = _occupied(20.0)
    result = _schedule(plans, starts, priorities=(1, 2))  # drone 1, the arriving one, ranks higher
    assert (result.waits, result.detours, result.leftover) == (1, 0, [])
    assert result.waypoints[0] == plans[0]
    wait = result.waypoints[1][0]
    assert wait.xy == starts[1] and wait.cell is None and wait.hover_s == pytest.approx(result.wait_s)
    assert 15.0 < result.wait_s < 25.0  # drone 0 senses from about 4.5 s to 24.5 s
    assert find_conflicts(result.waypoints, starts, BOUNDS, d_min_m=D_MIN) == []


# ----------------------------------------------------------------------------- waits and the battery

@pytest.mark.parametrize("slack_s", [30.0, 80.0])
def test_a_wait_is_kept_only_if_it_removes_its_conflict_and_fits_the_battery(slack_s):
    plans, starts = _occupied(60.0)  # drone 1 must wait about 55 s
    battery_j = [CF.battery_j, _energy_j(plans[1], starts[1]) + slack_s * CF.power.hover_power_w()]
    result = _schedule(plans, starts, battery_j=battery_j, battery_margin=0.0)
    if slack_s < 55.0:  # a shorter wait would only postpone the conflict: none is made
        assert result.waits == 0 and result.waypoints == plans
        assert [(c.a, c.b, c.kind) for c in result.leftover] == [(1, 0, "destination_occupied")]
    else:
        assert result.waits == 1 and result.leftover == []
        assert _energy_j(result.waypoints[1][1:], starts[1]) <= battery_j[1]


@pytest.mark.slow
def test_scheduled_testbed_flights_fit_a_small_battery():
    env = mset_env.parallel_env("testbed", n_drones=4, mission_seed=4, battery_reserve=0.7)
    policy = make_policy("epos-ca")
    report = run_episode(env, policy, seed=4)
    assert policy.schedule.waits > 0
    usable_j = CF.battery_j * 0.3
    for plan, start in zip(policy.schedule.waypoints, policy.start["start_positions"]):
        assert _energy_j(plan, start, policy.mission.cell_bounds()) <= usable_j
    assert report.completed and report.battery_depleted == []


# ----------------------------------------------------------------------------- parallel conflicts

def test_opposing_paths_are_parallel_for_the_scheduler_and_cross_for_the_risk_events():
    # Opposite headings, 0.15 m apart sideways, 0.25 m apart: not head-on along the line joining them.
    args = ([0.0, 0.0], [0.2, 0.15], [0.1, 0.0], [-0.1, 0.0], False, False)
    assert classify_encounter(*args).tolist() == ["cross"]
    assert classify_encounter(*args, rule="opposing").tolist() == ["parallel"]
    with pytest.raises(ValueError, match="unknown encounter rule 'sideways'"):
        classify_encounter(*args, rule="sideways")


def test_a_parallel_conflict_is_resolved_by_a_perpendicular_detour():
    starts = [(-0.6, 0.0), (0.6, 0.1)]
    plans = [[Waypoint((0.6, 0.0))], [Waypoint((-0.6, 0.1))]]  # they swap pads on offset lines
    assert [c.kind for c in find_conflicts(plans, starts, BOUNDS, d_min_m=D_MIN)] == ["parallel"]
    result = _schedule(plans, starts)
    assert (result.waits, result.detours, result.leftover) == (0, 1, [])
    assert result.waypoints[1] == plans[1]  # drone 0, the lower priority, makes way
    (point, pad) = result.waypoints[0]
    assert point.hover_s == 0 and point.cell is None and pad == plans[0][0]
    assert abs(point.xy[1]) == pytest.approx(1.5 * D_MIN, abs=0.03)
    assert find_conflicts(result.waypoints, starts, BOUNDS, d_min_m=D_MIN) == []
    assert _closest_m(result.waypoints, starts) > D_MIN


# ----------------------------------------------------------------------------- the testbed maps

def _schedules(maps):
    out = []
    for m in maps:
        env = mset_env.parallel_env("testbed", n_drones=4, mission_seed=m)
        env.reset(seed=m)
        policy = make_policy("epos-ca")
        policy.reset(env, seed=m)
        out.append(policy.schedule)
    return out


@pytest.mark.slow
def test_testbed_schedules_end_well_before_the_iteration_limit():
    schedules = _schedules(range(5))
    assert not any(s.limit_reached for s in schedules)
    assert max(s.iterations for s in schedules) < 30
    assert sum(s.waits for s in schedules) > 0 and all(isinstance(c, Conflict) for s in schedules for c in s.leftover)


@pytest.mark.slow
def test_no_testbed_map_hits_the_iteration_limit():
    schedules = _schedules(range(40))
    assert not any(s.limit_reached for s in schedules)
    assert max(s.iterations for s in schedules) < 60
    mean_wait_s = np.mean([s.wait_s for s in schedules])
    assert 20.0 < mean_wait_s < 120.0  # M-SET's data: about 56 s per mission at N = 4
    assert np.mean([len(s.leftover) for s in schedules]) < 0.5
