"""Plan generation: feasible, costed by the power model, seeded, and useful to EPOS."""

from __future__ import annotations

import hashlib
import itertools

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import mset_env
from mset_env.baselines.epos import solve
from mset_env.baselines.plans import (EXACT_TOUR_MAX_CELLS, PLAN_CACHE_SIZE, cached_plans, clear_plan_cache, exact_tour,
                                      generate_plans, heuristic_tour, plan_cache_info, route_length, tour_order)
from mset_env.sim.energy import CRAZYFLIE_2_1
from mset_env.sim.report import mismatch_rss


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


@pytest.mark.slow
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


# ----------------------------------------------------------------------------- tours


def _plain_heuristic_tour(start, points):
    """heuristic_tour as plain loops: nearest neighbour (ties to the lower point), then the 2-opt
    scan taking each improving reversal at once, until a pass changes nothing."""
    nodes = np.vstack([start, points])
    dist = np.linalg.norm(nodes[:, None] - nodes[None], axis=2).tolist()
    k = len(points)
    left, order, here = set(range(1, k + 1)), [], 0
    while left:
        here = min(sorted(left), key=lambda j: dist[here][j])
        order.append(here)
        left.remove(here)
    improved = True
    while improved:
        improved = False
        for a in range(k - 1):
            for b in range(a + 1, k):
                t = [0, *order, 0]
                p, oa, ob, q = t[a], t[a + 1], t[b + 1], t[b + 2]  # before a, a, b, after b
                change = dist[p][ob] + dist[oa][q] - dist[p][oa] - dist[ob][q]
                if change < -1e-12:
                    order[a:b + 1] = order[a:b + 1][::-1]
                    improved = True
    return [j - 1 for j in order]


def _random_case(rng, k, layout):
    """``k`` points and a start: uniform in a 4 x 4 m square, or cells of a 0.5 m grid (many ties)."""
    if layout == "uniform":
        return np.array([0.0, rng.uniform(0, 4)]), rng.uniform(0, 4, size=(k, 2))
    cells = np.array([(i, j) for i in range(8) for j in range(8)], dtype=float) * 0.5
    return np.array([-0.5, 0.25 * rng.integers(0, 15)]), cells[rng.choice(64, size=k, replace=False)]


def _length(start, points, order):
    return route_length(start, points[list(order)])


def test_tour_order_is_exact_up_to_seven_points_and_heuristic_beyond():
    rng = np.random.default_rng(0)
    assert EXACT_TOUR_MAX_CELLS == 7
    for k in (5, 7, 8):
        while True:  # a case where the heuristic misses the shortest tour
            start, pts = _random_case(rng, k, "uniform")
            exact, heuristic = exact_tour(start, pts), heuristic_tour(start, pts)
            if _length(start, pts, heuristic) > _length(start, pts, exact) + 1e-9:
                break
        assert tour_order(start, pts) == (exact if k <= 7 else heuristic)


@pytest.mark.parametrize("layout", ["uniform", "grid"])
def test_exact_tour_is_the_shortest_of_all_orders(layout):
    rng = np.random.default_rng(1)
    for k in range(1, 8):
        for _ in range(6):
            start, pts = _random_case(rng, k, layout)
            shortest = min(_length(start, pts, p) for p in itertools.permutations(range(k)))
            order = exact_tour(start, pts)
            assert sorted(order) == list(range(k))
            assert _length(start, pts, order) == pytest.approx(shortest, abs=1e-9)
            if layout == "uniform":  # no ties but a tour and its reverse
                best = list(min(itertools.permutations(range(k)), key=lambda p: _length(start, pts, p)))
                assert order in (best, best[::-1])
    with pytest.raises(ValueError, match="at most 8"):
        exact_tour(np.zeros(2), np.ones((9, 2)))


@pytest.mark.parametrize("layout", ["uniform", "grid"])
def test_heuristic_tour_makes_the_moves_of_the_plain_scan(layout):
    rng = np.random.default_rng(2)
    for k in (2, 3, 8, 13, 21, 30):
        for _ in range(4):
            start, pts = _random_case(rng, k, layout)
            assert heuristic_tour(start, pts) == _plain_heuristic_tour(start, pts)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(2, 40), st.sampled_from(["uniform", "grid"]))
def test_heuristic_tours_visit_every_point_once_and_no_reversal_shortens_them(seed, k, layout):
    start, pts = _random_case(np.random.default_rng(seed), k, layout)
    order = heuristic_tour(start, pts)
    assert sorted(order) == list(range(k))
    assert heuristic_tour(start.copy(), pts.copy()) == order  # deterministic, no seed
    length = _length(start, pts, order)
    for a in range(k - 1):
        for b in range(a + 1, k):
            assert _length(start, pts, order[:a] + order[a:b + 1][::-1] + order[b + 1:]) > length - 1e-9


def test_heuristic_tours_are_close_to_the_shortest():
    rng = np.random.default_rng(3)
    ratios = []
    for k in (5, 6, 7, 8):
        for layout in ("uniform", "grid"):
            for _ in range(25):
                start, pts = _random_case(rng, k, layout)
                shortest = _length(start, pts, exact_tour(start, pts))
                ratios.append(_length(start, pts, heuristic_tour(start, pts)) / shortest)
    ratios = np.asarray(ratios)
    assert ratios.min() > 1 - 1e-12
    # Measured: 0.4 % longer on average (nearest neighbour alone: about 8 %), worst about 14 %.
    assert ratios.mean() < 1.02 and ratios.max() < 1.25, (ratios.mean(), ratios.max())


def _digest(plan_sets) -> str:
    h = hashlib.sha256()
    for ps in plan_sets:
        for drone in ps.routes:
            for r in drone:
                h.update(repr((r.cells, [round(x, 6) for x in r.hover_s], round(r.energy_j, 6))).encode())
    return h.hexdigest()[:16]


@pytest.mark.slow
def test_plans_are_the_ones_the_benchmark_tables_were_made_with():
    """Golden digests of routes, hovers and energies (to 1e-6): the testbed's maps 0..39 at N = 1..4
    (exact tours; the tables of docs/methods.md), 5x5 grids with tours of up to 25 cells, and an 8x8 grid
    with 1 m cells whose long routes are cut to fit the battery."""
    testbed = (generate_plans(mset_env.testbed(seed=m), n, seed=m) for n in (1, 2, 3, 4) for m in range(40))
    assert _digest(testbed) == "29765e41ec6e49cd"
    grids = (generate_plans(mset_env.grid(5, 5, "traffic", seed=s), 8, seed=s) for s in range(5))
    assert _digest(grids) == "79cc22c6945694ff"
    big = generate_plans(mset_env.grid(8, 8, "random", cell_size_m=1.0, n_bases=16), 16, seed=0)
    assert _digest([big]) == "667cab572fd61a1c"


def test_long_routes_are_closed_tours_from_the_start_and_seeded():
    m = mset_env.grid(8, 8, "random", cell_size_m=1.0, n_bases=16)
    a, b = generate_plans(m, 16, seed=4), generate_plans(m, 16, seed=4)
    assert np.array_equal(a.plans, b.plans) and a.routes == b.routes
    long_routes = 0
    for i in range(16):
        for route in a.routes[i]:
            assert len(set(route.cells)) == len(route.cells)
            assert route.distance_m == pytest.approx(route_length(a.starts[i], m.cell_centres[list(route.cells)]))
            long_routes += len(route.cells) > EXACT_TOUR_MAX_CELLS
    assert long_routes > 50
    assert a.costs.max() <= CRAZYFLIE_2_1.battery_j * 0.9 + 1e-9


def test_plans_follow_the_given_tour():
    m = mset_env.grid(5, 5, "traffic")
    as_drawn = generate_plans(m, 4, seed=1, max_cells=7, tour=lambda start, pts: list(range(len(pts))))
    toured = generate_plans(m, 4, seed=1, max_cells=7)
    assert [[set(r.cells) for r in d] for d in as_drawn.routes] == [[set(r.cells) for r in d] for d in toured.routes]
    assert as_drawn.routes != toured.routes
    assert sum(r.distance_m for d in toured.routes for r in d) < sum(r.distance_m for d in as_drawn.routes for r in d)


# ----------------------------------------------------------------------------- the plan cache


@pytest.fixture
def empty_cache():
    clear_plan_cache()
    yield
    clear_plan_cache()


def test_the_cache_generates_a_map_s_plans_once(empty_cache):
    first = cached_plans(mset_env.testbed(seed=1), 4, seed=3)
    again = cached_plans(mset_env.testbed(seed=1), 4, seed=3, n_plans=16)  # a rebuilt mission, defaults spelled out
    assert plan_cache_info() == {"hits": 1, "misses": 1, "size": 1, "maxsize": PLAN_CACHE_SIZE}
    assert again.plans is first.plans
    fresh = generate_plans(mset_env.testbed(seed=1), 4, seed=3)
    assert np.array_equal(first.plans, fresh.plans) and np.array_equal(first.costs, fresh.costs)
    assert first.routes == fresh.routes and np.array_equal(first.starts, fresh.starts)


def test_the_cache_keys_on_the_data(empty_cache):
    m = mset_env.testbed(seed=1)
    cached_plans(m, 4, seed=3)
    changed = mset_env.testbed(requirements=m.requirements + np.eye(6)[2])
    moved = generate_plans(m, 4).starts + 0.01
    for other in (dict(mission=changed, n_drones=4, seed=3), dict(mission=m, n_drones=4, seed=4),
                  dict(mission=m, n_drones=3, seed=3), dict(mission=m, n_drones=4, seed=3, max_cells=2),
                  dict(mission=m, n_drones=4, seed=3, battery_reserve=0.2),
                  dict(mission=m, n_drones=4, seed=3, starts=moved)):
        cached_plans(**other)
    assert plan_cache_info()["hits"] == 0 and plan_cache_info()["misses"] == 7


def test_cached_plans_cannot_be_changed_through_a_caller(empty_cache):
    m = mset_env.testbed(seed=1)
    starts = generate_plans(m, 4).starts.copy()
    original = starts.copy()
    first = cached_plans(m, 4, seed=3, starts=starts)
    with pytest.raises(ValueError, match="read-only"):
        first.plans[0, 0, 0] = 1.0
    with pytest.raises(ValueError, match="read-only"):
        first.costs[0] = 0.0
    first.routes[0].clear()
    starts += 1.0  # the caller's own array
    again = cached_plans(m, 4, seed=3, starts=original)
    assert plan_cache_info()["hits"] == 1
    assert len(again.routes[0]) == 16 and np.array_equal(again.starts, original)


def test_the_cache_keeps_the_plan_sets_used_last(empty_cache):
    maps = [mset_env.testbed(seed=s) for s in range(PLAN_CACHE_SIZE + 1)]
    for m in maps:
        cached_plans(m, 2)
    assert plan_cache_info()["size"] == PLAN_CACHE_SIZE
    cached_plans(maps[-1], 2)
    assert plan_cache_info()["hits"] == 1
    cached_plans(maps[0], 2)  # the oldest was dropped
    assert plan_cache_info()["misses"] == PLAN_CACHE_SIZE + 2


def test_methods_flown_on_one_map_share_its_plans(empty_cache):
    from mset_env.policies.policy import make_policy

    env = mset_env.parallel_env("testbed", n_drones=4, mission_seed=5)
    env.reset(seed=5)
    policies = [make_policy(name) for name in ("epos", "epos-pf", "greedy-pf")]
    for policy in policies:
        policy.reset(env, seed=5)
    assert plan_cache_info()["misses"] == 1 and plan_cache_info()["hits"] == 2
    assert all(p.plan_set.plans is policies[0].plan_set.plans for p in policies)


@pytest.mark.parametrize("make", [generate_plans, cached_plans])
def test_bad_plan_settings_are_refused(make):
    with pytest.raises(ValueError, match="n_drones must be >= 1, got 0"):
        make(mset_env.testbed(), 0)
    with pytest.raises(ValueError, match="n_plans must be >= 1, got 0"):
        make(mset_env.testbed(), 2, n_plans=0)
