"""RL training with stable-baselines3: a model trains, runs as a policy, and reproduces."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("supersuit")

import mset_env  # noqa: E402
from mset_env.policies.policy import make_policy, run_episode  # noqa: E402
from mset_env.cli import main  # noqa: E402
from mset_env.sim.core import make_settings  # noqa: E402
from mset_env.train.sb3 import (DroneSlotVecEnv, SB3Config, make_supersuit_vec_env, make_vec_env,  # noqa: E402
                                train)

SMALL = dict(timesteps=2048, worlds_per_size=2, n_steps=64, batch_size=288, n_epochs=2, max_cycles=200)
LAND = 7  # the testbed's waypoint "go home and land" (M + 1, six cells)


def _params(path):
    with np.load(path, allow_pickle=False) as data:
        return [data[name] for name in sorted(data.files)]


@pytest.mark.slow
def test_sb3_trains_and_the_saved_model_flies_in_mset_run(tmp_path, capsys):
    assert main(["train", "sb3", "--drones", "2", "--timesteps", "2048", "--max-cycles", "20",
                 "--out", str(tmp_path / "run")]) == 0
    model = tmp_path / "run" / "model.npz"  # weights-only: loads without the trust flag
    assert model.exists() and (tmp_path / "run" / "logs" / "progress.csv").exists()
    assert not list((tmp_path / "run").glob("*.zip"))
    meta = json.loads((tmp_path / "run" / "model.json").read_text())
    assert meta["training"]["timesteps"] == 2048 and meta["format"] == "mset-env-policy"
    capsys.readouterr()
    assert meta["env"]["action_repeat"] == 10  # the recipe: one decision per second
    assert main(["run", "--policy", str(model), "--drones", "2", "--action-mode", "waypoint", "--max-cycles", "20",
                 "--env", "action_repeat=10", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["duration_s"] == pytest.approx(20.0)
    # By default a model flies in its own settings (waypoint mode, 10 world steps a decision, its task).
    assert main(["run", "--policy", str(model), "--drones", "2", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["duration_s"] == pytest.approx(20.0)
    assert main(["run", "--policy", str(model), "--drones", "2", "--action-mode", "velocity"]) == 2
    assert "the model acts in Discrete" in capsys.readouterr().err  # a velocity-mode env: refused
    assert main(["run", "--policy", str(model), "--drones", "2", "--env", "action_repeat=1"]) == 2
    assert "trained with action_repeat=10" in capsys.readouterr().err  # another decision period: refused
    assert main(["run", "--policy", str(model), "--drones", "2", "--env", "task=sensing"]) == 2
    assert "trained with task='mission'" in capsys.readouterr().err  # another task: refused
    env = mset_env.parallel_env("testbed", n_drones=2, action_mode="waypoint", max_cycles=20, action_repeat=10,
                                task="mission", waypoint_control="safe")
    report = run_episode(env, make_policy(str(model)), seed=1)
    assert report.n_drones == 2 and report.duration_s > 0


@pytest.mark.slow  # several seconds: CI runs it with the slow tier
def test_seeded_training_is_reproducible(tmp_path):
    import torch

    torch.set_num_threads(1)
    a = train(SB3Config(seed=3, **SMALL), tmp_path / "a")
    b = train(SB3Config(seed=3, **SMALL), tmp_path / "b")
    c = train(SB3Config(seed=4, **SMALL), tmp_path / "c")
    pa, pb, pc = _params(a), _params(b), _params(c)
    assert all(np.array_equal(x, y) for x, y in zip(pa, pb))
    assert any(not np.array_equal(x, y) for x, y in zip(pa, pc))


@pytest.mark.parametrize("make", [make_vec_env, make_supersuit_vec_env])
def test_the_vector_env_can_be_seeded(make):
    venv = make(SB3Config(worlds_per_size=2, n_envs=2, max_cycles=50))
    assert len(venv.seed(5)) == venv.num_envs == 20  # 2 x (1 + 2 + 3 + 4) drone slots
    first = venv.reset()
    venv.seed(5)
    assert np.array_equal(first, venv.reset())
    venv.seed(6)
    assert not np.array_equal(first, venv.reset())
    venv.close()


def test_the_native_and_the_supersuit_vector_envs_start_alike():
    config = SB3Config(n_drones=(2, 3), worlds_per_size=1, n_envs=1)
    native, supersuit = make_vec_env(config), make_supersuit_vec_env(config)
    native.seed(4), supersuit.seed(4)
    assert np.array_equal(native.reset(), supersuit.reset())


def _slot_env(n_drones=(2, 3), worlds=2, action_mode="waypoint", max_cycles=6) -> DroneSlotVecEnv:
    return DroneSlotVecEnv([make_settings("test", "testbed", n, action_mode, max_cycles, action_repeat=10)
                            for n in n_drones], worlds)


def test_the_slot_env_steps_each_world_as_the_pettingzoo_env_and_restarts_it_in_the_same_step():
    venv = _slot_env()
    # World j of the slot env is a PettingZoo env reset with seed 11 + j, then reset without a seed.
    refs = [mset_env.parallel_env("testbed", n_drones=n, action_mode="waypoint", max_cycles=6, action_repeat=10)
            for n in (2, 2, 3, 3)]
    slots = [(j, a) for j, ref in enumerate(refs) for a in ref.possible_agents]
    slots_of = [[k for k, (w, _) in enumerate(slots) if w == j] for j in range(len(refs))]
    assert venv.num_envs == len(slots) == 10
    assert venv.seed(11) == [11 + j for j, _ in slots]
    obs = venv.reset()
    ref_obs = [ref.reset(seed=11 + j)[0] for j, ref in enumerate(refs)]
    assert np.array_equal(obs, [ref_obs[j][a] for j, a in slots])
    rng = np.random.default_rng(0)
    decision = [0] * len(refs)
    ends = set()
    for _ in range(14):
        # Worlds 0 and 2 fly to cell 3 and land (they terminate); worlds 1 and 3 fly at random (time limit).
        plans = [np.full(len(ref.possible_agents), 3 if decision[j] < 2 else LAND) if j % 2 == 0
                 else rng.integers(0, LAND + 1, len(ref.possible_agents)) for j, ref in enumerate(refs)]
        obs, rewards, dones, infos = venv.step(np.concatenate(plans))
        assert obs.shape == (10, venv.observation_space.shape[0]) and obs.dtype == np.float32
        assert rewards.shape == dones.shape == (10,) and rewards.dtype == np.float32 and dones.dtype == bool
        assert len(infos) == 10 and all(venv.observation_space.contains(o) for o in obs)
        for j, ref in enumerate(refs):
            o, r, terminated, truncated, info = ref.step(dict(zip(ref.possible_agents, plans[j].tolist())))
            decision[j] += 1
            ended = not ref.agents
            for k in slots_of[j]:
                a = slots[k][1]
                assert dones[k] == ended and ("terminal_observation" in infos[k]) == ended
                assert rewards[k] == np.float32(r[a]) and infos[k]["cost"] == info[a]["cost"]
                if ended:
                    assert np.array_equal(infos[k]["terminal_observation"], o[a])
                    assert infos[k]["TimeLimit.truncated"] == (truncated[a] and not terminated[a])
            if ended:
                ends.add("terminated" if terminated[ref.possible_agents[0]] else "truncated")
                o, _ = ref.reset()
                decision[j] = 0
            assert np.array_equal(obs[slots_of[j]], list(o.values()))
    assert ends == {"terminated", "truncated"}


def test_the_slot_env_answers_what_sb3_asks_a_vector_env():
    from stable_baselines3.common.monitor import Monitor

    venv = _slot_env()
    assert venv.get_attr("render_mode") == [None] * 10 and venv.render_mode is None
    assert venv.env_is_wrapped(Monitor) == [False] * 10
    assert venv.get_attr("n", [0, 3, 4, 9]) == [2, 2, 3, 3]  # a slot's environment is its swarm size's core
    assert [s.max_cycles for s in venv.env_method("set_max_cycles", 9, indices=[5, 6])] == [9, 9]
    assert [c.settings.max_cycles for c in venv.cores] == [6, 9]
    venv.set_attr("tag", "small swarms", indices=[0, 1])
    assert venv.cores[0].tag == "small swarms" and not hasattr(venv.cores[1], "tag")
    venv.reset()
    with pytest.raises(ValueError, match=r"actions have shape \(10, 2\), expected \(10,\)"):
        venv.step_async(np.zeros((10, 2)))
    with pytest.raises(ValueError, match="slot 7.* is 8, outside 0..7"):
        venv.step(np.array([0] * 7 + [8] + [0] * 2))

    velocity = _slot_env(action_mode="velocity")
    assert velocity.action_space.shape == (2,) and velocity.action_space.dtype == np.float32
    velocity.reset()
    obs, rewards, dones, infos = velocity.step(np.zeros((10, 2), np.float32))
    assert obs.shape == (10, velocity.observation_space.shape[0]) and not dones.any()
    with pytest.raises(ValueError, match="share the action space"):
        DroneSlotVecEnv([make_settings("test", "testbed", 2, "waypoint"), make_settings("test", "testbed", 3)], 1)
    with pytest.raises(ValueError, match="worlds_per_size must be an integer >= 1"):
        make_vec_env(SB3Config(worlds_per_size=0))


@pytest.mark.slow  # several seconds: CI runs it with the slow tier
def test_rllib_trains_one_iteration_and_its_checkpoint_flies(tmp_path, capsys):
    pytest.importorskip("ray.rllib")
    assert main(["train", "rllib", "--iterations", "1", "--train-batch-size", "400", "--max-cycles", "20",
                 "--out", str(tmp_path / "rl")]) == 0
    checkpoint = tmp_path / "rl" / "checkpoint"
    assert (checkpoint / "rllib_checkpoint.json").exists()
    assert (tmp_path / "rl" / "progress.csv").read_text().count("\n") == 2
    capsys.readouterr()
    run = ["--drones", "2", "--action-mode", "waypoint", "--max-cycles", "20", "--env", "action_repeat=10", "--json"]
    assert main(["run", "--policy", str(checkpoint), *run]) == 2  # a checkpoint unpickles: refused without trust
    assert "--trust-model" in capsys.readouterr().err
    assert main(["run", "--policy", str(checkpoint), "--trust-model", *run]) == 0
    from_checkpoint = json.loads(capsys.readouterr().out)
    assert from_checkpoint["n_drones"] == 2
    assert main(["run", "--policy", str(tmp_path / "rl" / "model.npz"), *run]) == 0  # weights-only: no flag
    assert json.loads(capsys.readouterr().out) == from_checkpoint  # the same greedy actions, the same flight
    # The checkpoint of a whole-mission training flies in mset bench, in its own mode and task.
    assert main(["bench", "--methods", str(checkpoint), "epos", "--trust-model", "--drones", "2", "--maps", "1000-1000",
                 "--out", str(tmp_path / "bench"), "--workers", "1"]) == 0
    rows = [json.loads(line) for line in (tmp_path / "bench" / "runs.jsonl").read_text().splitlines()]
    assert {(r["method"], r["action_mode"]) for r in rows} == {(str(checkpoint), "waypoint"), ("epos", "velocity")}
    env = mset_env.parallel_env("testbed", n_drones=2, action_mode="waypoint", max_cycles=50, task="mission",
                                waypoint_control="safe")
    env.reset(seed=0)
    for model in (str(checkpoint), str(tmp_path / "rl")):
        with pytest.raises(ValueError, match="trained with action_repeat=10"):
            make_policy(model, trust=True).reset(env, seed=0)
    env = mset_env.parallel_env("testbed", n_drones=2, action_mode="velocity", max_cycles=50)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="acts in"):
        make_policy(str(checkpoint), trust=True).reset(env, seed=0)


@pytest.mark.slow
def test_one_policy_can_train_on_several_drone_counts(tmp_path, capsys):
    venv = make_vec_env(SB3Config(n_drones=(2, 3), worlds_per_size=2, max_cycles=5))
    assert venv.num_envs == 2 * (2 + 3)
    obs = venv.reset()
    assert obs.shape == (10, venv.observation_space.shape[0])
    venv.close()
    with pytest.raises(ValueError, match="n_drones must be a positive integer"):
        make_vec_env(SB3Config(n_drones=(2, 0)))
    assert main(["train", "sb3", "--drones", "1", "2", "--timesteps", "300", "--max-cycles", "5",
                 "--out", str(tmp_path / "mixed")]) == 0
    assert json.loads((tmp_path / "mixed" / "model.json").read_text())["env"]["n_drones"] == [1, 2]
    assert main(["train", "rllib", "--drones", "1", "2", "--out", str(tmp_path / "r")]) == 2
    assert "--drones takes one count" in capsys.readouterr().err
