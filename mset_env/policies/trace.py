"""Episode traces: what a simulated mission did, step by step, as a file a flight can replay.

A trace holds, per world step, the time, every drone's position and velocity, the action it was
given and the velocity that commanded (m/s, before actuation noise), whether it has landed, its
sensing so far and its battery fraction, plus the mission's arena, the preset's altitude and top speed, the policy and the seeds.
``mset run --record trace.json`` writes one; :func:`record_episode` does the same from Python.
The flight code (:mod:`mset_env.hardware`) reads traces and never touches the environment.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..sim.checks import is_integer, is_json_number
from ..files import atomic_output, load_json, shown
from ..missions import MAX_CELLS
from .rollout import run_episode

__all__ = ["TRACE_FORMAT", "MIN_DT_S", "MAX_DT_S", "MAX_TRACE_BYTES", "Trace", "TraceError", "TraceRecorder",
           "record_episode", "load_trace"]

TRACE_FORMAT = "mset-trace/1"


class TraceError(ValueError):
    """A trace file that cannot be used; the message names the file and the problem."""


@dataclass
class Trace:
    mission: str
    arena: tuple[float, float, float, float]
    dt_s: float
    altitude_m: float
    max_speed_mps: float
    agents: list[str]
    times: np.ndarray  # (T,)
    positions: np.ndarray  # (T, N, 2)
    velocities: np.ndarray  # (T, N, 2)
    commands: np.ndarray  # (T, N, 2): the velocity commanded in the step that starts at times[t]
    landed: np.ndarray  # (T, N) bool
    sensing_s: np.ndarray  # (T, N, M): seconds sensed per drone and cell
    battery: np.ndarray  # (T, N)
    policy: str = ""
    seed: int | None = None
    mission_seed: int | None = None
    report: dict = field(default_factory=dict)
    actions: list[dict] = field(default_factory=list)  # the raw actions of each step (T - 1 of them)

    @property
    def n_drones(self) -> int:
        return len(self.agents)

    def to_json(self) -> dict:
        steps = [{"t": round(float(t), 6), "position": p.round(6).tolist(), "velocity": v.round(6).tolist(),
                  "command": c.round(6).tolist(), "landed": l.tolist(), "sensing_s": s.round(6).tolist(),
                  "battery": b.round(6).tolist()}
                 for t, p, v, c, l, s, b in zip(self.times, self.positions, self.velocities, self.commands,
                                                self.landed, self.sensing_s, self.battery)]
        for row, action in zip(steps, self.actions):
            row["action"] = action
        return {"format": TRACE_FORMAT, "mission": self.mission, "mission_seed": self.mission_seed,
                "arena": list(self.arena), "dt_s": self.dt_s, "altitude_m": self.altitude_m,
                "max_speed_mps": self.max_speed_mps, "agents": self.agents, "policy": self.policy,
                "seed": self.seed, "steps": steps, "report": self.report}

    def save(self, path: str | os.PathLike) -> Path:
        """Write the trace as JSON to ``path``: whole, beside it, then renamed over it (a link or
        special file planted at the name is replaced, its target untouched)."""
        path = Path(path)
        text = json.dumps(self.to_json())
        with atomic_output(path) as tmp:
            tmp.write_text(text, encoding="utf-8")
        return path


class TraceRecorder:
    """Records an episode world step by world step: pass :meth:`on_step` to
    :func:`~mset_env.policies.rollout.run_episode`, then call :meth:`finish`. A decision held for several
    world steps (``action_repeat``) is recorded at every one of them, with its action repeated, so
    a trace has one row per world step whatever the decision period."""

    def __init__(self, env) -> None:
        self.raw = env.unwrapped
        self.rows: list[list] = []
        self.actions: list[dict] = []
        self._unmatched = 0  # world steps recorded since the last decision's actions
        self.raw.core.on_world_step = self._world_step

    def on_step(self, env, actions: dict | None) -> None:
        """Record the state after the reset (``actions`` None), or the ``actions`` of the decision
        just stepped (its world steps were recorded as they were made)."""
        if actions is None:
            self.rows, self.actions, self._unmatched = [], [], 0
            self._row()
            return
        action = {a: np.asarray(v).tolist() for a, v in actions.items()}
        self.actions.extend(action for _ in range(self._unmatched))
        self._unmatched = 0

    def _world_step(self) -> None:
        if not self.rows:  # stepped before the reset was recorded: not this recorder's episode
            return
        self.rows[-1][3] = np.asarray(self.raw.world.last_command, dtype=np.float64).copy()
        self._row()
        self._unmatched += 1

    def _row(self) -> None:
        w = self.raw.world
        self.rows.append([w.time_s, w.pos.copy(), w.vel.copy(), np.zeros((self.raw.n_drones, 2)), w.landed.copy(),
                          w.sensing_by_drone_s.copy(), w.battery_fraction.copy()])

    def finish(self, policy: str = "", seed: int | None = None, mission_seed: int | None = None) -> Trace:
        """The recorded trace, with the env's report."""
        raw = self.raw
        t, p, v, c, l, s, b = (np.array(x) for x in zip(*self.rows))
        return Trace(mission=raw.mission.name, arena=tuple(float(a) for a in raw.mission.arena),
                     dt_s=raw.config.dt_s, altitude_m=raw.preset.altitude_m, max_speed_mps=raw.preset.max_speed_mps,
                     agents=list(raw.possible_agents), times=t, positions=p, velocities=v, commands=c,
                     landed=l.astype(bool), sensing_s=s, battery=b, policy=policy, seed=seed,
                     mission_seed=mission_seed, report=raw.report().to_dict(), actions=self.actions)


def record_episode(env, policy, seed: int | None = None, mission_seed: int | None = None) -> Trace:
    """Fly one episode of ``env`` with ``policy`` and record it (see the module docstring)."""
    recorder = TraceRecorder(env)
    run_episode(env, policy, seed=seed, on_step=recorder.on_step)
    return recorder.finish(policy=str(getattr(policy, "name", policy)), seed=seed, mission_seed=mission_seed)


# The bounds of a trace's control period: the env records at 0.1 s; a longer period would stream
# setpoints too rarely to fly, a shorter one than 1 ms is no control loop a Crazyflie runs.
MIN_DT_S, MAX_DT_S = 1e-3, 1.0
# The largest trace file read: 64 drones flying 340 s (a full battery) at 0.1 s steps over a
# 16-cell mission take about 50 MB.
MAX_TRACE_BYTES = 64 * 2**20
_TIME_TOLERANCE_S = 1e-5  # times are written with 6 decimals
_ARENA_TOLERANCE_M = 1e-3  # a disc's centre stays inside the walls; allow for the rounding


def load_trace(path: str | os.PathLike) -> Trace:
    """Read a trace file, checking every value; :class:`TraceError` names the file, the step, the
    field, the drone and the value that is wrong.

    Checked: a regular file of at most :data:`MAX_TRACE_BYTES`; the format; ``arena`` four finite
    numbers with ``xmin < xmax``, ``ymin < ymax``; ``dt_s`` in ``[MIN_DT_S, MAX_DT_S]``;
    ``altitude_m`` and ``max_speed_mps`` positive; ``agents`` distinct names; at least two steps
    (of at most the missions' ``MAX_CELLS`` cells), each with ``t`` (finite, from 0 or later, one
    ``dt_s`` after the step before), ``position`` (N x 2, inside the arena), ``velocity`` (N x 2), ``command``
    (N x 2, no faster than ``max_speed_mps``), ``landed`` (N booleans; a landed drone stays
    landed), ``sensing_s`` (N x M seconds, the same M every step, not negative) and ``battery``
    (N fractions in [0, 1]); ``action`` on every step but the last (or on none), mapping each drone
    to two finite numbers (velocity mode) or to a waypoint in 0..M+1; ``seed`` and
    ``mission_seed`` integers or null. A trace that passes is well formed; whether it is safe to fly
    is for the lab's validator (:mod:`mset_env.hardware.validate`) to say.
    """
    path = Path(path)
    data = load_json(path, MAX_TRACE_BYTES, "the trace", TraceError)
    if not isinstance(data, dict) or data.get("format") != TRACE_FORMAT:
        raise TraceError(f"{path}: not an {TRACE_FORMAT} trace (write one with `mset run --record`)")
    for key in ("arena", "dt_s", "altitude_m", "max_speed_mps", "agents", "steps"):
        if key not in data:
            raise TraceError(f"{path}: missing {key!r}")
    arena = data["arena"]
    if not isinstance(arena, list) or len(arena) != 4:
        raise TraceError(f"{path}: 'arena' must be [xmin, ymin, xmax, ymax] in metres, got {shown(arena)}")
    xmin, ymin, xmax, ymax = (_number(path, f"'arena'[{k}]", v) for k, v in enumerate(arena))
    if not (xmin < xmax and ymin < ymax):
        raise TraceError(f"{path}: 'arena' {arena} is empty (needs xmin < xmax and ymin < ymax)")
    dt_s = _number(path, "'dt_s'", data["dt_s"], MIN_DT_S, MAX_DT_S)
    altitude_m = _number(path, "'altitude_m'", data["altitude_m"], 0.0, positive=True)
    max_speed = _number(path, "'max_speed_mps'", data["max_speed_mps"], 0.0, positive=True)
    agents = data["agents"]
    if (not isinstance(agents, list) or not agents or not all(isinstance(a, str) and a for a in agents)
            or len(set(agents)) != len(agents)):
        raise TraceError(f"{path}: 'agents' must be a list of distinct drone names, got {shown(agents)}")
    seeds = {k: data.get(k) for k in ("seed", "mission_seed")}
    for key, value in seeds.items():
        if value is not None and (isinstance(value, bool) or not isinstance(value, int)):
            raise TraceError(f"{path}: {key!r} must be an integer or null, got {shown(value)}")
    for key in ("mission", "policy"):
        if not isinstance(data.get(key, ""), str):
            raise TraceError(f"{path}: {key!r} must be a string, got {shown(data[key])}")
    if not isinstance(data.get("report", {}), dict):
        raise TraceError(f"{path}: 'report' must be an object, got {shown(data['report'])}")
    steps, n = data["steps"], len(agents)
    if not isinstance(steps, list) or len(steps) < 2:
        got = f"{len(steps)} step(s)" if isinstance(steps, list) else shown(steps)
        raise TraceError(f"{path}: 'steps' must be a list of at least 2 steps, got {got}")
    for i, step in enumerate(steps):
        if not isinstance(step, dict):
            raise TraceError(f"{path}: step {i}: must be an object, got {shown(step)}")
    first = steps[0].get("sensing_s")
    n_cells = len(first[0]) if isinstance(first, list) and first and isinstance(first[0], list) else 0
    if n_cells > MAX_CELLS:
        raise TraceError(f"{path}: step 0: 'sensing_s' has {n_cells} cells per drone, more than the {MAX_CELLS} "
                         "a mission may have")
    fields = {"position": ((n, 2), f"(x, y) in metres for each of the {n} drones"),
              "velocity": ((n, 2), f"(vx, vy) in m/s for each of the {n} drones"),
              "command": ((n, 2), f"(vx, vy) in m/s for each of the {n} drones"),
              "landed": ((n,), f"{n} booleans, one per drone"),
              "sensing_s": ((n, max(n_cells, 1)), f"{n} lists (one per drone) of seconds sensed per cell, "
                                                   "as many cells every step"),
              "battery": ((n,), f"{n} battery fractions, one per drone")}
    arrays = {key: np.stack([_step_array(path, i, key, step.get(key), shape, what, agents)
                             for i, step in enumerate(steps)])
              for key, (shape, what) in fields.items()}
    times = np.array([_number(path, f"step {i}: 't'", step.get("t"), 0.0) for i, step in enumerate(steps)])
    gaps = np.diff(times)
    off = np.abs(gaps - dt_s) > _TIME_TOLERANCE_S + 1e-6 * dt_s
    if off.any():
        k = int(np.argmax(off)) + 1
        raise TraceError(f"{path}: step {k}: 't' = {float(times[k])!r} s follows {float(times[k - 1])!r} s; "
                         f"steps must be 'dt_s' = {dt_s!r} s apart, in increasing order")
    pos = arrays["position"]
    tol = _ARENA_TOLERANCE_M
    _refuse(path, "position", agents, (pos[..., 0] < xmin - tol) | (pos[..., 0] > xmax + tol)
            | (pos[..., 1] < ymin - tol) | (pos[..., 1] > ymax + tol), pos,
            f"outside the trace's arena [{xmin:g}, {xmax:g}] x [{ymin:g}, {ymax:g}] m")
    cmd = arrays["command"]
    _refuse(path, "command", agents, np.hypot(cmd[..., 0], cmd[..., 1]) > max_speed + 1e-5, cmd,
            f"faster than the trace's top speed {max_speed:g} m/s")
    _refuse(path, "sensing_s", agents, (arrays["sensing_s"] < 0).any(axis=-1), arrays["sensing_s"], "negative")
    battery = arrays["battery"]
    _refuse(path, "battery", agents, (battery < 0) | (battery > 1), battery, "outside [0, 1]")
    landed = arrays["landed"]
    again = np.vstack([np.zeros((1, n), bool), landed[:-1] & ~landed[1:]])
    _refuse(path, "landed", agents, again, landed, "false after it had landed (a landed drone stays landed)")
    return Trace(mission=str(data.get("mission", "")), arena=(xmin, ymin, xmax, ymax), dt_s=dt_s,
                 altitude_m=altitude_m, max_speed_mps=max_speed, agents=list(agents), times=times,
                 positions=pos, velocities=arrays["velocity"], commands=cmd, landed=landed,
                 sensing_s=arrays["sensing_s"], battery=battery, policy=str(data.get("policy", "")),
                 seed=seeds["seed"], mission_seed=seeds["mission_seed"], report=data.get("report", {}),
                 actions=_actions(path, steps, agents, n_cells))


def _number(path: Path, where: str, value, low: float = -np.inf, high: float = np.inf,
            positive: bool = False) -> float:
    """``value`` as a float, refused unless it is a finite JSON number in ``[low, high]`` (above
    ``low`` if ``positive``)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TraceError(f"{path}: {where} must be a number, got {shown(value)}")
    if not _finite(value):
        raise TraceError(f"{path}: {where} is {shown(value)}, not a finite number")
    v = float(value)
    if v < low or v > high or (positive and v <= low):
        bound = ("positive" if positive else f">= {low:g}") if high == np.inf else f"in [{low:g}, {high:g}]"
        raise TraceError(f"{path}: {where} is {v!r}, must be {bound}")
    return v


def _finite(value) -> bool:
    try:
        return bool(np.isfinite(float(value)))
    except OverflowError:  # an integer too large for a float
        return False


def _step_array(path: Path, i: int, key: str, value, shape: tuple, what: str, agents: list[str]) -> np.ndarray:
    """One step's field as an array of ``shape``: numbers (finite) or, for ``landed``, booleans."""
    boolean = key == "landed"
    try:
        arr = np.asarray(value)
    except (ValueError, TypeError):  # ragged lists
        arr = np.empty(0, dtype=object)
    # NumPy reads [true, 0.5] as [1.0, 0.5]: a boolean among numbers must be looked for.
    if (arr.shape != shape or arr.dtype.kind not in ("b" if boolean else "iuf")
            or (not boolean and _has_bool(value, len(shape)))):
        raise TraceError(f"{path}: step {i}: {key!r} must be {what}, got {shown(value)}")
    if boolean:
        return arr
    arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        drone = int(np.argwhere(~np.isfinite(arr))[0][0])
        raise TraceError(f"{path}: step {i}: {key!r} of {agents[drone]} is {arr[drone].tolist()}, not finite")
    return arr


def _has_bool(value: list, depth: int) -> bool:
    """Whether the nested lists ``value`` (``depth`` levels, as checked) hold a JSON true or false."""
    flat = value if depth == 1 else (v for row in value for v in row)
    return any(type(v) is bool for v in flat)


def _refuse(path: Path, key: str, agents: list[str], bad: np.ndarray, values: np.ndarray, problem: str) -> None:
    """Raise naming the first (step, drone) where ``bad`` (T, N) is set."""
    if bad.any():
        step, drone = (int(v) for v in np.argwhere(bad)[0])
        value = values[step, drone]
        shown = value.round(6).tolist() if np.ndim(value) else value.item()
        raise TraceError(f"{path}: step {step}: {key!r} of {agents[drone]} is {shown}, {problem}")


def _actions(path: Path, steps: list[dict], agents: list[str], n_cells: int) -> list[dict]:
    """The raw actions: on every step but the last, each drone's two finite numbers (velocity mode)
    or waypoint in 0..M+1 (waypoint mode); or on no step."""
    has = ["action" in step for step in steps]
    if not any(has):
        return []
    if not all(has[:-1]) or has[-1]:
        k = has.index(False) if not all(has[:-1]) else len(steps) - 1
        raise TraceError(f"{path}: step {k}: {'no' if not has[k] else 'an'} 'action'; every step but the last "
                         f"carries one (the action taken from it), or none does")
    actions = [step["action"] for step in steps[:-1]]
    names = set(agents)
    waypoint = isinstance(actions[0], dict) and isinstance(actions[0].get(agents[0]), int)
    for k, action in enumerate(actions):
        if not isinstance(action, dict) or set(action) != names:
            raise TraceError(f"{path}: step {k}: 'action' must map each of {', '.join(agents)} to its action, "
                             f"got {shown(action)}")
        for agent in agents:
            value = action[agent]
            if waypoint:
                ok = is_integer(value) and 0 <= value <= n_cells + 1
                what = f"a waypoint in 0..{n_cells + 1} (hover, the {n_cells} cells, home)"
            else:
                ok = (isinstance(value, list) and len(value) == 2
                      and all(is_json_number(v) and _finite(v) for v in value))
                what = "two finite numbers (a velocity action)"
            if not ok:
                raise TraceError(f"{path}: step {k}: 'action' of {agent} is {shown(value)}, must be {what}")
    return actions
