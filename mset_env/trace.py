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

from .rollout import run_episode

__all__ = ["TRACE_FORMAT", "Trace", "TraceError", "TraceRecorder", "record_episode", "load_trace"]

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
        path = Path(path)
        path.write_text(json.dumps(self.to_json()))
        return path


class TraceRecorder:
    """Records an episode step by step: pass :meth:`on_step` to
    :func:`~mset_env.rollout.run_episode`, then call :meth:`finish`."""

    def __init__(self, env) -> None:
        self.raw = env.unwrapped
        if self.raw.action_repeat != 1:
            raise ValueError("record traces with action_repeat=1 (one row per world step)")
        self.rows: list[list] = []
        self.actions: list[dict] = []

    def on_step(self, env, actions: dict | None) -> None:
        """Record the state after the reset (``actions`` None) or after a step with ``actions``."""
        if actions is None:
            self.rows, self.actions = [], []
        else:
            self.rows[-1][3] = np.asarray(self.raw.world.last_command, dtype=np.float64).copy()
            self.actions.append({a: np.asarray(v).tolist() for a, v in actions.items()})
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


def load_trace(path: str | os.PathLike) -> Trace:
    """Read a trace file, checking its shape; :class:`TraceError` names what is wrong."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise TraceError(f"{path}: cannot read the trace ({exc.strerror or exc})") from None
    except json.JSONDecodeError as exc:
        raise TraceError(f"{path}: not JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(data, dict) or data.get("format") != TRACE_FORMAT:
        raise TraceError(f"{path}: not an {TRACE_FORMAT} trace (write one with `mset run --record`)")
    for key in ("arena", "dt_s", "altitude_m", "max_speed_mps", "agents", "steps"):
        if key not in data:
            raise TraceError(f"{path}: missing {key!r}")
    steps, n = data["steps"], len(data["agents"])
    if len(steps) < 2:
        raise TraceError(f"{path}: {len(steps)} step(s); a trace needs at least 2")
    arrays = {}
    first = np.asarray(steps[0].get("sensing_s", []), dtype=np.float64) if isinstance(steps[0], dict) else None
    sensing_shape = (n,) + (first.shape[1:] if first is not None and first.ndim == 2 else ())
    for key, shape in (("position", (n, 2)), ("velocity", (n, 2)), ("command", (n, 2)), ("landed", (n,)),
                       ("sensing_s", sensing_shape), ("battery", (n,))):
        for i, step in enumerate(steps):
            try:
                value = np.asarray(step[key], dtype=np.float64)
                ok = value.shape == shape and np.isfinite(value).all()
            except (KeyError, TypeError, ValueError):
                ok = False
            if not ok:
                raise TraceError(f"{path}: step {i}: {key!r} must be finite with shape {shape} (one entry per drone)")
        arrays[key] = np.array([step[key] for step in steps], dtype=np.float64)
    times = np.array([s.get("t", np.nan) for s in steps], dtype=np.float64)
    if not np.isfinite(times).all() or (np.diff(times) <= 0).any():
        bad = int(np.argmax(~np.isfinite(times))) if not np.isfinite(times).all() else int(np.argmax(np.diff(times) <= 0)) + 1
        raise TraceError(f"{path}: step {bad}: times must be finite and increasing")
    return Trace(mission=str(data.get("mission", "")), arena=tuple(float(a) for a in data["arena"]),
                 dt_s=float(data["dt_s"]), altitude_m=float(data["altitude_m"]),
                 max_speed_mps=float(data["max_speed_mps"]), agents=list(data["agents"]), times=times,
                 positions=arrays["position"], velocities=arrays["velocity"], commands=arrays["command"],
                 landed=arrays["landed"] > 0.5, sensing_s=arrays["sensing_s"], battery=arrays["battery"],
                 policy=str(data.get("policy", "")), seed=data.get("seed"), mission_seed=data.get("mission_seed"),
                 report=data.get("report", {}), actions=[s["action"] for s in steps if "action" in s])
