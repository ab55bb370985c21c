"""The simulation core every environment adapter drives: B worlds with their task, as arrays.

:class:`SwarmCore` composes the :mod:`world <mset_env.sim.world>` (physics), the
:mod:`metrics <mset_env.sim.metrics>` (risk, encounters, deadlock, the report), the
:mod:`task <mset_env.sim.task>` (observations, rewards, episode end) and the
:mod:`controller <mset_env.sim.controller>` (action modes, landing) for ``B`` worlds at once. The
PettingZoo env (``B = 1``), the central Gymnasium env and the vector envs are thin adapters over it:
they translate dicts or vectors into ``(B, N, ...)`` arrays, and decide when worlds reset.

World ``b`` has its own episode random generator, seeded by ``reset(seed=...)`` and continuing
across unseeded resets, so world ``b`` of a batch reset with seed ``s + b`` is, step for step, the
single env reset with seed ``s + b``. NumPy only (no PettingZoo, no Gymnasium).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import make_dataclass, replace
from typing import Any, Callable

import numpy as np

from .actions import ActionCheck, action_array
from .controller import GIVE_WAY_M, WaypointController, give_way, landing, velocity_commands
from .energy import DronePreset
from .metrics import Metrics
from ..missions import Mission, is_generated, resolve_mission
from .report import MissionReport
from .task import (DEFAULT_REWARD_WEIGHTS, NEIGHBOUR, OWN, Observer, cell_block, cells_observed,
                   episode_end, flight_end_reward, waypoint_actions,
                   individual_reward, mismatch, team_reward, unmet_fraction)
from .checks import check_count, did_you_mean, is_integer, is_real, show
from .settings import ACTION_MODES, ENV_SETTINGS, MAX_CYCLES, TASKS, WAYPOINT_CONTROLS, WORLD_SETTINGS, check_all
from .world import _EVERY, World, WorldConfig, _add_at, _at, check_physics

__all__ = ["STATE_DRONE", "state_landed", "ACTION_MODES", "TASKS", "WAYPOINT_CONTROLS", "EnvSettings", "make_settings", "mission_time_limit_s", "resample_from",
           "SwarmCore", "action_array", "check_seed", "check_observation_size", "env_and_drone", "state_bounds"]

def _env_settings_class() -> type:
    """:class:`EnvSettings`: a frozen dataclass with a field per :data:`~mset_env.sim.settings.ENV_SETTINGS`
    entry (``mission`` the resolved :class:`~mset_env.missions.Mission`, ``max_cycles`` resolved,
    ``preset`` with ``max_speed_mps`` applied, ``reward_weights`` merged with the defaults,
    ``mission_seeds`` a tuple), plus ``mission_spec`` (the mission as given) and ``world`` (the
    :class:`~mset_env.sim.world.WorldConfig`)."""
    fields_ = [(s.name, Any) for s in ENV_SETTINGS]
    fields_.insert(1, ("mission_spec", Any))
    fields_.append(("world", WorldConfig))
    cls = make_dataclass("EnvSettings", fields_, frozen=True,
                         namespace={"__doc__": "Validated settings of an environment (what its constructor was "
                                               "given, resolved); see :func:`make_settings`."})
    cls.__module__ = __name__  # pickles by name, as a class written here would
    return cls


EnvSettings = _env_settings_class()

MAX_REWARD_WEIGHT = 1e6  # magnitude of a reward weight: rewards and returns stay far from overflow
MAX_OBSERVATION_VALUES = 500_000_000  # B x N x observation size: 2 GB of float32 observations


def check_seed(seed) -> int | None:
    """A seed as Python int (NumPy integers accepted), or None; ValueError otherwise."""
    if seed is None:
        return None
    if is_integer(seed) and seed >= 0:
        return int(seed)
    raise ValueError(f"seed must be None or an integer >= 0, got {seed!r}")


def make_settings(owner: str, mission: str | Mission = "testbed", n_drones: int = 4,
                  action_mode: str = "velocity", max_cycles: int | None = None, **kwargs: Any) -> EnvSettings:
    """Check every constructor value and build :class:`EnvSettings`.

    The settings, their defaults and bounds are :data:`mset_env.sim.settings.ENV_SETTINGS` (and
    :data:`~mset_env.sim.settings.WORLD_SETTINGS` for ``**world_config``, the fields of
    :class:`~mset_env.sim.world.WorldConfig`). Unknown keywords raise Python's own ``TypeError:
    <owner>() got an unexpected keyword argument '...'``; bad values a ``ValueError`` naming the
    argument and what it may be. Numbers are Python or NumPy integers and floats (not bools or
    strings). Beyond each setting's own check: ``resample_mission`` needs a generated built-in
    mission, ``mission_seeds`` needs ``resample_mission``, the default ``max_cycles`` (the time
    limit / (``dt_s`` x ``action_repeat``)) must be within its bound, and the world settings must
    satisfy the substep rule for the drone.
    """
    world_names = set(WORLD_SETTINGS.names())
    env_names = set(ENV_SETTINGS.names())
    for name in kwargs:
        if name not in world_names and name not in env_names:
            raise TypeError(f"{owner}() got an unexpected keyword argument {name!r}")
    given = {"mission": mission, "n_drones": n_drones, "action_mode": action_mode, "max_cycles": max_cycles,
             **{k: v for k, v in kwargs.items() if k in env_names}}
    v = check_all(ENV_SETTINGS, given)
    preset = v["preset"]
    if v["max_speed_mps"] is not None:
        preset = preset.with_speed(v["max_speed_mps"])
    weights = _reward_weights(v["reward_weights"])
    config = WorldConfig(**{k: val for k, val in kwargs.items() if k in world_names})
    check_physics(preset, config)
    resolved = resolve_mission(mission, seed=v["mission_seed"])
    if v["resample_mission"] and not is_generated(mission):
        raise ValueError(f"resample_mission needs a generated built-in mission (testbed, grid...), "
                         f"got {mission!r}")
    pool = _seed_pool(v["mission_seeds"])
    if pool is not None and not v["resample_mission"]:
        raise ValueError("mission_seeds is the pool resample_mission draws from: pass resample_mission=True too")
    max_cycles = v["max_cycles"]
    if max_cycles is None:
        limit_s = mission_time_limit_s(preset, config) if v["task"] == "mission" else resolved.time_limit_s
        max_cycles = int(math.ceil(limit_s / (config.dt_s * v["action_repeat"]) - 1e-9))
        if max_cycles > MAX_CYCLES:
            raise ValueError(f"max_cycles must be at most {MAX_CYCLES}, and its default, the time limit of "
                             f"{show(limit_s)} s / (dt_s {show(config.dt_s)} s x action_repeat {v['action_repeat']}), is "
                             f"{show(max_cycles)}: pass a smaller max_cycles")
    return EnvSettings(**{**v, "mission": resolved, "mission_spec": mission, "max_cycles": max_cycles,
                          "preset": preset, "reward_weights": weights, "mission_seeds": pool, "world": config})


def _reward_weights(given) -> dict[str, float]:
    """The default reward weights updated by ``given`` (None, or a mapping of known names to real
    numbers within :data:`MAX_REWARD_WEIGHT`)."""
    weights = dict(DEFAULT_REWARD_WEIGHTS)
    if given is None:
        return weights
    if not isinstance(given, Mapping):
        raise ValueError(f"reward_weights must be a mapping of weight names to numbers (known: "
                         f"{', '.join(sorted(DEFAULT_REWARD_WEIGHTS))}), got {show(given)}")
    for name, value in given.items():
        if name not in DEFAULT_REWARD_WEIGHTS:
            raise ValueError(f"unknown reward weight {show(name)}{did_you_mean(name, DEFAULT_REWARD_WEIGHTS)}; "
                             f"known: {sorted(DEFAULT_REWARD_WEIGHTS)}")
        if not (is_real(value) and abs(value) <= MAX_REWARD_WEIGHT):  # also refuses NaN
            raise ValueError(f"reward_weights[{name!r}] must be a finite number in [{show(-MAX_REWARD_WEIGHT)}, "
                             f"{show(MAX_REWARD_WEIGHT)}], got {show(value)}")
        weights[name] = float(value)
    return weights


MAX_SEED_POOL = 1_000_000


def _seed_pool(seeds) -> tuple[int, ...] | None:
    """``mission_seeds`` as a tuple of distinct integers >= 0 (a ``range`` or any sequence), or None."""
    if seeds is None:
        return None
    try:
        values = list(seeds) if len(seeds) <= MAX_SEED_POOL else None
    except TypeError:
        values = None
    if values is None:
        raise ValueError(f"mission_seeds must be a range or a sequence of at most {MAX_SEED_POOL} seeds, got {seeds!r}")
    if not values:
        raise ValueError("mission_seeds is empty")
    pool = tuple(check_count("mission_seeds entry", v, 0) for v in values)
    if len(set(pool)) != len(pool):
        raise ValueError("mission_seeds repeats a seed")
    return pool


# The env keywords of the training recipes' task (mset_env.train.sb3.RECIPE, RLlibConfig): the whole
# mission, waypoints with the safe controller, each drone rewarded for its own part.
WHOLE_MISSION = {"task": "mission", "waypoint_control": "safe", "reward_mode": "individual"}


def resample_from(seeds: tuple[int, int] | None) -> dict:
    """The env keywords that draw each episode's map from ``range(lo, hi)`` (``seeds = (lo, hi)``,
    the training configs' ``mission_seeds``); none for None (one fixed map)."""
    if seeds is None:
        return {}
    lo, hi = seeds
    return {"resample_mission": True, "mission_seeds": range(int(lo), int(hi))}


def mission_time_limit_s(preset: DronePreset, config: WorldConfig) -> float:
    """The whole-mission task's time limit: the usable battery (capacity minus the reserve) spent
    hovering, in seconds (420 s for the Crazyflie 2.1, 336 s with a 20 % reserve)."""
    return preset.battery_j * (1.0 - config.battery_reserve) / preset.power.hover_power_w()


def _drone_name(world: int, drone: int) -> str:
    return f"drone_{drone}"


def env_and_drone(world: int, drone: int) -> str:
    """How vector envs name a drone in errors."""
    return f"env {world}, drone_{drone}"


STATE_DRONE = ("x", "y", "vx", "vy", "battery", "landed", "priority", "command_x", "command_y")
"""The entries of each drone's block in :meth:`SwarmCore.state` (after the time, before the cells)."""


def state_landed(state: np.ndarray, n_drones: int) -> np.ndarray:
    """``(..., N)`` bool: the drones whose flight has ended (landed, or down with an empty battery)
    in states ``(..., 1 + 9 N + 2 M)`` of :meth:`SwarmCore.state`."""
    k = len(STATE_DRONE)
    return state[..., 1 + STATE_DRONE.index("landed"):1 + k * n_drones:k] > 0.5


def state_bounds(settings: EnvSettings) -> tuple[np.ndarray, np.ndarray]:
    """The bounds of :meth:`SwarmCore.state` under ``settings``."""
    n, m, k = settings.n_drones, settings.mission.n_cells, len(STATE_DRONE)
    low = np.concatenate([[0.0], np.tile([-1, -1, -1, -1, 0, 0, 0, -1, -1], n), np.zeros(2 * m)])
    high = np.concatenate([[1.0], np.ones(k * n), np.ones(m), np.full(m, settings.sensed_cap)])
    return low.astype(np.float32), high.astype(np.float32)


def check_observation_size(b: int, settings: EnvSettings) -> None:
    """Refuse ``b`` worlds whose observations would exceed :data:`MAX_OBSERVATION_VALUES`."""
    n, m = settings.n_drones, settings.mission.n_cells
    values = b * n * (OWN + cell_block(m, cells_observed(settings)) + NEIGHBOUR * settings.n_neighbors)
    if values > MAX_OBSERVATION_VALUES:
        raise ValueError(f"{b} world(s) x {n} drones x {m} cells make {values} observation values "
                         f"per step, more than {MAX_OBSERVATION_VALUES} (2 GB): use fewer worlds, drones or cells")


class SwarmCore:
    """``B`` worlds of one environment's settings, stepped together.

    Args:
        settings: see :func:`make_settings`.
        num_worlds: ``B``.
        label: ``label(b, i)`` names drone ``i`` of world ``b`` in error messages.
    """

    def __init__(self, settings: EnvSettings, num_worlds: int = 1,
                 label: Callable[[int, int], str] | None = None) -> None:
        self.settings = s = settings
        self.b = b = check_count("num_envs", num_worlds, 1)
        self.n = n = s.n_drones
        check_observation_size(b, s)
        self.agents = [f"drone_{i}" for i in range(n)]
        self.label = label or _drone_name
        self.check_actions = ActionCheck(b, n, s.action_mode, waypoint_actions(s), self.label)
        self.world = World(s.mission, n, b, s.preset, s.world)
        self.metrics = Metrics(self.world)
        self.observer = Observer(self.world, s.n_neighbors, cells_observed(s), s.sensed_cap)
        self.controller = None
        if s.action_mode == "waypoint":
            bounds = s.mission.cell_bounds() if s.waypoint_control == "safe" else None
            self.controller = WaypointController(s.mission.cell_centres, self.world.pads, b, s.preset.max_speed_mps,
                                                 s.preset.accel_limit_mps2, s.world.dt_s, cell_bounds=bounds)
        self._mission_task = s.task == "mission"
        self._give_way = s.action_mode == "waypoint" and s.waypoint_control == "safe" and n > 1
        m = s.mission.n_cells
        self.n_actions = m + 2  # the controller's waypoints: hover, the M cells, home
        self._local_waypoints = s.action_mode == "waypoint" and s.observation == "local"
        self.missions = [s.mission] * b
        self.requirements = np.zeros((b, m))
        self.req_norm = np.zeros((b, m))
        self.inv_req_s = np.zeros((b, m))
        self.req_total = np.zeros(b)
        self.spu = np.ones((b, 1))  # seconds per requirement unit, per world
        self.rngs: list[np.random.Generator | None] = [None] * b
        self.priorities = np.zeros((b, n))
        self.priority_norm = np.zeros((b, n))
        self.num_cycles = np.zeros(b, np.int64)
        self.team_return = np.zeros(b)
        self.mismatch_now = np.zeros(b)
        self.started = np.zeros(b, bool)
        self._all_active = np.ones(b, bool)
        # Called with no argument after every world step (a trace recorder's hook: a decision held
        # for several world steps is recorded step by step).
        self.on_world_step: Callable[[], None] | None = None
        self._all_active.setflags(write=False)
        self.final_reports: list[MissionReport | None] = [None] * b
        self._pair_seen = np.zeros((b, n), np.int64)
        self._wall_seen = np.zeros((b, n), np.int64)
        for w in range(b):
            self._set_mission(w, s.mission)

    def set_max_cycles(self, value: int) -> EnvSettings:
        """Change the episode length (decisions); returns the new settings."""
        self.settings = replace(self.settings, max_cycles=check_count("max_cycles", value, 1, MAX_CYCLES))
        return self.settings

    # ------------------------------------------------------------------ episodes

    def _set_mission(self, w: int, mission: Mission) -> None:
        self.missions[w] = mission
        req = mission.requirements
        self.requirements[w] = req
        self.req_norm[w] = req / req.max() if req.max() > 0 else 0.0
        self.inv_req_s[w] = 1.0 / np.maximum(mission.required_s, 1e-9)
        self.req_total[w] = float(req.sum())
        self.spu[w] = mission.seconds_per_unit
        self._unit_spu = bool((self.spu == 1.0).all())

    def reset(self, worlds, seeds) -> None:
        """Start new episodes in worlds ``worlds`` (indices), seeding world ``worlds[k]``'s episode
        generator with ``seeds[k]`` (None: continue it, or draw fresh entropy the first time)."""
        worlds = np.atleast_1d(np.asarray(worlds, dtype=np.int64))
        s = self.settings
        world_seeds = []
        for w, seed in zip(worlds.tolist(), seeds):
            seed = check_seed(seed)
            if seed is not None or self.rngs[w] is None:
                self.rngs[w] = np.random.default_rng(seed)
            rng = self.rngs[w]
            if s.resample_mission:  # a new requirement map for every episode, from the episode seed
                pool = s.mission_seeds
                seed_m = int(rng.integers(2**31 - 1)) if pool is None else pool[int(rng.integers(len(pool)))]
                self._set_mission(w, resolve_mission(s.mission_spec, seed=seed_m))
            world_seeds.append(int(rng.integers(2**63 - 1)))
            self.priorities[w] = rng.permutation(self.n) + 1
            self.final_reports[w] = None
        self.world.reset(worlds, world_seeds)
        self.metrics.reset(worlds)
        if self.controller is not None:
            self.controller.reset(worlds, self.world.pos[worlds])
        self.priority_norm[worlds] = self.priorities[worlds] / self.n
        self.num_cycles[worlds] = 0
        self.team_return[worlds] = 0.0
        self._pair_seen[worlds] = 0
        self._wall_seen[worlds] = 0
        self.mismatch_now[worlds] = self._mismatch(worlds)
        self.started[worlds] = True

    def _sensed_units(self, rows) -> np.ndarray:
        """``(b, M)`` sensing of the worlds ``rows`` in requirement units."""
        sensed = self.world.sensing_s[rows]
        if not self._unit_spu:  # requirement units of other than one second
            sensed = sensed / self.spu[rows]
        return sensed

    def _mismatch(self, rows) -> np.ndarray:
        return mismatch(self._sensed_units(rows), self.requirements[rows], self.req_total[rows])

    def _land(self, rows, which: np.ndarray) -> None:
        """Land the drones ``which`` (``(b, N)``) of the worlds ``rows``."""
        mask = np.zeros((self.b, self.n), bool)
        mask[rows] = which
        self.world.land(mask)

    def observe(self, rows=_EVERY) -> np.ndarray:
        """``(b, N, D)`` float32 observations of the worlds ``rows`` (every world by default)."""
        time = _at(self.num_cycles, rows) / max(self.settings.max_cycles, 1)
        return self.observer.observe(rows, time, _at(self.priority_norm, rows), _at(self.req_norm, rows),
                                     _at(self.inv_req_s, rows))

    # ------------------------------------------------------------------ actions

    # ------------------------------------------------------------------ stepping

    def step(self, actions: np.ndarray, active: np.ndarray | None = None, per_drone: bool = True):
        """One decision of the ``active`` worlds (``(B,)`` mask, default all) with checked actions
        (see :meth:`check_actions`): ``action_repeat`` world steps, or fewer when every drone of a
        world has landed.

        Returns ``(rewards (B, N), team rewards (B,), costs (B, N), terminated (B,), truncated
        (B,))``; inactive worlds get zeros and False. With ``per_drone=False`` and team rewards,
        ``rewards`` is None (an adapter that reads only the team reward skips copying it per drone).
        """
        s = self.settings
        if active is None or np.count_nonzero(active) == self.b:
            active, rows = self._all_active, _EVERY
        else:
            rows = np.flatnonzero(active)
        world = self.world
        ended_before = world.landed.copy() if self._mission_task else None
        if self.controller is None:
            cmd = velocity_commands(actions, s.preset.max_speed_mps)  # inactive rows are ignored
        else:
            if self._local_waypoints:  # a slot of the drone's observation -> the mission's cell
                actions = actions.copy()
                actions[rows] = self.observer.waypoints(actions[rows], rows)
            if self._mission_task:
                self._stay_home(actions, rows)
            self.controller.set(actions[rows], world.pos[rows], rows)
            cmd = np.zeros((self.b, self.n, 2))
            cmd[rows] = self._steer(rows)
        team, individual, costs = self._world_step(cmd, active, rows)
        for _ in range(s.action_repeat - 1):  # the same decision for the rest of its world steps
            still = active & ~world.all_landed
            if not np.count_nonzero(still):
                break
            more_rows = _EVERY if np.count_nonzero(still) == self.b else np.flatnonzero(still)
            if self.controller is not None:
                cmd[more_rows] = self._steer(more_rows)
            t, ind, c = self._world_step(cmd, still, more_rows)
            team[more_rows] += t[more_rows]
            costs[more_rows] += c[more_rows]
            if individual is not None:
                individual[more_rows] += ind[more_rows]
        if ended_before is not None:
            terms = self._mission_terms(ended_before, rows)
            if terms is not None:
                team[rows] += terms.sum(axis=1)
                if individual is not None:
                    individual[rows] += terms
        _add_at(self.num_cycles, rows, 1)
        _add_at(self.team_return, rows, _at(team, rows))
        terminated, truncated = episode_end(world.all_landed, self.num_cycles, s.max_cycles)
        if not isinstance(rows, slice):
            terminated &= active
            truncated &= active
        if individual is not None:
            rewards = individual
        else:
            rewards = np.repeat(team[:, None], self.n, axis=1) if per_drone else None
        return rewards, team, costs, terminated, truncated

    def _world_step(self, cmd: np.ndarray, active: np.ndarray, rows):
        """One world step: (team rewards (B,), individual rewards (B, N) or None, costs (B, N))."""
        world, s = self.world, self.settings
        sensed_before = world.sensing_s[rows].copy() if s.reward_mode == "individual" else None
        world.step(cmd, None if rows is _EVERY else active)  # None: every world, without a count
        self.metrics.update(rows)
        # Only hovering drones land (hovering implies flying).
        if world.any_hovering:
            lands = landing(_at(world.departed, rows), _at(world.hovering, rows), _at(world.at_spot, rows))
            if np.count_nonzero(lands):
                self._land(rows, lands)
        c = world.contacts
        risk = _at(self.metrics.step_risk_m, rows)
        if c.any_new:  # contacts started in this step
            new_pair = c.pair_by_drone[rows] - self._pair_seen[rows]
            new_wall = c.wall_by_drone[rows] - self._wall_seen[rows]
            self._pair_seen[rows] = c.pair_by_drone[rows]
            self._wall_seen[rows] = c.wall_by_drone[rows]
            contacts = new_pair.sum(axis=1) // 2 + new_wall.sum(axis=1)
            cost = risk + new_pair + new_wall
        else:
            new_pair = new_wall = 0
            contacts = 0
            cost = risk
        if world.sensed_any:
            before = self.mismatch_now[rows].copy()
            after = self._mismatch(rows)
            self.mismatch_now[rows] = after
            improvement = before - after
        else:  # nothing sensed: the mismatch is unchanged
            improvement = 0.0
        team_rows = team_reward(s.reward_weights, improvement, _at(world.step_energy_j, rows),
                                risk if self.metrics.any_risk else None, contacts)
        if isinstance(rows, slice):
            team, costs = team_rows, np.array(cost)
        else:
            team, costs = np.zeros(self.b), np.zeros((self.b, self.n))
            team[rows], costs[rows] = team_rows, cost
        individual = None
        if s.reward_mode == "individual":
            individual = np.zeros((self.b, self.n))
            gain = self._cell_gain(rows, sensed_before, world.sensing_s[rows])
            individual[rows] = individual_reward(s.reward_weights, gain, world.cell_of[rows],
                                                 world.step_energy_j[rows], risk, 0.5 * new_pair + new_wall)
        if self.on_world_step is not None:
            self.on_world_step()
        return team, individual, costs

    def _steer(self, rows) -> np.ndarray:
        """The waypoint controller's commands for the worlds ``rows`` (with the give-way rule of
        ``waypoint_control="safe"``)."""
        world = self.world
        cmd = self.controller.steer(world.pos[rows], rows)
        if self._give_way:
            cmd = give_way(cmd, world.pos[rows], self.priorities[rows], *self._close_pairs(rows),
                           s_max=self.settings.preset.max_speed_mps)
        return cmd

    def _close_pairs(self, rows) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(world, i, j)`` (world counted within ``rows``) of the flying pairs ``i < j`` closer
        than :data:`~mset_env.sim.controller.GIVE_WAY_M`."""
        nb = self.world.neighbours
        worlds = np.arange(self.b)[rows]
        local = nb.local_world(worlds, self.b)
        keep = (local >= 0) & (nb.d < GIVE_WAY_M)
        return local[keep], nb.i[keep], nb.j[keep]

    def _stay_home(self, actions: np.ndarray, rows) -> None:
        """Whole-mission task, waypoint mode: "return and land" given to a drone still on its pad
        (it never left it) lands it there at once: the drone stays home for this mission."""
        world = self.world
        home = actions[rows] == self.n_actions - 1
        if not np.count_nonzero(home):
            return
        stay = home & ~world.departed[rows] & world.at_spot[rows] & ~world.landed[rows]
        if np.count_nonzero(stay):
            self._land(rows, stay)

    def _mission_terms(self, ended_before: np.ndarray, rows) -> np.ndarray | None:
        """``(b, N)`` the whole-mission task's end-of-flight rewards of the decision (see
        :func:`~mset_env.sim.task.flight_end_reward`), or None when no drone's flight ended."""
        world = self.world
        ended = world.landed[rows] & ~ended_before[rows]
        if not np.count_nonzero(ended):
            return None
        home = ended & world.landed_at_base[rows]
        unmet = unmet_fraction(self._sensed_units(rows), self.requirements[rows], self.req_total[rows])
        return flight_end_reward(self.settings.reward_weights, home, ended & ~home, unmet)

    def _cell_gain(self, rows, before_s: np.ndarray, after_s: np.ndarray) -> np.ndarray:
        """``(b, M)`` mismatch improvement of each cell from sensing ``before_s`` to ``after_s``."""
        spu = self.spu[rows]
        req = self.requirements[rows]
        total = np.where(self.req_total[rows] > 0, self.req_total[rows], 1.0)[:, None]
        return (np.abs(before_s / spu - req) - np.abs(after_s / spu - req)) / total

    # ------------------------------------------------------------------ reading

    def report(self, b: int = 0) -> MissionReport:
        """World ``b``'s mission report so far (its final one once its episode has ended)."""
        if not self.started[b]:
            raise RuntimeError("call reset() first")
        final = self.final_reports[b]
        return final if final is not None else self.metrics.report(b, self.missions[b], self.agents)

    def finish(self, worlds) -> None:
        """Freeze the reports of worlds whose episodes just ended."""
        for w in np.atleast_1d(worlds).tolist():
            self.final_reports[w] = self.metrics.report(w, self.missions[w], self.agents)

    def state(self, b: int | None = 0) -> np.ndarray:
        """The global state of world ``b``, ``(1 + 9 N + 2 M,)`` float32, or of every world
        (``b=None``), ``(B, 1 + 9 N + 2 M)``: the time, per drone its position, velocity, battery,
        landed flag, priority and active command, then the requirements and the sensing so far."""
        w, s = self.world, self.settings
        rows = slice(None) if b is None else slice(b, b + 1)
        per = np.concatenate([
            (w.pos[rows] - w.arena_centre) / w.arena_half,
            np.clip(w.vel[rows] / s.preset.max_speed_mps, -1, 1),
            w.battery_fraction[rows][..., None],
            w.landed[rows][..., None].astype(np.float64),
            self.priority_norm[rows][..., None],
            self._commands(rows),
        ], axis=-1)
        sensed = np.minimum(w.sensing_s[rows] * self.inv_req_s[rows], s.sensed_cap)
        t = np.minimum(self.num_cycles[rows] / max(s.max_cycles, 1), 1.0)
        out = np.concatenate([t[:, None], np.clip(per, -1, 1).reshape(len(t), -1), self.req_norm[rows], sensed],
                             axis=1).astype(np.float32)
        return out if b is None else out[0]

    def _commands(self, rows) -> np.ndarray:
        """``(b, N, 2)`` each drone's active command: the commanded velocity / top speed (velocity
        mode: the world's last command, which is the decision's velocity held for its world steps),
        or the point the controller flies it to, scaled like positions (waypoint mode; a drone whose
        flight has ended flies nowhere: its own position, whatever it is commanded)."""
        if self.controller is None:
            return self.world.last_command[rows] / self.settings.preset.max_speed_mps
        w = self.world
        target = np.where(w.landed[rows][..., None], w.pos[rows], self.controller.targets(rows))
        return (target - w.arena_centre) / w.arena_half

    def state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return state_bounds(self.settings)

    def mission_start(self, b: int = 0) -> dict[str, Any]:
        """What an offline planner may know before flight: the mission, the preset, the world
        settings, each drone's start position and base, and this episode's priorities."""
        if not self.started[b]:
            raise RuntimeError("call reset() first")
        s, w = self.settings, self.world
        return {"mission": self.missions[b], "preset": s.preset, "config": s.world,
                "agents": list(self.agents), "start_positions": w.pads.copy(),
                "home_base": w.home_base.copy(), "priorities": self.priorities[b].copy(),
                "dt_s": s.world.dt_s, "max_cycles": s.max_cycles, "action_mode": s.action_mode,
                "action_repeat": s.action_repeat, "layout": self.observer.layout()}
