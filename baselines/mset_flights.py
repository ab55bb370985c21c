"""M-SET's plan-level view: its flight model, offline collision statistics, sensing score, and its
scheduling (CA) and potential-field (PF) avoidance applied to plans, as M-SET's ``cdca`` package
does them (github.com/TDI-Lab/M-SET, ``cdca/src/``, ``experiments/MeasureSensing.py``).

Nothing here flies physics: a plan is a list of *stops* ``[[x, y], wait_s]`` per drone (start
at the base, the cells with their hover seconds, back at the base), as M-SET's ``Input_Parser``
makes them from the selected plans (:func:`mset_stops`). The flown view is the environment's; this
module is the other view, M-SET's, scored on the same plans (SPEC section 5.3, "two scoring views").

**Flights.** Between consecutive stops a drone flies straight at ``speed``, sampled every
``distance_step = speed * time_step`` metres (the last sample is the destination); a flight starts
after the wait at its origin and lasts ``(samples - 1) * time_step`` seconds.

**Collisions** (:func:`planned_stats`, M-SET's ``Offline_Collision_Stats``):

- two flights in the air at the same time collide when, at any common time step, their samples
  are within ``min_distance``; the collision's length is ``close samples * distance_step * 2``;
  it is *parallel* when at least ``parallel_points`` (5) pairs of their samples lie within
  ``min_distance`` (any times), else *cross*;
- *destination occupied*: a flight arrives where another drone waits (that drone's next flight
  leaves from there later and its previous one ended no later); its length is ``min_distance``;
- risk of collision = total collision length / total flight length. Walls are not considered.

**Sensing** (:func:`planned_mismatch_pct`, M-SET's ``MeasureSensing``): a stop with a wait senses
a cell when it lies within 0.01 of the cell's centre on both axes; mismatch
``sum |sensed - required| / sum required * 100``, rounded to 2 decimals.

**CA** (:func:`mset_schedule`, M-SET's ``Basic_Collision_Avoidance``): find the first collision
(drones, then flights, in order), change one plan, repeat up to ``ca_limit`` times:
a cross collision adds ``time_delay = min_distance / speed + time_step`` to the wait before the
flight; a parallel one inserts a detour stop ``detour_m = 1.5 min_distance`` off the flight,
perpendicular to the line from the flight's origin to its first close sample; a
destination-occupied one delays the arriving flight until ``time_delay`` after the occupier
leaves. M-SET's constants at the commit of its results (06bfca0) change the drone whose flight
started first; its head changes the other one (``yields``).

**PF** (:func:`mset_potential_fields`, M-SET's ``Potential_Fields_Collision_Avoidance``): every
drone is re-flown once (M-SET means to do so only when two drones come within ``min_distance``,
but its check is true either way) on a grid of ``resolution = 1 / (max(min(min_distance, distance_step), 0.3) / 2)`` cells per metre:
each step a drone follows the unit attraction to its next stop plus, within
``max(2 min_distance, 3 cells)`` of each other drone, a repulsion (magnitude at most 2), plus
Gaussian noise of standard deviation 0.1 (seeded here, M-SET's is not), moving one distance step;
it waits at a stop for the stop's wait and moves on; its positions become stops again.

**Which M-SET.** :data:`PAPER_ERA` holds the constants of M-SET's committed results
(``experiments/results/0.25 with pf improvements/``: 0.25 m, 0.25 s steps, 1 m/s) with the code of
commit 06bfca0; :data:`MSET_HEAD` the constants of its head cd99a83 (0.25 m, 1 s, 0.1 m/s). Two
defects of the head are not reproduced unless asked (``zero_detours=True``,
``wait_extra_step=True``): at the head's constants a conflict's first close sample is often the
yielding drone's own origin, where the perpendicular has zero length and the same zero-length
detour is inserted on every pass; and its PF adds one time step to every wait. Without
``zero_detours`` the perpendicular falls back to the flight's own direction.
"""

from __future__ import annotations

import math
import re
import sys
from dataclasses import dataclass, field

import numpy as np

from mset_env.missions import Mission
from mset_env.sim.checks import check_count, check_real

from .plans import PlanSet

__all__ = ["MsetConstants", "PAPER_ERA", "MSET_HEAD", "Collision", "mset_stops", "flights_of", "find_collisions",
           "planned_stats", "planned_mismatch_pct", "mset_schedule", "mset_potential_fields", "CROSS", "PARALLEL",
           "DEST_OCCUPIED", "SENSE_TOLERANCE"]

CROSS, PARALLEL, DEST_OCCUPIED = "cross", "parallel", "destination-occupied"
SENSE_TOLERANCE = 0.01  # a stop senses a cell within this of its centre, per axis (M-SET's MeasureSensing)
_EPSILON = 0.001  # a sample this close to the destination is dropped (M-SET's Flight)


@dataclass(frozen=True)
class MsetConstants:
    """M-SET's ``Swarm_Constants`` (and two switches for its head's defects)."""

    speed_mps: float = 1.0
    time_step_s: float = 0.25
    min_distance_m: float = 0.25
    parallel_points: int = 5
    detour_factor: float = 1.5
    ca_limit: int = 200
    yields: str = "earlier"  # whose plan CA changes: the drone whose flight started "earlier" or "later"
    zero_detours: bool = False
    wait_extra_step: bool = False
    name: str = field(default="custom", compare=False)

    def __post_init__(self) -> None:
        for key in ("speed_mps", "time_step_s", "min_distance_m", "detour_factor"):
            check_real(f"MsetConstants.{key}", getattr(self, key), 0.0, sys.float_info.max, low_open=True,
                       kind="a positive finite number")
        for key in ("parallel_points", "ca_limit"):
            check_count(f"MsetConstants.{key}", getattr(self, key), 1)
        if self.yields not in ("earlier", "later"):
            raise ValueError(f"MsetConstants.yields must be 'earlier' or 'later', got {self.yields!r}")

    @property
    def distance_step_m(self) -> float:
        return self.speed_mps * self.time_step_s

    @property
    def time_delay_s(self) -> float:
        return (self.min_distance_m / self.speed_mps) + self.time_step_s

    @property
    def detour_m(self) -> float:
        return self.min_distance_m * self.detour_factor

    def describe(self) -> str:
        return (f"{self.name}: D_min {self.min_distance_m:g} m, time step {self.time_step_s:g} s, "
                f"speed {self.speed_mps:g} m/s, CA limit {self.ca_limit}, {self.yields}-starting drone yields")


PAPER_ERA = MsetConstants(name="M-SET 06bfca0 at its results' constants")
"""M-SET's code at commit 06bfca0 with the constants of its committed results (0.25 m, 0.25 s, 1 m/s)."""
MSET_HEAD = MsetConstants(speed_mps=0.1, time_step_s=1.0, min_distance_m=0.25, ca_limit=100, yields="later",
                          name="M-SET head cd99a83")
"""M-SET's head (cd99a83): 0.25 m, 1 s steps, 0.1 m/s, CA limit 100, the later-starting drone yields."""


# ------------------------------------------------------------------ plans as stops

def mset_stops(mission: Mission, plan_set: PlanSet, chosen) -> list[list[list]]:
    """The selected plans as M-SET flies them: per drone ``[[x, y], wait_s]`` stops, the base for
    one second, each route cell for its whole hover seconds (a cell whose hover is 0 s is skipped,
    as M-SET's position table skips it), the base for one second; equal consecutive positions
    merge into one stop (M-SET's ``convert_data_to_table`` and ``Input_Parser``)."""
    out = []
    for i, k in enumerate(np.asarray(chosen, dtype=np.int64)):
        route = plan_set.routes[i][int(k)]
        base = tuple(map(float, plan_set.starts[i]))
        positions = [("base", base, 1)]
        positions += [("cell", tuple(map(float, mission.cell_centres[c])), int(h))
                      for c, h in zip(route.cells, route.hover_s) if int(h) > 0]
        positions.append(("base", base, 1))
        stops: list[list] = []
        last = None
        for kind, xy, seconds in positions:
            if (kind, xy) == last:
                stops[-1][1] += seconds
            else:
                stops.append([list(xy), seconds])
            last = (kind, xy)
        out.append(stops)
    return out


# ------------------------------------------------------------------ flights

@dataclass
class _Flight:
    start_s: float
    path: np.ndarray  # (K, 2) samples, the last one the destination
    distance_m: float
    duration_s: float

    @property
    def finish_s(self) -> float:
        return self.start_s + self.duration_s

    @property
    def origin(self) -> np.ndarray:
        return self.path[0]

    @property
    def destination(self) -> np.ndarray:
        return self.path[-1]


def _flight(start_s: float, origin, destination, c: MsetConstants) -> _Flight:
    distance = math.dist(origin, destination)
    samples = [list(origin)]
    covered = 0.0
    step = c.distance_step_m
    while covered + step < distance:
        ratio = (covered + step) / distance
        point = [(1 - ratio) * origin[0] + ratio * destination[0], (1 - ratio) * origin[1] + ratio * destination[1]]
        if math.dist(point, destination) <= _EPSILON:
            break
        samples.append(point)
        covered += step
    samples.append(list(destination))
    return _Flight(start_s, np.asarray(samples, dtype=np.float64), distance,
                   round((len(samples) - 1) * c.time_step_s, 2))


def flights_of(stops: list[list], c: MsetConstants = PAPER_ERA) -> list[_Flight]:
    """A drone's flights between its stops, each leaving after the wait at its origin."""
    flights = []
    start = 0.0
    for here, there in zip(stops[:-1], stops[1:]):
        start += here[1]
        flight = _flight(start, here[0], there[0], c)
        flights.append(flight)
        start += flight.duration_s
    return flights


# ------------------------------------------------------------------ collisions

@dataclass
class Collision:
    """One collision between flight ``flights[0]`` of drone ``drones[0]`` and flight ``flights[1]``
    of drone ``drones[1]``."""

    kind: str
    drones: tuple[int, int]
    flights: tuple[int, int]
    points: tuple[np.ndarray, np.ndarray]  # each drone's position at the first close sample
    starts_s: tuple[float, float]  # the two flights' start times
    length_m: float


def _close_pairs(a: np.ndarray, b: np.ndarray, d_min: float) -> int:
    d = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2))
    return int(np.count_nonzero(d <= d_min))


def _kind(a: _Flight, b: _Flight, c: MsetConstants) -> str:
    return PARALLEL if _close_pairs(a.path, b.path, c.min_distance_m) >= c.parallel_points else CROSS


def _airborne_together(s: _Flight, f: _Flight) -> bool:
    return (f.start_s <= s.start_s < f.finish_s) or (s.start_s < f.start_s and s.finish_s >= f.start_s)


def _destination_occupied(s: _Flight, f: _Flight, previous: _Flight | None) -> bool:
    if s.finish_s > f.start_s:
        return False
    if previous is not None and previous.finish_s > s.finish_s:
        return False
    return bool(s.destination[0] == f.origin[0] and s.destination[1] == f.origin[1])


def _compare(s: _Flight, f: _Flight, c: MsetConstants):
    """(close samples, first close time index) of two flights in the air together."""
    ts = c.time_step_s
    begin, until = max(s.start_s, f.start_s), min(s.finish_s, f.finish_s)
    times = begin + np.arange(int((until - begin) / ts) + 1) * ts
    si = np.minimum(((times - s.start_s) / ts).astype(np.int64), len(s.path) - 1)
    fi = np.minimum(((times - f.start_s) / ts).astype(np.int64), len(f.path) - 1)
    d = np.sqrt(((s.path[si] - f.path[fi]) ** 2).sum(axis=1))
    close = np.flatnonzero(d <= c.min_distance_m)
    if close.size == 0:
        return None
    k = int(close[0])
    return int(close.size), s.path[si[k]], f.path[fi[k]]


def _scan(flights: list[list[_Flight]], c: MsetConstants, first: bool) -> list[Collision]:
    """M-SET's detection order: each drone's flights against every other drone's flights;
    destination-occupied both ways, same-time flights once per pair. With ``first``, stop at the
    first collision."""
    found: list[Collision] = []
    for a, mine in enumerate(flights):
        for fa, s in enumerate(mine):
            for b, theirs in enumerate(flights):
                if b == a:
                    continue
                previous = None
                for fb, f in enumerate(theirs):
                    hit = None
                    if _destination_occupied(s, f, previous):
                        hit = Collision(DEST_OCCUPIED, (a, b), (fa, fb), (s.destination, f.origin),
                                        (s.start_s, f.start_s), c.min_distance_m)
                    elif b > a and _airborne_together(s, f):
                        close = _compare(s, f, c)
                        if close is not None:
                            count, pa, pb = close
                            hit = Collision(_kind(s, f, c), (a, b), (fa, fb), (pa, pb), (s.start_s, f.start_s),
                                            count * c.distance_step_m * 2)
                    if hit is not None:
                        found.append(hit)
                        if first:
                            return found
                    previous = f
    return found


def find_collisions(stops: list[list[list]], c: MsetConstants = PAPER_ERA) -> list[Collision]:
    """Every collision of the planned flights (M-SET's offline detection)."""
    return _scan([flights_of(p, c) for p in stops], c, first=False)


def planned_stats(stops: list[list[list]], c: MsetConstants = PAPER_ERA) -> dict[str, float]:
    """M-SET's offline collision statistics of planned flights (its results tables' columns)."""
    flights = [flights_of(p, c) for p in stops]
    collisions = _scan(flights, c, first=False)
    distance = sum(sum(f.distance_m for f in mine) for mine in flights)
    length = sum(x.length_m for x in collisions)
    n_flights = sum(len(mine) for mine in flights)
    return {
        "collisions": len(collisions),
        "cross": sum(x.kind == CROSS for x in collisions),
        "parallel": sum(x.kind == PARALLEL for x in collisions),
        "destination_occupied": sum(x.kind == DEST_OCCUPIED for x in collisions),
        "flight_distance_m": distance,
        "collision_distance_m": length,
        "risk": length / distance if distance else 0.0,
        "flight_s": sum(sum(f.duration_s for f in mine) for mine in flights),
        "hover_s": sum(stop[1] for p in stops for stop in p),
        "flights": n_flights,
        "collisions_per_flight": len(collisions) / n_flights if n_flights else 0.0,
    }


def planned_mismatch_pct(mission: Mission, stops: list[list[list]]) -> float:
    """M-SET's sensing mismatch of planned stops: a stop's wait senses every cell within
    :data:`SENSE_TOLERANCE` of it on both axes; ``round(sum |s - r| / sum r * 100, 2)``."""
    sensed = np.zeros(mission.n_cells)
    centres = mission.cell_centres
    for p in stops:
        for (x, y), wait in p:
            if wait > 0:
                near = (np.abs(x - centres[:, 0]) < SENSE_TOLERANCE) & (np.abs(y - centres[:, 1]) < SENSE_TOLERANCE)
                sensed[near] += wait
    required = np.asarray(mission.required_s, dtype=np.float64)
    total = float(required.sum())
    if total <= 0:
        return 0.0
    return round(float(np.abs(sensed - required).sum()) / total * 100, 2)


# ------------------------------------------------------------------ CA: M-SET's scheduling

def _perpendicular(point: np.ndarray, origin: np.ndarray, destination: np.ndarray, c: MsetConstants) -> list[float]:
    dy, dx = point[1] - origin[1], origin[0] - point[0]
    if not c.zero_detours and math.hypot(dy, dx) == 0.0:
        dy, dx = destination[1] - origin[1], origin[0] - destination[0]
    scale = c.detour_m / (math.sqrt(dy ** 2 + dx ** 2) + 1e-10)
    return [float(point[0] - dy * scale), float(point[1] - dx * scale)]


def mset_schedule(stops: list[list[list]], c: MsetConstants = PAPER_ERA) -> tuple[list[list[list]], dict]:
    """M-SET's scheduling avoidance on planned stops: returns the changed stops (a copy) and
    ``{"iterations", "waits", "detours", "waited_s", "resolved"}``."""
    plans = [[[list(xy), float(w)] for xy, w in p] for p in stops]
    flights = [flights_of(p, c) for p in plans]
    report = {"iterations": 0, "waits": 0, "detours": 0, "waited_s": 0.0, "resolved": False}
    for _ in range(c.ca_limit):
        found = _scan(flights, c, first=True)
        if not found:
            report["resolved"] = True
            break
        report["iterations"] += 1
        hit = found[0]
        first_is_a = hit.starts_s[0] <= hit.starts_s[1]
        if hit.kind == DEST_OCCUPIED or c.yields == "earlier":
            side = 0 if first_is_a else 1
        else:
            side = 1 if first_is_a else 0
        drone, index = hit.drones[side], hit.flights[side]
        if hit.kind == CROSS:
            delay = c.time_delay_s
        elif hit.kind == PARALLEL:
            flight = flights[drone][index]
            plans[drone].insert(index + 1, [_perpendicular(hit.points[side], flight.origin, flight.destination, c), 0.0])
            report["detours"] += 1
            delay = 0.0
        else:
            delay = c.time_delay_s + hit.starts_s[1 - side] - flights[drone][index].finish_s
        if delay:
            plans[drone][index][1] += delay
            report["waits"] += 1
            report["waited_s"] += delay
        flights[drone] = flights_of(plans[drone], c)
    return plans, report


# ------------------------------------------------------------------ PF: M-SET's grid potential field

def mset_potential_fields(stops: list[list[list]], c: MsetConstants = PAPER_ERA, *, seed=0,
                          max_steps: int = 600) -> tuple[list[list[list]], dict]:
    """M-SET's potential-field avoidance on planned stops (see the module docstring): returns the
    new stops and ``{"steps", "finished"}``. Every plan is re-flown, as M-SET's code does (its
    check for a close encounter returns a non-empty tuple either way), one drone's too. ``seed`` seeds the noise: an integer (NumPy's default
    generator), or a ``numpy.random.Generator`` or ``RandomState`` to draw from (M-SET draws from
    NumPy's global ``RandomState``: ``RandomState(s)`` replays M-SET's run after ``np.random.seed(s)``)."""
    plans = [[[list(xy), float(w)] for xy, w in p] for p in stops]
    flights = [flights_of(p, c) for p in plans]
    rng = seed if isinstance(seed, (np.random.Generator, np.random.RandomState)) else np.random.default_rng(seed)
    return _PotentialField(plans, flights, c, rng, max_steps).run()


def _pattern_round(x: float) -> float:
    """M-SET's ``smart_round``: to the length of the first repeating digit group of the
    fractional part (6.666... -> 6.7), else to 2 decimals."""
    frac = repr(float(x)).partition(".")[2]
    match = re.search(r"(\d+)\1+", frac)
    return round(x, len(match.group(1))) if match else round(x, 2)


class _PotentialField:
    """M-SET's grid field: drones step ``distance_step`` along attraction + repulsion + noise."""

    def __init__(self, plans, flights, c: MsetConstants, rng: np.random.Generator, max_steps: int) -> None:
        self.plans, self.c, self.rng, self.max_steps = plans, c, rng, max_steps
        val = max(min(c.min_distance_m, c.distance_step_m), 0.3) / 2
        self.resolution = _pattern_round(1 / val)
        xy = np.asarray([s[0] for p in plans for s in p], dtype=np.float64)
        self.low = float(xy.min()) - 1
        size = float(xy.max()) + 1 - self.low
        self.grid_n = int(size * self.resolution)
        self.cell = size / (2 * self.resolution)
        self.step = c.distance_step_m * self.resolution
        self.reach = max(2 * c.min_distance_m * self.resolution, 3 * self.cell)
        n = len(plans)
        self.position = np.asarray([self.to_grid(p[0][0]) for p in plans])
        self.tracks = [[self.position[i].copy()] for i in range(n)]
        self.goals = [[self.to_grid(s[0]) for s in p[1:]] for p in plans]
        self.reached = [0] * n
        self.wait = [p[0][1] for p in plans]
        self.finished = [not f for f in flights]
        self.at_last = [not f for f in flights]

    def to_grid(self, xy) -> np.ndarray:
        return (np.asarray(xy, dtype=np.float64) - self.low) * self.resolution + self.cell

    def to_world(self, g: np.ndarray) -> list[float]:
        return [round(float(v), 3) for v in (np.asarray(g) - self.cell) / self.resolution + self.low]

    def field(self, i: int) -> np.ndarray:
        """The field's vector at drone ``i``'s grid cell."""
        cell = self.position[i].astype(int)
        here = cell.astype(np.float64) * self.grid_n / max(self.grid_n - 1, 1)  # M-SET's linspace grid
        goal = self.goals[i][self.reached[i]]
        to_goal = goal - here
        dist = float(np.hypot(*to_goal))
        attract = np.zeros(2) if (np.hypot(*(goal.astype(int) - cell)) <= self.step or dist == 0) else to_goal / dist
        push = np.zeros(2)
        for j in range(len(self.plans)):
            if j == i:
                continue
            away = here - self.position[j]
            d = float(np.hypot(*away))
            if 1e-9 <= d <= self.reach:
                push += np.clip(away * 4 / (d * d), -2, 2)
        return attract + push

    def move(self, i: int) -> None:
        if self.wait[i] != 0:
            self.tracks[i].append(self.position[i].copy())
            return
        direction = self.field(i) + self.rng.normal(scale=0.1, size=2)
        goal = self.goals[i][self.reached[i]]
        for j in range(len(self.plans)):
            if j != i and self.finished[j] and np.array_equal(self.position[j], goal):
                self.finished[i] = True
                return
        if np.hypot(*(self.position[i] - goal)) <= self.step:
            self.position[i] = goal.copy()
            self.tracks[i].append(goal.copy())
            self.reached[i] += 1
            # one step more than the wait, which the step's own decrement takes back (06bfca0);
            # the head keeps the extra step
            extra = 2 if self.c.wait_extra_step else 1
            self.wait[i] = self.plans[i][self.reached[i]][1] + extra * self.c.time_step_s
            if self.reached[i] == len(self.goals[i]):
                self.at_last[i] = True
            return
        norm = float(np.hypot(*direction))
        unit = direction / norm if norm else direction
        target = self.position[i] + unit * self.step
        cell = np.round(target, 2).astype(int)
        if norm == 0 or np.any(cell < 0) or np.any(cell > self.grid_n - 1):
            self.tracks[i].append(self.position[i].copy())
        else:
            self.position[i] = target
            self.tracks[i].append(target.copy())

    def run(self) -> tuple[list[list[list]], dict]:
        ts = self.c.time_step_s
        steps = 0
        while not all(self.finished) and steps < self.max_steps:
            steps += 1
            for i in range(len(self.plans)):
                if self.finished[i]:
                    continue
                if self.wait[i] > 0:
                    self.wait[i] -= ts
                    if self.wait[i] < 1e-9:  # a wait that is not a whole number of steps ends too
                        self.wait[i] = 0.0
                if self.wait[i] <= 0 and self.at_last[i]:
                    self.finished[i] = True
                    continue
                self.move(i)
        return [self.stops(i) for i in range(len(self.plans))], {
            "steps": steps, "finished": sum(self.finished)}

    def stops(self, i: int) -> list[list]:
        """A drone's grid track as stops: each position with the time spent there."""
        track = [self.to_world(g) for g in self.tracks[i]]
        if len(track) == 1:
            return [list(s) for s in self.plans[i]]
        out: list[list] = []
        here, count = track[0], 1
        for there in track[1:]:
            if there == here:
                count += 1
                continue
            out.append([here, count * self.c.time_step_s])
            here, count = there, 0
        out.append([here, self.plans[i][-1][1]])
        return out
