"""A native batched multi-agent environment: B worlds of N drones stepped as one array program.

    venv = mset_env.vector_env("testbed", n_drones=4, num_envs=256)
    obs, infos = venv.reset(seed=0)                        # (256, 4, D) float32
    obs, rewards, terminations, truncations, infos = venv.step(actions)   # actions (256, 4, 2)

The contract is the docstring of :class:`MsetVectorEnv`; it is a thin adapter over
:class:`~.core.SwarmCore`, the core of the PettingZoo env, so env ``i`` of a batch reset with seed
``s`` is, bit for bit, ``mset_env.parallel_env(...)`` reset with seed ``s + i``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .core import SwarmCore, env_and_drone, make_settings
from .parallel import VERSION_HISTORY, drone_spaces
from .missions import Mission
from .report import MissionReport

__all__ = ["MsetVectorEnv", "vector_env"]


class MsetVectorEnv:
    """# M-SET drone swarm, batched (native multi-agent vector environment)

    | Import        | `mset_env.vector_env(mission, n_drones, num_envs=B, action_mode=..., **config)` |
    |---------------|----------------------------------------------------------------------------------|
    | Agents        | `agents = ["drone_0", ..., "drone_{N-1}"]` in every env                          |
    | Actions       | `velocity`: float array (B, N, 2) in [-1, 1]; `waypoint`: integer array (B, N) in 0..M+1 |
    | Observations  | float32 array (B, N, 11 + 2 M + 6 K): each drone's observation of the parallel env |
    | Rewards       | float64 array (B, N): the parallel env's rewards (team or individual)            |
    | Terminations  | bool array (B,): every drone of the env has landed                               |
    | Truncations   | bool array (B,): `max_cycles` decisions without termination                      |
    | Autoreset     | Gymnasium's NEXT_STEP: the step after env `i` ended resets it instead            |

    Every argument of `mset_env.parallel_env` (see `MsetParallelEnv`) is accepted; the dynamics,
    observations, rewards and episode ends are the parallel env's, world by world, and so are the
    rules for actions (real numbers; errors name the env and drone, e.g. `env 2, drone_1`).

    ## Seeding and autoreset
    `reset(seed=s)` seeds env `i` with `s + i` (a list gives one seed per env; None draws fresh
    entropy the first time and continues each env's generator after). The step after env `i`'s
    episode ended (its termination or truncation was True) resets env `i` without a seed (its own
    generator continues, as `SyncVectorEnv` does), ignores its actions and returns its first
    observation with zero rewards and False flags. `reset(options={"reset_mask": mask})` resets only
    the envs in `mask`.

    ## Infos
    `infos["cost"]`: (B, N) safety cost of each drone in the step (zero for envs that reset). When
    episodes end, `infos["episode"]` maps each scalar of the report (`mismatch_pct`, `risk_ratio`, ...)
    to a (B,) array (NaN for the envs that did not end) and `infos["_episode"]` is the (B,) mask of
    the envs that ended; `venv.report(i)` is env `i`'s `MissionReport` (its last finished one until
    it resets).

    ## Version History
    """

    __doc__ += "\n".join("    " + line if line else line for line in VERSION_HISTORY.splitlines()) + "\n"

    def __init__(self, mission: str | Mission = "testbed", n_drones: int = 4, num_envs: int = 1,
                 action_mode: str = "velocity", max_cycles: int | None = None, **kwargs: Any) -> None:
        settings = make_settings(f"{type(self).__name__}.__init__", mission, n_drones, action_mode, max_cycles,
                                 **kwargs)
        self.core = SwarmCore(settings, num_envs, label=env_and_drone)
        self.settings = settings
        self.num_envs = self.core.b
        self.n_drones = self.core.n
        self.agents = list(self.core.agents)
        self.single_observation_space, self.single_action_space = drone_spaces(settings)
        self._autoreset = np.zeros(self.num_envs, bool)

    action_mode = property(lambda self: self.settings.action_mode)
    action_repeat = property(lambda self: self.settings.action_repeat)
    max_cycles = property(lambda self: self.settings.max_cycles)
    team_return = property(lambda self: self.core.team_return.copy(),
                           doc="(B,) sum of team rewards of each env's current episode.")

    def reset(self, seed: int | list | None = None, options: dict | None = None):
        """Reset every env (or those of ``options["reset_mask"]``); returns ``(obs, infos)``."""
        self._autoreset[self.core.reset_batch(seed, options)] = False
        return self.core.observe(), {}

    def step(self, actions):
        """One decision of every env: ``(obs, rewards, terminations, truncations, infos)``."""
        core = self.core
        if not core.started.all():
            raise RuntimeError("call reset() before step()")
        resetting = self._autoreset
        arr = core.check_actions(actions, ~resetting)
        (rewards, _, costs, terminated, truncated), ended = core.step_next_autoreset(arr, resetting)
        infos: dict[str, Any] = {"cost": costs}
        if ended.any():
            done = np.flatnonzero(ended)
            numbers = [core.final_reports[w].scalars() for w in done.tolist()]
            episode = {k: np.full(self.num_envs, np.nan) for k in numbers[0]}
            for w, row in zip(done.tolist(), numbers):
                for k, v in row.items():
                    episode[k][w] = v
            infos["episode"], infos["_episode"] = episode, ended.copy()
        self._autoreset = ended
        return core.observe(), rewards, terminated, truncated, infos

    def report(self, b: int) -> MissionReport:
        """Env ``b``'s mission report so far (its last finished one until it resets)."""
        return self.core.report(b)

    def mission_start(self, b: int) -> dict[str, Any]:
        return self.core.mission_start(b)

    def close(self) -> None:
        pass


def vector_env(mission: str | Mission = "testbed", n_drones: int = 4, num_envs: int = 1,
               action_mode: str = "velocity", max_cycles: int | None = None, **kwargs) -> MsetVectorEnv:
    """Create the native vector environment (see :class:`MsetVectorEnv`)."""
    return MsetVectorEnv(mission, n_drones, num_envs, action_mode, max_cycles, **kwargs)
