"""Training with RLlib: multi-agent PPO with one shared policy, locally or on a Ray cluster.

The parallel environment is wrapped in RLlib's ``ParallelPettingZooEnv``; every drone maps to the
policy ``shared``. ``address`` connects to a running Ray cluster; by default a local Ray is
started. Needs the ``ray`` extra (``pip install "mset-env[ray]"``).
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..policies.policy import Policy, check_trained_model, flight_settings, require_trust, training_settings
from ..sim.core import WHOLE_MISSION, resample_from
from ..files import atomic_output, open_output, temporary_name
from ..sim.settings import recorded_settings

__all__ = ["RLlibConfig", "train", "export_rllib", "RLlibPolicy", "load_rllib_policy", "ENV_NAME"]

ENV_NAME = "mset_parallel"


@dataclass
class RLlibConfig:
    """One RLlib training run. The defaults train the SB3 recipe's task (see
    :class:`mset_env.train.sb3.SB3Config`): the whole testbed mission, waypoint actions with the
    ``safe`` controller held for 10 world steps, individual rewards, a new map every episode from
    mission seeds 0..999; new API stack, one shared policy, PPO."""

    mission: str = "testbed"
    n_drones: int = 2
    action_mode: str = "waypoint"
    max_cycles: int | None = None  # None: the task's default (the whole mission: the battery's hover time)
    action_repeat: int = 10
    mission_seeds: tuple[int, int] | None = (0, 1000)  # a new map per episode from range(lo, hi); None: fixed map
    env_kwargs: dict = field(default_factory=lambda: dict(WHOLE_MISSION))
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
    # Ray ships env_config to its workers: the pool as a plain list.
    env_config.update({k: list(v) if isinstance(v, range) else v for k, v in resample_from(config.mission_seeds).items()})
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
    """Train; write the checkpoint (``checkpoint/``, RLlib's own format), the shared module as a
    weights-only model (``model.npz`` + ``model.json``, see :mod:`mset_env.policies.models`),
    ``progress.csv`` and ``config.json``. Returns the checkpoint's path.

    No file is written through a link planted at its name: ``progress.csv`` refuses one
    (:func:`~mset_env.files.open_output`), the other files are written beside their names and
    renamed over them; the checkpoint is saved into a new folder that then takes the name
    ``checkpoint``. Anything already at that name (an earlier run's checkpoint, a file, a link)
    is refused with a ``ValueError`` before training starts, never replaced."""
    out = Path(out_dir).resolve()
    checkpoint = out / "checkpoint"
    if os.path.lexists(checkpoint):
        raise ValueError(f"{checkpoint} already exists (an earlier run's checkpoint?); choose another --out "
                         f"folder or move it away")
    import ray

    out.mkdir(parents=True, exist_ok=True)
    started = False
    if not ray.is_initialized():
        ray.init(address=config.address, include_dashboard=False, log_to_driver=False,
                 ignore_reinit_error=True)
        started = True
    try:
        algo = _algo_config(config).build_algo()
        start = time.perf_counter()
        with open_output(out / "progress.csv", "w", newline="", encoding="utf-8") as handle:
            writer = csv.writer(handle)
            writer.writerow(["iteration", "env_steps", "episode_return_mean", "seconds"])
            for it in range(config.iterations):
                result = algo.train()
                runners = result.get("env_runners", {})
                writer.writerow([it + 1, runners.get("num_env_steps_sampled_lifetime"),
                                 runners.get("episode_return_mean"), round(time.perf_counter() - start, 2)])
                handle.flush()
        fresh = temporary_name(checkpoint)
        fresh.mkdir()  # exclusively: nothing planted can be in it
        try:
            algo.save(str(fresh))
            os.rename(fresh, checkpoint)  # fails rather than replace anything at the name
        except BaseException:
            shutil.rmtree(fresh, ignore_errors=True)
            raise
        module = algo.get_module("shared")
        settings = recorded_settings(config)
        export_rllib(module, out / "model", settings, {**asdict(config), "seconds": round(time.perf_counter() - start, 2)})
        algo.stop()
        with atomic_output(out / "config.json") as tmp:
            tmp.write_text(json.dumps({"framework": "rllib", "algorithm": "PPO", "config": asdict(config)}, indent=2),
                           encoding="utf-8")
        return checkpoint
    finally:
        if started:
            ray.shutdown()




def _greedy(module, obs: np.ndarray) -> np.ndarray:
    """The module's greedy actions for ``(K, D)`` observations."""
    import torch

    with torch.no_grad():
        logits = module.forward_inference({"obs": torch.as_tensor(obs)})["action_dist_inputs"].numpy()
    space = module.action_space
    if hasattr(space, "n"):
        return np.argmax(logits, axis=1)
    return np.clip(logits[:, :space.shape[0]], space.low, space.high).astype(np.float32)


def export_rllib(module, stem: str | os.PathLike, env: dict, training: dict | None = None) -> Path:
    """Write an RLlib PPO module (an MLP actor encoder and policy head) as a weights-only model and
    check it takes the module's greedy actions; :class:`~mset_env.policies.models.ModelError` otherwise."""
    from ..policies.models import ModelError, check_same_actions, load_model, save_model, torch_mlp_layers

    encoder = getattr(module, "encoder", None)
    actor = getattr(encoder, "actor_encoder", encoder)
    prefix = "encoder.actor_encoder" if actor is not encoder else "encoder"
    try:
        chain = [(f"{prefix}.net.mlp", actor.net.mlp), ("pi.net.mlp", module.pi.net.mlp)]
    except AttributeError:
        raise ModelError(f"{type(module).__name__}: only RLlib's default MLP PPO modules export as weights") from None
    if not hasattr(module.action_space, "n"):
        raise ModelError("RLlib modules export as weights only for discrete actions (the Gaussian's mean and "
                         "log-std share one output)")
    layers = torch_mlp_layers(chain)
    arrays = {k: v.detach().cpu().numpy() for k, v in module.state_dict().items()}
    path = save_model(stem, layers, arrays, module.observation_space, module.action_space, env, "rllib", "PPO",
                      training)
    check_same_actions(load_model(path), lambda obs: _greedy(module, obs))
    return path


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
        self.flies_in = flight_settings(self.trained_with)

    def reset(self, env, seed: int | None = None) -> None:
        self.env = env.unwrapped
        check_trained_model(self.env, self.module.observation_space, self.module.action_space, self.trained_with,
                            self.path, self.insist)

    def act(self, observations: dict[str, np.ndarray]) -> dict[str, Any]:
        agents = list(observations)
        actions = _greedy(self.module, np.stack([observations[a] for a in agents]))
        if actions.ndim == 1:
            return {a: int(actions[i]) for i, a in enumerate(agents)}
        return {a: actions[i] for i, a in enumerate(agents)}


def load_rllib_policy(path: str, trust: bool = False, **kwargs):
    """A :class:`RLlibPolicy` when ``path`` is an RLlib checkpoint folder, else None. Restoring a
    checkpoint unpickles its state, so it needs ``trust=True``."""
    if not (os.path.isdir(path) and os.path.exists(os.path.join(path, "rllib_checkpoint.json"))):
        return None
    require_trust(path, "restoring an RLlib checkpoint unpickles its state", trust)
    return RLlibPolicy(path, **kwargs)
