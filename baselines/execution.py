"""Flying a plan: waypoints with hover times, followed from the drone's own observation.

A plan becomes waypoints: the centre of each visited cell in route order with its hover time, then
the drone's start pad with no hover (arriving there and stopping lands it). The follower hovers at
a cell until it has hovered the planned time *inside that cell* (time spent pushed out of the cell
does not count, so a pushed drone comes back to finish), then moves on.

Waypoints given as points (an M-SET plan file holds only coordinates and waits) get their cells
back from the mission with :func:`with_cells`: a timed hover inside a cell becomes that cell's
waypoint, flown exactly as a planned one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mset_env.sim.controller import approach_speed  # the env's waypoint controller uses the same profile

__all__ = ["Waypoint", "PlanFollower", "waypoints_for_route", "with_cells", "cell_at", "approach_speed"]


@dataclass(frozen=True)
class Waypoint:
    """A point to reach; ``hover_s`` seconds to hover inside ``cell`` there (0 and None for the
    final pad)."""

    xy: tuple[float, float]
    hover_s: float = 0.0
    cell: int | None = None


def waypoints_for_route(mission, cells, hover_s, start) -> list[Waypoint]:
    """Cell centres in route order with their hover times, then back to ``start``."""
    out = [Waypoint(tuple(map(float, mission.cell_centres[c])), float(h), int(c)) for c, h in zip(cells, hover_s)]
    out.append(Waypoint(tuple(map(float, start))))
    return out


def cell_at(xy, cell_bounds: np.ndarray) -> int | None:
    """The cell whose interior holds the point ``xy`` (the sensing rule: strictly inside, so a
    point on an edge, like the testbed's bases, is in none), or None; ``cell_bounds`` is
    ``(M, 4)`` xmin, ymin, xmax, ymax."""
    x, y = xy
    inside = ((cell_bounds[:, 0] < x) & (x < cell_bounds[:, 2])
              & (cell_bounds[:, 1] < y) & (y < cell_bounds[:, 3]))
    hits = np.flatnonzero(inside)
    return int(hits[0]) if hits.size else None


def with_cells(waypoints: list[Waypoint], cell_bounds: np.ndarray) -> list[Waypoint]:
    """The waypoints with each timed hover (``hover_s > 0``, cell unset) that lies inside a cell
    made that cell's waypoint, which senses the cell as a planned one does (the hover counts
    anywhere in the cell). Pass-through points (no hover time) stay points, so detours keep their
    shape, and so does the last waypoint, the pad where the drone lands."""
    out = list(waypoints)
    for k, wp in enumerate(out[:-1]):
        if wp.cell is None and wp.hover_s > 0:
            cell = cell_at(wp.xy, cell_bounds)
            if cell is not None:
                out[k] = Waypoint(wp.xy, wp.hover_s, cell)
    return out


@dataclass
class PlanFollower:
    """The progress of one drone along its waypoints."""

    waypoints: list[Waypoint]
    cell_bounds: np.ndarray  # (M, 4) xmin, ymin, xmax, ymax
    dt_s: float
    hover_speed_mps: float
    reach_m: float = 0.03
    index: int = 0
    hovered_s: float = 0.0

    @property
    def done(self) -> bool:
        return self.index >= len(self.waypoints)

    @property
    def goal(self) -> np.ndarray:
        wp = self.waypoints[min(self.index, len(self.waypoints) - 1)]
        return np.asarray(wp.xy)

    @property
    def current(self) -> Waypoint:
        return self.waypoints[min(self.index, len(self.waypoints) - 1)]

    @property
    def hovering_target(self) -> bool:
        """True while the drone should stay at a cell to sense it."""
        wp = self.current
        return not self.done and wp.cell is not None and wp.hover_s > 0

    def update(self, pos: np.ndarray, speed: float) -> None:
        """Account the last step's hover and advance past finished waypoints.

        A cell waypoint counts hover time while the drone is inside the cell and slow; a point
        waypoint (no cell) counts once the drone is within ``reach_m`` of it (a wait when it has a
        hover time, a pass-through point otherwise); the last waypoint is the pad, where the
        environment lands the drone."""
        while not self.done:
            wp = self.waypoints[self.index]
            if self.index == len(self.waypoints) - 1 and wp.cell is None:
                return
            slow = speed <= self.hover_speed_mps
            if wp.cell is not None:
                x0, y0, x1, y1 = self.cell_bounds[wp.cell]
                here = x0 < pos[0] < x1 and y0 < pos[1] < y1
            else:
                here = float(np.hypot(pos[0] - wp.xy[0], pos[1] - wp.xy[1])) <= self.reach_m
                if here and wp.hover_s <= 0:
                    self.index += 1
                    continue
            if here and slow:
                self.hovered_s += self.dt_s
            if here and self.hovered_s + 1e-9 >= wp.hover_s:
                self.index += 1
                self.hovered_s = 0.0
                continue
            return
