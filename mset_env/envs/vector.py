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
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv, VectorRewardWrapper
from gymnasium.vector.utils import batch_space

from .workers import make_batch
from ..sim.core import make_settings
from ..missions import Mission
from .parallel import drone_spaces, with_version_history
from .render import Frames
from ..sim.report import MissionReport

__all__ = ["MsetVectorEnv", "TeamRewards", "vector_env", "autoreset_value", "vector_infos"]

RENDER_MODES = ("rgb_array",)


def autoreset_value(mode) -> str:
    """Gymnasium's ``AutoresetMode`` (or its value or name, e.g. ``"same_step"``) as its value."""
    if isinstance(mode, AutoresetMode):
        return mode.value
    for m in AutoresetMode:
        if mode in (m.value, m.name, m.name.lower()):
            return m.value
    raise ValueError(f"autoreset_mode must be a gymnasium.vector.AutoresetMode "
                     f"({', '.join(m.name for m in AutoresetMode)}), got {mode!r}")


def check_render_mode(render_mode, allowed=RENDER_MODES) -> str | None:
    if render_mode is not None and render_mode not in allowed:
        raise ValueError(f"render_mode must be None or one of {list(allowed)}, got {render_mode!r}")
    return render_mode


def batch_frames(batch) -> Frames:
    """The frames of a batch's worlds now (drawn when indexed, refused after its next step)."""
    if not batch.started:
        raise RuntimeError("call reset() before render()")
    tick = batch.tick
    return Frames(batch.frame, batch.num_envs, lambda: batch.tick == tick)


def vector_infos(venv: VectorEnv, infos: dict, step, key: str, numbers) -> dict:
    """Add to ``infos`` (Gymnasium's vector convention, with ``_key`` masks) ``numbers(report)``
    under ``key`` for every world whose episode ended in ``step`` (a
    :class:`~.batch.BatchStep`), and their ``final_obs`` under SAME_STEP."""
    for k, w in enumerate(step.reports):
        entry = {key: numbers(step.reports[w])} if key else numbers(step.reports[w])
        if step.final_obs is not None:
            entry = {"final_obs": step.final_obs[k], "final_info": entry}
        venv._add_info(infos, entry, w)
    return infos


class MsetVectorEnv(VectorEnv):
    """# M-SET drone swarm, batched (native multi-agent vector environment)

    | Import        | `mset_env.vector_env(mission, n_drones, num_envs=B, action_mode=..., **config)` |
    |---------------|----------------------------------------------------------------------------------|
    | Agents        | `agents = ["drone_0", ..., "drone_{N-1}"]` in every env                          |
    | Actions       | `velocity`: float array (B, N, 2) in [-1, 1]; `waypoint`: integer array (B, N) in 0..M+1 |
    | Observations  | float32 array (B, N, 11 + 2 M + 6 K): each drone's observation of the parallel env |
    | Rewards       | float64 array (B, N): the parallel env's rewards (team or individual)            |
    | Terminations  | bool array (B,): every drone of the env has landed                               |
    | Truncations   | bool array (B,): `max_cycles` decisions without termination                      |
    | Autoreset     | Gymnasium's NEXT_STEP (default), SAME_STEP or DISABLED (`autoreset_mode=`)       |
    | State         | `state()`: float32 (B, 1 + 9 N + 2 M), the parallel env's `state()` of each env  |

    A `gymnasium.vector.VectorEnv`: `single_observation_space` is Box (N, D) and
    `single_action_space` Box (N, 2) or MultiDiscrete([M + 2] * N) (one env's drones);
    `observation_space` and `action_space` are their batches. Every argument of
    `mset_env.parallel_env` (see `MsetParallelEnv`) is accepted; the dynamics, observations,
    rewards and episode ends are the parallel env's, world by world, and so are the rules for
    actions (real numbers; errors name the env and drone, e.g. `env 2, drone_1`).

    Rewards are per drone, `(B, N)`. Gymnasium's wrappers that keep per-env statistics
    (`RecordEpisodeStatistics`, `NormalizeReward`) expect `(B,)`: wrap with
    `mset_env.TeamRewards(venv)`, which returns each env's team reward (the sum of the drones'
    individual rewards, or the shared team reward).

    ## Worker processes
    `num_workers=P` (default 1: in this process) shards the B worlds over P worker processes (at
    most one per world) that step in parallel on shared memory: the observations, rewards, infos
    and reports are the same bytes for every P. A worker that dies raises
    `mset_env.envs.workers.WorkerError` in the parent and closes the env; `close()` stops the workers,
    and workers whose parent died exit by themselves. A command interrupted while the workers are
    answering (Ctrl-C in a notebook during a step) closes the env, and later calls say so. Workers
    are fresh interpreters, so scripts need no `if __name__ == "__main__"` guard, and classes the
    env's settings hold must be importable (one defined in `__main__` or a notebook is refused with
    that reason); an env with workers cannot be pickled or copied. It pays most from about a
    thousand worlds (two workers: 1.8x to 1.9x at B = 1024, 1.6x to 1.7x at B = 256, on 2 cores;
    per step each worker still pays the core's fixed cost of its NumPy calls). Workers run under
    Linux's `SCHED_BATCH` scheduling policy, so that waking one does not hold the parent back from
    waking the next.

    ## Seeding and autoreset
    `reset(seed=s)` seeds env `i` with `s + i` (a list gives one seed per env; None draws fresh
    entropy the first time and continues each env's generator after);
    `reset(options={"reset_mask": mask})` resets only the envs in `mask`. Autoreset modes
    (`autoreset_mode=`, a `gymnasium.vector.AutoresetMode` or its name; `metadata["autoreset_mode"]`):
    - NEXT_STEP (default): the step after env `i`'s episode ended (its termination or truncation
      was True) resets env `i` without a seed (its own generator continues, as `SyncVectorEnv`
      does), ignores its actions and returns its first observation with zero rewards and False flags.
    - SAME_STEP: an env whose episode ends resets in the same step and returns its first
      observation; `infos["final_obs"]` (an object array, masked by `infos["_final_obs"]`) holds
      its last one, and `infos["final_info"]` the ended env's report.
    - DISABLED: envs never reset by themselves; step an ended env only after resetting it with
      `reset(options={"reset_mask": terminations | truncations})` (otherwise `RuntimeError`).

    ## Infos
    `infos["cost"]`: (B, N) safety cost of each drone in the step (zero for envs that reset).
    When episodes end, `infos["report"]` maps each scalar of the report (`mismatch_pct`,
    `risk_ratio`, ...) to a (B,) array, with `infos["_report"]` the mask of the envs that ended
    and `infos["report"]["_<name>"]` the mask of each number (`min_separation_m` is absent for one
    drone); under SAME_STEP the same dict is
    `infos["final_info"]["report"]`. `venv.report(i)` is env `i`'s `MissionReport` (its last
    finished one until it resets). Nothing in the infos is NaN. `infos["episode"]` is left to
    Gymnasium's `RecordEpisodeStatistics`.

    ## Rendering
    `render_mode="rgb_array"`: `render()` returns one (H, W, 3) uint8 frame per env, as
    Gymnasium's vector envs do, drawn when indexed (so looking at env 0 draws env 0 only);
    `mset_env.tile_frames(frames)` makes one grid frame of several. Gymnasium's
    `wrappers.vector.RecordVideo` records them (`record_first_only=True`: env 0 alone).

    ## Version History
    """

    __doc__ = with_version_history(__doc__)

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 10, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, mission: str | Mission = "testbed", n_drones: int = 4, num_envs: int = 1,
                 action_mode: str = "velocity", max_cycles: int | None = None, *, render_mode: str | None = None,
                 autoreset_mode=AutoresetMode.NEXT_STEP, num_workers: int = 1, **kwargs: Any) -> None:
        self.render_mode = check_render_mode(render_mode)
        settings = make_settings(f"{type(self).__name__}.__init__", mission, n_drones, action_mode, max_cycles,
                                 **kwargs)
        self.batch = make_batch(settings, num_envs, autoreset_value(autoreset_mode), render_mode is not None,
                                num_workers)
        self.core = getattr(self.batch, "core", None)  # the in-process core (None with worker processes)
        self.settings = settings
        self.num_envs = self.batch.num_envs
        self.n_drones = self.batch.n
        self.agents = list(self.batch.agents)
        self.autoreset_mode = AutoresetMode(self.batch.autoreset_mode)
        self.metadata = {**self.metadata, "autoreset_mode": self.autoreset_mode}
        self.drone_observation_space, self.drone_action_space = drone_spaces(settings)
        obs, act = self.drone_observation_space, self.drone_action_space
        n = self.n_drones
        self.single_observation_space = spaces.Box(np.broadcast_to(obs.low, (n, *obs.shape)),
                                                   np.broadcast_to(obs.high, (n, *obs.shape)), dtype=np.float32)
        self.single_action_space = (spaces.Box(-1.0, 1.0, (n, 2), dtype=np.float32)
                                    if isinstance(act, spaces.Box) else spaces.MultiDiscrete([act.n] * n))
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.state_space = batch_space(spaces.Box(*self.batch.state_bounds(), dtype=np.float32), self.num_envs)

    action_mode = property(lambda self: self.settings.action_mode)
    action_repeat = property(lambda self: self.settings.action_repeat)
    reward_mode = property(lambda self: self.settings.reward_mode)
    max_cycles = property(lambda self: self.settings.max_cycles)
    team_return = property(lambda self: self.batch.team_return,
                           doc="(B,) sum of team rewards of each env's current episode.")

    def reset(self, *, seed: int | list | None = None, options: dict | None = None):
        """Reset every env (or those of ``options["reset_mask"]``); returns ``(obs, infos)``."""
        self.batch.reset(seed, options)
        return self.batch.observe(), {}

    def step(self, actions):
        """One decision of every env: ``(obs, rewards, terminations, truncations, infos)``."""
        batch = self.batch
        active = batch.active()
        step = batch.step(batch.check_actions(actions, active), active)
        infos: dict[str, Any] = {"cost": step.costs}
        vector_infos(self, infos, step, "report", MissionReport.scalars)
        return step.obs, step.rewards, step.terminated, step.truncated, infos

    def state(self) -> np.ndarray:
        """``(B, 1 + 9 N + 2 M)`` float32: each env's global state (see ``MsetParallelEnv.state``)."""
        return self.batch.state()

    def render(self) -> Frames | None:
        """One frame per env (drawn when indexed), or None without a render mode."""
        return None if self.render_mode is None else batch_frames(self.batch)

    def report(self, b: int) -> MissionReport:
        """Env ``b``'s mission report so far (its last finished one until it resets)."""
        return self.batch.report(b)

    def mission_start(self, b: int) -> dict[str, Any]:
        return self.batch.mission_start(b)

    def close_extras(self, **kwargs) -> None:
        if getattr(self, "batch", None) is not None:  # also after a constructor that raised
            self.batch.close()


class TeamRewards(VectorRewardWrapper):
    """A multi-agent vector env (:class:`MsetVectorEnv`) with ``(B,)`` rewards: each env's team
    reward (the shared reward with ``reward_mode="team"``, the sum of the drones' rewards with
    ``"individual"``, which sum to it), for Gymnasium's per-env wrappers::

        venv = RecordEpisodeStatistics(TeamRewards(mset_env.vector_env(num_envs=8)))
    """

    def __init__(self, env: VectorEnv) -> None:
        super().__init__(env)
        self._individual = env.unwrapped.reward_mode == "individual"

    def rewards(self, reward: np.ndarray) -> np.ndarray:
        return reward.sum(axis=1) if self._individual else reward[:, 0].copy()


def vector_env(mission: str | Mission = "testbed", n_drones: int = 4, num_envs: int = 1,
               action_mode: str = "velocity", max_cycles: int | None = None, **kwargs) -> MsetVectorEnv:
    """Create the native vector environment (see :class:`MsetVectorEnv`)."""
    return MsetVectorEnv(mission, n_drones, num_envs, action_mode, max_cycles, **kwargs)
