"""Planned flight: plan offline (generated plans + I-EPOS, or given waypoints), then fly them.

:class:`PlannedPolicy` flies straight at cruise speed (the EPOS method); the collision-avoidance
methods override :meth:`PlannedPolicy.velocity` (potential fields) or :meth:`PlannedPolicy.prepare`
(offline scheduling). Any of them can fly given waypoint plans instead of planning, including
M-SET's own plan files (:func:`load_mset_plan_file`); :func:`write_mset_plan_file` writes a policy's
plans as such a file.
"""

from __future__ import annotations

import ast
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from ..sim.checks import is_json_number
from ..files import atomic_output, read_text, shown
from ..missions import MAX_COORD_M
from .epos import solve
from .execution import PlanFollower, Waypoint, approach_speed, waypoints_for_route, with_cells
from .mset_flights import PAPER_ERA, MsetConstants, planned_mismatch_pct, planned_stats
from .mset_plans import MSET_ITERATIONS, MSET_PLANS, generate_mset_plans, mset_selection
from .plans import cached_plans
from ..policies.policy import Policy

__all__ = ["PlannedPolicy", "EposPolicy", "PLAN_GENERATORS", "load_mset_plan_file", "write_mset_plan_file", "MsetPlanError",
           "MAX_PLAN_FILE_BYTES", "MAX_WAIT_S"]


class MsetPlanError(ValueError):
    """An M-SET waypoint plan file could not be read, or does not fit the mission."""


MAX_PLAN_FILE_BYTES = 4 * 2**20
"""Largest plan file read, in bytes: about 100,000 waypoints (M-SET's own files are 2 KB)."""
MAX_WAIT_S = 86_400.0
"""Longest hover time of one waypoint, in seconds (a day: no battery lasts an hour)."""


def _number(value: Any) -> bool:
    """Whether ``value`` is a real number of a numeric type (``True`` and ``'1'`` are not)."""
    return is_json_number(value)


def _waypoint(item: Any, where: str) -> Waypoint:
    """One ``[[x, y], wait_s]`` of a plan file, checked (``where`` names the drone and waypoint)."""
    if not (isinstance(item, (list, tuple)) and len(item) == 2 and isinstance(item[0], (list, tuple))
            and len(item[0]) == 2):
        raise MsetPlanError(f"{where}: expected [[x, y], wait_s], got {shown(item)}")
    (x, y), wait = item
    for name, value in (("x", x), ("y", y), ("wait", wait)):
        if not _number(value):
            raise MsetPlanError(f"{where}: {name} {shown(value)} is not a number (expected [[x, y], wait_s])")
    problem = _unfit(x, y, wait)
    if problem:
        raise MsetPlanError(f"{where}: {problem}")
    return Waypoint((float(x), float(y)), float(wait), None)


def _unfit(x: float, y: float, wait: float) -> str | None:
    """What a plan file cannot hold about a waypoint at ``(x, y)`` with hover time ``wait``
    (compared as given: an integer of 400 digits has no float), or None."""
    if not all(abs(v) <= MAX_COORD_M for v in (x, y)):  # also NaN
        return (f"the point ({shown(x, 24)}, {shown(y, 24)}) is not a finite coordinate within {MAX_COORD_M:g} m "
                f"of the origin")
    if not 0 <= wait <= MAX_WAIT_S:
        return f"wait {shown(wait, 24)} s must be a hover time with wait >= 0 and at most {MAX_WAIT_S:g} s"
    return None


def load_mset_plan_file(path: str | os.PathLike) -> list[list[Waypoint]]:
    """Read an M-SET plan file: one Python literal holding, per drone, a list of
    ``[[x, y], wait_s]`` waypoints (M-SET's start at a base, cells with hover times, back to the
    base).

    Returns per drone every waypoint of the file, in order (a start is flown as the first
    waypoint: the drone, already there, waits its wait), as points (``cell`` None): the file does
    not know the mission. A policy flying the file (``plans=path``) checks the waypoints against
    its mission at ``reset`` and makes each timed hover inside a cell that cell's waypoint
    (:func:`.execution.with_cells`).

    Raises:
        MsetPlanError: naming the file (and the drone and waypoint) for a file that is not a
            regular text file of at most :data:`MAX_PLAN_FILE_BYTES`, not such a literal, or has
            a coordinate or wait that is not an ``int`` or ``float`` (a string, a bool, a set),
            not finite, beyond :data:`~mset_env.missions.MAX_COORD_M` metres, or a wait outside
            ``[0, MAX_WAIT_S]``.
    """
    path = Path(path)
    text = read_text(path, MAX_PLAN_FILE_BYTES, "the plan file", MsetPlanError)
    try:
        data = ast.literal_eval(text)
    except ValueError as exc:  # "malformed node or string on line 3: <ast.Call object at 0x...>"
        line = re.search(r"on line (\d+)", str(exc))
        raise MsetPlanError(f"{path}{':' + line[1] if line else ''}: not a Python literal of waypoint lists (only "
                            "numbers, lists and tuples; a name or a call such as float('nan') is code, which is "
                            "never run)") from None
    except (SyntaxError, TypeError, MemoryError, RecursionError) as exc:
        reason = shown(str(exc) or type(exc).__name__, 120)
        raise MsetPlanError(f"{path}: not a Python literal of waypoint lists ({reason})") from None
    if not isinstance(data, (list, tuple)) or not data:
        raise MsetPlanError(f"{path}: expected a non-empty list with one waypoint list per drone")
    plans = []
    for i, drone in enumerate(data):
        if not isinstance(drone, (list, tuple)) or len(drone) < 2:
            raise MsetPlanError(f"{path}: drone {i}: expected a list of at least two [[x, y], wait] waypoints")
        plans.append([_waypoint(item, f"{path}: drone {i}, waypoint {k}") for k, item in enumerate(drone)])
    return plans


def write_mset_plan_file(path: str | os.PathLike, waypoints: list[list[Waypoint]]) -> None:
    """Write per drone its waypoints as an M-SET plan file, the inverse of
    :func:`load_mset_plan_file`: loading the file gives the same points and hover times (floats
    written to round-trip exactly; cells are not written, a policy finds them again from its
    mission). ``policy.plan_waypoints`` written this way flies as the policy flew it; M-SET's
    own tools also expect each list to begin at the drone's base (``Waypoint(start, 1.0)``).
    The file is written whole beside ``path`` and renamed over it (a link planted at the name is
    replaced, its target untouched).

    Raises ValueError for what the file cannot hold, which :func:`load_mset_plan_file` would
    refuse (no drone, a drone with fewer than two waypoints, a coordinate that is not finite or
    beyond :data:`~mset_env.missions.MAX_COORD_M`, a hover time outside ``[0, MAX_WAIT_S]``),
    naming the drone and the waypoint.
    """
    if not waypoints:
        raise ValueError("write_mset_plan_file: expected a waypoint list per drone, got none")
    drones = []
    for i, drone in enumerate(waypoints):
        if len(drone) < 2:
            raise ValueError(f"write_mset_plan_file: drone {i}: M-SET's plan files need at least two waypoints, "
                             f"got {len(drone)}")
        items = []
        for k, wp in enumerate(drone):
            x, y, wait = float(wp.xy[0]), float(wp.xy[1]), float(wp.hover_s)
            problem = _unfit(x, y, wait)
            if problem:
                raise ValueError(f"write_mset_plan_file: drone {i}, waypoint {k}: {problem}")
            items.append(f"[[{x!r}, {y!r}], {wait!r}]")
        drones.append("[" + ", ".join(items) + "]")
    with atomic_output(path) as tmp:
        tmp.write_text("[" + ", ".join(drones) + "]\n", encoding="utf-8")


def _outside(plans: list[list[Waypoint]], arena) -> tuple[int, int, tuple[float, float]] | None:
    """The first waypoint (drone, index, point) outside the arena ``(xmin, ymin, xmax, ymax)``."""
    xmin, ymin, xmax, ymax = arena
    for i, drone in enumerate(plans):
        for k, wp in enumerate(drone):
            x, y = wp.xy
            if not (xmin <= x <= xmax and ymin <= y <= ymax):
                return i, k, (x, y)
    return None


PLAN_GENERATORS = ("weighted", "mset")
"""Plan generators of :class:`PlannedPolicy`: ``weighted`` (the package's: requirement-weighted
random cell subsets, :mod:`~mset_env.baselines.plans`) and ``mset`` (M-SET's own,
:mod:`~mset_env.baselines.mset_plans`)."""


class PlannedPolicy(Policy):
    """Plans at reset, then flies each drone's waypoints with :meth:`velocity`.

    Args:
        n_plans: possible plans per drone (default: 16 for the ``weighted`` generator, M-SET's 8
            for ``mset``).
        iterations: I-EPOS iterations (default: 40, M-SET's 32 for ``mset``).
        plans: how the plans are made: ``"weighted"`` (the default: the package's generator, then
            I-EPOS with RSS on unit-length signals) or ``"mset"`` (M-SET's generator, then M-SET's
            selection: plan 0 for one drone, else I-EPOS with its MIS cost); or fly given plans
            instead of planning: a path of an M-SET plan file (write ``./mset`` for a file of that
            name), or per drone a list of :class:`Waypoint` (without the start; the final one
            should be the pad). A file's timed hovers inside a cell of the mission become that
            cell's waypoints, flown as planned ones (a given list is flown as it is, its cells as
            set). Waypoints outside the arena are refused at :meth:`reset`, naming the file, the
            drone, the waypoint and its coordinates.
        max_cells: most cells in one plan of the ``weighted`` generator.

    After :meth:`reset`, ``plan_waypoints`` holds per drone the waypoints planned (or given),
    before the method's own changes (:meth:`prepare`), such as
    :func:`write_mset_plan_file` writes and ``plans=`` flies again; ``waypoints`` what is flown.

    The ``weighted`` generator's plans come from the process-local plan cache
    (:func:`~mset_env.baselines.plans.cached_plans`): the methods flown on one map with one seed
    in one process generate its plans once.

    :meth:`planned_view` scores what was planned the way M-SET scores it (SPEC section 5.3, the
    planned view), beside the flown report.
    """

    name = "planned"
    selection = "epos"

    def __init__(self, n_plans: int | None = None, iterations: int | None = None, plans=None,
                 max_cells: int | None = None) -> None:
        generator = plans if isinstance(plans, str) and plans in PLAN_GENERATORS else None
        self.generator = generator or "weighted"
        self.given = None if generator else plans
        mset = self.generator == "mset"
        self.n_plans = (MSET_PLANS if mset else 16) if n_plans is None else n_plans
        self.iterations = (MSET_ITERATIONS if mset else 40) if iterations is None else iterations
        self.max_cells = max_cells

    # -------------------------------------------------------------- planning

    def reset(self, env, seed: int | None = None) -> None:
        start = env.unwrapped.mission_start()
        if start["action_mode"] != "velocity":
            raise ValueError(f"{self.name} flies in the 'velocity' action mode, the env uses {start['action_mode']!r}")
        if start.get("action_repeat", 1) != 1:
            raise ValueError(f"{self.name} acts at every world step; the env has action_repeat="
                             f"{start['action_repeat']}")
        self.start = start
        self.mission = start["mission"]
        self.agents = start["agents"]
        self.layout = start["layout"]
        self.preset = start["preset"]
        self.config = start["config"]
        self.dt = start["dt_s"]
        self.seed = 0 if seed is None else int(seed)
        self.plan_waypoints = self._waypoints()
        self.waypoints = [list(w) for w in self.plan_waypoints]
        self.followers = self._followers(self.waypoints)
        self.prepare()

    def _followers(self, waypoints: list[list[Waypoint]]) -> list[PlanFollower]:
        bounds = self.mission.cell_bounds()
        return [PlanFollower(w, bounds, self.dt, self.config.hover_speed_mps) for w in waypoints]

    def _waypoints(self) -> list[list[Waypoint]]:
        n = len(self.agents)
        if self.given is not None:
            return self._given_waypoints(n)
        if self.generator == "mset":
            return self._mset_waypoints(n)
        plan_set = cached_plans(self.mission, n, n_plans=self.n_plans, max_cells=self.max_cells,
                                preset=self.preset, starts=self.start["start_positions"],
                                battery_reserve=self.config.battery_reserve, seed=self.seed)
        if self.selection == "greedy":
            chosen = np.argmin(plan_set.costs, axis=1)
        else:
            result = solve(plan_set.plans, self.mission.required_s, cost="rss", scaling="unit-length",
                           iterations=self.iterations, seed=self.seed)
            chosen = result.selected
        self.plan_set, self.chosen = plan_set, chosen
        return [waypoints_for_route(self.mission, r.cells, r.hover_s, self.start["start_positions"][i])
                for i, r in enumerate(plan_set.routes[k][c] for k, c in enumerate(chosen))]

    def _mset_waypoints(self, n: int) -> list[list[Waypoint]]:
        """M-SET's plans and selection; each drone flies its route's cells with a hover (M-SET's
        drones skip a cell whose hover truncates to 0 s)."""
        plan_set = generate_mset_plans(self.mission, n, n_plans=self.n_plans, seed=self.seed)
        if self.selection == "greedy":
            chosen = np.argmin(plan_set.costs, axis=1)
        else:
            chosen = mset_selection(plan_set, self.mission.required_s, iterations=self.iterations)
        self.plan_set, self.chosen = plan_set, chosen
        starts = self.start["start_positions"]
        out = []
        for i, k in enumerate(chosen):
            route = plan_set.routes[i][int(k)]
            kept = [(c, h) for c, h in zip(route.cells, route.hover_s) if h > 0]
            out.append(waypoints_for_route(self.mission, [c for c, _ in kept], [h for _, h in kept], starts[i]))
        return out

    def planned_stops(self) -> list[list[list]]:
        """What is flown (after :meth:`prepare`), as M-SET's stops: the start, then each
        waypoint with its hover time."""
        starts = self.start["start_positions"]
        return [[[list(map(float, starts[i])), 0.0]] + [[list(wp.xy), float(wp.hover_s)] for wp in plan]
                for i, plan in enumerate(self.waypoints)]

    def planned_view(self, constants: MsetConstants = PAPER_ERA) -> dict[str, float]:
        """M-SET's scores of :meth:`planned_stops` (its planned view, at ``constants``): mismatch
        on waits at cell centres, its risk of collision, collisions and their types on the planned
        straight paths; keys ``planned_*``."""
        stops = self.planned_stops()
        stats = planned_stats(stops, constants)
        return {"planned_mismatch_pct": planned_mismatch_pct(self.mission, stops), "planned_risk": stats["risk"],
                "planned_collisions": stats["collisions"], "planned_cross": stats["cross"],
                "planned_parallel": stats["parallel"], "planned_destination_occupied": stats["destination_occupied"],
                "planned_hover_s": stats["hover_s"], "planned_distance_m": stats["flight_distance_m"]}

    def _given_waypoints(self, n: int) -> list[list[Waypoint]]:
        """The given plans, checked against the mission; a file's timed hovers get their cells."""
        from_file = isinstance(self.given, (str, os.PathLike))
        plans = load_mset_plan_file(self.given) if from_file else [list(p) for p in self.given]
        where, error = (str(self.given), MsetPlanError) if from_file else ("the given plans", ValueError)
        if len(plans) != n:
            raise error(f"{where}: the plans are for {len(plans)} drones, the environment has {n}")
        bad = _outside(plans, self.mission.arena)
        if bad is not None:
            (i, k, (x, y)), (x0, y0, x1, y1) = bad, self.mission.arena
            raise error(f"{where}: drone {i}, waypoint {k}: ({x}, {y}) lies outside the arena of mission "
                        f"{self.mission.name!r} (x in [{x0}, {x1}], y in [{y0}, {y1}])")
        if not from_file:
            return plans
        bounds = self.mission.cell_bounds()
        return [with_cells(p, bounds) for p in plans]

    def prepare(self) -> None:
        """Hook for methods that post-process the plans (scheduling)."""

    # -------------------------------------------------------------- flying

    def act(self, observations: dict[str, np.ndarray]) -> dict[str, Any]:
        agents = list(observations)
        idx = [self.agents.index(a) for a in agents]
        state = self.layout.decode(np.stack([observations[a] for a in agents]))
        speed = np.linalg.norm(state["velocity"], axis=1)
        goals = np.zeros((len(agents), 2))
        for row, i in enumerate(idx):
            f = self.followers[i]
            f.update(state["position"][row], float(speed[row]))
            goals[row] = f.goal
        velocity = self.velocity(np.asarray(idx), state, goals)
        vmax = self.preset.max_speed_mps
        actions = velocity / vmax
        norm = np.linalg.norm(actions, axis=1, keepdims=True)
        actions = np.where(norm > 1.0, actions / np.maximum(norm, 1e-12), actions)
        return {a: actions[r].astype(np.float32) for r, a in enumerate(agents)}

    def velocity(self, idx: np.ndarray, state: dict, goals: np.ndarray) -> np.ndarray:
        """Straight flight to the goals at cruise speed, stopping on them."""
        delta = goals - state["position"]
        dist = np.linalg.norm(delta, axis=1)
        speed = approach_speed(dist, self.preset.cruise_speed_mps, self.preset.accel_limit_mps2, self.dt)
        return delta * np.divide(speed, dist, out=np.zeros_like(dist), where=dist > 1e-9)[:, None]


class EposPolicy(PlannedPolicy):
    """EPOS: I-EPOS plan selection flown straight, without collision avoidance."""

    name = "epos"
