"""The native vector env as a batched TorchRL env (skipped without TorchRL)."""

from __future__ import annotations

import numpy as np
import pytest

import mset_env

# The slow tier: importing TorchRL takes about 9 s, which the fast tier's collection would pay even
# for deselected tests; so it is imported by the fixture, when a test of this module runs.
pytestmark = pytest.mark.slow


@pytest.fixture(autouse=True, scope="module")
def _torchrl():
    global torch, check_env_specs, MsetTorchEnv
    torch = pytest.importorskip("torch")
    pytest.importorskip("torchrl")
    from torchrl.envs.utils import check_env_specs

    from mset_env.train.torchrl_env import MsetTorchEnv


def test_the_torchrl_env_is_the_vector_env_world_by_world():
    kwargs = dict(action_mode="waypoint", max_cycles=6, task="mission", resample_mission=True, mission_seeds=(0, 1000))
    env = MsetTorchEnv("testbed", 2, 3, seed=5, **kwargs)
    check_env_specs(env)
    assert env.group_map == {"drone": ["drone_0", "drone_1"]} and env.batch_size == (3,)
    env.set_seed(5)
    torch.manual_seed(0)
    td = env.rollout(14, break_when_any_done=False)
    # the same actions on the vector env (autoreset DISABLED, reset of the ended worlds, as TorchRL does)
    venv = mset_env.vector_env("testbed", 2, 3, autoreset_mode="disabled", **kwargs)
    obs, _ = venv.reset(seed=5)
    assert np.array_equal(td["drone", "observation"][:, 0].numpy(), obs)
    for t in range(14):
        obs, rewards, term, trunc, infos = venv.step(td["drone", "action"][:, t].numpy())
        assert np.array_equal(td["next", "drone", "observation"][:, t].numpy(), obs)
        assert np.array_equal(td["next", "drone", "reward"][:, t, :, 0].numpy(), rewards.astype(np.float32))
        assert np.array_equal(td["next", "drone", "info", "cost"][:, t].numpy(), infos["cost"].astype(np.float32))
        assert np.array_equal(td["next", "done"][:, t, 0].numpy(), term | trunc)
        assert np.array_equal(td["next", "state"][:, t].numpy(), venv.state())
        ended = term | trunc
        if ended.any():
            report = infos["report"]
            assert np.allclose(td["next", "mission", "mismatch_pct"][:, t].numpy()[ended], report["mismatch_pct"][ended])
            assert np.all(td["next", "mission", "mismatch_pct"][:, t].numpy()[~ended] == 0)
            venv.reset(options={"reset_mask": ended})
        if t + 1 < 14:  # the next step starts from the reset worlds' first observations
            assert np.array_equal(td["drone", "observation"][:, t + 1].numpy(), venv.batch.observe())
    assert td["next", "done"].sum() == 6  # every world ended twice (6 decisions each)
    with pytest.raises(ValueError, match="autoreset_mode is not an argument"):
        MsetTorchEnv("testbed", 2, 1, autoreset_mode="same_step")
    env.close()


def test_velocity_actions_and_a_bad_action_name_the_problem():
    env = MsetTorchEnv("testbed", 3, 2, action_mode="velocity", max_cycles=4, seed=0)
    check_env_specs(env)
    td = env.reset()
    td["drone", "action"] = torch.full((2, 3, 2), float("nan"))
    with pytest.raises(ValueError, match="env 0, drone_0"):
        env.step(td)
    env.close()


def test_a_landed_drone_has_one_action_and_its_actions_change_nothing():
    kwargs = dict(action_mode="waypoint", max_cycles=200, task="mission", waypoint_control="safe")
    env = MsetTorchEnv("testbed", 3, 4, seed=1, **kwargs)
    torch.manual_seed(1)
    td = env.rollout(150, break_when_any_done=False)
    mask = td["next", "drone", "action_mask"]
    landed = ~mask[..., 1]
    assert landed.any() and (~landed).any()
    assert mask[landed].sum(-1).eq(1).all() and mask[landed][:, 0].all() and mask[~landed].all()
    # the same actions but random ones for the drones that had landed: the same flights
    actions = td["drone", "action"].numpy()
    before = td["drone", "action_mask"].numpy()[..., 1]  # the mask the action was chosen under
    other = np.where(before, actions, np.random.default_rng(0).integers(0, mask.shape[-1], actions.shape))
    assert (other != actions).any()
    for acts in (actions, other):
        venv = mset_env.vector_env("testbed", 3, 4, autoreset_mode="disabled", **kwargs)
        venv.reset(seed=1)
        rewards = []
        for t in range(150):
            _, r, term, trunc, _ = venv.step(acts[:, t])
            rewards.append(r)
            if (term | trunc).any():
                venv.reset(options={"reset_mask": term | trunc})
        if acts is actions:
            first = (venv.state(), rewards)
    assert np.array_equal(first[0], venv.state()) and np.array_equal(np.array(first[1]), np.array(rewards))
    env.close()



def test_a_seed_reaches_each_world_at_its_next_reset_full_or_partial():
    kwargs = dict(action_mode="waypoint", max_cycles=50, task="mission", resample_mission=True,
                  mission_seeds=(0, 1000))
    env = MsetTorchEnv("testbed", 2, 3, seed=0, **kwargs)
    td = env.reset()
    env.set_seed(7)
    partial = td.clone()
    partial["_reset"] = torch.tensor([[True], [False], [False]])
    after = env.reset(partial)
    fresh = mset_env.vector_env("testbed", 2, 3, autoreset_mode="disabled", **kwargs)
    first, _ = fresh.reset(seed=[7, 1, 2])  # world 0 takes seed 7 + 0; worlds 1 and 2 keep seeds 1 and 2
    assert np.array_equal(after["drone", "observation"].numpy(), first)
    full = env.reset()  # worlds 1 and 2 still have the seed pending; world 0 continues its generator
    expected, _ = fresh.reset(seed=[None, 8, 9])
    assert np.array_equal(full["drone", "observation"][1:].numpy(), expected[1:])
    env.close()
