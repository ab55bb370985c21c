"""Missions: the arena, the cells with their sensing requirements, the bases and static obstacles.

A :class:`Mission` is plain data (NumPy arrays, SI units). It is built in (:func:`testbed`),
generated (:func:`grid`), or loaded (:func:`load_mset_csv`, :func:`load_pneuma`). Every loader
validates its input at the boundary and raises :class:`MissionError` naming the file, the line and
the problem.

Coordinates are metres in the horizontal plane; ``x`` to the right, ``y`` up. Cells are
axis-aligned rectangles given by their centre and size.
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Sequence

import numpy as np

from .geometry import first_overlap

__all__ = [
    "MissionError",
    "Mission",
    "testbed",
    "grid",
    "load_mset_csv",
    "load_pneuma",
    "pneuma_counts",
    "is_generated",
    "resolve_mission",
    "GRID_FIELDS",
]

GRID_FIELDS = ("regular", "gaussian", "random", "traffic")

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
    return Mission(name=name, cell_centres=np.asarray(_TESTBED_CENTRES),
                   cell_sizes=np.asarray(_TESTBED_PITCH), requirements=req,
                   bases=np.asarray(_TESTBED_BASES), arena=_TESTBED_ARENA)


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
    if field not in GRID_FIELDS:
        raise MissionError(f"grid: unknown field {field!r}; choose one of {', '.join(GRID_FIELDS)}")
    if n_bases < 1:
        raise MissionError("grid: n_bases must be >= 1")
    rng = np.random.default_rng(seed)
    cs = float(cell_size_m)
    xs = (np.arange(cols) - (cols - 1) / 2) * cs
    ys = (np.arange(rows) - (rows - 1) / 2) * cs
    gx, gy = np.meshgrid(xs, ys)
    centres = np.column_stack([gx.ravel(), gy.ravel()])
    u = np.column_stack([(gx.ravel() - xs[0]) / max(xs[-1] - xs[0], cs),
                         (gy.ravel() - ys[0]) / max(ys[-1] - ys[0], cs)])
    req = _requirement_field(field, u, rows, cols, rng, max_requirement)
    border = cs if border_m is None else float(border_m)
    half_w, half_h = cols * cs / 2, rows * cs / 2
    # Bases sit on a ring half-way between the grid and the walls.
    ring_w, ring_h = half_w + border / 2, half_h + border / 2
    bases = _border_ring_points(ring_w, ring_h, n_bases)
    arena = (-half_w - border, -half_h - border, half_w + border, half_h + border)
    return Mission(name=f"grid{rows}x{cols}-{field}-s{seed}", cell_centres=centres,
                   cell_sizes=np.asarray((cs, cs)), requirements=req, bases=bases, arena=arena)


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


# ----------------------------------------------------------------------------- M-SET CSV


def load_mset_csv(path: str | os.PathLike, *, cell_size: Sequence[float] | float | None = None,
                  margin_m: float | None = None, name: str | None = None,
                  seconds_per_unit: float = 1.0) -> Mission:
    """Load an M-SET mission file (``type,id,x,y,z,value`` with SENSE and BASE rows).

    Args:
        cell_size: cell width and height in metres; by default inferred as the smallest spacing
            between distinct cell centres along each axis (a single row or column uses the other
            axis' pitch).
        margin_m: distance from the outermost cells and bases to the walls (default: half a cell
            beyond the cells and 0.25 m beyond the bases, whichever is further out).

    Raises:
        MissionError: naming the file, the line and the problem.
    """
    path = Path(path)
    src = str(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise MissionError(f"{src}: cannot read the file ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise MissionError(f"{src}: not a text file") from None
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
    col = {c: header.index(c) for c in header}
    k_type, k_id, k_x, k_y, k_value = (col[c] for c in required)
    cells: dict[int, tuple[float, float, float]] = {}
    bases: dict[int, tuple[float, float]] = {}
    cell_lines: dict[int, int] = {}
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
            plain = number == int(number) and math.isfinite(x + y + value)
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
                raise MissionError(f"{src}:{lineno}: duplicate base id {ident}")
            bases[ident] = (x, y)
        else:
            raise MissionError(f"{src}:{lineno}: unknown type {row[k_type].strip()!r} "
                               f"(expected SENSE or BASE)")
    if not cells:
        raise MissionError(f"{src}: no cell (no SENSE row)")
    if not bases:
        raise MissionError(f"{src}: no base (no BASE row)")
    ids = sorted(cells)
    centres = np.array([cells[k][:2] for k in ids])
    req = np.array([cells[k][2] for k in ids])
    base_xy = np.array([bases[k] for k in sorted(bases)])
    _, first, inverse = np.unique(np.round(centres, 9), axis=0, return_index=True, return_inverse=True)
    dup = np.flatnonzero(first[inverse.ravel()] != np.arange(len(ids)))
    if len(dup):
        a, b = ids[first[inverse.ravel()[dup[0]]]], ids[dup[0]]
        raise MissionError(f"{src}:{cell_lines[b]}: cell {b} overlaps cell {a} "
                           f"(line {cell_lines[a]}): same centre")
    size = _cell_size(centres, cell_size, src)
    overlap = first_overlap(centres, np.broadcast_to(size, centres.shape))
    if overlap is not None:
        a, b = ids[overlap[0]], ids[overlap[1]]
        raise MissionError(f"{src}:{cell_lines[b]}: cell {b} overlaps cell {a} "
                           f"(line {cell_lines[a]}) with cell size {size[0]:g} x {size[1]:g} m")
    arena = _arena_around(centres, size, base_xy, margin_m)
    return Mission(name=name or path.stem, cell_centres=centres, cell_sizes=size,
                   requirements=req, bases=base_xy, arena=arena, source=src,
                   seconds_per_unit=seconds_per_unit)


def _parse_float(text: str, src: str, lineno: int, what: str) -> float:
    try:
        value = float(text)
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
        u = np.unique(np.round(centres[:, axis], 9))
        pitch.append(float(np.diff(u).min()) if len(u) > 1 else math.nan)
    if all(math.isnan(p) for p in pitch):
        raise MissionError(f"{src}: cannot infer the cell size from a single cell; pass cell_size")
    pitch = [p if not math.isnan(p) else q for p, q in (pitch, pitch[::-1])]
    return np.asarray(pitch)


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
    req = counts.ravel()
    if scale_to is not None and req.max() > 0:
        req = req * (scale_to / req.max())
    base = grid(rows, cols, "regular", cell_size_m=cell_size_m, n_bases=n_bases)
    return replace(base, requirements=req, name=name or f"pneuma-{Path(path).stem}-{rows}x{cols}",
                   source=str(path), time_limit_s=0.0)


def _read_pneuma(path: Path, window_s: tuple[float, float] | None):
    src = str(path)
    try:
        handle = path.open("r", encoding="utf-8")
    except OSError as exc:
        raise MissionError(f"{src}: cannot read the file ({exc.strerror or exc})") from None
    ids: list[np.ndarray] = []
    lats: list[np.ndarray] = []
    lons: list[np.ndarray] = []
    seen_data = False
    with handle:
        for lineno, line in enumerate(handle, start=1):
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
            try:
                track = int(float(fields[0]))
                values = np.asarray(fields[4:], dtype=np.float64).reshape(-1, 6)
            except ValueError:
                bad = next(f for f in [fields[0], *fields[4:]] if not _is_number(f))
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
    """``("testbed",)`` or ``("grid", rows, cols, kind)`` for a built-in mission name, else None."""
    if not isinstance(mission, (str, os.PathLike)):
        return None
    key = os.fspath(mission).strip().lower()
    if key == "testbed":
        return ("testbed",)
    if key.startswith("grid"):
        size, _, kind = key[4:].partition("-")
        r, _, c = size.partition("x")
        if r.isdigit() and c.isdigit():
            return ("grid", int(r), int(c), kind or "random")
    return None


def is_generated(mission) -> bool:
    """Whether ``mission`` names a built-in mission whose requirements a seed generates."""
    return _builtin(mission) is not None


def resolve_mission(mission: "str | os.PathLike | Mission", seed: int | None = None) -> Mission:
    """Turn what a user passes as ``mission=`` into a :class:`Mission`.

    Accepts a Mission, a built-in name (``testbed``, ``grid5x5``, ``grid5x5-gaussian``, ...), or the
    path of an M-SET CSV file. ``seed`` seeds generated requirements (the testbed's random maps,
    generated grid fields).
    """
    if isinstance(mission, Mission):
        return mission
    if isinstance(mission, (str, os.PathLike)):
        builtin = _builtin(mission)
        if builtin == ("testbed",):
            return testbed(seed=seed)
        if builtin is not None:
            _, r, c, kind = builtin
            return grid(r, c, kind, seed=seed or 0)
        text = os.fspath(mission)
        if os.path.exists(text):
            return load_mset_csv(text)
        raise MissionError(f"unknown mission {text!r}: not a built-in name (testbed, "
                           f"grid<R>x<C>[-{'|'.join(GRID_FIELDS)}]) and no such file")
    raise MissionError(f"mission must be a name, a path or a Mission, got {type(mission).__name__}")
