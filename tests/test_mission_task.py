"""The whole-mission task: how its episodes end, its rewards by hand, its controller and its seeds."""

from __future__ import annotations

import json

import numpy as np
import pytest

import mset_env
from mset_env.sim.controller import GIVE_WAY_M, KEEP_OUT_M, give_way, hover_points
from mset_env.sim.core import mission_time_limit_s
from mset_env.sim.energy import CRAZYFLIE_2_1
from mset_env.sim.task import DEFAULT_REWARD_WEIGHTS
from mset_env.sim.world import WorldConfig

M = 6  # testbed cells
HOME = M + 1  # "return and land"
ONLY_ENDS = {"mismatch": 0.0, "energy": 0.0, "risk": 0.0, "contact": 0.0}  # end-of-flight terms only


def _env(n=2, **kwargs):
    settings = dict(action_mode="waypoint", task="mission", action_repeat=10, reward_mode="individual",
                    mission_seed=3)
    settings.update(kwargs)
    return mset_env.parallel_env("testbed", n_drones=n, **settings)


def _unmet(env) -> float:
    """The documented unmet fraction, from the report: sum max(r - s, 0) / sum r."""
    report = env.unwrapped.report()
    r, s = np.array(report.requirement), np.array(report.sensing)
    return float(np.maximum(r - s, 0).sum() / r.sum())


def test_the_time_limit_is_the_usable_batterys_hover_time():
    assert mission_time_limit_s(CRAZYFLIE_2_1, WorldConfig()) == pytest.approx(420.0, abs=0.5)
    assert mission_time_limit_s(CRAZYFLIE_2_1, WorldConfig(battery_reserve=0.2)) == pytest.approx(336.0, abs=0.5)
    assert _env().max_cycles == 420  # decisions of 10 world steps of 0.1 s
    assert _env(battery_reserve=0.2).max_cycles == 336
    sensing = _env(task="sensing")  # the sensing task keeps the mission's own limit
    assert sensing.max_cycles == int(np.ceil(sensing.unwrapped.mission.time_limit_s)) < 420


def test_the_episode_ends_when_every_drone_has_landed():
    env = _env()
    env.reset(seed=0)
    steps = 0
    while env.agents:
        # Drone 0 senses cell 0 for a while, drone 1 cell 4; then both go home.
        late = steps >= 25
        _, _, term, trunc, _ = env.step({"drone_0": HOME if late else 1, "drone_1": HOME if late else 5})
        steps += 1
    assert all(term.values()) and not any(trunc.values())
    report = env.unwrapped.report()
    assert report.completed and all(report.landed_at_base) and steps < env.max_cycles


def test_the_episode_ends_when_the_batteries_are_out():
    env = _env(battery_reserve=0.95, max_cycles=100)  # 21 s of hover
    env.reset(seed=0)
    steps = 0
    while env.agents:
        _, rewards, term, trunc, _ = env.step({"drone_0": 1, "drone_1": 5})  # never come back
        steps += 1
    assert all(term.values()) and not any(trunc.values()) and steps <= env.max_cycles
    report = env.unwrapped.report()
    assert not report.completed and not any(report.landed_at_base)


def test_the_episode_is_truncated_at_the_time_limit():
    env = _env(max_cycles=5)
    env.reset(seed=0)
    for step in range(5):
        _, _, term, trunc, _ = env.step({"drone_0": 1, "drone_1": 0})
    assert all(trunc.values()) and not any(term.values()) and not env.agents


def test_scripted_two_drone_rewards_equal_the_documented_terms_by_hand():
    w = DEFAULT_REWARD_WEIGHTS
    assert (w["land"], w["stranded"], w["unmet"]) == (1.0, 5.0, 5.0)
    env = _env(reward_weights=ONLY_ENDS, battery_reserve=0.9, max_cycles=100)  # 42 s of hover
    env.reset(seed=0)
    # Decision 1: drone 0 stays home (it never left its pad: it lands there); drone 1 heads for cell 2.
    _, r, _, _, _ = env.step({"drone_0": HOME, "drone_1": 3})
    unmet = _unmet(env)
    assert unmet > 0.9
    assert r["drone_0"] == pytest.approx(1.0 - 5.0 * unmet, abs=1e-12)  # landed home, pays what is left
    assert r["drone_1"] == 0.0  # still flying: nothing but the (zeroed) per-step terms
    # Drone 1 hovers over cell 2 until its battery ends: stranded.
    rewards = []
    while env.agents:
        _, r, _, _, _ = env.step({"drone_0": 0, "drone_1": 3})
        rewards.append(r["drone_1"])
    unmet = _unmet(env)
    assert 0 < unmet < 1  # it sensed cell 2 for a while
    assert rewards[-1] == pytest.approx(-5.0 - 5.0 * unmet, abs=1e-12)
    assert all(x == 0.0 for x in rewards[:-1])


def test_with_every_term_the_individual_rewards_still_sum_to_the_team_reward():
    team = _env(reward_mode="team")
    ind = _env(reward_mode="individual")
    team.reset(seed=1), ind.reset(seed=1)
    for step in range(60):
        acts = {"drone_0": HOME if step >= 20 else 2, "drone_1": HOME if step >= 30 else 6}
        acts = {a: v for a, v in acts.items() if a in ind.agents}
        _, rt, *_ = team.step(acts)
        _, ri, *_ = ind.step(acts)
        if not ind.agents:
            break
        assert sum(ri.values()) == pytest.approx(next(iter(rt.values())), abs=1e-9)
    assert team.unwrapped.report().completed


def test_return_and_land_before_take_off_lands_only_in_the_mission_task():
    mission = _env(n=1)
    mission.reset(seed=0)
    mission.step({"drone_0": HOME})
    assert not mission.agents and mission.unwrapped.report().landed_at_base == [True]
    sensing = _env(n=1, task="sensing")
    sensing.reset(seed=0)
    sensing.step({"drone_0": HOME})
    assert sensing.agents  # the sensing task: a drone that never left is not back from anywhere


def test_resampled_maps_come_from_the_seed_pool_only():
    pool = [5, 17]
    maps = {seed: mset_env.parallel_env("testbed", mission_seed=seed).unwrapped.mission.requirements.tolist()
            for seed in pool}
    env = _env(resample_mission=True, mission_seeds=pool, mission_seed=None)
    seen = set()
    for k in range(12):
        env.reset(seed=k)
        req = env.unwrapped.mission.requirements.tolist()
        assert req in maps.values()
        seen.add(json.dumps(req))
    assert len(seen) == 2
    with pytest.raises(ValueError, match="mission_seeds repeats a seed"):
        _env(resample_mission=True, mission_seeds=[1, 1])
    with pytest.raises(ValueError, match="mission_seeds is empty"):
        _env(resample_mission=True, mission_seeds=range(0))
    with pytest.raises(ValueError, match="pass resample_mission=True too"):
        _env(mission_seeds=[1, 2])
    with pytest.raises(ValueError, match="mission_seeds entry must be an integer >= 0"):
        _env(resample_mission=True, mission_seeds=[1, -2])
    with pytest.raises(ValueError, match="task must be one of"):
        _env(task="race")
    with pytest.raises(ValueError, match="waypoint_control must be one of"):
        _env(waypoint_control="teleport")


def test_safe_hover_points_are_inside_their_cells_and_apart():
    env = _env(n=4)
    bounds = env.unwrapped.mission.cell_bounds()
    points = hover_points(bounds, 4)
    assert points.shape == (4, M, 2)
    for c in range(M):
        x0, y0, x1, y1 = bounds[c]
        assert ((points[:, c, 0] > x0) & (points[:, c, 0] < x1) & (points[:, c, 1] > y0)
                & (points[:, c, 1] < y1)).all()
        gaps = np.linalg.norm(points[:, None, c] - points[None, :, c], axis=2)[np.triu_indices(4, 1)]
        assert gaps.min() > 0.2
    centre = (bounds[:, :2] + bounds[:, 2:]) / 2
    assert np.array_equal(hover_points(bounds, 1)[0], centre)


def test_give_way_drops_the_approach_of_the_lower_priority_drone_and_slides_it_past():
    pos = np.array([[[0.0, 0.0], [0.3, 0.0]]])
    cmd = np.array([[[1.0, 0.0], [-1.0, 0.0]]])  # head on
    prio = np.array([[1.0, 2.0]])  # drone 1 goes first
    out = give_way(cmd, pos, prio, np.array([0]), np.array([0]), np.array([1]), s_max=1.0)
    assert out[0, 0, 0] <= 0.0  # drone 0 no longer closes in ...
    assert out[0, 0, 1] < -0.5  # ... it turns right
    assert np.array_equal(out[0, 1], cmd[0, 1])  # the higher-priority drone keeps its course
    near = np.array([[[0.0, 0.0], [KEEP_OUT_M * 0.8, 0.0]]])
    out = give_way(cmd, near, prio, np.array([0]), np.array([0]), np.array([1]), s_max=1.0)
    assert out[0, 1, 0] >= -1e-12 and out[0, 0, 0] <= 1e-12  # inside the keep-out nobody closes in
    assert out[0, 0, 0] < 0  # and the lower-priority drone backs away
    assert np.hypot(*out[0, 0]) <= 1.0 + 1e-12
    assert GIVE_WAY_M > KEEP_OUT_M


def test_the_safe_controller_keeps_four_drones_sent_to_one_cell_apart():
    env = _env(n=4, reward_weights=ONLY_ENDS, waypoint_control="safe")
    env.reset(seed=0)
    for _ in range(40):
        env.step({a: 3 for a in env.agents})
    report = env.unwrapped.report()
    assert report.contacts == 0 and report.min_separation_m > 0.15
    assert report.sensing[2] > 0  # they sense the cell


# ----------------------------------------------------------------------------- the shipped model

def test_the_shipped_model_loads_without_trust_and_flies_a_testbed_mission_in_mset_run(capsys):
    from mset_env.policies.policy import make_policy
    from mset_env.cli import main

    policy = make_policy("ppo-testbed")  # weights-only: no trust flag
    assert policy.flies_in == {"action_mode": "waypoint", "action_repeat": 10, "task": "mission",
                               "waypoint_control": "safe"}
    assert main(["run", "--policy", "ppo-testbed", "--drones", "2", "--mission-seed", "1000", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["completed"] and report["contacts"] == 0 and report["mismatch_pct"] < 60


@pytest.mark.slow
def test_one_sweep_flies_the_planners_and_the_shipped_model_each_in_its_own_mode(tmp_path):
    from mset_env import bench

    config = bench.SweepConfig(methods=("epos-pf", "ppo-testbed"), drones=(2,), maps=bench.parse_maps("1000-1001"))
    rows = bench.sweep(config, tmp_path / "out", workers=1, report=True)
    modes = {r["method"]: (r["action_mode"], r["duration_s"] > 0) for r in rows}
    assert modes == {"epos-pf": ("velocity", True), "ppo-testbed": ("waypoint", True)}
    assert all(r["completed"] for r in rows if r["method"] == "ppo-testbed")
    assert (tmp_path / "out" / "figure-testbed.png").exists()
    assert "ppo-testbed" in (tmp_path / "out" / "summary.md").read_text()
