"""PettingZoo and Gymnasium conformance for every registered id, action mode and swarm size."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pettingzoo
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from pettingzoo.test import api_test, parallel_api_test

import mset_env

# Warnings we accept while every other warning is an error: (message regex, why). Keep it short.
ALLOWED_WARNINGS: list[tuple[str, str]] = [
    # None is needed today; add an entry only with the reason it is harmless.
]




@pytest.fixture
def warnings_as_errors():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for pattern, _why in ALLOWED_WARNINGS:
            warnings.filterwarnings("ignore", message=pattern)
        yield


def test_make_right_after_import():
    env = pettingzoo.make("parallel", "mset/Testbed-v2")
    assert isinstance(env, pettingzoo.ParallelEnv)
    central = gymnasium.make("mset/TestbedCentral-v2")
    obs, _ = central.reset(seed=0)
    assert central.observation_space.contains(obs)


def test_ids_are_generated_for_each_scenario():
    ids = mset_env.pettingzoo_ids()
    assert "mset/Testbed-v2" in ids and "mset/Grid3x3-v2" in ids and "mset/Grid10x10Traffic-v2" in ids
    assert len(ids) == len(set(ids)) == len(mset_env.gymnasium_ids())
    for pz_id in ids:
        assert pz_id in pettingzoo.parallel_registry and pz_id in pettingzoo.aec_registry
    for gym_id in mset_env.gymnasium_ids():
        assert gym_id in gymnasium.registry


# The fast tier runs the full API tests on one id per action mode and swarm size (the testbed's);
# every other id gets them in the slow tier, and a cheap make/reset/step in the fast one.
FAST_ID = "mset/Testbed-v2"
OTHER_IDS = [i for i in mset_env.pettingzoo_ids() if i != FAST_ID]


def _ids(fast: str, others: list[str]):
    return [fast] + [pytest.param(i, marks=pytest.mark.slow) for i in others]


@pytest.mark.parametrize("action_mode", ["velocity", "waypoint"])
@pytest.mark.parametrize("env_id", mset_env.pettingzoo_ids())
def test_every_id_makes_resets_and_steps(env_id, action_mode):
    env = pettingzoo.make("parallel", env_id, n_drones=2, action_mode=action_mode)
    obs, _ = env.reset(seed=0)
    for k, a in enumerate(env.possible_agents):
        env.action_space(a).seed(k)
    for _ in range(3):
        if not env.agents:  # e.g. the mission task: "return and land" on the pad ends a drone's mission
            obs, _ = env.reset()
        obs, *_ = env.step({a: env.action_space(a).sample() for a in env.agents})
    assert obs and all(env.observation_space(a).contains(o) for a, o in obs.items())
    central_id = env_id.replace("-v2", "Central-v2")
    central = gymnasium.make(central_id, n_drones=2, action_mode=action_mode)
    central.reset(seed=0)
    central.action_space.seed(0)
    central.step(central.action_space.sample())


@pytest.mark.parametrize("n_drones", [1, 2, 4, 8])
@pytest.mark.parametrize("action_mode", ["velocity", "waypoint"])
@pytest.mark.parametrize("env_id", _ids(FAST_ID, OTHER_IDS))
def test_parallel_api(env_id, action_mode, n_drones, warnings_as_errors):
    env = pettingzoo.make("parallel", env_id, n_drones=n_drones, action_mode=action_mode)
    parallel_api_test(env, num_cycles=1000)


@pytest.mark.parametrize("env_id", _ids(FAST_ID, OTHER_IDS))
def test_aec_api(env_id, warnings_as_errors):
    env = pettingzoo.make("aec", env_id, n_drones=3)
    api_test(env, num_cycles=200)


@pytest.mark.parametrize("action_mode", ["velocity", "waypoint"])
def test_aec_api_both_modes(action_mode, warnings_as_errors):
    api_test(mset_env.env(n_drones=4, action_mode=action_mode), num_cycles=500)


@pytest.mark.parametrize("env_id", _ids("mset/TestbedCentral-v2", mset_env.gymnasium_ids()[1:]))
def test_gymnasium_check_env(env_id, warnings_as_errors):
    env = gymnasium.make(env_id, n_drones=2)
    gym_check_env(env.unwrapped, skip_render_check=True)


@pytest.mark.parametrize("action_mode", ["velocity", "waypoint"])
def test_gymnasium_check_env_render(action_mode, warnings_as_errors):
    pytest.importorskip("pygame", reason="Gymnasium's render check opens every render mode, 'human' needs "
                                         "the render extra")
    env = gymnasium.make("mset/TestbedCentral-v2", action_mode=action_mode, render_mode="rgb_array")
    gym_check_env(env.unwrapped)


@pytest.mark.parametrize("env_id", ["mset/TestbedCentral-v2", "mset/Grid5x5GaussianCentral-v2"])
def test_sb3_check_env(env_id):
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    env = gymnasium.make(env_id, n_drones=3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sb3_checker.check_env(env.unwrapped, warn=True)


def test_spaces_are_identical_and_cached():
    env = mset_env.parallel_env(n_drones=3)
    first = env.observation_space("drone_0")
    assert all(env.observation_space(a) is first for a in env.possible_agents)
    assert all(env.action_space(a) is env.action_space("drone_0") for a in env.possible_agents)
    assert np.all(np.isfinite(first.low)) and np.all(np.isfinite(first.high))


def test_state_matches_state_space():
    env = mset_env.parallel_env(n_drones=4)
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    for _ in range(50):
        state = env.state()
        assert env.state_space.contains(state)
        env.step({a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.agents})


def test_episode_ends_for_all_at_once():
    env = mset_env.parallel_env(n_drones=3, max_cycles=30)
    env.reset(seed=0)
    for _ in range(30):
        _, _, terms, truncs, _ = env.step({a: np.zeros(2, np.float32) for a in env.agents})
    assert env.agents == []
    assert all(truncs.values()) and not any(terms.values())
