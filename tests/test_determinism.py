"""Same seed, same actions, same everything: also after pickling and in another process."""

from __future__ import annotations

import pickle
import subprocess
import sys

import numpy as np
import pytest

import mset_env


def rollout(env, steps, seed=123, action_seed=7, start=None):
    """Run ``steps`` steps with seeded random actions, restarting episodes as they end."""
    rng = np.random.default_rng(action_seed)
    if start is None:
        obs, _ = env.reset(seed=seed)
    trace = []
    for _ in range(steps):
        if not env.agents:
            obs, _ = env.reset()
        acts = {a: _sample(env, rng) for a in env.agents}
        obs, rew, terms, truncs, infos = env.step(acts)
        trace.append((obs, rew, terms, truncs, {a: i.get("duration_s") for a, i in infos.items()},
                      {a: i["cost"] for a, i in infos.items()}))
    return trace


def _sample(env, rng):
    if env.action_mode == "velocity":
        return rng.uniform(-1, 1, 2).astype(np.float32)
    return int(rng.integers(env.mission.n_cells + 2))


def assert_same(t1, t2):
    assert len(t1) == len(t2)
    for s1, s2 in zip(t1, t2):
        obs1, obs2 = s1[0], s2[0]
        assert obs1.keys() == obs2.keys()
        for a in obs1:
            assert np.array_equal(obs1[a], obs2[a])
        assert s1[1:] == s2[1:]


@pytest.mark.slow
@pytest.mark.parametrize("action_mode", ["velocity", "waypoint"])
def test_two_thousand_steps_are_identical_for_the_same_seed(action_mode):
    kwargs = dict(mission="testbed", n_drones=4, action_mode=action_mode, max_cycles=700)
    t1 = rollout(mset_env.parallel_env(**kwargs), 2000)
    t2 = rollout(mset_env.parallel_env(**kwargs), 2000)
    assert_same(t1, t2)
    reports = [r for step in t1 for r in step[4].values() if r is not None]
    assert reports, "episodes ended within 2,000 steps, each with a report"
    t3 = rollout(mset_env.parallel_env(**kwargs), 200, seed=124)
    assert any(not np.array_equal(a[0]["drone_0"], b[0]["drone_0"]) for a, b in zip(t1, t3))


def test_pickled_env_continues_identically():
    env = mset_env.parallel_env(n_drones=4, max_cycles=700)
    env.reset(seed=5)
    rng = np.random.default_rng(0)
    for _ in range(300):  # well into the episode, with contacts and risk events
        env.step({a: _sample(env, rng) for a in env.agents})
    clone = pickle.loads(pickle.dumps(env))
    t1 = rollout(env, 2000, start=True)
    t2 = rollout(clone, 2000, start=True)
    assert_same(t1, t2)


def test_env_pickles_before_reset():
    env = pickle.loads(pickle.dumps(mset_env.parallel_env(n_drones=2)))
    assert_same(rollout(env, 200), rollout(mset_env.parallel_env(n_drones=2), 200))


SCRIPT = """
import hashlib, numpy as np, mset_env
env = mset_env.parallel_env(n_drones=4, max_cycles=400)
obs, _ = env.reset(seed=11)
rng = np.random.default_rng(3)
h = hashlib.sha256()
for _ in range(500):
    if not env.agents:
        obs, _ = env.reset()
    obs, rew, *_ = env.step({a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.agents})
    for a in sorted(obs):
        h.update(obs[a].tobytes()); h.update(np.float64(rew[a]).tobytes())
print(h.hexdigest())
"""


def test_same_result_in_another_process():
    out = [subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, check=True).stdout
           for _ in range(2)]
    namespace: dict = {}
    local = SCRIPT.replace("print(h.hexdigest())", "result = h.hexdigest()")
    exec(local, namespace)
    assert out[0].strip() == out[1].strip() == namespace["result"]


@pytest.mark.parametrize("action_mode,reward_mode", [("velocity", "team"), ("waypoint", "individual")])
def test_action_repeat_equals_repeating_the_action(action_mode, reward_mode):
    """One decision with action_repeat=k is k world steps with the same command, rewards and costs
    summed; the episode can end inside a decision."""
    k = 7
    fine = mset_env.parallel_env("testbed", n_drones=3, action_mode=action_mode, reward_mode=reward_mode,
                                 max_cycles=10_000)
    coarse = mset_env.parallel_env("testbed", n_drones=3, action_mode=action_mode, reward_mode=reward_mode,
                                   action_repeat=k, max_cycles=10_000)
    fine.reset(seed=4)
    obs_c, _ = coarse.reset(seed=4)
    rng = np.random.default_rng(0)
    for decision in range(40):
        if action_mode == "velocity":
            actions = {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in coarse.agents}
        else:
            actions = {a: int(rng.integers(1, 8)) for a in coarse.agents}
        summed = dict.fromkeys(coarse.agents, 0.0)
        cost = dict.fromkeys(coarse.agents, 0.0)
        for _ in range(k):
            obs_f, rew_f, _, _, info_f = fine.step(actions)
            for a in summed:
                summed[a] += rew_f[a]
                cost[a] += info_f[a]["cost"]
        obs_c, rew_c, _, _, info_c = coarse.step(actions)
        for a in summed:
            assert rew_c[a] == pytest.approx(summed[a], abs=1e-12)
            assert info_c[a]["cost"] == pytest.approx(cost[a], abs=1e-12)
            np.testing.assert_array_equal(obs_c[a][:7], obs_f[a][:7])  # state; time counts decisions
    assert fine.report() == coarse.report()
    assert coarse.num_cycles == 40 and fine.num_cycles == 40 * k
    assert coarse.team_return == pytest.approx(fine.team_return, abs=1e-9)


def test_team_return_is_the_sum_of_team_rewards():
    env = mset_env.parallel_env("testbed", n_drones=2, action_mode="waypoint", max_cycles=100)
    env.reset(seed=1)
    total = 0.0
    while env.agents:
        _, rewards, _, _, _ = env.step({"drone_0": 2, "drone_1": 5})
        total += rewards["drone_0"]
    assert total > 0 and env.team_return == pytest.approx(total, abs=1e-12)
    with pytest.raises(ValueError, match="action_repeat"):
        mset_env.parallel_env("testbed", action_repeat=0)


def test_resampled_missions_follow_the_episode_seed():
    env = mset_env.parallel_env("testbed", n_drones=2, resample_mission=True, max_cycles=5)
    maps = []
    for seed in (1, 2, 1):
        obs, _ = env.reset(seed=seed)
        maps.append(env.mission.requirements.copy())
        np.testing.assert_allclose(obs["drone_0"][11:17], maps[-1] / maps[-1].max(), rtol=1e-6)
    assert not np.array_equal(maps[0], maps[1]) and np.array_equal(maps[0], maps[2])
    env.reset()  # the generator goes on: yet another map
    assert not np.array_equal(env.mission.requirements, maps[0])
    fixed = mset_env.parallel_env("testbed", n_drones=2, max_cycles=5)
    fixed.reset(seed=1)
    assert np.array_equal(fixed.mission.requirements, [5, 9, 4, 5, 4, 8])
    with pytest.raises(ValueError, match="resample_mission needs a generated built-in mission"):
        mset_env.parallel_env(fixed.mission, resample_mission=True)
