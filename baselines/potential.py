"""Artificial potential fields for collision avoidance (EPOS-PF and Greedy-PF).

The paper's field, evaluated at the drone's position every control step:
``V = V_a + sum_j V_r,j``, with ``V_a`` the unit vector towards the current goal and each obstacle
``j`` (another drone, a wall, a static obstacle) repelling within ``R_j = D_min (1 + ln P_j)`` with
magnitude ``S_j^2 / D_ij`` along the line from ``j`` to the drone, ``S_j = delta |V_a| + ln P_j``,
``delta = 2.5``. Priorities ``P_j`` are the episode's random ranks 1..N (walls and obstacles have a
constant priority), so higher-priority drones repel further and harder and push lower-priority
ones out of their way.

What this implementation adds, so that drones keep their distance in a lab-sized arena:

- ``V_a`` shrinks near the goal (``min(1, d / slow_radius_m)``), so a drone settles on a cell;
- a drone reacts to a neighbour only while they are on course to come within ``course_m`` of
  each other in the next ``horizon_s`` (not merely closing in: a drone passing half a metre away does
  not chase a low-priority one off its way), or when closer than ``keep_m`` (a hovering drone
  does not push its neighbours out of their cells);
- the lower-priority drone of a pair also sidesteps (the repulsion turned by 90 degrees, always to
  the same side), so head-on pairs slide past instead of stopping face to face;
- deadlocks (no progress towards the goal for ``deadlock_s`` while away from it) are resolved by
  sidestepping for ``sidestep_s``, then heading for the goal afresh;
- prioritised give-way on top of the field (:meth:`PotentialFieldMixin._yield`): a drone about to
  come within ``keep_m`` of a moving higher-priority neighbour takes, of its intended motion
  slowed or turned (and other directions at cruise speed), the one that makes the most progress
  and keeps clear over the next ``horizon_s``; it waits only when none does, and steps out of the
  way when it stands in that neighbour's path;
- sensing only where the plan senses (:meth:`PotentialFieldMixin._no_idle_sensing`): the world
  senses a cell under any drone that hovers in it, so a drone that would hover inside a cell
  other than the one it is there to sense (waiting, yielding, pushed out of its own cell)
  circles slowly instead, above the hover speed, and turns instead of reversing through zero
  speed there. Waiting thus costs time and energy, not sensing mismatch;
- a cell is sensed where the drone's way through it enters its interior
  (:func:`via_point`), not at its centre: drones bound for one cell do not fight over its centre,
  and routes cut their corners, which leaves time for avoidance within the battery;
- that point keeps ``pad_clearance_m`` from the other drones' pads, where landed drones sit, and
  drones keep off those pads as off the walls (:meth:`PotentialFieldMixin._keep_off_pads`);
- a last guard (:meth:`PotentialFieldMixin._guard`): within ``guard_m`` of any neighbour a drone
  never closes in and drifts apart;
- plan points inside the band the drones keep off the walls move to the band's edge;
- a drone whose battery left would no longer take it home with margin gives up the rest of its
  plan and flies to its pad (:meth:`PotentialFieldMixin._home_when_low`);
- :func:`field_grid` samples the field on a grid around a drone for rendering.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mset_env.sim.geometry import distance_to_edges, polygon_edges

from .execution import Waypoint, approach_speed
from .planned import PlannedPolicy

__all__ = ["PotentialField", "EposPfPolicy", "GreedyPfPolicy", "field_grid"]


@dataclass(frozen=True)
class PotentialField:
    """Parameters of the field (SI units)."""

    d_min_m: float = 0.25
    delta: float = 2.5
    wall_priority: float = 2.0
    wall_range_m: float = 0.2
    slow_radius_m: float = 0.1
    keep_m: float = 0.32
    sidestep: float = 0.6
    deadlock_s: float = 4.0
    horizon_s: float = 2.0
    course_m: float = 0.32

    def radius(self, priority: np.ndarray) -> np.ndarray:
        return self.d_min_m * (1.0 + np.log(np.maximum(priority, 1.0)))

    def vectors(self, pos, goal, own_priority, nb_rel, nb_vel_rel, nb_priority, nb_present,
                arena, edges=None) -> tuple[np.ndarray, np.ndarray]:
        """Field vectors for B drones.

        Args:
            pos, goal: ``(B, 2)`` positions and goals.
            own_priority: ``(B,)`` ranks.
            nb_rel: ``(B, K, 2)`` neighbours' positions relative to the drone.
            nb_vel_rel: ``(B, K, 2)`` neighbours' velocities relative to the drone's.
            nb_priority, nb_present: ``(B, K)``.
            arena: ``(xmin, ymin, xmax, ymax)``.
            edges: optional ``(E, 4)`` obstacle edges.

        Returns:
            ``(V, attraction)``: the field ``(B, 2)`` and its attractive part.
        """
        to_goal = goal - pos
        dist = np.linalg.norm(to_goal, axis=1, keepdims=True)
        va = np.divide(to_goal, dist, out=np.zeros_like(to_goal), where=dist > 1e-9)
        va = va * np.minimum(1.0, dist / self.slow_radius_m)
        va_mag = np.linalg.norm(va, axis=1)

        away = -nb_rel  # from the neighbour to the drone
        d = np.linalg.norm(away, axis=2)
        d_safe = np.maximum(d, 1e-3)
        unit = away / d_safe[..., None]
        # On course to come within keep_m in the next horizon_s (the gap shrinking that far).
        t_near, miss = closest_approach(nb_rel, nb_vel_rel, self.horizon_s)
        closing = (t_near > 0) & (miss < self.course_m)
        ln_p = np.log(np.maximum(nb_priority, 1.0))
        strength = self.delta * va_mag[:, None] + ln_p
        inside = nb_present & (d <= self.radius(nb_priority)) & (closing | (d < self.keep_m))
        magnitude = np.where(inside, strength**2 / d_safe, 0.0)
        repulse = (unit * magnitude[..., None]).sum(axis=1)
        higher = nb_priority > own_priority[:, None]
        turn = np.stack([-unit[..., 1], unit[..., 0]], axis=-1)  # +90 degrees
        side = (turn * (magnitude * higher * self.sidestep)[..., None]).sum(axis=1)
        v = va + repulse + side + self._walls(pos, va_mag, arena, edges)
        return v, va

    def _walls(self, pos, va_mag, arena, edges) -> np.ndarray:
        xmin, ymin, xmax, ymax = arena
        ln_p = math.log(self.wall_priority)
        strength = (self.delta * va_mag + ln_p) ** 2
        out = np.zeros_like(pos)
        for axis, lo, hi in ((0, xmin, xmax), (1, ymin, ymax)):
            for gap, sign in ((pos[:, axis] - lo, 1.0), (hi - pos[:, axis], -1.0)):
                near = gap < self.wall_range_m
                out[:, axis] += np.where(near, sign * strength / np.maximum(gap, 1e-3) * 0.05, 0.0)
        if edges is not None:
            dist = distance_to_edges(pos, edges)
            near = dist < self.wall_range_m
            if near.any():
                eps = 1e-4
                grad = np.stack([(distance_to_edges(pos + [eps, 0], edges) - dist) / eps,
                                 (distance_to_edges(pos + [0, eps], edges) - dist) / eps], axis=1)
                out += np.where(near[:, None], grad * (strength / np.maximum(dist, 1e-3) * 0.05)[:, None], 0.0)
        return out


def field_grid(pf: PotentialField, centre, goal, own_priority, others, other_priorities, arena,
               half_width_m: float = 0.5, n: int = 11) -> tuple[np.ndarray, np.ndarray]:
    """The field around ``centre`` on an ``n x n`` grid (the paper's PFG), for rendering: points
    ``(n*n, 2)`` and unit vectors ``(n*n, 2)``. Static neighbours are assumed closing in."""
    xs = np.linspace(centre[0] - half_width_m, centre[0] + half_width_m, n)
    ys = np.linspace(centre[1] - half_width_m, centre[1] + half_width_m, n)
    pts = np.array([(x, y) for y in ys for x in xs])
    others = np.asarray(others, dtype=np.float64).reshape(-1, 2)
    b = len(pts)
    rel = others[None] - pts[:, None]
    vel_rel = -rel  # treat every neighbour as approaching
    prio = np.broadcast_to(np.asarray(other_priorities, dtype=np.float64), (b, len(others)))
    present = np.ones((b, len(others)), bool)
    v, _ = pf.vectors(pts, np.broadcast_to(goal, (b, 2)), np.full(b, float(own_priority)), rel, vel_rel,
                      prio, present, arena)
    norm = np.linalg.norm(v, axis=1, keepdims=True)
    return pts, np.divide(v, norm, out=np.zeros_like(v), where=norm > 0)


def via_point(rect, p, q) -> np.ndarray:
    """The point of the rectangle ``rect`` (xmin, ymin, xmax, ymax) on the shortest way from ``p``
    through it to ``q`` (to it alone when ``q`` is None): ``p`` itself inside it, else where the
    segment ``p``-``q`` enters it, else the best of its boundary points (sampled every tenth of a
    side) and the points nearest to ``p`` and ``q``."""
    x0, y0, x1, y1 = rect
    p = np.asarray(p, dtype=np.float64)
    if x0 <= p[0] <= x1 and y0 <= p[1] <= y1:
        return p.copy()
    nearest = np.array([min(max(p[0], x0), x1), min(max(p[1], y0), y1)])
    if q is None:
        return nearest
    d = q - p
    t0, t1 = 0.0, 1.0  # clip the segment to the rectangle (Liang-Barsky)
    for dp, lo, hi, v in ((d[0], x0, x1, p[0]), (d[1], y0, y1, p[1])):
        if abs(dp) < 1e-12:
            if not lo <= v <= hi:
                t0, t1 = 1.0, 0.0
                break
            continue
        a, b = (lo - v) / dp, (hi - v) / dp
        t0, t1 = max(t0, min(a, b)), min(t1, max(a, b))
    if t0 <= t1:
        return p + t0 * d
    s = np.linspace(0.0, 1.0, 11)
    xs, ys = x0 + (x1 - x0) * s, y0 + (y1 - y0) * s
    pts = np.concatenate([np.column_stack([xs, np.full(11, y0)]), np.column_stack([xs, np.full(11, y1)]),
                          np.column_stack([np.full(11, x0), ys]), np.column_stack([np.full(11, x1), ys]),
                          nearest[None], [[min(max(q[0], x0), x1), min(max(q[1], y0), y1)]]])
    cost = np.linalg.norm(pts - p, axis=1) + np.linalg.norm(pts - q, axis=1)
    return pts[int(np.argmin(cost))]


def closest_approach(rel, dv, horizon):
    """``(t, miss)`` for a neighbour at ``rel`` (its position minus the drone's, ``(..., 2)``)
    moving at ``dv`` relative to the drone: the time in ``[0, horizon]`` at which they are
    closest, and their distance then (``(...)`` each)."""
    t = np.clip(-np.einsum("...c,...c->...", rel, dv) / np.maximum(np.einsum("...c,...c->...", dv, dv), 1e-12),
                0.0, horizon)
    return t, np.linalg.norm(rel + dv * t[..., None], axis=-1)


def _too_close(p, vj, cand, horizon, keep):
    """``(C,)``: whether a neighbour at ``p`` (relative) moving at ``vj`` comes within ``keep`` of
    a drone flying each candidate velocity ``cand`` ``(C, 2)`` within ``horizon`` seconds, while
    closing in."""
    t, miss = closest_approach(p, vj[None] - cand, horizon)
    return (miss < keep) & (t > 0)


class PotentialFieldMixin:
    """Flies the plans with the potential field, from each drone's own observation."""

    field: PotentialField
    cell_margin_m = 0.06
    horizon_s = 2.0
    final_approach_m = 0.3
    idle_speed = 2.0  # a waiting drone's least speed inside cells, in hover speeds
    idle_radius_m = 0.02
    idle_margin_m = 0.03
    turn_rad = 0.4
    sidestep_s = 2.0
    guard_m = 0.18
    landing_guard_m = 0.115
    pad_clearance_m = 0.3  # a cell is sensed this far from the other drones' pads at least
    pass_m = 0.2  # a turned give-way motion keeps this from the other neighbours
    home_margin = 1.5  # the way home is budgeted at this many times the straight flight's time ...
    home_slack_s = 10.0  # ... plus this, at the cruise power
    _directions = np.stack([np.cos(np.arange(16) * np.pi / 8), np.sin(np.arange(16) * np.pi / 8)], axis=1)

    def prepare(self) -> None:
        self.field = getattr(self, "field", None) or PotentialField(d_min_m=self.config.risk_radius_m)
        n = len(self.agents)
        self._best = np.full(n, np.inf)
        self._stuck = np.zeros(n)
        self._edges = polygon_edges(self.mission.obstacles)
        self._phase = np.full(n, np.nan)
        self._next_cache = {}
        self._pads = np.asarray(self.start["start_positions"], dtype=np.float64)
        own = np.linalg.norm(self._pads[:, None] - self._pads[None], axis=2)
        self._avoid_pads = [self._pads[own[i] > self.pad_clearance_m] for i in range(n)]
        self._last_index = np.full(n, -1)
        self._cruise_w = float(self.preset.power.power_w(self.preset.cruise_speed_mps))
        self.went_home = np.zeros(n, bool)
        bounds = self._bounds = self.mission.cell_bounds()
        half = (bounds[:, 2:] - bounds[:, :2]) / 2
        margin = np.minimum(self.cell_margin_m, half * 0.9)
        centre = (bounds[:, :2] + bounds[:, 2:]) / 2
        self._inner = np.hstack([centre - half + margin, centre + half - margin])
        self._points_off_walls()

    def _points_off_walls(self) -> None:
        """Points of the plans (not cells, not the pad) inside the band along the walls that
        :meth:`_keep_off_walls` keeps drones out of move to the band's edge: a drone could never
        reach them (M-SET's own files have pass-through points 11 cm from a wall)."""
        xmin, ymin, xmax, ymax = self.mission.arena
        band = self.config.wall_risk_m + 0.05 + 0.01
        changed = False
        for k, plan in enumerate(self.waypoints):
            new = list(plan)
            for j, wp in enumerate(plan[:-1]):
                if wp.cell is not None:
                    continue
                x = min(max(wp.xy[0], xmin + band), xmax - band)
                y = min(max(wp.xy[1], ymin + band), ymax - band)
                if (x, y) != tuple(wp.xy):
                    new[j] = Waypoint((float(x), float(y)), wp.hover_s, None)
                    changed = True
            self.waypoints[k] = new
        if changed:
            self.followers = self._followers(self.waypoints)

    def velocity(self, idx, state, goals):
        pos = state["position"]
        goals = self._region_goals(idx, pos, self._home_when_low(idx, state, goals))
        f = self.field
        cruise = self.preset.cruise_speed_mps
        v, va = f.vectors(pos, goals, state["priority"], state["neighbor_position"],
                          state["neighbor_velocity"], state["neighbor_priority"],
                          state["neighbor_present"], self.mission.arena, self._edges)
        dist = np.linalg.norm(goals - pos, axis=1)
        norm = np.linalg.norm(v, axis=1)
        # Free flight slows down onto the goal; a drone being repelled moves at cruise speed.
        repelled = np.abs(norm - np.linalg.norm(va, axis=1)) > 1e-9
        speed = np.where(repelled, cruise, approach_speed(dist, cruise, self.preset.accel_limit_mps2, self.dt))
        vel = np.divide(v, norm[:, None], out=np.zeros_like(v), where=norm[:, None] > 1e-9) * speed[:, None]
        # On the final approach to its own pad a drone just lands: pads of drones sharing a base
        # are 2.5 radii apart, collision-free but closer than any keep-out distance.
        final = np.array([self.followers[i].index >= len(self.followers[i].waypoints) - 1 for i in idx])
        final &= dist < self.final_approach_m
        self._track_deadlock(idx, pos, goals)
        stuck = (self._stuck[idx] >= f.deadlock_s) & ~final
        if stuck.any():
            # A drone stuck away from its goal sidesteps off its line to break the stand-off
            # (giving way below still applies to the sidestep).
            perp = np.stack([-va[:, 1], va[:, 0]], axis=1) * cruise
            vel = np.where(stuck[:, None], 0.5 * vel + perp, vel)
        vel = self._yield(pos, state, vel)
        if final.any():
            straight = PlannedPolicy.velocity(self, idx, state, goals)
            vel = np.where(final[:, None], straight, vel)
        vel = self._keep_off_pads(idx, pos, self._keep_off_walls(pos, vel), final)
        vel = self._no_idle_sensing(idx, pos, state["velocity"], vel, goals, final)
        vel = self._guard(state, vel, final)
        # A command the drone can follow: at most the acceleration limit from its velocity, so the
        # commands, integrated, are the path flown (a setpoint replay on hardware flies it too).
        change = vel - state["velocity"]
        size = np.linalg.norm(change, axis=1, keepdims=True)
        limit = self.preset.accel_limit_mps2 * self.dt
        return state["velocity"] + np.where(size > limit, change * (limit / np.maximum(size, 1e-12)), change)

    def _home_when_low(self, idx, state, goals):
        """A drone whose usable battery left no longer covers the way home with margin (the
        straight flight to its pad at cruise speed, ``home_margin`` times as long, plus
        ``home_slack_s``, at the cruise power) gives up the rest of its plan and flies to its pad:
        on crowded maps giving way can hold a drone up for minutes, and an empty battery strands
        it away from its base. ``went_home`` marks the drones that did."""
        cruise = self.preset.cruise_speed_mps
        left_j = (state["battery"] - self.config.battery_reserve) * self.preset.battery_j
        need_j = (self.home_margin * np.linalg.norm(state["to_pad"], axis=1) / cruise + self.home_slack_s) * self._cruise_w
        low = np.flatnonzero(left_j <= need_j)
        if not low.size:
            return goals
        goals = goals.copy()
        for row in low:
            i = int(idx[row])
            f = self.followers[i]
            last = len(f.waypoints) - 1
            if f.index < last:
                f.index, f.hovered_s = last, 0.0
                self.went_home[i] = True
            goals[row] = f.goal
        return goals

    def _guard(self, state, vel, final):
        """The last word, whatever the priorities: within ``guard_m`` of a neighbour a drone does
        not close in on it and drifts away from it at the least sensing-free speed (contacts are
        at two radii, 0.1 m; at the acceleration limit a drone at cruise speed stops in 1 cm)."""
        rel, present = state["neighbor_position"], state["neighbor_present"]
        d = np.linalg.norm(rel, axis=2)
        # Landing beside a drone on the next pad (2.5 radii away) keeps only the contact margin.
        reach = np.where(final, self.landing_guard_m, self.guard_m)
        near = present & (d < reach[:, None])
        if not near.any():
            return vel
        out = vel.copy()
        floor = self.idle_speed * self.config.hover_speed_mps
        for b, k in zip(*np.nonzero(near)):
            u = rel[b, k] / max(d[b, k], 1e-9)  # towards the neighbour
            toward = float(out[b] @ u)
            if toward > -floor:
                out[b] = out[b] - (toward + floor) * u
        return out

    def _keep_off_pads(self, idx, pos, vel, final):
        """Within ``pad_clearance_m`` of another drone's pad (not one beside its own), drop the
        velocity towards it: a landed drone sits there, and a flying one keeps off it as off a
        wall. Landing at its own pad is not affected."""
        out = vel
        for row, i in enumerate(idx):
            if final[row]:
                continue
            gap = self._avoid_pads[i] - pos[row]
            d = np.linalg.norm(gap, axis=1)
            for k in np.flatnonzero(d < self.pad_clearance_m):
                u = gap[k] / max(d[k], 1e-9)
                toward = float(out[row] @ u)
                if toward > 0:
                    if out is vel:
                        out = vel.copy()
                    out[row] = out[row] - toward * u
        return out

    def _no_idle_sensing(self, idx, pos, current, vel, goals, final):
        """A drone that would hover inside a cell it is not there to sense (waiting for a
        higher-priority neighbour, pushed out of its own cell, boxed in) circles slowly instead, at
        ``idle_speed`` times the hover speed on a circle of ``idle_radius_m``: the testbed senses a
        cell only while a drone hovers in it, so waiting does not over-sense cells as a hover would.
        Hovering in its own cell while its plan senses it, outside the cells, at a timed point of
        the plan and landing stay hovers.

        There a drone also turns instead of reversing: a command against its motion would take its
        speed through zero (a hover); the velocity swings round at the same speed instead, at most
        ``turn_rad`` per step (a U-turn of about 2 cm at cruise speed)."""
        speed = np.linalg.norm(vel, axis=1)
        now = np.linalg.norm(current, axis=1)
        floor = self.idle_speed * self.config.hover_speed_mps
        cos_turn = math.cos(self.turn_rad)
        dot = np.einsum("bc,bc->b", vel, current)
        sharp = (now >= floor) & (dot < cos_turn * speed * now)
        slow = ((speed < floor) | sharp) & ~final
        if not slow.any():
            return vel
        out = vel.copy()
        omega = floor / self.idle_radius_m  # rad/s
        for row in np.flatnonzero(slow):
            i = int(idx[row])
            near = self._cells_near(pos[row])
            follower = self.followers[i]
            wp = follower.current
            if follower.hovering_target:
                near = near[near != wp.cell]
            elif wp.cell is None and wp.hover_s > 0 and np.hypot(*(goals[row] - pos[row])) < 2 * follower.reach_m:
                near = near[:0]  # a timed wait at a point of the plan (M-SET's files have them)
            if not near.size:
                self._phase[i] = np.nan
                continue
            if sharp[row]:  # swing the current velocity towards the command
                u = vel[row] if speed[row] >= floor else current[row]
                a0 = math.atan2(current[row, 1], current[row, 0])
                turn = math.atan2(u[1], u[0]) - a0
                turn = (turn + math.pi) % (2 * math.pi) - math.pi
                if speed[row] < floor:  # a wait: keep circling the way it turns
                    turn = self.turn_rad * 0.5
                a = a0 + math.copysign(min(abs(turn), self.turn_rad), turn)
                self._phase[i] = a
                out[row] = max(floor, min(speed[row], now[row])) * np.array([math.cos(a), math.sin(a)])
                continue
            if speed[row] > 1e-4:  # a slow motion is sped up to the floor
                self._phase[i] = math.atan2(vel[row, 1], vel[row, 0])
            elif np.isnan(self._phase[i]):
                self._phase[i] = 2 * math.pi * i / len(self.agents)
            else:  # a wait becomes a small circle
                self._phase[i] += omega * self.dt
            a = self._phase[i]
            out[row] = floor * np.array([math.cos(a), math.sin(a)])
        return out

    def _cells_near(self, xy) -> np.ndarray:
        """Cells whose interior, grown by ``idle_margin_m``, holds ``xy``."""
        b, m = self._bounds, self.idle_margin_m
        inside = ((b[:, 0] - m < xy[0]) & (xy[0] < b[:, 2] + m) & (b[:, 1] - m < xy[1]) & (xy[1] < b[:, 3] + m))
        return np.flatnonzero(inside)

    def _escape(self, pos, other, path):
        """The unit direction (of 16) that best clears a higher-priority drone's way: the one whose
        point 15 cm ahead lies furthest from that drone's coming path (the next ``horizon_s``),
        among those that keep clear of the walls' risk zone; zero if none does.

        ``other`` is the drone's position relative to me, ``path`` its velocity."""
        xmin, ymin, xmax, ymax = self.mission.arena
        clear = self.config.wall_risk_m + 0.02
        ahead = pos + self._directions * 0.15
        ok = ((ahead[:, 0] > xmin + clear) & (ahead[:, 0] < xmax - clear)
              & (ahead[:, 1] > ymin + clear) & (ahead[:, 1] < ymax - clear))
        if not ok.any():
            return np.zeros(2)
        a = pos + other  # its path: a + path * t, t in [0, horizon]
        seg = path * self.horizon_s
        t = np.clip(((ahead - a) @ seg) / max(seg @ seg, 1e-12), 0.0, 1.0)
        gap = np.linalg.norm(ahead - (a + t[:, None] * seg), axis=1)
        return self._directions[int(np.argmax(np.where(ok, gap, -np.inf)))]

    def _keep_off_walls(self, pos, vel):
        """Near a wall (inside its risk margin plus 5 cm), drop the velocity towards it: the drone
        slides along instead of flying into the wall's risk zone."""
        xmin, ymin, xmax, ymax = self.mission.arena
        margin = self.config.wall_risk_m + 0.05
        out = vel.copy()
        for axis, lo, hi in ((0, xmin, xmax), (1, ymin, ymax)):
            toward_lo = (pos[:, axis] - lo < margin) & (out[:, axis] < 0)
            toward_hi = (hi - pos[:, axis] < margin) & (out[:, axis] > 0)
            out[toward_lo | toward_hi, axis] = 0.0
        return out

    def _yield(self, pos, state, vel):
        """Prioritised yielding on top of the field: a drone that stands in a moving
        higher-priority neighbour's way (it would pass within ``keep_m`` in the next
        ``horizon_s``) steps out of its path; one whose intended motion would bring it that close
        to such a neighbour takes, of a few slower or turned versions of that motion, the one that
        makes the most progress while keeping ``keep_m`` from every such neighbour (and
        ``pass_m`` from the others), and waits only if none does (:meth:`_give_way`)."""
        f = self.field
        rel = state["neighbor_position"]  # neighbour minus me
        their_v = state["neighbor_velocity"] + state["velocity"][:, None, :]  # absolute velocity
        higher = state["neighbor_present"] & (state["neighbor_priority"] > state["priority"][:, None])
        moving = np.linalg.norm(their_v, axis=2) > 1.5 * self.idle_speed * self.config.hover_speed_mps  # not waiting
        active = higher & moving
        if not active.any():
            return vel
        out = vel.copy()
        cruise = self.preset.cruise_speed_mps
        for b in np.flatnonzero(active.any(axis=1)):
            in_way = conflict = False
            for k in np.flatnonzero(active[b]):
                p, vj = rel[b, k], their_v[b, k]
                # Am I in its way (if I stood still)?
                in_way |= bool(_too_close(p, vj, np.zeros((1, 2)), self.horizon_s, f.keep_m)[0])
                conflict |= bool(_too_close(p, vj, vel[b][None], self.horizon_s, f.keep_m)[0])
            if conflict or in_way:
                best = self._give_way(vel[b], rel[b], their_v[b], active[b], state["neighbor_present"][b], cruise,
                                      far=in_way)
                if best is None and in_way:  # nothing gets on: clear its way
                    k = np.flatnonzero(active[b])[0]
                    best = self._escape(pos[b], rel[b, k], their_v[b, k]) * cruise
                out[b] = np.zeros(2) if best is None else best
        return out

    def _give_way(self, v, rel, their_v, active, present, cruise, far=False):
        """Of the candidate velocities (``v`` slowed to 1, 0.6 or 0.3 of its speed and turned by up
        to 60 degrees; with ``far``, for a drone in the way, also cruise speed in other
        directions), the one with the most progress along ``v`` that keeps ``keep_m`` from the
        ``active`` neighbours over the horizon (flying on as they do, or stopping) and, when turned, ``pass_m`` from the other present
        ones; None if none does (a drone not in the way then waits rather than turning back)."""
        speed = float(np.linalg.norm(v))
        unit = v / speed if speed > 1e-6 else np.zeros(2)
        cand, turned = self._candidates(unit, speed, cruise, far)  # (C, 2)
        ok = np.ones(len(cand), bool)
        for k in np.flatnonzero(active):  # whether it flies on or stops where it is
            ok &= ~_too_close(rel[k], their_v[k], cand, self.horizon_s, self.field.keep_m)
            ok &= ~_too_close(rel[k], np.zeros(2), cand, self.horizon_s, self.field.keep_m)
        for k in np.flatnonzero(present & ~active):
            ok &= ~(turned & _too_close(rel[k], their_v[k], cand, self.horizon_s, self.pass_m))
        if not ok.any():
            return None
        progress = cand @ unit
        return cand[int(np.argmax(np.where(ok, progress, -np.inf)))]

    def _candidates(self, unit, speed, cruise, far):
        """Candidate velocities around the direction ``unit`` and whether each is turned."""
        if speed < 1e-6:
            if not far:
                return np.zeros((0, 2)), np.zeros(0, bool)
            return self._directions * cruise, np.ones(len(self._directions), bool)
        near = np.array([0.0, 0.35, -0.35, 0.7, -0.7, 1.05, -1.05])
        scales = np.array([1.0, 0.6, 0.3])
        wide = np.array([1.4, -1.4, 1.75, -1.75, 2.1, -2.1, 2.45, -2.45, 2.8, -2.8, math.pi] if far else [])
        a = np.concatenate([np.repeat(near, len(scales)), wide])
        mag = np.concatenate([np.tile(scales, len(near)) * speed, np.full(len(wide), cruise)])
        c, s_ = np.cos(a), np.sin(a)
        d = np.stack([unit[0] * c - unit[1] * s_, unit[0] * s_ + unit[1] * c], axis=1)
        return d * mag[:, None], a != 0

    def _region_goals(self, idx, pos, goals):
        """Sensing counts anywhere in a cell: while a drone's waypoint is a cell, its goal is a
        point of the cell's interior (shrunk by ``cell_margin_m``), the one on the shortest way
        from the drone through the cell to its next waypoint (:func:`via_point`); inside that
        interior, where it is. Drones so sense a cell where they enter it instead of fighting
        over its centre, and cut the corners of their routes (a turn round four cells sharing a
        corner is flown round the corner)."""
        out = goals.copy()
        for row, i in enumerate(idx):
            f = self.followers[i]
            if f.done or f.current.cell is None:
                continue
            out[row] = self._off_pads(int(i), via_point(self._inner[f.current.cell], pos[row], self._next_point(int(i))),
                                      self._inner[f.current.cell])
        return out

    def _off_pads(self, i: int, point, rect):
        """``point`` moved out to ``pad_clearance_m`` from the other drones' pads (a landed
        drone sits there, below the flying ones) and to three landing radii from its own, staying
        in ``rect``."""
        others = np.arange(len(self._pads)) != i
        # Its own pad too, by three landing radii: the env lands a drone only once it has left.
        clear = np.where(others, self.pad_clearance_m, 3 * self.config.landing_radius_m)
        for _ in range(3):
            gap = point - self._pads
            d = np.linalg.norm(gap, axis=1)
            k = int(np.argmin(d - clear))
            if d[k] >= clear[k] - 1e-9:
                break
            away = gap[k] / d[k] if d[k] > 1e-9 else np.array([1.0, 0.0])
            point = self._pads[k] + away * clear[k]
            point = np.array([min(max(point[0], rect[0]), rect[2]), min(max(point[1], rect[1]), rect[3])])
        return point

    def _next_point(self, i: int):
        """Where drone ``i`` heads after its current waypoint (a cell): the next waypoint's point,
        or for a cell the point of its interior nearest to this cell's; None after the last."""
        f = self.followers[i]
        key = (i, f.index)
        if key not in self._next_cache:
            nxt = None
            if f.index + 1 < len(f.waypoints):
                wp = f.waypoints[f.index + 1]
                if wp.cell is None:
                    nxt = np.asarray(wp.xy, dtype=np.float64)
                else:
                    here = self._inner[f.current.cell]
                    centre = np.array([(here[0] + here[2]) / 2, (here[1] + here[3]) / 2])
                    nxt = via_point(self._inner[wp.cell], centre, None)
            self._next_cache[key] = nxt
        return self._next_cache[key]

    def _track_deadlock(self, idx, pos, goals):
        dist = np.linalg.norm(goals - pos, axis=1)
        index = np.array([self.followers[i].index for i in idx])
        changed = index != self._last_index[idx]  # a new waypoint (its goal point may move)
        self._last_index[idx] = index
        self._best[idx] = np.where(changed, dist, self._best[idx])
        self._stuck[idx] = np.where(changed, 0.0, self._stuck[idx])
        improved = dist < self._best[idx] - 0.01
        at_goal = dist < 0.02
        self._best[idx] = np.where(improved, dist, self._best[idx])
        self._stuck[idx] = np.where(improved | at_goal, 0.0, self._stuck[idx] + self.dt)
        # A sidestep lasts ``sidestep_s``; then the drone heads for its goal afresh.
        over = self._stuck[idx] >= self.field.deadlock_s + self.sidestep_s
        self._stuck[idx] = np.where(over, 0.0, self._stuck[idx])
        self._best[idx] = np.where(over, dist, self._best[idx])


class EposPfPolicy(PotentialFieldMixin, PlannedPolicy):
    """EPOS-PF: I-EPOS plan selection flown with potential fields."""

    name = "epos-pf"


class GreedyPfPolicy(PotentialFieldMixin, PlannedPolicy):
    """Greedy-PF: each drone's minimum-energy plan (a single cell), flown with potential fields."""

    name = "greedy-pf"
    selection = "greedy"

