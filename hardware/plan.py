"""Flight plans: what each Crazyflie is told to do, and where it is expected to be.

Two kinds, both from a :class:`~mset_env.trace.Trace`:

- ``waypoints`` (:func:`plan_waypoints`): each drone's recorded path compressed into high-level
  ``go_to`` legs with durations: a leg grows while the straight, constant-speed line between its
  ends stays within ``tolerance_m`` of every recorded position in between (hovers become one leg).
- ``setpoints`` (:func:`plan_setpoints`): the recorded velocity commands streamed as world-frame
  velocity setpoints at the trace's control period.

Every drone arms and takes off at t = 0 (to the preset's sensing altitude over its pad, taking
``takeoff_s``); trace time ``tau`` is flight time ``takeoff_s + tau``; a drone lands (``land_s``)
when the trace has it land, or at the end. :meth:`FlightPlan.sample` gives the expected positions
of every drone at any times, as the dry-run backend flies them (in ``setpoints`` mode: the
setpoints integrated, not the recorded positions); the validator checks those. Each drone's plan
keeps the recorded path it replays (``reference``), so the validator can also measure how far the
flight strays from it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..trace import Trace

__all__ = ["Leg", "DronePlan", "FlightPlan", "plan_waypoints", "plan_setpoints", "smoothstep"]


def smoothstep(s):
    """The minimum-jerk profile 10 s^3 - 15 s^4 + 6 s^5 of a non-linear ``go_to``."""
    s = np.clip(s, 0.0, 1.0)
    return s * s * s * (10 - 15 * s + 6 * s * s)


@dataclass(frozen=True)
class Leg:
    """Fly to (x, y, z) arriving ``duration_s`` after the leg starts."""

    x: float
    y: float
    z: float
    duration_s: float


@dataclass
class DronePlan:
    agent: str
    start: tuple[float, float]
    legs: list[Leg] = field(default_factory=list)
    setpoints: np.ndarray | None = None  # (S, 2) world-frame velocities, one per control period
    land_at_s: float = 0.0  # flight time of the land command
    reference: np.ndarray | None = None  # (K, 3): flight times (s) and the recorded (x, y) replayed


@dataclass
class FlightPlan:
    mode: str  # "waypoints" or "setpoints"
    drones: list[DronePlan]
    altitude_m: float
    takeoff_s: float
    land_s: float
    arena: tuple[float, float, float, float]
    max_speed_mps: float
    dt_s: float
    linear: bool = True

    @property
    def n_drones(self) -> int:
        return len(self.drones)

    @property
    def duration_s(self) -> float:
        return max(d.land_at_s for d in self.drones) + self.land_s

    def sample(self, times) -> np.ndarray:
        """Expected positions ``(len(times), N, 3)`` (the dry-run trajectories)."""
        times = np.asarray(times, dtype=np.float64)
        out = np.empty((times.size, self.n_drones, 3))
        for i in range(self.n_drones):
            out[:, i] = self.sample_drone(i, times)
        return out

    def sample_drone(self, i: int, times) -> np.ndarray:
        """Expected positions ``(len(times), 3)`` of drone ``i``."""
        times = np.asarray(times, dtype=np.float64)
        d = self.drones[i]
        x0, y0 = d.start
        # Knots: (time, x, y, z) where each motion ends; the motion into a knot is linear or smooth.
        knots = [(0.0, x0, y0, 0.0), (self.takeoff_s, x0, y0, self.altitude_m)]
        smooth = [True, True]  # take-off and landing always follow the smooth profile
        if self.mode == "waypoints":
            t = self.takeoff_s
            for leg in d.legs:
                t += leg.duration_s
                knots.append((t, leg.x, leg.y, leg.z))
                smooth.append(not self.linear)
        else:
            sp = d.setpoints if d.setpoints is not None else np.zeros((0, 2))
            xy = np.array([x0, y0]) + np.vstack([[0.0, 0.0], np.cumsum(sp * self.dt_s, axis=0)])
            for k in range(1, len(xy)):
                knots.append((self.takeoff_s + k * self.dt_s, xy[k, 0], xy[k, 1], self.altitude_m))
                smooth.append(False)
        last = knots[-1]
        if d.land_at_s > last[0]:
            knots.append((d.land_at_s, last[1], last[2], last[3]))
            smooth.append(False)
        knots.append((d.land_at_s + self.land_s, knots[-1][1], knots[-1][2], 0.0))
        smooth.append(True)
        k = np.array(knots)
        idx = np.clip(np.searchsorted(k[:, 0], times, side="right"), 1, len(k) - 1)
        t0, t1 = k[idx - 1, 0], k[idx, 0]
        s = np.clip((times - t0) / np.maximum(t1 - t0, 1e-12), 0.0, 1.0)
        s = np.where(np.array(smooth)[idx], smoothstep(s), s)
        return k[idx - 1, 1:] + (k[idx, 1:] - k[idx - 1, 1:]) * s[:, None]


def _check_positive(**values: float) -> None:
    for name, value in values.items():
        if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive number, got {value!r}")


def _landing_index(trace: Trace, i: int) -> int:
    landed = trace.landed[:, i]
    return int(np.argmax(landed)) if landed.any() else len(trace.times) - 1


def _reference(trace: Trace, i: int, end: int, takeoff_s: float) -> np.ndarray:
    """Drone ``i``'s recorded path up to step ``end`` as rows (flight time, x, y)."""
    return np.column_stack([takeoff_s + trace.times[: end + 1] - trace.times[0], trace.positions[: end + 1, i]])


def _compress(times: np.ndarray, xy: np.ndarray, tolerance_m: float, max_leg_s: float) -> list[int]:
    """Indices of the kept samples: greedy longest legs within the tolerance (found by doubling the
    leg, then bisecting between the last end that fits and the first that does not)."""

    def fits(a: int, b: int) -> bool:
        seg = slice(a, b + 1)
        s = (times[seg] - times[a]) / max(times[b] - times[a], 1e-12)
        line = xy[a] + (xy[b] - xy[a]) * s[:, None]
        return times[b] - times[a] <= max_leg_s and np.hypot(*(xy[seg] - line).T).max() <= tolerance_m

    keep = [0]
    a, n = 0, len(times)
    while a < n - 1:
        good, bad, step, b = a + 1, None, 1, a + 1
        while True:
            if not fits(a, b):
                bad = b
                break
            good = b
            if b == n - 1:
                break
            step *= 2
            b = min(a + step, n - 1)
        while bad is not None and bad - good > 1:
            mid = (good + bad) // 2
            good, bad = (mid, bad) if fits(a, mid) else (good, mid)
        keep.append(good)
        a = good
    return keep


def plan_waypoints(trace: Trace, tolerance_m: float = 0.02, takeoff_s: float = 2.0, land_s: float = 2.0,
                   max_leg_s: float = 30.0, linear: bool = True, altitude_m: float | None = None) -> FlightPlan:
    """Compress each drone's recorded path into ``go_to`` legs (see the module docstring)."""
    _check_positive(tolerance_m=tolerance_m, takeoff_s=takeoff_s, land_s=land_s, max_leg_s=max_leg_s)
    z = trace.altitude_m if altitude_m is None else float(altitude_m)
    drones = []
    for i, agent in enumerate(trace.agents):
        end = _landing_index(trace, i)
        times = trace.times[: end + 1] - trace.times[0]
        xy = trace.positions[: end + 1, i]
        keep = _compress(times, xy, tolerance_m, max_leg_s)
        legs = [Leg(float(xy[b, 0]), float(xy[b, 1]), z, float(times[b] - times[a]))
                for a, b in zip(keep[:-1], keep[1:])]
        drones.append(DronePlan(agent, (float(xy[0, 0]), float(xy[0, 1])), legs=legs,
                                land_at_s=takeoff_s + float(times[-1]),
                                reference=_reference(trace, i, end, takeoff_s)))
    return FlightPlan("waypoints", drones, z, takeoff_s, land_s, trace.arena, trace.max_speed_mps, trace.dt_s,
                      linear=linear)


def plan_setpoints(trace: Trace, takeoff_s: float = 2.0, land_s: float = 2.0,
                   altitude_m: float | None = None) -> FlightPlan:
    """The recorded velocity commands as a setpoint stream, per drone until it lands."""
    _check_positive(takeoff_s=takeoff_s, land_s=land_s)
    z = trace.altitude_m if altitude_m is None else float(altitude_m)
    drones = []
    for i, agent in enumerate(trace.agents):
        end = _landing_index(trace, i)
        sp = trace.commands[:end, i].copy()
        start = trace.positions[0, i]
        drones.append(DronePlan(agent, (float(start[0]), float(start[1])), setpoints=sp,
                                land_at_s=takeoff_s + end * trace.dt_s,
                                reference=_reference(trace, i, end, takeoff_s)))
    return FlightPlan("setpoints", drones, z, takeoff_s, land_s, trace.arena, trace.max_speed_mps, trace.dt_s)
