"""The PettingZoo parallel environment (and its AEC form): a thin adapter over :class:`~.core.SwarmCore`
with one world. Its contract is the docstring of :class:`MsetParallelEnv` (``help(mset_env.MsetParallelEnv)``).
"""

from __future__ import annotations

import inspect
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv
from pettingzoo.utils import parallel_to_aec, wrappers

from ..sim.core import ACTION_MODES, EnvSettings, SwarmCore, check_seed, make_settings
from ..missions import Mission
from .render import EnvRenderer, Hud
from ..sim.report import MissionReport
from ..sim.settings import ENV_SETTINGS, arguments_line, markdown_table, signature
from ..sim.task import DEFAULT_REWARD_WEIGHTS, ObservationLayout, settings_bounds, waypoint_actions

__all__ = ["MsetParallelEnv", "drone_spaces", "parallel_env", "env", "raw_env", "DEFAULT_REWARD_WEIGHTS", "ACTION_MODES",
           "ObservationLayout", "VERSION_HISTORY", "with_version_history"]

VERSION_HISTORY = """\
- v2, later: in waypoint mode the state's command of a drone whose flight has ended is its own
  position (it was the point its ignored actions named). Trajectories and rewards are unchanged.
- v2: no NaN in any info: `min_separation_m` counts from the start (the drones hover there), so
  reset infos carry it, and it is absent where it is undefined (one drone; it was NaN); the native vector env's report numbers
  moved from `infos["episode"]` (left to Gymnasium's `RecordEpisodeStatistics`) to
  `infos["report"]`; both vector envs are `gymnasium.vector.VectorEnv`s with Gymnasium's three
  autoreset modes, rendering and a batched `state()`; the state holds each drone's active
  command (1 + 9 N + 2 M values, was 1 + 7 N + 2 M). Trajectories and rewards are unchanged.
- v1, later: constructor values are bounded (see `WorldConfig` and `make_settings`; too few
  `substeps` for the settings' speeds are refused), actions must be real numbers, and a drone
  that leaves the arena stops the env with an error; the trajectories of the settings still
  accepted are unchanged.
- v1, later: options `task="mission"` (the whole mission: the episode runs until every drone has
  landed, the batteries are out, or the usable battery's hover time; end-of-flight rewards),
  `waypoint_control="safe"` and `mission_seeds`; the id `mset/TestbedMission-v2`. The defaults,
  and so every other id, are unchanged.
- v1: one landing rule for both action modes (a drone lands when it hovers at a base or its pad
  after having left it, so "return and land" before take-off does not land); individual rewards
  credit the drone that sensed and sum to the team reward; deadlock measured from the world's
  state alone (no goals); observations are no longer clipped (documented saturations only);
  `infos` hold only numbers (the report's numbers at the end, the `MissionReport` object from
  `env.unwrapped.report()`); wind gusts draw from their own seeded stream; unknown keywords raise
  Python's standard `TypeError`, bad values a `ValueError` naming the argument.
- v0: first release."""


def with_version_history(doc: str) -> str:
    """``doc`` (a class docstring ending in its "## Version History" heading) with
    :data:`VERSION_HISTORY` below the heading, at the docstring's indentation."""
    return doc.rstrip(" ") + "".join(f"    {line}\n" if line else "\n" for line in VERSION_HISTORY.splitlines())


def drone_spaces(settings: EnvSettings) -> tuple[spaces.Box, spaces.Space]:
    """One drone's observation and action spaces under ``settings`` (every adapter's)."""
    low, high = settings_bounds(settings)
    if settings.action_mode == "velocity":
        action: spaces.Space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
    else:
        action = spaces.Discrete(waypoint_actions(settings))  # hover, the M cells (or observed slots), home
    return spaces.Box(low, high, dtype=np.float32), action


class MsetParallelEnv(ParallelEnv):
    """# M-SET drone-swarm sensing (PettingZoo parallel environment)

    | Import             | `mset_env.parallel_env(...)`, `mset_env.env(...)` (AEC), or `pettingzoo.make("parallel", "mset/Testbed-v2")` |
    |--------------------|---------------------------------------------------------------------------|
    | Actions            | continuous (`velocity`) or discrete (`waypoint`)                           |
    | Parallel API       | yes                                                                        |
    | Agents             | `agents = ["drone_0", ..., "drone_{N-1}"]`                                 |
    | Action shape       | `velocity`: (2,); `waypoint`: Discrete(M + 2) (`observation="local"`: Discrete(C + 2)) |
    | Action values      | `velocity`: [-1, 1]; `waypoint`: {0, ..., M + 1}                           |
    | Observation shape  | (11 + 2 M + 6 K,); `observation="local"`: (11 + 7 C + 6 K,), for any mission and N |
    | Observation values | see the table below; every entry has finite bounds                         |
    | State shape        | (1 + 9 N + 2 M,)                                                           |

    ## Description
    A swarm of drones (pymunk discs) flies over a grid of cells and hovers to sense them. Each cell
    has a sensing requirement; the swarm's goal is to sense every cell in proportion to its
    requirement and in amount, without collisions, within its batteries, and to land back at a base.
    `N` is the number of drones, `M` the number of cells and `K` (`n_neighbors`) the number of nearby
    drones each drone sees. Units are SI throughout. The same core steps many worlds at once in
    `mset_env.vector_env` (same dynamics, bit for bit).

    ## Action Space
    - `velocity` (default; the mode the baselines use): a Box(-1, 1, (2,)) scaled to the drone's top
      speed; vectors longer than 1 are scaled back to length 1. The drone tracks the commanded
      velocity with its acceleration limit.
    - `waypoint`: Discrete(M + 2) with a built-in controller. `0` = hover where you are; `k` in 1..M =
      fly to the centre of cell `k - 1` and hover there (sensing it); `M + 1` = return to your start
      pad. The command holds until another is given; the controller decelerates to stop at the target.
      With `observation="local"` the waypoints name the drone's observed cells instead:
      Discrete(C + 2), `k` in 1..C = the cell in slot `k - 1` of the drone's last observation (a
      slot that shows no cell, when the mission has fewer than C cells, is "hover"), `C + 1` = home;
      so a model's actions, like its observations, do not depend on the mission's size.
    - Landing, in both modes: a drone lands when it hovers (speed <= `hover_speed_mps`) within
      `landing_radius_m` of a base or its own start pad after having left it (moved more than twice
      that radius away). A drone that never left its pad does not land.
    - `action_repeat=k` (either mode) makes one `step` a decision held for `k` world steps: rewards
      and `cost` are summed over them, the waypoint controller keeps steering, and the episode can
      end inside the decision. `max_cycles` then counts decisions.

    Actions are real numbers: Python or NumPy integers and floats (bools count as 0 and 1, as in
    Gymnasium's spaces); a waypoint is an integer, or a float with an integer value (`3.0`).
    Finite out-of-range values are clipped. Strings, bytes, complex numbers, None, NaN or infinite
    values, a wrong shape, a non-integer waypoint, a missing or an unknown agent raise `ValueError`
    naming the agent. Landed drones stay in `agents` until the episode ends; their actions are
    validated and ignored.

    ## Observation Space
    Per drone, float32. Saturations are part of the encoding; nothing else is clipped.

    | Index            | Meaning                                                    | Min | Max |
    |------------------|------------------------------------------------------------|-----|-----|
    | 0, 1             | own position, scaled so the arena is [-1, 1]^2             | -1  | 1   |
    | 2, 3             | own velocity / top speed (saturated at +-1)                | -1  | 1   |
    | 4, 5             | vector to own start pad / arena size                       | -1  | 1   |
    | 6                | battery fraction left (0 once the battery is spent)        | 0   | 1   |
    | 7                | decisions taken / `max_cycles`                             | 0   | 1   |
    | 8                | own priority (rank / N, random per episode)                | 0   | 1   |
    | 9                | at base (within `landing_radius_m` of a base or its pad)   | 0   | 1   |
    | 10               | landed                                                     | 0   | 1   |
    | 11 .. 10+M       | requirement per cell / largest requirement                 | 0   | 1   |
    | 11+M .. 10+2M    | sensed so far / requirement per cell (saturated at 2)      | 0   | 2   |
    | then K blocks of 6 | nearest other flying drones within `neighbor_radius_m`: relative position / radius (2), relative velocity / (2 x top speed) (2, saturated at +-1): each -1 to 1; priority (1), present (1): each 0 to 1; absent neighbours are zeros | -1 | 1 |

    The size-free observation (`observation="local"`, `C = n_cells_observed`, 9 by default) keeps
    entries 0..10 and the K neighbour blocks and replaces the per-cell entries by C blocks of 7, the
    drone's C nearest cells, nearest first (ties by cell number): the cell's centre relative to the
    drone / arena size (2, -1 to 1), its half-size / the arena's half-size (2, 0 to 1), its
    requirement left, `max(r - s, 0)` / largest requirement (0 to 1), sensed so far / requirement
    (0 to 2), present (0 to 1); slots beyond the mission's cells are zeros. Its shape is the same
    for every mission and swarm size, so one model flies any of them (the priority rank / N and the
    neighbour blocks are the drone's view of the others; `ObservationLayout.decode` reads both
    encodings back).

    ## Rewards
    A shared team reward by default (`reward_mode="team"`): every drone gets
    `w_mismatch * (mismatch_before - mismatch_after) - w_energy * energy_j - w_risk * risk_distance_m
    - w_contact * contacts` summed over the swarm for the step, with `mismatch = sum |s - r| / sum r`
    in requirement units. With `reward_mode="individual"` each drone gets its share: the improvement
    of the cells it sensed in the step (split equally among the drones sensing a cell), its own
    energy and risk distance, half of each drone-drone contact it was in and each of its wall
    contacts; the individual rewards of a step sum to the team reward. Weights:
    `reward_weights={"mismatch": 10.0, "energy": 1e-3, "risk": 1.0, "contact": 1.0}` by default.
    `env.unwrapped.team_return` is the episode's sum of team rewards so far, in either mode.
    `infos[agent]["cost"]` is the drone's safety cost in the step (its risk distance in metres plus
    its new contacts), for safe RL.

    ## Starting State
    Drones hover over their bases (drone `i` over base `i mod` the number of bases, spread out when
    bases are shared),
    at rest, with full batteries; priorities are a random permutation seeded by `reset(seed=...)`.

    ## Episode End
    For all drones at once: terminated when every drone has landed (at a base, or where its battery
    ran out); truncated after `max_cycles` decisions (default: the mission's time limit / (`dt_s` x
    `action_repeat`)). At the end `infos[agent]` also holds the report's numbers: the swarm's
    scalars (`mismatch_pct`, `risk_ratio`, `energy_j`, `completed`, ...) and the drone's own
    `drone_energy_j`, `drone_distance_m`, `drone_landed_at_base`; `env.unwrapped.report()` gives the
    whole `MissionReport` (per cell and per drone) at any time. `reset` returns the same keys (the report's numbers at the start,
    cost 0), so that client libraries which build their info specs from `reset` (TorchRL) know every
    key; the steps in between carry `cost` only.

    ## Arguments
    ```
    {arguments}
    ```

    {settings}

    - `mission`: a built-in name (`testbed`, `grid5x5`, `grid5x5-gaussian`, ...), the path of an
      M-SET CSV file, or a `Mission`. `mission_seed` seeds generated requirements (e.g. the
      testbed's random maps); `resample_mission=True` draws a new requirement map of a built-in
      mission at every `reset` from the episode's seed.
    - `task`: `"sensing"` (default) or `"mission"`, the whole mission: the episode ends when every
      drone has landed, when the batteries are out (both terminate) or after the usable battery's
      hover time (`max_cycles` default: 420 s for the Crazyflie preset, 336 s with a 20 % reserve;
      truncated); in the decision in which a drone's flight ends it gets `w_land` (1) if it landed
      at a base with battery left, `-w_stranded` (5) if its battery ran out, and `-w_unmet` (5)
      times the fraction of the requirement still unsensed (summed into the team reward, or its own
      with `reward_mode="individual"`); in waypoint mode "return and land" given to a drone that
      has not left its pad lands it there (it stays home). Weights in `reward_weights` as above.
    - `waypoint_control`: `"direct"` (default: fly to the cell's centre) or `"safe"`: drone `i`
      hovers at its own point of a cell, and gives way to higher-priority drones within 0.4 m
      (it slides past them, backs away inside 0.25 m, where no drone closes in on another); see
      `mset_env.sim.controller`.
    - `mission_seeds`: the pool (a range or a list of seeds) `resample_mission` draws each
      episode's map from, e.g. `range(1000)`, so that maps outside it are never trained on.
    - `preset`: the drone type; `max_speed_mps` (at most 10 m/s) overrides its top speed.
    - `world_config`: any `WorldConfig` field (`dt_s`, `substeps`, `risk_radius_m`,
      `hover_speed_mps`, `battery_reserve`, `wind_mps`, `deadlock_window_s`, ...).
    - `render_mode`: `"rgb_array"` (uint8 H x W x 3 frames) or `"human"` (a pygame-ce window).

    Unknown keywords raise `TypeError: ... got an unexpected keyword argument '...'`; values that
    are not numbers, not finite, not positive where physical, not integer counts or outside their
    bounds raise `ValueError` naming the argument and its range (the bounds: `make_settings` and
    `WorldConfig`). The bounds keep every run finite and the drones inside the walls: `dt_s` is at
    most 1 s, and a physics substep (`dt_s / substeps`) at most 0.1 s and half a drone's radius of
    flight at the fastest the drones can fly (their top speed, or the wind beyond what they hold
    against), so fast drones and strong wind need more `substeps`; the error says how many. Should
    a drone still pass through a wall (a crowd of very agile drones), `step` raises
    `RuntimeError` naming it rather than flying on outside. Seeds may be Python or NumPy integers.

    ## Version History
    """

    __doc__ = with_version_history(__doc__)
    __doc__ = __doc__.replace("{arguments}", arguments_line("parallel_env", "render_mode=None").replace("\n", "\n    "))
    __doc__ = __doc__.replace("{settings}", markdown_table(ENV_SETTINGS).replace("\n", "\n    "))

    metadata = {"name": "mset_v2", "render_modes": ["rgb_array", "human"], "render_fps": 10,
                "is_parallelizable": True}

    def __init__(self, mission: str | Mission = "testbed", n_drones: int = 4, action_mode: str = "velocity",
                 render_mode: str | None = None, max_cycles: int | None = None, **kwargs: Any) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, "
                             f"got {render_mode!r}")
        settings = make_settings(f"{type(self).__name__}.__init__", mission, n_drones, action_mode, max_cycles,
                                 **kwargs)
        self.core = SwarmCore(settings, 1)
        self.settings = settings
        self.render_mode = render_mode
        self.possible_agents = list(self.core.agents)
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        obs_space, act_space = drone_spaces(settings)
        self.observation_spaces = {a: obs_space for a in self.possible_agents}
        self.action_spaces = {a: act_space for a in self.possible_agents}
        self.state_space = spaces.Box(*self.core.state_bounds(), dtype=np.float32)
        self._renderer = EnvRenderer(render_mode, self.metadata["render_fps"])
        self.render_label = ""  # what flies, shown in the frames' heads-up display (e.g. the method)

    # ------------------------------------------------------------------ settings, read-only

    mission = property(lambda self: self.core.missions[0], doc="This episode's mission.")
    preset = property(lambda self: self.settings.preset)
    config = property(lambda self: self.settings.world, doc="The WorldConfig.")
    n_drones = property(lambda self: self.settings.n_drones)
    action_mode = property(lambda self: self.settings.action_mode)
    action_repeat = property(lambda self: self.settings.action_repeat)
    n_neighbors = property(lambda self: self.settings.n_neighbors)
    reward_mode = property(lambda self: self.settings.reward_mode)
    reward_weights = property(lambda self: dict(self.settings.reward_weights))
    resample_mission = property(lambda self: self.settings.resample_mission)
    task = property(lambda self: self.settings.task, doc="'sensing' or 'mission' (the whole mission).")
    waypoint_control = property(lambda self: self.settings.waypoint_control)
    num_cycles = property(lambda self: int(self.core.num_cycles[0]), doc="Decisions taken this episode.")
    team_return = property(lambda self: float(self.core.team_return[0]),
                           doc="The episode's sum of team rewards so far.")
    priorities = property(lambda self: self.core.priorities[0].copy(), doc="This episode's priority ranks.")

    @property
    def max_cycles(self) -> int:
        """Decisions per episode before truncation (settable, e.g. by PettingZoo's API test)."""
        return self.settings.max_cycles

    @max_cycles.setter
    def max_cycles(self, value: int) -> None:
        self.settings = self.core.set_max_cycles(value)

    @property
    def world(self):
        """The world of this env (a :class:`~.world.WorldView`: ``pos`` ``(N, 2)``, ...), None
        before the first reset."""
        return self.core.world.view(0) if self.core.started[0] else None

    def observation_space(self, agent: str) -> spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    # ------------------------------------------------------------------ episode

    def reset(self, seed: int | None = None, options: dict | None = None):
        self.core.reset([0], [check_seed(seed)])
        self.agents = list(self.possible_agents)
        self._agent_set = frozenset(self.agents)
        if self.render_mode is not None:
            self._renderer.reset(self.world, self.mission, self.core.priorities[0])
        obs = dict(zip(self.agents, self.core.observe()[0]))
        # The report's numbers already at reset (the episode's start), so client libraries that
        # build their info specs from reset (TorchRL) know every key the last step will carry.
        return obs, self._infos(np.zeros(self.n_drones), self.core.report(0))

    def step(self, actions: dict[str, Any]):
        if not self.core.started[0]:
            raise RuntimeError("call reset() before step()")
        if not self.agents:
            raise RuntimeError("the episode is over; call reset() to start another")
        core = self.core
        arr = core.check_actions(self._action_rows(actions), None)
        rewards, team, costs, terminated, truncated = core.step(arr, per_drone=self.reward_mode != "team")
        agents = self.agents
        done, truncate = bool(terminated[0]), bool(truncated[0])
        obs = dict(zip(agents, core.observe()[0]))
        reward = dict.fromkeys(agents, float(team[0])) if self.reward_mode == "team" else \
            dict(zip(agents, rewards[0].tolist()))
        if done or truncate:
            core.finish([0])
            infos = self._infos(costs[0], core.final_reports[0])
            self.agents = []
        else:
            infos = {a: {"cost": c} for a, c in zip(agents, costs[0].tolist())}
        if self.render_mode is not None:
            self._renderer.step(self.world, self.mission, self.core.priorities[0])
        return obs, reward, dict.fromkeys(agents, done), dict.fromkeys(agents, truncate), infos

    def _infos(self, costs: np.ndarray, report: MissionReport) -> dict[str, dict]:
        """Infos with the report's numbers: the swarm's scalars and each drone's own entries."""
        scalars = report.scalars()
        return {a: {"cost": c, **scalars, **report.drone_numbers(i)}
                for i, (a, c) in enumerate(zip(self.possible_agents, costs.tolist()))}

    def _action_rows(self, actions: dict[str, Any]) -> list[list[Any]]:
        """The dict of actions as one world's row of drone actions, in agent order, for the
        core's check (which names the agent of a bad value); errors for missing or unknown agents."""
        agents = self.agents
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict {{agent: action}}, got {type(actions).__name__}")
        if actions.keys() != self._agent_set:
            missing = [a for a in agents if a not in actions]
            unknown = [a for a in actions if a not in self._index]
            if missing:
                raise ValueError(f"no action for agent {missing[0]!r}; every agent in env.agents "
                                 f"needs one (landed drones' actions are ignored)")
            raise ValueError(f"action for unknown agent {unknown[0]!r}; agents are {agents}"
                             if unknown else f"actions given for agents not in env.agents: "
                             f"{[a for a in actions if a not in agents]}")
        return [[actions[a] for a in agents]]

    def report(self) -> MissionReport:
        """The mission report so far (the final one once the episode has ended)."""
        return self.core.report(0)

    def state(self) -> np.ndarray:
        if not self.core.started[0]:
            raise RuntimeError("call reset() first")
        return self.core.state(0)

    # ------------------------------------------------------------------ offline planners

    def mission_start(self) -> dict[str, Any]:
        """What an offline planner may know before flight: the mission, the preset, the world
        settings, each drone's start position and base, and this episode's priorities."""
        return self.core.mission_start(0)

    def observation_layout(self) -> ObservationLayout:
        """The decoder of this environment's observations."""
        return self.core.observer.layout()

    # ------------------------------------------------------------------ rendering

    def render(self):
        if self.render_mode is None:
            import gymnasium

            gymnasium.logger.warn("render() called without a render_mode; pass render_mode="
                                  "'rgb_array' or 'human' when creating the environment")
            return None
        if not self.core.started[0]:
            raise RuntimeError("call reset() before render()")
        self._renderer.hud = Hud(self.render_label, int(self.core.metrics.risk_events[0].sum()))
        return self._renderer.render(self.world, self.mission, self.core.priorities[0])

    def close(self) -> None:
        self._renderer.close()


def parallel_env(mission: str | Mission = "testbed", n_drones: int = 4, action_mode: str = "velocity",
                 render_mode: str | None = None, max_cycles: int | None = None, **kwargs) -> MsetParallelEnv:
    """Create the parallel environment (see :class:`MsetParallelEnv` for every argument)."""
    return MsetParallelEnv(mission, n_drones, action_mode, render_mode, max_cycles, **kwargs)


# The signatures show every setting with its default (mset_env.sim.settings declares them).
_RENDER = (inspect.Parameter("render_mode", inspect.Parameter.POSITIONAL_OR_KEYWORD, default=None),)
MsetParallelEnv.__init__.__signature__ = signature(_RENDER)
parallel_env.__signature__ = signature(_RENDER).replace(parameters=list(signature(_RENDER).parameters.values())[1:])


def raw_env(**kwargs):
    """The AEC form without wrappers."""
    return parallel_to_aec(parallel_env(**kwargs))


def env(**kwargs):
    """The AEC form (``parallel_to_aec``) with PettingZoo's order-enforcing wrapper."""
    aec = raw_env(**kwargs)
    return wrappers.OrderEnforcingWrapper(aec)
