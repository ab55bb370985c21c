"""Missions: the arena, the cells with their sensing requirements, the bases and static obstacles.

A :class:`Mission` is plain data (NumPy arrays, SI units). It is built in (:func:`testbed`),
generated (:func:`grid`; :func:`mset_random`, M-SET's random maps), or loaded
(:func:`load_mset_csv`, :func:`load_pneuma`). Every loader validates its input at the boundary and
raises :class:`MissionError` naming the file, the line and the problem; it reads only a regular
file of at most :data:`MAX_MISSION_BYTES` (a mission CSV) or :data:`MAX_PNEUMA_BYTES` (a pNEUMA
file), never a pipe or a device.

Coordinates are metres in the horizontal plane; ``x`` to the right, ``y`` up. Cells are
axis-aligned rectangles given by their centre and size.

Geometry rules. Every built, generated or loaded mission also obeys these (a :class:`Mission`
made by hand is only checked for consistency); the *pitch* along an axis is the spacing of the
cell centres along it (at least the cell size):

- a cell is at least a drone wide along each axis (:data:`MIN_CELL_M`, the Crazyflie 2.1
  preset's diameter);
- when the cell size is inferred from a file laid out as a grid (cells share rows or columns), the
  distinct centre coordinates along each axis are evenly spaced (all gaps within
  :data:`PITCH_RTOL` of the smallest); other grid layouts need an explicit size;
- a file of scattered points (no two cells share an x or a y, as M-SET's pNEUMA area centres)
  gets square cells of side ``d / sqrt(2)``, ``d`` the smallest distance between two centres (so
  that no two cells overlap), which needs ``d`` at least :data:`SCATTER_MIN_RATIO` times the median
  nearest-neighbour distance (one point squeezed next to another would shrink every cell) and at
  most :data:`SCATTER_MAX_CELLS` points; its pitch is the cell side;
- every base lies within :data:`BASE_REACH_PITCHES` pitches of the rectangle that encloses the
  cells, along each axis, so that the walls enclose the mission and not a far-away base.
"""

from __future__ import annotations

import csv
import io
import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Sequence

import numpy as np

from .sim.energy import CRAZYFLIE_2_1
from .files import parse_decimal, read_bounded, read_text
from .sim.checks import did_you_mean
from .sim.geometry import first_overlap

__all__ = [
    "MissionError",
    "MIN_CELL_M",
    "PITCH_RTOL",
    "BASE_REACH_PITCHES",
    "SCATTER_MIN_RATIO",
    "MAX_CELLS",
    "MAX_COORD_M",
    "MAX_REQUIREMENT",
    "MAX_CELL_ASPECT",
    "SCATTER_MAX_CELLS",
    "MAX_MISSION_BYTES",
    "MAX_PNEUMA_BYTES",
    "Mission",
    "testbed",
    "grid",
    "mset_random",
    "load_mset_csv",
    "load_pneuma",
    "pneuma_counts",
    "is_generated",
    "resolve_mission",
    "GRID_FIELDS",
]

GRID_FIELDS = ("regular", "gaussian", "random", "traffic")

MIN_CELL_M = 2 * CRAZYFLIE_2_1.radius_m
"""Smallest cell width and height in metres: a drone's diameter (the Crazyflie 2.1 preset's)."""
PITCH_RTOL = 0.05
"""Relative spread allowed between the gaps of centre coordinates when the cell size is inferred."""
BASE_REACH_PITCHES = 3.0
"""How far outside the cells' enclosing rectangle a base may lie, in pitches along each axis."""
MAX_CELLS = 100_000
"""Cells a mission may have (loaded or generated): every drone observes every cell."""
MAX_COORD_M = 1e6
"""Largest coordinate magnitude of a cell or base, in metres (1,000 km)."""
MAX_REQUIREMENT = 1e9
"""Largest requirement of one cell (in the file's units)."""
MAX_CELL_ASPECT = 10.0
"""An inferred cell may be at most this many times longer than it is wide (else pass cell_size)."""
SCATTER_MIN_RATIO = 0.5
"""Scattered points: the smallest nearest-neighbour distance over the median one, at least."""
SCATTER_MAX_CELLS = 5000
"""Scattered points: more than this many need an explicit cell size (their distances are O(M^2))."""
MAX_MISSION_BYTES = 32 * 2**20
"""Largest mission CSV read, in bytes: :data:`MAX_CELLS` rows of up to 300 characters."""
MAX_PNEUMA_BYTES = 2 * 2**30
"""Largest raw pNEUMA file read, in bytes (read whole: about as much memory). One drone's
half-hour recording, the dataset's unit, is a few hundred MB."""

# The lab's 2x3 screen (SPEC 3.1, M-SET's testbed.csv).
_TESTBED_PITCH = (0.5533, 0.47)
_TESTBED_CENTRES = (
    (-0.5533, -0.235),
    (0.0, -0.235),
    (0.5533, -0.235),
    (-0.5533, 0.235),
    (0.0, 0.235),
    (0.5533, 0.235),
)
_TESTBED_REQUIREMENTS = (5.0, 9.0, 4.0, 5.0, 4.0, 8.0)
_TESTBED_BASES = ((-0.8299, -0.47), (0.8299, -0.47), (0.8299, 0.47), (-0.8299, 0.47))
_TESTBED_ARENA = (-1.1, -0.75, 1.1, 0.75)


class MissionError(ValueError):
    """A mission could not be built or loaded; the message names the source, line and problem."""


@dataclass(frozen=True, eq=False)
class Mission:
    """Everything a swarm needs to know about a sensing mission.

    Attributes:
        name: A short label used in reports and file names.
        cell_centres: ``(M, 2)`` cell centres in metres.
        cell_sizes: ``(M, 2)`` cell width and height in metres.
        requirements: ``(M,)`` sensing requirement per cell, in requirement units (>= 0).
        bases: ``(B, 2)`` base (start and landing station) positions in metres.
        arena: ``(xmin, ymin, xmax, ymax)`` of the walls in metres.
        obstacles: static obstacles, each a ``(K, 2)`` convex polygon in metres.
        seconds_per_unit: hover seconds that satisfy one requirement unit.
        time_limit_s: default episode length in seconds.
    """

    name: str
    cell_centres: np.ndarray
    cell_sizes: np.ndarray
    requirements: np.ndarray
    bases: np.ndarray
    arena: tuple[float, float, float, float]
    obstacles: tuple[np.ndarray, ...] = ()
    seconds_per_unit: float = 1.0
    time_limit_s: float = 0.0
    source: str = field(default="", repr=False)

    def __post_init__(self) -> None:
        centres = np.asarray(self.cell_centres, dtype=np.float64).reshape(-1, 2)
        sizes = np.broadcast_to(np.asarray(self.cell_sizes, dtype=np.float64), centres.shape).copy()
        req = np.asarray(self.requirements, dtype=np.float64).reshape(-1)
        bases = np.asarray(self.bases, dtype=np.float64).reshape(-1, 2)
        obstacles = tuple(np.asarray(o, dtype=np.float64).reshape(-1, 2) for o in self.obstacles)
        where = self.source or self.name
        if len(centres) == 0:
            raise MissionError(f"{where}: the mission has no cell")
        if len(bases) == 0:
            raise MissionError(f"{where}: the mission has no base")
        if len(req) != len(centres):
            raise MissionError(f"{where}: {len(req)} requirements for {len(centres)} cells")
        for name, arr in (("cell centre", centres), ("cell size", sizes), ("requirement", req),
                          ("base", bases)):
            if not np.all(np.isfinite(arr)):
                raise MissionError(f"{where}: a {name} is not finite")
        if np.any(req < 0):
            raise MissionError(f"{where}: requirement {req[req < 0][0]:g} is negative")
        if np.any(sizes <= 0):
            raise MissionError(f"{where}: cell sizes must be positive")
        if self.seconds_per_unit <= 0:
            raise MissionError(f"{where}: seconds_per_unit must be positive")
        xmin, ymin, xmax, ymax = (float(v) for v in self.arena)
        if not (xmin < xmax and ymin < ymax):
            raise MissionError(f"{where}: arena {self.arena} is empty")
        overlap = first_overlap(centres, sizes)
        if overlap is not None:
            i, j = overlap
            raise MissionError(f"{where}: cells {i} and {j} overlap")
        inside = (bases[:, 0] >= xmin) & (bases[:, 0] <= xmax) & (bases[:, 1] >= ymin) & (bases[:, 1] <= ymax)
        if not inside.all():
            raise MissionError(f"{where}: base {int(np.argmin(inside))} lies outside the arena")
        for arr in (centres, sizes, req, bases, *obstacles):
            arr.setflags(write=False)
        object.__setattr__(self, "cell_centres", centres)
        object.__setattr__(self, "cell_sizes", sizes)
        object.__setattr__(self, "requirements", req)
        object.__setattr__(self, "bases", bases)
        object.__setattr__(self, "obstacles", obstacles)
        object.__setattr__(self, "arena", (xmin, ymin, xmax, ymax))
        if self.time_limit_s <= 0:
            object.__setattr__(self, "time_limit_s", _default_time_limit(self))

    @property
    def n_cells(self) -> int:
        return len(self.cell_centres)

    @property
    def n_bases(self) -> int:
        return len(self.bases)

    @property
    def required_s(self) -> np.ndarray:
        """``(M,)`` hover seconds each cell requires."""
        return self.requirements * self.seconds_per_unit

    def cell_bounds(self) -> np.ndarray:
        """``(M, 4)`` rows of ``xmin, ymin, xmax, ymax`` per cell."""
        half = self.cell_sizes / 2
        return np.hstack([self.cell_centres - half, self.cell_centres + half])

    def with_requirements(self, requirements: Sequence[float], name: str | None = None) -> "Mission":
        """The same geometry with other requirements."""
        return replace(self, requirements=np.asarray(requirements, dtype=np.float64),
                       name=name or self.name, time_limit_s=0.0)


def _default_time_limit(m: Mission) -> float:
    """Generous episode length: hover all requirements once plus ten crossings of the arena's
    diagonal (room for detours and for the long waits of scheduling avoidance).

    Flight time is counted at the Crazyflie's 0.1 m/s cruise speed, the slowest preset; faster
    drones simply finish early.
    """
    xmin, ymin, xmax, ymax = m.arena
    crossing_s = math.hypot(xmax - xmin, ymax - ymin) / 0.1
    return float(math.ceil(float(m.required_s.sum()) + 10 * crossing_s))


def testbed(seed: int | None = None, requirements: Sequence[float] | None = None,
            *, low: int = 1, high: int = 10) -> Mission:
    """The lab's 2x3 screen (0.5533 x 0.47 m cells) with four corner bases.

    Args:
        seed: when given, requirements are random integers in ``[low, high]`` drawn with this seed
            (M-SET's experiments use 1..10); this is how the benchmark's seeded maps are made.
        requirements: six explicit requirements (overrides ``seed``), e.g. a pNEUMA area mapped onto
            the screen with :func:`pneuma_counts`.
    """
    if requirements is not None:
        req = np.asarray(requirements, dtype=np.float64)
        if req.shape != (6,):
            raise MissionError(f"testbed: needs 6 requirements, got shape {req.shape}")
        name = "testbed-custom"
    elif seed is not None:
        req = np.random.default_rng(seed).integers(low, high + 1, size=6).astype(np.float64)
        name = f"testbed-s{seed}"
    else:
        req = np.asarray(_TESTBED_REQUIREMENTS)
        name = "testbed"
    return _checked(Mission(name=name, cell_centres=np.asarray(_TESTBED_CENTRES),
                            cell_sizes=np.asarray(_TESTBED_PITCH), requirements=req,
                            bases=np.asarray(_TESTBED_BASES), arena=_TESTBED_ARENA))


def grid(rows: int, cols: int, field: str = "random", *, seed: int = 0, cell_size_m: float = 0.5,
         n_bases: int = 4, max_requirement: float = 10.0, border_m: float | None = None) -> Mission:
    """A generated ``rows x cols`` grid of square cells with bases on the border.

    Args:
        field: the requirement field, one of ``regular`` (all cells ``max_requirement / 2``),
            ``gaussian`` (one hot spot at a random position), ``random`` (integers
            ``1..max_requirement``) or ``traffic`` (hot spots along a few random "roads").
        seed: seeds the field and nothing else; the same seed gives the same mission.
        n_bases: bases spread evenly along the border ring, starting at the corners.
        border_m: distance between the grid and the walls (default: one cell).
    """
    if rows < 1 or cols < 1:
        raise MissionError(f"grid: rows and cols must be >= 1, got {rows}x{cols}")
    if rows * cols > MAX_CELLS:
        raise MissionError(f"grid: {rows}x{cols} is {rows * cols} cells, more than the {MAX_CELLS} a mission may have")
    if field not in GRID_FIELDS:
        raise MissionError(f"grid: unknown field {field!r}; choose one of {', '.join(GRID_FIELDS)}")
    if n_bases < 1:
        raise MissionError("grid: n_bases must be >= 1")
    rng = np.random.default_rng(seed)
    cs = float(cell_size_m)
    centres, bases, arena = _lattice(rows, cols, cs, n_bases, cs if border_m is None else float(border_m))
    xs, ys = centres[:cols, 0], centres[::cols, 1]
    u = np.column_stack([(centres[:, 0] - xs[0]) / max(xs[-1] - xs[0], cs),
                         (centres[:, 1] - ys[0]) / max(ys[-1] - ys[0], cs)])
    req = _requirement_field(field, u, rows, cols, rng, max_requirement)
    return _checked(Mission(name=f"grid{rows}x{cols}-{field}-s{seed}", cell_centres=centres,
                            cell_sizes=np.asarray((cs, cs)), requirements=req, bases=bases, arena=arena))


def mset_random(rows: int, cols: int, *, seed: int = 0, wall_margin_m: float = 0.5) -> Mission:
    """M-SET's random maps (its ``create_new_random_sensing_mission``): ``rows x cols`` cells of
    1 m centred at the integer points ``(i, j)``, ``i = 1..rows`` along x and ``j = 1..cols``
    along y (M-SET's ``size_n x size_m``), requirements uniform integers 1..10 drawn with ``seed``,
    and M-SET's 16 bases on the ring ``[0, rows + 1] x [0, cols + 1]``: its four corners and the
    points at 1/4, 1/2 and 3/4 of each edge. The walls lie ``wall_margin_m`` beyond the ring.

    The family is M-SET's, not its files: the requirements come from NumPy's generator, not from
    Python's ``random`` as in M-SET.
    """
    if rows < 1 or cols < 1:
        raise MissionError(f"mset-random: rows and cols must be >= 1, got {rows}x{cols}")
    if rows * cols > MAX_CELLS:
        raise MissionError(f"mset-random: {rows}x{cols} is {rows * cols} cells, more than the {MAX_CELLS} "
                           f"a mission may have")
    i, j = np.meshgrid(np.arange(1, rows + 1), np.arange(1, cols + 1), indexing="ij")
    centres = np.column_stack([i.ravel(), j.ravel()]).astype(np.float64)  # M-SET's cell order
    req = np.random.default_rng(seed).integers(1, 11, size=rows * cols).astype(np.float64)
    x1, y1 = rows + 1.0, cols + 1.0
    corners = [(0, 0), (x1, 0), (0, y1), (x1, y1)]
    edges = [p for t in (0.5, 0.75, 0.25) for p in ((x1 * t, 0), (0, y1 * t), (x1, y1 * t), (x1 * t, y1))]
    bases = np.asarray(corners + edges, dtype=np.float64)
    m = wall_margin_m
    return _checked(Mission(name=f"mset-random{rows}x{cols}-s{seed}", cell_centres=centres,
                            cell_sizes=np.asarray((1.0, 1.0)), requirements=req, bases=bases,
                            arena=(-m, -m, x1 + m, y1 + m)))


def _lattice(rows: int, cols: int, cs: float, n_bases: int, border: float):
    """Centres ``(rows * cols, 2)`` of a grid centred on the origin (row-major, row 0 lowest),
    ``n_bases`` bases on a ring half-way between the grid and the walls, and the walls ``border``
    metres beyond the grid."""
    xs = (np.arange(cols) - (cols - 1) / 2) * cs
    ys = (np.arange(rows) - (rows - 1) / 2) * cs
    gx, gy = np.meshgrid(xs, ys)
    centres = np.column_stack([gx.ravel(), gy.ravel()])
    half_w, half_h = cols * cs / 2, rows * cs / 2
    bases = _border_ring_points(half_w + border / 2, half_h + border / 2, n_bases)
    arena = (-half_w - border, -half_h - border, half_w + border, half_h + border)
    return centres, bases, arena


def _requirement_field(kind: str, u: np.ndarray, rows: int, cols: int, rng: np.random.Generator,
                       top: float) -> np.ndarray:
    m = len(u)
    if kind == "regular":
        return np.full(m, top / 2)
    if kind == "random":
        return rng.integers(1, int(top) + 1, size=m).astype(np.float64)
    if kind == "gaussian":
        centre = rng.uniform(0, 1, size=2)
        width = rng.uniform(0.2, 0.4)
        d2 = ((u - centre) ** 2).sum(axis=1)
        return np.round(1 + (top - 1) * np.exp(-d2 / (2 * width**2)), 3)
    # traffic: a few roads (horizontal or vertical lines) with hot spots along them
    value = np.zeros(m)
    for _ in range(max(2, (rows + cols) // 4)):
        horizontal = rng.random() < 0.5
        pos = rng.uniform(0, 1)
        across = u[:, 1] if horizontal else u[:, 0]
        along = u[:, 0] if horizontal else u[:, 1]
        road = np.exp(-((across - pos) ** 2) / (2 * 0.08**2))
        spots = rng.uniform(0, 1, size=2)
        bumps = sum(np.exp(-((along - s) ** 2) / (2 * 0.15**2)) for s in spots)
        value += road * (0.4 + bumps)
    return np.round(1 + (top - 1) * value / value.max(), 3)


def _border_ring_points(half_w: float, half_h: float, n: int) -> np.ndarray:
    """``n`` points on the rectangle ``[-half_w, half_w] x [-half_h, half_h]``, corners first."""
    corners = np.array([(-half_w, -half_h), (half_w, -half_h), (half_w, half_h), (-half_w, half_h)])
    if n <= 4:
        return corners[:n].copy()
    perimeter = 4 * (half_w + half_h)
    extra = n - 4
    # Fill edges in proportion to their length, at evenly spaced positions.
    pts = [*corners]
    edges = [(corners[i], corners[(i + 1) % 4]) for i in range(4)]
    lengths = np.array([np.linalg.norm(b - a) for a, b in edges])
    share = np.floor(extra * lengths / perimeter).astype(int)
    share[: extra - share.sum()] += 1
    for (a, b), k in zip(edges, share):
        for t in np.arange(1, k + 1) / (k + 1):
            pts.append(a + t * (b - a))
    return np.asarray(pts)


# ----------------------------------------------------------------------------- geometry rules


def _checked(m: Mission, *, inferred: bool = False, cell_ids: Sequence[int] | None = None,
             cell_lines: Sequence[int] | None = None, base_ids: Sequence[int] | None = None,
             base_lines: Sequence[int] | None = None) -> Mission:
    """``m`` if it obeys the geometry rules of the module docstring, else a :class:`MissionError`.

    Args:
        inferred: the cell size was inferred from the spacing of the centres (not given).
        cell_ids, cell_lines: per cell, the id and the line of the file it came from (when loaded).
        base_ids, base_lines: the same per base.
    """
    where = m.source or m.name

    def at(lines, i):
        return f"{where}:{lines[i]}" if lines is not None else where

    def cell(i):
        return f"cell {cell_ids[i] if cell_ids is not None else i}"

    def line(i):
        return f" (line {cell_lines[i]})" if cell_lines is not None else ""

    axes = [_axis_gaps(m.cell_centres[:, axis]) for axis in range(2)]
    if inferred:
        for name, (gaps, first), size in zip("xy", axes, m.cell_sizes[0]):
            if len(gaps) and size < MIN_CELL_M:
                k = int(np.argmin(gaps))
                a, b = first[k], first[k + 1]
                raise MissionError(f"{at(cell_lines, b)}: {cell(b)} is {gaps[k]:g} m from {cell(a)}{line(a)} "
                                   f"along {name}, so the inferred cell size "
                                   f"{m.cell_sizes[0, 0]:g} x {m.cell_sizes[0, 1]:g} m is smaller than a "
                                   f"drone ({MIN_CELL_M:g} m): cells must be at least a drone wide; move "
                                   f"the cells apart or pass cell_size")
        for name, (gaps, first) in zip("xy", axes):
            if len(gaps) and gaps.max() > gaps.min() * (1 + PITCH_RTOL):
                wide, narrow = int(np.argmax(gaps)), int(np.argmin(gaps))
                a, b, c, d = first[wide], first[wide + 1], first[narrow], first[narrow + 1]
                raise MissionError(
                    f"{at(cell_lines, b)}: cell centres are unevenly spaced along {name}: {cell(b)} is "
                    f"{gaps[wide]:g} m from {cell(a)}{line(a)}, but {cell(d)}{line(d)} is "
                    f"{gaps[narrow]:g} m from {cell(c)}{line(c)}; the cell size is inferred only "
                    f"when the gaps agree within {PITCH_RTOL:.0%}; pass cell_size for other layouts")
    small = np.flatnonzero((m.cell_sizes < MIN_CELL_M).any(axis=1))
    if len(small):
        i = int(small[0])
        what = "cells are" if np.all(m.cell_sizes == m.cell_sizes[0]) else f"{cell(i)} is"
        raise MissionError(f"{where}: {what} {m.cell_sizes[i, 0]:g} x {m.cell_sizes[i, 1]:g} m, "
                           f"smaller than a drone ({MIN_CELL_M:g} m); cells must be at least a drone wide")
    # An axis with a single coordinate takes the other axis' spacing, as cell size inference does.
    spacing = [float(gaps.min()) if len(gaps) else 0.0 for gaps, _ in axes]
    pitch = np.maximum(m.cell_sizes.max(axis=0), [spacing[0] or spacing[1], spacing[1] or spacing[0]])
    bounds = m.cell_bounds()
    beyond = np.maximum(np.maximum(bounds[:, :2].min(axis=0) - m.bases, m.bases - bounds[:, 2:].max(axis=0)), 0)
    reach = beyond / pitch
    if reach.max() > BASE_REACH_PITCHES:
        i, axis = (int(v) for v in np.unravel_index(np.argmax(reach), reach.shape))
        x, y = m.bases[i]
        raise MissionError(f"{at(base_lines, i)}: base {base_ids[i] if base_ids is not None else i} at "
                           f"({x:g}, {y:g}) is {beyond[i, axis]:g} m beyond the cells along {'xy'[axis]}, "
                           f"{reach[i, axis]:.3g} pitches of {pitch[axis]:g} m; bases must lie within "
                           f"{BASE_REACH_PITCHES:g} pitches of the cells")
    return m


def _axis_gaps(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gaps ``(K - 1,)`` between the K distinct sorted coordinates (to 1e-9 m) of cell centres
    along one axis, and ``(K,)`` the index of the first cell at each coordinate."""
    distinct, first = np.unique(np.round(values, 9), return_index=True)
    return np.diff(distinct), first


# ----------------------------------------------------------------------------- M-SET CSV


def load_mset_csv(path: str | os.PathLike, *, cell_size: Sequence[float] | float | None = None,
                  margin_m: float | None = None, name: str | None = None,
                  seconds_per_unit: float = 1.0) -> Mission:
    """Load an M-SET mission file (``type,id,x,y,z,value`` with SENSE and BASE rows).

    Args:
        cell_size: cell width and height in metres; by default inferred as the spacing of the cell
            centres along each axis (a single row or column uses the other axis' pitch), which
            needs evenly spaced centres; give it for other layouts.
        margin_m: distance from the outermost cells and bases to the walls (default: half a cell
            beyond the cells and 0.25 m beyond the bases, whichever is further out).

    Raises:
        MissionError: naming the file, the line and the problem, also when the geometry breaks a
            rule of the module docstring (cells narrower than a drone, unevenly spaced centres
            without an explicit cell size, a base far from the cells).
    """
    path = Path(path)
    src = str(path)
    if margin_m is not None and not (math.isfinite(margin_m) and margin_m >= 0):
        raise MissionError(f"{src}: margin_m {margin_m!r} must be a finite distance >= 0")
    text = read_text(path, MAX_MISSION_BYTES, "the mission file", MissionError, encoding="utf-8-sig")
    lines = text.splitlines()
    rows = csv.reader(lines, skipinitialspace=True)  # lazily: a list of rows would triple the memory
    first = next(((i, r) for i, r in enumerate(rows) if any(c.strip() for c in r)), None)
    if first is None:
        raise MissionError(f"{src}: the file is empty")
    header_no, header = first[0], [c.strip().lower() for c in first[1]]
    required = ("type", "id", "x", "y", "value")
    missing = [c for c in required if c not in header]
    if missing:
        raise MissionError(f"{src}:{header_no + 1}: missing column(s) {', '.join(missing)} "
                           f"(expected type,id,x,y,z,value)")
    repeated = sorted({c for c in header if c and header.count(c) > 1})
    if repeated:
        raise MissionError(f"{src}:{header_no + 1}: column {repeated[0]!r} appears {header.count(repeated[0])} times "
                           f"in the header")
    col = {c: header.index(c) for c in header}
    k_type, k_id, k_x, k_y, k_value = (col[c] for c in required)
    cells: dict[int, tuple[float, float, float]] = {}
    bases: dict[int, tuple[float, float]] = {}
    cell_lines: dict[int, int] = {}
    base_lines: dict[int, int] = {}
    for i, row in enumerate(rows, start=header_no + 1):
        lineno = i + 1
        if not "".join(row).strip():
            continue
        if len(row) < len(header):
            raise MissionError(f"{src}:{lineno}: {len(row)} fields, expected {len(header)}")
        kind = row[k_type].strip().upper()
        # float() ignores surrounding spaces itself; the field parsers run (and name the problem)
        # only when a field is not a plain finite number.
        try:
            number = float(row[k_id])
            x, y, value = float(row[k_x]), float(row[k_y]), float(row[k_value])
            fields = row[k_id] + row[k_x] + row[k_y] + row[k_value]
            plain = (number == int(number) and math.isfinite(x + y + value) and fields.isascii()
                     and "_" not in fields)  # float() also takes "1_000" and non-ASCII digits
        except (ValueError, OverflowError):
            plain = False
        if plain:
            ident = int(number)
        else:
            ident = _parse_int(row[k_id].strip(), src, lineno, "id")
            x = _parse_float(row[k_x].strip(), src, lineno, "x")
            y = _parse_float(row[k_y].strip(), src, lineno, "y")
            value = _parse_float(row[k_value].strip(), src, lineno, "value")
        if kind == "SENSE":
            if value < 0:
                raise MissionError(f"{src}:{lineno}: value {value:g} is negative")
            if ident in cells:
                raise MissionError(f"{src}:{lineno}: duplicate cell id {ident} "
                                   f"(first on line {cell_lines[ident]})")
            cells[ident] = (x, y, value)
            cell_lines[ident] = lineno
        elif kind == "BASE":
            if ident in bases:
                raise MissionError(f"{src}:{lineno}: duplicate base id {ident} "
                                   f"(first on line {base_lines[ident]})")
            bases[ident] = (x, y)
            base_lines[ident] = lineno
        else:
            raise MissionError(f"{src}:{lineno}: unknown type {row[k_type].strip()!r} "
                               f"(expected SENSE or BASE)")
    if not cells:
        raise MissionError(f"{src}: no cell (no SENSE row)")
    if not bases:
        raise MissionError(f"{src}: no base (no BASE row)")
    ids, base_ids = sorted(cells), sorted(bases)
    if len(ids) > MAX_CELLS:
        raise MissionError(f"{src}: {len(ids)} cells, more than the {MAX_CELLS} a mission may have")
    centres = np.array([cells[k][:2] for k in ids])
    req = np.array([cells[k][2] for k in ids])
    base_xy = np.array([bases[k] for k in base_ids])
    for what, points, keys, where in (("cell", centres, ids, cell_lines), ("base", base_xy, base_ids, base_lines)):
        far = np.flatnonzero(np.abs(points).max(axis=1) > MAX_COORD_M)
        if len(far):
            k = keys[int(far[0])]
            raise MissionError(f"{src}:{where[k]}: {what} {k} at ({points[far[0], 0]:g}, {points[far[0], 1]:g}) lies "
                               f"beyond {MAX_COORD_M:g} m of the origin")
    big = np.flatnonzero(req > MAX_REQUIREMENT)
    if len(big):
        k = ids[int(big[0])]
        raise MissionError(f"{src}:{cell_lines[k]}: value {req[big[0]]:g} of cell {k} is above {MAX_REQUIREMENT:g}")
    if not req.any():
        raise MissionError(f"{src}: every requirement is 0: the mission has nothing to sense")
    _, first, inverse = np.unique(np.round(centres, 9), axis=0, return_index=True, return_inverse=True)
    dup = np.flatnonzero(first[inverse.ravel()] != np.arange(len(ids)))
    if len(dup):
        a, b = ids[first[inverse.ravel()[dup[0]]]], ids[dup[0]]
        raise MissionError(f"{src}:{cell_lines[b]}: cell {b} overlaps cell {a} "
                           f"(line {cell_lines[a]}): same centre")
    scattered = cell_size is None and _is_scattered(centres)
    size = _scattered_cell_size(centres, src, ids, cell_lines) if scattered else _cell_size(centres, cell_size, src)
    overlap = first_overlap(centres, np.broadcast_to(size, centres.shape))
    if overlap is not None:
        a, b = ids[overlap[0]], ids[overlap[1]]
        raise MissionError(f"{src}:{cell_lines[b]}: cell {b} overlaps cell {a} "
                           f"(line {cell_lines[a]}) with cell size {size[0]:g} x {size[1]:g} m")
    arena = _arena_around(centres, size, base_xy, margin_m)
    mission = Mission(name=name or path.stem, cell_centres=centres, cell_sizes=size,
                      requirements=req, bases=base_xy, arena=arena, source=src,
                      seconds_per_unit=seconds_per_unit)
    mission = _checked(mission, inferred=cell_size is None and not scattered, cell_ids=ids,
                       cell_lines=[cell_lines[k] for k in ids], base_ids=base_ids,
                       base_lines=[base_lines[k] for k in base_ids])
    if cell_size is None and size.max() > MAX_CELL_ASPECT * size.min():
        raise MissionError(f"{src}: the inferred cells would be {size[0]:g} x {size[1]:g} m, more than "
                           f"{MAX_CELL_ASPECT:g} times longer than wide; pass cell_size")
    return mission


def _parse_float(text: str, src: str, lineno: int, what: str) -> float:
    try:
        value = parse_decimal(text)
    except ValueError:
        raise MissionError(f"{src}:{lineno}: {what} {text!r} is not a number") from None
    if not math.isfinite(value):
        raise MissionError(f"{src}:{lineno}: {what} {text!r} is not finite")
    return value


def _parse_int(text: str, src: str, lineno: int, what: str) -> int:
    value = _parse_float(text, src, lineno, what)
    if value != int(value):
        raise MissionError(f"{src}:{lineno}: {what} {text!r} is not an integer")
    return int(value)


def _cell_size(centres: np.ndarray, explicit, src: str) -> np.ndarray:
    if explicit is not None:
        size = np.broadcast_to(np.asarray(explicit, dtype=np.float64), (2,)).copy()
        if not np.all(np.isfinite(size)) or np.any(size <= 0):
            raise MissionError(f"{src}: cell_size {explicit!r} must be positive")
        return size
    pitch = []
    for axis in range(2):
        gaps, _ = _axis_gaps(centres[:, axis])
        pitch.append(float(gaps.min()) if len(gaps) else math.nan)
    if all(math.isnan(p) for p in pitch):
        raise MissionError(f"{src}: cannot infer the cell size from a single cell; pass cell_size")
    pitch = [p if not math.isnan(p) else q for p, q in (pitch, pitch[::-1])]
    return np.asarray(pitch)


def _is_scattered(centres: np.ndarray) -> bool:
    """Whether no two of (at least two) centres share an x or a y coordinate (to 1e-9 m)."""
    m = len(centres)
    return m >= 2 and all(len(np.unique(np.round(centres[:, axis], 9))) == m for axis in range(2))


def _scattered_cell_size(centres: np.ndarray, src: str, ids: list, lines: dict) -> np.ndarray:
    """Square cells for scattered points (see the module docstring), or a MissionError."""
    m = len(centres)
    if m > SCATTER_MAX_CELLS:
        raise MissionError(f"{src}: {m} scattered cell centres (no two share a row or column); more than "
                           f"{SCATTER_MAX_CELLS} need an explicit cell_size")
    nearest = np.empty(m)
    partner = np.empty(m, dtype=np.int64)
    for start in range(0, m, 256):  # O(256 M) memory at a time
        block = centres[start:start + 256]
        d = np.hypot(block[:, None, 0] - centres[None, :, 0], block[:, None, 1] - centres[None, :, 1])
        d[np.arange(len(block)), np.arange(start, start + len(block))] = np.inf
        partner[start:start + len(block)] = d.argmin(axis=1)
        nearest[start:start + len(block)] = d.min(axis=1)
    i = int(np.argmin(nearest))
    j = int(partner[i])
    median = float(np.median(nearest))
    if nearest[i] < SCATTER_MIN_RATIO * median:
        a, b = sorted((i, j), key=lambda k: lines[ids[k]])
        raise MissionError(f"{src}:{lines[ids[b]]}: cell {ids[b]} is {nearest[i]:g} m from cell {ids[a]} (line "
                           f"{lines[ids[a]]}), under {SCATTER_MIN_RATIO:g} x the median nearest-neighbour "
                           f"distance {median:g} m of these scattered centres; it would shrink every cell to "
                           f"{nearest[i] / math.sqrt(2):g} m: move it or pass cell_size")
    return np.full(2, nearest[i] / math.sqrt(2))


def _arena_around(centres: np.ndarray, size: np.ndarray, bases: np.ndarray,
                  margin_m: float | None) -> tuple[float, float, float, float]:
    if margin_m is None:
        lo = np.minimum((centres - size).min(axis=0), bases.min(axis=0) - 0.25)
        hi = np.maximum((centres + size).max(axis=0), bases.max(axis=0) + 0.25)
    else:
        lo = np.minimum(centres - size / 2, bases).min(axis=0) - margin_m
        hi = np.maximum(centres + size / 2, bases).max(axis=0) + margin_m
    return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))


# ----------------------------------------------------------------------------- pNEUMA

_EARTH_RADIUS_M = 6_371_000.0


def pneuma_counts(path: str | os.PathLike, rows: int, cols: int, *,
                  area: tuple[float, float, float, float] | None = None,
                  window_s: tuple[float, float] | None = None,
                  count: str = "vehicles") -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """Aggregate a raw pNEUMA trajectory file into a ``rows x cols`` grid of vehicle counts.

    The file is the open-traffic format: a header, then one vehicle per line,
    ``track_id; type; traveled_d; avg_speed;`` followed by repeated groups
    ``lat; lon; speed; lon_acc; lat_acc; time``.

    Args:
        area: ``(lat_min, lon_min, lat_max, lon_max)``; by default the bounding box of all samples
            in the time window.
        window_s: ``(t0, t1)`` in seconds of the recording; samples outside are ignored.
        count: ``vehicles`` (distinct vehicles seen in each cell) or ``samples`` (position
            samples, i.e. vehicle-frames).

    Returns:
        ``(counts, area)``: counts of shape ``(rows, cols)`` with row 0 the southern-most, and the
        area actually used.
    """
    if count not in ("vehicles", "samples"):
        raise MissionError(f"pneuma: count must be 'vehicles' or 'samples', got {count!r}")
    if rows < 1 or cols < 1:
        raise MissionError(f"pneuma: rows and cols must be >= 1, got {rows}x{cols}")
    ids, lat, lon = _read_pneuma(Path(path), window_s)
    src = str(path)
    if len(lat) == 0:
        raise MissionError(f"{src}: no vehicle position in the chosen time window")
    if area is None:
        area = (float(lat.min()), float(lon.min()), float(lat.max()), float(lon.max()))
    lat0, lon0, lat1, lon1 = area
    if not (lat0 < lat1 and lon0 < lon1):
        raise MissionError(f"{src}: area {area} is empty (need lat_min < lat_max, lon_min < lon_max)")
    keep = (lat >= lat0) & (lat <= lat1) & (lon >= lon0) & (lon <= lon1)
    r = np.minimum(((lat[keep] - lat0) / (lat1 - lat0) * rows).astype(int), rows - 1)
    c = np.minimum(((lon[keep] - lon0) / (lon1 - lon0) * cols).astype(int), cols - 1)
    flat = r * cols + c
    if count == "vehicles":
        pairs = np.unique(np.column_stack([ids[keep], flat]), axis=0)
        flat = pairs[:, 1] if len(pairs) else flat
    counts = np.bincount(flat, minlength=rows * cols).reshape(rows, cols).astype(np.float64)
    return counts, (lat0, lon0, lat1, lon1)


def load_pneuma(path: str | os.PathLike, rows: int, cols: int, *,
                area: tuple[float, float, float, float] | None = None,
                window_s: tuple[float, float] | None = None, count: str = "vehicles",
                cell_size_m: float | None = None, n_bases: int = 4,
                scale_to: float | None = None, name: str | None = None) -> Mission:
    """A grid mission whose requirements are pNEUMA vehicle counts (see :func:`pneuma_counts`).

    Args:
        cell_size_m: the cells' size in the mission; by default the real size of the area's cells
            (tens of metres), which suits fast outdoor drones. Pass e.g. 0.5 for a lab-sized map.
        scale_to: rescale requirements so the busiest cell has this value (default: raw counts).
    """
    counts, (lat0, lon0, lat1, lon1) = pneuma_counts(path, rows, cols, area=area,
                                                     window_s=window_s, count=count)
    if cell_size_m is None:
        mid = math.radians((lat0 + lat1) / 2)
        height = math.radians(lat1 - lat0) * _EARTH_RADIUS_M
        width = math.radians(lon1 - lon0) * _EARTH_RADIUS_M * math.cos(mid)
        cell_size_m = max(width / cols, height / rows)
    if n_bases < 1:
        raise MissionError(f"{path}: n_bases must be >= 1")
    req = counts.ravel()
    if scale_to is not None and req.max() > 0:
        req = req * (scale_to / req.max())
    cs = float(cell_size_m)
    centres, bases, arena = _lattice(rows, cols, cs, n_bases, cs)
    return _checked(Mission(name=name or f"pneuma-{Path(path).stem}-{rows}x{cols}",
                            cell_centres=centres, cell_sizes=np.asarray((cs, cs)), requirements=req,
                            bases=bases, arena=arena, source=str(path)))


def _read_pneuma(path: Path, window_s: tuple[float, float] | None):
    src = str(path)
    try:
        data = read_bounded(path, MAX_PNEUMA_BYTES)
    except OSError as exc:
        raise MissionError(f"{src}: cannot read the pNEUMA file ({exc.strerror or exc})") from None
    handle = io.BytesIO(data)  # decoded line by line, so that a bad byte is named by its line
    ids: list[np.ndarray] = []
    lats: list[np.ndarray] = []
    lons: list[np.ndarray] = []
    seen_data = False
    with handle:
        for lineno, raw in enumerate(handle, start=1):
            try:
                line = raw.decode("utf-8")
            except UnicodeDecodeError:
                raise MissionError(f"{src}:{lineno}: not UTF-8 text (a binary file?)") from None
            fields = [f.strip() for f in line.split(";")]
            while fields and fields[-1] == "":
                fields.pop()
            if not fields:
                continue
            if lineno == 1 and not _is_number(fields[0]):
                continue  # header
            seen_data = True
            if len(fields) < 4 + 6 or (len(fields) - 4) % 6:
                raise MissionError(f"{src}:{lineno}: expected track_id; type; traveled_d; "
                                   f"avg_speed; then groups of 6 values, got {len(fields)} fields")
            track = _parse_int(fields[0], src, lineno, "track_id")
            try:
                values = np.asarray(fields[4:], dtype=np.float64).reshape(-1, 6)
            except ValueError:
                bad = next(f for f in fields[4:] if not _is_number(f))
                raise MissionError(f"{src}:{lineno}: value {bad!r} is not a number") from None
            if not np.all(np.isfinite(values)):
                raise MissionError(f"{src}:{lineno}: a position or time is not finite")
            t = values[:, 5]
            keep = np.ones(len(t), bool) if window_s is None else (t >= window_s[0]) & (t <= window_s[1])
            lats.append(values[keep, 0])
            lons.append(values[keep, 1])
            ids.append(np.full(int(keep.sum()), track))
    if not seen_data:
        raise MissionError(f"{src}: the file has no vehicle")
    return np.concatenate(ids), np.concatenate(lats), np.concatenate(lons)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


# ----------------------------------------------------------------------------- resolution


def _builtin(mission) -> tuple | None:
    """``("testbed",)``, ``("grid", rows, cols, kind)`` or ``("mset-random", rows, cols)`` for a
    built-in mission name, else None."""
    if not isinstance(mission, (str, os.PathLike)):
        return None
    key = os.fspath(mission).strip().lower()
    if key == "testbed":
        return ("testbed",)
    if key.startswith("mset-random"):
        r, _, c = key[len("mset-random"):].partition("x")
        if r.isascii() and c.isascii() and r.isdigit() and c.isdigit():
            return ("mset-random", int(r), int(c))
        return None
    if key.startswith("grid"):
        size, _, kind = key[4:].partition("-")
        r, _, c = size.partition("x")
        if r.isascii() and c.isascii() and r.isdigit() and c.isdigit():
            return ("grid", int(r), int(c), kind or "random")
    return None


def is_generated(mission) -> bool:
    """Whether ``mission`` names a built-in mission whose requirements a seed generates."""
    return _builtin(mission) is not None


def resolve_mission(mission: "str | os.PathLike | Mission", seed: int | None = None) -> Mission:
    """Turn what a user passes as ``mission=`` into a :class:`Mission`.

    Accepts a Mission, a built-in name (``testbed``, ``grid5x5``, ``grid5x5-gaussian``, ...,
    ``mset-random3x3``), or the path of an M-SET CSV file. ``seed`` seeds generated requirements
    (the testbed's random maps, generated grid fields, M-SET's random maps).
    """
    if isinstance(mission, Mission):
        return mission
    if isinstance(mission, (str, os.PathLike)):
        builtin = _builtin(mission)
        if builtin == ("testbed",):
            return testbed(seed=seed)
        if builtin is not None and builtin[0] == "mset-random":
            return mset_random(builtin[1], builtin[2], seed=seed or 0)
        if builtin is not None:
            _, r, c, kind = builtin
            return grid(r, c, kind, seed=seed or 0)
        text = os.fspath(mission)
        if os.path.exists(text):
            return load_mset_csv(text)
        hint = did_you_mean(text, ("testbed", "grid5x5", "mset-random3x3", *(f"grid5x5-{k}" for k in GRID_FIELDS)))
        raise MissionError(f"unknown mission {text!r}{hint}: not a built-in name (testbed, "
                           f"grid<R>x<C>[-{'|'.join(GRID_FIELDS)}], mset-random<R>x<C>) and no such file")
    raise MissionError(f"mission must be a name, a path or a Mission, got {type(mission).__name__}")
