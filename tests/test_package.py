"""Packaging: the sub-packages mapped from the top-level folders import; memory stays flat."""

from __future__ import annotations

import gc
import pickle
import tracemalloc

import numpy as np
import pytest

import mset_env


def test_mapped_subpackages_import():
    import mset_env.baselines
    import mset_env.hardware

    assert mset_env.baselines.__name__ == "mset_env.baselines"
    assert mset_env.hardware.__name__ == "mset_env.hardware"


def test_report_round_trips_through_a_flat_dict():
    env = mset_env.parallel_env(n_drones=3, max_cycles=40)
    env.reset(seed=0)
    while env.agents:
        env.step({a: np.array([1.0, 0.3], np.float32) for a in env.agents})
    report = env.report()
    flat = report.to_dict()
    assert all(not isinstance(v, (list, dict)) for v in flat.values())
    assert mset_env.MissionReport.from_dict(flat) == report
    assert pickle.loads(pickle.dumps(report)) == report
    assert "risk_events_parallel" in flat and "energy_per_drone_j_2" in flat


@pytest.mark.slow
def test_a_hundred_episodes_do_not_grow_memory():
    env = mset_env.parallel_env(n_drones=4, max_cycles=60)
    rng = np.random.default_rng(0)

    def episodes(k):
        for _ in range(k):
            env.reset(seed=int(rng.integers(1000)))
            while env.agents:
                env.step({a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.agents})

    episodes(10)
    gc.collect()
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    episodes(100)
    gc.collect()
    grown = tracemalloc.get_traced_memory()[0] - base
    tracemalloc.stop()
    env.close()
    assert grown < 512 * 1024, f"memory grew by {grown} bytes over 100 episodes"
