"""Physics and metrics with known outcomes (SPEC 3.2, 3.4, 3.5)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import mset_env
from conftest import open_mission
from mset_env import World, WorldConfig


def fly(env, velocities, steps):
    """Step ``env`` with fixed unit-scaled velocity actions, returning the last infos."""
    infos = {}
    for _ in range(steps):
        acts = {a: np.asarray(velocities[i], np.float32) for i, a in enumerate(env.agents)}
        _, _, _, _, infos = env.step(acts)
    return infos


def test_drone_at_max_speed_covers_the_expected_distance():
    env = mset_env.parallel_env(open_mission([(-1.5, 0.0)]), n_drones=1, actuation_noise_mps=0.0)
    env.reset(seed=0)
    fly(env, [(1.0, 0.0)], 100)  # 10 s
    w = env.world
    v, a = env.preset.max_speed_mps, env.preset.accel_limit_mps2
    expected = v * 10.0 - v * v / (2 * a)  # the acceleration phase loses v^2 / 2a
    assert w.pos[0, 0] - (-1.5) == pytest.approx(expected, abs=2e-3)
    assert w.distance_m[0] == pytest.approx(expected, abs=2e-3)
    assert np.linalg.norm(w.vel[0]) == pytest.approx(v, rel=1e-6)


def test_acceleration_is_limited():
    world = World(open_mission([(0.0, 0.0)]), 1, config=WorldConfig(actuation_noise_mps=0.0))
    world.reset([0], [0])
    world.step(np.array([[[0.1, 0.0]]]))
    assert world.vel[0, 0, 0] == pytest.approx(0.5 * 0.1, rel=1e-6)  # a_max * dt


def test_head_on_pair_makes_a_contact_and_a_parallel_event():
    env = mset_env.parallel_env(open_mission([(-0.5, 0.0), (0.5, 0.0)]), n_drones=2)
    env.reset(seed=0)
    fly(env, [(1.0, 0.0), (-1.0, 0.0)], 80)
    rep = env.report()
    assert rep.contacts >= 1
    assert rep.risk_events["parallel"] == 1
    assert rep.risk_events_total == 1
    assert rep.min_separation_m < 0.11  # discs of radius 0.05 touch


def test_arriving_at_an_occupied_cell_is_destination_occupied():
    cell = (0.0, 0.0)
    env = mset_env.parallel_env(open_mission([cell, (-1.0, 0.0)], cells=[cell]), n_drones=2)
    env.reset(seed=0)
    fly(env, [(0.0, 0.0), (1.0, 0.0)], 90)  # drone_1 flies at drone_0, which hovers in its cell
    rep = env.report()
    assert rep.risk_events["destination_occupied"] == 1
    assert rep.risk_events_total == 1


def test_risk_distance_of_a_scripted_crossing_matches_the_analytic_value():
    # A flies along +x through the origin; B along +y, lagging delta metres behind in its own
    # coordinate. Their separation is sqrt(u^2 + (u - delta)^2) for u = distance flown - 1, so
    # each is within D for a path length of sqrt(2 D^2 - delta^2) and the pair never touches.
    d_min, delta = 0.25, 0.2121
    env = mset_env.parallel_env(open_mission([(-1.0, 0.0), (0.0, -1.0 - delta)]), n_drones=2)
    env.reset(seed=0)
    fly(env, [(1.0, 0.0), (0.0, 1.0)], 260)
    rep = env.report()
    per_drone = math.sqrt(2 * d_min**2 - delta**2)
    assert rep.contacts == 0
    assert rep.risk_events == {"cross": 1, "parallel": 0, "destination_occupied": 0, "multi": 0}
    step = env.preset.max_speed_mps * env.config.dt_s
    assert rep.risk_distance_m == pytest.approx(2 * per_drone, abs=2 * step)
    assert rep.min_separation_m == pytest.approx(delta / math.sqrt(2), abs=step)
    assert rep.risk_ratio == pytest.approx(rep.risk_distance_m / rep.distance_m)


def test_three_drones_closing_in_make_a_multi_event():
    # An equilateral triangle (side 0.6 m) converging on its centroid: all three pairs enter the
    # risk radius together, so each entry sees a third drone within reach of both.
    side = 0.6
    corners = [(-side / 2, 0.0), (side / 2, 0.0), (0.0, side * math.sqrt(3) / 2)]
    centroid = np.mean(corners, axis=0)
    heading = [(centroid - c) / np.linalg.norm(centroid - c) for c in map(np.array, corners)]
    env = mset_env.parallel_env(open_mission(corners), n_drones=3)
    env.reset(seed=0)
    fly(env, heading, 25)
    rep = env.report()
    assert rep.risk_events["multi"] == 3
    assert rep.risk_events_total == 3


def test_sensing_of_a_drone_hovering_in_a_cell_for_t_seconds_is_t():
    cell = (0.0, 0.0)
    env = mset_env.parallel_env(open_mission([cell], cells=[cell]), n_drones=1)
    env.reset(seed=0)
    fly(env, [(0.0, 0.0)], 123)
    assert env.report().sensing[0] == pytest.approx(12.3, abs=1e-9)


def test_a_moving_drone_does_not_sense():
    cell = (0.0, 0.0)
    env = mset_env.parallel_env(open_mission([(-0.2, 0.0)], cells=[cell], size=1.0), n_drones=1)
    env.reset(seed=0)
    fly(env, [(1.0, 0.0)], 30)  # crosses the cell at 0.1 m/s, never hovers
    assert env.report().sensing[0] == 0.0


def test_walls_contain_the_drones():
    env = mset_env.parallel_env("testbed", n_drones=1)
    env.reset(seed=0)
    fly(env, [(-1.0, -1.0)], 100)
    xmin, ymin, _, _ = env.mission.arena
    assert env.world.pos[0, 0] >= xmin + 0.045 and env.world.pos[0, 1] >= ymin + 0.045
    assert env.report().wall_contacts >= 1


def test_obstacles_block_flight():
    from mset_env import Mission

    box = np.array([(0.3, -0.3), (0.6, -0.3), (0.6, 0.3), (0.3, 0.3)])
    m = Mission(name="obstacle", cell_centres=[(1.5, 1.5)], cell_sizes=[0.5, 0.5], requirements=[1],
                bases=[(0.0, 0.0)], arena=(-2, -2, 2, 2), obstacles=(box,))
    env = mset_env.parallel_env(m, n_drones=1)
    env.reset(seed=0)
    fly(env, [(1.0, 0.0)], 100)
    assert env.world.pos[0, 0] <= 0.3 - 0.045
    assert env.report().wall_contacts == 1


def test_velocity_mode_lands_back_at_base_after_sensing():
    cell = (0.4, 0.0)
    env = mset_env.parallel_env(open_mission([(0.0, 0.0)], cells=[cell], size=0.3), n_drones=1)
    env.reset(seed=0)
    infos = fly(env, [(1.0, 0.0)], 40)  # fly into the cell
    infos = fly(env, [(0.0, 0.0)], 20)  # hover and sense
    for _ in range(200):
        delta = env.world.pads[0] - env.world.pos[0]
        act = np.clip(delta / 0.02, -1, 1) if np.linalg.norm(delta) > 0.005 else np.zeros(2)
        _, _, terms, _, infos = env.step({"drone_0": act.astype(np.float32)})
        if not env.agents:
            break
    assert terms["drone_0"] and env.report().completed and infos["drone_0"]["completed"] == 1
    assert env.report().sensing[0] > 1.0


def test_waypoint_mode_flies_senses_and_returns():
    env = mset_env.parallel_env("testbed", n_drones=1, action_mode="waypoint")
    env.reset(seed=0)
    m = env.mission.n_cells
    for _ in range(400):  # cell 0 is about 0.36 m from base 0
        env.step({"drone_0": 1})
    sensed = env.report().sensing[0]
    assert sensed > 30.0  # hovered there for most of the 40 s
    report = None
    for _ in range(200):
        _, _, _, _, infos = env.step({"drone_0": m + 1})
        if not env.agents:
            report = env.report()
            break
    assert report is not None and report.completed
    assert report.deadlock_s == 0.0


def test_return_and_land_before_leaving_the_pad_does_not_land():
    for mode, home in (("waypoint", None), ("velocity", (0.0, 0.0))):
        env = mset_env.parallel_env("testbed", n_drones=2, action_mode=mode)
        env.reset(seed=0)
        act = env.mission.n_cells + 1 if mode == "waypoint" else np.asarray(home, np.float32)
        for _ in range(50):  # hovering over the pad, "going home", for 5 s
            env.step({"drone_0": act, "drone_1": act})
        assert not env.world.landed.any() and env.agents == ["drone_0", "drone_1"]


def test_landed_drones_ignore_actions_and_stay_in_agents():
    env = mset_env.parallel_env("testbed", n_drones=2, action_mode="waypoint")
    env.reset(seed=0)
    m = env.mission.n_cells
    for _ in range(60):  # drone_0 leaves for cell 0 ...
        env.step({"drone_0": 1, "drone_1": 0})
    for _ in range(200):  # ... and comes back to land
        env.step({"drone_0": m + 1, "drone_1": 0})
        if env.world.landed[0]:
            break
    assert env.world.landed[0] and env.world.landed_at_base[0] and env.agents == ["drone_0", "drone_1"]
    before, spent = env.world.pos[0].copy(), env.world.energy_j[0]
    for _ in range(30):
        env.step({"drone_0": 1, "drone_1": 2})
    assert np.array_equal(env.world.pos[0], before)
    assert env.world.energy_j[0] == spent  # a landed drone uses no power


def test_drones_sharing_bases_start_apart():
    world = World(mset_env.testbed(), 16)
    d = np.linalg.norm(world.pads[:, None] - world.pads[None], axis=2)
    np.fill_diagonal(d, np.inf)
    assert d.min() >= 2.5 * world.preset.radius_m - 1e-9


def test_wind_changes_energy_and_gusts_are_seeded():
    calm = mset_env.parallel_env(open_mission([(0.0, 0.0)]), n_drones=1)
    windy = mset_env.parallel_env(open_mission([(0.0, 0.0)]), n_drones=1, wind_mps=(2.0, 0.0),
                                  gust_std_mps=0.5)
    for env in (calm, windy):
        env.reset(seed=3)
        fly(env, [(0.0, 0.0)], 50)
    assert windy.world.energy_j[0] != pytest.approx(calm.world.energy_j[0])
    again = mset_env.parallel_env(open_mission([(0.0, 0.0)]), n_drones=1, wind_mps=(2.0, 0.0),
                                  gust_std_mps=0.5)
    again.reset(seed=3)
    fly(again, [(0.0, 0.0)], 50)
    assert np.array_equal(again.world.pos, windy.world.pos)


def test_world_config_rejects_nonsense():
    with pytest.raises(ValueError, match="substeps"):
        WorldConfig(substeps=0)
    with pytest.raises(ValueError, match="battery_reserve"):
        WorldConfig(battery_reserve=1.5)
    with pytest.raises(TypeError, match=r"MsetParallelEnv.__init__\(\) got an unexpected keyword argument 'risk_radius'"):
        mset_env.parallel_env(risk_radius=0.3)


def test_sensing_on_a_large_grid_uses_the_cell_index_and_counts_the_right_cell():
    m = mset_env.grid(6, 6, "random", seed=0)
    target = 14
    centre = m.cell_centres[target]
    from mset_env import Mission

    m = Mission(name="big", cell_centres=m.cell_centres, cell_sizes=m.cell_sizes,
                requirements=m.requirements, bases=[centre, m.bases[0]], arena=m.arena)
    env = mset_env.parallel_env(m, n_drones=2)
    env.reset(seed=0)
    assert env.core.world._cell_index is not None
    fly(env, [(0.0, 0.0), (0.0, 0.0)], 50)
    sensing = np.array(env.report().sensing)
    assert sensing[target] == pytest.approx(5.0)
    assert sensing.sum() == pytest.approx(5.0)


def test_wall_contacts_are_charged_to_the_drone_that_hit_the_wall():
    env = mset_env.parallel_env("testbed", n_drones=2)
    env.reset(seed=0)
    costs = np.zeros(2)
    for _ in range(60):  # drone_0 flies into the corner behind its base; drone_1 hovers
        _, _, _, _, infos = env.step({"drone_0": np.array([-1.0, -1.0], np.float32),
                                      "drone_1": np.zeros(2, np.float32)})
        costs += [infos["drone_0"]["cost"], infos["drone_1"]["cost"]]
    counts = env.core.world.contacts
    assert counts.wall_by_drone[0, 0] >= 1 and counts.wall_by_drone[0, 1] == 0
    assert env.report().wall_contacts == counts.wall_by_drone[0, 0]
    assert costs[0] >= 1 and costs[1] == 0


@pytest.mark.parametrize("n_drones", [4, 24])
def test_at_spot_and_departed_equal_their_definition_at_every_step(n_drones):
    """The world recomputes ``at_spot`` and ``departed`` only when some drone may have crossed the
    landing radius (or twice it) since it last did; at every step they equal the definition:
    within ``landing_radius_m`` of a base or the drone's own pad, and once more than twice that
    away while flying. Drones fly out, wander and come back over their pads, and some land."""
    env = mset_env.parallel_env("testbed", n_drones=n_drones, max_cycles=300)
    env.reset(seed=5)
    w = env.unwrapped.core.world
    r = w.config.landing_radius_m
    spots = [np.vstack([w.mission.bases, w.pads[i]]) for i in range(n_drones)]
    rng = np.random.default_rng(5)
    departed = np.zeros(n_drones, bool)
    recomputed = skipped = 0
    for t in range(300):
        if not env.agents:
            break
        pos = w.pos[0].copy()
        home = w.pads - pos
        out = rng.uniform(-1, 1, (n_drones, 2))
        act = np.clip(-0.8 * np.sign(w.pads) + 0.4 * out, -1, 1) if t < 25 else np.clip(home * 20 + (0.3 * out if t < 150 else 0.0), -1, 1)
        slack_before = w._spot_slack[0].copy()
        env.step({a: act[i].astype(np.float32) for i, a in enumerate(env.agents)})
        d2 = np.array([((spots[i] - w.pos[0, i]) ** 2).sum(axis=1).min() for i in range(n_drones)])
        departed |= (d2 > 4 * r * r) & ~w.landed[0]
        np.testing.assert_array_equal(w.at_spot[0], d2 <= r * r)
        np.testing.assert_array_equal(w.departed[0], departed)
        moved = w.step_distance_m[0]
        if (slack_before - moved).min() > 0:
            skipped += 1
        else:
            recomputed += 1
    assert skipped > 0 and recomputed > 0
    assert w.landed[0].any()


def test_wind_blows_a_drone_at_the_wind_speed_less_what_it_holds_against():
    """The fastest a drone flies in wind, which the substep rule is built on: a drone flying
    against a 10 m/s wind is blown back until its acceleration limit balances the drag, at 10 m/s
    less the 3.23 m/s it holds against, and no faster."""
    from mset_env.sim.world import min_substeps, top_speed_mps

    config = WorldConfig(wind_mps=(10.0, 0.0), substeps=1000)
    top = top_speed_mps(mset_env.CRAZYFLIE_2_1, config)
    assert top == pytest.approx(10.0 - 3.2325, abs=1e-4)
    env = mset_env.parallel_env(open_mission([(-140.0, 0.0)], arena=(-150.0, -10.0, 150.0, 10.0)), n_drones=1,
                                wind_mps=(10.0, 0.0), substeps=min_substeps(mset_env.CRAZYFLIE_2_1, config))
    env.reset(seed=0)
    speeds = []
    for _ in range(250):
        env.step({"drone_0": np.array([-1.0, 0.0], np.float32)})
        speeds.append(float(env.world.vel[0, 0]))
    assert max(speeds) <= top * (1 + 1e-6)
    assert speeds[-1] == pytest.approx(top, rel=1e-3)
