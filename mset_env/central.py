"""# M-SET, centralised (Gymnasium single-agent environment)

| Import       | `gymnasium.make("mset/TestbedCentral-v0")` (after `import mset_env`)             |
|--------------|-----------------------------------------------------------------------------------|
| Actions      | `velocity`: Box(-1, 1, (2 N,)), drone `i` takes entries `2i, 2i+1`; `waypoint`: MultiDiscrete([M + 2] * N) |
| Observation  | Box of shape (N * D,): the per-drone observations of the parallel env, concatenated |
| Reward       | the team reward of the parallel env (the mean of the per-drone rewards when `reward_mode="individual"`) |
| Episode end  | as in the parallel env: terminated when every drone has landed, truncated after `max_cycles` |

One agent controls the whole swarm. Every argument of `mset_env.parallel_env` is accepted. `info`
holds `cost` (the swarm's safety cost in the step) and, at the end, `report`.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from .env import MsetParallelEnv

__all__ = ["MsetCentralEnv"]


class MsetCentralEnv(gymnasium.Env):
    """The parallel environment driven by one agent with a joint action."""

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        self.par = MsetParallelEnv(render_mode=render_mode, **kwargs)
        self.render_mode = render_mode
        agents = self.par.possible_agents
        obs = self.par.observation_space(agents[0])
        n = len(agents)
        self.observation_space = spaces.Box(np.tile(obs.low, n), np.tile(obs.high, n), dtype=np.float32)
        act = self.par.action_space(agents[0])
        if isinstance(act, spaces.Box):
            self.action_space = spaces.Box(-1.0, 1.0, (2 * n,), dtype=np.float32)
        else:
            self.action_space = spaces.MultiDiscrete([act.n] * n)
        self._last_obs = np.zeros(self.observation_space.shape, np.float32)

    def _stack(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        if len(obs) == len(self.par.possible_agents):
            self._last_obs = np.concatenate([obs[a] for a in self.par.possible_agents])
        return self._last_obs.copy()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None and not hasattr(self, "_seeded"):
            seed = int(self.np_random.integers(2**31 - 1))
        self._seeded = True
        obs, _ = self.par.reset(seed=seed, options=options)
        return self._stack(obs), {}

    def step(self, action):
        agents = self.par.possible_agents
        if isinstance(self.action_space, spaces.Box):
            flat = np.asarray(action, dtype=np.float64)
            if flat.shape != self.action_space.shape:
                raise ValueError(f"action has shape {flat.shape}, expected {self.action_space.shape}")
            actions = {a: flat[2 * i:2 * i + 2] for i, a in enumerate(agents)}
        else:
            flat = np.asarray(action)
            if flat.shape != self.action_space.shape:
                raise ValueError(f"action has shape {flat.shape}, expected {self.action_space.shape}")
            actions = {a: flat[i] for i, a in enumerate(agents)}
        obs, rewards, terms, truncs, infos = self.par.step(actions)
        reward = float(np.mean(list(rewards.values())))
        terminated = all(terms.values())
        truncated = all(truncs.values()) and not terminated
        info: dict[str, Any] = {"cost": float(sum(i["cost"] for i in infos.values()))}
        first = infos[agents[0]]
        if "report" in first:
            info["report"] = first["report"]
        return self._stack(obs), reward, terminated, truncated, info

    def render(self):
        return self.par.render()

    def close(self) -> None:
        self.par.close()
