"""The centralised Gymnasium environment (one agent controls the swarm) and its native vector form:
thin adapters over :class:`~.core.SwarmCore`. The contract is the docstring of :class:`MsetCentralEnv`.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .workers import make_batch
from ..sim.core import EnvSettings, SwarmCore, action_array, check_seed, make_settings
from .parallel import drone_spaces, with_version_history
from .render import EnvRenderer, Frames
from ..sim.report import MissionReport
from .vector import RENDER_MODES, autoreset_value, batch_frames, check_render_mode, vector_infos

__all__ = ["MsetCentralEnv", "MsetCentralVectorEnv"]


def _spaces(settings: EnvSettings) -> tuple[spaces.Box, spaces.Space]:
    """The joint spaces: every drone's observation concatenated, its actions side by side."""
    n = settings.n_drones
    obs, act = drone_spaces(settings)
    joint_obs = spaces.Box(np.tile(obs.low, n), np.tile(obs.high, n), dtype=np.float32)
    if isinstance(act, spaces.Box):
        return joint_obs, spaces.Box(-1.0, 1.0, (2 * n,), dtype=np.float32)
    return joint_obs, spaces.MultiDiscrete([act.n] * n)


def _joint_actions(core, actions, b: int | None, active: np.ndarray) -> np.ndarray:
    """``(2N,)`` or ``(N,)`` joint actions of one env (``b`` = None), or ``(b, 2N)`` or ``(b, N)``
    of ``b`` envs -> the checked ``(b, N, ...)`` array of ``core`` (a core or a batch)."""
    per_drone = 2 if core.settings.action_mode == "velocity" else 1
    expected = (per_drone * core.n,) if b is None else (b, per_drone * core.n)
    flat = action_array(actions)
    if flat is None or flat.shape != expected:
        got = "values that do not form an array" if flat is None else f"shape {flat.shape}"
        raise ValueError(f"action has {got}, expected {expected}")
    rows = 1 if b is None else b
    return core.check_actions(flat.reshape((rows, core.n, 2) if per_drone == 2 else (rows, core.n)), active)


class MsetCentralEnv(gymnasium.Env):
    """# M-SET, centralised (Gymnasium single-agent environment)

    | Import       | `gymnasium.make("mset/TestbedCentral-v2")` (after `import mset_env`)             |
    |--------------|-----------------------------------------------------------------------------------|
    | Actions      | `velocity`: Box(-1, 1, (2 N,)), drone `i` takes entries `2i, 2i+1`; `waypoint`: MultiDiscrete([M + 2] * N) |
    | Observation  | Box of shape (N * D,): the per-drone observations of the parallel env, concatenated |
    | Reward       | the team reward of the parallel env (in either `reward_mode`)                    |
    | Episode end  | as in the parallel env: terminated when every drone has landed, truncated after `max_cycles` |
    | Vector form  | `gymnasium.make_vec(id, num_envs=B, vectorization_mode="vector_entry_point")`: `MsetCentralVectorEnv` |

    One agent controls the whole swarm; the dynamics, rewards and arguments are those of
    `mset_env.parallel_env` (see `MsetParallelEnv`). `info` holds `cost` (the swarm's safety cost in
    the step) and, at the end of an episode, the report's numbers; `env.unwrapped.report()` gives the
    `MissionReport`.

    ## Version History
    """

    __doc__ = with_version_history(__doc__)

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, "
                             f"got {render_mode!r}")
        self.core = SwarmCore(make_settings(f"{type(self).__name__}.__init__", **kwargs), 1)
        self.render_mode = render_mode
        self.observation_space, self.action_space = _spaces(self.core.settings)
        self._renderer = EnvRenderer(render_mode, self.metadata["render_fps"])
        self._over = True

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        seed = check_seed(seed)
        super().reset(seed=seed)
        self.core.reset([0], [seed])
        self._over = False
        if self.render_mode is not None:
            self._renderer.reset(self.core.world.view(0), self.core.missions[0], self.core.priorities[0])
        return self.core.observe()[0].reshape(-1), {}

    def step(self, action):
        if self._over:
            raise RuntimeError("call reset() before step()" if not self.core.started[0]
                               else "the episode is over; call reset() to start another")
        core = self.core
        arr = _joint_actions(core, action, None, core._all_active)
        _, team, costs, terminated, truncated = core.step(arr, per_drone=False)
        info: dict[str, Any] = {"cost": float(costs[0].sum())}
        if terminated[0] or truncated[0]:
            core.finish([0])
            info.update(core.final_reports[0].numbers())
            self._over = True
        if self.render_mode is not None:
            self._renderer.step(core.world.view(0), core.missions[0], core.priorities[0])
        return core.observe()[0].reshape(-1), float(team[0]), bool(terminated[0]), bool(truncated[0]), info

    def report(self):
        return self.core.report(0)

    def state(self) -> np.ndarray:
        """The global state, ``(1 + 9 N + 2 M,)`` float32 (see ``MsetParallelEnv.state``)."""
        if not self.core.started[0]:
            raise RuntimeError("call reset() first")
        return self.core.state(0)

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode")
            return None
        return self._renderer.render(self.core.world.view(0), self.core.missions[0], self.core.priorities[0])

    def close(self) -> None:
        self._renderer.close()


class MsetCentralVectorEnv(VectorEnv):
    """``B`` central envs stepped as one array program.

    Equals ``SyncVectorEnv`` over ``B`` :class:`MsetCentralEnv` step for step, in each of
    Gymnasium's autoreset modes (``autoreset_mode=``, NEXT_STEP by default; see
    :class:`~mset_env.envs.vector.MsetVectorEnv` for the three): ``reset(seed=s)`` seeds env ``i`` with
    ``s + i``; an env that autoresets continues its own generator. Infos follow Gymnasium's vector
    convention (``info["cost"]`` with mask ``info["_cost"]``, the report's numbers for the envs
    whose episode ended, under SAME_STEP in ``info["final_info"]`` beside ``info["final_obs"]``).
    ``render_mode="rgb_array"`` gives one frame per env (drawn when indexed); ``state()`` is
    ``(B, 1 + 9 N + 2 M)``. Rewards are ``(B,)``, so Gymnasium's vector wrappers
    (``RecordEpisodeStatistics``, ``NormalizeObservation``, ``ClipAction``, ``RecordVideo``) apply.
    """

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 10, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, *, render_mode: str | None = None,
                 autoreset_mode=AutoresetMode.NEXT_STEP, num_workers: int = 1, **kwargs: Any) -> None:
        self.render_mode = check_render_mode(render_mode)
        settings = make_settings(f"{type(self).__name__}.__init__", **kwargs)
        self.batch = make_batch(settings, num_envs, autoreset_value(autoreset_mode), render_mode is not None,
                                num_workers)
        self.core = getattr(self.batch, "core", None)  # the in-process core (None with worker processes)
        self.settings = settings
        self.num_envs = self.batch.num_envs
        self.autoreset_mode = AutoresetMode(self.batch.autoreset_mode)
        self.metadata = {**self.metadata, "autoreset_mode": self.autoreset_mode}
        self.single_observation_space, self.single_action_space = _spaces(settings)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.state_space = batch_space(spaces.Box(*self.batch.state_bounds(), dtype=np.float32), self.num_envs)

    def reset(self, *, seed: int | list | None = None, options: dict | None = None):
        self.batch.reset(seed, options)
        return self.batch.observe().reshape(self.num_envs, -1), {}

    def step(self, actions):
        b, batch = self.num_envs, self.batch
        active = batch.active()
        step = batch.step(_joint_actions(batch, actions, b, active), active)
        infos: dict[str, Any] = {}
        costs = step.costs.sum(axis=1)
        # As SyncVectorEnv gathers them: reset infos are empty, and under SAME_STEP an ended env's
        # last infos move under final_info.
        shown = step.stepped if step.final_obs is None else step.stepped & ~step.ended
        if shown.any():
            infos["cost"], infos["_cost"] = np.where(shown, costs, 0.0), shown.copy()
        if step.final_obs is None:
            vector_infos(self, infos, step, "", MissionReport.numbers)
        else:  # SAME_STEP: the ended envs' last step infos, cost included, under final_info
            for k, w in enumerate(step.reports):
                final = {"cost": float(costs[w]), **step.reports[w].numbers()}
                self._add_info(infos, {"final_obs": step.final_obs[k].reshape(-1), "final_info": final}, w)
        return step.obs.reshape(b, -1), np.where(step.stepped, step.team, 0.0), step.terminated, step.truncated, infos

    def state(self) -> np.ndarray:
        """``(B, 1 + 9 N + 2 M)`` float32: each env's global state."""
        return self.batch.state()

    def render(self) -> Frames | None:
        """One frame per env (drawn when indexed), or None without a render mode."""
        return None if self.render_mode is None else batch_frames(self.batch)

    def report(self, b: int):
        """The report of env ``b``'s current (or just finished) episode."""
        return self.batch.report(b)

    def close_extras(self, **kwargs) -> None:
        if getattr(self, "batch", None) is not None:  # also after a constructor that raised
            self.batch.close()
