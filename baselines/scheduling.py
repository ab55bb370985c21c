"""EPOS-CA: offline scheduling of the selected plans before flight, as M-SET schedules them.

The selected plans are flown in a kinematic preview (:func:`preview`: straight legs with the
follower's approach speed profile): per control step, each drone's position, velocity, the waypoint
it flies to and whether it moves (faster than the hover speed) or hovers. A plan's *stops* are its
start, every waypoint with a hover time and its pad; a *segment* is the flight from one stop to the
next, through any pass-through points (detours) between them.

Conflicts, as M-SET finds them (within ``d_min_m``, centre to centre):

- two drones moving at the same time come within ``d_min_m``: ``parallel`` when they fly in
  opposite directions (:func:`mset_env.sim.metrics.classify_encounter` with the ``"opposing"`` rule),
  else ``cross``;
- ``destination_occupied``: a drone arrives at a stop within ``d_min_m`` of a drone hovering there
  (sensing or waiting).

A drone flying past a hovering one on its way elsewhere, and two hovering drones, are not
conflicts: M-SET compares the flights in the air at the same time, and arrivals.

The earliest conflict is removed first:

- cross: the lower-priority drone waits until its segment is clear of the other drone (in flight
  and where it arrives); the other drone waits if it cannot;
- destination-occupied: the arriving drone waits until the hovering one has left;
- parallel: the lower-priority drone, then the other, detours through a point
  ``detour_factor * d_min_m`` to either side of its path where the two would pass closest, after
  the shortest extra wait (in ``wait_step_s``, none first) with which a detour works (two drones
  swapping cells must meet half-way to pass); waits as for cross when no detour works.

A wait extends the hover at the stop that starts the segment (at a cell the drone keeps sensing it:
over-sensing, as in the paper) and is the shortest with ``wait_margin_s`` of clear time on either
side. It fits the battery (``1 - battery_margin`` of it; the plans keep slack for this, see
:func:`.plans.generate_plans`) and ends before another drone arrives where the drone waits, which
would only make it that drone's obstacle; if no wait fits there, the drone waits at the latest
earlier stop where one does, and the whole way from there must then be clear.

A wait or detour is kept only if, in the new preview, the conflict it targets is gone (the changed
drone no longer meets the other on that way) and the drone's energy fits the battery. A conflict
that nothing removes, or that comes back after :data:`RETRIES` removals (changes made for other
conflicts going round in a cycle), is left as it is (:attr:`Schedule.leftover`). The loop ends when
no conflict is left to try, or after ``max_iterations`` conflicts. The schedule is then flown
straight, as EPOS flies its plans.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mset_env.sim.energy import CRAZYFLIE_2_1, DronePreset
from mset_env.sim.metrics import classify_encounter

from .execution import PlanFollower, Waypoint, approach_speed
from .planned import PlannedPolicy

__all__ = ["Conflict", "Schedule", "Flight", "preview", "find_conflicts", "schedule", "EposCaPolicy", "RETRIES"]

RETRIES = 2  # removals of one conflict (the same drones, type and stops) before it is left as it is


@dataclass(frozen=True)
class Conflict:
    """Drones ``a`` and ``b`` within the conflict radius from ``time_s`` on; for
    ``destination_occupied``, ``a`` arrives where ``b`` hovers."""

    time_s: float
    a: int
    b: int
    kind: str


@dataclass
class Schedule:
    """Waypoints after scheduling, what was changed, and the conflicts that could not be removed."""

    waypoints: list[list[Waypoint]]
    waits: int = 0
    detours: int = 0
    wait_s: float = 0.0  # waiting added, summed over the drones
    iterations: int = 0  # conflicts handled
    limit_reached: bool = False  # conflicts were still to try after max_iterations
    leftover: list[Conflict] = field(default_factory=list)

    def summary(self) -> str:
        """One line, as ``mset run`` prints it."""
        limit = " (the iteration limit)" if self.limit_reached else ""
        return (f"{self.waits} waits adding {self.wait_s:.1f} s, {self.detours} detours, "
                f"{len(self.leftover)} conflict(s) left after {self.iterations} iterations{limit}")


@dataclass(frozen=True)
class Flight:
    """A previewed flight, one row per control step until the drone lands at its pad: positions and
    velocities ``(T, 2)``, the index of the waypoint flown to (or hovered at) ``(T,)`` and whether
    the drone moves ``(T,)``."""

    pos: np.ndarray
    vel: np.ndarray
    target: np.ndarray
    moving: np.ndarray


def preview(waypoints: list[Waypoint], start, cell_bounds, *, speed, accel, dt, hover_speed,
            max_steps: int = 20000) -> Flight:
    """Kinematic flight of one drone's waypoints from ``start``, as the follower flies them."""
    f = PlanFollower(list(waypoints), cell_bounds, dt, hover_speed)
    pos = np.asarray(start, dtype=np.float64).copy()
    vel = np.zeros(2)
    out_p, out_v, out_i = [pos.copy()], [vel.copy()], [0]
    for _ in range(max_steps):
        f.update(pos, float(np.linalg.norm(vel)))
        delta = f.goal - pos
        dist = float(np.linalg.norm(delta))
        if f.index >= len(waypoints) - 1 and dist < 1e-3:
            break  # landed at the pad
        v = approach_speed(np.array([dist]), speed, accel, dt)[0]
        command = delta / dist * v if dist > 1e-9 else np.zeros(2)
        change = command - vel
        limit = accel * dt
        n = float(np.linalg.norm(change))
        vel = vel + (change * (limit / n) if n > limit else change)
        pos = pos + vel * dt
        out_p.append(pos.copy())
        out_v.append(vel.copy())
        out_i.append(f.index)
    v = np.asarray(out_v)
    return Flight(np.asarray(out_p), v, np.asarray(out_i), np.linalg.norm(v, axis=1) > hover_speed)


class _Scheduler:
    """The plans being scheduled, their previews, and the changes to one drone's segment."""

    def __init__(self, waypoints, starts, priorities, cell_bounds, arena, *, preset, dt, hover_speed,
                 battery_j, battery_margin, d_min_m, wait_margin_s, wait_step_s, detour_factor, wall_clearance_m):
        self.plans = _with_start_stops(waypoints, starts)
        self.starts, self.priorities = starts, np.asarray(priorities)
        self.cell_bounds, self.arena = cell_bounds, arena
        self.preset, self.dt, self.hover_speed = preset, dt, hover_speed
        self.budget_j = np.broadcast_to(np.asarray(battery_j, float) * (1.0 - battery_margin), (len(waypoints),))
        self.hover_w = preset.power.hover_power_w()
        self.d_min, self.detour_m, self.wall_m = d_min_m, detour_factor * d_min_m, wall_clearance_m
        self.margin = int(round(wait_margin_s / dt))
        self.step = max(1, int(round(wait_step_s / dt)))
        self.flights = [self.fly(i, p) for i, p in enumerate(self.plans)]

    def fly(self, i: int, plan: list[Waypoint]) -> Flight:
        return preview(plan, self.starts[i], self.cell_bounds, speed=self.preset.cruise_speed_mps,
                       accel=self.preset.accel_limit_mps2, dt=self.dt, hover_speed=self.hover_speed)

    def energy_j(self, flight: Flight) -> float:
        return float(np.sum(self.preset.power.power_w(np.linalg.norm(flight.vel, axis=1)))) * self.dt

    def identity(self, step: int, a: int, b: int, kind: str) -> tuple:
        """A conflict by what it is, whenever it happens: its type, its drones and the stops each is
        flying to or hovering at (numbered in the plan, so waits and detours leave them)."""
        def stop_number(i: int) -> int:
            plan = self.plans[i]
            return int(np.searchsorted(_stops(plan), _segment_ends(plan)[self.flights[i].target[step]]))
        return kind, a, b, stop_number(a), stop_number(b)

    # ------------------------------------------------------------------ waits

    def meetings(self, plan: list[Waypoint], w: Flight, begin: int, stop: int, other: int, horizon: int,
                 in_flight: bool) -> np.ndarray:
        """``(horizon,)``: whether a drone flying ``plan`` (previewed as ``w``), waiting ``n`` steps
        more at its stop ``begin``, meets drone ``other`` between leaving ``begin`` and arriving at
        its stop ``stop``: arriving within ``d_min`` of it hovering, it arriving within ``d_min`` of
        the drone hovering, or (``in_flight``) both moving within ``d_min``."""
        o_plan, o = self.plans[other], self.flights[other]
        depart = _departure(plan, w, begin)
        arrive = _segment(plan, w, stop)[1]
        span = np.arange(depart, arrive + 1)
        end = min(arrive + horizon, len(o.pos))
        seen = np.arange(depart, end)
        shifts = [np.empty(0, int)]

        def close(mine: np.ndarray, theirs: np.ndarray) -> None:  # waits that bring the two together
            near = np.linalg.norm(w.pos[mine][:, None] - o.pos[theirs][None], axis=2) < self.d_min
            a, b = np.nonzero(near)
            shifts.append(theirs[b] - mine[a])

        close(span[_arriving(plan, w, self.d_min)[span]], seen[~o.moving[seen]])
        close(span[~w.moving[span]], seen[_arriving(o_plan, o, self.d_min)[seen]])
        if in_flight:
            close(span[w.moving[span]], seen[o.moving[seen]])
        shift = np.concatenate(shifts)
        bad = np.zeros(horizon, bool)
        bad[shift[(shift >= 0) & (shift < horizon)]] = True
        return bad

    def wait_limit(self, i: int, begin: int) -> int:
        """The longest wait (steps) of drone ``i`` at its stop ``begin``: what its battery allows,
        ending ``margin`` steps before another drone arrives there (waiting on would make it that
        drone's obstacle), and no longer than until the others have landed."""
        plan, flight = self.plans[i], self.flights[i]
        depart = _departure(plan, flight, begin)
        spot = flight.pos[max(depart - 1, 0)]
        others = [j for j in range(len(self.plans)) if j != i]
        limit = min((self.budget_j[i] - self.energy_j(flight)) / (self.hover_w * self.dt),
                    max(len(self.flights[j].pos) for j in others) - depart + self.margin)
        for j in others:
            o = self.flights[j]
            comes = np.flatnonzero(_arriving(self.plans[j], o, self.d_min))
            comes = comes[(comes >= depart) & (np.linalg.norm(o.pos[comes] - spot, axis=1) < self.d_min)]
            if comes.size:
                limit = min(limit, comes[0] - depart - self.margin)
        return max(int(limit), 0)

    def keep(self, i: int, plan: list[Waypoint], begin: int, stop: int, other: int, in_flight: bool) -> bool:
        """Keep ``plan`` for drone ``i`` if it then no longer meets drone ``other`` between its stops
        ``begin`` and ``stop`` and the flight fits the battery."""
        flight = self.fly(i, plan)
        if self.energy_j(flight) > self.budget_j[i] or self.meetings(plan, flight, begin, stop, other, 1, in_flight)[0]:
            return False
        self.plans[i], self.flights[i] = plan, flight
        return True

    def wait(self, i: int, step: int, other: int, in_flight: bool) -> float:
        """Drone ``i`` waits until the segment it flies (or ends) at ``step`` no longer meets
        ``other``: at the stop that starts the segment or, if no wait fits there, at the latest
        earlier stop where one does (then the whole way from there to the segment's end must be
        clear). The wait is the shortest with ``margin`` clear steps either side. Returns it in
        seconds, 0 if no wait does it."""
        plan = self.plans[i]
        stop = int(_segment_ends(plan)[self.flights[i].target[step]])
        stops = _stops(plan)
        for begin in stops[stops < stop][::-1].tolist():
            limit = self.wait_limit(i, begin)
            if limit <= 0:
                continue
            bad = self.meetings(plan, self.flights[i], begin, stop, other, limit + self.margin + 1, in_flight)
            crowded = np.convolve(bad, np.ones(2 * self.margin + 1, int))[self.margin:][:limit + 1]
            free = np.flatnonzero(crowded[1:] == 0) + 1
            if free.size and self.keep(i, _waiting(plan, begin, free[0] * self.dt), begin, stop, other, in_flight):
                return float(free[0] * self.dt)
        return 0.0

    def detour(self, i: int, step: int, other: int) -> float | None:
        """Drone ``i`` detours around ``other`` on the segment it flies at ``step``: through a point
        to either side of where the two would pass closest, after the shortest wait (a whole number of
        ``step`` steps, none first) with which one side clears ``other`` and stays inside the walls.
        Returns that wait in seconds, None if no detour does it."""
        plan, flight, o = self.plans[i], self.flights[i], self.flights[other]
        stop = int(_segment_ends(plan)[flight.target[step]])
        moving, _, _ = _segment(plan, flight, stop)
        stops = _stops(plan)
        begin = int(stops[stops < stop][-1])
        xmin, ymin, xmax, ymax = self.arena
        for n in range(0, self.wait_limit(i, begin) + 1, self.step):
            at = moving[moving + n < len(o.pos)]
            at = at[o.moving[at + n]]
            gap = np.linalg.norm(flight.pos[at] - o.pos[at + n], axis=1)
            if not at.size or gap.min() >= self.d_min:
                return None  # waiting alone clears the way: that is a wait, not a detour
            at = int(at[np.argmin(gap)])
            heading = flight.vel[at] / max(float(np.linalg.norm(flight.vel[at])), 1e-12)
            k = int(flight.target[at])
            waited = _waiting(plan, begin, n * self.dt) if n else plan
            for side in (1.0, -1.0):
                point = flight.pos[at] + side * self.detour_m * np.array([-heading[1], heading[0]])
                if not (xmin + self.wall_m < point[0] < xmax - self.wall_m
                        and ymin + self.wall_m < point[1] < ymax - self.wall_m):
                    continue
                changed = waited[:k] + [Waypoint((float(point[0]), float(point[1])), 0.0, None)] + waited[k:]
                if self.keep(i, changed, begin, stop + 1, other, in_flight=True):
                    return n * self.dt
        return None


def _with_start_stops(waypoints: list[list[Waypoint]], starts) -> list[list[Waypoint]]:
    """Every plan begins with a stop at its start, so that a drone can wait before its first leg."""
    return [[Waypoint(tuple(map(float, s)), 0.0, None)] + list(w) for w, s in zip(waypoints, starts)]


def _segment_ends(plan: list[Waypoint]) -> np.ndarray:
    """For each waypoint index, the stop that ends its segment (the start is its own)."""
    stops = _stops(plan)
    return stops[np.searchsorted(stops, np.arange(len(plan)))]


def _stops(plan: list[Waypoint]) -> np.ndarray:
    """Indices of the plan's stops: the start, the waypoints with a hover time, the pad."""
    last = len(plan) - 1
    return np.asarray([k for k, wp in enumerate(plan) if k in (0, last) or wp.hover_s > 0])


def _segment(plan: list[Waypoint], flight: Flight, stop: int) -> tuple[np.ndarray, int, int]:
    """The moving steps of the segment ending at ``stop``, the step it arrives there, and the
    first moving step (the arrival if it never moves)."""
    moving = np.flatnonzero((_segment_ends(plan)[flight.target] == stop) & flight.moving)
    stopped = np.flatnonzero((flight.target == stop) & ~flight.moving)
    arrive = int(stopped[0]) if stopped.size else len(flight.pos) - 1
    return moving, arrive, int(moving[0]) if moving.size else arrive


def _departure(plan: list[Waypoint], flight: Flight, begin: int) -> int:
    """The step a drone leaves its stop ``begin`` (its first step moving after it)."""
    return _segment(plan, flight, int(_segment_ends(plan)[begin + 1]))[2]


def _waiting(plan: list[Waypoint], begin: int, wait_s: float) -> list[Waypoint]:
    """``plan`` with ``wait_s`` more hover at its stop ``begin``."""
    wp = plan[begin]
    return plan[:begin] + [Waypoint(wp.xy, float(wp.hover_s + wait_s), wp.cell)] + plan[begin + 1:]


def _conflicts(plans: list[list[Waypoint]], flights: list[Flight], d_min: float) -> list[tuple[int, int, int, str]]:
    """Conflicts ``(step, a, b, kind)`` between the previewed ``flights`` of ``plans``, earliest
    first (for ``destination_occupied``, ``a`` arrives where ``b`` hovers)."""
    length = max(len(f.pos) for f in flights)
    n = len(flights)
    pos = np.stack([np.vstack([f.pos, np.repeat(f.pos[-1:], length - len(f.pos), axis=0)]) for f in flights])
    vel = np.stack([np.vstack([f.vel, np.zeros((length - len(f.vel), 2))]) for f in flights])
    airborne = np.arange(length)[None] < np.array([len(f.pos) for f in flights])[:, None]
    moving = np.stack([np.concatenate([f.moving, np.zeros(length - len(f.pos), bool)]) for f in flights])
    hovering = airborne & ~moving
    arriving = np.stack([np.concatenate([_arriving(p, f, d_min), np.zeros(length - len(f.pos), bool)])
                         for p, f in zip(plans, flights)])
    found = []
    for a in range(n):
        for b in range(a + 1, n):
            close = np.linalg.norm(pos[a] - pos[b], axis=1) < d_min
            starts = _run_starts(close & moving[a] & moving[b])
            if starts.size:
                flying = np.zeros(starts.size, bool)  # neither hovers: both move
                kinds = classify_encounter(pos[a, starts], pos[b, starts], vel[a, starts], vel[b, starts],
                                           flying, flying, rule="opposing")
                found += [(int(t), a, b, str(k)) for t, k in zip(starts, kinds)]
            for x, y in ((a, b), (b, a)):  # x arrives where y hovers
                starts = _run_starts(close & arriving[x] & hovering[y])
                found += [(int(t), x, y, "destination_occupied") for t in starts]
    return sorted(found)


def _arriving(plan: list[Waypoint], flight: Flight, d_min: float) -> np.ndarray:
    """``(T,)``: whether the drone is arriving at a stop: moving within ``d_min`` of the stop it
    flies to, or stopping there."""
    goal = np.asarray([wp.xy for wp in plan])[_segment_ends(plan)[flight.target]]
    stopping = ~flight.moving & np.concatenate([[False], flight.moving[:-1]])
    return (flight.moving | stopping) & (np.linalg.norm(flight.pos - goal, axis=1) < d_min)


def _run_starts(mask: np.ndarray) -> np.ndarray:
    """Indices where runs of True begin."""
    return np.flatnonzero(mask & ~np.concatenate([[False], mask[:-1]]))


def find_conflicts(waypoints: list[list[Waypoint]], starts, cell_bounds, *, preset: DronePreset = CRAZYFLIE_2_1,
                   dt=0.1, hover_speed=0.02, d_min_m=0.25) -> list[Conflict]:
    """The conflicts of the plans flown as they are (see the module docstring), earliest first."""
    plans = _with_start_stops(waypoints, starts)
    flights = [preview(p, s, cell_bounds, speed=preset.cruise_speed_mps, accel=preset.accel_limit_mps2, dt=dt,
                       hover_speed=hover_speed) for p, s in zip(plans, starts)]
    return [Conflict(t * dt, a, b, kind) for t, a, b, kind in _conflicts(plans, flights, d_min_m)]


def schedule(waypoints: list[list[Waypoint]], starts, priorities, cell_bounds, arena, *,
             preset: DronePreset = CRAZYFLIE_2_1, dt=0.1, hover_speed=0.02, battery_j=None, battery_margin=0.02,
             d_min_m=0.25, wait_margin_s=1.0, wait_step_s=1.0, detour_factor=1.5, wall_clearance_m=0.15,
             max_iterations=60) -> Schedule:
    """Remove conflicts between the drones' previewed flights (see the module docstring).

    Args:
        waypoints: per drone, its waypoints after the start (the last one its pad).
        starts: ``(N, 2)`` start positions.
        priorities: ``(N,)``; the lower waits or detours first.
        cell_bounds: ``(M, 4)`` cell rectangles; arena: ``(xmin, ymin, xmax, ymax)`` walls.
        preset: the drones' speed, acceleration and power model; dt: the control period.
        hover_speed: at or below it a drone hovers.
        battery_j: usable battery, one for all drones or ``(N,)`` (default the preset's whole battery).
        battery_margin: fraction of it kept free of waits and detours.
        d_min_m: conflict radius, centre to centre.
        wait_margin_s: spare time on either side of the window a wait ends in.
        wait_step_s: the step of the waits tried before a detour.
        detour_factor: a detour point's distance from the path, in ``d_min_m``.
        wall_clearance_m: least distance of a detour point from the walls.
        max_iterations: most conflicts handled.
    """
    s = _Scheduler(waypoints, starts, priorities, cell_bounds, arena, preset=preset, dt=dt, hover_speed=hover_speed,
                   battery_j=preset.battery_j if battery_j is None else battery_j, battery_margin=battery_margin,
                   d_min_m=d_min_m, wait_margin_s=wait_margin_s, wait_step_s=wait_step_s,
                   detour_factor=detour_factor, wall_clearance_m=wall_clearance_m)
    result = Schedule([])
    given_up: set[tuple] = set()
    handled: dict[tuple, int] = {}
    while todo := [c for c in _conflicts(s.plans, s.flights, d_min_m) if s.identity(*c) not in given_up]:
        step, a, b, kind = todo[0]
        key = s.identity(*todo[0])
        if handled.get(key, 0) == RETRIES:  # removed and back again: changes for others go round in a cycle
            given_up.add(key)
            continue
        if result.iterations == max_iterations:
            result.limit_reached = True
            break
        result.iterations += 1
        handled[key] = handled.get(key, 0) + 1
        low, high = (a, b) if s.priorities[a] < s.priorities[b] else (b, a)
        if kind == "parallel":
            waited = s.detour(low, step, high)
            if waited is None:
                waited = s.detour(high, step, low)
            if waited is not None:
                result.detours += 1
                result.waits += int(waited > 0)
                result.wait_s += waited
                continue
        # The arriving drone waits for the hovering one to leave; in flight, the lower priority first.
        waiters = [(a, b)] if kind == "destination_occupied" else [(low, high), (high, low)]
        for i, j in waiters:
            waited = s.wait(i, step, j, in_flight=kind != "destination_occupied")
            if waited:
                result.waits += 1
                result.wait_s += waited
                break
        else:
            given_up.add(key)
    # The start stops carry the waits before a first leg; those without one are dropped.
    result.waypoints = [p[1:] if p[0].hover_s == 0 else p for p in s.plans]
    result.leftover = [Conflict(t * dt, a, b, kind) for t, a, b, kind in _conflicts(s.plans, s.flights, d_min_m)]
    return result


class EposCaPolicy(PlannedPolicy):
    """EPOS-CA: I-EPOS plan selection, then offline scheduling of waits and detours."""

    name = "epos-ca"

    def prepare(self) -> None:
        self.schedule = schedule(self.waypoints, self.start["start_positions"], self.start["priorities"],
                                 self.mission.cell_bounds(), self.mission.arena, preset=self.preset, dt=self.dt,
                                 hover_speed=self.config.hover_speed_mps,
                                 battery_j=self.preset.battery_j * (1.0 - self.config.battery_reserve),
                                 d_min_m=self.config.risk_radius_m)
        self.waypoints = self.schedule.waypoints
        self.followers = self._followers(self.waypoints)
