"""M-SET's own pipeline: its plan generator, its selection and its plan-level scoring and
scheduling, checked against M-SET's code run offline (``scripts/mset_golden_plans.py``)."""

from __future__ import annotations

import json
import math
import os
import random
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import mset_env
from mset_env.baselines.epos import solve
from mset_env.baselines.mset_flights import (CROSS, DEST_OCCUPIED, PAPER_ERA, PARALLEL, MsetConstants, find_collisions,
                                             flights_of, mset_potential_fields, mset_schedule, mset_stops,
                                             planned_mismatch_pct, planned_stats)
from mset_env.baselines.mset_plans import (MSET_EXPERIMENTS, MsetPower, coverage, generate_mset_plans, greedy_tour,
                                           mset_selection)
from mset_env.missions import Mission, mset_random

GOLDEN = Path(__file__).parent / "data" / "mset_golden_plans.json"


def _golden() -> dict:
    return json.loads(GOLDEN.read_text())


def _mission(case) -> Mission:
    mission = mset_random(case["rows"], case["cols"], seed=case["map_seed"])
    assert mission.requirements.tolist() == case["requirements"]
    return mission


def test_golden_file_names_its_source():
    golden = _golden()
    assert golden["commit"] == "06bfca0a9a59c030cb46b17444b3b1673e4f518c" and golden["script"] == "scripts/mset_golden_plans.py"
    sizes = {(c["rows"], c["cols"]) for c in golden["cases"]}
    assert sizes == {(2, 3), (3, 3)} and {c["n_drones"] for c in golden["cases"]} == {1, 2, 4}
    assert len({(c["rows"], c["cols"], c["map_seed"]) for c in golden["cases"]}) >= 20
    assert golden["power"] == {k: getattr(MSET_EXPERIMENTS, k) for k in MSET_EXPERIMENTS.__dataclass_fields__}


_SAME_AS_MSET = """
import json, sys
from mset_env.baselines.mset_flights import mset_stops
from mset_env.baselines.mset_plans import generate_mset_plans, mset_selection
from mset_env.missions import mset_random
golden = json.load(open(sys.argv[1]))
wrong, plans, selected = [], 0, 0
for case in golden["cases"]:
    mission = mset_random(case["rows"], case["cols"], seed=case["map_seed"])
    ours = generate_mset_plans(mission, case["n_drones"], seed=case["plan_seed"], tie_break="python-set")
    for i, drone in enumerate(case["plans"]):
        for k, plan in enumerate(drone):
            route = ours.routes[i][k]
            plans += 1
            if (list(route.cells) != plan["tour"] or ours.plans[i, k].tolist() != plan["hover_s"]
                    or abs(ours.costs[i, k] / 2700 - plan["cost"]) > 1e-12 * plan["cost"]):
                wrong.append((case["rows"], case["cols"], case["map_seed"], case["n_drones"], i, k))
    if case["n_drones"] == 1:
        selected += 1
        if mset_stops(mission, ours, mset_selection(ours, mission.requirements)) != case["selected_stops"]:
            wrong.append((case["rows"], case["cols"], case["map_seed"], 1, "selected"))
print(json.dumps({"wrong": wrong, "plans": plans, "selected": selected}))
"""


def test_candidate_plans_and_the_one_drone_selection_are_msets_exactly():
    """Same cells, same tour, same waits, same order, same costs (to 1e-12) for every drone of
    every case; and for one drone M-SET's flight stops. networkx's ties follow string hashing, so
    this runs under the golden's PYTHONHASHSEED with tie_break="python-set"."""
    golden = _golden()
    env = dict(os.environ, PYTHONHASHSEED=golden["PYTHONHASHSEED"])
    out = subprocess.run([sys.executable, "-c", _SAME_AS_MSET, str(GOLDEN)], capture_output=True, text=True,
                         env=env, timeout=300, check=True)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["wrong"] == [] and result["plans"] == 1120 and result["selected"] == 20


def test_the_default_tie_break_gives_msets_waits_and_costs_and_the_same_tours_up_to_ties():
    for case in _golden()["cases"]:
        mission = _mission(case)
        ours = generate_mset_plans(mission, case["n_drones"], seed=case["plan_seed"])
        for i, drone in enumerate(case["plans"]):
            for k, plan in enumerate(drone):
                route = ours.routes[i][k]
                assert ours.plans[i, k].tolist() == plan["hover_s"]
                assert ours.costs[i, k] / 2700 == pytest.approx(plan["cost"], rel=1e-12)
                assert sorted(route.cells) == sorted(plan["tour"])
                start = ours.starts[i]
                theirs = [start, *mission.cell_centres[plan["tour"]], start]
                length = sum(math.dist(a, b) for a, b in zip(theirs[:-1], theirs[1:]))
                assert route.distance_m == pytest.approx(length, rel=1e-12)


def test_msets_scoring_and_scheduling_of_the_selected_plans_are_reproduced():
    """M-SET's own offline statistics, sensing mismatch, scheduling and potential fields (its code
    at PAPER_ERA's constants; the fields' noise from the same NumPy RandomState) on the stops of the
    selected plans."""
    golden = _golden()
    assert golden["constants"] == {"speed_mps": PAPER_ERA.speed_mps, "time_step_s": PAPER_ERA.time_step_s,
                                   "min_distance_m": PAPER_ERA.min_distance_m, "ca_limit": PAPER_ERA.ca_limit}
    scored = [c for c in golden["cases"] if c["n_drones"] > 1]
    assert len(scored) == 40 and sum(c["stats"]["number_of_collisions"] > 0 for c in scored) >= 10
    for case in scored:
        mission = _mission(case)
        ours = generate_mset_plans(mission, case["n_drones"], seed=case["plan_seed"])
        assert mset_selection(ours, mission.requirements).tolist() == case["selected"]
        stops = case["stops"]
        assert planned_mismatch_pct(mission, stops) == case["mismatch_pct"]
        _same_stats(planned_stats(stops), case["stats"])
        scheduled, report = mset_schedule(stops)
        assert scheduled == case["ca_stops"], (case["rows"], case["cols"], case["map_seed"], case["n_drones"])
        _same_stats(planned_stats(scheduled), case["ca_stats"])
        assert planned_mismatch_pct(mission, scheduled) == case["ca_mismatch_pct"]
        assert report["iterations"] >= (case["stats"]["number_of_collisions"] > 0)
        fields, _ = mset_potential_fields(stops, seed=np.random.RandomState(case["pf_noise_seed"]))
        assert fields == case["pf_stops"], (case["rows"], case["cols"], case["map_seed"], case["n_drones"])
        _same_stats(planned_stats(fields), case["pf_stats"])


def _same_stats(ours: dict, theirs: dict) -> None:
    assert (ours["collisions"], ours["cross"], ours["parallel"], ours["destination_occupied"], ours["flights"]) == (
        theirs["number_of_collisions"], theirs["number_of_cross_collisions"], theirs["number_of_parallel_collisions"],
        theirs["number_of_dest_occupied_collisions"], theirs["number_of_flights"])
    assert round(ours["flight_distance_m"], 3) == theirs["total_flights_distance"]
    assert round(ours["collision_distance_m"], 3) == theirs["total_collision_distance"]
    assert round(ours["risk"], 3) == theirs["risk_of_collision"]
    assert ours["flight_s"] == pytest.approx(theirs["total_duration_of_flights"], abs=1e-9)
    assert ours["hover_s"] == pytest.approx(theirs["total_hover_duration"], abs=1e-9)


def test_msets_power_model_finds_scipys_root():
    scipy_optimize = pytest.importorskip("scipy.optimize")
    p = MSET_EXPERIMENTS
    c = math.pi * p.rotor_diameter_m ** 2 * p.rotors * p.air_density
    t, v, pitch = p.thrust_n, p.ground_speed_mps, math.radians(p.pitch_deg)
    root = scipy_optimize.newton(lambda x: -4 * t ** 2 + (c * v) ** 2 * x ** 2 + 2 * c ** 2 * v * math.sin(pitch) * x ** 3
                                 + c ** 2 * x ** 4, 20, maxiter=100)
    assert p.induced_velocity_mps == root
    assert (round(p.hover_w, 6), round(p.flight_w, 6)) == (89.530487, 102.611521)
    with pytest.raises(ValueError, match="rotors"):
        MsetPower(rotors=0)
    with pytest.raises(ValueError, match="battery_j"):
        MsetPower(battery_j=-1.0)


def test_plans_are_seeded_and_leave_pythons_random_alone():
    mission = mset_random(3, 3, seed=5)
    random.seed(123)
    before = random.random()
    random.seed(123)
    a = generate_mset_plans(mission, 16, seed=7, path_mode="greedy")
    assert random.random() == before  # the module's own generator was not consumed
    b = generate_mset_plans(mission, 16, seed=7, path_mode="greedy")
    c = generate_mset_plans(mission, 16, seed=8, path_mode="greedy")
    assert np.array_equal(a.plans, b.plans) and np.array_equal(a.costs, b.costs)
    assert not np.array_equal(a.plans, c.plans)  # greedy mode draws its cell
    assert all(len(r.cells) == 1 for drone in a.routes for r in drone)


def test_plans_are_scaled_copies_sorted_by_cost():
    mission = mset_random(3, 3, seed=2)
    ps = generate_mset_plans(mission, 4, seed=0)
    cov = coverage(mission)
    for i in range(4):
        assert np.all(np.diff(ps.costs[i]) <= 0)  # the most expensive first
        assert set(np.flatnonzero(ps.plans[i, 0])) <= set(cov[i])
        assert all(set(r.cells) == set(cov[i]) for r in ps.routes[i])
        assert np.all(ps.plans[i, :-1] >= ps.plans[i, 1:])  # each plan is a smaller copy
        assert np.all(ps.plans[i] == np.floor(ps.plans[i]))
        # u_k = 1 - k / (eta P): 1.0, 0.9, ..., 0.3 of the battery at eta = 1.25, P = 8
        np.testing.assert_allclose(ps.costs[i] / 2700, 1 - np.arange(8) / 10)


def test_coverage_is_the_distance_to_the_centroid():
    mission = mset_random(2, 3, seed=0)
    cov = coverage(mission)
    # base 1 at (0, 0): radius sqrt(1.5^2 + 2^2 + 1) = 2.69 reaches (1, 1), (1, 2) and (2, 1)
    assert cov[0] == [0, 1, 3]
    assert len(cov) == 16 and all(cov)
    far = Mission(name="far", cell_centres=[(0.0, 0.0), (1.0, 0.0)], cell_sizes=(1.0, 1.0), requirements=[1, 1],
                  bases=[(0.5, 0.0), (50.0, 0.0)], arena=(-1, -1, 60, 1))
    assert coverage(far) == [[0, 1], [1]]
    with pytest.raises(ValueError, match="more than the 10 J battery"):
        generate_mset_plans(far, 2, power=MsetPower(battery_j=10.0))


def test_greedy_tour_is_nearest_next_and_ties_follow_the_chosen_rule():
    order, length = greedy_tour((0, 0), [(2, 0), (1, 0), (0, 1)])
    assert order == [1, 0, 2] and length == pytest.approx(1 + 1 + math.sqrt(5) + 1)
    assert greedy_tour((0, 0), [(1, 0), (0, 1)])[0] == [0, 1]  # a tie: the first listed
    assert greedy_tour((0, 0), [])[0] == []
    with pytest.raises(ValueError, match="tie_break"):
        greedy_tour((0, 0), [(1, 0)], tie_break="hash")


def test_one_drone_skips_epos_and_more_read_msets_iteration():
    mission = mset_random(3, 3, seed=1)
    assert mset_selection(generate_mset_plans(mission, 1), mission.requirements).tolist() == [0]
    ps = generate_mset_plans(mission, 6, seed=3)
    result = solve(ps.plans, mission.requirements, iterations=32, cost="mis", java_compat=True)
    assert mset_selection(ps, mission.requirements).tolist() == result.selections[0, result.termination[0] - 1].tolist()


# ---------------------------------------------------------------- M-SET's flights and collisions

def test_flights_sample_every_distance_step_and_leave_after_the_wait():
    (f,) = flights_of([[[0.0, 0.0], 2.0], [[1.0, 0.0], 1.0]])
    assert f.start_s == 2.0 and f.duration_s == 1.0 and f.finish_s == 3.0
    np.testing.assert_allclose(f.path[:, 0], [0, 0.25, 0.5, 0.75, 1.0])
    (g,) = flights_of([[[0.0, 0.0], 0.0], [[0.6, 0.0], 0.0]])
    assert len(g.path) == 4 and g.duration_s == 0.75  # 0, 0.25, 0.5, then the destination


def test_collision_types_on_planned_paths():
    cross = [[[[0.0, 0.0], 0], [[2.0, 2.0], 0]], [[[0.0, 2.0], 0], [[2.0, 0.0], 0]]]
    (hit,) = find_collisions(cross)
    assert hit.kind == CROSS and hit.drones == (0, 1)
    head_on = [[[[0.0, 0.0], 0], [[3.0, 0.0], 0]], [[[3.0, 0.1], 0], [[0.0, 0.1], 0]]]
    assert [h.kind for h in find_collisions(head_on)] == [PARALLEL]
    occupied = [[[[0.0, 0.0], 0], [[1.0, 0.0], 0]], [[[1.0, 0.0], 5], [[1.0, 3.0], 0]]]
    kinds = [h.kind for h in find_collisions(occupied)]
    assert kinds == [DEST_OCCUPIED]
    stats = planned_stats(occupied)
    assert stats["collision_distance_m"] == PAPER_ERA.min_distance_m and stats["flights"] == 2
    apart = [[[[0.0, 0.0], 0], [[1.0, 0.0], 0]], [[[0.0, 5.0], 0], [[1.0, 5.0], 0]]]
    assert find_collisions(apart) == [] and planned_stats(apart)["risk"] == 0.0


def test_scheduling_removes_conflicts_and_waits_over_cells():
    mission = mset_random(3, 3, seed=4)
    ps = generate_mset_plans(mission, 8, seed=4)
    stops = mset_stops(mission, ps, mset_selection(ps, mission.requirements))
    before = planned_stats(stops)
    scheduled, report = mset_schedule(stops)
    after = planned_stats(scheduled)
    assert before["collisions"] > 0 and report["iterations"] > 0
    assert after["collisions"] < before["collisions"]
    assert report["waits"] + report["detours"] == report["iterations"]
    assert planned_mismatch_pct(mission, scheduled) >= planned_mismatch_pct(mission, stops)  # waits over-sense
    assert stops == mset_stops(mission, ps, mset_selection(ps, mission.requirements))  # input unchanged


def test_zero_length_detours_are_msets_head_defect_only_when_asked():
    # two drones leave side by side in the same direction: a parallel conflict whose first close
    # sample is the yielding drone's own origin
    stops = [[[[0.0, 0.0], 0], [[2.0, 0.0], 0]], [[[0.1, 0.0], 0], [[2.1, 0.0], 0]]]
    assert [h.kind for h in find_collisions(stops)] == [PARALLEL]
    fixed, report = mset_schedule(stops, MsetConstants(ca_limit=1))
    buggy, _ = mset_schedule(stops, MsetConstants(ca_limit=1, zero_detours=True))
    assert report["detours"] == 1 and len(fixed[0]) == 3
    assert fixed[0][1][0] == pytest.approx([0.0, 0.375])  # 1.5 D_min across the flight
    assert buggy[0][1][0] == pytest.approx([0.0, 0.0])  # M-SET's head: a detour to where it is


def test_potential_fields_keep_the_waits_and_are_seeded():
    meet = [[[[0.0, 0.0], 1], [[2.0, 0.0], 3], [[0.0, 0.0], 1]], [[[2.0, 0.1], 1], [[0.0, 0.1], 3], [[2.0, 0.1], 1]]]
    a, ra = mset_potential_fields(meet, seed=1)
    b, _ = mset_potential_fields(meet, seed=1)
    c, _ = mset_potential_fields(meet, seed=2)
    assert a == b and a != c and ra["finished"] == 2
    for plan, original in zip(a, meet):
        assert plan[0][0] == original[0][0] and plan[-1][0] == original[-1][0]
        goal = original[1][0]
        assert sum(w for xy, w in plan if math.dist(xy, goal) < 0.01) == pytest.approx(3.0)  # the wait is kept
        assert all(math.dist(p[0], q[0]) <= PAPER_ERA.distance_step_m + 1e-3 for p, q in zip(plan[:-1], plan[1:]))
    assert planned_stats(a)["collisions"] < planned_stats(meet)["collisions"]
    alone, _ = mset_potential_fields(meet[:1], seed=1)  # one drone is re-flown too, as M-SET does
    assert len(alone[0]) > len(meet[0])


def test_planned_mismatch_counts_waits_at_cell_centres_only():
    mission = mset_env.testbed(seed=0)
    centre = mission.cell_centres[0].tolist()
    req = mission.requirements
    exact = [[[centre, float(req[0])]]]
    off = [[[[centre[0] + 0.02, centre[1]], float(req[0])]]]
    total = req.sum()
    assert planned_mismatch_pct(mission, exact) == round((total - req[0]) / total * 100, 2)
    assert planned_mismatch_pct(mission, off) == 100.0
