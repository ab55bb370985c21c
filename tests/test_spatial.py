"""Neighbour search: the bucketed path agrees with the dense one."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays

from mset_env import spatial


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
