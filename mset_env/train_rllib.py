"""Training with RLlib: multi-agent PPO with one shared policy, locally or on a Ray cluster.

The parallel environment is wrapped in RLlib's ``ParallelPettingZooEnv``; every drone maps to the
policy ``shared``. ``address`` connects to a running Ray cluster; by default a local Ray is
started. Needs the ``ray`` extra (``pip install "mset-env[ray]"``).
"""

from __future__ import annotations

import csv
import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .baselines.policy import Policy, check_trained_model, training_settings

__all__ = ["RLlibConfig", "train", "RLlibPolicy", "load_rllib_policy", "ENV_NAME"]

ENV_NAME = "mset_parallel"


@dataclass
class RLlibConfig:
    mission: str = "testbed"
    n_drones: int = 2
    action_mode: str = "waypoint"
    max_cycles: int = 60
    action_repeat: int = 10
    env_kwargs: dict = field(default_factory=dict)
    iterations: int = 50
    num_env_runners: int = 0
    address: str | None = None
    seed: int = 0
    train_batch_size: int = 2000
    minibatch_size: int = 250
    num_epochs: int = 5
    lr: float = 3e-4
    gamma: float = 0.995


def _env_creator(env_config: dict):
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    import mset_env

    return ParallelPettingZooEnv(mset_env.parallel_env(**env_config))


def _algo_config(config: RLlibConfig):
    try:
        from ray.rllib.algorithms.ppo import PPOConfig
        from ray.tune.registry import register_env
    except ImportError as exc:
        raise ImportError("RLlib training needs the ray extra: pip install 'mset-env[ray]'") from exc
    register_env(ENV_NAME, _env_creator)
    env_config = dict(mission=config.mission, n_drones=config.n_drones, action_mode=config.action_mode,
                      max_cycles=config.max_cycles, action_repeat=config.action_repeat, **config.env_kwargs)
    return (PPOConfig()
            .environment(ENV_NAME, env_config=env_config)
            .multi_agent(policies={"shared"}, policy_mapping_fn=_shared)
            .env_runners(num_env_runners=config.num_env_runners)
            .training(train_batch_size=config.train_batch_size, minibatch_size=config.minibatch_size,
                      num_epochs=config.num_epochs, lr=config.lr, gamma=config.gamma)
            .debugging(seed=config.seed))


def _shared(agent_id, *args, **kwargs) -> str:
    return "shared"


def train(config: RLlibConfig, out_dir: str | os.PathLike) -> Path:
    """Train; write the checkpoint (``checkpoint/``), ``progress.csv`` and ``config.json``."""
    import ray

    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    started = False
    if not ray.is_initialized():
        ray.init(address=config.address, include_dashboard=False, log_to_driver=False,
                 ignore_reinit_error=True)
        started = True
    try:
        algo = _algo_config(config).build_algo()
        start = time.perf_counter()
        with (out / "progress.csv").open("w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(["iteration", "env_steps", "episode_return_mean", "seconds"])
            for it in range(config.iterations):
                result = algo.train()
                runners = result.get("env_runners", {})
                writer.writerow([it + 1, runners.get("num_env_steps_sampled_lifetime"),
                                 runners.get("episode_return_mean"), round(time.perf_counter() - start, 2)])
                handle.flush()
        checkpoint = out / "checkpoint"
        algo.save(str(checkpoint))
        algo.stop()
        (out / "config.json").write_text(json.dumps({"framework": "rllib", "algorithm": "PPO",
                                                     "config": asdict(config)}, indent=2))
        return checkpoint
    finally:
        if started:
            ray.shutdown()


class RLlibPolicy(Policy):
    """An RLlib checkpoint's shared module as a policy (greedy actions)."""

    name = "rllib"

    def __init__(self, path: str | os.PathLike) -> None:
        from ray.rllib.core.rl_module.rl_module import RLModule

        self.path = Path(path)
        module_dir = self.path / "learner_group" / "learner" / "rl_module" / "shared"
        if not module_dir.is_dir():
            raise ValueError(f"{self.path}: no 'shared' module in this checkpoint")
        self.module = RLModule.from_checkpoint(module_dir)
        self.trained_with = training_settings(self.path.parent / "config.json")

    def reset(self, env, seed: int | None = None) -> None:
        self.env = env.unwrapped
        check_trained_model(self.env, self.module.observation_space, self.module.action_space, self.trained_with,
                            self.path)

    def act(self, observations: dict[str, np.ndarray]) -> dict[str, Any]:
        import torch

        agents = list(observations)
        with torch.no_grad():
            out = self.module.forward_inference({"obs": torch.as_tensor(np.stack([observations[a] for a in agents]))})
        logits = out["action_dist_inputs"].numpy()
        space = self.module.action_space
        if hasattr(space, "n"):
            return {a: int(np.argmax(logits[i])) for i, a in enumerate(agents)}
        dim = space.shape[0]
        return {a: np.clip(logits[i, :dim], space.low, space.high).astype(np.float32) for i, a in enumerate(agents)}


def load_rllib_policy(path: str, **kwargs):
    """A :class:`RLlibPolicy` when ``path`` is an RLlib checkpoint folder, else None."""
    if not (os.path.isdir(path) and os.path.exists(os.path.join(path, "rllib_checkpoint.json"))):
        return None
    return RLlibPolicy(path, **kwargs)
