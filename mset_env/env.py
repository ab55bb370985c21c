"""# M-SET drone-swarm sensing (PettingZoo parallel environment)

| Import             | `mset_env.parallel_env(...)`, `mset_env.env(...)` (AEC), or `pettingzoo.make("parallel", "mset/Testbed-v0")` |
|--------------------|---------------------------------------------------------------------------|
| Actions            | continuous (`velocity`) or discrete (`waypoint`)                           |
| Parallel API       | yes                                                                        |
| Agents             | `agents = ["drone_0", ..., "drone_{N-1}"]`                                 |
| Action shape       | `velocity`: (2,); `waypoint`: Discrete(M + 2)                              |
| Action values      | `velocity`: [-1, 1]; `waypoint`: {0, ..., M + 1}                           |
| Observation shape  | (11 + 2 M + 6 K,)                                                          |
| Observation values | see the table below; every entry has finite bounds                         |
| State shape        | (1 + 7 N + 2 M,)                                                           |

## Description
A swarm of drones (pymunk discs) flies over a grid of cells and hovers to sense them. Each cell has a
sensing requirement; the swarm's goal is to sense every cell in proportion to its requirement and in
amount, without collisions, within its batteries, and to land back at a base. `N` is the number of
drones, `M` the number of cells and `K` (`n_neighbors`) the number of nearby drones each drone sees.
Units are SI throughout.

## Action Space
- `velocity` (default; the mode the baselines use): a Box(-1, 1, (2,)) scaled to the drone's top speed;
  vectors longer than 1 are scaled back to length 1. The drone tracks the commanded velocity with its
  acceleration limit. It lands automatically when it hovers (speed <= `hover_speed_mps`) within
  `landing_radius_m` of a base or its own start pad after having left it.
- `waypoint`: Discrete(M + 2) with a built-in controller. `0` = hover where you are; `k` in 1..M = fly
  to the centre of cell `k - 1` and hover there (sensing it); `M + 1` = return to your start pad and land
  on arrival. The command holds until another is given; the controller decelerates to stop at the
  target.
- `action_repeat=k` (either mode) makes one `step` a decision held for `k` world steps: rewards and
  `cost` are summed over them, the waypoint controller keeps steering, and the episode can end
  inside the decision. `max_cycles` then counts decisions.

Finite out-of-range values are clipped. NaN or infinite values, a wrong shape, a non-integer waypoint,
a missing or an unknown agent raise `ValueError` naming the agent. Landed drones stay in `agents` until
the episode ends; their actions are validated and ignored.

## Observation Space
Per drone, float32:

| Index            | Meaning                                                    | Min | Max |
|------------------|------------------------------------------------------------|-----|-----|
| 0, 1             | own position, scaled so the arena is [-1, 1]^2             | -1  | 1   |
| 2, 3             | own velocity / top speed                                   | -1  | 1   |
| 4, 5             | vector to own start pad / arena size                       | -1  | 1   |
| 6                | battery fraction left                                      | 0   | 1   |
| 7                | time fraction of the episode elapsed                       | 0   | 1   |
| 8                | own priority (rank / N, random per episode)                | 0   | 1   |
| 9                | at base (within `landing_radius_m` of a base or its pad)   | 0   | 1   |
| 10               | landed                                                     | 0   | 1   |
| 11 .. 10+M       | requirement per cell / largest requirement                 | 0   | 1   |
| 11+M .. 10+2M    | sensed so far / requirement per cell (capped at 2)         | 0   | 2   |
| then K blocks of 6 | nearest other flying drones within `neighbor_radius_m`: relative position / radius (2), relative velocity / (2 x top speed) (2), priority (1), present (1); absent neighbours are zeros | -1 | 1 |

## Rewards
A shared team reward by default (`reward_mode="team"`): every drone gets
`w_mismatch * (mismatch_before - mismatch_after) - w_energy * energy_j - w_risk * risk_distance_m -
w_contact * contacts` summed over the swarm for the step, with `mismatch = sum |s - r| / sum r` in
requirement units. With `reward_mode="individual"` each drone gets its share: the mismatch improvement
split by how much each drone sensed in the step, and its own energy, risk distance and contacts.
Weights: `reward_weights={"mismatch": 10.0, "energy": 1e-3, "risk": 1.0, "contact": 1.0}` by default.
`env.unwrapped.team_return` is the episode's sum of team rewards so far, in either mode (the
benchmark's `team_return` column). `infos[agent]["cost"]` is the drone's safety cost in the step
(its risk distance in metres plus its new contacts), for safe RL.

## Starting State
Drones hover over their bases (drone `i` over base `i mod B`, spread out when bases are shared), at
rest, with full batteries; priorities are a random permutation seeded by `reset(seed=...)`.

## Episode End
For all drones at once: terminated when every drone has landed (at a base, or where its battery ran
out); truncated after `max_cycles` steps (default: the mission's time limit / (`dt_s` x
`action_repeat`)). The last `infos[agent]["report"]` holds the `MissionReport`; `env.unwrapped.report()` gives it at any time.

## Arguments
`parallel_env(mission="testbed", n_drones=4, action_mode="velocity", render_mode=None,
max_cycles=None, *, mission_seed=None, preset=CRAZYFLIE_2_1, max_speed_mps=None, n_neighbors=4,
reward_mode="team", reward_weights=None, action_repeat=1, resample_mission=False, **world_config)`

- `mission`: a built-in name (`testbed`, `grid5x5`, `grid5x5-gaussian`, ...), the path of an M-SET CSV
  file, or a `Mission`. `mission_seed` seeds generated requirements (e.g. the testbed's random maps);
  `resample_mission=True` draws a new requirement map of a built-in mission at every `reset` from
  the episode's seed (for training policies that generalise over maps).
- `preset`: the drone type; `max_speed_mps` overrides its top speed.
- `world_config`: any `WorldConfig` field (`dt_s`, `substeps`, `risk_radius_m`, `hover_speed_mps`,
  `battery_reserve`, `wind_mps`, ...).
- `render_mode`: `"rgb_array"` (uint8 H x W x 3 frames) or `"human"` (a pygame-ce window).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv
from pettingzoo.utils import parallel_to_aec, wrappers

from .energy import CRAZYFLIE_2_1, DronePreset
from .missions import Mission, is_generated, resolve_mission
from .report import MissionReport, report_from_world
from .world import World, WorldConfig

__all__ = ["MsetParallelEnv", "parallel_env", "env", "raw_env", "DEFAULT_REWARD_WEIGHTS",
           "ACTION_MODES", "ObservationLayout"]

ACTION_MODES = ("velocity", "waypoint")
DEFAULT_REWARD_WEIGHTS = {"mismatch": 10.0, "energy": 1e-3, "risk": 1.0, "contact": 1.0}
_OWN = 11  # own-state entries before the per-cell blocks
_NEIGHBOUR = 6  # entries per neighbour


@dataclass(frozen=True)
class ObservationLayout:
    """Turns observations back into SI quantities (the inverse of the observation table), so
    policies can run decentralised from their own observation."""

    centre: tuple[float, float]
    half: tuple[float, float]
    max_speed_mps: float
    n_cells: int
    n_neighbors: int
    neighbor_radius_m: float
    n_drones: int

    def decode(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """``obs`` of shape ``(D,)`` or ``(B, D)`` -> position and velocity (m, m/s), vector to the
        pad (m), battery, time fraction, priority rank (1..N), at-base and landed flags,
        requirement (normalised), sensed fraction per cell, and neighbours: relative position
        (m), relative velocity (m/s), priority rank and presence (each ``(..., K)``)."""
        obs = np.asarray(obs, dtype=np.float64)
        centre, half = np.asarray(self.centre), np.asarray(self.half)
        m, k = self.n_cells, self.n_neighbors
        nb = obs[..., _OWN + 2 * m:].reshape(*obs.shape[:-1], k, _NEIGHBOUR)
        return {
            "position": obs[..., 0:2] * half + centre,
            "velocity": obs[..., 2:4] * self.max_speed_mps,
            "to_pad": obs[..., 4:6] * 2 * half,
            "battery": obs[..., 6],
            "time": obs[..., 7],
            "priority": obs[..., 8] * self.n_drones,
            "at_base": obs[..., 9] > 0.5,
            "landed": obs[..., 10] > 0.5,
            "requirement": obs[..., _OWN:_OWN + m],
            "sensed": obs[..., _OWN + m:_OWN + 2 * m],
            "neighbor_position": nb[..., 0:2] * self.neighbor_radius_m,
            "neighbor_velocity": nb[..., 2:4] * 2 * self.max_speed_mps,
            "neighbor_priority": nb[..., 4] * self.n_drones,
            "neighbor_present": nb[..., 5] > 0.5,
        }


class MsetParallelEnv(ParallelEnv):
    """The M-SET swarm as a PettingZoo ParallelEnv; see the module docstring for the contract."""

    metadata = {"name": "mset_v0", "render_modes": ["rgb_array", "human"], "render_fps": 10,
                "is_parallelizable": True}

    def __init__(self, mission: str | Mission = "testbed", n_drones: int = 4,
                 action_mode: str = "velocity", render_mode: str | None = None,
                 max_cycles: int | None = None, *, mission_seed: int | None = None,
                 preset: DronePreset = CRAZYFLIE_2_1, max_speed_mps: float | None = None,
                 n_neighbors: int = 4, reward_mode: str = "team",
                 reward_weights: dict[str, float] | None = None, action_repeat: int = 1,
                 resample_mission: bool = False, **world_config: Any) -> None:
        if action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode must be one of {ACTION_MODES}, got {action_mode!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, "
                             f"got {render_mode!r}")
        if reward_mode not in ("team", "individual"):
            raise ValueError(f"reward_mode must be 'team' or 'individual', got {reward_mode!r}")
        if not (isinstance(n_drones, (int, np.integer)) and n_drones >= 1):
            raise ValueError(f"n_drones must be an integer >= 1, got {n_drones!r}")
        if not (isinstance(action_repeat, (int, np.integer)) and action_repeat >= 1):
            raise ValueError(f"action_repeat must be an integer >= 1, got {action_repeat!r}")
        if not (isinstance(n_neighbors, (int, np.integer)) and n_neighbors >= 0):
            raise ValueError(f"n_neighbors must be an integer >= 0, got {n_neighbors!r}")
        unknown = set(reward_weights or {}) - set(DEFAULT_REWARD_WEIGHTS)
        if unknown:
            raise ValueError(f"unknown reward weight(s) {sorted(unknown)}; "
                             f"known: {sorted(DEFAULT_REWARD_WEIGHTS)}")
        known = set(WorldConfig.__dataclass_fields__)
        bad = set(world_config) - known
        if bad:
            raise TypeError(f"unknown argument(s) {sorted(bad)}; world settings are {sorted(known)}")
        self.mission = resolve_mission(mission, seed=mission_seed)
        self.resample_mission = bool(resample_mission)
        if self.resample_mission and not is_generated(mission):
            raise ValueError(f"resample_mission needs a generated built-in mission (testbed, grid...), "
                             f"got {mission!r}")
        self._mission_spec = mission
        self.preset = preset if max_speed_mps is None else preset.with_speed(float(max_speed_mps))
        self.config = WorldConfig(**world_config)
        self.n_drones = int(n_drones)
        self.action_mode = action_mode
        self.render_mode = render_mode
        self.n_neighbors = int(n_neighbors)
        self.reward_mode = reward_mode
        self.reward_weights = {**DEFAULT_REWARD_WEIGHTS, **(reward_weights or {})}
        self.action_repeat = int(action_repeat)
        self.max_cycles = (int(max_cycles) if max_cycles is not None
                           else int(math.ceil(self.mission.time_limit_s / (self.config.dt_s * self.action_repeat))))
        self.possible_agents = [f"drone_{i}" for i in range(self.n_drones)]
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        m = self.mission.n_cells
        self.obs_dim = _OWN + 2 * m + _NEIGHBOUR * self.n_neighbors
        low = np.zeros(self.obs_dim, np.float32)
        high = np.ones(self.obs_dim, np.float32)
        low[0:6] = -1
        high[_OWN + m:_OWN + 2 * m] = 2
        nb = _OWN + 2 * m
        for k in range(self.n_neighbors):
            low[nb + _NEIGHBOUR * k: nb + _NEIGHBOUR * k + 4] = -1
        obs_space = spaces.Box(low, high, dtype=np.float32)
        if action_mode == "velocity":
            act_space: spaces.Space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        else:
            act_space = spaces.Discrete(m + 2)
        self.observation_spaces = {a: obs_space for a in self.possible_agents}
        self.action_spaces = {a: act_space for a in self.possible_agents}
        n = self.n_drones
        s_low = np.concatenate([[0.0], np.tile([-1, -1, -1, -1, 0, 0, 0], n), np.zeros(2 * m)])
        s_high = np.concatenate([[1.0], np.ones(7 * n), np.ones(m), np.full(m, 2.0)])
        self.state_space = spaces.Box(s_low.astype(np.float32), s_high.astype(np.float32),
                                      dtype=np.float32)
        self._np_random, self._seed = seeding.np_random(None)
        self.world: World | None = None
        self._renderer = None
        self._trails: list[list[tuple[float, float]]] = []
        self._frames_hook = None
        self._set_requirements()
        xmin, ymin, xmax, ymax = self.mission.arena
        self._centre = np.array([(xmin + xmax) / 2, (ymin + ymax) / 2])
        self._half = np.array([(xmax - xmin) / 2, (ymax - ymin) / 2])
        self._size = 2 * self._half
        self._obs_low, self._obs_high = obs_space.low, obs_space.high
        self._inv_half = 1.0 / self._half
        self._inv_size = 1.0 / self._size
        self._inv_speed = 1.0 / self.preset.max_speed_mps
        self._inv_battery_j = 1.0 / self.preset.battery_j
        affine = np.zeros((4, 6))
        affine[0, 0], affine[1, 1] = self._inv_half
        affine[2, 2] = affine[3, 3] = self._inv_speed
        affine[0, 4], affine[1, 5] = -self._inv_size
        self._obs_affine = affine
        self._radius = self.config.neighbor_radius_m
        # Relative (x, y, vx, vy) of a neighbour -> observation entries.
        self._neighbour_scale = np.array([1 / self._radius, 1 / self._radius,
                                          0.5 * self._inv_speed, 0.5 * self._inv_speed])
        self._rows = np.repeat(np.arange(self.n_drones), self.n_drones).reshape(self.n_drones, -1)

    def _set_requirements(self) -> None:
        """The parts of observations and rewards that depend on the requirement map."""
        req = self.mission.requirements
        self._req_norm = (req / req.max() if req.max() > 0 else np.zeros_like(req)).astype(np.float32)
        self._req_s = np.maximum(self.mission.required_s, 1e-9)
        self._inv_req_s = 1.0 / self._req_s
        self._req_total = float(req.sum())

    # ------------------------------------------------------------------ spaces

    def observation_space(self, agent: str) -> spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    # ------------------------------------------------------------------ episode

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._np_random, self._seed = seeding.np_random(seed)
        rng = self._np_random
        if self.resample_mission:  # a new requirement map for every episode, from the episode seed
            self.mission = resolve_mission(self._mission_spec, seed=int(rng.integers(2**31 - 1)))
            self._set_requirements()
        world_seed = int(rng.integers(2**63 - 1))
        self.world = World(self.mission, self.n_drones, self.preset, self.config, seed=world_seed)
        self.priorities = (rng.permutation(self.n_drones) + 1).astype(np.float64)
        self._priority_norm = self.priorities / self.n_drones
        m = self.mission.n_cells
        self._obs_template = np.zeros((self.n_drones, self.obs_dim), np.float32)
        self._obs_template[:, 8] = self._priority_norm
        self._obs_template[:, _OWN:_OWN + m] = self._req_norm
        # Entries 0..5 are affine in (x, y, vx, vy): obs[:, :6] = state @ A + offset.
        self._obs_template[:, 0:2] = -self._centre * self._inv_half
        self._obs_template[:, 4:6] = self.world.pads * self._inv_size
        self.agents = list(self.possible_agents)
        self._agent_set = frozenset(self.agents)
        self.num_cycles = 0
        self._mismatch = self._mismatch_now()
        self._contacts_seen = np.zeros(self.n_drones, np.int64)
        self._waypoint = np.zeros(self.n_drones, np.int64)
        self._hold = self.world.pos.copy()
        self._final_report: MissionReport | None = None
        self.team_return = 0.0
        if self.render_mode is not None:
            self._trails = [[tuple(p)] for p in self.world.pos]
        obs = self._observations()
        infos = {a: {"cost": 0.0} for a in self.agents}
        if self.render_mode == "human":
            self.render()
        return obs, infos

    def step(self, actions: dict[str, Any]):
        if self.world is None:
            raise RuntimeError("call reset() before step()")
        if not self.agents:
            raise RuntimeError("the episode is over; call reset() to start another")
        world = self.world
        cmd = self._commands(actions)
        team, individual, costs = self._world_step(cmd)
        for _ in range(self.action_repeat - 1):  # the same command for the rest of the decision
            if world.all_landed:
                break
            more = self._world_step(self._steer() if self.action_mode == "waypoint" else cmd)
            team += more[0]
            costs = costs + more[2]
            if individual is not None:
                individual = individual + more[1]
        self.num_cycles += 1
        self.team_return += team
        agents = self.agents
        if individual is None:
            rewards = dict.fromkeys(agents, team)
        else:
            rewards = dict(zip(agents, individual.tolist()))
        done = world.all_landed
        truncate = not done and self.num_cycles >= self.max_cycles
        terminations = dict.fromkeys(agents, done)
        truncations = dict.fromkeys(agents, truncate)
        infos = {a: {"cost": c} for a, c in zip(agents, costs.tolist())}
        obs = self._observations()
        if done or truncate:
            report = self.report()
            self._final_report = report
            for a in agents:
                infos[a]["report"] = report
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return obs, rewards, terminations, truncations, infos

    def _world_step(self, cmd: np.ndarray):
        """One world step: (team reward, individual rewards or None in team mode, costs per drone)."""
        world = self.world
        before_by_drone = self._contacts_seen
        world.step(cmd, auto_land=self.action_mode == "velocity")
        if self.action_mode == "waypoint":
            self._land_returned()
        if self.render_mode is not None:
            for trail, p in zip(self._trails, world.pos.tolist()):
                trail.append(tuple(p))
                del trail[:-200]
        if world.contacts.step_new:
            new_contacts = world.contacts.by_drone - before_by_drone
            self._contacts_seen = world.contacts.by_drone.copy()
            costs = world.step_risk_m + new_contacts
        else:
            new_contacts = world._zeros
            costs = world.step_risk_m
        if world.sensed_this_step:
            mismatch = self._mismatch_now()
            improvement = self._mismatch - mismatch
            self._mismatch = mismatch
        else:
            improvement = 0.0
        w = self.reward_weights
        team = float(w["mismatch"] * improvement - w["energy"] * world.step_energy_j.sum()
                     - w["risk"] * world.step_risk_m.sum() - w["contact"] * world.contacts.step_new)
        individual = (self._individual_rewards(improvement, new_contacts) if self.reward_mode == "individual"
                      else None)
        return team, individual, costs

    def report(self) -> MissionReport:
        """The mission report so far (the final one once the episode has ended)."""
        if self.world is None:
            raise RuntimeError("call reset() first")
        if self._final_report is not None:
            return self._final_report
        return report_from_world(self.world, self.possible_agents)

    def state(self) -> np.ndarray:
        w = self._require_world()
        per = np.column_stack([
            (w.pos - self._centre) / self._half,
            np.clip(w.vel / self.preset.max_speed_mps, -1, 1),
            w.battery_fraction,
            w.landed.astype(np.float64),
            self.priorities / self.n_drones,
        ])
        sensed = np.minimum(w.sensing_s / self._req_s, 2.0)
        t = min(self.num_cycles / max(self.max_cycles, 1), 1.0)
        out = np.concatenate([[t], np.clip(per, -1, 1).ravel(), self._req_norm, sensed])
        return out.astype(np.float32)

    # ------------------------------------------------------------------ offline planners

    def mission_start(self) -> dict[str, Any]:
        """What an offline planner may know before flight: the mission, the preset, the world
        settings, each drone's start position and base, and this episode's priorities."""
        w = self._require_world()
        return {"mission": self.mission, "preset": self.preset, "config": self.config,
                "agents": list(self.possible_agents), "start_positions": w.pads.copy(),
                "home_base": w.home_base.copy(), "priorities": self.priorities.copy(),
                "dt_s": self.config.dt_s, "max_cycles": self.max_cycles,
                "action_mode": self.action_mode, "action_repeat": self.action_repeat,
                "layout": self.observation_layout()}

    def observation_layout(self) -> ObservationLayout:
        """The decoder of this environment's observations."""
        return ObservationLayout(centre=tuple(self._centre), half=tuple(self._half),
                                 max_speed_mps=self.preset.max_speed_mps,
                                 n_cells=self.mission.n_cells, n_neighbors=self.n_neighbors,
                                 neighbor_radius_m=self._radius, n_drones=self.n_drones)

    def set_goals(self, goals: dict[str, Any]) -> None:
        """Declare where drones are heading (``{agent: (x, y) or None}``); informational, it only
        feeds the deadlock metric of the report."""
        w = self._require_world()
        arr = w.goals.copy()
        for agent, goal in goals.items():
            if agent not in self._index:
                raise ValueError(f"unknown agent {agent!r}")
            arr[self._index[agent]] = np.nan if goal is None else np.asarray(goal, dtype=np.float64)
        w.set_goals(arr)

    # ------------------------------------------------------------------ actions

    def _commands(self, actions: dict[str, Any]) -> np.ndarray:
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
        if self.action_mode == "velocity":
            return self._velocity_commands(actions)
        return self._waypoint_commands(actions)

    def _velocity_commands(self, actions: dict[str, Any]) -> np.ndarray:
        try:
            arr = np.array([actions[a] for a in self.agents], dtype=np.float64)
        except (ValueError, TypeError):
            arr = None
        if arr is None or arr.shape != (self.n_drones, 2):
            self._explain_bad_velocity(actions)
        # One comparison covers the common case; NaN fails it too and is caught below.
        if not (np.abs(arr) <= 1.0).all():
            finite = np.isfinite(arr).all(axis=1)
            if not finite.all():
                bad = self.agents[int(np.argmin(finite))]
                raise ValueError(f"action for {bad!r} is not finite: {actions[bad]!r}")
            np.clip(arr, -1.0, 1.0, out=arr)
        # Vectors longer than 1 are brought back onto the unit circle.
        norm2 = np.einsum("ij,ij->i", arr, arr)
        if norm2.max() > 1.0:
            arr /= np.sqrt(np.maximum(norm2, 1.0))[:, None]
        arr *= self.preset.max_speed_mps
        return arr

    def _explain_bad_velocity(self, actions: dict[str, Any]) -> None:
        for a in self.agents:
            try:
                if actions[a] is None:
                    raise TypeError
                one = np.asarray(actions[a], dtype=np.float64)
            except (ValueError, TypeError):
                raise ValueError(f"action for {a!r} is not numeric: {actions[a]!r}") from None
            if one.shape != (2,):
                raise ValueError(f"action for {a!r} has shape {one.shape}, expected (2,)")
        raise ValueError(f"actions could not be read as an (N, 2) array: {actions!r}")

    def _waypoint_commands(self, actions: dict[str, Any]) -> np.ndarray:
        n_actions = self.mission.n_cells + 2
        for i, a in enumerate(self.agents):
            value = actions[a]
            try:
                k = int(value)
                ok = float(value) == k
            except (TypeError, ValueError, OverflowError):
                ok = False
            if not ok or np.ndim(value) != 0:
                raise ValueError(f"action for {a!r} must be an integer waypoint, got {value!r}")
            if not 0 <= k < n_actions:
                raise ValueError(f"action for {a!r} is {k}, outside 0..{n_actions - 1}")
            if k != self._waypoint[i] or k == 0:
                if k == 0 and self._waypoint[i] != 0:
                    self._hold[i] = self.world.pos[i]
                self._waypoint[i] = k
        return self._steer()

    def _targets(self) -> np.ndarray:
        wp = self._waypoint
        m = self.mission.n_cells
        targets = self._hold.copy()
        cells = (wp >= 1) & (wp <= m)
        targets[cells] = self.mission.cell_centres[wp[cells] - 1]
        home = wp == m + 1
        targets[home] = self.world.pads[home]
        return targets

    def _steer(self) -> np.ndarray:
        """Go-to-point controller: full speed, slowing to stop at the target."""
        w = self.world
        targets = self._targets()
        delta = targets - w.pos
        dist = np.hypot(delta[:, 0], delta[:, 1])
        # Top speed, then the speed that stops at the target braking at half the acceleration
        # limit, then a proportional approach that never overshoots within one control step.
        v = np.minimum(np.minimum(self.preset.max_speed_mps,
                                  np.sqrt(self.preset.accel_limit_mps2 * dist)),
                       dist * (0.5 / self.config.dt_s))
        scale = np.divide(v, dist, out=np.zeros_like(dist), where=dist > 1e-9)
        goals = np.where((self._waypoint > 0)[:, None], targets, np.nan)
        w.set_goals(goals)
        return delta * scale[:, None]

    def _land_returned(self) -> None:
        w = self.world
        home = (self._waypoint == self.mission.n_cells + 1) & ~w.landed
        if home.any():
            arrived = home & w.hovering & (np.hypot(*(w.pos - w.pads).T) <= w.config.landing_radius_m)
            if arrived.any():
                w.land(arrived)

    # ------------------------------------------------------------------ observations and rewards

    def _mismatch_now(self) -> float:
        s = self.world.sensing_s / self.mission.seconds_per_unit
        if self._req_total <= 0:
            return float(s.sum())
        return float(np.abs(s - self.mission.requirements).sum() / self._req_total)

    def _observations(self) -> dict[str, np.ndarray]:
        w = self.world
        m = self.mission.n_cells
        obs = self._obs_template.copy()
        obs[:, 0:6] += w.state @ self._obs_affine
        obs[:, 6] = 1.0 - w.energy_j * self._inv_battery_j
        obs[:, 7] = self.num_cycles / max(self.max_cycles, 1)
        obs[:, 9] = w.at_spot
        if w._any_landed:
            obs[:, 10] = w.landed
        obs[:, _OWN + m:_OWN + 2 * m] = w.sensing_s * self._inv_req_s
        if self.n_neighbors and self.n_drones > 1:
            self._neighbour_features(obs[:, _OWN + 2 * m:])
        np.clip(obs, self._obs_low, self._obs_high, out=obs)
        return dict(zip(self.agents, obs))

    def _neighbour_features(self, out: np.ndarray) -> None:
        """Fill ``out`` ((N, 6K) view) with the K nearest flying neighbours of each drone."""
        w = self.world
        n, k = self.n_drones, self.n_neighbors
        nb = w.neighbours
        block = out.reshape(n, k, _NEIGHBOUR)
        if nb.dense is not None:
            # Small swarms: every drone's nearest `take` others, masked by range (landed drones
            # are at infinite distance in the dense matrix, so they are never neighbours).
            take = min(k, n - 1)
            order = np.argsort(nb.dense, axis=1)[:, :take]
            valid = nb.dense[self._rows[:, :take], order] < self._radius
            rel = (w.state[order] - w.state[:, None, :]) * self._neighbour_scale
            rel *= valid[..., None]
            block[:, :take, 0:4] = rel
            block[:, :take, 4] = self._priority_norm[order] * valid
            block[:, :take, 5] = valid
            return
        pi, pj, pd = nb.within(self._radius)
        i = np.concatenate([pi, pj])
        j = np.concatenate([pj, pi])
        d = np.concatenate([pd, pd])
        idx = np.lexsort((j, d, i))
        i, j = i[idx], j[idx]
        start = np.searchsorted(i, np.arange(n))
        rank = np.arange(len(i)) - start[i]
        keep = rank < k
        owner, other, slot = i[keep], j[keep], rank[keep]
        if len(owner) == 0:
            return
        block[owner, slot, 0:4] = (w.state[other] - w.state[owner]) * self._neighbour_scale
        block[owner, slot, 4] = self._priority_norm[other]
        block[owner, slot, 5] = 1.0

    def _individual_rewards(self, improvement: float, new_contacts: np.ndarray) -> np.ndarray:
        w, wt = self.world, self.reward_weights
        # Split the swarm's mismatch improvement by how much each drone sensed this step.
        sensed = w.hovering & (w.cell_of >= 0)
        share = sensed / sensed.sum() if sensed.any() else np.zeros(self.n_drones)
        return (wt["mismatch"] * improvement * share - wt["energy"] * w.step_energy_j
                - wt["risk"] * w.step_risk_m - wt["contact"] * new_contacts)

    def _require_world(self) -> World:
        if self.world is None:
            raise RuntimeError("call reset() first")
        return self.world

    # ------------------------------------------------------------------ rendering

    def render(self):
        if self.render_mode is None:
            import gymnasium

            gymnasium.logger.warn("render() called without a render_mode; pass render_mode="
                                  "'rgb_array' or 'human' when creating the environment")
            return None
        from . import render as _render

        if self._renderer is None or self._renderer.mission is not self.mission:  # a resampled map
            if self._renderer is not None:
                self._renderer.close()
            self._renderer = _render.Renderer(self.mission, risk_radius_m=self.config.risk_radius_m)
        frame = self._renderer.frame(self._require_world(), self._trails, self.priorities)
        if self.render_mode == "human":
            self._renderer.show(frame, fps=self.metadata["render_fps"])
            return None
        return frame

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_renderer"] = None  # windows and surfaces are recreated on demand
        return state


def parallel_env(mission: str | Mission = "testbed", n_drones: int = 4, action_mode: str = "velocity",
                 render_mode: str | None = None, max_cycles: int | None = None, **kwargs) -> MsetParallelEnv:
    """Create the parallel environment (see the module docstring for every argument)."""
    return MsetParallelEnv(mission, n_drones, action_mode, render_mode, max_cycles, **kwargs)


def raw_env(**kwargs):
    """The AEC form without wrappers."""
    return parallel_to_aec(parallel_env(**kwargs))


def env(**kwargs):
    """The AEC form (``parallel_to_aec``) with PettingZoo's order-enforcing wrapper."""
    aec = raw_env(**kwargs)
    return wrappers.OrderEnforcingWrapper(aec)
