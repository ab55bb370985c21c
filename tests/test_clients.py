"""Client libraries used as their docs say: TorchRL's PettingZoo and Gym wrappers."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import mset_env


@pytest.mark.slow
def test_torchrl_pettingzoo_wrapper_rolls_out_across_episode_ends():
    pz = pytest.importorskip("torchrl.envs.libs.pettingzoo")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # TorchRL warns that it was tested with another PettingZoo
        env = pz.PettingZooWrapper(env=mset_env.parallel_env(n_drones=2, max_cycles=40), use_mask=True)
        td = env.rollout(300, break_when_any_done=False)
    assert td.batch_size == (300,)
    done = td["next", "drone", "done"][:, 0, 0]
    assert int(done.sum()) >= 7  # 300 steps of 40-step episodes
    info = td["next", "drone", "info"]
    assert {"cost", "mismatch_pct", "risk_ratio", "energy_j"} <= set(info.keys())
    ends = done.nonzero().flatten()
    assert np.isfinite(info["mismatch_pct"][ends].numpy()).all()


def test_torchrl_gym_env_builds_the_central_id():
    gym = pytest.importorskip("torchrl.envs.libs.gym")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.GymEnv("mset/TestbedCentral-v2", n_drones=2, max_cycles=20)
        td = env.rollout(30, break_when_any_done=False)
    assert td["next", "reward"].shape == (30, 1)
    assert env.observation_spec["observation"].shape[-1] == 2 * mset_env.parallel_env(n_drones=2).observation_space("drone_0").shape[0]
