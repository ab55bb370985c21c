"""Neighbour search: the bucketed path agrees with the dense one."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays

from mset_env.sim import spatial


@settings(max_examples=150, deadline=None)
@given(arrays(np.float64, st.tuples(st.integers(2, 120), st.just(2)), elements=st.floats(-3, 3)),
       st.floats(0.05, 2.0))
def test_bucketed_pairs_equal_dense_pairs(pos, radius):
    dense = spatial._dense(pos, radius)
    bucketed = spatial._bucketed(pos, radius)
    assert np.array_equal(dense[0], bucketed[0]) and np.array_equal(dense[1], bucketed[1])
    assert np.allclose(dense[2], bucketed[2])


def test_pairs_within_switches_to_buckets_at_scale():
    rng = np.random.default_rng(0)
    pos = rng.uniform(0, 20, (2000, 2))
    i, j, d = spatial.pairs_within(pos, 0.25)
    assert np.all(i < j) and np.all(d < 0.25)
    brute = np.linalg.norm(pos[:, None] - pos[None], axis=2)
    assert len(i) == (np.triu(brute < 0.25, k=1)).sum()


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 7), st.integers(1, 7), st.floats(0.1, 2.0), st.integers(0, 10**6))
def test_cell_index_agrees_with_a_scan_of_all_cells(rows, cols, size, seed):
    import mset_env

    m = mset_env.grid(rows, cols, "regular", cell_size_m=size)
    bounds = m.cell_bounds()
    index = spatial.CellIndex(bounds[:, :2], bounds[:, 2:])
    rng = np.random.default_rng(seed)
    xmin, ymin, xmax, ymax = m.arena
    pos = np.column_stack([rng.uniform(xmin, xmax, 200), rng.uniform(ymin, ymax, 200)])
    pos[:10] = m.cell_centres[rng.integers(m.n_cells, size=10)]  # some exact centres
    pos[10:20] = bounds[rng.integers(m.n_cells, size=10), :2]  # some exact corners: outside
    inside = np.all((pos[:, None] > bounds[:, :2]) & (pos[:, None] < bounds[:, 2:]), axis=2)
    expected = np.where(inside.any(axis=1), inside.argmax(axis=1), -1)
    assert np.array_equal(index.locate(pos), expected)
