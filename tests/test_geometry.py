"""Geometry: start positions and cell overlap give the answers of the original quadratic
algorithms (kept here as reference), without their cost, and fill a crowded arena completely."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import mset_env
from mset_env import Mission
from mset_env.sim import geometry
from mset_env.missions import resolve_mission
from mset_env.sim.spatial import pairs_within

RADIUS_M = 0.05  # a Crazyflie


# ----------------------------------------------------------------------------- reference algorithms


def reference_hex_lattice(rings):
    pts = []
    for q in range(-rings, rings + 1):
        for r in range(-rings, rings + 1):
            pts.append((q + r / 2, r * math.sqrt(3) / 2))
    pts = np.asarray(pts)
    order = np.lexsort((np.arctan2(pts[:, 1], pts[:, 0]), np.round(np.linalg.norm(pts, axis=1), 9)))
    return pts[order]


def reference_distance_to_edges(pos, edges):
    a, b = edges[:, :2], edges[:, 2:]
    ab = b - a
    ap = pos[:, None, :] - a[None]
    t = np.clip(np.einsum("nek,ek->ne", ap, ab) / np.maximum(np.einsum("ek,ek->e", ab, ab), 1e-12), 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(pos[:, None, :] - closest, axis=2).min(axis=1)


def reference_start_positions(mission, n, radius_m):
    """The placement before the spatial hash: every candidate against every point taken."""
    bases = mission.bases
    xmin, ymin, xmax, ymax = mission.arena
    spacing = 2.5 * radius_m
    lattice = reference_hex_lattice(int(math.ceil(math.sqrt(n / len(bases)))) + 3) * spacing
    pads = np.empty((n, 2))
    taken = []
    edges = (np.vstack([np.hstack([p, np.roll(p, -1, axis=0)]) for p in mission.obstacles])
             if mission.obstacles else None)
    for i in range(n):
        base = bases[i % len(bases)]
        for offset in lattice:
            p = base + offset
            if not (xmin + radius_m <= p[0] <= xmax - radius_m and ymin + radius_m <= p[1] <= ymax - radius_m):
                continue
            if edges is not None and reference_distance_to_edges(p[None], edges)[0] < radius_m:
                continue
            if taken and np.min(np.linalg.norm(np.asarray(taken) - p, axis=1)) < spacing - 1e-9:
                continue
            pads[i] = p
            taken.append(p)
            break
        else:
            raise ValueError(f"no room to place drone {i}")
    return pads


def reference_first_overlap(centres, sizes):
    tol = 1e-9
    delta = np.abs(centres[:, None, :] - centres[None, :, :])
    reach = (sizes[:, None, :] + sizes[None, :, :]) / 2
    hit = np.all(delta < reach - tol, axis=2)
    np.fill_diagonal(hit, False)
    idx = np.argwhere(np.triu(hit))
    return (int(idx[0, 0]), int(idx[0, 1])) if len(idx) else None


# ----------------------------------------------------------------------------- missions


def square(centre, side):
    x, y = centre
    h = side / 2
    return np.array([(x - h, y - h), (x + h, y - h), (x + h, y + h), (x - h, y + h)])


def with_obstacle_near_a_base():
    """The testbed with a box 0.14 m from base 0, in the way of its nearest lattice points."""
    m = mset_env.testbed()
    box = square(m.bases[0] + (0.14, 0.0), 0.1)
    return Mission(name="testbed-box", cell_centres=m.cell_centres, cell_sizes=m.cell_sizes,
                   requirements=m.requirements, bases=m.bases, arena=m.arena, obstacles=(box,))


def stacked_bases_in_a_corner():
    """Three bases at one point in a corner: their drones go out to the lattice's far corners."""
    return Mission(name="stacked", cell_centres=[(2.0, 2.0)], cell_sizes=[0.5, 0.5], requirements=[1.0],
                   bases=[(0.0, 0.0)] * 3, arena=(-0.06, -0.06, 4.0, 4.0))


CASES = [
    ("testbed", lambda: mset_env.testbed(), range(1, 21)),
    ("grid5x5", lambda: mset_env.grid(5, 5), range(1, 65)),
    ("grid5x5 shared bases", lambda: mset_env.grid(5, 5, n_bases=2), [*range(1, 41), 120, 300]),
    ("stacked bases", stacked_bases_in_a_corner, [*range(1, 41), 80, 120, 160, 200]),
    ("obstacle near a base", with_obstacle_near_a_base, range(1, 41)),
]


# ----------------------------------------------------------------------------- tests


def test_edges_and_distances_are_the_reference_ones():
    assert geometry.polygon_edges(()) is None
    box = square((1.0, 2.0), 2.0)
    edges = geometry.polygon_edges([box, box + 5])
    assert edges.shape == (8, 4) and edges[3].tolist() == [0.0, 3.0, 0.0, 1.0]
    rng = np.random.default_rng(0)
    pos = rng.uniform(-3, 9, (200, 2))
    dist = geometry.distance_to_edges(pos, edges)
    assert np.array_equal(dist, reference_distance_to_edges(pos, edges))
    assert geometry.distance_to_edges(np.array([[1.0, 2.0], [4.0, 2.0]]), edges).tolist() == [1.0, 2.0]


@pytest.mark.parametrize("rings", range(7))
def test_hex_lattice_is_the_reference_one(rings):
    assert np.array_equal(geometry.hex_lattice(rings), reference_hex_lattice(rings))


@pytest.mark.parametrize("name, make, sizes", [pytest.param(*c, marks=pytest.mark.slow) if len(c[2]) > 40 else c
                                               for c in CASES], ids=[c[0] for c in CASES])
def test_start_positions_are_bit_identical_to_the_reference(name, make, sizes):
    mission = make()
    for n in sizes:
        expected = reference_start_positions(mission, n, RADIUS_M)
        got = geometry.start_positions(mission, n, RADIUS_M)
        assert got.shape == (n, 2) and got.dtype == np.float64
        assert np.array_equal(got, expected), f"{name}, n={n}"


def test_the_obstacle_pushes_drones_aside():
    mission = with_obstacle_near_a_base()
    pads = geometry.start_positions(mission, 40, RADIUS_M)
    edges = geometry.polygon_edges(mission.obstacles)
    assert geometry.distance_to_edges(pads, edges).min() >= RADIUS_M
    near = reference_hex_lattice(2) * 0.125 + mission.bases[0]
    assert geometry.distance_to_edges(near, edges).min() < RADIUS_M  # the box is in the way


def free_lattice_points(mission, base, pads, radius_m):
    """Every point of ``base``'s lattice inside the arena, clear of obstacles and of ``pads``."""
    spacing = 2.5 * radius_m
    xmin, ymin, xmax, ymax = mission.arena
    rings = int(math.hypot(xmax - xmin, ymax - ymin) / spacing / (math.sqrt(3) / 2)) + 2
    p = base + geometry.hex_lattice(rings) * spacing
    ok = (p[:, 0] >= xmin + radius_m) & (p[:, 0] <= xmax - radius_m) \
        & (p[:, 1] >= ymin + radius_m) & (p[:, 1] <= ymax - radius_m)
    p = p[ok]
    if mission.obstacles:
        p = p[geometry.distance_to_edges(p, geometry.polygon_edges(mission.obstacles)) >= radius_m]
    d = np.linalg.norm(p[:, None] - pads[None], axis=2).min(axis=1)
    return p[d >= spacing - 1e-9]


def test_no_room_only_when_the_arena_is_full():
    mission = stacked_bases_in_a_corner()
    with pytest.raises(ValueError, match="no room"):  # the reference lattice runs out early
        reference_start_positions(mission, 180, RADIUS_M)
    pads = geometry.start_positions(mission, 180, RADIUS_M)
    assert np.linalg.norm(pads[:, None] - pads[None], axis=2)[np.triu_indices(180, 1)].min() >= 0.125 - 1e-9
    # Fill the arena: when drone k finds no room, its base's lattice has no free point left.
    lo, hi = 180, 4000
    while lo < hi:
        mid = (lo + hi + 1) // 2
        try:
            geometry.start_positions(mission, mid, RADIUS_M)
            lo = mid
        except ValueError:
            hi = mid - 1
    full = geometry.start_positions(mission, lo, RADIUS_M)
    assert lo > 900 and len(free_lattice_points(mission, mission.bases[0], full, RADIUS_M)) == 0
    with pytest.raises(ValueError) as err:
        geometry.start_positions(mission, lo + 1, RADIUS_M)
    message = str(err.value)
    assert f"no room to place drone {lo} near base {lo % 3}: {lo} of {lo + 1} drones placed" in message
    assert "fewer drones, more bases or a bigger arena" in message


def test_start_positions_keep_their_distances_at_scale():
    mission = resolve_mission("grid10x10")
    pads = geometry.start_positions(mission, 1000, RADIUS_M)
    xmin, ymin, xmax, ymax = mission.arena
    assert np.all((pads >= (xmin + RADIUS_M, ymin + RADIUS_M)) & (pads <= (xmax - RADIUS_M, ymax - RADIUS_M)))
    i, _, _ = pairs_within(pads, 0.125 - 1e-9)
    assert len(i) == 0
    assert np.array_equal(geometry.start_positions(mission, 1, RADIUS_M), mission.bases[:1])


def test_start_positions_need_a_positive_radius():
    with pytest.raises(ValueError, match="radius_m"):
        geometry.start_positions(mset_env.testbed(), 4, 0.0)


cells = st.integers(2, 40).flatmap(lambda m: st.tuples(
    st.lists(st.tuples(st.integers(-8, 8), st.integers(-8, 8)), min_size=m, max_size=m),
    st.lists(st.tuples(st.integers(1, 6), st.integers(1, 6)), min_size=m, max_size=m),
    st.sampled_from([0.25, 0.5, 0.1])))


@pytest.mark.slow
@settings(max_examples=300, deadline=None)
@given(cells)
def test_first_overlap_is_the_reference_pair(case):
    # Coordinates on a coarse grid so that cells often touch exactly, the tolerance's edge case.
    points, extents, unit = case
    centres = np.asarray(points, dtype=np.float64) * unit
    sizes = np.asarray(extents, dtype=np.float64) * unit
    assert geometry.first_overlap(centres, sizes) == reference_first_overlap(centres, sizes)


@settings(max_examples=100, deadline=None)
@given(st.integers(2, 120), st.integers(0, 10**6), st.floats(0.05, 2.0))
def test_first_overlap_matches_on_random_uniform_cells(m, seed, size):
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-5, 5, (m, 2))
    sizes = np.broadcast_to([size, size * 0.7], centres.shape)
    assert geometry.first_overlap(centres, sizes) == reference_first_overlap(centres, sizes.copy())


def test_first_overlap_allows_touching_cells():
    m = mset_env.grid(30, 30)
    assert geometry.first_overlap(m.cell_centres, m.cell_sizes) is None
    centres = m.cell_centres.copy()
    centres[500] += (0.0, 0.25)  # half-way into the next row
    assert geometry.first_overlap(centres, m.cell_sizes) == (500, 530)
    assert geometry.first_overlap(centres[:1], m.cell_sizes[:1]) is None
