"""M-SET's own plan generator (``plans="mset"``), as its ``path_generation`` package does it.

The package's default generator (:mod:`~mset_env.baselines.plans`) draws random cell subsets; this
one reproduces M-SET's (github.com/TDI-Lab/M-SET, ``path_generation/PlanGeneration/``, unchanged
from commit 06bfca0 to its head cd99a83):

- **Coverage.** Base ``b`` covers the cells whose planar distance to it is at most its distance to
  the centroid of all cells, measured in 3-D with the base on the ground and the cells at
  ``height`` (M-SET's files put cells at ``z = 1`` and bases at ``z = 0``).
- **One route per base.** Drone ``i`` starts at base ``i mod B`` and visits every covered cell in
  the order of a greedy tour (nearest unvisited next, from the base, back to it), as networkx's
  ``greedy_tsp`` builds it.
- **Energy budget.** Plan ``k`` of ``P`` may use ``u_k = 1 - k / (eta P)`` of the battery (``eta``
  the power efficiency); when that is less than the flight energy ``P_flight * length / v``, M-SET
  redraws the budget uniformly between the flight energy and the battery until it fits.
- **Hover vector.** The rest of the budget is hover time, shared over the route's cells in
  proportion to their requirements and truncated to whole seconds:
  ``int(r_c / sum(r) * (budget - flight) / P_hover)``. The P plans of a drone are thus scaled
  copies of one hover vector.
- **Cost order.** A plan's cost is its budget over the battery; plans are sorted by cost, the
  most expensive first (a stable sort).
- **Random draws.** Each plan then draws one cell with ``random.choice`` (M-SET keeps it unused),
  and the ``greedy`` path mode picks its one cell with ``random.sample``; every draw is replayed in
  M-SET's order from one ``random.Random(seed)``, so the same seed gives M-SET's plans.
- **Power.** M-SET's power model (:class:`MsetPower`): drag from the air speed, pitch, thrust and
  the induced velocity as a root of M-SET's quartic, found as SciPy's ``newton`` finds it (the
  secant method from 20 m/s).

One drone skips EPOS and flies plan 0 (:func:`mset_selection`); two or more run I-EPOS with M-SET's
settings: 8 plans, 32 iterations, the MIS global cost, no reorganisation, and the selection at
the iteration M-SET reads (the last one that lowered the global cost).

**Ties in the tour.** networkx takes the first of equally near cells in the iteration order of a
Python ``set`` of their names, which depends on the process's string hashing
(``PYTHONHASHSEED``): M-SET's own routes can change between runs on grids, where ties are common.
The default ``tie_break="order"`` takes the first in M-SET's node order (cells by id), so the same
seed always gives the same plans; ``tie_break="python-set"`` does what networkx does, and equals
M-SET's run made with the same ``PYTHONHASHSEED`` (the golden test runs it so).
"""

from __future__ import annotations

import math
import random
import statistics
import sys
from dataclasses import dataclass

import numpy as np

from mset_env.missions import Mission
from mset_env.sim.checks import check_count, check_real

from .epos import solve
from .plans import PlanSet, Route

__all__ = ["MsetPower", "MSET_EXPERIMENTS", "MSET_STANDARD", "MSET_PLANS", "MSET_ITERATIONS", "coverage",
           "greedy_tour", "generate_mset_plans", "mset_selection", "TIE_BREAKS", "PATH_MODES"]

MSET_PLANS = 8  # plans per drone in M-SET's runs (its EPOS logs: numPlans = 8)
MSET_ITERATIONS = 32  # I-EPOS iterations in M-SET's runs
TIE_BREAKS = ("order", "python-set")
PATH_MODES = ("normal", "greedy")


@dataclass(frozen=True)
class MsetPower:
    """M-SET's drone and power-model parameters (its ``drone_sense.properties`` keys).

    :attr:`hover_w` and :attr:`flight_w` follow M-SET's ``PowerConsumption.calc_power``.
    """

    battery_j: float = 2700.0
    body_kg: float = 0.027
    battery_kg: float = 0.005
    rotors: int = 4
    rotor_diameter_m: float = 0.03
    body_area_m2: float = 0.0599
    battery_area_m2: float = 0.0037
    efficiency: float = 1.25
    ground_speed_mps: float = 6.94
    air_density: float = 1.225
    air_speed_mps: float = 8.5
    gravity: float = 9.8
    drag_coefficient: float = 1.49

    def __post_init__(self) -> None:
        for name in ("battery_j", "body_kg", "rotor_diameter_m", "efficiency", "ground_speed_mps",
                     "air_density"):
            check_real(f"MsetPower.{name}", getattr(self, name), 0.0, sys.float_info.max, low_open=True,
                       kind="a positive finite number")
        check_count("MsetPower.rotors", self.rotors, 1)

    @property
    def drag_n(self) -> float:
        return (self.air_density * math.pow(self.air_speed_mps, 2)
                * (self.body_area_m2 * self.drag_coefficient + self.battery_area_m2) / 2)

    @property
    def pitch_deg(self) -> float:
        return math.degrees(math.atan(self.drag_n / (self.body_kg + self.battery_kg) / self.gravity))

    @property
    def thrust_n(self) -> float:
        return (self.body_kg + self.battery_kg) * self.gravity + self.drag_n

    @property
    def induced_velocity_mps(self) -> float:
        """The root of M-SET's quartic ``-4 T^2 + (c v)^2 x^2 + 2 c^2 v sin(pitch) x^3 + c^2 x^4``
        (``c = pi d^2 n rho``), by the secant method from 20 as SciPy's ``newton`` runs it."""
        constant = math.pi * math.pow(self.rotor_diameter_m, 2) * self.rotors * self.air_density
        a = -4 * math.pow(self.thrust_n, 2)
        b = math.pow(constant * self.ground_speed_mps, 2)
        c = math.pow(constant, 2) * 2 * self.ground_speed_mps * math.sin(math.radians(self.pitch_deg))
        d = math.pow(constant, 2)
        return _secant(lambda x: a + 0 * x + b * x ** 2 + c * x ** 3 + d * x ** 4, 20.0)

    @property
    def hover_w(self) -> float:
        return math.pow(self.thrust_n, 1.5) / (self.efficiency * math.sqrt(
            0.5 * math.pi * math.pow(self.rotor_diameter_m, 2) * self.rotors * self.air_density))

    @property
    def flight_w(self) -> float:
        return ((self.ground_speed_mps * math.sin(math.radians(self.pitch_deg)) + self.induced_velocity_mps)
                * self.thrust_n / self.efficiency)


MSET_EXPERIMENTS = MsetPower()
"""The values M-SET's experiment scripts set (``main.py``: battery 2700 J, body 0.027 kg, battery
0.005 kg, efficiency 1.25) over its standard properties (``path_generation/experiments/helper.py``)."""
MSET_STANDARD = MsetPower(battery_kg=0.05, efficiency=0.8)
"""M-SET's standard plan-generation properties (``helper.py``)."""


def _secant(f, x0: float, tol: float = 1.48e-8, maxiter: int = 100) -> float:
    """SciPy's ``newton(f, x0)`` without a derivative: the secant method, second point
    ``x0 (1 + 1e-4) + 1e-4``, stopping when a step is below ``tol``."""
    p0 = x0
    p1 = x0 * (1 + 1e-4)
    p1 += 1e-4 if p1 >= 0 else -1e-4
    q0, q1 = f(p0), f(p1)
    if abs(q1) < abs(q0):
        p0, p1, q0, q1 = p1, p0, q1, q0
    for _ in range(maxiter):
        if q1 == q0:
            return (p1 + p0) / 2
        if abs(q1) > abs(q0):
            p = (-q0 / q1 * p1 + p0) / (1 - q0 / q1)
        else:
            p = (-q1 / q0 * p0 + p1) / (1 - q1 / q0)
        if abs(p - p1) <= tol:
            return p
        p0, q0 = p1, q1
        p1 = p
        q1 = f(p1)
    raise ArithmeticError(f"M-SET's induced-velocity root did not converge in {maxiter} secant steps")


def _distance(a, b) -> float:
    """M-SET's planar distance, computed as it computes it (``** 0.5``)."""
    return ((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2) ** 0.5


def coverage(mission: Mission, height: float = 1.0) -> list[list[int]]:
    """Per base, the cells it covers (in cell order): planar distance to the base at most the base's
    3-D distance to the centroid of the cells (cells at ``height``, bases on the ground)."""
    centres = [tuple(map(float, c)) for c in mission.cell_centres]
    centre = (statistics.mean(c[0] for c in centres), statistics.mean(c[1] for c in centres), float(height))
    out = []
    for bx, by in (tuple(map(float, b)) for b in mission.bases):
        radius = math.sqrt((bx - centre[0]) ** 2 + (by - centre[1]) ** 2 + (0.0 - centre[2]) ** 2)
        out.append([c for c, (x, y) in enumerate(centres)
                    if math.sqrt((bx - x) ** 2 + (by - y) ** 2 + 0.0) <= radius])
    return out


def greedy_tour(start, points, tie_break: str = "order", names=None, source: str = "start") -> tuple[list[int], float]:
    """networkx's ``greedy_tsp`` from ``start`` through ``points`` (``(k, 2)``): the visiting order
    (indices into ``points``) and the closed tour's length.

    ``tie_break`` picks among equally near points: ``"order"`` the first in ``points``,
    ``"python-set"`` the first in the iteration order of a Python set of the node names, as
    networkx does: ``source`` (the start's name; M-SET's ``station<id>``) then ``names`` (the
    points'; M-SET's are the cell ids), inserted in that order and the source removed.
    """
    if tie_break not in TIE_BREAKS:
        raise ValueError(f"tie_break must be one of {', '.join(TIE_BREAKS)}, got {tie_break!r}")
    pts = [tuple(map(float, p)) for p in points]
    if not pts:
        return [], 0.0
    labels = [str(i) for i in range(len(pts))] if names is None else [str(n) for n in names]
    index = {label: i for i, label in enumerate(labels)}
    here = tuple(map(float, start))
    order: list[int] = []
    if len(pts) == 1:
        order = [0]
    else:
        remaining = None
        if tie_break == "python-set":
            remaining = set()
            for label in [source, *labels]:
                remaining.add(label)
            remaining.remove(source)
        left = list(range(len(pts)))
        while left:
            if remaining is not None:
                label = min(remaining, key=lambda n: _distance(here, pts[index[n]]))
                remaining.remove(label)
                nxt = index[label]
                left.remove(nxt)
            else:
                nxt = min(left, key=lambda j: _distance(here, pts[j]))
                left.remove(nxt)
            order.append(nxt)
            here = pts[nxt]
    path = [tuple(map(float, start))] + [pts[j] for j in order] + [tuple(map(float, start))]
    length = sum(_distance(a, b) for a, b in zip(path[:-1], path[1:]))
    return order, length


def generate_mset_plans(mission: Mission, n_drones: int, *, n_plans: int = MSET_PLANS,
                        power: MsetPower = MSET_EXPERIMENTS, seed: int = 0, height: float = 1.0,
                        path_mode: str = "normal", tie_break: str = "order", base_ids=None) -> PlanSet:
    """M-SET's candidate plans for ``n_drones`` drones (see the module docstring).

    The requirements are read as M-SET reads a mission's values, as hover seconds per cell
    (``mission.required_s``). Returns
    a :class:`~mset_env.baselines.plans.PlanSet` whose ``plans`` are whole hover seconds per cell,
    ``costs`` the budgets in joules (M-SET's cost is ``costs / power.battery_j``), ``routes`` each
    plan's tour (every covered cell, also those whose hover truncates to 0 s, as M-SET lists them)
    and ``starts`` the bases (drone ``i`` at base ``i mod B``).

    ``base_ids`` are the ids M-SET's mission file gives the bases (default ``1..B``, as its random
    maps number them); they name the tour's start node, which matters to ``tie_break="python-set"``
    only.

    Raises:
        ValueError: a base covers no cell, or its tour alone takes more than the battery (where
            M-SET would loop for ever), or a bad argument.
    """
    n_drones, n_plans = check_count("n_drones", n_drones, 1), check_count("n_plans", n_plans, 1)
    if path_mode not in PATH_MODES:
        raise ValueError(f"path_mode must be one of {', '.join(PATH_MODES)}, got {path_mode!r}")
    if tie_break not in TIE_BREAKS:
        raise ValueError(f"tie_break must be one of {', '.join(TIE_BREAKS)}, got {tie_break!r}")
    base_ids = list(range(1, len(mission.bases) + 1)) if base_ids is None else list(base_ids)
    if len(base_ids) != len(mission.bases):
        raise ValueError(f"base_ids: {len(base_ids)} ids for {len(mission.bases)} bases")
    rng = random.Random(seed)
    covered = coverage(mission, height)
    values = [float(v) for v in mission.required_s]
    centres = [tuple(map(float, c)) for c in mission.cell_centres]
    bases = np.asarray(mission.bases, dtype=np.float64)
    hover_w, flight_w, speed = power.hover_w, power.flight_w, power.ground_speed_mps
    m = mission.n_cells
    plans = np.zeros((n_drones, n_plans, m))
    costs = np.zeros((n_drones, n_plans))
    starts = bases[np.arange(n_drones) % len(bases)]
    routes: list[list[Route]] = []
    for i in range(n_drones):
        b = i % len(bases)
        if not covered[b]:
            raise ValueError(f"{mission.name}: base {b} at {bases[b].tolist()} covers no cell "
                             f"(M-SET's coverage: within the base's distance to the cells' centroid)")
        mine = []
        for k in range(n_plans):
            in_range = list(covered[b])
            visited = list(in_range) if path_mode == "normal" else rng.sample(in_range, 1)
            order, length = greedy_tour(bases[b], [centres[c] for c in visited], tie_break,
                                        names=[str(c) for c in visited], source=f"station{base_ids[b]}")
            flight_j = flight_w * length / speed
            if flight_j > power.battery_j:
                raise ValueError(f"{mission.name}: base {b}'s tour over {len(visited)} cells takes "
                                 f"{flight_j:.0f} J of flight, more than the {power.battery_j:g} J battery")
            budget = power.battery_j * (1 - (k / (power.efficiency * n_plans)))
            while budget - flight_j < 0:
                budget = rng.uniform(flight_j, power.battery_j)
            sensing_s = (budget - flight_j) / hover_w
            total = sum(values[c] for c in visited)
            vector = np.zeros(m)
            for c in visited:
                vector[c] = int((values[c] / total) * sensing_s) if total > 0 else 0
            in_range.remove(rng.choice(in_range))  # M-SET's unused "first cell" draw
            tour = tuple(visited[j] for j in order)
            mine.append((budget / power.battery_j, vector,
                         Route(cells=tour, hover_s=tuple(float(vector[c]) for c in tour),
                               distance_m=float(length), energy_j=float(budget))))
        mine.sort(key=lambda plan: plan[0], reverse=True)
        for k, (_, vector, route) in enumerate(mine):
            plans[i, k] = vector
            costs[i, k] = route.energy_j
        routes.append([route for _, _, route in mine])
    return PlanSet(plans=plans, costs=costs, routes=routes, starts=starts)


def mset_selection(plan_set: PlanSet, target, *, iterations: int = MSET_ITERATIONS) -> np.ndarray:
    """M-SET's choice of one plan per drone: plan 0 for a single drone (M-SET skips EPOS), else
    I-EPOS as M-SET's modified jar runs it (MIS global cost, binary tree, one simulation,
    alpha = beta = 0, the Java program's tie-breaking), read at the iteration M-SET reads:
    ``Terminal Iteration - 1``, the last iteration that lowered the global cost."""
    n = plan_set.n_agents
    if n == 1:
        return np.zeros(1, dtype=np.int64)
    result = solve(plan_set.plans, np.asarray(target, dtype=np.float64), iterations=iterations, cost="mis",
                   java_compat=True)
    return result.selections[0, int(result.termination[0]) - 1].copy()
