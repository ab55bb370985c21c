"""M-SET's methods as M-SET ran them: ``mset-epos``, ``mset-epos-ca``, ``mset-epos-pf``.

Each plans with M-SET's generator and selection (``plans="mset"``), turns the selected plans into
M-SET's stops (the base for one second, each cell for its hover, the base for one second), and
applies M-SET's own avoidance to the stops before flight, at plan level and at M-SET's constants
(:data:`~mset_env.baselines.mset_flights.PAPER_ERA` by default: those of its committed results):
none, its scheduling (:func:`~mset_env.baselines.mset_flights.mset_schedule`) or its grid potential
field (:func:`~mset_env.baselines.mset_flights.mset_potential_fields`, seeded with the episode
seed). Their :meth:`planned_view` scores those stops as M-SET scores them.

They also fly: the stops become waypoints (a wait inside a cell senses that cell, the other
stops are points to pass or wait at) followed straight at the environment's cruise speed, with no
avoidance in flight. M-SET timed its stops at its own speed (1 m/s at ``PAPER_ERA``), so a
schedule made for that speed need not keep drones apart at another: the flown view shows what
the plan does in the physics, the planned view what M-SET measured.
"""

from __future__ import annotations

from .execution import Waypoint, with_cells
from .mset_flights import PAPER_ERA, MsetConstants, mset_potential_fields, mset_schedule
from .planned import PlannedPolicy

__all__ = ["MsetEposPolicy", "MsetEposCaPolicy", "MsetEposPfPolicy", "BASE_WAIT_S"]

BASE_WAIT_S = 1.0  # M-SET's stop at the base, before and after the route (its EPOS time step)


class MsetEposPolicy(PlannedPolicy):
    """M-SET's EPOS: its plans and selection, no avoidance.

    Args:
        constants: M-SET's constants for its avoidance and its planned view.
        n_plans, iterations: as :class:`~mset_env.baselines.planned.PlannedPolicy` (M-SET's 8 and 32).
    """

    name = "mset-epos"

    def __init__(self, constants: MsetConstants = PAPER_ERA, n_plans: int | None = None,
                 iterations: int | None = None) -> None:
        if not isinstance(constants, MsetConstants):
            raise ValueError(f"{self.name}: constants must be an MsetConstants, got {type(constants).__name__}")
        super().__init__(n_plans=n_plans, iterations=iterations, plans="mset")
        self.constants = constants

    def prepare(self) -> None:
        starts = self.start["start_positions"]
        planned = [[[list(map(float, starts[i])), BASE_WAIT_S]]
                   + [[list(wp.xy), float(wp.hover_s)] for wp in plan[:-1]]
                   + [[list(map(float, starts[i])), BASE_WAIT_S]] for i, plan in enumerate(self.waypoints)]
        self.stops, self.avoidance = self.avoid(planned)
        bounds = self.mission.cell_bounds()
        self.waypoints = [with_cells(_waypoints(stops), bounds) for stops in self.stops]
        self.followers = self._followers(self.waypoints)

    def avoid(self, stops: list[list[list]]) -> tuple[list[list[list]], dict]:
        """M-SET's avoidance on the stops: none here."""
        return stops, {}

    def planned_stops(self) -> list[list[list]]:
        return self.stops

    def planned_view(self, constants: MsetConstants | None = None) -> dict[str, float]:
        return super().planned_view(self.constants if constants is None else constants)


class MsetEposCaPolicy(MsetEposPolicy):
    """M-SET's EPOS-CA: its plans and selection, then its scheduling on the stops."""

    name = "mset-epos-ca"

    def avoid(self, stops):
        return mset_schedule(stops, self.constants)


class MsetEposPfPolicy(MsetEposPolicy):
    """M-SET's EPOS-PF: its plans and selection, then its grid potential field on the stops
    (noise seeded with the episode seed)."""

    name = "mset-epos-pf"

    def avoid(self, stops):
        return mset_potential_fields(stops, self.constants, seed=self.seed)


def _waypoints(stops: list[list]) -> list[Waypoint]:
    """Stops after the start as waypoints: a wait at the start first (when it has one), each later
    stop with its wait, the last one the pad (no wait: arriving lands the drone)."""
    (start, first_wait), *rest = stops
    out = [Waypoint(tuple(map(float, start)), float(first_wait))] if first_wait > 0 else []
    out += [Waypoint(tuple(map(float, xy)), float(wait)) for xy, wait in rest[:-1]]
    out.append(Waypoint(tuple(map(float, rest[-1][0])) if rest else tuple(map(float, start))))
    return out
