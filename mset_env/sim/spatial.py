"""Neighbour search: all pairs of points closer than a radius, without an N^2 scan at scale.

Small swarms use one dense distance matrix (fastest below a few dozen points). Larger swarms hash
points into square buckets of side ``radius`` and compare each bucket only with itself and four of
its eight neighbours (the other four see it from their side), so the work is
``O(N + candidate pairs)``. Both paths return the same pairs.
"""

from __future__ import annotations

import numpy as np

__all__ = ["pairs_within", "expand_ranges", "DENSE_LIMIT", "CellIndex"]

# Below this many points one dense distance matrix beats the bucket bookkeeping.
DENSE_LIMIT = 48

# Bucket offsets (dx, dy) that visit every neighbouring bucket pair exactly once.
_HALF_NEIGHBOURHOOD = ((1, -1), (1, 0), (1, 1), (0, 1))


def pairs_within(pos: np.ndarray, radius: float,
                 group: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs ``i < j`` with ``|pos[i] - pos[j]| < radius`` (and ``group[i] == group[j]`` when
    groups are given, e.g. the world of each drone in a batch of worlds).

    Args:
        pos: ``(N, 2)`` positions in metres.
        radius: search radius in metres (> 0).
        group: optional ``(N,)`` non-negative integers; points of different groups never pair.

    Returns:
        ``(i, j, d)``: index arrays (int64) and distances, sorted by ``(i, j)``.
    """
    n = len(pos)
    if n < 2:
        empty = np.empty(0, dtype=np.int64)
        return empty, empty, np.empty(0)
    if n <= DENSE_LIMIT:
        return _dense(pos, radius, group)
    return _bucketed(pos, radius, group)


def _dense(pos: np.ndarray, radius: float, group=None):
    diff = pos[:, None, :] - pos[None, :, :]
    dist = np.hypot(diff[..., 0], diff[..., 1])  # the world's dense matrix uses the same formula
    close = dist < radius
    if group is not None:
        close &= group[:, None] == group[None, :]
    i, j = np.nonzero(np.triu(close, k=1))
    return i, j, dist[i, j]


def _bucketed(pos: np.ndarray, radius: float, group=None):
    cell = np.floor(pos / radius).astype(np.int64)
    cell -= cell.min(axis=0) - 1  # keep every neighbour key non-negative
    width = int(cell[:, 1].max()) + 2
    key = cell[:, 0] * width + cell[:, 1]
    if group is not None:  # one block of keys per group: neighbouring buckets never cross groups
        key = key + np.asarray(group, dtype=np.int64) * ((int(cell[:, 0].max()) + 2) * width)
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    i_parts, j_parts = [], []

    # Same bucket: every pair once.
    starts = np.searchsorted(sorted_key, sorted_key, side="left")
    ends = np.searchsorted(sorted_key, sorted_key, side="right")
    rank = np.arange(len(order))
    ii, jj = expand_ranges(order, rank + 1, ends, order)  # later members of the same bucket
    i_parts.append(ii)
    j_parts.append(jj)
    del starts

    for dx, dy in _HALF_NEIGHBOURHOOD:
        target = key + dx * width + dy
        lo = np.searchsorted(sorted_key, target, side="left")
        hi = np.searchsorted(sorted_key, target, side="right")
        ii, jj = expand_ranges(np.arange(len(pos)), lo, hi, order)
        i_parts.append(ii)
        j_parts.append(jj)

    i = np.concatenate(i_parts)
    j = np.concatenate(j_parts)
    diff = pos[i] - pos[j]
    d = np.hypot(diff[:, 0], diff[:, 1])
    keep = d < radius
    i, j, d = i[keep], j[keep], d[keep]
    swap = i > j
    i[swap], j[swap] = j[swap], i[swap]
    idx = np.lexsort((j, i))
    return i[idx], j[idx], d[idx]


def expand_ranges(owner: np.ndarray, lo: np.ndarray, hi: np.ndarray, order: np.ndarray):
    """For each k, pair ``owner[k]`` with ``order[lo[k]:hi[k]]`` (vectorised ranges): returns
    the repeated owners and the ranges' entries, concatenated."""
    counts = np.maximum(hi - lo, 0)
    total = int(counts.sum())
    if total == 0:
        empty = np.empty(0, dtype=np.int64)
        return empty, empty
    first = np.repeat(lo - np.cumsum(counts) + counts, counts)
    idx = first + np.arange(total)
    return np.repeat(owner, counts), order[idx]


class CellIndex:
    """Which cell (axis-aligned, non-overlapping rectangles) contains each point.

    Cells are hashed once into square buckets the size of the largest cell, so a query tests each
    point against the few cells of its bucket (``O(N)``, not ``O(N M)``). Points on a cell's edge
    are outside it (interiors only), so a point lies in at most one cell (of cells that overlap,
    as missions may by a rounding tolerance, the lowest-numbered).

    The tables are laid out so that a query is a few whole-array calls. A point's bucket on each
    axis is the number of bucket edges at or below it (``searchsorted``), so points off the grid
    fall into a border bucket on either side, and a cell is listed in every bucket from its
    ``lo``'s to its ``hi``'s by the same count (so every point strictly inside it finds it). Each
    bucket lists its cells in ascending order, then "no cell" entries (an empty box, never
    entered), then a last entry ``-1`` whose box is the whole plane, so that the first box a point
    is inside names its cell, or -1.
    """

    def __init__(self, lo: np.ndarray, hi: np.ndarray) -> None:
        self.lo = np.asarray(lo, dtype=np.float64)
        self.hi = np.asarray(hi, dtype=np.float64)
        m = len(self.lo)
        self.side = float(np.max(self.hi - self.lo))
        self.origin = self.lo.min(axis=0)
        extent = self.hi.max(axis=0) - self.origin
        self.shape = np.maximum(np.ceil(extent / self.side).astype(int), 1)
        # Bucket edges of each axis; bucket index k (0 and shape + 1 are the borders) holds the
        # points with k edges at or below them.
        self._edges = [self.origin[a] + self.side * np.arange(self.shape[a] + 1) for a in range(2)]
        first = [self._edges[a].searchsorted(self.lo[:, a], side="right") for a in range(2)]
        last = [self._edges[a].searchsorted(self.hi[:, a], side="right") for a in range(2)]
        buckets: dict[tuple[int, int], list[int]] = {}
        for c in range(m):
            for bx in range(first[0][c], last[0][c] + 1):
                for by in range(first[1][c], last[1][c] + 1):
                    buckets.setdefault((bx, by), []).append(c)
        width = max(len(v) for v in buckets.values())
        table = np.full((self.shape[0] + 2, self.shape[1] + 2, width + 1), m, dtype=np.int64)
        table[..., -1] = -1  # entry m is "no cell", the last column the catch-all
        for (bx, by), cells in buckets.items():
            table[bx, by, :len(cells)] = cells
        self.table = table
        # Each cell's box as (lo_x, lo_y, -hi_x, -hi_y): a point (x, y, -x, -y) above all four
        # is inside. Row m is empty (never entered), the last row, of -1, the whole plane. Each
        # bucket's boxes are laid out beside its table entries.
        box = np.vstack([np.hstack([self.lo, -self.hi]), np.full(4, np.inf), np.full(4, -np.inf)])
        self._bucket_box = box[table]
        # (x, y) -> (x, y, -x, -y) in one product (each entry one exact product plus exact zeros).
        self._signs = np.array([[1.0, 0.0, -1.0, 0.0], [0.0, 1.0, 0.0, -1.0]])

    def locate(self, pos: np.ndarray) -> np.ndarray:
        """``(N,)`` cell index per point, -1 where the point is in no cell."""
        bx = self._edges[0].searchsorted(pos[:, 0], side="right")
        by = self._edges[1].searchsorted(pos[:, 1], side="right")
        inside = np.logical_and.reduce((pos @ self._signs)[:, None, :] > self._bucket_box[bx, by], axis=2)
        return self.table[bx, by, inside.argmax(axis=1)]
