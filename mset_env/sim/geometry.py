"""Plane geometry of a mission: obstacle edges, start positions over the bases, cell overlap.

Plain functions on NumPy arrays (metres, ``(x, y)`` in the horizontal plane), shared by the world
and the baselines. Nothing here knows about physics, tasks or environments.
"""

from __future__ import annotations

import math
from typing import Iterator, Protocol, Sequence

import numpy as np

from .spatial import pairs_within

__all__ = [
    "MissionLayout",
    "START_SPACING_RADII",
    "OVERLAP_TOLERANCE_M",
    "polygon_edges",
    "distance_to_edges",
    "hex_lattice",
    "start_positions",
    "first_overlap",
]

# Drones that share a base hover this many radii apart (centre to centre).
START_SPACING_RADII = 2.5
# Cells may touch; they overlap only when their interiors share more than this.
OVERLAP_TOLERANCE_M = 1e-9
# Two start points closer than the spacing minus this conflict (slack for rounding).
_SPACING_SLACK_M = 1e-9
_HALF_SQRT3 = math.sqrt(3) / 2


class MissionLayout(Protocol):
    """What the start positions read of a mission (a :class:`mset_env.missions.Mission` is one)."""

    @property
    def bases(self) -> np.ndarray:
        """``(B, 2)`` base positions in metres."""

    @property
    def arena(self) -> tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)`` of the walls in metres."""

    @property
    def obstacles(self) -> Sequence[np.ndarray]:
        """Convex polygons, each ``(K, 2)`` in metres."""


def polygon_edges(polys: Sequence[np.ndarray]) -> np.ndarray | None:
    """All edges of closed polygons as segments.

    Args:
        polys: polygons, each a ``(K, 2)`` array of vertices in metres (last joined to first).

    Returns:
        ``(E, 4)`` segments ``x0, y0, x1, y1`` in metres, or None when there is no polygon.
    """
    if not polys:
        return None
    edges = [np.hstack([p, np.roll(p, -1, axis=0)]) for p in polys]
    return np.vstack(edges)


def distance_to_edges(pos: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Distance from each point to the nearest segment.

    Args:
        pos: ``(N, 2)`` points in metres.
        edges: ``(E, 4)`` segments ``x0, y0, x1, y1`` in metres (see :func:`polygon_edges`).

    Returns:
        ``(N,)`` distances in metres.
    """
    a, b = edges[:, :2], edges[:, 2:]
    ab = b - a
    ap = pos[:, None, :] - a[None]
    t = np.clip(np.einsum("nek,ek->ne", ap, ab) / np.maximum(np.einsum("ek,ek->e", ab, ab), 1e-12), 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(pos[:, None, :] - closest, axis=2).min(axis=1)


def hex_lattice(rings: int) -> np.ndarray:
    """Points of a unit hexagonal lattice around the origin, nearest first.

    The points are ``(q + r/2, r sqrt(3)/2)`` for integers ``|q|, |r| <= rings`` (a rhombus that
    contains the hexagon of ``rings`` rings), ordered by distance to the origin (rounded to 1e-9)
    and then by angle.

    Returns:
        ``((2 rings + 1)^2, 2)`` points in lattice units (multiply by the spacing).
    """
    pts, _, _ = _rhombus(rings)
    return pts[_nearest_first(pts)]


def start_positions(mission: MissionLayout, n: int, radius_m: float) -> np.ndarray:
    """Hover positions over the bases at the start of an episode.

    Drone ``i`` starts at base ``i mod B``. Drones that share a base are spread on a hexagonal
    lattice around it with spacing ``START_SPACING_RADII * radius_m``, each taking the nearest free
    lattice point: inside the arena with ``radius_m`` clearance, at least ``radius_m`` from every
    obstacle edge, and at least the spacing from every drone already placed (whatever its base).

    The candidate points of a base are first those of ``hex_lattice(ceil(sqrt(n / B)) + 3)``, in
    that order, then the rest of the lattice out to the arena's farthest corner, nearest first; so
    a crowded arena is filled completely before "no room" is raised. Work and memory are ``O(n)``
    for a given arena: every base walks its candidates once (a point that conflicts stays in
    conflict) and conflicts are looked up in a spatial hash of the points taken.

    Args:
        mission: the arena, bases and obstacles.
        n: number of drones (>= 0).
        radius_m: drone radius in metres (> 0).

    Returns:
        ``(n, 2)`` positions in metres.

    Raises:
        ValueError: when the arena has no room left for a drone near its base.
    """
    if not radius_m > 0:
        raise ValueError(f"radius_m must be positive, got {radius_m!r}")
    bases = mission.bases
    n_bases = len(bases)
    spacing = START_SPACING_RADII * radius_m
    first_rings = int(math.ceil(math.sqrt(n / n_bases))) + 3
    edges = polygon_edges(mission.obstacles)
    taken = _TakenPoints(spacing, spacing - _SPACING_SLACK_M)
    free: dict[int, Iterator[tuple[float, float]]] = {}
    pads = np.empty((n, 2))
    for i in range(n):
        b = i % n_bases
        if b not in free:
            chunks = _base_candidates(mission.arena, bases[b], spacing, radius_m, first_rings, edges)
            free[b] = _free_points(chunks, taken)
        p = next(free[b], None)
        if p is None:
            raise ValueError(f"no room to place drone {i} near base {b}: {i} of {n} drones placed "
                             f"({spacing:g} m apart, {radius_m:g} m clear of walls and obstacles); "
                             f"use fewer drones, more bases or a bigger arena")
        pads[i] = p
        taken.add(p)
    return pads


def first_overlap(centres: np.ndarray, sizes: np.ndarray) -> tuple[int, int] | None:
    """The first pair of axis-aligned cells whose interiors overlap (touching edges are allowed).

    Args:
        centres: ``(M, 2)`` finite cell centres in metres.
        sizes: ``(M, 2)`` (or broadcastable) cell widths and heights in metres.

    Returns:
        The lexicographically smallest ``(i, j)``, ``i < j``, of cells that overlap by more than
        ``OVERLAP_TOLERANCE_M`` along both axes, or None. Only centres closer than the largest
        cell's diagonal are compared (a bucketed neighbour search), so cells of similar sizes cost
        ``O(M)`` memory and about ``O(M log M)`` time.
    """
    centres = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
    sizes = np.broadcast_to(np.asarray(sizes, dtype=np.float64), centres.shape)
    largest = float(sizes.max()) if len(sizes) else 0.0
    if len(centres) < 2 or not largest > OVERLAP_TOLERANCE_M:
        return None
    # Overlapping cells differ by less than the largest extent along each axis.
    i, j, _ = pairs_within(centres, math.sqrt(2) * largest)
    delta = np.abs(centres[i] - centres[j])
    reach = (sizes[i] + sizes[j]) / 2
    hit = np.flatnonzero(np.all(delta < reach - OVERLAP_TOLERANCE_M, axis=1))
    return (int(i[hit[0]]), int(j[hit[0]])) if len(hit) else None


# ----------------------------------------------------------------------------- start lattice


def _rhombus(rings: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lattice points ``(K, 2)`` for ``|q|, |r| <= rings`` and their ``(K,)`` integer coordinates."""
    k = np.arange(-rings, rings + 1)
    q, r = (a.ravel() for a in np.meshgrid(k, k, indexing="ij"))
    # (r * sqrt(3)) / 2 in this order: start positions are compared bit for bit across versions.
    return np.column_stack([q + r / 2, r * math.sqrt(3) / 2]), q, r


def _norm_key(pts: np.ndarray) -> np.ndarray:
    return np.round(np.linalg.norm(pts, axis=1), 9)


def _nearest_first(pts: np.ndarray) -> np.ndarray:
    return np.lexsort((np.arctan2(pts[:, 1], pts[:, 0]), _norm_key(pts)))


def _lattice_in_order(first_rings: int, reach: float) -> Iterator[np.ndarray]:
    """Unit-lattice points in chunks: ``hex_lattice(first_rings)``, then the remaining points by
    annuli of doubling radius, nearest first, until the annulus passes ``reach`` (lattice units)."""
    yield hex_lattice(first_rings)
    # Every point nearer than this lies in the first rhombus (it holds the hexagon of that many rings).
    inner = first_rings * _HALF_SQRT3
    while inner < reach:
        outer = 2 * inner
        pts, q, r = _rhombus(int(math.ceil(outer / _HALF_SQRT3)) + 1)
        key = _norm_key(pts)
        new = (key > inner) & (key <= outer) & ((np.abs(q) > first_rings) | (np.abs(r) > first_rings))
        pts = pts[new]
        yield pts[_nearest_first(pts)]
        inner = outer


def _base_candidates(arena: tuple[float, float, float, float], base: np.ndarray, spacing: float,
                     radius_m: float, first_rings: int,
                     edges: np.ndarray | None) -> Iterator[list[tuple[float, float]]]:
    """The lattice points around ``base`` (metres) that lie in the arena and clear of obstacles,
    in chunks, nearest first."""
    xmin, ymin, xmax, ymax = arena
    corners = np.array([(xmin, ymin), (xmax, ymin), (xmin, ymax), (xmax, ymax)])
    reach = float(np.linalg.norm(corners - base, axis=1).max()) / spacing
    for unit in _lattice_in_order(first_rings, reach):
        p = base + unit * spacing  # scaled first, then shifted: this order fixes the rounding
        ok = (xmin + radius_m <= p[:, 0]) & (p[:, 0] <= xmax - radius_m) \
            & (ymin + radius_m <= p[:, 1]) & (p[:, 1] <= ymax - radius_m)
        p = p[ok]
        if edges is not None and len(p):
            p = p[distance_to_edges(p, edges) >= radius_m]
        yield [(float(x), float(y)) for x, y in p]


def _free_points(chunks: Iterator[list[tuple[float, float]]],
                 taken: "_TakenPoints") -> Iterator[tuple[float, float]]:
    """The candidates not in conflict with ``taken`` when their turn comes. The generator walks
    forward only: points are never removed from ``taken``, so a candidate that conflicts once
    conflicts for good, and one that was handed out is taken."""
    for chunk in chunks:
        for p in chunk:
            if not taken.conflicts(p):
                yield p


class _TakenPoints:
    """Points in square buckets of side ``spacing``: a point closer than ``limit <= spacing`` to
    another lies in one of the 3 x 3 buckets around it."""

    def __init__(self, spacing: float, limit: float) -> None:
        self._side = spacing
        self._limit = limit
        self._buckets: dict[tuple[int, int], list[tuple[float, float]]] = {}

    def _key(self, p: tuple[float, float]) -> tuple[int, int]:
        return math.floor(p[0] / self._side), math.floor(p[1] / self._side)

    def add(self, p: tuple[float, float]) -> None:
        self._buckets.setdefault(self._key(p), []).append(p)

    def conflicts(self, p: tuple[float, float]) -> bool:
        x, y = p
        bx, by = self._key(p)
        buckets = self._buckets
        for kx in (bx - 1, bx, bx + 1):
            for ky in (by - 1, by, by + 1):
                for tx, ty in buckets.get((kx, ky), ()):
                    dx, dy = tx - x, ty - y
                    if math.sqrt(dx * dx + dy * dy) < self._limit:
                        return True
        return False
