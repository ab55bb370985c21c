"""The policy interface and the paper's four methods, on scenarios with known outcomes."""

from __future__ import annotations

import numpy as np
import pytest

import mset_env
from conftest import MSET_REF, open_mission
from mset_env.baselines.execution import Waypoint
from mset_env.baselines.planned import MsetPlanError, load_mset_plan_file
from mset_env.baselines.plans import route_length
from mset_env.policies.policy import (POLICIES, Policy, RandomPolicy, ScriptedPolicy, make_policy, register_policy,
                                       run_episode)

METHODS = ["epos", "epos-ca", "epos-pf", "greedy-pf"]


def _interface_check(policy: Policy, env) -> None:
    obs, _ = env.reset(seed=3)
    policy.reset(env, seed=3)
    for _ in range(60):
        if not env.agents:
            break
        actions = policy.act(obs)
        assert set(actions) == set(env.agents)
        for agent, action in actions.items():
            assert env.action_space(agent).contains(np.asarray(action, dtype=env.action_space(agent).dtype))
        obs, *_ = env.step(actions)


@pytest.mark.parametrize("name", METHODS + ["random"])
def test_every_policy_passes_the_interface(name):
    _interface_check(make_policy(name), mset_env.parallel_env("testbed", n_drones=3))


def test_scripted_policy_passes_the_interface():
    policy = ScriptedPolicy(lambda obs: {a: np.array([0.5, -0.5], np.float32) for a in obs})
    _interface_check(policy, mset_env.parallel_env("testbed", n_drones=2))
    _interface_check(RandomPolicy(), mset_env.parallel_env("grid3x3", n_drones=2, action_mode="waypoint"))


def test_make_policy_errors_name_the_problem(tmp_path):
    with pytest.raises(ValueError, match="unknown policy 'teleport'"):
        make_policy("teleport")
    with pytest.raises(ValueError, match="'no_such_module:factory': making this policy imports the module"):
        make_policy("no_such_module:factory")  # an entry point runs code: refused without trust
    with pytest.raises(ValueError, match="cannot load policy entry point"):
        make_policy("no_such_module:factory", trust=True)
    model = tmp_path / "model.bin"
    model.write_bytes(b"junk")
    with pytest.raises(ValueError, match="not a model file"):
        make_policy(str(model))
    assert isinstance(make_policy("mset_env.baselines.policy:RandomPolicy", trust=True), RandomPolicy)


def test_register_policy_takes_a_factory_or_an_entry_point():
    register_policy("Test-Entry", "mset_env.baselines.policy:RandomPolicy")
    register_policy("test-factory", lambda gain=1.0: ScriptedPolicy(lambda obs: {a: gain for a in obs}))
    try:
        assert isinstance(make_policy("test-entry"), RandomPolicy)
        assert make_policy("test-factory", gain=0.5).act({"drone_0": None}) == {"drone_0": 0.5}
        register_policy("test-entry", "mset_env.baselines.policy:NoSuchPolicy")
        with pytest.raises(ValueError, match="cannot load policy entry point"):
            make_policy("test-entry")
    finally:
        POLICIES.pop("test-entry")
        POLICIES.pop("test-factory")


def test_run_episode_reports_the_start_and_every_step_and_returns_the_envs_report():
    env = mset_env.parallel_env("testbed", n_drones=2, max_cycles=5)
    calls = []
    report = run_episode(env, RandomPolicy(), seed=0,
                         on_step=lambda e, actions: calls.append((e.unwrapped.num_cycles, actions and sorted(actions))))
    assert calls == [(0, None)] + [(k, ["drone_0", "drone_1"]) for k in range(1, 6)]
    assert report == env.unwrapped.report() and report.n_drones == 2


class _MissionStartOnly:
    """All an offline planner may see of the env: ``unwrapped.mission_start()``."""

    def __init__(self, env) -> None:
        self.mission_start = env.unwrapped.mission_start
        self.unwrapped = self


@pytest.mark.parametrize("name", METHODS)
def test_the_methods_plan_from_the_mission_start_alone(name):
    reference = run_episode(mset_env.parallel_env("testbed", n_drones=2), make_policy(name), seed=5)
    env = mset_env.parallel_env("testbed", n_drones=2)
    policy = make_policy(name)
    obs, _ = env.reset(seed=5)
    policy.reset(_MissionStartOnly(env), seed=5)
    while env.agents:
        obs, *_ = env.step(policy.act(obs))
    assert env.unwrapped.report() == reference


def test_planned_methods_need_the_velocity_mode():
    env = mset_env.parallel_env("testbed", n_drones=2, action_mode="waypoint")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="velocity"):
        make_policy("epos-pf").reset(env, seed=0)


@pytest.mark.parametrize("name", METHODS)
def test_methods_are_deterministic_for_a_seed(name):
    a = run_episode(mset_env.parallel_env("testbed", n_drones=3), make_policy(name), seed=9)
    b = run_episode(mset_env.parallel_env("testbed", n_drones=3), make_policy(name), seed=9)
    assert a == b


# ----------------------------------------------------------------------------- scenarios

def _swap_env():
    m = open_mission([(-0.6, 0.0), (0.6, 0.0)], cells=[(0.0, 0.4)], size=0.2, arena=(-1.0, -0.6, 1.0, 0.6))
    return mset_env.parallel_env(m, n_drones=2)


SWAP = [[Waypoint((0.6, 0.0))], [Waypoint((-0.6, 0.0))]]


def test_head_on_swap_collides_without_avoidance():
    report = run_episode(_swap_env(), make_policy("epos", plans=SWAP), seed=0)
    assert report.contacts >= 1 and report.risk_events["parallel"] >= 1


@pytest.mark.parametrize("name", ["epos-pf", "epos-ca"])
def test_head_on_swap_is_avoided(name):
    report = run_episode(_swap_env(), make_policy(name, plans=SWAP), seed=0)
    assert report.contacts == 0 and report.risk_events["parallel"] == 0
    assert report.completed


def test_four_drones_crossing_the_centre_keep_apart_with_potential_fields():
    bases = [(-0.8, 0.0), (0.8, 0.0), (0.0, -0.8), (0.0, 0.8)]
    m = open_mission(bases, cells=[(0.9, 0.9)], size=0.2, arena=(-1.2, -1.2, 1.2, 1.2))
    plans = [[Waypoint(bases[1])], [Waypoint(bases[0])], [Waypoint(bases[3])], [Waypoint(bases[2])]]
    report = run_episode(mset_env.parallel_env(m, n_drones=4), make_policy("epos-pf", plans=plans), seed=0)
    assert report.completed and report.contacts == 0
    assert report.min_separation_m > 2 * mset_env.CRAZYFLIE_2_1.radius_m
    # No stand-off lasts: the lower-priority drones wait their turn, and all four are home in less
    # than three times the 16 s a lone crossing takes.
    assert report.duration_s < 3 * 1.6 / mset_env.CRAZYFLIE_2_1.cruise_speed_mps


def _occupied(seed):
    """Drone 0 hovers 25 s in the only cell; drone 1 arrives to hover there 5 s."""
    m = open_mission([(-0.4, 0.0), (0.6, 0.0)], cells=[(0.0, 0.0)], size=0.3, arena=(-1.0, -0.7, 1.0, 0.7))
    plans = [[Waypoint((0.0, 0.0), 25.0, 0), Waypoint((-0.4, 0.0))],
             [Waypoint((0.0, 0.0), 5.0, 0), Waypoint((0.6, 0.0))]]
    return mset_env.parallel_env(m, n_drones=2), plans


def test_epos_ca_makes_one_of_two_drones_bound_for_one_cell_wait_its_turn():
    env, plans = _occupied(0)
    policy = make_policy("epos-ca", plans=plans)
    report = run_episode(env, policy, seed=0)
    # The waiting drone waits at its pad, before it sets off, until the other has sensed and left.
    at_pad = [w[0].hover_s if w[0].cell is None else 0.0 for w in policy.schedule.waypoints]
    assert policy.schedule.waits == 1 and min(at_pad) == 0.0 and max(at_pad) > 5.0
    assert report.contacts == 0 and report.risk_events_total == 0 and report.completed


def test_destination_occupied_epos_pf_pushes_and_the_pushed_drone_finishes():
    seed = next(s for s in range(50) if _priorities(s)[1] > _priorities(s)[0])  # the arriving one ranks higher
    env, plans = _occupied(seed)
    policy = make_policy("epos-pf", plans=plans)
    obs, _ = env.reset(seed=seed)
    policy.reset(env, seed=seed)
    left_cell = False
    while env.agents:
        obs, *_ = env.step(policy.act(obs))
        w = env.world
        if w.sensing_by_drone_s[1, 0] > 0 and not w.landed[1]:
            x, y = w.pos[0]
            left_cell |= not (abs(x) < 0.15 and abs(y) < 0.15)
    report = env.report()
    assert left_cell, "the lower-priority drone made way"
    assert env.world.sensing_by_drone_s[0, 0] >= 25.0 - 1e-9  # it came back and finished its hover
    assert env.world.sensing_by_drone_s[1, 0] >= 5.0 - 1e-9
    assert report.completed and report.contacts == 0


def _priorities(seed):
    env, _ = _occupied(seed)
    env.reset(seed=seed)
    return env.priorities


def _pf_on(mission, n, seed=0):
    env = mset_env.parallel_env(mission, n_drones=n)
    env.reset(seed=seed)
    policy = make_policy("epos-pf")
    policy.reset(env, seed=seed)
    return env, policy


def test_a_drone_waiting_in_a_cell_it_is_not_sensing_circles_above_the_hover_speed():
    """The world senses a cell under any hovering drone: a wait inside another cell would
    over-sense it, so the wait is flown as a slow circle; in its own cell, or outside the cells,
    a drone hovers."""
    m = open_mission([(-0.9, 0.0)], cells=[(0.0, 0.0), (0.6, 0.0)], size=0.5, arena=(-1.2, -0.8, 1.2, 0.8))
    env, policy = _pf_on(m, 1)
    hover = policy.config.hover_speed_mps
    target = policy.followers[0].current.cell
    other = 1 - target
    still, ids = np.zeros((1, 2)), np.array([0])
    final = np.zeros(1, bool)

    def command(xy, current=still):
        pos = np.array([xy], float)
        return policy._no_idle_sensing(ids, pos, current, still.copy(), pos, final)[0]

    inside_other = policy.mission.cell_centres[other]
    assert np.linalg.norm(command(inside_other)) > hover  # not a hover in the other cell
    assert np.linalg.norm(command(policy.mission.cell_centres[target])) == 0.0  # its own cell: hover
    assert np.linalg.norm(command((-0.9, 0.5))) == 0.0  # outside every cell: hover
    # A reversal there swings round at speed instead of passing through zero.
    moving = np.array([[0.1, 0.0]])
    pos = np.array([inside_other], float)
    turned = policy._no_idle_sensing(ids, pos, moving, -moving, pos, final)[0]
    assert np.linalg.norm(turned) > hover and turned @ moving[0] > 0


def test_via_point_enters_a_cell_on_the_way_to_the_next():
    from mset_env.baselines.potential import via_point

    rect = (0.0, 0.0, 1.0, 1.0)
    assert via_point(rect, (0.5, 0.5), (3.0, 3.0)).tolist() == [0.5, 0.5]  # inside: where it is
    assert via_point(rect, (-1.0, 0.5), None).tolist() == [0.0, 0.5]  # the nearest point
    assert np.allclose(via_point(rect, (-1.0, 0.5), (2.0, 0.5)), (0.0, 0.5))  # where the way enters
    assert np.allclose(via_point(rect, (1.5, -0.5), (-0.5, 1.5)), (1.0, 0.0))  # the way crosses at its corner
    # A way that misses the cell touches it at its nearest corner (a turn round that corner).
    assert np.allclose(via_point(rect, (1.2, -1.0), (2.0, 0.5)), (1.0, 0.0))


def test_epos_pf_senses_a_cell_away_from_the_pads():
    """A testbed cell touches the bases: EPOS-PF senses it at least three landing radii from the
    drone's own pad (the env lands a drone only after it has left) and 0.3 m from the others'."""
    env, policy = _pf_on("testbed", 4)
    pads = np.asarray(policy.start["start_positions"])
    for i, plan in enumerate(policy.waypoints):
        for k, wp in enumerate(plan[:-1]):
            policy.followers[i].index = k
            goal = policy._region_goals(np.array([i]), pads[i][None], np.zeros((1, 2)))[0]
            d = np.linalg.norm(pads - goal, axis=1)
            assert d[i] >= 3 * policy.config.landing_radius_m - 1e-9
            assert np.all(np.delete(d, i) >= policy.pad_clearance_m - 1e-9)
    report = run_episode(mset_env.parallel_env("testbed", n_drones=4, mission_seed=1), make_policy("epos-pf"), seed=1)
    assert report.completed and report.contacts == 0


def test_epos_pf_flies_home_when_its_battery_would_no_longer_take_it_there():
    """A plan longer than the usable battery (20 crossings of the testbed, 0.9 m each, at
    0.1 m/s, against about 63 s of flight): flown straight, the drone is stranded; EPOS-PF gives
    up the rest of the plan in time and lands at its base with battery left."""
    def fly(name):
        env = mset_env.parallel_env("testbed", n_drones=1, battery_reserve=0.85)
        env.reset(seed=0)
        pad = tuple(env.unwrapped.mission_start()["start_positions"][0])
        crossings = [Waypoint((0.6 if k % 2 == 0 else -0.3, 0.3), 0.0, None) for k in range(20)]
        policy = make_policy(name, plans=[crossings + [Waypoint(pad, 0.0, None)]])
        return run_episode(env, policy, seed=0), policy

    straight, _ = fly("epos")
    assert not straight.completed and straight.battery_depleted == ["drone_0"]
    home, policy = fly("epos-pf")
    assert home.completed and home.battery_depleted == [] and home.landed_at_base == [True]
    assert policy.went_home.tolist() == [True]
    assert policy.followers[0].index == 20  # at the last waypoint: its pad


@pytest.mark.slow
def test_epos_pf_never_cuts_a_testbed_plan_short():
    """On the testbed the plans fit the battery with room to spare: the rule above never acts."""
    for seed in range(3):
        env = mset_env.parallel_env("testbed", n_drones=4, mission_seed=seed)
        policy = make_policy("epos-pf")
        report = run_episode(env, policy, seed=seed)
        assert report.completed and not policy.went_home.any()


@pytest.mark.slow
def test_epos_pf_in_a_crowd_of_16_on_1m_cells_senses_as_planned_without_contacts():
    """M-SET's 3x3 random map with 16 drones at 0.1 m/s: waiting and yielding drones do not
    over-sense the cells they wait in, so EPOS-PF's mismatch stays near that of the EPOS plan it
    flies (before, 302-437 % against EPOS's 65-87 %)."""
    env = mset_env.parallel_env("mset-random3x3", n_drones=16, mission_seed=0)
    pf = run_episode(env, make_policy("epos-pf"), seed=0)
    straight = run_episode(mset_env.parallel_env("mset-random3x3", n_drones=16, mission_seed=0), make_policy("epos"),
                           seed=0)
    assert pf.completed and pf.contacts == 0
    assert pf.mismatch_pct <= 1.25 * straight.mismatch_pct
    assert pf.over_pct <= straight.over_pct + 10.0


# ----------------------------------------------------------------------------- M-SET's plans

def test_msets_plan_file_format(tmp_path):
    path = tmp_path / "plan.txt"
    path.write_text("[[[[0.0, 0.0], 1], [[0.5, 0.0], 2], [[0.0, 0.0], 1]]]")
    plans = load_mset_plan_file(path)
    assert [w.xy for w in plans[0]] == [(0.0, 0.0), (0.5, 0.0), (0.0, 0.0)]
    for text, pattern in [("[[[0, 0], 1]", "not a Python literal"), ("[]", "non-empty list"),
                          ("[[[[0, 0], 1], [[1, 'a'], 1]]]", "drone 0, waypoint 1"),
                          ("[[[[0, 0], -1], [[1, 1], 1]]]", "wait >= 0")]:
        path.write_text(text)
        with pytest.raises(MsetPlanError, match=pattern):
            load_mset_plan_file(path)


@pytest.mark.skipif(not (MSET_REF / "plans").is_dir(), reason="../shared/reference/mset is absent")
def test_msets_four_drone_plan_flown_straight_and_with_potential_fields():
    path = MSET_REF / "plans" / "4drones_no_CA.txt"
    plans = load_mset_plan_file(path)
    straight = run_episode(mset_env.parallel_env("testbed", n_drones=4), make_policy("epos", plans=str(path)), seed=0)
    assert straight.risk_events_total > 0
    pf = run_episode(mset_env.parallel_env("testbed", n_drones=4), make_policy("epos-pf", plans=str(path)), seed=0)
    assert pf.risk_events_total == 0 and pf.contacts == 0 and pf.completed
    nominal = sum(route_length(np.asarray(p[0].xy), np.asarray([w.xy for w in p[1:]])) for p in plans)
    assert pf.distance_m <= 1.5 * nominal


@pytest.mark.skipif(not (MSET_REF / "plans").is_dir(), reason="../shared/reference/mset is absent")
def test_msets_two_drone_potential_field_plan_completes_with_epos_pf():
    """M-SET's 2drones_potentialFieldsCA.txt has pass-through points 11 cm from a wall, inside the
    band the drones keep off the walls: they are flown at the band's edge, and the plan completes."""
    path = MSET_REF / "plans" / "2drones_potentialFieldsCA.txt"
    plans = load_mset_plan_file(path)
    from mset_env.missions import testbed

    xmin, ymin, xmax, ymax = testbed().arena
    assert min(min(w.xy[1] for w in p) for p in plans) - ymin < 0.125  # in the walls' risk band
    policy = make_policy("epos-pf", plans=str(path))
    report = run_episode(mset_env.parallel_env("testbed", n_drones=2), policy, seed=0)
    assert report.completed and report.contacts == 0 and report.wall_contacts == 0
    band = policy.config.wall_risk_m + 0.05
    assert all(ymin + band < w.xy[1] < ymax - band for p in policy.waypoints for w in p[:-1] if w.cell is None)


# ----------------------------------------------------------------------------- the paper's table

@pytest.mark.slow
def test_forty_testbed_maps_reproduce_the_methods_ordering():
    reports = {m: [run_episode(mset_env.parallel_env("testbed", n_drones=4, mission_seed=s), make_policy(m), seed=s)
                   for s in range(40)] for m in METHODS}

    def mean(method, key):
        return float(np.mean([getattr(r, key) for r in reports[method]]))

    assert all(r.completed for rs in reports.values() for r in rs)
    assert sum(r.contacts for r in reports["epos-pf"]) == 0
    assert mean("epos-pf", "risk_ratio") < 0.01
    assert mean("epos-pf", "risk_ratio") < mean("epos-ca", "risk_ratio") < mean("epos", "risk_ratio")
    assert mean("epos-ca", "mismatch_rss") > mean("epos-pf", "mismatch_rss")
    assert mean("epos-pf", "distance_m") <= 2 * mean("epos", "distance_m")
    assert mean("greedy-pf", "energy_j") == min(mean(m, "energy_j") for m in METHODS)


def test_potential_field_grid_points_away_from_obstacles_and_to_the_goal():
    from mset_env.baselines.potential import PotentialField, field_grid

    pts, vecs = field_grid(PotentialField(), centre=(0.0, 0.0), goal=np.array([1.0, 0.0]), own_priority=1,
                           others=[(0.0, 0.0)], other_priorities=[4], arena=(-2, -2, 2, 2), n=9)
    assert pts.shape == (81, 2) and vecs.shape == (81, 2)
    near = np.linalg.norm(pts, axis=1)
    close = (near > 0.05) & (near < 0.3)
    assert np.all(np.einsum("ij,ij->i", vecs[close], pts[close]) > 0)  # repelled by the drone at 0
    far = near > 0.7
    assert np.mean(vecs[far, 0] > 0) > 0.6  # elsewhere the goal to the right wins
    env = mset_env.parallel_env("testbed", n_drones=1, render_mode="rgb_array")
    env.reset(seed=0)
    from mset_env.envs.render import Renderer

    frame = Renderer(env.mission).frame(env.world, arrows=[(pts * 0.3, vecs)])
    assert frame.dtype == np.uint8


@pytest.mark.slow
def test_mset_run_cli(tmp_path, capsys):
    import json

    from mset_env.cli import main

    trace = tmp_path / "trace.json"
    assert main(["run", "--drones", "2", "--policy", "epos-pf", "--seed", "1", "--json",
                 "--record", str(trace), "--render", str(tmp_path / "run.gif")]) == 0
    out = capsys.readouterr().out
    report = json.loads(out[:out.index("animation in")])
    assert report["n_drones"] == 2 and report["completed"] is True
    data = json.loads(trace.read_text())
    assert data["agents"] == ["drone_0", "drone_1"] and len(data["steps"]) > 10
    assert "action" not in data["steps"][-1] and data["report"]["completed"] is True
    assert data["format"] == "mset-trace/1" and len(data["steps"][0]["action"]["drone_0"]) == 2
    assert (tmp_path / "run.gif").stat().st_size > 0
    assert main(["run", "--policy", "teleport"]) == 2
    assert "unknown policy" in capsys.readouterr().err
    bad = tmp_path / "bad.txt"
    bad.write_text("not a plan")
    assert main(["run", "--plans", str(bad), "--policy", "epos"]) == 2
    assert "bad.txt" in capsys.readouterr().err
