"""RL training with stable-baselines3: a model trains, runs as a policy, and reproduces."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("supersuit")

import mset_env  # noqa: E402
from mset_env.baselines.policy import make_policy, run_episode  # noqa: E402
from mset_env.cli import main  # noqa: E402
from mset_env.train_sb3 import SB3Config, make_vec_env, train  # noqa: E402

SMALL = dict(timesteps=2048, n_envs=2, n_steps=256, batch_size=256, n_epochs=2, max_cycles=200)


def _params(path):
    from stable_baselines3 import PPO

    return [p.detach().numpy().copy() for p in PPO.load(path, device="cpu").policy.parameters()]


def test_sb3_trains_and_the_saved_model_flies_in_mset_run(tmp_path, capsys):
    assert main(["train", "sb3", "--timesteps", "2048", "--n-envs", "2", "--max-cycles", "20",
                 "--out", str(tmp_path / "run")]) == 0
    model = tmp_path / "run" / "model.zip"
    assert model.exists() and (tmp_path / "run" / "logs" / "progress.csv").exists()
    meta = json.loads((tmp_path / "run" / "config.json").read_text())
    assert meta["config"]["timesteps"] == 2048
    capsys.readouterr()
    assert meta["config"]["action_repeat"] == 10  # the recipe: one decision per second
    assert main(["run", "--policy", str(model), "--drones", "2", "--action-mode", "waypoint", "--max-cycles", "20",
                 "--env", "action_repeat=10", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["duration_s"] == pytest.approx(20.0)
    assert main(["run", "--policy", str(model), "--drones", "2"]) == 2  # a velocity-mode env: refused
    assert "the model acts in Discrete" in capsys.readouterr().err
    assert main(["run", "--policy", str(model), "--drones", "2", "--action-mode", "waypoint"]) == 2
    assert "trained with action_repeat=10" in capsys.readouterr().err  # another decision period: refused
    env = mset_env.parallel_env("testbed", n_drones=2, action_mode="waypoint", max_cycles=20, action_repeat=10)
    report = run_episode(env, make_policy(str(model)), seed=1)
    assert report.n_drones == 2 and report.duration_s > 0


def test_seeded_training_is_reproducible(tmp_path):
    import torch

    torch.set_num_threads(1)
    a = train(SB3Config(seed=3, **SMALL), tmp_path / "a")
    b = train(SB3Config(seed=3, **SMALL), tmp_path / "b")
    c = train(SB3Config(seed=4, **SMALL), tmp_path / "c")
    pa, pb, pc = _params(a), _params(b), _params(c)
    assert all(np.array_equal(x, y) for x, y in zip(pa, pb))
    assert any(not np.array_equal(x, y) for x, y in zip(pa, pc))


def test_the_vector_env_can_be_seeded():
    venv = make_vec_env(SB3Config(n_envs=2, max_cycles=50))
    assert len(venv.seed(5)) == venv.num_envs
    first = venv.reset()
    venv.seed(5)
    assert np.array_equal(first, venv.reset())
    venv.close()


def test_rllib_trains_one_iteration_and_its_checkpoint_flies(tmp_path, capsys):
    pytest.importorskip("ray.rllib")
    assert main(["train", "rllib", "--iterations", "1", "--train-batch-size", "400", "--max-cycles", "20",
                 "--out", str(tmp_path / "rl")]) == 0
    checkpoint = tmp_path / "rl" / "checkpoint"
    assert (checkpoint / "rllib_checkpoint.json").exists()
    assert (tmp_path / "rl" / "progress.csv").read_text().count("\n") == 2
    capsys.readouterr()
    assert main(["run", "--policy", str(checkpoint), "--drones", "2", "--action-mode", "waypoint", "--max-cycles",
                 "20", "--env", "action_repeat=10", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["n_drones"] == 2
    env = mset_env.parallel_env("testbed", n_drones=2, action_mode="waypoint", max_cycles=50)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="trained with action_repeat=10"):
        make_policy(str(checkpoint)).reset(env, seed=0)
    env = mset_env.parallel_env("testbed", n_drones=2, action_mode="velocity", max_cycles=50)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="acts in"):
        make_policy(str(checkpoint)).reset(env, seed=0)


def test_one_policy_can_train_on_several_drone_counts(tmp_path, capsys):
    venv = make_vec_env(SB3Config(n_drones=(2, 3), n_envs=2, max_cycles=5))
    assert venv.num_envs == 2 * (2 + 3)
    obs = venv.reset()
    assert obs.shape == (10, venv.observation_space.shape[0])
    venv.close()
    with pytest.raises(ValueError, match="n_drones must be a positive integer"):
        make_vec_env(SB3Config(n_drones=(2, 0)))
    assert main(["train", "sb3", "--drones", "1", "2", "--timesteps", "300", "--n-envs", "1", "--max-cycles", "5",
                 "--out", str(tmp_path / "mixed")]) == 0
    assert json.loads((tmp_path / "mixed" / "config.json").read_text())["config"]["n_drones"] == [1, 2]
    assert main(["train", "rllib", "--drones", "1", "2", "--out", str(tmp_path / "r")]) == 2
    assert "--drones takes one count" in capsys.readouterr().err
