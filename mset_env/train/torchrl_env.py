"""The native vector env as a batched TorchRL environment (what BenchMARL's algorithms train on).

    from mset_env.train.torchrl_env import MsetTorchEnv
    env = MsetTorchEnv("testbed", n_drones=4, num_envs=64, action_mode="waypoint", seed=0, task="mission")
    td = env.rollout(100)        # batch (64, 100): ("drone", "observation") is (64, 100, 4, D)

B worlds of one :class:`~mset_env.envs.vector.MsetVectorEnv` (autoreset DISABLED) make one
``EnvBase`` of ``batch_size = [B]``, in the multi-agent layout of TorchRL (and VMAS):

| key                               | shape, dtype          | what                                               |
|-----------------------------------|-----------------------|----------------------------------------------------|
| ``("drone", "observation")``      | (B, N, D) float32     | each drone's observation of the parallel env        |
| ``("drone", "action")``           | (B, N) int64 / (B, N, 2) float32 | waypoint index / velocity in [-1, 1]     |
| ``("drone", "reward")``           | (B, N, 1) float32     | each drone's reward (team or individual)            |
| ``("drone", "info", "cost")``     | (B, N) float32        | each drone's safety cost of the step                |
| ``("drone", "action_mask")``      | (B, N, M + 2) bool    | waypoint actions only: every action for a flying drone, action 0 alone for one whose flight has ended (its actions are ignored) |
| ``"state"``                       | (B, S) float32        | the swarm's global state (``MsetParallelEnv.state``) |
| ``"done"``, ``"terminated"``, ``"truncated"`` | (B, 1) bool | the world's episode ended (every drone landed / ``max_cycles``) |
| ``("mission", name)``             | (B,) float32          | the ended episode's report number (``mismatch_pct``, ``risk_ratio``, ``contacts``, ``completed``), 0 while it runs |

The action mask makes a landed drone's decisions carry no gradient for algorithms that read it
(BenchMARL's discrete ones do): with one allowed action, its log-probability and entropy are 0.
The dynamics, rewards and episode ends are the vector env's, world by world; TorchRL resets the
worlds that ended (``"_reset"``), each continuing its own generator. ``set_seed(s)`` (or
``seed=s``) seeds world ``i`` with ``s + i`` at its next reset, full or partial. Tensors live on the CPU (``device`` moves them); the
worlds are NumPy, so a GPU backend would replace the vector env behind this adapter, not it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from ..sim.core import state_landed

__all__ = ["MsetTorchEnv", "GROUP", "MISSION_KEYS"]

GROUP = "drone"
MISSION_KEYS = ("mismatch_pct", "risk_ratio", "contacts", "completed")


class MsetTorchEnv(EnvBase):
    """B worlds of the swarm as one batched TorchRL env (module docstring). Every argument of
    :func:`mset_env.vector_env` but ``autoreset_mode`` is accepted."""

    batch_locked = True

    def __init__(self, mission="testbed", n_drones: int = 4, num_envs: int = 1, *, seed: int | None = None,
                 device: Any = "cpu", **kwargs: Any) -> None:
        from mset_env.envs.vector import vector_env

        if "autoreset_mode" in kwargs:
            raise ValueError("MsetTorchEnv resets the worlds TorchRL asks it to: autoreset_mode is not an argument")
        self.venv = vector_env(mission, n_drones, num_envs, autoreset_mode="disabled", **kwargs)
        super().__init__(batch_size=torch.Size([self.venv.num_envs]), device=device)
        self.n_drones = self.venv.n_drones
        self.agents = list(self.venv.agents)
        self._seed = seed
        self._pending = np.ones(self.venv.num_envs, bool)  # worlds whose next reset takes the seed
        self._started = False
        self._make_specs()

    @property
    def group_map(self) -> dict[str, list[str]]:
        return {GROUP: list(self.agents)}

    def _make_specs(self) -> None:
        b, n = self.venv.num_envs, self.n_drones
        obs = self.venv.single_observation_space
        drone = self.venv.drone_action_space
        low, high = self.venv.state_space.low, self.venv.state_space.high
        shape_bn = torch.Size([b, n])
        self.observation_spec = Composite(
            {GROUP: Composite({"observation": Bounded(torch.tensor(np.broadcast_to(obs.low, (b, *obs.shape))),
                                                      torch.tensor(np.broadcast_to(obs.high, (b, *obs.shape))),
                                                      shape=(b, *obs.shape), dtype=torch.float32),
                               "info": Composite({"cost": Unbounded(shape_bn, dtype=torch.float32)}, shape=shape_bn)},
                              shape=shape_bn),
             "state": Bounded(torch.tensor(low), torch.tensor(high), shape=low.shape, dtype=torch.float32),
             "mission": Composite({k: Unbounded((b,), dtype=torch.float32) for k in MISSION_KEYS}, shape=(b,))},
            shape=(b,))
        if self.venv.action_mode == "velocity":
            action = Bounded(-1.0, 1.0, shape=(b, n, 2), dtype=torch.float32)
        else:
            action = Categorical(drone.n, shape=shape_bn, dtype=torch.int64)
            self.observation_spec[GROUP, "action_mask"] = Categorical(2, shape=(b, n, drone.n), dtype=torch.bool)
        self.action_spec = Composite({GROUP: Composite({"action": action}, shape=shape_bn)}, shape=(b,))
        self.reward_spec = Composite({GROUP: Composite({"reward": Unbounded((b, n, 1), dtype=torch.float32)},
                                                       shape=shape_bn)}, shape=(b,))
        flag = Categorical(2, shape=(b, 1), dtype=torch.bool)
        self.done_spec = Composite({"done": flag, "terminated": flag.clone(), "truncated": flag.clone()}, shape=(b,))

    def _observation(self, obs: np.ndarray, cost: np.ndarray, report: dict | None,
                     reward: np.ndarray | None = None) -> TensorDict:
        b, n = self.venv.num_envs, self.n_drones
        mission = {k: torch.zeros(b) for k in MISSION_KEYS}
        if report is not None:
            for k in MISSION_KEYS:
                mask = report.get(f"_{k}")
                if mask is not None:
                    mission[k][torch.as_tensor(mask)] = torch.as_tensor(report[k][mask], dtype=torch.float32)
        drone = TensorDict({"observation": torch.from_numpy(np.asarray(obs, np.float32)),
                            "info": TensorDict({"cost": torch.as_tensor(cost, dtype=torch.float32)}, batch_size=(b, n))},
                           batch_size=(b, n))
        if reward is not None:
            drone["reward"] = torch.as_tensor(reward, dtype=torch.float32).unsqueeze(-1)
        state = self.venv.state()
        if self.venv.action_mode != "velocity":
            mask = np.ones((b, n, self.venv.drone_action_space.n), bool)
            mask[state_landed(state, n), 1:] = False
            drone["action_mask"] = torch.from_numpy(mask)
        return TensorDict({GROUP: drone, "state": torch.from_numpy(state),
                           "mission": TensorDict(mission, batch_size=(b,))}, batch_size=self.batch_size)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        b, n = self.venv.num_envs, self.n_drones
        mask = None if tensordict is None else tensordict.get("_reset", None)
        mask = np.ones(b, bool) if mask is None or not self._started else mask.reshape(b).cpu().numpy()
        # world i's first reset after set_seed(s) takes the seed s + i; the others continue their generators
        seeds = [self._seed + i if self._seed is not None and self._pending[i] and mask[i] else None
                 for i in range(b)]
        obs, _ = self.venv.reset(seed=seeds, options={"reset_mask": mask})
        self._pending &= ~mask
        self._started = True
        ended = np.zeros(b, bool)
        return self._ended(self._observation(obs, np.zeros((b, n)), None), ended, ended)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get((GROUP, "action")).cpu().numpy()
        obs, rewards, terminated, truncated, infos = self.venv.step(action)
        return self._ended(self._observation(obs, infos["cost"], infos.get("report"), rewards), terminated, truncated)

    def _ended(self, out: TensorDict, terminated: np.ndarray, truncated: np.ndarray) -> TensorDict:
        """``out`` with each world's done, terminated and truncated flags ``(B, 1)``, on the device."""
        terminated = torch.as_tensor(terminated).reshape(-1, 1)
        truncated = torch.as_tensor(truncated).reshape(-1, 1)
        out.update({"done": terminated | truncated, "terminated": terminated, "truncated": truncated})
        return out.to(self.device)

    def _set_seed(self, seed: int | None) -> None:
        self._seed = seed
        self._pending[:] = True

    def close(self, *, raise_if_closed: bool = True) -> None:
        self.venv.close()
        super().close(raise_if_closed=raise_if_closed)
