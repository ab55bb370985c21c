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
- a drone reacts to a neighbour only while they are closing in, or when closer than
  ``keep_m`` (a hovering drone does not push its neighbours out of their cells);
- the lower-priority drone of a pair also sidesteps (the repulsion turned by 90 degrees, always to
  the same side), so head-on pairs slide past instead of stopping face to face;
- deadlocks (no progress towards the goal for ``deadlock_s`` while away from it) are resolved by
  letting the stuck drone wait in place while higher-priority neighbours are near, then
  sidestepping;
- :func:`field_grid` samples the field on a grid around a drone for rendering.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mset_env.geometry import distance_to_edges, polygon_edges

from .execution import approach_speed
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
        closing = np.einsum("bkc,bkc->bk", nb_vel_rel, unit) < 0  # the gap is shrinking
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


class PotentialFieldMixin:
    """Flies the plans with the potential field, from each drone's own observation."""

    field: PotentialField
    cell_margin_m = 0.1
    horizon_s = 3.0
    final_approach_m = 0.3
    _directions = np.stack([np.cos(np.arange(16) * np.pi / 8), np.sin(np.arange(16) * np.pi / 8)], axis=1)

    def prepare(self) -> None:
        self.field = getattr(self, "field", None) or PotentialField(d_min_m=self.config.risk_radius_m)
        n = len(self.agents)
        self._best = np.full(n, np.inf)
        self._stuck = np.zeros(n)
        self._last_goal = np.full((n, 2), np.nan)
        self._edges = polygon_edges(self.mission.obstacles)
        bounds = self.mission.cell_bounds()
        half = (bounds[:, 2:] - bounds[:, :2]) / 2
        margin = np.minimum(self.cell_margin_m, half * 0.9)
        centre = (bounds[:, :2] + bounds[:, 2:]) / 2
        self._inner = np.hstack([centre - half + margin, centre + half - margin])

    def velocity(self, idx, state, goals):
        pos = state["position"]
        goals = self._region_goals(idx, pos, goals)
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
        vel = self._yield(pos, state, vel)
        # On the final approach to its own pad a drone just lands: pads of drones sharing a base
        # are 2.5 radii apart, collision-free but closer than any keep-out distance.
        final = np.array([self.followers[i].index >= len(self.followers[i].waypoints) - 1 for i in idx])
        final &= dist < self.final_approach_m
        if final.any():
            straight = PlannedPolicy.velocity(self, idx, state, goals)
            vel = np.where(final[:, None], straight, vel)
        self._track_deadlock(idx, pos, goals)
        stuck = (self._stuck[idx] >= f.deadlock_s) & ~final
        if stuck.any():
            # A drone stuck away from its goal sidesteps off its line to break the stand-off.
            perp = np.stack([-va[:, 1], va[:, 0]], axis=1) * cruise
            vel = np.where(stuck[:, None], 0.5 * vel + perp, vel)
        return self._keep_off_walls(pos, vel)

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
        """Prioritised yielding on top of the field: a drone whose intended motion would bring it
        within ``keep_m`` of a moving higher-priority neighbour within ``horizon_s`` waits (a
        hovering drone accrues no risk distance); one that stands in such a neighbour's way steps
        out of its path."""
        f = self.field
        rel = state["neighbor_position"]  # neighbour minus me
        their_v = state["neighbor_velocity"] + state["velocity"][:, None, :]  # absolute velocity
        higher = state["neighbor_present"] & (state["neighbor_priority"] > state["priority"][:, None])
        moving = np.linalg.norm(their_v, axis=2) > 0.02
        active = higher & moving
        if not active.any():
            return vel
        out = vel.copy()
        cruise = self.preset.cruise_speed_mps
        for b, k in zip(*np.nonzero(active)):
            p, vj = rel[b, k], their_v[b, k]
            # Am I in its way (if I stood still)?
            t_way = np.clip(-(p @ vj) / max(vj @ vj, 1e-12), 0.0, self.horizon_s)
            miss = p + vj * t_way  # where it passes, relative to me
            if np.linalg.norm(miss) < f.keep_m and t_way > 0:
                out[b] = self._escape(pos[b], p, vj) * cruise
                continue
            # Would my intended motion bring us too close?
            dv = vj - vel[b]
            t_hit = np.clip(-(p @ dv) / max(dv @ dv, 1e-12), 0.0, self.horizon_s)
            if np.linalg.norm(p + dv * t_hit) < f.keep_m and t_hit > 0:
                out[b] = 0.0
        return out

    def _region_goals(self, idx, pos, goals):
        """Sensing counts anywhere in a cell: while a drone's waypoint is a cell to hover in, its
        goal is the nearest point of the cell's interior (shrunk by ``cell_margin_m``), so two
        drones can sense one cell apart instead of fighting over its centre."""
        out = goals.copy()
        for row, i in enumerate(idx):
            f = self.followers[i]
            if f.hovering_target:
                x0, y0, x1, y1 = self._inner[f.current.cell]
                out[row] = (min(max(pos[row, 0], x0), x1), min(max(pos[row, 1], y0), y1))
        return out

    def _track_deadlock(self, idx, pos, goals):
        dist = np.linalg.norm(goals - pos, axis=1)
        changed = np.any(goals != self._last_goal[idx], axis=1)
        self._best[idx] = np.where(changed, dist, self._best[idx])
        self._stuck[idx] = np.where(changed, 0.0, self._stuck[idx])
        self._last_goal[idx] = goals
        improved = dist < self._best[idx] - 0.01
        at_goal = dist < 0.02
        self._best[idx] = np.where(improved, dist, self._best[idx])
        self._stuck[idx] = np.where(improved | at_goal, 0.0, self._stuck[idx] + self.dt)


class EposPfPolicy(PotentialFieldMixin, PlannedPolicy):
    """EPOS-PF: I-EPOS plan selection flown with potential fields."""

    name = "epos-pf"


class GreedyPfPolicy(PotentialFieldMixin, PlannedPolicy):
    """Greedy-PF: each drone's minimum-energy plan (a single cell), flown with potential fields."""

    name = "greedy-pf"
    selection = "greedy"

