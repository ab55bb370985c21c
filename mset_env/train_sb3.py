"""Training with stable-baselines3: PPO with parameter sharing through SuperSuit.

Every drone is one SB3 environment of a SuperSuit vector (``pettingzoo_env_to_vec_env_v1`` per env,
the copies concatenated by SuperSuit's ``ConcatVecEnv`` as ``concat_vec_envs_v1`` does; envs with
different numbers of drones can share the vector): one shared policy acts for all drones from each
drone's own observation.
SuperSuit's SB3 wrapper has no ``seed`` method, so :class:`SeededVecEnv` adds one; with it
``PPO(seed=...)`` seeds the environments (copy ``k`` gets ``seed + k``) and training is
reproducible. Needs the ``rl`` extra (``pip install "mset-env[rl]"``).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["SB3Config", "RECIPE", "SeededVecEnv", "make_vec_env", "train", "SB3Policy", "load_sb3_policy"]


@dataclass
class SB3Config:
    """Hyper-parameters and environment of one training run; the defaults are the testbed recipe.

    The recipe: waypoint actions (fly to a cell and hover, or go home and land) held for
    ``action_repeat = 10`` world steps (one decision per second), 60 decisions per episode, one
    policy trained on swarms of 2, 3 and 4 drones at once (9 drone slots), the default team reward
    (mismatch improvement minus energy, risk and contacts); PPO with short rollouts (128 decisions
    x 9 slots per update, minibatches of 288), 10 epochs, learning rate 1e-3, ``gamma = 0.98`` (a
    horizon of about 50 decisions), a little entropy bonus, 600,000 timesteps (drone decisions).
    """

    mission: str = "testbed"
    n_drones: int | tuple[int, ...] = (2, 3, 4)  # several counts: one policy trained on all of them
    action_mode: str = "waypoint"
    max_cycles: int = 60
    action_repeat: int = 10
    mission_seed: int | None = None
    env_kwargs: dict = field(default_factory=dict)
    timesteps: int = 600_000
    n_envs: int = 1
    seed: int = 0
    learning_rate: float = 1e-3
    n_steps: int = 128
    batch_size: int = 288
    n_epochs: int = 10
    gamma: float = 0.98
    ent_coef: float = 0.005
    checkpoint_every: int = 0
    log: str = "csv"  # "csv" or "tensorboard"
    torch_threads: int = 1  # a small MLP gains nothing from more; one leaves the other cores free


RECIPE = SB3Config()


def _require_sb3():
    try:
        import stable_baselines3  # noqa: F401
        import supersuit  # noqa: F401
    except ImportError as exc:
        raise ImportError("training needs the rl extra: pip install 'mset-env[rl]'") from exc


def _drone_counts(config: SB3Config) -> tuple[int, ...]:
    counts = (config.n_drones,) if isinstance(config.n_drones, int) else tuple(config.n_drones)
    if not counts or any(not isinstance(n, int) or n < 1 for n in counts):
        raise ValueError(f"n_drones must be a positive integer or a list of them, got {config.n_drones!r}")
    return counts


def make_vec_env(config: SB3Config):
    """The shared-policy vector environment of a config: ``n_envs`` copies of the mission env for
    each drone count in ``n_drones`` (one slot per drone), concatenated."""
    _require_sb3()
    import supersuit as ss
    from stable_baselines3.common.vec_env import VecMonitor
    from supersuit.vector import ConcatVecEnv
    from supersuit.vector.sb3_vector_wrapper import SB3VecEnvWrapper

    import mset_env

    def constructor(n: int):
        def make():
            par = mset_env.parallel_env(config.mission, n_drones=n, action_mode=config.action_mode,
                                        max_cycles=config.max_cycles, mission_seed=config.mission_seed,
                                        action_repeat=config.action_repeat, **config.env_kwargs)
            return ss.pettingzoo_env_to_vec_env_v1(par)

        return make

    counts = _drone_counts(config)
    vec = ConcatVecEnv([constructor(n) for _ in range(config.n_envs) for n in counts])
    return VecMonitor(SeededVecEnv(SB3VecEnvWrapper(vec)))  # episode returns and lengths in the log


def _seeded_wrapper_class():
    from supersuit.vector.sb3_vector_wrapper import SB3VecEnvWrapper

    class _Seeded(SB3VecEnvWrapper):
        """SuperSuit's SB3 wrapper with the ``seed`` SB3 expects: the seed is used at the next
        reset (SB3 resets right after seeding)."""

        def __init__(self, venv) -> None:
            super().__init__(venv.venv if isinstance(venv, SB3VecEnvWrapper) else venv)
            self._next_seed: int | None = None

        def seed(self, seed: int | None = None):
            self._next_seed = seed
            return [None if seed is None else seed + k for k in range(self.num_envs)]

        def get_attr(self, attr_name, indices=None):
            if attr_name == "render_mode":  # SuperSuit's concatenated env does not answer this one
                return [self.render_mode] * self.num_envs
            return super().get_attr(attr_name, indices)

        def reset(self, seed=None, options=None):
            seed = self._next_seed if seed is None else seed
            self._next_seed = None
            observations, self.reset_infos = self.venv.reset(seed=seed, options=options)
            return observations

    return _Seeded


def SeededVecEnv(venv):  # noqa: N802 - behaves like a class for its users
    """Wrap a SuperSuit SB3 vector env so that ``seed`` works."""
    return _seeded_wrapper_class()(venv)


def train(config: SB3Config, out_dir: str | os.PathLike, progress: bool = False) -> Path:
    """Train PPO; write ``model.zip``, ``config.json``, the training log and checkpoints."""
    _require_sb3()
    import torch

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    threads = torch.get_num_threads()
    torch.set_num_threads(config.torch_threads)
    try:
        return _train(config, out)
    finally:
        torch.set_num_threads(threads)


def _train(config: SB3Config, out: Path) -> Path:
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import CheckpointCallback
    from stable_baselines3.common.logger import configure

    env = make_vec_env(config)
    model = PPO("MlpPolicy", env, learning_rate=config.learning_rate, n_steps=config.n_steps,
                batch_size=config.batch_size, n_epochs=config.n_epochs, gamma=config.gamma,
                ent_coef=config.ent_coef, seed=config.seed, verbose=0, device="cpu")
    formats = ["csv"] if config.log == "csv" else ["csv", "tensorboard"]
    model.set_logger(configure(str(out / "logs"), formats))
    callbacks = []
    if config.checkpoint_every:
        callbacks.append(CheckpointCallback(max(1, config.checkpoint_every // env.num_envs),
                                            str(out / "checkpoints"), name_prefix="ppo"))
    start = time.perf_counter()
    model.learn(total_timesteps=config.timesteps, callback=callbacks or None, progress_bar=False)
    model.save(out / "model.zip")
    meta = {"framework": "stable-baselines3", "algorithm": "PPO", "config": asdict(config),
            "train_seconds": round(time.perf_counter() - start, 2)}
    (out / "config.json").write_text(json.dumps(meta, indent=2))
    env.close()
    return out / "model.zip"


class SB3Policy:
    """A saved SB3 model as a policy: the shared network acts for each drone from its observation."""

    name = "sb3"

    def __init__(self, path: str | os.PathLike, deterministic: bool = True) -> None:
        _require_sb3()
        from stable_baselines3 import PPO

        self.path = Path(path)
        self.model = PPO.load(self.path, device="cpu")
        self.deterministic = deterministic
        from .baselines.policy import training_settings

        self.trained_with = training_settings(self.path.with_name("config.json"))

    def reset(self, env, seed: int | None = None) -> None:
        from .baselines.policy import check_trained_model

        self.env = env.unwrapped
        check_trained_model(self.env, self.model.observation_space, self.model.action_space, self.trained_with,
                            self.path)

    def act(self, observations: dict[str, np.ndarray]) -> dict[str, Any]:
        agents = list(observations)
        actions, _ = self.model.predict(np.stack([observations[a] for a in agents]), deterministic=self.deterministic)
        return {a: (int(actions[i]) if np.ndim(actions[i]) == 0 else np.asarray(actions[i], np.float32))
                for i, a in enumerate(agents)}

    def close(self) -> None:
        pass


def load_sb3_policy(path: str, **kwargs):
    """A :class:`SB3Policy` when ``path`` is an SB3 model file, else None."""
    import zipfile

    if not (os.path.isfile(path) and zipfile.is_zipfile(path)):
        return None
    with zipfile.ZipFile(path) as archive:
        if "policy.pth" not in archive.namelist():
            return None
    from .baselines.policy import Policy

    class _Adapter(SB3Policy, Policy):
        pass

    return _Adapter(path, **kwargs)
