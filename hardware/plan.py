"""Flight plans: what each Crazyflie is told to do, and where it is expected to be.

Two kinds, both from a :class:`~mset_env.policies.trace.Trace`:

- ``waypoints`` (:func:`plan_waypoints`): each drone's recorded path compressed into high-level
  ``go_to`` legs with durations: a leg grows while the straight, constant-speed line between its
  ends stays within ``tolerance_m`` of every recorded position in between (hovers become one leg).
- ``setpoints`` (:func:`plan_setpoints`): the recorded velocity commands streamed as world-frame
  velocity setpoints at the trace's control period.

The flight loop (:func:`~mset_env.hardware.flight.fly`) sends commands once a tick
(:data:`FLIGHT_PERIOD_S`), so every command of a plan starts on a tick: a trace whose control
period is not a whole number of ticks is resampled to the tick first (its recorded positions for
``go_to`` legs, the path its commands produce for setpoints), and no leg is shorter than a tick.

Every drone arms and takes off at t = 0 (to the preset's sensing altitude over its pad, taking
``takeoff_s``); trace time ``tau`` is flight time ``takeoff_s + tau``; a drone lands (``land_s``)
when the trace has it land, or at the end. A trace with a drone landed from its first step (one
that never flew) is refused, naming the drone. :meth:`FlightPlan.sample` gives the expected positions
of every drone at any times, as the dry-run backend flies them (in ``setpoints`` mode: the
setpoints integrated, not the recorded positions); the validator checks those. Each drone's plan
keeps the recorded path it replays (``reference``), so the validator can also measure how far the
flight strays from it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..sim.checks import is_json_number
from ..policies.trace import MAX_DT_S, MIN_DT_S, Trace

__all__ = ["FLIGHT_PERIOD_S", "Leg", "DronePlan", "FlightPlan", "Trajectory", "plan_waypoints", "plan_setpoints",
           "smoothstep", "on_ticks"]

FLIGHT_PERIOD_S = 0.05  # the flight loop's tick: it sends each drone at most one command per tick
MAX_TOLERANCE_M = 1.0  # a waypoint tolerance beyond this is no longer a replay of the trace
TAKEOFF_LAND_S = (0.5, 30.0)  # the range of take-off and landing durations
MAX_LEG_S = 60.0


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
            out[:, i] = self.trajectory(i).at(times)
        return out

    def sample_drone(self, i: int, times) -> np.ndarray:
        """Expected positions ``(len(times), 3)`` of drone ``i``."""
        return self.trajectory(i).at(times)

    def trajectory(self, i: int) -> Trajectory:
        """Drone ``i``'s expected path: knots where each motion ends; the motion into a knot is
        straight at constant speed, or follows the minimum-jerk profile (take-off, landing, and
        the legs of a non-linear plan)."""
        d = self.drones[i]
        x0, y0 = d.start
        times = [np.array([0.0, self.takeoff_s])]
        points = [np.array([[x0, y0, 0.0], [x0, y0, self.altitude_m]])]
        smooth = [np.array([True, True])]
        if self.mode == "waypoints":
            times.append(self.takeoff_s + np.cumsum([leg.duration_s for leg in d.legs]))
            points.append(np.array([(leg.x, leg.y, leg.z) for leg in d.legs]).reshape(-1, 3))
            smooth.append(np.full(len(d.legs), not self.linear))
        else:
            sp = d.setpoints if d.setpoints is not None else np.zeros((0, 2))
            times.append(self.takeoff_s + self.dt_s * np.arange(1, len(sp) + 1))
            xy = np.array([x0, y0]) + np.cumsum(sp * self.dt_s, axis=0)
            points.append(np.column_stack([xy, np.full(len(sp), self.altitude_m)]))
            smooth.append(np.zeros(len(sp), bool))
        end_s, last = np.concatenate(times)[-1], np.concatenate(points)[-1]  # over its pad if it has no command
        if d.land_at_s > end_s:  # hover until the land command
            times.append(np.array([d.land_at_s]))
            points.append(last[None])
            smooth.append(np.array([False]))
        times.append(np.array([d.land_at_s + self.land_s]))
        points.append(np.array([[last[0], last[1], 0.0]]))
        smooth.append(np.array([True]))
        return Trajectory(np.concatenate(times), np.concatenate(points).astype(np.float64), np.concatenate(smooth))


@dataclass(frozen=True)
class Trajectory:
    """A piecewise path through knots: ``times`` (K,), ``points`` (K, 3), ``smooth`` (K,) (whether
    the motion into each knot follows the minimum-jerk profile)."""

    times: np.ndarray
    points: np.ndarray
    smooth: np.ndarray

    def at(self, times) -> np.ndarray:
        """Positions ``(len(times), 3)``: at a knot before the first, at the last one after it."""
        times = np.asarray(times, dtype=np.float64)
        k = self.times
        idx = np.clip(np.searchsorted(k, times, side="right"), 1, len(k) - 1)
        t0, t1 = k[idx - 1], k[idx]
        s = np.clip((times - t0) / np.maximum(t1 - t0, 1e-12), 0.0, 1.0)
        s = np.where(self.smooth[idx], smoothstep(s), s)
        p0 = self.points[idx - 1]
        return p0 + (self.points[idx] - p0) * s[:, None]


def _check_range(name: str, value, low: float, high: float, low_ok: bool = False, unit: str = "") -> None:
    """Refuse ``value`` unless it is a number in ``(low, high]`` (``[low, high]`` if ``low_ok``)."""
    if not (is_json_number(value) and (low < value <= high or (low_ok and value == low))):
        raise ValueError(f"{name} must be a number in {'[' if low_ok else '('}{low:g}, {high:g}]{unit}, "
                         f"got {value!r}")


def _check_times(takeoff_s, land_s) -> None:
    for name, value in (("takeoff_s", takeoff_s), ("land_s", land_s)):
        _check_range(name, value, *TAKEOFF_LAND_S, low_ok=True, unit=" s")


def on_ticks(duration_s: float, period_s: float) -> bool:
    """Whether ``duration_s`` is a whole number of ``period_s`` ticks (to a microsecond's rounding)."""
    n = duration_s / period_s
    return bool(np.isfinite(n) and abs(n - round(n)) <= 1e-6 * max(1.0, abs(n)))


def _resample(dt_s: float, period_s: float) -> bool:
    """Whether a trace's control period must be resampled to the tick (a period out of the trace
    format's range is left as it is, for the validator to refuse)."""
    return MIN_DT_S <= dt_s <= MAX_DT_S and not on_ticks(dt_s, period_s)


def _tick_times(end_s: float, period_s: float) -> np.ndarray:
    """Ticks ``0, period_s, ...`` up to the first at or after ``end_s``."""
    return period_s * np.arange(int(np.ceil(end_s / period_s - 1e-6)) + 1)


def _landing_index(trace: Trace, i: int) -> int:
    """The step at which drone ``i`` lands (the last step if it never does). A drone landed from
    the first step never flew, and a flight takes off every drone of its plan: it is refused."""
    landed = trace.landed[:, i]
    if landed[0]:
        raise ValueError(f"{trace.agents[i]} is landed from the trace's first step: it never takes off in the "
                         "trace, and a flight plan takes off every drone of its trace")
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
                   max_leg_s: float = 30.0, linear: bool = True, altitude_m: float | None = None,
                   period_s: float = FLIGHT_PERIOD_S) -> FlightPlan:
    """Compress each drone's recorded path into ``go_to`` legs (see the module docstring); a trace
    whose steps are not a whole number of ``period_s`` ticks apart is first resampled to the tick
    (the positions interpolated), so every leg lasts a whole number of ticks."""
    _check_range("tolerance_m", tolerance_m, 0.0, MAX_TOLERANCE_M)
    _check_range("max_leg_s", max_leg_s, 0.0, MAX_LEG_S)
    _check_times(takeoff_s, land_s)
    z = trace.altitude_m if altitude_m is None else float(altitude_m)
    resample = _resample(trace.dt_s, period_s)
    drones = []
    for i, agent in enumerate(trace.agents):
        end = _landing_index(trace, i)
        times = trace.times[: end + 1] - trace.times[0]
        xy = trace.positions[: end + 1, i]
        if resample:
            ticks = _tick_times(times[-1], period_s)
            xy = np.column_stack([np.interp(ticks, times, xy[:, k]) for k in (0, 1)])
            times = ticks
        keep = _compress(times, xy, tolerance_m, max_leg_s)
        legs = [Leg(float(xy[b, 0]), float(xy[b, 1]), z, float(times[b] - times[a]))
                for a, b in zip(keep[:-1], keep[1:])]
        drones.append(DronePlan(agent, (float(xy[0, 0]), float(xy[0, 1])), legs=legs,
                                land_at_s=takeoff_s + float(times[-1]),
                                reference=_reference(trace, i, end, takeoff_s)))
    return FlightPlan("waypoints", drones, z, takeoff_s, land_s, trace.arena, trace.max_speed_mps, trace.dt_s,
                      linear=linear)


def plan_setpoints(trace: Trace, takeoff_s: float = 2.0, land_s: float = 2.0,
                   altitude_m: float | None = None, period_s: float = FLIGHT_PERIOD_S) -> FlightPlan:
    """The recorded velocity commands as a setpoint stream, per drone until it lands. A control
    period that is not a whole number of ``period_s`` ticks is resampled to the tick: each tick's
    setpoint is the mean of the commands over that tick, so the stream flies through the path the
    commands produce at every tick (the loop could not send faster commands one by one)."""
    _check_times(takeoff_s, land_s)
    z = trace.altitude_m if altitude_m is None else float(altitude_m)
    resample = _resample(trace.dt_s, period_s)
    drones = []
    for i, agent in enumerate(trace.agents):
        end = _landing_index(trace, i)
        sp = trace.commands[:end, i].copy()
        stream_s = end * trace.dt_s
        if resample:
            knots = trace.dt_s * np.arange(end + 1)
            path = np.vstack([np.zeros((1, 2)), np.cumsum(sp * trace.dt_s, axis=0)])
            ticks = _tick_times(stream_s, period_s)
            at = np.column_stack([np.interp(ticks, knots, path[:, k]) for k in (0, 1)])
            sp = np.diff(at, axis=0) / period_s
            stream_s = len(sp) * period_s
        start = trace.positions[0, i]
        drones.append(DronePlan(agent, (float(start[0]), float(start[1])), setpoints=sp,
                                land_at_s=takeoff_s + stream_s,
                                reference=_reference(trace, i, end, takeoff_s)))
    return FlightPlan("setpoints", drones, z, takeoff_s, land_s, trace.arena, trace.max_speed_mps,
                      period_s if resample else trace.dt_s)
