"""The size-free observation (``observation="local"``): own state, the nearest cells and the nearest
drones, padded with masks; one shape for every mission and swarm size, waypoints that name a slot."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

import mset_env
from mset_env.sim.task import CELL, NEIGHBOUR, OWN

LOCAL = dict(observation="local")


@pytest.mark.parametrize("mission", ["testbed", "grid3x3", "mset-random3x3", "grid5x5"])
@pytest.mark.parametrize("n_drones", [1, 3, 9])
def test_one_shape_for_every_mission_and_swarm_size(mission, n_drones):
    for mode in ("velocity", "waypoint"):
        env = mset_env.parallel_env(mission, n_drones=n_drones, action_mode=mode, **LOCAL)
        obs, _ = env.reset(seed=0)
        space = env.observation_space("drone_0")
        assert space.shape == (OWN + CELL * 9 + NEIGHBOUR * 4,)
        assert all(space.contains(o) for o in obs.values())
        if mode == "waypoint":
            assert env.action_space("drone_0").n == 9 + 2  # hover, the nine slots, home


def test_the_nearest_cells_nearest_first_with_their_requirement_left_and_a_mask():
    env = mset_env.parallel_env("testbed", n_drones=1, action_mode="waypoint", **LOCAL)
    obs, _ = env.reset(seed=3)
    core = env.unwrapped.core
    layout = env.unwrapped.observation_layout()
    seen = layout.decode(obs["drone_0"])
    mission = core.missions[0]
    pos = core.world.pos[0, 0]
    order = np.argsort(np.hypot(*(mission.cell_centres - pos).T), kind="stable")
    m = mission.n_cells  # 6 cells, 9 slots: three are empty
    assert seen["cell_present"].tolist() == [True] * m + [False] * (9 - m)
    np.testing.assert_allclose(seen["cell_position"][:m], mission.cell_centres[order] - pos, atol=1e-6)
    np.testing.assert_allclose(seen["cell_half_size"][:m], mission.cell_sizes[order] / 2, atol=1e-6)
    req = mission.requirements
    np.testing.assert_allclose(seen["cell_left"][:m], (req / req.max())[order], atol=1e-6)  # nothing sensed yet
    assert not seen["cell_sensed"][:m].any() and not seen["cell_position"][m:].any()
    assert core.observer.slots[0, 0].tolist() == order.tolist() + [-1] * (9 - m)


def test_a_waypoint_names_a_slot_of_the_last_observation():
    env = mset_env.parallel_env("testbed", n_drones=2, action_mode="waypoint", **LOCAL)
    env.reset(seed=1)
    core = env.unwrapped.core
    slots = core.observer.slots[0].copy()
    env.step({"drone_0": 2, "drone_1": 1})  # drone 0: its second nearest cell; drone 1: its nearest
    assert core.controller.waypoint[0].tolist() == [slots[0, 1] + 1, slots[1, 0] + 1]
    env.step({"drone_0": 8, "drone_1": 10})  # an empty slot (6 cells) is "hover"; 10 = 9 + 1 is home
    assert core.controller.waypoint[0].tolist() == [0, core.missions[0].n_cells + 1]


def test_a_vector_env_in_the_local_observation_equals_single_envs_and_workers(tmp_path):
    b, n = 3, 4
    kwargs = dict(mission="grid3x3", n_drones=n, action_mode="waypoint", max_cycles=15, action_repeat=3, **LOCAL)
    venv = mset_env.vector_env(num_envs=b, **kwargs)
    sharded = mset_env.vector_env(num_envs=b, num_workers=2, **kwargs)
    singles = [mset_env.parallel_env(**kwargs) for _ in range(b)]
    obs, _ = venv.reset(seed=5)
    assert sharded.reset(seed=5)[0].tobytes() == obs.tobytes()
    for i, env in enumerate(singles):
        env.reset(seed=5 + i)
    rng = np.random.default_rng(0)
    for t in range(40):
        actions = rng.integers(0, 11, (b, n))
        resetting = venv.batch.ended.copy()
        obs, rewards, *_ = venv.step(actions)
        obs2, rewards2, *_ = sharded.step(actions)
        assert obs.tobytes() == obs2.tobytes() and rewards.tobytes() == rewards2.tobytes()
        for i, env in enumerate(singles):
            o = env.reset()[0] if resetting[i] else env.step({a: actions[i, k] for k, a in enumerate(env.agents)})[0]
            assert obs[i].tobytes() == np.stack([o[a] for a in env.possible_agents]).tobytes(), f"step {t}"
    sharded.close()


@pytest.mark.parametrize("action_mode", ["velocity", pytest.param("waypoint", marks=pytest.mark.slow)])
def test_pettingzoo_api_and_seed_tests_in_the_local_observation(action_mode):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parallel_api_test(mset_env.parallel_env(n_drones=3, action_mode=action_mode, **LOCAL), num_cycles=300)
        parallel_seed_test(lambda: mset_env.parallel_env(n_drones=3, action_mode=action_mode, **LOCAL))


def test_bad_observation_settings_are_refused_naming_them():
    with pytest.raises(ValueError, match="observation"):
        mset_env.parallel_env(observation="global")
    with pytest.raises(ValueError, match="n_cells_observed"):
        mset_env.parallel_env(observation="local", n_cells_observed=0)


@pytest.mark.parametrize("observation", ["cells", "local"])
def test_sensed_so_far_saturates_at_the_cap_in_observations_and_state(observation):
    """Over-sensing stays visible up to ``sensed_cap`` requirements (2 by default)."""
    for cap in (2.0, 10.0):
        env = mset_env.parallel_env("testbed", n_drones=1, observation=observation, sensed_cap=cap)
        obs, _ = env.reset(seed=0)
        core = env.unwrapped.core
        core.world.sensing_s[0] = core.missions[0].required_s * 7.0  # 7 requirements sensed in every cell
        o = core.observe()[0, 0]
        seen = env.unwrapped.observation_layout().decode(o)
        sensed = seen["sensed"] if observation == "cells" else seen["cell_sensed"][:6]
        assert np.allclose(sensed, min(7.0, cap))
        assert env.observation_space("drone_0").contains(o)
        state = env.state()
        assert np.allclose(state[-6:], min(7.0, cap)) and env.state_space.contains(state)
