"""EPOS-CA: offline scheduling of the selected plans before flight (the paper's baseline).

The selected plans are flown in a kinematic preview (straight legs with the follower's approach
speed profile, hovers counted as in flight), giving time-stamped positions per drone. Pairs that
come within ``d_min_m + margin_m`` are conflicts, classified at their first instant as
``destination_occupied`` (one of the two is hovering), ``parallel`` (head-on) or ``cross``.
Each conflict is removed in turn:

- cross: the lower-priority drone waits where its current leg starts, ``wait_step_s`` at a time,
  until the way is clear;
- destination-occupied: the arriving drone waits at the start of its leg;
- parallel: the lower-priority drone detours, through a point ``detour_factor * d_min_m`` to the
  side of its path at the conflict, and resumes.

A wait at a cell keeps the drone hovering there, so it keeps sensing it (over-sensing, as in the
paper). The loop repeats until no conflict is left or ``max_iterations``; what is left is kept in
:attr:`Schedule.leftover`. The schedule is then flown straight, as EPOS flies its plans.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mset_env.metrics import classify_encounter

from .execution import PlanFollower, Waypoint, approach_speed
from .planned import PlannedPolicy

__all__ = ["Conflict", "Schedule", "schedule", "EposCaPolicy", "preview"]


@dataclass(frozen=True)
class Conflict:
    time_s: float
    a: int
    b: int
    kind: str


@dataclass
class Schedule:
    """Waypoints after scheduling, what was changed, and conflicts that could not be removed."""

    waypoints: list[list[Waypoint]]
    waits: int = 0
    detours: int = 0
    iterations: int = 0
    leftover: list[Conflict] = field(default_factory=list)


def preview(waypoints: list[Waypoint], start, cell_bounds, *, speed, accel, dt, hover_speed,
            max_steps: int = 20000):
    """Kinematic flight of one drone's waypoints: positions ``(T, 2)``, velocities ``(T, 2)``, the
    waypoint index being flown at each step, and whether it hovers at each step."""
    f = PlanFollower(list(waypoints), cell_bounds, dt, hover_speed)
    pos = np.asarray(start, dtype=np.float64).copy()
    vel = np.zeros(2)
    out_p, out_v, out_i = [pos.copy()], [vel.copy()], [0]
    for _ in range(max_steps):
        f.update(pos, float(np.linalg.norm(vel)))
        goal = f.goal
        delta = goal - pos
        dist = float(np.linalg.norm(delta))
        if f.index >= len(waypoints) - 1 and dist < 1e-3:
            break  # landed at the pad
        v = approach_speed(np.array([dist]), speed, accel, dt)[0]
        target = delta / dist * v if dist > 1e-9 else np.zeros(2)
        change = target - vel
        limit = accel * dt
        n = float(np.linalg.norm(change))
        vel = vel + (change * (limit / n) if n > limit else change)
        pos = pos + vel * dt
        out_p.append(pos.copy())
        out_v.append(vel.copy())
        out_i.append(f.index)
    return np.asarray(out_p), np.asarray(out_v), np.asarray(out_i)


def schedule(waypoints: list[list[Waypoint]], starts, priorities, cell_bounds, arena, *, speed,
             accel, dt, hover_speed, d_min_m=0.25, margin_m=0.05, wait_step_s=1.0,
             detour_factor=1.5, max_iterations=60) -> Schedule:
    """Remove conflicts between the drones' previewed flights (see the module docstring)."""
    plan = [list(w) for w in waypoints]
    result = Schedule(plan)
    limit = d_min_m + margin_m
    xmin, ymin, xmax, ymax = arena
    def fly(i):
        return preview(plan[i], starts[i], cell_bounds, speed=speed, accel=accel, dt=dt, hover_speed=hover_speed)

    flights = [fly(i) for i in range(len(plan))]
    for it in range(max_iterations):
        result.iterations = it
        conflict = _first_conflict(flights, limit, dt, hover_speed)
        if conflict is None:
            result.leftover = []
            return result
        t, a, b, kind, span = conflict
        step = int(round(t / dt))
        if kind == "parallel":
            mover = a if priorities[a] < priorities[b] else b
            pos = flights[mover][0][min(step, len(flights[mover][0]) - 1)]
            vel = flights[mover][1][min(step, len(flights[mover][1]) - 1)]
            heading = vel / max(np.linalg.norm(vel), 1e-9)
            side = np.array([-heading[1], heading[0]])
            detour = pos + side * detour_factor * d_min_m
            if not (xmin + 0.15 < detour[0] < xmax - 0.15 and ymin + 0.15 < detour[1] < ymax - 0.15):
                detour = pos - side * detour_factor * d_min_m
            k = int(flights[mover][2][min(step, len(flights[mover][2]) - 1)])
            plan[mover].insert(k, Waypoint((float(detour[0]), float(detour[1])), 0.0, None))
            flights[mover] = fly(mover)
            result.detours += 1
            continue
        if kind == "destination_occupied":
            hovering_a = np.linalg.norm(flights[a][1][min(step, len(flights[a][1]) - 1)]) <= hover_speed
            order = (b, a) if hovering_a else (a, b)
        else:
            order = (a, b) if priorities[a] < priorities[b] else (b, a)
        # Wait out the whole conflict in one go; if the waiting spot itself lies in the other's
        # way (the pair still meets as early), the other drone waits instead.
        wait = span + wait_step_s
        for waiter in order:
            saved = list(plan[waiter])
            k = int(flights[waiter][2][min(step, len(flights[waiter][2]) - 1)])
            _insert_wait(plan[waiter], k, starts[waiter], wait)
            trial = fly(waiter)
            trial_flights = list(flights)
            trial_flights[waiter] = trial
            again = _pair_first(trial_flights, a, b, limit, dt, hover_speed)
            if again is None or again[0] > t + 1e-9:
                flights[waiter] = trial
                result.waits += 1
                break
            plan[waiter] = saved
        else:
            k = int(flights[order[0]][2][min(step, len(flights[order[0]][2]) - 1)])
            _insert_wait(plan[order[0]], k, starts[order[0]], wait)
            flights[order[0]] = fly(order[0])
            result.waits += 1
    result.leftover = _all_conflicts(flights, limit, dt, hover_speed)
    result.iterations = max_iterations
    return result


def _insert_wait(wps: list[Waypoint], k: int, start, wait_s: float) -> None:
    """Wait ``wait_s`` at the start of leg ``k`` (the previous waypoint, or the start): a wait at a
    cell extends the hover there."""
    if k == 0:
        wps.insert(0, Waypoint(tuple(map(float, start)), wait_s, None))
        return
    prev = wps[k - 1]
    wps[k - 1] = Waypoint(prev.xy, prev.hover_s + wait_s, prev.cell)


def _padded(flights):
    length = max(len(f[0]) for f in flights)
    pos = np.stack([np.vstack([f[0], np.repeat(f[0][-1:], length - len(f[0]), axis=0)]) for f in flights])
    vel = np.stack([np.vstack([f[1], np.zeros((length - len(f[1]), 2))]) for f in flights])
    flying = np.stack([np.arange(length) < len(f[0]) - 1 for f in flights])
    return pos, vel, flying


def _runs(close):
    """Start and end indices of the runs of True."""
    edges = np.diff(np.concatenate([[0], close.astype(np.int8), [0]]))
    return np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)


def _pair_conflicts(flights, limit, dt, hover_speed, first_only: bool, pairs=None):
    """Conflicts ``(time, a, b, kind, span_s)`` between previewed flights, sorted by time."""
    found = []
    pos, vel, flying = _padded(flights)
    n = len(flights)
    for a, b in pairs or [(a, b) for a in range(n) for b in range(a + 1, n)]:
        d = np.linalg.norm(pos[a] - pos[b], axis=1)
        close = (d < limit) & flying[a] & flying[b]
        starts, ends = _runs(close)
        for s, e in list(zip(starts, ends))[:1] if first_only else zip(starts, ends):
            found.append((s * dt, a, b, _kind(pos[a, s], pos[b, s], vel[a, s], vel[b, s], hover_speed),
                          (e - s) * dt))
    found.sort()
    return found


def _pair_first(flights, a, b, limit, dt, hover_speed):
    found = _pair_conflicts(flights, limit, dt, hover_speed, first_only=True, pairs=[(min(a, b), max(a, b))])
    return found[0] if found else None


def _first_conflict(flights, limit, dt, hover_speed):
    found = _pair_conflicts(flights, limit, dt, hover_speed, first_only=True)
    return found[0] if found else None


def _all_conflicts(flights, limit, dt, hover_speed) -> list[Conflict]:
    return [Conflict(*c[:4]) for c in _pair_conflicts(flights, limit, dt, hover_speed, first_only=False)]


def _kind(pa, pb, va, vb, hover_speed) -> str:
    """The conflict's type by the metrics' encounter classifier (hovering = slower than
    ``hover_speed``; two hovering drones are never head-on)."""
    ha, hb = np.linalg.norm(va) <= hover_speed, np.linalg.norm(vb) <= hover_speed
    return str(classify_encounter(pa, pb, va, vb, ha, hb, parallel_needs_motion=True)[0])


class EposCaPolicy(PlannedPolicy):
    """EPOS-CA: I-EPOS plan selection, then offline scheduling of waits and detours."""

    name = "epos-ca"

    def prepare(self) -> None:
        self.schedule = schedule(self.waypoints, self.start["start_positions"], self.start["priorities"],
                                 self.mission.cell_bounds(), self.mission.arena,
                                 speed=self.preset.cruise_speed_mps, accel=self.preset.accel_limit_mps2,
                                 dt=self.dt, hover_speed=self.config.hover_speed_mps,
                                 d_min_m=self.config.risk_radius_m)
        self.waypoints = self.schedule.waypoints
        self.followers = self._followers(self.waypoints)
