"""Metrics: the sparse pair path of large swarms agrees with the dense path of small ones."""

from __future__ import annotations

import numpy as np
import pytest

import mset_env
from mset_env.sim import world
from mset_env.sim.metrics import _has_common_neighbour, classify_encounter


def _fly(n, seed=3, steps=60):
    env = mset_env.parallel_env("grid5x5", n_drones=n, max_cycles=steps)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    trace = [np.stack(list(obs.values()))]
    while env.agents:
        obs, *_ = env.step({a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.agents})
        trace.append(np.stack(list(obs.values())))
    return env.report(), np.stack(trace)


def test_the_bucketed_pair_search_gives_the_all_pairs_results(monkeypatch):
    """The rules read one pair list; only how the world finds the pairs differs with the swarm's
    size (every pair up to DENSE_LIMIT drones, the pairs within the search radius above)."""
    sparse_report, sparse_obs = _fly(60)  # above DENSE_LIMIT: bucketed pairs
    assert sparse_report.risk_events_total > 0 and sparse_report.risk_events["multi"] > 0
    monkeypatch.setattr(world, "DENSE_LIMIT", 100)
    dense_report, dense_obs = _fly(60)
    assert dense_report == sparse_report
    np.testing.assert_array_equal(dense_obs, sparse_obs)


def test_common_neighbours_match_a_set_computation():
    rng = np.random.default_rng(0)
    n = 30
    pairs = {(w, i, j) for w, i, j in zip(rng.integers(0, 3, 400), rng.integers(0, n, 400), rng.integers(0, n, 400))
             if i < j}
    pw, pi, pj = (np.array(x) for x in zip(*sorted(pairs)))
    nbrs = {}
    for w, i, j in pairs:
        nbrs.setdefault((w, i), set()).add(j)
        nbrs.setdefault((w, j), set()).add(i)
    pick = rng.choice(len(pw), 60, replace=False)
    got = _has_common_neighbour(pw[pick], pi[pick], pj[pick], pw, pi, pj, n)
    want = [bool(nbrs[(w, a)] & nbrs[(w, b)]) for w, a, b in zip(pw[pick], pi[pick], pj[pick])]
    assert got.tolist() == want


@pytest.mark.parametrize("hover,expected", [((False, False), "parallel"), ((True, False), "destination_occupied"),
                                            ((True, True), "parallel")])
def test_encounter_classifier(hover, expected):
    kind = classify_encounter([0, 0], [0.2, 0], [0.1, 0], [-0.1, 0], *hover)
    assert kind.tolist() == [expected]
    scheduler = classify_encounter([0, 0], [0.2, 0], [0.1, 0], [-0.1, 0], *hover, parallel_needs_motion=True)
    assert scheduler.tolist() == ["cross" if all(hover) else expected]
    assert classify_encounter([0, 0], [0.2, 0], [0.1, 0], [0, 0.1], False, False).tolist() == ["cross"]


def _idle_plan(steps_out=30, idle=150, again=20, idle_again=80):
    """Drone 0 flies away from its base, idles (zero command), moves on, idles again; drone 1
    hovers over its own pad (at a base: never deadlocked)."""
    out = [((-1.0, 0.0), (0.0, 0.0))] * steps_out + [((0.0, 0.0), (0.0, 0.0))] * idle
    return out + [((0.0, -1.0), (0.0, 0.0))] * again + [((0.0, 0.0), (0.0, 0.0))] * idle_again


DEADLOCK_MISSION = dict(bases=[(0.0, 0.0), (0.0, 0.6)], cells=((1.2, 0.0),), size=0.4, arena=(-2.0, -2.0, 2.0, 2.0))


def test_an_idle_drone_away_from_cells_and_bases_is_deadlocked_beyond_the_window():
    """Idle 15 s, then 8 s, with a 5 s window: about 10 + 3 s deadlocked; the drone on its pad none.
    One world and a vector env of five such worlds count the same steps."""
    from conftest import open_mission

    plan = _idle_plan()
    env = mset_env.parallel_env(open_mission(**DEADLOCK_MISSION), n_drones=2, max_cycles=len(plan))
    env.reset(seed=4)
    for step in plan:
        env.step({a: np.asarray(step[i], np.float32) for i, a in enumerate(env.agents)})
    per_drone = env.unwrapped.core.metrics.deadlock_s[0]
    # Each idle spell counts from the drone's last move beyond deadlock_distance_m (0.05 m, at most
    # 0.5 s of flight at 0.1 m/s before it stops).
    assert 13.0 <= per_drone[0] <= 14.0 and per_drone[1] == 0.0
    assert env.unwrapped.report().deadlock_s == per_drone.sum()

    venv = mset_env.vector_env(open_mission(**DEADLOCK_MISSION), n_drones=2, num_envs=5, max_cycles=len(plan) + 5)
    venv.reset(seed=4)
    for step in plan:
        venv.step(np.broadcast_to(np.asarray(step, np.float32), (5, 2, 2)).copy())
    np.testing.assert_array_equal(venv.core.metrics.deadlock_s[0], per_drone)
