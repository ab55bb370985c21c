"""Flying a plan: waypoints with hover times, followed from the drone's own observation.

A plan becomes waypoints: the centre of each visited cell in route order with its hover time, then
the drone's start pad with no hover (arriving there and stopping lands it). The follower hovers at
a cell until it has hovered the planned time *inside that cell* (time spent pushed out of the cell
does not count, so a pushed drone comes back to finish), then moves on.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Waypoint", "PlanFollower", "waypoints_for_route", "approach_speed"]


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


def approach_speed(dist: np.ndarray, max_speed: float, accel: float, dt: float) -> np.ndarray:
    """Speed towards a target ``dist`` metres away: top speed, then the speed that still stops in
    time braking at ``accel / 2``, then a proportional approach that never overshoots in one step."""
    return np.minimum(np.minimum(max_speed, np.sqrt(accel * dist)), dist * (0.5 / dt))


@dataclass
class PlanFollower:
    """The progress of one drone along its waypoints."""

    waypoints: list[Waypoint]
    cell_bounds: np.ndarray  # (M, 4) xmin, ymin, xmax, ymax
    dt_s: float
    hover_speed_mps: float
    index: int = 0
    hovered_s: float = 0.0
    arrived: bool = False
    history: list[float] = field(default_factory=list)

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
        """Account the last step's hover and advance past finished waypoints."""
        while not self.done:
            wp = self.waypoints[self.index]
            if wp.cell is None:  # the pad: the environment lands the drone on arrival
                return
            x0, y0, x1, y1 = self.cell_bounds[wp.cell]
            inside = x0 < pos[0] < x1 and y0 < pos[1] < y1
            if inside and speed <= self.hover_speed_mps:
                self.hovered_s += self.dt_s
            if self.hovered_s + 1e-9 >= wp.hover_s:
                self.index += 1
                self.hovered_s = 0.0
                continue
            return
