"""Plan generation: feasible, costed by the power model, seeded, and useful to EPOS."""

from __future__ import annotations

import numpy as np
import pytest

import mset_env
from mset_env.baselines.epos import solve
from mset_env.baselines.plans import generate_plans, route_length
from mset_env.energy import CRAZYFLIE_2_1
from mset_env.report import mismatch_rss


@pytest.mark.parametrize("mission, n", [(mset_env.testbed(seed=1), 4), (mset_env.grid(5, 5, "gaussian"), 8),
                                        (mset_env.grid(10, 10, "traffic", n_bases=8), 16)])
def test_plans_fit_the_battery_and_cost_what_the_power_model_says(mission, n):
    ps = generate_plans(mission, n, seed=3, max_cells=6)
    assert ps.plans.shape == (n, 16, mission.n_cells) and ps.costs.shape == (n, 16)
    p = CRAZYFLIE_2_1.power
    for i in range(n):
        for k, route in enumerate(ps.routes[i]):
            assert 1 <= len(route.cells) <= 6 and len(set(route.cells)) == len(route.cells)
            length = route_length(ps.starts[i], mission.cell_centres[list(route.cells)])
            assert route.distance_m == pytest.approx(length)
            energy = p.energy_j(length, CRAZYFLIE_2_1.cruise_speed_mps, sum(route.hover_s))
            assert ps.costs[i, k] == pytest.approx(energy, rel=1e-12)
            assert ps.costs[i, k] <= CRAZYFLIE_2_1.battery_j
            vec = np.zeros(mission.n_cells)
            vec[list(route.cells)] = route.hover_s
            assert np.allclose(ps.plans[i, k], vec)
        assert any(len(r.cells) == 1 for r in ps.routes[i])  # single-cell plans are included
        assert np.argmin(ps.costs[i]) in [k for k, r in enumerate(ps.routes[i]) if len(r.cells) == 1]


def test_plans_respect_a_small_battery():
    ps = generate_plans(mset_env.testbed(), 4, battery_reserve=0.9, seed=0)
    assert ps.costs.max() <= CRAZYFLIE_2_1.battery_j * 0.1 * 0.9 + 1e-9


def test_plans_are_seeded():
    m = mset_env.testbed(seed=2)
    a, b, c = generate_plans(m, 4, seed=5), generate_plans(m, 4, seed=5), generate_plans(m, 4, seed=6)
    assert np.array_equal(a.plans, b.plans) and np.array_equal(a.costs, b.costs)
    assert not np.array_equal(a.plans, c.plans)


def test_routes_start_at_the_env_start_positions():
    env = mset_env.parallel_env("testbed", n_drones=6)
    env.reset(seed=0)
    start = env.unwrapped.mission_start()
    ps = generate_plans(start["mission"], 6)
    assert np.allclose(ps.starts, start["start_positions"])


def test_epos_beats_independent_greedy_and_random_choices_on_forty_testbed_maps():
    scores = {"epos": [], "greedy": [], "random": []}
    for s in range(40):
        m = mset_env.testbed(seed=s)
        ps = generate_plans(m, 4, seed=s)
        r = solve(ps.plans, m.required_s, cost="rss", scaling="unit-length", iterations=40, seed=s)
        greedy = [int(np.argmin([mismatch_rss(p, m.required_s) for p in ps.plans[i]])) for i in range(4)]
        rand = np.random.default_rng(s).integers(16, size=4)
        for name, sel in (("epos", r.selected), ("greedy", greedy), ("random", rand)):
            scores[name].append(mismatch_rss(ps.plans[np.arange(4), sel].sum(axis=0), m.required_s))
    mean = {k: float(np.mean(v)) for k, v in scores.items()}
    assert mean["epos"] < mean["greedy"] < mean["random"], mean
