"""Possible plans of each drone: routes through cells with hover times, and their energy.

A plan of drone ``i`` flies from its start position (over its base) through ``k`` cells
(``1 <= k <= max_cells``) and back, hovering ``h_c`` seconds in each visited cell ``c``. Its vector
is the hover time per cell (length M, zeros elsewhere), its cost the energy of the plan from the
power model: cruise-speed flight along the straight legs plus hover,
``P(v_cruise) * length / v_cruise + P_hover * sum(h)``.

How the plans make the requirements reachable, in proportion and in amount:

- cells are drawn without replacement with probability proportional to their requirement, so
  busier cells appear in more plans;
- a visited cell gets ``h_c = required_s[c] * u_c / c_bar``, with ``u_c`` uniform in ``[0.5, 1.5]``
  (drawn per plan and cell) and ``c_bar = max(1, N * E[k] / M)`` the expected number of drones over
  a cell when every drone picks a plan at random; selections of N drones therefore sum to about
  the requirement in amount, and no single plan is exactly proportional to it, so matching the
  proportions takes coordination;
- each set holds ``min(P // 4, M)`` single-cell plans (the cheapest ones: nearest cells, short
  hovers), so a minimum-energy choice is always a single cell;
- every plan fits the usable battery: hovers are scaled down until the energy, with a safety
  margin, fits; a cell whose flight alone does not fit is dropped (and a plan with no cell left is
  replaced by one to the nearest reachable cell).

Routes visit their cells in the order of a short tour: exact for ``k <= 7`` (all orders), nearest
neighbour plus 2-opt beyond. Everything is seeded: the same seed gives the same plans.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass

import numpy as np

from mset_env.energy import CRAZYFLIE_2_1, DronePreset
from mset_env.geometry import start_positions
from mset_env.missions import Mission

__all__ = ["Route", "PlanSet", "generate_plans", "tour_order", "route_length"]


@dataclass(frozen=True)
class Route:
    """One plan as a flight: cells in visiting order and hover seconds per visited cell."""

    cells: tuple[int, ...]
    hover_s: tuple[float, ...]
    distance_m: float
    energy_j: float


@dataclass
class PlanSet:
    """Plans of N drones.

    Attributes:
        plans: ``(N, P, M)`` hover seconds per cell.
        costs: ``(N, P)`` energy in joules.
        routes: ``routes[i][p]`` the :class:`Route` of plan ``p`` of drone ``i``.
        starts: ``(N, 2)`` start positions the routes begin and end at.
    """

    plans: np.ndarray
    costs: np.ndarray
    routes: list[list[Route]]
    starts: np.ndarray

    @property
    def n_agents(self) -> int:
        return self.plans.shape[0]


def route_length(start: np.ndarray, points: np.ndarray) -> float:
    """Length of start -> points (in order) -> start, in metres."""
    path = np.vstack([start, points, start])
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())


def tour_order(start: np.ndarray, points: np.ndarray) -> list[int]:
    """A short closed tour from ``start`` through ``points``: exact up to 7 points (every order,
    vectorised), nearest neighbour plus 2-opt beyond."""
    k = len(points)
    if k <= 1:
        return list(range(k))
    nodes = np.vstack([start, points])
    dist = np.linalg.norm(nodes[:, None] - nodes[None], axis=2)
    if k <= 7:
        perms = _permutations(k) + 1  # node indices; 0 is the start
        length = dist[0, perms[:, 0]] + dist[perms[:, -1], 0]
        length += dist[perms[:, :-1], perms[:, 1:]].sum(axis=1)
        return (perms[int(np.argmin(length))] - 1).tolist()
    order, left = [], set(range(1, k + 1))
    here = 0
    while left:
        here = min(left, key=lambda j: dist[here, j])
        order.append(here)
        left.remove(here)

    def closed(o):
        return dist[0, o[0]] + dist[o[-1], 0] + sum(dist[a, b] for a, b in zip(o, o[1:]))

    improved = True
    while improved:
        improved = False
        for a in range(len(order) - 1):
            for b in range(a + 1, len(order)):
                cand = order[:a] + order[a:b + 1][::-1] + order[b + 1:]
                if closed(cand) < closed(order) - 1e-12:
                    order, improved = cand, True
    return [j - 1 for j in order]


@functools.lru_cache(maxsize=8)
def _permutations(k: int) -> np.ndarray:
    return np.asarray(list(itertools.permutations(range(k))), dtype=np.int64)


def generate_plans(mission: Mission, n_drones: int, *, n_plans: int = 16, max_cells: int | None = None,
                   preset: DronePreset = CRAZYFLIE_2_1, starts: np.ndarray | None = None,
                   battery_reserve: float = 0.0, margin: float = 0.1, seed: int = 0) -> PlanSet:
    """Generate ``n_plans`` battery-feasible plans for each of ``n_drones`` drones.

    Args:
        starts: ``(N, 2)`` start positions; by default the environment's (drone ``i`` over base
            ``i mod B``, spread out when shared).
        max_cells: most cells in one plan (default: all M).
        battery_reserve: fraction of the battery kept unused, as in the environment.
        margin: extra fraction of the usable battery left for avoidance manoeuvres.
        seed: the same seed gives the same plans.
    """
    if n_drones < 1 or n_plans < 1:
        raise ValueError("n_drones and n_plans must be >= 1")
    if starts is None:
        starts = start_positions(mission, n_drones, preset.radius_m)
    starts = np.asarray(starts, dtype=np.float64).reshape(n_drones, 2)
    m = mission.n_cells
    max_cells = m if max_cells is None else max(1, min(int(max_cells), m))
    required = mission.required_s
    weights = np.where(required > 0, required, 0.0)
    weights = weights / weights.sum() if weights.sum() > 0 else np.full(m, 1.0 / m)
    expected_k = (1 + max_cells) / 2
    c_bar = max(1.0, n_drones * expected_k / m)
    budget_j = preset.battery_j * (1.0 - battery_reserve) * (1.0 - margin)
    cruise = preset.cruise_speed_mps
    fly_w, hover_w = float(preset.power.power_w(cruise)), preset.power.hover_power_w()

    plans = np.zeros((n_drones, n_plans, m))
    costs = np.zeros((n_drones, n_plans))
    routes: list[list[Route]] = []
    n_single = min(n_plans // 4, m)
    for i in range(n_drones):
        rng = np.random.default_rng([seed, i])
        start = starts[i]
        dist_to = np.linalg.norm(mission.cell_centres - start, axis=1)
        mine: list[Route] = []
        singles = np.argsort(dist_to, kind="stable")[:n_single]
        for p in range(n_plans):
            if p < n_single:
                chosen = [int(singles[p])]
                share = 0.5 / c_bar  # short hovers: the cheapest plans of the set
            else:
                k = int(rng.integers(1, max_cells + 1))
                chosen = rng.choice(m, size=k, replace=False, p=weights if np.count_nonzero(weights) >= k else None).tolist()
                share = rng.uniform(0.5, 1.5, size=m) / c_bar
            route = _feasible_route(mission, start, chosen, required * share, fly_w, hover_w, cruise, budget_j)
            if route is None:
                raise ValueError(f"drone {i} cannot reach any cell within its battery from {start.tolist()}")
            mine.append(route)
            plans[i, p, list(route.cells)] = route.hover_s
            costs[i, p] = route.energy_j
        routes.append(mine)
    return PlanSet(plans=plans, costs=costs, routes=routes, starts=starts)


def _feasible_route(mission, start, chosen, hover_target, fly_w, hover_w, cruise, budget_j) -> Route | None:
    cells = list(chosen)
    while cells:
        pts = mission.cell_centres[cells]
        order = tour_order(start, pts)
        cells = [cells[j] for j in order]
        length = route_length(start, mission.cell_centres[cells])
        fly_j = fly_w * length / cruise
        if fly_j < budget_j:
            hover = np.asarray([hover_target[c] for c in cells], dtype=np.float64)
            hover_j = hover_w * hover.sum()
            if fly_j + hover_j > budget_j:
                hover *= (budget_j - fly_j) / hover_j
            energy = fly_j + hover_w * float(hover.sum())
            return Route(cells=tuple(int(c) for c in cells), hover_s=tuple(float(h) for h in hover),
                         distance_m=length, energy_j=float(energy))
        # Too far for the battery: drop the cell furthest from the start and retry.
        far = int(np.argmax(np.linalg.norm(mission.cell_centres[cells] - start, axis=1)))
        cells.pop(far)
    nearest = int(np.argmin(np.linalg.norm(mission.cell_centres - start, axis=1)))
    length = route_length(start, mission.cell_centres[[nearest]])
    fly_j = fly_w * length / cruise
    if fly_j >= budget_j or math.isnan(fly_j):
        return None
    hover = min(hover_target[nearest], (budget_j - fly_j) / hover_w)
    return Route(cells=(nearest,), hover_s=(float(hover),), distance_m=length,
                 energy_j=float(fly_j + hover_w * hover))
