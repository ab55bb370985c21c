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

Routes visit their cells in the order of a short tour (:func:`tour_order`): exact for
``k <= EXACT_TOUR_MAX_CELLS`` (7; every order), nearest neighbour plus 2-opt beyond
(:func:`heuristic_tour`; on random cases of 5 to 12 points its tours are 0.1 to 1.6 % longer than
the shortest on average, under 8 % in 95 % of cases: ``scripts/bench_plans.py --quality``).
Everything is seeded: the same seed gives the same plans.

:func:`cached_plans` is :func:`generate_plans` through a process-local cache of the last
``PLAN_CACHE_SIZE`` (64) plan sets, keyed on the data (cells, requirements, start positions,
drones, seed and plan settings), so that the methods flown on one map in one process generate its
plans once; the arrays it returns are read-only, shared by every caller.
"""

from __future__ import annotations

import functools
import inspect
import itertools
import math
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mset_env.sim.energy import CRAZYFLIE_2_1, DronePreset
from mset_env.sim.geometry import start_positions
from mset_env.missions import Mission

__all__ = ["Route", "PlanSet", "generate_plans", "cached_plans", "plan_cache_info", "clear_plan_cache",
           "tour_order", "exact_tour", "heuristic_tour", "route_length", "EXACT_TOUR_MAX_CELLS", "PLAN_CACHE_SIZE"]

EXACT_TOUR_MAX_CELLS = 7  # tours of up to this many cells try every order (7! = 5040)
PLAN_CACHE_SIZE = 64  # plan sets kept by cached_plans (about 2.5 MB each at 64 drones x 16 plans x 100 cells)

Tour = Callable[[np.ndarray, np.ndarray], list[int]]  # (start (2,), points (k, 2)) -> visiting order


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
    """A short closed tour from ``start`` through ``points`` (``(k, 2)``), as indices into
    ``points``: :func:`exact_tour` up to ``EXACT_TOUR_MAX_CELLS`` points, :func:`heuristic_tour`
    beyond."""
    if len(points) <= EXACT_TOUR_MAX_CELLS:
        return exact_tour(start, points)
    return heuristic_tour(start, points)


def exact_tour(start: np.ndarray, points: np.ndarray) -> list[int]:
    """The shortest closed tour from ``start`` through ``points`` (at most 8), by trying every
    order at once."""
    k = len(points)
    if k > 8:
        raise ValueError(f"exact_tour tries all k! orders; {k} points is too many (at most 8)")
    if k <= 1:
        return list(range(k))
    dist = _distances(start, points)
    perms = _permutations(k) + 1  # node indices; 0 is the start
    length = dist[0, perms[:, 0]] + dist[perms[:, -1], 0]
    length += dist[perms[:, :-1], perms[:, 1:]].sum(axis=1)
    return (perms[int(np.argmin(length))] - 1).tolist()


def heuristic_tour(start: np.ndarray, points: np.ndarray) -> list[int]:
    """A short closed tour from ``start`` through ``points``: nearest neighbour from the start
    (ties to the earlier point), then 2-opt.

    The 2-opt scans the pairs of tour positions ``a < b`` in order and reverses ``a..b`` at once
    whenever that shortens the tour by more than ``1e-12`` m, resuming the scan after the pair;
    passes repeat until one changes nothing. It is deterministic and needs no seed. Each step
    finds the next improving pair among all the remaining ones with one NumPy comparison; the
    distances are kept in tour order, so a reversal permutes their rows and columns and only the
    rows of the pairs it changes are recomputed.
    """
    k = len(points)
    if k <= 1:
        return list(range(k))
    dist = _distances(start, points)
    return (_two_opt(dist, _nearest_neighbour(dist)) - 1).tolist()


def _distances(start: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``(k + 1, k + 1)`` distances between the start (node 0) and the points (nodes 1..k)."""
    start, points = np.asarray(start, dtype=np.float64), np.asarray(points, dtype=np.float64).reshape(-1, 2)
    x = np.concatenate(([start[0]], points[:, 0]))
    y = np.concatenate(([start[1]], points[:, 1]))
    dx, dy = np.subtract.outer(x, x), np.subtract.outer(y, y)
    return np.sqrt(dx * dx + dy * dy)


def _nearest_neighbour(dist: np.ndarray) -> np.ndarray:
    """Nodes 1..k in nearest-neighbour order from node 0; ties go to the lower node."""
    k = len(dist) - 1
    visited = np.zeros(k + 1)  # infinity once visited
    visited[0] = np.inf
    order = np.empty(k, dtype=np.int64)
    here = 0
    for step in range(k):
        here = int((dist[here] + visited).argmin())
        visited[here] = np.inf
        order[step] = here
    return order


def _two_opt(dist: np.ndarray, order: np.ndarray) -> np.ndarray:
    """2-opt of the closed tour 0 -> ``order`` -> 0 (see :func:`heuristic_tour`)."""
    n = len(order)
    nodes = np.concatenate(([0], order, [0]))  # the node at each tour position
    d = dist[np.ix_(nodes, nodes)]  # distances between tour positions
    # change[a, b]: how much longer the tour gets when order[a..b] (positions a+1..b+1) is reversed
    change = np.empty((n - 1, n))
    below = _below_diagonal(1 << (n - 1).bit_length())[:n - 1, :n]  # cached per power of two

    def refresh(r0: int, r1: int) -> None:
        edge = d.diagonal(1)  # edge[p]: position p -> p + 1
        rows = change[r0:r1]
        np.add(d[r0:r1, 1:n + 1], d[r0 + 1:r1 + 1, 2:n + 2], out=rows)
        rows -= edge[r0:r1, None]
        rows -= edge[None, 1:]
        rows += below[r0:r1]

    refresh(0, n - 1)
    a, b, improved = 0, 0, False  # the scan resumes at pair (a, b + 1)
    while True:
        hit = (change[a:].ravel()[b + 1:] < -1e-12).nonzero()[0]
        if hit.size:
            flat = b + 1 + int(hit[0])
            a, b = a + flat // n, flat % n
            d[a + 1:b + 2] = d[b + 1:a:-1].copy()
            d[:, a + 1:b + 2] = d[:, b + 1:a:-1].copy()
            nodes[a + 1:b + 2] = nodes[b + 1:a:-1].copy()
            # Pairs in rows past b + 1 only involve positions past the reversed ones: still valid.
            # Rows before a are not looked at again before the next pass, which refreshes them all.
            refresh(a, min(b + 2, n - 1))
            improved = True
        elif improved:
            refresh(0, n - 1)
            a, b, improved = 0, 0, False
        else:
            return nodes[1:-1]


@functools.lru_cache(maxsize=8)
def _permutations(k: int) -> np.ndarray:  # (k!, k); k = 8 is 40320 orders, 2.6 MB
    return np.asarray(list(itertools.permutations(range(k))), dtype=np.int64)


@functools.lru_cache(maxsize=8)
def _below_diagonal(size: int) -> np.ndarray:
    """``(size, size)``: 0 where column > row, else infinity (pairs ``a >= b`` are not segments)."""
    mask = np.where(np.arange(size)[None, :] > np.arange(size)[:, None], 0.0, np.inf)
    mask.setflags(write=False)
    return mask


def generate_plans(mission: Mission, n_drones: int, *, n_plans: int = 16, max_cells: int | None = None,
                   preset: DronePreset = CRAZYFLIE_2_1, starts: np.ndarray | None = None,
                   battery_reserve: float = 0.0, margin: float = 0.1, seed: int = 0,
                   tour: Tour = tour_order) -> PlanSet:
    """Generate ``n_plans`` battery-feasible plans for each of ``n_drones`` drones.

    Args:
        starts: ``(N, 2)`` start positions; by default the environment's (drone ``i`` over base
            ``i mod B``, spread out when shared).
        max_cells: most cells in one plan (default: all M).
        battery_reserve: fraction of the battery kept unused, as in the environment.
        margin: extra fraction of the usable battery left for avoidance manoeuvres.
        seed: the same seed gives the same plans.
        tour: orders each route's cells: ``tour(start (2,), points (k, 2))`` returns the visiting
            order as indices into ``points``.
    """
    starts = _starts(mission, n_drones, preset, starts)
    if n_plans < 1:
        raise ValueError(f"n_plans must be >= 1, got {n_plans}")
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
            route = _feasible_route(mission, start, chosen, required * share, fly_w, hover_w, cruise, budget_j, tour)
            if route is None:
                raise ValueError(f"drone {i} cannot reach any cell within its battery from {start.tolist()}")
            mine.append(route)
            plans[i, p, list(route.cells)] = route.hover_s
            costs[i, p] = route.energy_j
        routes.append(mine)
    return PlanSet(plans=plans, costs=costs, routes=routes, starts=starts)


_PLAN_ARGUMENTS = inspect.signature(generate_plans)
_cache: OrderedDict[tuple, PlanSet] = OrderedDict()
_cache_lock = threading.Lock()
_cache_counts = {"hits": 0, "misses": 0}


def cached_plans(mission: Mission, n_drones: int, **settings) -> PlanSet:
    """:func:`generate_plans` (the same arguments) through the process-local plan cache.

    The key is the data the plans depend on: the cells' centres and requirements, the start
    positions, and every argument with its default filled in; a mission rebuilt with the same
    values hits, a changed requirement misses. The cache keeps the ``PLAN_CACHE_SIZE`` plan sets
    used last. Each call returns a new :class:`PlanSet` whose arrays are the cached ones, made
    read-only (copy them to modify), and whose route lists are the caller's own.
    """
    args = _PLAN_ARGUMENTS.bind(mission, n_drones, **settings)
    args.apply_defaults()
    kwargs = args.arguments
    kwargs["starts"] = _starts(mission, n_drones, kwargs["preset"], kwargs["starts"]).copy()
    key = (mission.cell_centres.tobytes(), mission.required_s.tobytes(), kwargs["starts"].tobytes(),
           *((name, value) for name, value in kwargs.items() if name not in ("mission", "starts")))
    with _cache_lock:
        plan_set = _cache.get(key)
        if plan_set is not None:
            _cache.move_to_end(key)
            _cache_counts["hits"] += 1
    if plan_set is None:
        plan_set = generate_plans(**kwargs)
        for array in (plan_set.plans, plan_set.costs, plan_set.starts):
            array.setflags(write=False)
        with _cache_lock:
            _cache_counts["misses"] += 1
            _cache[key] = plan_set
            while len(_cache) > PLAN_CACHE_SIZE:
                _cache.popitem(last=False)
    return PlanSet(plans=plan_set.plans, costs=plan_set.costs, routes=[list(r) for r in plan_set.routes],
                   starts=plan_set.starts)


def plan_cache_info() -> dict[str, int]:
    """``hits``, ``misses`` (plan sets generated), ``size`` and ``maxsize`` of the plan cache."""
    with _cache_lock:
        return {**_cache_counts, "size": len(_cache), "maxsize": PLAN_CACHE_SIZE}


def clear_plan_cache() -> None:
    """Empty the plan cache and reset its counts."""
    with _cache_lock:
        _cache.clear()
        _cache_counts.update(hits=0, misses=0)


def _starts(mission: Mission, n_drones: int, preset: DronePreset, starts: np.ndarray | None) -> np.ndarray:
    if n_drones < 1:
        raise ValueError(f"n_drones must be >= 1, got {n_drones}")
    if starts is None:
        starts = start_positions(mission, n_drones, preset.radius_m)
    return np.asarray(starts, dtype=np.float64).reshape(n_drones, 2)


def _feasible_route(mission, start, chosen, hover_target, fly_w, hover_w, cruise, budget_j, tour) -> Route | None:
    cells = list(chosen)
    while cells:
        pts = mission.cell_centres[cells]
        order = tour(start, pts)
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
